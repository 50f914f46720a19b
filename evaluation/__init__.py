"""Scoring controllers: the `Policy` protocol, the non-learned planners as policies, the one
evaluation loop with its JSON summary, and the paper-style plots.

No torch and no training code: `lbdsil evaluate`, the SIL launcher (trajectory plots) and the
learners (periodic evaluation) all use it.
"""

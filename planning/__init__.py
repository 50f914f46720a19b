"""Yardsticks for every controller: the shared-cycle planner and a proven lower bound on peak AoI.

Pure numpy (its loops compiled by numba through `world_model.jit`) plus a TSP solver (elkai);
imports nothing from training/ or sil/, so the policy runtime can fly the planner and the
evaluation can print the bound beside every policy. `plan_file` carries a fleet tour planned off
the vehicle to the runtimes.
"""

"""The learners (MAPPO-TM, MAPPO, MATD3, MADDPG and the fleet policy's trainer), their shared
rollout, experiment loop and checkpoints, the algorithm registry and the export to `.lbdpolicy`.
Needs torch (`pip install "lbdsil[train]"`).
"""

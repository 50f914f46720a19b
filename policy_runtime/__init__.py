"""Everything that flies on one UAV: artifact loading, the Kalman estimator, the runtime brains
(paper policy, fleet policy, cycle planner) and the runtime process with its telemetry decoding and
mission state machine. Installs without torch (`pip install "lbdsil[runtime]"`; ONNX Runtime flies
the actor) and imports nothing from `sil`, `training` or `evaluation`.
"""

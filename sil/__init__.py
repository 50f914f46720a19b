"""The simulated side of a SIL session: emulated autopilots (`autopilot`), their MAVLink face
(`vehicle`), the pure world (`world`), the world process with its clock, impairments, .tlog and
ground-station bridge (`world_process`), the in-process closed loop (`closed_loop`) and the session
launcher (`launch`). Builds on `world_model` (the physics), `wire` (the link) and `policy_runtime`
(the closed loop and the launcher run runtimes); imports nothing from `training`.
"""

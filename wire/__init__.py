"""The wire both ends of a session share: the MAVLink dialect, the Zenoh link, frame parsing, the
router, address and clock parsing, and the ArduCopter numbers (modes, type masks) both sides speak.

Imports no simulator and no training code: the world (`sil/`) and the flight side
(`policy_runtime/`) both build on it.
"""

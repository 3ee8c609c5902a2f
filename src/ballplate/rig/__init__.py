"""Rig backends: the serial protocol, the board firmware, the motor board, cameras, the
simulated rig, the board emulator, pacing, the rig file, the session runner, recording.

pyserial and OpenCV are imported when a device is opened, never at import.
"""

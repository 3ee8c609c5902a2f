"""The physical model: parameters, dynamics (eq. 1-4), numba kernels and the simulator.

Pure maths: numpy, scipy and numba only; nothing here imports the rig, OpenCV,
matplotlib or serial.
"""

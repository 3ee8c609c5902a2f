"""The physical model: parameters, dynamics (eq. 1-4), the plant's right-hand side
(``plant``), its linearisation and the linear models (``linear``, eq. 4), the numba
kernels and the simulator.

Pure maths: numpy, scipy and numba (python-control only inside
``plant.as_iosys``); nothing here imports the rig, OpenCV, matplotlib or serial.
"""

"""Vision: camera model (eq. 5-6), DLT calibration (eq. 7-10), ball localisation on the
tilted plate (eq. 11-14), and on top of them the renderer and the OpenCV detector.

The geometry modules (``camera``, ``calibrate``, ``localize``) import only numpy;
``render`` uses numba and ``detect`` OpenCV, each imported only where it is used.
"""

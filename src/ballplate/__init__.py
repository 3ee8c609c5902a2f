"""ballplate: ball-and-plate positioning control with visual feedback.

Implements, and goes beyond, Wu, Fu, Zhang, Xie (2019), "Positioning control of
ball and plate system based on visual feedback": the nonlinear plant (eq. 1-4),
DLT camera calibration (eq. 5-10), ball localisation on the tilted plate
(eq. 11-14) and dual-loop control (eq. 15-16).  SI units inside.
"""

from ballplate.model.params import (
    BallParams,
    CameraParams,
    EncoderParams,
    ImperfectionParams,
    LimitsParams,
    LinkageParams,
    MotorParams,
    ParamsError,
    PlateParams,
    RatesParams,
    RigParams,
)
from ballplate.results import RunResult

__version__ = "0.1.0"

__all__ = [
    "BallParams",
    "CameraParams",
    "EncoderParams",
    "ImperfectionParams",
    "LimitsParams",
    "LinkageParams",
    "MotorParams",
    "ParamsError",
    "PlateParams",
    "RatesParams",
    "RigParams",
    "RunResult",
    "__version__",
]

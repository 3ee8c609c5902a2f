"""Control: PID (eq. 16), the paper's cascade, LQR, gain design, estimation, references.

Controllers register by name in :mod:`ballplate.control.registry`;
:func:`make_controller` builds one, ``controller_names()`` lists them.
Nothing here imports OpenCV, matplotlib or serial.
"""

from ballplate.control.cascade import CascadePID
from ballplate.control.design import (
    InnerDesign,
    OuterPIDDesign,
    axis_to_tilt,
    ball_gain,
    design_inner_pid,
    design_outer_pid,
    inner_time_constant,
    loop_delay,
    make_crank_pids,
    make_inner_pids,
    tilt_to_axis,
)
from ballplate.control.lqr import LQRController, LQRDesign, LQRWeights, design_lqr
from ballplate.control.pid import PID, PIDGains
from ballplate.control.registry import (
    DEFAULT_CONTROLLER,
    GainOverrides,
    controller_names,
    make_controller,
    resolve_name,
)
from ballplate.errors import ControlError
from ballplate.interfaces import Controller

__all__ = [
    "DEFAULT_CONTROLLER",
    "PID",
    "CascadePID",
    "ControlError",
    "Controller",
    "GainOverrides",
    "InnerDesign",
    "LQRController",
    "LQRDesign",
    "LQRWeights",
    "OuterPIDDesign",
    "PIDGains",
    "axis_to_tilt",
    "ball_gain",
    "controller_names",
    "design_inner_pid",
    "design_lqr",
    "design_outer_pid",
    "inner_time_constant",
    "loop_delay",
    "make_controller",
    "make_crank_pids",
    "make_inner_pids",
    "resolve_name",
    "tilt_to_axis",
]

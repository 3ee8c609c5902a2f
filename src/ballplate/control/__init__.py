"""Control: PID (eq. 16), the paper's cascade, LQR, gain design, estimation, references.

Controllers register by name in :data:`ballplate.registry.controllers` (the
built-ins in :mod:`ballplate.control.registry`); :func:`make_controller`
builds one, ``controller_names()`` lists them.  Importing this package loads
only the registry; the controllers and their design (numba, scipy,
python-control) are imported when first used.
Nothing here imports OpenCV, matplotlib or serial.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from ballplate._lazy import lazy_exports
from ballplate.control.registry import (
    DEFAULT_CONTROLLER,
    GainKey,
    GainOverrides,
    GainTable,
    controller_names,
    gain_tables,
    make_controller,
    resolve_name,
)
from ballplate.errors import ControlError

if TYPE_CHECKING:  # pragma: no cover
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
        tilt_to_axis,
    )
    from ballplate.control.lqr import LQRController, LQRDesign, LQRWeights, design_lqr
    from ballplate.control.pid import PID, PIDGains
    from ballplate.interfaces import Controller

_LAZY = {
    "CascadePID": "ballplate.control.cascade",
    "InnerDesign": "ballplate.control.design",
    "OuterPIDDesign": "ballplate.control.design",
    "axis_to_tilt": "ballplate.control.design",
    "ball_gain": "ballplate.control.design",
    "design_inner_pid": "ballplate.control.design",
    "design_outer_pid": "ballplate.control.design",
    "inner_time_constant": "ballplate.control.design",
    "loop_delay": "ballplate.control.design",
    "tilt_to_axis": "ballplate.control.design",
    "LQRController": "ballplate.control.lqr",
    "LQRDesign": "ballplate.control.lqr",
    "LQRWeights": "ballplate.control.lqr",
    "design_lqr": "ballplate.control.lqr",
    "PID": "ballplate.control.pid",
    "PIDGains": "ballplate.control.pid",
    "Controller": "ballplate.interfaces",
}


__getattr__, __dir__ = lazy_exports("ballplate.control", _LAZY, globals())


__all__ = [
    "DEFAULT_CONTROLLER",
    "PID",
    "CascadePID",
    "ControlError",
    "Controller",
    "GainKey",
    "GainOverrides",
    "GainTable",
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
    "gain_tables",
    "inner_time_constant",
    "loop_delay",
    "make_controller",
    "resolve_name",
    "tilt_to_axis",
]

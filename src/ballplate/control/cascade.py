"""The paper's cascade PID (eq. 16, Fig. 5): outer ball-position PID per axis on vision.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ballplate.control.design import OuterPIDDesign, axis_to_tilt, design_outer_pid
from ballplate.control.pid import PID, PIDGains
from ballplate.model.params import RigParams

if TYPE_CHECKING:  # pragma: no cover
    from ballplate.control.estimate import Estimate
    from ballplate.control.reference import RefPoint




class CascadePID:
    """The paper's outer loop: one PID per axis from the camera position to a plate angle.

    Eq. 16 per axis, gains from :func:`design_outer_pid`; x drives beta and y
    drives alpha with eq. 4's sign (:func:`axis_to_tilt`).  Like the paper it
    acts on the measured position (the latest located ball position); when a
    frame gives no measurement it uses the estimator's prediction.  No
    feedforward (the paper's step reference is raw: ``step_smooth_time = 0``).

    Parameters
    ----------
    params : RigParams
    design : OuterPIDDesign, optional
        Default: :func:`design_outer_pid`.
    gains : tuple of PIDGains, optional
        Per-axis gains (x, y) replacing the design's (rig-file overrides,
        :class:`GainOverrides`); default the design's on both axes.
    """

    name = "pid"
    step_smooth_time = 0.0

    def __init__(self, params: RigParams, design: OuterPIDDesign | None = None,
                 gains: tuple[PIDGains, PIDGains] | None = None) -> None:
        self.params = params
        self.design = design or design_outer_pid(params)
        self.gains = gains if gains is not None else (self.design.gains, self.design.gains)
        lim = params.limits.tilt_command_max
        dt = params.camera.period
        self.pids = [
            PID(g, dt, -lim, lim, rate_max=params.limits.tilt_rate_max) for g in self.gains
        ]

    def reset(self) -> None:
        for p in self.pids:
            p.reset()

    def update(self, t: float, estimate: Estimate, reference: RefPoint) -> np.ndarray:
        y = estimate.measured if estimate.fresh else estimate.position
        r = reference.position
        ux = self.pids[0].update(float(r[0]), float(y[0]))
        uy = self.pids[1].update(float(r[1]), float(y[1]))
        return axis_to_tilt(ux, uy)

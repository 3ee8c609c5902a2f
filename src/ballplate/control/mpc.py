"""Constrained linear MPC with reference preview, per axis (solved by OSQP).

The prediction model is the LQR's (:func:`ballplate.model.linear.axis_design_model`):
per axis, the shifted position ``s = p + c theta`` of eq. 4 (``s_dd = k theta``
exactly), its velocity, the axis tilt behind the closed inner loop (a first-order
lag of time constant ``tau_inner`` from the tilt reference ``u``) and the integral
of the position error, sampled at the camera period.  The camera latency is
inside the prediction through its initial state: the Kalman estimate predicted
to the instant the command acts (``ballplate.control.estimate``), as for the LQR.

In error coordinates ``dx = x - x_r`` about the previewed reference state
``x_r,k = [p_r + c u_ff, v_r, u_ff, 0]`` (``u_ff = a_r / k``: the tilt that gives
the reference's acceleration, eq. 4), with ``du = u - u_ff``::

    dx_{k+1} = A dx_k + B du_k - d_k,     d_k = x_r,{k+1} - (A x_r,k + B u_ff,k)

where ``d_k`` is what the reference itself does not satisfy of the model (the
inner loop's lag behind the feedforward): it is what preview buys, the
controller leads the tilt by the inner loop's lag.  The cost is the LQR's
(Bryson's-rule ``Q``, ``R`` of :class:`~ballplate.control.lqr.LQRWeights`) over
``horizon`` steps with the LQR's Riccati solution ``P`` as terminal cost, so with
no constraint active and a reference the model follows exactly (``d = 0``) the
first move is the LQR's (a test checks it).  Constraints, hard, on every
predicted move: ``|u_k| <= limits.tilt_command_max`` and ``|u_k - u_{k-1}| <=
limits.tilt_rate_max * dt`` (``u_{-1}``: the last command) and ``|u_k - 2 u_{k-1} +
u_{k-2}| <= a_max dt^2``, a tilt-acceleration limit that keeps a ball at the plate's edge
on the plate: ``half_width * a_max = g / 2`` (``a_max`` ~ 33 rad/s^2 on the paper's rig).
Without it the preview of a step near the tilt limit started the plate at the full rate
limit at once, and the plate's angular acceleration lifted the ball off (a 190 mm step).

Rolling resistance (``imperfections.rolling_resistance``, mu, of the rig the
controller believes) decelerates a rolling ball by ``mu g / (1 + I/(m r^2))``
against its motion: the acceleration a tilt of ``mu`` rad gives.  It is a known
disturbance of the prediction model, ``s_dd = k (theta - f)`` with ``f = mu v_r /
sqrt(|v_r|^2 + v_0^2)`` along the previewed reference velocity ``v_r`` (``v_0`` =
:data:`FRICTION_V0`), and the reference tilt carries it (``theta_r = u_ff + f``),
so the controller leads the tilt against it instead of waiting for the error to
build up.  On the circle of r = 50 mm, T = 8 s it is what kept the ball
trailing the reference by ~0.3 mm.

The condensed QP (``horizon`` variables per axis) is solved by OSQP, set up once
and warm-started every frame from the previous solution; if it does not report
``solved`` the move falls back to the LQR law clipped to the limits (counted in
``fallbacks``).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from ballplate.control.design import axis_to_tilt, tilt_to_axis
from ballplate.control.lqr import LQRWeights, design_lqr
from ballplate.model.linear import estimator_model
from ballplate.model.params import RigParams

if TYPE_CHECKING:  # pragma: no cover
    from ballplate.control.estimate import Estimate
    from ballplate.control.reference import RefPoint


FRICTION_V0 = 0.002
"""Velocity below which the rolling-resistance feedforward fades out, m/s.  Assumption:
2 mm/s, well below the speeds of a move (tens of mm/s), so it does not chatter at rest."""


@dataclass(frozen=True)
class MPCWeights:
    """MPC tuning: the LQR's Bryson's-rule scales and the horizon.

    Attributes
    ----------
    lqr : LQRWeights
        Scales of the stage cost (and, through the Riccati solution, the terminal cost).
        Default: the LQR's, but with the integrated error weighed 4x tighter
        (0.001 m s: the rolling resistance left a slowly turning error on the
        circle) and the tilt off the feedforward 2x tighter (0.05 rad: less
        overshoot); tuned on the simulated rig, seeds 0-2, Table 2 and the
        circle and figure-8 of the issue (measured in ``bench/bench_mpc.py``).
    horizon : int
        Prediction horizon, camera frames.  Assumption: 25 frames (0.5 s at 50 fps)
        spans the closed loop's settling of the ball's fast modes (~0.3 s) with
        margin; longer changes the circle's RMS by < 0.01 mm in simulation.
    """

    lqr: LQRWeights = LQRWeights(integral=0.001, tilt=0.05)
    horizon: int = 25


@dataclass(frozen=True)
class MPCDesign:
    """The condensed per-axis prediction matrices (both axes share them).

    ``dX = Phi dx0 + Gamma dU - Lam D`` stacks the predicted error states
    ``dx_1..dx_N`` (4 N), ``dU`` the N moves, ``D`` the N residuals ``d_k``.
    The QP is ``min 1/2 dU' H dU + (G0 dx0 - GL D)' dU``.
    """

    A: np.ndarray
    B: np.ndarray
    K: np.ndarray  # the LQR gain (fallback, anti-windup)
    H: np.ndarray
    G0: np.ndarray
    GL: np.ndarray
    dt: float
    horizon: int
    k: float  # ball gain of eq. 4, m/s^2 per rad
    c: float  # position shift of eq. 4, m per rad


@functools.lru_cache(maxsize=16)
def design_mpc(params: RigParams, weights: MPCWeights | None = None) -> MPCDesign:
    """Build the condensed MPC matrices on the LQR's model and cost.

    Examples
    --------
    >>> from ballplate import RigParams
    >>> d = design_mpc(RigParams())
    >>> d.H.shape, d.horizon, round(d.dt, 3)   # 25 moves per axis, 50 frames/s
    ((25, 25), 25, 0.02)
    >>> bool(np.all(np.linalg.eigvalsh(d.H) > 0))   # strictly convex
    True
    """
    w = weights or MPCWeights()
    N = int(w.horizon)
    if N < 2:
        raise ValueError(f"MPC horizon must be at least 2 frames, got {N}")
    lqr = design_lqr(params, w.lqr)
    A, B, Q, R, P = lqr.A, lqr.B, lqr.Q, lqr.R, lqr.P
    n = A.shape[0]
    Phi = np.zeros((n * N, n))
    Gam = np.zeros((n * N, N))
    Lam = np.zeros((n * N, n * N))
    Ak = np.eye(n)
    powers = [np.eye(n)]
    for _ in range(N):
        Ak = A @ Ak
        powers.append(Ak)
    for i in range(N):  # row block i: dx_{i+1}
        Phi[i * n:(i + 1) * n] = powers[i + 1]
        for j in range(i + 1):
            Gam[i * n:(i + 1) * n, j] = (powers[i - j] @ B).ravel()
            Lam[i * n:(i + 1) * n, j * n:(j + 1) * n] = powers[i - j]
    Qbar = np.kron(np.eye(N), Q)
    Qbar[-n:, -n:] = P  # terminal cost: the LQR's cost-to-go
    Rbar = np.kron(np.eye(N), R)
    H = Gam.T @ Qbar @ Gam + Rbar
    H = 0.5 * (H + H.T)
    m = estimator_model(params)
    return MPCDesign(A=A, B=B, K=lqr.K.ravel().copy(), H=H, G0=Gam.T @ Qbar @ Phi,
                     GL=Gam.T @ Qbar @ Lam, dt=lqr.dt, horizon=N, k=m.gain, c=m.shift)


class MPCController:
    """Constrained MPC with preview, per axis (module docstring).

    Parameters
    ----------
    params : RigParams
        The rig the controller believes (camera period, limits, the model).
    weights : MPCWeights, optional

    Attributes
    ----------
    fallbacks : int
        Moves for which OSQP did not report ``solved`` (the clipped LQR law was used).
    solve_times : list of float
        Wall time of every QP solve, s (both axes; for the benchmark).
    last_plan : numpy.ndarray
        (horizon, 2) the planned axis-tilt commands of the last update, rad
        (row 0 is the one applied).

    Examples
    --------
    >>> import numpy as np
    >>> from ballplate import RigParams
    >>> from ballplate.control.estimate import Estimate
    >>> from ballplate.control.reference import Step
    >>> p = RigParams()
    >>> mpc = MPCController(p)
    >>> mpc.set_preview(Step((0.0, 0.0), (0.05, 0.0), smooth_time=1.0), t0=0.0)
    >>> z = np.zeros(2)
    >>> e = Estimate(t=0.0, position=z, velocity=z, std=z, tilt=z, measured=z,
    ...              model_position=z, model_velocity=z, fresh=True, status="tracking")
    >>> u = mpc.update(0.0, e, Step((0.0, 0.0), (0.05, 0.0), smooth_time=1.0)(0.0))
    >>> bool(0 < u[1] <= p.limits.tilt_rate_max * p.camera.period + 1e-12)  # beta first, rad
    True
    """

    name = "mpc"
    # minimum-jerk steps over 0.95 s: the reference itself is within 2 mm of a 70 mm
    # step at 0.76 s; 0.9 s gave overshoots of 2.0-2.3 % (seeds 0-2), over the 2 % target
    step_smooth_time = 0.95
    wants_preview = True

    def __init__(self, params: RigParams, weights: MPCWeights | None = None) -> None:
        self.params = params
        self.design = design_mpc(params, weights)
        self.lim = float(params.limits.tilt_command_max)
        self.rate = float(params.limits.tilt_rate_max * params.camera.period)
        self.mu = float(params.imperfections.rolling_resistance)
        # tilt-acceleration limit per frame: the plate's edge accelerates at most g / 2
        self.accel = float(0.5 * params.g / params.plate.half_width
                           * params.camera.period ** 2)
        self.fallbacks = 0
        self.solve_times: list[float] = []
        self._reference: Any = None
        self._t0 = 0.0
        self._solvers: list[Any] = []
        self.last_plan = np.zeros((self.design.horizon, 2))
        self._setup()
        self.reset()

    def _setup(self) -> None:
        import scipy.sparse as sp

        N = self.design.horizon
        diff = np.eye(N) - np.eye(N, k=-1)  # u_k - u_{k-1} (row 0: u_0 alone)
        diff2 = np.eye(N) - 2 * np.eye(N, k=-1) + np.eye(N, k=-2)  # u_k - 2 u_{k-1} + u_{k-2}
        self._Ac = np.vstack([np.eye(N), diff, diff2])
        self._P = sp.triu(sp.csc_matrix(self.design.H), format="csc")
        self._A = sp.csc_matrix(self._Ac)
        self._solvers = [self._new_solver() for _ in (0, 1)]

    def _new_solver(self) -> Any:
        import osqp

        N = self.design.horizon
        big = np.full(3 * N, 1.0)
        s = osqp.OSQP()
        s.setup(P=self._P, q=np.zeros(N), A=self._A, l=-big, u=big, verbose=False,
                warm_starting=True, polishing=False, eps_abs=1e-7, eps_rel=1e-7,
                max_iter=4000)
        return s

    def reset(self) -> None:
        """Clear the integrators, the last commands and the solvers' warm starts (ball lost,
        new run): the same inputs after a reset give the same outputs as a new controller."""
        self.z = [0.0, 0.0]
        self.u = [0.0, 0.0]
        self.u2 = [0.0, 0.0]  # the command before the last, for the acceleration limit
        if self._solvers:
            self._solvers = [self._new_solver() for _ in (0, 1)]

    def set_preview(self, reference: Any, t0: float = 0.0) -> None:
        """Give the whole reference for preview: ``reference(t - t0)`` at rig time ``t``, s.

        The loop calls it before every :meth:`update` for controllers with
        ``wants_preview``; without it the reference of ``update`` is held over
        the horizon (no preview).
        """
        self._reference, self._t0 = reference, float(t0)

    def _preview(self, t: float, reference: RefPoint) -> tuple[np.ndarray, np.ndarray,
                                                                np.ndarray]:
        """Reference position, velocity, acceleration at t, t+dt, ..., t+N dt (N+1, 2)."""
        N, dt = self.design.horizon, self.design.dt
        if self._reference is None:
            pts = [reference] * (N + 1)
        else:
            pts = [reference] + [self._reference(t - self._t0 + k * dt) for k in range(1, N + 1)]
        pos = np.array([np.asarray(r.position, float) for r in pts])
        vel = np.array([np.asarray(r.velocity, float) for r in pts])
        acc = np.array([np.asarray(r.acceleration, float) for r in pts])
        return pos, vel, acc

    def update(self, t: float, estimate: Estimate, reference: RefPoint) -> np.ndarray:
        """Plate-angle reference (alpha, beta), rad, for the estimate at command time ``t``."""
        import time

        d = self.design
        N = d.horizon
        A3, B3 = d.A[:3, :3], d.B[:3, 0]
        pos, vel, acc = self._preview(t, reference)
        uff = acc / d.k  # (N+1, 2), rad: the model's feedforward (eq. 4)
        speed = np.sqrt(np.sum(vel ** 2, axis=1, keepdims=True) + FRICTION_V0 ** 2)
        fric = self.mu * vel / speed  # (N+1, 2), rad: against the rolling resistance
        th = tilt_to_axis(estimate.tilt)
        sp_ = estimate.model_position if estimate.model_position is not None else (
            estimate.position)
        sv = estimate.model_velocity if estimate.model_velocity is not None else (
            estimate.velocity)
        out = [0.0, 0.0]
        dt = d.dt
        for i in (0, 1):
            th_r = uff[:, i] + fric[:, i]  # the tilt the reference needs, friction included
            xr = np.stack([pos[:, i] + d.c * th_r, vel[:, i], th_r], axis=1)
            # the friction's effect over one step: a constant deceleration k f
            Ew = np.stack([-0.5 * d.k * fric[:-1, i] * dt * dt, -d.k * fric[:-1, i] * dt,
                           np.zeros(N)], axis=1)
            D = np.zeros((N, 4))
            D[:, :3] = xr[1:] - (xr[:-1] @ A3.T + np.outer(th_r[:-1], B3) + Ew)
            ep = float(sp_[i] - xr[0, 0])
            dx0 = np.array([ep, float(sv[i] - xr[0, 1]), float(th[i] - xr[0, 2]), self.z[i]])
            q = d.G0 @ dx0 - d.GL @ D.ravel()
            f = th_r[:N]  # the command is f + du
            lo = np.concatenate([-self.lim - f, np.full(N, -self.rate), np.full(N, -self.accel)])
            hi = np.concatenate([self.lim - f, np.full(N, self.rate), np.full(N, self.accel)])
            ft = np.concatenate([[self.u2[i], self.u[i]], f])  # the offsets, with u_-2, u_-1
            shift = np.diff(ft)[1:]  # f_k - f_{k-1}, f_-1 = u_-1
            shift2 = ft[2:] - 2 * ft[1:-1] + ft[:-2]
            lo[N:2 * N] -= shift
            hi[N:2 * N] -= shift
            lo[2 * N:] -= shift2
            hi[2 * N:] -= shift2
            s = self._solvers[i]
            s.update(q=q, l=lo, u=hi)
            t_start = time.perf_counter()
            res = s.solve(raise_error=False)
            self.solve_times.append(time.perf_counter() - t_start)
            if res.info.status == "solved":
                u = float(f[0] + res.x[0])
                self.last_plan[:, i] = f + res.x
            else:  # the LQR law (the unconstrained MPC without preview)
                self.fallbacks += 1
                u = float(f[0] - d.K @ dx0)
                self.last_plan[:, i] = u
            coast = 2 * self.u[i] - self.u2[i]  # the move at an unchanged rate
            u = min(max(u, coast - self.accel), coast + self.accel)
            u = min(max(u, self.u[i] - self.rate), self.u[i] + self.rate)
            u = min(max(u, -self.lim), self.lim)
            held = (abs(u) >= self.lim - 1e-9 or abs(u - self.u[i]) >= self.rate - 1e-9
                    or abs(u - coast) >= self.accel - 1e-9)
            if not held:  # conditional integration: frozen while a limit holds the move
                self.z[i] += d.dt * ep
            self.u2[i] = self.u[i]
            self.u[i] = u
            out[i] = u
        return axis_to_tilt(out[0], out[1])


__all__ = ["MPCController", "MPCDesign", "MPCWeights", "design_mpc"]

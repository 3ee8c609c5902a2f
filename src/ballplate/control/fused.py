"""One compiled call a frame for the estimator's update and prediction and the controller's law.

The loop's general path makes three compiled calls a frame, each behind its Python
wrapper: :meth:`BallEstimator.update <ballplate.control.estimate.BallEstimator.update>`
(:func:`~ballplate.control.estimate._update_nb`), :meth:`~ballplate.control.estimate.
BallEstimator.estimate` (:func:`~ballplate.control.estimate._predict_nb`) and the
controller's ``update`` (for the LQR :func:`~ballplate.control.lqr._lqr_step_nb`).
:func:`_frame_nb` calls the same three kernels, in that order, in one call on the
arrays the estimator and the controller own, so the run is the same bit for bit
(``tests/control/test_fused.py`` compares it with the general path).

The compiled interface (a protocol of two optional methods; a part without it, or with
it returning None, runs the general path):

* the estimator's ``fused_filter()``: ``(tt, ua, offsets, x, P, xb, score, kc, t_meas,
  t_last_accept, initialised, sel, t_stamp)``, the arguments of ``_update_nb`` it owns
  (:meth:`BallEstimator.fused_filter <ballplate.control.estimate.BallEstimator.fused_filter>`),
  and ``kernel_updated(code, t_cap, nis, sel, t_stamp, z)``, its bookkeeping after that
  kernel;
* the controller's ``fused_law()``: ``(K, st, dt, k, c, lim, rate, band, rest, dwell)``,
  the arguments of ``_lqr_step_nb`` before the estimate and the reference, ``st`` stepped
  in place and zeroed in place for a reset
  (:meth:`LQRController.fused_law <ballplate.control.lqr.LQRController.fused_law>`).

What the kernel leaves to Python, where the general methods then finish the frame:
a measurement that (re)initialises the filter or is gated out (``_update_nb``'s codes 2
and 1: the Python update, the restart on a straight path), a filter not initialised yet
(no prediction), and a ball lost (no law: the loop levels the plate).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from ballplate.control.estimate import Estimate, _predict_nb, _update_nb
from ballplate.control.lqr import _lqr_step_nb

_STATUS = (None, "tracking", "coasting", "lost")  # _frame_nb's status codes (0: none)


@numba.njit(cache=True)
def _frame_nb(tt, ua, off, x, P, xb, score, kc, t_meas, t_last, initialised, sel, t_bank,
              t_stamp, zx, zy, has_z, t_now, out, K, st, dt, k, c, lim, rate, band, rest,
              dwell, reset, rp, rv, ra):  # pragma: no cover - compiled
    """The estimator's update (``has_z``: the position ``zx, zy`` stamped ``t_stamp``),
    its prediction to ``t_now`` into ``out`` (``_predict_nb``'s 12 values) and, while
    tracking or coasting, the law's step on it towards the reference's position, velocity
    and acceleration ``rp, rv, ra`` (pairs; its state ``st`` zeroed first when
    ``reset``), all in place.

    Returns ``(code, t_cap, nis, sel, status, u_x, u_y)``: ``code`` ``_update_nb``'s (3:
    no measurement); ``status`` 0 when nothing was predicted (code 1 or 2, or the filter
    not initialised), else 1 tracking, 2 coasting, 3 lost; ``u_x, u_y`` the law's axis
    tilts, rad (NaN when it did not run).
    """
    code = 3
    t_cap = math.nan
    nis = math.nan
    fresh = False
    if has_z:
        code, t_cap, nis, new = _update_nb(tt, ua, off, x, P, xb, score, kc, t_stamp, zx, zy,
                                           t_meas, t_last, initialised, sel, t_bank)
        if code != 0:
            return code, t_cap, nis, new, 0, math.nan, math.nan
        # BallEstimator.kernel_updated's times: accepted at t_cap, the filter at the
        # capture time of the hypothesis in use
        t_last = t_cap
        t_meas = t_cap if new == sel else t_stamp - off[new]
        sel = new
        fresh = True
    if not initialised:
        return code, t_cap, nis, sel, 0, math.nan, math.nan
    _predict_nb(tt, ua, x, P, kc, t_now, t_meas, out)
    if fresh:  # BallEstimator.status_at
        status = 1
    elif t_now - t_last <= kc[5]:
        status = 2
    else:
        return code, t_cap, nis, sel, 3, math.nan, math.nan
    if reset:
        for j in range(st.shape[0]):
            st[j] = 0.0
    ux, uy = _lqr_step_nb(K, st, dt, k, c, lim, rate, band, rest, dwell, out[8:10], out[10:12],
                          out[6:8], rp, rv, ra)
    return code, t_cap, nis, sel, status, ux, uy


class FusedFrame:
    """An estimator and a controller run as one compiled call a frame (:func:`_frame_nb`).

    Build it with :meth:`offer`, which gives None unless both parts offer the compiled
    interface (module docstring).  :meth:`frame` is the estimator's ``update`` and
    ``estimate`` and the controller's ``update`` (after its ``reset`` when asked), with
    the same results, bit for bit, as those calls.

    Examples
    --------
    >>> import numpy as np
    >>> from ballplate import RigParams, make_controller
    >>> from ballplate.control.estimate import BallEstimator
    >>> from ballplate.control.reference import Step
    >>> p = RigParams()
    >>> est, ctl = BallEstimator(p), make_controller("lqr", p)
    >>> fused = FusedFrame.offer(est, ctl)
    >>> est.record_tilt(0.03, np.zeros(2))   # encoder tilt at delivery, rad
    >>> ref = Step((0.0, 0.0), (0.0, 0.0))(0.03)
    >>> fused.frame(0.0, np.array([0.05, 0.0]), 0.03, ref, reset=False)[1].status
    'tracking'
    >>> est.record_tilt(0.05, np.zeros(2))
    >>> accepted, e, cmd = fused.frame(0.02, np.array([0.05, 0.0]), 0.05, ref, reset=False)
    >>> accepted, e.status, cmd.shape   # the LQR's plate angles (alpha, beta), rad
    (True, 'tracking', (2,))
    >>> FusedFrame.offer(est, make_controller("pid", p)) is None   # no compiled law
    True
    """

    def __init__(self, estimator, controller) -> None:
        self.estimator = estimator
        self.controller = controller

    @classmethod
    def offer(cls, estimator, controller) -> FusedFrame | None:
        """A fused frame for the pair, or None when either lacks the compiled interface.

        The interface stands for the methods of the class that defines it: a subclass that
        overrides ``update``, ``estimate`` (or ``kernel_updated``) of the estimator, or
        ``update``, ``reset`` of the controller, without defining the interface anew is
        run on the general path (its methods called)."""
        if not (_offers(estimator, "fused_filter", ("kernel_updated", "update", "estimate"))
                and _offers(controller, "fused_law", ("update", "reset"))):
            return None
        return cls(estimator, controller)

    def frame(self, t_capture: float, position, t_now: float, reference, reset: bool
              ) -> tuple[bool, Estimate, np.ndarray | None]:
        """One frame: ``estimator.update(t_capture, position)``, ``estimator.estimate(t_now)``
        and, while tracking or coasting, ``controller.update(t_now, e, reference)`` (after
        ``controller.reset()`` when ``reset``).

        Returns ``(accepted, e, cmd)``: ``cmd`` the controller's plate angles (alpha, beta),
        rad, or None when the law was not run (the ball lost or not yet found; or the
        frame left to the general methods: then the caller runs the controller, resets
        included, as without this object).
        """
        est = self.estimator
        f = est.fused_filter()
        law = self.controller.fused_law()
        if f is None or law is None:
            accepted = est.update(t_capture, position)
            return accepted, est.estimate(t_now), None
        est.fresh = False  # update's checks before its kernel
        z = None
        zx = zy = math.nan
        has_z = False
        if position is not None:
            z = np.asarray(position, float)
            zx, zy = z.tolist()
            has_z = math.isfinite(zx) and math.isfinite(zy)
        rp, rv, ra = reference
        out = np.empty(12)
        t_stamp, t_now = float(t_capture), float(t_now)
        code, t_cap, nis, sel, status, ux, uy = _frame_nb(
            *f, t_stamp, zx, zy, has_z, t_now, out, *law, bool(reset), _arr(rp), _arr(rv),
            _arr(ra))
        accepted = False
        if code == 2:  # a (re)initialisation: the Python update (its kernel changed nothing)
            return est.update(t_capture, position), est.estimate(t_now), None
        if code != 3:
            accepted = est.kernel_updated(code, t_cap, nis, sel, t_stamp, z)
        if status == 0:
            return accepted, est.estimate(t_now), None
        # positional: t, position, velocity, std, tilt, measured, fresh, status and the
        # filter's own position and velocity
        e = Estimate(t_now, out[0:2], out[2:4], out[4:6], out[6:8], est.measured.copy(),
                     est.fresh, _STATUS[status], out[8:10], out[10:12])
        return accepted, e, None if status == 3 else np.array((-uy, ux))  # axis_to_tilt


_F64 = np.dtype(np.float64)


def _definer(obj, name: str):
    """The class of ``obj``'s method resolution order that defines ``name`` (None: none)."""
    for klass in type(obj).__mro__:
        if name in vars(klass):
            return klass
    return None


def _offers(obj, interface: str, methods: tuple[str, ...]) -> bool:
    """``obj`` has the method ``interface``, from the class that defines ``methods`` too."""
    owner = _definer(obj, interface)
    return (owner is not None and callable(getattr(obj, interface, None))
            and all(_definer(obj, m) is owner for m in methods))


def _arr(v) -> np.ndarray:
    """``v`` itself when it is a float64 array (what the references give), else its two
    values in one (one compiled signature for any sequence)."""
    if type(v) is np.ndarray and v.dtype == _F64:
        return v
    return np.array((float(v[0]), float(v[1])))


__all__ = ["FusedFrame"]

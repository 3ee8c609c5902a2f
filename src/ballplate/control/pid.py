"""Discrete PID in the parallel form of eq. 16 (the printed eq. 15 is garbled).

``G(s) = K_p (1 + 1/(T_i s) + T_d s)``, i.e. ``k_i = K_p / T_i``, ``k_d = K_p T_d``,
with three departures that every practical PID makes (Astrom & Hagglund, *Advanced
PID Control*, 2006, ch. 3): the derivative acts on the measurement (no kick on
setpoint steps) through a first-order filter ``k_d s / (1 + T_f s)``; the
proportional term acts on ``b r - y`` (setpoint weight ``b``); and back-calculation
anti-windup with output and rate limits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

from ballplate.errors import ControlError

if TYPE_CHECKING:  # pragma: no cover
    pass




# ---- discrete PID -------------------------------------------------------------


@dataclass(frozen=True)
class PIDGains:
    """Gains of the parallel PID (eq. 16): ``u = kp (b r - y) + ki int(e) - kd D_f(y)``.

    Attributes
    ----------
    kp : float
        Proportional gain K_p (output units per input unit).
    ki : float
        Integral gain K_p / T_i (per s).
    kd : float
        Derivative gain K_p T_d (s).
    tf : float
        Derivative filter time constant T_f, s: ``kd s / (1 + tf s)``.
    b : float
        Setpoint weight on the proportional term (1 = eq. 16 as printed).

    Examples
    --------
    >>> g = PIDGains.from_paper(Kp=2.0, Ti=4.0, Td=0.5)   # eq. 16: K_p, T_i in s, T_d in s
    >>> g.ki, g.kd   # K_p / T_i, 1/s; K_p T_d, s
    (0.5, 1.0)
    >>> PIDGains.from_paper(Kp=2.0, Ti=float("inf"), Td=0.0).ki   # T_i = inf: no integral
    0.0
    """

    kp: float
    ki: float = 0.0
    kd: float = 0.0
    tf: float = 0.0
    b: float = 1.0

    @classmethod
    def from_paper(cls, Kp: float, Ti: float, Td: float, tf: float = 0.0) -> PIDGains:
        """From eq. 16's K_p, T_i (s), T_d (s): ki = Kp / Ti, kd = Kp Td."""
        return cls(kp=Kp, ki=Kp / Ti if math.isfinite(Ti) and Ti > 0 else 0.0, kd=Kp * Td, tf=tf)


class PID:
    """Discrete PID, one channel, scalar floats (fast in a Python loop).

    Backward-Euler discretisation (Astrom & Hagglund 2006, sec. 3.6)::

        P = kp (b r - y)
        D = tf/(tf+dt) D - kd/(tf+dt) (y - y_prev)     # filtered, on measurement
        v = P + I + D + u_ff
        u = clip(v) to [u_min, u_max] and to +-rate_max*dt around the last u
        I += ki dt (r - y) + dt/tt (u - v)            # back-calculation

    With ``antiwindup="conditional"`` the integrator instead freezes while the
    output saturates in the direction the error pushes.  The first sample after
    :meth:`reset` starts bumplessly: the integrator is set as if the setpoint
    had been at the measurement (so ``b < 1`` gives no jump away from the origin).

    Parameters
    ----------
    gains : PIDGains
    dt : float
        Sample period, s.
    u_min, u_max : float
        Output limits (output units).
    rate_max : float
        Output rate limit, output units per s (inf: none).
    tt : float or None
        Back-calculation tracking time constant, s; default ``sqrt(Ti Td)``
        (or ``Ti`` without derivative), the rule of Astrom & Hagglund.
    antiwindup : {"back_calculation", "conditional"}

    Examples
    --------
    A PI at 100 Hz on a constant error of 1: the proportional part at once, then
    ``ki dt e`` more each sample:

    >>> pi = PID(PIDGains(kp=2.0, ki=10.0), dt=0.01)   # dt in s
    >>> [round(pi.update(r=1.0, y=0.0), 3) for _ in range(4)]
    [2.0, 2.1, 2.2, 2.3]

    With an output limit the output stays at it:

    >>> limited = PID(PIDGains(kp=2.0, ki=10.0), dt=0.01, u_max=2.15)
    >>> [round(limited.update(1.0, 0.0), 3) for _ in range(4)]
    [2.0, 2.1, 2.15, 2.15]
    """

    def __init__(
        self,
        gains: PIDGains,
        dt: float,
        u_min: float = -math.inf,
        u_max: float = math.inf,
        rate_max: float = math.inf,
        tt: float | None = None,
        antiwindup: str = "back_calculation",
    ) -> None:
        if dt <= 0:
            raise ControlError(f"PID: dt must be positive, got {dt}")
        if antiwindup not in ("back_calculation", "conditional"):
            raise ControlError(f"PID: antiwindup must be back_calculation or conditional, "
                               f"got {antiwindup!r}")
        if u_min >= u_max:
            raise ControlError(f"PID: u_min {u_min} must be below u_max {u_max}")
        self.dt = float(dt)
        self.u_min = float(u_min)
        self.u_max = float(u_max)
        self.rate_max = float(rate_max)
        self.antiwindup = antiwindup
        self._tt_user = tt
        self.gains = gains
        self._set_derived()
        self.reset()

    def _set_derived(self) -> None:
        g = self.gains
        if self._tt_user is not None:
            self.tt = float(self._tt_user)
        elif g.ki > 0 and g.kd > 0 and g.kp > 0:
            self.tt = math.sqrt((g.kp / g.ki) * (g.kd / g.kp))
        elif g.ki > 0 and g.kp > 0:
            self.tt = g.kp / g.ki
        else:
            self.tt = math.inf

    def reset(self, u: float = 0.0, y: float | None = None) -> None:
        """Clear the integrator and filter; the next output continues bumplessly from ``u``.

        ``y`` is the previous measurement, if known (for the derivative's first difference).
        """
        self.integral = 0.0
        self.dterm = 0.0
        self.u = float(u)
        self._y_prev = y
        self._r_prev = None
        self._fresh = True

    def set_gains(self, gains: PIDGains) -> None:
        """Change gains without a bump: the integrator absorbs the jump (Astrom & Hagglund 3.5)."""
        if self._y_prev is not None and self._r_prev is not None:
            r, y, old_g = self._r_prev, self._y_prev, self.gains
            new_d = self.dterm * (gains.kd / old_g.kd) if old_g.kd else 0.0
            before = old_g.kp * (old_g.b * r - y) + self.dterm
            after = gains.kp * (gains.b * r - y) + new_d
            self.integral += before - after
            self.dterm = new_d
        self.gains = gains
        self._set_derived()

    def update(self, r: float, y: float, u_ff: float = 0.0) -> float:
        """One sample: setpoint ``r``, measurement ``y``, feedforward ``u_ff``; returns u."""
        g = self.gains
        dt = self.dt
        if self._fresh:
            # bumpless start: as if the setpoint had been at the measurement, the output
            # continues from self.u (with b != 1, kp (b r - y) is not zero at r = y)
            if self._y_prev is None:
                self._y_prev = y
            self.integral = self.u - g.kp * (g.b - 1.0) * y
            self._fresh = False
        e = r - y
        p = g.kp * (g.b * r - y)
        if g.kd != 0.0:
            den = g.tf + dt
            self.dterm = (g.tf / den) * self.dterm - (g.kd / den) * (y - self._y_prev)
        v = p + self.integral + self.dterm + u_ff
        u = v
        if math.isfinite(self.rate_max):
            du = self.rate_max * dt
            u = min(max(u, self.u - du), self.u + du)
        u = min(max(u, self.u_min), self.u_max)
        if self.antiwindup == "back_calculation":
            self.integral += g.ki * dt * e
            if math.isfinite(self.tt):
                self.integral += (dt / self.tt) * (u - v)
        else:  # conditional integration: freeze while saturated and e pushes further
            if not ((u < v and e > 0) or (u > v and e < 0)):
                self.integral += g.ki * dt * e
        self.u = u
        self._y_prev = y
        self._r_prev = r
        return u



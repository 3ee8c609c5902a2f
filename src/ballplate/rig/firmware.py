"""The motor board's firmware, once: inner loop, reference limits, watchdog, level, motor mode.

:class:`Firmware` is what a motor board runs between its encoders and its motor
drivers.  It is pure logic with an explicit clock: :meth:`Firmware.tick` is
given the encoder reading and returns the motor voltages for the next inner
period (``1 / rates.inner_hz``); the host's messages arrive as method calls
between ticks (:meth:`~Firmware.hello`, :meth:`~Firmware.tilt`,
:meth:`~Firmware.motor`, :meth:`~Firmware.level`, :meth:`~Firmware.heartbeat`,
:meth:`~Firmware.bye`, :meth:`~Firmware.set_gains`).  It knows nothing of
serial ports or of the plant.  The same class runs in both simulated paths:

* inside :class:`ballplate.rig.simulated.SimulatedRig`, called directly;
* behind the emulator's pseudo-terminal, where
  :class:`ballplate.rig.emulator.BoardCore` turns protocol frames into these calls.

Both drive the plant through :class:`ballplate.rig.simulated.SimulatedBoard`,
so a run through either path is the same run (``tests/rig/test_firmware.py``).

Where the loop closes: crank space.  The board reads crank (gearbox output)
encoders and drives the motors, and the motor-to-crank dynamics are the
linear servo of ``ballplate.control.design.servo_model`` at every tilt; the
crank-to-tilt linkage is not: its slope ``d tilt / d theta`` is ``d / L``
(eq. 1) at level but 0.93 of it at 5 degrees of tilt, 0.64-0.72 at 10 and
0.35-0.57 at the 12 degree stop (exact linkage, ``linkage_slope``).  A PID on
the tilt would see its loop gain, and the bandwidth it was designed for, fall
by that much at large tilts; on the crank angle it keeps the design at every
tilt.  The protocol talks tilt, so the *reference path* stays in tilt: the
host's reference is clamped to ``tilt_max`` and slewed at ``tilt_rate_max``
in tilt (the limits the host declared hold exactly, not through a
linearisation), and the slewed tilt reference is converted to a crank
reference through the exact inverse linkage
(``ballplate.model.dynamics.crank_from_tilt``) at every tick where it moved.
Gains travel in plate-angle units (protocol GAINS, rig file
``[controller.inner]``) and are converted to the crank by the small-angle
ratio ``d / L`` of eq. 1 (``kp, ki, kd`` times ``d / L``; ``tf`` and ``b``
unchanged).  The reading the board reports is the encoder crank angle through
the exact linkage, without the level offset (the encoders cannot see it).

float32.  A microcontroller holds its reference, limits and gains in float32
and the serial protocol carries float32.  This firmware rounds what comes
in (reference, voltages, limits, gains) and what it reports (measured tilt,
reference) to float32 on *every* path, also when it is called directly, so
that the direct path and the serial path (where the host's float64 reference
is rounded on the wire) give the board identical inputs and the host
identical readings: the two paths agree bit for bit.  The arithmetic inside
is float64 (the same on both paths).

Watchdog.  After :meth:`~Firmware.hello` the board is armed: a host silent
for longer than ``watchdog`` s of board time (checked at every tick) trips
it; the board then levels the plate on its own authority (reference to zero
under the rate limit, motor mode left) and ignores TILT and MOTOR until the
next HELLO (latched).  :meth:`~Firmware.bye` disarms it.  Unarmed (never a
HELLO, as in the simulated rig) the watchdog never trips.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from ballplate.model.params import RigParams

_F32_MAX = float(np.finfo(np.float32).max)
_F32 = struct.Struct("f")  # packing a double as "f" rounds it to nearest, as a C cast does
_PACK, _UNPACK = _F32.pack, _F32.unpack


def f32(x: float) -> float:
    """``x`` rounded to the nearest float32, as a Python float (+-inf beyond its range).

    Within float32's range through ``struct`` (the C cast numpy's ``float32`` makes, a
    third of its time; ``tests/rig/test_firmware.py`` holds them equal), beyond it through
    numpy (``struct`` refuses what would round to infinity).

    >>> f32(0.1), f32(1e39), f32(-0.0)
    (0.10000000149011612, inf, -0.0)
    """
    if abs(x) > _F32_MAX:
        with np.errstate(over="ignore"):
            return float(np.float32(x))
    return _UNPACK(_PACK(x))[0]


@dataclass(frozen=True)
class BoardLimits:
    """What the board itself allows (before the host declares its limits).

    Attributes
    ----------
    tilt_max : float
        Mechanical tilt limit, rad.  Default ``params.limits.tilt_max``.
    tilt_rate_max : float
        Fastest reference slew the board allows, rad/s.  Default
        ``params.limits.tilt_rate_max``.
    watchdog_max : float
        Longest watchdog timeout the board accepts, s.  Assumption: 1 s.
    watchdog_default : float
        Watchdog timeout before a HELLO sets one, s.  Assumption: 0.5 s.
    """

    tilt_max: float
    tilt_rate_max: float
    watchdog_max: float = 1.0
    watchdog_default: float = 0.5

    @classmethod
    def from_params(cls, params: RigParams) -> BoardLimits:
        """The board limits for a rig."""
        return cls(params.limits.tilt_max, params.limits.tilt_rate_max)


class Firmware:
    """The board firmware: per-axis crank PID at ``rates.inner_hz``, clamp, slew, watchdog.

    Parameters
    ----------
    params : RigParams
        The rig: inner rate, linkage (eq. 1 and the exact geometry), motor
        voltage limit, encoder resolution.
    limits : BoardLimits, optional
        The board's own limits; default :meth:`BoardLimits.from_params`.
    design : ballplate.control.InnerDesign, optional
        Inner-loop gains on the plate angle (default
        ``ballplate.control.design_inner_pid(params)``); stored as float32.

    Attributes
    ----------
    armed : bool
        A HELLO was received and no BYE since (the watchdog watches).
    watchdog_tripped : bool
        The watchdog tripped and is latched until the next HELLO.
    watchdog_trips : int
        How many times it tripped.
    motor_mode : bool
        Open-loop motor voltages (MOTOR) replace the inner loop.
    limited : bool
        The last TILT was clamped to ``tilt_max``.
    tilt_max, tilt_rate_max, watchdog : float
        The limits in force (float32): the board's own, or after a HELLO the
        stricter of the board's and the host's; rad, rad/s, s.
    volts : tuple of float
        The motor voltages of the last tick (X motor, Y motor), V.

    Examples
    --------
    >>> from ballplate.model.params import RigParams
    >>> fw = Firmware(RigParams())
    >>> fw.tilt(0.5, -0.01)          # clamped to the board's 12 degree limit
    >>> [round(v, 4) for v in fw.target.tolist()], fw.limited
    ([0.2094, -0.01], True)
    >>> v = fw.tick((0.0, 0.0))      # one inner period: the reference slews 6 mrad
    >>> bool(fw.reference[0] == f32(3.0 * 0.002))
    True
    """

    def __init__(self, params: RigParams, limits: BoardLimits | None = None,
                 design: Any = None) -> None:
        from ballplate.control.design import design_inner_pid
        from ballplate.control.pid import PID

        self.params = params
        self.board_limits = limits or BoardLimits.from_params(params)
        self.inner_dt = params.inner_dt
        self._ratio = tuple(float(r) for r in params.linkage.ratio)
        self._vmax = float(params.motor.voltage_limit)
        self._res = float(params.encoder.resolution)
        design = design if design is not None else design_inner_pid(params)
        self._gains = tuple(_gains_f32(g) for g in design.gains)
        self.pids = [PID(self._crank_gains(g, r), self.inner_dt, -self._vmax, self._vmax)
                     for g, r in zip(self._gains, self._ratio, strict=True)]
        self.ticks = 0
        self.armed = False
        self.watchdog_tripped = False
        self.watchdog_trips = 0
        self.motor_mode = False
        self.limited = False
        self._mech_tilt = f32(self.board_limits.tilt_max)
        self._mech_rate = f32(self.board_limits.tilt_rate_max)
        self._set_limits(self._mech_tilt, self._mech_rate, f32(self.board_limits.watchdog_default))
        self._last_heard = 0
        self._target = [0.0, 0.0]
        self._ref = [0.0, 0.0]
        self._crank_ref = [0.0, 0.0]
        self._voltage = (0.0, 0.0)
        self.volts = (0.0, 0.0)
        self._reading = (0.0, 0.0)
        self._tilt_read: tuple[float, float] | None = None
        self._linkage: Any = None  # the compiled linkage and its arrays (_linkage_tilt)

    # ---- clock ----------------------------------------------------------------------
    @property
    def t(self) -> float:
        """Board clock: inner ticks done times the inner period, s."""
        return self.ticks * self.inner_dt

    # ---- the board's side: encoders in, volts out -----------------------------------
    def sense(self, crank: Any, tilt: Any = None) -> None:
        """Latest encoder reading between ticks (what STATE reports), crank angles, rad.

        ``tilt``: the plate tilt of that reading through this firmware's exact linkage
        (rad, float64), when the caller computed it already (the compiled board does,
        with :func:`ballplate.model.kernels.linkage_many` as :attr:`measured_tilt`);
        None: worked out when :attr:`measured_tilt` is asked.
        """
        reading = (float(crank[0]), float(crank[1]))
        if reading != self._reading:
            self._reading = reading
            self._tilt_read = None if tilt is None else (f32(tilt[0]), f32(tilt[1]))

    def tick(self, crank: Any) -> tuple[float, float]:
        """One inner period: encoder reading in, motor voltages (X, Y motor) out, V.

        Parameters
        ----------
        crank : pair of float
            Crank angles as the encoders read them at this tick, rad (whole
            counts times the resolution on a quantising encoder).

        Returns
        -------
        tuple of float
            Motor voltages to hold until the next tick, V, within
            ``+/- motor.voltage_limit``.
        """
        self.sense(crank)
        if (self.armed and not self.watchdog_tripped
                and self.ticks - self._last_heard > self._watchdog_ticks):
            # host silent: level on the board's own authority, latched until a HELLO
            self.watchdog_tripped = True
            self.watchdog_trips += 1
            self._closed_loop()
            self._target = [0.0, 0.0]
        if self.motor_mode:
            out = self._voltage
        else:
            r, tgt, step = self._ref, self._target, self._step
            moved = False
            for i in (0, 1):
                d = tgt[i] - r[i]
                if d != 0.0:
                    r[i] += min(max(d, -step), step)
                    moved = True
            if moved:
                self._update_crank_ref()
            c, cr = self._reading, self._crank_ref
            pa, pb = self.pids
            out = (pa.update(cr[0], c[0]), pb.update(cr[1], c[1]))
        self.ticks += 1
        self.volts = out
        return out

    # ---- the host's side: one method per message ------------------------------------
    def hello(self, tilt_max: float, tilt_rate_max: float,
              watchdog: float) -> tuple[float, float, float]:
        """HELLO: take the stricter limits, arm the watchdog, clear a trip, reference to zero.

        Parameters
        ----------
        tilt_max, tilt_rate_max, watchdog : float
            The host's limits: rad, rad/s, s (each > 0).

        Returns
        -------
        tuple of float
            The limits in force: ``(tilt_max, tilt_rate_max, watchdog)``.

        Raises
        ------
        ValueError
            A limit that is not a finite positive number (nothing changes).
        """
        vals = (f32(tilt_max), f32(tilt_rate_max), f32(watchdog))
        if not all(math.isfinite(v) and v > 0 for v in vals):
            raise ValueError("limits must be > 0")
        self._set_limits(min(vals[0], self._mech_tilt), min(vals[1], self._mech_rate),
                         min(vals[2], f32(self.board_limits.watchdog_max)))
        self.armed = True
        self.watchdog_tripped = False
        self._closed_loop()
        self._target = [0.0, 0.0]
        self._heard()
        return self.tilt_max, self.tilt_rate_max, self.watchdog

    def heartbeat(self) -> None:
        """HEARTBEAT (and any valid host frame): feed the watchdog."""
        self._heard()

    def tilt(self, alpha: float, beta: float) -> None:
        """TILT: new plate-angle reference, rad (float32), clamped to ``tilt_max``.

        Ignored while the watchdog is latched; leaves motor mode.

        Raises
        ------
        ValueError
            NaN or inf (after feeding the watchdog; nothing else changes).
        """
        self._heard()
        a, b = f32(alpha), f32(beta)
        if not (math.isfinite(a) and math.isfinite(b)):
            raise ValueError("NaN or inf")
        if self.watchdog_tripped:
            return  # latched: keep levelling until a new HELLO
        lim = self.tilt_max
        ta, tb = min(max(a, -lim), lim), min(max(b, -lim), lim)
        self._target = [ta, tb]
        self.limited = ta != a or tb != b
        if self.motor_mode:
            self._closed_loop()

    def motor(self, vx: float, vy: float) -> None:
        """MOTOR: open-loop voltages (X, Y motor), V (float32), clipped to the motor's limit.

        Ignored while the watchdog is latched.

        Raises
        ------
        ValueError
            NaN or inf.
        """
        self._heard()
        v = (f32(vx), f32(vy))
        if not (math.isfinite(v[0]) and math.isfinite(v[1])):
            raise ValueError("NaN or inf")
        if self.watchdog_tripped:
            return
        vmax = self._vmax
        self._voltage = (min(max(v[0], -vmax), vmax), min(max(v[1], -vmax), vmax))
        self.motor_mode = True

    def level(self) -> None:
        """LEVEL: reference to zero (reached under the rate limit); leaves motor mode."""
        self._heard()
        self._closed_loop()
        self._target = [0.0, 0.0]

    def bye(self) -> None:
        """BYE: level and disarm the watchdog (the host left on purpose)."""
        self.level()
        self.armed = False

    def set_gains(self, alpha: Any, beta: Any) -> None:
        """GAINS: new inner PID gains per axis on the plate angle, applied bumplessly.

        Parameters
        ----------
        alpha, beta : ballplate.control.PIDGains or protocol.AxisGains
            ``kp`` V/rad, ``ki`` V/(rad s), ``kd`` V s/rad, ``tf`` s, ``b`` (-),
            rounded to float32; on the crank they act times ``d / L`` (eq. 1).
            The integrators absorb the change (``PID.set_gains``), so the
            volts do not jump; also in motor mode or after a watchdog trip.

        Raises
        ------
        ValueError
            A value that is not finite and >= 0 (nothing changes).
        """
        self._heard()
        new = (_gains_f32(alpha), _gains_f32(beta))
        for g in new:
            if not all(math.isfinite(v) and v >= 0.0 for v in _values(g)):
                raise ValueError("gains must be finite and >= 0 (kp ki kd tf b)")
        self._gains = new
        for pid, g, r in zip(self.pids, new, self._ratio, strict=True):
            pid.set_gains(self._crank_gains(g, r))

    # ---- readings -------------------------------------------------------------------
    @property
    def gains(self) -> tuple[Any, Any]:
        """Inner gains in use per axis (alpha, beta), plate-angle units, float32 values."""
        return self._gains

    @property
    def target(self) -> np.ndarray:
        """The host's reference after the clamp (alpha, beta), rad."""
        return np.array(self._target)

    @property
    def reference(self) -> np.ndarray:
        """The slewed reference the inner loop follows (alpha, beta), rad, float32."""
        return np.array([f32(self._ref[0]), f32(self._ref[1])])

    @property
    def reading(self) -> tuple[float, float]:
        """Latest encoder reading (crank angles), rad."""
        return self._reading

    @property
    def counts(self) -> tuple[int, int]:
        """Latest encoder reading in counts (X motor, Y motor)."""
        r = self._res
        return round(self._reading[0] / r), round(self._reading[1] / r)

    @property
    def measured_tilt(self) -> np.ndarray:
        """Plate tilt the encoders see (alpha, beta), rad, float32: exact linkage, no offset."""
        if self._tilt_read is None:
            self._tilt_read = self._linkage_tilt()
        return np.array(self._tilt_read)

    # ---- internals ------------------------------------------------------------------
    def _heard(self) -> None:
        self._last_heard = self.ticks

    def _set_limits(self, tilt_max: float, tilt_rate_max: float, watchdog: float) -> None:
        self.tilt_max, self.tilt_rate_max, self.watchdog = tilt_max, tilt_rate_max, watchdog
        self._step = tilt_rate_max * self.inner_dt
        # silent for longer than `watchdog`: more than this many whole ticks
        self._watchdog_ticks = watchdog / self.inner_dt

    def _closed_loop(self) -> None:
        """Leave motor mode: the reference restarts at the measured tilt, the PIDs afresh."""
        if not self.motor_mode:
            return
        self.motor_mode = False
        from ballplate.model.dynamics import tilt_from_crank

        m = tilt_from_crank(self.params, np.array(self._reading))
        self._ref = [float(m[0]), float(m[1])]
        self._update_crank_ref()
        for pid in self.pids:
            pid.reset()

    def _update_crank_ref(self) -> None:
        from ballplate.model.dynamics import crank_from_tilt

        c = crank_from_tilt(self.params, np.array(self._ref))
        self._crank_ref = [float(c[0]), float(c[1])]

    def _linkage_tilt(self) -> tuple[float, float]:
        """``tilt_from_crank`` of the reading, float32: its compiled call, on arrays kept."""
        if self._linkage is None:
            from ballplate.model.kernels import geometry, linkage_many

            self._linkage = (linkage_many, geometry(self.params), np.empty((1, 2)),
                             np.empty((1, 2, 3)))
        many, geo, flat, out = self._linkage
        flat[0] = self._reading
        many(*geo, flat, out)
        a, b = out[0, :, 0].tolist()
        return f32(a), f32(b)

    @staticmethod
    def _crank_gains(g: Any, ratio: float) -> Any:
        """Plate-angle gains acting on the crank angle: kp, ki, kd times d/L (eq. 1)."""
        return replace(g, kp=g.kp * ratio, ki=g.ki * ratio, kd=g.kd * ratio)


def _values(g: Any) -> tuple[float, float, float, float, float]:
    return (g.kp, g.ki, g.kd, g.tf, g.b)


def _gains_f32(g: Any) -> Any:
    """A ``PIDGains`` with every field rounded to float32 (the board stores float32)."""
    from ballplate.control.pid import PIDGains

    return PIDGains(*(f32(v) for v in _values(g)))


__all__ = ["BoardLimits", "Firmware", "f32"]

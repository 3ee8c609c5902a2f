"""The simulated plant: ball + plate + crank linkages + geared DC motors.

Fixed-step classical RK4 at ``params.rates.physics_hz`` (1 kHz by default) of the
right-hand side :func:`ballplate.model.plant.plant_rhs`, in the numba-compiled
kernels of :mod:`ballplate.model.kernels` (``@njit(cache=True)``): one rollout runs
a few thousand times faster than real time; a batch steps its rollouts in blocks of
:data:`ballplate.model.kernels.LANES` through vectorised loops (the same steps to the
last bits, see :func:`ballplate.model.kernels.batch_steps`).  The inner loop reads
the exact linkage from a polynomial table
(:func:`ballplate.model.kernels.linkage_table`, 1e-12 accurate); the readings use the
exact linkage itself.

The plate does not feel the ball (the reaction is a few per cent, see
:func:`ballplate.model.dynamics.ball_reaction_ratio`), so each step first integrates
the two motor axes with RK4 and records the plate's tilt, rate and angular
acceleration at the four RK4 stages, then integrates the ball with RK4 on those
stage values.  This is exactly the RK4 step of the coupled system, and it lets
the prescribed-tilt mode (:func:`simulate_tilt`) share the ball integrator.

Discrete events are handled at step boundaries (their timing error is below one
1 ms step): gear backlash contact and separation (inelastic impact that
conserves angular momentum), the mechanical tilt stops (inelastic), the ball's
stick/slip (static friction) and the ball leaving the plate.

Ways to drive it: :class:`Plant` (motor voltages, step by step),
:func:`simulate_voltage` (a voltage function of time), :func:`simulate_tilt`
(a prescribed plate-angle trajectory, ball only) and :class:`BatchPlant`
(many rollouts stepped together).
"""
from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from ballplate.model import dynamics as dyn
from ballplate.model.kernels import (
    N_READ,
    P_BACKLASH,
    P_CHI0,
    P_CLO0,
    S_MODE,
    S_SPIN,
    S_STATUS,
    S_STUCK,
    S_TC,
    S_TM,
    S_VX,
    S_VY,
    S_WC,
    S_X,
    S_Y,
    STATE_LEN,
    STATUS_EDGE,
    STATUS_LIFTOFF,
    STATUS_OK,
    ball_params,
    ball_rollout,
    batch_steps,
    batch_steps_parallel,
    batch_work,
    linkage_table,
    packed_params,
    plant_record,
    plant_steps,
    readings,
    step_read,
)
from ballplate.results import RunResult

if TYPE_CHECKING:
    from ballplate.model.params import RigParams

_STATUS_TEXT = {STATUS_OK: "ok", STATUS_EDGE: "ball_left_plate", STATUS_LIFTOFF: "ball_left_plate"}
_STATUS_DETAIL = {
    STATUS_OK: "",
    STATUS_EDGE: "the ball's centre went past the plate's edge (plate.half_width)",
    STATUS_LIFTOFF: "the plate pulled away faster than gravity: the ball lifted off",
}


# ---- helpers -------------------------------------------------------------------------
def _vec2(value: Any, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.shape != (2,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be two finite numbers, got {value!r}")
    return arr


def _volts(voltage: Any) -> tuple[float, float]:
    """Two finite voltages as floats, V (a ValueError naming the value otherwise)."""
    try:
        v0, v1 = voltage.tolist() if type(voltage) is np.ndarray else voltage
        v0 = float(v0)
        v1 = float(v1)
    except (TypeError, ValueError):
        raise ValueError(f"voltage must be two finite numbers, got {voltage!r}") from None
    if not (math.isfinite(v0) and math.isfinite(v1)):
        raise ValueError(f"voltage must be two finite numbers, got {voltage!r}")
    return v0, v1


def _whole_steps(n_steps: Any) -> int:
    if isinstance(n_steps, bool) or not isinstance(n_steps, int | np.integer) or n_steps < 0:
        raise ValueError(
            f"n_steps must be a whole number of physics steps (int >= 0), got {n_steps!r}"
        )
    return int(n_steps)


def steps_for(params: RigParams, duration: float) -> int:
    """Number of physics steps in ``duration`` (s); raises unless it is a whole number.

    Raises
    ------
    ValueError
        When ``duration`` is negative or not a multiple of ``1 / rates.physics_hz``.
    """
    n = duration * params.rates.physics_hz
    if not math.isfinite(n) or n < 0 or abs(n - round(n)) > 1e-6:
        raise ValueError(
            f"duration {duration!r} s is not a whole number of physics steps "
            f"({params.physics_dt:g} s each, rates.physics_hz = {params.rates.physics_hz:g})"
        )
    return int(round(n))


def _initial_state(params: RigParams, p: np.ndarray, rng: np.random.Generator, ball_pos,
                   ball_vel, crank, spin: float) -> np.ndarray:
    s = np.zeros(STATE_LEN)
    s[S_X:S_Y + 1] = _vec2(ball_pos, "ball_pos")
    s[S_VX:S_VY + 1] = _vec2(ball_vel, "ball_vel")
    s[S_SPIN] = float(spin)
    c = _vec2(crank, "crank")
    lo = np.array([p[P_CLO0], p[P_CLO0 + 2]])
    hi = np.array([p[P_CHI0], p[P_CHI0 + 2]])
    if np.any(c < lo) or np.any(c > hi):
        raise ValueError(
            f"crank angles {c.tolist()} rad are past the tilt stops (limits.tilt_max = "
            f"{params.limits.tilt_max:g} rad -> crank {lo.tolist()}..{hi.tolist()} rad)"
        )
    s[S_TC:S_TC + 2] = c
    b = p[P_BACKLASH]
    if b > 0.0:
        # where in the play the gearbox sits at the start: unknown on a rig, drawn here
        s[S_TM:S_TM + 2] = c + rng.uniform(-0.5 * b, 0.5 * b, size=2)
        s[S_MODE:S_MODE + 2] = 0.0
    else:
        s[S_TM:S_TM + 2] = c
        s[S_MODE:S_MODE + 2] = 1.0
    if abs(s[S_X]) > params.plate.half_width or abs(s[S_Y]) > params.plate.half_width:
        s[S_STATUS] = STATUS_EDGE
    return s


def _tilt_of(params: RigParams, crank: np.ndarray) -> np.ndarray:
    return dyn.tilt_from_crank(params, crank) + np.asarray(params.imperfections.level_offset)


def _measured_of(params: RigParams, crank: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    res = params.encoder.resolution
    counts = np.rint(np.asarray(crank) / res).astype(np.int64)
    if params.imperfections.encoder_quantisation:
        return dyn.tilt_from_crank(params, counts * res), counts
    return dyn.tilt_from_crank(params, crank), counts


# ---- Plant --------------------------------------------------------------------------
class Plant:
    """One simulated rig, driven by motor voltages (docs/develop.md, "Plant").

    Parameters
    ----------
    params : RigParams
        The rig; ``params.ideal()`` for the ideal model.
    seed : int
        Seed of the plant's random generator: it draws where in the gear play
        each gearbox starts (backlash on).  Same seed, same run.
    ball_pos, ball_vel : (2,)
        Initial ball position (m) and velocity (m/s), plate frame.
    crank : (2,)
        Initial crank angles, rad (0 = level linkage; the encoders count from here).
    spin : float
        Initial ball spin about the plate normal, rad/s.

    Examples
    --------
    >>> from ballplate.model.params import RigParams
    >>> plant = Plant(RigParams().ideal(), ball_pos=(0.05, 0.0))
    >>> plant.advance((1.0, 0.0), 0.1)   # 1 V on the X motor for 0.1 s
    >>> plant.t, plant.status   # s
    (0.1, 'ok')
    >>> plant.tilt().round(4)   # (alpha, beta), rad: the X motor turns the plate about X
    array([0.0252, 0.    ])
    >>> plant.encoder_counts()   # the crank encoders, whole counts
    array([69,  0])
    """

    def __init__(self, params: RigParams, seed: int = 0, ball_pos=(0.0, 0.0),
                 ball_vel=(0.0, 0.0), crank=(0.0, 0.0), spin: float = 0.0) -> None:
        self.params = params
        self._p = packed_params(params)
        self._tab = linkage_table(params, self._p)
        self._dt = params.physics_dt
        self.reset(ball_pos, ball_vel, crank, seed=seed, spin=spin)

    def reset(self, ball_pos=(0.0, 0.0), ball_vel=(0.0, 0.0), crank=(0.0, 0.0),
              seed: int | None = None, spin: float = 0.0) -> None:
        """Start again at ``t = 0`` (the seed given, else the constructor's seed)."""
        if seed is not None:
            self.seed = int(seed)
        rng = np.random.default_rng(self.seed)
        self._s = _initial_state(self.params, self._p, rng, ball_pos, ball_vel, crank, spin)
        self._steps = 0
        # the kernel writes the readings here: step_read's (N_READ,) output, whose tail is
        # the readings() block the getters below use
        self._out = np.zeros(N_READ)
        self._read = self._out[4:]
        self._read_at = -1

    def _readout(self) -> np.ndarray:
        if self._read_at != self._steps:
            readings(self._p, self._s, self._read)
            self._read_at = self._steps
        return self._read

    # -- stepping
    def step(self, voltage, n_steps: int = 1) -> None:
        """Advance ``n_steps`` physics steps holding the motor voltages (zero-order hold).

        Parameters
        ----------
        voltage : (2,)
            Motor voltages (X motor, Y motor), V; saturated at ``motor.voltage_limit``.
        n_steps : int
            Whole physics steps (``1 / rates.physics_hz`` s each).  After the ball
            has left the plate (:attr:`status` ``"ball_left_plate"``) the plate and
            the motors keep integrating (so a controller can still level the
            plate); the ball's readings stay where it left, finite.
        """
        v0, v1 = _volts(voltage)
        n = n_steps if type(n_steps) is int and n_steps >= 0 else _whole_steps(n_steps)
        if n == 0:
            return
        self._steps += plant_steps(self._p, self._tab, self._s, v0, v1, n, self._dt)

    def step_read(self, voltage, n_steps: int = 1) -> np.ndarray:
        """:meth:`step`, then every reading a controller needs, in one compiled call.

        The fast way to read a rollout every physics step (no per-reading copies).

        Returns
        -------
        numpy.ndarray, (12,)
            Ball x, y (m), vx, vy (m/s); true tilt alpha, beta (rad), tilt rate (rad/s),
            encoder tilt (rad), encoder counts (whole numbers, as floats): the values of
            :meth:`ball_position`, :meth:`ball_velocity`, :meth:`tilt`, :meth:`tilt_rate`,
            :meth:`measured_tilt`, :meth:`encoder_counts`.  The plant's own array,
            overwritten by the next call: copy what you keep.

        Examples
        --------
        >>> from ballplate.model.params import RigParams
        >>> plant = Plant(RigParams().ideal(), ball_pos=(0.05, 0.0))
        >>> out = plant.step_read((1.0, 0.0), 100)   # 0.1 s at 1 V on the X motor
        >>> out[:2].tolist(), out[4:6].round(4).tolist()   # ball (m), tilt (rad)
        ([0.05, 0.0], [0.0252, 0.0])
        >>> bool((out[4:6] == plant.tilt()).all())
        True
        """
        v0, v1 = _volts(voltage)
        n = n_steps if type(n_steps) is int and n_steps >= 0 else _whole_steps(n_steps)
        step_read(self._p, self._tab, self._s, v0, v1, n, self._dt, self._out)
        self._steps += n
        self._read_at = self._steps
        return self._out

    def advance(self, voltage, duration: float) -> None:
        """Advance ``duration`` s (a whole number of physics steps, checked)."""
        self.step(voltage, steps_for(self.params, duration))

    def push(self, dv) -> None:
        """Add ``dv`` (2,) m/s to the ball's velocity now: an impulse ``m * dv`` on the ball
        (a finger's flick; fault injection).  Static friction lets go of it.

        >>> from ballplate.model.params import RigParams
        >>> plant = Plant(RigParams().ideal())
        >>> plant.push((0.2, 0.0))
        >>> plant.ball_velocity()   # m/s
        array([0.2, 0. ])
        """
        d = _vec2(dv, "dv")
        if self._s[S_STATUS] == 0.0:
            self._s[S_VX:S_VY + 1] += d
            self._s[S_STUCK] = 0.0

    # -- readings
    @property
    def t(self) -> float:
        """Simulated time, s."""
        return self._steps * self._dt

    @property
    def status(self) -> str:
        """``"ok"`` or ``"ball_left_plate"`` (for good: the ball is gone, its readings
        stay at the exit point; the plate and motors go on, see :meth:`step`)."""
        return _STATUS_TEXT[int(self._s[S_STATUS])]

    @property
    def status_detail(self) -> str:
        """Why the ball left the plate, in words (empty while ``"ok"``)."""
        return _STATUS_DETAIL[int(self._s[S_STATUS])]

    @property
    def state(self) -> np.ndarray:
        """Copy of the state vector (layout ``S_*`` of :mod:`ballplate.model.kernels`: the
        continuous states :data:`ballplate.model.plant.STATE_NAMES`, then the modes)."""
        return self._s.copy()

    def ball_position(self) -> np.ndarray:
        """Ball position (x, y), plate frame, m."""
        return self._s[S_X:S_Y + 1].copy()

    def ball_velocity(self) -> np.ndarray:
        """Ball velocity relative to the plate, plate frame, m/s."""
        return self._s[S_VX:S_VY + 1].copy()

    def ball_spin(self) -> float:
        """Ball spin about the plate normal relative to the plate, rad/s."""
        return float(self._s[S_SPIN])

    def crank_angle(self) -> np.ndarray:
        """True crank (encoder shaft) angles, rad."""
        return self._s[S_TC:S_TC + 2].copy()

    def crank_rate(self) -> np.ndarray:
        """Crank rates, rad/s."""
        return self._s[S_WC:S_WC + 2].copy()

    def motor_angle(self) -> np.ndarray:
        """Gearbox output angle on the motor side of the backlash, rad."""
        return self._s[S_TM:S_TM + 2].copy()

    def tilt(self) -> np.ndarray:
        """True plate tilt (alpha, beta), rad: exact linkage + level offset."""
        return self._readout()[0:2].copy()

    def tilt_rate(self) -> np.ndarray:
        """(alpha_dot, beta_dot), rad/s."""
        return self._readout()[2:4].copy()

    def encoder_counts(self) -> np.ndarray:
        """Encoder counts (int64, (2,)) of the crank shafts, zero at the start crank angle 0."""
        return self._readout()[6:8].astype(np.int64)

    def measured_tilt(self) -> np.ndarray:
        """Tilt (alpha, beta) the encoders see, rad: whole counts (if quantisation is on)
        through the exact linkage, without the level offset (the encoders cannot see it)."""
        return self._readout()[4:6].copy()

    def ball_center_world(self) -> np.ndarray:
        """Ball centre in world coordinates (docs/develop.md), (3,), m (once the ball has
        left the plate: where its exit point is on the plate now)."""
        return dyn.ball_center_world(self.params, self.ball_position(), self.tilt())


# ---- BatchPlant ----------------------------------------------------------------------
class BatchPlant:
    """``n`` independent rollouts of the same rig stepped together (vectorised numba loops).

    Each rollout takes the steps :class:`Plant` takes, to the last bits: the batch's
    loops do the same arithmetic in another order of fused multiply-adds (a few 1e-16
    per step; ``tests/model/test_plant.py`` holds the batch to 1e-12 of the single
    plant through backlash, stops, static friction and the ball leaving the plate).

    Parameters
    ----------
    params : RigParams
    n : int
        Number of rollouts.
    seed : int
        Seed of the batch's generator (initial gear-play positions).
    ball_pos, ball_vel : (2,) or (n, 2)
        Initial ball positions and velocities, m and m/s.
    crank : (2,) or (n, 2)
        Initial crank angles, rad.
    parallel : bool
        Share the rollouts among numba's threads (``NUMBA_NUM_THREADS``, default one per
        core); the same result bit for bit as one thread (each block of rollouts is
        stepped by the same code).  Default False: one core.

    Examples
    --------
    >>> import numpy as np
    >>> from ballplate.model.params import RigParams
    >>> p = RigParams().ideal()
    >>> batch = BatchPlant(p, 3, ball_pos=[(0.0, 0.0), (0.05, 0.0), (0.0, 0.05)])
    >>> batch.step((1.0, 0.0), 100)   # 100 physics steps (0.1 s) at 1 V on each X motor
    >>> batch.t, batch.status   # s
    (array([0.1, 0.1, 0.1]), ['ok', 'ok', 'ok'])
    >>> batch.ball_position().shape   # (n, 2), m
    (3, 2)
    >>> one = Plant(p, ball_pos=(0.05, 0.0))
    >>> one.advance((1.0, 0.0), 0.1)
    >>> np.allclose(batch.ball_position()[1], one.ball_position())   # the same as one rollout
    True
    """

    def __init__(self, params: RigParams, n: int, seed: int = 0, ball_pos=(0.0, 0.0),
                 ball_vel=(0.0, 0.0), crank=(0.0, 0.0), parallel: bool = False) -> None:
        if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 1:
            raise ValueError(f"n must be a positive whole number of rollouts, got {n!r}")
        self.params = params
        self.n = int(n)
        self._p = packed_params(params)
        self._tab = linkage_table(params, self._p)
        self._dt = params.physics_dt
        rng = np.random.default_rng(seed)
        bp = np.broadcast_to(np.asarray(ball_pos, float), (self.n, 2))
        bv = np.broadcast_to(np.asarray(ball_vel, float), (self.n, 2))
        cr = np.broadcast_to(np.asarray(crank, float), (self.n, 2))
        self._s = np.stack([_initial_state(params, self._p, rng, bp[i], bv[i], cr[i], 0.0)
                            for i in range(self.n)])
        self._steps = 0
        self._kernel = batch_steps_parallel if parallel else batch_steps
        self._work = batch_work(self.n)

    def step(self, voltage, n_steps: int = 1) -> None:
        """Advance every rollout ``n_steps`` physics steps at voltages (2,) or (n, 2), V."""
        v = np.ascontiguousarray(np.broadcast_to(np.asarray(voltage, float), (self.n, 2)))
        if not np.all(np.isfinite(v)):
            raise ValueError("voltage must be finite")
        n = _whole_steps(n_steps)
        self._kernel(self._p, self._tab, self._s, v, n, self._dt, self._work)
        self._steps += n

    @property
    def t(self) -> np.ndarray:
        """Simulated time of each rollout, s, (n,) (all equal: a rollout whose ball has
        left the plate keeps stepping its plate and motors, as :class:`Plant` does)."""
        return np.full(self.n, self._steps * self._dt)

    @property
    def status(self) -> list[str]:
        """Status per rollout."""
        return [_STATUS_TEXT[int(c)] for c in self._s[:, S_STATUS]]

    @property
    def state(self) -> np.ndarray:
        """Copy of the states, (n, STATE_LEN)."""
        return self._s.copy()

    def ball_position(self) -> np.ndarray:
        """(n, 2) ball positions, m."""
        return self._s[:, S_X:S_Y + 1].copy()

    def ball_velocity(self) -> np.ndarray:
        """(n, 2) ball velocities, m/s."""
        return self._s[:, S_VX:S_VY + 1].copy()

    def crank_angle(self) -> np.ndarray:
        """(n, 2) crank angles, rad."""
        return self._s[:, S_TC:S_TC + 2].copy()

    def tilt(self) -> np.ndarray:
        """(n, 2) true tilts, rad."""
        return _tilt_of(self.params, self._s[:, S_TC:S_TC + 2])

    def tilt_rate(self) -> np.ndarray:
        """(n, 2) tilt rates, rad/s."""
        return dyn.linkage_slope(self.params, self._s[:, S_TC:S_TC + 2]) * self._s[:, S_WC:S_WC + 2]

    def measured_tilt(self) -> np.ndarray:
        """(n, 2) encoder tilts, rad."""
        return _measured_of(self.params, self._s[:, S_TC:S_TC + 2])[0]


# ---- results ---------------------------------------------------------------------------
def _result_from_states(params: RigParams, rec: np.ndarray, dt: float, status: int,
                        volts: np.ndarray | None) -> RunResult:
    n = rec.shape[0]
    t = np.arange(n) * dt
    crank = rec[:, S_TC:S_TC + 2]
    tilt = _tilt_of(params, crank)
    slope = dyn.linkage_slope(params, crank)
    rate = slope * rec[:, S_WC:S_WC + 2]
    meas = _measured_of(params, crank)[0]
    sig = {
        "x": rec[:, S_X], "y": rec[:, S_Y], "vx": rec[:, S_VX], "vy": rec[:, S_VY],
        "spin": rec[:, S_SPIN], "alpha": tilt[:, 0], "beta": tilt[:, 1],
        "alpha_rate": rate[:, 0], "beta_rate": rate[:, 1],
        "crank0": crank[:, 0], "crank1": crank[:, 1],
        "motor0": rec[:, S_TM], "motor1": rec[:, S_TM + 1],
        "measured_alpha": meas[:, 0], "measured_beta": meas[:, 1],
    }
    if volts is not None:
        v = np.vstack([volts, volts[-1:]])[:n] if len(volts) else np.zeros((n, 2))
        sig["voltage0"] = v[:, 0]
        sig["voltage1"] = v[:, 1]
    sig = {"t": t, **{k: np.array(a) for k, a in sig.items()}}
    return RunResult("plant", sig, status=_STATUS_TEXT[status], message=_STATUS_DETAIL[status],
                     meta={"params": params})


def simulate_voltage(params: RigParams, voltage_fn: Callable[[float], Any], duration: float,
                     ball_pos=(0.0, 0.0), ball_vel=(0.0, 0.0), crank=(0.0, 0.0),
                     seed: int = 0) -> RunResult:
    """Open-loop run driven by motor voltages ``voltage_fn(t) -> (2,)`` V.

    ``voltage_fn`` is sampled at the start of every physics step and held
    (zero-order hold).  ``duration`` must be a whole number of physics steps.

    Returns
    -------
    RunResult
        Kind ``"plant"``: signals at every physics step from ``t = 0``
        (``ballplate.results.PLANT_COLUMNS``), including ``voltage0/1`` (the
        commanded, unsaturated voltages); ``status``, ``message`` (why it ended)
        and ``meta["params"]``.

    Examples
    --------
    >>> from ballplate.model.params import RigParams
    >>> r = simulate_voltage(RigParams().ideal(), lambda t: (1.0, 0.0), 0.1)  # 1 V, X motor
    >>> r.kind, r.status, len(r), r.unit("alpha")   # 101 rows: t = 0 to 0.1 s at 1 kHz
    ('plant', 'ok', 101, 'rad')
    >>> float(r["voltage0"][0]), round(float(r["alpha"][-1]), 4)   # V; tilt at 0.1 s, rad
    (1.0, 0.0252)
    """
    n = steps_for(params, duration)
    dt = params.physics_dt
    volts = np.empty((n, 2))
    for i in range(n):
        volts[i] = _vec2(voltage_fn(i * dt), "voltage_fn(t)")
    plant = Plant(params, seed=seed, ball_pos=ball_pos, ball_vel=ball_vel, crank=crank)
    s = plant._s
    rec = np.empty((n + 1, STATE_LEN))
    done = plant_record(plant._p, plant._tab, s, volts, dt, rec)
    if s[S_STATUS] != 0:
        rec = rec[: done + 1]
        rec[done] = s
    return _result_from_states(params, rec, dt, int(s[S_STATUS]), volts)


def simulate_tilt(params: RigParams, tilt_fn: Callable[[float], Any], duration: float,
                  ball_pos=(0.0, 0.0), ball_vel=(0.0, 0.0), spin: float = 0.0) -> RunResult:
    """Ball on a plate that follows a prescribed trajectory (no motors).

    Parameters
    ----------
    tilt_fn : callable
        ``tilt_fn(t) -> (tilt, tilt_rate, tilt_accel)``, each (2,): the true plate
        tilt (alpha, beta) in rad (level offset included by you), rad/s, rad/s^2.
        Sampled at the RK4 stage times.
    duration : float
        s, a whole number of physics steps.

    Returns
    -------
    RunResult
        Kind ``"plant"``: ball signals and the prescribed tilt; the crank and motor
        signals are absent.

    Examples
    --------
    A plate held at beta = 10 mrad: the ball starts at rest and rolls towards +x
    with eq. 4's constant acceleration ``5/7 g sin(beta)``.

    >>> import math
    >>> from ballplate.model.params import RigParams
    >>> p = RigParams().ideal()
    >>> held = lambda t: ((0.0, 0.01), (0.0, 0.0), (0.0, 0.0))   # rad, rad/s, rad/s^2
    >>> r = simulate_tilt(p, held, 0.5)
    >>> r.kind, r.status, len(r)
    ('plant', 'ok', 501)
    >>> round(float(r["x"][-1]), 6)   # m after 0.5 s
    0.008759
    >>> round(5 / 7 * p.g * math.sin(0.01) * 0.5**2 / 2, 6)   # eq. 4, a t^2 / 2, m
    0.008759
    """
    n = steps_for(params, duration)
    dt = params.physics_dt
    p = packed_params(params)
    times = np.arange(2 * n + 1) * (0.5 * dt)
    vals = np.empty((2 * n + 1, 3, 2))
    for i, t in enumerate(times):
        out = tilt_fn(float(t))
        if len(out) != 3:
            raise ValueError("tilt_fn(t) must return (tilt, tilt_rate, tilt_accel)")
        for j in range(3):
            vals[i, j] = _vec2(out[j], ("tilt", "tilt_rate", "tilt_accel")[j] + " from tilt_fn")
    stage_idx = np.stack([2 * np.arange(n), 2 * np.arange(n) + 1, 2 * np.arange(n) + 1,
                          2 * np.arange(n) + 2], axis=1)
    v = vals[stage_idx]  # (n, 4, 3, 2)
    bs = np.empty((n, 4, 8))
    bs[..., 0] = np.sin(v[..., 0, 0])
    bs[..., 1] = np.cos(v[..., 0, 0])
    bs[..., 2] = np.sin(v[..., 0, 1])
    bs[..., 3] = np.cos(v[..., 0, 1])
    bs[..., 4:6] = v[..., 1, :]
    bs[..., 6:8] = v[..., 2, :]
    s = np.zeros(STATE_LEN)
    s[S_X:S_Y + 1] = _vec2(ball_pos, "ball_pos")
    s[S_VX:S_VY + 1] = _vec2(ball_vel, "ball_vel")
    s[S_SPIN] = float(spin)
    rec = np.empty((n + 1, STATE_LEN))
    done = ball_rollout(ball_params(p), s, np.ascontiguousarray(bs), dt, rec)
    rec = rec[: done + 1]
    m = rec.shape[0]
    tv = vals[0:2 * m:2]
    sig = {
        "x": rec[:, S_X], "y": rec[:, S_Y], "vx": rec[:, S_VX], "vy": rec[:, S_VY],
        "spin": rec[:, S_SPIN], "alpha": tv[:, 0, 0], "beta": tv[:, 0, 1],
        "alpha_rate": tv[:, 1, 0], "beta_rate": tv[:, 1, 1],
        "alpha_accel": tv[:, 2, 0], "beta_accel": tv[:, 2, 1],
    }
    sig = {"t": np.arange(m) * dt, **{k: np.array(a) for k, a in sig.items()}}
    st = int(s[S_STATUS])
    return RunResult("plant", sig, status=_STATUS_TEXT[st], message=_STATUS_DETAIL[st],
                     meta={"params": params})


__all__ = [
    "STATE_LEN",
    "BatchPlant",
    "Plant",
    "simulate_tilt",
    "simulate_voltage",
    "steps_for",
]

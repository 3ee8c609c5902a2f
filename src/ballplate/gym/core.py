"""Configuration, domain randomisation and the batch of rigs behind every ballplate environment.

:class:`Rigs` holds ``n`` simulated rigs as arrays and steps them all with one call
of :func:`ballplate.gym.kernels.batch_step`; :class:`ballplate.gym.env.BallPlateEnv`
is ``Rigs(n=1)`` behind Gymnasium's ``Env`` API and
:class:`ballplate.gym.vector.BallPlateVectorEnv` is ``Rigs(n)`` behind its ``VectorEnv``
API, so the two step the same numbers.  No Gymnasium import here.

Example
-------
>>> import numpy as np
>>> from ballplate.model.params import RigParams
>>> rigs = Rigs(RigParams(), 2, EnvConfig(task="reach"))
>>> rigs.reset(0, np.random.default_rng(0), start=(0.0, 0.0), target=(0.05, 0.05))
>>> rigs.reset(1, np.random.default_rng(1))
>>> obs, rew, term = rigs.step(np.zeros((2, 2)))
>>> obs.shape, rew.shape, bool(term.any())
((2, 12), (2,), False)
>>> [round(float(v), 2) for v in obs[0, :2]]   # error to the target / 0.1 m
[-0.5, -0.5]
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from ballplate.control.policy import INT_MAX, INT_SCALE, OBS_CLIP, POS_SCALE, TILT_SCALE, VEL_SCALE
from ballplate.errors import ParamsError
from ballplate.gym import kernels as K
from ballplate.model.kernels import STATE_LEN, linkage_table, packed_params
from ballplate.model.params import RigParams
from ballplate.model.sim import _initial_state

TASKS = ("hold", "reach", "track")
"""Tasks: hold the ball at a target against a push, reach a random target, track a circle."""
ACTIONS = ("tilt", "voltage")
"""Action modes: plate-angle references through the board's inner loop, or motor voltages."""


@dataclass(frozen=True)
class Randomization:
    """Domain randomisation: per rig, drawn at every reset from the reset's generator.

    Each range is ``(low, high)`` of a uniform draw; factors multiply the nominal
    rig's value.  The ranges span the mismatches ``tests/control/test_mismatch.py``
    tests every controller on (hollow ball, +15 ms latency, motor +10 %, friction
    x2) on both sides; assumption: no measured spread of real rigs is at hand.

    Attributes
    ----------
    latency : (float, float)
        Camera latency, s.
    inertia_ratio : (float, float)
        Ball ``I / (m r^2)``, 1 (2/5 solid, 2/3 hollow).
    rolling_resistance, static_tilt : (float, float)
        Factors on the rolling-resistance coefficient and the static-friction tilt.
    motor_resistance : (float, float)
        Factor on both motors' armature resistance (torque and damping per volt).
    level_offset : float
        Plate level offset per axis, uniform in ``+-`` this, rad.
    calibration_bias : float
        Bias of the located position per axis, uniform in ``+-`` this, m.
    calibration_scale : float
        Scale error of the located position, uniform in ``1 +-`` this, 1.

    Examples
    --------
    >>> Randomization().latency   # s
    (0.02, 0.05)
    """

    latency: tuple[float, float] = (0.020, 0.050)
    inertia_ratio: tuple[float, float] = (0.4, 2.0 / 3.0)
    rolling_resistance: tuple[float, float] = (0.5, 2.5)
    static_tilt: tuple[float, float] = (0.5, 2.5)
    motor_resistance: tuple[float, float] = (0.85, 1.15)
    level_offset: float = 0.003
    calibration_bias: float = 0.0005
    calibration_scale: float = 0.01


@dataclass(frozen=True)
class EnvConfig:
    """What an environment is: task, actions, rates, noise, reward.

    Attributes
    ----------
    task : {"hold", "reach", "track"}
        See :data:`TASKS` and docs/gym.md.
    action : {"tilt", "voltage"}
        ``tilt``: action * ``TILT_SCALE`` is the plate-angle reference (rad) sent to
        the board (clamp, slew and inner PID as on the rig); ``voltage``: action *
        ``motor.voltage_limit`` drives the motors directly (no inner loop).
    control_hz : float
        Control rate, Hz; ``rates.inner_hz`` must be a whole multiple (checked).
        Default 50 Hz, the default camera's frame rate.
    episode_s : float
        Episode length, s (the registered ``max_episode_steps``).
    randomize : Randomization or None
        Domain randomisation; None: every rig is the nominal one, no calibration error.
    position_noise : float
        Standard deviation of the observed position, m.  Assumption: 0.25 mm, the
        estimator's assumed measurement noise.
    velocity_noise : float
        Standard deviation of the observed velocity, m/s.  Assumption: 3 mm/s, the
        size of the Kalman filter's velocity error at 50 fps with that noise.
    reward_far, reward_near : float
        Distance scales of the reward's linear and precision terms, m.
    reward_rate : float
        Weight of the squared change of the action between steps.

    Examples
    --------
    >>> cfg = EnvConfig(task="track")
    >>> cfg.horizon(), cfg.inner_per_control(RigParams())   # steps per episode, inner per step
    (400, 10)
    >>> EnvConfig(task="juggle")
    Traceback (most recent call last):
    ...
    ballplate.errors.ParamsError: task must be one of hold, reach, track, got 'juggle'
    """

    task: str = "reach"
    action: str = "tilt"
    control_hz: float = 50.0
    episode_s: float = 8.0
    randomize: Randomization | None = field(default_factory=Randomization)
    position_noise: float = 0.25e-3
    velocity_noise: float = 3.0e-3
    reward_far: float = 0.1
    reward_near: float = 0.005
    reward_rate: float = 0.05

    def __post_init__(self) -> None:
        if self.task not in TASKS:
            raise ParamsError(f"task must be one of {', '.join(TASKS)}, got {self.task!r}")
        if self.action not in ACTIONS:
            raise ParamsError(f"action must be one of {', '.join(ACTIONS)}, got {self.action!r}")
        if not (self.episode_s > 0 and math.isfinite(self.episode_s)):
            raise ParamsError(f"episode_s must be a positive number of seconds, "
                              f"got {self.episode_s!r}")

    def horizon(self) -> int:
        """Control steps per episode."""
        return max(1, int(round(self.episode_s * self.control_hz)))

    def inner_per_control(self, params: RigParams) -> int:
        """Inner periods per control period; raises unless ``inner_hz / control_hz`` is whole."""
        r = params.rates.inner_hz / self.control_hz
        if not (r >= 1 and abs(r - round(r)) < 1e-9):
            raise ParamsError(f"control_hz = {self.control_hz:g} must divide rates.inner_hz = "
                              f"{params.rates.inner_hz:g} into a whole number of inner periods")
        return int(round(r))


def draw_params(params: RigParams, rnd: Randomization | None,
                rng: np.random.Generator) -> tuple[RigParams, float, np.ndarray, float]:
    """One randomised rig: its parameters, camera latency (s), calibration bias (m), scale.

    Examples
    --------
    >>> p, lat, bias, scale = draw_params(RigParams(), Randomization(), np.random.default_rng(0))
    >>> 0.02 <= lat <= 0.05, 0.4 <= p.ball.inertia_ratio <= 2 / 3, bias.shape
    (True, True, (2,))
    >>> draw_params(RigParams(), None, np.random.default_rng(0))[1:3]   # nominal
    (0.03, array([0., 0.]))
    """
    if rnd is None:
        return params, float(params.camera.latency), np.zeros(2), 1.0
    u = rng.uniform
    im, mo = params.imperfections, params.motor
    drawn = params.replace(
        ball=replace(params.ball, inertia_ratio=u(*rnd.inertia_ratio)),
        motor=replace(mo, resistance=mo.resistance * u(*rnd.motor_resistance)),
        imperfections=replace(
            im, rolling_resistance=im.rolling_resistance * u(*rnd.rolling_resistance),
            static_tilt=im.static_tilt * u(*rnd.static_tilt),
            level_offset=tuple(u(-rnd.level_offset, rnd.level_offset, 2).tolist())),
    )
    lat = u(*rnd.latency)
    bias = u(-rnd.calibration_bias, rnd.calibration_bias, 2)
    scale = 1.0 + u(-rnd.calibration_scale, rnd.calibration_scale)
    return drawn, float(lat), bias, float(scale)


def draw_task(task: str, rng: np.random.Generator, start: Any = None,
              target: Any = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Initial ball position (m) and velocity (m/s), and the task row (``K_*``) of one episode.

    ``start`` and ``target`` (m) replace the drawn ones (``target`` is the
    circle's centre for ``track``).

    Examples
    --------
    >>> pos, vel, row = draw_task("reach", np.random.default_rng(0), target=(0.05, 0.05))
    >>> row[:2].tolist(), vel.tolist()
    ([0.05, 0.05], [0.0, 0.0])
    """
    u = rng.uniform
    row = np.zeros(K.TASK_LEN)
    vel = np.zeros(2)
    if task == "reach":
        pos = u(-0.1, 0.1, 2)
        row[K.K_CX:K.K_CY + 1] = u(-0.08, 0.08, 2)
    elif task == "hold":
        row[K.K_CX:K.K_CY + 1] = u(-0.06, 0.06, 2)
        pos = row[K.K_CX:K.K_CY + 1] + u(-0.02, 0.02, 2)
        vel = u(-0.1, 0.1, 2)
    else:  # track: a circle of 20-60 mm radius, period 4-10 s, either direction
        row[K.K_CX:K.K_CY + 1] = u(-0.03, 0.03, 2)
        row[K.K_R] = u(0.02, 0.06)
        row[K.K_W] = 2.0 * math.pi / u(4.0, 10.0) * (1.0 if u() < 0.5 else -1.0)
        row[K.K_PHI] = u(0.0, 2.0 * math.pi)
        pos = row[K.K_CX:K.K_CY + 1] + row[K.K_R] * np.array([math.cos(row[K.K_PHI]),
                                                              math.sin(row[K.K_PHI])])
    if target is not None:
        shift = np.asarray(target, float) - row[K.K_CX:K.K_CY + 1]
        row[K.K_CX:K.K_CY + 1] += shift
        if task != "reach":
            pos = pos + shift
    if start is not None:
        pos = np.asarray(start, float)
    return np.asarray(pos, float), vel, row


class Rigs:
    """``n`` simulated rigs as arrays, stepped together by one numba kernel.

    Parameters
    ----------
    params : RigParams
        The nominal rig: the board's inner-loop gains are designed from it, and
        the randomisation draws around it.
    n : int
        Number of rigs.
    config : EnvConfig
        Task, actions, rates, noise and reward.

    Attributes
    ----------
    k : numpy.ndarray
        Control steps since each rig's reset (int64).
    """

    def __init__(self, params: RigParams, n: int, config: EnvConfig) -> None:
        from ballplate.rig.firmware import Firmware

        if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 1:
            raise ParamsError(f"n must be a positive whole number of rigs, got {n!r}")
        self.params = params
        self.config = config
        self.n = int(n)
        ipc = config.inner_per_control(params)
        p0 = packed_params(params)
        self.tab = linkage_table(params, p0)
        fw = Firmware(params)  # the board's inner loop, designed from the nominal rig
        self.gains = np.array([[pid.gains.kp, pid.gains.ki, pid.gains.kd, pid.gains.tf,
                                pid.gains.b, pid.tt] for pid in fw.pids])
        self.horizon = config.horizon()
        cfg = np.zeros(K.CFG_LEN)
        cfg[K.C_TILT_SCALE] = TILT_SCALE
        cfg[K.C_TILT_MAX] = fw.tilt_max
        cfg[K.C_SLEW] = fw.tilt_rate_max * params.inner_dt
        cfg[K.C_VLIM] = params.motor.voltage_limit
        cfg[K.C_SPI] = params.steps_per_inner
        cfg[K.C_IPC] = ipc
        cfg[K.C_DT] = params.physics_dt
        cfg[K.C_INNER_DT] = params.inner_dt
        cfg[K.C_VOLTAGE] = 1.0 if config.action == "voltage" else 0.0
        cfg[K.C_POS_SCALE] = POS_SCALE
        cfg[K.C_VEL_SCALE] = VEL_SCALE
        cfg[K.C_OBS_CLIP] = OBS_CLIP
        cfg[K.C_R_FAR] = config.reward_far
        cfg[K.C_R_NEAR] = config.reward_near
        cfg[K.C_R_RATE] = config.reward_rate
        cfg[K.C_HORIZON] = self.horizon
        cfg[K.C_INT_SCALE] = INT_SCALE
        cfg[K.C_INT_MAX] = INT_MAX
        self.cfg = cfg
        self.control_dt = ipc * params.inner_dt
        n = self.n
        self.p = np.tile(p0, (n, 1))
        self.s = np.zeros((n, STATE_LEN))
        self.fw = np.zeros((n, K.FW_LEN))
        self.hist = np.zeros((n, K.HIST_LEN, 4))
        self.obsm = np.zeros((n, K.OBSM_LEN))
        self.noise = np.zeros((n, self.horizon, 4))
        self.task = np.zeros((n, K.TASK_LEN))
        self.k = np.zeros(n, dtype=np.int64)
        self.prev = np.zeros((n, 2))
        self.rig_params: list[RigParams] = [params] * n
        self._obs = np.zeros((n, K.OBS_LEN))
        self._rew = np.zeros(n)
        self._term = np.zeros(n, dtype=np.bool_)
        self._all = np.ones(n, dtype=np.bool_)

    def reset(self, i: int, rng: np.random.Generator, start: Any = None,
              target: Any = None) -> None:
        """Start rig ``i`` afresh with draws from ``rng`` (the rig, then the task, then noise).

        Parameters
        ----------
        i : int
            Which rig.
        rng : numpy.random.Generator
            The rig's generator (``reset(seed=...)`` seeds it).
        start, target : (2,), optional
            Initial ball position and target (track: circle centre), m; else drawn.
        """
        cfg = self.config
        rp, lat, bias, scale = draw_params(self.params, cfg.randomize, rng)
        pos, vel, row = draw_task(cfg.task, rng, start, target)
        self.rig_params[i] = rp
        self.p[i] = packed_params(rp)
        self.s[i] = _initial_state(rp, self.p[i], rng, pos, vel, (0.0, 0.0), 0.0)
        self.fw[i] = 0.0
        self.fw[i, K.F_FRESH] = 1.0
        lat_ticks = int(round(lat / self.params.inner_dt))
        self.obsm[i, K.O_LAT] = min(max(lat_ticks, 0), K.HIST_LEN - 1)
        self.obsm[i, K.O_BIAS:K.O_BIAS + 2] = bias
        self.obsm[i, K.O_SCALE] = scale
        K.fill_history(self.s[i], self.hist[i], self.obsm[i])
        std = np.array([cfg.position_noise] * 2 + [cfg.velocity_noise] * 2)
        self.noise[i] = rng.standard_normal((self.horizon, 4)) * std
        self.task[i] = row
        self.k[i] = 0
        self.prev[i] = 0.0

    def observe(self, i: int) -> np.ndarray:
        """Rig ``i``'s present observation, float64 (``OBS_LEN``,)."""
        out = np.empty(K.OBS_LEN)
        K.observe(self.p[i], self.s[i], self.hist[i], self.obsm[i], self.noise[i],
                  self.task[i], self.k[i], self.cfg, False, out)
        return out

    def step(self, actions: np.ndarray, active: np.ndarray | None = None
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One control period of every (active) rig under ``actions`` (n, 2) in [-1, 1].

        Returns views of the observation (n, OBS_LEN), reward (n,) and termination (n,)
        arrays (overwritten by the next step; inactive rigs keep their old entries).
        """
        a = np.ascontiguousarray(actions, dtype=np.float64).reshape(self.n, 2)
        act = self._all if active is None else np.ascontiguousarray(active, dtype=np.bool_)
        K.batch_step(self.p, self.tab, self.s, self.fw, self.gains, self.cfg, self.hist,
                     self.obsm, self.noise, self.task, self.k, self.prev, a, act,
                     self._obs, self._rew, self._term)
        return self._obs, self._rew, self._term

    def target(self, i: int) -> np.ndarray:
        """Rig ``i``'s present target (x, y), m."""
        x, y, _, _ = K.target_at(self.task[i], float(self.k[i]) * self.control_dt)
        return np.array([x, y])

    def distance(self, i: int) -> float:
        """Distance of rig ``i``'s ball from its present target, m (true position)."""
        return float(np.hypot(*(self.s[i, 0:2] - self.target(i))))


__all__ = ["ACTIONS", "TASKS", "EnvConfig", "Randomization", "Rigs", "draw_params", "draw_task"]

"""Parameters of a ball-and-plate rig, as frozen dataclasses in SI units.

``RigParams()`` with no arguments is the paper's rig (Wu, Fu, Zhang, Xie 2019,
a Googol ball-and-plate system) with the realistic imperfections that a lab rig
has.  ``RigParams().ideal()`` switches every imperfection off and gives the
ideal model of the paper's equations.

Every value says where it comes from: ``paper`` (with the equation or table),
a ``datasheet``, or ``assumption`` with the reason.  Derived quantities are
properties, never stored, so they cannot go stale when a field is replaced.

Axis convention (paper, eq. 1 and 11): index 0 is the X-axis motor, which
turns the plate by ``alpha`` about X; index 1 is the Y-axis motor, which turns
it by ``beta`` about Y.  Tilt vectors are always ``(alpha, beta)``.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, fields, is_dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from ballplate.errors import ParamsError
from ballplate.units import projection_mm_to_m

G = 9.81
"""Gravitational acceleration, m/s^2: standard gravity 9.80665 rounded to 9.81 (the
paper writes g and gives no value; local gravity differs by under 0.3 %)."""

# Paper eq. 10: projection matrix estimated from Table 1, world in millimetres.
PAPER_M_MM: tuple[tuple[float, float, float, float], ...] = (
    (-1.281147, -1.127511, -0.435452, 378.8574),
    (1.150414, -1.284640, -0.497647, 278.0543),
    (0.000082, 0.000043, -0.001217, 1.0),
)
"""The paper's eq. 10, printed, acting on world points in mm (m34 = 1)."""


def _paper_projection_si() -> tuple[tuple[float, ...], ...]:
    """Eq. 10 acting on metres (:func:`ballplate.units.projection_mm_to_m`), as nested tuples."""
    return tuple(tuple(r) for r in projection_mm_to_m(PAPER_M_MM).tolist())



@dataclass(frozen=True)
class BallParams:
    """The ball.

    Attributes
    ----------
    radius : float
        Ball radius r_b, m.  Assumption: 25.4 mm (1 inch) steel ball, the common
        ball of Googol and Quanser rigs; the paper gives no size.
    mass : float
        Ball mass m_b, kg.  Derived for steel (7850 kg/m^3) at that radius.
    inertia_ratio : float
        I_b / (m_b r_b^2), dimensionless; 2/5 for the solid ball of eq. 4
        (the 7/5 factors).  2/3 would be a thin shell (ping-pong ball).
    """

    radius: float = 0.0127
    mass: float = 0.0674
    inertia_ratio: float = 0.4

    @property
    def inertia(self) -> float:
        """Moment of inertia about the centre, kg m^2."""
        return self.inertia_ratio * self.mass * self.radius**2


@dataclass(frozen=True)
class PlateParams:
    """The plate.

    Attributes
    ----------
    half_width : float
        Half the side of the square plate, m: the ball leaves the plate past
        it.  Assumption: 300 mm plate; Table 1's markers sit at +/-120 mm and
        the eq. 10 camera sees about +/-140 mm around the centre.
    surface_offset : float
        h, the distance from the plate's rotation centre up to its surface, m
        (paper eq. 2-4).  Assumption: 10 mm, a gimbal just under a 5 mm plate.
    mass : float
        Plate mass, kg.  Assumption: 300 x 300 x 5 mm aluminium, 1.2 kg.
    inertia : float
        Plate moment of inertia about each tilt axis, kg m^2:
        m (a^2 + t^2) / 12 for that slab, 9.0e-3.
    """

    half_width: float = 0.15
    surface_offset: float = 0.010
    mass: float = 1.2
    inertia: float = 9.0e-3


@dataclass(frozen=True)
class LinkageParams:
    """Motor-to-plate crank and rod, per axis ``(X motor, Y motor)`` (paper eq. 1).

    Attributes
    ----------
    crank_radius : tuple of float
        d1, d2: motor shaft to the lower rod joint, m.  Paper: 23 mm.
    lever_arm : tuple of float
        L1, L2: plate pivot to the upper rod joint, m.  Paper: 98 mm.
    rod_length : tuple of float
        Length of the connecting rod, m, for the exact crank-rod geometry.
        Assumption: 120 mm; the rod is vertical with crank and plate level.
    """

    crank_radius: tuple[float, float] = (0.023, 0.023)
    lever_arm: tuple[float, float] = (0.098, 0.098)
    rod_length: tuple[float, float] = (0.120, 0.120)

    @property
    def ratio(self) -> np.ndarray:
        """Small-angle ratio d/L of eq. 1 per axis, rad of tilt per rad of motor."""
        return np.asarray(self.crank_radius, float) / np.asarray(self.lever_arm, float)


@dataclass(frozen=True)
class MotorParams:
    """DC motor with gearbox driving each crank (the same on both axes).

    The paper does not give its motors.  Values are the Quanser SRV02 servo's
    datasheet (high-gear configuration), the servo of Quanser's 2 DOF ball
    balancer, a rig of the same class.

    Attributes
    ----------
    resistance : float
        Armature resistance, ohm.  Datasheet (SRV02): 2.6.
    torque_constant : float
        k_t, N m / A.  Datasheet (SRV02): 7.68e-3.
    back_emf_constant : float
        k_m, V s / rad.  Datasheet (SRV02): 7.68e-3.
    gear_ratio : float
        K_g, motor turns per output turn.  Datasheet (SRV02, high gear): 70.
    gear_efficiency : float
        eta_g.  Datasheet (SRV02): 0.90.
    motor_efficiency : float
        eta_m.  Datasheet (SRV02): 0.69.
    inertia : float
        J_eq, inertia at the output shaft without the plate, kg m^2.
        Datasheet (SRV02, high gear, no load): 2.087e-3.
    viscous_friction : float
        B_eq, viscous friction at the output shaft, N m s / rad.
        Datasheet (SRV02): 0.015.
    voltage_limit : float
        Amplifier saturation, V.  Datasheet (Quanser VoltPAQ, +/-10 V).
    armature_inductance : float
        L_m, H.  Datasheet (SRV02): 0.18e-3.  Its time constant
        L_m / R_m = 0.07 ms is far below the 1 ms physics step, so the
        current is taken as quasi-static (see docs/model.md).
    """

    resistance: float = 2.6
    torque_constant: float = 7.68e-3
    back_emf_constant: float = 7.68e-3
    gear_ratio: float = 70.0
    gear_efficiency: float = 0.90
    motor_efficiency: float = 0.69
    inertia: float = 2.087e-3
    viscous_friction: float = 0.015
    voltage_limit: float = 10.0
    armature_inductance: float = 0.18e-3


@dataclass(frozen=True)
class EncoderParams:
    """Incremental encoders on the crank (gearbox output) shafts.

    Attributes
    ----------
    lines : int
        Lines per revolution.  The rig family's vendor (Googol) lists
        1000-line encoders.
    quadrature : int
        Counts per line.  Assumption: 4 (x4 quadrature decoding, what encoder
        counter chips and microcontroller timers do).
    """

    lines: int = 1000
    quadrature: int = 4

    @property
    def counts_per_rev(self) -> int:
        """Encoder counts per crank revolution."""
        return self.lines * self.quadrature

    @property
    def resolution(self) -> float:
        """Crank angle per count, rad."""
        return 2.0 * math.pi / self.counts_per_rev


@dataclass(frozen=True)
class CameraParams:
    """The overhead camera.

    Attributes
    ----------
    projection : tuple of tuple of float
        The 3x4 projection matrix M acting on world points in metres, with
        m34 = 1 (paper eq. 5-6).  Default: the paper's eq. 10 (estimated from
        Table 1, printed for millimetres), rescaled to metres.
    width, height : int
        Image size, pixels.  Paper's image coordinates span 640 x 480.
    fps : float
        Frame rate, frames/s.  Assumption: 50 fps, a common 640 x 480 rate of
        USB and machine-vision cameras.  Any rate up to ``rates.inner_hz``
        works (25, 29.97, 30, 60 ...): the simulator schedules frames on the
        physics clock (``ballplate.rig.simulated.FrameClock``), no divisor needed.
    exposure : float
        Exposure time, s (motion blur).  Assumption: 4 ms, indoor lab light.
    latency : float
        Capture (mid-exposure) to delivery of the frame to the program, s.
        Assumption: 30 ms, typical of USB webcams (readout, transfer, driver
        queue); measure your own with ``ballplate run`` on the rig.
    noise_sigma : float
        Sensor noise, grey levels (of 255), Gaussian.  Assumption: 2.0.
    """

    projection: tuple[tuple[float, ...], ...] = field(default_factory=_paper_projection_si)
    width: int = 640
    height: int = 480
    fps: float = 50.0
    exposure: float = 0.004
    latency: float = 0.030
    noise_sigma: float = 2.0

    @property
    def matrix(self) -> np.ndarray:
        """M as a (3, 4) array, acting on metres."""
        return np.array(self.projection, dtype=float)

    @property
    def period(self) -> float:
        """Frame period, s."""
        return 1.0 / self.fps


@dataclass(frozen=True)
class LimitsParams:
    """Mechanical and software limits.

    Attributes
    ----------
    tilt_max : float
        Mechanical tilt range of the plate, rad.  Assumption: 12 degrees,
        enough for the paper's calibration tilts (arctan 0.19 = 10.8 degrees).
    tilt_command_max : float
        Largest plate-angle reference a controller may ask, rad.  The rig
        family's vendor exercise uses +/-10 degrees.
    tilt_rate_max : float
        Largest plate-angle reference rate, rad/s.  Assumption: 3 rad/s, below
        what the SRV02 through the 23/98 linkage can follow.
    """

    tilt_max: float = math.radians(12.0)
    tilt_command_max: float = math.radians(10.0)
    tilt_rate_max: float = 3.0


@dataclass(frozen=True)
class RatesParams:
    """Loop rates.  ``physics_hz`` is an integer multiple of ``inner_hz`` (checked).

    Attributes
    ----------
    physics_hz : float
        Fixed integration rate of the simulator, Hz.  1 kHz (issue target).
    inner_hz : float
        Plate-angle (encoder) loop rate, Hz.  The paper closes the inner loop on
        the encoders (sec. 4) without a rate; assumption: 500 Hz, the usual
        servo-board rate.
    """

    physics_hz: float = 1000.0
    inner_hz: float = 500.0


@dataclass(frozen=True)
class ImperfectionParams:
    """Imperfections of a real rig.  Each one is off when zero (or False).

    Attributes
    ----------
    rolling_resistance : float
        Rolling-resistance coefficient (resisting force over normal force).
        Assumption: 1.5e-3, steel ball on an aluminium or acrylic plate
        (published coefficients 1e-3 to 3e-3).
    static_tilt : float
        Static friction as a tilt dead zone, rad: a ball at rest does not start
        rolling until the plate's slope exceeds it.  Assumption: 2.0 mrad
        (0.11 degrees), small dents and dust on a lab plate; it must exceed
        the rolling resistance (a ball rolling on a slope of 1.5 mrad keeps
        rolling, one at rest there stays), since breakaway friction is above
        rolling friction.
    level_offset : tuple of float
        True plate tilt (alpha, beta) when the encoders read zero, rad.
        Assumption: (1.5, -1.0) mrad, a mounting tolerance of ~0.1 degree.
    motor_dead_zone : float
        Voltage below which the motor does not turn (brush and gear static
        friction), V.  Assumption: 0.2 V for a small gearmotor.
    backlash : float
        Total play in the gearbox at the crank shaft, rad.  The encoder is on
        the crank shaft, so it sees the play.  Assumption: 2 mrad (0.11 deg).
    encoder_quantisation : bool
        Quantise the encoder readings to whole counts.  Default on: a real
        incremental encoder reports whole counts only (an assumption only in
        that the counts are read without missed or extra edges).
    """

    rolling_resistance: float = 1.5e-3
    static_tilt: float = 2.0e-3
    level_offset: tuple[float, float] = (1.5e-3, -1.0e-3)
    motor_dead_zone: float = 0.2
    backlash: float = 2.0e-3
    encoder_quantisation: bool = True

    @classmethod
    def none(cls) -> ImperfectionParams:
        """Every imperfection switched off: the ideal model."""
        return cls(
            rolling_resistance=0.0,
            static_tilt=0.0,
            level_offset=(0.0, 0.0),
            motor_dead_zone=0.0,
            backlash=0.0,
            encoder_quantisation=False,
        )


@dataclass(frozen=True)
class RigParams:
    """A whole rig: ball, plate, linkage, motors, encoders, camera, limits, rates.

    ``RigParams()`` is the paper's rig with realistic imperfections;
    :meth:`ideal` switches them off (camera noise included).
    """

    ball: BallParams = field(default_factory=BallParams)
    plate: PlateParams = field(default_factory=PlateParams)
    linkage: LinkageParams = field(default_factory=LinkageParams)
    motor: MotorParams = field(default_factory=MotorParams)
    encoder: EncoderParams = field(default_factory=EncoderParams)
    camera: CameraParams = field(default_factory=CameraParams)
    limits: LimitsParams = field(default_factory=LimitsParams)
    rates: RatesParams = field(default_factory=RatesParams)
    imperfections: ImperfectionParams = field(default_factory=ImperfectionParams)
    g: float = G

    def __post_init__(self) -> None:
        check_rates(self)

    def ideal(self) -> RigParams:
        """The same rig with every imperfection off and a noiseless camera."""
        return replace(
            self,
            imperfections=ImperfectionParams.none(),
            camera=replace(self.camera, noise_sigma=0.0),
        )

    def replace(self, **changes: Any) -> RigParams:
        """Copy with sections replaced, e.g. ``p.replace(ball=BallParams(radius=0.02))``."""
        return replace(self, **changes)

    @property
    def physics_dt(self) -> float:
        """Physics step, s."""
        return 1.0 / self.rates.physics_hz

    @property
    def inner_dt(self) -> float:
        """Inner-loop period, s."""
        return 1.0 / self.rates.inner_hz

    @property
    def steps_per_inner(self) -> int:
        """Physics steps per inner-loop period."""
        return int(round(self.rates.physics_hz / self.rates.inner_hz))

    # ---- files -------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """Nested plain dict (TOML-ready): sections and SI values."""
        return _to_plain(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "<dict>") -> RigParams:
        """Build from a nested dict; missing keys keep their defaults.

        Raises
        ------
        ParamsError
            Naming ``source`` and the offending key, for unknown keys and values
            of the wrong type.
        """
        return _from_plain(cls, data, source, prefix="")

    def save_toml(self, path: str | Path) -> None:
        """Write the parameters to a TOML file (SI units)."""
        import tomli_w

        Path(path).write_text(
            "# ballplate rig parameters, SI units (m, rad, s, kg, V).\n"
            + tomli_w.dumps(self.to_dict())
        )

    @classmethod
    def load_toml(cls, path: str | Path) -> RigParams:
        """Read parameters from a TOML file written by :meth:`save_toml` (or a subset).

        Raises
        ------
        ParamsError
            For a missing or unreadable file, bad TOML, unknown keys or bad values;
            the message names the file and the key.
        """
        p = Path(path)
        try:
            text = p.read_text()
        except OSError as exc:
            raise ParamsError(f"{p}: cannot read ({exc.strerror})") from None
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ParamsError(f"{p}: not valid TOML ({exc})") from None
        return cls.from_dict(data, source=str(p))


def check_rates(params: RigParams) -> None:
    """Check the loop rates: whole physics steps per inner period, a camera the loop can follow.

    The inner loop holds its volts over whole physics steps, so
    ``physics_hz / inner_hz`` must be a whole number >= 1 (as dm_control's
    ``n_sub_steps``).  The camera needs no ratio: frames are scheduled on the
    physics clock at ``k / fps`` (``ballplate.rig.simulated.FrameClock``), so
    any positive ``camera.fps`` up to ``inner_hz`` works (the loop sees at
    most one frame per inner tick).

    Raises
    ------
    ParamsError
        When ``physics_hz / inner_hz`` is not a positive whole number, or
        ``camera.fps`` is not a positive finite number up to ``inner_hz``.
    """
    hi, lo = params.rates.physics_hz, params.rates.inner_hz
    if not (lo > 0 and hi > 0):
        raise ParamsError("rates.physics_hz and rates.inner_hz must be positive")
    ratio = hi / lo
    if ratio < 1 or abs(ratio - round(ratio)) > 1e-9:
        raise ParamsError(
            f"rates.physics_hz = {hi:g} must be an integer multiple of rates.inner_hz = {lo:g}"
        )
    fps = params.camera.fps
    if not (math.isfinite(fps) and fps > 0):
        raise ParamsError(f"camera.fps must be a positive number, got {fps!r}")
    if fps > lo:
        raise ParamsError(f"camera.fps = {fps:g} must be at most rates.inner_hz = {lo:g} "
                          "(the loop acts on the board's inner-loop ticks)")


def _to_plain(obj: Any) -> Any:
    if is_dataclass(obj):
        return {f.name: _to_plain(getattr(obj, f.name)) for f in fields(obj)}
    if isinstance(obj, tuple):
        return [_to_plain(v) for v in obj]
    return obj


def _from_plain(cls: type, data: Any, source: str, prefix: str) -> Any:
    if not isinstance(data, dict):
        raise ParamsError(f"{source}: [{prefix.rstrip('.')}] must be a table")
    known = {f.name: f for f in fields(cls)}
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        name = f"{prefix}{key}"
        if key not in known:
            raise ParamsError(
                f"{source}: unknown key '{name}' (known: {', '.join(sorted(known))})"
            )
        kwargs[key] = _convert(getattr(cls(), key), value, source, name)
    try:
        return cls(**kwargs)
    except ParamsError as exc:
        raise ParamsError(f"{source}: {exc}") from None


def _convert(default: Any, value: Any, source: str, name: str) -> Any:
    if is_dataclass(default):
        return _from_plain(type(default), value, source, prefix=name + ".")
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ParamsError(f"{source}: '{name}' must be true or false, got {value!r}")
        return value
    if isinstance(default, int) and not isinstance(default, bool):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ParamsError(f"{source}: '{name}' must be a whole number, got {value!r}")
        if value <= 0:
            raise ParamsError(f"{source}: '{name}' must be positive, got {value!r}")
        return value
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ParamsError(f"{source}: '{name}' must be a number, got {value!r}")
        v = float(value)
        if not math.isfinite(v):
            raise ParamsError(f"{source}: '{name}' must be finite, got {value!r}")
        if v < 0 and not _may_be_negative(name):
            raise ParamsError(f"{source}: '{name}' must not be negative, got {value!r}")
        return v
    if isinstance(default, tuple):
        if not isinstance(value, list) or len(value) != len(default):
            raise ParamsError(
                f"{source}: '{name}' must be a list of {len(default)} values, got {value!r}"
            )
        return tuple(
            _convert(d, v, source, f"{name}[{i}]")
            for i, (d, v) in enumerate(zip(default, value, strict=True))
        )
    raise ParamsError(f"{source}: '{name}' has an unsupported value {value!r}")


def _may_be_negative(name: str) -> bool:
    return name.startswith("camera.projection") or name.startswith("imperfections.level_offset")


__all__ = [
    "G",
    "PAPER_M_MM",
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
    "check_rates",
]

"""Parameters of a ball-and-plate rig, as frozen dataclasses in SI units.

``RigParams()`` with no arguments is the paper's rig (Wu, Fu, Zhang, Xie 2019,
a Googol ball-and-plate system) with the realistic imperfections that a lab rig
has.  ``RigParams().ideal()`` switches every imperfection off and gives the
ideal model of the paper's equations.

Every value says where it comes from, in its field's ``source`` metadata
(:mod:`ballplate.config`, shown in each class's ``Attributes``): ``paper``
(with the equation or table), a ``datasheet``, or ``assumption`` with the
reason.  Units and bounds are metadata too; one reader checks them on load.
Derived quantities are properties, never stored, so they cannot go stale when
a field is replaced.

Axis convention (paper, eq. 1 and 11): index 0 is the X-axis motor, which
turns the plate by ``alpha`` about X; index 1 is the Y-axis motor, which turns
it by ``beta`` about Y.  Tilt vectors are always ``(alpha, beta)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from ballplate import config
from ballplate.config import NONNEGATIVE, POSITIVE, Bounds, documented, param, section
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



@documented
@dataclass(frozen=True)
class BallParams:
    """The ball.

    Examples
    --------
    >>> b = BallParams()
    >>> round(b.radius * 1000, 1), b.inertia   # radius in mm; inertia 2/5 m r^2, kg m^2
    (12.7, 4.348e-06)
    >>> round(1.0 / (1.0 + b.inertia_ratio), 4)  # the 5/7 of eq. 4: a = 5/7 g sin(tilt)
    0.7143
    """

    radius: float = param(0.0127, unit="m", bounds=POSITIVE, doc="Ball radius r_b",
                          source="assumption: 25.4 mm (1 inch) steel ball, the common ball of "
                          "Googol and Quanser rigs; the paper gives no size")
    mass: float = param(0.0674, unit="kg", bounds=POSITIVE, doc="Ball mass m_b",
                        source="derived for steel (7850 kg/m^3) at that radius")
    inertia_ratio: float = param(
        0.4, unit="1", bounds=Bounds(0.0, 2.0 / 3.0, lo_open=True),
        doc="I_b / (m_b r_b^2); 2/3 would be a thin shell (ping-pong ball), the largest a "
        "ball can have",
        source="paper: 2/5 for the solid ball of eq. 4 (the 7/5 factors)")

    @property
    def inertia(self) -> float:
        """Moment of inertia about the centre, kg m^2."""
        return self.inertia_ratio * self.mass * self.radius**2


@documented
@dataclass(frozen=True)
class PlateParams:
    """The plate.

    Examples
    --------
    >>> plate = PlateParams()
    >>> round(2 * plate.half_width, 3), plate.surface_offset   # side and h of eq. 2-4, m
    (0.3, 0.01)
    >>> RigParams().replace(plate=PlateParams(half_width=0.2)).plate.half_width   # m
    0.2
    """

    half_width: float = param(
        0.15, unit="m", bounds=POSITIVE,
        doc="Half the side of the square plate: the ball leaves the plate past it",
        source="assumption: 300 mm plate; Table 1's markers sit at +/-120 mm and the eq. 10 "
        "camera sees about +/-140 mm around the centre")
    surface_offset: float = param(
        0.010, unit="m", bounds=NONNEGATIVE,
        doc="h, the distance from the plate's rotation centre up to its surface (paper eq. 2-4)",
        source="assumption: 10 mm, a gimbal just under a 5 mm plate")
    mass: float = param(1.2, unit="kg", bounds=POSITIVE, doc="Plate mass",
                        source="assumption: 300 x 300 x 5 mm aluminium, 1.2 kg")
    inertia: float = param(9.0e-3, unit="kg m^2", bounds=POSITIVE,
                           doc="Plate moment of inertia about each tilt axis",
                           source="derived: m (a^2 + t^2) / 12 for that slab, 9.0e-3")


@documented
@dataclass(frozen=True)
class LinkageParams:
    """Motor-to-plate crank and rod, per axis ``(X motor, Y motor)`` (paper eq. 1).

    Examples
    --------
    >>> link = LinkageParams()
    >>> link.ratio.round(4)   # eq. 1: plate tilt per crank angle, d / L = 23 / 98, rad/rad
    array([0.2347, 0.2347])
    """

    crank_radius: tuple[float, float] = param(
        (0.023, 0.023), unit="m", bounds=POSITIVE, axes=("X motor", "Y motor"),
        doc="d1, d2: motor shaft to the lower rod joint", source="paper: 23 mm")
    lever_arm: tuple[float, float] = param(
        (0.098, 0.098), unit="m", bounds=POSITIVE, axes=("X motor", "Y motor"),
        doc="L1, L2: plate pivot to the upper rod joint", source="paper: 98 mm")
    rod_length: tuple[float, float] = param(
        (0.120, 0.120), unit="m", bounds=POSITIVE, axes=("X motor", "Y motor"),
        doc="Length of the connecting rod, for the exact crank-rod geometry",
        source="assumption: 120 mm; the rod is vertical with crank and plate level")

    @property
    def ratio(self) -> np.ndarray:
        """Small-angle ratio d/L of eq. 1 per axis, rad of tilt per rad of motor."""
        return np.asarray(self.crank_radius, float) / np.asarray(self.lever_arm, float)


_SRV02 = "datasheet (Quanser SRV02 servo, high-gear configuration)"


@documented
@dataclass(frozen=True)
class MotorParams:
    """DC motor with gearbox driving each crank (the same on both axes).

    The paper does not give its motors.  Values are the Quanser SRV02 servo's
    datasheet (high-gear configuration), the servo of Quanser's 2 DOF ball
    balancer, a rig of the same class.

    Examples
    --------
    >>> m = MotorParams()
    >>> round(m.voltage_limit / m.resistance, 3)   # stall current at full voltage, A
    3.846
    >>> round(m.voltage_limit / (m.back_emf_constant * m.gear_ratio), 2)  # no-load, rad/s
    18.6
    """

    resistance: float = param(2.6, unit="ohm", bounds=POSITIVE, doc="Armature resistance R_m",
                              source=_SRV02)
    torque_constant: float = param(7.68e-3, unit="N m/A", bounds=POSITIVE,
                                   doc="Torque constant k_t", source=_SRV02)
    back_emf_constant: float = param(7.68e-3, unit="V s/rad", bounds=POSITIVE,
                                     doc="Back-EMF constant k_m", source=_SRV02)
    gear_ratio: float = param(70.0, unit="1", bounds=POSITIVE,
                              doc="K_g, motor turns per output turn", source=_SRV02)
    gear_efficiency: float = param(0.90, unit="1", bounds=Bounds(0.0, 1.0, lo_open=True),
                                   doc="Gearbox efficiency eta_g", source=_SRV02)
    motor_efficiency: float = param(0.69, unit="1", bounds=Bounds(0.0, 1.0, lo_open=True),
                                    doc="Motor efficiency eta_m", source=_SRV02)
    inertia: float = param(2.087e-3, unit="kg m^2", bounds=POSITIVE,
                           doc="J_eq, inertia at the output shaft without the plate",
                           source=_SRV02 + ", no load")
    viscous_friction: float = param(0.015, unit="N m s/rad", bounds=NONNEGATIVE,
                                    doc="B_eq, viscous friction at the output shaft",
                                    source=_SRV02)
    voltage_limit: float = param(10.0, unit="V", bounds=POSITIVE, doc="Amplifier saturation",
                                 source="datasheet (Quanser VoltPAQ amplifier, +/-10 V)")
    armature_inductance: float = param(
        0.18e-3, unit="H", bounds=NONNEGATIVE,
        doc="Armature inductance L_m.  Its time constant L_m / R_m = 0.07 ms is far below "
        "the 1 ms physics step, so the current is taken as quasi-static (see docs/model.md)",
        source=_SRV02)


@documented
@dataclass(frozen=True)
class EncoderParams:
    """Incremental encoders on the crank (gearbox output) shafts.

    Examples
    --------
    >>> enc = EncoderParams()
    >>> enc.counts_per_rev, round(enc.resolution * 1000, 4)   # counts/rev; mrad of crank a count
    (4000, 1.5708)
    """

    lines: int = param(1000, unit="1/rev", bounds=Bounds(1), doc="Lines per revolution",
                       source="vendor: the rig family's vendor (Googol) lists 1000-line "
                       "encoders")
    quadrature: int = param(4, unit="1", choices=(1, 2, 4), doc="Counts per line",
                            source="assumption: 4 (x4 quadrature decoding, what encoder "
                            "counter chips and microcontroller timers do)")

    @property
    def counts_per_rev(self) -> int:
        """Encoder counts per crank revolution."""
        return self.lines * self.quadrature

    @property
    def resolution(self) -> float:
        """Crank angle per count, rad."""
        return 2.0 * math.pi / self.counts_per_rev


@documented
@dataclass(frozen=True)
class CameraParams:
    """The overhead camera.

    Examples
    --------
    >>> cam = CameraParams()
    >>> cam.matrix.shape, float(cam.matrix[2, 3]), cam.period   # M of eq. 10, m34 = 1; s
    ((3, 4), 1.0, 0.02)
    >>> cam.matrix[:2, 3].round(2)   # where the world origin (plate centre) images, px
    array([378.86, 278.05])
    """

    projection: tuple[tuple[float, ...], ...] = param(
        factory=_paper_projection_si, unit="homogeneous, m to px",
        doc="The 3x4 projection matrix M acting on world points in metres, with m34 = 1 "
        "(paper eq. 5-6)",
        source="paper: eq. 10 (estimated from Table 1, printed for millimetres), rescaled to "
        "metres")
    width: int = param(640, unit="px", bounds=Bounds(1), doc="Image width",
                       source="paper: image coordinates span 640 x 480")
    height: int = param(480, unit="px", bounds=Bounds(1), doc="Image height",
                        source="paper: image coordinates span 640 x 480")
    fps: float = param(50.0, unit="frames/s", bounds=POSITIVE, doc="Frame rate",
                       source="assumption: 50 fps, a common 640 x 480 rate of USB and "
                       "machine-vision cameras; any rate up to rates.inner_hz works (25, "
                       "29.97, 30, 60 ...): the simulator schedules frames on the physics "
                       "clock (ballplate.rig.simulated.FrameClock)")
    exposure: float = param(0.004, unit="s", bounds=NONNEGATIVE,
                            doc="Exposure time (motion blur)",
                            source="assumption: 4 ms, indoor lab light")
    latency: float = param(0.030, unit="s", bounds=NONNEGATIVE,
                           doc="Capture (mid-exposure) to delivery of the frame to the program",
                           source="assumption: 30 ms, typical of USB webcams (readout, "
                           "transfer, driver queue); measure your own with ``ballplate run`` "
                           "on the rig")
    latency_jitter: float = param(
        0.0, unit="s", bounds=NONNEGATIVE,
        doc="Standard deviation of the latency from frame to frame (a frame is never "
        "delivered before it is captured, nor before the frame before it)",
        source="assumption: 0 (a steady pipeline); USB webcams show 1-5 ms, measure yours "
        "with ``ballplate identify``")
    noise_sigma: float = param(2.0, unit="grey levels", bounds=NONNEGATIVE,
                               doc="Sensor noise, Gaussian, on the 0-255 grey scale",
                               source="assumption: 2.0 grey levels (not measured)")

    @property
    def matrix(self) -> np.ndarray:
        """M as a (3, 4) array, acting on metres."""
        return np.array(self.projection, dtype=float)

    @property
    def period(self) -> float:
        """Frame period, s."""
        return 1.0 / self.fps


@documented
@dataclass(frozen=True)
class LimitsParams:
    """Mechanical and software limits.

    Examples
    --------
    >>> from ballplate import units
    >>> lim = LimitsParams()
    >>> round(units.rad_to_deg(lim.tilt_max), 6)   # mechanical range, degrees
    12.0
    >>> round(units.rad_to_deg(lim.tilt_command_max), 6)   # largest reference, degrees
    10.0
    >>> lim.tilt_rate_max   # rad/s
    3.0
    """

    tilt_max: float = param(math.radians(12.0), unit="rad", bounds=POSITIVE,
                            doc="Mechanical tilt range of the plate",
                            source="assumption: 12 degrees, enough for the paper's calibration "
                            "tilts (arctan 0.19 = 10.8 degrees)")
    tilt_command_max: float = param(math.radians(10.0), unit="rad", bounds=POSITIVE,
                                    doc="Largest plate-angle reference a controller may ask",
                                    source="vendor: the rig family's vendor exercise uses "
                                    "+/-10 degrees")
    tilt_rate_max: float = param(3.0, unit="rad/s", bounds=POSITIVE,
                                 doc="Largest plate-angle reference rate",
                                 source="assumption: 3 rad/s, below what the SRV02 through the "
                                 "23/98 linkage can follow")


@documented
@dataclass(frozen=True)
class RatesParams:
    """Loop rates.  ``physics_hz`` is an integer multiple of ``inner_hz`` (checked); the
    camera runs on its own clock at any rate up to ``inner_hz``.

    Examples
    --------
    >>> p = RigParams(rates=RatesParams(physics_hz=2000.0, inner_hz=500.0))
    >>> p.physics_dt, p.inner_dt, p.steps_per_inner   # s, s, physics steps per inner period
    (0.0005, 0.002, 4)
    >>> RigParams(rates=RatesParams(inner_hz=300.0))
    Traceback (most recent call last):
    ...
    ballplate.errors.ParamsError: rates.physics_hz = 1000 must be an integer multiple of ...
    """

    physics_hz: float = param(1000.0, unit="Hz", bounds=POSITIVE,
                              doc="Fixed integration rate of the simulator",
                              source="issue target: 1 kHz")
    inner_hz: float = param(500.0, unit="Hz", bounds=POSITIVE,
                            doc="Plate-angle (encoder) loop rate",
                            source="assumption: 500 Hz, the usual servo-board rate; the paper "
                            "closes the inner loop on the encoders (sec. 4) without a rate")


@documented
@dataclass(frozen=True)
class ImperfectionParams:
    """Imperfections of a real rig.  Each one is off when zero (or False).

    Examples
    --------
    >>> ImperfectionParams().backlash, ImperfectionParams.none().backlash   # gear play, rad
    (0.002, 0.0)
    >>> RigParams().ideal().imperfections == ImperfectionParams.none()
    True
    """

    rolling_resistance: float = param(
        1.5e-3, unit="1", bounds=NONNEGATIVE,
        doc="Rolling-resistance coefficient (resisting force over normal force)",
        source="assumption: 1.5e-3, steel ball on an aluminium or acrylic plate (published "
        "coefficients 1e-3 to 3e-3)")
    static_tilt: float = param(
        2.0e-3, unit="rad", bounds=NONNEGATIVE,
        doc="Static friction as a tilt dead zone: a ball at rest does not start rolling until "
        "the plate's slope exceeds it; it must exceed the rolling resistance (a ball rolling "
        "on a slope of 1.5 mrad keeps rolling, one at rest there stays), since breakaway "
        "friction is above rolling friction",
        source="assumption: 2.0 mrad (0.11 degrees), small dents and dust on a lab plate")
    level_offset: tuple[float, float] = param(
        (1.5e-3, -1.0e-3), unit="rad", axes=("alpha", "beta"),
        doc="True plate tilt when the encoders read zero",
        source="assumption: (1.5, -1.0) mrad, a mounting tolerance of ~0.1 degree")
    motor_dead_zone: float = param(
        0.2, unit="V", bounds=NONNEGATIVE,
        doc="Voltage below which the motor does not turn (brush and gear static friction)",
        source="assumption: 0.2 V for a small gearmotor")
    backlash: float = param(
        2.0e-3, unit="rad", bounds=NONNEGATIVE,
        doc="Total play in the gearbox at the crank shaft; the encoder is on the crank shaft, "
        "so it sees the play",
        source="assumption: 2 mrad (0.11 deg)")
    motor_gain_error: tuple[float, float] = param(
        (0.0, 0.0), unit="1", bounds=Bounds(-1.0, lo_open=True), axes=("X motor", "Y motor"),
        doc="Relative error of each axis's amplifier gain: the motor sees (1 + error) volts "
        "per volt commanded, before the amplifier's saturation at motor.voltage_limit",
        source="assumption: 0 (the datasheet motor); drivers and motors of one type "
        "spread by about +-10 %")
    command_delay: float = param(
        0.0, unit="s", bounds=NONNEGATIVE,
        doc="Delay from a frame's delivery to its tilt command reaching the board "
        "(computation and serial transfer)",
        source="assumption: 0 in the simulator (the loop's compute time is not simulated); "
        "a USB serial link adds 1-4 ms")
    encoder_quantisation: bool = param(
        True, doc="Quantise the encoder readings to whole counts",
        source="assumption, default on: a real incremental encoder reports whole counts only "
        "(an assumption only in that the counts are read without missed or extra edges)")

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
            motor_gain_error=(0.0, 0.0),
            command_delay=0.0,
        )


@documented
@dataclass(frozen=True)
class RigParams:
    """A whole rig: ball, plate, linkage, motors, encoders, camera, limits, rates.

    ``RigParams()`` is the paper's rig with realistic imperfections;
    :meth:`ideal` switches them off (camera noise included).

    Examples
    --------
    >>> p = RigParams()
    >>> p.physics_dt, p.inner_dt, p.g   # s, s, m/s^2
    (0.001, 0.002, 9.81)
    >>> p.ideal().camera.noise_sigma, p.camera.noise_sigma   # grey levels
    (0.0, 2.0)
    >>> RigParams.from_dict(p.to_dict()) == p   # the file form round-trips
    True
    >>> RigParams.from_dict({"ball": {"radius": 0.0}}, source="rig.toml")
    Traceback (most recent call last):
    ...
    ballplate.errors.ParamsError: rig.toml: 'ball.radius' must be > 0 m, got 0.0
    """

    ball: BallParams = section(BallParams, doc="The ball")
    plate: PlateParams = section(PlateParams, doc="The plate")
    linkage: LinkageParams = section(LinkageParams, doc="Crank and rod per axis (paper eq. 1)")
    motor: MotorParams = section(MotorParams, doc="DC motor and gearbox of each axis")
    encoder: EncoderParams = section(EncoderParams, doc="Encoders on the crank shafts")
    camera: CameraParams = section(CameraParams, doc="The overhead camera")
    limits: LimitsParams = section(LimitsParams, doc="Mechanical and software limits")
    rates: RatesParams = section(RatesParams, doc="Loop rates")
    imperfections: ImperfectionParams = section(ImperfectionParams,
                                                doc="Imperfections of a real rig, 0: off")
    g: float = param(G, unit="m/s^2", bounds=POSITIVE, doc="Gravitational acceleration",
                     source="assumption: standard gravity 9.80665 rounded to 9.81 (the paper "
                     "writes g and gives no value; local gravity differs by under 0.3 %)")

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

    def with_values(self, values: dict[str, Any], source: str = "<values>") -> RigParams:
        """Copy with parameters set by their dotted keys, in the parameter file's units (SI).

        ``values`` maps dotted keys (``"camera.latency"``, ``"ball.inertia_ratio"``,
        ``"imperfections.motor_gain"``) to values, or nests them
        (``{"camera": {"latency": 0.06}}``); both forms may be mixed.  Per-axis
        values are two-element lists.  Keys not given keep this copy's values.

        Raises
        ------
        ParamsError
            Naming ``source`` and the key: an unknown key (with a suggestion), a
            value of the wrong type, not finite or out of bounds.

        Examples
        --------
        >>> p = RigParams().with_values({"camera.latency": 0.06, "ball": {"inertia_ratio": 2 / 3}})
        >>> p.camera.latency, round(p.ball.inertia_ratio, 3), p.camera.fps
        (0.06, 0.667, 50.0)
        >>> RigParams().with_values({"camera.latncy": 0.06}, source="rig.toml [sim.truth]")
        Traceback (most recent call last):
        ...
        ballplate.errors.ParamsError: rig.toml [sim.truth]: unknown key 'camera.latncy' ...
        """
        data = self.to_dict()
        for key, value in _flatten(values):
            node = data
            parts = key.split(".")
            for part in parts[:-1]:
                nxt = node.get(part)
                if not isinstance(nxt, dict):
                    nxt = {}
                    node[part] = nxt
                node = nxt
            node[parts[-1]] = value
        return RigParams.from_dict(data, source=source)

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
        return config.to_dict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "<dict>") -> RigParams:
        """Build from a nested dict; missing keys keep their defaults.

        Raises
        ------
        ParamsError
            Naming ``source`` and the offending key (:mod:`ballplate.config`): an
            unknown key (with a suggestion), a value of the wrong type, not
            finite or out of its bounds, or rates that do not fit together.
        """
        return config.from_dict(cls, data, source, error=ParamsError)

    def save_toml(self, path: str | Path) -> None:
        """Write the parameters to a TOML file (SI units), each key under a comment
        with its description, unit and bounds."""
        config.save(self, path, header=_FILE_HEADER)

    @classmethod
    def load_toml(cls, path: str | Path) -> RigParams:
        """Read parameters from a TOML file written by :meth:`save_toml` (or a subset).

        Raises
        ------
        ParamsError
            For a missing or unreadable file, bad TOML, unknown keys or bad values;
            the message names the file and the key.
        """
        return config.load(cls, path, error=ParamsError)


def _flatten(values: dict[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    """``(dotted key, value)`` pairs of a nested or dotted mapping."""
    out: list[tuple[str, Any]] = []
    for key, value in values.items():
        full = f"{prefix}{key}"
        if isinstance(value, dict):
            out.extend(_flatten(value, full + "."))
        else:
            out.append((full, value))
    return out


_FILE_HEADER = "ballplate rig parameters, SI units (m, rad, s, kg, V)."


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

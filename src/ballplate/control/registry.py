"""The built-in controllers, their gain tables, and the rig file's gain overrides.

Controllers register by name in :data:`ballplate.registry.controllers`, each
with the gain tables it reads (``[controller.<table>]`` in a rig file).  This
module registers the built-ins (``pid``, ``lqr`` and the alias ``default``)
and declares the inner loop's table (``[controller.inner]``, read by the
simulated rig and sent to the board).  It imports nothing heavy: the entry
points and the design defaults are ``"module:attr"`` strings, loaded when a
controller is built, so listing the names or the tables costs nothing.

Adding a controller: ``docs/develop.md``, "Adding a controller".

Examples
--------
>>> from ballplate.control.registry import controller_names, gain_tables
>>> controller_names()
['pid', 'lqr', 'mpc', 'default']
>>> [t.name for t in gain_tables()]
['pid', 'lqr', 'mpc', 'inner']
>>> gain_tables()[0].key_names
('kp', 'ki', 'kd', 'tf', 'b')
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import TYPE_CHECKING, Any

from ballplate.errors import ControlError, RegistryError
from ballplate.registry import controllers, load_entry_point, register_controller

if TYPE_CHECKING:  # pragma: no cover
    from ballplate.control.design import InnerDesign
    from ballplate.interfaces import Controller
    from ballplate.model.params import RigParams

GainValue = float | tuple[float, float]
"""A gain: one number, or one per axis (a pair)."""


# ==== declarations ===========================================================================
@dataclass(frozen=True)
class GainKey:
    """One key of a gain table.

    Attributes
    ----------
    name : str
        The key in the rig file (``kp``).
    unit : str
        SI unit, for people (``"rad/m"``; ``"-"`` for a pure number).
    description : str
        What it is, a few words.
    minimum : float
        Smallest value allowed.
    strict : bool
        True: the value must be above ``minimum`` (a scale), not equal to it.
    """

    name: str
    unit: str
    description: str = ""
    minimum: float = 0.0
    strict: bool = False

    def bound_text(self) -> str:
        """The bound in words: ``"a positive number"``, ``"a number >= 0"``."""
        if self.minimum == 0.0 and self.strict:
            return "a positive number"
        return f"a number {'>' if self.strict else '>='} {self.minimum:g}"

    def accepts(self, v: float) -> bool:
        """Whether the number ``v`` is within the bound."""
        return v > self.minimum if self.strict else v >= self.minimum


@dataclass(frozen=True)
class GainTable:
    """A rig-file gain table ``[controller.<name>]``: its keys, units and design defaults.

    Attributes
    ----------
    name : str
        Table name (``pid`` for ``[controller.pid]``).
    title : str
        One line saying what the gains are for (template, docs).
    keys : tuple of GainKey
        The keys it accepts, in template order.
    axes : tuple of str or None
        Per-axis table: the axis names (``("x", "y")``); a value is a number
        (both axes) or a list of two.  None: one number per key.
    defaults : callable or str
        ``defaults(params) -> {key: value}``, the model-derived values (pairs
        for a per-axis table), or its ``"module:attr"``: a key not given in the
        rig file keeps this value.
    notes : tuple of str
        More remarks for the template, one sentence each.
    owner : str
        Who reads it: a controller name, or ``"inner loop"``.
    """

    name: str
    title: str
    keys: tuple[GainKey, ...]
    axes: tuple[str, str] | None = None
    defaults: Callable[[Any], Mapping[str, GainValue]] | str | None = None
    notes: tuple[str, ...] = ()
    owner: str = ""

    @property
    def key_names(self) -> tuple[str, ...]:
        """The keys' names, in order."""
        return tuple(k.name for k in self.keys)

    @property
    def per_axis(self) -> bool:
        """True when every value is a pair (one per axis)."""
        return self.axes is not None

    def key(self, name: str) -> GainKey:
        """The declaration of key ``name`` (KeyError if it has none)."""
        for k in self.keys:
            if k.name == name:
                return k
        raise KeyError(name)

    def default_values(self, params: RigParams) -> dict[str, GainValue]:
        """The model-derived value of every key (pairs for a per-axis table), SI.

        Raises
        ------
        ControlError
            The defaults function misses a key or gives a value of the wrong shape.
        """
        if self.defaults is None:
            raise ControlError(f"gain table '{self.name}' declares no defaults")
        raw = load_entry_point(self.defaults)(params)
        out: dict[str, GainValue] = {}
        for k in self.keys:
            if k.name not in raw:
                raise ControlError(f"gain table '{self.name}': its defaults give no '{k.name}'")
            v = raw[k.name]
            out[k.name] = (float(v[0]), float(v[1])) if self.per_axis else float(v)
        return out

    def check(self, body: Any, source: str = "<gains>",
              prefix: str = "controller.") -> tuple[tuple[str, GainValue], ...]:
        """Check a table read from a file; the values as ``((key, value), ...)``, SI.

        Raises
        ------
        ControlError
            One line naming ``source`` and the key (``controller.pid.kq``): not a
            table, an unknown key, or a value that is not a finite number within
            the key's bound (a list of two for a per-axis table).
        """
        where = f"{prefix}{self.name}"
        if not isinstance(body, dict):
            raise ControlError(f"{source}: '{where}' must be a table [{where}]")
        items = []
        for key, value in body.items():
            full = f"{where}.{key}"
            try:
                decl = self.key(key)
            except KeyError:
                raise ControlError(f"{source}: unknown key {_quoted(full)} "
                                   f"(known: {', '.join(self.key_names)})") from None
            items.append((key, self._value(source, full, decl, value)))
        return tuple(items)

    def _value(self, source: str, full: str, decl: GainKey, value: Any) -> GainValue:
        def number(v: Any) -> bool:
            if not isinstance(v, int | float) or isinstance(v, bool):
                return False
            try:
                v = float(v)  # a TOML int may be too large for a float
            except OverflowError:
                return False
            return math.isfinite(v) and decl.accepts(v)

        if self.per_axis:
            vals = [value, value] if number(value) else value
            if not (isinstance(vals, list) and len(vals) == 2 and all(number(v) for v in vals)):
                raise ControlError(f"{source}: '{full}' must be {decl.bound_text()} or a list "
                                   f"of two (one per axis), got {value!r}")
            return (float(vals[0]), float(vals[1]))
        if not number(value):
            raise ControlError(f"{source}: '{full}' must be {decl.bound_text()}, got {value!r}")
        return float(value)


def _quoted(key: str) -> str:
    """``'key'`` for a message; escaped (``repr``) when it holds a line break or other control."""
    return f"'{key}'" if key.isprintable() else repr(key)


def pid_keys(out_unit: str, in_unit: str) -> tuple[GainKey, ...]:
    """The five keys of a PID table (eq. 16 parallel form, :class:`~ballplate.control.PIDGains`).

    Parameters
    ----------
    out_unit, in_unit : str
        Units of the PID's output and input (``"rad"``, ``"m"``).
    """
    return (
        GainKey("kp", f"{out_unit}/{in_unit}", "proportional"),
        GainKey("ki", f"{out_unit}/({in_unit} s)", "integral, K_p / T_i"),
        GainKey("kd", f"{out_unit} s/{in_unit}", "derivative on the measurement, K_p T_d"),
        GainKey("tf", "s", "derivative filter"),
        GainKey("b", "-", "setpoint weight on the P term"),
    )


# ==== the built-ins ==========================================================================
PID_TABLE = GainTable(
    "pid", "outer PID of the paper's cascade (eq. 16, parallel form), per axis [x, y]",
    pid_keys("rad", "m"), axes=("x", "y"),
    defaults="ballplate.control.registry:_pid_defaults",
    notes=("a single number sets both axes",), owner="pid",
)
LQR_TABLE = GainTable(
    "lqr", "LQR with integral action: Bryson's-rule scales, the largest acceptable value "
    "of each signal",
    (GainKey("pos", "m", "position error", strict=True),
     GainKey("vel", "m/s", "velocity error", strict=True),
     GainKey("tilt", "rad", "tilt off the feedforward", strict=True),
     GainKey("integral", "m s", "integrated error", strict=True),
     GainKey("input", "rad", "tilt reference", strict=True),
     GainKey("step_time", "s", "a step's minimum-jerk duration (reference shaping, not a "
             "scale)", strict=True)),
    defaults="ballplate.control.registry:_lqr_defaults",
    notes=("smaller = weighed more; the gain K is dlqr of these scales",
           "step_time: longer asks a ball slower or later than believed for less, and it "
           "overshoots less (issue 12's sweep: 1.1 s for a camera believed 57 ms, docs/robust.md)"),
    owner="lqr",
)
MPC_TABLE = GainTable(
    "mpc", "constrained MPC with preview: the LQR's Bryson's-rule scales and the horizon",
    (GainKey("pos", "m", "position error", strict=True),
     GainKey("vel", "m/s", "velocity error", strict=True),
     GainKey("tilt", "rad", "tilt off the feedforward", strict=True),
     GainKey("integral", "m s", "integrated error", strict=True),
     GainKey("input", "rad", "tilt reference", strict=True),
     GainKey("horizon", "frames", "prediction horizon (rounded to whole frames)",
             minimum=2.0)),
    defaults="ballplate.control.registry:_mpc_defaults",
    notes=("the terminal cost is the LQR's of the same scales; tilt and tilt-rate limits "
           "are hard constraints",), owner="mpc",
)
INNER_TABLE = GainTable(
    "inner", "inner plate-angle PID per axis [alpha, beta], on the encoders at rates.inner_hz",
    pid_keys("V", "rad"), axes=("alpha", "beta"),
    defaults="ballplate.control.registry:_inner_defaults",
    notes=("sent to the board (GAINS, protocol revision 1.1; a board without it keeps its "
           "firmware's gains, with a warning), used by the emulated board and the simulator",),
    owner="inner loop",
)
"""The inner loop's table: read by the simulated rig and sent to the board, whatever
controller runs (:meth:`GainOverrides.inner_design`)."""

DEFAULT_CONTROLLER = "lqr"
"""The default: LQR + Kalman latency compensation + feedforward, proven on the emulated and
simulated rigs.  The MPC (``mpc``) settles faster and tracks 3-4 times closer in
simulation (``ballplate experiment compare``), also on mismatched plants, with Table 2 errors
as small, at ~0.6 ms a frame; it becomes the default once it has run on a real rig."""


def _pid_defaults(params: RigParams) -> dict[str, tuple[float, float]]:
    from ballplate.control.design import design_outer_pid

    g = design_outer_pid(params).gains
    return {k: (getattr(g, k), getattr(g, k)) for k in PID_TABLE.key_names}


def _inner_defaults(params: RigParams) -> dict[str, tuple[float, float]]:
    from ballplate.control.design import design_inner_pid

    a, b = design_inner_pid(params).gains
    return {k: (getattr(a, k), getattr(b, k)) for k in INNER_TABLE.key_names}


def _lqr_defaults(params: RigParams) -> dict[str, float]:
    from dataclasses import asdict

    from ballplate.control.lqr import LQRController, LQRWeights

    return {**asdict(LQRWeights()), "step_time": float(LQRController.step_smooth_time)}


def _mpc_defaults(params: RigParams) -> dict[str, float]:
    from dataclasses import asdict

    from ballplate.control.mpc import MPCWeights

    w = MPCWeights()
    return {**asdict(w.lqr), "horizon": float(w.horizon)}  # type: ignore[call-overload]


def pid_pair(values: Mapping[str, GainValue]) -> tuple[Any, Any]:
    """Two :class:`~ballplate.control.PIDGains` (one per axis) from a per-axis PID table."""
    from ballplate.control.pid import PIDGains

    return tuple(PIDGains(**{k: float(v[i]) for k, v in values.items()})  # type: ignore[index]
                 for i in (0, 1))  # type: ignore[return-value]


def _build_pid(params: RigParams, gains: Mapping[str, Mapping[str, GainValue]]) -> Controller:
    from ballplate.control.cascade import CascadePID

    return CascadePID(params, gains=pid_pair(gains["pid"]))


def _build_lqr(params: RigParams, gains: Mapping[str, Mapping[str, GainValue]]) -> Controller:
    from ballplate.control.lqr import LQRController, LQRWeights, design_lqr

    g = dict(gains["lqr"])
    step_time = float(g.pop("step_time"))  # type: ignore[arg-type]
    ctl = LQRController(params, design_lqr(params, LQRWeights(**g)))  # type: ignore[arg-type]
    if step_time != ctl.step_smooth_time:
        ctl.step_smooth_time = step_time
    return ctl


def _build_mpc(params: RigParams, gains: Mapping[str, Mapping[str, GainValue]]) -> Controller:
    from ballplate.control.lqr import LQRWeights
    from ballplate.control.mpc import MPCController, MPCWeights

    g = dict(gains["mpc"])
    horizon = int(round(float(g.pop("horizon"))))  # type: ignore[arg-type]
    return MPCController(params, MPCWeights(LQRWeights(**g), horizon))  # type: ignore[arg-type]


register_controller("pid", _build_pid, gain_tables=(PID_TABLE,),
                    description="the paper's cascade PID (eq. 16) on the measured position")
register_controller("lqr", _build_lqr, gain_tables=(LQR_TABLE,),
                    description="LQR with integral action, Kalman latency compensation and "
                                "acceleration feedforward")
register_controller("mpc", _build_mpc, gain_tables=(MPC_TABLE,),
                    description="constrained MPC with reference preview (OSQP), on the LQR's "
                                "model and cost")
controllers.alias("default", DEFAULT_CONTROLLER,
                  description=f"the default controller (today '{DEFAULT_CONTROLLER}')")
controllers.register_family("policy", "ballplate.control.policy:build_policy_controller",
                            argument="PATH", description="a learned policy from a file "
                            "(.npz, .onnx or a stable-baselines3 .zip; docs/gym.md)")


# ==== queries ================================================================================
def controller_names(aliases: bool = True) -> list[str]:
    """Names accepted by :func:`make_controller` (registration order; aliases too by default).

    Examples
    --------
    >>> controller_names()
    ['pid', 'lqr', 'mpc', 'default']
    >>> controller_names(aliases=False)   # without ``default``, the alias of the best one
    ['pid', 'lqr', 'mpc']
    """
    return list(controllers.names(aliases=aliases))


def resolve_name(name: str) -> str:
    """The registered controller a name stands for (``"default"`` -> the default controller).

    Raises
    ------
    RegistryError
        For an unknown name, listing the known ones.
    """
    return controllers.resolve(name)


def controller_tables(name: str) -> tuple[GainTable, ...]:
    """The gain tables controller ``name`` reads (RegistryError if unknown)."""
    return tuple(controllers.metadata(name).get("gain_tables", ()))


def gain_tables() -> tuple[GainTable, ...]:
    """Every gain table a rig file may hold: each registered controller's, then ``inner``.

    Data for the rig-file reader and its template: name, title, keys (unit,
    description, bound), axes and the design defaults of each table.

    Raises
    ------
    RegistryError
        Two owners declare a table of the same name.
    """
    out: dict[str, GainTable] = {}
    for name in controllers.names(aliases=False):
        for t in controller_tables(name):
            if t.name in out and out[t.name] is not t:
                raise RegistryError(f"gain table '{t.name}' is declared by both "
                                    f"'{out[t.name].owner}' and controller '{name}'")
            out[t.name] = t
    if INNER_TABLE.name in out:
        raise RegistryError(f"gain table '{INNER_TABLE.name}' is the inner loop's; "
                            f"controller '{out[INNER_TABLE.name].owner}' cannot declare it")
    out[INNER_TABLE.name] = INNER_TABLE
    return tuple(out.values())


# ==== the rig file's overrides ===============================================================
@dataclass(frozen=True)
class GainOverrides:
    """Gains that replace the model-derived ones (SI); what is not given keeps its design value.

    The tables and their keys are the registered ones (:func:`gain_tables`):
    a table per controller that has gains (``pid``, ``lqr``, ...) and the inner
    loop's ``inner`` (sent to the board, used by the simulator).  Per-axis
    values are pairs.

    Attributes
    ----------
    tables : tuple of (str, tuple of (str, value))
        ``((table, ((key, value), ...)), ...)``: tuples, not dicts, keep it
        frozen and hashable.

    Examples
    --------
    >>> from ballplate.control.registry import GainOverrides
    >>> g = GainOverrides.from_dict({"pid": {"kp": [2.0, 3.0]}, "lqr": {"pos": 0.002}})
    >>> g.table("pid")
    {'kp': (2.0, 3.0)}
    >>> "inner" in g, g.to_dict()["lqr"]
    (False, {'pos': 0.002})
    """

    tables: tuple[tuple[str, tuple[tuple[str, GainValue], ...]], ...] = field(default=())

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], source: str = "<gains>",
                  prefix: str = "controller.") -> GainOverrides:
        """Check and build from ``{"pid": {...}, "inner": {...}, "lqr": {...}}`` (SI).

        Raises
        ------
        ControlError
            One line naming ``source`` and the key (``controller.pid.kq``) for an
            unknown table or key, or a value out of the key's bound.
        """
        known = {t.name: t for t in gain_tables()}
        out = {}
        for table, body in data.items():
            if table not in known:
                raise ControlError(f"{source}: unknown gain table {_quoted(prefix + table)} "
                                   f"(known: {', '.join(known)})")
            items = known[table].check(body, source, prefix)
            if items:  # an empty table overrides nothing
                order = known[table].key_names
                out[table] = tuple(sorted(items, key=lambda kv: order.index(kv[0])))
        # canonical order (registered tables, declared keys): equal overrides compare equal
        return cls(tuple((name, out[name]) for name in known if name in out))

    def __contains__(self, table: object) -> bool:
        return any(name == table for name, _ in self.tables)

    def table(self, name: str) -> dict[str, GainValue]:
        """The overrides of table ``name`` (empty if none)."""
        for t, items in self.tables:
            if t == name:
                return dict(items)
        return {}

    def to_dict(self) -> dict[str, dict[str, Any]]:
        """Plain nested dict (lists for the per-axis pairs), for config.toml."""
        return {name: {k: list(v) if isinstance(v, tuple) else v for k, v in items}
                for name, items in self.tables if items}

    def values(self, table: GainTable, params: RigParams) -> dict[str, GainValue]:
        """Every key of ``table``: its design default from ``params``, overridden (SI)."""
        return {**table.default_values(params), **self.table(table.name)}

    def for_controller(self, name: str,
                       params: RigParams) -> Mapping[str, Mapping[str, GainValue]]:
        """What controller ``name``'s entry point gets: ``{table: {key: value}}``, read-only."""
        return MappingProxyType({t.name: MappingProxyType(self.values(t, params))
                                 for t in controller_tables(name)})

    def inner_design(self, params: RigParams) -> InnerDesign:
        """:func:`~ballplate.control.design_inner_pid`'s design with the ``inner`` overrides."""
        from ballplate.control.design import InnerDesign, design_inner_pid

        d = design_inner_pid(params)
        over = self.table(INNER_TABLE.name)
        if not over:
            return d
        return InnerDesign(d.omega, d.zeta, d.alpha, pid_pair(self.values(INNER_TABLE, params)))


def make_controller(name: str, params: RigParams,
                    gains: GainOverrides | None = None) -> Controller:
    """Build a registered outer controller by name (``"pid"``, ``"lqr"``, ``"default"``, ...).

    Parameters
    ----------
    name : str
        A name in :data:`ballplate.registry.controllers`.
    params : RigParams
        The model every gain is derived from.
    gains : GainOverrides, optional
        Replace some of the derived gains (the rig file's ``[controller.<table>]``);
        the tables of other controllers are ignored.

    Raises
    ------
    RegistryError
        For an unknown name, listing the known ones.

    Examples
    --------
    The paper's PID with its model-derived gains, on a ball seen at (50, 50) mm
    that should go to the centre:

    >>> import numpy as np
    >>> from ballplate.control.estimate import BallEstimator
    >>> from ballplate.control.reference import Step
    >>> from ballplate.interfaces import Controller
    >>> from ballplate.model.params import RigParams
    >>> p = RigParams()
    >>> ctl = make_controller("pid", p)
    >>> ctl.name, isinstance(ctl, Controller)
    ('pid', True)
    >>> est = BallEstimator(p)
    >>> est.update(0.0, np.array([0.05, 0.05]))   # located ball, m, captured at t = 0 s
    True
    >>> tilt = ctl.update(0.03, est.estimate(0.03), Step((0.0, 0.0), (0.0, 0.0))(0.03))
    >>> tilt.round(4)   # (alpha, beta), rad: alpha > 0 rolls the ball to -y, beta < 0 to -x
    array([ 0.0361, -0.0361])
    >>> make_controller("pdi", p)
    Traceback (most recent call last):
    ...
    ballplate.errors.RegistryError: unknown controller 'pdi' (known: pid, lqr, mpc, default)
    """
    spec = controllers.spec(name)
    values = (gains or GainOverrides()).for_controller(spec.name, params)
    return spec.load()(params, values)


__all__ = [
    "DEFAULT_CONTROLLER",
    "INNER_TABLE",
    "LQR_TABLE",
    "PID_TABLE",
    "GainKey",
    "GainOverrides",
    "GainTable",
    "controller_names",
    "controller_tables",
    "gain_tables",
    "make_controller",
    "pid_keys",
    "pid_pair",
    "resolve_name",
]

"""Controller registry and the rig file's gain overrides.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

from ballplate.control.cascade import CascadePID
from ballplate.control.design import InnerDesign, design_inner_pid, design_outer_pid
from ballplate.control.lqr import LQRController, LQRWeights, design_lqr
from ballplate.control.pid import PIDGains
from ballplate.errors import ControlError
from ballplate.interfaces import Controller
from ballplate.model.params import RigParams

if TYPE_CHECKING:  # pragma: no cover
    pass




CONTROLLERS = {"pid": CascadePID, "lqr": LQRController}
DEFAULT_CONTROLLER = "lqr"
"""The best controller we have (LQR + Kalman latency compensation + feedforward)."""


# ---- gain overrides (rig file [controller.pid], [controller.inner], [controller.lqr]) --------

PID_GAIN_KEYS = ("kp", "ki", "kd", "tf", "b")
"""Keys of a PID gain table: :class:`PIDGains` fields (SI)."""
LQR_WEIGHT_KEYS = ("pos", "vel", "tilt", "integral", "input")
"""Keys of the LQR weight table: :class:`LQRWeights` fields (SI)."""
GAIN_TABLES = {"pid": PID_GAIN_KEYS, "inner": PID_GAIN_KEYS, "lqr": LQR_WEIGHT_KEYS}
"""Override tables and their keys: outer PID per axis (x, y), inner PID per axis
(alpha, beta), LQR Bryson scales."""


@dataclass(frozen=True)
class GainOverrides:
    """Gains that replace the model-derived ones (SI); what is not given keeps its design value.

    Attributes
    ----------
    pid : tuple of (str, (float, float))
        Outer PID of the cascade (controller "pid", eq. 16), per axis (x, y):
        ``kp`` rad/m, ``ki`` rad/(m s), ``kd`` rad s/m, ``tf`` s, ``b`` (-).
    inner : tuple of (str, (float, float))
        Inner plate-angle PID per axis (alpha, beta), on the plate angle:
        ``kp`` V/rad, ``ki`` V/(rad s), ``kd`` V s/rad, ``tf`` s, ``b`` (-).
        Used by the simulator and sent to the board (emulated or real) with the
        GAINS message of protocol revision 1.1; a board without that capability
        keeps its firmware's gains and the host warns (docs/protocol.md).
    lqr : tuple of (str, float)
        Bryson scales of :class:`LQRWeights` (controller "lqr", the default):
        ``pos`` m, ``vel`` m/s, ``tilt`` rad, ``integral`` m s, ``input`` rad.

    Tuples of pairs (not dicts) keep it frozen and hashable.
    """

    pid: tuple[tuple[str, tuple[float, float]], ...] = ()
    inner: tuple[tuple[str, tuple[float, float]], ...] = ()
    lqr: tuple[tuple[str, float], ...] = ()

    @classmethod
    def from_dict(cls, data: dict, source: str = "<gains>",
                  prefix: str = "controller.") -> GainOverrides:
        """Check and build from ``{"pid": {...}, "inner": {...}, "lqr": {...}}`` (SI).

        A PID value is a number (both axes) or a list of two; an LQR value a number.

        Raises
        ------
        ControlError
            One line naming ``source`` and the key (``controller.pid.kq``) for an
            unknown table or key, or a value that is not a finite number (kp, ki,
            kd, tf, b >= 0; LQR scales > 0).
        """
        out: dict[str, tuple] = {}
        for table, body in data.items():
            if table not in GAIN_TABLES:
                raise ControlError(f"{source}: unknown gain table '{prefix}{table}' "
                                   f"(known: {', '.join(GAIN_TABLES)})")
            if not isinstance(body, dict):
                raise ControlError(f"{source}: '{prefix}{table}' must be a table "
                                   f"[{prefix}{table}]")
            items = []
            for key, value in body.items():
                full = f"{prefix}{table}.{key}"
                if key not in GAIN_TABLES[table]:
                    raise ControlError(f"{source}: unknown key '{full}' "
                                       f"(known: {', '.join(GAIN_TABLES[table])})")
                items.append((key, _gain_value(source, full, value, per_axis=table != "lqr")))
            out[table] = tuple(items)
        return cls(**out)

    def to_dict(self) -> dict[str, dict]:
        """Plain nested dict (lists for the per-axis pairs), for config.toml."""
        return {name: {k: list(v) if isinstance(v, tuple) else v for k, v in getattr(self, name)}
                for name in GAIN_TABLES if getattr(self, name)}

    def outer_pid(self, params: RigParams) -> tuple[PIDGains, PIDGains]:
        """Outer PID gains per axis (x, y): :func:`design_outer_pid`'s, overridden."""
        return _override_pair((design_outer_pid(params).gains,) * 2, self.pid)

    def inner_design(self, params: RigParams) -> InnerDesign:
        """:func:`design_inner_pid`'s design with the inner gains overridden."""
        d = design_inner_pid(params)
        return InnerDesign(d.omega, d.zeta, d.alpha, _override_pair(d.gains, self.inner))

    def lqr_weights(self) -> LQRWeights:
        """:class:`LQRWeights` with the given scales replaced."""
        return LQRWeights(**dict(self.lqr))


def _gain_value(source: str, key: str, value, per_axis: bool):
    def number(v) -> bool:
        return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)

    if per_axis:
        vals = [value, value] if number(value) else value
        if not (isinstance(vals, list) and len(vals) == 2 and all(number(v) for v in vals)
                and min(vals) >= 0):
            raise ControlError(f"{source}: '{key}' must be a number >= 0 or a list of two "
                               f"(one per axis), got {value!r}")
        return (float(vals[0]), float(vals[1]))
    if not (number(value) and value > 0):
        raise ControlError(f"{source}: '{key}' must be a positive number, got {value!r}")
    return float(value)


def _override_pair(base: tuple[PIDGains, PIDGains],
                   items: tuple[tuple[str, tuple[float, float]], ...]) -> tuple[PIDGains,
                                                                             PIDGains]:
    from dataclasses import replace

    if not items:
        return base[0], base[1]
    return (replace(base[0], **{k: v[0] for k, v in items}),
            replace(base[1], **{k: v[1] for k, v in items}))


def controller_names() -> list[str]:
    """Names accepted by :func:`make_controller`."""
    return ["default", *CONTROLLERS]


def make_controller(name: str, params: RigParams,
                    gains: GainOverrides | None = None) -> Controller:
    """Build an outer controller by name: "pid" (paper), "lqr", or "default".

    Parameters
    ----------
    name : str
    params : RigParams
        The model every gain is derived from.
    gains : GainOverrides, optional
        Replace some of the derived gains (the rig file's ``[controller.pid]``,
        ``[controller.lqr]``); the tables of other controllers are ignored.

    Raises
    ------
    ControlError
        For an unknown name, listing the known ones.
    """
    key = DEFAULT_CONTROLLER if name == "default" else name
    if key not in CONTROLLERS:
        raise ControlError(f"unknown controller '{name}' (known: {', '.join(controller_names())})")
    if gains is None:
        return CONTROLLERS[key](params)
    if key == "pid":
        return CascadePID(params, gains=gains.outer_pid(params))
    if key == "lqr":
        return LQRController(params, design_lqr(params, gains.lqr_weights()))
    return CONTROLLERS[key](params)  # pragma: no cover - a controller without overrides


def resolve_name(name: str) -> str:
    """The registry key a name stands for ("default" -> the default controller)."""
    return DEFAULT_CONTROLLER if name == "default" else name



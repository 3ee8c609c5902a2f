"""Adding a controller is one class and one registration (docs/develop.md, "Adding a
controller"): a PD on the estimate, defined here, registered with its gain table, runs
through ``ballplate simulate`` and ``ballplate run --rig`` with its gains from the rig file,
and passes the conformance checker; the registries themselves."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from click.testing import CliRunner

from ballplate.cli import main
from ballplate.control.design import axis_to_tilt, ball_gain
from ballplate.control.registry import GainKey, GainTable, gain_tables, make_controller
from ballplate.errors import RegistryError
from ballplate.model.params import RigParams
from ballplate.registry import Registry, controllers, register_controller
from ballplate.rig.record import load_log, load_summary
from ballplate.rig.rigfile import load_rig, rig_template
from ballplate.testing import check_controller


# ---- the new controller: this is all a developer writes ------------------------------------
def pd_defaults(params: RigParams) -> dict[str, tuple[float, float]]:
    """PD on the ball axis ``k / s^2`` (eq. 4, small angle): closed-loop poles
    ``s^2 + 2 zeta w s + w^2`` with w = 4 rad/s, zeta = 0.9 (kp = w^2 / k, kd = 2 zeta w / k)."""
    k = ball_gain(params)
    w, zeta = 4.0, 0.9
    return {"kp": (w * w / k,) * 2, "kd": (2 * zeta * w / k,) * 2}


PD_TABLE = GainTable(
    "pd", "PD on the estimated position and velocity, per axis [x, y]",
    (GainKey("kp", "rad/m", "proportional"), GainKey("kd", "rad s/m", "derivative")),
    axes=("x", "y"), defaults=pd_defaults, owner="pd",
)


class EstimatePD:
    """``u = kp (p_ref - p) + kd (v_ref - v)`` per axis on the Kalman estimate, limited."""

    name = "pd"
    step_smooth_time = 1.0

    def __init__(self, params: RigParams, gains) -> None:
        self.kp, self.kd = gains["pd"]["kp"], gains["pd"]["kd"]
        self.lim = params.limits.tilt_command_max

    def reset(self) -> None:
        """No state to clear."""

    def update(self, t, estimate, reference) -> np.ndarray:
        e = reference.position - estimate.position
        de = reference.velocity - estimate.velocity
        ux, uy = (float(np.clip(self.kp[i] * e[i] + self.kd[i] * de[i], -self.lim, self.lim))
                  for i in (0, 1))
        return axis_to_tilt(ux, uy)


@pytest.fixture
def pd():
    """The one registration (and its removal, so other tests see the built-ins only)."""
    spec = register_controller("pd", EstimatePD, gain_tables=(PD_TABLE,),
                               description="PD on the estimate (a test's toy controller)")
    yield spec
    controllers.unregister("pd")


# ---- it runs everywhere the built-ins run -----------------------------------------------------
def test_a_registered_controller_runs_through_simulate(pd, tmp_path):
    out = tmp_path / "sim"
    r = CliRunner().invoke(main, ["simulate", "--controller", "pd", "--target", "40,-20",
                                  "--duration", "5", "--json", "--quiet", "--out", str(out)])
    assert r.exit_code == 0, r.output
    res = json.loads(r.stdout)
    assert res["controller"] == "pd"
    row = res["rows"][0]
    # a PD leaves the level offset and static friction (up to 3.5 mrad) over kp: ~1 mm
    assert max(row["error_mm"]) < 2.0, row
    assert row["settling_time_s"] is None or row["settling_time_s"] < 5.0
    log = load_log(out)
    assert np.all(np.isfinite(log["alpha_cmd_rad"])) and np.all(np.isfinite(log["beta_cmd_rad"]))


def test_its_gains_come_from_the_rig_file_table(pd, tmp_path):
    """[controller.pd] is read, checked and reaches the controller; the template shows it with
    the design's values; a bad key names the file and the table's keys."""
    P = RigParams()
    rig_path = tmp_path / "lab.toml"
    assert CliRunner().invoke(main, ["rig", "init", str(rig_path)]).exit_code == 0
    text = rig_path.read_text()
    assert "[controller.pd]" in text and "#   pd: PD on the estimate" in text
    kp0 = pd_defaults(P)["kp"][0]
    assert f"# kp = [{kp0:.6g}, {kp0:.6g}]   # rad/m, proportional" in text

    rig_path.write_text('[camera]\nbackend = "simulated"\n[board]\nbackend = "simulated"\n'
                        '[controller]\nname = "pd"\ntarget_mm = [-30, 25]\n'
                        '[controller.pd]\nkp = [3.0, 2.5]\n')
    rig = load_rig(rig_path)
    ctl = rig.controller.make_controller(rig.params())
    assert isinstance(ctl, EstimatePD)
    assert ctl.kp == (3.0, 2.5) and ctl.kd == pd_defaults(P)["kd"]  # kd keeps its design value
    assert rig.to_dict()["controller"]["gains"] == {"pd": {"kp": [3.0, 2.5]}}

    out = tmp_path / "run"
    r = CliRunner().invoke(main, ["run", "--rig", str(rig_path), "--duration", "4", "--quiet",
                                  "--out", str(out)])
    assert r.exit_code == 0, r.output
    s = load_summary(out)
    assert s["controller"] == "pd" and s["backends"] == {"camera": "simulated",
                                                         "board": "simulated"}
    log = load_log(out)
    last = log["t_s"] >= log["t_s"][-1] - 1.0
    err = [abs(log["x_m"][last].mean() + 0.030), abs(log["y_m"][last].mean() - 0.025)]
    assert max(err) < 2.5e-3, err

    rig_path.write_text('[controller]\nname = "pd"\n[controller.pd]\nki = 1.0\n')
    r = CliRunner().invoke(main, ["run", "--rig", str(rig_path), "--quiet"])
    assert r.exit_code == 2
    assert "'controller.pd.ki'" in r.output and "(known: kp, kd)" in r.output


def test_it_is_listed_and_checked_like_the_built_ins(pd):
    assert "pd" in controllers.names() and "pd" in [t.name for t in gain_tables()]
    r = CliRunner().invoke(main, ["simulate", "--target", "0,0", "--controller", "smc"])
    assert r.exit_code == 2 and "unknown controller 'smc' (known: pid, lqr, mpc, default, pd)" in (
        r.output)
    help_text = CliRunner().invoke(main, ["simulate", "--help"]).output
    assert "[pid|lqr|mpc|default|pd|policy:PATH]" in help_text
    P = RigParams()
    check_controller(make_controller("pd", P), P, again=lambda: make_controller("pd", P))


def test_after_unregistering_it_is_gone(pd):
    controllers.unregister("pd")
    with pytest.raises(RegistryError, match="unknown controller 'pd'"):
        make_controller("pd", RigParams())
    assert "[controller.pd]" not in rig_template()
    register_controller("pd", EstimatePD, gain_tables=(PD_TABLE,))  # for the fixture's teardown


# ---- the registry itself ---------------------------------------------------------------------
def test_duplicates_bad_names_and_unknown_names_raise_one_line():
    reg = Registry("gadget")
    reg.register("a", "math:sqrt", description="square root")
    with pytest.raises(RegistryError, match=r"^gadget 'a' is already registered \(known: a\)$"):
        reg.register("a", "math:cbrt")
    with pytest.raises(RegistryError, match="gadget name 'B c'"):
        reg.register("B c", "math:sqrt")
    with pytest.raises(RegistryError, match=r"^unknown gadget 'b' \(known: a\)$"):
        reg.make("b", 4.0)
    with pytest.raises(RegistryError, match="must be callable"):
        reg.register("c", 3)
    reg.register("lazy", "math:no_such_function")  # registering imports nothing
    with pytest.raises(RegistryError, match="cannot be loaded"):
        reg.make("lazy", 1.0)
    reg.alias("root", "a")
    assert reg.resolve("root") == "a" and reg.make("root", 9.0) == 3.0
    assert reg.names() == ("a", "lazy", "root") and reg.names(aliases=False) == ("a", "lazy")
    with pytest.raises(RegistryError, match="itself an alias"):
        reg.alias("r2", "root")
    reg.unregister("a")  # and its alias
    assert reg.names() == ("lazy",)


def test_listing_the_controllers_imports_no_controller_module():
    """``--controller`` choices come from names: nothing of numba, scipy or the controllers."""
    import subprocess
    import sys

    code = ("import sys; from ballplate.registry import controllers, cameras, boards; "
            "print(controllers.names(), cameras.names(), boards.names()); "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in "
            "('numba', 'scipy', 'control', 'cv2', 'serial') "
            "or m in ('ballplate.control.cascade', 'ballplate.control.lqr', "
            "'ballplate.control.mpc', "
            "'ballplate.rig.cameras', 'ballplate.rig.serial_board')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.splitlines()
    assert out[0] == ("('pid', 'lqr', 'mpc', 'default') "
                      "('opencv', 'video', 'emulated', 'simulated') "
                      "('serial', 'emulator', 'simulated', 'replay')")
    assert out[1] == "[]"


def test_gain_table_declarations_are_data():
    """What the rig-file reader and its template use: names, keys, units, bounds, defaults."""
    P = RigParams()
    tables = {t.name: t for t in gain_tables()}
    assert list(tables) == ["pid", "lqr", "mpc", "inner"]
    assert tables["pid"].axes == ("x", "y") and tables["inner"].axes == ("alpha", "beta")
    assert tables["lqr"].axes is None and all(k.strict for k in tables["lqr"].keys)
    assert [k.unit for k in tables["pid"].keys] == ["rad/m", "rad/(m s)", "rad s/m", "s", "-"]
    assert [k.unit for k in tables["inner"].keys] == ["V/rad", "V/(rad s)", "V s/rad", "s", "-"]
    for t in tables.values():
        d = t.default_values(P)
        assert list(d) == list(t.key_names)
        assert all(math.isfinite(x) for v in d.values() for x in np.atleast_1d(v))


def test_the_lqr_tables_step_time_shapes_the_reference_only():
    """``[controller.lqr] step_time`` sets the controller's ``step_smooth_time`` (the
    minimum-jerk step the loop is given) and nothing of the law: the same gain ``K`` as
    without it; its default is the controller's own (1 s), so a rig file without it
    builds the controller as before."""
    from ballplate.control.lqr import LQRController
    from ballplate.control.registry import LQR_TABLE, GainOverrides

    P = RigParams()
    assert LQR_TABLE.default_values(P)["step_time"] == LQRController.step_smooth_time == 1.0
    plain = make_controller("lqr", P)
    longer = make_controller("lqr", P, GainOverrides.from_dict({"lqr": {"step_time": 1.1}}))
    assert plain.step_smooth_time == 1.0 and longer.step_smooth_time == 1.1
    assert "step_smooth_time" not in vars(plain)  # the class's value, untouched
    np.testing.assert_array_equal(plain.K, longer.K)
    with pytest.raises(Exception, match="step_time"):
        GainOverrides.from_dict({"lqr": {"step_time": 0.0}})

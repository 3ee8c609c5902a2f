"""ballplate.config: one metadata-driven reader and writer for parameter and rig files.

Bad input names the file and the dotted key, in one line; files written are read back
identically (fixed cases and a hypothesis property over random values within the declared
bounds); the rig template is generated from the metadata and loads back to the defaults.
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass, replace
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ballplate import BallParams, CameraParams, ImperfectionParams, RatesParams, RigParams
from ballplate.config import (
    NONNEGATIVE,
    POSITIVE,
    Bounds,
    documented,
    dumps,
    field_specs,
    from_dict,
    load,
    loads,
    param,
    section,
    to_dict,
)
from ballplate.control.registry import GainOverrides, gain_tables
from ballplate.errors import ParamsError, RigFileError, UserError
from ballplate.rig.rigfile import (
    AxesConfig,
    ControllerConfig,
    RigConfig,
    SafetyConfig,
    dump_rig,
    load_rig,
    rig_from_dict,
    rig_template,
    save_rig,
)

DOCS = Path(__file__).resolve().parents[1] / "docs"


# ---- bad input: one line naming the file and the key -------------------------------------
RIG_CASES = [
    # unknown keys, with a suggestion where one is close
    ('[board]\nprot = "/dev/ttyUSB0"\n', "unknown key 'board.prot'", "did you mean 'board.port'"),
    ("[camera]\nlatency = 30\n", "unknown key 'camera.latency'",
     "did you mean 'camera.latency_ms'"),
    ('nmae = "lab"\n', "unknown top-level key 'nmae'", "did you mean 'name'"),
    ("[limit]\ntilt_deg = 5\n", "unknown section 'limit'", "did you mean 'limits'"),
    ("[camera.extra]\nx = 1\n", "unknown table 'camera.extra'", "known: source, backend, fps"),
    ("[controller]\nkp = 1.0\n", "unknown key 'controller.kp'", "[controller.pid]"),
    # wrong types
    ('[board]\nwatchdog_ms = "soon"\n', "'board.watchdog_ms' must be a number", "got 'soon'"),
    ("[board]\nbaud = 9600.0\n", "'board.baud' must be a whole number", "got 9600.0"),
    ("[camera]\nsource = true\n", "'camera.source' must be a string or a whole number",
     "got True"),
    ("[camera]\ncalibration = 3\n", "'camera.calibration' must be a string", "got 3"),
    ("[axes]\nsign = [1, true]\n", "'axes.sign'[1] must be a number", "got True"),
    ("[axes]\noffset_deg = 0.5\n", "'axes.offset_deg' must be a list of 2 numbers",
     "one per axis [alpha, beta]"),
    # bounds, in the file's unit
    ("[camera]\nfps = 0\n", "'camera.fps' must be > 0 frames/s", "got 0"),
    ("[camera]\nlatency_ms = -1\n", "'camera.latency_ms' must be >= 0 ms", "got -1"),
    ("[limits]\ntilt_deg = 30.5\n", "'limits.tilt_deg' must be in (0, 30] deg", "got 30.5"),
    ("[camera]\nwidth = 0\n", "'camera.width' must be >= 1 px", "got 0"),
    ("[controller]\nduration_s = -2\n", "'controller.duration_s' must be >= 0 s", "got -2"),
    ("[axes]\nsign = [1, 0]\n", "'axes.sign'[1] must be one of 1, -1", "got 0"),
    ('[controller]\nname = "lqx"\n',
     "'controller.name' must be one of 'pid', 'lqr', 'mpc', 'default'", "did you mean 'lqr'"),
    # not finite
    ("[camera]\nfps = nan\n", "'camera.fps' must be finite", "got nan"),
    ("[controller]\ntarget_mm = [0, inf]\n", "'controller.target_mm'[1] must be finite",
     "got inf"),
    ("[limits]\nbudget = -inf\n", "'limits.budget' must be finite", "got -inf"),
    ("[camera]\nfps = 1" + "0" * 400 + "\n", "'camera.fps' must be finite", "got 1000"),
    # a section that is not a table
    ("camera = 5\n", "'camera' must be a table [camera]", "got 5"),
    ("name = 3\n", "'name' must be a string", "got 3"),
    # gain tables (read by GainOverrides)
    ("[controller.gains]\nkp = 1.0\n", "unknown gain table 'controller.gains'", "known: pid"),
    ("[controller.lqr]\npos = nan\n", "'controller.lqr.pos' must be a positive number",
     "got nan"),
]


@pytest.mark.parametrize(("text", "what", "hint"), RIG_CASES)
def test_bad_rig_file_names_the_file_the_key_and_the_fix(tmp_path, text, what, hint):
    p = tmp_path / "lab.toml"
    p.write_text(text)
    with pytest.raises(RigFileError) as info:
        load_rig(p)
    msg = str(info.value)
    assert msg.startswith(f"{p}: ") and what in msg and hint in msg, msg
    assert "\n" not in msg and info.value.exit_code == 2


PARAMS_CASES = [
    ("[motor]\nresistence = 2.0\n", "unknown key 'motor.resistence'",
     "did you mean 'motor.resistance'"),
    ("[imperfection]\nbacklash = 0\n", "unknown section 'imperfection'",
     "did you mean 'imperfections'"),
    ("gg = 9.8\n", "unknown top-level key 'gg'", "did you mean 'g'"),
    ("[ball]\nradius = [0.01]\n", "'ball.radius' must be a number", "got [0.01]"),
    ("[encoder]\nlines = true\n", "'encoder.lines' must be a whole number", "got True"),
    ("[imperfections]\nencoder_quantisation = 0\n",
     "'imperfections.encoder_quantisation' must be true or false", "got 0"),
    ("[ball]\nradius = 0\n", "'ball.radius' must be > 0 m", "got 0"),
    ("[motor]\ngear_efficiency = 1.2\n", "'motor.gear_efficiency' must be in (0, 1]", "got 1.2"),
    ("[encoder]\nquadrature = 3\n", "'encoder.quadrature' must be one of 1, 2, 4", "got 3"),
    ("[imperfections]\nbacklash = -0.001\n", "'imperfections.backlash' must be >= 0 rad",
     "got -0.001"),
    ("g = nan\n", "'g' must be finite", "got nan"),
    ("[camera]\nprojection = [[1, 2, 3, 4], [1, 2, 3, 4], [1, 2, inf, 4]]\n",
     "'camera.projection'[2][2] must be finite", "got inf"),
    ("[camera]\nprojection = [[1, 2, 3, 4], [1, 2, 3, 4]]\n",
     "'camera.projection' must be a list of 3 lists of 4 numbers", "got [[1, 2, 3, 4]"),
    ("rates = [1000, 500]\n", "'rates' must be a table [rates]", "got [1000, 500]"),
    ("[rates]\ninner_hz = 300\n", "rates.physics_hz = 1000", "rates.inner_hz = 300"),
]


@pytest.mark.parametrize(("text", "what", "hint"), PARAMS_CASES)
def test_bad_params_file_names_the_file_the_key_and_the_fix(tmp_path, text, what, hint):
    p = tmp_path / "params.toml"
    p.write_text(text)
    with pytest.raises(ParamsError) as info:
        RigParams.load_toml(p)
    msg = str(info.value)
    assert msg.startswith(f"{p}: ") and what in msg and hint in msg, msg
    assert "\n" not in msg and not isinstance(info.value, RigFileError)


def test_negative_values_pass_only_where_the_bounds_allow_them():
    assert RigParams.from_dict({"imperfections": {"level_offset": [-1e-3, 2e-3]}}) \
        .imperfections.level_offset == (-1e-3, 2e-3)
    assert rig_from_dict({"axes": {"offset_deg": [-1.5, 0.0]}}).axes.offset == (
        math.radians(-1.5), 0.0)
    lax = {sp.name for sp in field_specs(ImperfectionParams) if sp.may_be_negative}
    assert lax == {"level_offset", "motor_gain_error"}


def test_byte_order_mark_and_empty_files_are_accepted(tmp_path):
    p = tmp_path / "bom.toml"
    p.write_bytes("\ufeff[camera]\nfps = 25\n".encode())
    assert load_rig(p).camera.fps == 25.0
    p.write_bytes("\ufeff[ball]\nradius = 0.02\n".encode())
    assert RigParams.load_toml(p).ball.radius == 0.02
    for text in ("", "\n\n", "# only a comment\n", "\ufeff"):
        p.write_text(text, encoding="utf-8")
        assert load_rig(p) == replace(RigConfig(), source=str(p))
        assert RigParams.load_toml(p) == RigParams()


def test_unreadable_files_name_the_file(tmp_path):
    p = tmp_path / "latin1.toml"
    p.write_bytes('name = "caf\xe9"\n'.encode("latin-1"))
    with pytest.raises(RigFileError, match=re.escape(f"{p}: not UTF-8 text")):
        load_rig(p)
    with pytest.raises(RigFileError, match="cannot read the rig file"):
        load_rig(tmp_path)  # a folder
    with pytest.raises(ParamsError, match=re.escape(f"{tmp_path / 'none.toml'}: cannot read")):
        RigParams.load_toml(tmp_path / "none.toml")
    p.write_text("[camera\n")
    with pytest.raises(RigFileError, match="not valid TOML"):
        load_rig(p)


def test_cli_reports_a_bad_params_file_in_one_line(tmp_path):
    from click.testing import CliRunner

    from ballplate.cli import main

    p = tmp_path / "p.toml"
    p.write_text("[ball]\nradius = -0.01\n")
    r = CliRunner().invoke(main, ["calibrate", "--simulate", "--params", str(p)])
    assert r.exit_code == 2, r.output
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert lines == [f"ballplate: error: {p}: 'ball.radius' must be > 0 m, got -0.01"]


# ---- units: converted once, at the edge ----------------------------------------------------
def test_file_units_are_converted_to_si():
    rig = rig_from_dict({"camera": {"latency_ms": 25, "timeout_ms": 1500},
                         "board": {"watchdog_ms": 200},
                         "axes": {"offset_deg": [1.0, -2.0]},
                         "limits": {"tilt_deg": 8, "tilt_rate_deg_s": 90, "ball_lost_ms": 250},
                         "controller": {"target_mm": [40, -20], "start_mm": [-5, 0],
                                        "duration_s": 3}})
    assert rig.camera.latency == 25 / 1000 and rig.camera.timeout == 1.5
    assert rig.board.watchdog == 0.2 and rig.limits.ball_lost == 0.25
    assert rig.axes.offset == (math.pi / 180, -2 * math.pi / 180)
    assert rig.limits.tilt_max == pytest.approx(8 * math.pi / 180, rel=1e-15)
    assert rig.limits.tilt_rate_max == pytest.approx(math.pi / 2, rel=1e-15)
    assert rig.controller.target == (0.04, -0.02) and rig.controller.start == (-0.005, 0.0)
    assert rig.controller.duration == 3.0
    d = to_dict(rig)
    assert d["camera"]["latency_ms"] == 25 and d["limits"]["tilt_rate_deg_s"] == 90
    assert d["controller"]["target_mm"] == [40, -20]


def test_writer_picks_the_shortest_decimal_that_reads_back_exactly():
    (sp,) = [s for s in field_specs(SafetyConfig) if s.name == "tilt_rate_max"]
    for si in (3.0, 0.1, math.radians(171.9), 1e-9, 12345.678):
        v = sp.from_si(si)
        assert sp.to_si(v) == si
        assert sp.to_si(float(f"{v!r}")) == si
    assert sp.from_si(math.radians(90.0)) == 90.0  # a round number stays round
    (lat,) = [s for s in field_specs(ControllerConfig) if s.name == "target"]
    assert lat.from_si(0.05) == 50.0


# ---- round trips ---------------------------------------------------------------------------
def _params_cases():
    p = RigParams()
    return [p, p.ideal(),
            p.replace(ball=BallParams(radius=0.02, mass=0.01, inertia_ratio=2 / 3),
                      rates=RatesParams(physics_hz=2000.0, inner_hz=1000.0),
                      camera=replace(CameraParams(), fps=25.0, width=320,
                                     projection=((1.5, 0, 0, 1), (0, -2.5, 0, 2),
                                                 (0, 0, 1e-3, 1.0))),
                      imperfections=replace(ImperfectionParams(), level_offset=(-2e-3, 4e-3),
                                            encoder_quantisation=False))]


@pytest.mark.parametrize("comments", [True, False])
def test_params_round_trip_through_files_and_dicts(tmp_path, comments):
    for p in _params_cases():
        text = dumps(p, comments=comments)
        assert loads(RigParams, text) == p
        assert RigParams.from_dict(to_dict(p)) == p
        path = tmp_path / "p.toml"
        p.save_toml(path)
        assert RigParams.load_toml(path) == p
        assert load(RigParams, path) == p


def _custom_rig(source: str) -> RigConfig:
    gains = GainOverrides.from_dict({"pid": {"kp": [0.9, 1.1], "b": 1.0},
                                     "inner": {"ki": [0.0, 1.5]}, "lqr": {"input": 0.02}})
    return RigConfig(
        name="lab \"rig\" 2", source=source,
        camera=replace(RigConfig().camera, source="1", fps=29.97, latency=0.0421, width=1280,
                       calibration="calib/c.json"),
        board=replace(RigConfig().board, port="/dev/ttyACM0", baud=57600, watchdog=0.25),
        axes=AxesConfig(sign=(-1.0, 1.0), offset=(math.radians(0.35), math.radians(-1.2))),
        limits=SafetyConfig(tilt_max=math.radians(7.5), tilt_rate_max=2.5, ball_lost=0.8,
                            budget=0.9),
        controller=ControllerConfig(name="pid", target=(0.04, -0.02), start=(-0.01, 0.0),
                                    trajectory="circle:30,8", duration=0.0, params="p.toml",
                                    gains=gains))


def test_rig_round_trip_through_files_and_dicts(tmp_path):
    path = tmp_path / "lab.toml"
    rig = _custom_rig(str(path))
    for comments in (True, False):
        path.write_text(dump_rig(rig, comments=comments))
        assert load_rig(path) == rig
    save_rig(rig, path)
    assert load_rig(path) == rig
    assert rig_from_dict(to_dict(rig), source=str(path)) == rig
    text = path.read_text()
    assert 'port = "/dev/ttyACM0"' in text and "kp = [0.9, 1.1]" in text
    assert "(ms, > 0; default 300.0)" in text  # a changed value shows its default


def test_generated_template_loads_to_the_defaults_and_documents_every_key(tmp_path):
    text = rig_template()
    p = tmp_path / "rig.toml"
    p.write_text(text)
    assert load_rig(p) == replace(RigConfig(), source=str(p))
    assert dump_rig(RigConfig()).splitlines()[2:] == text.splitlines()[3:]  # same body
    lines = text.splitlines()
    for sec in field_specs(RigConfig):
        if sec.is_section:
            start = lines.index(f"[{sec.key}]")
            for sp in field_specs(type(sec.default)):
                if sp.tables is not None:
                    continue
                i = next(i for i, ln in enumerate(lines)
                         if i > start and ln.startswith(f"{sp.key} = "))
                j = next(j for j in range(i, 0, -1) if not lines[j - 1].startswith("#"))
                note = " ".join(ln[2:] for ln in lines[j:i])
                assert sp.doc.split()[0] in note, sp.key  # its description, above it
                if sp.shown_unit:
                    assert f"({sp.shown_unit}" in note, sp.key  # and its unit
                if sp.bounds is not None:
                    assert sp.bounds.describe(sp.fmt_si) in note, sp.key
    for table in gain_tables():
        assert f"[controller.{table.name}]" in lines


def test_template_gain_tables_follow_the_params_they_are_derived_from():
    from ballplate.control.design import design_outer_pid

    heavy = RigParams().replace(ball=BallParams(radius=0.02, mass=0.26, inertia_ratio=2 / 3))
    kp = design_outer_pid(heavy).gains.kp
    assert f"# kp = [{kp:.6g}, {kp:.6g}]" in rig_template(heavy)
    assert kp != design_outer_pid(RigParams()).gains.kp


def test_docs_list_every_rig_file_key():
    doc = (DOCS / "rig.md").read_text()
    for sec in field_specs(RigConfig):
        if not sec.in_file:
            continue
        if not sec.is_section:
            assert f"`{sec.key}`" in doc, sec.key
            continue
        for sp in field_specs(type(sec.default)):
            if sp.tables is None:
                assert f"`{sec.key}.{sp.key}`" in doc, f"{sec.key}.{sp.key}"


# ---- the machinery on a small declaration ---------------------------------------------------
@documented
@dataclass(frozen=True)
class _Inner:
    """A nested table."""

    gap: float = param(0.002, unit="m", file_unit="mm", key="gap_mm", bounds=NONNEGATIVE,
                       doc="gap", source="assumption: a test")


@documented
@dataclass(frozen=True)
class _Outer:
    """A small file."""

    speed: float = param(1.0, unit="rad/s", file_unit="deg/s", key="speed_deg_s",
                         bounds=Bounds(0.0, 2.0, lo_open=True, hi_open=True), doc="speed")
    count: int = param(3, unit="1", bounds=Bounds(1, 9), doc="how many")
    mode: str = param("a", choices=("a", "b"), doc="mode")
    inner: _Inner = section(_Inner, doc="the inner table")


def test_bounds_open_and_closed_ends():
    b = Bounds(0.0, 2.0, lo_open=True, hi_open=True)
    assert [v in b for v in (0.0, 1e-300, 1.999, 2.0)] == [False, True, True, False]
    assert [v in Bounds(1, 9) for v in (0, 1, 9, 10)] == [False, True, True, False]
    assert 0.0 in NONNEGATIVE and 0.0 not in POSITIVE and -1e-300 not in NONNEGATIVE
    assert (Bounds(hi=5).describe(), Bounds().describe()) == ("<= 5", "any value")
    with pytest.raises(UserError, match=r"'speed_deg_s' must be in \(0, 114.592\) deg/s"):
        from_dict(_Outer, {"speed_deg_s": 180.0}, source="f")
    with pytest.raises(UserError, match=r"'count' must be in \[1, 9\]"):
        from_dict(_Outer, {"count": 10})
    with pytest.raises(UserError, match=r"'inner.gap_mm' must be >= 0 mm"):
        from_dict(_Outer, {"inner": {"gap_mm": -0.5}})


def test_errors_take_the_callers_class():
    with pytest.raises(RigFileError):
        from_dict(_Outer, {"mode": "c"}, error=RigFileError)
    with pytest.raises(ParamsError) as info:
        from_dict(_Outer, {"mode": "c"})
    assert type(info.value) is ParamsError


def test_declarations_are_checked_and_documented():
    with pytest.raises(ValueError, match="no conversion"):
        param(1.0, unit="m", file_unit="furlong", doc="x")
    with pytest.raises(ValueError, match="bare TOML key"):
        param(1.0, unit="m", key="a key", doc="x")
    assert "speed : float\n    speed, rad/s, in (0, 2), file key ``speed_deg_s`` in deg/s." \
        in _Outer.__doc__
    assert "Source: assumption: a test." in _Inner.__doc__
    assert dumps(_Outer(), comments=False) == (
        'speed_deg_s = 57.29577951308232\ncount = 3\nmode = "a"\n\n[inner]\ngap_mm = 2.0\n')


# ---- property: every valid value round-trips -----------------------------------------------
def _scalar(sp, default):
    allowed = sp.allowed()
    if allowed is not None:
        return st.sampled_from(allowed)
    if isinstance(default, bool):
        return st.booleans()
    if isinstance(default, int):
        b = sp.bounds or Bounds()
        return st.integers(min_value=None if b.lo is None else int(b.lo) + int(b.lo_open),
                           max_value=None if b.hi is None else int(b.hi) - int(b.hi_open))
    if isinstance(default, float):
        b = sp.bounds or Bounds()
        lo = -1e12 if b.lo is None else sp.from_si(b.lo)
        hi = 1e12 if b.hi is None else sp.from_si(b.hi)
        files = st.floats(min_value=lo, max_value=hi, allow_nan=False, allow_infinity=False,
                          allow_subnormal=False)  # values as a user writes them
        return files.map(sp.to_si).filter(lambda v: v in b)
    return st.text(max_size=20)


def _value(sp, default):
    if isinstance(default, tuple):
        return st.tuples(*(_value(sp, d) for d in default))
    return _scalar(sp, default)


def _config(cls, **fixed):
    kw = {}
    for sp in field_specs(cls):
        if sp.name in fixed:
            kw[sp.name] = fixed[sp.name]
        elif not sp.in_file or sp.tables is not None:
            continue
        elif sp.is_section:
            kw[sp.name] = _config(type(sp.default))
        else:
            kw[sp.name] = _value(sp, sp.default)
    return st.builds(cls, **kw)


_gain_pair = st.tuples(*[st.floats(0, 1e6, allow_subnormal=False)] * 2)
_GAIN_KEYS = {t.name: t.key_names for t in gain_tables()}


def _overrides(pid, inner, lqr) -> GainOverrides:
    """Overrides in the registered table order (the order the rig file is written in)."""
    given = {"pid": {k: list(v) for k, v in pid.items()}, "inner": {k: list(v)
             for k, v in inner.items()}, "lqr": lqr}
    return GainOverrides.from_dict({t.name: given[t.name] for t in gain_tables()
                                    if t.name in given})


_gains = st.builds(
    _overrides,
    st.dictionaries(st.sampled_from(_GAIN_KEYS["pid"]), _gain_pair),
    st.dictionaries(st.sampled_from(_GAIN_KEYS["inner"]), _gain_pair),
    st.dictionaries(st.sampled_from(_GAIN_KEYS["lqr"]),
                    st.floats(1e-9, 1e6, allow_subnormal=False)))


@st.composite
def _rigs(draw):
    rig = draw(_config(RigConfig, controller=_config(ControllerConfig, gains=_gains),
                       source=st.just("random.toml"),
                       faults=st.sampled_from(["", "push:vx=200@5", "drop@8+1; stall:motor=2@3"
                                               "+0.5"])))
    # backends picked from source and port; the simulated camera needs the emulated board
    rig = replace(rig, camera=replace(rig.camera, backend="auto"),
                  board=replace(rig.board, backend="auto"))
    if rig.camera.source == "sim":
        rig = replace(rig, board=replace(rig.board, port="emulator"))
    return rig


@st.composite
def _params(draw):
    inner = float(draw(st.integers(1, 2000)))
    rates = RatesParams(physics_hz=inner * draw(st.integers(1, 8)), inner_hz=inner)
    fps = inner / draw(st.integers(1, 20))
    return draw(_config(RigParams, rates=st.just(rates),
                        camera=_config(CameraParams, fps=st.just(fps))))


@settings(max_examples=60, deadline=None, derandomize=True)
@given(rig=_rigs(), comments=st.booleans())
def test_any_valid_rig_file_round_trips(rig, comments):
    assert rig_from_dict(tomllib.loads(dump_rig(rig, comments=comments)),
                         source="random.toml") == rig
    assert rig_from_dict(to_dict(rig), source="random.toml") == rig


@settings(max_examples=40, deadline=None, derandomize=True)
@given(p=_params(), comments=st.booleans())
def test_any_valid_params_file_round_trips(p, comments):
    assert loads(RigParams, dumps(p, comments=comments)) == p

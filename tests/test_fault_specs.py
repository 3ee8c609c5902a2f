"""Fault specs (ballplate.faults): parsing, round trips, one-line errors, the registry."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from ballplate.errors import FaultSpecError, UserError
from ballplate.faults import FaultArg, fault_help, parse_fault, parse_faults, to_si
from ballplate.registry import faults, register_fault

DOCS = Path(__file__).resolve().parents[1] / "docs" / "faults.md"


@pytest.mark.parametrize("text", [
    "push:vx=200@5", "push:vx=-150.5,vy=20@0", "latency:ms=120@3+1.5", "drop@10+0.5",
    "drop:fraction=0.3@1+2", "occlusion:size=60@2+1", "lighting:gain=0.4@7",
    "lighting@7+2", "serial-loss@4+0.25", "garbage:bytes=8,corrupt=0.1@3+1",
    "stall:motor=2@1+1",
])
def test_text_is_the_spec_back(text):
    spec = parse_fault(text)
    assert spec.text() == text
    again = parse_fault(spec.text())
    assert again == spec  # the same kind, times and SI arguments


def test_arguments_are_si_with_defaults_filled_in():
    s = parse_fault("push:vy=-50@5")
    assert dict(s.args) == {"vx": 0.0, "vy": -0.05}  # m/s
    assert s.t_s == 5.0 and s.duration_s is None and s.t_end_s == 5.0
    s = parse_fault("latency@3+1.5")
    assert s.args["ms"] == pytest.approx(0.1) and s.t_end_s == 4.5  # s
    assert parse_fault("lighting@7").t_end_s == math.inf  # without +D it stays
    assert to_si(250.0, "mm/s") == 0.25 and to_si(40.0, "ms") == 0.04


def test_spaces_and_several_specs():
    specs = parse_faults(" drop @ 10+1 ; push: vx = 100 @2 ;")
    assert [s.text() for s in specs] == ["push:vx=100@2", "drop@10+1"]
    assert parse_faults(["stall@3+1", "push@1"])[0].kind == "push"


@pytest.mark.parametrize("text, says", [
    ("", "KIND"), ("push", "KIND"), ("@3", "KIND"), ("push@", "not a number"),
    ("push@soon", "not a number"), ("push@-1", ">= 0"), ("push@nan", "finite"),
    ("push@1+2", "instant"), ("drop@1", "duration"), ("drop@1+0", "> 0"),
    ("drop@1+-2", "> 0"), ("nope@1", "unknown kind 'nope'"),
    ("push:vz=1@1", "unknown argument 'vz'"), ("push:vx@1", "vx=VALUE"),
    ("push:vx=fast@1", "not a number"), ("push:vx=inf@1", "finite"),
    ("push:vx=1e9@1", "within"), ("stall:motor=1.5@1+1", "whole number"),
    ("stall:motor=3@1+1", "within"), ("push:vx=1,vx=2@1", "twice"),
    ("drop:fraction=0@1+1", "fraction must be > 0"), ("serial-loss:x=1@1+1", "known: none"),
])
def test_a_bad_spec_is_one_line_naming_it(text, says):
    with pytest.raises(FaultSpecError) as err:
        parse_fault(text)
    msg = str(err.value)
    assert isinstance(err.value, UserError)
    assert "\n" not in msg and says in msg
    assert msg.startswith(f"fault {text.strip()!r}")


def test_every_kind_declares_its_arguments_and_is_documented():
    doc = DOCS.read_text()
    assert faults.names()  # the built-ins are registered on first use
    for name in faults.names(aliases=False):
        meta = faults.metadata(name)
        assert faults.spec(name).description
        assert meta["duration"] in ("required", "optional", "none")
        assert all(isinstance(a, FaultArg) and a.help for a in meta["args"])
        assert f"`{name}`" in doc, f"docs/faults.md does not describe {name}"
        for a in meta["args"]:
            assert f"`{a.name}`" in doc
        t = 2.0
        assert parse_fault(meta["example"].format(t=t)).t_s == t  # the example parses
    assert len(fault_help()) == len(faults.names(aliases=False))


def test_a_new_kind_is_one_registration():
    class Nudge:
        def __init__(self, spec, seed=0):
            self.spec = spec

        def begin(self, rig):
            rig.plant.push((0.0, self.spec.args["dv"]))
            return "nudged"

        def end(self, rig):
            return "done"

    register_fault("nudge-test", Nudge, duration="none", example="nudge-test:dv=10@{t}",
                   description="a test nudge",
                   args=(FaultArg("dv", "mm/s", 5.0, "velocity added along y"),))
    try:
        spec = parse_fault("nudge-test:dv=40@0.1")
        assert spec.args["dv"] == pytest.approx(0.04)
        from ballplate import RigParams, SimulatedRig

        rig = SimulatedRig(RigParams(), seed=0, render=False)
        inj = rig.inject_faults([spec])
        frames = [rig.read() for _ in range(10)]
        assert frames[-1].truth["ball_vel"][1] == pytest.approx(0.04, abs=5e-3)
        assert [a.kind for a in inj.alarms] == ["fault", "fault_cleared"]
    finally:
        faults.unregister("nudge-test")
    with pytest.raises(FaultSpecError):
        parse_fault("nudge-test@1")


def test_parsing_loads_no_simulator_and_no_io_library():
    import subprocess
    import sys

    code = ("import sys; from ballplate.faults import parse_fault; parse_fault('push:vx=1@2'); "
            "print(sorted(m for m in ('cv2', 'matplotlib', 'serial', 'numba', "
            "'ballplate.rig.simulated', 'ballplate.model.sim') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert out.strip() == "[]"

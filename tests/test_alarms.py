"""Alarms: raised by the loop, kept in the run folder as they happen, listed in the summary."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from ballplate.alarms import KINDS, AlarmLog
from ballplate.loop import Loop, TruthLocator
from ballplate.rig.record import ALARMS_NAME, RunRecorder, load_summary

SRC = Path(__file__).resolve().parents[1] / "src" / "ballplate"


def test_bad_kind_refused():
    with pytest.raises(ValueError, match="lower-case"):
        AlarmLog().raise_alarm(0.0, "Ball Lost", "x")


def test_every_raised_kind_is_documented():
    raised = set()
    for f in SRC.rglob("*.py"):
        text = f.read_text()
        raised |= set(re.findall(r'raise_alarm\([^,]+,\s*"([a-z0-9_]+)"', text))
        raised |= set(re.findall(r'\.alarm\(\s*"([a-z0-9_]+)"', text))
    assert raised, "no alarm raised anywhere"
    assert raised <= set(KINDS), sorted(raised - set(KINDS))


class _Blind:
    """Locator that sees the truth except between two run times (an occlusion)."""

    def __init__(self, t_off: float, t_on: float) -> None:
        self.inner = TruthLocator(seed=3)
        self.t_off, self.t_on = t_off, t_on

    def roi(self, pos, tilt):
        return None

    def locate(self, frame, tilt, predicted_uv=None):
        from ballplate.loop import Sighting

        if self.t_off <= frame.t_capture < self.t_on:
            return Sighting(False, reason="occluded")
        return self.inner.locate(frame, tilt, predicted_uv)


def test_loop_raises_lost_and_found_into_the_run_folder(tmp_path):
    from ballplate import RigParams, SimulatedRig, Step, make_controller

    p = RigParams()
    rig = SimulatedRig(p, seed=0, ball_pos=(0.0, 0.0), render=False)
    rec = RunRecorder(tmp_path / "r", plots=False)
    loop = Loop(rig, rig, make_controller("default", p), _Blind(1.0, 2.0), p, recorder=rec)
    res = loop.run(Step((0.0, 0.0), (0.0, 0.0)), duration=3.5, log=rec.path)
    # the file holds each alarm as raised, before the recorder is closed
    lines = [json.loads(x) for x in (rec.path / ALARMS_NAME).read_text().splitlines()]
    # (a ball at rest from the start can also bring a camera_latency alarm: the latency
    # bank's start-up choice, see docs/control.md; this test is about lost and found)
    lines = [a for a in lines if a["kind"] != "camera_latency"]
    assert [a["kind"] for a in lines] == ["ball_lost", "ball_found"]
    t_lost, t_found = lines[0]["t_s"], lines[1]["t_s"]
    assert 1.0 < t_lost < 2.0 and 2.0 <= t_found < 2.2
    # the alarm time is the loop's t_s of the frame that raised it
    t = res["t_s"]
    assert np.any(np.isclose(t, t_lost)) and np.any(np.isclose(t, t_found))
    def lost_found(alarms):
        return [a for a in alarms if a["kind"] != "camera_latency"]

    assert lost_found(res.meta["alarms"]) == lines
    assert res.meta["alarm_count"] == len(res.meta["alarms"])
    rec.close({"status": res.status})
    summary = load_summary(rec.path)
    assert lost_found(summary["alarms"]) == lines
    assert summary["alarm_count"] == len(summary["alarms"]) == res.meta["alarm_count"]


def test_no_alarm_file_for_a_quiet_run(tmp_path):
    from ballplate import RigParams, SimulatedRig, Step, make_controller

    p = RigParams()
    rig = SimulatedRig(p, seed=0, ball_pos=(0.0, 0.0), render=False)
    with RunRecorder(tmp_path / "r", plots=False) as rec:
        Loop(rig, rig, make_controller("default", p), TruthLocator(seed=1), p,
             recorder=rec).run(Step((0.0, 0.0), (0.0, 0.0)), duration=0.5)
    assert not (rec.path / ALARMS_NAME).exists()
    assert load_summary(rec.path)["alarms"] == []

"""Run folders: config, per-frame CSV flushed as it goes, summary, plots, video."""

from __future__ import annotations

import datetime as dt
import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
import tomllib

import numpy as np
import pytest

from ballplate.rig.record import RecordError, RunRecorder, load_log, load_summary, run_dir_name


def test_run_dir_name_and_default_folder(tmp_path):
    assert run_dir_name("table 2/pid!", dt.datetime(2026, 1, 2, 3, 4, 5)) == (
        "20260102-030405-table_2_pid"
    )
    a = RunRecorder(root=tmp_path, name="x", plots=False)
    b = RunRecorder(root=tmp_path, name="x", plots=False)  # same second: a new folder
    assert a.path != b.path and a.path.parent == b.path.parent == tmp_path
    a.close()
    b.close()


def test_rows_are_on_disk_before_close(tmp_path):
    rec = RunRecorder(tmp_path / "run", config={"rig": {"port": "x", "gain": (1.0, 2.0)}},
                      plots=False)
    for i in range(5):
        rec.write({"t": i * 0.02, "x_m": 0.001 * i, "found": i % 2 == 0})
        log = load_log(rec.path)  # read back by another reader while the run goes on
        assert len(log["t"]) == i + 1
    assert log["found"].tolist() == [1, 0, 1, 0, 1]
    cfg = tomllib.loads((rec.path / "config.toml").read_text())
    assert cfg == {"rig": {"port": "x", "gain": [1.0, 2.0]}}
    rec.close({"status": "ok", "rms": math.nan})
    s = load_summary(rec.path)
    assert s["status"] == "ok" and s["frames_logged"] == 5 and s["rms"] is None


def test_columns_fixed_by_first_row(tmp_path):
    rec = RunRecorder(tmp_path / "r", plots=False)
    rec.write({"a": 1.0, "b": 2.0})
    rec.write({"a": 3.0, "c": 9.0})
    rec.close()
    log = load_log(rec.path)
    assert log["a"].tolist() == [1.0, 3.0]
    assert math.isnan(log["b"][1])
    assert load_summary(rec.path)["dropped_columns"] == ["c"]


def test_a_row_is_written_by_column_whatever_its_key_order(tmp_path):
    # rows with the first row's keys in its order take the recorder's short path; one
    # in another order, a missing key or numpy/bool values take the general one: the
    # text of a value is the same either way (repr of the Python float, bools as 0/1)
    rec = RunRecorder(tmp_path / "r", plots=False)
    rec.write({"t": 0.1, "x": -0.0, "n": 3, "f": math.nan})
    rec.write({"x": 1e-05, "t": 0.30000000000000004, "f": math.inf, "n": 4})
    rec.write({"t": np.float64(0.1), "x": np.float32(0.5), "n": np.int64(5), "f": True})
    rec.write({"t": 2.0, "n": 6})
    rec.write({"t": 1e16, "x": 1.5, "n": -7, "f": -math.inf})
    assert (rec.path / "log.csv").read_bytes() == (   # each row on disk once written
        b"t,x,n,f\n0.1,-0.0,3,nan\n0.30000000000000004,1e-05,4,inf\n0.1,0.5,5,1\n"
        b"2.0,,6,\n1e+16,1.5,-7,-inf\n")
    rec.close()
    assert "dropped_columns" not in load_summary(rec.path)


def test_existing_run_is_not_overwritten(tmp_path):
    RunRecorder(tmp_path / "r", plots=False).close()
    with pytest.raises(RecordError, match="already holds a run"):
        RunRecorder(tmp_path / "r")


def test_truncated_last_line_is_dropped(tmp_path):
    p = tmp_path / "log.csv"
    p.write_text("t,x_m\n0.0,1.0\n0.02,2.0\n0.04,3.")
    log = load_log(p)
    assert log["t"].tolist() == [0.0, 0.02] and log["x_m"].tolist() == [1.0, 2.0]
    with pytest.raises(RecordError, match="cannot read"):
        load_log(tmp_path / "nope")


def test_sigkill_loses_at_most_the_last_row(tmp_path):
    out = tmp_path / "killed"
    code = textwrap.dedent(f"""
        import itertools, sys
        from ballplate.rig.record import RunRecorder
        rec = RunRecorder({str(out)!r}, plots=False)
        for i in itertools.count():
            rec.write({{"i": i, "twice": 2.0 * i, "pad": "x" * 200}})
    """)
    proc = subprocess.Popen([sys.executable, "-c", code])
    log_path = out / "log.csv"
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        if log_path.exists() and log_path.stat().st_size > 200_000:
            break
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    log = load_log(out)
    n = len(log["i"])
    assert n > 500
    assert log["i"].tolist() == list(range(n))  # every row up to the last, none garbled
    assert np.array_equal(log["twice"], 2.0 * log["i"])
    lines = log_path.read_text().split("\n")
    assert len(lines) - 2 <= n <= len(lines) - 1  # at most the line being written is lost


def test_video_has_every_frame(tmp_path):
    cv2 = pytest.importorskip("cv2")
    rec = RunRecorder(tmp_path / "v", video=True, fps=25, plots=False)
    rng = np.random.default_rng(3)
    for _ in range(4):
        patch = rng.integers(0, 255, size=(48, 64), dtype=np.uint8)
        rec.write_frame(patch, origin=(100, 50), detection_uv=(130.0, 70.0),
                        target_uv=(140.0, 80.0), size=(320, 240), text="t=0")
    rec.close()
    cap = cv2.VideoCapture(str(rec.path / "video.avi"))
    n = 0
    while True:
        ok, img = cap.read()
        if not ok:
            break
        n += 1
        assert img.shape == (240, 320, 3)
        assert img[200, 300].max() < 30  # outside the patch and the caption: black
    assert n == 4


def test_summary_json_is_valid_even_with_numpy_values(tmp_path):
    rec = RunRecorder(tmp_path / "s", plots=False)
    rec.write({"t": 0.0})
    rec.close({"mean": np.float64(1.5), "n": np.int64(3), "xy": np.array([1.0, 2.0])})
    data = json.loads((rec.path / "summary.json").read_text())
    assert data["mean"] == 1.5 and data["n"] == 3 and data["xy"] == [1.0, 2.0]


def test_rows_of_floats_and_ints_are_written_as_each_value_alone_would_be(tmp_path):
    """The one-pass text of a row of Python floats and ints is the per-value text
    (``repr``; nan, inf, -0.0, tiny and huge values), and a row with other types (bool,
    numpy scalars, None, str) still goes value by value."""
    from ballplate.rig.record import _fmt

    rows = [{"a": 0.1, "b": math.nan, "c": -math.inf, "d": 3, "e": -0.0},
            {"a": 5e-324, "b": 1e300, "c": math.inf, "d": -7, "e": 2.0 ** 70},
            {"a": True, "b": np.float64(0.25), "c": np.int64(4), "d": None, "e": "x"},
            {"a": np.float32(0.1), "b": np.nan, "c": np.bool_(False), "d": 1.5}]
    rec = RunRecorder(tmp_path / "r", plots=False)
    for row in rows:
        rec.write(row)
    rec.close()
    want = "a,b,c,d,e\n" + "".join(",".join(_fmt(r.get(c)) for c in "abcde") + "\n"
                                   for r in rows)
    assert (tmp_path / "r" / "log.csv").read_text() == want
    assert want.splitlines()[1:3] == ["0.1,nan,-inf,3,-0.0",
                                      "5e-324,1e+300,inf,-7,1.1805916207174113e+21"]
    assert want.splitlines()[3:] == ["1,0.25,4,,x", "0.10000000149011612,nan,0,1.5,"]

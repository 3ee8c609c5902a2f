"""Ctrl-C during simulate / experiment table2 / demo, and a disk that fills during a run."""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from click.testing import CliRunner

from ballplate.cli import main
from ballplate.rig import record

SRC = Path(__file__).resolve().parents[1] / "src"


def _interrupt(args: list[str], watch: Path, lines: int = 4) -> subprocess.CompletedProcess:
    """Run ``python -m ballplate ARGS``, send SIGINT once ``watch`` has ``lines`` lines."""
    env = {**os.environ, "PYTHONPATH": f"{SRC}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    p = subprocess.Popen([sys.executable, "-m", "ballplate", *args], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, env=env)
    while p.poll() is None:
        if watch.exists() and watch.read_text().count("\n") >= lines:
            break
        time.sleep(0.02)
    assert p.poll() is None, "the command ended before it could be interrupted"
    p.send_signal(signal.SIGINT)
    out, err = p.communicate()
    return subprocess.CompletedProcess(args, p.returncode, out, err)


def test_sigint_during_simulate_keeps_the_log_and_says_stopped(tmp_path):
    out = tmp_path / "s"
    r = _interrupt(["simulate", "--target", "50,50", "--duration", "60", "--quiet",
                    "--out", str(out)], out / "log.csv")
    assert r.returncode == 0, r.stderr   # as `run`: Ctrl-C stops on request, exit 0
    assert r.stdout.splitlines() == [r.stdout.strip()]   # one line
    assert r.stdout.startswith("stopped by SIGINT") and str(out) in r.stdout
    assert "Aborted" not in r.stderr and "Traceback" not in r.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "stopped" and summary["exit_code"] == 0
    rows = (out / "log.csv").read_text().splitlines()
    assert summary["frames_logged"] == len(rows) - 1 >= 3
    assert (out / "config.toml").exists() and (out / "path.png").exists()


def test_sigint_during_table2_keeps_the_completed_rows(tmp_path):
    out = tmp_path / "t2"
    r = _interrupt(["experiment", "table2", "--quiet", "--out", str(out)],
                   out / "run2" / "log.csv")   # run1 done, run2 under way
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == f"stopped by SIGINT: 1 of 3 runs completed; run folder {out}"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "stopped" and summary["completed"] == 1
    assert [row["target_mm"] for row in summary["rows"]] == [[50.0, 50.0]]
    assert (out / "fig6.png").exists()
    assert json.loads((out / "run2" / "summary.json").read_text())["status"] == "stopped"
    assert not (out / "run3").exists()


def test_sigint_before_the_first_table2_row_says_nothing_completed(tmp_path):
    out = tmp_path / "t2"
    r = _interrupt(["experiment", "table2", "--quiet", "--out", str(out)],
                   out / "run1" / "log.csv")
    assert r.returncode == 0, r.stderr
    assert "0 of 3 runs completed" in r.stdout and str(out) in r.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "stopped" and summary["rows"] == [] and not summary["figure"]
    assert not (out / "fig6.png").exists()


def test_sigint_during_demo_writes_what_completed(tmp_path, monkeypatch):
    from ballplate import experiments

    real = experiments.simulate
    calls = []

    def simulate(*a, **k):   # the fourth run (the second controller's first) is interrupted
        calls.append(1)
        if len(calls) == 4:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(experiments, "simulate", simulate)
    from ballplate.vision.camera import Camera

    # no calibration run here (speed): the runs are handed the rig's camera explicitly
    monkeypatch.setattr(experiments, "calibrated_camera",
                        lambda p, s: (Camera.from_params(p), "test: the rig's camera"))
    out = tmp_path / "demo"
    r = CliRunner().invoke(main, ["demo", "--quiet", "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert r.stdout.strip() == f"stopped by SIGINT: 3 of 6 runs completed; run folder {out}"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "stopped" and summary["completed"] == 3
    assert [run["controller"] for run in summary["runs"]] == ["pid"]
    assert summary["figures"] == ["fig6_pid.png"] and (out / "fig6_pid.png").exists()


class _FullDisk:
    """A log file on a disk that fills after ``n`` writes (ENOSPC)."""

    def __init__(self, f, n: int) -> None:
        self.f, self.n = f, n

    def write(self, s: str) -> int:
        self.n -= 1
        if self.n < 0:
            raise OSError(errno.ENOSPC, "No space left on device")
        return self.f.write(s)

    def flush(self) -> None:
        self.f.flush()

    def close(self) -> None:
        self.f.close()


@pytest.fixture
def full_disk(monkeypatch):
    orig = record.RunRecorder.__init__

    def init(self, *a, **k):
        orig(self, *a, **k)
        self._file = _FullDisk(self._file, 20)   # header + 19 rows

    monkeypatch.setattr(record.RunRecorder, "__init__", init)


@pytest.mark.parametrize("cmd", [["run", "--duration", "3"], ["simulate", "--target", "50,50"]])
def test_disk_full_while_logging_ends_the_run_naming_the_file(tmp_path, full_disk, cmd):
    out = tmp_path / "r"
    r = CliRunner().invoke(main, [*cmd, "--quiet", "--out", str(out)])
    assert r.exit_code == 1
    assert r.stdout == ""
    err = r.stderr.strip()
    assert err.startswith(f"ballplate: failed: {out / 'log.csv'}: cannot write "
                          "(No space left on device)") and str(out) in err
    assert "\n" not in err and "Errno" not in err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "error" and summary["exit_code"] == 1
    assert summary["frames_logged"] == 19
    assert len((out / "log.csv").read_text().splitlines()) == 20   # what could be written
    if cmd[0] == "run":   # the plate was levelled, and the line says so
        assert summary["level_at_end"] is True and "plate levelled" in err


@pytest.mark.parametrize("cmd", [["run", "--duration", "2"],
                                 ["simulate", "--target", "50,50", "--duration", "2"]])
def test_a_plot_that_cannot_be_written_is_reported(tmp_path, monkeypatch, cmd):
    from ballplate import plots

    real = plots._save

    def save(fig, path):
        if path.name == "tilt_t.png":
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return real(fig, path)

    monkeypatch.setattr(plots, "_save", save)
    out = tmp_path / "r"
    r = CliRunner().invoke(main, [*cmd, "--quiet", "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert f"ballplate: warning: plots not written: {out / 'tilt_t.png'}" in r.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["plots_missing"] == ["tilt_t.png"]
    assert "No space left on device" in summary["plot_error"]
    if cmd[0] == "run":   # the last line does not say "completed" alone
        assert "plots missing (tilt_t.png)" in r.stdout


def test_run_whose_summary_cannot_be_written_is_not_completed(tmp_path, monkeypatch):
    real = record.RunRecorder._write_summary

    def write_summary(self, summary):
        real(self, summary)
        self._write_failed(record.SUMMARY_NAME, OSError(errno.EROFS, "Read-only file system"))

    monkeypatch.setattr(record.RunRecorder, "_write_summary", write_summary)
    out = tmp_path / "r"
    r = CliRunner().invoke(main, ["run", "--duration", "2", "--quiet", "--out", str(out)])
    assert r.exit_code == 1 and r.stdout == ""
    assert r.stderr.startswith(f"ballplate: failed: {out / 'summary.json'}: cannot write "
                               "(Read-only file system)")

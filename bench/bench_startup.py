"""Benchmark of start-up (issue 8, item 9): how soon a user sees something.

* ``ballplate --help``: wall time of the whole process, median of 7.
* ``ballplate simulate``: time from starting the process until its run folder's
  ``log.csv`` holds the first frame's row, second run (the simulated
  calibration cached on disk, numba's compiled kernels cached), median of 5.
  Measured from outside, as a user sees it: the log is written as the run goes,
  and this polls it every 2 ms.

Run: ``python bench/bench_startup.py`` (or ``make bench``).
"""

from __future__ import annotations

import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _table import print_table

BIN = Path(sys.executable).with_name("ballplate")


def _help_time() -> float:
    t0 = time.perf_counter()
    subprocess.run([str(BIN), "--help"], check=True, capture_output=True)
    return time.perf_counter() - t0


def _first_frame_time(out: Path, env: dict[str, str]) -> float:
    if out.exists():
        shutil.rmtree(out)
    t0 = time.perf_counter()
    proc = subprocess.Popen([str(BIN), "simulate", "--target", "50,50", "--duration", "2",
                             "--quiet", "--out", str(out)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    log = out / "log.csv"
    t_first = float("nan")
    while proc.poll() is None:
        try:
            with open(log, encoding="utf-8") as f:
                if sum(1 for _ in f) >= 2:  # header + one frame
                    t_first = time.perf_counter() - t0
                    break
        except OSError:
            pass
        time.sleep(0.002)
    proc.wait()
    if proc.returncode != 0:
        raise RuntimeError(f"simulate exited {proc.returncode}")
    if t_first != t_first:  # finished between two polls: the log was complete at exit
        t_first = time.perf_counter() - t0
    return t_first


def main() -> None:
    helps = [_help_time() for _ in range(7)]
    tmp = Path(tempfile.mkdtemp(prefix="ballplate-bench-startup-"))
    env = dict(os.environ, BALLPLATE_CACHE_DIR=str(tmp / "cache"), MPLBACKEND="Agg")
    cold = _first_frame_time(tmp / "run", env)  # fills the cache
    warm = [_first_frame_time(tmp / "run", env) for _ in range(5)]
    shutil.rmtree(tmp, ignore_errors=True)
    help_s, warm_s = statistics.median(helps), statistics.median(warm)
    print_table([
        ("ballplate --help, whole process", f"{help_s:.2f} s", "<= 0.5 s", help_s <= 0.5),
        ("simulate: first frame logged, first run (cold cache)", f"{cold:.2f} s", "-", None),
        ("simulate: first frame logged, second run", f"{warm_s:.2f} s", "<= 2 s", warm_s <= 2.0),
    ])

if __name__ == "__main__":
    main()

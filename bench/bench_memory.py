"""Memory benchmark (issue 8 item 6): peak RSS of long runs against short ones.

Runs ``ballplate simulate`` (camera in the loop) and ``ballplate run`` (the
simulator through the rig session: pacing, timing columns) as a user does, each
in a fresh process, for 10 s and for the issue's 1,800 s, and prints a table:
what was measured | figure | target.  Before the single result type a 1,800 s
``simulate`` peaked at 529 MB against 283 MB for 10 s (every frame's row kept
as a dict, about 0.65 GB per simulated hour).
Memory per simulated hour is the peak growth divided by the extra simulated
time; with the rows streamed to the run log it should stay near zero (the
growth is bounded, not proportional to the run length).

Run as ``python bench/bench_memory.py`` (about 10-15 min: an hour of simulated
time with rendering).
"""

from __future__ import annotations

import os

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
from pathlib import Path  # noqa: E402

from _table import pin_one_core, print_table  # noqa: E402

SHORT_S = 10.0
LONG_S = 1800.0
BUDGET_MB = 30.0

# the CLI in a fresh process, then its own peak RSS (ru_maxrss is KiB on Linux)
_WRAPPER = """
import json, resource, runpy, sys
sys.argv = ["ballplate", *sys.argv[1:]]
try:
    runpy.run_module("ballplate", run_name="__main__")
except SystemExit as exc:
    code = exc.code
print(json.dumps({"code": code, "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
                  / 1024}), file=sys.stderr)
"""


def _peak_mb(command: str, duration: float) -> float:
    """Peak RSS (MiB) of ``ballplate <command> --duration D`` in a fresh process."""
    src = Path(__file__).resolve().parents[1] / "src"
    env = {**os.environ, "MPLBACKEND": "Agg",
           "PYTHONPATH": os.pathsep.join([str(src), os.environ.get("PYTHONPATH", "")])}
    extra = ["--target", "50,50"]
    with tempfile.TemporaryDirectory() as tmp:
        out = subprocess.run([sys.executable, "-c", _WRAPPER, command, *extra, "--duration",
                              f"{duration:g}", "--quiet", "--out", str(Path(tmp) / "run")],
                             env=env, capture_output=True, text=True, check=False)
    res = json.loads(out.stderr.strip().splitlines()[-1])
    if res["code"] not in (0, None):
        raise RuntimeError(f"ballplate {command} failed: {out.stderr.strip()[-300:]}")
    return float(res["peak_mb"])


def main() -> None:
    pin_one_core()
    rows: list[tuple[str, str, str, bool]] = []
    for command in ("simulate", "run"):
        short = _peak_mb(command, SHORT_S)
        long = _peak_mb(command, LONG_S)
        growth = long - short
        per_hour = growth * 3600.0 / (LONG_S - SHORT_S)
        rows.append((f"ballplate {command}: peak RSS, {SHORT_S:g} s run / {LONG_S:g} s run",
                     f"{short:.0f} / {long:.0f} MB", f"+ < {BUDGET_MB:.0f} MB",
                     growth < BUDGET_MB))
        rows.append((f"ballplate {command}: memory per simulated hour (peak growth / extra "
                     "simulated time)", f"{per_hour:.1f} MB/h", f"~0 (< {BUDGET_MB:.0f} MB)",
                     growth < BUDGET_MB))
    print_table(rows, figure="figure")


if __name__ == "__main__":
    main()

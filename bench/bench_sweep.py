"""Sweep throughput (issue 12): samples per second on 1 and 2 local workers, same spec.

Each sample is a closed-loop run on a drawn plant (fast path, the paper's Table 2 move
(0, 0) -> (40, -20) mm, 4 s).  One worker runs in this process; two run in a spawn process
pool (their start-up, numba's cache load, counts against them).  Prints the median of
``REPEATS`` timings, and the load average before and after: the machine may be shared,
and a second worker cannot run faster than the spare core allows.  Run as
``python bench/bench_sweep.py``.
"""

from __future__ import annotations

import os

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import statistics  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

from _table import print_table  # noqa: E402

SAMPLES = 16
REPEATS = 3


def _spec():
    from ballplate.sweep import spec_from_dict

    return spec_from_dict({
        "sweep": {"controller": "lqr", "moves": [[0, 0, 40, -20]], "duration_s": 4.0,
                  "samples": SAMPLES},
        "params": {"camera.latency": {"uniform": [0.02, 0.08]},
                   "imperfections.rolling_resistance": {"uniform": [0.5, 3.0],
                                                        "relative": True}}})


def _rate(workers: int) -> float:
    """Samples per second of one whole sweep (a fresh folder each time)."""
    from ballplate.sweep import run_sweep

    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        run_sweep(_spec(), d, workers=workers)
        return SAMPLES / (time.perf_counter() - t0)


def main() -> None:
    from ballplate.sweep import run_sample

    run_sample(_spec(), __import__("ballplate").RigParams(), 0)  # compile / load the caches
    load0 = os.getloadavg()
    one = statistics.median(_rate(1) for _ in range(REPEATS))
    two = statistics.median(_rate(2) for _ in range(REPEATS))
    load1 = os.getloadavg()
    print(f"load average (1, 5, 15 min) before {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}, "
          f"after {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}; {os.cpu_count()} cores")
    print_table([
        ("sweep, 1 worker (in process), samples/s", f"{one:.2f}", "(reference)", None),
        ("sweep, 2 workers (process pool), samples/s", f"{two:.2f}", "(reference)", None),
        ("speed-up, 2 workers / 1", f"{two / one:.2f}x", ">= 1.8x", two / one >= 1.8),
    ])


if __name__ == "__main__":
    main()

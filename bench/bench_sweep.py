"""Sweep throughput (issue 12): samples per second on 1 and 2 local workers, same spec.

Each sample is a closed-loop run on a drawn plant per move (fast path, the paper's three
Table 2 moves, 6 s each).  One worker runs in this process; two run in a spawn process
pool.  Throughput is read in the steady state, over the second half of the samples (a
worker's start-up, importing the package and loading numba's cache, about 5-10 s, is
reported apart).  One- and two-worker sweeps alternate, and the speed-up is the median
of each pair's ratio (the host's speed drifts between sweeps); prints the medians of
``REPEATS`` sweeps each, and the load average before and after: the machine may be
shared, and a second worker cannot run faster than the spare core allows.  Run as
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

SAMPLES = 32
REPEATS = 5
DURATION_S = 6.0


def _spec():
    from ballplate.sweep import spec_from_dict

    return spec_from_dict({
        "sweep": {"controller": "lqr", "moves": "table2", "duration_s": DURATION_S,
                  "samples": SAMPLES},
        "params": {"camera.latency": {"uniform": [0.02, 0.08]},
                   "imperfections.rolling_resistance": {"uniform": [0.5, 3.0],
                                                        "relative": True}}})


def _rate(workers: int) -> tuple[float, float]:
    """Samples per second over the second half of one sweep (a fresh folder), and the time
    to the first finished sample, s."""
    from ballplate.sweep import run_sweep

    stamps: list[float] = []
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        run_sweep(_spec(), d, workers=workers, progress=lambda n: stamps.append(
            time.perf_counter()))
    half = SAMPLES // 2
    return (SAMPLES - half) / (stamps[-1] - stamps[half - 1]), stamps[0] - t0


def main() -> None:
    from ballplate.sweep import run_sample

    run_sample(_spec(), __import__("ballplate").RigParams(), 0)  # compile / load the caches
    load0 = os.getloadavg()
    # interleaved (1, 2, 1, 2, ...): the host's speed drifts between sweeps by more than
    # the ratio's target margin, so each pair is measured in the same spell
    r1, r2 = [], []
    for _ in range(REPEATS):
        r1.append(_rate(1))
        r2.append(_rate(2))
    one = statistics.median(r[0] for r in r1)
    two = statistics.median(r[0] for r in r2)
    ratios = sorted(b[0] / a[0] for a, b in zip(r1, r2, strict=True))
    speedup = statistics.median(ratios)
    first1 = statistics.median(r[1] for r in r1)
    first2 = statistics.median(r[1] for r in r2)
    load1 = os.getloadavg()
    print(f"load average (1, 5, 15 min) before {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}, "
          f"after {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}; {os.cpu_count()} cores")
    print_table([
        ("sweep, 1 worker (in process), samples/s", f"{one:.2f}", "(reference)", None),
        ("sweep, 2 workers (process pool), samples/s", f"{two:.2f}", "(reference)", None),
        (f"speed-up, 2 workers / 1 (median of {REPEATS} pairs; {ratios[0]:.2f}-"
         f"{ratios[-1]:.2f}x)", f"{speedup:.2f}x", ">= 1.8x", speedup >= 1.8),
        ("first sample done, 1 worker / 2 workers (start-up), s",
         f"{first1:.1f} / {first2:.1f}", "(reference)", None),
    ])


if __name__ == "__main__":
    main()

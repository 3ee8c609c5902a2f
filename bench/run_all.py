"""Run every benchmark in bench/ and print their tables (``make bench``).

Each ``bench/bench_*.py`` has a ``main()`` that prints a table:
what was measured | figure (median) | target.  Then the soak runs, short
(``bench/soak.py --short``; the simulated hour is ``make soak``).  Benchmarks
run on one core (the numba and BLAS thread counts are pinned to 1 here).
"""

from __future__ import annotations

import os

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import importlib.util  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402


def main() -> int:
    here = Path(__file__).resolve().parent
    failures = 0
    for path in sorted(here.glob("bench_*.py")):
        print(f"\n=== {path.name} ===", flush=True)
        spec = importlib.util.spec_from_file_location(path.stem, path)
        module = importlib.util.module_from_spec(spec)
        t0 = time.perf_counter()
        try:
            spec.loader.exec_module(module)
            module.main()
        except Exception as exc:  # a broken benchmark must not hide the others
            failures += 1
            print(f"{path.name}: FAILED: {type(exc).__name__}: {exc}", flush=True)
        print(f"({path.name}: {time.perf_counter() - t0:.1f} s)", flush=True)
    # the soak, short (the hour: `make soak`, python bench/soak.py)
    print("\n=== soak.py --short ===", flush=True)
    spec = importlib.util.spec_from_file_location("soak", here / "soak.py")
    module = importlib.util.module_from_spec(spec)
    t0 = time.perf_counter()
    try:
        spec.loader.exec_module(module)
        failures += module.main(["--short"]) != 0
    except Exception as exc:
        failures += 1
        print(f"soak.py: FAILED: {type(exc).__name__}: {exc}", flush=True)
    print(f"(soak.py --short: {time.perf_counter() - t0:.1f} s)", flush=True)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())

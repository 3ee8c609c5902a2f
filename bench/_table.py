"""What every benchmark shares: the table it prints, and running on one core."""

from __future__ import annotations

import os
from collections.abc import Sequence


def print_table(rows: Sequence[tuple[str, str, str, bool | None]],
                figure: str = "figure (median)") -> None:
    """Print ``(what, figure, target, met)`` rows; ``met`` None leaves the column empty."""
    w = max(len(r[0]) for r in rows)
    fw = max(len(figure), *(len(r[1]) for r in rows))
    tw = max(len("target"), *(len(r[2]) for r in rows))
    print(f"{'what was measured':<{w}} | {figure:>{fw}} | {'target':>{tw}} | met")
    print("-" * (w + fw + tw + 12))
    for what, fig, target, ok in rows:
        met = "" if ok is None else ("yes" if ok else "NO")
        print(f"{what:<{w}} | {fig:>{fw}} | {target:>{tw}} | {met}")


def pin_one_core() -> None:
    """Run this process on one core (the figures are quoted per core); no-op where unsupported."""
    if hasattr(os, "sched_setaffinity"):
        try:
            os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
        except OSError:
            pass

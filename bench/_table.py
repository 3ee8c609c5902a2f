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


def scaled(target: float, scale: float | None, time_target: bool = False) -> float | None:
    """``target`` on this host: a speed target times ``scale``, a wall-time target over it.

    >>> scaled(20000.0, 0.5), scaled(10.0, 0.5, time_target=True), scaled(1.0, None)
    (10000.0, 20.0, None)
    """
    if scale is None:
        return None
    return target / scale if time_target else target * scale

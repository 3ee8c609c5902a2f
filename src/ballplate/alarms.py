"""Alarms: what happened during a run, said at the instant it happened.

An alarm is ``{"t_s", "kind", "message"}``: the run time (s from the run's
start, the loop's delivery-time clock ``t_s``), a short machine-readable kind
and one line for the user.  The loop raises them (ball lost, ball found again),
so do the fault injector, the drift watch and the detector checks.  A run
folder keeps every alarm in ``alarms.jsonl`` (one JSON object a line, flushed
as it is raised, so a crash loses none) and the first :data:`SUMMARY_LIMIT` in
``summary.json`` under ``"alarms"`` (with ``"alarm_count"``).

Kinds in use are listed in :data:`KINDS` with their meaning; a new kind is
added there (``tests/test_alarms.py`` checks that every kind raised by the
package is documented).

Examples
--------
>>> log = AlarmLog()
>>> a = log.raise_alarm(2.5, "ball_lost", "ball lost at (10.0, 20.0) mm")
>>> a.to_json()
{'t_s': 2.5, 'kind': 'ball_lost', 'message': 'ball lost at (10.0, 20.0) mm'}
>>> len(log), log.kinds()
(1, ['ball_lost'])
>>> seen = []
>>> log = AlarmLog(sink=seen.append)    # e.g. a run folder's alarms.jsonl
>>> _ = log.raise_alarm(1.0, "fault", "push 200 mm/s")
>>> seen[0].kind
'fault'
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

KINDS: dict[str, str] = {
    "ball_lost": "the estimator declared the ball lost (no sighting for its coast time)",
    "ball_found": "the ball was seen again after being lost",
    "ball_not_found": "the ball was not found for the set time (the run fails)",
    "ball_size": "the ball's measured image size disagrees with the rig file",
    "camera_moved": "the plate features moved in the image: the camera was knocked",
    "camera_corrected": "the camera pose was re-estimated after a move",
    "fault": "an injected fault started (simulator fault injection)",
    "fault_cleared": "an injected fault ended",
    "recovered": "the ball was back on target (or the plate level) after a fault",
    "latency": "the capture-to-command latency went beyond its limit",
    "camera_latency": "the estimator measured a camera latency other than the believed one "
    "and uses it from now on",
    "frames_dropped": "frames did not arrive in time",
    "board": "the motor board link: lost replies, garbage, reconnection",
    "motor": "a motor did not follow its command (stall)",
}
"""Alarm kinds and what each means."""

SUMMARY_LIMIT = 1000
"""At most this many alarms are copied into ``summary.json`` (all are in ``alarms.jsonl``)."""

_KIND_RE = re.compile(r"^[a-z][a-z0-9_]*$")


@dataclass(frozen=True)
class Alarm:
    """One alarm.

    Attributes
    ----------
    t_s : float
        Run time the alarm was raised at, s (the loop's ``t_s``: delivery time).
    kind : str
        One of :data:`KINDS`.
    message : str
        One line for the user.

    Examples
    --------
    >>> Alarm(5.02, "fault", "push (200, 0) mm/s").to_json()["t_s"]   # s
    5.02
    """

    t_s: float
    kind: str
    message: str

    def to_json(self) -> dict[str, Any]:
        """``{"t_s", "kind", "message"}`` (t_s None when not finite)."""
        t = float(self.t_s)
        return {"t_s": t if math.isfinite(t) else None, "kind": self.kind,
                "message": self.message}


class AlarmLog:
    """The alarms of one run, in the order raised.

    Parameters
    ----------
    sink : callable, optional
        ``sink(alarm)`` called for every alarm as it is raised (a run folder's
        ``RunRecorder.write_alarm``).
    on_alarm : callable, optional
        A second callback (a live view, a warning printer).

    Examples
    --------
    >>> log = AlarmLog(on_alarm=lambda a: print(f"{a.t_s:.2f} s {a.kind}: {a.message}"))
    >>> _ = log.raise_alarm(3.0, "ball_lost", "ball lost")
    3.00 s ball_lost: ball lost
    >>> [a.kind for a in log.of_kind("ball_lost")]
    ['ball_lost']
    """

    def __init__(self, sink: Callable[[Alarm], Any] | None = None,
                 on_alarm: Callable[[Alarm], Any] | None = None) -> None:
        self._alarms: list[Alarm] = []
        self.sink = sink
        self.on_alarm = on_alarm

    def raise_alarm(self, t_s: float, kind: str, message: str) -> Alarm:
        """Record an alarm and pass it on; returns it.

        Raises
        ------
        ValueError
            ``kind`` is not lower-case words joined by ``_``.
        """
        if not _KIND_RE.match(kind):
            raise ValueError(f"alarm kind {kind!r}: use lower-case words joined by '_'")
        alarm = Alarm(float(t_s), kind, " ".join(str(message).split()))
        self._alarms.append(alarm)
        if self.sink is not None:
            self.sink(alarm)
        if self.on_alarm is not None:
            self.on_alarm(alarm)
        return alarm

    def __len__(self) -> int:
        return len(self._alarms)

    def __iter__(self) -> Iterator[Alarm]:
        return iter(self._alarms)

    @property
    def alarms(self) -> tuple[Alarm, ...]:
        """Every alarm so far, oldest first."""
        return tuple(self._alarms)

    def kinds(self) -> list[str]:
        """The kinds raised, in order, each once."""
        return list(dict.fromkeys(a.kind for a in self._alarms))

    def of_kind(self, kind: str) -> list[Alarm]:
        """The alarms of one kind, oldest first."""
        return [a for a in self._alarms if a.kind == kind]

    def to_json(self, limit: int | None = SUMMARY_LIMIT) -> list[dict[str, Any]]:
        """The first ``limit`` alarms (all with None) as JSON objects."""
        items = self._alarms if limit is None else self._alarms[:limit]
        return [a.to_json() for a in items]


__all__ = ["KINDS", "SUMMARY_LIMIT", "Alarm", "AlarmLog"]

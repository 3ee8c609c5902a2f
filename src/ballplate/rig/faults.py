"""Faults injected into the simulated rig, and the injector that schedules them.

:class:`FaultInjector` takes :class:`ballplate.faults.FaultSpec` s and hooks into a
:class:`ballplate.rig.simulated.SimulatedRig` (its ``faults`` attribute, its board's
and its frame clock's; each hook is one ``if ... is not None`` when no fault is
injected, so a run without faults is unchanged, bit for bit):

* every inner tick (``SimulatedBoard.step``): faults begin and end on schedule
  (``fault`` and ``fault_cleared`` alarms) and may change the motor voltages;
* every frame (``SimulatedRig.read``): frames that are never delivered, what the
  scene shows (an occluded ball), the renderer's lighting and occluder;
* frame delivery (``FrameClock.delivery_tick``): extra latency, known ahead;
* every command and reply over the in-process link (``command_tilt``,
  ``measured_tilt``): lost or garbled through the real protocol decoder.

What the system notices comes from what it can observe: the loop raises
``ball_lost``/``ball_found``, ``latency``, ``frames_dropped`` and ``motor``
(``ballplate.loop.Loop``); the host side of the in-process link raises
``board`` when a command gets no reply or the decoder skips garbage.  The
injector judges ``recovered`` from the logged rows (``observe``): the ball
within :data:`RECOVER_BAND` of its reference for :data:`RECOVER_HOLD`, or the
plate level with the ball lost.

The kinds are registered in :data:`ballplate.registry.faults` at the end of this
module (``docs/faults.md``); a new kind is one :func:`ballplate.registry.register_fault`.

Examples
--------
>>> from ballplate import RigParams, SimulatedRig
>>> rig = SimulatedRig(RigParams(), seed=0, render=False)
>>> inj = rig.inject_faults(["push:vx=100@0.1"])
>>> frames = [rig.read() for _ in range(10)]   # 0.2 s
>>> [a.kind for a in inj.alarms]
['fault', 'fault_cleared']
>>> round(float(frames[-1].truth["ball_vel"][0]), 2)   # m/s: pushed
0.1
"""

from __future__ import annotations

import math
import sys
from collections.abc import Iterable
from typing import Any

import numpy as np

from ballplate import units
from ballplate.alarms import AlarmLog
from ballplate.errors import FaultSpecError
from ballplate.faults import (
    DURATION_NONE,
    DURATION_OPTIONAL,
    FaultArg,
    FaultSpec,
    fault_meta,
    parse_fault,
)
from ballplate.registry import faults, register_fault

RECOVER_BAND = 0.005
"""The ball is back on target within this distance of its reference, m (assumption:
twice the Table 2 settling band, 2 mm, plus the camera's noise)."""
RECOVER_HOLD = 0.5
"""... held for this long, s (assumption: longer than an overshoot through the band)."""
LEVEL_TOL = 2e-3
"""With the ball lost, the plate counts as level within this tilt per axis, rad (the
session's settle-level tolerance)."""
WATCHDOG = 0.3
"""Watchdog the host asks of the board when a link fault is injected, s (the rig file's
``board.watchdog_ms`` default)."""
LINK_OK_TIME = 0.5
"""The host's link layer reports the board answering again after this long without a lost
command, s (one ``board`` alarm per bad spell, not one per lost command)."""
STATUS_TRACKING, STATUS_LOST = 1.0, 3.0  # ballplate.loop.STATUS_CODES


class _Entry:
    """One scheduled fault: its spec, its implementation and what happened to it."""

    def __init__(self, spec: FaultSpec, fault: Any, tick_dt: float) -> None:
        self.spec, self.fault = spec, fault
        self.begin_tick = int(math.ceil(spec.t_s / tick_dt - 1e-9))
        end = spec.t_end_s
        self.end_tick = int(math.ceil(end / tick_dt - 1e-9)) if math.isfinite(end) else None
        self.record: dict[str, Any] = {"fault": spec.text(), "kind": spec.kind,
                                       "t_s": spec.t_s, "t_end_s": None,
                                       "recovered_t_s": None, "recover_s": None}
        self.ok_since: float | None = None
        self.watch_from = math.inf  # rig time recovery is judged from, s


def _judge(watch: list[_Entry], row: dict[str, float], alarms: AlarmLog) -> None:
    """Recovery from one logged row, for the faults in ``watch`` (removed once recovered)."""
    t = row["t_s"]
    x, y = row["x_m"], row["y_m"]
    if not (math.isfinite(x) and math.isfinite(y)):
        x, y = row["x_est_m"], row["y_est_m"]
    on_target = (row["status"] == STATUS_TRACKING
                 and math.hypot(x - row["x_ref_m"], y - row["y_ref_m"]) < RECOVER_BAND)
    level = (row["status"] == STATUS_LOST and abs(row["alpha_rad"]) < LEVEL_TOL
             and abs(row["beta_rad"]) < LEVEL_TOL)
    for e in list(watch):
        if t < e.watch_from:
            continue
        if not (on_target or level):
            e.ok_since = None
            continue
        if e.ok_since is None:
            e.ok_since = t
        if t - e.ok_since >= RECOVER_HOLD:
            watch.remove(e)
            e.record["recovered_t_s"] = e.ok_since
            e.record["recover_s"] = e.ok_since - e.watch_from
            what = (f"ball within {units.m_to_mm(RECOVER_BAND):.0f} mm of its target"
                    if on_target else "plate level with the ball lost")
            alarms.raise_alarm(t, "recovered", f"{e.spec.text()}: {what} "
                               f"{e.record['recover_s']:.2f} s after "
                               + ("it ended" if e.end_tick is not None else "it began"))


class FaultInjector:
    """Schedules faults on a :class:`~ballplate.rig.simulated.SimulatedRig` and raises alarms.

    Parameters
    ----------
    rig : SimulatedRig
    specs : iterable of FaultSpec or str
        The faults (strings are parsed with :func:`ballplate.faults.parse_fault`).
    seed : int
        Seeds random drops and garbage (fault ``i`` gets its own stream).

    Attributes
    ----------
    alarms : AlarmLog
        Where alarms go: the loop's once it attached it, else a log of its own.
    records : list of dict
        Per fault: ``fault`` (its spec), ``kind``, ``t_s``, ``t_end_s`` (when it
        ended, None while active), ``recovered_t_s`` and ``recover_s`` (time from
        its end to the start of the recovered hold; None until recovered), run time, s.

    Raises
    ------
    FaultSpecError
        A kind that this rig cannot take (camera-in-the-loop kinds on the fast path).
    """

    def __init__(self, rig: Any, specs: Iterable[FaultSpec | str], seed: int = 0) -> None:
        self.rig = rig
        self.alarms = AlarmLog()
        self.dt = rig.params.physics_dt
        self.entries: list[_Entry] = []
        for i, spec in enumerate(specs):
            spec = parse_fault(spec) if isinstance(spec, str) else spec
            if fault_meta(spec.kind)["render"] and rig.renderer is None:
                raise FaultSpecError(f"fault {spec.text()!r}: {spec.kind} acts on rendered "
                                     "frames: run the camera in the loop (not the fast path)")
            fault = faults.make(spec.kind, spec, seed=int(seed) * 1000 + 17 * i + 1)
            self.entries.append(_Entry(spec, fault, self.dt))
        self.entries.sort(key=lambda e: e.begin_tick)
        self.records = [e.record for e in self.entries]
        self._pending = list(self.entries)  # not begun yet
        self._active: list[_Entry] = []
        self._volts: list[Any] = []  # active faults that change the motor voltages
        self._link: list[Any] = []  # active faults on the serial link
        self._frames = [e for e in self.entries if hasattr(e.fault, "frame")]
        self._drops = [e for e in self.entries if hasattr(e.fault, "drops")]
        self._watch: list[_Entry] = []  # ended, not yet recovered
        self._lost_cmds = 0
        self._last_reply: np.ndarray | None = None
        self._link_down = self._stale = False
        self._t_lost = self._t_down = -math.inf
        # a board on a serial link has its watchdog armed (HELLO), as SerialBoard does
        self._hello = (rig.params.limits.tilt_command_max, rig.params.limits.tilt_rate_max,
                       WATCHDOG)
        self.watchdog_recoveries = 0
        if any(hasattr(e.fault, "on_command") for e in self.entries):
            rig.firmware.hello(*self._hello)
        for e in self.entries:
            install = getattr(e.fault, "install", None)
            if install is not None:
                install(rig)
        rig.faults = self
        rig.board.faults = self

    # ---- the loop's side ------------------------------------------------------------------
    def attach_alarms(self, alarms: AlarmLog) -> None:
        """Raise from now on into ``alarms`` (the loop's); earlier alarms are copied there."""
        for a in self.alarms:
            alarms.raise_alarm(a.t_s, a.kind, a.message)
        self.alarms = alarms

    def observe(self, row: dict[str, float]) -> None:
        """One logged row: is the ball back on target (or the plate level, ball lost)?"""
        if self._watch:
            _judge(self._watch, row, self.alarms)

    # ---- the board's side: every inner tick --------------------------------------------------
    def on_step(self, board: Any, volts: Any) -> Any:
        """Begin and end faults due at this tick; the voltages after the active faults."""
        tick = board.tick
        while self._pending and self._pending[0].begin_tick <= tick:
            e = self._pending.pop(0)
            self._active.append(e)
            self._raise(board.t, "fault", f"{e.spec.text()}: {e.fault.begin(self.rig)}")
            if e.end_tick is None:  # it stays: judge how the system copes from its start
                e.watch_from = board.t
                self._watch.append(e)
            self._hooks()
        for e in [e for e in self._active if e.end_tick is not None and e.end_tick <= tick]:
            self._active.remove(e)
            e.record["t_end_s"] = board.t
            self._raise(board.t, "fault_cleared", f"{e.spec.text()}: {e.fault.end(self.rig)}")
            e.watch_from = board.t
            self._watch.append(e)
            e.ok_since = None
            self._hooks()
        for f in self._volts:
            volts = f.on_volts(volts)
        return volts

    def quiet_until(self, tick: int) -> int:
        """The first physics tick from ``tick`` on at which :meth:`on_step` acts (a fault
        begins or ends), or ``tick`` while a fault changes the voltages: until then the
        board may skip the call (``SimulatedBoard.fast_periods``)."""
        if self._volts:
            return tick
        nxt = self._pending[0].begin_tick if self._pending else sys.maxsize
        for e in self._active:
            if e.end_tick is not None:
                nxt = min(nxt, e.end_tick)
        return nxt

    def _hooks(self) -> None:
        self._volts = [e.fault for e in self._active if hasattr(e.fault, "on_volts")]
        self._link = [e.fault for e in self._active if hasattr(e.fault, "on_command")]

    def _raise(self, t: float, kind: str, message: str) -> None:
        self.alarms.raise_alarm(t, kind, message)

    # ---- frames ----------------------------------------------------------------------------
    def next_frame(self, k: int) -> int:
        """The first frame from ``k`` on that is delivered (dropped frames are skipped)."""
        if not self._drops:
            return k
        clock = self.rig.frames
        while True:
            t_cap = clock.time(clock.capture_tick(k))
            if not any(e.fault.drops(k, t_cap) for e in self._drops):
                return k
            k += 1

    def frame_truth(self, t_cap: float, truth: dict[str, Any]) -> dict[str, Any]:
        """What the scene at ``t_cap`` shows (``visible`` False while the ball is covered)."""
        for e in self._frames:
            if e.spec.t_s <= t_cap < e.spec.t_end_s:
                truth = e.fault.frame(truth)
        return truth

    def frame_options(self, t_cap: float, truth: dict[str, Any]) -> dict[str, Any]:
        """Keyword arguments of ``Renderer.render`` for the frame captured at ``t_cap``."""
        opts: dict[str, Any] = {}
        for e in self._frames:
            if e.spec.t_s <= t_cap < e.spec.t_end_s:
                e.fault.render_options(self.rig, truth, opts)
        return opts

    def delay_ticks(self, capture_tick: int) -> float:
        """Extra physics ticks before the frame captured at ``capture_tick`` is delivered."""
        t = capture_tick * self.dt
        return sum(e.fault.extra_ticks for e in self.entries
                   if hasattr(e.fault, "extra_ticks") and e.spec.t_s <= t < e.spec.t_end_s)

    # ---- the in-process serial link ------------------------------------------------------
    def command(self, tilt_ref: Any) -> Any:
        """The command as the board receives it, or None (lost: the board keeps its last)."""
        for f in self._link:
            tilt_ref = f.on_command(tilt_ref)
            if tilt_ref is None:
                break
        now = self.rig.board.t
        self._stale = tilt_ref is None
        if tilt_ref is None:  # the host's link layer: no reply came
            self._lost_cmds += 1
            self._t_lost = now
            if not self._link_down:
                self._link_down, self._t_down = True, now
                self._raise(now, "board", "no reply from the board: the command is lost "
                            "(the board keeps its last reference)")
            return None
        fw = self.rig.firmware
        if fw.armed and fw.watchdog_tripped:  # the reply's watchdog flag: HELLO again
            fw.hello(*self._hello)
            self.watchdog_recoveries += 1
            self._raise(now, "board", "the board's watchdog levelled the plate (host silent "
                        f"over {units.s_to_ms(WATCHDOG):.0f} ms); re-armed with HELLO")
        if self._link_down and now - self._t_lost >= LINK_OK_TIME:
            self._link_down = False
            self._raise(now, "board", f"the board answers again ({self._lost_cmds} "
                        f"command(s) lost over {self._t_lost - self._t_down:.2f} s)")
            self._lost_cmds = 0
        return tilt_ref

    def reply(self, measured: np.ndarray) -> np.ndarray:
        """The encoder reading the host has: the last reply that came back."""
        if self._stale and self._last_reply is not None:
            return self._last_reply.copy()
        self._last_reply = measured
        return measured

    def report(self) -> list[dict[str, Any]]:
        """:attr:`records` (for ``summary.json``)."""
        return [dict(r) for r in self.records]


class EmulatorFaults:
    """Faults on the board emulator's serial line (board backend ``emulator``).

    A frame-source wrapper around the emulated camera: before each frame it
    begins and ends the faults due on the emulator's clock and lets the active
    ones act on the :class:`~ballplate.rig.emulator.BoardEmulator` (garbage bytes
    and flipped bytes in its replies), so they reach the host through the pty,
    pyserial and the real protocol decoder of
    :class:`~ballplate.rig.serial_board.SerialBoard`.  The host notices from its
    own link statistics (``stats()``: bytes the decoder skipped, retries): a
    ``board`` alarm per bad spell.  Recovery is judged as for the simulated rig.

    Parameters
    ----------
    source : FrameSource
        The emulated camera.
    emulator : BoardEmulator
    actuator : SerialBoard
        The host's board, whose ``stats()`` the wrapper reads.
    specs : iterable of FaultSpec or str
        Kinds registered with ``"emulator"`` in their ``boards``.
    seed : int
    """

    def __init__(self, source: Any, emulator: Any, actuator: Any,
                 specs: Iterable[FaultSpec | str], seed: int = 0) -> None:
        from ballplate.interfaces import CAP_ALARMS, capabilities

        self.source, self.em, self.actuator = source, emulator, actuator
        self.capabilities = capabilities(source) | {CAP_ALARMS}
        self.alarms = AlarmLog()
        self.entries = []
        for i, spec in enumerate(specs):
            spec = parse_fault(spec) if isinstance(spec, str) else spec
            if "emulator" not in fault_meta(spec.kind)["boards"]:
                raise FaultSpecError(f"fault {spec.text()!r}: {spec.kind} is not injected on "
                                     "the board emulator")
            fault = faults.make(spec.kind, spec, seed=int(seed) * 1000 + 17 * i + 1)
            self.entries.append(_Entry(spec, fault, 1e-3))
        self.entries.sort(key=lambda e: e.spec.t_s)
        self.records = [e.record for e in self.entries]
        self._pending = list(self.entries)
        self._active: list[_Entry] = []
        self._watch: list[_Entry] = []
        self._skipped = 0
        self._t_bad = -math.inf
        self.t0 = float(emulator.t)

    @property
    def status(self) -> str:
        return self.source.status

    def attach_alarms(self, alarms: AlarmLog) -> None:
        for a in self.alarms:
            alarms.raise_alarm(a.t_s, a.kind, a.message)
        self.alarms = alarms

    def read(self, roi: Any = None) -> Any:
        t = float(self.em.t) - self.t0
        while self._pending and self._pending[0].spec.t_s <= t:
            e = self._pending.pop(0)
            self._active.append(e)
            self.alarms.raise_alarm(t, "fault", f"{e.spec.text()}: {e.fault.begin_line(self.em)}")
        for e in [e for e in self._active if e.spec.t_end_s <= t]:
            self._active.remove(e)
            e.record["t_end_s"] = t
            e.watch_from = t
            self._watch.append(e)
            self.alarms.raise_alarm(t, "fault_cleared",
                                    f"{e.spec.text()}: {e.fault.end_line(self.em)}")
        for e in self._active:
            e.fault.on_line(self.em)
        return self.source.read(roi)

    def observe(self, row: dict[str, float]) -> None:
        s = self.actuator.stats()
        skipped = int(s.get("garbage_bytes", 0)) + int(s.get("retries", 0))
        if skipped > self._skipped:
            if row["t_s"] - self._t_bad >= LINK_OK_TIME:  # a new bad spell
                self.alarms.raise_alarm(row["t_s"], "board", "garbage on the serial line: "
                                        f"{s.get('garbage_bytes', 0)} bytes skipped, "
                                        f"{s.get('bad_crc', 0)} bad CRC, "
                                        f"{s.get('retries', 0)} retries so far")
            self._t_bad = row["t_s"]
            self._skipped = skipped
        if self._watch:
            _judge(self._watch, row, self.alarms)

    def close(self) -> None:
        self.source.close()

    def report(self) -> list[dict[str, Any]]:
        """Per fault: what became of it (as :meth:`FaultInjector.report`)."""
        return [dict(r) for r in self.records]


def inject(opened: Any, specs: Iterable[FaultSpec], seed: int = 0) -> Any:
    """Inject ``specs`` into an opened rig (``ballplate.rig.session.OpenRig``); returns the
    injector (its ``records`` fill in as the run goes).

    The simulated rig takes them itself (:meth:`SimulatedRig.inject_faults`); on the
    board emulator its camera is wrapped (:class:`EmulatorFaults`).

    Raises
    ------
    FaultSpecError
        Another board backend, or a kind it cannot take.
    """
    if opened.kind == "simulated":
        return opened.source.inject_faults(specs, seed=seed)
    if opened.kind == "emulator" and opened.emulator is not None:
        wrapped = EmulatorFaults(opened.source, opened.emulator, opened.actuator, specs, seed)
        opened.source = wrapped
        return wrapped
    raise FaultSpecError(f"faults are injected into a simulated rig, not board backend "
                         f"{opened.kind!r}")


# ==== the fault kinds ============================================================================
class _Fault:
    """Base: a spec and messages; subclasses add the hooks they need."""

    def __init__(self, spec: FaultSpec, seed: int = 0) -> None:
        self.spec = spec
        self.args = spec.args
        self.rng = np.random.default_rng(seed)

    def begin(self, rig: Any) -> str:
        return "started"

    def end(self, rig: Any) -> str:
        return "ended"


class Push(_Fault):
    """An impulse on the ball: ``vx, vy`` added to its velocity at ``T``."""

    def begin(self, rig: Any) -> str:
        dv = (self.args["vx"], self.args["vy"])
        rig.plant.push(dv)
        return f"ball pushed by ({units.m_to_mm(dv[0]):.0f}, {units.m_to_mm(dv[1]):.0f}) mm/s"


class CameraBump(_Fault):
    """The camera is knocked at ``T``: it turns by (roll, pitch, yaw) about the world's X, Y,
    Z through its centre and shifts by (dx, dy, dz) (``SimulatedRig.move_camera``).  Only the
    camera the simulator draws with moves; the calibrated one the loop localises with does
    not: the drift watch (``ballplate.vision.drift``) must notice and correct it."""

    def begin(self, rig: Any) -> str:
        a = self.args
        rig.move_camera(roll=a["roll"], pitch=a["pitch"], yaw=a["yaw"],
                        shift=(a["dx"], a["dy"], a["dz"]))
        turns = ", ".join(f"{k} {units.rad_to_deg(a[k]):g} deg" for k in ("roll", "pitch", "yaw")
                          if a[k])
        shift = ", ".join(f"d{k[-1]} {units.m_to_mm(a[k]):g} mm" for k in ("dx", "dy", "dz")
                          if a[k])
        return "camera knocked: " + ("; ".join(x for x in (turns, shift) if x) or "no move")


class Latency(_Fault):
    """Frames captured during the fault are delivered ``ms`` later than usual."""

    def install(self, rig: Any) -> None:
        self.extra_ticks = self.args["ms"] / rig.params.physics_dt
        rig.frames.delay = _delay_of(rig)

    def begin(self, rig: Any) -> str:
        return f"frames {units.s_to_ms(self.args['ms']):.0f} ms late"


def _delay_of(rig: Any) -> Any:
    """The frame clock's delay hook, asking the injector being built (set on the rig later)."""
    def delay(capture_tick: int) -> float:
        return rig.faults.delay_ticks(capture_tick) if rig.faults is not None else 0.0

    return delay


class Drop(_Fault):
    """Frames captured during the fault are not delivered (all, or a random fraction)."""

    def drops(self, k: int, t_cap: float) -> bool:
        if not self.spec.t_s <= t_cap < self.spec.t_end_s:
            return False
        p = self.args["fraction"]
        return p >= 1.0 or bool(self.rng.random() < p)

    def begin(self, rig: Any) -> str:
        p = self.args["fraction"]
        return "no frames" if p >= 1.0 else f"{100 * p:.0f} % of the frames dropped"


class Occlusion(_Fault):
    """A dark patch (a hand) over the ball: it follows the ball in the image."""

    def frame(self, truth: dict[str, Any]) -> dict[str, Any]:
        return {**truth, "visible": False}

    def render_options(self, rig: Any, truth: dict[str, Any], opts: dict[str, Any]) -> None:
        from ballplate.vision.localize import ball_centre_world

        uv = rig.camera.project(ball_centre_world(rig.params, truth["tilt"], truth["ball_pos"]))
        h = self.args["size"] / 2
        opts["occluder"] = (float(uv[0]) - h, float(uv[1]) - h, float(uv[0]) + h,
                            float(uv[1]) + h)

    def begin(self, rig: Any) -> str:
        return "ball covered"


class Lighting(_Fault):
    """The scene's lighting gain steps to ``gain`` (for ``D`` s, or to the end)."""

    def frame(self, truth: dict[str, Any]) -> dict[str, Any]:
        return truth

    def render_options(self, rig: Any, truth: dict[str, Any], opts: dict[str, Any]) -> None:
        opts["lighting"] = opts.get("lighting", 1.0) * self.args["gain"]

    def begin(self, rig: Any) -> str:
        return f"lighting x{self.args['gain']:g}"

    def end(self, rig: Any) -> str:
        return "lighting back to nominal"


class SerialLoss(_Fault):
    """The cable is cut for ``D`` s: commands and replies are lost."""

    def on_command(self, tilt_ref: Any) -> Any:
        return None

    def begin(self, rig: Any) -> str:
        return "serial link down"

    def end(self, rig: Any) -> str:
        return "serial link back"


class Garbage(_Fault):
    """Noise on the line: every command goes through the protocol decoder behind
    ``bytes`` random bytes, one byte of it flipped with probability ``corrupt``."""

    def begin(self, rig: Any) -> str:
        from ballplate.rig import protocol

        self.decoder = protocol.Decoder()
        self.seq = 0
        self.seen = (0, 0)
        return f"{int(self.args['bytes'])} garbage bytes before every command"

    def on_command(self, tilt_ref: Any) -> Any:
        from ballplate.rig import protocol as P

        self.seq = (self.seq + 1) & 0xFF
        frame = bytearray(P.encode_tilt(self.seq, float(tilt_ref[0]), float(tilt_ref[1])))
        if self.rng.random() < self.args["corrupt"]:
            i = int(self.rng.integers(2, len(frame)))
            frame[i] ^= 0x5A
        n = int(self.args["bytes"])
        junk = self.rng.integers(0, 256, size=n, dtype=np.uint8).tobytes()
        got = None
        for msg in self.decoder.feed(junk + bytes(frame)):
            if msg.type == P.TILT and msg.seq == self.seq:
                try:
                    got = np.asarray(P.parse(msg), float)
                except P.ProtocolError:
                    got = None
        return got

    def end(self, rig: Any) -> str:
        s = self.decoder.stats
        return f"line clean ({s.garbage_bytes} bytes skipped, {s.bad_crc} bad CRC)"

    # on the board emulator: garbage before its replies, some replies with a flipped byte
    def begin_line(self, em: Any) -> str:
        em.corrupt_rate = self.args["corrupt"]
        return (f"{int(self.args['bytes'])} garbage bytes before the board's replies, "
                f"{100 * self.args['corrupt']:.0f} % corrupted")

    def on_line(self, em: Any) -> None:
        em.inject_garbage(int(self.args["bytes"]))

    def end_line(self, em: Any) -> str:
        em.corrupt_rate = 0.0
        return "line clean"


class Stall(_Fault):
    """Motor ``motor`` (1: X, alpha; 2: Y, beta) gets 0 V for ``D`` s: its driver trips; the
    shorted winding brakes the crank, which holds near where it was."""

    def on_volts(self, volts: Any) -> Any:
        v = [float(volts[0]), float(volts[1])]
        v[int(self.args["motor"]) - 1] = 0.0
        return (v[0], v[1])

    def begin(self, rig: Any) -> str:
        return f"motor {int(self.args['motor'])} stalled (0 V)"


# ==== registrations ==============================================================================
def _drop_check(args: dict[str, float], duration: float | None) -> str:
    return "" if args["fraction"] > 0 else "fraction must be > 0"


_MOD = "ballplate.rig.faults"
register_fault("push", f"{_MOD}:Push", duration=DURATION_NONE,
               example="push:vx=300,vy=-200@{t}",
               description="an impulse on the ball: its velocity jumps by (vx, vy)",
               args=(FaultArg("vx", "mm/s", 0.0, "velocity added along x", -2000, 2000),
                     FaultArg("vy", "mm/s", 0.0, "velocity added along y", -2000, 2000)))
register_fault("camera-bump", f"{_MOD}:CameraBump", duration=DURATION_NONE, render=True,
               example="camera-bump:pitch=1@{t}",
               description="the camera is knocked: it turns (roll, pitch, yaw about the world's "
                           "X, Y, Z) and shifts (dx, dy, dz)",
               args=(FaultArg("roll", "deg", 0.0, "turn about X", -20, 20),
                     FaultArg("pitch", "deg", 0.0, "turn about Y", -20, 20),
                     FaultArg("yaw", "deg", 0.0, "turn about Z", -20, 20),
                     FaultArg("dx", "mm", 0.0, "shift along x", -100, 100),
                     FaultArg("dy", "mm", 0.0, "shift along y", -100, 100),
                     FaultArg("dz", "mm", 0.0, "shift along z", -100, 100)))
register_fault("latency", f"{_MOD}:Latency", example="latency:ms=150@{t}+2",
               description="frames captured during the fault arrive late by ms",
               args=(FaultArg("ms", "ms", 100.0, "extra capture-to-delivery delay", 1, 400),))
register_fault("drop", f"{_MOD}:Drop", example="drop@{t}+1",
               description="frames captured during the fault never arrive (all, or a fraction)",
               args=(FaultArg("fraction", "1", 1.0, "share of the frames dropped", 0, 1),),
               check=_drop_check)
register_fault("occlusion", f"{_MOD}:Occlusion", example="occlusion@{t}+1",
               description="a dark patch covers the ball in the image",
               args=(FaultArg("size", "px", 80.0, "side of the patch", 10, 400),))
register_fault("lighting", f"{_MOD}:Lighting", duration=DURATION_OPTIONAL, render=True,
               example="lighting:gain=0.4@{t}+3",
               description="the lighting gain steps to gain (without +D: to the end)",
               args=(FaultArg("gain", "1", 0.6, "lighting gain (1 nominal)", 0.05, 3),))
register_fault("serial-loss", f"{_MOD}:SerialLoss", example="serial-loss@{t}+0.5",
               description="commands and replies to the board are lost (a cut cable)")
register_fault("garbage", f"{_MOD}:Garbage", example="garbage:bytes=24,corrupt=0.5@{t}+2",
               boards=("simulated", "emulator"),
               description="random bytes before every command, some commands corrupted",
               args=(FaultArg("bytes", "1", 16, "garbage bytes before each command", 1, 64,
                              integer=True),
                     FaultArg("corrupt", "1", 0.3, "share of commands with a flipped byte",
                              0, 1)))
register_fault("stall", f"{_MOD}:Stall", example="stall:motor=1@{t}+1",
               description="one motor's driver gives 0 V: that axis does not follow",
               args=(FaultArg("motor", "1", 1, "1: X motor (alpha), 2: Y motor (beta)", 1, 2,
                              integer=True),))

def fault_cycle(duration: float, every: float, kinds: Any = None,
                first: float | None = None) -> tuple[FaultSpec, ...]:
    """A fault every ``every`` s until ``duration`` s, cycling through ``kinds``.

    Each fault is its kind's registered ``example`` (``docs/faults.md``) at its
    time; the first at ``first`` (default ``every``).  ``kinds``: default every
    registered kind that has an example.

    >>> [s.text() for s in fault_cycle(30, 10, kinds=("push", "drop"))]
    ['push:vx=300,vy=-200@10', 'drop@20+1']
    """
    kinds = tuple(kinds) if kinds is not None else tuple(
        n for n in faults.names(aliases=False) if faults.metadata(n).get("example"))
    out = []
    t = every if first is None else first
    i = 0
    while t < duration:
        kind = kinds[i % len(kinds)]
        out.append(parse_fault(faults.metadata(kind)["example"].format(t=f"{t:g}")))
        t += every
        i += 1
    return tuple(out)


__all__ = ["LEVEL_TOL", "RECOVER_BAND", "RECOVER_HOLD", "EmulatorFaults", "FaultInjector",
           "fault_cycle", "inject"]

"""Real-rig backends behind the loop's interfaces, and the rig file.

* :class:`SerialBoard`: the motor board on a serial port (pyserial), speaking
  the protocol of :mod:`ballplate.protocol` (``docs/protocol.md``); an
  :class:`~ballplate.loop.Actuator`.  It enforces the tilt and tilt-rate
  limits in software and declares them to the board in the handshake.
* :class:`OpenCVCamera`: ``cv2.VideoCapture`` on a device index or a video
  file; a :class:`~ballplate.loop.FrameSource`.  File playback is also the
  replay backend.
* The rig file (TOML, ``docs/rig.md``): :func:`load_rig` reads it into a
  :class:`RigConfig` with one-line errors naming the key;
  :func:`rig_template` is the commented template ``ballplate rig init`` writes.

OpenCV and pyserial are imported when a device is opened, never at import.
"""

from __future__ import annotations

import contextlib
import json
import math
import threading
import time
import tomllib
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ballplate import protocol as P
from ballplate import units
from ballplate.control import ControlError, GainOverrides
from ballplate.loop import Frame
from ballplate.params import ParamsError, RigParams


class HardwareError(RuntimeError):
    """A device failed at run time (port gone, timeouts, garbage); one-line message."""


class BoardError(HardwareError):
    """The motor board failed: the message names the port and what happened."""


class CameraError(HardwareError):
    """The camera failed: the message names the device or file."""


class RigFileError(ParamsError):
    """The rig file is invalid; the message names the file and the key."""


# ==== the motor board =====================================================================
class SerialBoard:
    """The motor board on a serial port (an :class:`~ballplate.loop.Actuator`).

    Every command is one request and one reply (``STATE``), so after
    :meth:`command_tilt` returns, the board follows the new reference and
    :meth:`measured_tilt` is the encoder reading of that moment.

    Software limits: the reference is clamped to ``tilt_max`` and its change
    per command to ``tilt_rate_max`` times the time since the last command
    (on ``clock``).  Both limits and the watchdog timeout are declared to the
    board in the HELLO; the board applies the smaller of its own and ours and
    reports them back (:attr:`hello`).

    Inner gains (protocol revision 1.1): the HELLO declares that the host
    understands capabilities; :meth:`set_inner_gains` sends a GAINS message
    when the board offers :data:`~ballplate.protocol.CAP_GAINS`, and otherwise
    keeps a one-line warning in :attr:`warnings` (the board then runs its
    firmware's own inner gains).

    Parameters
    ----------
    port : str
        Serial device, e.g. ``/dev/ttyUSB0`` (or a pty from the emulator).
    baud : int
        Baud rate.
    timeout : float
        Time to wait for a reply, s.
    retries : int
        Extra tries for a request whose reply was lost (garbage, timeout).
    tilt_max : float
        Software tilt limit, rad.
    tilt_rate_max : float
        Software tilt-rate limit, rad/s.
    watchdog : float
        Board watchdog timeout asked for, s: the board levels the plate when
        the host is silent this long.
    sign, offset : tuple of float
        Axis signs and level offsets, per axis (alpha, beta): the board gets
        ``sign * tilt + offset`` (rad) and readings come back as
        ``(reading - offset) * sign``.
    clock : callable
        Rig clock for the rate limit, s (``time.monotonic``; the emulator's
        lock-step clock in tests).
    poll : bool
        :meth:`measured_tilt` asks the board for a fresh encoder reading (one
        HEARTBEAT exchange); False returns the reading of the last reply.
    """

    def __init__(
        self,
        port: str,
        *,
        baud: int = 115200,
        timeout: float = 0.05,
        retries: int = 2,
        tilt_max: float = math.radians(10.0),
        tilt_rate_max: float = 3.0,
        watchdog: float = 0.3,
        sign: tuple[float, float] = (1.0, 1.0),
        offset: tuple[float, float] = (0.0, 0.0),
        clock: Any = time.monotonic,
        poll: bool = True,
    ) -> None:
        import serial

        self._serial_mod = serial
        self.port = port
        self.timeout = float(timeout)
        self.retries = int(retries)
        self.tilt_max = float(tilt_max)
        self.tilt_rate_max = float(tilt_rate_max)
        self.watchdog = float(watchdog)
        self.sign = np.asarray(sign, float)
        self.offset = np.asarray(offset, float)
        self.clock = clock
        self.poll = bool(poll)
        self.decoder = P.Decoder()
        self.seq = 0
        self.exchanges = 0
        self.retried = 0
        self.watchdog_recoveries = 0
        self.level_sent = False
        self.last_state: P.State | None = None
        self.last_ref = np.zeros(2)
        self.last_cmd_time: float | None = None
        self.limited = 0
        self.closed = False
        self.broken: str | None = None
        self.caps = 0
        self._long_hello = True  # False once the board turned out to be revision 1.0
        self.inner_gains: str | None = None
        self.warnings: list[str] = []
        self._lock = threading.RLock()
        try:
            self.ser = serial.Serial(port, baudrate=baud, timeout=0.002, write_timeout=timeout)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise BoardError(f"board port {port}: cannot open ({_short(exc)}); "
                             "check [board] port in the rig file") from None
        self.ser.reset_input_buffer()
        self.hello = self.handshake()

    # ---- exchanges ---------------------------------------------------------------------
    def _next_seq(self) -> int:
        self.seq = (self.seq + 1) & 0xFF
        return self.seq

    def _fail(self, what: str) -> BoardError:
        self.broken = what
        return BoardError(f"board on {self.port}: {what}")

    def _exchange(self, make_frame: Any, name: str, want: tuple[int, ...] = (P.STATE,),
                  fatal: bool = True) -> Any:
        """Send a request (built by ``make_frame(seq)``) and return the parsed reply.

        With ``fatal=False`` a request that gets no reply returns None instead
        of marking the link broken (keep-alive beats).
        """
        with self._lock:  # one request/reply at a time (the keep-alive thread too)
            return self._exchange_locked(make_frame, name, want, fatal)

    def _exchange_locked(self, make_frame: Any, name: str, want: tuple[int, ...],
                         fatal: bool = True) -> Any:
        if self.broken:
            raise BoardError(f"board on {self.port}: {self.broken}")
        serial = self._serial_mod
        s = self.decoder.stats
        garbage0, crc0 = s.garbage_bytes, s.bad_crc
        for attempt in range(self.retries + 1):
            seq = self._next_seq()
            try:
                self.ser.write(make_frame(seq))
                reply = self._await(seq)
            except (serial.SerialException, OSError) as exc:
                raise self._fail(f"port gone ({_short(exc)})") from None
            if reply is None:
                if attempt < self.retries:
                    self.retried += 1
                continue
            self.exchanges += 1
            value = P.parse(reply)
            if reply.type == P.ERROR and P.ERROR not in want:
                raise BoardError(f"board on {self.port}: {value.describe()}")
            if reply.type not in want:
                raise BoardError(f"board on {self.port}: answered {name} with {reply.name}")
            if isinstance(value, P.State):
                self.last_state = value
            return value
        if not fatal:
            return None
        garbage, crc = s.garbage_bytes - garbage0, s.bad_crc - crc0
        if garbage or crc:
            raise self._fail(
                f"no valid reply to {name} in {self.retries + 1} tries: garbage on the line "
                f"({garbage} bytes skipped, {crc} bad CRC); check the cable, "
                "baud rate and grounding"
            )
        raise self._fail(
            f"no reply to {name} within {units.s_to_ms(self.timeout):.0f} ms "
            f"({self.retries + 1} tries); "
            "is the board powered and the port right?"
        )

    def _await(self, seq: int) -> P.Message | None:
        deadline = time.monotonic() + self.timeout
        while True:
            n = self.ser.in_waiting
            data = self.ser.read(n if n else 1)
            if data:
                for msg in self.decoder.feed(data):
                    if msg.seq == seq and msg.type in (P.STATE, P.HELLO_REPLY, P.ERROR):
                        try:
                            P.parse(msg)
                        except P.ProtocolError:
                            continue
                        return msg
                    # a stale reply to a request we already gave up on: skip it
            if time.monotonic() > deadline:
                return None

    # ---- protocol operations ---------------------------------------------------------------
    def handshake(self) -> P.HelloReply:
        """Send HELLO with our limits; return the board's reply (version, limits, caps).

        The HELLO carries our capability byte (revision 1.1); a revision 1.0
        board answers it with ERR_BAD_LENGTH, and we repeat the 12-byte HELLO
        of revision 1.0 (the board then has no capabilities, :attr:`caps` 0).
        """
        caps = P.CAPS_HOST if self._long_hello else None
        hello = P.Hello(self.tilt_max, self.tilt_rate_max, self.watchdog, caps=caps)
        reply = self._exchange(lambda s: P.encode_hello(s, hello), "HELLO",
                               (P.HELLO_REPLY, P.ERROR))
        if isinstance(reply, P.ErrorReply):
            if reply.code != P.ERR_BAD_LENGTH or caps is None:
                raise BoardError(f"board on {self.port}: {reply.describe()}")
            self._long_hello = False
            hello = P.Hello(self.tilt_max, self.tilt_rate_max, self.watchdog)
            reply = self._exchange(lambda s: P.encode_hello(s, hello), "HELLO",
                                   (P.HELLO_REPLY,))
        self.caps = reply.caps
        if reply.protocol_version != P.PROTOCOL_VERSION:
            raise self._fail(f"board speaks protocol v{reply.protocol_version}, "
                             f"host v{P.PROTOCOL_VERSION}")
        # the board may be stricter than we are: follow its limits
        self.tilt_max = min(self.tilt_max, reply.tilt_max)
        self.tilt_rate_max = min(self.tilt_rate_max, reply.tilt_rate_max)
        self.last_ref = np.zeros(2)
        self.last_cmd_time = None
        self.heartbeat()
        return reply

    def limit(self, tilt_ref: np.ndarray) -> np.ndarray:
        """Apply the software tilt and tilt-rate limits to a reference (rad)."""
        want = np.clip(np.asarray(tilt_ref, float), -self.tilt_max, self.tilt_max)
        now = self.clock()
        if self.last_cmd_time is not None:
            dmax = self.tilt_rate_max * max(0.0, now - self.last_cmd_time)
            want = self.last_ref + np.clip(want - self.last_ref, -dmax, dmax)
        if not np.allclose(want, tilt_ref):
            self.limited += 1
        self.last_cmd_time = now
        return want

    def command_tilt(self, tilt_ref: np.ndarray) -> None:
        """Send the plate-angle reference (alpha, beta), rad, after the software limits.

        If the board reports that its watchdog tripped (the host was silent
        too long, e.g. a stall), the board has levelled the plate and ignores
        commands until a new HELLO: the host handshakes again (counted in
        :meth:`stats` as ``watchdog_recoveries``) and the reference restarts
        from level under the rate limit.
        """
        if self.flags() & P.FLAG_WATCHDOG:
            self.watchdog_recoveries += 1
            self.hello = self.handshake()
        ref = self.limit(tilt_ref)
        if not np.all(np.isfinite(ref)):
            raise BoardError(f"board on {self.port}: refusing a non-finite tilt {ref}")
        self.last_ref = ref
        raw = self.sign * ref + self.offset
        self._exchange(lambda s: P.encode_tilt(s, float(raw[0]), float(raw[1])), "TILT")

    def set_inner_gains(self, gains: Any) -> bool:
        """Send the board's inner plate-angle PID gains (GAINS), applied bumplessly.

        Parameters
        ----------
        gains : protocol.Gains or pair of ballplate.control.PIDGains
            Per axis (alpha, beta): ``kp`` V/rad, ``ki`` V/(rad s), ``kd`` V s/rad,
            ``tf`` s, ``b`` (-), on the plate angle.  Axis signs do not apply:
            the board's reference and reading flip together.

        Returns
        -------
        bool
            True if the board applied them; False if it does not support GAINS
            (protocol revision 1.0): nothing is sent and a one-line warning is
            kept in :attr:`warnings`.

        Raises
        ------
        BoardError
            The board refused them (ERROR reply, e.g. a negative or non-finite
            gain) or a value does not fit a float32; one line.
        """
        if not isinstance(gains, P.Gains):
            a, b = (P.AxisGains(*(float(getattr(g, k)) for k in P.GAIN_FIELDS)) for g in gains)
            gains = P.Gains(a, b)
        if not self.caps & P.CAP_GAINS:
            fw = ".".join(str(v) for v in self.hello.firmware)
            self.inner_gains = "unsupported"
            self.warnings.append(
                f"board on {self.port} (firmware {fw}) does not support GAINS (protocol "
                "revision 1.0): [controller.inner] not applied, the board runs its own "
                "inner gains")
            return False
        try:
            P.encode_gains(0, gains)  # fits float32?
        except P.ProtocolError as exc:
            raise BoardError(f"board on {self.port}: cannot send the inner gains ({exc}); "
                             "check [controller.inner] in the rig file") from None
        try:
            self._exchange(lambda s: P.encode_gains(s, gains), "GAINS")
        except BoardError as exc:
            raise BoardError(f"{exc}; check [controller.inner] in the rig file") from None
        self.inner_gains = "sent"
        return True

    def command_motor(self, volts: np.ndarray) -> None:
        """Open-loop motor voltages (X motor, Y motor), V (identification only)."""
        v = np.asarray(volts, float) * self.sign
        self._exchange(lambda s: P.encode_motor(s, float(v[0]), float(v[1])), "MOTOR")

    def heartbeat(self) -> P.State:
        """Tell the board we are alive (no new command); returns its state."""
        return self._exchange(lambda s: P.encode(P.HEARTBEAT, s), "HEARTBEAT")

    @contextlib.contextmanager
    def keepalive(self, period: float | None = None) -> Iterator[None]:
        """Send heartbeats from a thread while the body runs (warm-up only).

        The first frame of a run pays for loading compiled code and first
        OpenCV calls (hundreds of ms on a cold start), longer than the
        watchdog; the run keeps the board's watchdog fed during it.  Never
        wrap the whole run in it: the watchdog must still catch a hung loop.
        """
        period = self.watchdog / 3.0 if period is None else float(period)
        stop = threading.Event()

        def beat() -> None:
            while not stop.wait(period):
                try:  # a lost beat is skipped; the main thread judges the link
                    self._exchange(lambda s: P.encode(P.HEARTBEAT, s), "HEARTBEAT", fatal=False)
                except HardwareError:
                    return

        th = threading.Thread(target=beat, name="board-keepalive", daemon=True)
        th.start()
        try:
            yield
        finally:
            stop.set()
            th.join(timeout=1.0 + period)

    def measured_tilt(self) -> np.ndarray:
        """Encoder-measured tilt (alpha, beta), rad: read now (``poll``) or from the last reply."""
        if self.poll:
            self.heartbeat()
        return self._reading()

    def _reading(self) -> np.ndarray:
        if self.last_state is None:
            return np.zeros(2)
        return (np.asarray(self.last_state.tilt, float) - self.offset) * self.sign

    def flags(self) -> int:
        """``FLAG_*`` bits of the latest reply."""
        return self.last_state.flags if self.last_state is not None else 0

    def level(self) -> None:
        """Bring the plate level: the board slews the reference to zero at its rate limit."""
        self._exchange(lambda s: P.encode(P.LEVEL, s), "LEVEL")
        self.last_ref = np.zeros(2)
        self.last_cmd_time = None

    def settle_level(self, timeout: float = 2.0, tol: float = 2e-3,
                     wait: Any = time.sleep, step: float = 0.02, hold: int = 5) -> bool:
        """Level and keep the link alive until the encoders read level (``tol`` rad).

        Returns True once the reference is zero and the reading has stayed
        within ``tol`` for ``hold`` consecutive polls ``step`` s apart, within
        ``timeout`` (s of the ``wait`` clock).  On a link that already failed
        it still sends one LEVEL, best effort, and raises :class:`BoardError`
        (the board's watchdog levels the plate anyway).
        """
        if self.broken:
            self.level_sent = self._try_level()
            raise BoardError(f"board on {self.port}: {self.broken}")
        self.level()
        self.level_sent = True
        n = max(1, int(round(timeout / step)))
        good = 0
        for _ in range(n):
            wait(step)
            self.heartbeat()
            st = self.last_state
            ok = st is not None and max(abs(st.reference[0]), abs(st.reference[1])) < 1e-9 and (
                np.max(np.abs(self._reading())) < tol
            )
            good = good + 1 if ok else 0
            if good >= hold:
                return True
        return False

    def _try_level(self) -> bool:
        """One LEVEL on a failed link, ignoring the failure; True if the board answered."""
        with self._lock:
            saved, self.broken = self.broken, None
            try:
                return self._exchange_locked(lambda s: P.encode(P.LEVEL, s), "LEVEL",
                                             (P.STATE,), fatal=False) is not None
            except HardwareError:
                return False
            finally:
                self.broken = saved

    def stats(self) -> dict[str, Any]:
        """Link statistics for the run summary."""
        s = self.decoder.stats
        return {
            "port": self.port,
            "exchanges": self.exchanges,
            "retries": self.retried,
            "garbage_bytes": s.garbage_bytes,
            "bad_crc": s.bad_crc,
            "limited_commands": self.limited,
            "watchdog_recoveries": self.watchdog_recoveries,
            "level_sent": self.level_sent,
            "inner_gains": self.inner_gains,
            "error": self.broken,
        }

    def close(self) -> None:
        """Say goodbye (the board levels and disarms its watchdog) and close the port."""
        if self.closed:
            return
        self.closed = True
        if not self.broken:
            try:
                self._exchange(lambda s: P.encode(P.BYE, s), "BYE")
            except HardwareError:
                pass
        try:
            self.ser.close()
        except (OSError, self._serial_mod.SerialException):
            pass


# ==== the camera ==========================================================================
class OpenCVCamera:
    """``cv2.VideoCapture`` on a device index or a video file (a FrameSource).

    Parameters
    ----------
    source : int or str
        Device index (``0``) or path of a video file.
    fps : float
        Frame rate asked of a device; for files, the file's own rate is used
        unless it reports none.
    latency : float
        Capture-to-delivery latency of the device, s (measured or assumed;
        devices do not report it).  Capture time = delivery time - latency.
    width, height : int, optional
        Frame size asked of a device.
    clock : callable
        Rig clock, s.
    paced : bool
        For a file: deliver each frame at its time (``index / fps`` after the
        first read, on ``clock``), as a live camera would, with times on the
        rig clock.  False (replay): as fast as it is read, times from the
        frame number.

    Notes
    -----
    At the end of a file :attr:`eof` is True and :meth:`read` returns None.
    """

    def __init__(
        self,
        source: int | str,
        *,
        fps: float = 50.0,
        latency: float = 0.03,
        width: int | None = None,
        height: int | None = None,
        clock: Any = time.monotonic,
        paced: bool = False,
    ) -> None:
        import cv2

        self._cv2 = cv2
        try:  # OpenCV's own warnings would spoil our one-line errors
            cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)
        except AttributeError:  # pragma: no cover - older OpenCV builds
            pass
        self.source = source
        self.is_file = not isinstance(source, int)
        if self.is_file and not Path(str(source)).exists():
            raise CameraError(f"camera file {source}: no such file")
        self.cap = cv2.VideoCapture(source if not self.is_file else str(source))
        if not self.cap.isOpened():
            kind = "file" if self.is_file else "device"
            raise CameraError(f"camera {kind} {source}: cannot open; check [camera] source")
        if not self.is_file:
            if width:
                self.cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
            if height:
                self.cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
            self.cap.set(cv2.CAP_PROP_FPS, fps)
        file_fps = self.cap.get(cv2.CAP_PROP_FPS) if self.is_file else 0.0
        self.fps = float(file_fps) if file_fps and file_fps > 0 else float(fps)
        self.latency = float(latency)
        self.clock = clock
        self.index = 0
        self.eof = False
        self.paced = bool(paced)
        self._t_start: float | None = None

    def read(self, roi: tuple[int, int, int, int] | None = None) -> Frame | None:
        """Next frame as grey uint8 (the ROI is cut out after capture), or None."""
        if self.eof:
            return None
        ok, img = self.cap.read()
        if not ok or img is None:
            if self.is_file:
                self.eof = True
            return None
        t_now = self.clock()
        self.index += 1
        if img.ndim == 3:
            img = self._cv2.cvtColor(img, self._cv2.COLOR_BGR2GRAY)
        if self.is_file and self.paced:
            if self._t_start is None:
                self._t_start = t_now
            due = self._t_start + (self.index - 1) / self.fps + self.latency
            # bounded in wall time: a rig clock that stops (a lock-step emulator)
            # must end the run with a message, not hang it
            wall_deadline = time.monotonic() + max(0.0, due - self.clock()) + 1.0
            while self.clock() < due:
                if time.monotonic() > wall_deadline:
                    raise CameraError(
                        f"camera file {self.source}: the rig clock does not advance; "
                        "pace a video camera with a real-time board (ballplate emulate-board)"
                    )
                time.sleep(min(0.002, max(0.0, due - self.clock())))
            t_delivery = self.clock()
            t_capture = t_delivery - self.latency
        elif self.is_file:
            t_capture = (self.index - 1) / self.fps
            t_delivery = t_capture + self.latency
        else:
            t_delivery = t_now  # the rig clock, as the board's (rate limits, run time)
            t_capture = t_delivery - self.latency
        origin = (0, 0)
        if roi is not None:
            u0, v0, w, h = (int(v) for v in roi)
            H, W = img.shape
            u0, v0 = max(0, min(u0, W - 1)), max(0, min(v0, H - 1))
            img = np.ascontiguousarray(img[v0 : v0 + h, u0 : u0 + w])
            origin = (u0, v0)
        return Frame(img, t_capture, self.index, origin, t_delivery, None)

    @property
    def frame_count(self) -> int | None:
        """Frames in a video file (as its container reports them); None for a device."""
        if not self.is_file:
            return None
        n = self.cap.get(self._cv2.CAP_PROP_FRAME_COUNT)
        return int(n) if n and n > 0 else None

    def close(self) -> None:
        """Release the device or file."""
        self.cap.release()


def _notes(summary: dict[str, Any]) -> str:
    """The recoverable faults a run met, for its one-line message."""
    t = summary.get("timing", {})
    notes = []
    n, d = t.get("frames", 0), t.get("dropped_frames", 0)
    if d:
        notes.append(f"{d} frames dropped, {100.0 * d / max(1, n + d):.0f} %")
    if t.get("over_budget_frames"):
        notes.append(f"{t['over_budget_frames']} frames over the processing budget")
    p99 = t.get("latency_p99_s")
    if p99 is not None and p99 > 0.1:
        notes.append(f"latency p99 {units.s_to_ms(p99):.0f} ms")
    if summary.get("lost_events"):
        notes.append(f"ball lost {summary['lost_events']} time(s)")
    b = summary.get("board", {})
    if b.get("garbage_bytes"):
        notes.append(f"{b['garbage_bytes']} garbage bytes skipped on the serial line")
    if b.get("retries"):
        notes.append(f"{b['retries']} board requests retried")
    return "; ".join(notes)


def _short(exc: BaseException) -> str:
    """A short reason: the OS error text when there is one (pyserial nests them)."""
    import os

    args = getattr(exc, "args", ())
    if args and isinstance(args[0], int) and args[0] > 0:
        return os.strerror(args[0])
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


# ==== real-time pacing and safety around the loop =========================================
class StopRun(Exception):  # noqa: N818 - a control-flow signal, not an error
    """Raised inside the loop to end a run: a signal, the end of a video, the duration."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


@dataclass
class FrameTiming:
    """Timing of one frame (wall clock from ``time.perf_counter``, rig clock for t_*).

    Attributes
    ----------
    index : int
        Frame index from the source.
    t_capture, t_delivery : float
        Rig-clock capture and delivery times, s.
    read_end : float
        Wall time when the frame reached the loop, s.
    cmd_start, cmd_end : float
        Wall time of the command to the actuator, s (NaN when none was sent).
    dropped : int
        Frames lost between this one and the previous one (index gap).
    """

    index: int
    t_capture: float
    t_delivery: float
    read_end: float
    cmd_start: float = math.nan
    cmd_end: float = math.nan
    dropped: int = 0


class Pacer:
    """Wraps a frame source and an actuator for the loop; measures and guards every frame.

    The loop is paced by the camera: :meth:`read` blocks until a frame comes.
    Per frame it records the capture and delivery times, the processing time
    (frame in -> command out) and the command time (round trip to the board),
    the latency (capture -> command acting) and dropped frames (index gaps).
    A frame whose processing exceeds ``budget`` seconds is counted and reported
    through ``warn`` (except the first frame of a run, which pays for
    first-call set-up in OpenCV and numba).  When no frame comes, it keeps the board's watchdog fed
    (heartbeats) and gives up after ``timeout`` s of the rig clock
    (:class:`CameraError`).  Setting :attr:`stop` (a signal handler does)
    ends the run at the next frame (:class:`StopRun`).

    The wrapped objects keep the loop's interfaces: :attr:`source` is a
    FrameSource, :attr:`actuator` an Actuator, :meth:`recorder` wraps a
    Recorder so each row gets the timing columns.

    Parameters
    ----------
    source : FrameSource
    actuator : Actuator
    clock : callable
        Rig clock, s.
    timeout : float
        Longest wait for frames, s (rig clock).
    budget : float
        Processing budget per frame, s.
    warn : callable, optional
        ``warn(message)`` for budget overruns and recoverable faults (rate limited).
    duration : float
        Stop after this much rig time from the first frame, s (inf: never).
    keepalive : bool
        Keep the board's watchdog fed from a thread until the first command
        (``actuator.keepalive()``, if it has one): the first frame's warm-up
        may outlast the watchdog.  Only meaningful on a wall clock.
    """

    def __init__(
        self,
        source: Any,
        actuator: Any,
        *,
        clock: Any = time.monotonic,
        timeout: float = 1.0,
        budget: float = 0.01,
        warn: Any = None,
        duration: float = math.inf,
        keepalive: bool = True,
    ) -> None:
        self._source = source
        self._actuator = actuator
        self.clock = clock
        self.timeout = float(timeout)
        self.budget = float(budget)
        self.warn = warn or (lambda msg: None)
        self.duration = float(duration)
        self.stop: str | None = None
        self.current: FrameTiming | None = None
        self.frames = 0
        self.dropped = 0
        self.over_budget = 0
        self.camera_waits = 0
        self.t_first: float | None = None
        self._last_index: int | None = None
        self._last_warn = -math.inf
        self._last_wait_clock = math.nan
        self._keepalive: Any = None
        self._use_keepalive = bool(keepalive) and hasattr(actuator, "keepalive")
        self.proc: list[float] = []
        self.cmd: list[float] = []
        self.latency: list[float] = []
        self.intervals: list[float] = []
        self._last_delivery: float | None = None
        self.full_frames = False
        self.progress: Any = None
        self.frame_hook: Any = None
        self.last_frame: Frame | None = None
        self.source = _PacedSource(self)
        self.actuator = _PacedActuator(self)

    def _warn(self, msg: str) -> None:
        now = time.monotonic()
        if now - self._last_warn > 1.0:  # at most one warning a second
            self._last_warn = now
            self.warn(msg)

    def read(self, roi: Any = None) -> Frame | None:
        """The next frame (see the class docstring); None when the source has ended."""
        if self.stop:
            raise StopRun(self.stop)
        if self.frames == 0 and self._keepalive is None and self._use_keepalive:
            # the camera's first frame and its processing (loading compiled code, first
            # OpenCV calls) may outlast the board's watchdog: keep it fed until the
            # first command goes out
            self._keepalive = self._actuator.keepalive()
            self._keepalive.__enter__()
        waited_from = wall_from = None
        while True:
            frame = self._source.read(roi)
            if frame is not None:
                break
            if getattr(self._source, "eof", False) or getattr(self._source, "status", "ok") != "ok":
                return None  # the source has ended (end of the video; ball off the plate)
            if self.stop:
                raise StopRun(self.stop)
            now, wall = self.clock(), time.monotonic()
            if waited_from is None:
                waited_from, wall_from = now, wall
            elif now == self._last_wait_clock:
                time.sleep(0.001)  # a source that fails at once: do not spin
            self._last_wait_clock = now
            self.camera_waits += 1
            hb = getattr(self._actuator, "heartbeat", None)
            if hb is not None:
                hb()  # keep the board's watchdog fed while we wait
            # rig clock, or the wall clock for a source that fails without time passing
            if max(now - waited_from, wall - wall_from) >= self.timeout:
                raise CameraError(f"camera delivers no frames (none for {self.timeout:g} s)")
        read_end = time.perf_counter()
        dropped = 0
        if self._last_index is not None and frame.index > self._last_index + 1:
            dropped = frame.index - self._last_index - 1
        self._last_index = frame.index
        self.dropped += dropped
        if dropped:
            self._warn(f"frame {frame.index}: {dropped} frame(s) dropped before it")
        if self._last_delivery is not None:
            self.intervals.append(frame.t_delivery - self._last_delivery)
        self._last_delivery = frame.t_delivery
        if self.t_first is None:
            self.t_first = frame.t_capture
        elif frame.t_capture - self.t_first > self.duration + 1e-9:
            raise StopRun("duration reached")
        self.current = FrameTiming(frame.index, frame.t_capture, frame.t_delivery, read_end,
                                   dropped=dropped)
        self.frames += 1
        self.last_frame = frame
        return frame

    def end_warmup(self) -> None:
        """Stop the first frame's keep-alive heartbeats (after its command, or at the end)."""
        if self._keepalive is not None:
            ka, self._keepalive = self._keepalive, None
            ka.__exit__(None, None, None)

    def timing_columns(self) -> dict[str, float]:
        """Timing columns for the current frame's row (and the running statistics)."""
        c = self.current
        if c is None:
            return {}
        now = time.perf_counter()
        sent = math.isfinite(c.cmd_start)
        proc = (c.cmd_start if sent else now) - c.read_end
        cmd = (c.cmd_end - c.cmd_start) if sent else 0.0
        cam = c.t_delivery - c.t_capture if math.isfinite(c.t_delivery) else math.nan
        latency = cam + proc + cmd
        over = proc > self.budget and self.frames > 1  # frame 1 warms up caches and JITs
        self.proc.append(proc)
        self.cmd.append(cmd)
        self.latency.append(latency)
        if over:
            self.over_budget += 1
            self._warn(f"frame {c.index}: processing {units.s_to_ms(proc):.1f} ms "
                       "exceeds the budget "
                       f"of {units.s_to_ms(self.budget):.1f} ms")
        return {
            "frame": float(c.index),
            "proc_s": proc,
            "cmd_s": cmd,
            "latency_total_s": latency,
            "dropped": float(c.dropped),
            "over_budget": float(over),
        }

    def recorder(self, inner: Any) -> _PacedRecorder:
        """Wrap a Recorder (or None) so each row gets the timing columns."""
        return _PacedRecorder(self, inner)

    def stats(self) -> dict[str, Any]:
        """Latency, jitter and dropped-frame statistics of the run so far (SI)."""

        def q(values: list[float], p: float) -> float | None:
            v = np.asarray(values, float)
            v = v[np.isfinite(v)]
            return float(np.percentile(v, p)) if v.size else None

        iv = np.asarray(self.intervals, float)
        return {
            "frames": self.frames,
            "dropped_frames": self.dropped,
            "over_budget_frames": self.over_budget,
            "budget_s": self.budget,
            "camera_waits": self.camera_waits,
            "proc_median_s": q(self.proc, 50),
            "proc_p99_s": q(self.proc, 99),
            "cmd_median_s": q(self.cmd, 50),
            "latency_median_s": q(self.latency, 50),
            "latency_p99_s": q(self.latency, 99),
            "frame_interval_median_s": q(self.intervals, 50),
            "frame_jitter_s": float(np.std(iv)) if iv.size > 1 else None,
        }


class _PacedSource:
    def __init__(self, pacer: Pacer) -> None:
        self._p = pacer

    def read(self, roi: Any = None) -> Frame | None:
        if self._p.full_frames:
            roi = None
        return self._p.read(roi)

    def close(self) -> None:
        self._p._source.close()

    def __getattr__(self, name: str) -> Any:  # the source's extras (camera, eof, ...)
        return getattr(self._p._source, name)


class _PacedActuator:
    def __init__(self, pacer: Pacer) -> None:
        self._p = pacer

    def command_tilt(self, tilt_ref: np.ndarray) -> None:
        c = self._p.current
        t0 = time.perf_counter()
        try:
            self._p._actuator.command_tilt(tilt_ref)
        finally:
            self._p.end_warmup()
        if c is not None:
            if not math.isfinite(c.cmd_start):
                c.cmd_start = t0
            c.cmd_end = time.perf_counter()

    def measured_tilt(self) -> np.ndarray:
        return self._p._actuator.measured_tilt()

    def level(self) -> None:
        self._p._actuator.level()

    def close(self) -> None:
        self._p._actuator.close()

    def __getattr__(self, name: str) -> Any:
        return getattr(self._p._actuator, name)


class _PacedRecorder:
    def __init__(self, pacer: Pacer, inner: Any) -> None:
        self._p = pacer
        self.inner = inner
        self.rows = 0

    def write(self, row: dict[str, float]) -> None:
        row = dict(row)
        row.update(self._p.timing_columns())
        self.rows += 1
        if self._p.frame_hook is not None and self._p.last_frame is not None:
            self._p.frame_hook(self._p.last_frame, row)
        if self._p.progress is not None:
            self._p.progress(row.get("t_s", math.nan))
        if self.inner is not None:
            self.inner.write(row)

    def close(self, summary: dict[str, Any] | None = None) -> None:
        # The loop may close its recorder when it ends; the run's own summary
        # (status, timing, link statistics) is added by :meth:`finish`.
        self.loop_summary = dict(summary or {})

    loop_summary: dict[str, Any] = {}  # noqa: RUF012 - replaced per instance in close()

    def finish(self, summary: dict[str, Any]) -> None:
        """Really close the wrapped recorder, with the loop's and the run's summaries."""
        if self.inner is not None:
            self.inner.close({**self.loop_summary, **summary})


# ==== the rig file ============================================================================
@dataclass(frozen=True)
class CameraConfig:
    """``[camera]``: where frames come from.

    Attributes
    ----------
    source : str
        ``"0"``, ``"1"`` ... a device index; a video file path; or ``"sim"``:
        the simulated camera over the emulated board (``board.port = "emulator"``).
    fps : float
        Frame rate, frames/s.
    latency : float
        Capture-to-delivery latency, s (file: ``latency_ms``).
    width, height : int
        Image size, px.
    calibration : str
        File with the projection matrix (JSON with ``"M"``, mm, m34 = 1, as
        ``ballplate calibrate --json`` writes); empty: the parameters' matrix.
    timeout : float
        Longest wait for frames before the run stops, s (``timeout_ms``).
    """

    source: str = "sim"
    fps: float = 50.0
    latency: float = 0.030
    width: int = 640
    height: int = 480
    calibration: str = ""
    timeout: float = 1.0


@dataclass(frozen=True)
class BoardConfig:
    """``[board]``: the motor board.

    Attributes
    ----------
    port : str
        Serial device, or ``"emulator"`` for the built-in board emulator.
    baud : int
        Baud rate.
    timeout : float
        Reply timeout, s (``timeout_ms``).
    watchdog : float
        Board watchdog asked for, s (``watchdog_ms``).
    """

    port: str = "emulator"
    baud: int = 115200
    timeout: float = 0.05
    watchdog: float = 0.3


@dataclass(frozen=True)
class AxesConfig:
    """``[axes]``: how the rig's motors map to the paper's tilt convention.

    Attributes
    ----------
    sign : tuple of float
        +1 or -1 per axis (alpha, beta).
    offset : tuple of float
        Encoder reading when the plate is level, per axis, rad (``offset_deg``).
    """

    sign: tuple[float, float] = (1.0, 1.0)
    offset: tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True)
class SafetyConfig:
    """``[limits]``: software limits and ball-loss handling.

    Attributes
    ----------
    tilt_max : float
        Largest plate-angle reference, rad (``tilt_deg``).
    tilt_rate_max : float
        Largest reference rate, rad/s (``tilt_rate_deg_s``).
    ball_lost : float
        Ball unseen this long: level the plate, reset the integrators, s
        (``ball_lost_ms``).
    budget : float
        Processing budget per frame as a fraction of the frame period: a frame
        over it is counted and warned about.
    """

    tilt_max: float = math.radians(10.0)
    tilt_rate_max: float = 3.0
    ball_lost: float = 0.5
    budget: float = 0.5


@dataclass(frozen=True)
class ControllerConfig:
    """``[controller]``: which controller and where it goes.

    Attributes
    ----------
    name : str
        ``"default"``, ``"pid"`` (the paper's cascade PID), ``"lqr"``, ...
    target : tuple of float
        Ball target on the plate, m (``target_mm``).
    start : tuple of float
        Where the (simulated) ball starts, m (``start_mm``).
    trajectory : str
        Optional trajectory ``circle:R,T`` etc. (mm, s), centred on the target.
    duration : float
        Run length, s (0: until stopped).
    params : str
        Optional RigParams TOML (the model the controller is designed on and,
        with the emulator, the simulated rig); empty: the defaults.
    gains : ballplate.control.GainOverrides
        Overrides of the model-derived gains, from the subtables
        ``[controller.pid]``, ``[controller.inner]`` and ``[controller.lqr]`` (SI).
    """

    name: str = "default"
    target: tuple[float, float] = (0.05, 0.05)
    start: tuple[float, float] = (0.0, 0.0)
    trajectory: str = ""
    duration: float = 10.0
    params: str = ""
    gains: GainOverrides = field(default_factory=GainOverrides)

    def make_controller(self, params: RigParams, name: str | None = None) -> Any:
        """The outer controller (``name`` or this section's), with the gain overrides."""
        from ballplate.control import make_controller

        return make_controller(name or self.name, params, self.gains)

    def inner_design(self, params: RigParams) -> Any:
        """The inner-loop design with the ``[controller.inner]`` overrides (None: none)."""
        return self.gains.inner_design(params) if self.gains.inner else None


@dataclass(frozen=True)
class RigConfig:
    """A whole rig file, resolved, SI units.

    Attributes
    ----------
    name : str
        Rig name (used in run-folder names).
    camera, board, axes, limits, controller
        The sections.
    source : str
        Where it was read from.
    """

    name: str = "rig"
    camera: CameraConfig = field(default_factory=CameraConfig)
    board: BoardConfig = field(default_factory=BoardConfig)
    axes: AxesConfig = field(default_factory=AxesConfig)
    limits: SafetyConfig = field(default_factory=SafetyConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    source: str = "<defaults>"

    def to_dict(self) -> dict[str, Any]:
        """Plain nested dict (SI units), for the run's ``config.toml``."""
        d = asdict(self)
        d["controller"]["gains"] = self.controller.gains.to_dict()
        return d

    def base_dir(self) -> Path:
        """Folder the rig file's relative paths are taken from."""
        return Path(self.source).parent if self.source != "<defaults>" else Path(".")

    def params(self) -> RigParams:
        """RigParams of the rig: the ``controller.params`` file, then camera overrides."""
        from dataclasses import replace

        base = RigParams()
        if self.controller.params:
            base = RigParams.load_toml(self.base_dir() / self.controller.params)
        cam = replace(base.camera, fps=self.camera.fps, latency=self.camera.latency,
                      width=self.camera.width, height=self.camera.height)
        if self.camera.calibration:
            cam = replace(cam, projection=load_calibration(
                self.base_dir() / self.camera.calibration))
        try:
            return base.replace(camera=cam)
        except ParamsError as exc:
            raise RigFileError(f"{self.source}: {exc}") from None


def _ms_to_s(v: float) -> float:
    """Milliseconds (rig file) to seconds."""
    return units.ms_to_s(float(v))


# key in file -> (field, converter to SI, kind)
_SCHEMA: dict[str, dict[str, tuple[str, Any, str]]] = {
    "camera": {
        "source": ("source", None, "str_or_int"),
        "fps": ("fps", float, "pos"),
        "latency_ms": ("latency", _ms_to_s, "nonneg"),
        "width": ("width", int, "posint"),
        "height": ("height", int, "posint"),
        "calibration": ("calibration", None, "str"),
        "timeout_ms": ("timeout", _ms_to_s, "pos"),
    },
    "board": {
        "port": ("port", None, "str"),
        "baud": ("baud", int, "posint"),
        "timeout_ms": ("timeout", _ms_to_s, "pos"),
        "watchdog_ms": ("watchdog", _ms_to_s, "pos"),
    },
    "axes": {
        "sign": ("sign", None, "signs"),
        "offset_deg": ("offset", units.deg_to_rad, "pair"),
    },
    "limits": {
        "tilt_deg": ("tilt_max", units.deg_to_rad, "pos"),
        "tilt_rate_deg_s": ("tilt_rate_max", units.deg_to_rad, "pos"),
        "ball_lost_ms": ("ball_lost", _ms_to_s, "pos"),
        "budget": ("budget", float, "pos"),
    },
    "controller": {
        "name": ("name", None, "str"),
        "target_mm": ("target", units.mm_to_m, "pair"),
        "start_mm": ("start", units.mm_to_m, "pair"),
        "trajectory": ("trajectory", None, "str"),
        "duration_s": ("duration", float, "nonneg"),
        "params": ("params", None, "str"),
    },
}
_SECTIONS = {"camera": CameraConfig, "board": BoardConfig, "axes": AxesConfig,
             "limits": SafetyConfig, "controller": ControllerConfig}


def _check_value(src: str, key: str, kind: str, value: Any) -> Any:
    def bad(what: str) -> RigFileError:
        return RigFileError(f"{src}: '{key}' must be {what}, got {value!r}")

    if kind == "str":
        if not isinstance(value, str):
            raise bad("a string")
        return value
    if kind == "str_or_int":
        if isinstance(value, bool) or not isinstance(value, str | int):
            raise bad("a device index or a file path")
        return str(value)
    if kind in ("pos", "nonneg"):
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise bad("a number")
        if not math.isfinite(value) or value < 0 or (kind == "pos" and value == 0):
            raise bad("a positive number" if kind == "pos" else "zero or more")
        return float(value)
    if kind == "posint":
        if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
            raise bad("a positive whole number")
        return value
    if kind == "pair":
        if (not isinstance(value, list) or len(value) != 2
                or not all(isinstance(v, int | float) and not isinstance(v, bool)
                           and math.isfinite(v) for v in value)):
            raise bad("a list of two numbers")
        return [float(v) for v in value]
    if kind == "signs":
        if not isinstance(value, list) or len(value) != 2 or any(
            v not in (1, -1) or isinstance(v, bool) for v in value
        ):
            raise bad("a list of two signs, e.g. [1, -1]")
        return (float(value[0]), float(value[1]))
    raise AssertionError(kind)  # pragma: no cover


def rig_from_dict(data: dict[str, Any], source: str = "<dict>") -> RigConfig:
    """Build a :class:`RigConfig` from a parsed rig file.

    Raises
    ------
    RigFileError
        Unknown section or key, wrong type or value; the message names the
        file and the key (``section.key``).
    """
    kwargs: dict[str, Any] = {"source": source}
    for sec, body in data.items():
        if sec == "name":
            if not isinstance(body, str):
                raise RigFileError(f"{source}: 'name' must be a string, got {body!r}")
            kwargs["name"] = body
            continue
        if sec not in _SCHEMA:
            known = ", ".join(["name", *_SCHEMA])
            what = "section" if isinstance(body, dict) else "top-level key"
            raise RigFileError(f"{source}: unknown {what} '{sec}' (known: {known})")
        if not isinstance(body, dict):
            raise RigFileError(f"{source}: '{sec}' must be a table [{sec}]")
        schema = _SCHEMA[sec]
        fields_: dict[str, Any] = {}
        if sec == "controller":  # the gain tables [controller.pid] ... (ballplate.control)
            tables = {k: body[k] for k in body if isinstance(body[k], dict)}
            body = {k: v for k, v in body.items() if k not in tables}
            try:
                fields_["gains"] = GainOverrides.from_dict(tables, source)
            except ControlError as exc:
                raise RigFileError(str(exc)) from None
        for key, value in body.items():
            full = f"{sec}.{key}"
            if key not in schema:
                extra = ", [controller.pid], [controller.inner], [controller.lqr]" if (
                    sec == "controller") else ""
                raise RigFileError(
                    f"{source}: unknown key '{full}' (known: {', '.join(schema)}{extra})"
                )
            name, conv, kind = schema[key]
            v = _check_value(source, full, kind, value)
            if conv is not None:
                v = conv(v)
                if isinstance(v, np.ndarray):
                    v = tuple(float(x) for x in v)
                elif isinstance(v, np.generic):
                    v = v.item()
            if kind == "pair" and not isinstance(v, tuple):
                v = tuple(v)
            fields_[name] = v
        kwargs[sec] = _SECTIONS[sec](**fields_)
    rig = RigConfig(**kwargs)
    from ballplate.control import controller_names

    if rig.controller.name not in controller_names():
        raise RigFileError(f"{source}: 'controller.name' = {rig.controller.name!r} is unknown "
                           f"(known: {', '.join(controller_names())})")
    if rig.camera.source == "sim" and rig.board.port != "emulator":
        raise RigFileError(f"{source}: 'camera.source' = \"sim\" needs 'board.port' = "
                           f"\"emulator\" (the simulated camera sees the emulated plant)")
    if rig.limits.tilt_max > math.radians(30.0):
        raise RigFileError(f"{source}: 'limits.tilt_deg' = "
                           f"{units.rad_to_deg(rig.limits.tilt_max):g} is beyond 30 degrees")
    return rig


def load_rig(path: str | Path) -> RigConfig:
    """Read a rig file (TOML).

    Raises
    ------
    RigFileError
        Missing or unreadable file, bad TOML, unknown keys or bad values: one
        line naming the file and the key.
    """
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise RigFileError(f"{p}: cannot read the rig file ({exc.strerror})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise RigFileError(f"{p}: not valid TOML ({exc})") from None
    return rig_from_dict(data, source=str(p))


def load_calibration(path: str | Path) -> tuple[tuple[float, ...], ...]:
    """Projection matrix from a calibration JSON (key ``"M"``, 3x4, mm, m34 = 1), in metres.

    Raises
    ------
    RigFileError
        Missing file, bad JSON, no ``M`` or not 3x4 finite numbers.
    """
    p = Path(path)
    try:
        data = json.loads(p.read_text())
    except OSError as exc:
        raise RigFileError(f"{p}: cannot read the calibration file ({exc.strerror}); "
                           "check 'camera.calibration'") from None
    except json.JSONDecodeError as exc:
        raise RigFileError(f"{p}: not valid JSON ({exc.msg}, line {exc.lineno})") from None
    M = data.get("M") if isinstance(data, dict) else None
    try:
        arr = np.array(M, dtype=float)
    except (TypeError, ValueError):
        arr = np.zeros(0)
    if arr.shape != (3, 4) or not np.all(np.isfinite(arr)):
        raise RigFileError(f"{p}: 'M' must be a 3x4 matrix of numbers (mm, m34 = 1)")
    arr = units.projection_mm_to_m(arr / arr[2, 3])
    return tuple(tuple(float(v) for v in row) for row in arr)


def rig_template(params: RigParams | None = None) -> str:
    """The commented rig-file template that ``ballplate rig init`` writes.

    Its gain tables show, commented out, the gains derived from ``params``
    (default ``RigParams()``), so a user sees what an override replaces.
    """
    return _TEMPLATE + _gains_template(params or RigParams())


def _gains_template(params: RigParams) -> str:
    """The ``[controller.pid]``, ``[controller.inner]``, ``[controller.lqr]`` tables, commented."""
    from dataclasses import asdict

    from ballplate.control import LQRWeights, design_inner_pid, design_outer_pid

    def pair(a: float, b: float) -> str:
        return f"[{a:.6g}, {b:.6g}]"

    outer = design_outer_pid(params).gains
    inner = design_inner_pid(params).gains
    units_pid = {"kp": "rad/m", "ki": "rad/(m s)", "kd": "rad s/m", "tf": "s, derivative filter",
                 "b": "setpoint weight on the P term"}
    units_inner = {"kp": "V/rad", "ki": "V/(rad s)", "kd": "V s/rad", "tf": "s, derivative filter",
                   "b": "setpoint weight on the P term"}
    units_lqr = {"pos": "m, position error", "vel": "m/s, velocity error",
                 "tilt": "rad, tilt off the feedforward", "integral": "m s, integrated error",
                 "input": "rad, tilt reference"}
    lines = [
        "",
        "# Gain overrides (optional).  Every gain is derived from the model (docs/control.md);",
        "# a key given here replaces that one value, the others keep theirs.  Gains are in SI",
        "# (m, rad, s, V), unlike the rest of this file.  The values shown are the ones derived",
        "# from the default parameters.  Tables of a controller that does not run are ignored.",
        "[controller.pid]",
        "# outer PID of the paper's cascade (name = \"pid\"; eq. 16, parallel form), per axis",
        "# [x, y]; a single number sets both axes",
    ]
    lines += [f"# {k} = {pair(getattr(outer, k), getattr(outer, k))}   # {u}"
              for k, u in units_pid.items()]
    lines += [
        "",
        "[controller.inner]",
        "# inner plate-angle PID per axis [alpha, beta], on the encoders at rates.inner_hz:",
        "# sent to the board (GAINS, protocol revision 1.1; a board without it keeps its",
        "# firmware's gains, with a warning), used by the emulated board and the simulator",
    ]
    lines += [f"# {k} = {pair(getattr(inner[0], k), getattr(inner[1], k))}   # {u}"
              for k, u in units_inner.items()]
    lines += [
        "",
        "[controller.lqr]",
        "# LQR with integral action (name = \"lqr\" or \"default\"): Bryson's-rule scales,",
        "# the largest acceptable value of each signal; smaller = weighed more",
    ]
    lines += [f"# {k} = {v:.6g}   # {units_lqr[k]}" for k, v in asdict(LQRWeights()).items()]
    return "\n".join(lines) + "\n"


_TEMPLATE = '''\
# ballplate rig file (TOML).  Units for people: mm, degrees, ms; converted to SI on load.
# Run it with:  ballplate run --rig THIS_FILE
# Every key is optional; the value shown is the default.
name = "rig"

[camera]
# "0", "1", ... a camera device index; a video file path; or "sim": the simulated camera
# looking at the emulated board's plant (needs board.port = "emulator").
source = "sim"
fps = 50.0
# capture (mid-exposure) to delivery latency: measure it (see docs/rig.md); typical USB: 30 ms
latency_ms = 30.0
width = 640
height = 480
# calibration JSON with "M" (3x4, mm, m34 = 1), as `ballplate calibrate --json` prints;
# "" uses the paper's eq. 10 camera.  Relative paths are taken from this file's folder.
calibration = ""
# stop (plate levelled) when no frame arrives for this long
timeout_ms = 1000.0

[board]
# serial device (/dev/ttyUSB0, COM3) or "emulator" (built-in board emulator on a pty)
port = "emulator"
baud = 115200
# reply timeout; the board levels the plate by itself when the host is silent for watchdog_ms
timeout_ms = 50.0
watchdog_ms = 300.0

[axes]
# +1 or -1 per axis (alpha about X, beta about Y; paper eq. 4: beta > 0 rolls the ball to +x,
# alpha > 0 rolls it to -y).  Flip a sign if the ball runs away from the target on that axis.
sign = [1, 1]
# encoder reading with the plate level (use a spirit level), degrees
offset_deg = [0.0, 0.0]

[limits]
# software limits, also declared to the board (it applies the smaller of its own and these)
tilt_deg = 10.0
tilt_rate_deg_s = 171.9
# ball unseen this long: level the plate smoothly, reset the integrators, resume when found
ball_lost_ms = 500.0
# warn when a frame's processing takes more than this fraction of the frame period
budget = 0.5

[controller]
# "default" (the best available), "pid" (the paper's cascade PID, eq. 16), "lqr"
name = "default"
target_mm = [50.0, 50.0]
# where the simulated ball starts (emulator only)
start_mm = [0.0, 0.0]
# optional: "circle:R,T", "figure8:R,T", "square:R,T" (mm, s) centred on target_mm
trajectory = ""
# run length in s; 0 runs until Ctrl-C
duration_s = 10.0
# optional RigParams TOML (model for the controller design; the simulated rig); "" = defaults
params = ""
'''



class ReplayActuator:
    """The actuator of a replay: logs nothing, moves nothing; tilts from a recorded log.

    Parameters
    ----------
    camera : OpenCVCamera
        The video being replayed (its frame counter picks the tilt row).
    tilts : list of (alpha, beta), optional
        Encoder tilt per frame, rad (from the recorded run's log); level if None.
    """

    def __init__(self, camera: Any, tilts: list[tuple[float, float]] | None = None) -> None:
        self.camera = camera
        self.tilts = tilts
        self.last_command = np.zeros(2)

    def command_tilt(self, tilt_ref: np.ndarray) -> None:
        """Keep the command (it is logged by the loop, not sent)."""
        self.last_command = np.asarray(tilt_ref, float)

    def measured_tilt(self) -> np.ndarray:
        """The recorded tilt of the current frame (level without a log), rad."""
        if not self.tilts:
            return np.zeros(2)
        k = min(max(self.camera.index - 1, 0), len(self.tilts) - 1)
        a, b = self.tilts[k]
        return np.array([a if math.isfinite(a) else 0.0, b if math.isfinite(b) else 0.0])

    def level(self) -> None:
        """Nothing to level."""
        self.last_command = np.zeros(2)

    def close(self) -> None:
        """Nothing to release."""


# ==== a whole run: open the rig, run the loop under the guards, close everything =============
@dataclass
class OpenRig:
    """The devices of an opened rig, ready for :func:`run_session`.

    Attributes
    ----------
    source : FrameSource
    actuator : Actuator
    params : RigParams
        The rig's parameters (camera matrix from the calibration file).
    clock : callable
        Rig clock, s.
    wait : callable
        ``wait(dt)``: let ``dt`` seconds of the rig clock pass.
    emulator : BoardEmulator or None
        The in-process board emulator, when ``board.port = "emulator"``.
    kind : str
        ``"simulator"``, ``"emulator"`` or ``"serial"``.
    """

    source: Any
    actuator: Any
    params: RigParams
    clock: Any
    wait: Any
    emulator: Any = None
    kind: str = "serial"

    def close(self) -> None:
        """Close the devices, once (errors while closing are ignored: we are leaving)."""
        if getattr(self, "_closed", False):
            return
        self._closed = True
        for dev in (self.source, self.actuator):
            try:
                dev.close()
            except Exception:  # noqa: BLE001, S110 - closing must not hide the real outcome
                pass
        if self.emulator is not None:
            self.emulator.close()


def open_simulator(params: RigParams, seed: int = 0,
                   ball_pos: tuple[float, float] = (0.0, 0.0),
                   inner_design: Any = None) -> OpenRig:
    """The simulator (``ballplate.loop.SimulatedRig``) as an :class:`OpenRig`.

    ``inner_design``: gains of its inner loop (``ballplate.control.InnerDesign``;
    default designed from ``params``).
    """
    from ballplate.control import make_crank_pids
    from ballplate.loop import SimulatedRig

    inner = make_crank_pids(params, inner_design) if inner_design is not None else None
    rig = SimulatedRig(params, seed=seed, ball_pos=ball_pos, inner=inner)
    return OpenRig(rig, rig, params, clock=lambda: rig.plant.t, wait=None, kind="simulator")


def open_rig(rig: RigConfig, seed: int = 0, params: RigParams | None = None) -> OpenRig:
    """Open the camera and the board a rig file describes.

    Raises
    ------
    RigFileError
        Bad parameter or calibration files named by the rig file.
    BoardError, CameraError
        A device cannot be opened.
    """
    params = params or rig.params()
    emulator = None
    if rig.board.port == "emulator":
        from ballplate.emulator import BoardEmulator

        # the emulated board starts with its designed gains; [controller.inner] reaches
        # it over the wire (GAINS), as it reaches a real board
        emulator = BoardEmulator(params, clock="lockstep", seed=seed,
                                 ball_pos=rig.controller.start).start()
        port, clock, wait = emulator.port, (lambda: emulator.t), emulator.advance
    else:
        port, clock, wait = rig.board.port, time.monotonic, time.sleep
    source: Any = None
    board: SerialBoard | None = None
    try:
        # the camera first: opening a device can take longer than the board's watchdog
        src = rig.camera.source
        if src == "sim":
            from ballplate.emulator import EmulatedCamera

            source = EmulatedCamera(emulator, seed=seed)
        else:
            dev: int | str = int(src) if src.isdigit() else str(rig.base_dir() / src)
            source = OpenCVCamera(dev, fps=rig.camera.fps, latency=rig.camera.latency,
                                  width=rig.camera.width, height=rig.camera.height,
                                  clock=clock, paced=True)
        board = SerialBoard(
            port, baud=rig.board.baud, timeout=rig.board.timeout,
            tilt_max=min(rig.limits.tilt_max, params.limits.tilt_command_max),
            tilt_rate_max=rig.limits.tilt_rate_max, watchdog=rig.board.watchdog,
            sign=rig.axes.sign, offset=rig.axes.offset, clock=clock,
        )
        design = rig.controller.inner_design(params)
        if design is not None:  # only when the rig file gives [controller.inner]
            board.set_inner_gains(design.gains)
    except BaseException:
        if board is not None:
            board.close()
        if source is not None:
            source.close()
        if emulator is not None:
            emulator.close()
        raise
    return OpenRig(source, board, params, clock, wait, emulator,
                   "emulator" if emulator is not None else "serial")


@dataclass
class SessionResult:
    """How a run ended.

    Attributes
    ----------
    status : str
        ``"ok"`` (ran its duration), ``"source_ended"``, ``"lost"`` (ball lost
        at the end), ``"stopped"`` (signal) or ``"error"``.
    message : str
        One line for the user.
    exit_code : int
        0 (ok or stopped on request) or 1 (runtime failure).
    summary : dict
        What went into ``summary.json``.
    level : bool or None
        Whether the plate was seen level at the end (None: could not tell).
    """

    status: str
    message: str
    exit_code: int
    summary: dict[str, Any]
    level: bool | None = None


def settle_level(rig: OpenRig, timeout: float = 2.0, tol: float = 2e-3) -> bool | None:
    """Command the plate level and wait (rig clock) until the encoders read level.

    Returns True (level), False (not level in ``timeout``) or None (the
    actuator could not be reached).
    """
    act = rig.actuator
    try:
        if hasattr(act, "settle_level"):
            wait = rig.wait or time.sleep
            return bool(act.settle_level(timeout=timeout, tol=tol, wait=wait))
        act.level()
        # an actuator without settle_level (optional, docs/develop.md) may move only while
        # frames are read (a simulated rig): read them until level for 5 frames
        t_end = rig.clock() + timeout
        good = 0
        while rig.clock() < t_end and good < 5:
            if rig.source.read() is None:
                break
            good = good + 1 if np.max(np.abs(act.measured_tilt())) < tol else 0
        return good >= 5 or bool(np.max(np.abs(act.measured_tilt())) < tol)
    except HardwareError:
        return None


def run_session(
    rig: OpenRig,
    loop_factory: Any,
    reference: Any,
    duration: float,
    recorder: Any = None,
    *,
    timeout: float = 1.0,
    budget: float | None = None,
    warn: Any = None,
    stop_signals: bool = False,
    progress: Any = None,
    frame_hook: Any = None,
    extra_summary: dict[str, Any] | None = None,
) -> SessionResult:
    """Run the loop on an opened rig with pacing, safety and a complete record.

    Parameters
    ----------
    rig : OpenRig
    loop_factory : callable
        ``loop_factory(source, actuator, recorder) -> ballplate.loop.Loop``.
    reference : callable
        ``reference(t) -> RefPoint``, t from the first frame.
    duration : float
        Run length, s of the rig clock (inf: until stopped).
    recorder : RunRecorder, optional
    timeout : float
        Longest wait for camera frames, s.
    budget : float, optional
        Processing budget per frame, s; default half the frame period.
    warn : callable, optional
        ``warn(line)`` for warnings during the run.
    stop_signals : bool
        Install SIGINT and SIGTERM handlers that end the run cleanly
        (level, flush, close, exit 0); restored afterwards.
    progress : callable, optional
        ``progress(t)`` after every frame with the run time, s.
    frame_hook : callable, optional
        ``frame_hook(frame, row)`` after every frame (e.g. the annotated
        video); with a hook the camera delivers full frames (no ROI).
    extra_summary : dict, optional
        More entries for ``summary.json``.

    Returns
    -------
    SessionResult
        Never raises for device faults: they end the run with status "error".
    """
    import signal

    budget = rig.params.camera.period * 0.5 if budget is None else budget
    if warn is not None:  # e.g. a board that cannot take [controller.inner]
        for line in getattr(rig.actuator, "warnings", ()):
            warn(line)
    # keep-alive during warm-up on real boards; the lock-step emulator's clock stands still
    pacer = Pacer(rig.source, rig.actuator, clock=rig.clock, timeout=timeout, budget=budget,
                  warn=warn, keepalive=rig.kind == "serial")
    pacer.progress = progress
    if frame_hook is not None:
        pacer.full_frames = True
        pacer.frame_hook = frame_hook
    prec = pacer.recorder(recorder)
    old: dict[int, Any] = {}
    if stop_signals:
        def _on_signal(signum: int, _frame: Any) -> None:
            pacer.stop = signal.Signals(signum).name

        # installed until the end: a second Ctrl-C does not cut the levelling short
        for sig in (signal.SIGINT, signal.SIGTERM):
            old[sig] = signal.signal(sig, _on_signal)
    status, message, code = "ok", "run completed", 0
    loop_result = None
    loop = None
    t0 = rig.clock()
    try:
        try:
            loop = loop_factory(pacer.source, pacer.actuator, prec)
            loop_result = loop.run(reference, duration, t0)
            status = loop_result.status
            message = {
                "ok": "run completed",
                "source_ended": "the camera source ended",
                "lost": "run completed with the ball lost",
            }.get(status, status)
            if status == "source_ended" and getattr(rig.source, "status", "ok") != "ok":
                message = "the ball left the plate"
        except StopRun as exc:
            status, message = "stopped", f"stopped by {exc.reason}"
        except KeyboardInterrupt:
            status, message = "stopped", "stopped by SIGINT"
        except HardwareError as exc:
            status, message, code = "error", str(exc), 1
        except Exception as exc:  # noqa: BLE001 - no traceback for the user; the log is kept
            status, message, code = "error", f"internal error: {type(exc).__name__}: {exc}", 1
        pacer.end_warmup()
        run_time = float(rig.clock() - t0)
        level = settle_level(rig) if rig.kind != "replay" else True
        if level is None and getattr(rig.actuator, "level_sent", False):
            message += "; LEVEL sent, the board answered once: its watchdog levels the plate"
        elif level is None:
            message += "; the board is unreachable: its watchdog levels the plate"
        elif not level:
            message += "; the plate did not read level within 2 s"
        summary: dict[str, Any] = {
            "status": status,
            "message": message,
            "exit_code": code,
            "rig": rig.kind,
            "duration_s": run_time,
            "level_at_end": level,
            "timing": pacer.stats(),
            "lost_events": getattr(loop, "lost_events", None),
        }
        link = getattr(rig.actuator, "stats", None)
        if callable(link):
            summary["board"] = link()
        if rig.emulator is not None:
            core = rig.emulator.core
            summary["emulator"] = {
                "watchdog_trips": core.watchdog_trips,
                "final_tilt_rad": core.plant.tilt().tolist(),
                "final_measured_tilt_rad": core.plant.measured_tilt().tolist(),
                "final_reference_rad": core.ref.tolist(),
            }
        if extra_summary:
            summary.update(extra_summary)
        if loop_result is not None:
            summary["loop_status"] = loop_result.status
        notes = _notes(summary)
        if notes:
            message = summary["message"] = f"{message} ({notes})"
        rig.close()  # BYE first: the board need not wait through the plots
        prec.finish(summary)
    finally:
        rig.close()
        for sig, handler in old.items():
            signal.signal(sig, handler)
    return SessionResult(status, message, code, summary, level)


__all__ = [
    "AxesConfig",
    "BoardConfig",
    "BoardError",
    "CameraConfig",
    "CameraError",
    "ControllerConfig",
    "HardwareError",
    "FrameTiming",
    "OpenCVCamera",
    "OpenRig",
    "Pacer",
    "ReplayActuator",
    "RigConfig",
    "RigFileError",
    "SafetyConfig",
    "SerialBoard",
    "SessionResult",
    "StopRun",
    "load_calibration",
    "load_rig",
    "open_rig",
    "open_simulator",
    "rig_from_dict",
    "rig_template",
    "run_session",
    "settle_level",
]

"""The motor board on a serial port (pyserial), speaking the protocol of
:mod:`ballplate.rig.protocol` (``docs/protocol.md``); an :class:`~ballplate.interfaces.Actuator`.

It enforces the tilt and tilt-rate limits in software and declares them to the
board in the handshake.  pyserial is imported when a port is opened, never at import.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np

from ballplate import units
from ballplate.errors import BoardError, HardwareError
from ballplate.interfaces import (
    CAP_HEARTBEAT,
    CAP_KEEPALIVE,
    CAP_SETTLE_LEVEL,
    CAP_STATS,
    CAP_WARNINGS,
)
from ballplate.rig import protocol as P


# ==== the motor board =====================================================================
class SerialBoard:
    """The motor board on a serial port (an :class:`~ballplate.interfaces.Actuator`).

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
    when the board offers :data:`~ballplate.rig.protocol.CAP_GAINS`, and otherwise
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

    Capabilities: ``heartbeat``, ``keepalive``, ``settle_level``, ``stats``,
    ``warnings`` (``ballplate.interfaces``).
    """

    capabilities = frozenset({CAP_HEARTBEAT, CAP_KEEPALIVE, CAP_SETTLE_LEVEL, CAP_STATS,
                              CAP_WARNINGS})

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
            except serial.SerialTimeoutException:
                # the OS would not take the bytes in time (nobody reading, or a busy
                # machine): like a lost reply, the try is retried, not the port given up
                reply = None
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


def _short(exc: BaseException) -> str:
    """A short reason: the OS error text when there is one (pyserial nests them)."""
    import os

    args = getattr(exc, "args", ())
    if args and isinstance(args[0], int) and args[0] > 0:
        return os.strerror(args[0])
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__



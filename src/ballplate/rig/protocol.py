"""The serial protocol between the host and the motor board, version 1 (revision 1.1).

Binary frames, little-endian, documented in ``docs/protocol.md``::

    0xA5 0x5A | ver | type | seq | len | payload (len bytes) | crc16 (2 bytes, LE)

* ``ver`` is :data:`PROTOCOL_VERSION`; a frame of another version is rejected
  (the board answers :data:`ERR_VERSION`).
* ``seq`` is chosen by the host; the board's reply carries the same ``seq``.
* ``crc16`` is CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection)
  over ``ver .. payload``, computed by :func:`binascii.crc_hqx`.
* ``len`` is at most :data:`MAX_PAYLOAD`.

Revision 1.1 (frame version still 1) adds the GAINS message (inner-loop PID
gains, host -> board) and a capability byte: a host that understands it sends a
13-byte HELLO ending in ``u8 caps`` (:data:`CAP_GAINS`); a 1.1 board then
answers a 28-byte HELLO_REPLY ending in its own ``caps``.  A 1.0 board answers
the long HELLO with :data:`ERR_BAD_LENGTH` and the host falls back to the
12-byte HELLO (no capabilities); a 1.0 host sends the short HELLO and gets the
27-byte reply it expects, so both sides stay compatible.

Every host message gets exactly one reply (``STATE``, ``HELLO_REPLY`` or
``ERROR``), so the host always learns the latest encoder reading and knows the
board has applied its command before it continues.

This module is pure Python (struct, binascii): no serial port here.  The
:class:`Decoder` is a streaming parser that resynchronises on garbage: it looks
for the start bytes, and a frame whose length is impossible or whose CRC fails
costs one byte and the search goes on from the next byte.
"""

from __future__ import annotations

import binascii
import math
import struct
from dataclasses import dataclass, field

from ballplate.errors import ProtocolError

PROTOCOL_VERSION = 1
"""Version carried in every frame; bump when a payload layout changes."""

SYNC = b"\xa5\x5a"
HEADER_SIZE = 6  # sync(2) ver type seq len
CRC_SIZE = 2
MAX_PAYLOAD = 64
MAX_FOREIGN = 16
"""Frames of another version a :class:`Decoder` keeps in ``foreign`` (older ones are dropped)."""

# ---- message types: host -> board ---------------------------------------------
HELLO = 0x01
TILT = 0x02
MOTOR = 0x03
LEVEL = 0x04
HEARTBEAT = 0x05
BYE = 0x06
GAINS = 0x07
# ---- message types: board -> host ---------------------------------------------
HELLO_REPLY = 0x81
STATE = 0x82
ERROR = 0xE0

TYPE_NAMES = {
    HELLO: "HELLO",
    TILT: "TILT",
    MOTOR: "MOTOR",
    LEVEL: "LEVEL",
    HEARTBEAT: "HEARTBEAT",
    BYE: "BYE",
    GAINS: "GAINS",
    HELLO_REPLY: "HELLO_REPLY",
    STATE: "STATE",
    ERROR: "ERROR",
}

# ---- error codes (ERROR payload) ------------------------------------------------
ERR_BAD_FRAME = 1
ERR_UNKNOWN_TYPE = 2
ERR_BAD_LENGTH = 3
ERR_NOT_READY = 4
ERR_VERSION = 5
ERR_BAD_VALUE = 6

ERROR_NAMES = {
    ERR_BAD_FRAME: "bad frame",
    ERR_UNKNOWN_TYPE: "unknown message type",
    ERR_BAD_LENGTH: "bad payload length",
    ERR_NOT_READY: "no HELLO yet",
    ERR_VERSION: "protocol version mismatch",
    ERR_BAD_VALUE: "value not finite or out of range",
}

# ---- capability bits (HELLO and HELLO_REPLY, revision 1.1) ----------------------------
CAP_GAINS = 0x01
"""The sender understands GAINS (host: wants to send it; board: applies it)."""
CAPS_HOST = CAP_GAINS
"""Capabilities this implementation has (declared in the HELLO, offered in the reply)."""

# ---- STATE flags ------------------------------------------------------------------
FLAG_WATCHDOG = 0x01
"""The watchdog tripped: the board is levelling the plate on its own."""
FLAG_LIMITED = 0x02
"""The last reference was clamped by the tilt or tilt-rate limit."""
FLAG_MOTOR_MODE = 0x04
"""Open-loop motor voltages (MOTOR) are applied instead of the tilt loop."""
FLAG_FAULT = 0x08
"""The board's plant reports a fault (e.g. the ball left the plate, emulator only)."""

# payload layouts (struct formats, little-endian)
_HELLO = struct.Struct("<fff")  # tilt_max rad, tilt_rate_max rad/s, watchdog s
_CAPS = struct.Struct("<B")  # revision 1.1: capability bits appended to HELLO / HELLO_REPLY
_HELLO_REPLY = struct.Struct("<BBBffffIf")
_GAINS = struct.Struct("<10f")  # (kp, ki, kd, tf, b) of alpha, then of beta
GAIN_FIELDS = ("kp", "ki", "kd", "tf", "b")
"""Per-axis order of the GAINS payload (the fields of ``ballplate.control.PIDGains``)."""
_PAIR = struct.Struct("<ff")
_STATE = struct.Struct("<IiiffffB")
_ERROR_HEAD = struct.Struct("<BB")



@dataclass(frozen=True)
class Message:
    """One decoded frame.

    Attributes
    ----------
    type : int
        Message type (:data:`HELLO`, :data:`STATE`, ...).
    seq : int
        Sequence number 0..255.
    payload : bytes
        Raw payload; decode with :func:`parse`.
    version : int
        Protocol version found in the frame.
    """

    type: int
    seq: int
    payload: bytes = b""
    version: int = PROTOCOL_VERSION

    @property
    def name(self) -> str:
        """Type name, e.g. ``"STATE"``."""
        return TYPE_NAMES.get(self.type, f"0x{self.type:02X}")


@dataclass(frozen=True)
class Hello:
    """Host's handshake: the software limits the host enforces, declared to the board.

    Attributes
    ----------
    tilt_max : float
        Largest plate-angle reference the host will send, rad.
    tilt_rate_max : float
        Largest reference rate, rad/s.
    watchdog : float
        Longest silence from the host before the board levels the plate, s.
    caps : int or None
        ``CAP_*`` bits the host understands (revision 1.1, 13-byte HELLO);
        None: a revision 1.0 HELLO (12 bytes, no capability byte).
    """

    tilt_max: float
    tilt_rate_max: float
    watchdog: float
    caps: int | None = None


@dataclass(frozen=True)
class HelloReply:
    """Board's handshake reply: its versions and the limits it will enforce.

    Attributes
    ----------
    protocol_version : int
        Protocol version the board speaks.
    firmware : tuple of int
        Firmware (major, minor).
    tilt_max : float
        Tilt limit the board applies: the smaller of its mechanical limit and
        the host's declared one, rad.
    tilt_rate_max : float
        Reference rate limit the board applies, rad/s.
    inner_hz : float
        Rate of the board's plate-angle loop, Hz.
    mech_tilt_max : float
        The board's own mechanical tilt limit, rad.
    counts_per_rev : int
        Encoder counts per crank revolution.
    watchdog : float
        Watchdog timeout the board applies, s.
    caps : int
        ``CAP_*`` bits of the board (revision 1.1); 0 from a 1.0 board's 27-byte reply.
    """

    protocol_version: int
    firmware: tuple[int, int]
    tilt_max: float
    tilt_rate_max: float
    inner_hz: float
    mech_tilt_max: float
    counts_per_rev: int
    watchdog: float
    caps: int = 0


@dataclass(frozen=True)
class AxisGains:
    """The inner plate-angle PID of one axis, as the GAINS message carries it (SI).

    Same meaning as ``ballplate.control.PIDGains`` (eq. 16 with a derivative
    filter and a setpoint weight): ``kp`` V/rad, ``ki`` V/(rad s), ``kd`` V s/rad,
    ``tf`` s (derivative filter), ``b`` (-) (setpoint weight).
    """

    kp: float
    ki: float = 0.0
    kd: float = 0.0
    tf: float = 0.0
    b: float = 1.0

    def values(self) -> tuple[float, float, float, float, float]:
        """``(kp, ki, kd, tf, b)``."""
        return (self.kp, self.ki, self.kd, self.tf, self.b)

    def valid(self) -> bool:
        """All finite and >= 0 (what the board accepts; the rig file's rule too)."""
        return all(math.isfinite(v) and v >= 0.0 for v in self.values())


@dataclass(frozen=True)
class Gains:
    """GAINS payload: the board's inner PID per axis, applied bumplessly.

    Attributes
    ----------
    alpha, beta : AxisGains
        Inner loop of the X-axis motor (alpha) and of the Y-axis motor (beta),
        on the plate angle in the board's own axis frame (the host's axis signs
        do not change gains: reference and reading flip together).
    """

    alpha: AxisGains
    beta: AxisGains


@dataclass(frozen=True)
class State:
    """Board state, the reply to every command.

    Attributes
    ----------
    board_time : float
        Board clock, s (microsecond counter; wraps after 71 minutes).
    counts : tuple of int
        Encoder counts (X motor, Y motor).
    tilt : tuple of float
        Encoder-measured plate tilt (alpha, beta), rad.
    reference : tuple of float
        Plate-angle reference the inner loop is following (after the limits), rad.
    flags : int
        ``FLAG_*`` bits.
    """

    board_time: float
    counts: tuple[int, int]
    tilt: tuple[float, float]
    reference: tuple[float, float]
    flags: int = 0


@dataclass(frozen=True)
class ErrorReply:
    """Board's error reply.

    Attributes
    ----------
    code : int
        ``ERR_*`` code.
    about : int
        Type of the message it refers to (0 if unknown).
    text : str
        Short ASCII explanation.
    """

    code: int
    about: int
    text: str

    def describe(self) -> str:
        """One line: code name, message type and text."""
        what = ERROR_NAMES.get(self.code, f"error {self.code}")
        about = TYPE_NAMES.get(self.about, f"0x{self.about:02X}")
        return f"board error '{what}' about {about}: {self.text}"


# ---- encoding -----------------------------------------------------------------------
def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE of ``data`` (check value of b"123456789" is 0x29B1)."""
    return binascii.crc_hqx(data, 0xFFFF)


def encode(msg_type: int, seq: int, payload: bytes = b"", version: int = PROTOCOL_VERSION) -> bytes:
    """One frame, ready for the wire.

    Raises
    ------
    ProtocolError
        Payload longer than :data:`MAX_PAYLOAD` or fields out of byte range.
    """
    if len(payload) > MAX_PAYLOAD:
        raise ProtocolError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
    for name, v in (("type", msg_type), ("seq", seq), ("version", version)):
        if not 0 <= v <= 255:
            raise ProtocolError(f"{name} {v} not in 0..255")
    body = bytes((version, msg_type, seq, len(payload))) + payload
    return SYNC + body + struct.pack("<H", crc16(body))


def encode_hello(seq: int, hello: Hello) -> bytes:
    """HELLO frame: 12 bytes (revision 1.0) or 13 with ``caps`` (revision 1.1)."""
    payload = _HELLO.pack(hello.tilt_max, hello.tilt_rate_max, hello.watchdog)
    if hello.caps is not None:
        payload += _CAPS.pack(hello.caps)
    return encode(HELLO, seq, payload)


def encode_gains(seq: int, gains: Gains) -> bytes:
    """GAINS frame: (kp, ki, kd, tf, b) of alpha then beta, float32 (SI).

    Raises
    ------
    ProtocolError
        A value too large for a float32 (NaN and inf pass: the board refuses them).
    """
    try:
        payload = _GAINS.pack(*gains.alpha.values(), *gains.beta.values())
    except (struct.error, OverflowError, TypeError) as exc:
        raise ProtocolError(f"GAINS: {exc}") from None
    return encode(GAINS, seq, payload)


def encode_tilt(seq: int, alpha: float, beta: float) -> bytes:
    """TILT frame: plate-angle reference (alpha, beta), rad."""
    return encode(TILT, seq, _PAIR.pack(alpha, beta))


def encode_motor(seq: int, vx: float, vy: float) -> bytes:
    """MOTOR frame: open-loop motor voltages (X motor, Y motor), V."""
    return encode(MOTOR, seq, _PAIR.pack(vx, vy))


def encode_hello_reply(seq: int, r: HelloReply, with_caps: bool = True) -> bytes:
    """HELLO_REPLY frame; ``with_caps=False`` gives the 27-byte revision 1.0 layout.

    A board sends the capability byte only to a host whose HELLO carried one.
    """
    payload = _HELLO_REPLY.pack(
        r.protocol_version,
        r.firmware[0],
        r.firmware[1],
        r.tilt_max,
        r.tilt_rate_max,
        r.inner_hz,
        r.mech_tilt_max,
        r.counts_per_rev,
        r.watchdog,
    )
    if with_caps:
        payload += _CAPS.pack(r.caps)
    return encode(HELLO_REPLY, seq, payload)


def encode_state(seq: int, s: State) -> bytes:
    """STATE frame."""
    micros = int(round(s.board_time * 1e6)) & 0xFFFFFFFF
    payload = _STATE.pack(
        micros, s.counts[0], s.counts[1], s.tilt[0], s.tilt[1],
        s.reference[0], s.reference[1], s.flags,
    )
    return encode(STATE, seq, payload)


def encode_error(seq: int, e: ErrorReply) -> bytes:
    """ERROR frame (text cut to fit)."""
    text = e.text.encode("ascii", "replace")[: MAX_PAYLOAD - _ERROR_HEAD.size]
    return encode(ERROR, seq, _ERROR_HEAD.pack(e.code, e.about) + text)


# ---- decoding -----------------------------------------------------------------------
_LAYOUT = {
    HELLO: _HELLO.size,
    TILT: _PAIR.size,
    MOTOR: _PAIR.size,
    LEVEL: 0,
    HEARTBEAT: 0,
    BYE: 0,
    GAINS: _GAINS.size,
    HELLO_REPLY: _HELLO_REPLY.size,
    STATE: _STATE.size,
}
_OPTIONAL_CAPS = (HELLO, HELLO_REPLY)
"""Types whose payload may end in the revision 1.1 capability byte."""


def expected_length(msg_type: int) -> int | None:
    """Payload length of a fixed-layout type, None for ERROR (variable) or unknown types.

    For HELLO and HELLO_REPLY this is the revision 1.0 length; one more byte
    (the capabilities) is also valid.
    """
    return _LAYOUT.get(msg_type)


def parse(msg: Message):
    """Decode a message's payload into its dataclass (or a pair of floats).

    Returns
    -------
    Hello, HelloReply, Gains, State, ErrorReply, tuple of float or None
        ``(a, b)`` for TILT and MOTOR; None for LEVEL, HEARTBEAT and BYE.

    Raises
    ------
    ProtocolError
        Unknown type or a payload of the wrong length.
    """
    t, p = msg.type, msg.payload
    if t == ERROR:
        if len(p) < _ERROR_HEAD.size:
            raise ProtocolError(f"ERROR payload of {len(p)} bytes is too short")
        code, about = _ERROR_HEAD.unpack_from(p)
        return ErrorReply(code, about, p[_ERROR_HEAD.size :].decode("ascii", "replace"))
    n = _LAYOUT.get(t)
    if n is None:
        raise ProtocolError(f"unknown message type 0x{t:02X}")
    caps = None
    if t in _OPTIONAL_CAPS and len(p) == n + _CAPS.size:
        (caps,) = _CAPS.unpack_from(p, n)
        p = p[:n]
    if len(p) != n:
        more = f" or {n + _CAPS.size}" if t in _OPTIONAL_CAPS else ""
        raise ProtocolError(f"{msg.name} payload has {len(p)} bytes, expected {n}{more}")
    if t == HELLO:
        return Hello(*_HELLO.unpack(p), caps=caps)
    if t == GAINS:
        v = _GAINS.unpack(p)
        return Gains(AxisGains(*v[:5]), AxisGains(*v[5:]))
    if t in (TILT, MOTOR):
        return _PAIR.unpack(p)
    if t == HELLO_REPLY:
        v = _HELLO_REPLY.unpack(p)
        return HelloReply(v[0], (v[1], v[2]), v[3], v[4], v[5], v[6], v[7], v[8],
                          caps=caps or 0)
    if t == STATE:
        v = _STATE.unpack(p)
        return State(v[0] * 1e-6, (v[1], v[2]), (v[3], v[4]), (v[5], v[6]), v[7])
    return None


@dataclass
class DecoderStats:
    """What the decoder threw away.

    Attributes
    ----------
    frames : int
        Good frames decoded.
    garbage_bytes : int
        Bytes skipped while looking for a frame start or after a bad frame.
    bad_crc : int
        Candidate frames whose CRC failed.
    bad_version : int
        Frames of another protocol version (CRC good), dropped.
    """

    frames: int = 0
    garbage_bytes: int = 0
    bad_crc: int = 0
    bad_version: int = 0


@dataclass
class Decoder:
    """Streaming frame parser with resynchronisation on garbage.

    Feed it whatever bytes arrive (:meth:`feed`); it returns every complete,
    CRC-checked frame.  A false start (a sync pattern inside garbage, a length
    over :data:`MAX_PAYLOAD`, a CRC failure) costs one byte: the search resumes
    at the next byte, so a real frame hidden behind garbage is still found.  A
    false start whose declared length reaches past the bytes received so far is
    dropped as soon as a complete frame with a good CRC starts inside it, so
    the real frame is not held back until the false one's length has arrived.
    Frames of another protocol version are counted and kept in
    :attr:`foreign` (the board answers them with :data:`ERR_VERSION`), the
    newest :data:`MAX_FOREIGN` of them, so a reader that never empties it
    (the host) does not grow without bound.
    """

    stats: DecoderStats = field(default_factory=DecoderStats)
    foreign: list[Message] = field(default_factory=list)
    _buf: bytearray = field(default_factory=bytearray)

    def feed(self, data: bytes) -> list[Message]:
        """Add bytes; return the frames completed by them, in order."""
        self._buf += data
        out: list[Message] = []
        buf = self._buf
        while True:
            i = buf.find(SYNC)
            if i < 0:
                # keep a trailing 0xA5: it may be the first half of a sync pair
                keep = 1 if buf[-1:] == SYNC[:1] else 0
                self.stats.garbage_bytes += len(buf) - keep
                del buf[: len(buf) - keep]
                break
            if i:
                self.stats.garbage_bytes += i
                del buf[:i]
            if len(buf) < HEADER_SIZE:
                break
            ver, mtype, seq, n = buf[2], buf[3], buf[4], buf[5]
            if n > MAX_PAYLOAD:
                self._skip(buf)
                continue
            total = HEADER_SIZE + n + CRC_SIZE
            if len(buf) < total:
                j = self._next_frame(buf)
                if j is None:
                    break
                # a whole, CRC-checked frame starts inside the length this header
                # declares: the header was garbage (say a noise burst ending in
                # A5 5A .. .. .. 40), so do not hold the real frame back for it
                self.stats.garbage_bytes += j
                del buf[:j]
                continue
            body = bytes(buf[2 : HEADER_SIZE + n])
            (crc,) = struct.unpack_from("<H", buf, HEADER_SIZE + n)
            if crc != crc16(body):
                self.stats.bad_crc += 1
                self._skip(buf)
                continue
            del buf[:total]
            msg = Message(mtype, seq, body[4:], ver)
            if ver != PROTOCOL_VERSION:
                self.stats.bad_version += 1
                self.foreign.append(msg)
                del self.foreign[:-MAX_FOREIGN]
                continue
            self.stats.frames += 1
            out.append(msg)
        return out

    @staticmethod
    def _next_frame(buf: bytearray) -> int | None:
        """Offset > 0 of the first complete frame with a good CRC in ``buf``, None if none."""
        j = buf.find(SYNC, 1)
        while 0 <= j <= len(buf) - HEADER_SIZE:
            n = buf[j + 5]
            end = j + HEADER_SIZE + n + CRC_SIZE
            if n <= MAX_PAYLOAD and end <= len(buf):
                (crc,) = struct.unpack_from("<H", buf, end - CRC_SIZE)
                if crc == crc16(bytes(buf[j + 2 : end - CRC_SIZE])):
                    return j
            j = buf.find(SYNC, j + 1)
        return None

    def _skip(self, buf: bytearray) -> None:
        self.stats.garbage_bytes += 1
        del buf[:1]

    @property
    def pending(self) -> int:
        """Bytes held back waiting for the rest of a frame."""
        return len(self._buf)


__all__ = [
    "BYE",
    "CAPS_HOST",
    "CAP_GAINS",
    "ERROR",
    "FLAG_FAULT",
    "FLAG_LIMITED",
    "FLAG_MOTOR_MODE",
    "FLAG_WATCHDOG",
    "GAINS",
    "GAIN_FIELDS",
    "HEARTBEAT",
    "HELLO",
    "HELLO_REPLY",
    "LEVEL",
    "MAX_FOREIGN",
    "MAX_PAYLOAD",
    "MOTOR",
    "PROTOCOL_VERSION",
    "STATE",
    "SYNC",
    "TILT",
    "AxisGains",
    "Decoder",
    "DecoderStats",
    "ErrorReply",
    "Gains",
    "Hello",
    "HelloReply",
    "Message",
    "ProtocolError",
    "State",
    "crc16",
    "encode",
    "encode_error",
    "encode_gains",
    "encode_hello",
    "encode_hello_reply",
    "encode_motor",
    "encode_state",
    "encode_tilt",
    "expected_length",
    "parse",
]

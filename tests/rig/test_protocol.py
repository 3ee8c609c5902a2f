"""Serial protocol v1: framing, CRC, payload round trips, resync on garbage."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ballplate.rig import protocol as P


def test_crc16_matches_published_check_value():
    # CRC-16/CCITT-FALSE check value from the CRC catalogue (reveng, "CRC-16/IBM-3740"):
    # crc("123456789") = 0x29B1.
    assert P.crc16(b"123456789") == 0x29B1


def test_frame_layout_by_hand():
    frame = P.encode(P.HEARTBEAT, 7)
    assert frame[:2] == b"\xa5\x5a"
    assert frame[2:6] == bytes((P.PROTOCOL_VERSION, P.HEARTBEAT, 7, 0))
    (crc,) = struct.unpack("<H", frame[6:8])
    assert crc == P.crc16(frame[2:6])
    assert len(frame) == 8


def _roundtrip(frame: bytes):
    msgs = P.Decoder().feed(frame)
    assert len(msgs) == 1
    return msgs[0], P.parse(msgs[0])


def test_payload_round_trips():
    hello = P.Hello(0.17, 3.0, 0.5)
    msg, got = _roundtrip(P.encode_hello(1, hello))
    assert msg.type == P.HELLO and msg.seq == 1
    assert np.allclose([got.tilt_max, got.tilt_rate_max, got.watchdog], [0.17, 3.0, 0.5])
    reply = P.HelloReply(1, (1, 2), 0.17, 3.0, 500.0, 0.2, 4000, 0.5)
    _, got = _roundtrip(P.encode_hello_reply(2, reply))
    assert got.firmware == (1, 2) and got.counts_per_rev == 4000
    assert got.inner_hz == 500.0
    state = P.State(12.345678, (-123, 456), (0.01, -0.02), (0.03, -0.04), P.FLAG_WATCHDOG)
    _, got = _roundtrip(P.encode_state(3, state))
    assert got.counts == (-123, 456) and got.flags == P.FLAG_WATCHDOG
    assert got.board_time == pytest.approx(12.345678, abs=1e-6)
    assert np.allclose(got.tilt, state.tilt, rtol=1e-6)
    _, got = _roundtrip(P.encode_tilt(4, 0.1, -0.2))
    assert np.allclose(got, (0.1, -0.2), rtol=1e-7)
    err = P.ErrorReply(P.ERR_UNKNOWN_TYPE, 0x33, "what is 0x33")
    _, got = _roundtrip(P.encode_error(5, err))
    assert got == err
    assert "unknown message type" in got.describe()


def test_wrong_payload_length_is_a_protocol_error():
    msg = P.Decoder().feed(P.encode(P.TILT, 0, b"\x00" * 5))[0]
    with pytest.raises(P.ProtocolError, match="TILT payload has 5 bytes, expected 8"):
        P.parse(msg)
    with pytest.raises(P.ProtocolError, match="too long|exceeds"):
        P.encode(P.TILT, 0, b"\x00" * (P.MAX_PAYLOAD + 1))


def test_other_version_is_set_aside():
    dec = P.Decoder()
    assert dec.feed(P.encode(P.HEARTBEAT, 1, version=2)) == []
    assert dec.stats.bad_version == 1 and dec.foreign[0].version == 2


def test_every_single_bit_flip_is_detected():
    frame = bytearray(P.encode_tilt(9, 0.05, -0.07))
    for i in range(2, len(frame)):  # flips in the sync bytes just lose the frame
        for bit in range(8):
            bad = bytearray(frame)
            bad[i] ^= 1 << bit
            msgs = P.Decoder().feed(bytes(bad))
            assert msgs == [], (i, bit)


def test_byte_by_byte_feeding():
    frames = [P.encode_tilt(i, 0.01 * i, -0.01 * i) for i in range(5)]
    dec = P.Decoder()
    got = []
    for b in b"".join(frames):
        got += dec.feed(bytes([b]))
    assert [m.seq for m in got] == list(range(5))
    assert dec.stats.garbage_bytes == 0 and dec.pending == 0


@settings(max_examples=150, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(1, 12),
)
def test_resync_finds_every_frame_between_random_garbage(seed, n):
    rng = np.random.default_rng(seed)
    stream = bytearray()
    sent = []
    for i in range(n):
        junk = rng.integers(0, 256, size=int(rng.integers(0, 40)), dtype=np.uint8).tobytes()
        if rng.random() < 0.3:  # false starts: sync bytes inside the garbage
            junk += P.SYNC + bytes([1, 2])
        stream += junk
        a, b = rng.normal(size=2)
        stream += P.encode_tilt(i, float(a), float(b))
        sent.append((i, a, b))
    dec = P.Decoder()
    got = []
    pos = 0
    while pos < len(stream):  # random chunking, like reads of a serial port
        k = int(rng.integers(1, 30))
        got += dec.feed(bytes(stream[pos : pos + k]))
        pos += k
    # A garbage run may by chance look like a frame only with a CRC match (p = 2^-16);
    # every real frame must be found, in order.
    real = [m for m in got if m.type == P.TILT and len(m.payload) == 8]
    seqs = [m.seq for m in real]
    for i, a, b in sent:
        assert i in seqs
        v = P.parse(real[seqs.index(i)])
        assert math.isclose(v[0], a, rel_tol=1e-6, abs_tol=1e-30)
        assert math.isclose(v[1], b, rel_tol=1e-6, abs_tol=1e-30)


# ---- revision 1.1: GAINS and the capability byte -------------------------------------------
def test_gains_round_trip_and_layout_by_hand():
    # values exactly representable in float32: the round trip must be exact
    g = P.Gains(P.AxisGains(250.0, 1250.5, 3.25, 0.0078125, 0.625),
                P.AxisGains(125.0, 0.0, 1.5, 0.001953125, 1.0))
    frame = P.encode_gains(42, g)
    # by hand: header, 10 float32 (alpha's kp ki kd tf b, then beta's), CRC over ver..payload
    payload = struct.pack("<10f", 250.0, 1250.5, 3.25, 0.0078125, 0.625,
                          125.0, 0.0, 1.5, 0.001953125, 1.0)
    assert frame[:6] == b"\xa5\x5a" + bytes((P.PROTOCOL_VERSION, P.GAINS, 42, 40))
    assert frame[6:-2] == payload
    assert struct.unpack("<H", frame[-2:])[0] == P.crc16(frame[2:-2])
    assert P.expected_length(P.GAINS) == 40 <= P.MAX_PAYLOAD
    msg, got = _roundtrip(frame)
    assert msg.type == P.GAINS and msg.seq == 42 and msg.name == "GAINS"
    assert got == g
    assert P.GAIN_FIELDS == ("kp", "ki", "kd", "tf", "b")
    from ballplate.control.pid import PIDGains  # same fields, same order

    assert tuple(PIDGains.__dataclass_fields__) == P.GAIN_FIELDS


def test_gains_frame_crc_catches_every_bit_flip():
    frame = bytearray(P.encode_gains(3, P.Gains(P.AxisGains(1.0, 2.0, 3.0, 4.0, 0.5),
                                                 P.AxisGains(5.0, 6.0, 7.0, 8.0, 1.0))))
    for i in range(2, len(frame)):
        for bit in range(8):
            bad = bytearray(frame)
            bad[i] ^= 1 << bit
            assert P.Decoder().feed(bytes(bad)) == [], (i, bit)


def test_gains_validity_and_float32_overflow():
    assert P.AxisGains(1.0, 0.0, 0.0, 0.0, 0.0).valid()
    assert not P.AxisGains(-1.0).valid()
    assert not P.AxisGains(1.0, math.nan).valid()
    assert not P.AxisGains(1.0, tf=math.inf).valid()
    with pytest.raises(P.ProtocolError, match="GAINS"):
        P.encode_gains(0, P.Gains(P.AxisGains(1e39), P.AxisGains(1.0)))
    # NaN and inf do fit a float32: they go to the board, which refuses them
    _, got = _roundtrip(P.encode_gains(0, P.Gains(P.AxisGains(math.nan), P.AxisGains(1.0))))
    assert math.isnan(got.alpha.kp)


def test_hello_and_reply_with_and_without_the_capability_byte():
    # revision 1.0 layouts are unchanged (12 and 27 bytes), 1.1 appends u8 caps
    old = P.Decoder().feed(P.encode_hello(1, P.Hello(0.17, 3.0, 0.5)))[0]
    new = P.Decoder().feed(P.encode_hello(1, P.Hello(0.17, 3.0, 0.5, caps=P.CAP_GAINS)))[0]
    assert len(old.payload) == 12 and len(new.payload) == 13
    assert new.payload[:12] == old.payload and new.payload[12] == P.CAP_GAINS
    assert P.parse(old).caps is None and P.parse(new).caps == P.CAP_GAINS
    reply = P.HelloReply(1, (1, 1), 0.17, 3.0, 500.0, 0.2, 4000, 0.5, caps=P.CAP_GAINS)
    r_old = P.Decoder().feed(P.encode_hello_reply(2, reply, with_caps=False))[0]
    r_new = P.Decoder().feed(P.encode_hello_reply(2, reply))[0]
    assert len(r_old.payload) == 27 and len(r_new.payload) == 28
    assert P.parse(r_old).caps == 0  # a 1.0 board: no capabilities
    got = P.parse(r_new)
    assert got.caps == P.CAP_GAINS and got.counts_per_rev == 4000 and got.watchdog == 0.5
    for n in (11, 14):
        with pytest.raises(P.ProtocolError, match="HELLO payload has .* expected 12 or 13"):
            P.parse(P.Message(P.HELLO, 0, b"\x00" * n))

"""Fuzzing of every parser of outside input: serial frames, calibration CSV, rig and params files.

Hypothesis, derandomised and bounded by example counts (never by seconds), so
each run of the suite tries the same inputs.  The rule everywhere: the only
exceptions are ballplate's own (``ProtocolError`` on the serial link, a
``UserError`` subclass with a one-line message that names the file for files),
and what is read is finite.  Every input that once broke a parser is kept as an
explicit ``@example`` or a plain test below it.
"""

from __future__ import annotations

import copy
import math
import struct
import tempfile
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import tomli_w
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from ballplate import config
from ballplate.control.registry import gain_tables
from ballplate.errors import (
    CalibrationError,
    ParamsError,
    ProtocolError,
    RigFileError,
    UserError,
)
from ballplate.model.params import RigParams
from ballplate.rig import protocol as P
from ballplate.rig.emulator import BoardCore
from ballplate.rig.rigfile import RigConfig, dump_rig, load_rig
from ballplate.vision.calibrate import calibrate, read_points


def fuzz(n: int):
    """Settings of every fuzz test: ``n`` examples, deterministic, no per-example deadline."""
    return settings(max_examples=n, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


MAX_FRAME = P.HEADER_SIZE + P.MAX_PAYLOAD + P.CRC_SIZE


def _check_user_error(exc: UserError, path: Path, kind: type[UserError]) -> None:
    """A file error is of ``kind``, one line, and names the file."""
    assert isinstance(exc, kind), (type(exc), exc)
    text = str(exc)
    assert "\n" not in text and "\r" not in text, text
    assert str(path) in text, text


# ==== serial protocol ==============================================================
F32 = st.floats(width=32, allow_nan=True, allow_infinity=True)
ANY_FLOAT = st.one_of(
    F32,
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, 1e-45, 3.4e38, -3.4e38, 1e308, math.nan, math.inf]),
)


@st.composite
def valid_frames(draw: Any) -> bytes:
    """A well-formed frame of any type the protocol knows, with random field values."""
    seq = draw(st.integers(0, 255))
    kind = draw(st.sampled_from(["hello", "hello11", "tilt", "motor", "gains", "empty",
                                 "state", "reply", "error", "raw"]))
    if kind in ("hello", "hello11"):
        vals = draw(st.tuples(F32, F32, F32))
        caps = draw(st.integers(0, 255)) if kind == "hello11" else None
        return P.encode_hello(seq, P.Hello(*vals, caps=caps))
    if kind in ("tilt", "motor"):
        a, b = draw(F32), draw(F32)
        return (P.encode_tilt if kind == "tilt" else P.encode_motor)(seq, a, b)
    if kind == "gains":
        v = draw(st.lists(F32, min_size=10, max_size=10))
        return P.encode_gains(seq, P.Gains(P.AxisGains(*v[:5]), P.AxisGains(*v[5:])))
    if kind == "empty":
        return P.encode(draw(st.sampled_from([P.LEVEL, P.HEARTBEAT, P.BYE])), seq)
    if kind == "state":
        return P.encode_state(seq, P.State(
            draw(st.floats(0, 4000)), (draw(st.integers(-2**31, 2**31 - 1)),
                                       draw(st.integers(-2**31, 2**31 - 1))),
            (draw(F32), draw(F32)), (draw(F32), draw(F32)), draw(st.integers(0, 255))))
    if kind == "reply":
        return P.encode_hello_reply(seq, P.HelloReply(
            1, (draw(st.integers(0, 255)), draw(st.integers(0, 255))), draw(F32), draw(F32),
            draw(F32), draw(F32), draw(st.integers(0, 2**32 - 1)), draw(F32),
            draw(st.integers(0, 255))), with_caps=draw(st.booleans()))
    if kind == "error":
        return P.encode_error(seq, P.ErrorReply(draw(st.integers(0, 255)),
                                                draw(st.integers(0, 255)), draw(st.text())))
    payload = draw(st.binary(max_size=P.MAX_PAYLOAD))
    return P.encode(draw(st.integers(0, 255)), seq, payload)


@st.composite
def mutated(draw: Any, frame: bytes) -> bytes:
    """``frame`` broken as a line breaks it: bit flips, cuts, insertions, bad length or version."""
    b = bytearray(frame)
    how = draw(st.sampled_from(["flip", "truncate", "insert", "length", "version", "reframe"]))
    if how == "flip":
        for _ in range(draw(st.integers(1, 4))):
            i = draw(st.integers(0, len(b) - 1))
            b[i] ^= 1 << draw(st.integers(0, 7))
    elif how == "truncate":
        del b[draw(st.integers(0, len(b) - 1)):]
    elif how == "insert":
        i = draw(st.integers(0, len(b)))
        b[i:i] = draw(st.binary(min_size=1, max_size=8))
    elif how == "length":
        b[5] = draw(st.integers(0, 255))
    elif how == "version":
        b[2] = draw(st.integers(0, 255).filter(lambda v: v != P.PROTOCOL_VERSION))
        b[-2:] = struct.pack("<H", P.crc16(bytes(b[2:-2])))
    else:  # a CRC-valid frame whose length byte disagrees with its type's layout
        payload = draw(st.binary(max_size=P.MAX_PAYLOAD))
        b = bytearray(P.encode(b[3], b[4], payload))
    return bytes(b)


def _split(data: bytes, cuts: list[int]) -> list[bytes]:
    """``data`` in pieces, cut at the positions ``cuts`` (taken modulo its length)."""
    at = sorted({c % (len(data) + 1) for c in cuts} | {0, len(data)})
    return [data[a:b] for a, b in zip(at, at[1:], strict=False)]


def _feed_all(dec: P.Decoder, pieces: list[bytes]) -> list[P.Message]:
    out: list[P.Message] = []
    for piece in pieces:
        out += dec.feed(piece)
        # a partial frame is all it holds back; foreign frames are kept, but boundedly
        assert dec.pending < MAX_FRAME
        assert len(dec.foreign) <= P.MAX_FOREIGN
    return out


def _parse_or_protocol_error(msg: P.Message) -> None:
    try:
        P.parse(msg)
    except ProtocolError as exc:
        assert "\n" not in str(exc)


CUTS = st.lists(st.integers(0, 10_000), max_size=8)


@fuzz(300)
@given(data=st.binary(max_size=600), cuts=CUTS)
def test_decoder_takes_any_bytes(data: bytes, cuts: list[int]) -> None:
    dec = P.Decoder()
    msgs = _feed_all(dec, _split(data, cuts))
    for msg in msgs:
        assert msg.version == P.PROTOCOL_VERSION
        _parse_or_protocol_error(msg)
    assert dec.stats.frames == len(msgs)


@fuzz(300)
@given(garbage=st.binary(max_size=200), frames=st.lists(valid_frames(), min_size=1, max_size=4),
       cuts=CUTS)
@example(garbage=b"\xa5", frames=[P.encode(P.HEARTBEAT, 1)], cuts=[1])
@example(garbage=b"\xa5\x5a\x01\x02\x03\x40", frames=[P.encode(P.LEVEL, 2)], cuts=[])
def test_decoder_finds_every_frame_after_garbage(garbage: bytes, frames: list[bytes],
                                                 cuts: list[int]) -> None:
    dec = P.Decoder()
    msgs = _feed_all(dec, _split(garbage + b"".join(frames), cuts))
    want = [P.Decoder().feed(f)[0] for f in frames]
    # the real frames come last, whole and in order (garbage only adds a frame whose
    # CRC happens to check)
    assert msgs[len(msgs) - len(want):] == want
    for msg in msgs:
        _parse_or_protocol_error(msg)


@fuzz(300)
@given(data=st.data(), before=valid_frames(), after=valid_frames(), cuts=CUTS)
def test_decoder_resyncs_after_a_broken_frame(data: Any, before: bytes, after: bytes,
                                              cuts: list[int]) -> None:
    broken = data.draw(mutated(before))
    dec = P.Decoder()
    msgs = _feed_all(dec, _split(broken + after, cuts))
    (last,) = P.Decoder().feed(after)
    assert msgs and msgs[-1] == last
    for msg in msgs:
        _parse_or_protocol_error(msg)


def test_decoder_does_not_hold_a_frame_behind_a_false_header():
    # noise ending in a header that declares 40 payload bytes, then a real 16-byte frame:
    # the frame is decoded at once, not after 40 more bytes (3 host tries would time out)
    motor = P.encode_motor(9, 1.5, -2.0)
    msgs = P.Decoder().feed(b"\xa5\x5a\x01\x07\x00\x28" + motor)
    assert [(m.type, m.seq) for m in msgs] == [(P.MOTOR, 9)]
    dec = P.Decoder()  # also when the real frame comes in a second read
    assert dec.feed(b"\x00\xa5\x5a\x01\x02\x03\x40") == []
    assert [m.seq for m in dec.feed(P.encode(P.LEVEL, 2))] == [2]
    assert dec.pending == 0


def test_decoder_keeps_only_the_newest_foreign_frames():
    # a peer of another version talking forever: the decoder's memory stays bounded
    dec = P.Decoder()
    frame = P.encode(P.HEARTBEAT, 0, version=2)
    for _ in range(10 * P.MAX_FOREIGN):
        assert dec.feed(frame) == []
    assert len(dec.foreign) == P.MAX_FOREIGN
    assert dec.stats.bad_version == 10 * P.MAX_FOREIGN


@fuzz(200)
@given(data=st.binary(max_size=256), cuts=CUTS)
def test_parse_takes_any_payload(data: bytes, cuts: list[int]) -> None:
    for mtype in (*P.TYPE_NAMES, 0, 0x55, 0xFF):
        for n in (0, len(data) // 2, len(data)):
            _parse_or_protocol_error(P.Message(mtype, 0, data[:n]))


# ---- the board's side -----------------------------------------------------------------
def _host_frame(draw: Any) -> bytes:
    seq = draw(st.integers(0, 255))
    kind = draw(st.sampled_from(["hello", "hello11", "tilt", "motor", "gains", "empty", "raw"]))
    if kind in ("hello", "hello11"):
        vals = [draw(st.one_of(F32, st.floats(1e-3, 1.0))) for _ in range(3)]
        return P.encode_hello(seq, P.Hello(*vals, caps=1 if kind == "hello11" else None))
    if kind in ("tilt", "motor"):
        enc = P.encode_tilt if kind == "tilt" else P.encode_motor
        return enc(seq, draw(F32), draw(F32))
    if kind == "gains":
        v = [draw(st.one_of(F32, st.floats(0.0, 50.0))) for _ in range(10)]
        return P.encode_gains(seq, P.Gains(P.AxisGains(*v[:5]), P.AxisGains(*v[5:])))
    if kind == "empty":
        return P.encode(draw(st.sampled_from([P.LEVEL, P.HEARTBEAT, P.BYE])), seq)
    return P.encode(draw(st.integers(0, 255)), seq, draw(st.binary(max_size=P.MAX_PAYLOAD)),
                    version=draw(st.sampled_from([P.PROTOCOL_VERSION, 0, 2])))


@pytest.fixture(scope="module")
def params() -> RigParams:
    return RigParams()


@fuzz(100)
@given(data=st.data())
def test_board_answers_anything_and_stays_finite(params: RigParams, data: Any) -> None:
    core = BoardCore(params, caps=data.draw(st.sampled_from([P.CAP_GAINS, 0])))
    host = P.Decoder()
    sent = 0
    for _ in range(data.draw(st.integers(1, 8))):
        if data.draw(st.booleans()):
            chunk = _host_frame(data.draw)
            sent += 1
        else:
            chunk = data.draw(st.binary(max_size=80))
        reply = core.handle(chunk)
        for msg in host.feed(reply):
            value = P.parse(msg)  # the board only ever sends frames that parse
            if isinstance(value, P.State):
                assert all(math.isfinite(v) for v in (*value.tilt, *value.reference))
        core.advance(data.draw(st.sampled_from([0.0, 0.002, 0.02])))
        fw = core.firmware
        assert np.all(np.isfinite(fw.reference)) and np.all(np.isfinite(fw.target))
        assert all(math.isfinite(v) for v in fw.volts)
        assert all(math.isfinite(g) for g in (*core.gains.alpha.values(),
                                              *core.gains.beta.values()))
    assert core.decoder.pending < MAX_FRAME and not core.decoder.foreign


# ==== calibration CSV =================================================================
def _number_text(draw: Any) -> str:
    x = draw(st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                       st.integers(-10**30, 10**30), st.floats(-1000, 1000)))
    how = draw(st.sampled_from(["repr", "g", "e", "sampled", "text"]))
    if how == "repr":
        return repr(x)
    if how == "g":
        return f"{x:g}"
    if how == "e":
        return f"{float(x):.3e}"
    if how == "sampled":
        return draw(st.sampled_from(["nan", "NaN", "-inf", "inf", "Infinity", "1e308",
                                     "-1e308", "1e309", "-0", "-0.0", "0x10", "1_000", "",
                                     " 12 ", "1,5", "١٢", "1e-320", "+.5", "5."]))
    return draw(st.text(max_size=6))


@st.composite
def csv_files(draw: Any) -> bytes:
    """A correspondence CSV as a user might save it (or mangle it)."""
    cols = draw(st.lists(st.sampled_from(["u", "v", "X", "Y", "Z", "label", "position",
                                          " u", "x", "U", "", "#"]),
                         min_size=0, max_size=8))
    if draw(st.booleans()):
        cols = ["u", "v", "X", "Y", "Z", *cols[:3]]
    sep = draw(st.sampled_from([",", ",", ";", "\t", " ", ", "]))
    eol = draw(st.sampled_from(["\n", "\r\n", "\r", "\n\n", "\u2028"]))
    lines = [sep.join(cols)]
    well_formed = draw(st.booleans())
    for _ in range(draw(st.integers(0, 14))):
        n = len(cols) if well_formed or draw(st.booleans()) else draw(st.integers(0, 10))
        fields_ = [_number_text(draw) if draw(st.integers(0, 9)) else draw(st.text(max_size=5))
                   for _ in range(n)]
        if draw(st.integers(0, 15)) == 0:
            fields_.insert(0, '"' + draw(st.text(max_size=5)))  # an unterminated quote
        lines.append(sep.join(fields_))
        if draw(st.integers(0, 10)) == 0:
            lines.append("# " + draw(st.text(max_size=10)))
    text = eol.join(lines) + draw(st.sampled_from(["", eol]))
    bom = draw(st.sampled_from([b"", b"\xef\xbb\xbf"]))
    enc = draw(st.sampled_from(["utf-8", "utf-8", "latin-1", "utf-16"]))
    return bom + text.encode(enc, "replace")


def _exact_csv(n: int, seed: int) -> str:
    """``n`` exact correspondences of the paper's camera as CSV text (mm)."""
    from ballplate.vision.camera import Camera

    rng = np.random.default_rng(seed)
    XYZ = rng.uniform([-0.15, -0.15, -0.02], [0.15, 0.15, 0.02], size=(n, 3))
    uv = Camera.from_params(RigParams()).project(XYZ)
    rows = [",".join(repr(float(x)) for x in (u, v, X * 1e3, Y * 1e3, Z * 1e3))
            for (u, v), (X, Y, Z) in zip(uv, XYZ, strict=True)]
    return "u,v,X,Y,Z\n" + "\n".join(rows) + "\n"


def _read_and_fit(raw: bytes) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "points.csv"
        path.write_bytes(raw)
        try:
            ps = read_points(path)
        except UserError as exc:
            _check_user_error(exc, path, CalibrationError)
            return
        assert np.all(np.isfinite(ps.uv)) and np.all(np.isfinite(ps.XYZ))
        assert ps.uv.shape == (len(ps.labels), 2) and ps.XYZ.shape == (len(ps.labels), 3)
        for robust in (False, True):
            try:
                with np.errstate(all="ignore"):
                    calibrate(ps.uv, ps.XYZ, robust=robust, labels=ps.labels,
                              source=ps.source, trials=30)
            except UserError as exc:
                _check_user_error(exc, path, CalibrationError)


@fuzz(300)
@given(raw=csv_files())
@example(raw=b'\n",\n\n# \n\n# \n\n"0')  # a quoted header field with line breaks in it
@example(raw=b'#,u\n",,\n# \n0.0\n# ')
def test_calibration_csv_reader(raw: bytes) -> None:
    _read_and_fit(raw)


@fuzz(150)
@given(raw=st.binary(max_size=400))
def test_calibration_csv_reader_takes_any_bytes(raw: bytes) -> None:
    _read_and_fit(raw)


NUMBERS = st.one_of(
    st.integers(-3, 3),  # few distinct values: repeated and coplanar points
    st.floats(-1e3, 1e3),
    st.floats(-1e6, 1e6),
    st.sampled_from([0.0, -0.0, 5e-324, 1e-300, 1e6, -1e6, 999999.9999]),
)


@fuzz(200)
@given(rows=st.lists(st.lists(NUMBERS, min_size=5, max_size=5), max_size=20),
       eol=st.sampled_from(["\n", "\r\n", "\r"]), bom=st.booleans())
def test_calibration_csv_of_numbers_reads_and_fits(rows: list[list[float]], eol: str,
                                                   bom: bool) -> None:
    # every row a number in each column: the reader takes it, the fit says yes or why not
    text = eol.join(["u,v,X,Y,Z", *(",".join(repr(v) for v in r) for r in rows)])
    _read_and_fit(("\ufeff" * bom + text).encode())


@fuzz(60)
@given(seed=st.integers(0, 1000), row=st.integers(0, 11), col=st.integers(0, 4),
       value=st.sampled_from(["1e308", "-1e308", "1e300", "1e200", "-0", "5e-324", "1e30",
                              "1e6", "-1000000.5", "1" + "0" * 300]))
@example(seed=1, row=2, col=0, value="1e200")  # was a LinAlgError (singular matrix) in the fit
def test_calibration_csv_with_one_extreme_value(seed: int, row: int, col: int,
                                                value: str) -> None:
    lines = _exact_csv(12, seed).splitlines()
    fields_ = lines[row + 1].split(",")
    fields_[col] = value
    lines[row + 1] = ",".join(fields_)
    _read_and_fit("\n".join(lines).encode())


def test_calibration_csv_field_too_long_is_a_calibration_error(tmp_path: Path):
    path = tmp_path / "points.csv"
    path.write_text("u,v,X,Y,Z\n" + "1," * 4 + '"' + "9" * 200_000 + '"\n')
    with pytest.raises(CalibrationError) as err:
        read_points(path)
    _check_user_error(err.value, path, CalibrationError)


# ==== rig file and parameter file ====================================================
SCALARS = st.one_of(
    st.booleans(),
    st.integers(-10**20, 10**20),
    st.sampled_from([0, -1, 1, 2**63 - 1, -2**63, 10**400, -(10**400)]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, 1e-300, 1e308, -1e308, math.nan, math.inf, 0.5, 45.0]),
    st.text(max_size=8),
    st.sampled_from(["", "sim", "0", "emulator", "pid", "lqr", "auto", "simulated",
                     "circle:50,5", "figure8:0,0", "square:nan,1", "\x00", "/", "."]),
)


def _values(leaf: st.SearchStrategy) -> st.SearchStrategy:
    """Any TOML value: scalars, lists of them (nested), small tables."""
    return st.recursive(
        leaf,
        lambda inner: st.one_of(st.lists(inner, max_size=4),
                                st.dictionaries(st.text(min_size=1, max_size=6), inner,
                                                max_size=3)),
        max_leaves=10,
    )


VALUES = _values(SCALARS)


def _value_for(draw: Any, sp: config.FieldSpec) -> Any:
    """A value for field ``sp``: often of the right kind, sometimes anything."""
    d = sp.default
    if draw(st.integers(0, 3)) == 0:
        return draw(VALUES)
    if isinstance(d, tuple):
        n = draw(st.sampled_from([len(d), len(d), 0, 1, 3]))
        if d and isinstance(d[0], tuple):
            return [draw(st.lists(SCALARS, min_size=len(d[0]), max_size=len(d[0])))
                    for _ in range(n)]
        return draw(st.lists(SCALARS, min_size=n, max_size=n))
    return draw(SCALARS)


def _document(draw: Any, cls: type, depth: int = 0) -> dict[str, Any]:
    """A TOML document made of ``cls``'s real keys with random values, plus unknown keys."""
    doc: dict[str, Any] = {}
    for sp in config.field_specs(cls):
        if not draw(st.booleans()):
            continue
        if sp.is_section and depth < 3 and draw(st.integers(0, 5)):
            doc[sp.key] = _document(draw, type(sp.default), depth + 1)
        elif sp.tables is not None:
            for table in gain_tables():
                if draw(st.booleans()):
                    names = [*table.key_names, "kq"]
                    doc[table.name] = {k: draw(st.one_of(SCALARS, st.lists(SCALARS, max_size=3)))
                                       for k in draw(st.lists(st.sampled_from(names),
                                                              max_size=4, unique=True))}
        else:
            doc[sp.key] = _value_for(draw, sp)
    if draw(st.integers(0, 5)) == 0:
        doc[draw(st.text(min_size=1, max_size=8))] = draw(VALUES)
    return doc


def _toml(draw: Any, doc: dict[str, Any]) -> bytes:
    text = tomli_w.dumps(doc)
    bom = draw(st.sampled_from(["", "\ufeff"]))
    if draw(st.integers(0, 7)) == 0:  # a hand edit gone wrong
        i = draw(st.integers(0, len(text)))
        text = text[:i] + draw(st.text(max_size=6)) + text[i:]
    return (bom + text).encode("utf-8", "surrogatepass")


def _leaves(doc: dict[str, Any], at: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    """Paths of every key in ``doc``, tables included."""
    out = []
    for k, v in doc.items():
        out.append((*at, k))
        if isinstance(v, dict):
            out += _leaves(v, (*at, k))
    return out


def _tweaked(draw: Any, base: dict[str, Any], gains: bool) -> dict[str, Any]:
    """``base`` (a valid document) with one to three keys changed, removed or added."""
    doc = copy.deepcopy(base)
    for _ in range(draw(st.integers(1, 3))):
        how = draw(st.sampled_from(["value", "value", "kind", "delete", "unknown"]
                                   + ["gain"] * 2 * gains))
        if how == "gain":
            table = draw(st.sampled_from(gain_tables()))
            key = draw(st.sampled_from([*table.key_names, "kq"]))
            value = draw(st.one_of(SCALARS, st.lists(SCALARS, min_size=2, max_size=2),
                                   st.lists(SCALARS, max_size=3)))
            section = doc.setdefault("controller", {})
            if not isinstance(section, dict):  # an earlier tweak made it another kind
                continue
            body = section.setdefault(table.name, {})
            if isinstance(body, dict):
                body[key] = value
            continue
        paths = _leaves(doc)
        if not paths:
            continue
        path = draw(st.sampled_from(paths))
        *parents, last = path
        node = doc
        for k in parents:
            node = node[k]
        old = node[last]
        if how == "delete":
            del node[last]
        elif how == "unknown":
            target = old if isinstance(old, dict) else node
            target[draw(st.text(min_size=1, max_size=8))] = draw(VALUES)
        elif how == "kind" or isinstance(old, dict):
            node[last] = draw(VALUES)
        elif isinstance(old, list):
            node[last] = [draw(st.lists(SCALARS, min_size=len(v), max_size=len(v)))
                          if isinstance(v, list) else draw(SCALARS) for v in old]
        else:
            node[last] = draw(SCALARS)
    return doc


RIG_BASE = tomllib.loads(dump_rig(RigConfig(), comments=False))
PARAMS_BASE = tomllib.loads(config.dumps(RigParams(), comments=False))


@st.composite
def rig_files(draw: Any) -> bytes:
    """A rig file: random keys and values, or the default file with a few keys broken."""
    if draw(st.booleans()):
        return _toml(draw, _document(draw, RigConfig))
    return _toml(draw, _tweaked(draw, RIG_BASE, gains=True))


@st.composite
def param_files(draw: Any) -> bytes:
    """A parameter file: random keys and values, or the default file with a few keys broken."""
    if draw(st.booleans()):
        return _toml(draw, _document(draw, RigParams))
    return _toml(draw, _tweaked(draw, PARAMS_BASE, gains=False))


def _load_rig_file(raw: bytes, extra: dict[str, bytes] | None = None) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "lab.toml"
        path.write_bytes(raw)
        for name, content in (extra or {}).items():
            (Path(tmp) / name).write_bytes(content)
        try:
            rig = load_rig(path)
        except UserError as exc:
            _check_user_error(exc, path, RigFileError)
            return
        assert isinstance(rig, RigConfig)
        try:
            params = rig.params()  # the parameter and calibration files it names
        except UserError as exc:
            assert isinstance(exc, ParamsError) and "\n" not in str(exc), exc
            return
        assert np.all(np.isfinite(params.camera.matrix))


def _load_param_file(raw: bytes) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "params.toml"
        path.write_bytes(raw)
        try:
            p = RigParams.load_toml(path)
        except UserError as exc:
            _check_user_error(exc, path, ParamsError)
            return
        assert isinstance(p, RigParams)


@fuzz(600)
@given(raw=rig_files())
# a gain beyond a float was an OverflowError
@example(raw=b"[controller.pid]\nkp = 1" + b"0" * 400 + b"\n")
@example(raw=b"[controller.lqr]\npos = [1, -1" + b"0" * 400 + b"]\n")
# an unknown key with a line break made a two-line message
@example(raw=b'[controller.pid]\n"k\\nq" = 1\n')
@example(raw=b'[controller."x\\ry"]\nkp = 1\n')
@example(raw=b'[camera]\n"fps\\n" = 1\n')
def test_rig_file_reader(raw: bytes) -> None:
    _load_rig_file(raw)


@fuzz(150)
@given(raw=st.binary(max_size=300))
@example(raw=b"\xef\xbb\xbf[camera]\nfps = 30\n")
def test_rig_file_reader_takes_any_bytes(raw: bytes) -> None:
    _load_rig_file(raw)


@fuzz(300)
@given(raw=param_files())
@example(raw=b'"\\r" = false\n\n[ball]\n0 = false\n')  # was a two-line message
def test_parameter_file_reader(raw: bytes) -> None:
    _load_param_file(raw)


@fuzz(100)
@given(raw=st.binary(max_size=300))
def test_parameter_file_reader_takes_any_bytes(raw: bytes) -> None:
    _load_param_file(raw)


@fuzz(100)
@given(data=st.data())
def test_rig_file_with_its_parameter_and_calibration_files(data: Any) -> None:
    # the files a rig file names are outside input too
    cal = data.draw(st.one_of(
        st.binary(max_size=60),
        st.builds(lambda m: ('{"M": ' + m + "}").encode(),
                  st.sampled_from(["[[1,0,0,0],[0,1,0,0],[0,0,0,1]]", "[[0,0,0,0]]*3", "null",
                                   "[[1e999,0,0,0],[0,1,0,0],[0,0,0,1]]",
                                   "[[" + "1" * 400 + ",0,0,0],[0,1,0,0],[0,0,0,1]]",
                                   "[[1,0,0,0],[0,1,0,0],[0,0,0,0]]",
                                   "[[1e308,0,0,0],[0,1,0,0],[0,0,0,1e-10]]",
                                   "[" * 5000 + "]" * 5000,
                                   '"M"', "[[1,2,3,4],[5,6,7,8],[9,10,11,12]]"])),
    ))
    rig = {"camera": {"calibration": data.draw(st.sampled_from(
               ["", "cal.json", "missing.json", ".", "a\x00b"]))},
           "controller": {"params": data.draw(st.sampled_from(
               ["", "params.toml", "missing.toml", ".", "a\x00b"]))}}
    _load_rig_file(tomli_w.dumps(rig).encode(),
                   {"cal.json": cal, "params.toml": data.draw(param_files())})


@pytest.mark.parametrize("text", ["a = " + "[" * 3000 + "]" * 3000,
                                  "a = " + "{b = " * 3000 + "}" * 3000])
def test_deeply_nested_toml_is_a_file_error(tmp_path: Path, text: str):
    # tomllib recurses per level: this was a RecursionError
    path = tmp_path / "lab.toml"
    path.write_text(text)
    with pytest.raises(RigFileError) as err:
        load_rig(path)
    _check_user_error(err.value, path, RigFileError)
    assert "nested too deeply" in str(err.value)
    path.rename(tmp_path / "params.toml")
    with pytest.raises(ParamsError) as err:
        RigParams.load_toml(tmp_path / "params.toml")
    _check_user_error(err.value, tmp_path / "params.toml", ParamsError)


@pytest.mark.parametrize("key", ["params", "calibration"])
def test_a_file_name_with_a_nul_character_is_a_file_error(tmp_path: Path, key: str):
    # pathlib raises ValueError("embedded null byte"), which escaped as a traceback
    section = "controller" if key == "params" else "camera"
    path = tmp_path / "lab.toml"
    path.write_text(f'[{section}]\n{key} = "a\\u0000b"\n')
    rig = load_rig(path)
    with pytest.raises(ParamsError) as err:
        rig.params()
    assert "NUL" in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize("content, what", [
    (b'{"M": [[0,0,0,0],[0,0,0,0],[0,0,0,0]]}', "all zeros"),     # was a NaN camera
    (b'{"M": [[1e308,0,0,0],[0,1,0,0],[0,0,0,1e-10]]}', "m34"),  # was an inf camera
    (b'{"M": [[1' + b"0" * 400 + b',0,0,0],[0,1,0,0],[0,0,0,1]]}', "3x4"),  # OverflowError
    (b'{"M": "\xff"}', "UTF-8"),                                    # UnicodeDecodeError
    (b'{"M": ' + b"[" * 5000 + b"]" * 5000 + b"}", "nested"),      # RecursionError
])
def test_bad_calibration_json_is_a_rig_file_error(tmp_path: Path, content: bytes, what: str):
    (tmp_path / "cal.json").write_bytes(content)
    path = tmp_path / "lab.toml"
    path.write_text('[camera]\ncalibration = "cal.json"\n')
    with pytest.raises(RigFileError) as err:
        load_rig(path).params()
    _check_user_error(err.value, tmp_path / "cal.json", RigFileError)
    assert what in str(err.value)

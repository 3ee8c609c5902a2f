"""The board emulator: firmware logic (limits, watchdog, errors) and the pty + pyserial path."""

from __future__ import annotations

import math
import os
import time

import numpy as np
import pytest

from ballplate.errors import BoardError
from ballplate.model.params import RigParams
from ballplate.rig import protocol as P
from ballplate.rig.emulator import FIRMWARE, BoardCore, BoardEmulator, BoardLimits
from ballplate.rig.serial_board import SerialBoard


@pytest.fixture(scope="module")
def params():
    return RigParams()


def _send(core: BoardCore, frame: bytes):
    replies = P.Decoder().feed(core.handle(frame))
    assert len(replies) == 1
    return replies[0], P.parse(replies[0])


def _hello(core, tilt_max=0.1, rate=2.0, watchdog=0.3):
    return _send(core, P.encode_hello(1, P.Hello(tilt_max, rate, watchdog)))


def test_handshake_negotiates_the_stricter_limits(params):
    core = BoardCore(params, limits=BoardLimits(tilt_max=0.15, tilt_rate_max=2.5))
    msg, r = _hello(core, tilt_max=0.3, rate=2.0, watchdog=5.0)
    assert msg.type == P.HELLO_REPLY and msg.seq == 1
    assert r.protocol_version == P.PROTOCOL_VERSION and r.firmware == FIRMWARE
    assert r.tilt_max == pytest.approx(0.15)  # the board's mechanical limit wins
    assert r.tilt_rate_max == pytest.approx(2.0)  # the host's rate limit wins
    assert r.watchdog == pytest.approx(1.0)  # capped at the board's longest
    assert r.inner_hz == params.rates.inner_hz
    assert r.counts_per_rev == params.encoder.counts_per_rev


def test_error_replies(params):
    core = BoardCore(params)
    msg, e = _send(core, P.encode_tilt(3, 0.01, 0.0))
    assert msg.type == P.ERROR and e.code == P.ERR_NOT_READY and msg.seq == 3
    _hello(core)
    _, e = _send(core, P.encode(0x33, 4))
    assert e.code == P.ERR_UNKNOWN_TYPE and e.about == 0x33
    _, e = _send(core, P.encode(P.TILT, 5, b"\x00" * 3))
    assert e.code == P.ERR_BAD_LENGTH
    _, e = _send(core, P.encode_tilt(6, math.nan, 0.0))
    assert e.code == P.ERR_BAD_VALUE
    _, e = _send(core, P.encode(P.HEARTBEAT, 7, version=9))
    assert e.code == P.ERR_VERSION and "v9" in e.text
    _, e = _send(core, P.encode(P.STATE, 8, b"\x00" * 25))
    assert e.code == P.ERR_UNKNOWN_TYPE  # board-bound messages only


def test_tilt_clamp_and_slew_rate(params):
    core = BoardCore(params)
    _hello(core, tilt_max=0.1, rate=2.0)
    msg, st = _send(core, P.encode_tilt(2, 0.5, -0.02))
    assert st.flags & P.FLAG_LIMITED
    assert np.allclose(core.target, [0.1, -0.02])
    refs = []
    for _ in range(20):  # 20 inner periods of 2 ms
        core.advance(core.inner_dt)
        refs.append(core.ref.copy())
    refs = np.array(refs)
    steps = np.abs(np.diff(np.vstack([[0, 0], refs]), axis=0))
    assert np.all(steps <= 2.0 * core.inner_dt + 1e-8)  # the reported reference is float32
    assert refs[-1][0] == pytest.approx(20 * 2.0 * core.inner_dt)  # alpha still slewing
    assert refs[-1][1] == pytest.approx(-0.02)  # beta arrived (0.02 < 0.08)


def test_inner_loop_follows_a_tilt_reference(params):
    core = BoardCore(params)
    _hello(core, tilt_max=0.15, rate=3.0)
    _send(core, P.encode_tilt(2, 0.02, -0.012))  # small: the ball stays on the plate for 1 s
    for _ in range(5):
        core.advance(0.2)  # heartbeats feed the 0.3 s watchdog
        _, st = _send(core, P.encode(P.HEARTBEAT, 3))
    assert not st.flags & P.FLAG_WATCHDOG
    assert core.plant.status == "ok"
    assert np.allclose(st.tilt, (0.02, -0.012), atol=1.5e-3)  # encoder counts + backlash
    assert st.board_time == pytest.approx(1.0, abs=1e-6)
    # the encoder counts in STATE are the plant's
    assert st.counts == tuple(int(c) for c in core.plant.encoder_counts())


def test_watchdog_levels_the_plate_and_latches(params):
    core = BoardCore(params)
    _hello(core, tilt_max=0.15, rate=3.0, watchdog=0.3)
    _send(core, P.encode_tilt(2, 0.015, 0.015))  # small: the ball stays on the plate
    core.advance(0.25)  # fed just in time
    _send(core, P.encode(P.HEARTBEAT, 3))
    core.advance(0.25)
    assert core.watchdog_trips == 0 and np.allclose(core.ref, 0.015)
    core.advance(0.1)  # 0.35 s of silence > 0.3 s
    assert core.watchdog_trips == 1
    refs = []
    for _ in range(50):
        core.advance(0.02)
        refs.append(core.ref.copy())
    refs = np.array(refs)
    assert np.all(np.diff(refs[:, 0]) <= 1e-15)  # monotone, smooth (rate-limited) levelling
    assert np.allclose(refs[-1], 0.0)
    assert core.plant.status == "ok"
    assert np.max(np.abs(core.plant.measured_tilt())) < 2e-3
    _, st = _send(core, P.encode_tilt(4, 0.05, 0.05))  # ignored while latched
    assert st.flags & P.FLAG_WATCHDOG and np.allclose(core.target, 0.0)
    _hello(core)  # a new HELLO re-arms the board
    _, st = _send(core, P.encode_tilt(5, 0.05, 0.05))
    assert not st.flags & P.FLAG_WATCHDOG and np.allclose(core.target, 0.05)


def test_bye_disarms_the_watchdog(params):
    core = BoardCore(params)
    _hello(core, watchdog=0.2)
    _send(core, P.encode_tilt(2, 0.03, 0.0))
    _send(core, P.encode(P.BYE, 3))
    core.advance(1.0)
    assert core.watchdog_trips == 0 and np.allclose(core.ref, 0.0)


def test_motor_mode_and_back(params):
    core = BoardCore(params)
    _hello(core)
    _, st = _send(core, P.encode_motor(2, 3.0, 0.0))
    assert st.flags & P.FLAG_MOTOR_MODE
    c0 = core.plant.crank_angle()[0]
    core.advance(0.1)
    assert core.plant.crank_angle()[0] > c0  # +V turns the X motor forward
    _, st = _send(core, P.encode(P.LEVEL, 3))
    assert not st.flags & P.FLAG_MOTOR_MODE
    core.advance(1.5)
    assert np.max(np.abs(core.plant.measured_tilt())) < 2e-3


# ---- through the pty with pyserial -----------------------------------------------------------
def test_serial_board_against_the_emulator(params):
    with BoardEmulator(params) as em:
        board = SerialBoard(em.port, tilt_max=0.12, tilt_rate_max=2.0, watchdog=0.3,
                            sign=(-1.0, 1.0), offset=(0.01, -0.005), clock=lambda: em.t)
        assert board.hello.protocol_version == P.PROTOCOL_VERSION
        assert board.hello.tilt_max == pytest.approx(0.12)
        for _ in range(25):  # small tilts: the ball stays on the plate
            em.advance(0.02)
            board.command_tilt(np.array([0.012, -0.008]))
        em.advance(0.2)
        got = board.measured_tilt()
        assert em.core.plant.status == "ok"
        # sign and offset: the board was asked for sign * tilt + offset
        assert np.allclose(em.core.ref, [-0.012 + 0.01, -0.008 - 0.005], atol=1e-6)
        assert np.allclose(got, [0.012, -0.008], atol=1.5e-3)
        raw = em.core.plant.measured_tilt()
        assert np.allclose(got, (raw - [0.01, -0.005]) * [-1, 1], atol=1e-6)
        # host-side software rate limit: a jump is cut to rate * dt (20 ms here)
        board.command_tilt(np.array([0.012, -0.008]))
        em.advance(0.02)
        board.command_tilt(np.array([0.12, 0.12]))
        assert board.last_ref == pytest.approx([0.012 + 0.04, -0.008 + 0.04])
        assert board.stats()["limited_commands"] == 1
        board.close()
        em.advance(1.5)
        assert em.core.watchdog_trips == 0  # BYE: left on purpose


def test_garbage_both_ways_is_survived(params):
    with BoardEmulator(params) as em:
        board = SerialBoard(em.port, clock=lambda: em.t)
        rng = np.random.default_rng(11)
        for i in range(30):
            em.inject_garbage(int(rng.integers(1, 60)))  # to the host
            board.ser.write(rng.integers(0, 256, 40, dtype=np.uint8).tobytes())  # to the board
            em.advance(0.02)
            board.command_tilt(np.array([0.01 * (i % 3), 0.0]))
        assert board.stats()["garbage_bytes"] > 300
        assert em.core.decoder.stats.garbage_bytes > 1000
        assert np.isclose(em.core.target[0], 0.01 * (29 % 3))
        board.close()


def test_host_errors_are_one_line(params, tmp_path):
    with pytest.raises(BoardError, match=r"board port /nonexistent/tty: cannot open"):
        SerialBoard("/nonexistent/tty")
    master, slave = os.openpty()  # a port where nobody answers
    try:
        with pytest.raises(BoardError, match=r"no reply to HELLO within 20 ms \(3 tries\)") as ei:
            SerialBoard(os.ttyname(slave), timeout=0.02)
        assert "\n" not in str(ei.value)
    finally:
        os.close(master)
        os.close(slave)


def test_realtime_clock_runs(params):
    # The service thread sets the board clock to speed x (wall time since it started),
    # one inner tick at most ahead; it may lag (not scheduled), never lead.  So the board
    # time since the emulator was made is at most speed x the wall time since a clock
    # read before it was made (not since any later read: a lagging thread catches up).
    w_before = time.monotonic()
    with BoardEmulator(params, clock="realtime", speed=4.0) as em:
        board = SerialBoard(em.port)
        t_start = em.core.t
        t0 = em.t
        time.sleep(0.25)
        board.heartbeat()
        t1 = em.t
        wall = time.monotonic() - w_before
        board.close()
    assert t1 > t0
    assert t1 - t_start <= 4.0 * wall + em.core.inner_dt + 1e-9
    assert board.last_state.board_time > 0.0


def test_emulate_board_command_serves_a_pty(tmp_path):
    import signal
    import subprocess
    import sys
    from pathlib import Path

    exe = str(Path(sys.executable).with_name("ballplate"))
    proc = subprocess.Popen([exe, "emulate-board", "--speed", "2", "--ball", "10,-5"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        port = proc.stdout.readline().strip()
        assert port.startswith("/dev/")
        board = SerialBoard(port, timeout=0.2)
        assert board.hello.inner_hz == RigParams().rates.inner_hz
        board.command_tilt(np.array([0.0, 0.0]))
        t1 = board.heartbeat().board_time
        time.sleep(0.1)
        assert board.heartbeat().board_time > t1  # the board's clock runs by itself
        board.close()
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err
    assert "board emulator stopped" in err and "Traceback" not in err


def test_host_recovers_after_a_watchdog_trip(params):
    with BoardEmulator(params) as em:
        board = SerialBoard(em.port, watchdog=0.3, clock=lambda: em.t)
        board.command_tilt(np.array([0.01, 0.0]))
        em.advance(0.5)  # the host stalls longer than the watchdog
        assert em.core.watchdog_trips == 1 and np.allclose(em.core.target, 0.0)
        board.heartbeat()
        assert board.flags() & P.FLAG_WATCHDOG
        em.advance(0.02)
        board.command_tilt(np.array([0.01, 0.0]))  # re-handshakes, then commands
        assert board.stats()["watchdog_recoveries"] == 1
        assert not board.flags() & P.FLAG_WATCHDOG
        assert np.allclose(em.core.target, [0.01, 0.0], atol=1e-7)
        board.close()


def test_keepalive_feeds_the_watchdog_only_while_asked(params):
    with BoardEmulator(params, clock="realtime") as em:
        board = SerialBoard(em.port, watchdog=0.2, timeout=0.2)
        with board.keepalive():
            time.sleep(0.5)  # a warm-up stall longer than the watchdog
        assert em.core.watchdog_trips == 0
        time.sleep(0.5)  # a stall without keep-alive: the board levels the plate
        assert em.core.watchdog_trips == 1
        board.close()


# ---- GAINS (protocol revision 1.1) ---------------------------------------------------------------
def _axis(g) -> P.AxisGains:
    return P.AxisGains(*(getattr(g, k) for k in P.GAIN_FIELDS))


def test_gains_are_applied_and_bad_gains_refused(params):
    core = BoardCore(params)
    new = P.Gains(P.AxisGains(120.0, 600.0, 2.5, 0.00390625, 0.75),
                  P.AxisGains(90.0, 300.0, 1.25, 0.00390625, 1.0))
    _, e = _send(core, P.encode_gains(2, new))
    assert e.code == P.ERR_NOT_READY  # HELLO first, as for every command
    _, r = _send(core, P.encode_hello(1, P.Hello(0.1, 2.0, 0.3, caps=P.CAP_GAINS)))
    assert r.caps & P.CAP_GAINS
    msg, st = _send(core, P.encode_gains(3, new))
    assert msg.type == P.STATE and msg.seq == 3 and isinstance(st, P.State)
    assert core.gains == new  # exact: all values are float32-representable
    # the firmware's loop acts on the crank angle: plate-angle gains times d/L (eq. 1)
    assert [pid.gains.kp for pid in core.firmware.pids] == [
        120.0 * params.linkage.ratio[0], 90.0 * params.linkage.ratio[1]]
    for bad in (P.AxisGains(-1.0), P.AxisGains(1.0, math.nan), P.AxisGains(1.0, tf=math.inf)):
        _, e = _send(core, P.encode_gains(4, P.Gains(new.alpha, bad)))
        assert e.code == P.ERR_BAD_VALUE and e.about == P.GAINS and "gains" in e.text
        assert core.gains == new  # a refused message changes nothing
    _, e = _send(core, P.encode(P.GAINS, 5, b"\x00" * 39))
    assert e.code == P.ERR_BAD_LENGTH


def test_gains_change_is_bumpless(params):
    """New gains while holding a tilt: the volts do not jump (the integrator absorbs it).

    Reference: without the bumpless transfer, at steady state (y = r, D = 0) the output
    would jump by kp1 (b1 r - y) - kp0 (b0 r - y) = r (kp1 (b1 - 1) - kp0 (b0 - 1)).
    """
    core = BoardCore(params)
    _hello(core, tilt_max=0.1, rate=2.0, watchdog=1.0)
    r = 0.02
    _send(core, P.encode_tilt(2, r, 0.0))
    for _ in range(4):
        core.advance(0.2)
        _send(core, P.encode(P.HEARTBEAT, 3))
    fw = core.firmware
    g0 = fw.gains[0]
    g1 = P.AxisGains(3.0 * g0.kp, g0.ki, g0.kd, g0.tf, 0.2)
    naive = r * (g1.kp * (g1.b - 1.0) - g0.kp * (g0.b - 1.0))
    assert abs(naive) > 1.0  # volts: a bump worth avoiding
    core.advance(core.inner_dt)
    u_before = fw.volts[0]
    _send(core, P.encode_gains(4, P.Gains(g1, _axis(fw.gains[1]))))
    core.advance(core.inner_dt)
    assert abs(fw.volts[0] - u_before) < 0.05 * abs(naive)
    assert fw.gains[0].kp == pytest.approx(g1.kp, rel=1e-6)
    assert fw.gains[0].b == pytest.approx(0.2)


def test_a_revision_1_0_board(params):
    core = BoardCore(params, caps=0)
    _, e = _send(core, P.encode_hello(1, P.Hello(0.1, 2.0, 0.3, caps=P.CAP_GAINS)))
    assert e.code == P.ERR_BAD_LENGTH  # it knows only the 12-byte HELLO
    msg, r = _hello(core)
    assert len(msg.payload) == P.expected_length(P.HELLO_REPLY) and r.caps == 0
    _, e = _send(core, P.encode_gains(2, P.Gains(P.AxisGains(1.0), P.AxisGains(1.0))))
    assert e.code == P.ERR_UNKNOWN_TYPE
    # a 1.1 board answers a 1.0 host's short HELLO in the 1.0 layout
    msg, r = _hello(BoardCore(params))
    assert len(msg.payload) == P.expected_length(P.HELLO_REPLY) and r.caps == 0


def test_serial_board_falls_back_on_a_revision_1_0_board(params):
    with BoardEmulator(params, caps=0) as em:
        board = SerialBoard(em.port, clock=lambda: em.t)
        assert board.caps == 0 and board.hello.firmware == (1, 0)
        before = em.core.gains
        assert board.set_inner_gains(em.core.firmware.gains[0] for _ in range(2)) is False
        assert em.core.gains == before and em.core.errors_sent == 1  # the long HELLO
        (w,) = board.warnings
        assert "does not support GAINS" in w and "[controller.inner]" in w and "\n" not in w
        assert board.stats()["inner_gains"] == "unsupported"
        board.command_tilt(np.array([0.01, 0.0]))  # the link works as in revision 1.0
        assert np.allclose(em.core.target, [0.01, 0.0], atol=1e-7)
        em.advance(0.5)  # a stall: watchdog trip, then a re-handshake with the short HELLO
        board.heartbeat()
        board.command_tilt(np.array([0.01, 0.0]))
        assert board.stats()["watchdog_recoveries"] == 1 and em.core.errors_sent == 1
        board.close()


def test_run_session_passes_the_gains_warning_on(params):
    from ballplate.rig.emulator import EmulatedCamera
    from ballplate.rig.pacing import StopRun
    from ballplate.rig.session import OpenRig, run_session

    em = BoardEmulator(params, caps=0).start()
    board = SerialBoard(em.port, clock=lambda: em.t)
    board.set_inner_gains(em.core.firmware.gains[0] for _ in range(2))
    rig = OpenRig(EmulatedCamera(em), board, params, lambda: em.t, em.advance, em, "emulator")

    def factory(source, actuator, recorder):
        raise StopRun("test")

    lines: list[str] = []
    res = run_session(rig, factory, None, 1.0, warn=lines.append)
    assert res.status == "stopped"
    assert len([w for w in lines if "does not support GAINS" in w]) == 1


def test_bad_gains_through_pyserial_are_a_one_line_error(params):
    with BoardEmulator(params) as em:
        board = SerialBoard(em.port, clock=lambda: em.t)
        assert board.caps & P.CAP_GAINS
        good = tuple(_axis(g) for g in em.core.firmware.gains)
        with pytest.raises(BoardError) as ei:
            board.set_inner_gains((good[0], P.AxisGains(-5.0, 1.0, 0.0, 0.0, 1.0)))
        text = str(ei.value)
        assert "\n" not in text and text.startswith(f"board on {em.port}: board error")
        assert "value not finite or out of range" in text and "GAINS" in text
        assert "check [controller.inner]" in text
        assert em.core.gains == P.Gains(*good)
        with pytest.raises(BoardError, match=r"cannot send the inner gains .*controller.inner"):
            board.set_inner_gains((P.AxisGains(1e40), good[1]))
        board.command_tilt(np.array([0.0, 0.0]))  # a refused GAINS does not break the link
        board.close()


def _step_response(tmp_path, name: str, inner: str) -> tuple[np.ndarray, object]:
    """Open an emulated rig from a rig file, command a 0.02 rad alpha step, return tilts."""
    from ballplate.rig.rigfile import load_rig
    from ballplate.rig.session import open_rig

    path = tmp_path / f"{name}.toml"
    path.write_text(inner)
    rig = load_rig(path)
    opened = open_rig(rig, params=rig.params())
    try:
        em, board = opened.emulator, opened.actuator
        gains = em.core.gains
        board.command_tilt(np.array([0.02, 0.0]))  # within the rate limit after HELLO
        tilts = []
        for _ in range(15):
            em.advance(0.01)
            tilts.append(board.measured_tilt()[0])
        stats = board.stats()
    finally:
        opened.close()
    return np.array(tilts), (gains, stats)


def test_rig_file_inner_gains_reach_the_emulated_board_over_the_wire(tmp_path, params):
    from ballplate.control.design import design_inner_pid

    base, (g_base, s_base) = _step_response(tmp_path, "plain", "")
    assert s_base["inner_gains"] is None  # no [controller.inner]: nothing sent
    design = design_inner_pid(params).gains
    assert g_base.alpha.kp == pytest.approx(design[0].kp)
    kp = 0.25 * design[0].kp
    soft, (g_soft, s_soft) = _step_response(
        tmp_path, "soft", f"[controller.inner]\nkp = {kp!r}\nki = [0.0, 1.5]\n")
    assert s_soft["inner_gains"] == "sent"
    # the board built itself with the designed gains; these came through pyserial + pty
    assert g_soft.alpha.kp == pytest.approx(kp, rel=1e-6) and g_soft.beta.ki == 1.5
    assert g_soft.alpha.ki == 0.0 and g_soft.alpha.kd == pytest.approx(design[0].kd, rel=1e-6)
    # and they change the inner loop: a quarter of kp, no integral -> a slower rise
    assert soft[3] < 0.8 * base[3]
    assert np.all(np.isfinite(soft)) and abs(base[-1] - 0.02) < 3e-3


def test_a_write_timeout_is_retried_not_a_lost_port(params):
    import serial

    with BoardEmulator(params) as em:
        board = SerialBoard(em.port)
        write, calls = board.ser.write, []

        def slow_once(data):
            calls.append(len(data))
            if len(calls) == 1:
                raise serial.SerialTimeoutException("Write timeout")
            return write(data)

        board.ser.write = slow_once
        retried = board.retried
        assert board.heartbeat().board_time >= 0.0
        assert board.retried == retried + 1 and not board.broken
        board.close()

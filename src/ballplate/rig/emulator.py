"""A motor-board emulator: the serial protocol on a pseudo-terminal, the simulated plant behind it.

The emulator stands in for the rig's motor board so that the real host path
(:class:`ballplate.rig.serial_board.SerialBoard`, pyserial, the protocol of
``docs/protocol.md``) is exercised end to end without hardware, in CI too.

Layers:

* :class:`ballplate.rig.firmware.Firmware`: the board's firmware, pure logic
  (inner loop, clamp, slew, watchdog, level, motor mode, gains), the same
  object the simulated rig runs; :class:`ballplate.rig.simulated.SimulatedBoard`
  drives the plant with it.
* :class:`BoardCore`: the protocol layer on top: it answers protocol
  messages (:meth:`BoardCore.handle`) by calling the firmware.
* :class:`BoardEmulator`: serves a :class:`BoardCore` on a pty pair
  (``os.openpty``): the host opens :attr:`BoardEmulator.port` with pyserial.
  A service thread answers frames as they arrive.

Clocks.  With ``clock="realtime"`` the service thread advances the plant with
the wall clock (times ``speed``).  With ``clock="lockstep"`` the plant moves
only when someone calls :meth:`BoardEmulator.advance`, which the emulated
camera (:class:`EmulatedCamera`) does once per frame: the run is
deterministic and as fast as the host can go; the board's replies still cross
the pty through pyserial.  Tests and ``ballplate run`` on an emulated rig use
the lock-step clock; ``ballplate emulate-board`` runs in real time.

Faults for tests: :meth:`BoardEmulator.unplug` (the port vanishes),
:meth:`BoardEmulator.inject_garbage` (random bytes on the line),
:class:`FaultyCamera` (dropped frames, hidden ball, latency spikes, no frames).
"""

from __future__ import annotations

import math
import os
import select
import threading
import time
from typing import Any

import numpy as np

from ballplate.interfaces import CAP_ROI, CAP_STATUS, CAP_TRUTH, Frame
from ballplate.model.params import RigParams
from ballplate.rig import protocol as P
from ballplate.rig.firmware import BoardLimits, Firmware

FIRMWARE = (1, 1)
"""Emulated firmware version (major, minor), reported in HELLO_REPLY (1.1: GAINS)."""


class BoardCore:
    """The emulated board: :class:`~ballplate.rig.firmware.Firmware` on a plant, and the protocol.

    The firmware (inner loop, clamp, slew, watchdog, level, motor mode,
    gains) is :class:`ballplate.rig.firmware.Firmware`, driving the plant
    through :class:`ballplate.rig.simulated.SimulatedBoard`, the same two
    objects the simulated rig runs.  This class is the thin protocol layer on
    top: :meth:`handle` decodes frames, checks them (type, length, HELLO
    first, capabilities) and calls the firmware method each message stands
    for; its answer (``STATE``, ``HELLO_REPLY`` or ``ERROR``) reports the
    firmware's float32 readings.

    Parameters
    ----------
    params : RigParams
        The rig the plant simulates.
    seed : int
        Seed of the plant's random generator.
    ball_pos : tuple of float
        Initial ball position (plate frame), m.
    limits : BoardLimits, optional
        The board's own limits; default from ``params``.
    plant : ballplate.model.sim.Plant, optional
        A plant to use instead of a new one.
    history : float
        Seconds of frame snapshots kept for the emulated camera beyond its
        latency (a reader that falls behind takes the newest), s.
    inner_design : ballplate.control.InnerDesign, optional
        Gains of the board's inner loop (default: designed from ``params``).
    caps : int
        ``protocol.CAP_*`` bits the board offers (revision 1.1); 0 emulates a
        revision 1.0 board: a 13-byte HELLO gets ERR_BAD_LENGTH and GAINS
        ERR_UNKNOWN_TYPE, as from firmware that predates them.
    """

    def __init__(
        self,
        params: RigParams,
        seed: int = 0,
        ball_pos: tuple[float, float] = (0.0, 0.0),
        limits: BoardLimits | None = None,
        plant: Any | None = None,
        history: float = 0.5,
        inner_design: Any = None,
        caps: int = P.CAP_GAINS,
    ) -> None:
        from ballplate.rig.simulated import SimulatedBoard

        if plant is None:
            from ballplate.model.sim import Plant

            plant = Plant(params, seed=seed, ball_pos=ball_pos)
        self.params = params
        self.firmware = Firmware(params, limits, inner_design)
        self.board = SimulatedBoard(params, plant, self.firmware)
        self.board_limits = self.firmware.board_limits
        self.history = float(history)
        self.caps = int(caps)
        self.gains_received = 0
        self.inner_dt = params.inner_dt
        self.rx_frames = 0
        self.errors_sent = 0
        self.decoder = P.Decoder()

    # ---- the board ---------------------------------------------------------------------
    @property
    def plant(self) -> Any:
        """The simulated plant behind the board."""
        return self.board.plant

    @property
    def t(self) -> float:
        """Board clock = plant time, s."""
        return self.board.t

    @property
    def ref(self) -> np.ndarray:
        """The slewed tilt reference the inner loop follows (alpha, beta), rad (float32)."""
        return self.firmware.reference

    @property
    def target(self) -> np.ndarray:
        """The host's tilt reference after the clamp (alpha, beta), rad."""
        return self.firmware.target

    @property
    def watchdog_trips(self) -> int:
        """How many times the watchdog tripped."""
        return self.firmware.watchdog_trips

    @property
    def gains(self) -> P.Gains:
        """The firmware's inner gains, as a GAINS payload (plate-angle units)."""
        a, b = (P.AxisGains(*(getattr(g, k) for k in P.GAIN_FIELDS))
                for g in self.firmware.gains)
        return P.Gains(a, b)

    def advance(self, dt: float) -> None:
        """Run the board for ``dt`` seconds of its clock (whole inner periods)."""
        for _ in range(int(round(dt / self.inner_dt))):
            self.board.step()

    def advance_to(self, t: float) -> None:
        """Run the board until its clock reaches ``t`` (s), in whole inner periods."""
        while self.board.t + 0.5 * self.inner_dt < t:
            self.board.step()

    # ---- protocol ----------------------------------------------------------------------
    def flags(self) -> int:
        """Current ``FLAG_*`` bits."""
        fw = self.firmware
        f = 0
        if fw.watchdog_tripped:
            f |= P.FLAG_WATCHDOG
        if fw.limited:
            f |= P.FLAG_LIMITED
        if fw.motor_mode:
            f |= P.FLAG_MOTOR_MODE
        if self.plant.status != "ok":
            f |= P.FLAG_FAULT
        return f

    def state(self) -> P.State:
        """The STATE the board would send now (the firmware's float32 readings)."""
        fw = self.firmware
        m, r = fw.measured_tilt, fw.reference
        return P.State(self.t, fw.counts, (float(m[0]), float(m[1])),
                       (float(r[0]), float(r[1])), self.flags())

    def handle(self, data: bytes) -> bytes:
        """Feed received bytes; return the reply bytes for every complete frame."""
        out = bytearray()
        for msg in self.decoder.feed(data):
            out += self.reply(msg)
        while self.decoder.foreign:
            msg = self.decoder.foreign.pop(0)
            out += self._error(msg.seq, P.ERR_VERSION, msg.type,
                               f"board speaks v{P.PROTOCOL_VERSION}, got v{msg.version}")
        return bytes(out)

    def _error(self, seq: int, code: int, about: int, text: str) -> bytes:
        self.errors_sent += 1
        return P.encode_error(seq, P.ErrorReply(code, about, text))

    def reply(self, msg: P.Message) -> bytes:
        """The reply to one decoded message."""
        self.rx_frames += 1
        fw = self.firmware
        known = (P.HELLO, P.TILT, P.MOTOR, P.LEVEL, P.HEARTBEAT, P.BYE)
        if self.caps & P.CAP_GAINS:
            known += (P.GAINS,)
        if msg.type not in known:
            return self._error(msg.seq, P.ERR_UNKNOWN_TYPE, msg.type,
                               f"{msg.name} is not a host message")
        if not self.caps and msg.type == P.HELLO and len(msg.payload) != P.expected_length(
                P.HELLO):
            # a revision 1.0 board knows only the 12-byte HELLO
            return self._error(msg.seq, P.ERR_BAD_LENGTH, msg.type,
                               f"HELLO payload has {len(msg.payload)} bytes, expected 12")
        try:
            value = P.parse(msg)
        except P.ProtocolError as exc:
            return self._error(msg.seq, P.ERR_BAD_LENGTH, msg.type, str(exc))
        if msg.type == P.HELLO:
            h: P.Hello = value
            try:
                tilt_max, rate_max, watchdog = fw.hello(h.tilt_max, h.tilt_rate_max, h.watchdog)
            except ValueError as exc:
                return self._error(msg.seq, P.ERR_BAD_VALUE, msg.type, str(exc))
            firmware = FIRMWARE if self.caps else (1, 0)
            return P.encode_hello_reply(msg.seq, P.HelloReply(
                P.PROTOCOL_VERSION, firmware, tilt_max, rate_max,
                float(self.params.rates.inner_hz), self.board_limits.tilt_max,
                int(self.params.encoder.counts_per_rev), watchdog, self.caps,
            ), with_caps=h.caps is not None)  # the long reply only to a 1.1 host
        if not fw.armed:
            return self._error(msg.seq, P.ERR_NOT_READY, msg.type, "send HELLO first")
        try:
            if msg.type == P.GAINS:
                fw.set_gains(value.alpha, value.beta)
                self.gains_received += 1
            elif msg.type == P.TILT:
                fw.tilt(*value)
            elif msg.type == P.MOTOR:
                fw.motor(*value)
            elif msg.type == P.LEVEL:
                fw.level()
            elif msg.type == P.BYE:
                fw.bye()  # the host left on purpose: no watchdog trip
            else:
                fw.heartbeat()
        except ValueError as exc:  # refused: nothing changed but the watchdog was fed
            return self._error(msg.seq, P.ERR_BAD_VALUE, msg.type, str(exc))
        return P.encode_state(msg.seq, self.state())


class BoardEmulator:
    """A :class:`BoardCore` served on a pseudo-terminal pair.

    Parameters
    ----------
    params : RigParams
        The simulated rig.
    clock : {"lockstep", "realtime"}
        Who advances the plant: :meth:`advance` calls (lock-step), or the
        service thread with the wall clock times ``speed`` (real time).
    speed : float
        Real-time clock factor (2.0 runs twice as fast as the wall clock).
    seed, ball_pos, limits
        Passed to :class:`BoardCore`.
    garbage_rate : float
        Probability that a reply is preceded by random garbage bytes (a noisy line).
    corrupt_rate : float
        Probability that one byte of a reply is flipped (its CRC then fails).
    reply_delay : float
        Extra wall-clock delay before every reply, s (a slow board).
    plant : ballplate.model.sim.Plant, optional
        The plant behind the board (default: a new ``Plant(params, seed, ball_pos)``).
    inner_design : ballplate.control.InnerDesign, optional
        Gains of the board's inner loop (default: designed from ``params``).
    caps : int
        Capabilities of the emulated firmware (0: a protocol revision 1.0 board).

    Use as a context manager, or call :meth:`start` and :meth:`close`.
    """

    def __init__(
        self,
        params: RigParams | None = None,
        *,
        clock: str = "lockstep",
        speed: float = 1.0,
        seed: int = 0,
        ball_pos: tuple[float, float] = (0.0, 0.0),
        limits: BoardLimits | None = None,
        garbage_rate: float = 0.0,
        corrupt_rate: float = 0.0,
        reply_delay: float = 0.0,
        plant: Any | None = None,
        inner_design: Any = None,
        caps: int = P.CAP_GAINS,
    ) -> None:
        if clock not in ("lockstep", "realtime"):
            raise ValueError(f"clock must be 'lockstep' or 'realtime', got {clock!r}")
        self.params = params or RigParams()
        self.core = BoardCore(self.params, seed=seed, ball_pos=ball_pos, limits=limits,
                              plant=plant, inner_design=inner_design, caps=caps)
        self.clock = clock
        self.speed = float(speed)
        self.garbage_rate = float(garbage_rate)
        self.corrupt_rate = float(corrupt_rate)
        self.reply_delay = float(reply_delay)
        self.lock = threading.RLock()
        self._rng = np.random.default_rng(seed + 7919)
        self._master, self._slave = os.openpty()
        _raw(self._slave)
        self.port = os.ttyname(self._slave)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._unplugged = False
        self._pending_garbage = 0
        self.tx_bytes = 0
        self.rx_bytes = 0
        self.exception: BaseException | None = None

    # ---- life cycle ----------------------------------------------------------------------
    def start(self) -> BoardEmulator:
        """Start the service thread; returns self.

        With the real-time clock it returns once the board has run its first inner
        period: a first step that has to compile the plant's kernels (a fresh numba
        cache) then delays this call, not the host's first HELLO."""
        self._thread = threading.Thread(target=self._serve, name="board-emulator", daemon=True)
        self._thread.start()
        if self.clock == "realtime":
            self.wait_until(self.core.t + self.core.inner_dt)
        return self

    def close(self) -> None:
        """Stop the service thread and close the pty pair."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        for fd in (self._master, self._slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = None

    def __enter__(self) -> BoardEmulator:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ---- clock ------------------------------------------------------------------------------
    @property
    def t(self) -> float:
        """Board clock, s."""
        return self.core.t

    def advance(self, dt: float) -> None:
        """Advance the board's clock by ``dt`` seconds (lock-step clock)."""
        with self.lock:
            self.core.advance(dt)

    def wait_until(self, t: float) -> None:
        """Block until the board clock reaches ``t``: advance it (lock-step) or sleep."""
        if self.clock == "lockstep":
            with self.lock:
                self.core.advance_to(t)
            return
        while self.core.t + 0.5 * self.core.inner_dt < t:
            if self._stop.is_set() or self.exception is not None:
                return
            time.sleep(min(0.002, max(0.0, (t - self.core.t) / self.speed)))

    # ---- faults -------------------------------------------------------------------------------
    def unplug(self) -> None:
        """The cable is pulled: close the master side; the board keeps running on its own."""
        with self.lock:
            self._unplugged = True
            if self._master is not None:
                os.close(self._master)
                self._master = None

    def inject_garbage(self, n: int) -> None:
        """Send ``n`` random bytes to the host before the next reply."""
        self._pending_garbage += int(n)

    # ---- service thread ------------------------------------------------------------
    def _serve(self) -> None:
        t_wall0 = time.monotonic()
        t_board0 = self.core.t
        try:
            while not self._stop.is_set():
                fd = self._master
                if fd is None:  # unplugged: the board runs on, alone
                    if self.clock == "realtime":
                        self._tick(t_wall0, t_board0)
                    time.sleep(0.001)
                    continue
                try:
                    r, _, _ = select.select([fd], [], [], 0.001)
                except (OSError, ValueError):
                    continue
                if self.clock == "realtime":
                    self._tick(t_wall0, t_board0)
                if not r:
                    continue
                try:
                    data = os.read(fd, 4096)
                except OSError:
                    continue
                if not data:
                    continue
                self.rx_bytes += len(data)
                with self.lock:
                    reply = self.core.handle(data)
                if reply:
                    self._send(reply)
        except BaseException as exc:  # noqa: BLE001 - reported to the owner, not lost
            self.exception = exc

    def _tick(self, t_wall0: float, t_board0: float) -> None:
        target = t_board0 + (time.monotonic() - t_wall0) * self.speed
        with self.lock:
            self.core.advance_to(target)

    def _send(self, reply: bytes) -> None:
        if self.reply_delay > 0:
            time.sleep(self.reply_delay)
        junk = b""
        if self._pending_garbage or (self.garbage_rate and self._rng.random() < self.garbage_rate):
            n = self._pending_garbage or int(self._rng.integers(1, 24))
            self._pending_garbage = 0
            junk = self._rng.integers(0, 256, size=n, dtype=np.uint8).tobytes()
        if self.corrupt_rate and self._rng.random() < self.corrupt_rate:
            k = int(self._rng.integers(2, len(reply)))
            reply = reply[:k] + bytes([reply[k] ^ 0x5A]) + reply[k + 1 :]
        fd = self._master
        if fd is None:
            return
        data = junk + reply
        try:
            while data:
                k = os.write(fd, data)
                data = data[k:]
                self.tx_bytes += k
        except OSError:
            pass


def _raw(fd: int) -> None:
    """Put a pty side in raw mode (no echo, no line editing, 8 bit clean)."""
    import termios
    import tty

    tty.setraw(fd, termios.TCSANOW)


class EmulatedCamera:
    """A simulated overhead camera looking at the emulated board's plant (a FrameSource).

    Frames follow the schedule of :class:`ballplate.rig.simulated.FrameClock`
    from the moment the camera is made (frame 0 captured then): frame ``k``
    shows the plant at the physics tick nearest ``k / fps`` and is delivered
    at the first inner tick at or after its capture plus ``camera.latency``,
    exactly as in the simulated rig.  :meth:`read` moves the board's clock to
    the delivery time (lock-step) or waits for it (real time) and renders the
    snapshot.  If the reader falls behind (a stall), the stale frames are
    skipped and the newest delivered one is read, as a camera that keeps
    only its latest frame does: the index jumps (dropped frames).

    Parameters
    ----------
    emulator : BoardEmulator
        The board whose plant the camera sees (one camera per board).
    seed : int
        Seed of the renderer's noise.
    believed_latency : float, optional
        Stamp frames ``t_delivery - believed_latency`` (s), as a real camera, the
        true capture instant in ``truth["t_capture"]``; None: the true instant.

    Capabilities: ``roi``, ``truth``, ``status``.
    """

    capabilities = frozenset({CAP_ROI, CAP_TRUTH, CAP_STATUS})

    def __init__(self, emulator: BoardEmulator, seed: int = 0, scene=None,
                 believed_latency: float | None = None) -> None:
        from ballplate.vision.camera import Camera
        from ballplate.vision.render import Renderer

        self.emulator = emulator
        p = emulator.params
        self.params = p
        self.camera = scene.camera(p) if scene is not None else Camera.from_params(p)
        self.renderer = Renderer(self.camera, p, seed=seed, scene=scene)
        self.period = p.camera.period
        self.latency = p.camera.latency
        with emulator.lock:
            self.frames = emulator.core.board.attach_camera(emulator.core.history)
        self.t0 = self.frames.time(self.frames.start)
        self.index = -1
        self.ball_on_plate = True
        self.believed_latency = believed_latency
        """Given, frames are stamped delivery - this (s), the true capture in their truth
        (as ``ballplate.rig.simulated.SimulatedRig``'s ``believed_latency``)."""

    def remove_ball(self) -> None:
        """Take the ball off the plate (camera calibration): frames show the plate and its
        markers only, and keep coming whatever the simulated ball does."""
        self.ball_on_plate = False

    def read(self, roi: tuple[int, int, int, int] | None = None) -> Frame | None:
        """Next frame (the ROI only, if asked); None once the ball has left the plate.

        As with ``ballplate.rig.simulated.SimulatedRig``, the run then ends ("the ball
        left the plate") and the board, whose plant keeps integrating the plate and the
        motors, levels the empty plate.
        """
        em = self.emulator
        board = em.core.board
        clock = self.frames
        k = max(self.index + 1, clock.newest(board.tick))
        em.wait_until(clock.time(clock.delivery_tick(k)))
        if self.ball_on_plate and em.core.plant.status != "ok":
            return None  # the ball has left the plate: no more frames (see :attr:`status`)
        with em.lock:
            t_delivery = em.t
            snap = board.capture(k)
        if snap is None:  # fell behind by more than the kept history: the newest one
            with em.lock:
                k = clock.newest(board.tick)
                snap = board.capture(k)
            if snap is None:  # the board stopped before the frame was taken
                return None
        self.index = k
        _, t_capture, truth = snap
        image = self.renderer.render(truth["tilt"],
                                     truth["ball_pos"] if self.ball_on_plate else None,
                                     ball_vel=truth["ball_vel"], roi=roi, t=t_capture)
        origin = (roi[0], roi[1]) if roi is not None else (0, 0)
        truth = dict(truth)
        if self.believed_latency is not None:  # stamped as a real camera: delivery - latency
            truth.update(t_capture=t_capture, latency=t_delivery - t_capture)
            t_capture = t_delivery - self.believed_latency
        return Frame(image, t_capture, k, origin, t_delivery, truth)

    @property
    def status(self) -> str:
        """The plant's status (``"ok"`` or ``"ball_left_plate"``)."""
        return self.emulator.core.plant.status

    def close(self) -> None:
        """Nothing to release."""


class FaultyCamera:
    """Wraps a frame source and injects camera faults (for tests and drills).

    Parameters
    ----------
    source : FrameSource
        The camera to wrap.
    seed : int
        Seed of the drop decisions.
    drop_fraction : float
        Probability that a frame is lost (the next one is delivered instead).
    hide : tuple of float, optional
        ``(t0, t1)``: frames captured in this time window show no ball (the
        image is replaced by a uniform grey of its median), s.
    spike_every : int
        Every this many frames one frame is delivered ``spike`` seconds late
        (0: never); the frames captured meanwhile are stale and skipped by
        the camera.
    spike : float
        Length of a latency spike, s.
    no_frames_after : float
        From this capture time on the camera delivers nothing: ``read`` waits
        ``timeout`` and returns None, s.
    timeout : float
        How long a read waits for a frame that never comes, s.
    wait : callable, optional
        ``wait(dt)`` lets ``dt`` seconds pass on the rig clock (the emulator's
        lock-step clock, or ``time.sleep`` in real time).
    """

    def __init__(
        self,
        source: Any,
        *,
        seed: int = 0,
        drop_fraction: float = 0.0,
        hide: tuple[float, float] | None = None,
        spike_every: int = 0,
        spike: float = 0.1,
        no_frames_after: float = math.inf,
        timeout: float = 0.1,
        wait: Any = None,
    ) -> None:
        self.source = source
        self.rng = np.random.default_rng(seed)
        self.drop_fraction = float(drop_fraction)
        self.hide = hide
        self.spike_every = int(spike_every)
        self.spike = float(spike)
        self.no_frames_after = float(no_frames_after)
        self.timeout = float(timeout)
        self.wait = wait or time.sleep
        self.reads = 0
        self.dropped = 0
        self.spikes = 0
        self.hidden = 0
        self._dead = False

    def read(self, roi: tuple[int, int, int, int] | None = None) -> Frame | None:
        """Next frame with the configured faults, or None (no frame came)."""
        if self._dead:
            self.wait(self.timeout)
            return None
        self.reads += 1
        frame = self.source.read(roi)
        while frame is not None and self.rng.random() < self.drop_fraction:
            self.dropped += 1
            frame = self.source.read(roi)
        if frame is None:
            return None
        if self.spike_every and self.reads % self.spike_every == 0:
            # the frame is held up on its way (a USB or driver hiccup): delivered late
            self.spikes += 1
            self.wait(self.spike)
            frame = Frame(frame.image, frame.t_capture, frame.index, frame.origin,
                          frame.t_delivery + self.spike, frame.truth)
        if frame.t_capture >= self.no_frames_after:
            self._dead = True
            self.wait(self.timeout)
            return None
        if self.hide is not None and self.hide[0] <= frame.t_capture < self.hide[1]:
            self.hidden += 1
            grey = np.uint8(np.median(frame.image))
            frame = Frame(np.full_like(frame.image, grey), frame.t_capture, frame.index,
                          frame.origin, frame.t_delivery, frame.truth)
        return frame

    @property
    def capabilities(self) -> frozenset[str]:
        """The wrapped source's ``roi``, ``truth`` and ``status``, as it declares them."""
        return self.source.capabilities & {CAP_ROI, CAP_TRUTH, CAP_STATUS}

    @property
    def status(self) -> str:
        """The wrapped source's status (when it declares ``status``)."""
        if CAP_STATUS not in self.source.capabilities:
            raise AttributeError(f"{type(self.source).__name__} declares no 'status'")
        return self.source.status

    def close(self) -> None:
        """Close the wrapped source."""
        self.source.close()


__all__ = [
    "FIRMWARE",
    "BoardCore",
    "BoardEmulator",
    "BoardLimits",
    "EmulatedCamera",
    "FaultyCamera",
]

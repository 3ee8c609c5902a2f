"""The built-in camera and board backends, registered by name.

A rig is a camera backend (:data:`ballplate.registry.cameras`) and a board
backend (:data:`ballplate.registry.boards`); :func:`ballplate.rig.session.open_rig`
opens the two a rig file names (``camera.backend``, ``board.backend``):

1. the board backend's ``start(ctx)``: what the camera may need (the emulator
   on its pty, the simulated plant) and the rig clock;
2. the camera backend ``entry(ctx) -> FrameSource`` (before the board: opening
   a device can take longer than the board's watchdog);
3. the board backend's ``connect(ctx, source) -> Actuator``.

``ctx`` is a :class:`BackendContext`.  Metadata declares which partners each
backend works with (``boards`` of a camera, ``cameras`` of a board; None: any
that accept it), what ``camera.source`` / ``board.port`` name (``"device"``,
``"file"`` or None), whether the board runs on the wall clock
(``realtime``) and whether it simulates the plant (``plant``: the rig file's
``[sim.truth]`` sets it, :meth:`ballplate.rig.rigfile.RigConfig.true_params`).
This module imports nothing heavy: OpenCV, pyserial and the simulator load
when a backend is opened.

Examples
--------
>>> from ballplate.registry import boards, cameras
>>> cameras.names()
('opencv', 'video', 'emulated', 'simulated')
>>> boards.names()
('serial', 'emulator', 'simulated', 'replay')
>>> cameras.metadata("emulated")["boards"]
('emulator',)
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from ballplate.errors import RegistryError, RigFileError
from ballplate.registry import boards, cameras

if TYPE_CHECKING:  # pragma: no cover
    from ballplate.interfaces import Actuator, FrameSource
    from ballplate.model.params import RigParams
    from ballplate.rig.rigfile import RigConfig

AUTO = "auto"
"""``camera.backend`` / ``board.backend`` value that picks the backend from
``camera.source`` / ``board.port`` (:func:`resolve_backends`)."""


@dataclass
class BackendContext:
    """What the backends of one rig share while it is opened.

    Attributes
    ----------
    rig : RigConfig
        The rig file (``camera``, ``board``, ``axes``, ``limits``, ``controller``).
    params : RigParams
        The rig's parameters (camera matrix from the calibration file).
    seed : int
        Seed of simulated plants and renderers.
    clock : callable
        Rig clock, s; the board backend's ``start`` sets it.
    wait : callable or None
        ``wait(dt)``: let ``dt`` s of the rig clock pass (None: the clock
        advances by itself as frames are read).
    paced : bool
        A video file is delivered at its frame times on the rig clock (a live
        camera); False (replay): as fast as it is read.
    tilts : TiltLog, optional
        Replay only: the recorded run's tilt history (row k = video frame k).
    inner_design : ballplate.control.InnerDesign or None
        Inner-loop gains from the rig file's ``[controller.inner]`` (None: the
        board's own).
    port : str
        The serial device the board backend talks to.
    emulator : BoardEmulator or None
        The in-process board emulator (board backend ``emulator``).
    simulated : SimulatedRig or None
        The simulated rig (board backend ``simulated``), also its camera.
    truth : RigParams or None
        The true plant of a simulated board (the rig file's ``[sim.truth]``,
        ``RigConfig.true_params``); None: the plant is ``params``.  Given, the plant
        and the camera that draws are the truth, the board's inner-loop design and
        the frames' capture stamps (delivery - believed latency) the belief.
    cleanups : list of callable
        Called when the rig is closed, after its devices.
    """

    rig: RigConfig
    params: RigParams
    seed: int = 0
    clock: Callable[[], float] = time.monotonic
    wait: Callable[[float], Any] | None = time.sleep
    paced: bool = True
    tilts: Any = None
    inner_design: Any = None
    port: str = ""
    emulator: Any = None
    simulated: Any = None
    truth: Any = None
    cleanups: list[Callable[[], None]] = field(default_factory=list)


# ==== cameras ================================================================================
def open_opencv(ctx: BackendContext) -> FrameSource:
    """A camera device through OpenCV (``camera.source`` = its index), live times."""
    from ballplate.rig.cameras import OpenCVCamera

    c = ctx.rig.camera
    return OpenCVCamera(int(c.source), fps=c.fps, latency=c.latency, width=c.width,
                        height=c.height, clock=ctx.clock, paced=True,
                        expected_size=(c.width, c.height), size_from=ctx.rig.source)


def open_video(ctx: BackendContext) -> FrameSource:
    """A video file (``camera.source`` = its path, from the rig file's folder)."""
    from ballplate.rig.cameras import OpenCVCamera

    c = ctx.rig.camera
    return OpenCVCamera(str(ctx.rig.base_dir() / c.source), fps=c.fps, latency=c.latency,
                        clock=ctx.clock, paced=ctx.paced, expected_size=(c.width, c.height),
                        size_from=ctx.rig.source)


def open_emulated(ctx: BackendContext) -> FrameSource:
    """The simulated camera rendering the emulated board's plant."""
    from ballplate.rig.emulator import EmulatedCamera

    believed = None if ctx.truth is None else ctx.params.camera.latency
    return EmulatedCamera(ctx.emulator, seed=ctx.seed, scene=ctx.rig.scene.scene(),
                          believed_latency=believed)


def open_simulated(ctx: BackendContext) -> FrameSource:
    """The simulated rig's own frames (board backend ``simulated``)."""
    return ctx.simulated


# ==== boards =================================================================================
def _serial_board(ctx: BackendContext, port: str) -> Actuator:
    from ballplate.rig.serial_board import SerialBoard

    rig, params = ctx.rig, ctx.params
    board = SerialBoard(
        port, baud=rig.board.baud, timeout=rig.board.timeout,
        tilt_max=min(rig.limits.tilt_max, params.limits.tilt_command_max),
        tilt_rate_max=rig.limits.tilt_rate_max, watchdog=rig.board.watchdog,
        sign=rig.axes.sign, offset=rig.axes.offset, clock=ctx.clock,
    )
    if ctx.inner_design is not None:  # only when the rig file gives [controller.inner]
        try:
            board.set_inner_gains(ctx.inner_design.gains)
        except BaseException:
            board.close()
            raise
    return board


class SerialBackend:
    """A motor board on a serial port (``board.port``), wall clock."""

    def start(self, ctx: BackendContext) -> None:
        ctx.clock, ctx.wait, ctx.port = time.monotonic, time.sleep, ctx.rig.board.port

    def connect(self, ctx: BackendContext, source: FrameSource) -> Actuator:
        return _serial_board(ctx, ctx.port)


class EmulatorBackend:
    """The built-in board emulator on a pty, lock-step with the emulated camera."""

    def start(self, ctx: BackendContext) -> None:
        from ballplate.rig.emulator import BoardEmulator

        # the emulated board starts with its designed gains (designed from the belief, for
        # a true plant apart); [controller.inner] reaches it over the wire (GAINS), as it
        # reaches a real board
        design = None
        if ctx.truth is not None:
            from ballplate.control.design import design_inner_pid

            design = design_inner_pid(ctx.params)
        em = BoardEmulator(ctx.truth or ctx.params, clock="lockstep", seed=ctx.seed,
                           ball_pos=ctx.rig.controller.start, inner_design=design).start()
        ctx.emulator, ctx.port = em, em.port
        ctx.clock, ctx.wait = (lambda: em.t), em.advance

    def connect(self, ctx: BackendContext, source: FrameSource) -> Actuator:
        return _serial_board(ctx, ctx.port)


class SimulatedBackend:
    """The simulated rig (``ballplate.rig.simulated.SimulatedRig``): camera and board in one."""

    def start(self, ctx: BackendContext) -> None:
        from ballplate.rig.simulated import SimulatedRig

        rig = SimulatedRig.mismatched(ctx.params, ctx.truth, seed=ctx.seed,
                                      ball_pos=ctx.rig.controller.start,
                                      inner_design=ctx.inner_design, scene=ctx.rig.scene.scene())
        ctx.simulated = rig
        ctx.clock, ctx.wait = (lambda: rig.plant.t), None

    def connect(self, ctx: BackendContext, source: FrameSource) -> Actuator:
        return ctx.simulated


class ReplayBackend:
    """Replay of a recorded video: tilts from the recorded log, commands logged only."""

    def start(self, ctx: BackendContext) -> None:
        ctx.wait = None

    def connect(self, ctx: BackendContext, source: Any) -> Actuator:
        from ballplate.rig.replay import ReplayActuator

        # the rig clock is the video's own: frame number over frame rate
        ctx.clock = lambda: source.index / source.fps
        return ReplayActuator(source, ctx.tilts)


# ==== registrations ==========================================================================
_MOD = "ballplate.rig.backends"
cameras.register("opencv", f"{_MOD}:open_opencv", source="device", boards=None,
                 description="a camera device through OpenCV (source = its index, \"0\")")
cameras.register("video", f"{_MOD}:open_video", source="file", boards=None,
                 description="a video file played at its frame rate (source = its path)")
cameras.register("emulated", f"{_MOD}:open_emulated", source=None, boards=("emulator",),
                 description="the simulated camera looking at the emulated board's plant")
cameras.register("simulated", f"{_MOD}:open_simulated", source=None, boards=("simulated",),
                 description="the simulated rig's rendered frames")
boards.register("serial", f"{_MOD}:SerialBackend", port="device", cameras=None, realtime=True,
                description="a motor board on a serial port (port = the device)")
boards.register("emulator", f"{_MOD}:EmulatorBackend", port=None, cameras=("emulated",),
                realtime=False, plant=True,
                description="the built-in board emulator on a pty, lock-step with the "
                            "emulated camera",
                hint="for a device or a video run `ballplate emulate-board` and set "
                     "board.port to the device it prints")
boards.register("simulated", f"{_MOD}:SimulatedBackend", port=None, cameras=("simulated",),
                realtime=False, plant=True,
                description="the simulated rig: plant, inner loop and camera")
boards.register("replay", f"{_MOD}:ReplayBackend", port=None, cameras=("video",),
                realtime=False,
                description="replay of a recorded video: tilts from its log, nothing moves")


# ==== choosing ===============================================================================
def compatible(camera: str, board: str) -> bool:
    """Whether camera backend ``camera`` and board backend ``board`` work together.

    A camera that names its boards (``boards=(...)``) works with exactly those:
    so a plug-in camera registers alone, without editing the board's
    registration.  A camera that names none works with every board whose
    ``cameras`` is None or lists it.
    """
    want_boards = cameras.metadata(camera).get("boards")
    if want_boards is not None:
        return board in want_boards
    want_cameras = boards.metadata(board).get("cameras")
    return want_cameras is None or camera in want_cameras


def resolve_backends(rig: RigConfig) -> tuple[str, str]:
    """The camera and board backends of a rig file, checked.

    ``board.backend = "auto"``: ``"emulator"`` if ``board.port = "emulator"``,
    else ``"serial"``.  ``camera.backend = "auto"``: ``camera.source = "sim"``
    is the simulated camera of that board (``"simulated"`` for the simulated
    board, else ``"emulated"``), a device index ``"opencv"``, anything else
    ``"video"``.

    Returns
    -------
    (str, str)
        Camera backend, board backend.

    Raises
    ------
    RigFileError
        An unknown backend, a ``camera.source`` that is not a device index for
        a device backend, or a camera and a board that do not work together;
        one line naming the rig file and the keys.
    """
    src = rig.source
    cam_cfg, board_cfg = rig.camera, rig.board
    board = board_cfg.backend
    if board == AUTO:
        board = "emulator" if board_cfg.port == "emulator" else "serial"
        board_key = f"'board.port' = {board_cfg.port!r}"
    else:
        board_key = f"'board.backend' = {board!r}"
    camera = cam_cfg.backend
    if camera == AUTO:
        s = cam_cfg.source
        camera = ("simulated" if board == "simulated" else "emulated") if s == "sim" else (
            "opencv" if s.isdigit() else "video")
        cam_key = f"'camera.source' = {s!r}"
    else:
        cam_key = f"'camera.backend' = {camera!r}"
    for reg, name, key in ((cameras, camera, "camera.backend"), (boards, board, "board.backend")):
        try:
            reg.spec(name)
        except RegistryError as exc:
            raise RigFileError(f"{src}: '{key}': {exc}") from None
    if cameras.metadata(camera).get("source") == "device" and not cam_cfg.source.isdigit():
        raise RigFileError(f"{src}: 'camera.source' = {cam_cfg.source!r}: camera backend "
                           f"'{camera}' needs a device index (\"0\", \"1\", ...)")
    if not compatible(camera, board):
        want_boards = cameras.metadata(camera).get("boards")
        if want_boards is not None and board not in want_boards:
            need = " or ".join(f"'{b}'" for b in want_boards)
            raise RigFileError(f"{src}: {cam_key} (camera backend '{camera}') needs board "
                               f"backend {need}, not '{board}' ({board_key})")
        meta = boards.metadata(board)
        need = " or ".join(f"'{c}'" for c in meta["cameras"])
        hint = f"; {meta['hint']}" if meta.get("hint") else ""
        raise RigFileError(f"{src}: {cam_key} (camera backend '{camera}') cannot run with "
                           f"board backend '{board}' ({board_key}), which takes camera "
                           f"backend {need} only{hint}")
    return camera, board


def backend_choices(registry: Any) -> list[str]:
    """``name: description`` of every backend of a registry, for templates and help."""
    return [f"{n}: {registry.spec(n).description}" for n in registry.names()]


__all__ = [
    "AUTO",
    "BackendContext",
    "EmulatorBackend",
    "ReplayBackend",
    "SerialBackend",
    "SimulatedBackend",
    "backend_choices",
    "compatible",
    "open_emulated",
    "open_opencv",
    "open_simulated",
    "open_video",
    "resolve_backends",
]

"""The conformance checkers (``ballplate.testing``) over every registered backend and
controller, and each checker catching deliberately broken objects.

The registries are iterated, so a new registration is checked here without editing
this file: each camera backend is opened with the first board backend it works with,
each board backend with the first camera backend (``ballplate.rig.backends.compatible``).
A backend that reads a serial port gets a real-time board emulator's pty; one that reads
a file gets a small generated video; OpenCV's device 0 plays that video (no camera is
attached to a test machine), so the device backend's own code path runs through OpenCV.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from ballplate.control.registry import make_controller
from ballplate.errors import ConformanceError
from ballplate.interfaces import Frame
from ballplate.model.params import RigParams
from ballplate.registry import boards, cameras, controllers
from ballplate.rig.backends import compatible
from ballplate.rig.rigfile import BoardConfig, CameraConfig, RigConfig
from ballplate.rig.session import open_rig
from ballplate.testing import (
    check_actuator,
    check_controller,
    check_estimator,
    check_frame_source,
    check_recorder,
)

P = RigParams()
CLIP_FPS = 25.0


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    """12 frames, 160 x 120, a bright disc moving right on a dark plate (MJPG)."""
    cv2 = pytest.importorskip("cv2")
    path = tmp_path_factory.mktemp("clip") / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), CLIP_FPS, (160, 120))
    for k in range(12):
        img = np.full((120, 160, 3), 40, np.uint8)
        cv2.circle(img, (30 + 8 * k, 60), 9, (230, 230, 230), -1)
        writer.write(img)
    writer.release()
    return path


@pytest.fixture(autouse=True)
def device_zero_plays_the_clip(monkeypatch, clip):
    cv2 = pytest.importorskip("cv2")
    real = cv2.VideoCapture

    def capture(source, *args):
        return real(str(clip)) if source == 0 else real(source, *args)

    monkeypatch.setattr(cv2, "VideoCapture", capture)


class _Rigs:
    """Opens rigs by backend names; closes them (and their emulators) at the end."""

    def __init__(self, clip) -> None:
        self.clip = clip
        self.opened: list = []
        self.emulators: list = []

    def open(self, camera: str, board: str):
        from ballplate.rig.emulator import BoardEmulator

        port = "emulator"
        if boards.metadata(board).get("port") == "device":  # a serial port: an emulator's pty
            em = BoardEmulator(P, clock="realtime", seed=0).start()
            self.emulators.append(em)
            port = em.port
        source = {"device": "0", "file": str(self.clip), None: "sim"}[
            cameras.metadata(camera).get("source")]
        # the clip's frame size: an OpenCV camera refuses frames of another size
        rig = RigConfig(camera=CameraConfig(backend=camera, source=source, fps=CLIP_FPS,
                                            width=160, height=120),
                        board=BoardConfig(backend=board, port=port, timeout=0.5, watchdog=1.0))
        opened = open_rig(rig, seed=3, params=P)
        self.opened.append(opened)
        return opened

    def close(self) -> None:
        for o in self.opened:
            o.close()
        for em in self.emulators:
            em.close()


@pytest.fixture
def rigs(clip):
    r = _Rigs(clip)
    yield r
    r.close()


def _partner(name: str, mine, theirs, pair) -> str:
    for other in theirs.names():
        if pair(name, other):
            return other
    raise AssertionError(f"no backend works with '{name}'")  # pragma: no cover


# ---- every registered backend and controller --------------------------------------------------
@pytest.mark.parametrize("camera", cameras.names())
def test_every_camera_backend_conforms(camera, rigs):
    board = _partner(camera, cameras, boards, compatible)
    opened = rigs.open(camera, board)
    assert opened.camera_backend == camera and opened.kind == board
    check_frame_source(opened.source, again=lambda: rigs.open(camera, board).source)


@pytest.mark.parametrize("board", boards.names())
def test_every_board_backend_conforms(board, rigs):
    camera = _partner(board, boards, cameras, lambda b, c: compatible(c, b))
    opened = rigs.open(camera, board)
    realtime = boards.metadata(board)["realtime"]
    assert opened.realtime == realtime
    # a wall-clock board is not expected to read the same twice; the others are
    again = None if realtime else (lambda: rigs.open(camera, board).actuator)
    check_actuator(opened.actuator, wait=opened.wait, again=again)


@pytest.mark.parametrize("name", controllers.names())
def test_every_registered_controller_conforms(name):
    check_controller(make_controller(name, P), P, again=lambda: make_controller(name, P))


def test_the_estimator_and_the_recorder_conform(tmp_path):
    from ballplate.control.estimate import BallEstimator
    from ballplate.rig.record import RunRecorder, load_log

    check_estimator(BallEstimator(P), P)
    rec = RunRecorder(tmp_path / "run", plots=False)
    check_recorder(rec, load=lambda: load_log(rec.path))


def test_the_simulated_rig_without_rendering_declares_no_roi():
    """The fast path's frames have no image: it does not declare roi, and still conforms."""
    from ballplate.rig.simulated import SimulatedRig

    rig = SimulatedRig(P, seed=1, render=False)
    assert "roi" not in rig.capabilities and "truth" in rig.capabilities
    check_frame_source(rig, again=lambda: SimulatedRig(P, seed=1, render=False))


# ---- each checker catches a broken object -------------------------------------------------------
class _Synthetic:
    """A small correct frame source (a 40 x 30 ramp image, 50 fps, 30 ms latency, ends after
    10 frames); ``defect`` breaks one rule."""

    def __init__(self, defect: str = "", seed: int = 0) -> None:
        self.defect = defect
        self.k = 0
        self.eof = False
        self.closed = False
        self.rng = np.random.default_rng(seed)
        caps = {"roi", "eof", "truth", "status"}
        if defect == "unknown_capability":
            caps.add("zoom")
        self.capabilities = frozenset(caps)

    @property
    def status(self) -> str:
        return "ended" if self.defect == "status" else "ok"

    def read(self, roi=None):
        if self.eof and self.defect != "eof":
            return None
        if self.k >= 10:
            self.eof = True
            if self.defect != "eof":
                return None
        self.k += 1
        img = (np.add.outer(np.arange(30), np.arange(40)) + self.k).astype(np.uint8)
        if self.defect == "seed":  # noise from an unseeded generator
            img = img + np.random.default_rng().integers(0, 3, img.shape).astype(np.uint8)
        if self.defect == "float_image":
            img = img.astype(float)
        origin = (0, 0)
        if roi is not None and self.defect != "roi":
            u0, v0, w, h = roi
            img, origin = img[v0:v0 + h, u0:u0 + w], (u0, v0)
        t = 0.02 * (self.k if self.defect != "time" else min(self.k, 3))
        lat = 30.0 if self.defect == "latency_ms" else 0.03
        pos = np.array([0.01, 0.02]) * (1000.0 if self.defect == "truth_mm" else 1.0)
        return Frame(img, t, self.k, origin, t + lat, {"ball_pos": pos, "tilt": np.zeros(2)})

    def close(self) -> None:
        if self.closed and self.defect == "close":
            raise RuntimeError("device already released")
        self.closed = True


class _NoEofAttribute:
    """Declares eof but has no such attribute."""

    capabilities = frozenset({"eof"})

    def read(self, roi=None):
        return Frame(np.zeros((4, 4), np.uint8), 0.0, 1)

    def close(self) -> None:
        pass


def test_the_synthetic_source_conforms():
    check_frame_source(_Synthetic(), again=_Synthetic)


@pytest.mark.parametrize(("make", "rule"), [
    (lambda: _Synthetic("unknown_capability"), "capabilities declared: unknown names ['zoom']"),
    (_NoEofAttribute, "declared capabilities exist: declares 'eof' but has no SupportsEOF"),
    (lambda: _Synthetic("time"), "capture times increase"),
    (lambda: _Synthetic("latency_ms"), "delivery after capture, within 1 s"),
    (lambda: _Synthetic("float_image"), "image is 2-D uint8 grey"),
    (lambda: _Synthetic("roi"), "roi: asked for"),
    (lambda: _Synthetic("truth_mm"), "truth ball_pos in m"),
    (lambda: _Synthetic("status"), "status is 'ok' while frames come"),
    (lambda: _Synthetic("eof"), "eof: read() gave a frame after the end"),
    (lambda: _Synthetic("close"), "close() is idempotent (call 2)"),
    (lambda: _Synthetic("seed"), "same seed, same frames"),
])
def test_check_frame_source_names_the_broken_rule(make, rule):
    src = make()
    with pytest.raises(ConformanceError) as ei:
        check_frame_source(src, again=lambda: make())
    msg = str(ei.value)
    assert msg.startswith(f"check_frame_source({type(src).__name__}): ") and rule in msg, msg
    assert "\n" not in msg


class _Plate:
    """A small correct actuator: the plate follows the reference at once."""

    def __init__(self, defect: str = "") -> None:
        self.defect = defect
        self.tilt = np.zeros(2)
        self.ref = np.zeros(2)
        self.closed = False
        caps = {"settle_level", "stats", "warnings", "heartbeat"}
        self.capabilities = frozenset(caps)
        self.warnings = ["line one\nline two"] if defect == "warnings" else []

    def command_tilt(self, tilt_ref):
        self.ref = np.asarray(tilt_ref, float)
        self.tilt = self.ref.copy()  # an instant plate
        return "sent" if self.defect == "returns" else None

    def measured_tilt(self):
        if self.defect == "degrees":
            return np.degrees(self.tilt) + 5.0
        if self.defect == "shape":
            return np.zeros(3)
        return self.tilt.copy()

    def level(self):
        self.ref = np.zeros(2)

    def settle_level(self, timeout=2.0, tol=2e-3, wait=None):
        self.level()
        if self.defect != "stuck":
            self.tilt = self.ref.copy()
        return self.defect != "never_level"

    def heartbeat(self):
        if self.defect == "heartbeat":
            raise OSError("port gone")

    def stats(self):
        return {"exchanges": {1, 2}} if self.defect == "stats" else {"exchanges": 3}

    def close(self):
        if self.closed and self.defect == "close":
            raise RuntimeError("port already closed")
        self.closed = True


class _Drifting(_Plate):
    """Another run reads differently (an unseeded offset)."""

    def measured_tilt(self):
        return self.tilt + np.random.default_rng().normal(0.0, 1e-4, 2)


def test_the_synthetic_actuator_conforms():
    check_actuator(_Plate(), again=_Plate)


@pytest.mark.parametrize(("make", "rule"), [
    (lambda: _Plate("degrees"), "measured_tilt() is (2,) finite rad: [5.0, 5.0] beyond"),
    (lambda: _Plate("shape"), "measured_tilt() is (2,) finite rad: expected shape (2,)"),
    (lambda: _Plate("returns"), "command_tilt accepts (alpha, beta) in rad: returned 'sent'"),
    (lambda: _Plate("never_level"), "settle_level levels the plate: not level within 2 s"),
    (lambda: _Plate("stuck"), "settle_level levels the plate: returned True but reads"),
    (lambda: _Plate("heartbeat"), "heartbeat: raised OSError: port gone"),
    (lambda: _Plate("stats"), "stats() is a JSON-serialisable dict: raised TypeError"),
    (lambda: _Plate("warnings"), "warnings: warnings must be a list of one-line strings"),
    (lambda: _Plate("close"), "close() is idempotent (call 2)"),
    (_Drifting, "same seed, same readings"),
])
def test_check_actuator_names_the_broken_rule(make, rule):
    act = make()
    with pytest.raises(ConformanceError) as ei:
        check_actuator(act, again=make)
    msg = str(ei.value)
    assert msg.startswith(f"check_actuator({type(act).__name__}): ") and rule in msg, msg


class _PD:
    """A small correct controller (PD on the estimate with a little integral action)."""

    name = "toy"
    step_smooth_time = 0.0

    def __init__(self, defect: str = "") -> None:
        self.defect = defect
        if defect == "negative_smoothing":
            self.step_smooth_time = -1.0
        if defect == "no_name":
            self.name = ""
        self.rng = np.random.default_rng()
        self.reset()

    def reset(self):
        if self.defect != "reset" or not hasattr(self, "z"):
            self.z = np.zeros(2)

    def update(self, t, est, ref):
        from ballplate.control.design import axis_to_tilt

        pos = est.measured if self.defect == "nan_coasting" else est.position
        e = ref.position - pos
        self.z += 0.02 * e
        u = 1.0 * e - 0.5 * est.velocity + 0.1 * self.z
        if self.defect == "sign":
            u = -u
        if self.defect == "bias":
            u = u + 0.001
        if self.defect == "noise":
            u = u + self.rng.normal(0.0, 1e-6, 2)
        out = axis_to_tilt(float(u[0]), float(u[1]))
        if self.defect == "degrees":
            out = np.degrees(out) * 100.0
        return out


def test_the_toy_controller_conforms():
    check_controller(_PD(), P, again=_PD)


@pytest.mark.parametrize(("defect", "rule"), [
    ("sign", "eq. 4 signs: ball 20 mm beyond the reference in +x must give beta < 0"),
    ("bias", "level at rest on the reference"),
    ("degrees", "output is (alpha, beta), finite, in rad"),
    ("nan_coasting", "output is (alpha, beta), finite, in rad: not finite"),
    ("reset", "reset() restores the initial state"),
    ("noise", "reset() restores the initial state"),
    ("negative_smoothing", "step_smooth_time is >= 0 s"),
    ("no_name", "name: name is ''"),
])
def test_check_controller_names_the_broken_rule(defect, rule):
    with pytest.raises(ConformanceError) as ei:
        check_controller(_PD(defect), P, again=lambda: _PD(defect))
    msg = str(ei.value)
    assert msg.startswith("check_controller(_PD): ") and rule in msg, msg


def test_check_controller_compares_two_constructions():
    """Same outputs after reset(), other outputs from a second controller: caught."""
    made = iter([0.0, 0.3])

    class Offset(_PD):
        def __init__(self):
            super().__init__()
            self.gain = 1.0 + next(made)

        def update(self, t, est, ref):
            return super().update(t, est, ref) * self.gain

    with pytest.raises(ConformanceError, match="same construction, same outputs"):
        check_controller(Offset(), P, again=Offset)


def test_check_estimator_and_check_recorder_catch_broken_ones(tmp_path):
    from ballplate.control.estimate import BallEstimator
    from ballplate.rig.record import RunRecorder, load_log

    class NeverLost(BallEstimator):
        def status_at(self, t):
            return "tracking" if self.initialised else "init"

    class Millimetres(BallEstimator):
        def estimate(self, t):
            e = super().estimate(t)
            e.position = e.position * 1000.0
            return e

    with pytest.raises(ConformanceError, match=r"check_estimator\(NeverLost\): lost when unseen"):
        check_estimator(NeverLost(P), P)
    with pytest.raises(ConformanceError, match="estimate position is \\(2,\\) finite m"):
        check_estimator(Millimetres(P), P)

    class ClosesOnce(RunRecorder):
        def close(self, summary=None):
            if self._closed:
                raise OSError("file already closed")
            super().close(summary)

    class DropsNaN(RunRecorder):
        def write(self, row):
            super().write({k: (0.0 if isinstance(v, float) and math.isnan(v) else v)
                           for k, v in row.items()})

    with pytest.raises(ConformanceError, match=r"close\(summary\) is idempotent \(call 2\)"):
        check_recorder(ClosesOnce(tmp_path / "a", plots=False))
    rec = DropsNaN(tmp_path / "b", plots=False)
    with pytest.raises(ConformanceError, match="rows read back: column x_meas_m"):
        check_recorder(rec, load=lambda: load_log(rec.path))


def test_a_source_without_declarations_is_refused_by_the_pacer():
    """Nothing is probed: the pacer asks for the declaration and names what is missing."""
    from ballplate.rig.pacing import Pacer

    class Bare:
        def read(self, roi=None):
            return None

        def close(self):
            pass

    with pytest.raises(ConformanceError, match="Bare declares no capabilities"):
        Pacer(Bare(), _Plate())


def test_paced_wrappers_expose_what_they_declare_only():
    """No silent forwarding (Gymnasium 1.0's get_wrapper_attr): the pacer's source declares
    the wrapped one's roi and truth, not its eof; extras are asked for explicitly."""
    from ballplate.rig.pacing import Pacer

    src = _Synthetic()
    pacer = Pacer(src, _Plate(), clock=lambda: 0.0)
    assert pacer.source.capabilities == {"roi", "truth"}
    assert not hasattr(pacer.source, "eof") and not hasattr(pacer.actuator, "settle_level")
    assert pacer.source.get_wrapper_attr("eof") is False and pacer.source.unwrapped is src
    assert pacer.actuator.capabilities == frozenset()
    pacer.full_frames = True
    assert pacer.source.capabilities == {"truth"}
    frames = [pacer.source.read() for _ in range(11)]
    assert frames[-1] is None and all(f is not None for f in frames[:10])  # eof ends the run

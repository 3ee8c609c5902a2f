"""Real-time budget of the loop: per-frame processing time through the real loop.

Processing = from the frame reaching the loop to the command leaving it
(detect in the window, locate, estimate, control: ``ballplate.loop.Loop.step``
as the ``Pacer`` of ``ballplate.hardware`` times it on every frame; rendering
happens inside the camera's ``read`` and is not counted).  Measured on:

* the simulator (``SimulatedRig``): processing only;
* the emulated rig: pyserial over a pty to the board emulator, where
  processing includes the encoder poll (one request/reply) and the command
  round trip is timed separately.

Then the end-to-end latency budget this implies at 30 and 60 fps: camera
latency (``camera.latency``, 30 ms assumed for a USB camera) + processing +
command, against the frame period.

Run: ``python bench/bench_realtime.py`` (one core: the thread counts are pinned).
"""

from __future__ import annotations

import os

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

WARMUP = 50
FRAMES = 1500


def _loop_on(rig_source, rig_actuator, params, clock):
    from ballplate.control.registry import make_controller
    from ballplate.loop import Loop, VisionLocator
    from ballplate.rig.pacing import Pacer
    from ballplate.vision.camera import Camera

    pacer = Pacer(rig_source, rig_actuator, clock=clock, budget=params.camera.period)
    ctl = make_controller("default", params)
    rows = _Rows()
    loop = Loop(pacer.source, pacer.actuator, ctl, VisionLocator(Camera.from_params(params),
                                                                 params), params,
                recorder=pacer.recorder(rows))
    return rows, loop, ctl


class _Rows:
    """A recorder keeping the pacer's per-frame timing columns (s) in memory."""

    def __init__(self) -> None:
        self.proc: list[float] = []
        self.cmd: list[float] = []
        self.latency: list[float] = []

    def write(self, row: dict[str, float]) -> None:
        self.proc.append(row["proc_s"])
        self.cmd.append(row["cmd_s"])
        self.latency.append(row["latency_total_s"])

    def close(self, summary=None) -> None:
        """Nothing to flush."""


def _targets(k: int) -> tuple[float, float]:
    # a new Table 2 target every 4 s (200 frames) keeps the ball moving
    rows = [(0.05, 0.05), (0.04, -0.02), (-0.02, 0.03), (0.0, 0.0)]
    return rows[(k // 200) % len(rows)]


def measure(kind: str, frames: int = FRAMES, seed: int = 0) -> dict[str, np.ndarray]:
    """Per-frame processing and command times (s) on ``kind`` = "simulator" | "emulator"."""
    from ballplate.control.reference import Step
    from ballplate.model.params import RigParams
    from ballplate.rig.rigfile import RigConfig
    from ballplate.rig.session import open_rig, open_simulator

    if kind == "simulator":
        rig = open_simulator(RigParams(), seed=seed)
    else:
        rig = open_rig(RigConfig(), seed=seed)
    try:
        rows, loop, ctl = _loop_on(rig.source, rig.actuator, rig.params, rig.clock)
        start = (0.0, 0.0)
        for k in range(WARMUP + frames):
            tgt = _targets(k)
            if k % 200 == 0:
                ref = Step(start, tgt, ctl.step_smooth_time, t0=rig.clock())
                start = tgt
            loop.step(ref)
    finally:
        rig.close()
    proc = np.asarray(rows.proc[WARMUP:], float)
    cmd = np.asarray(rows.cmd[WARMUP:], float)
    lat = np.asarray(rows.latency[WARMUP:], float)
    return {"proc": proc, "cmd": cmd, "latency": lat,
            "camera_latency": np.array([rig.params.camera.latency])}


def main() -> None:
    sim = measure("simulator")
    emu = measure("emulator")
    ms = 1e3
    rows = [
        ("processing per frame, simulator (median)", np.median(sim["proc"]) * ms, "<= 1 ms"),
        ("processing per frame, simulator (p99)", np.percentile(sim["proc"], 99) * ms, "-"),
        ("processing incl. encoder poll, pyserial+pty (median)",
         np.median(emu["proc"]) * ms, "<= 1 ms"),
        ("processing incl. encoder poll, pyserial+pty (p99)",
         np.percentile(emu["proc"], 99) * ms, "-"),
        ("command round trip, pyserial+pty (median)", np.median(emu["cmd"]) * ms, "-"),
        ("command round trip, pyserial+pty (p99)", np.percentile(emu["cmd"], 99) * ms, "-"),
    ]
    print(f"{'what was measured':58s} | {'figure (ms)':>11s} | target")
    print("-" * 84)
    for name, value, target in rows:
        print(f"{name:58s} | {value:11.3f} | {target}")
    cam = float(emu["camera_latency"][0])
    host_p99 = np.percentile(emu["proc"] + emu["cmd"], 99)
    host_med = np.median(emu["proc"] + emu["cmd"])
    print()
    print("End-to-end latency budget (camera latency %.0f ms assumed, docs/rig.md):" % (cam * ms))
    print(f"{'fps':>4s} | {'period':>7s} | {'host p99':>8s} | {'share':>6s} | "
          f"{'capture->command median / p99':>30s} | {'+ wait for next frame (mean)':>28s}")
    for fps in (30.0, 60.0):
        period = 1.0 / fps
        e2e_med = cam + host_med
        e2e_p99 = cam + host_p99
        print(f"{fps:4.0f} | {period * ms:5.1f}ms | {host_p99 * ms:6.2f}ms | "
              f"{100 * host_p99 / period:5.1f}% | {e2e_med * ms:13.1f} / {e2e_p99 * ms:5.1f} ms"
              f"{'':8s} | {(e2e_med + period / 2) * ms:24.1f} ms")
    print(f"({len(sim['proc'])} frames each, after {WARMUP} warm-up frames; single core)")


if __name__ == "__main__":
    main()

"""The live dashboard: what viewers cost the loop, camera-to-browser latency, server CPU.

The seeded simulator, paced to real time, served on a free port of 127.0.0.1
(the dashboard's own server: ``LiveLoop`` + ``ViewEncoder`` at 20 frames/s +
uvicorn, in this process, pinned to one core; the simulator view's renderer is
its child process, on the same core; the browser is started before the pinning
and runs on the other cores).  Three phases of the same length:

1. no viewer: the loop's time per frame (one frame in the loop thread: queued
   commands, ``Loop.step``, publishing; wall time ``LiveLoop.step_times`` and the
   thread's own CPU time ``LiveLoop.step_cpu``, which other processes on a busy
   machine do not inflate) and the server's CPU;
2. two Chromium pages connected (Debian's ``/usr/bin/chromium``, headless, by
   Playwright), the view at 20 frames/s: the same figures, the camera-to-browser
   latency (the frame's capture on the wall clock to the page having drawn it,
   measured in the page), the frames each page drew a second;
3. none again (the viewers closed): the loop's time per frame;
4. two pages again, the view at the dashboard's default rate
   (``ballplate.dashboard.view.VIEW_FPS``, 25 frames/s): the frames each page drew
   a second (the issue's >= 20) and the latency.

Each frame's wall time minus its CPU time is the time the loop thread waited
while it had work (for the interpreter's lock held by a web thread, or for the
core, taken by the renderer or another process): what viewers could add to a
frame without the loop doing more work.  The machine's load average is printed
at the start and the end (other processes inflate the wall times, not the CPU
times).

Run: ``PYTHONPATH=src python bench/bench_dashboard.py`` (``make bench``).
"""

from __future__ import annotations

import math
import os
import socket
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _table import pin_one_core, print_table  # noqa: E402

PHASE_S = 8.0
"""Length of each phase, s of wall time."""
VIEW_FPS = 20.0
"""The camera view's rate in the benchmark (the issue's 20 frames/s)."""
CHROMIUM = "/usr/bin/chromium"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _child_cpu(pid: int) -> float:
    """User + system CPU time of process ``pid`` so far, s (Linux /proc)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _phase(live, enc, seconds: float) -> dict:
    """Run ``seconds`` of wall time; the loop's frame times and the server's CPU share."""
    child = enc._proc.pid if enc._proc is not None else None
    live.step_times.clear()
    live.step_cpu.clear()
    times: list[float] = []
    cpu: list[float] = []
    load0 = os.getloadavg()[0]
    t0, c0 = time.monotonic(), os.times()
    k0 = _child_cpu(child) if child else 0.0
    e0 = enc.encoded
    while time.monotonic() - t0 < seconds:
        time.sleep(0.5)
        n = min(len(live.step_times), len(live.step_cpu))  # the deques hold 10 s: drain
        for _ in range(n):  # pairs (wall, CPU) of the same frames, every half second
            times.append(live.step_times.popleft())
            cpu.append(live.step_cpu.popleft())
    wall = time.monotonic() - t0
    c1 = os.times()
    k1 = _child_cpu(child) if child else 0.0
    own = (c1.user - c0.user) + (c1.system - c0.system)
    return {"times": np.array(times), "cpu": np.array(cpu), "cpu_server": own / wall,
            "cpu_render": (k1 - k0) / wall, "made": (enc.encoded - e0) / wall,
            "wait": np.array(times) - np.array(cpu), "load": (load0 + os.getloadavg()[0]) / 2,
            "behind": time.time() - live.latest.capture_wall if live.latest else math.nan}


def _viewers(b, url: str, n: int = 2) -> list:
    """``n`` pages opened on the dashboard, each past its first frames, counters zeroed."""
    pages = [b.new_page() for _ in range(n)]
    for pg in pages:
        pg.goto(url)
    for pg in pages:
        pg.wait_for_function("window.__view.frames > 5", timeout=30000)
        pg.evaluate("window.__view.latency = []; window.__t0 = performance.now();"
                    "window.__f0 = window.__view.frames")
    return pages


def _close_viewers(pages: list) -> tuple[list[float], list[float]]:
    """The pages' latencies (ms) and frames drawn per second; the pages closed."""
    lat, rates = [], []
    for pg in pages:
        lat += pg.evaluate("window.__view.latency")
        rates.append(pg.evaluate("(window.__view.frames - window.__f0) * 1000 / "
                                 "(performance.now() - window.__t0)"))
        pg.close()
    return lat, rates


def main() -> None:
    import uvicorn
    from playwright.sync_api import sync_playwright

    from ballplate.dashboard.app import create_app
    from ballplate.dashboard.engine import LiveLoop
    from ballplate.dashboard.view import VIEW_FPS as DEFAULT_FPS
    from ballplate.dashboard.view import ViewEncoder
    from ballplate.model.params import RigParams
    from ballplate.rig.session import open_simulator

    load0 = os.getloadavg()[0]
    with sync_playwright() as p:
        # the browser first: started before the pinning, it runs on the other cores
        b = p.chromium.launch(executable_path=CHROMIUM, headless=True,
                              args=["--no-sandbox", "--disable-background-networking",
                                    *os.environ.get("BENCH_CHROMIUM_ARGS", "").split()])
        if os.environ.get("BENCH_PIN", "1") == "1":  # the server, its threads, the renderer
            pin_one_core()
        live = LiveLoop(open_simulator(RigParams(), seed=0))
        live.start()
        enc = ViewEncoder(live, fps=VIEW_FPS)
        enc.start()
        port = _free_port()
        srv = uvicorn.Server(uvicorn.Config(create_app(live, enc), host="127.0.0.1", port=port,
                                            log_level="warning"))
        th = threading.Thread(target=srv.run, daemon=True)
        th.start()
        while not srv.started:
            time.sleep(0.05)
        url = f"http://127.0.0.1:{port}/"
        try:
            live.post("trajectory", reference=_circle(), spec={"kind": "circle"}, path=None)
            while live.seq < 10:  # the loop's first frames (compiled code; slow when loaded)
                time.sleep(0.1)
            time.sleep(2.0)  # warm-up: compiled code, the renderer child
            none = _phase(live, enc, PHASE_S)
            pages = _viewers(b, url)
            two = _phase(live, enc, PHASE_S)
            lat, rates = _close_viewers(pages)
            time.sleep(1.0)
            after = _phase(live, enc, PHASE_S)
            enc.fps = DEFAULT_FPS
            pages = _viewers(b, url)
            dflt = _phase(live, enc, PHASE_S)
            lat_d, rates_d = _close_viewers(pages)
        finally:
            srv.should_exit = True
            th.join(timeout=10)
            enc.close()
            live.close()
            b.close()

    def ms(a, q=50):
        return float(np.percentile(a, q)) * 1e3

    added = ms(two["times"]) - ms(none["times"])
    added_cpu = ms(two["cpu"]) - ms(none["cpu"])
    added_wait = ms(two["wait"]) - ms(none["wait"])
    lat, lat_d = np.array(lat), np.array(lat_d)
    rows = [
        ("loop time per frame, no viewer (median / p99)",
         f"{ms(none['times']):.3f} / {ms(none['times'], 99):.2f} ms", "", None),
        ("loop time per frame, two viewers (median / p99)",
         f"{ms(two['times']):.3f} / {ms(two['times'], 99):.2f} ms", "", None),
        ("loop time per frame, viewers closed (median / p99)",
         f"{ms(after['times']):.3f} / {ms(after['times'], 99):.2f} ms", "", None),
        ("added by two viewers (median wall time)", f"{added:+.3f} ms", "<= 0.2 ms",
         added <= 0.2),
        ("loop thread CPU per frame, no viewer / two / closed",
         f"{ms(none['cpu']):.3f} / {ms(two['cpu']):.3f} / {ms(after['cpu']):.3f} ms", "", None),
        ("added by two viewers (median thread CPU)", f"{added_cpu:+.3f} ms", "<= 0.2 ms",
         added_cpu <= 0.2),
        ("loop thread waiting per frame (wall - CPU), no viewer / two / closed (median)",
         f"{ms(none['wait']):.3f} / {ms(two['wait']):.3f} / {ms(after['wait']):.3f} ms", "",
         None),
        ("added by two viewers (median wait)", f"{added_wait:+.3f} ms", "<= 0.2 ms",
         added_wait <= 0.2),
        ("load average during the phases (no viewer / two / closed / two at default)",
         f"{none['load']:.1f} / {two['load']:.1f} / {after['load']:.1f} / {dflt['load']:.1f}",
         "", None),
        ("frames run (no viewer / two / closed / two at default)",
         f"{len(none['times'])} / {len(two['times'])} / {len(after['times'])} / "
         f"{len(dflt['times'])}", f"{int(PHASE_S * 50)} each", None),
        ("last capture behind the wall clock at the phase's end (no viewer / two / closed / "
         "two at default)", " / ".join(f"{1e3 * ph['behind']:.0f}" for ph in
                                       (none, two, after, dflt)) + " ms", "", None),
        ("camera-to-browser latency (median / p90)",
         f"{np.median(lat):.1f} / {np.percentile(lat, 90):.1f} ms", "<= 100 ms median",
         bool(np.median(lat) <= 100.0)),
        ("view frames made per s (server)", f"{two['made']:.1f}", f"{VIEW_FPS:g}",
         bool(two["made"] >= 0.95 * VIEW_FPS)),
        ("view frames drawn per page, per s (each page)",
         " / ".join(f"{r:.1f}" for r in rates), f"{VIEW_FPS:g} (sent)",
         bool(min(rates) >= 0.95 * VIEW_FPS)),
        (f"view at the default {DEFAULT_FPS:g} frames/s: made per s (server)",
         f"{dflt['made']:.1f}", f"{DEFAULT_FPS:g}", bool(dflt["made"] >= 0.95 * DEFAULT_FPS)),
        (f"view at the default {DEFAULT_FPS:g} frames/s: drawn per page, per s",
         " / ".join(f"{r:.1f}" for r in rates_d), ">= 20", bool(min(rates_d) >= 20.0)),
        (f"view at the default {DEFAULT_FPS:g} frames/s: latency (median / p90)",
         f"{np.median(lat_d):.1f} / {np.percentile(lat_d, 90):.1f} ms", "<= 100 ms median",
         bool(np.median(lat_d) <= 100.0)),
        ("server CPU, no viewer (% of one core)",
         f"{100 * none['cpu_server']:.1f} %", "", None),
        ("server CPU, two viewers at 20 fps: server + renderer",
         f"{100 * two['cpu_server']:.1f} + {100 * two['cpu_render']:.1f} %", "", None),
        (f"server CPU, two viewers at {DEFAULT_FPS:g} fps: server + renderer",
         f"{100 * dflt['cpu_server']:.1f} + {100 * dflt['cpu_render']:.1f} %", "", None),
    ]
    pinned = "server on one core" if os.environ.get("BENCH_PIN", "1") == "1" else "unpinned"
    print(f"dashboard: simulator paced to real time (50 frames/s), view {VIEW_FPS:g} frames/s, "
          f"{PHASE_S:g} s per phase, {pinned}; load average {load0:.1f} at the start, "
          f"{os.getloadavg()[0]:.1f} at the end, on {os.cpu_count()} cores")
    print_table(rows)


def _circle():
    from ballplate.dashboard.engine import make_trajectory

    return make_trajectory("circle", 0.05, 8.0, (0.0, 0.0))


if __name__ == "__main__":
    main()

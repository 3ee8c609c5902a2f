"""The dashboard in a real browser: Playwright for Python driving Debian's Chromium.

One server (the seeded simulator paced to real time) and one browser for the
module.  Times that define behaviour are the loop's own clock (``t_s``).
"""

from __future__ import annotations

import math
import os
import shutil

import numpy as np
import pytest

pytest.importorskip("playwright")

from dashboard_util import wait_for  # noqa: E402

from ballplate.dashboard.view import project_plate  # noqa: E402

CHROMIUM = "/usr/bin/chromium"
if not shutil.which(CHROMIUM):
    if os.environ.get("CI"):
        raise RuntimeError(f"{CHROMIUM} is missing: 'make test' installs Debian's chromium")
    pytest.skip(f"{CHROMIUM} is not installed (make test installs it)", allow_module_level=True)

COLORS = {"plate": (0, 229, 255), "target": (255, 0, 0), "detected": (0, 255, 0),
          "reference": (255, 102, 204)}
"""The overlay's colours (static/app.js), RGB."""


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, headless=True,
                              args=["--no-sandbox", "--disable-background-networking"])
        yield b
        b.close()


@pytest.fixture(scope="module")
def page(browser, server):
    url, live, enc = server
    pg = browser.new_page(viewport={"width": 1300, "height": 1000})
    errors: list[str] = []
    pg.on("pageerror", lambda e: errors.append(str(e)))
    pg.goto(url + "/")
    pg.wait_for_function("window.__view.frames > 3")
    pg.errors = errors
    yield pg
    pg.close()


def canvas_rgb(page) -> np.ndarray:
    """The camera canvas as an (H, W, 3) array, from a screenshot of the element."""
    import cv2

    png = page.locator("#view").screenshot()
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    return img[:, :, ::-1].astype(int)  # BGR -> RGB


def drawn(page) -> tuple[np.ndarray, dict]:
    """The camera canvas (H, W, 3 RGB) and the overlay drawn on it, read together.

    One script reads both: the page draws a frame and sets ``window.__lastMeta`` in one
    task, so no frame comes between the two (a screenshot then a read of the overlay could
    pair one frame's pixels with the next frame's overlay, a few pixels apart under load)."""
    import base64

    import cv2

    got = page.evaluate("(() => ({url: document.getElementById('view').toDataURL('image/png'),"
                        " overlay: window.__lastMeta.overlay}))()")
    png = base64.b64decode(got["url"].split(",", 1)[1])
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    return img[:, :, ::-1].astype(int), got["overlay"]


def near_color(img: np.ndarray, uv, rgb, radius: int = 16, tol: int = 40) -> int:
    """How many pixels within ``radius`` of ``uv`` have colour ``rgb`` (each channel +-tol)."""
    u, v = int(round(uv[0])), int(round(uv[1]))
    patch = img[max(0, v - radius):v + radius + 1, max(0, u - radius):u + radius + 1]
    return int(np.all(np.abs(patch - np.array(rgb)) <= tol, axis=2).sum())


def state(page) -> dict:
    return page.evaluate("fetch('/api/state').then(r => r.json())")


def test_page_loads_the_image_updates_and_the_overlay_is_drawn(page, server):
    _, live, _ = server
    assert page.title() == "ballplate dashboard"
    n0 = page.evaluate("window.__view.frames")
    first = canvas_rgb(page)
    wait_for(lambda: page.evaluate("window.__view.frames") > n0 + 5)
    second = canvas_rgb(page)
    assert first.shape == (480, 640, 3)
    assert np.abs(first - second).mean() > 0.1  # a new frame (noise, ball, tilt)
    # the overlay is drawn where the geometry puts it: the plate's edge, the ball
    img, o = drawn(page)
    assert img.shape == first.shape
    edge = np.array(o["plate"][0]) * 0.5 + np.array(o["plate"][1]) * 0.5  # middle of an edge
    if 0 <= edge[0] < 640 and 0 <= edge[1] < 480:
        assert near_color(img, edge, COLORS["plate"], radius=4) > 3
    assert near_color(img, o["detected"], COLORS["detected"], radius=14) > 10
    assert near_color(img, o["target"], COLORS["target"], radius=16) > 10
    # raw: the same canvas without the overlay has none of its colours
    page.uncheck("#overlay")
    wait_for(lambda: page.evaluate("window.__view.frames") > n0 + 10)
    raw = canvas_rgb(page)
    assert near_color(raw, o["target"], COLORS["target"], radius=30) == 0
    assert near_color(raw, o["detected"], COLORS["detected"], radius=30) == 0
    page.check("#overlay")
    assert page.evaluate("window.__plots.draws") > 0
    assert not page.errors


def test_a_click_on_the_image_sends_the_ball_there(page, server):
    _, live, _ = server
    goal = (0.04, -0.035)  # m, plate frame
    row = live.latest.row
    tilt = np.array([row["alpha_rad"], row["beta_rad"]])
    u, v = project_plate(live.camera, live.params, tilt, [goal])[0]
    box = page.locator("#view").bounding_box()
    with page.expect_response("**/api/target") as resp:
        page.mouse.click(box["x"] + u * box["width"] / 640, box["y"] + v * box["height"] / 480)
    body = resp.value.json()
    t_click = body["t_s"]
    # one CSS pixel is ~0.6 mm on the plate: the click lands within a pixel
    assert np.allclose(body["target_mm"], [40.0, -35.0], atol=1.0)
    target = [x / 1000 for x in body["target_mm"]]
    wait_for(lambda: live.latest.row["t_s"] > t_click + 3.5, timeout=30)
    rows = [r for _, r in live.rows_since(0) if t_click <= r["t_s"] <= t_click + 3.5]
    err = np.array([math.hypot(r["x_m"] - target[0], r["y_m"] - target[1]) for r in rows])
    t = np.array([r["t_s"] for r in rows])
    far = np.nonzero(err > 5e-4)[0]
    settled = t[far[-1] + 1] - t_click if len(far) else 0.0
    assert settled < 3.0, f"settled within 0.5 mm only {settled:.2f} s after the click"
    # the ball is drawn there too
    assert np.allclose(state(page)["true_mm"], [1000 * x for x in target], atol=0.5)


def test_a_gain_change_takes_effect_without_a_jump(page, server):
    _, live, _ = server
    page.fill("#gain-lqr-pos", "0.003")
    with page.expect_response("**/api/gains") as resp:
        page.click("#btn-gains")
    body = resp.value.json()
    assert resp.value.status == 200 and body["bumpless"] == "offset"
    t_change = body["t_s"]
    wait_for(lambda: live.latest.row["t_s"] > t_change + 1.0)
    rows = [r for _, r in live.rows_since(0) if t_change - 1.0 <= r["t_s"] <= t_change + 1.0]
    cmd = np.array([[r["alpha_cmd_rad"], r["beta_cmd_rad"]] for r in rows])
    steps = np.abs(np.diff(cmd, axis=0)).max(axis=1)
    t = np.array([r["t_s"] for r in rows])[1:]
    before, after = steps[t <= t_change], steps[(t > t_change) & (t < t_change + 0.2)]
    assert after.max() <= before.max() + 5e-4  # rad: no jump at the handover
    wait_for(lambda: page.input_value("#gain-lqr-pos") == "0.003")  # read back from the loop
    assert live.gains.to_dict()["lqr"]["pos"] == 0.003


def test_level_levels_and_start_resumes(page, server):
    _, live, _ = server
    page.click("#btn-level")
    wait_for(lambda: live.mode == "level")
    t_level = live.latest.row["t_s"]
    wait_for(lambda: live.latest.row["t_s"] > t_level + 1.5)
    row = live.latest.row
    # level: the encoders read zero; the true plate is then off by the rig's level offset
    # (params.imperfections.level_offset, 1.5 and -1.0 mrad), plus backlash and quantisation
    assert max(abs(row["alpha_rad"]), abs(row["beta_rad"])) < math.radians(0.1)
    offset = live.params.imperfections.level_offset
    assert abs(row["alpha_true_rad"] - offset[0]) < math.radians(0.1)
    assert abs(row["beta_true_rad"] - offset[1]) < math.radians(0.1)
    wait_for(lambda: page.inner_text("#mode") == "level")
    page.click("#btn-start")
    wait_for(lambda: live.mode == "running")


def test_a_trajectory_starts_and_is_drawn(page, server):
    _, live, _ = server
    page.select_option("#traj-kind", "circle")
    page.fill("#traj-size", "25")
    page.fill("#traj-period", "6")
    with page.expect_response("**/api/trajectory") as resp:
        page.click("#btn-traj")
    assert resp.value.status == 200, resp.value.text()
    t0 = resp.value.json()["t_s"]
    wait_for(lambda: live.latest.row["t_s"] > t0 + 5.0, timeout=30)  # lead-in 1 s, ramp 3 s
    r = live.latest.row
    c = live.trajectory["center_mm"]
    radius = math.hypot(r["x_ref_m"] * 1e3 - c[0], r["y_ref_m"] * 1e3 - c[1])
    assert radius == pytest.approx(25.0, abs=1e-6)  # the reference runs on the circle
    wait_for(lambda: page.evaluate("window.__lastMeta.overlay.path") is not None)
    img, o = drawn(page)
    path = np.array(o["path"])
    # drawn along its length where nothing is drawn over it: the estimate's trail (the
    # last 2 s, a third of this circle, on the path while the ball tracks it) and the
    # marks (static/app.js: detected circle r 11, estimate cross 7, target 15, the
    # reference's square) are drawn after the path, and cover it
    trail = np.array(o["trail"] or np.empty((0, 2)), float).reshape(-1, 2)
    marks = [(o[k], r) for k, r in (("detected", 12.0), ("estimate", 8.0), ("target", 16.0),
                                    ("reference", 4.0)) if o[k] is not None]

    def covered(p) -> bool:
        near_trail = len(trail) and np.min(np.hypot(*(trail - p).T)) <= 6.0
        return bool(near_trail) or any(np.hypot(*(np.array(c) - p)) <= r + 6.0
                                       for c, r in marks)

    sample = path[::5]
    clear = [p for p in sample if not covered(p)]
    hits = sum(near_color(img, p, COLORS["reference"], radius=4, tol=60) > 0 for p in clear)
    assert len(clear) >= 0.4 * len(sample), (len(clear), len(sample))
    assert hits >= 0.9 * len(clear), (hits, len(clear))
    page.click("#btn-traj-stop")
    wait_for(lambda: live.trajectory is None)


def test_a_bad_request_and_a_closed_browser_leave_the_loop_running(page, browser, server):
    url, live, enc = server
    status = page.evaluate("""fetch('/api/target', {method: 'POST', body: '{"x_mm": 1e9}',
                              headers: {'content-type': 'application/json'}})
                              .then(async r => [r.status, (await r.json()).error])""")
    assert status[0] == 400 and "'y_mm' must be a finite number" in status[1]
    other = browser.new_page()
    other.goto(url + "/")
    other.wait_for_function("window.__view.frames > 2")
    assert wait_for(lambda: enc.viewers == 2)
    other.close()  # a viewer goes away mid-stream
    wait_for(lambda: enc.viewers == 1)
    seq, shown = live.seq, page.evaluate("window.__view.frames")
    wait_for(lambda: live.seq > seq + 25)  # half a second of frames
    wait_for(lambda: page.evaluate("window.__view.frames") > shown + 5)  # the first page too
    assert live.status == "live" and live.loop.alarms.kinds() == []

"""The dashboard's JSON API, WebSocket stream and access token (Starlette's TestClient),
on the live simulator loop running in its thread."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest

pytest.importorskip("httpx")

from dashboard_util import wait_for  # noqa: E402
from starlette.testclient import TestClient  # noqa: E402
from starlette.websockets import WebSocketDisconnect  # noqa: E402

from ballplate.dashboard.app import create_app, plot_rows  # noqa: E402
from ballplate.dashboard.view import ViewEncoder, project_plate  # noqa: E402


@pytest.fixture(scope="module")
def encoder(live):
    enc = ViewEncoder(live)
    enc.start()
    yield enc
    enc.close()


@pytest.fixture(scope="module")
def client(live, encoder):
    with TestClient(create_app(live, encoder)) as c:
        yield c


def test_state_has_the_documented_fields(client):
    s = client.get("/api/state").json()
    for key in ("ball_mm", "target_mm", "tilt_deg", "status", "fps", "alarms", "latency_ms",
                "loop_ms_p50", "loop_ms_p99", "board", "mode", "controller"):
        assert key in s, key
    assert s["loop"] == "live" and s["status"] in ("init", "tracking", "coasting", "lost")
    assert len(s["ball_mm"]) == 2 and len(s["tilt_deg"]) == 2
    assert s["latency_ms"] == pytest.approx(30.0)  # the simulated camera's latency


def test_target_in_mm_and_from_a_pixel(client, live):
    r = client.post("/api/target", json={"x_mm": 20, "y_mm": -10})
    assert r.status_code == 200, r.text
    assert r.json()["target_mm"] == [20.0, -10.0]
    assert client.get("/api/state").json()["target_mm"] == [20.0, -10.0]
    row = live.latest.row
    tilt = np.array([row["alpha_rad"], row["beta_rad"]])
    u, v = project_plate(live.camera, live.params, tilt, [(0.03, -0.02)])[0]
    r = client.post("/api/target", json={"u_px": u, "v_px": v})
    assert r.status_code == 200, r.text
    assert np.allclose(r.json()["target_mm"], [30.0, -20.0], atol=0.5)  # tilt moved a little


BAD = [
    ("/api/target", "garbage", "JSON object"),
    ("/api/target", "[1, 2]", "JSON object"),
    ("/api/target", '{"x_mm": "a", "y_mm": 0}', "'x_mm' must be a finite number"),
    ("/api/target", '{"x_mm": NaN, "y_mm": 0}', "'x_mm' must be a finite number"),
    ("/api/target", '{"y_mm": 0}', "'x_mm' must be a finite number"),
    ("/api/target", '{"x_mm": 500, "y_mm": 0}', "off the plate"),
    ("/api/target", '{"u_px": 2, "v_px": 2}', "clicked point"),
    ("/api/trajectory", '{"kind": "spiral"}', "'kind' must be"),
    ("/api/trajectory", '{"kind": "circle", "size_mm": -5, "period_s": 8}', "positive"),
    ("/api/trajectory", '{"kind": "circle", "size_mm": 40, "period_s": 0.5, "center_mm": [0, 0]}',
     "m/s^2"),
    ("/api/trajectory", '{"kind": "square", "size_mm": 30, "period_s": 8, "center_mm": 3}',
     "center_mm"),
    ("/api/gains", '{"controller": "nope"}', "unknown controller 'nope'"),
    ("/api/gains", '{"controller": 3}', "'controller' must be a name"),
    ("/api/gains", '{"gains": {"lqr": {"pos": -1}}}', "'lqr.pos' must be a positive number"),
    ("/api/gains", '{"gains": {"lqr": {"bogus": 1}}}', "unknown key 'lqr.bogus'"),
    ("/api/gains", '{"gains": {"nope": {"kp": 1}}}', "unknown gain table 'nope'"),
    ("/api/gains", '{"gains": 5}', "'gains' must be an object"),
    ("/api/record", '{"on": "yes"}', "'on' must be true or false"),
]


@pytest.mark.parametrize("path, body, message", BAD)
def test_bad_requests_get_a_4xx_with_a_message_and_the_loop_runs_on(client, live, path, body,
                                                                     message):
    before = live.seq
    r = client.post(path, content=body, headers={"content-type": "application/json"})
    assert r.status_code == 400, r.text
    assert message in r.json()["error"]
    wait_for(lambda: live.seq > before + 2)
    assert live.status == "live"


def test_unknown_routes_and_methods(client):
    assert client.get("/api/nothing").status_code == 404
    assert client.post("/api/state").status_code == 405
    assert client.get("/api/target").status_code == 405


def test_gains_info_and_a_change(client, live):
    info = client.get("/api/gains").json()
    assert info["controller"] == "lqr" and "pid" in info["controllers"]
    keys = {k["name"]: k for k in info["tables"][0]["keys"]}
    assert keys["pos"]["unit"] == "m"
    r = client.post("/api/gains", json={"gains": {"lqr": {"pos": 0.005}}})
    assert r.status_code == 200, r.text
    assert r.json()["bumpless"] == "offset"
    keys = {k["name"]: k for k in client.get("/api/gains").json()["tables"][0]["keys"]}
    assert keys["pos"]["value"] == 0.005 and keys["vel"]["value"] == 0.04  # the rest kept


def test_record_toggle(client, live, tmp_path):
    live.out_root = str(tmp_path)
    r = client.post("/api/record", json={"on": True})
    assert r.status_code == 200, r.text
    folder = r.json()["recording"]
    assert client.get("/api/state").json()["recording"] == folder
    seq = live.seq
    wait_for(lambda: live.seq > seq + 10)
    assert client.post("/api/gains", json={"gains": {"lqr": {"vel": 0.05}}}).status_code == 200
    r = client.post("/api/stop", json={})  # stop closes the recording
    assert r.status_code == 200, r.text  # at once: the plots are made off the loop thread
    seq = live.seq
    wait_for(lambda: live.seq > seq + 10)  # the loop runs on while they are
    assert live.join_recordings(60.0)
    assert (tmp_path / folder.rsplit("/", 1)[1] / "summary.json").exists()
    assert r.json()["recorded"] == folder and r.json()["mode"] == "stopped"
    assert client.get("/api/state").json()["recording"] is None
    events = [json.loads(x) for x in (tmp_path / folder.rsplit("/", 1)[1] / "gains.jsonl")
              .read_text().splitlines()]
    assert [e["event"] for e in events] == ["record", "change"]
    assert events[-1]["gains"]["lqr"]["vel"] == 0.05
    assert client.post("/api/start", json={}).json()["mode"] == "running"


def test_websocket_streams_state_rows_and_frames(client, live):
    with client.websocket_connect("/ws") as ws:
        got_state = got_frame = None
        for _ in range(200):
            msg = ws.receive()
            if msg.get("text") is not None and got_state is None:
                got_state = json.loads(msg["text"])
            elif msg.get("bytes") is not None and got_frame is None:
                got_frame = msg["bytes"]
            if got_state and got_frame:
                break
    assert got_state["type"] == "state" and "ball_mm" in got_state["state"]
    assert set(got_state["rows"]) >= {"t", "x", "y", "xr", "yr", "a_cmd", "b_cmd", "a", "b"}
    n = struct.unpack(">I", got_frame[:4])[0]
    meta = json.loads(got_frame[4:4 + n])
    assert {"plate", "axes", "detected", "estimate", "target", "window"} <= set(meta["overlay"])
    import cv2

    img = cv2.imdecode(np.frombuffer(got_frame[4 + n:], np.uint8), cv2.IMREAD_GRAYSCALE)
    assert img.shape == (meta["height"], meta["width"]) == (480, 640)
    # the ball is where the overlay says it was detected: bright against the grey plate
    u, v = (int(round(c)) for c in meta["overlay"]["detected"])
    assert int(img[v, u]) > int(np.median(img)) + 60


def test_plot_rows_convert_to_mm_and_degrees():
    row = {"t_s": 1.0, "x_est_m": 0.01, "y_est_m": float("nan"), "x_ref_m": 0.0,
           "y_ref_m": -0.02, "alpha_cmd_rad": np.pi / 180, "beta_cmd_rad": 0.0,
           "alpha_rad": -np.pi / 90, "beta_rad": 0.0}
    out = plot_rows([(1, row)])
    assert out["x"] == [10.0] and out["y"] == [None] and out["yr"] == [-20.0]
    assert out["a_cmd"] == [1.0] and out["a"] == [-2.0] and out["t"] == [1.0]


def test_access_token_on_every_request_and_the_websocket(live, encoder):
    app = create_app(live, encoder, token="s3cret")
    with TestClient(app) as c:
        r = c.get("/api/state")
        assert r.status_code == 401 and "token" in r.json()["error"]
        assert c.get("/static/app.js").status_code == 401
        assert c.get("/api/state", headers={"authorization": "Bearer nope"}).status_code == 401
        with pytest.raises(WebSocketDisconnect):
            with c.websocket_connect("/ws") as ws:
                ws.receive()
        assert c.get("/api/state", headers={"authorization": "Bearer s3cret"}).status_code == 200
        page = c.get("/?token=s3cret")
        assert page.status_code == 200 and "ballplate_token=s3cret" in page.headers["set-cookie"]
        # the page's own requests carry the cookie now
        assert c.get("/static/app.js").status_code == 200
        assert c.post("/api/target", json={"x_mm": 0, "y_mm": 0}).status_code == 200
        with c.websocket_connect("/ws") as ws:
            assert ws.receive() is not None

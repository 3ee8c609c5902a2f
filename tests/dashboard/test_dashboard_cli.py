"""``ballplate dashboard``: bad options exit 2 with one line; the command serves and stops."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from dashboard_util import free_port, wait_for

from ballplate.cli import main

pytest.importorskip("uvicorn")


@pytest.mark.parametrize("args, message", [
    (["--speed", "-1"], "--speed must be a positive number"),
    (["--port", "0"], "0 is not in the range"),
    (["--controller", "nope"], "unknown controller 'nope'"),
    (["--rig", "no-such-rig.toml"], "no-such-rig.toml"),
])
def test_bad_options_exit_2_with_one_line(args, message):
    r = CliRunner().invoke(main, ["dashboard", *args])
    assert r.exit_code == 2, r.output
    assert message in r.output and len(r.output.strip().splitlines()) == 1


def get(url: str, token: str | None = None):
    req = urllib.request.Request(url)
    if token:
        req.add_header("Authorization", f"Bearer {token}")
    with urllib.request.urlopen(req, timeout=5) as resp:  # noqa: S310 - our own local server
        return json.loads(resp.read())


def test_serves_the_simulator_and_stops_on_ctrl_c(tmp_path):
    port = free_port()
    src = str(Path(__file__).resolve().parents[2] / "src")
    env = {**os.environ, "PYTHONUNBUFFERED": "1",
           "PYTHONPATH": os.pathsep.join([src, os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.Popen([sys.executable, "-m", "ballplate", "dashboard", "--port", str(port),
                             "--out", str(tmp_path)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env)
    try:
        def state():
            try:
                return get(f"http://127.0.0.1:{port}/api/state")
            except (urllib.error.URLError, ConnectionError, TimeoutError):
                return None

        s = wait_for(lambda: (st := state()) and st["frames"] > 10 and st, timeout=60)
        assert s["loop"] == "live" and s["simulated"] and s["controller"] == "lqr"
    finally:
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert f"ballplate dashboard on http://127.0.0.1:{port}/" in out
    assert "token" not in out  # local: no token


def test_another_host_needs_the_printed_token(tmp_path):
    port = free_port()
    src = str(Path(__file__).resolve().parents[2] / "src")
    env = {**os.environ, "PYTHONUNBUFFERED": "1",
           "PYTHONPATH": os.pathsep.join([src, os.environ.get("PYTHONPATH", "")])}
    # 127.0.0.2 is loopback too (nothing leaves the machine) but not "this machine only"
    proc = subprocess.Popen([sys.executable, "-m", "ballplate", "dashboard", "--host",
                             "127.0.0.2", "--port", str(port), "--out", str(tmp_path)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        line = proc.stdout.readline()
        assert "?token=" in line, line
        token = line.split("?token=")[1].split()[0]
        url = f"http://127.0.0.2:{port}/api/state"

        def up():
            try:
                return get(url, token)
            except (urllib.error.URLError, ConnectionError, TimeoutError):
                return None

        wait_for(up, timeout=60)
        with pytest.raises(urllib.error.HTTPError) as exc:
            get(url)
        assert exc.value.code == 401
        with pytest.raises(urllib.error.HTTPError) as exc:
            get(url, "wrong")
        assert exc.value.code == 401
    finally:
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=30)
    assert proc.returncode == 0


def post(url: str, body: dict):
    req = urllib.request.Request(url, data=json.dumps(body).encode(), method="POST",
                                 headers={"content-type": "application/json"})
    with urllib.request.urlopen(req, timeout=5) as resp:  # noqa: S310 - our own local server
        return json.loads(resp.read())


def test_a_rig_file_with_the_emulated_camera_and_the_emulator_board(tmp_path):
    """``--rig``: not the built-in simulator but a rig file's backends, the emulated camera
    (frames rendered from the board emulator's plant) and the emulator board on a pty through
    the serial protocol, end to end through the API: the ball is seen, a target is reached."""
    rig = tmp_path / "lab.toml"
    rig.write_text('[camera]\nbackend = "emulated"\n[board]\nbackend = "emulator"\n')
    port = free_port()
    src = str(Path(__file__).resolve().parents[2] / "src")
    env = {**os.environ, "PYTHONUNBUFFERED": "1",
           "PYTHONPATH": os.pathsep.join([src, os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.Popen([sys.executable, "-m", "ballplate", "dashboard", "--rig", str(rig),
                             "--port", str(port), "--out", str(tmp_path / "runs")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    base = f"http://127.0.0.1:{port}/api"
    try:
        def state():
            assert proc.poll() is None, proc.communicate()[1]  # the server has not died
            try:
                return get(f"{base}/state")
            except (urllib.error.URLError, ConnectionError, TimeoutError):
                return None

        # (the first frames compile the emulator's and the renderer's kernels: slow when
        # the machine is loaded)
        s = wait_for(lambda: (st := state()) and st["frames"] > 25 and st, timeout=240)
        assert s["loop"] == "live" and s["status"] == "tracking" and s["ball_mm"] is not None
        board = s["board"]
        assert board["backend"] == "emulator" and board["port"].startswith("/dev/")
        assert board["exchanges"] > 25 and board["bad_crc"] == 0  # commands over the wire
        assert post(f"{base}/target", {"x_mm": 30.0, "y_mm": -20.0})["target_mm"] == [30, -20]

        def there():
            st = state()
            return st and st["ball_mm"] and np.hypot(st["ball_mm"][0] - 30.0,
                                                     st["ball_mm"][1] + 20.0) < 1.0 and st

        s = wait_for(there, timeout=120)
        assert np.hypot(s["true_mm"][0] - 30.0, s["true_mm"][1] + 20.0) < 2.0  # the plant too
    finally:
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert f"ballplate dashboard on http://127.0.0.1:{port}/" in out

"""Fixtures of the dashboard tests: a live simulator loop, its app, a served instance."""

from __future__ import annotations

import threading

import pytest

pytest.importorskip("starlette")
pytest.importorskip("uvicorn")

from dashboard_util import free_port, wait_for  # noqa: E402


@pytest.fixture(scope="module")
def live():
    """The seeded simulator, paced to real time, running in its thread."""
    from ballplate.dashboard.engine import LiveLoop
    from ballplate.model.params import RigParams
    from ballplate.rig.session import open_simulator

    lv = LiveLoop(open_simulator(RigParams(), seed=0))
    lv.start()
    wait_for(lambda: lv.seq > 5)
    yield lv
    lv.close()


@pytest.fixture(scope="module")
def server(live):
    """``(url, live, encoder)``: the dashboard served by uvicorn on a free port, in a thread."""
    import uvicorn

    from ballplate.dashboard.app import create_app
    from ballplate.dashboard.view import ViewEncoder

    enc = ViewEncoder(live)
    enc.start()
    port = free_port()
    srv = uvicorn.Server(uvicorn.Config(create_app(live, enc), host="127.0.0.1", port=port,
                                        log_level="warning"))
    th = threading.Thread(target=srv.run, daemon=True)
    th.start()
    wait_for(lambda: srv.started)
    yield f"http://127.0.0.1:{port}", live, enc
    srv.should_exit = True
    th.join(timeout=10)
    enc.close()

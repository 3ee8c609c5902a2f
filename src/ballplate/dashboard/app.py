"""The dashboard's web side: a Starlette app serving the page, the JSON API and the WebSocket.

Handlers only read the live loop's snapshot and post commands to its queue
(:class:`ballplate.dashboard.engine.LiveLoop`); a bad request is answered with
a 4xx and one line (``{"error": ...}``), never passed to the loop.  With a
``token`` every request and the WebSocket must carry it (``?token=``, an
``Authorization: Bearer`` header or the cookie the page gets when opened with
``?token=``).  The API is documented in ``docs/dashboard.md``.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import secrets
from http.cookies import SimpleCookie
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs

from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import FileResponse, JSONResponse, Response
from starlette.routing import Mount, Route, WebSocketRoute
from starlette.staticfiles import StaticFiles
from starlette.websockets import WebSocket, WebSocketDisconnect

from ballplate import units
from ballplate.dashboard.engine import DashboardError, LiveLoop, make_trajectory
from ballplate.dashboard.view import ViewEncoder, pixel_to_plate
from ballplate.errors import UserError
from ballplate.rig.record import json_safe

STATIC = Path(__file__).with_name("static")
COOKIE = "ballplate_token"
STATE_PERIOD = 0.05
"""Seconds between the state-and-rows messages to each viewer (20 a second)."""
SEND_TIMEOUT = 5.0
"""A viewer that takes longer to accept one message is dropped, s."""
COMMAND_TIMEOUT = 2.0
"""Longest wait for the loop to take a command, s."""
FRAMES_IN_FLIGHT = 2
"""View messages a viewer may have unanswered (the page answers ``"f"`` as each arrives and
decodes only the newest): a slow page or link gets fewer frames, never older ones."""
STATES_IN_FLIGHT = 3
"""State messages a viewer may have unanswered (answered ``"s"``)."""

PLOT_COLUMNS = {"t": "t_s", "x": "x_est_m", "y": "y_est_m", "xr": "x_ref_m", "yr": "y_ref_m",
                "a_cmd": "alpha_cmd_rad", "b_cmd": "beta_cmd_rad", "a": "alpha_rad",
                "b": "beta_rad"}
"""Plot series sent with each state message: short name -> log column (sent in mm, deg, s)."""


def _error(status: int, message: str) -> JSONResponse:
    return JSONResponse({"error": message}, status_code=status)


def _ok(body: Any) -> JSONResponse:
    return JSONResponse(json_safe(body))


def plot_rows(rows: list[tuple[int, dict[str, float]]]) -> dict[str, list]:
    """Rows as plot series (:data:`PLOT_COLUMNS`): mm for positions, degrees for tilts, s."""
    out: dict[str, list] = {k: [] for k in PLOT_COLUMNS}
    for _, r in rows:
        for k, col in PLOT_COLUMNS.items():
            v = r[col]
            if col.endswith("_m"):
                v = units.m_to_mm(v)
            elif col.endswith("_rad"):
                v = math.degrees(v)
            out[k].append(round(v, 4) if math.isfinite(v) else None)
    return out


class TokenGuard:
    """ASGI middleware: every HTTP request and WebSocket must carry the access token.

    A page opened with a valid ``?token=`` also gets it as an HttpOnly cookie, so the
    page's own requests (scripts, API calls, the WebSocket) pass.
    """

    def __init__(self, app: Any, token: str) -> None:
        self.app, self.token = app, token

    def _given(self, scope: dict) -> tuple[str | None, bool]:
        query = parse_qs(scope.get("query_string", b"").decode("latin-1"))
        if "token" in query:
            return query["token"][0], True
        headers = {k.decode("latin-1").lower(): v.decode("latin-1")
                   for k, v in scope.get("headers", [])}
        auth = headers.get("authorization", "")
        if auth.lower().startswith("bearer "):
            return auth[7:].strip(), False
        cookie = SimpleCookie(headers.get("cookie", ""))
        if COOKIE in cookie:
            return cookie[COOKIE].value, False
        return None, False

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        given, in_query = self._given(scope)
        if given is None or not secrets.compare_digest(given.encode(), self.token.encode()):
            if scope["type"] == "websocket":
                await send({"type": "websocket.close", "code": 1008})
                return
            body = json.dumps({"error": "access token missing or wrong: open the URL the "
                               "dashboard printed (it ends with ?token=...)"}).encode()
            await send({"type": "http.response.start", "status": 401,
                        "headers": [(b"content-type", b"application/json")]})
            await send({"type": "http.response.body", "body": body})
            return
        if not in_query or scope["type"] != "http":
            return await self.app(scope, receive, send)

        async def send_cookie(msg: dict) -> None:
            if msg["type"] == "http.response.start":
                cookie = f"{COOKIE}={self.token}; HttpOnly; SameSite=Strict; Path=/"
                msg = {**msg, "headers": [*msg.get("headers", []),
                                          (b"set-cookie", cookie.encode())]}
            await send(msg)

        return await self.app(scope, receive, send_cookie)


def _number(body: dict, key: str, positive: bool = False) -> float:
    v = body.get(key)
    if not isinstance(v, int | float) or isinstance(v, bool) or not math.isfinite(v):
        raise DashboardError(f"'{key}' must be a finite number, got {v!r}")
    if positive and v <= 0:
        raise DashboardError(f"'{key}' must be positive, got {v!r}")
    return float(v)


def create_app(live: LiveLoop, encoder: ViewEncoder | None = None, token: str | None = None,
               tilt_max: float | None = None) -> Any:
    """The ASGI app of a running :class:`LiveLoop` (and its :class:`ViewEncoder`).

    Parameters
    ----------
    live : LiveLoop
        Started by the caller (:meth:`LiveLoop.start`); the app only reads and posts.
    encoder : ViewEncoder, optional
        The camera view; default one made and started here (closed with the app).
    token : str, optional
        Access token required on every request (:class:`TokenGuard`).
    tilt_max : float, optional
        Tilt limit targets and trajectories are checked against, rad (default the
        rig's command limit).
    """
    from ballplate.experiments import check_in_view, check_trajectory

    params = live.params
    own_encoder = encoder is None
    enc = encoder if encoder is not None else ViewEncoder(live)
    tmax = params.limits.tilt_command_max if tilt_max is None else float(tilt_max)

    async def body_of(request: Request) -> dict:
        try:
            body = await request.json()
        except (json.JSONDecodeError, UnicodeDecodeError):
            raise DashboardError("the request body must be a JSON object") from None
        if not isinstance(body, dict):
            raise DashboardError("the request body must be a JSON object")
        return body

    async def command(kind: str, **args: Any) -> JSONResponse:
        fut = live.post(kind, **args)
        try:
            result = await asyncio.wait_for(asyncio.wrap_future(fut), COMMAND_TIMEOUT)
        except TimeoutError:
            return _error(503, f"the loop did not take the command within {COMMAND_TIMEOUT:g} s")
        return _ok({"ok": True, **result})

    def check_target(p: tuple[float, float], what: str) -> None:
        hw = params.plate.half_width - params.ball.radius
        if not all(abs(v) <= hw for v in p):
            raise DashboardError(f"{what} {[round(units.m_to_mm(v), 1) for v in p]} mm is off "
                                 f"the plate (each coordinate within "
                                 f"+-{units.m_to_mm(hw):.0f} mm)")
        check_in_view(p, params, what, tmax)

    def guarded(handler):
        async def wrapped(request: Request) -> Response:
            try:
                return await handler(request)
            except DashboardError as exc:
                stopped = str(exc).startswith("the loop has stopped")
                return _error(409 if stopped else 400, str(exc))
            except UserError as exc:
                return _error(400, str(exc))
            except ValueError as exc:
                return _error(400, str(exc))
        return wrapped

    async def index(request: Request) -> Response:
        return FileResponse(STATIC / "index.html", headers={"cache-control": "no-store"})

    async def get_state(request: Request) -> Response:
        s = live.state()
        s["viewers"] = enc.viewers
        s["view_frames"] = enc.encoded
        s["view_error"] = enc.error
        return _ok(s)

    async def get_gains(request: Request) -> Response:
        return _ok(live.gain_info())

    async def post_target(request: Request) -> Response:
        body = await body_of(request)
        if "u_px" in body or "v_px" in body:
            uv = (_number(body, "u_px"), _number(body, "v_px"))
            latest = live.latest
            tilt = (0.0, 0.0)
            if latest is not None and math.isfinite(latest.row["alpha_rad"]):
                tilt = (latest.row["alpha_rad"], latest.row["beta_rad"])
            p = tuple(float(v) for v in pixel_to_plate(live.camera, params, uv, tilt))
            what = f"the clicked point ({uv[0]:.0f}, {uv[1]:.0f}) px ->"
        else:
            p = (units.mm_to_m(_number(body, "x_mm")), units.mm_to_m(_number(body, "y_mm")))
            what = "target"
        check_target(p, what)
        return await command("target", target_m=p)

    async def post_trajectory(request: Request) -> Response:
        import numpy as np

        body = await body_of(request)
        kind = body.get("kind")
        if kind in (None, "none", "stop"):
            return await command("trajectory", reference=None, spec=None, path=None)
        if kind not in ("circle", "figure8", "square"):
            raise DashboardError(f"'kind' must be circle, figure8, square or none, got {kind!r}")
        size = units.mm_to_m(_number(body, "size_mm", positive=True))
        period = _number(body, "period_s", positive=True)
        if "center_mm" in body:
            c = body["center_mm"]
            if not (isinstance(c, list) and len(c) == 2):
                raise DashboardError("'center_mm' must be a list [x, y] of two numbers, mm")
            center = tuple(units.mm_to_m(_number({"center_mm": v}, "center_mm")) for v in c)
        else:
            center = live.target
        ref = make_trajectory(kind, size, period, center)
        spec = (f"{kind}: size {units.m_to_mm(size):g} mm, period {period:g} s around "
                f"({units.m_to_mm(center[0]):.0f}, {units.m_to_mm(center[1]):.0f}) mm")
        check_trajectory(ref, params, spec, tmax)
        ts = np.linspace(period, 2 * period, 181)  # one lap at full size
        path = np.array([ref(t).position for t in ts])
        info = {"kind": kind, "size_mm": units.m_to_mm(size), "period_s": period,
                "center_mm": [units.m_to_mm(v) for v in center]}
        return await command("trajectory", reference=ref, spec=info, path=path)

    async def post_gains(request: Request) -> Response:
        from starlette.concurrency import run_in_threadpool

        from ballplate.control.registry import GainOverrides, make_controller, resolve_name

        body = await body_of(request)
        name = body.get("controller", live.controller_name)
        if not isinstance(name, str):
            raise DashboardError(f"'controller' must be a name, got {name!r}")
        name = resolve_name(name)
        edits = body.get("gains", {})
        if not isinstance(edits, dict):
            raise DashboardError("'gains' must be an object {table: {key: value}} (SI units)")
        merged = live.gains.to_dict()
        for table, keys in edits.items():
            if isinstance(keys, dict) and isinstance(merged.get(table), dict):
                merged[table] = {**merged[table], **keys}
            else:
                merged[table] = keys
        gains = GainOverrides.from_dict(merged, source="POST /api/gains", prefix="")
        built = await run_in_threadpool(make_controller, name, params, gains)
        return await command("gains", controller=name, gains=gains, built=built)

    async def post_simple(request: Request) -> Response:
        return await command(request.url.path.rsplit("/", 1)[-1])

    async def post_record(request: Request) -> Response:
        body = await body_of(request)
        on = body.get("on")
        if not isinstance(on, bool):
            raise DashboardError(f"'on' must be true or false, got {on!r}")
        return await command("record", on=on)

    async def websocket(ws: WebSocket) -> None:
        await ws.accept()
        enc.viewers += 1
        closed = asyncio.Event()
        wake = asyncio.Event()  # a loop frame was published, the page answered, or it closed
        aloop = asyncio.get_running_loop()
        acked = {"f": 0, "s": 0}  # messages the page has answered, by kind
        sent = {"f": 0, "s": 0}

        def on_frame() -> None:  # the encoder thread, after each loop frame
            aloop.call_soon_threadsafe(wake.set)

        async def reader() -> None:  # the page's answers; notices a closed page at once
            try:
                while True:
                    msg = await ws.receive()
                    if msg["type"] == "websocket.disconnect":
                        break
                    text = msg.get("text") or ""
                    for kind in ("f", "s"):
                        acked[kind] += text.count(kind)
                    wake.set()  # a frame held back for the in-flight limit may go now
            except (WebSocketDisconnect, RuntimeError):
                pass
            closed.set()
            wake.set()

        task = asyncio.create_task(reader())
        enc.listen(on_frame)
        last_view = -1
        last_row = max(0, live.seq - int(10 * params.camera.fps))
        next_state = 0.0
        clock = aloop.time
        try:
            while not closed.is_set():
                # woken after a loop frame (the encoder thread): the work falls in the loop's
                # wait for its next frame; no polling while nothing happens
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(wake.wait(), STATE_PERIOD)
                wake.clear()
                if closed.is_set():
                    break
                view = enc.view
                if (view is not None and view[0] != last_view
                        and sent["f"] - acked["f"] < FRAMES_IN_FLIGHT):
                    last_view = view[0]
                    sent["f"] += 1
                    await asyncio.wait_for(ws.send_bytes(view[1]), SEND_TIMEOUT)
                if clock() >= next_state and sent["s"] - acked["s"] < STATES_IN_FLIGHT:
                    # on the grid of STATE_PERIOD (a late frame does not shift it)
                    next_state = max(next_state + STATE_PERIOD, clock() - STATE_PERIOD / 2)
                    rows = live.rows_since(last_row)
                    if rows:
                        last_row = rows[-1][0]
                    state = live.state()
                    state["viewers"] = enc.viewers
                    msg = {"type": "state", "state": state, "rows": plot_rows(rows)}
                    sent["s"] += 1
                    await asyncio.wait_for(ws.send_text(json.dumps(json_safe(msg))),
                                           SEND_TIMEOUT)
        except (WebSocketDisconnect, TimeoutError, RuntimeError, OSError):
            pass
        except Exception:  # noqa: BLE001, S110 - a viewer's failure is its own; the loop goes on
            pass
        finally:
            enc.unlisten(on_frame)
            enc.viewers -= 1
            task.cancel()

    @contextlib.asynccontextmanager
    async def lifespan(app: Any):
        yield
        if own_encoder:
            enc.close()

    if own_encoder:
        enc.start()
    routes = [
        Route("/", index),
        Route("/favicon.ico", lambda request: Response(status_code=204)),
        Route("/api/state", guarded(get_state)),
        Route("/api/gains", guarded(get_gains)),
        Route("/api/gains", guarded(post_gains), methods=["POST"]),
        Route("/api/target", guarded(post_target), methods=["POST"]),
        Route("/api/trajectory", guarded(post_trajectory), methods=["POST"]),
        Route("/api/level", guarded(post_simple), methods=["POST"]),
        Route("/api/start", guarded(post_simple), methods=["POST"]),
        Route("/api/stop", guarded(post_simple), methods=["POST"]),
        Route("/api/record", guarded(post_record), methods=["POST"]),
        WebSocketRoute("/ws", websocket),
        Mount("/static", StaticFiles(directory=STATIC), name="static"),
    ]
    app: Any = Starlette(routes=routes, lifespan=lifespan)
    app.state.live, app.state.encoder = live, enc
    if token:
        app = TokenGuard(app, token)
    return app


__all__ = ["COOKIE", "TokenGuard", "create_app", "plot_rows"]


LOCAL_HOSTS = ("127.0.0.1", "localhost", "::1")
"""Hosts served without an access token (this machine only)."""


def serve(live: LiveLoop, host: str = "127.0.0.1", port: int = 8050, token: str | None = None,
          echo: Any = print) -> None:
    """Start the loop, serve the dashboard until Ctrl-C, then close the loop and the rig.

    On a host other than :data:`LOCAL_HOSTS` an access token is required: ``token``,
    or a new random one; the URL printed carries it.
    """
    import uvicorn

    if token is None and host not in LOCAL_HOSTS:
        token = secrets.token_urlsafe(18)
    shown = f"[{host}]" if ":" in host else host
    url = f"http://{shown}:{port}/" + (f"?token={token}" if token else "")
    live.start()
    try:
        app = create_app(live, token=token)
        echo(f"ballplate dashboard on {url} (Ctrl-C stops, levels the plate and closes the rig)")
        if token:
            echo(f"access token: {token}")
        try:
            uvicorn.Server(uvicorn.Config(app, host=host, port=port, log_level="warning",
                                          ws_max_size=1 << 20)).run()
        except KeyboardInterrupt:  # uvicorn re-raises the Ctrl-C it shut down for: a clean stop
            pass
    finally:
        live.close()

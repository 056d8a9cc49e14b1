"""The live web page of ``travmap monitor --web``: one HTTP + WebSocket port.

Built on ``websockets`` (its HTTP hook answers plain GETs, the rest is the
WebSocket). Everything the page needs comes from here:

=====================  =====================================================
``GET /``              the page (``static/index.html``, package data)
``GET /app.js`` ...    its script and style sheet
``GET /colormaps.json`` :func:`service.render.colormaps_json`: the colour
                       tables and legends, the same the PNGs are drawn with
``GET /api/explain``   ``?x=X&y=Y`` (metres, map frame): the service's
                       ``map/explain`` answer as JSON; 404 outside the map,
                       502 when no service answered
``GET /api/plan``      ``?x=X&y=Y`` (metres, map frame): plan from the
                       robot's pose to this goal (the service's ``map/plan``);
                       the reply as JSON, also sent to every page (``plan``)
                       and to Foxglove. 409 before the robot's pose is known,
                       502 when no service answered. ``?clear=1`` forgets the
                       plan and its goal; no query: the current plan (or null).
                       While a goal is set it is planned again as the robot
                       drives (:class:`service.web.goal.GoalPlanner`)
``GET /api/state``     the health panel's JSON and each layer's seq and size
``WS /ws``             live updates: binary layer frames
                       (:func:`service.web.live.layer_frame`) and JSON text
                       frames (``hello``, ``pose``, ``path``, ``plan``,
                       ``health``)
=====================  =====================================================

Per client, a sender coalesces: it waits for a change, then sends what
changed since it last sent (the union of the windows), so a slow client gets
fewer, larger updates instead of a growing queue. The page asks for one layer
at a time (``{"type": "select", "layer": "slope"}``); the traversability
layer is always sent (the page's latency figure is measured on it).
"""

from __future__ import annotations

import asyncio
import contextlib
import http
import json
import logging
import math
import time
from collections.abc import Awaitable, Callable
from importlib import resources
from typing import Any, Final
from urllib.parse import parse_qs, urlsplit

import numpy as np
from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

from service.render import LAYERS, colormaps_json
from service.web.goal import GoalPlanner, PlanLookupError
from service.web.live import LiveMap, layer_frame, pose_xy_yaw

__all__ = ["ExplainFn", "ExplainLookupError", "WebServer", "parse_host_port"]

log = logging.getLogger(__name__)

#: Answers ``(x, y)`` (metres, map frame) with the explanation's fields.
ExplainFn = Callable[[float, float], Awaitable[dict[str, Any]]]

_STATIC: Final = {
    "/": ("index.html", "text/html; charset=utf-8"),
    "/index.html": ("index.html", "text/html; charset=utf-8"),
    "/app.js": ("app.js", "text/javascript; charset=utf-8"),
    "/style.css": ("style.css", "text/css; charset=utf-8"),
}
HEALTH_PERIOD_S: Final = 1.0
POSE_MIN_PERIOD_S: Final = 0.05


class ExplainLookupError(Exception):
    """The explain answer was an error; ``status`` is the HTTP status to answer with."""

    def __init__(self, message: str, status: int) -> None:
        super().__init__(message)
        self.status = status


def parse_host_port(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[::1]:8080`` for IPv6) -> (host, port); ValueError naming what is wrong."""
    host, sep, port = text.rpartition(":")
    if not sep or not host:
        msg = f"expected HOST:PORT, e.g. 127.0.0.1:8080, got {text!r}"
        raise ValueError(msg)
    try:
        p = int(port)
    except ValueError:
        msg = f"port of {text!r} is not a number"
        raise ValueError(msg) from None
    if not 0 <= p < 65536:
        msg = f"port of {text!r} must be in 0..65535"
        raise ValueError(msg)
    return host.strip("[]"), p


def _static(name: str) -> bytes:
    return resources.files("service.web").joinpath("static", name).read_bytes()


def _json_safe(obj: Any) -> Any:
    """NaN/inf -> None, recursively (JSON has no NaN)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v) for v in obj]
    return obj


class WebServer:
    """Serves ``live`` to browsers on ``host:port`` (port 0: any free one; see :attr:`port`).

    explain: asks the service about a cell (None: the page's hover says
    "explain unavailable"). goal: plans a clicked goal from the robot and
    keeps it (None: the page cannot plan; its owner starts and closes it).
    robot: shown in the title.
    """

    def __init__(
        self,
        live: LiveMap,
        *,
        host: str = "127.0.0.1",
        port: int = 8080,
        explain: ExplainFn | None = None,
        goal: GoalPlanner | None = None,
        robot: str = "robot",
    ) -> None:
        self.live = live
        self.host, self._port = host, port
        self.explain = explain
        self.goal = goal
        self.robot = robot
        self._server: Server | None = None
        self.clients = 0
        self.sent_frames = 0
        self.sent_bytes = 0
        self._namer: asyncio.Task[None] | None = None

    @property
    def port(self) -> int:
        """The bound port (after :meth:`start`)."""
        if self._server is None:
            return self._port
        sock = next(iter(self._server.sockets))
        return int(sock.getsockname()[1])

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/"

    async def start(self) -> None:
        """Bind and serve in the background; OSError (port taken) names the address."""
        try:
            self._server = await serve(
                self._ws, self.host, self._port, process_request=self._http,
                max_size=2**16, ping_interval=10, ping_timeout=20, compression=None,
            )  # fmt: skip
        except OSError as exc:
            msg = f"cannot serve the web page on {self.host}:{self._port}: {exc.strerror or exc}"
            raise OSError(msg) from None
        if self.explain is not None:
            self._namer = asyncio.create_task(self._name_materials())

    async def close(self) -> None:
        if self._namer is not None:
            self._namer.cancel()
            await asyncio.gather(self._namer, return_exceptions=True)
        if self._server is not None:
            self._server.close()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._server.wait_closed(), 3.0)

    async def __aenter__(self) -> WebServer:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    # -- HTTP --------------------------------------------------------------------------

    def _respond(self, conn: ServerConnection, status: int, body: bytes, ctype: str) -> Response:
        r = conn.respond(http.HTTPStatus(status), "")
        r.body = body
        del r.headers["Content-Type"]
        del r.headers["Content-Length"]
        r.headers["Content-Type"] = ctype
        r.headers["Content-Length"] = str(len(body))
        r.headers["Cache-Control"] = "no-store"
        return r

    def _json(self, conn: ServerConnection, status: int, obj: Any) -> Response:
        body = json.dumps(_json_safe(obj)).encode()
        return self._respond(conn, status, body, "application/json")

    async def _http(self, conn: ServerConnection, request: Request) -> Response | None:
        url = urlsplit(request.path)
        path = url.path
        if path == "/ws":
            return None  # the WebSocket handshake goes on
        if path in _STATIC:
            name, ctype = _STATIC[path]
            return self._respond(conn, 200, _static(name), ctype)
        if path == "/colormaps.json":
            return self._json(conn, 200, colormaps_json(self.live.material_names))
        if path == "/api/state":
            return self._json(conn, 200, self.state_json())
        if path == "/api/explain":
            return await self._explain(conn, parse_qs(url.query))
        if path == "/api/plan":
            return await self._plan(conn, parse_qs(url.query))
        return self._json(conn, 404, {"error": f"no such page: {path}"})

    async def _explain(self, conn: ServerConnection, query: dict[str, list[str]]) -> Response:
        try:
            x, y = float(query["x"][0]), float(query["y"][0])
            if not (math.isfinite(x) and math.isfinite(y)):
                raise ValueError
        except (KeyError, ValueError, IndexError):
            return self._json(conn, 400, {"error": "need finite x and y, metres: ?x=1.5&y=-2"})
        if self.explain is None:
            return self._json(conn, 503, {"error": "this monitor cannot ask the service"})
        try:
            fields = await self.explain(x, y)
        except ExplainLookupError as exc:
            return self._json(conn, exc.status, {"error": str(exc)})
        return self._json(conn, 200, {"x": x, "y": y, "fields": fields})

    async def _plan(self, conn: ServerConnection, query: dict[str, list[str]]) -> Response:
        if query.get("clear"):
            if self.goal is not None:
                self.goal.clear()
            return self._json(conn, 200, None)
        if not query:
            return self._json(conn, 200, self.live.plan)
        try:
            x, y = float(query["x"][0]), float(query["y"][0])
            if not (math.isfinite(x) and math.isfinite(y)):
                raise ValueError
        except (KeyError, ValueError, IndexError):
            return self._json(conn, 400, {"error": "need a finite goal x and y, metres: ?x=4&y=1"})
        if self.goal is None:
            return self._json(conn, 503, {"error": "this monitor cannot ask the service to plan"})
        try:
            reply = await self.goal.set(x, y)
        except PlanLookupError as exc:
            return self._json(conn, exc.status, {"error": str(exc)})
        return self._json(conn, 200, reply)

    def state_json(self) -> dict[str, Any]:
        """The health panel's data plus, per layer, its seq, size and when it arrived."""
        out = self.live.health_json()
        layers = {}
        for name in LAYERS:
            style, st = self.live.layer(name)
            if st is not None and style.field in st.grid.layers:
                spec = st.grid.spec
                layers[name] = {"seq": st.grid.seq, "width": spec.width, "height": spec.height,
                                "stamp_ns": st.grid.stamp_ns, "pub_ns": st.pub_ns}  # fmt: skip
        out["layers"] = layers
        out["web"] = {"clients": self.clients, "frames": self.sent_frames, "bytes": self.sent_bytes}
        return out

    # -- WebSocket ---------------------------------------------------------------------

    async def _ws(self, ws: ServerConnection) -> None:
        self.clients += 1
        wake = self.live.listen()
        client = _Client(ws)
        reader = asyncio.create_task(self._read(ws, client, wake))
        try:
            await self._send_json(ws, self._hello())
            await self._send_json(ws, self._path_json())
            client.path_version = self.live.path_version
            # Null too: a page that outlived a restarted monitor forgets the plan it drew.
            await self._send_json(ws, {"type": "plan", "plan": self.live.plan})
            client.plan_version = self.live.plan_version
            while not reader.done():
                await self._send_changes(ws, client)
                wake.clear()
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(wake.wait(), HEALTH_PERIOD_S)
        except ConnectionClosed:
            pass
        finally:
            self.clients -= 1
            self.live.unlisten(wake)
            reader.cancel()
            await asyncio.gather(reader, return_exceptions=True)

    async def _read(self, ws: ServerConnection, client: _Client, wake: asyncio.Event) -> None:
        with contextlib.suppress(ConnectionClosed):
            async for raw in ws:
                try:
                    msg = json.loads(raw)
                    if msg.get("type") == "select" and msg.get("layer") in LAYERS:
                        client.layer = str(msg["layer"])
                        client.seen.pop(client.layer, None)  # send it whole
                        wake.set()
                except (ValueError, AttributeError, TypeError):
                    log.debug("ignored a message from a page: %r", raw[:80])

    def _hello(self) -> dict[str, Any]:
        return {
            "type": "hello",
            "robot": self.robot,
            "layers": list(LAYERS),
            "colormaps": colormaps_json(self.live.material_names),
            "explain": self.explain is not None,
            "plan": self.goal is not None,
        }

    def _path_json(self) -> dict[str, Any]:
        return {"type": "path", "points": [[round(x, 3), round(y, 3)] for x, y in self.live.path]}

    async def _send_json(self, ws: ServerConnection, obj: Any) -> None:
        text = json.dumps(_json_safe(obj))
        await ws.send(text)
        self.sent_frames += 1
        self.sent_bytes += len(text)

    async def _send_changes(self, ws: ServerConnection, client: _Client) -> None:
        live = self.live
        for name in dict.fromkeys(("traversability", client.layer)):
            style, st = live.layer(name)
            if st is None:
                continue
            todo = st.changed_since(client.seen.get(name, 0))
            if todo is None:
                continue
            version = st.version
            frame = layer_frame(style, st, todo[0], full=todo[1])
            client.seen[name] = version
            if frame is not None:
                await ws.send(frame)
                self.sent_frames += 1
                self.sent_bytes += len(frame)
        now = time.monotonic()
        pose_due = now - client.pose_sent_s >= POSE_MIN_PERIOD_S
        if live.pose is not None and client.pose_version != live.pose_version and pose_due:
            client.pose_version, client.pose_sent_s = live.pose_version, now
            x, y, yaw = pose_xy_yaw(live.pose)
            await self._send_json(ws, {"type": "pose", "x": x, "y": y, "yaw": yaw,
                                       "stamp_ns": live.pose.stamp_ns})  # fmt: skip
        if client.path_version != live.path_version:
            # Appends since last time, or the whole path when it was cleared (a new run).
            new = live.path_version - client.path_version
            client.path_version = live.path_version
            pts = list(live.path)
            if 0 < new < len(pts):
                await self._send_json(ws, {"type": "path_append",
                                           "points": [[round(x, 3), round(y, 3)]
                                                      for x, y in pts[-new:]]})  # fmt: skip
            else:
                await self._send_json(ws, self._path_json())
        if client.plan_version != live.plan_version:
            client.plan_version = live.plan_version
            await self._send_json(ws, {"type": "plan", "plan": live.plan})
        if now - client.health_sent_s >= HEALTH_PERIOD_S or (
            client.health_version != live.health_version and now - client.health_sent_s >= 0.5
        ):
            client.health_sent_s, client.health_version = now, live.health_version
            await self._send_json(ws, live.health_json())
        if client.names != len(live.material_names):
            client.names = len(live.material_names)
            names = {str(k): v for k, v in live.material_names.items()}
            await self._send_json(ws, {"type": "materials", "names": names})

    # -- material names ----------------------------------------------------------------

    async def _name_materials(self) -> None:
        """Learn the names of the material ids on the map: ask map/explain at one cell of each.

        The friction layer carries ids only; a new id is looked up once (every 2 s at most).
        """
        assert self.explain is not None
        tried: set[int] = set()
        seen_version = 0
        while True:
            await asyncio.sleep(2.0)
            style, st = self.live.layer("material")
            if st is None or st.version == seen_version or style.field not in st.grid.layers:
                continue
            seen_version = st.version
            ids = st.grid.layers[style.field]
            for mid in np.unique(ids):
                m = int(mid)
                if m < 0 or m in self.live.material_names or m in tried:
                    continue
                tried.add(m)
                i, j = (int(v[0]) for v in np.nonzero(ids == m))
                x, y = st.grid.spec.cell_center(i, j)
                with contextlib.suppress(ExplainLookupError):
                    fields = await self.explain(float(x), float(y))
                    name = fields.get("material")
                    if isinstance(name, str) and name:
                        self.live.material_names[m] = name
                        self.live.touch()


class _Client:
    """What one page has been sent."""

    def __init__(self, ws: ServerConnection) -> None:
        self.ws = ws
        self.layer = "traversability"
        self.seen: dict[str, int] = {}
        self.pose_version = -1
        self.pose_sent_s = 0.0
        self.path_version = 0
        self.plan_version = 0
        self.health_version = -1
        self.health_sent_s = 0.0
        self.names = 0

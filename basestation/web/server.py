"""The web view's HTTP + WebSocket server: aiohttp, in its own thread and event loop.

Why aiohttp (3.x): one well-kept, widely used asyncio library that serves static
files, JSON endpoints and WebSockets from one port, with request-size limits and
clean shutdown, and no framework or build step around it. It runs in a daemon thread
with its own event loop, so the base station's loop (and its timing) never waits on a
browser.

The server never touches the base station's state. The owner hands it a snapshot
(:meth:`WebServer.publish`, any thread) and it pushes that, as JSON text, to every
WebSocket client (``/ws``); a client still sending the previous one skips a frame
rather than queueing (bounded memory with a slow browser). Control requests
(``POST /api/control``) go into a queue the owner drains in its own loop
(:meth:`WebServer.pending`) and answers through a future, so a click enters the base
station through the same code as its own commands.

Controls are refused (403) unless the server was started with ``controls=True`` and
the request comes from this host (loopback address *and* a loopback or IP-literal
``Host``, against DNS rebinding) or carries the start-up token
(``X-Pfleet-Token`` header). A request must be ``application/json`` and, if it has an
``Origin``, same-origin (so another web page cannot post to it); a cross-origin
WebSocket is refused as well.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import ipaddress
import json
import logging
import queue
import threading
from pathlib import Path
from typing import Any

from aiohttp import WSMsgType, web

from basestation.web.control import MAX_BODY, allowed, is_loopback

log = logging.getLogger("pfleet.web")

STATIC = Path(__file__).with_name("static")
#: WebSocket clients served at once
MAX_CLIENTS = 32
#: how long a control request waits for the owner's loop (s)
REPLY_S = 3.0
#: queued control requests (more: 503)
MAX_PENDING = 16
_HEADERS = {
    "Content-Security-Policy": "default-src 'self'; connect-src 'self' ws: wss:; "
                               "img-src 'self' data:; frame-ancestors 'none'",
    "X-Content-Type-Options": "nosniff",
    "Cache-Control": "no-store",
}


def _host_is_local(host_header: str) -> bool:
    """``Host`` names this machine by an IP literal or ``localhost`` (no rebinding)."""
    host = host_header.rsplit(":", 1)[0] if not host_header.endswith("]") else host_header
    host = host.strip("[]")
    if host == "localhost":
        return True
    try:
        ipaddress.ip_address(host)
        return True
    except ValueError:
        return False


class WebServer:
    """Serve the page, push snapshots, queue control requests (see module docstring)."""

    def __init__(self, host: str, port: int, *, controls: bool, token: str = "") -> None:
        self.host, self.port = host, port
        self.controls, self.token = controls, token
        self._text = "{}"
        self._clients: dict[web.WebSocketResponse, bool] = {}  # ws -> busy sending
        self._requests: queue.Queue[tuple[dict[str, Any], str, concurrent.futures.Future]] = \
            queue.Queue(MAX_PENDING)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="pfleet-web", daemon=True)
        self.sent = 0  # snapshots pushed to clients (all clients)

    # ------------------------------------------------------------ owner's side
    def start(self, timeout: float = 5.0) -> str:
        """Bind and serve; returns the page's URL. Raises OSError if it cannot bind."""
        self._thread.start()
        if not self._ready.wait(timeout):
            raise OSError(f"web view: server did not start within {timeout:g} s")
        if self._error is not None:
            raise OSError(f"web view: cannot listen on {self.host}:{self.port}: {self._error}")
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/"

    @property
    def viewers(self) -> int:
        """Pages connected now (any thread)."""
        return len(self._clients)

    def publish(self, snap: dict[str, Any]) -> None:
        """Push ``snap`` to every client (any thread; never blocks on the network)."""
        text = json.dumps(snap, separators=(",", ":"), allow_nan=False)
        loop = self._loop
        if loop is not None and not loop.is_closed():
            loop.call_soon_threadsafe(self._broadcast, text)

    def pending(self) -> list[tuple[dict[str, Any], str, concurrent.futures.Future]]:
        """Control requests waiting: (request, remote address, future for the reply)."""
        out = []
        while True:
            try:
                out.append(self._requests.get_nowait())
            except queue.Empty:
                return out

    def close(self) -> None:
        """Stop serving (closes the WebSockets); returns within ~2 s."""
        loop, stop = self._loop, self._stop
        if loop is not None and stop is not None and not loop.is_closed():
            loop.call_soon_threadsafe(stop.set)
        if self._thread.is_alive():
            self._thread.join(timeout=2.5)

    # ------------------------------------------------------------ server thread
    def _run(self) -> None:
        loop = asyncio.new_event_loop()
        asyncio.set_event_loop(loop)
        self._loop = loop
        self._stop = asyncio.Event()
        runner = web.AppRunner(self._app(), access_log=None, handle_signals=False,
                               shutdown_timeout=1.0)
        try:
            loop.run_until_complete(runner.setup())
            site = web.TCPSite(runner, self.host, self.port)
            loop.run_until_complete(site.start())
            sockets = getattr(site._server, "sockets", None) or []
            if sockets:
                self.port = sockets[0].getsockname()[1]
        except OSError as e:
            self._error = e
            self._ready.set()
            loop.run_until_complete(runner.cleanup())
            loop.close()
            return
        self._ready.set()
        loop.run_until_complete(self._stop.wait())
        for ws in list(self._clients):
            loop.run_until_complete(ws.close())
        loop.run_until_complete(runner.cleanup())
        loop.close()

    def _app(self) -> web.Application:
        app = web.Application(client_max_size=MAX_BODY)
        app.router.add_get("/", self._index)
        app.router.add_get("/ws", self._ws)
        app.router.add_get("/favicon.ico", self._no_icon)
        app.router.add_get("/api/snapshot", self._snapshot)
        app.router.add_post("/api/control", self._control)
        app.router.add_static("/static/", STATIC, show_index=False, follow_symlinks=False)
        app.on_response_prepare.append(self._headers)
        return app

    @staticmethod
    async def _headers(_req: web.Request, resp: web.StreamResponse) -> None:
        resp.headers.update(_HEADERS)

    async def _index(self, _req: web.Request) -> web.FileResponse:
        return web.FileResponse(STATIC / "index.html")

    @staticmethod
    async def _no_icon(_req: web.Request) -> web.Response:
        return web.Response(status=204)

    async def _snapshot(self, _req: web.Request) -> web.Response:
        return web.Response(text=self._text, content_type="application/json")

    def _broadcast(self, text: str) -> None:
        self._text = text
        for ws, busy in list(self._clients.items()):
            if not busy and not ws.closed:
                self._clients[ws] = True
                asyncio.ensure_future(self._send(ws, text))

    async def _send(self, ws: web.WebSocketResponse, text: str) -> None:
        try:
            await ws.send_str(text)
            self.sent += 1
        except (ConnectionError, RuntimeError):
            pass
        finally:
            if ws in self._clients:
                self._clients[ws] = False

    async def _ws(self, req: web.Request) -> web.WebSocketResponse:
        origin = req.headers.get("Origin")
        if origin is not None and origin.split("://", 1)[-1] != req.host:
            raise web.HTTPForbidden(text="cross-origin WebSocket refused")  # no hijacking
        if len(self._clients) >= MAX_CLIENTS:
            raise web.HTTPServiceUnavailable(text="too many viewers")
        ws = web.WebSocketResponse(heartbeat=10.0, max_msg_size=MAX_BODY)
        await ws.prepare(req)
        self._clients[ws] = True
        try:
            await ws.send_str(self._text)
        finally:
            self._clients[ws] = False
        try:
            async for msg in ws:  # the page sends nothing; controls go over POST
                if msg.type in (WSMsgType.ERROR, WSMsgType.CLOSE):
                    break
        finally:
            self._clients.pop(ws, None)
        return ws

    def may_control(self, req: web.Request) -> str | None:
        """Why ``req`` may not command (None: it may)."""
        if not self.controls:
            return "this is a read-only view (pfleet view); controls are on the base station's"
        given = req.headers.get("X-Pfleet-Token")
        local = is_loopback(req.remote) and _host_is_local(req.host)
        if not local and not allowed(None, given, self.token):
            return "controls are accepted from this host only, or with the token printed " \
                   "when the base station started (X-Pfleet-Token)"
        origin = req.headers.get("Origin")
        if origin is not None and origin.split("://", 1)[-1] != req.host:
            return f"cross-origin request from {origin!r} refused"
        return None

    async def _control(self, req: web.Request) -> web.Response:
        why = self.may_control(req)
        if why is not None:
            return web.json_response({"ok": False, "error": why}, status=403)
        if req.content_type != "application/json":
            return web.json_response({"ok": False, "error": "expected application/json"},
                                     status=415)
        try:
            body = await req.json()
        except (ValueError, UnicodeDecodeError):
            return web.json_response({"ok": False, "error": "body is not JSON"}, status=400)
        fut: concurrent.futures.Future = concurrent.futures.Future()
        try:
            self._requests.put_nowait((body, req.remote or "", fut))
        except queue.Full:
            return web.json_response({"ok": False, "error": "busy"}, status=503)
        try:
            reply = await asyncio.wait_for(asyncio.wrap_future(fut), REPLY_S)
        except TimeoutError:
            return web.json_response({"ok": False, "error": "no reply from the base station"},
                                     status=504)
        return web.json_response(reply, status=200 if reply.get("ok") else 400)

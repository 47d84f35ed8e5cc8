"""The few calls a loop makes to show itself on the web (``pfleet base``, ``pfleet view``).

``WebHook.on_message`` folds what the loop heard into the :class:`Picture`;
``WebHook.tick`` (every loop turn) answers queued control requests and, every
:data:`PUBLISH_S` (:data:`IDLE_PUBLISH_S` while no page is connected: only
``/api/snapshot`` and a page's first frame use it then), hands a fresh snapshot to the
server thread. For the base station
(:meth:`WebHook.tick` with ``base``) a control request is applied through the base
station's own :class:`basestation.tracker.CommandTracker` -- the same reliable,
acknowledged path as its scheduled dropouts and plan commands -- inside the base
station's loop, never in the server thread.
"""

from __future__ import annotations

import argparse
import logging
import os
import secrets
import threading
import time
from pathlib import Path
from typing import Any

from basestation.monitor import Monitor
from basestation.security_view import alert_lines
from basestation.web import control
from basestation.web.picture import Frame, Picture, latlon_grid, snapshot

log = logging.getLogger("pfleet.web")

#: seconds between snapshots (4 Hz; the issue asks for >= 2 Hz)
PUBLISH_S = 0.25
#: ... while no page is connected (the snapshot's cost grows with the fleet: ~16 % of a
#: K = 4 base station's CPU went to building and encoding it for nobody)
IDLE_PUBLISH_S = 1.0
DEFAULT_WEB = "127.0.0.1:8765"
#: the default address is served this long after start (see WebHook.start)
BACKGROUND_DELAY_S = 3.0
#: commands listed on the page (newest first)
COMMANDS_SHOWN = 24


def add_web_args(p: argparse.ArgumentParser, default: str = DEFAULT_WEB) -> None:
    """``--web HOST:PORT|off`` (None when not given: the default, with a fallback)."""
    p.add_argument("--web", default=None, metavar="HOST:PORT|off",
                   help=f"serve the live web view here (default {default}, or any free port "
                        "if that one is taken; 'off': none; port 0: any free port)")
    p.set_defaults(web_default=default)


def add_web_script_args(p: argparse.ArgumentParser) -> None:
    """``--web-fallback`` and ``--web-url-file``: for scripts that start the process with
    an address of their own (``pfleet loopback``) and must learn where it serves."""
    p.add_argument("--web-fallback", action="store_true",
                   help="if the --web address is taken, serve on a free port instead of "
                        "exiting (as the default address does)")
    p.add_argument("--web-url-file", metavar="FILE",
                   help="write the web view's URL to FILE once it serves (replaced "
                        "atomically; a script starting this process reads it)")


def write_url_file(path: str | Path, url: str) -> None:
    """``url`` into ``path`` atomically (a reader sees the old content or the new)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(url + "\n", encoding="utf-8")
    os.replace(tmp, path)


def parse_web(text: str) -> tuple[str, int] | None:
    """``HOST:PORT`` -> (host, port); ``off`` -> None; ValueError otherwise."""
    if text.strip().lower() in ("off", "none", "no", ""):
        return None
    host, sep, port = text.strip().rpartition(":")
    if not sep or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"--web: expected HOST:PORT or off, got {text!r}")
    return host.strip("[]") or "127.0.0.1", int(port)


def area_box(area: Any, margin: float = 0.25,
             points: tuple[tuple[float, float], ...] = ()) -> tuple[float, float, float, float]:
    """The search area and ``points`` (vehicle starts), grown by ``margin`` of the size."""
    xs = [area.xmin, area.xmax, *(p[0] for p in points)]
    ys = [area.ymin, area.ymax, *(p[1] for p in points)]
    dx, dy = (max(xs) - min(xs)) * margin, (max(ys) - min(ys)) * margin
    return (min(xs) - dx, min(ys) - dy, max(xs) + dx, max(ys) + dy)


class WebHook:
    """A started :class:`basestation.web.server.WebServer` and what it shows."""

    def __init__(self, server: Any, mission: Any | None = None,
                 url: str = "(starting)") -> None:
        self.server, self.url = server, url  # server None: still starting (start())
        self._starter: threading.Thread | None = None
        self.picture = Picture()
        self.seq = 0
        self.next_publish = 0.0
        self._next_error = 0.0
        self.area = self.grid = None
        if mission is not None:
            a = mission.area
            self.area = {"xmin": a.xmin, "ymin": a.ymin, "xmax": a.xmax, "ymax": a.ymax}
            starts = tuple(tuple(v.start) for v in mission.vehicles)
            self.grid = latlon_grid(mission.frame, area_box(a, points=starts))

    @classmethod
    def start(cls, where: str | None, mission: Any | None, *, controls: bool,
              name: str = "pfleet base", default: str = DEFAULT_WEB, fallback: bool = False,
              url_file: str | Path | None = None) -> WebHook | None:
        """Parse ``--web``, start the server, log where it is; None for ``off``.

        An address given explicitly must bind: this waits for it (OSError otherwise;
        with ``fallback``, a free port instead). ``url_file``: the URL is written there
        once served.
        ``where`` None means ``default``, started in the background after
        :data:`BACKGROUND_DELAY_S` (importing aiohttp takes ~0.5 s of the interpreter,
        which must not delay the base station's session and first commands), on a free
        port if that one is taken (a second base station or viewer on the host).
        """
        hp = parse_web(where if where is not None else default)
        if hp is None:
            return None
        hook = cls(None, mission)
        token = secrets.token_urlsafe(16) if controls else ""
        if where is not None:
            hook._serve(hp, token, controls, name, fallback, url_file)
        else:
            hook._starter = threading.Thread(target=hook._serve, name="pfleet-web-start",
                                             args=(hp, token, controls, name, True, url_file,
                                                   BACKGROUND_DELAY_S), daemon=True)
            hook._starter.start()
        return hook

    def _serve(self, hp: tuple[str, int], token: str, controls: bool, name: str,
               fallback: bool, url_file: str | Path | None = None, delay: float = 0.0) -> None:
        time.sleep(delay)
        from basestation.web.server import WebServer

        server = WebServer(hp[0], hp[1], controls=controls, token=token)
        try:
            url = server.start()
        except OSError as e:
            if not fallback:
                raise
            log.warning("%s: %s; serving on a free port instead", name, e)
            server = WebServer(hp[0], 0, controls=controls, token=token)
            try:
                url = server.start()
            except OSError as e2:
                log.error("%s: no web view: %s", name, e2)
                return
        msg = f"{name}: web view at {url}"
        if controls:
            msg += (f" (controls from this host; from another host open {url}?token={token})"
                    if hp[0] not in ("127.0.0.1", "localhost", "::1") else
                    " (controls from this host)")
        else:
            msg += " (read-only)"
        log.warning("%s", msg)  # WARNING: shown even at the quiet log level of a tty view
        if url_file is not None:
            try:
                write_url_file(url_file, url)
            except OSError as e:  # a full disk costs the script its URL, not the page
                log.error("%s: cannot write %s: %s", name, url_file, e)
        self.url = url
        self.server = server  # last: the loop uses the server once it is set

    def on_message(self, key: str, msg: Any, now: float) -> None:
        """A valid message heard by the loop."""
        self.picture.on_message(key, msg, now)

    def due(self, now: float) -> bool:
        """Whether a snapshot is due (and schedule the next)."""
        if now < self.next_publish:
            return False
        watched = self.server is not None and self.server.viewers > 0
        self.next_publish = now + (PUBLISH_S if watched else IDLE_PUBLISH_S)
        return True

    def publish(self, monitor: Monitor, now: float, frame: Frame) -> None:
        """Hand the server a snapshot (none while it is starting)."""
        if self.server is None:
            return
        self.seq += 1
        self.server.publish(snapshot(monitor, self.picture, now, frame, self.seq))

    # ------------------------------------------------------------ base station
    def tick(self, base: Any, now: float) -> None:
        """Base-station loop turn: apply queued controls, publish when due.

        A fault in the web view is logged (at most every 10 s) and never reaches the
        base station's loop.
        """
        if self.server is None:
            return
        try:
            for req, remote, fut in self.server.pending():
                try:
                    reply = self.apply(base, req, remote, now)
                except Exception as e:  # the page gets an answer whatever happened
                    reply = {"ok": False, "error": f"{type(e).__name__}: {e}"}
                    log.exception("web control %r failed", req)
                fut.set_result(reply)
            if self.due(now):
                self.publish(base.monitor, now, self.frame(base, now))
        except Exception:
            if now >= self._next_error:
                self._next_error = now + 10.0
                log.exception("web view: snapshot failed (the base station goes on)")

    def frame(self, base: Any, now: float) -> Frame:
        """What the base station knows beyond what it heard."""
        m, tr = base.mission, base.tracker
        windows = tr.active_windows(now) + [w for w in base.external.values()
                                            if w[0] <= now < w[1]]
        insecure = bool(base.security and base.security.insecure)
        alerts = alert_lines(base.monitor.health, insecure, base.auth_counters)
        return Frame(m.name, tr.mission_time(now), tuple((v.id, v.role) for v in m.vehicles),
                     self.area, self.grid, {v.id: tr.status(v.id) for v in m.vehicles},
                     tuple(windows), commands(tr.outbox), tuple(base.events), controls=True,
                     alerts=tuple(alerts))

    def apply(self, base: Any, req: Any, remote: str, now: float) -> dict[str, Any]:
        """One control request -> the tracker; the reply the page gets."""
        m, tr = base.mission, base.tracker
        try:
            c = control.parse(req, tuple(v.id for v in m.agents),
                              tuple(v.id for v in m.vehicles))
            if c.action == "dropout":
                ids = tr.inject(c.spec, now, "web")
                what = f"{c.spec['model']} on {','.join(c.spec['links'])} " \
                       f"for {c.spec['duration']:g} s"
            elif c.action == "clear":
                ids = tr.clear(c.spec["links"], now, "web")
                what = f"clear links {','.join(c.spec['links'])}"
            elif c.action == "vehicle":
                ids = [tr.operator(c.vehicle, c.kind, c.params)]
                what = f"{c.vehicle} {c.kind} {c.params or ''}".rstrip()
            else:
                ids = [tr.resume(c.vehicle)]
                what = f"{c.vehicle} resume plan"
        except control.ControlError as e:
            log.warning("web control from %s refused: %s", remote, e)
            return {"ok": False, "error": str(e)}
        base.note(f"web control from {remote}: {what}")
        return {"ok": True, "ids": ids, "what": what}

    def close(self) -> None:
        """Stop the server (after its start, if that is still going on)."""
        if self._starter is not None:
            self._starter.join(timeout=5.0)
        if self.server is not None:
            self.server.close()


def commands(outbox: Any) -> tuple[dict[str, Any], ...]:
    """The newest commands of an :class:`basestation.tracker.Outbox`, for the page."""
    rows = sorted(outbox.entries.values(), key=lambda e: e.last_sent or 0.0, reverse=True)
    out = []
    for e in rows[:COMMANDS_SHOWN]:
        state = ("acked" if e.ok else f"refused: {e.detail}" if e.ok is False
                 else "expired" if e.expired else "pending")
        out.append({"id": e.command_id, "to": e.recipient, "label": e.label,
                    "sends": e.sends, "state": state})
    return tuple(out)

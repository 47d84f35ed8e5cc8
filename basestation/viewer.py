"""`pfleet view`: the live web page, read-only, from any host on the mesh.

Its own Zenoh session (like ``pfleet dropout``): it subscribes to the whole fleet,
folds what it hears into a :class:`basestation.monitor.Monitor` and the web
:class:`basestation.web.picture.Picture`, and serves the same page as the base
station with the controls off (the server refuses every control request). It sends
nothing, records nothing and declares no liveliness token, so any number of viewers
can watch without a second base station. With ``--foxglove HOST:PORT`` it also serves
what it hears live to Foxglove (its WebSocket protocol, the schemas of
``pfleet log export --foxglove``: :mod:`basestation.foxglove_export`). The map's grid
and search area come from ``--mission`` (or ``RUN_DIR/mission.toml`` with
``--run-dir``); without a mission file the page shows what it hears, without the grid.
Like every long-running pfleet process it is a small subclass of the process shell
(:class:`protocol.shell.Process`).
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from contextlib import ExitStack
from pathlib import Path
from typing import Any

from agent.clitools import add_log_level, setup_logging
from basestation.cli_common import (
    MeshOpenError,
    add_security_args,
    add_zenoh_args,
    fleet_info,
    fleet_security,
    open_fleet_mesh,
    use_fleet_info,
    zenoh_spec,
)
from basestation.mission import MissionError, load
from basestation.monitor import Monitor
from basestation.security_view import alert_lines
from basestation.web.hook import WebHook, add_web_args
from basestation.web.picture import Frame
from protocol import CommandAck, Keys, LinkCommand
from protocol.inbox import Inbox
from protocol.shell import Process, stop_on_signals

#: default address: next to a base station's 8765 on the same host
DEFAULT_VIEW_WEB = "127.0.0.1:8766"


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="pfleet view",
        description="Serve the live web view read-only from this host: joins the fleet's "
                    "Zenoh mesh, listens, never commands. Open the printed address.")
    p.add_argument("--mission", default=None, metavar="FILE.toml",
                   help="mission file (map grid, search area, vehicle list)")
    p.add_argument("--run-dir", default=None, metavar="DIR",
                   help="a loopback run: DIR/mission.toml and the endpoints of DIR/fleet.json")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds (default: until Ctrl-C / SIGTERM)")
    add_web_args(p, DEFAULT_VIEW_WEB)
    p.add_argument("--foxglove", default=None, metavar="HOST:PORT",
                   help="also serve the fleet live to Foxglove (open connection "
                        "ws://HOST:PORT in Foxglove), e.g. 127.0.0.1:8767")
    add_zenoh_args(p)
    add_security_args(p, default_id="view")
    add_log_level(p)
    return p.parse_args(argv)


class Viewer(Process):
    """``pfleet view``, a small subclass of the process shell: mail in (everything heard),
    one timer (a web snapshot when due), the process timeline for every ``now``."""

    def __init__(self, mission: Any | None, keys: Keys, web: WebHook | None,
                 foxglove: Any | None = None, *, security: Any = None,
                 zenoh: dict[str, Any] | None = None, **shell: Any) -> None:
        super().__init__("view", "observer", inbox=Inbox(),
                         logger=logging.getLogger("pfleet.view"), **shell)
        self.mission, self.keys, self.web, self.foxglove = mission, keys, web, foxglove
        self.security, self.zenoh = security, zenoh
        self.monitor = Monitor(target=mission.target.id if mission else None)
        self.windows: dict[str, tuple[float, float, dict[str, Any], str]] = {}
        self.events: list[str] = []

    def on_open(self, stack: ExitStack) -> None:
        open_fleet_mesh(self, stack, self.security, self.zenoh or {}, self.keys)
        self.mesh.subscribe(self.keys.everything(), self.inbox)
        self.every(0.05, self._publish, "web")

    def on_mail(self, item: Any) -> None:
        self.handle(item, self.clock.time())

    def _publish(self, t_ns: int) -> None:
        now = t_ns / 1e9
        if self.web is not None and self.web.due(now):
            self.web.publish(self.monitor, now, self.frame(now))

    def handle(self, item: Any, now: float) -> None:
        """One inbox item (liveliness events and rejected payloads are ignored)."""
        msg = getattr(item, "message", None)
        if self.foxglove is not None:
            if msg is not None:
                self.foxglove.write("view", item.key, msg, None, item.recv_time_ns)
            elif hasattr(item, "alive"):
                self.foxglove.write("view", "local/liveliness",
                                    None, {"key": item.key, "alive": item.alive},
                                    item.recv_time_ns)
        if msg is None:
            return
        self.monitor.on_message(item.key, msg, now)
        if self.web is not None:
            self.web.on_message(item.key, msg, now)
        if isinstance(msg, LinkCommand) and msg.action == "apply":
            group = msg.command_id.rsplit(".", 1)[0]
            if group not in self.windows:
                dur = msg.spec.get("duration")
                self.windows[group] = (now, now + dur if dur else float("inf"), msg.spec,
                                       group.split(".")[0])
                self.note(f"link command {group}: {msg.spec['model']} on "
                          f"{','.join(msg.spec['links'])}")
        elif isinstance(msg, LinkCommand):
            self.windows = {k: (a, min(b, now), s, src)
                            for k, (a, b, s, src) in self.windows.items()}
        elif isinstance(msg, CommandAck):
            self.note(f"{msg.sender} {'acked' if msg.ok else 'REFUSED'} {msg.command_id}"
                      + (f": {msg.detail}" if not msg.ok else ""))

    def note(self, text: str) -> None:
        stamp = time.strftime("%H:%M:%S", time.localtime(self.clock.time()))
        self.events.append(f"{stamp} {text}")
        del self.events[:-50]

    def frame(self, now: float) -> Frame:
        m = self.mission
        active = tuple(w for w in self.windows.values() if w[0] <= now < w[1])
        return Frame(m.name if m else "(heard)", None,
                     tuple((v.id, v.role) for v in m.vehicles) if m else (),
                     self.web.area, self.web.grid, windows=active,
                     events=tuple(self.events), controls=False,
                     alerts=tuple(alert_lines(self.monitor.health, False, {})))


def run(args: argparse.Namespace) -> int:
    """Serve until stopped; returns the exit code."""
    setup_logging(args.log_level)
    mission = None
    path = args.mission or (str(Path(args.run_dir) / "mission.toml") if args.run_dir else None)
    if path is not None:
        try:
            mission = load(path)
        except MissionError as e:
            print(f"pfleet view: {e}", file=sys.stderr)
            return 2
    info = fleet_info(args.run_dir)
    if info.get("endpoints") and not args.connect:
        args.no_listen = not args.listen
    use_fleet_info(args, info)
    keys = Keys(args.prefix or info.get("prefix") or (mission.prefix if mission else "pfleet"))
    # an observer identity (it may listen, never put): the fleet's ACL lets it in
    security = fleet_security(args, args.id, keys.prefix, None, "pfleet view")
    if security is None:
        return 2
    stop = stop_on_signals()
    try:
        web = WebHook.start(args.web, mission, controls=False, name="pfleet view",
                            default=args.web_default)
    except (OSError, ValueError) as e:
        print(f"pfleet view: {e}", file=sys.stderr)
        return 2
    fox = None
    if args.foxglove is not None:
        from basestation.foxglove_export import start_live
        from basestation.web.hook import parse_web

        try:
            hp = parse_web(args.foxglove)
            if hp is not None:
                fox = start_live(hp[0], hp[1], mission)
                logging.getLogger("pfleet.view").warning(
                    "pfleet view: Foxglove live at ws://%s:%d", hp[0], hp[1])
        except Exception as e:  # the SDK's own error types (port in use, bad host)
            print(f"pfleet view: --foxglove: {e}", file=sys.stderr)
            if web is not None:
                web.close()
            return 2
    if web is None and fox is None:
        print("pfleet view: --web off and no --foxglove leaves nothing to show",
              file=sys.stderr)
        return 2
    try:
        Viewer(mission, keys, web, fox, security=security, zenoh=zenoh_spec(args),
               stop=stop, duration=args.duration).run()
    except MeshOpenError as e:
        print(f"pfleet view: {e}", file=sys.stderr)
        return 2
    finally:
        if web is not None:
            web.close()
        if fox is not None:
            fox.server.stop()
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``pfleet view``."""
    return run(parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())

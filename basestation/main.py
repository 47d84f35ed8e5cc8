"""`pfleet base --mission FILE.toml`: mission control, link-loss injection, live view, recording.

The imperative shell around the pure parts: :class:`basestation.tracker.CommandTracker`
(what to send, reliably), :class:`basestation.monitor.Monitor` (what the fleet looks
like) and :func:`basestation.view.render` (the screen). One Zenoh session; Zenoh
callbacks only enqueue (protocol.mesh / protocol.inbox); one main loop at ~20 Hz:

1. drain the inbox: record every sample to ``RUN_DIR/base.mcap`` (exact payloads,
   topics = key expressions; liveliness and rejected payloads under ``local/...``),
   update the monitor, feed acks, states and liveliness to the tracker;
2. ``tracker.tick(now)``: publish (and record) the commands due;
3. about once a second, publish its own Health (``P/base/health``: the inbox counters,
   the peer tracker's view of real outages (``protocol/peers.py``: ``peers`` and its
   counters, events under ``local/peer`` and ``local/transport``), and a time stamp
   peers' ``pfleet preflight`` measures its clock offset against) and redraw the view.

SIGINT/SIGTERM stop the loop; the session and the log are closed within 2 s. The
mission clock (plans, dropout schedule ``start``) starts when every listed vehicle has
acknowledged the mission, or ``--start-timeout`` seconds (30) after this process
started; the view names what it waits for, or that it started on the timeout.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import shutil
import signal
import sys
import time
from pathlib import Path
from typing import Any

from agent.clitools import EXIT_INTERRUPTED
from agent.layout import with_agents
from agent.mission import MissionError, load
from basestation.cli_common import (
    add_security_args,
    add_zenoh_args,
    fleet_security,
    stop_event,
    zenoh_spec,
)
from basestation.monitor import Monitor
from basestation.tracker import START_TIMEOUT_S, CommandTracker
from basestation.view import ViewInput, render, tty_frame
from basestation.web.hook import WebHook, add_web_args
from protocol import Health, Keys, LinkCommand, Message
from protocol.peers import PeerWatch
from protocol.topics import BASE_EVENTS, BASE_LIVELINESS, BASE_REJECTED

logger = logging.getLogger("pfleet.base")

LOOP_S = 0.05
VIEW_S = 1.0
HEALTH_S = 1.0
NEVER_HEARD_S = 10.0  # a vehicle unheard this long after the start is logged as silent


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="pfleet base",
        description="Run the base station: send the mission and vehicle commands reliably, "
                    "inject the mission's dropout schedule, show the fleet live and record "
                    "everything heard to RUN_DIR/base.mcap.")
    p.add_argument("--mission", required=True, metavar="FILE.toml", help="mission file")
    p.add_argument("--agents", type=int, default=None, metavar="K",
                   help="run with K agents (first K listed, then the default layout)")
    p.add_argument("--run-dir", default="runs/latest", metavar="DIR",
                   help="where base.mcap and mission.toml go (default runs/latest)")
    p.add_argument("--view", choices=("auto", "tty", "plain", "none"), default="auto",
                   help="live view: tty (redraw in place), plain (print a frame every "
                        "--view-every s), none; auto = tty on a terminal, else none")
    p.add_argument("--no-view", dest="view", action="store_const", const="none",
                   help="same as --view none")
    p.add_argument("--view-every", type=float, default=VIEW_S, metavar="S",
                   help="seconds between view frames (default 1)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds (default: run until Ctrl-C / SIGTERM)")
    p.add_argument("--no-schedule", action="store_true",
                   help="ignore the mission's dropout schedule")
    p.add_argument("--start-timeout", type=float, default=START_TIMEOUT_S, metavar="S",
                   help="start the mission clock after S seconds even if some vehicle has "
                        "not acknowledged the mission (default %(default)g)")
    p.add_argument("--check", action="store_true",
                   help="validate the mission (filters through the estimator factory) and "
                        "exit: 0 valid, 2 invalid (the message names the bad key)")
    p.add_argument("--log-level", default=None, type=str.upper,
                   choices=("DEBUG", "INFO", "WARNING", "ERROR"),
                   help="events logged to stderr (journald): DEBUG, INFO, WARNING "
                        "(default INFO; WARNING while a tty view owns the terminal)")
    add_web_args(p)
    add_zenoh_args(p)
    add_security_args(p)
    return p.parse_args(argv)


class _Publishers:
    """Declared command publishers by key (commands: reliable, blocking, high priority)."""

    def __init__(self, mesh: Any) -> None:
        self.mesh = mesh
        self.pubs: dict[str, Any] = {}

    def put(self, key: str, msg: Message) -> bytes:
        pub = self.pubs.get(key)
        if pub is None:
            pub = self.pubs[key] = self.mesh.publisher(key, command=True)
        return pub.put(msg)


class BaseStation:
    """The loop state of one base-station run (the shell; logic lives in the pure parts)."""

    def __init__(self, mission: Any, mesh: Any, log: Any, keys: Keys, inbox: Any,
                 t0: float, view: str, view_every: float, security: Any = None,
                 start_timeout_s: float = START_TIMEOUT_S) -> None:
        self.mission = mission
        self.security = security
        self.auth_counters: dict[str, int] = {}
        self.mesh, self.log, self.keys, self.inbox = mesh, log, keys, inbox
        self.tracker = CommandTracker(mission, t0, run_tag=f"b{int(t0) % 100000}",
                                      start_timeout_s=start_timeout_s)
        self.monitor = Monitor(target=mission.target.id)
        self.pubs = _Publishers(mesh)
        self.view, self.view_every = view, view_every
        self.next_view = t0 + 1.0
        self.next_health = t0
        self.health_pub: Any = None
        self.external: dict[str, tuple[float, float, dict[str, Any], str]] = {}
        self.clock_logged = False
        self.events: list[str] = []
        self.peers = PeerWatch("base", keys, lambda name, data, t_ns: self.log.write(
            f"local/{name}", data, log_time_ns=t_ns))  # real outages: protocol/peers.py
        self.silent: set[str] = set()
        #: ids a key may name: the mission's vehicles, the base station, "all" (anything
        #: else is refused before it can grow a table, the log's channel list included)
        self.roster = frozenset(v.id for v in mission.vehicles) | {"base", "all"}
        self.refused = 0
        self.web: WebHook | None = None

    def note(self, text: str, level: int = logging.INFO) -> None:
        """An event: logged (stderr / journald) and kept for the views."""
        logger.log(level, "%s", text)
        self.events.append(f"{time.strftime('%H:%M:%S')} {text}")
        del self.events[:-50]

    def handle(self, item: Any, now: float) -> None:
        """One inbox item: record it and fold it into the picture."""
        from protocol.inbox import LivelinessEvent, TransportChange

        self.peers.on_item(item, int(now * 1e9))
        if isinstance(item, TransportChange):
            return
        if isinstance(item, LivelinessEvent):
            self.log.write(BASE_LIVELINESS, {"key": item.key, "alive": item.alive},
                           log_time_ns=item.recv_time_ns)
            info = item.info
            if info is not None and info.kind == "alive":
                self.monitor.on_alive(info.owner, item.alive)
                self.tracker.on_alive(info.owner, item.alive, now)
                self.note(f"{info.owner} {'joined' if item.alive else 'LEFT'}",
                          logging.INFO if item.alive else logging.WARNING)
            return
        owner = self.keys.parse(item.key)
        if owner is not None and owner.owner not in self.roster:
            self.refused += 1  # Health: refused.not_in_roster
            return
        if item.message is None:
            self.log.write(BASE_REJECTED, {"key": item.key, "error": item.error or "",
                                              "size": len(item.payload)},
                           log_time_ns=item.recv_time_ns)
            self.monitor.on_reject(item.key, item.error or "")
            logger.debug("rejected payload on %s: %s", item.key, item.error)
            return
        self.log.write(item.key, item.payload, log_time_ns=item.recv_time_ns)
        msg = item.message
        self.monitor.on_message(item.key, msg, now)
        if self.web is not None:
            self.web.on_message(item.key, msg, now)
        info = self.keys.parse(item.key)
        kind = info.kind if info else ""
        if kind == "ack":
            if self._forged_ack(item, msg):
                return
            self.tracker.on_ack(msg, now)
        elif kind == "state":
            self.tracker.on_state_latlon(msg.vehicle, msg.lat, msg.lon)
        elif (kind == "cmd/link" and isinstance(msg, LinkCommand)
              and not self._unverified("link", item, msg)):
            self._external_link(msg, now)

    def _forged_ack(self, item: Any, msg: Any) -> bool:
        """Count and drop an ack that is not signed by the vehicle it names; True if so."""
        return self._unverified("ack", item, msg)

    def _unverified(self, what: str, item: Any, msg: Any) -> bool:
        """Count (``auth.bad_<what>.<reason>``) and drop an ack not signed by the vehicle it
        names, or a heard link command a vehicle would refuse; True if so."""
        if self.security is None:
            return False
        check = self.security.check_ack if what == "ack" else self.security.check_command
        reason = check(item.payload, msg)
        if reason is None:
            return False
        k = f"auth.bad_{what}.{reason}"
        self.auth_counters[k] = self.auth_counters.get(k, 0) + 1
        if self.auth_counters[k] in (1, 10, 100, 1000):
            who = msg.sender if what == "ack" else msg.command_id
            self.events.append(f"{time.strftime('%H:%M:%S')} {what} {who} thrown away: "
                               f"{reason}")
        return True

    def _external_link(self, msg: LinkCommand, now: float) -> None:
        """A link command from another tool (``pfleet dropout``): show its window."""
        group = msg.command_id.rsplit(".", 1)[0]
        if group in self.external:
            return
        dur = msg.spec.get("duration")
        end = now + dur if dur is not None else float("inf")
        if msg.action == "clear":
            for k, w in list(self.external.items()):
                self.external[k] = (w[0], min(w[1], now), w[2], w[3])
            return
        self.external[group] = (now, end, msg.spec, group.split(".")[0])
        self.note(f"link command {group} heard: {msg.spec['model']} on "
                  f"{','.join(msg.spec['links'])}" + (f" for {dur:g} s" if dur else ""))

    def tick(self, now: float) -> None:
        """Publish what is due; redraw the view when it is time."""
        for key, msg in self.tracker.tick(now):
            with contextlib.suppress(Exception):  # a failed put is retried by the tracker
                if self.security is not None:
                    msg = self.security.sign_command(msg, now)
                data = self.pubs.put(key, msg)
                self.log.write(key, data)
        if self.tracker.started is not None and not self.clock_logged:
            self.clock_logged = True
            self.log.write(BASE_EVENTS, {"event": "clock", "time": self.tracker.started,
                                          "reason": self.tracker.start_reason})
        for e in self.tracker.outbox.log:
            self.note(e, logging.WARNING if " refused " in e else logging.INFO)
        self.tracker.outbox.log.clear()
        self.watch_silence(now)
        if self.web is not None:
            self.web.tick(self, now)
        if now >= self.next_health:
            self.next_health = now + HEALTH_S
            self.publish_health(now)
        if self.view != "none" and now >= self.next_view:
            self.next_view = now + self.view_every
            self.draw(now)

    def watch_silence(self, now: float) -> None:
        """Log a vehicle going silent, being heard again, or never heard after 10 s."""
        for v in self.mission.vehicles:
            if v.id not in self.monitor.states:
                if now - self.tracker.t0 >= NEVER_HEARD_S and v.id not in self.silent:
                    self.silent.add(v.id)
                    self.note(f"{v.id} SILENT: not heard since the start "
                              f"({NEVER_HEARD_S:g} s)", logging.WARNING)
                continue
            silent = self.monitor.silent(v.id, now)
            if silent and v.id not in self.silent:
                self.silent.add(v.id)
                self.note(f"{v.id} SILENT: no state for {now - self.monitor.states[v.id][0]:.1f} s",
                          logging.WARNING)
            elif not silent and v.id in self.silent:
                self.silent.discard(v.id)
                self.note(f"{v.id} heard again")

    def publish_health(self, now: float) -> None:
        """The base station's Health: what it has heard, counted by the inbox."""
        if self.health_pub is None:
            self.health_pub = self.mesh.publisher(self.keys.health("base"))
        counters, peers = self.peers.health(int(now * 1e9))
        insecure = bool(self.security and self.security.insecure)
        msg = Health(process="base", role="base", time=now,
                     counters={**self.inbox.counters(), **counters, **self.auth_counters,
                               "refused.not_in_roster": self.refused},
                     peers=peers, insecure=insecure)
        with contextlib.suppress(Exception):  # telemetry: the next one follows in 1 s
            self.log.write(self.keys.health("base"), self.health_pub.put(msg))

    def frame(self, now: float) -> str:
        """The current live-view frame."""
        windows = self.tracker.active_windows(now)
        windows += [w for w in self.external.values() if w[0] <= now < w[1]]
        m = self.mission
        return render(ViewInput(
            self.monitor, now, m.name, self.tracker.mission_time(now),
            tuple((v.id, v.role) for v in m.vehicles),
            {v.id: self.tracker.status(v.id) for v in m.vehicles}, tuple(windows),
            tuple(self.events), mission_version=self.tracker.version,
            clock_note=self.tracker.clock_note(now),
            insecure=bool(self.security and self.security.insecure),
            security_counters=dict(self.auth_counters)))

    def draw(self, now: float) -> None:
        text = self.frame(now) + (f"web view: {self.web.url}\n" if self.web else "")
        if self.view == "tty":
            sys.stdout.write(tty_frame(text))
        else:
            sys.stdout.write(text + "=" * 40 + "\n")
        sys.stdout.flush()


def run(args: argparse.Namespace) -> int:
    """Run until stopped; returns the exit code (0, 2 bad input, 130 Ctrl-C)."""
    from protocol.inbox import Inbox
    from protocol.log import LogWriter
    from protocol.mesh import Mesh, MeshConfigError

    try:
        mission = load(args.mission)
        if args.agents is not None:
            mission = with_agents(mission, args.agents)
    except MissionError as e:
        print(f"pfleet base: {e}", file=sys.stderr)
        return 2
    if args.check:
        print(f"{args.mission}: ok (mission {mission.name}: {len(mission.agents)} agent(s), "
              f"filters {', '.join(f.name for f in mission.agent.filters)})")
        return 0
    if args.no_schedule:
        import dataclasses

        mission = dataclasses.replace(mission, dropouts=())
    prefix = args.prefix or mission.prefix
    view = args.view
    if view == "auto":
        view = "tty" if sys.stdout.isatty() else "none"
    setup_logging(args.log_level, view)
    run_dir = Path(args.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    with contextlib.suppress(shutil.SameFileError):
        shutil.copyfile(args.mission, run_dir / "mission.toml")
    stop = stop_event()
    keys = Keys(prefix)
    try:  # before the mission clock starts: serving the page costs the mission no time
        web = WebHook.start(args.web, mission, controls=True, default=args.web_default)
    except (OSError, ValueError) as e:
        print(f"pfleet base: {e}", file=sys.stderr)
        return 2
    t0 = time.time()
    deadline = t0 + args.duration if args.duration is not None else None
    meta = {"process": "base", "role": "base", "mission": mission.name, "t0": repr(t0),
            "prefix": prefix, "agents": ",".join(v.id for v in mission.agents)}
    security = fleet_security(args, "base", prefix, Path(args.run_dir), "pfleet base")
    if security is None:
        return 2
    try:
        mesh_cm = Mesh(security.zenoh_config(zenoh_spec(args)), keys)
    except (MeshConfigError, Exception) as e:  # zenoh raises its own error types
        print(f"pfleet base: cannot open the Zenoh session: {e}", file=sys.stderr)
        if web is not None:
            web.close()
        return 2
    # under pfleet loopback a restarted base station continues its log (protocol.shell)
    append = os.environ.get("PFLEET_LOG_APPEND") == "1"
    with mesh_cm as mesh, LogWriter(run_dir / "base.mcap", metadata=meta, append=append) as log:
        inbox = Inbox(keep_rejected=True)
        mesh.declare_token(keys.liveliness("base", "base"))
        mesh.subscribe(keys.everything(), inbox)
        mesh.watch_liveliness(keys.liveliness(), inbox)
        mesh.watch_transports(inbox)
        base = BaseStation(mission, mesh, log, keys, inbox, t0, view, args.view_every,
                           security, args.start_timeout)
        base.web = web
        base.note(f"mission {mission.name} started: {len(mission.vehicles)} vehicles, "
                  f"{len(mission.dropouts)} scheduled link-loss windows, recording to "
                  f"{run_dir / 'base.mcap'}")
        log.write(BASE_EVENTS, {"event": "start", "t0": t0, "mission": mission.name,
                                 "dropouts": [list(map(str, (d.start, d.duration)))
                                              for d in mission.dropouts]})
        while not stop.is_set():
            now = time.time()
            if deadline is not None and now >= deadline:
                break
            for item in inbox.drain(2000):
                base.handle(item, time.time())
            base.tick(time.time())
            inbox.wait(LOOP_S)
        log.write(BASE_EVENTS, {"event": "stop", "time": time.time()})
        if base.web is not None:
            base.web.close()
        if view != "none":
            base.draw(time.time())
        base.note("stopped")
    return EXIT_INTERRUPTED if getattr(stop, "signum", None) == signal.SIGINT else 0


def setup_logging(level: str | None, view: str) -> None:
    """Events to stderr (journald under systemd); quieter while a tty view repaints."""
    quiet = view == "tty" and sys.stderr.isatty()
    name = (level or ("WARNING" if quiet else "INFO")).upper()
    logging.basicConfig(stream=sys.stderr, level=getattr(logging, name, logging.INFO),
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``pfleet base``."""
    return run(parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())

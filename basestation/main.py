"""`pfleet base --mission FILE.toml`: mission control, link-loss injection, live view, recording.

A small subclass of the process shell (:class:`protocol.shell.Process`: the loop,
monotonic timers, publish-and-record, counters, Health, the run log that survives a
full disk, clean shutdown) around the pure parts: :class:`basestation.tracker.
CommandTracker` (what to send, reliably), :class:`basestation.monitor.Monitor` (what
the fleet looks like) and :func:`basestation.view.render` (the screen). One Zenoh
session; Zenoh callbacks only enqueue (protocol.mesh / protocol.inbox). What it does:

* **mail** (:meth:`BaseStation.handle`): record every sample to ``RUN_DIR/base.mcap``
  (exact payloads, topics = key expressions; liveliness and rejected payloads under
  ``local/...``), update the monitor, feed acks, states and liveliness to the tracker;
* **tick** every :data:`LOOP_S`: ``tracker.tick(now)``: sign, publish and record the
  commands due; the silence watch; the web view;
* **health** every :data:`HEALTH_S` (``P/base/health``): the shell's counters (inbox,
  log, clock), the peer tracker's view of real outages (``protocol/peers.py``: ``peers``
  and its counters, events under ``local/peer`` and ``local/transport``), why it is
  degraded (``status``: log, clock) and a time stamp peers' ``pfleet preflight``
  measures its clock offset against; **view** every ``--view-every`` s.

Time: timers run on the monotonic clock; ``now`` (commands, the mission clock, Health,
records) is the process timeline of :class:`protocol.clock.Clock`, so a step of the
system clock neither stops the re-sends nor moves the mission clock (tested through
``PFLEET_CLOCK_CONTROL``). SIGINT/SIGTERM stop the loop; the session and the log are
closed within 2 s. The mission clock (plans, dropout schedule ``start``) starts when
every listed vehicle has acknowledged the mission, or ``--start-timeout`` seconds (30)
after this process started; the view names what it waits for, or that it started on
the timeout. A run directory that cannot be written is not an error: the base station
runs without a log and says so (stderr, Health ``status.log``, its view).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import shutil
import signal
import sys
import time
from contextlib import ExitStack
from pathlib import Path
from typing import Any

from agent.clitools import EXIT_INTERRUPTED
from agent.layout import with_agents
from agent.mission import MissionError, load
from basestation.cli_common import (
    MeshOpenError,
    add_security_args,
    add_zenoh_args,
    fleet_security,
    open_fleet_mesh,
    zenoh_spec,
)
from basestation.monitor import Monitor
from basestation.tracker import START_TIMEOUT_S, CommandTracker
from basestation.view import ViewInput, render, tty_frame
from basestation.web.hook import WebHook, add_web_args, add_web_script_args
from protocol import Health, Keys, LinkCommand
from protocol.disk import add_disk_args, check_disk_args, log_policy, prune_from_args
from protocol.inbox import Inbox, LivelinessEvent, TransportChange
from protocol.peers import PeerWatch
from protocol.shell import EXIT_CONFIG, Process, stop_on_signals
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
    add_web_script_args(p)
    add_zenoh_args(p)
    add_security_args(p)
    add_disk_args(p)
    args = p.parse_args(argv)
    check_disk_args(p, args)
    return args


class BaseStation(Process):
    """One base-station run: mail, tick, health and view of the shell (the logic lives in
    the pure parts). ``now`` arguments are seconds of the process timeline."""

    #: Health keeps the inbox's own counter names (``received.*``, ``rejected.*``)
    inbox_prefix = ""

    def __init__(self, mission: Any, keys: Keys, inbox: Inbox | None = None,
                 t0: float | None = None, view: str = "none", view_every: float = VIEW_S,
                 security: Any = None, start_timeout_s: float = START_TIMEOUT_S, *,
                 log: Any = None, zenoh: dict[str, Any] | None = None, run_dir: Path | None = None,
                 web: WebHook | None = None, log_policy: dict[str, Any] | None = None,
                 **shell: Any) -> None:
        super().__init__("base", "base", inbox=inbox, logger=logger, **shell)
        self.mission, self.keys, self.security = mission, keys, security
        self.log = log  # opened by on_open for a real run (tests hand one in)
        self.zenoh, self.run_dir, self.web = zenoh, run_dir, web
        self.log_policy = dict(log_policy or {})
        t0 = self.clock.time() if t0 is None else t0
        self.tracker = CommandTracker(mission, t0, run_tag=f"b{int(t0) % 100000}",
                                      start_timeout_s=start_timeout_s)
        self.monitor = Monitor(target=mission.target.id)
        self.view, self.view_every = view, view_every
        self.external: dict[str, tuple[float, float, dict[str, Any], str]] = {}
        self.clock_logged = False
        self.events: list[str] = []
        self.peers = PeerWatch("base", keys, lambda name, data, t_ns: self.record(
            f"local/{name}", data, t_ns))  # real outages: protocol/peers.py
        self.silent: set[str] = set()
        #: ids a key may name: the mission's vehicles, the base station, "all" (anything
        #: else is refused before it can grow a table, the log's channel list included)
        self.roster = frozenset(v.id for v in mission.vehicles) | {"base", "all"}

    @property
    def auth_counters(self) -> dict[str, int]:
        """``auth.bad_<what>.<reason>``: acks and heard link commands thrown away."""
        return {k: v for k, v in self.counters.snapshot().items() if k.startswith("auth.")}

    def note(self, text: str, level: int = logging.INFO) -> None:
        """An event: logged (stderr / journald) and kept for the views."""
        logger.log(level, "%s", text)
        self._event(text)

    def _event(self, text: str) -> None:
        stamp = time.strftime("%H:%M:%S", time.localtime(self.clock.time()))
        self.events.append(f"{stamp} {text}")
        del self.events[:-50]

    # ------------------------------------------------------------------ mail
    def on_mail(self, item: Any) -> None:
        self.handle(item, self.clock.time())

    def handle(self, item: Any, now: float) -> None:
        """One inbox item: record it and fold it into the picture."""
        self.peers.on_item(item, int(now * 1e9))
        if isinstance(item, TransportChange):
            return
        if isinstance(item, LivelinessEvent):
            self.record(BASE_LIVELINESS, {"key": item.key, "alive": item.alive},
                        item.recv_time_ns)
            info = item.info
            if info is not None and info.kind == "alive":
                self.monitor.on_alive(info.owner, item.alive)
                self.tracker.on_alive(info.owner, item.alive, now)
                self.note(f"{info.owner} {'joined' if item.alive else 'LEFT'}",
                          logging.INFO if item.alive else logging.WARNING)
            return
        owner = self.keys.parse(item.key)
        if owner is not None and owner.owner not in self.roster:
            self.counters.inc("refused.not_in_roster")
            return
        if item.message is None:
            self.record(BASE_REJECTED, {"key": item.key, "error": item.error or "",
                                        "size": len(item.payload)}, item.recv_time_ns)
            self.monitor.on_reject(item.key, item.error or "")
            logger.debug("rejected payload on %s: %s", item.key, item.error)
            return
        self.record(item.key, item.payload, item.recv_time_ns)
        msg = item.message
        self.monitor.on_message(item.key, msg, now)
        if self.web is not None:
            self.web.on_message(item.key, msg, now)
        kind = owner.kind if owner else ""
        if kind == "ack":
            if self._unverified("ack", item, msg):
                return
            self.tracker.on_ack(msg, now)
        elif kind == "state":
            self.tracker.on_state_latlon(msg.vehicle, msg.lat, msg.lon)
            self.tracker.on_autopilot_reboots(msg.vehicle, msg.autopilot_reboots, now)
        elif (kind == "cmd/link" and isinstance(msg, LinkCommand)
              and not self._unverified("link", item, msg)):
            self._external_link(msg, now)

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
        self.counters.inc(k)
        if self.counters.get(k) in (1, 10, 100, 1000):
            who = msg.sender if what == "ack" else msg.command_id
            self._event(f"{what} {who} thrown away: {reason}")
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

    # ------------------------------------------------------------------ timers
    def tick(self, now: float) -> None:
        """Publish (signed) and record what is due; events; silences; the web view."""
        t_ns = int(now * 1e9)
        for key, msg in self.tracker.tick(now):  # a failed put is retried by the tracker
            if self.security is not None:
                msg = self.security.sign_command(msg, now)
            self.publish(key, msg, t_ns, command=True, record_failed=False)
        if self.tracker.started is not None and not self.clock_logged:
            self.clock_logged = True
            self.record(BASE_EVENTS, {"event": "clock", "time": self.tracker.started,
                                      "reason": self.tracker.start_reason}, t_ns)
        for e in self.tracker.outbox.log:
            self.note(e, logging.WARNING if " refused " in e else logging.INFO)
        self.tracker.outbox.log.clear()
        self.watch_silence(now)
        if self.web is not None:
            self.web.tick(self, now)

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

    def publish_health(self, t_ns: int) -> None:
        """The base station's Health: the shell's counters, real outages, why degraded; also
        into its own monitor (a session does not hear its own puts), so its views show
        its own log and clock trouble like any process's."""
        peer_counters, peers = self.peers.health(t_ns)
        insecure = bool(self.security and self.security.insecure)
        msg = Health(process="base", role="base", time=t_ns / 1e9,
                     counters={**self.health_counters(), **peer_counters},
                     peers=peers, insecure=insecure, status=self.health_status())
        key = self.keys.health("base")
        self.publish(key, msg, t_ns)
        self.monitor.health["base"] = (t_ns / 1e9, msg)  # its own row in its views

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
            security_counters=self.auth_counters))

    def draw(self, now: float) -> None:
        text = self.frame(now) + (f"web view: {self.web.url}\n" if self.web else "")
        if self.view == "tty":
            sys.stdout.write(tty_frame(text))
        else:
            sys.stdout.write(text + "=" * 40 + "\n")
        sys.stdout.flush()

    # ------------------------------------------------------------------ shell hooks
    def on_open(self, stack: ExitStack) -> None:
        if self.web is not None:
            stack.callback(self.web.close)
        open_fleet_mesh(self, stack, self.security, self.zenoh or {}, self.keys)
        assert self.run_dir is not None
        m, t0 = self.mission, self.tracker.t0
        meta = {"process": "base", "role": "base", "mission": m.name, "t0": repr(t0),
                "prefix": self.keys.prefix, "agents": ",".join(v.id for v in m.agents)}
        self.open_log(stack, self.run_dir / "base.mcap", meta, **self.log_policy)
        mesh, keys = self.mesh, self.keys
        mesh.declare_token(keys.liveliness("base", "base"))
        mesh.subscribe(keys.everything(), self.inbox)
        mesh.watch_liveliness(keys.liveliness(), self.inbox)
        mesh.watch_transports(self.inbox)
        where = self.log.path if self.log is not None else f"NOTHING ({self.log_status})"
        self.note(f"mission {m.name} started: {len(m.vehicles)} vehicles, "
                  f"{len(m.dropouts)} scheduled link-loss windows, recording to {where}")
        self.record(BASE_EVENTS, {"event": "start", "t0": t0, "mission": m.name,
                                  "dropouts": [list(map(str, (d.start, d.duration)))
                                               for d in m.dropouts]})
        self.every(LOOP_S, lambda t_ns: self.tick(t_ns / 1e9), "tick")
        self.every(HEALTH_S, self.publish_health, "health")
        if self.view != "none":
            self.every(self.view_every, lambda t_ns: self.draw(t_ns / 1e9), "view",
                       first_s=1.0)

    def on_stopping(self) -> None:
        self.record(BASE_EVENTS, {"event": "stop", "time": self.clock.time()})
        if self.view != "none":
            self.draw(self.clock.time())
        self.note("stopped")


def run(args: argparse.Namespace) -> int:
    """Run until stopped; returns the exit code (0, 2 bad input, 130 Ctrl-C)."""
    try:
        mission = load(args.mission)
        if args.agents is not None:
            mission = with_agents(mission, args.agents)
    except MissionError as e:
        hint = ""
        if args.mission.strip().isdigit() and not Path(args.mission).exists():
            hint = (f" (--mission takes a mission file; the paper's mission {args.mission} "
                    f"ships as sim/missions/mission{args.mission}.toml, and pfleet loopback "
                    "and generate take its number)")
        print(f"pfleet base: {e}{hint}", file=sys.stderr)
        return EXIT_CONFIG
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
    try:  # a full or unwritable disk is not an error: the log says so (protocol.shell)
        run_dir.mkdir(parents=True, exist_ok=True)
        with contextlib.suppress(shutil.SameFileError):
            shutil.copyfile(args.mission, run_dir / "mission.toml")
        prune_from_args(run_dir, args)
    except OSError as e:
        logger.error("pfleet base: cannot write %s: %s", run_dir, e)
    got: list[int] = []
    stop = stop_on_signals(got)
    security = fleet_security(args, "base", prefix, run_dir, "pfleet base")
    if security is None:  # before the web view: a base station that cannot start serves none
        return EXIT_CONFIG
    try:  # before the mission clock starts: serving the page costs the mission no time
        web = WebHook.start(args.web, mission, controls=True, default=args.web_default,
                            fallback=args.web_fallback, url_file=args.web_url_file)
    except (OSError, ValueError) as e:
        print(f"pfleet base: {e}", file=sys.stderr)
        return EXIT_CONFIG
    base = BaseStation(mission, Keys(prefix), Inbox(keep_rejected=True), None, view,
                       args.view_every, security, args.start_timeout, stop=stop,
                       duration=args.duration, zenoh=zenoh_spec(args), run_dir=run_dir,
                       web=web, log_policy=log_policy(args))
    try:
        base.run()
    except MeshOpenError as e:  # the web view is closed on the way out (on_open)
        print(f"pfleet base: {e}", file=sys.stderr)
        return EXIT_CONFIG
    return EXIT_INTERRUPTED if signal.SIGINT in got else 0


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

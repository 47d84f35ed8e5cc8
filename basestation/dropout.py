"""`pfleet dropout`: inject link loss into a running fleet, from any terminal.

Path (docs/basestation.md): **straight to the agents**, not through the base station.
The command opens its own Zenoh session, finds the agents (liveliness tokens
``P/*/alive/agent``, or ``--agents``), publishes one :class:`protocol.LinkCommand` per
receiving agent on ``P/<agent>/cmd/link`` and re-sends it (with the *remaining*
duration) until that agent acknowledges (``P/<agent>/ack``) or ``--timeout`` passes.
So it works with no base station running (the fleet must not depend on one); when a
base station runs, it hears the commands and the acks, records them in its
``base.mcap`` and shows the window in its live view. The agents record them too.
With ``--run-dir`` this tool also writes ``RUN_DIR/dropout-<unix time>.mcap``, and a
loopback run's ``RUN_DIR/fleet.json`` supplies the endpoints to connect to.

A small subclass of the process shell (:class:`protocol.shell.Process`): mail in (acks),
one timer (what is due, signed and recorded), monotonic scheduling, the process
timeline for time stamps and the remaining duration, clean shutdown (Ctrl-C still
reports who acknowledged and closes the log).

Exit status: 0 when every receiver acknowledged, 1 when some did not (they are
named), 2 on bad arguments (a Zenoh session that cannot be opened included), 130
after Ctrl-C.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
from contextlib import ExitStack
from pathlib import Path
from typing import Any

from agent.clitools import EXIT_INTERRUPTED, add_log_level, deprecated_alias, setup_logging
from agent.mission import MissionError, parse_links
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
from basestation.tracker import Entry, Outbox, receivers
from protocol import CommandAck, Keys, LinkCommand, MessageError, validate_link_spec
from protocol.inbox import Inbox
from protocol.shell import Process, stop_on_signals

log = logging.getLogger("pfleet.dropout")


def _floats(text: str, n_min: int, n_max: int, what: str) -> list[float]:
    try:
        vals = [float(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what}: expected numbers, got {text!r}") from None
    if not n_min <= len(vals) <= n_max:
        raise argparse.ArgumentTypeError(f"{what}: expected {n_min}-{n_max} numbers")
    return vals


def _links(args: argparse.Namespace) -> tuple[str, ...]:
    """``--links a1>a2,a2>a1`` validated (agent.mission.parse_links)."""
    return parse_links([s.strip() for s in args.links.split(",") if s.strip()], None, "--links")


def build_spec(args: argparse.Namespace) -> dict[str, Any]:
    """The link spec (conventions.md) the options describe (validated)."""
    links = list(_links(args))
    if args.loss is not None:
        model, params = "bernoulli", {"p": args.loss}
    elif args.burst is not None:
        v = _floats(args.burst, 2, 4, "--burst")
        names = ("p_gb", "p_bg", "loss_good", "loss_bad")
        model, params = "gilbert", dict(zip(names, v, strict=False))
    elif args.latency is not None:
        v = _floats(args.latency, 1, 2, "--latency")
        model, params = "latency", dict(zip(("latency_ms", "jitter_ms"), v, strict=False))
    elif args.range is not None:
        model, params = "range", {"range_m": args.range}
    else:
        model, params = "dropout", {}
    spec = {"links": links, "model": model, "params": params, "start": 0.0,
            "duration": args.for_s}
    return validate_link_spec(spec, "dropout")


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="pfleet dropout",
        description="Inject link loss into a running fleet: a LinkCommand straight to each "
                    "receiving agent, re-sent until acknowledged. Default model: full "
                    "dropout (every consensus message ignored, the paper's experiment).")
    p.add_argument("--for", dest="for_s", type=float, metavar="SECONDS",
                   help="how long the loss lasts (required unless --clear)")
    p.add_argument("--links", default="*", metavar="A>B[,C>D]",
                   help="directed links sender>receiver, comma separated (default '*': all)")
    m = p.add_mutually_exclusive_group()
    m.add_argument("--loss", type=float, metavar="P", help="Bernoulli loss with probability P")
    m.add_argument("--burst", metavar="P_GB,P_BG[,LOSS_GOOD,LOSS_BAD]",
                   help="Gilbert-Elliott burst loss (defaults loss_good 0, loss_bad 1)")
    m.add_argument("--latency", metavar="MS[,JITTER_MS]", help="added latency (and jitter)")
    m.add_argument("--range", type=float, metavar="M", help="drop beyond M metres")
    m.add_argument("--clear", action="store_true", help="remove every rule on the links")
    p.add_argument("--ids", dest="ids", default=None, metavar="a1,a2",
                   help="agent ids to address (default: agents found by liveliness)")
    deprecated_alias(p, "--agents", "--ids", "ids")
    add_log_level(p, "WARNING")
    p.add_argument("--timeout", type=float, default=5.0, metavar="S",
                   help="give up waiting for acks after S seconds (default 5)")
    p.add_argument("--run-dir", default=None, metavar="DIR",
                   help="write DIR/dropout-<time>.mcap; read endpoints from DIR/fleet.json")
    add_zenoh_args(p)
    add_security_args(p, default_id="tool")
    args = p.parse_args(argv)
    if getattr(args, "ids", None) and all(x.strip().isdigit() for x in args.ids.split(",")):
        p.error(f"--ids takes agent ids (a1,a2), got {args.ids!r}; --agents is a count of "
                "agents in the other commands")
    if not args.clear and (args.for_s is None or args.for_s <= 0):
        p.error("--for SECONDS (> 0) is required unless --clear")
    return args


class Dropout(Process):
    """One ``pfleet dropout``: the shell's loop sends a :class:`protocol.LinkCommand` to
    each receiving agent, re-sends it (remaining duration, signed) every 0.5 s until that
    agent acknowledges or ``timeout`` s pass, and records what it sent and heard."""

    def __init__(self, spec: dict[str, Any], action: str, keys: Keys, security: Any,
                 zenoh: dict[str, Any], ids: list[str], timeout: float,
                 run_dir: Path | None, **shell: Any) -> None:
        super().__init__("dropout", "tool", inbox=Inbox(), logger=log, **shell)
        self.spec, self.action, self.keys, self.security = spec, action, keys, security
        self.zenoh, self.ids, self.timeout, self.run_dir = zenoh, ids, timeout, run_dir
        self.tag = f"dropout-{self.clock.now_ns() // 10**6 % 10**10}"
        self.outbox = Outbox(resend_s=0.5, retry_s=1.0)
        self.targets: list[str] = []

    def on_open(self, stack: ExitStack) -> None:
        if self.run_dir is not None:
            self.open_log(stack, self.run_dir / f"{self.tag}.mcap",
                          {"process": "dropout", "spec": json.dumps(self.spec)})
        open_fleet_mesh(self, stack, self.security, self.zenoh, self.keys)
        self.mesh.subscribe(self.keys.ack(), self.inbox)
        agents = self.ids or self._agents_alive()
        self.targets = receivers(self.spec["links"], agents)
        now = self.clock.time()
        dur = self.spec["duration"]
        end = now + dur if dur is not None else None
        for a in self.targets:
            cid = f"{self.tag}.{a}"

            def build(now: float, cid: str = cid) -> LinkCommand:
                left = None if end is None else max(end - now, 0.001)
                return LinkCommand(cid, {**self.spec, "duration": left}, self.action)

            self.outbox.put(Entry(a, cid, self.keys.link_command(a), build,
                                  f"{self.action} {self.spec['model']}", expires=end))
        self.duration = self.timeout  # from now on (the discovery above is not counted)
        self.every(0.05, self._send, "send")

    def _agents_alive(self) -> list[str]:
        self.stop.wait(0.5)  # let the session connect before asking who is there
        alive = self.mesh.alive(self.keys.liveliness("*", "agent"), timeout=1.5)
        return sorted({self.keys.parse(k).owner for k in alive})

    def _send(self, t_ns: int) -> None:
        now = t_ns / 1e9
        for key, msg in self.outbox.due(now):
            self.publish(key, self.security.sign_command(msg, now), t_ns, command=True,
                         record_failed=False)

    def on_mail(self, item: Any) -> None:
        msg = getattr(item, "message", None)
        if not isinstance(msg, CommandAck):
            return
        if self.security.check_ack(item.payload, msg) is not None:
            return  # not signed by the vehicle it names: ignored
        self.record(item.key, item.payload, item.recv_time_ns)
        self.outbox.ack(msg, self.clock.time())

    def on_poll(self) -> None:
        if not self.outbox.pending_any():
            self.stop.set()  # every receiver acknowledged (or none to address)

    def report(self) -> int:
        """Print one line per receiver; 0 if every one acknowledged, else 1."""
        spec, bad = self.spec, []
        for a in self.targets:
            e = self.outbox.entries.get((a, f"{self.tag}.{a}"))
            if e is not None and e.ok:
                print(f"{a}: acknowledged {self.action} {spec['model']} on "
                      f"{','.join(spec['links'])}"
                      + (f" for {spec['duration']:g} s" if spec["duration"] else ""))
            else:
                bad.append(a)
                why = f"refused: {e.detail}" if e is not None and e.ok is False else "no ack"
                print(f"{a}: NOT acknowledged ({why})")
        return 1 if bad else 0


def run(args: argparse.Namespace) -> int:
    """Send, wait for acks, report; returns the exit code (130 after Ctrl-C)."""
    setup_logging(args.log_level)
    try:
        spec = build_spec(args) if not args.clear else validate_link_spec(
            {"links": list(_links(args)), "model": "dropout"}, "dropout")
    except (MissionError, MessageError, argparse.ArgumentTypeError) as e:
        print(f"pfleet dropout: {e}", file=sys.stderr)
        return 2
    info = fleet_info(args.run_dir)
    use_fleet_info(args, info)
    keys = Keys(args.prefix or info.get("prefix") or "pfleet")
    security = fleet_security(args, args.id, keys.prefix,
                              Path(args.run_dir) if args.run_dir else None, "pfleet dropout")
    if security is None:
        return 2
    got: list[int] = []
    tool = Dropout(spec, "clear" if args.clear else "apply", keys, security, zenoh_spec(args),
                   [a for a in (args.ids or "").split(",") if a], args.timeout,
                   Path(args.run_dir) if args.run_dir else None, stop=stop_on_signals(got))
    try:
        tool.run()
    except MeshOpenError as e:
        print(f"pfleet dropout: {e}", file=sys.stderr)
        return 2
    if not tool.targets:
        print("pfleet dropout: no receiving agent found (is the fleet running? "
              "try --connect / --run-dir / --ids)", file=sys.stderr)
        return 1
    rc = tool.report()
    return EXIT_INTERRUPTED if signal.SIGINT in got else rc


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``pfleet dropout``."""
    return run(parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())

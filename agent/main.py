"""``pfleet agent --config FILE.toml``: run one agent or target vehicle process.

Thin: parse arguments, load the config, install SIGINT/SIGTERM handlers that set a stop
event, run :class:`agent.node.AgentNode`. The node closes the vehicle link, the Zenoh
session and the log within 2 s of the signal. Exit codes: 0 clean stop (SIGTERM), 130
after Ctrl-C (SIGINT), 2 bad config or bad options (the only status systemd does not
restart, ``RestartPreventExitStatus=2``), 1 runtime failure (restarted). A run directory
that cannot be written is not a config error: the agent runs without a log and says so
(log line, Health ``status["log"]``).
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
from dataclasses import replace
from pathlib import Path

from agent.clitools import EXIT_INTERRUPTED
from agent.config import ConfigError, load_config
from protocol.disk import add_disk_args, check_disk_args, log_policy, prune_from_args
from protocol.shell import EXIT_CONFIG, stop_on_signals


def build_parser() -> argparse.ArgumentParser:
    """The argparse parser of ``pfleet agent``."""
    ap = argparse.ArgumentParser(
        prog="pfleet agent",
        description="Run a vehicle process on the Zenoh mesh: an agent (DoA sensor + "
        "consensus filters, gossip, lossy-link emulation, health, recording) or the "
        "target (publishes its state as ground truth, executes commands). "
        "Config reference: docs/agent.md.",
    )
    ap.add_argument("--config", required=True, metavar="FILE.toml", help="agent config file")
    ap.add_argument("--run-dir", default=None, help="override the config's run_dir")
    ap.add_argument("--check", action="store_true", help="validate the config and exit")
    ap.add_argument("--insecure", action="store_true",
                    help="bench mode: plain TCP, unsigned commands accepted (logs a warning, "
                         "flagged in Health; same as [security] insecure = true)")
    ap.add_argument("--log-level", default="INFO",
                    choices=["DEBUG", "INFO", "WARNING", "ERROR"], help="console log level")
    add_disk_args(ap)
    return ap


def main(argv: list[str] | None = None) -> int:
    """Entry point (``pfleet agent``)."""
    ap = build_parser()
    args = ap.parse_args(argv)
    check_disk_args(ap, args)
    logging.basicConfig(level=args.log_level,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        cfg = load_config(args.config)
    except ConfigError as e:
        print(f"pfleet agent: {args.config}: {e}", file=sys.stderr)
        return EXIT_CONFIG
    for note in cfg.deprecations:
        print(f"pfleet agent: {args.config}: warning: {note}", file=sys.stderr)
    if args.run_dir is not None:
        cfg = replace(cfg, run_dir=Path(args.run_dir))
    if args.insecure:
        cfg = replace(cfg, security=replace(cfg.security, insecure=True))
    if args.check:
        from agent.preflight import cached_mission_text

        print(f"{args.config}: ok ({cfg.vehicle.role} {cfg.vehicle.id}, "
              f"{cached_mission_text(cfg)})")
        return 0
    from agent.node import AgentNode  # zenoh/pymavlink only when running

    got: list[int] = []
    stop = stop_on_signals(got)
    from protocol.fleet_security import SecurityError

    try:
        prune_from_args(cfg.run_dir, args)
        rc = AgentNode(cfg, stop, log_policy(args)).run()
        return EXIT_INTERRUPTED if rc == 0 and signal.SIGINT in got else rc
    except SecurityError as e:
        print(f"pfleet agent: {e}", file=sys.stderr)
        return EXIT_CONFIG
    except Exception as e:
        logging.getLogger("pfleet.agent").exception("agent failed: %s", e)
        return 1


if __name__ == "__main__":
    sys.exit(main())

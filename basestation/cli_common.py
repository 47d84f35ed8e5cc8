"""Shared command-line pieces of the base-station tools: Zenoh, security and fleet.json
options (signals: :func:`protocol.shell.stop_on_signals`)."""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
from pathlib import Path
from typing import Any


class MeshOpenError(Exception):
    """The Zenoh session could not be opened (a configuration error: exit 2)."""


def open_fleet_mesh(process: Any, stack: Any, security: Any, spec: dict[str, Any],
                    keys: Any) -> Any:
    """``process.open_mesh`` (protocol.shell) with ``security``'s config for ``spec``;
    any failure (a bad config, zenoh's own errors) as :class:`MeshOpenError`."""
    try:
        conf = spec if security is None else security.zenoh_config(spec)
        return process.open_mesh(stack, conf, keys)
    except Exception as e:  # MeshConfigError, or zenoh's own error types
        raise MeshOpenError(f"cannot open the Zenoh session: {e}") from e


def add_zenoh_args(p: argparse.ArgumentParser) -> None:
    """``--listen/--connect/--mode/--multicast-scouting/--zenoh-config/--prefix``."""
    g = p.add_argument_group("zenoh")
    g.add_argument("--mode", choices=("peer", "client"), default="peer",
                   help="Zenoh session mode (default peer)")
    g.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to listen on, e.g. tcp/127.0.0.1:7450 (repeatable)")
    g.add_argument("--no-listen", action="store_true",
                   help="listen nowhere, only connect (e.g. next to a base station that "
                        "holds the field port of --zenoh-config)")
    g.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to connect to, e.g. tcp/127.0.0.1:7451 (repeatable)")
    g.add_argument("--multicast-scouting", action=argparse.BooleanOptionalAction, default=None,
                   help="Zenoh multicast scouting (default: Zenoh's, on)")
    g.add_argument("--zenoh-config", metavar="FILE.json5",
                   help="a Zenoh JSON5 config file (the options above override it)")
    g.add_argument("--prefix", default=None,
                   help="fleet key prefix (default: the mission's, else 'pfleet')")


def zenoh_spec(args: argparse.Namespace) -> dict[str, Any]:
    """The :func:`protocol.mesh.make_config` dict for the parsed options."""
    spec: dict[str, Any] = {"mode": args.mode}
    if args.zenoh_config:
        spec["config_file"] = args.zenoh_config
    if args.listen and args.no_listen:
        raise SystemExit("--listen and --no-listen exclude each other")
    if args.listen or args.no_listen:
        spec["listen"] = list(args.listen)
    if args.connect:
        spec["connect"] = list(args.connect)
    if args.multicast_scouting is not None:
        spec["multicast_scouting"] = bool(args.multicast_scouting)
    return spec


def add_security_args(p: argparse.ArgumentParser, default_id: str | None = None) -> None:
    """``--keys DIR``, ``--insecure``, ``--state-dir`` (and ``--id`` for tools)."""
    g = p.add_argument_group("security (docs/security.md)")
    g.add_argument("--keys", metavar="DIR", default=None,
                   help="fleet keys directory (pfleet keys): ca.pem, ID.pem, ID.key, "
                        "roster.json; required unless --insecure")
    g.add_argument("--insecure", action="store_true",
                   help="bench mode: plain TCP, unsigned commands, acks not verified "
                        "(logs a warning; flagged in Health and the view)")
    g.add_argument("--state-dir", metavar="DIR", default=None,
                   help="where the command sequence persists (default: beside the run dir)")
    if default_id is not None:
        g.add_argument("--id", default=default_id,
                       help=f"this tool's identity in --keys (default {default_id})")


def fleet_security(args: argparse.Namespace, id_: str, prefix: str, run_dir: Path | None,
                   prog: str) -> Any:
    """The FleetSecurity of a base-station tool, or None after printing why (exit 2).

    The command sequence persists in ``--state-dir``, else ``<run_dir>/../state``, else
    nowhere (it is still increasing: at least the Unix time in ms, protocol.auth).
    """
    from protocol.fleet_security import FleetSecurity, SecurityError

    state = Path(args.state_dir) if args.state_dir else (
        run_dir.resolve().parent / "state" if run_dir is not None else None)
    try:
        return FleetSecurity(id_, prefix, args.keys, state, args.insecure,
                             command_sequence=True)
    except SecurityError as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return None


def fleet_info(run_dir: str | None) -> dict[str, Any]:
    """A loopback run's fleet.json (endpoints, prefix, keys, insecure), if there is one."""
    if not run_dir:
        return {}
    f = Path(run_dir) / "fleet.json"
    if not f.is_file():
        return {}
    with contextlib.suppress(ValueError, OSError):
        d = json.loads(f.read_text())
        return d if isinstance(d, dict) else {}
    return {}


def use_fleet_info(args: argparse.Namespace, info: dict[str, Any]) -> None:
    """Fill ``--connect`` and (unless ``--keys`` / ``--insecure``) the security of a tool
    from a loopback run's fleet.json, so ``--run-dir`` alone joins that fleet."""
    endpoints = [str(e) for e in info.get("endpoints", [])]
    if endpoints and not args.connect:
        args.connect = endpoints
    if args.keys is None and not args.insecure:  # a loopback run's throwaway fleet keys
        args.keys = info.get("keys")
        args.insecure = bool(info.get("insecure", False))

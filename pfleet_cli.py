"""`pfleet`: the one command. A tiny dispatcher; each subcommand lives in its package.

Every subcommand module exposes ``main(argv: list[str] | None) -> int`` with its own
argparse parser (``prog="pfleet <name>"``), so ``pfleet <name> --help`` explains it.
``pfleet --version`` prints the installed version. Exit codes of every command
(:mod:`agent.clitools`): 0 done, 1 runtime failure, 2 bad input, 130 Ctrl-C (a command
without its own signal handling is stopped here with 130).
"""

from __future__ import annotations

import importlib
import os
import sys

#: subcommand -> (module implementing it, one-line description)
COMMANDS: dict[str, tuple[str, str]] = {
    "bench": ("sim.bench", "benchmarks: estimators (default), mesh latency, fleet scale curve"),
    "vehicle-sim": ("sim.vehicle_sim", "one simulated USV speaking MAVLink 2 (ArduPilot Rover)"),
    "agent": ("agent.main", "run an agent or target vehicle process on the Zenoh mesh"),
    "base": ("basestation.main", "run the base station: mission control, live view, recording"),
    "dropout": ("basestation.dropout", "inject link loss into a running fleet"),
    "view": ("basestation.viewer", "the live web view, read-only, from any host on the mesh"),
    "log": ("basestation.logtool", "run logs: info, cat (JSON lines), export (Foxglove, CSV)"),
    "loopback": ("sim.loopback", "run a whole fleet on this machine (127.0.0.1)"),
    "doa-sim": ("sim.doa_sim", "simulated DoA receivers in the KrakenSDR / net formats"),
    "generate": ("sim.generate", "synthesise a recorded run of a mission, no network"),
    "replay": ("sim.replay", "replay a recorded run through the agent core, with dropout"),
    "evaluate": ("sim.evaluate", "the paper's tables and figures for a set of runs"),
    "preflight": ("agent.preflight", "pre-launch checks for a vehicle's config"),
    "keys": ("basestation.keys", "the fleet CA and identities: init, issue, list, acl"),
}


def version() -> str:
    """The installed distribution's version (the source tree's pyproject if not installed)."""
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as dist_version

    try:
        return dist_version("pfleet")
    except PackageNotFoundError:
        import tomllib
        from pathlib import Path

        pyproject = Path(__file__).resolve().parent / "pyproject.toml"
        return str(tomllib.loads(pyproject.read_text())["project"]["version"])


def _usage() -> str:
    width = max(map(len, COMMANDS))
    lines = ["usage: pfleet <command> [options]   (pfleet <command> --help for more)",
             "       pfleet --version", ""]
    lines += [f"  {name:<{width}}  {desc}" for name, (_, desc) in COMMANDS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    if argv[0] in ("-V", "--version"):
        print(f"pfleet {version()}")
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"pfleet: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    try:
        module = importlib.import_module(COMMANDS[name][0])
        return int(module.main(rest) or 0)
    except KeyboardInterrupt:
        print(f"pfleet {name}: interrupted", file=sys.stderr)
        return 130
    except OSError as e:  # a path, a permission, a full disk: the user's to fix, say which
        if os.environ.get("PFLEET_TRACEBACK"):
            raise
        where = f" {e.filename}" if e.filename else ""
        print(f"pfleet {name}: cannot use{where}: {e.strerror or e} "
              "(PFLEET_TRACEBACK=1 shows where)", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())

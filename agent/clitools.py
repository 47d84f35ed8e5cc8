"""Command-line conventions every ``pfleet`` command shares (argparse helpers, no I/O).

* exit codes: 0 done, 1 a runtime failure, :data:`EXIT_USAGE` (2) bad input (arguments,
  files, configs, missions), :data:`EXIT_INTERRUPTED` (130) stopped by Ctrl-C;
* ``--log-level`` on every long-running command (:func:`add_log_level`);
* a renamed flag keeps its old spelling working, hidden from ``--help``, with a
  deprecation warning on stderr (:func:`deprecated_alias`).

One meaning per flag across commands: ``--listen`` / ``--connect`` are Zenoh endpoints,
``--mode`` a Zenoh session mode, ``--agents`` a number of agents, ``--ids`` a list of
vehicle ids, ``--mission`` a mission number (1-4) or file, ``--run-dir`` the directory a
run is recorded in, ``--out`` where derived results go, durations are seconds.
"""

from __future__ import annotations

import argparse
import logging
import sys
from typing import Any

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")


def add_log_level(p: argparse.ArgumentParser, default: str = "INFO") -> None:
    """``--log-level`` (console logging of the ``pfleet.*`` loggers)."""
    p.add_argument("--log-level", default=default, type=str.upper, choices=LOG_LEVELS,
                   help=f"console log level (default {default})")


def setup_logging(level: str) -> None:
    """Console logging at ``level`` with the time and the logger's name."""
    logging.basicConfig(level=level, format="%(asctime)s %(name)s %(levelname)s %(message)s")


class _Deprecated(argparse.Action):
    """Stores like the new flag would, after a warning naming the new spelling."""

    def __init__(self, option_strings: list[str], dest: str, new: str = "",
                 **kwargs: Any) -> None:
        self.new = new
        super().__init__(option_strings, dest, **kwargs)

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace,
                 values: Any, option_string: str | None = None) -> None:
        print(f"{parser.prog}: warning: {option_string} is deprecated, use {self.new}",
              file=sys.stderr)
        setattr(namespace, self.dest, self.const if self.nargs == 0 else values)


def deprecated_alias(p: argparse.ArgumentParser | Any, old: str, new: str, dest: str,
                     **kwargs: Any) -> None:
    """Accept ``old`` as a hidden, warned spelling of ``new`` (same ``dest``)."""
    p.add_argument(old, dest=dest, action=_Deprecated, new=new, help=argparse.SUPPRESS,
                   default=argparse.SUPPRESS, **kwargs)

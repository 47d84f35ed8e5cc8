"""Run-log disk policy shared by ``pfleet agent`` and ``pfleet base``: fsync, rotation,
run-directory retention, and the command-line options that set them.

Retention: every start of a systemd unit records into its own run directory
(``/var/lib/pfleet/runs/<UTC start>-<id>/``, deploy/systemd). :func:`prune_runs`,
called at start-up with the new run directory, deletes the *oldest sibling* run
directories until at most ``keep`` remain and their total size fits ``max_bytes``
(either limit optional). Only siblings that share the run directory's suffix after
the first ``-`` (e.g. ``-a1``: the same process's earlier runs) are candidates; the
current run is never deleted.
"""

from __future__ import annotations

import argparse
import logging
import os
import shutil
from pathlib import Path
from typing import Any

log = logging.getLogger("pfleet.disk")


def add_disk_args(p: argparse.ArgumentParser) -> None:
    """``--no-fsync --rotate-mb --rotate-s --keep-runs --runs-budget-mb``."""
    g = p.add_argument_group("run log and disk")
    g.add_argument("--no-fsync", dest="fsync", action="store_false",
                   help="do not fsync the log with every flush (default: fsync every "
                        "0.5 s, so a power cut loses at most that)")
    g.add_argument("--rotate-mb", type=float, default=None, metavar="MB",
                   help="start a new log segment (<name>.001.mcap, ...) after MB megabytes")
    g.add_argument("--rotate-s", type=float, default=3600.0, metavar="S",
                   help="start a new log segment every S seconds (default 3600: also "
                        "bounds the in-memory MCAP index, ~18 MB per hour of log)")
    g.add_argument("--keep-runs", type=int, default=None, metavar="N",
                   help="at start, delete this process's oldest sibling run directories "
                        "beyond the newest N (the current one included)")
    g.add_argument("--runs-budget-mb", type=float, default=None, metavar="MB",
                   help="at start, delete this process's oldest sibling run directories "
                        "until all of them fit MB megabytes")


def check_disk_args(p: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Exit 2 (``p.error``) on out-of-range values."""
    if args.rotate_mb is not None and args.rotate_mb < 0.01:
        p.error("--rotate-mb must be >= 0.01")
    if args.rotate_s is not None and args.rotate_s <= 0:
        p.error("--rotate-s must be > 0")
    if args.keep_runs is not None and args.keep_runs < 1:
        p.error("--keep-runs must be >= 1")
    if args.runs_budget_mb is not None and args.runs_budget_mb <= 0:
        p.error("--runs-budget-mb must be > 0")


def log_policy(args: argparse.Namespace) -> dict[str, Any]:
    """The :class:`protocol.log.LogWriter` keyword arguments the options describe."""
    out: dict[str, Any] = {"fsync": bool(getattr(args, "fsync", True))}
    if getattr(args, "rotate_mb", None) is not None:
        out["rotate_bytes"] = max(4096, int(args.rotate_mb * 1e6))
    if getattr(args, "rotate_s", None) is not None:
        out["rotate_s"] = float(args.rotate_s)
    return out


def dir_size(path: Path) -> int:
    """Bytes in the files under ``path`` (symlinks not followed)."""
    total = 0
    for root, _dirs, files in os.walk(path):
        for f in files:
            try:
                total += os.lstat(os.path.join(root, f)).st_size
            except OSError:
                continue
    return total


def _suffix(name: str) -> str:
    return name.split("-", 1)[1] if "-" in name else ""


def prune_runs(current: str | os.PathLike, keep: int | None = None,
               max_bytes: int | None = None) -> list[Path]:
    """Delete the oldest sibling run directories of ``current`` beyond ``keep`` runs or
    ``max_bytes`` in total; returns what was deleted (errors are logged, not raised)."""
    cur = Path(current).resolve()
    parent = cur.parent
    if keep is None and max_bytes is None or not parent.is_dir():
        return []
    suffix = _suffix(cur.name)
    if not suffix:
        log.warning("retention: run directory %s has no '<start>-<id>' name; nothing pruned",
                    cur)
        return []
    sibs = []
    for d in parent.iterdir():
        if d.is_dir() and not d.is_symlink() and d.resolve() != cur and \
                _suffix(d.name) == suffix:
            try:
                sibs.append((d.stat().st_mtime, d.name, d))
            except OSError:
                continue
    sibs.sort()  # oldest first
    sizes = {d: dir_size(d) for _m, _n, d in sibs}
    total = sum(sizes.values()) + (dir_size(cur) if cur.is_dir() else 0)
    n = len(sibs) + 1
    deleted = []
    for _m, _n, d in sibs:
        over_n = keep is not None and n > keep
        over_b = max_bytes is not None and total > max_bytes
        if not (over_n or over_b):
            break
        try:
            shutil.rmtree(d)
        except OSError as e:
            log.warning("retention: cannot delete %s: %s", d, e)
            continue
        deleted.append(d)
        n -= 1
        total -= sizes[d]
    if deleted:
        log.info("retention: deleted %d old run(s): %s", len(deleted),
                 ", ".join(p.name for p in deleted))
    return deleted


def prune_from_args(run_dir: str | os.PathLike, args: argparse.Namespace) -> list[Path]:
    """:func:`prune_runs` with ``--keep-runs`` / ``--runs-budget-mb``."""
    budget = getattr(args, "runs_budget_mb", None)
    return prune_runs(run_dir, getattr(args, "keep_runs", None),
                      None if budget is None else int(budget * 1e6))

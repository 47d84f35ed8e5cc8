"""`pfleet log info|cat|export`: what is in a run's logs, decoded, and for Foxglove.

* ``pfleet log info RUN_DIR|FILE.mcap [--json]``: like ``ros2 bag info``: files,
  processes, mission, start/end (UTC), duration, per topic its message type, count,
  rate and largest gap, whether each file was closed cleanly.
* ``pfleet log cat RUN_DIR|FILE.mcap [--topic GLOB] [--type TYPE] [--limit N]``:
  the records decoded, one JSON object a line, in log-time order across the files
  (``file``, ``topic``, ``log_time`` s, ``type``, then the message's fields; arrays as
  lists, other ``local/...`` records as ``data``).
* ``pfleet log export RUN_DIR --foxglove --out FILE.mcap``: Foxglove schemas (see
  :mod:`basestation.foxglove_export`); ``--csv --out DIR``: tables (states,
  estimates, bearings, link commands, acks) for a spreadsheet or pandas.
* ``pfleet log plot RUN_DIR [--out FILE.png]``: the run's figure
  (:mod:`basestation.run_figure`, what ``pfleet loopback`` draws).

Record times are the logs' own (receive) times; a record heard by several processes
(a state is recorded by each receiver) is exported once (first heard).
"""

from __future__ import annotations

import argparse
import csv
import fnmatch
import heapq
import json
import math
import sys
import time
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from protocol import Keys
from protocol.log import LogRecord, read_log, scan_log

#: a topic's gap is reported when it exceeds this many seconds and 5 x its median period
GAP_MIN_S = 2.0
GAP_MIN_RECORDS = 20


class LogToolError(ValueError):
    """Bad input to a log tool (exit 2)."""


def log_files(path: str | Path) -> list[Path]:
    """The ``.mcap`` files of a run directory (sorted), or the one file given."""
    p = Path(path)
    if p.is_file():
        return [p]
    if p.is_dir():
        files = sorted(p.glob("*.mcap"))
        if files:
            return files
        raise LogToolError(f"{p}: no .mcap logs in this directory")
    raise LogToolError(f"{p}: no such file or directory")


def metadata(path: Path) -> dict[str, str]:
    """The ``pfleet`` metadata record of a log ({} if none or unreadable)."""
    from mcap.records import Metadata
    from mcap.stream_reader import StreamReader

    try:
        with open(path, "rb") as f:
            for rec in StreamReader(f, record_size_limit=64 * 1024 * 1024).records:
                if isinstance(rec, Metadata) and rec.name == "pfleet":
                    return dict(rec.metadata)
    except Exception:  # a truncated or corrupt log: no metadata, the records still count
        return {}
    return {}


def _prefix(files: list[Path]) -> str:
    for f in files:
        pfx = metadata(f).get("prefix")
        if pfx:
            return pfx
    mission = files[0].parent / "mission.toml"
    if mission.is_file():
        import tomllib

        from protocol.keys import DEFAULT_PREFIX

        try:
            return str(tomllib.loads(mission.read_text()).get("mission", {}).get(
                "prefix", DEFAULT_PREFIX))
        except (tomllib.TOMLDecodeError, OSError):
            pass
    return "pfleet"


@dataclass
class TopicInfo:
    """What ``info`` says of one topic."""

    count: int = 0
    first_ns: int | None = None
    last_ns: int | None = None
    times: list[int] = field(default_factory=list)
    files: set[str] = field(default_factory=set)
    type: str = ""


def _kind_type(keys: Keys, topic: str) -> str:
    from protocol.keys import KIND_TYPES

    info = keys.parse(topic)
    if info is None:
        return "local" if topic.startswith("local/") else "?"
    if info.kind == "alive":
        return "liveliness"
    return KIND_TYPES[info.kind][0].TYPE


def info(path: str | Path) -> dict[str, Any]:
    """The ``info`` summary of a run directory or one log (a JSON-able dict)."""
    files = log_files(path)
    keys = Keys(_prefix(files))
    topics: dict[str, TopicInfo] = defaultdict(TopicInfo)
    out_files = []
    for f in files:
        meta = metadata(f)
        n = 0
        for rec in read_log(f, decode_messages=False):  # survives a truncated tail
            n += 1
            t = topics[rec.topic]
            t.count += 1
            t.times.append(rec.log_time_ns)
            t.files.add(f.stem)
        complete = scan_log(f).complete
        out_files.append({"file": f.name, "process": meta.get("process") or meta.get("vehicle")
                          or f.stem, "role": meta.get("role", ""), "records": n,
                          "closed_cleanly": complete, "bytes": f.stat().st_size})
    rows = []
    first = last = None
    for name, t in sorted(topics.items()):
        ts = np.sort(np.asarray(t.times, dtype=np.int64))
        t0, t1 = int(ts[0]), int(ts[-1])
        first = t0 if first is None else min(first, t0)
        last = t1 if last is None else max(last, t1)
        dur = (t1 - t0) / 1e9
        # one message heard by several processes has several records: rate per file
        per_file = t.count / max(len(t.files), 1)
        rate = (per_file - 1) / dur if dur > 0 and per_file > 1 else None
        gap = None
        if ts.size >= GAP_MIN_RECORDS:  # periodic topics; events (acks) have no rate
            d = np.diff(ts) / 1e9
            big = float(d.max())
            if big > max(GAP_MIN_S, 5.0 * float(np.median(d))):
                i = int(np.argmax(d))
                gap = {"seconds": round(big, 2), "at": _utc(int(ts[i]))}
        rows.append({"topic": name, "type": _kind_type(keys, name), "count": t.count,
                     "rate_hz": None if rate is None else round(rate, 2),
                     "files": sorted(t.files), "largest_gap": gap})
    mission = _mission_name(files)
    return {
        "path": str(path), "prefix": keys.prefix, "mission": mission,
        "files": out_files,
        "start": _utc(first), "end": _utc(last),
        "start_unix": None if first is None else first / 1e9,
        "duration_s": None if first is None else round((last - first) / 1e9, 3),
        "records": sum(f["records"] for f in out_files),
        "topics": rows,
    }


def _mission_name(files: list[Path]) -> str | None:
    for f in files:
        m = metadata(f).get("mission")
        if m:
            return m
    return None


def _utc(ns: int | None) -> str | None:
    if ns is None:
        return None
    s = ns / 1e9
    return time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(s)) + f".{int(s % 1 * 1000):03d} UTC"


def info_text(d: dict[str, Any]) -> str:
    """``info`` as text (``ros2 bag info`` style)."""
    dur = "-" if d["duration_s"] is None else f"{d['duration_s']:.1f} s"
    lines = [
        f"Path:        {d['path']}",
        f"Mission:     {d['mission'] or '-'}   (key prefix {d['prefix']})",
        f"Start:       {d['start'] or '-'}",
        f"End:         {d['end'] or '-'}",
        f"Duration:    {dur}",
        f"Records:     {d['records']}",
        "Files:",
    ]
    for f in d["files"]:
        lines.append(f"  {f['file']:<28} {f['process']:<10} {f['role']:<7} {f['records']:>8} "
                     f"records  {f['bytes'] / 1e6:7.2f} MB  "
                     f"{'closed' if f['closed_cleanly'] else 'NOT CLOSED (truncated?)'}")
    w = max([len(r["topic"]) for r in d["topics"]] + [5])
    lines.append("Topics:")
    lines.append(f"  {'topic':<{w}}  {'type':<16} {'count':>8} {'rate/file':>10}  files; gaps")
    for r in d["topics"]:
        rate = "-" if r["rate_hz"] is None else f"{r['rate_hz']:.2f} Hz"
        gap = (f"; gap {r['largest_gap']['seconds']:.1f} s at {r['largest_gap']['at']}"
               if r["largest_gap"] else "")
        files = ",".join(r["files"]) if len(r["files"]) <= 4 else f"{len(r['files'])} files"
        lines.append(f"  {r['topic']:<{w}}  {r['type']:<16} {r['count']:>8} {rate:>10}  "
                     f"{files}{gap}")
    return "\n".join(lines)


# ---------------------------------------------------------------------------- records


def records(path: str | Path) -> Iterator[tuple[str, LogRecord]]:
    """``(file stem, record)`` of every log, merged in log-time order."""
    files = log_files(path)
    its = [((r.log_time_ns, i, f.stem, r) for r in read_log(f)) for i, f in enumerate(files)]
    for _, _, stem, r in heapq.merge(*its, key=lambda x: (x[0], x[1])):
        yield stem, r


def _plain(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, bytes):
        return {"bytes": len(v)}
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_plain(x) for x in v]
    return v


def record_json(stem: str, r: LogRecord) -> dict[str, Any]:
    """One record as a plain dict (what ``cat`` prints)."""
    d: dict[str, Any] = {"file": stem, "topic": r.topic, "log_time": r.log_time_ns / 1e9}
    if r.message is not None:
        d["type"] = r.message.TYPE
        d.update({k: _plain(v) for k, v in vars(r.message).items()})
    else:
        d["type"] = "local" if r.topic.startswith("local/") else "undecoded"
        d["data"] = _plain(r.data)
        if r.error and not r.topic.startswith("local/"):
            d["error"] = r.error
    return d


def cat(path: str | Path, topic: str | None, mtype: str | None, limit: int | None,
        out: Any) -> int:
    """Print matching records as JSON lines; returns how many."""
    n = 0
    for stem, r in records(path):
        if topic is not None and not fnmatch.fnmatchcase(r.topic, topic):
            continue
        d = record_json(stem, r)
        if mtype is not None and d["type"] != mtype:
            continue
        out.write(json.dumps(d, allow_nan=False) + "\n")
        n += 1
        if limit is not None and n >= limit:
            break
    return n


def unique(path: str | Path) -> Iterator[tuple[str, LogRecord]]:
    """:func:`records` without repeats: a payload on a topic is kept where first heard."""
    seen: set[tuple[str, int]] = set()
    for stem, r in records(path):
        k = (r.topic, hash(r.payload))
        if k in seen:
            continue
        seen.add(k)
        yield stem, r


# ---------------------------------------------------------------------------- csv

CSV_TABLES: dict[str, list[str]] = {
    "states": ["log_time", "vehicle", "role", "time", "east", "north", "lat", "lon",
               "heading", "vel_east", "vel_north", "mode", "armed", "stale"],
    "estimates": ["log_time", "agent", "filter", "time", "east", "north", "cov_ee", "cov_en",
                  "cov_nn", "tiled_east", "tiled_north", "lambda_max", "spread_scale",
                  "dropout"],
    "bearings": ["log_time", "agent", "time", "bearing", "sigma", "agent_east", "agent_north"],
    "link_commands": ["log_time", "file", "topic", "command_id", "action", "links", "model",
                      "params", "duration"],
    "acks": ["log_time", "sender", "command_id", "ok", "detail"],
}


def export_csv(path: str | Path, out_dir: str | Path) -> dict[str, int]:
    """Write ``OUT_DIR/<table>.csv`` (see :data:`CSV_TABLES`); rows per table."""
    from protocol import Bearing, CommandAck, Estimate, LinkCommand, VehicleState

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    handles = {k: open(out / f"{k}.csv", "w", newline="") for k in CSV_TABLES}  # noqa: SIM115
    writers = {k: csv.writer(h) for k, h in handles.items()}
    counts = dict.fromkeys(CSV_TABLES, 0)
    try:
        for k, w in writers.items():
            w.writerow(CSV_TABLES[k])
        for stem, r in unique(path):
            m, t = r.message, r.log_time_ns / 1e9
            row: list[Any] | None = None
            if isinstance(m, VehicleState):
                k = "states"
                row = [t, m.vehicle, m.role, m.time, m.east, m.north, m.lat, m.lon, m.heading,
                       m.vel_east, m.vel_north, m.mode, m.armed, m.stale]
            elif isinstance(m, Estimate):
                k = "estimates"
                row = [t, m.agent, m.filter, m.time, *m.mean.tolist(), m.cov[0, 0], m.cov[0, 1],
                       m.cov[1, 1], *m.tiled_mean.tolist(), m.lambda_max, m.spread_scale,
                       m.dropout]
            elif isinstance(m, Bearing):
                k = "bearings"
                row = [t, m.agent, m.time, m.bearing, m.sigma, m.agent_east, m.agent_north]
            elif isinstance(m, LinkCommand):
                k = "link_commands"
                row = [t, stem, r.topic, m.command_id, m.action, " ".join(m.spec["links"]),
                       m.spec["model"], json.dumps(m.spec.get("params", {})),
                       m.spec.get("duration")]
            elif isinstance(m, CommandAck):
                k = "acks"
                row = [t, m.sender, m.command_id, m.ok, m.detail]
            if row is not None:
                writers[k].writerow(row)
                counts[k] += 1
    finally:
        for h in handles.values():
            h.close()
    return counts


# ---------------------------------------------------------------------------- CLI


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="pfleet log",
        description="Inspect and convert run logs (RUN_DIR/*.mcap): info, cat, export.")
    sub = p.add_subparsers(dest="cmd", required=True, metavar="info|cat|export|plot")
    i = sub.add_parser("info", help="what is in a run: files, processes, topics, rates, gaps",
                       description="Summarise a run directory or one log (like ros2 bag info).")
    i.add_argument("path", metavar="RUN_DIR|FILE.mcap")
    i.add_argument("--json", action="store_true", help="print the summary as JSON")
    c = sub.add_parser("cat", help="records decoded as JSON lines",
                       description="Print the records decoded, one JSON object a line, in "
                                   "log-time order across the run's files.")
    c.add_argument("path", metavar="RUN_DIR|FILE.mcap")
    c.add_argument("--topic", metavar="GLOB", help="only topics matching GLOB, e.g. '*/estimate'")
    c.add_argument("--type", metavar="TYPE", help="only this message type, e.g. estimate, local")
    c.add_argument("--limit", type=int, metavar="N", help="stop after N records")
    e = sub.add_parser("export", help="convert for Foxglove (--foxglove) or to CSV tables (--csv)",
                       description="Convert a run for other tools.")
    e.add_argument("path", metavar="RUN_DIR|FILE.mcap")
    fmt = e.add_mutually_exclusive_group(required=True)
    fmt.add_argument("--foxglove", action="store_true",
                     help="one MCAP with Foxglove schemas (Map, 3D, Log panels)")
    fmt.add_argument("--csv", action="store_true", help="CSV tables into the --out directory")
    e.add_argument("--out", required=True, metavar="FILE.mcap|DIR", help="output")
    e.add_argument("--force", action="store_true", help="overwrite an existing output file")
    f = sub.add_parser("plot", help="the run's figure: tracks, estimates, error over time",
                       description="Draw the run's figure (what pfleet loopback writes): the "
                                   "map with tracks and estimates, the error over time with "
                                   "the link-loss windows shaded. Needs RUN_DIR/mission.toml.")
    f.add_argument("path", metavar="RUN_DIR")
    f.add_argument("--out", default=None, metavar="FILE.png", help="default RUN_DIR/run.png")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``pfleet log``."""
    args = parse_args(argv)
    try:
        if args.cmd == "info":
            d = info(args.path)
            print(json.dumps(d, indent=2) if args.json else info_text(d))
        elif args.cmd == "cat":
            try:
                cat(args.path, args.topic, args.type, args.limit, sys.stdout)
            except BrokenPipeError:  # | head
                return 0
        elif args.cmd == "plot":
            from basestation.mission import MissionError
            from basestation.run_figure import plot_run

            if not (Path(args.path) / "mission.toml").is_file():
                raise LogToolError(f"{args.path}: no mission.toml (not a run directory?)")
            try:
                print(f"figure: {plot_run(args.path, args.out)}")
            except MissionError as e:
                raise LogToolError(f"{args.path}/mission.toml: {e}") from None
        elif args.foxglove:
            from basestation.foxglove_export import export

            n = export(args.path, args.out, overwrite=args.force)
            print(f"pfleet log: wrote {args.out} ({', '.join(f'{v} {k}' for k, v in n.items())})")
        else:
            n = export_csv(args.path, args.out)
            print(f"pfleet log: wrote {', '.join(f'{k}.csv ({v})' for k, v in n.items())} "
                  f"to {args.out}")
    except (LogToolError, FileExistsError) as e:
        print(f"pfleet log: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

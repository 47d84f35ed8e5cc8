"""``pfleet loopback --faults SPEC``: scheduled faults, and what they cost (from the logs).

SPEC is ``;``-separated entries ``T:KIND[:TARGET[:ARG]]``, T in seconds after the fleet
is up (every vehicle process and the base station has opened its log; the run's
``--duration`` still counts from start-up):

==================  =========================================================  ==========
KIND                what happens                                               ARG
==================  =========================================================  ==========
``kill:P``          SIGKILL process P (a vehicle id, ``base``, or ``sim-V``:   -
                    vehicle V's simulator)
``stop:P:S``        SIGSTOP P, SIGCONT after S s (a hung process; P as kill)   S (5)
``autopilot:V:S``   cut V's autopilot link for S s (SIGSTOP its vehicle sim)   S (5)
``clock:P:S``       step P's system clock by S s (through its own clock source S (-3600)
                    ``PFLEET_CLOCK_CONTROL``; the machine's clock is untouched)
``restart-base``    SIGTERM the base station and start it again                -
``disk:P:S``        fill P's disk for S s (``all``: every vehicle process and  S (5)
                    the base): RLIMIT_FSIZE of P lowered to 1 byte, so every
                    write fails as on a full disk, then restored
``flood:P:S``       flood P with bad and oversized payloads for S s           S (5)
                    (``sim/flood.py``, its own process and Zenoh session)
==================  =========================================================  ==========

The run's ``summary.json`` gets ``faults``: one row per fault with ``recovery_s`` and
``records_lost`` measured from the recorded logs (:func:`assess`):

* kill / stop / restart-base of P: recovery = from the kill (the SIGCONT, the SIGTERM)
  to P's next own publication in its log (estimates for an agent, state for the
  target, health for the base); for a kill, records lost = P's publications that the
  base station heard (``base.mcap``) in the 3 s before the kill but that P's own log
  lacks; for a kill of the base station, the agents' estimates of the 3 s before it
  (since its last start) that ``base.mcap`` lacks (an upper bound: one still in flight
  counts too). A SIGSTOP and a clean SIGTERM lose nothing by design;
* kill / stop of a vehicle simulator ``sim-V``: recovery = from the kill (the SIGCONT)
  to V's first fresh state after its autopilot link went stale (None if it did not go
  stale within 3 s: the simulator was back within ``mavlink.stale_after_s``);
* autopilot: recovery = from the link's return to V's first fresh (non-stale) state;
* clock: recovery = the longest gap in P's publications in the 3 s after the step,
  minus one nominal period (0 = it never missed a beat); flood: the same over the
  flood and the second after it;
* disk: recovery = from the disk's return to P's first record written after it;
  records lost = P's ``log.lost`` counter (its last Health, heard by the base).
"""

from __future__ import annotations

import contextlib
import os
import resource
import signal
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

#: kind -> (needs a target, default argument)
KINDS: dict[str, tuple[bool, float | None]] = {
    "kill": (True, None), "stop": (True, 5.0), "autopilot": (True, 5.0),
    "clock": (True, -3600.0), "restart-base": (False, None), "disk": (True, 5.0),
    "flood": (True, 5.0),
}


@dataclass(frozen=True)
class Fault:
    """One scheduled fault."""

    at: float
    kind: str
    target: str
    arg: float | None

    @property
    def label(self) -> str:
        arg = "" if self.arg is None else f":{self.arg:g}"
        return f"{self.at:g}:{self.kind}" + (f":{self.target}{arg}" if self.target else "")


def parse_faults(text: str, names: list[str]) -> tuple[Fault, ...]:
    """Parse SPEC against the fleet's process ``names`` (vehicle ids and ``base``);
    raises ValueError naming the bad entry."""
    out = []
    for i, item in enumerate(x.strip() for x in text.split(";") if x.strip()):
        parts = item.split(":")
        where = f"--faults[{i}] {item!r}"
        try:
            at = float(parts[0])
        except ValueError:
            raise ValueError(f"{where}: expected T:KIND[:TARGET[:ARG]]") from None
        if at < 0 or len(parts) < 2 or parts[1] not in KINDS:
            raise ValueError(f"{where}: kind must be one of {', '.join(KINDS)}")
        kind = parts[1]
        needs_target, default = KINDS[kind]
        target = parts[2] if len(parts) > 2 else ""
        if kind == "restart-base":
            target = "base"
        elif not target:
            raise ValueError(f"{where}: {kind} needs a target process")
        allowed = names + (["all"] if kind == "disk" else [])
        if kind in ("kill", "stop"):
            allowed = names + [f"sim-{n}" for n in names if n != "base"]
        if kind in ("autopilot", "flood"):
            allowed = [n for n in names if n != "base"]
        if target not in allowed:
            raise ValueError(f"{where}: unknown target {target!r} (one of {', '.join(allowed)})")
        arg = default
        if len(parts) > 3 and parts[3]:
            try:
                arg = float(parts[3])
            except ValueError:
                raise ValueError(f"{where}: bad argument {parts[3]!r}") from None
            if kind in ("stop", "autopilot", "disk", "flood") and not arg > 0:
                raise ValueError(f"{where}: duration must be > 0")
        out.append(Fault(at, kind, target, arg))
    return tuple(sorted(out, key=lambda f: f.at))


def _signal_group(pid: int | None, sig: int) -> None:
    if pid is None:
        return
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(pid, sig)


def _fsize(pid: int | None, soft: int | None) -> None:
    """Lower (``soft`` bytes) or restore (None) a running process's RLIMIT_FSIZE."""
    if pid is None:
        return
    with contextlib.suppress(ProcessLookupError, PermissionError, OSError):
        _s, hard = resource.prlimit(pid, resource.RLIMIT_FSIZE)
        resource.prlimit(pid, resource.RLIMIT_FSIZE, (hard if soft is None else soft, hard))


@dataclass
class FaultInjector:
    """Injects the faults on time. ``pid(name)``: the current pid of a process (its
    process group); ``restart(name)``: stop and start it again (the base station)."""

    faults: tuple[Fault, ...]
    run_dir: Path
    pid: Callable[[str], int | None]
    restart: Callable[[str], None]
    names: list[str]
    endpoint: Callable[[str], str] = lambda _n: ""
    prefix: str = "pfleet"
    done: list[dict[str, Any]] = field(default_factory=list)
    _children: list[Any] = field(default_factory=list)
    _pending: list[Fault] = field(default_factory=list)
    _ends: list[tuple[float, Callable[[], None], dict[str, Any]]] = field(default_factory=list)
    _offsets: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self._pending = list(self.faults)

    @staticmethod
    def clock_file(run_dir: Path, name: str) -> Path:
        """The clock control file of process ``name`` (protocol.clock)."""
        return run_dir / "clock" / name

    def tick(self, elapsed: float, now: float) -> None:
        """Inject what is due at ``elapsed`` s after start-up; end what has lasted."""
        while self._pending and self._pending[0].at <= elapsed:
            self._inject(self._pending.pop(0), now)
        for item in [e for e in self._ends if e[0] <= elapsed]:
            self._ends.remove(item)
            item[1]()
            item[2]["end"] = now

    def _later(self, f: Fault, now: float, fn: Callable[[], None], row: dict[str, Any]) -> None:
        assert f.arg is not None
        self._ends.append((f.at + f.arg, fn, row))

    def _inject(self, f: Fault, now: float) -> None:
        row: dict[str, Any] = {"fault": f.label, "kind": f.kind, "target": f.target,
                               "time": now, "end": now}
        self.done.append(row)
        name = f.target
        if f.kind == "kill":
            _signal_group(self.pid(name), signal.SIGKILL)
        elif f.kind == "stop":
            pid = self.pid(name)
            _signal_group(pid, signal.SIGSTOP)
            self._later(f, now, lambda: _signal_group(pid, signal.SIGCONT), row)
        elif f.kind == "autopilot":
            pid = self.pid(f"sim-{name}")
            _signal_group(pid, signal.SIGSTOP)
            self._later(f, now, lambda: _signal_group(pid, signal.SIGCONT), row)
        elif f.kind == "clock":
            assert f.arg is not None
            off = self._offsets.get(name, 0.0) + f.arg
            self._offsets[name] = off
            p = self.clock_file(self.run_dir, name)
            p.parent.mkdir(parents=True, exist_ok=True)
            tmp = p.with_suffix(".tmp")
            tmp.write_text(f"{off!r}\n")
            os.replace(tmp, p)  # the process reads it whole or not at all
        elif f.kind == "restart-base":
            self.restart("base")  # blocks until the old one is gone and the new one spawned
            import time

            row["end"] = time.time()  # recovery counts from the new process's start
        elif f.kind == "disk":
            targets = self.names if name == "all" else [name]
            pids = [self.pid(n) for n in targets]
            for pid in pids:
                _fsize(pid, 1)
            self._later(f, now, lambda: [_fsize(pid, None) for pid in pids], row)
        elif f.kind == "flood":
            import subprocess
            import sys

            assert f.arg is not None
            log = open(self.run_dir / "logs" / f"flood-{name}.log", "ab")  # noqa: SIM115
            self._children.append(subprocess.Popen(
                [sys.executable, "-m", "sim.flood", "--connect", self.endpoint(name),
                 "--prefix", self.prefix, "--target", name, "--for", f"{f.arg:g}",
                 "--sender", next((n for n in self.names if n not in (name, "base")), "a2")],
                stdin=subprocess.DEVNULL, stdout=log, stderr=log,
                cwd=Path(__file__).resolve().parents[1]))
            log.close()
            self._later(f, now, lambda: None, row)

    def finish(self) -> None:
        """End every fault still in force (SIGCONT, limits restored, floods stopped)."""
        for _at, fn, _row in self._ends:
            with contextlib.suppress(Exception):
                fn()
        self._ends.clear()
        for c in self._children:
            with contextlib.suppress(Exception):
                c.terminate()
                c.wait(timeout=5)


# --------------------------------------------------------------------- assessment
def _own_topic(prefix: str, name: str, role: str) -> Callable[[str], bool]:
    if role == "agent":
        head = f"{prefix}/{name}/filter/"
        return lambda t: t.startswith(head) and t.endswith("/estimate")
    key = f"{prefix}/{name}/state" if role == "target" else f"{prefix}/{name}/health"
    return lambda t: t == key


def _records(path: Path) -> list[Any]:
    from protocol.log import read_log

    if not path.exists():
        return []
    return list(read_log(path, decode_messages=False))


def assess(rows: list[dict[str, Any]], run_dir: Path, prefix: str,
           roles: dict[str, str]) -> list[dict[str, Any]]:
    """Add ``recovery_s`` and ``records_lost`` to each injected fault's row."""
    from protocol.log import read_log

    cache: dict[str, list[Any]] = {}

    def recs(name: str) -> list[Any]:
        if name not in cache:
            cache[name] = _records(run_dir / f"{name}.mcap")
        return cache[name]

    out = []
    for row in rows:
        r = dict(row)
        name, kind = r["target"], r["kind"]
        t0_ns, t1_ns = int(r["time"] * 1e9), int(r["end"] * 1e9)
        role = roles.get(name, "agent")
        if kind in ("kill", "stop") and name.startswith("sim-"):
            r["recovery_s"] = _link_back(run_dir / f"{name[4:]}.mcap",
                                         f"{prefix}/{name[4:]}/state", t1_ns)
        elif kind in ("kill", "stop", "restart-base", "clock", "flood") and name in roles:
            own = _own_topic(prefix, name, role)
            times = sorted(x.log_time_ns for x in recs(name) if own(x.topic))
            if kind in ("clock", "flood"):
                t_to = t0_ns + 3 * 10**9 if kind == "clock" else t1_ns + 10**9
                win = [t for t in times if t0_ns - 10**9 <= t <= t_to]
                gaps = [b - a for a, b in zip(win, win[1:], strict=False)]
                period = 0.1 if role == "agent" else (0.2 if role == "target" else 1.0)
                r["recovery_s"] = round(max(0.0, max(gaps, default=0) / 1e9 - period), 3) \
                    if len(win) > 1 else None
            else:
                after = [t for t in times if t > t1_ns]
                r["recovery_s"] = round((after[0] - t1_ns) / 1e9, 3) if after else None
            if kind == "kill" and name != "base":
                mine = {x.payload for x in recs(name) if own(x.topic)}
                heard = [x for x in recs("base") if own(x.topic)
                         and t0_ns - 3 * 10**9 <= x.log_time_ns <= t0_ns]
                r["records_lost"] = sum(1 for x in heard if x.payload not in mine)
            elif kind == "kill":
                r["records_lost"] = _base_lost(recs, roles, prefix, t0_ns)
        elif kind == "autopilot":
            key = f"{prefix}/{name}/state"
            fresh = [x.log_time_ns for x in read_log(run_dir / f"{name}.mcap", [key])
                     if x.message is not None and not x.message.stale
                     and x.log_time_ns > t1_ns] if (run_dir / f"{name}.mcap").exists() else []
            r["recovery_s"] = round((fresh[0] - t1_ns) / 1e9, 3) if fresh else None
        elif kind == "disk":
            targets = [n for n in roles if n != "base"] + ["base"] if name == "all" else [name]
            lost, rec = 0, []
            hkeys = [f"{prefix}/{n}/health" for n in targets]
            last: dict[str, Any] = {}
            if (run_dir / "base.mcap").exists():
                for x in read_log(run_dir / "base.mcap", hkeys):
                    if x.message is not None:
                        last[x.message.process] = x.message
            for n in targets:
                h = last.get(n)
                lost += int(h.counters.get("log.lost", 0)) if h is not None else 0
                after = [x.log_time_ns for x in recs(n) if x.log_time_ns > t1_ns]
                if after:
                    rec.append((after[0] - t1_ns) / 1e9)
            r["records_lost"] = lost
            r["recovery_s"] = round(max(rec), 3) if rec else None
        out.append(r)
    return out


def _link_back(path: Path, key: str, t_ns: int, onset_s: float = 3.0) -> float | None:
    """Seconds from ``t_ns`` to the vehicle's first fresh state after the stale spell the
    fault caused: one that began within ``onset_s`` (the vehicle link's 2 s staleness
    + a state period); None if none did (the link never went stale)."""
    from protocol.log import read_log

    if not path.exists():
        return None
    stale_seen = False
    for x in read_log(path, [key]):
        if x.message is None or x.log_time_ns <= t_ns:
            continue
        if x.message.stale:
            if not stale_seen and x.log_time_ns - t_ns > onset_s * 1e9:
                return None  # a later stale spell has another cause
            stale_seen = True
        elif stale_seen:
            return round((x.log_time_ns - t_ns) / 1e9, 3)
    return None


def _base_lost(recs: Callable[[str], list[Any]], roles: dict[str, str], prefix: str,
               t0_ns: int) -> int:
    """Agents' estimates of the 3 s before the base station's kill (and after its last
    start) that its log lacks."""
    import msgpack

    from protocol.topics import BASE_EVENTS

    base = recs("base")
    starts = [x.log_time_ns for x in base if x.topic == BASE_EVENTS and x.log_time_ns <= t0_ns
              and msgpack.unpackb(x.payload).get("event") == "start"]
    since = max([t0_ns - 3 * 10**9, *starts[-1:]])
    heard = {x.payload for x in base}
    lost = 0
    for n, role in roles.items():
        if role == "agent":
            own = _own_topic(prefix, n, role)
            lost += sum(1 for x in recs(n) if own(x.topic) and since <= x.log_time_ns <= t0_ns
                        and x.payload not in heard)
    return lost


def fault_table(rows: list[dict[str, Any]]) -> str:
    """The assessed faults as a text table (what loopback prints)."""
    def f(x: Any) -> str:
        return "-" if x is None else f"{x:g}" if isinstance(x, float) else str(x)

    head = ["fault", "recovery s", "records lost"]
    body = [[r["fault"], f(r.get("recovery_s")), f(r.get("records_lost"))] for r in rows]
    widths = [max(len(h), *(len(b[i]) for b in body)) for i, h in enumerate(head)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(head, widths, strict=True))]
    lines += ["  ".join(c.ljust(w) for c, w in zip(b, widths, strict=True)) for b in body]
    return "\n".join(lines)

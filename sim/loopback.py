"""`pfleet loopback`: a whole fleet on this machine (127.0.0.1), one process per part.

For mission N with K agents it starts, each as its own process in its own session
(process group): one ``pfleet vehicle-sim`` per vehicle (K agents + the target), one
``pfleet agent`` per vehicle (the K agents and the target process, configs generated
into ``RUN_DIR/config/``), and ``pfleet base`` with its live view. Zenoh: peer mode,
every process listening on its own ``tcp/127.0.0.1:<free port>`` and listing every
process's endpoint (its own too), so that each pair has one dialler, the lower port
(:mod:`protocol.dialling`), multicast scouting off (so two loopback fleets never mix). MAVLink: one
UDP port per vehicle (``udpout`` from the simulator to the vehicle process's ``udpin``).

``--duration`` counts from the end of start-up: when every vehicle process has accepted
the mission the base station sends (its mission cache file appears; at most
:data:`READY_S`). It stops everything at the end of ``--duration`` or on Ctrl-C /
SIGTERM: SIGTERM to every process group, SIGKILL to whatever is left after a grace
period. Children also get SIGTERM if this process dies (``PR_SET_PDEATHSIG``). When a
child exits on its own, loopback names it, its exit status and the last lines of its output
(``RUN_DIR/logs/<name>.log``), stops the rest and exits 1. Finally it writes
``RUN_DIR/summary.json`` (computed from the recorded logs, :mod:`basestation.summary`)
and prints it as a table, then draws ``RUN_DIR/run.png`` (tracks, estimates, error
over time with the link-loss windows shaded: :mod:`basestation.run_figure`) and prints its
path (not after Ctrl-C, which should stop at once: ``pfleet log plot RUN_DIR`` draws
it). Also written: ``RUN_DIR/mission.toml`` (the fleet actually
run) and ``RUN_DIR/fleet.json`` (pids, endpoints: ``pfleet dropout --run-dir`` uses it).
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import dataclasses
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from agent.clitools import add_log_level
from agent.layout import with_agents
from agent.mission import Mission, MissionError, link_spec, to_document
from agent.mission import load as load_mission
from basestation.run_figure import run_figure
from basestation.summary import summarize, table
from basestation.web.hook import add_web_args, parse_web
from protocol.linkspec import LinkSpec
from protocol.ports import free_port
from sim.doa_sim import SENSOR_CHOICES, LoopbackSensor
from sim.faults import Fault, FaultInjector, assess, fault_table, parse_faults
from sim.missions import vehicle_config, with_particles
from sim.supervise import RestartPolicy

GRACE_S = 3.0  # SIGTERM -> SIGKILL (for up to 12 processes; 0.25 s more per process beyond)
STARTUP_S = 1.0  # vehicle sims first, then the vehicle processes, then the base station
#: the simulators' loop rate: 4x the agents' 5 Hz MAVLink streams (the sim's own default,
#: 50 Hz, costs 2.5x the CPU for nothing the agents see; 17 of them at K = 16)
SIM_TICK_HZ = 20.0
READY_S = 30.0  # at most this long for every vehicle to accept the mission (then run anyway)



@dataclass
class Proc:
    """One child process of the fleet."""

    name: str
    argv: list[str]
    log: Path
    kind: str  # "vehicle-sim" | "agent" | "target" | "doa-sim" | "base"
    popen: subprocess.Popen | None = None
    tty: bool = False  # inherits the terminal (the base station's live view)
    policy: RestartPolicy = field(default_factory=RestartPolicy)
    started: float = 0.0  # monotonic
    restart_at: float | None = None  # monotonic; a restart is scheduled
    restarts: int = 0
    exits: list[int] = field(default_factory=list)
    gave_up: str | None = None


@dataclass
class Fleet:
    """The processes of a run and where they listen."""

    mission: Mission
    run_dir: Path
    procs: list[Proc] = field(default_factory=list)
    endpoints: dict[str, str] = field(default_factory=dict)
    keys: Path | None = None  # fleet keys directory (None: insecure bench mode)
    web_url_file: Path | None = None  # where the base station writes its page's URL
    web_url: str | None = None  # the URL last announced


def parse_schedule(text: str, agents: list[str]) -> tuple[LinkSpec, ...]:
    """``--dropout-schedule``: ``none`` or ``START:DURATION[:LINKS[:MODEL[:K=V,...]]]``
    entries separated by ``;`` (links comma separated, e.g. ``20:10:a1>a2,a2>a1``)."""
    if text.strip().lower() in ("none", ""):
        return ()
    out = []
    for i, item in enumerate(x for x in text.split(";") if x.strip()):
        parts = item.strip().split(":")
        where = f"--dropout-schedule[{i}]"
        try:
            start, duration = float(parts[0]), float(parts[1])
        except (ValueError, IndexError):
            raise MissionError(f"{where}: expected START:DURATION, got {item!r}") from None
        entry: dict[str, Any] = {"start": start, "duration": duration}
        if len(parts) > 2 and parts[2]:
            entry["links"] = [x.strip() for x in parts[2].split(",")]
        if len(parts) > 3:
            entry["model"] = parts[3]
        if len(parts) > 4 and parts[4]:
            entry["params"] = {}
            for kv in parts[4].split(","):
                k, _, v = kv.partition("=")
                try:
                    entry["params"][k.strip()] = float(v)
                except ValueError:
                    raise MissionError(f"{where}: bad param {kv!r}") from None
        out.append(link_spec(entry, set(agents), where))
    return tuple(sorted(out, key=lambda s: s.start))


def make_fleet_keys(m: Mission, run_dir: Path) -> Path:
    """A throwaway fleet CA and one identity per process in ``RUN_DIR/keys``."""
    from protocol.pki import init_ca, issue

    keys = run_dir / "keys"
    init_ca(keys, name=f"pfleet loopback CA {run_dir.name}")
    for v in m.vehicles:
        issue(keys, v.id, v.role)
    issue(keys, "base", "base")
    issue(keys, "tool", "tool")  # pfleet dropout --run-dir
    issue(keys, "doa-sim", "observer")  # --sensor krakensdr|net: it only listens
    issue(keys, "view", "observer")  # pfleet view --run-dir: it only listens
    return keys


def agent_config(m: Mission, vid: str, run_dir: Path, mav_port: int, listen: str,
                 connect: list[str], seed: int, keys: Path | None = None) -> dict[str, Any]:
    """The ``pfleet agent`` config of vehicle ``vid``, in exactly the field form
    (``agent/config.py``: the vehicle only; the base station sends the mission).
    ``keys``: the fleet keys directory; None = insecure bench mode."""
    cfg = vehicle_config(m, vid, seed, sensor_seed=seed + 1000)
    cfg["run_dir"] = str(run_dir)
    cfg["mission_cache"] = str(run_dir / "cache" / f"{vid}.mission")
    cfg["security"] = ({"keys_dir": str(keys), "state_dir": str(run_dir / "state")}
                       if keys is not None else {"insecure": True})
    cfg["mavlink"] = {"endpoint": f"udpin:127.0.0.1:{mav_port}", "sysid": m.vehicle(vid).sysid}
    cfg["zenoh"] = {"mode": "peer", "listen": [listen], "connect": connect,
                    "multicast_scouting": False}
    return cfg


def toml_text(data: dict[str, Any], header: str = "") -> str:
    """TOML for ``data`` (tomli-w: any Unicode text round-trips), ``header`` as comments."""
    import tomli_w

    lines = "".join(f"# {x}\n" if x else "#\n" for x in header.splitlines())
    return lines + tomli_w.dumps(data)


def _pfleet(*args: str) -> list[str]:
    return [sys.executable, "-m", "pfleet_cli", *args]


def plan(m: Mission, run_dir: Path, seed: int, particles: int | None, view: str,
         duration: float, sensor: str = "simulated", log_level: str = "INFO",
         insecure: bool = False, web: str = "off") -> Fleet:
    """Write configs and the mission into ``run_dir``; the processes to start (not started).

    ``particles`` goes into the mission (every particle filter's ``num_particles``): the
    agents run what the base station sends, nothing else. ``sensor`` ``krakensdr`` /
    ``net``: the agents read their bearings through that real driver from one
    ``pfleet doa-sim`` (:mod:`sim.doa_sim`) instead of simulating them; the mission
    then publishes states at least at the bearing rate (one reading per state).
    Secure unless ``insecure``: a throwaway fleet CA in ``RUN_DIR/keys``, mutual TLS
    (``tls/`` endpoints), access control and signed commands (docs/security.md).
    ``web``: the base station's ``--web``."""
    m = with_particles(m, particles)
    if sensor != "simulated":
        a = m.agent
        m = dataclasses.replace(m, agent=dataclasses.replace(
            a, state_hz=max(a.state_hz, a.bearing_hz)))
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config").mkdir(exist_ok=True)
    for stale in (run_dir / "cache").glob("*.mission"):  # a reused run dir: not this mission
        stale.unlink()
    (run_dir / "logs").mkdir(exist_ok=True)
    mission_file = run_dir / "mission.toml"
    mission_file.write_text(toml_text(to_document(m), header=(
        f"{m.name}: the fleet pfleet loopback ran (generated; K = {len(m.agents)})")))
    fleet = Fleet(m, run_dir)
    names = [v.id for v in m.vehicles]
    zports = {n: free_port() for n in [*names, "base"]}
    keys = None if insecure else make_fleet_keys(m, run_dir)
    fleet.keys = keys
    scheme = "tcp" if insecure else "tls"
    fleet.endpoints = {n: f"{scheme}/127.0.0.1:{p}" for n, p in zports.items()}
    frame = m.frame
    logs = run_dir / "logs"
    agent_ids = [v.id for v in m.agents]
    real = None if sensor == "simulated" else LoopbackSensor.plan(
        sensor, agent_ids, m.agent.sigma_deg, m.agent.bearing_hz, free_port)
    for i, v in enumerate(m.vehicles):
        mav = free_port(socket.SOCK_DGRAM)
        lat, lon = frame.to_latlon(*v.start)
        fleet.procs.append(Proc(f"sim-{v.id}", _pfleet(
            "vehicle-sim", "--id", v.id, "--mavlink", f"udpout:127.0.0.1:{mav}",
            "--sysid", str(v.sysid), "--lat", f"{lat:.9f}", "--lon", f"{lon:.9f}",
            "--heading", f"{v.heading_deg % 360.0:.1f}", "--seed", str(seed + i),
            "--tick-hz", str(SIM_TICK_HZ), "--log-level", "WARNING"),
            logs / f"sim-{v.id}.log", "vehicle-sim"))
        # every host lists every endpoint, its own too: one dialler per pair (protocol/dialling.py)
        cfg = agent_config(m, v.id, run_dir, mav, fleet.endpoints[v.id],
                           list(fleet.endpoints.values()), seed + 10 * i, keys)
        if real is not None and v.role == "agent":
            cfg = real.configure(cfg, v.id)
        cfg_path = run_dir / "config" / f"{v.id}.toml"
        cfg_path.write_text(toml_text(cfg, header=f"{v.id}: generated by pfleet loopback"),
                            encoding="utf-8")
        fleet.procs.append(Proc(v.id, _pfleet("agent", "--config", str(cfg_path),
                                              "--log-level", log_level),
                                logs / f"{v.id}.log", v.role))
    if real is not None:
        doa_listen = f"tcp/127.0.0.1:{free_port()}"
        fleet.procs.append(Proc("doa-sim", _pfleet("doa-sim", *real.args(
            m.target.id, agent_ids, m.prefix, doa_listen, list(fleet.endpoints.values()),
            seed + 2000), *(["--insecure"] if keys is None else ["--keys", str(keys)])),
            logs / "doa-sim.log", "doa-sim"))
    base_args = ["base", "--mission", str(mission_file), "--run-dir", str(run_dir),
                 "--listen", fleet.endpoints["base"], "--no-multicast-scouting",
                 "--view", view, "--log-level", log_level, "--web", web]
    if parse_web(web) is not None:  # it binds what it can and says where (no race here)
        fleet.web_url_file = logs / "web_url"
        base_args += ["--web-fallback", "--web-url-file", str(fleet.web_url_file)]
    base_args += (["--insecure"] if keys is None else
                  ["--keys", str(keys), "--state-dir", str(run_dir / "state")])
    for n in [*names, "base"]:
        base_args += ["--connect", fleet.endpoints[n]]
    fleet.procs.append(Proc("base", _pfleet(*base_args), logs / "base.log", "base",
                            tty=view == "tty"))
    return fleet


def _pdeathsig() -> None:
    """In the child: new session, and SIGTERM when the loopback process dies."""
    os.setsid()
    with contextlib.suppress(Exception):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def _child_env(p: Proc, restart: bool) -> dict[str, str]:
    """Each child's own clock control file (``--faults clock``); a restarted process
    must not overwrite its log, so it continues in the next segment (protocol.shell)."""
    run_dir = p.log.parent.parent
    env = {**os.environ,
           "PFLEET_CLOCK_CONTROL": str(FaultInjector.clock_file(run_dir, p.name))}
    if restart:
        env["PFLEET_LOG_APPEND"] = "1"
    return env


def announce_web(fleet: Fleet) -> None:
    """Print the web view's URL once the base station serves it, and again if a
    restarted base station serves elsewhere (another program took its port meanwhile)."""
    if fleet.web_url_file is None:
        return
    try:
        url = fleet.web_url_file.read_text(encoding="utf-8").strip()
    except OSError:
        return  # not serving yet
    if url and url != fleet.web_url:
        what = "live web view at" if fleet.web_url is None else "the web view moved to"
        print(f"pfleet loopback: {what} {url}", flush=True)
        fleet.web_url = url


def start(p: Proc) -> None:
    """Start one child in its own process group, output to its log (or the terminal;
    a restart appends to the log)."""
    restart = p.popen is not None
    out: Any = open(p.log, "ab" if restart else "wb")  # noqa: SIM115 (closed below)
    try:
        stdout = None if p.tty else out
        p.popen = subprocess.Popen(p.argv, stdin=subprocess.DEVNULL, stdout=stdout, stderr=out,
                                   preexec_fn=_pdeathsig, close_fds=True,
                                   env=_child_env(p, restart),
                                   cwd=Path(__file__).resolve().parents[1])
        p.started = time.monotonic()
    finally:
        out.close()


def _tail(path: Path, n: int = 8) -> str:
    with contextlib.suppress(OSError):
        lines = path.read_text(errors="replace").splitlines()
        return "\n".join("    " + x for x in lines[-n:])
    return "    (no output)"


def describe_exit(p: Proc) -> str:
    """Who exited and why, for the report."""
    assert p.popen is not None
    rc = p.popen.returncode
    if rc is not None and rc < 0:
        with contextlib.suppress(ValueError):
            why = f"killed by signal {signal.Signals(-rc).name}"
            return f"{p.name} (pid {p.popen.pid}) {why}; last output:\n{_tail(p.log)}"
        why = f"killed by signal {-rc}"
    else:
        why = f"exited with code {rc}"
    return f"{p.name} (pid {p.popen.pid}) {why}; last output:\n{_tail(p.log)}"


def stop_all(procs: list[Proc], grace: float = GRACE_S) -> list[str]:
    """SIGTERM every process group, then SIGKILL what is left; returns stragglers' names."""
    live = [p for p in procs if p.popen is not None and p.popen.poll() is None]
    for p in live:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(p.popen.pid, signal.SIGTERM)
    deadline = time.time() + grace
    for p in live:
        with contextlib.suppress(subprocess.TimeoutExpired):
            p.popen.wait(timeout=max(0.0, deadline - time.time()))
    killed = []
    for p in procs:
        if p.popen is None:
            continue
        if p.popen.poll() is None:
            killed.append(p.name)
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(p.popen.pid, signal.SIGKILL)  # also any grandchild left in the group
        with contextlib.suppress(subprocess.TimeoutExpired):
            p.popen.wait(timeout=2.0)
    return killed


def _restart_now(fleet: Fleet, name: str) -> None:
    """Stop ``name`` (SIGTERM, then SIGKILL) and start it again (``--faults restart-base``)."""
    p = next(x for x in fleet.procs if x.name == name)
    stop_all([p])
    start(p)
    p.restarts += 1
    _write_json(fleet.run_dir / "fleet.json", _fleet_json(fleet))


def _ready(fleet: Fleet) -> bool:
    """Every vehicle process and the base station has opened its run log."""
    return all((fleet.run_dir / f"{p.name}.mcap").exists() for p in fleet.procs
               if p.kind in ("agent", "target", "base"))


def _reap(fleet: Fleet, now: float) -> list[Proc]:
    """Restart policy for every child that exited; returns those given up on now."""
    lost = []
    for p in fleet.procs:
        if p.popen is None or p.gave_up or p.restart_at is not None:
            continue
        rc = p.popen.poll()
        if rc is None:
            continue
        p.exits.append(rc)
        delay = p.policy.on_exit(rc, now, p.started)
        if delay is None:
            p.gave_up = p.policy.gave_up or f"exited with code {rc}: not restarted"
            if rc != 0:
                lost.append(p)
            print(f"pfleet loopback: {describe_exit(p).split(';')[0]}; {p.gave_up}",
                  file=sys.stderr, flush=True)
            continue
        print(f"pfleet loopback: {describe_exit(p).split(';')[0]}; restarting in {delay:g} s",
              file=sys.stderr, flush=True)
        p.restart_at = now + delay
    for p in fleet.procs:
        if p.restart_at is not None and now >= p.restart_at:
            p.restart_at = None
            start(p)
            p.restarts += 1
            _write_json(fleet.run_dir / "fleet.json", _fleet_json(fleet))
    return lost


def supervise(fleet: Fleet, duration: float, stop: threading.Event, restart: str = "no",
              faults: tuple[Fault, ...] = (), injector: FaultInjector | None = None,
              ) -> tuple[str, list[Proc]]:
    """Start in order, then wait for the end, a stop request or a child exiting.

    ``restart="no"``: a child exiting ends the run ("crashed"). ``"on-failure"``: it is
    restarted with backoff (sim/supervise.py); one given up on (crash loop, exit 2) is
    reported and the rest run on ("degraded"). ``injector`` fires the ``--faults``."""
    order = ["vehicle-sim", "agent", "target", "doa-sim", "base"]
    for kind in order:
        procs = [x for x in fleet.procs if x.kind == kind]
        if not procs:
            continue
        for p in procs:
            start(p)
        if kind in ("vehicle-sim", "target"):
            stop.wait(STARTUP_S if kind == "vehicle-sim" else 0.5)
        _write_json(fleet.run_dir / "fleet.json", _fleet_json(fleet))
        if stop.is_set():
            return "interrupted", []
    given_up: list[Proc] = []
    # start-up ends when every vehicle accepted the mission (its cache file appears)
    caches = [fleet.run_dir / "cache" / f"{v.id}.mission" for v in fleet.mission.vehicles]
    ready_by = time.monotonic() + READY_S
    while (not stop.is_set() and time.monotonic() < ready_by
           and not all(c.exists() for c in caches)):
        announce_web(fleet)
        if restart == "no":
            dead = [p for p in fleet.procs if p.popen is not None and p.popen.poll() is not None]
            if dead:
                return "crashed", dead
        else:
            given_up += _reap(fleet, time.monotonic())
        stop.wait(0.2)
    t_start = time.monotonic()
    t_end = t_start + duration
    t_ready: float | None = None  # faults count from when every process has opened its log
    try:
        while not stop.is_set():
            now = time.monotonic()
            announce_web(fleet)
            if restart == "no":
                dead = [p for p in fleet.procs
                        if p.popen is not None and p.popen.poll() is not None]
                if dead:
                    return "crashed", dead
            else:
                given_up += _reap(fleet, now)
            if injector is not None:
                if t_ready is None and _ready(fleet):
                    t_ready = now
                    print(f"pfleet loopback: fleet up after {now - t_start:.1f} s; faults "
                          "count from now", file=sys.stderr, flush=True)
                if t_ready is not None:
                    injector.tick(now - t_ready, time.time())
            if now >= t_end:
                return ("degraded" if given_up else "done"), given_up
            stop.wait(0.1 if injector is not None else 0.2)
    finally:
        if injector is not None:
            injector.finish()
    return "interrupted", given_up


def _pid(fleet: Fleet, name: str) -> int | None:
    """The current pid (= process group) of child ``name``, None if not running."""
    for p in fleet.procs:
        if p.name == name and p.popen is not None and p.popen.poll() is None:
            return p.popen.pid
    return None


def _write_json(path: Path, doc: dict[str, Any]) -> None:
    """Replace ``path`` atomically: a reader (``pfleet dropout``, a test) never sees it
    half written."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=2))
    os.replace(tmp, path)


def _fleet_json(fleet: Fleet) -> dict[str, Any]:
    return {
        "mission": fleet.mission.name, "prefix": fleet.mission.prefix,
        "endpoints": list(fleet.endpoints.values()),
        "keys": str(fleet.keys) if fleet.keys else None, "insecure": fleet.keys is None,
        "processes": {p.name: {"pid": p.popen.pid if p.popen else None, "kind": p.kind,
                               "argv": p.argv, "log": str(p.log)} for p in fleet.procs},
    }


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="pfleet loopback",
        description="Run a whole fleet on 127.0.0.1 as separate processes (vehicle "
                    "simulators, agents, target, base station), stop it cleanly, and "
                    "summarise the recorded run (RUN_DIR/summary.json).")
    p.add_argument("--mission", default="1",
                   help="mission number 1-4 (sim/missions) or a mission file (default 1)")
    p.add_argument("--agents", type=int, default=2, metavar="K",
                   help="number of agents, 1-16 (default 2; beyond those listed: default layout)")
    p.add_argument("--duration", type=float, default=60.0, metavar="S",
                   help="seconds to run after start-up (default 60)")
    p.add_argument("--run-dir", default=None, metavar="DIR",
                   help="run directory (default runs/loopback-<mission>-<time>)")
    p.add_argument("--dropout-schedule", default=None, metavar="SPEC",
                   help="replace the mission's schedule: 'none' or "
                        "'START:DURATION[:LINKS[:MODEL[:K=V,..]]];...' (s from start)")
    p.add_argument("--seed", type=int, default=1, help="seed of sensors, filters, simulators")
    p.add_argument("--particles", type=int, default=None, metavar="M",
                   help="particles per particle filter (default: the mission's, 2000)")
    p.add_argument("--sensor", choices=SENSOR_CHOICES, default="simulated",
                   help="where the agents' bearings come from: simulated in each agent "
                        "(default), or a simulated receiver read through the real "
                        "KrakenSDR (HTTP) or net (UDP JSON lines) driver")
    add_log_level(p, "INFO")
    p.add_argument("--view", choices=("auto", "tty", "plain", "none"), default="auto",
                   help="base station live view (auto: tty on a terminal, else plain to "
                        "RUN_DIR/logs/base.log)")
    p.add_argument("--insecure", action="store_true",
                   help="bench mode: plain TCP, no access control, unsigned commands "
                        "(default: a throwaway fleet CA in RUN_DIR/keys, mutual TLS, signed "
                        "commands; docs/security.md)")
    add_web_args(p)
    p.add_argument("--restart", choices=("no", "on-failure"), default=None,
                   help="no: a process that dies ends the run (default without --faults); "
                        "on-failure: restart it with backoff like the systemd units, report "
                        "one that keeps crashing (default with --faults)")
    p.add_argument("--faults", default=None, metavar="SPEC",
                   help="scheduled faults 'T:KIND[:TARGET[:ARG]];...' (T s after the fleet is up): "
                        "kill:P, stop:P:S (P: a vehicle id, base, or sim-V: V's simulator), "
                        "autopilot:V:S, clock:P:S, restart-base, disk:P|all:S, flood:V:S "
                        "(see docs/faults.md)")
    return p.parse_args(argv)


def _mission(args: argparse.Namespace) -> Mission:
    import sim.missions

    m = sim.missions.load(int(args.mission)) if args.mission.isdigit() else \
        load_mission(args.mission)
    m = with_agents(m, args.agents)
    if args.dropout_schedule is not None:
        m = dataclasses.replace(m, dropouts=parse_schedule(args.dropout_schedule,
                                                           [v.id for v in m.agents]))
    return m


def _mission_particles(m: Mission) -> int | None:
    for f in m.agent.filters:
        if f.kind != "bayes":
            return int(f.params.get("num_particles", 2000))
    return None


def run(args: argparse.Namespace) -> int:
    """The whole run; returns the exit code (0 ok, 1 a child failed, 2 bad args, 130 ^C)."""
    try:
        m = _mission(args)
    except (MissionError, ValueError) as e:
        print(f"pfleet loopback: {e}", file=sys.stderr)
        return 2
    k = len(m.agents)
    try:
        faults = parse_faults(args.faults or "", [v.id for v in m.vehicles] + ["base"])
    except ValueError as e:
        print(f"pfleet loopback: {e}", file=sys.stderr)
        return 2
    restart = args.restart or ("on-failure" if faults else "no")
    particles = args.particles  # None: the mission's (2,000: K = 6 fits 2 cores, see bench)
    # Absolute: the children run from the repository root and resolve relative paths in
    # their configs against the config's folder; the user means relative to here.
    run_dir = Path(args.run_dir or f"runs/loopback-{m.name}-{time.strftime('%Y%m%d-%H%M%S')}")
    run_dir = run_dir.resolve()
    view = args.view
    if view == "auto":
        view = "tty" if sys.stdout.isatty() else "plain"
    if args.insecure:
        print("pfleet loopback: WARNING --insecure: plain TCP, unsigned commands; anyone on "
              "this host can command the fleet", file=sys.stderr)
    try:
        web = parse_web(args.web if args.web is not None else args.web_default)
    except ValueError as e:
        print(f"pfleet loopback: {e}", file=sys.stderr)
        return 2
    web_arg = "off" if web is None else f"{web[0]}:{web[1]}"  # taken: the base moves
    fleet = plan(m, run_dir, args.seed, particles, view, args.duration, args.sensor,
                 args.log_level, args.insecure, web_arg)
    stop = threading.Event()
    old = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    outcome, dead = "interrupted", []
    sensor = "" if args.sensor == "simulated" else f", sensor {args.sensor}"
    print(f"pfleet loopback: {m.name}, {k} agents, {args.duration:g} s{sensor}, run dir "
          f"{run_dir}", flush=True)
    injector = None
    if faults:
        injector = FaultInjector(
            faults, run_dir, lambda n: _pid(fleet, n), lambda n: _restart_now(fleet, n),
            [v.id for v in m.vehicles] + ["base"], endpoint=lambda n: fleet.endpoints[n],
            prefix=m.prefix)
    try:
        outcome, dead = supervise(fleet, args.duration, stop, restart, faults, injector)
    finally:
        # 35 processes of K = 16 closing their Zenoh sessions at once need longer
        stragglers = stop_all(fleet.procs, GRACE_S + 0.25 * max(0, len(fleet.procs) - 12))
        for s, h in old.items():
            signal.signal(s, h)
    if view == "tty":
        print()
    code = {"done": 0, "interrupted": 130, "crashed": 1, "degraded": 1}[outcome]
    for p in dead:
        print(f"pfleet loopback: {describe_exit(p)}", file=sys.stderr)
    if dead and outcome == "crashed":
        print("pfleet loopback: stopped the rest of the fleet", file=sys.stderr)
    if stragglers:
        print(f"pfleet loopback: had to SIGKILL {', '.join(stragglers)}", file=sys.stderr)
    info = _fleet_json(fleet)
    info["outcome"] = outcome
    info["exits"] = {p.name: p.popen.returncode for p in fleet.procs if p.popen}
    _write_json(run_dir / "fleet.json", info)
    summary = summarize(run_dir, [v.id for v in m.agents], m.target.id,
                        [f.name for f in m.agent.filters], m.prefix)
    summary.update({"mission": m.name, "agents_k": k, "duration_s": args.duration,
                    "sensor": args.sensor,
                    "particles": particles or _mission_particles(m), "seed": args.seed,
                    "outcome": outcome,
                    "crashed": [describe_exit(p).split(";")[0] for p in dead],
                    "restart": restart,
                    "restarts": {p.name: p.restarts for p in fleet.procs if p.restarts},
                    "gave_up": {p.name: p.gave_up for p in fleet.procs
                                if p.gave_up and p.exits and p.exits[-1] != 0}})
    if injector is not None:
        roles = {v.id: v.role for v in m.vehicles} | {"base": "base"}
        summary["faults"] = assess(injector.done, run_dir, m.prefix, roles)
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    print(table(summary))
    if summary.get("faults"):
        print(fault_table(summary["faults"]))
    if summary["restarts"]:
        print("restarts: " + ", ".join(f"{n} x{c}" for n, c in summary["restarts"].items()))
    print(f"summary: {run_dir / 'summary.json'}")
    if outcome == "interrupted":  # Ctrl-C means "stop now": the picture can wait
        print(f"figure: not drawn after Ctrl-C; `pfleet log plot {run_dir}` draws it")
    else:
        try:
            print(f"figure: {run_figure(run_dir, summary, m)}")
        except Exception as e:  # a picture must never cost the run's summary or exit code
            print(f"pfleet loopback: no figure: {type(e).__name__}: {e}", file=sys.stderr)
    silent = sorted({r["agent"] for r in summary["rows"] if not r["estimates"]})
    if code == 0 and silent:
        # A run that recorded no estimate is a failure, not a table of dashes.
        print(f"pfleet loopback: no estimates recorded from {', '.join(silent)}; see "
              f"{run_dir / 'logs'}", file=sys.stderr)
        code = 1
    return code


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``pfleet loopback``."""
    return run(parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())

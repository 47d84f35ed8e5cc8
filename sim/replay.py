"""``pfleet replay``: a recorded run's inputs through the same :class:`agent.core.AgentCore`.

The paper's data processing (Noh et al., "Data Processing"): the field data was
recorded without dropout, then *replayed* through the estimators with dropout induced
artificially, so that all filters are compared on the same data. Here:

* every agent of the run gets its own core (built from the run's ``mission.toml``,
  sensor ``none``: the recorded bearings are fed as they were applied live);
* simulated time advances in ticks of ``1 / step_hz`` from the run's origin (the
  earliest own state of any agent); before each tick every input recorded up to it is
  fed in time order (own state, peers' states, target truth, bearings);
* all cores step at the tick, in agent order; the consensus payloads they produce are
  offered to every other agent right away (``on_consensus``), so they are fused at
  the next step (zero link latency: simulated time, no network);
* injected dropouts are link specs (``docs/conventions.md``) handed to every core at
  the origin: the core's receiver-side link emulator drops consensus during them and
  puts the filters in dropout mode (reason ``"command"``), exactly what a live
  ``pfleet dropout`` command does. ``--dropout D --every E`` makes dropouts of ``D`` s
  starting at ``E, 2E, ...`` (each needing ``D + E/2`` s of run left after its start);
* deterministic: cores are seeded from ``--seed``; same run + seed + options = the same
  estimates bit for bit (filters are independent inside a core, so replaying filters
  separately, e.g. in parallel, gives the same numbers as together).

Output (``--out DIR``): ``DIR/replay.npz`` (arrays: ``t``, ``truth``,
``<agent>/pos``, ``<agent>/<filter>/{mean,cov,tiled,dropout}``) and
``DIR/replay.json`` (run, filters, dropout events, wall time, speed factor).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
import tomllib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from agent.applied import applied
from agent.clitools import EXIT_USAGE, add_log_level, setup_logging
from agent.config import AgentConfig, parse_config
from agent.core import AgentCore, StepOutput
from agent.feed import (
    LOCAL_BEARING,
    LOCAL_MISSION,
    LOCAL_MISSION_APPLIED,
    LOCAL_OWN_STATE,
    feed,
    feed_local,
    local_topic,
)
from agent.mission import FilterSpec, Mission, from_dict
from agent.mission import load as load_mission_file
from protocol.keys import Keys
from protocol.messages import Bearing, VehicleState
from sim.missions import vehicle_config, with_filters, with_particles

# --------------------------------------------------------------------------- inputs


@dataclass
class AgentInputs:
    """What one agent consumed: its own states and its bearings (time-sorted)."""

    id: str
    state_t: np.ndarray  # (N,) s
    state_pos: np.ndarray  # (N, 2) local m
    state_heading: np.ndarray  # (N,) compass rad
    bear_t: np.ndarray  # (K,) s
    bearing: np.ndarray  # (K,) global math rad
    sigma: np.ndarray  # (K,) rad


@dataclass
class RunInputs:
    """A run's inputs on one clock (seconds from the run's origin)."""

    name: str
    path: str
    mission: Mission
    agents: dict[str, AgentInputs]
    target: str
    target_t: np.ndarray  # (M,)
    target_pos: np.ndarray  # (M, 2)
    mission_number: int | None = None

    @property
    def duration(self) -> float:
        ends = [a.state_t[-1] for a in self.agents.values() if a.state_t.size]
        return float(min(ends)) if ends else 0.0

    def truth_at(self, t: np.ndarray) -> np.ndarray:
        """Target truth linearly interpolated at ``t`` (held at the ends)."""
        return np.stack([np.interp(t, self.target_t, self.target_pos[:, i]) for i in (0, 1)], 1)

    def agent_pos_at(self, agent: str, t: np.ndarray) -> np.ndarray:
        a = self.agents[agent]
        return np.stack([np.interp(t, a.state_t, a.state_pos[:, i]) for i in (0, 1)], 1)


def mission_number(mission: Mission) -> int | None:
    """``missionN`` -> N (the paper's missions), else None."""
    name = mission.name
    if name.startswith("mission") and name[7:].isdigit():
        return int(name[7:])
    return None


def inputs_from_sim(sim, name: str = "generated", path: str = "") -> RunInputs:
    """:class:`RunInputs` straight from a :class:`sim.generate.SimRun` (no files)."""
    agents = {}
    for a in sim.agents:
        tr, b = sim.tracks[a], sim.bearings[a]
        agents[a] = AgentInputs(a, tr.t, tr.pos, tr.heading, b.t, b.bearing, b.sigma)
    tt = sim.tracks[sim.target]
    pub = sim.published(sim.target)
    return RunInputs(name, path, sim.mission, agents, sim.target, tt.t[pub], tt.pos[pub],
                     mission_number(sim.mission))


def recorded_mission(run_dir: str | Path) -> Mission | None:
    """The mission the vehicles of a run really ran: the first one an agent applied, as
    recorded in its log (``local/<id>/mission`` + ``local/<id>/mission_applied``);
    None for logs without (older runs, ``pfleet generate``). A mid-run switch is replayed
    exactly by :func:`agent.replaylog.replay` on that agent's log."""
    from protocol.log import read_log
    from protocol.messages import Mission as MissionMsg

    for p in sorted(Path(run_dir).glob("*.mcap")):
        vid = p.stem
        topics = [local_topic(vid, LOCAL_MISSION), local_topic(vid, LOCAL_MISSION_APPLIED)]
        docs: dict[tuple[str, int], dict] = {}
        for rec in read_log(p, topics=topics):
            if isinstance(rec.message, MissionMsg):
                docs.setdefault((rec.message.mission_id, rec.message.version),
                                rec.message.document)
            elif rec.topic == topics[1] and isinstance(rec.data, dict):
                key = (rec.data.get("mission_id"), rec.data.get("version"))
                if key in docs:
                    return from_dict(docs[key])
    return None


def load_run(run_dir: str | Path) -> RunInputs:
    """Read the run's mission and every ``RUN_DIR/<agent>.mcap``.

    The mission is the one the agents recorded running (:func:`recorded_mission`), else
    ``RUN_DIR/mission.toml``.

    Topic-agnostic: an agent's own states are the VehicleState messages with
    ``vehicle == <agent>`` (those on ``local/<agent>/own_state``, what the live core was
    fed, when there are any), its bearings the Bearing messages with ``agent == <agent>``,
    the truth the VehicleState messages of the mission's target (from the target's
    own log when there is one, else as received by the agents). Times are made
    relative to the earliest own state of any agent.
    """
    from protocol.log import read_log
    from protocol.messages import Bearing, VehicleState

    rd = Path(run_dir)
    mission = recorded_mission(rd) or load_mission_file(rd / "mission.toml")
    target = mission.target.id
    raw: dict[str, dict[str, list]] = {}
    truth: dict[float, tuple[float, float]] = {}
    for v in mission.agents:
        p = rd / f"{v.id}.mcap"
        if not p.exists():
            continue
        st: dict[float, tuple] = {}
        st_pub: dict[float, tuple] = {}
        br: dict[float, tuple] = {}
        for rec in read_log(p):  # own state / bearing may be logged as input and output
            m = rec.message
            if isinstance(m, VehicleState):
                if m.vehicle == v.id:  # what the core got (local/) beats what it published
                    d = st if rec.topic == local_topic(v.id, LOCAL_OWN_STATE) else st_pub
                    d.setdefault(m.time, (m.time, m.east, m.north, m.heading))
                elif m.vehicle == target:
                    truth.setdefault(m.time, (m.east, m.north))
            elif isinstance(m, Bearing) and m.agent == v.id:
                br.setdefault(m.time, (m.time, m.bearing, m.sigma))
        raw[v.id] = {"st": list((st or st_pub).values()), "br": list(br.values())}
    tp = rd / f"{target}.mcap"
    if tp.exists():
        own = {}
        for rec in read_log(tp):
            m = rec.message
            if isinstance(m, VehicleState) and m.vehicle == target:
                own.setdefault(m.time, (m.east, m.north))
        truth = own or truth
    if not raw:
        raise FileNotFoundError(f"{rd}: no agent logs (<agent>.mcap) of mission {mission.name}")
    if not any(r["st"] for r in raw.values()):
        raise FileNotFoundError(f"{rd}: the agent logs hold no own vehicle state to replay")
    origin = min(min(x[0] for x in r["st"]) for r in raw.values() if r["st"])
    agents = {}
    for aid, r in raw.items():
        st = np.array(sorted(r["st"]), dtype=float).reshape(-1, 4)
        br = np.array(sorted(r["br"]), dtype=float).reshape(-1, 3)
        agents[aid] = AgentInputs(aid, st[:, 0] - origin, st[:, 1:3], st[:, 3],
                                  br[:, 0] - origin, br[:, 1], br[:, 2])
    tt = np.array(sorted((k, *v) for k, v in truth.items()), dtype=float).reshape(-1, 3)
    return RunInputs(rd.name, str(rd), mission, agents, target, tt[:, 0] - origin, tt[:, 1:3],
                     mission_number(mission))


# --------------------------------------------------------------------------- dropouts


def periodic_dropouts(duration: float, length: float, every: float,
                      first: float | None = None) -> list[dict]:
    """Link specs of ``length``-s dropouts on every link at ``first, first + every, ...``
    (``first`` defaults to ``every``); each must leave ``every / 2`` s of run after it
    (room for the recovery)."""
    if length <= 0 or every <= 0:
        raise ValueError("dropout length and period must be > 0")
    start = every if first is None else first
    out = []
    while start + length + every / 2 <= duration + 1e-9:
        out.append({"links": ["*"], "model": "dropout", "params": {},
                    "start": round(start, 6), "duration": float(length)})
        start += every
    return out


def load_schedule(path: str | Path) -> list[dict]:
    """Link specs from a file: TOML (``[[dropout]]`` tables, as in a mission file, or
    ``[[links]]``) or JSON (a list of specs, or ``{"dropout": [...]}``)."""
    p = Path(path)
    text = p.read_text()
    data = json.loads(text) if p.suffix == ".json" else tomllib.loads(text)
    if isinstance(data, dict):
        data = data.get("dropout", data.get("links", []))
    out = []
    for s in data:
        spec = {"links": ["*"], "model": "dropout", "params": {}, **s}
        out.append(spec)
    return out


# --------------------------------------------------------------------------- cores


def agent_config(mission: Mission, agent: str, seed: int) -> AgentConfig:
    """The vehicle config a replay core runs with (:func:`sim.missions.vehicle_config`):
    sensor ``none`` (recorded bearings are fed); no network."""
    data = vehicle_config(mission, agent, seed, sensor="none")
    data["mavlink"] = {"endpoint": "replay"}
    return parse_config(data)


def replay_mission(mission: Mission, filters: Sequence[FilterSpec] | None = None,
                   particles: int | None = None) -> Mission:
    """The mission a replay runs: ``filters`` only (None: all), ``particles`` per PF."""
    return with_particles(with_filters(mission, filters), particles)


def agent_core(mission: Mission, agent: str, seed: int) -> AgentCore:
    """A replay core of ``agent`` running ``mission`` (applied from its first step)."""
    cfg = agent_config(mission, agent, seed)
    return AgentCore(cfg, applied(cfg, mission))


def select_filters(mission: Mission, names: Sequence[str] | None) -> list[FilterSpec]:
    """The mission's filters named in ``names`` (by name or kind), all if None."""
    fs = list(mission.agent.filters)
    if not names:
        return fs
    out = []
    for n in names:
        hit = [f for f in fs if f.name == n] or [f for f in fs if f.kind == n]
        if not hit:
            raise ValueError(f"no filter {n!r} in mission {mission.name} "
                             f"(has {[f.name for f in fs]})")
        out += [f for f in hit if f not in out]
    return out


def agent_seed(seed: int, agent: str) -> int:
    """Per-agent core seed derived from the replay seed (stable across processes)."""
    import zlib

    return (int(seed) * 1_000_003 + zlib.crc32(agent.encode())) % (2**31)


@dataclass
class ReplayResult:
    """Per-tick outputs of every agent's filters."""

    t: np.ndarray  # (T,)
    agents: tuple[str, ...]
    filters: tuple[str, ...]
    kinds: dict[str, str]
    mean: dict[tuple[str, str], np.ndarray] = field(default_factory=dict)  # (T, 2)
    cov: dict[tuple[str, str], np.ndarray] = field(default_factory=dict)  # (T, 2, 2)
    tiled: dict[tuple[str, str], np.ndarray] = field(default_factory=dict)  # (T, 2)
    dropout: dict[tuple[str, str], np.ndarray] = field(default_factory=dict)  # (T,) bool
    pos: dict[str, np.ndarray] = field(default_factory=dict)  # (T, 2) own position
    links: list[dict] = field(default_factory=list)
    wall_s: float = 0.0

    @property
    def simulated_s(self) -> float:
        return float(self.t[-1] - self.t[0]) if self.t.size > 1 else 0.0

    def speed_factor(self) -> float:
        """Simulated seconds per wall second, per agent and filter."""
        n = len(self.agents) * len(self.filters)
        return self.simulated_s * n / self.wall_s if self.wall_s > 0 else float("inf")


Hook = Callable[[str, StepOutput], None]


class Replayer:
    """The replay loop as an object that can be advanced and *forked*.

    ``run_until(k)`` steps every core through ticks ``< k``; ``fork()`` returns an
    independent copy (cores deep-copied, inputs shared), so an evaluation can replay a
    run once and branch off at each dropout start, which gives bit-for-bit the same
    numbers as replaying from the beginning with that dropout (same seeds, same
    inputs, same calls up to the fork).
    """

    def __init__(self, inputs: RunInputs, filters: Sequence[FilterSpec] | None = None, *,
                 links: Sequence[dict] = (), seed: int = 0, particles: int | None = None,
                 duration: float | None = None, on_step: Hook | None = None,
                 on_consensus: Callable[[float, str, str, str, object], None] | None = None
                 ) -> None:
        mission = replay_mission(inputs.mission, filters, particles)
        fs = list(mission.agent.filters)
        self.mission = mission
        self.ids = tuple(sorted(inputs.agents))
        self.cores = {a: agent_core(mission, a, agent_seed(seed, a)) for a in self.ids}
        self.dt = 1.0 / mission.agent.step_hz
        end = inputs.duration if duration is None else min(duration, inputs.duration)
        n = int(math.floor(end / self.dt + 1e-9)) + 1
        ticks = np.round(np.arange(n) * self.dt, 9)
        names = tuple(f.name for f in fs)
        self.res = ReplayResult(ticks, self.ids, names, {f.name: f.kind for f in fs})
        for a in self.ids:
            self.res.pos[a] = np.full((n, 2), np.nan)
            for f in names:
                self.res.mean[a, f] = np.full((n, 2), np.nan)
                self.res.tiled[a, f] = np.full((n, 2), np.nan)
                self.res.cov[a, f] = np.full((n, 2, 2), np.nan)
                self.res.dropout[a, f] = np.zeros(n, dtype=bool)
        self.keys = Keys(mission.prefix)
        self.queues = {a: _events(inputs, a) for a in self.ids}  # shared by forks
        self.heads = dict.fromkeys(self.ids, 0)
        self.k = 0
        self.on_step, self.on_consensus = on_step, on_consensus
        self.add_links(links)

    @property
    def n(self) -> int:
        return int(self.res.t.size)

    def tick_of(self, t: float) -> int:
        """Index of the first tick at or after ``t`` (clipped to the run)."""
        return int(min(max(math.ceil(t / self.dt - 1e-9), 0), self.n))

    def add_links(self, specs: Sequence[dict], now: float = 0.0) -> None:
        """Hand link specs (``start`` relative to ``now``) to every core."""
        for c in self.cores.values():
            for spec in specs:
                c.on_link_spec(now, spec)
        self.res.links.extend(dict(s, start=float(s.get("start", 0.0)) + now) for s in specs)

    def fork(self) -> Replayer:
        """An independent copy at the current tick."""
        import copy

        new = copy.copy(self)
        new.cores = copy.deepcopy(self.cores)
        new.heads = dict(self.heads)
        r = self.res
        new.res = ReplayResult(r.t, r.agents, r.filters, r.kinds,
                               {k: v.copy() for k, v in r.mean.items()},
                               {k: v.copy() for k, v in r.cov.items()},
                               {k: v.copy() for k, v in r.tiled.items()},
                               {k: v.copy() for k, v in r.dropout.items()},
                               {k: v.copy() for k, v in r.pos.items()},
                               list(r.links), 0.0)
        return new

    def run_until(self, k_end: int | None = None) -> ReplayResult:
        """Step ticks ``self.k .. k_end - 1`` (to the end if None)."""
        res, ids, cores = self.res, self.ids, self.cores
        k_end = self.n if k_end is None else min(int(k_end), self.n)
        t0 = time.perf_counter()
        for k in range(self.k, k_end):
            t = float(res.t[k])
            for a in ids:
                q, i, core = self.queues[a], self.heads[a], cores[a]
                while i < len(q) and q[i][0] <= t + 1e-9:
                    _feed(core, self.keys, q[i])
                    i += 1
                self.heads[a] = i
            outs = {a: cores[a].step(t) for a in ids}
            for a, out in outs.items():
                if self.on_step is not None:
                    self.on_step(a, out)
                if not out.ready:
                    continue
                res.pos[a][k] = out.own_pos
                for fo in out.filters:
                    e = fo.estimate
                    res.mean[a, fo.name][k] = e.mean
                    res.tiled[a, fo.name][k] = e.tiled_mean
                    res.cov[a, fo.name][k] = e.cov
                    res.dropout[a, fo.name][k] = fo.dropout
                    if fo.gossip is None:
                        continue
                    for b in ids:
                        if b != a:
                            v = cores[b].on_consensus(t, a, fo.key, fo.gossip)
                            if self.on_consensus is not None:
                                self.on_consensus(t, a, b, fo.name, v)
        self.k = max(self.k, k_end)
        res.wall_s += time.perf_counter() - t0
        return res


def replay(inputs: RunInputs, filters: Sequence[FilterSpec] | None = None, *,
           links: Sequence[dict] = (), seed: int = 0, particles: int | None = None,
           duration: float | None = None, on_step: Hook | None = None,
           on_consensus: Callable[[float, str, str, str, object], None] | None = None
           ) -> ReplayResult:
    """Replay ``inputs`` through one :class:`AgentCore` per agent (see module doc).

    ``on_step(agent, out)`` sees every StepOutput; ``on_consensus(t, sender, receiver,
    filter, verdict)`` every offered consensus message (``pfleet generate`` records
    them).
    """
    r = Replayer(inputs, filters, links=links, seed=seed, particles=particles,
                 duration=duration, on_step=on_step, on_consensus=on_consensus)
    return r.run_until()


def _events(inputs: RunInputs, agent: str) -> list[tuple]:
    """``(t, order, topic, message)`` inputs of ``agent``'s core, time-sorted (stable).

    The messages are what the live agent would have received or recorded (own state
    on ``local/<agent>/own_state``, peers' and the target's states on their mesh keys,
    bearings on ``local/<agent>/bearing`` with the own position of their time), so
    :func:`agent.feed.feed` / :func:`agent.feed.feed_local` apply them exactly as live.
    Synthesised states carry lat/lon 0 (the core uses east/north only).
    """
    keys = Keys(inputs.mission.prefix)
    roles = {inputs.target: "target", **dict.fromkeys(inputs.agents, "agent")}

    def state(vid: str, t: float, p: np.ndarray, heading: float = 0.0) -> VehicleState:
        return VehicleState(vid, roles[vid], t, float(p[0]), float(p[1]), 0.0, 0.0, heading)

    ev: list[tuple] = []
    a = inputs.agents[agent]
    own = local_topic(agent, LOCAL_OWN_STATE)
    for t, p, h in zip(a.state_t, a.state_pos, a.state_heading, strict=True):
        ev.append((float(t), 0, own, state(agent, float(t), p, float(h))))
    for other, b in inputs.agents.items():
        if other != agent:
            for t, p in zip(b.state_t, b.state_pos, strict=True):
                ev.append((float(t), 1, keys.state(other), state(other, float(t), p)))
    for t, p in zip(inputs.target_t, inputs.target_pos, strict=True):
        ev.append((float(t), 2, keys.state(inputs.target), state(inputs.target, float(t), p)))
    bear = local_topic(agent, LOCAL_BEARING)
    # a bearing is applied at the own position the core holds then: the last own state
    # at or before it (own states sort before bearings of the same time)
    last = np.searchsorted(a.state_t, a.bear_t, side="right") - 1
    for t, br, sg, k in zip(a.bear_t, a.bearing, a.sigma, last, strict=True):
        if k < 0:
            continue  # no own position yet: the core would refuse it
        e, n = (float(x) for x in a.state_pos[k])
        ev.append((float(t), 3, bear, Bearing(agent, float(t), float(br), float(sg), e, n)))
    ev.sort(key=lambda e: (e[0], e[1]))
    return ev


def _feed(core: AgentCore, keys: Keys, e: tuple) -> None:
    t, _order, topic, msg = e
    local = local_topic(core.id, "")
    if topic.startswith(local):
        feed_local(core, topic[len(local):], msg, t)
    else:
        feed(core, keys, topic, msg, t)


# --------------------------------------------------------------------------- output


def save(out_dir: str | Path, inputs: RunInputs, res: ReplayResult, meta: dict) -> Path:
    """Write ``replay.npz`` and ``replay.json`` into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    arrays: dict[str, np.ndarray] = {"t": res.t, "truth": inputs.truth_at(res.t)}
    for a in res.agents:
        arrays[f"{a}/pos"] = res.pos[a]
        for f in res.filters:
            for key, d in (("mean", res.mean), ("cov", res.cov), ("tiled", res.tiled),
                           ("dropout", res.dropout)):
                arrays[f"{a}/{f}/{key}"] = d[a, f]
    np.savez_compressed(out / "replay.npz", **arrays)
    doc = {
        "run": inputs.path or inputs.name,
        "mission": inputs.mission.name,
        "agents": list(res.agents),
        "filters": {f: res.kinds[f] for f in res.filters},
        "links": res.links,
        "ticks": int(res.t.size),
        "simulated_s": res.simulated_s,
        "wall_s": round(res.wall_s, 3),
        "speed_factor_per_agent_filter": round(res.speed_factor(), 1),
        **meta,
    }
    (out / "replay.json").write_text(json.dumps(doc, indent=1) + "\n")
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="pfleet replay",
        description="Replay a recorded run's inputs through the agent core (all agents "
        "together, consensus exchanged in simulated time), with dropout injected.",
    )
    p.add_argument("run_dir", help="run directory (mission.toml + <agent>.mcap)")
    p.add_argument("--filters", nargs="+", metavar="NAME",
                   help="filters to run, by name or kind (default: the mission's)")
    p.add_argument("--dropout", type=float, metavar="SECONDS",
                   help="inject dropouts of this length (needs --every)")
    p.add_argument("--every", type=float, metavar="SECONDS",
                   help="period of the injected dropouts (first at this time)")
    p.add_argument("--dropout-schedule", metavar="FILE",
                   help="link specs to inject: TOML [[dropout]] (as a mission) or JSON list")
    p.add_argument("--seed", type=int, default=0, help="seed of the cores (default 0)")
    p.add_argument("--particles", type=int, help="override the particle count")
    p.add_argument("--duration", type=float, help="replay only the first SECONDS")
    p.add_argument("--as-recorded", action="store_true",
                   help="instead: replay every agent's own log through its core as it ran "
                        "(recorded config, missions, inputs) and report whether the "
                        "estimates are the recorded ones bit for bit (sim/asrecorded.py)")
    p.add_argument("--out", required=True, help="output directory")
    add_log_level(p, "WARNING")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.log_level)
    if (args.dropout is None) != (args.every is None):
        print("pfleet replay: --dropout and --every go together", file=sys.stderr)
        return EXIT_USAGE
    if args.dropout is not None and args.dropout_schedule:
        print("pfleet replay: --dropout/--every or --dropout-schedule, not both",
              file=sys.stderr)
        return EXIT_USAGE
    if args.as_recorded:
        return _as_recorded(args)
    try:
        inputs = load_run(args.run_dir)
        filters = select_filters(inputs.mission, args.filters)
        dur = inputs.duration if args.duration is None else min(args.duration, inputs.duration)
        if args.dropout is not None:
            links = periodic_dropouts(dur, args.dropout, args.every)
        elif args.dropout_schedule:
            links = load_schedule(args.dropout_schedule)
        else:
            links = []
        res = replay(inputs, filters, links=links, seed=args.seed, particles=args.particles,
                     duration=args.duration)
    except (OSError, ValueError) as e:  # no such run, a bad log / mission / option
        print(f"pfleet replay: {e}", file=sys.stderr)
        return EXIT_USAGE
    save(args.out, inputs, res, {"seed": args.seed, "particles": args.particles})
    print(f"replayed {res.simulated_s:.0f} s x {len(res.agents)} agents x "
          f"{len(res.filters)} filters in {res.wall_s:.1f} s: "
          f"{res.speed_factor():.0f}x real time per agent and filter -> {args.out}")
    return 0


def _as_recorded(args: argparse.Namespace) -> int:
    from sim.asrecorded import run

    if args.dropout is not None or args.dropout_schedule or args.filters or args.particles \
            or args.duration is not None:
        print("pfleet replay: --as-recorded replays the run as it ran (no dropout, filter, "
              "particle or duration options)", file=sys.stderr)
        return EXIT_USAGE
    try:
        s = run(args.run_dir, args.out)
    except (OSError, ValueError) as e:
        print(f"pfleet replay: {e}", file=sys.stderr)
        return EXIT_USAGE
    for agent, a in s["agents"].items():
        for f, v in a["filters"].items():
            verdict = "identical" if v["identical"] else "DIFFERENT"
            print(f"{agent} {f}: {v['replayed']} estimates replayed, {v['recorded']} "
                  f"recorded: {verdict}")
    print(f"as recorded: {'bit for bit' if s['identical'] else 'NOT identical'} -> {args.out}")
    return 0 if s["identical"] else 1


__all__ = ["RunInputs", "AgentInputs", "ReplayResult", "load_run", "replay", "main"]

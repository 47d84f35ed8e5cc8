"""``pfleet generate``: a synthetic run of a mission in the recorded format, no network.

What a lake run records, produced in one process and in simulated time (the paper's
field test, Noh et al. "Experiments": agents and a target on waypoint/station-keeping
controllers, the ground truth published by every vehicle, DoA bearings simulated from
the target's ground truth with added noise):

* vehicle kinematics: :class:`sim.usv.Autopilot` flies each vehicle's plan
  (:func:`basestation.plan.plan_commands` compiled into autopilot mission items);
  when ``--duration`` is longer than a plan, the plan's movement is flown again from
  its start (mission 1's target keeps going back and forth for 10 minutes);
* vehicle states sampled every step; published at the mission's ``state_hz`` (5 Hz);
* bearings: :class:`agent.sensor.SimulatedDoa` at ``bearing_hz`` from the latest
  published target state (as a live agent does), noise ``sigma`` of the mission;
* the recording: one MCAP per vehicle (``RUN_DIR/<id>.mcap``), ``mission.toml``,
  written with :mod:`protocol.log` as the live agent process records (see
  :func:`write_run` for the topics).

Deterministic: the same mission, duration, agents and seed give the same run.
"""

from __future__ import annotations

import argparse
import math
import shutil
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from agent.clitools import EXIT_USAGE, add_log_level, deprecated_alias, setup_logging
from agent.mission import Mission, Vehicle
from agent.sensor import SimulatedDoa
from basestation.plan import FollowWaypoints, StationKeep, expected_duration, plan_commands
from protocol.topics import LOCAL_OWN_STATE, LOCAL_STEP, local_topic
from sim.usv import Autopilot, ItemKind, MissionItem, UsvParams

#: seconds of sub-tick the sensor uses to be "due" at the tick (float slack)
_EPS = 1e-9


@dataclass
class Track:
    """A vehicle's true state at every step, local frame and WGS-84."""

    vehicle: str
    role: str
    t: np.ndarray  # (N,)
    pos: np.ndarray  # (N, 2) east/north metres
    heading: np.ndarray  # (N,) compass rad
    vel: np.ndarray  # (N, 2) m/s east/north
    lat: np.ndarray  # (N,) deg
    lon: np.ndarray  # (N,) deg


@dataclass
class Bearings:
    """An agent's simulated DoA readings (global bearings) and where they were taken."""

    agent: str
    t: np.ndarray  # (K,)
    bearing: np.ndarray  # (K,) global math rad
    sigma: np.ndarray  # (K,) rad
    pos: np.ndarray  # (K, 2) agent position at the reading
    heading: np.ndarray  # (K,) compass rad


@dataclass
class SimRun:
    """Everything a synthetic run records (before it is written to MCAP)."""

    mission: Mission
    duration: float
    seed: int
    agents: tuple[str, ...]
    target: str
    tracks: dict[str, Track] = field(default_factory=dict)  # every step (step_hz)
    bearings: dict[str, Bearings] = field(default_factory=dict)
    state_every: int = 2  # published states: every this many steps (state_hz)

    def published(self, vehicle: str) -> np.ndarray:
        """Indices of ``tracks[vehicle]`` that were published (``state_hz``)."""
        return np.arange(0, self.tracks[vehicle].t.size, self.state_every)


def mission_items(vehicle: Vehicle, duration: float) -> list[MissionItem]:
    """Autopilot mission items for a vehicle's plan, its movement repeated to fill
    ``duration`` seconds (nominal speeds); ends with station keeping."""
    cmds = plan_commands(vehicle)
    final = cmds[-1] if isinstance(cmds[-1], StationKeep) and cmds[-1].duration is None else None
    cycle = cmds[:-1] if final is not None else cmds
    here = vehicle.start
    nominal = 0.0
    for c in cycle:
        nominal += expected_duration(c, here) or 0.0
        here = c.end if isinstance(c, FollowWaypoints) else (c.east, c.north)
    moves = any(isinstance(c, FollowWaypoints) for c in cycle)
    reps = max(1, math.ceil(duration / nominal) + 1) if moves and nominal > 0 else 1
    items: list[MissionItem] = []
    speed = None
    for _ in range(reps):
        for c in cycle:
            if isinstance(c, StationKeep):
                items.append(MissionItem(ItemKind.WAYPOINT, c.east, c.north,
                                         hold_s=c.duration or 0.0, accept_radius=c.radius))
                continue
            for w in c.waypoints:
                if w.speed != speed:
                    items.append(MissionItem(ItemKind.CHANGE_SPEED, speed=w.speed))
                    speed = w.speed
                items.append(MissionItem(ItemKind.WAYPOINT, w.east, w.north,
                                         accept_radius=w.accept_radius))
    if final is not None:
        items.append(MissionItem(ItemKind.LOITER_UNLIM, final.east, final.north,
                                 accept_radius=final.radius, loiter_radius=final.radius))
    return items


def bearing_sigma(mission: Mission) -> float:
    """The mission's DoA noise standard deviation in radians."""
    return math.radians(mission.agent.sigma_deg)


def _autopilot(v: Vehicle, mission: Mission, duration: float, seed: int) -> Autopilot:
    ap = Autopilot(UsvParams(seed=seed), mission.frame, v.start[0], v.start[1],
                   math.radians(v.heading_deg))
    ap.load_mission(mission_items(v, duration))
    ap.arm(True)
    ap.start_mission(0)
    return ap


def simulate(mission: Mission, duration: float, agents: int | None = 2,
             seed: int = 0) -> SimRun:
    """Fly the mission for ``duration`` s with its first ``agents`` agents (None: all).

    Simulated time advances in ticks of ``1 / step_hz``; states are sampled every
    ``1 / state_hz`` and bearings every ``1 / bearing_hz`` (both multiples of the
    tick at the default rates).
    """
    if not (duration > 0 and math.isfinite(duration)):
        raise ValueError(f"duration must be > 0, got {duration}")
    all_agents = mission.agents
    k = len(all_agents) if agents is None else int(agents)
    if not 1 <= k <= len(all_agents):
        raise ValueError(f"mission {mission.name} has {len(all_agents)} agents, asked for {k}")
    chosen = all_agents[:k]
    target = mission.target
    ss = np.random.SeedSequence(seed)
    seeds = ss.spawn(2 * len(chosen) + 1)
    vehicles = [target, *chosen]
    aps = {v.id: _autopilot(v, mission, duration, int(seeds[i].generate_state(1)[0]))
           for i, v in enumerate(vehicles)}
    ap_params = mission.agent
    sensors = {
        a.id: SimulatedDoa(bearing_sigma(mission), ap_params.bearing_hz,
                           np.random.default_rng(seeds[len(vehicles) + i]))
        for i, a in enumerate(chosen)
    }
    tick = 1.0 / ap_params.step_hz
    n_ticks = int(round(duration / tick))
    state_every = max(1, int(round(ap_params.step_hz / ap_params.state_hz)))
    rec: dict[str, list] = {v.id: [] for v in vehicles}
    brec: dict[str, list] = {a.id: [] for a in chosen}
    truth_pub: tuple[float, np.ndarray] | None = None
    for i in range(n_ticks + 1):
        t = round(i * tick, 9)
        if i:
            for ap in aps.values():
                ap.step(tick)
        for v in vehicles:
            s = aps[v.id].state
            p = aps[v.id].params
            rec[v.id].append((t, s.east, s.north, s.heading,
                              s.speed * math.sin(s.heading) + p.current_east,
                              s.speed * math.cos(s.heading) + p.current_north))
        if i % state_every == 0:
            st = aps[target.id].state
            truth_pub = (t, np.array([st.east, st.north]))
        for a in chosen:
            s = aps[a.id].state
            own = np.array([s.east, s.north])
            r = sensors[a.id].sample(t, own, s.heading, truth_pub[1], truth_pub[0])
            if r is not None:
                brec[a.id].append((t, r.bearing, r.sigma, s.east, s.north, s.heading))
    run = SimRun(mission, float(duration), int(seed), tuple(a.id for a in chosen), target.id,
                 state_every=state_every)
    for v in vehicles:
        arr = np.array(rec[v.id], dtype=float)
        lat, lon = mission.frame.to_latlon(arr[:, 1], arr[:, 2])
        run.tracks[v.id] = Track(v.id, v.role, arr[:, 0], arr[:, 1:3], arr[:, 3], arr[:, 4:6],
                                 np.asarray(lat), np.asarray(lon))
    for a in chosen:
        arr = np.array(brec[a.id], dtype=float).reshape(-1, 6)
        run.bearings[a.id] = Bearings(a.id, arr[:, 0], arr[:, 1], arr[:, 2], arr[:, 3:5],
                                      arr[:, 5])
    return run


# --------------------------------------------------------------------------- recording


def _ns(t: float) -> int:
    return int(round(t * 1e9))


def _state_msg(tr: Track, i: int):
    from protocol.messages import VehicleState

    return VehicleState(tr.vehicle, tr.role, float(tr.t[i]), float(tr.pos[i, 0]),
                        float(tr.pos[i, 1]), float(tr.lat[i]), float(tr.lon[i]),
                        float(tr.heading[i]), float(tr.vel[i, 0]), float(tr.vel[i, 1]), fix=3)


def write_run(run_dir: str | Path, sim: SimRun, mission_file: str | Path,
              with_filters: bool = True, seed: int | None = None,
              particles: int | None = None, start: float = 0.0) -> Path:
    """Record ``sim`` into ``run_dir`` as live processes would (``agent/feed.py`` topics).

    Per agent ``<id>.mcap``: inputs ``local/<id>/own_state`` (every step),
    ``P/<other>/state`` (peers and target, ``state_hz``), ``local/<id>/step``; outputs
    ``P/<id>/state`` and ``P/<id>/bearing`` (the simulated DoA readings the filters
    used). ``with_filters``: the agents' cores are run (:func:`sim.replay.replay`, all
    agents together) and their ``P/<id>/filter/<f>/estimate`` and gossip
    (``particles`` / ``tiles``, sent and received) are recorded too. The target's
    ``<t>.mcap`` holds its published states. Plus ``mission.toml`` (a copy).

    ``start``: Unix time of simulation time 0. Every record's log time and every
    message's ``time`` is ``start + t``, so a viewer shows the run at a real date
    (``pfleet generate`` passes the time it runs; 0, the default here, keeps the bare
    simulation clock). Readers that replay a run subtract its first time.
    """
    import dataclasses

    from agent.publish import gossip_message
    from protocol.keys import Keys
    from protocol.log import LogWriter
    from protocol.messages import Bearing, Estimate, TileMessage
    from sim.replay import Replayer, inputs_from_sim

    out = Path(run_dir)
    out.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(mission_file, out / "mission.toml")
    keys = Keys(sim.mission.prefix)
    meta = {"generator": "pfleet generate", "mission": sim.mission.name,
            "duration_s": str(sim.duration), "seed": str(sim.seed), "clock": "simulation",
            "start": repr(float(start))}
    logs = {v: LogWriter(out / f"{v}.mcap", metadata={**meta, "vehicle": v},
                         flush_interval=30.0)
            for v in (*sim.agents, sim.target)}

    class _Shifted:
        """A vehicle's writer that puts its records ``start`` s later (log and message time)."""

        def __init__(self, w: LogWriter) -> None:
            self.w = w

        def write(self, topic: str, payload, log_time_ns: int) -> None:
            if start and hasattr(payload, "time"):
                payload = dataclasses.replace(payload, time=payload.time + start)
            if start and isinstance(payload, dict) and "t_ns" in payload:
                payload = {**payload, "t_ns": payload["t_ns"] + shift_ns}
            self.w.write(topic, payload, log_time_ns + shift_ns)

        def close(self) -> None:
            self.w.close()

    shift_ns = _ns(start)
    writers = {v: _Shifted(w) for v, w in logs.items()}
    try:
        for v, tr in sim.tracks.items():  # published states, and received by the agents
            for i in sim.published(v):
                msg = _state_msg(tr, i)
                ns = _ns(tr.t[i])
                writers[v].write(keys.state(v), msg, ns)
                for a in sim.agents:
                    if a != v:
                        writers[a].write(keys.state(v), msg, ns)
        for a in sim.agents:
            tr, b, w = sim.tracks[a], sim.bearings[a], writers[a]
            for i in range(tr.t.size):  # own state fed to the core every step
                t = float(tr.t[i])
                w.write(local_topic(a, LOCAL_OWN_STATE), _state_msg(tr, i), _ns(t))
                w.write(local_topic(a, LOCAL_STEP), {"t_ns": _ns(t)}, _ns(t))
            for j in range(b.t.size):
                w.write(keys.bearing(a), Bearing(a, float(b.t[j]), float(b.bearing[j]),
                                                 float(b.sigma[j]), float(b.pos[j, 0]),
                                                 float(b.pos[j, 1]), heading=float(b.heading[j])),
                        _ns(b.t[j]))
        if with_filters:
            pending: dict = {}  # (sender, filter) -> this step's gossip payload

            def gossip_msg(t, sender, fname, payload):
                if isinstance(payload, tuple):
                    g = rp.cores[sender].estimator(fname).grid
                    return keys.tiles(sender, fname), TileMessage(
                        sender, fname, t, tuple(g.origin), g.side, g.shape,
                        np.asarray(payload[0], np.uint32), np.asarray(payload[1], np.float32))
                est = rp.cores[sender].estimator(fname)  # pf, pf-spread, pf-fused
                return keys.particles(sender, fname), gossip_message(est, sender, fname, t,
                                                                     payload)

            def on_step(agent, step):
                if not step.ready:
                    return
                for fo in step.filters:
                    if fo.gossip is not None:
                        pending[(agent, fo.name)] = fo.gossip
                    writers[agent].write(keys.estimate(agent, fo.name), Estimate.from_estimator(
                        agent, fo.name, step.t, fo.estimate), _ns(step.t))

            def on_consensus(t, sender, receiver, fname, verdict):
                key, msg = gossip_msg(t, sender, fname, pending[(sender, fname)])
                if receiver == sender_first[sender]:
                    writers[sender].write(key, msg, _ns(t))
                writers[receiver].write(key, msg, _ns(t))

            sender_first = {a: next(b for b in sim.agents if b != a) for a in sim.agents}
            rp = Replayer(inputs_from_sim(sim), seed=sim.seed if seed is None else seed,
                          particles=particles, on_step=on_step, on_consensus=on_consensus)
            rp.run_until()
    finally:
        for w in writers.values():
            w.close()
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="pfleet generate",
        description="Synthesise a recorded run of a mission in one process: vehicle "
        "kinematics (sim/usv.py) flying the mission plans, simulated DoA bearings, no "
        "network. Writes RUN_DIR/<vehicle>.mcap and RUN_DIR/mission.toml.",
    )
    p.add_argument("--mission", metavar="N|FILE",
                   help="one of the paper's missions 1-4 (sim/missions/missionN.toml) or a "
                        "mission file")
    deprecated_alias(p, "--mission-file", "--mission", "mission")
    p.add_argument("--duration", type=float, required=True, metavar="S",
                   help="seconds of simulated time (plans are repeated to fill it)")
    p.add_argument("--agents", type=int, default=2, metavar="K",
                   help="use the mission's first K agents (default 2, as in the paper)")
    p.add_argument("--seed", type=int, default=0, help="seed (sensor noise, cores)")
    p.add_argument("--inputs-only", action="store_true",
                   help="record only what the cores consume (no estimates/gossip): faster")
    p.add_argument("--particles", type=int, help="particle count of the recorded filters")
    p.add_argument("--run-dir", dest="run_dir", metavar="DIR",
                   help="run directory to write")
    deprecated_alias(p, "--out", "--run-dir", "run_dir")
    add_log_level(p, "WARNING")
    p.add_argument("--start", default="now", metavar="UNIX_S|now",
                   help="Unix time of the run's t = 0 (default now, whole seconds; 0: the "
                        "bare simulation clock, which viewers show as 1970)")
    return p


def _start(text: str) -> float:
    """``--start``: ``now`` or Unix seconds (>= 0)."""
    import time

    if text == "now":
        return float(int(time.time()))
    try:
        v = float(text)
    except ValueError:
        v = -1.0
    if not (v >= 0 and math.isfinite(v)):
        raise ValueError(f"--start: expected 'now' or Unix seconds >= 0, got {text!r}")
    return v


def main(argv: list[str] | None = None) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    for need, flag in ((args.mission, "--mission"), (args.run_dir, "--run-dir")):
        if need is None:
            p.error(f"the following arguments are required: {flag}")
    setup_logging(args.log_level)
    from agent.mission import load as load_mission_file
    from sim import missions

    m = str(args.mission)
    try:
        path = missions.path(int(m)) if m.isdigit() else Path(m)
        mission = load_mission_file(path)
        start = _start(args.start)
    except (OSError, ValueError) as e:
        print(f"pfleet generate: {e}", file=sys.stderr)
        return EXIT_USAGE
    try:
        sim = simulate(mission, args.duration, args.agents, args.seed)
        write_run(args.run_dir, sim, path, with_filters=not args.inputs_only,
                  particles=args.particles, start=start)
    except ValueError as e:
        print(f"pfleet generate: {e}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as e:
        print(f"pfleet generate: {e}", file=sys.stderr)
        return 1
    print(f"{mission.name}: {args.duration:g} s, agents {', '.join(sim.agents)}, "
          f"target {sim.target} -> {args.run_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

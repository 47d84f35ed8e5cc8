"""Integration: real `pfleet agent` processes on 127.0.0.1 with `pfleet vehicle-sim`s.

One fleet per module (two agents a1, a2 + target t, each with its own vehicle
simulator over MAVLink UDP; Zenoh peers on explicit tcp/127.0.0.1 endpoints, multicast
scouting off) shared by the tests below, which run in file order: the last ones kill
the processes. A probe session in the test process watches estimates, health and acks.
"""

from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import msgpack
import numpy as np
import pytest

from agent.config import core_document, load_config
from agent.geo import LocalFrame
from agent.mission_cache import load_cached, store
from agent.replaylog import recorded_config, replay
from protocol.codec import to_wire
from protocol.inbox import Inbox
from protocol.keys import Keys
from protocol.log import read_log, scan_log
from protocol.mesh import Mesh
from protocol.messages import (
    CommandAck,
    Estimate,
    Health,
    LinkCommand,
    Mission,
    ParticleSubset,
    VehicleCommand,
    VehicleState,
)
from tests.fleetdoc import mission_doc

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parent.parent
DATUM = (41.73, -71.32)
START = {"a1": (-40.0, 0.0), "a2": (40.0, 0.0), "t": (10.0, 60.0)}
TARGET = np.array(START["t"])
FILTERS = ("pf-spread", "pf", "bayes")


def _free_ports(n: int, kind: int) -> list[int]:
    socks, ports = [], []
    for _ in range(n):
        s = socket.socket(socket.AF_INET, kind)
        s.bind(("127.0.0.1", 0))
        socks.append(s)
        ports.append(s.getsockname()[1])
    for s in socks:
        s.close()
    return ports


def _config(vid: str, zport: dict[str, int], mport: int, run_dir: Path) -> str:
    """The vehicle config in the field form: the vehicle only (the mission comes apart)."""
    role = "target" if vid == "t" else "agent"
    others = [f'"tcp/127.0.0.1:{p}"' for v, p in zport.items() if v != vid]
    return f"""
seed = {dict(a1=11, a2=12, t=13)[vid]}
run_dir = "{run_dir}"
[vehicle]
id = "{vid}"
role = "{role}"
[mavlink]
endpoint = "udpout:127.0.0.1:{mport}"
[zenoh]
listen = ["tcp/127.0.0.1:{zport[vid]}"]
connect = [{", ".join(others)}]
multicast_scouting = false
"""


def _mission(version: int, pf: dict | None = None) -> Mission:
    """The fleet's mission; ``pf`` overrides the "pf" filter's params."""
    filters = [
        {"name": "pf-spread", "kind": "pf-spread", "params": {"num_particles": 600}},
        {"name": "pf", "kind": "pf", "params": pf or {"num_particles": 600}},
        {"name": "bayes", "kind": "bayes", "gossip_hz": 1.0, "params": {"tile_side": 1.5}},
    ]
    doc = mission_doc(DATUM, START, filters, name="live", gossip_hz=4.0)
    return Mission("live", version, doc)


class Probe:
    """The test's own Zenoh session: latest estimates, every health message, acks."""

    def __init__(self, mesh: Mesh) -> None:
        self.mesh, self.keys = mesh, mesh.keys
        self.inbox = Inbox(maxlen=100_000)
        for key in (self.keys.estimate(), self.keys.health(), self.keys.ack(), self.keys.state()):
            mesh.subscribe(key, self.inbox)
        self.estimates: dict[tuple[str, str], Estimate] = {}
        self.health: dict[str, list[Health]] = {}
        self.acks: dict[str, CommandAck] = {}
        self.states: dict[str, VehicleState] = {}
        self._pubs: dict[str, object] = {}

    def pump(self) -> None:
        for item in self.inbox.drain():
            m = item.message
            if isinstance(m, Estimate):
                self.estimates[(m.agent, m.filter)] = m
            elif isinstance(m, Health):
                self.health.setdefault(m.process, []).append(m)
            elif isinstance(m, CommandAck):
                self.acks[m.command_id] = m
            elif isinstance(m, VehicleState):
                self.states[m.vehicle] = m

    def wait(self, cond: Callable[[], bool], timeout: float, what: str) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.pump()
            if cond():
                return
            time.sleep(0.05)
        raise AssertionError(f"timed out after {timeout} s waiting for {what}")

    def put(self, key: str, data: bytes | object, command: bool = True) -> None:
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = self.mesh.publisher(key, command=command)
        pub.put(data)  # type: ignore[attr-defined]

    def command(self, key: str, msg: object, timeout: float = 5.0) -> CommandAck:
        cid = msg.command_id  # type: ignore[attr-defined]
        self.put(key, msg)
        self.wait(lambda: cid in self.acks, timeout, f"ack of {cid}")
        return self.acks[cid]

    def mission(self, vid: str, msg: Mission, timeout: float = 10.0) -> CommandAck:
        """Send a mission to ``vid`` (re-sent every second, as the base station does)."""
        self.acks.pop(msg.mission_id, None)
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.put(self.keys.mission(vid), msg)
            try:
                self.wait(lambda: msg.mission_id in self.acks, 1.0, "mission ack")
            except AssertionError:
                continue
            return self.acks[msg.mission_id]
        raise AssertionError(f"no ack of the mission from {vid}")

    def next_health(self, vid: str, timeout: float = 4.0) -> Health:
        n = len(self.health.get(vid, []))
        self.wait(lambda: len(self.health.get(vid, [])) > n, timeout, f"health of {vid}")
        return self.health[vid][-1]


class Fleet:
    def __init__(self, root: Path) -> None:
        self.root = root
        self.run_dir = root / "run"
        self.procs: dict[str, subprocess.Popen] = {}
        self.configs: dict[str, Path] = {}
        self._files: list = []

    def spawn(self, name: str, args: list[str]) -> subprocess.Popen:
        out = open(self.root / f"{name}.log", "wb")  # noqa: SIM115 (closed in stop())
        self._files.append(out)
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        p = subprocess.Popen([sys.executable, *args], stdout=out, stderr=subprocess.STDOUT,
                             env=env, cwd=self.root)
        self.procs[name] = p
        return p

    def stop(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.terminate()
        for p in self.procs.values():
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=5)
        for f in self._files:
            f.close()

    def log_text(self, name: str) -> str:
        return (self.root / f"{name}.log").read_text(errors="replace")


@pytest.fixture(scope="module")
def fleet(tmp_path_factory) -> Iterator[tuple[Fleet, Probe]]:
    root = tmp_path_factory.mktemp("fleet")
    f = Fleet(root)
    zport = dict(zip(("a1", "a2", "t", "probe"), _free_ports(4, socket.SOCK_STREAM), strict=True))
    mport = dict(zip(("a1", "a2", "t"), _free_ports(3, socket.SOCK_DGRAM), strict=True))
    frame = LocalFrame(*DATUM)
    try:
        for vid in ("a1", "a2", "t"):
            lat, lon = frame.to_latlon(*START[vid])
            f.spawn(f"sim_{vid}", ["-m", "sim.vehicle_sim", "--id", vid, "--mavlink",
                                   f"udpin:127.0.0.1:{mport[vid]}", "--lat", f"{lat:.9f}",
                                   "--lon", f"{lon:.9f}"])
        agents = {v: p for v, p in zport.items() if v != "probe"}
        for vid in ("t", "a1", "a2"):
            cfg = root / f"{vid}.toml"
            cfg.write_text(_config(vid, agents, mport[vid], f.run_dir))
            f.configs[vid] = cfg
            if vid != "a2":  # t and a1 start from a cached mission, a2 gets it on the mesh
                store(load_config(cfg).mission_cache_path, _mission(1))
            f.spawn(vid, ["-m", "pfleet_cli", "agent", "--config", str(cfg)])
        spec = {"listen": [f"tcp/127.0.0.1:{zport['probe']}"],
                "connect": [f"tcp/127.0.0.1:{p}" for p in agents.values()],
                "multicast_scouting": False}
        with Mesh(spec, Keys("pfleet")) as mesh:
            probe = Probe(mesh)
            # a2 has no mission yet: it publishes health (no mission, no filters) and waits
            waiting = probe.next_health("a2", 20.0)
            assert waiting.mission == {} and waiting.filters == {}
            assert waiting.counters.get("steps", 0) == 0
            ack = probe.mission("a2", _mission(1), 20.0)
            assert ack.ok and ack.detail == "mission live v1 applied at the next step", ack
            probe.wait(lambda: all((a, "pf") in probe.estimates for a in ("a1", "a2")), 20.0,
                       "first estimates of both agents")
            yield f, probe
    finally:
        f.stop()


def _errors(probe: Probe) -> dict[tuple[str, str], float]:
    return {k: float(np.hypot(*(e.mean - TARGET))) for k, e in probe.estimates.items()}


def test_both_agents_converge_on_the_target_for_every_filter(fleet):
    _, probe = fleet
    wanted = [(a, f) for a in ("a1", "a2") for f in FILTERS]

    def converged() -> bool:
        errs = _errors(probe)
        # 2 deg bearings, 80 m baseline, ~70 m range: the fix is good to ~2-3 m; 6 m
        # still says "on the target" when the area is 200 m x 140 m.
        return all(k in errs and errs[k] < 6.0 for k in wanted)

    probe.wait(converged, 20.0, f"all estimates within 6 m: {_errors(probe)}")
    h = probe.next_health("a1")
    assert h.counters.get("consensus_in.particles", 0) > 0
    assert h.counters.get("consensus.applied", 0) > 0
    assert set(h.filters) == set(FILTERS)
    assert h.mavlink_age is not None and h.mavlink_age < 2.0
    # Health names the applied mission and every filter's effective parameters
    assert h.mission == {"name": "live", "id": "live", "version": 1}
    assert h.filters["pf"]["num_particles"] == 600 and h.filters["pf"]["r_max"] == 0.8
    assert h.filters["bayes"]["gossip_hz"] == 1.0 and h.filters["pf"]["gossip_hz"] == 4.0


def test_vehicle_command_is_relayed_to_the_autopilot_and_acked(fleet):
    _, probe = fleet
    goal = (14.0, 63.0)
    ack = probe.command(probe.keys.vehicle_command("t"), VehicleCommand(
        "test.goto.1", "t", "goto", {"east": goal[0], "north": goal[1], "speed": 1.0}), 10.0)
    assert ack.ok, ack.detail
    assert ack.sender == "t"

    def moved() -> bool:
        s = probe.states.get("t")
        return s is not None and math.hypot(s.east - START["t"][0], s.north - START["t"][1]) > 1.0

    probe.wait(moved, 10.0, "the target moving towards the goto point")
    # a re-send of the same command id is acknowledged again, not executed again
    probe.acks.pop("test.goto.1")
    again = probe.command(probe.keys.vehicle_command("t"), VehicleCommand(
        "test.goto.1", "t", "goto", {"east": goal[0], "north": goal[1]}))
    assert again.ok and again.detail == ack.detail


def _counter(h: Health, *names: str) -> int:
    return sum(h.counters.get(n, 0) for n in names)


ACCEPTED = ("consensus_in.particles", "consensus_in.tiles")


def test_link_command_stops_and_resumes_gossip(fleet):
    _, probe = fleet
    key = probe.keys.link_command("a1")
    stop = LinkCommand("test.stop.1", {"links": ["a2>a1"], "model": "dropout"})
    assert probe.command(key, stop).ok
    probe.next_health("a1")  # let the command settle in one health period
    h0 = probe.next_health("a1")
    a2_before = _counter(probe.health["a2"][-1], *ACCEPTED)
    h1 = probe.next_health("a1")
    h2 = probe.next_health("a1")
    assert _counter(h2, *ACCEPTED) == _counter(h0, *ACCEPTED)  # nothing accepted for 2 s
    assert h2.counters["dropped.particles.dropout"] > h0.counters["dropped.particles.dropout"]
    assert all(f["dropout"] for f in h1.filters.values())  # dropout mode: command
    resume = LinkCommand("test.clear.1", {"links": ["a2>a1"]}, action="clear")
    assert probe.command(key, resume).ok
    probe.next_health("a1")
    h3 = probe.next_health("a1")
    h4 = probe.next_health("a1")
    assert _counter(h4, *ACCEPTED) > _counter(h3, *ACCEPTED)
    assert h4.counters["dropped.particles.dropout"] == h3.counters["dropped.particles.dropout"]
    # a2 kept hearing a1 all along: the emulated link is directed
    assert _counter(probe.next_health("a2"), *ACCEPTED) > a2_before + 20


def test_bernoulli_half_drops_about_half(fleet):
    _, probe = fleet
    key = probe.keys.link_command("a1")
    cmd = LinkCommand("test.bern.1", {"links": ["a2>a1"], "model": "bernoulli",
                                      "params": {"p": 0.5}})
    assert probe.command(key, cmd).ok
    h0 = probe.next_health("a1")
    time.sleep(9.0)
    h1 = probe.next_health("a1")
    assert probe.command(key, LinkCommand("test.bern.clear", {"links": ["a2>a1"]},
                                          action="clear")).ok
    drops = ("dropped.particles.bernoulli", "dropped.tiles.bernoulli")
    dropped = _counter(h1, *drops) - _counter(h0, *drops)
    accepted = _counter(h1, *ACCEPTED) - _counter(h0, *ACCEPTED)
    n = dropped + accepted
    # a2 sends 2 x 4 Hz particle subsets + 1 Hz tiles: ~90 messages in ~10 s. Dropped ~
    # Binomial(n, 0.5) with std sqrt(n)/2 ~ 4.7; 4 std is a 0.99994 interval (the
    # emulator is seeded, so the outcome is also reproducible for a given arrival order).
    assert n > 50, (dropped, accepted)
    assert abs(dropped - n / 2) < 4 * math.sqrt(n) / 2, (dropped, accepted)


def _garbage(keys: Keys, rng: np.random.Generator) -> Iterator[tuple[str, bytes]]:
    """Random, malformed, wrong-version, NaN-laden and oversized payloads per key."""
    good = to_wire(ParticleSubset("a2", "pf", 1.0, np.zeros((10, 2), np.float32), 600))
    nan = dict(good, particles={"dtype": "<f4", "shape": [2, 2],
                                "data": np.full((2, 2), np.nan, np.float32).tobytes()})
    bad_shape = dict(good, particles={"dtype": "<f4", "shape": [3, 3],
                                      "data": np.zeros(9, np.float32).tobytes()})
    state = {"v": 1, "t": "vehicle_state", "vehicle": "t", "role": "target", "time": 1.0,
             "east": float("nan"), "north": 1.0, "lat": 0.0, "lon": 0.0, "heading": 0.0}
    payloads = [
        rng.bytes(64), b"", b"\xc1", msgpack.packb([1, 2, 3]), msgpack.packb(dict(good, v=99)),
        msgpack.packb(nan), msgpack.packb(bad_shape), msgpack.packb(state),
        msgpack.packb(dict(good, t="no_such_type")), msgpack.packb({"v": 1, "t": "link_command",
                                                                     "command_id": "x",
                                                                     "spec": {"model": 7}}),
        b"\x00" * 300_000,
    ]
    targets = [keys.state("t"), keys.state("a2"), keys.particles("a2", "pf"),
               keys.particles("a2", "pf-spread"), keys.tiles("a2", "bayes"),
               keys.vehicle_command("a1"), keys.link_command("a1"), keys.mission("a1"),
               keys.vehicle_command("all"), keys.link_command("all"), keys.mission("all"),
               keys.particles("zz", "pf")]
    for key in targets:
        for p in payloads:
            yield key, p
        for _ in range(5):
            yield key, rng.bytes(int(rng.integers(1, 2000)))


def test_fuzzed_payloads_are_rejected_and_the_agent_keeps_estimating(fleet):
    f, probe = fleet
    h0 = probe.next_health("a1")
    rng = np.random.default_rng(2024)
    for _round in range(3):
        for key, data in _garbage(probe.keys, rng):
            probe.put(key, data, command=False)
        time.sleep(0.3)
    h1 = probe.next_health("a1")
    h2 = probe.next_health("a1")
    rejected = sum(v for k, v in h2.counters.items() if k.startswith("inbox.rejected."))
    rejected0 = sum(v for k, v in h0.counters.items() if k.startswith("inbox.rejected."))
    assert rejected - rejected0 > 100
    for kind in ("state", "particles", "tiles", "cmd/vehicle", "cmd/link", "cmd/mission"):
        assert h2.counters.get(f"inbox.rejected.{kind}", 0) > 0, kind
    assert h2.counters["steps"] > h1.counters["steps"] > h0.counters["steps"]
    assert f.procs["a1"].poll() is None and f.procs["a2"].poll() is None
    probe.estimates.clear()
    probe.wait(lambda: all((a, flt) in probe.estimates for a in ("a1", "a2") for flt in FILTERS),
               5.0, "estimates after the fuzzing")
    errs = _errors(probe)
    assert all(e < 8.0 for e in errs.values()), errs  # still on the target (which moved ~5 m)
    assert "rejected" in f.log_text("a1")  # logged (rate-limited)


def test_a_mission_is_refused_naming_the_key_and_a_new_version_applied_live(fleet):
    f, probe = fleet
    bad = probe.mission("a1", _mission(2, {"num_particles": 600, "r_maxx": 0.5}))
    assert not bad.ok and "agents.filters[1].params.r_maxx: unknown key" in bad.detail
    assert probe.next_health("a1").mission["version"] == 1  # still running v1
    ack = probe.mission("a1", _mission(3, {"num_particles": 400, "r_max": 0.6}))
    assert ack.ok, ack.detail
    probe.next_health("a1")
    h = probe.next_health("a1")
    assert h.mission["version"] == 3
    assert (h.filters["pf"]["num_particles"], h.filters["pf"]["r_max"]) == (400, 0.6)
    assert h.filters["pf-spread"]["num_particles"] == 600
    cached, _ = load_cached(load_config(f.configs["a1"]).mission_cache_path)
    assert cached is not None and cached.version == 3  # a restart goes on with v3
    probe.wait(lambda: probe.estimates.get(("a1", "pf")) is not None, 5.0, "a1 estimating")


def test_sigkill_mid_run_leaves_a_readable_log(fleet):
    f, _ = fleet
    p = f.procs["a2"]
    time.sleep(1.2)  # > the log's 0.5 s flush interval since the last test's records
    p.send_signal(signal.SIGKILL)
    p.wait(timeout=5)
    path = f.run_dir / "a2.mcap"
    info = scan_log(path)
    assert not info.complete  # no footer: it really was killed
    assert info.topics.get("pfleet/a2/filter/pf/estimate", 0) > 50
    assert info.topics.get("local/a2/step", 0) > 50
    last = [r.message for r in read_log(path, topics=["pfleet/a2/filter/pf/estimate"])][-1]
    assert isinstance(last, Estimate) and np.all(np.isfinite(last.mean))


def test_sigterm_exits_within_2s_and_the_log_replays_bit_for_bit(fleet):
    f, _ = fleet
    procs = [f.procs["a1"], f.procs["t"]]
    t0 = time.monotonic()
    for p in procs:
        p.send_signal(signal.SIGTERM)
    codes = [p.wait(timeout=5) for p in procs]
    elapsed = time.monotonic() - t0
    assert codes == [0, 0]
    assert elapsed < 2.0, elapsed
    for p in procs:  # no process left behind (no children, no zombie)
        assert p.poll() is not None
        assert not Path(f"/proc/{p.pid}").exists()
    path = f.run_dir / "a1.mcap"
    assert scan_log(path).complete
    cfg = load_config(f.configs["a1"])
    # the log holds what its core ran with: replayable without the config file
    rec_cfg = recorded_config(path)
    assert rec_cfg is not None and core_document(rec_cfg) == core_document(cfg)
    recorded = {
        flt: [r.message for r in read_log(path, topics=[f"pfleet/a1/filter/{flt}/estimate"])]
        for flt in FILTERS
    }
    every = list(replay(path, cfg))
    outs = [o for o in every if o.ready]
    # the cached v1 and the mid-run switch to v3 replay at the steps they happened live
    live = [r.data for r in read_log(path, topics=["local/a1/mission_applied"])]
    assert [(d["mission_id"], d["version"]) for d in live] == [("live", 1), ("live", 3)]
    steps = [r.data["t_ns"] for r in read_log(path, topics=["local/a1/step"])]
    assert [(o.mission, steps[k]) for k, o in enumerate(every) if o.mission] == [
        (("live", d["version"]), d["t_ns"]) for d in live]
    for i, flt in enumerate(FILTERS):
        assert len(recorded[flt]) == len(outs) > 100
        same = all(np.array_equal(r.mean, o.filters[i].estimate.mean)
                   for r, o in zip(recorded[flt], outs, strict=True))
        assert same, flt
    drops = [r for r in read_log(path, topics=["local/a1/drop"])]
    assert {r.data["reason"] for r in drops} >= {"dropout", "bernoulli"}

"""Integration: real `pfleet agent` processes on 127.0.0.1 with `pfleet vehicle-sim`s.

One fleet per module (two agents a1, a2 + target t, each with its own vehicle
simulator over MAVLink UDP; Zenoh peers on explicit 127.0.0.1 endpoints, multicast
scouting off) shared by the tests below, which run in file order: the last ones kill
the processes. The fleet is secure, as by default: a fleet CA made by the fixture,
mutual TLS, access control from the roster, signed commands. A probe session in the
test process holds the ``base`` identity: it signs its commands and watches estimates,
health and acks.
"""

from __future__ import annotations

import dataclasses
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
import zenoh

from agent.config import core_document, load_config
from agent.geo import LocalFrame
from agent.mission_cache import load_cached, store
from agent.replaylog import recorded_config, replay
from protocol.auth import sign_command
from protocol.codec import encode, to_wire
from protocol.fleet_security import FleetSecurity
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
from protocol.pki import credentials_in, init_ca, issue
from protocol.ports import free_port
from sim.bench_hostile import hostile_payloads, vm_hwm_kb
from tests.fleetdoc import mission_doc

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parent.parent
DATUM = (41.73, -71.32)
START = {"a1": (-40.0, 0.0), "a2": (40.0, 0.0), "t": (10.0, 60.0)}
TARGET = np.array(START["t"])
FILTERS = ("pf-spread", "pf", "bayes", "pf-fused")
#: Hostile payloads sent in the memory test (the issue's figure of 100 is measured by
#: ``python -m sim.bench_hostile``; 20 keep this test within its time budget).
N_HOSTILE = 20


def _free_ports(n: int, kind: int) -> list[int]:
    return [free_port(kind) for _ in range(n)]


def _config(vid: str, zport: dict[str, int], mport: int, run_dir: Path, keys: Path) -> str:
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
[security]
keys_dir = "{keys}"
"""


def _mission(version: int, pf: dict | None = None) -> Mission:
    """The fleet's mission; ``pf`` overrides the "pf" filter's params."""
    filters = [
        {"name": "pf-spread", "kind": "pf-spread", "params": {"num_particles": 600}},
        {"name": "pf", "kind": "pf", "params": pf or {"num_particles": 600}},
        {"name": "bayes", "kind": "bayes", "gossip_hz": 1.0, "params": {"tile_side": 1.5}},
        {"name": "pf-fused", "kind": "pf-fused", "params": {"num_particles": 600}},
    ]
    doc = mission_doc(DATUM, START, filters, name="live", gossip_hz=4.0)
    return Mission("live", version, doc)


class Probe:
    """The test's own Zenoh session: latest estimates, every health message, acks."""

    def __init__(self, mesh: Mesh, security: FleetSecurity) -> None:
        self.mesh, self.keys, self.security = mesh, mesh.keys, security
        self.inbox = Inbox(maxlen=100_000)
        for key in (self.keys.estimate(), self.keys.health(), self.keys.ack(), self.keys.state()):
            mesh.subscribe(key, self.inbox)
        self.estimates: dict[tuple[str, str], Estimate] = {}
        self.health: dict[str, list[Health]] = {}
        self.acks: dict[str, CommandAck] = {}
        self.ack_payloads: dict[str, bytes] = {}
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
                self.ack_payloads[m.command_id] = item.payload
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

    def command(self, key: str, msg: object, timeout: float = 5.0,
                sign: bool = True) -> CommandAck:
        """Publish ``msg`` (signed as the base station unless not ``sign``); its ack."""
        cid = msg.command_id  # type: ignore[attr-defined]
        self.put(key, self.security.sign_command(msg) if sign else msg)  # type: ignore
        self.wait(lambda: cid in self.acks, timeout, f"ack of {cid}")
        return self.acks[cid]

    def mission(self, vid: str, msg: Mission, timeout: float = 10.0) -> CommandAck:
        """Send a mission to ``vid`` (re-sent every second, as the base station does)."""
        self.acks.pop(msg.mission_id, None)
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.put(self.keys.mission(vid), self.security.sign_command(msg))  # each anew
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
        self.keys = root / "keys"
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
    keys = root / "keys"
    init_ca(keys)
    for vid, role in (("a1", "agent"), ("a2", "agent"), ("t", "target"), ("base", "base"),
                      ("tool", "tool")):
        issue(keys, vid, role)
    f.keys = keys
    try:
        for vid in ("a1", "a2", "t"):
            lat, lon = frame.to_latlon(*START[vid])
            f.spawn(f"sim_{vid}", ["-m", "sim.vehicle_sim", "--id", vid, "--mavlink",
                                   f"udpin:127.0.0.1:{mport[vid]}", "--lat", f"{lat:.9f}",
                                   "--lon", f"{lon:.9f}"])
        agents = {v: p for v, p in zport.items() if v != "probe"}
        for vid in ("t", "a1", "a2"):
            cfg = root / f"{vid}.toml"
            cfg.write_text(_config(vid, agents, mport[vid], f.run_dir, keys))
            f.configs[vid] = cfg
            if vid != "a2":  # t and a1 start from a cached mission, a2 gets it on the mesh
                store(load_config(cfg).mission_cache_path, _mission(1))
            f.spawn(vid, ["-m", "pfleet_cli", "agent", "--config", str(cfg)])
        spec = {"listen": [f"tcp/127.0.0.1:{zport['probe']}"],
                "connect": [f"tcp/127.0.0.1:{p}" for p in agents.values()],
                "multicast_scouting": False}
        security = FleetSecurity("base", "pfleet", keys, root / "base-state",
                                 command_sequence=True)
        with Mesh(security.zenoh_config(spec), Keys("pfleet")) as mesh:
            probe = Probe(mesh, security)
            f.zspec = {**spec, "listen": []}
            # a2 has no mission yet: it publishes health (no mission, no filters) and waits
            waiting = probe.next_health("a2", 20.0)
            assert waiting.mission == {} and waiting.filters == {}
            assert waiting.counters.get("steps", 0) == 0
            # ... and its states, without a datum, go out stale (east/north placeholders)
            probe.wait(lambda: "a2" in probe.states, 10.0, "a state of a2")
            assert probe.states["a2"].stale
            ack = probe.mission("a2", _mission(1), 20.0)
            assert ack.ok and ack.detail == "mission live v1 applied at the next step", ack
            probe.states.pop("a2")
            probe.wait(lambda: "a2" in probe.states and not probe.states["a2"].stale, 10.0,
                       "a fresh state of a2 under its mission")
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


def test_commands_failing_authentication_are_refused_acked_and_counted(fleet, tmp_path):
    f, probe = fleet
    base, a2, tool = (credentials_in(f.keys, i) for i in ("base", "a2", "tool"))
    init_ca(tmp_path)  # another CA: a certificate that is not the fleet's
    issue(tmp_path, "base", "base")
    outsider = credentials_in(tmp_path, "base")
    now = time.time()

    def goto(cid: str) -> VehicleCommand:  # would drive a1 40 m east if it ran
        return VehicleCommand(cid, "a1", "goto", {"east": 0.0, "north": 0.0, "speed": 2.0})

    good = sign_command(goto("atk.tampered"), base, int(now * 1000) + 10**9, now)
    cases = [
        ("unsigned", goto("atk.unsigned")),
        ("wrong_role", sign_command(goto("atk.vehicle"), a2, 1, now)),  # a member's key
        ("wrong_role", sign_command(goto("atk.tool"), tool, 1, now)),  # tool: links only
        ("expired", sign_command(goto("atk.expired"), base, int(now * 1000), now - 120)),
        ("bad_certificate", sign_command(goto("atk.outsider"), outsider, 1, now)),
        ("bad_signature", dataclasses.replace(good, params={"east": 5.0, "north": 0.0})),
    ]
    h0 = probe.next_health("a1")
    for reason, msg in cases:
        ack = probe.command(probe.keys.vehicle_command("a1"), msg, sign=False)
        assert (ack.ok, ack.reason) == (False, reason), (msg.command_id, ack)
        assert probe.security.check_ack(probe.ack_payloads[msg.command_id], ack) is None
    h1 = probe.next_health("a1")
    for reason in {r for r, _ in cases}:
        n = sum(r == reason for r, _ in cases)
        k = f"auth.refused.{reason}"
        assert h1.counters.get(k, 0) - h0.counters.get(k, 0) == n, k
    # genuine base-station commands outside the mission's safety bounds (area -100..100 x
    # -20..120, 25 m margin; max speed 3 m/s by default): refused with the reason
    far = VehicleCommand("bnd.far", "a1", "goto", {"east": 500.0, "north": 0.0})
    fast = VehicleCommand("bnd.fast", "a1", "goto", {"east": -40.0, "north": 1.0, "speed": 9.0})
    lat, lon = LocalFrame(*DATUM).to_latlon(0.0, 400.0)
    glob = VehicleCommand("bnd.global", "a1", "waypoints", {"points": [[lat, lon]],
                                                            "frame": "global"})
    for msg in (far, fast, glob):
        ack = probe.command(probe.keys.vehicle_command("a1"), msg)
        assert (ack.ok, ack.reason) == (False, "out_of_bounds"), ack
    assert probe.next_health("a1").counters["bounds.refused"] >= 3
    st = probe.states["a1"]
    assert math.hypot(st.east - START["a1"][0], st.north - START["a1"][1]) < 2.0  # never ran


def test_an_outsider_without_a_fleet_certificate_gets_nothing_in(fleet, tmp_path):
    """Plain TCP, and TLS with another CA's certificate, against a1's real endpoint."""
    f, probe = fleet
    init_ca(tmp_path)
    issue(tmp_path, "base", "base")  # a 'base' certificate, but not of the fleet CA
    forged = VehicleCommand("out.stop", "a1", "stop")
    h0 = probe.next_health("a1")
    plain = Mesh({"connect": f.zspec["connect"], "multicast_scouting": False}, Keys("pfleet"))
    alien = Mesh(FleetSecurity("base", "pfleet", tmp_path).zenoh_config(f.zspec), Keys())
    heard: list[object] = []
    with plain, alien:
        for m in (plain, alien):
            m.session.declare_subscriber("pfleet/**", heard.append,
                                         allowed_origin=zenoh.Locality.REMOTE)
        for _ in range(10):
            for m in (plain, alien):
                m.session.put("pfleet/a1/cmd/vehicle", encode(forged))
                m.session.put("pfleet/all/cmd/vehicle", encode(forged))
            time.sleep(0.1)
        h1 = probe.next_health("a1")
    assert "out.stop" not in probe.acks
    for k in ("inbox.received.cmd/vehicle", "inbox.rejected.cmd/vehicle"):
        assert h1.counters.get(k, 0) == h0.counters.get(k, 0), k
    assert heard == []  # and it heard nothing of the fleet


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
    # (sender identity, key): each key's owner sends (access control admits only that)
    targets = [("t", keys.state("t")), ("a2", keys.state("a2")),
               ("a2", keys.particles("a2", "pf")), ("a2", keys.particles("a2", "pf-spread")),
               ("a2", keys.tiles("a2", "bayes")), ("base", keys.vehicle_command("a1")),
               ("base", keys.link_command("a1")), ("base", keys.mission("a1")),
               ("base", keys.vehicle_command("all")), ("base", keys.link_command("all")),
               ("base", keys.mission("all"))]
    for who, key in targets:
        for p in payloads:
            yield who, key, p
        for _ in range(5):
            yield who, key, rng.bytes(int(rng.integers(1, 2000)))


def _member_session(f: Fleet, who: str) -> Mesh:
    """Another session holding fleet identity ``who`` (as a compromised member would)."""
    return Mesh(FleetSecurity(who, "pfleet", f.keys).zenoh_config(f.zspec), Keys("pfleet"))


def test_a_second_process_using_an_agents_id_is_reported(fleet):
    """Two vehicles with one config or one set of keys: the state under a2's id from
    another session reaches a2 (its subscriptions take remote samples only), which
    counts it, logs it and says so in its Health status (the base station's view)."""
    f, probe = fleet
    fake = VehicleState("a2", "agent", time.time(), 10.0, 10.0, 42.0, -71.0, 0.0, fix=3)
    h0 = probe.next_health("a2")
    assert "identity" not in h0.status
    with _member_session(f, "a2") as as_a2:  # the same identity, a second process
        time.sleep(1.0)  # the session joins the mesh
        pub = as_a2.publisher(probe.keys.state("a2"), command=True)
        for _ in range(5):
            pub.put(encode(fake))
            time.sleep(0.1)
        for _ in range(4):  # a Health may have left a2 before it took the samples
            h1 = probe.next_health("a2")
            if h1.counters.get("identity.duplicate", 0) > h0.counters.get(
                    "identity.duplicate", 0):
                break
        else:
            pytest.fail(f"a2 did not count the duplicate: {h1.counters}")
    assert "another process publishes as a2" in h1.status["identity"]
    assert "another process on the mesh publishes as a2" in f.log_text("a2")
    assert probe.next_health("a1").counters.get("identity.duplicate", 0) == 0  # a1: a peer


def test_fuzzed_payloads_are_rejected_and_the_agent_keeps_estimating(fleet):
    f, probe = fleet
    with _member_session(f, "a2") as as_a2, _member_session(f, "t") as as_t:
        pubs = {"base": probe.put}
        for who, m in (("a2", as_a2), ("t", as_t)):
            cache: dict[str, object] = {}

            def put(key, data, command=False, m=m, cache=cache):
                # reliable: a congested drop-on-full publisher could lose a whole key's share
                pub = cache.get(key) or cache.setdefault(key, m.publisher(key, command=True))
                pub.put(data)
            pubs[who] = put
        time.sleep(1.0)  # the two sessions join the mesh
        # the base identity publishing under another id is kept out by access control
        ha = probe.next_health("a1")
        for _ in range(20):
            probe.put(probe.keys.particles("a2", "pf"), b"\xc1", command=False)
        time.sleep(0.3)  # loopback delivers in ms: had they been admitted, they are in by now
        hb = probe.next_health("a1")
        assert hb.counters.get("inbox.rejected.particles", 0) == \
            ha.counters.get("inbox.rejected.particles", 0)
        h0 = probe.next_health("a1")
        rng = np.random.default_rng(2024)
        for _round in range(3):
            for who, key, data in _garbage(probe.keys, rng):
                pubs[who](key, data, command=False)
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


def test_maximal_hostile_payloads_cost_bounded_memory_and_tracking_goes_on(fleet):
    """An insider (a2's identity) floods a1 with 16 MiB decode bombs on its gossip key."""
    f, probe = fleet
    pid = f.procs["a1"].pid
    payloads = hostile_payloads()
    with _member_session(f, "a2") as as_a2:
        pub = as_a2.publisher(probe.keys.particles("a2", "pf"))
        time.sleep(1.0)  # the session joins the mesh
        h0 = probe.next_health("a1")
        hwm0 = vm_hwm_kb(pid)
        for i in range(N_HOSTILE):
            pub.put(payloads[i % len(payloads)])
        time.sleep(1.0)
        h1 = probe.next_health("a1")
        h1 = probe.next_health("a1")
    hwm1 = vm_hwm_kb(pid)
    rejected = h1.counters.get("inbox.rejected.particles", 0) - \
        h0.counters.get("inbox.rejected.particles", 0)
    # those under Zenoh's cap that the drop-on-congestion publisher lets through reach
    # decode and are rejected
    assert rejected >= 1, rejected
    grew_mb = (hwm1 - hwm0) / 1024
    print(f"a1 peak RSS {hwm0 / 1024:.0f} MB -> {hwm1 / 1024:.0f} MB after {N_HOSTILE} "
          f"hostile 16 MiB payloads (+{grew_mb:.0f} MB)")
    # without the pre-scan one of these payloads alone costs 1.15 GB (plain msgpack);
    # with it the peak is Zenoh's in-flight 16 MiB buffers: +47 to +450 MB measured
    # (docs/security.md), so 600 MB separates the two with margin on a loaded machine
    assert grew_mb < 600, grew_mb
    assert h1.counters["steps"] > h0.counters["steps"]
    probe.estimates.clear()
    probe.wait(lambda: all((a, "pf") in probe.estimates for a in ("a1", "a2")), 10.0,
               "estimates after the flood")
    assert all(e < 8.0 for e in _errors(probe).values())


def test_a_command_replayed_after_a_restart_is_refused(fleet):
    f, probe = fleet
    key = probe.keys.link_command("t")  # the target ignores link commands: harmless
    msg = probe.security.sign_command(LinkCommand("rep.1", {"links": ["*"], "model": "dropout",
                                                            "duration": 1.0}))
    data = encode(msg)
    probe.put(key, data)
    probe.wait(lambda: "rep.1" in probe.acks, 5.0, "ack of rep.1")
    assert probe.acks["rep.1"].ok
    p = f.procs["t"]
    p.terminate()
    assert p.wait(timeout=5) == 0
    n = len(probe.health.get("t", []))
    f.spawn("t", ["-m", "pfleet_cli", "agent", "--config", str(f.configs["t"])])
    probe.wait(lambda: len(probe.health.get("t", [])) > n, 15.0, "the restarted target")
    del probe.acks["rep.1"]
    probe.put(key, data)  # the sniffed bytes, again, to the restarted process
    probe.wait(lambda: "rep.1" in probe.acks, 5.0, "ack of the replay")
    assert (probe.acks["rep.1"].ok, probe.acks["rep.1"].reason) == (False, "replayed")
    assert probe.next_health("t").counters.get("auth.refused.replayed") == 1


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

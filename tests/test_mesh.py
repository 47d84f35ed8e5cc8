"""The Zenoh adapter on 127.0.0.1: config, pub/sub, rejection, commands, liveliness."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path

import msgpack
import numpy as np
import pytest

from protocol import Keys, ParticleSubset, VehicleCommand, encode
from protocol.codec import to_wire
from protocol.inbox import Inbox, LivelinessEvent, Received
from protocol.mesh import Mesh, MeshConfigError, make_config
from protocol.ports import free_port
from protocol.samples import examples, particle_subset

pytestmark = pytest.mark.integration
ROOT = Path(__file__).resolve().parents[1]
K = Keys("test/pfleet")


@pytest.fixture()
def pair() -> Iterator[tuple[Mesh, Mesh]]:
    """Two sessions in this process: a listens on a free loopback port, b connects."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    with Mesh({"listen": [ep], "multicast_scouting": False}, K) as a, \
            Mesh({"connect": [ep], "listen": [], "multicast_scouting": False}, K) as b:
        yield a, b


def until(pred, timeout: float = 5.0, every: float = 0.02, action=None) -> bool:
    """Poll ``pred`` (running ``action`` each round) until true or timeout."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if action is not None:
            action()
        if pred():
            return True
        time.sleep(every)
    return False


def test_make_config_from_dict():
    conf = make_config({"mode": "client", "connect": ["tcp/127.0.0.1:7447"],
                        "listen": "tcp/127.0.0.1:7448", "multicast_scouting": False})
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7448"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(make_config(None).get_json("mode")) == "peer"


def test_make_config_from_json5_file_with_overrides(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text('{ mode: "router", // comment\n  scouting: { multicast: { enabled: false } } }')
    assert json.loads(make_config(f).get_json("mode")) == "router"
    conf = make_config({"config_file": str(f), "mode": "peer"})
    assert json.loads(conf.get_json("mode")) == "peer"
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False


@pytest.mark.parametrize("bad,word", [({"mode": "mesh"}, "mode"), ({"listne": []}, "listne"),
                                      ({"connect": [7447]}, "connect"),
                                      ({"multicast_scouting": "no"}, "multicast_scouting"),
                                      ({"config_file": "/nonexistent.json5"}, "config_file")])
def test_make_config_errors_name_the_key(bad, word):
    with pytest.raises(MeshConfigError, match=word):
        make_config(bad)


def test_round_trip_every_message_type(pair):
    a, b = pair
    keys = {"vehicle_state": K.state("a1"), "bearing": K.bearing("a1"),
            "particle_subset": K.particles("a1", "pf-spread"), "tiles": K.tiles("a2", "bayes"),
            "estimate": K.estimate("a1", "pf"), "mission": K.mission("all"),
            "vehicle_command": K.vehicle_command("a1"), "link_command": K.link_command("all"),
            "command_ack": K.ack("a1"), "health": K.health("a1")}
    inbox = Inbox()
    b.subscribe(K.everything(), inbox)
    pubs = {m.TYPE: a.publisher(keys[m.TYPE], command="cmd" in keys[m.TYPE]) for m in examples()}
    got: dict[str, Received] = {}

    def send() -> None:
        for m in examples():
            if m.TYPE not in got:
                pubs[m.TYPE].put(m)
        for r in inbox.drain():
            assert isinstance(r, Received)
            got[r.message.TYPE] = r

    assert until(lambda: len(got) == len(examples()), action=send), sorted(got)
    for m in examples():
        r = got[m.TYPE]
        assert r.message == m and r.key == keys[m.TYPE] and r.payload == encode(m)
    assert not any(k.startswith("rejected") for k in inbox.counters())


def test_bad_messages_are_counted_never_delivered(pair):
    a, b = pair
    inbox = Inbox()
    b.subscribe(K.particles(filter="pf-spread"), inbox)
    key = K.particles("a1", "pf-spread")
    nan = to_wire(particle_subset(2))
    nan["particles"]["data"] = np.array([0, np.nan, 0, 0], "<f4").tobytes()
    bad = [b"\xc1garbage", encode(examples()[0]),  # wrong type on this key
           encode(ParticleSubset("a2", "pf-spread", 0.0, np.zeros((3, 2)), 10)),  # spoofed
           msgpack.packb(nan, use_bin_type=True), msgpack.packb({**to_wire(particle_subset()),
                                                                  "v": 7})]
    pub = a.publisher(key)
    assert until(lambda: len(inbox) > 0, action=lambda: pub.put(particle_subset()))
    inbox.drain()
    before = inbox.counters().get("rejected.particles", 0)
    for payload in bad:
        pub.put(payload)
    pub.put(particle_subset(5))
    assert until(lambda: len(inbox) > 0)
    time.sleep(0.1)
    items = inbox.drain()
    assert all(isinstance(r, Received) and r.message is not None for r in items)
    assert items[-1].message.particles.shape == (5, 2)
    assert inbox.counters()["rejected.particles"] - before == len(bad)
    assert inbox.last_error is not None


def test_keep_rejected_hands_bad_payloads_to_the_main_loop(pair):
    a, b = pair
    inbox = Inbox(keep_rejected=True)
    b.subscribe(K.state(), inbox, expected_type=None, check_key=False)
    pub = a.publisher(K.state("a1"))
    assert until(lambda: len(inbox) > 0, action=lambda: pub.put(b"\x00\x01"))
    r = inbox.get(timeout=1.0)
    assert isinstance(r, Received) and r.message is None and r.error and r.payload == b"\x00\x01"


def test_commands_are_reliable_and_ordered(pair):
    a, b = pair
    inbox = Inbox()
    for kx in K.commands_for("a1"):
        b.subscribe(kx, inbox)
    pub = a.publisher(K.vehicle_command("a1"), command=True)
    probe = VehicleCommand("probe", "a1", "stop")
    assert until(lambda: len(inbox) > 0, action=lambda: pub.put(probe))
    time.sleep(0.1)
    inbox.drain()
    n = 500
    for i in range(n):
        pub.put(VehicleCommand(f"c{i}", "a1", "goto", {"east": float(i), "north": 0.0}))
    assert until(lambda: len(inbox) >= n, timeout=10.0)
    ids = [r.message.command_id for r in inbox.drain()]
    assert ids == [f"c{i}" for i in range(n)]


def test_own_publications_ignored_unless_local(pair):
    a, _ = pair
    remote_only, local = Inbox(), Inbox()
    a.subscribe(K.health(), remote_only)
    a.subscribe(K.health(), local, local=True)
    pub = a.publisher(K.health("a1"))
    assert until(lambda: len(local) > 0, action=lambda: pub.put(examples()[-1]))
    time.sleep(0.1)
    assert len(remote_only) == 0


def test_liveliness_appears_and_disappears(pair):
    a, b = pair
    inbox = Inbox()
    b.watch_liveliness(K.liveliness(), inbox)
    tok = a.declare_token(K.liveliness("a1", "agent"))
    ev = inbox.get(timeout=5.0)
    assert isinstance(ev, LivelinessEvent) and ev.alive and ev.info.owner == "a1"
    assert ev.info.role == "agent"
    assert b.alive(K.liveliness()) == ["test/pfleet/a1/alive/agent"]
    a.undeclare(tok)
    ev = inbox.get(timeout=5.0)
    assert isinstance(ev, LivelinessEvent) and not ev.alive
    assert b.alive(K.liveliness()) == []


def test_close_is_idempotent_and_final():
    m = Mesh({"listen": [], "multicast_scouting": False}, K)
    m.close()
    m.close()
    assert m.closed
    with pytest.raises(RuntimeError):
        m.publisher(K.state("a1"))


CHILD = textwrap.dedent("""
    import sys, time
    from protocol import Keys
    from protocol.mesh import Mesh
    from protocol.samples import particle_subset
    K = Keys("test/pfleet")
    with Mesh({"connect": [sys.argv[1]], "listen": [], "multicast_scouting": False}, K) as m:
        pub = m.publisher(K.particles("a1", "pf-spread"))
        for _ in range(300):
            pub.put(particle_subset())
            time.sleep(0.01)
    print("clean exit", flush=True)
""")


def test_two_processes_and_clean_exit():
    ep = f"tcp/127.0.0.1:{free_port()}"
    inbox = Inbox()
    with Mesh({"listen": [ep], "multicast_scouting": False}, K) as m:
        m.subscribe(K.particles(), inbox)
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        t0 = time.monotonic()
        out = subprocess.run([sys.executable, "-c", CHILD, ep], env=env, cwd=ROOT,
                             capture_output=True, timeout=20)
        assert out.returncode == 0, out.stderr.decode()[-2000:]
        assert b"clean exit" in out.stdout
        assert time.monotonic() - t0 < 15
    received = [r for r in inbox.drain() if isinstance(r, Received)]
    assert len(received) > 100
    assert all(r.message == particle_subset() for r in received)


def test_gossip_waits_for_the_loops_turn_and_a_command_wakes_it(pair):
    """Through real sessions: a particle subset is queued without waking wait_urgent();
    a vehicle command wakes it at once (and both are then drained)."""
    a, b = pair
    inbox = Inbox()
    b.subscribe(K.particles(), inbox)
    for kx in K.commands_for("a1"):
        b.subscribe(kx, inbox)
    gossip = a.publisher(K.particles("a1", "pf-spread"))
    assert until(lambda: len(inbox) > 0, action=lambda: gossip.put(particle_subset()))
    assert inbox.wait_urgent(0.2) is False  # queued, but not woken by it
    cmd = a.publisher(K.vehicle_command("a1"), command=True)
    assert until(lambda: inbox.wait_urgent(0.0),
                 action=lambda: cmd.put(VehicleCommand("c1", "a1", "stop")))
    kinds = {type(r.message).__name__ for r in inbox.drain()}
    assert {"ParticleSubset", "VehicleCommand"} <= kinds

"""A Zenoh router restart on the network-namespace lab: the fleet reconnects by itself.

Three hosts (:mod:`tests.netns_lab`): ``r`` runs a Zenoh router (a plain zenoh session
in router mode on its lab address), ``a1`` and ``a2`` each run a ``pfleet vehicle-sim``
on their own 127.0.0.1 and ``pfleet agent`` in Zenoh **client** mode whose only
endpoint is the router, so every message between the agents goes through it. The test
SIGKILLs the router, starts a new one on the same address 1 s later, and asserts from
the agents' own logs that both agents kept running and that each one records the
other's gossip again within a few seconds of the new router (Zenoh clients retry their
connect endpoint; our processes need to survive the outage and resume, which is what is
tested).
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from agent.config import load_config
from agent.mission_cache import store
from tests.netns_lab import NetnsLab, unavailable_reason
from tests.test_agent_live import _config as _live_config
from tests.test_agent_live import _mission

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[1]
ROUTER = """
import json, signal, sys, time, zenoh
c = zenoh.Config()
c.insert_json5("mode", '"router"')
c.insert_json5("listen/endpoints", json.dumps([sys.argv[1]]))
c.insert_json5("scouting/multicast/enabled", "false")
s = zenoh.open(c)
signal.signal(signal.SIGTERM, lambda *_: (s.close(), sys.exit(0)))
while True:
    time.sleep(1)
"""
RECOVER_S = 10.0  # Zenoh's client reconnect (measured ~1 s on loopback) + our 0.5 s flush


def _config(vid: str, router: str, run_dir: Path) -> str:
    """tests/test_agent_live's agent config, in Zenoh client mode through the router only
    (the vehicle sim on the host's own 127.0.0.1:14550)."""
    text = _live_config(vid, {vid: 0}, 14550, run_dir, run_dir / "keys")
    text = re.sub(r"keys_dir = .*", "insecure = true", text)  # the router is plain TCP
    text = re.sub(r"\[zenoh\]\n(?:[a-z_]+ = .*\n)+", f'[zenoh]\nmode = "client"\nconnect = '
                  f'["{router}"]\nmulticast_scouting = false\n', text)
    assert 'mode = "client"' in text
    return text


def _gossip_times(log: Path, sender: str) -> list[float]:
    """When this agent's log recorded ``sender``'s particle gossip (s, wall clock)."""
    from protocol.log import read_log

    if not log.exists():
        return []
    return [r.log_time_ns / 1e9 for r in read_log(log, decode_messages=False)
            if r.topic == f"pfleet/{sender}/filter/pf/particles"]


def test_router_restart_the_agents_reconnect_and_gossip_again(tmp_path: Path) -> None:
    reason = unavailable_reason()
    if reason:
        pytest.skip(f"network namespaces unavailable: {reason}")
    env = {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONUNBUFFERED": "1"}
    procs: dict[str, subprocess.Popen] = {}
    files = []

    def start(name: str, host: str, argv: list[str]) -> subprocess.Popen:
        out = open(tmp_path / f"{name}.log", "wb")  # noqa: SIM115 - closed below
        files.append(out)
        p = subprocess.Popen(lab.command(host, [sys.executable, *argv]), stdout=out,
                             stderr=subprocess.STDOUT, env=env, cwd=tmp_path)
        procs[name] = p
        return p

    with NetnsLab(["r", "a1", "a2"]) as lab:
        router = f"tcp/{lab.address['r']}:7447"
        try:
            start("router", "r", ["-c", ROUTER, router])
            for i, vid in enumerate(("a1", "a2")):
                run = tmp_path / vid
                (tmp_path / f"{vid}.toml").write_text(_config(vid, router, run))
                # no base station here: each agent starts from test_agent_live's mission,
                # cached on disk (the agents gossip only under a mission)
                store(load_config(tmp_path / f"{vid}.toml").mission_cache_path, _mission(1))
                start(f"sim-{vid}", vid, ["-m", "pfleet_cli", "vehicle-sim", "--id", vid,
                                          "--mavlink", "udpin:127.0.0.1:14550",
                                          "--lat", "41.73", "--lon", f"{-71.32 + 0.0005 * i}"])
                start(vid, vid, ["-m", "pfleet_cli", "agent", "--config",
                                 str(tmp_path / f"{vid}.toml")])
            logs = {v: tmp_path / v / f"{v}.mcap" for v in ("a1", "a2")}
            deadline = time.time() + 40
            while time.time() < deadline and not (
                    _gossip_times(logs["a1"], "a2") and _gossip_times(logs["a2"], "a1")):
                time.sleep(0.2)
            assert _gossip_times(logs["a1"], "a2"), "no gossip through the first router"
            procs["router"].send_signal(signal.SIGKILL)
            procs["router"].wait(5)
            t_kill = time.time()
            time.sleep(1.0)
            start("router", "r", ["-c", ROUTER, router])
            t_new = time.time()
            deadline = t_new + RECOVER_S + 5
            first: dict[str, float] = {}
            while time.time() < deadline and len(first) < 2:
                time.sleep(0.2)
                for me, other in (("a1", "a2"), ("a2", "a1")):
                    after = [t for t in _gossip_times(logs[me], other) if t > t_new]
                    if after:
                        first[me] = after[0]
            alive = {n: p.poll() is None for n, p in procs.items()}
        finally:
            for p in procs.values():
                if p.poll() is None:
                    p.terminate()
            for p in procs.values():
                try:
                    p.wait(5)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(5)
            for f in files:
                f.close()
    assert all(alive.values()), alive
    # nothing arrived while there was no router (the only path between the agents)
    gap = [t for t in _gossip_times(logs["a1"], "a2") if t_kill + 0.5 < t < t_new]
    assert gap == []
    assert set(first) == {"a1", "a2"}, "gossip did not resume after the router restart"
    print(f"router restart: gossip back {max(first.values()) - t_new:.2f} s after the new "
          f"router started ({t_new - t_kill:.1f} s without one)")
    assert max(first.values()) - t_new < RECOVER_S
    # and the agents exited cleanly on SIGTERM afterwards
    assert procs["a1"].returncode == 0 and procs["a2"].returncode == 0

"""Benchmark: the peak RSS of an agent that receives maximal hostile payloads.

``python -m sim.bench_hostile [--count 100]`` makes a throwaway fleet CA, starts one real
``pfleet agent`` (a1, secure, no autopilot needed) on 127.0.0.1, and from a session holding
a2's fleet identity (an insider: the worst case, an outsider cannot even connect) sends
``--count`` payloads of :func:`hostile_payloads` on a2's gossip key. Prints a1's peak RSS
(VmHWM) before and after and how many payloads its inbox rejected. For comparison it also
prints what plain ``msgpack.unpackb`` (no limits) allocates for the first payload.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

from protocol.ports import free_port

MIB16 = 16 * 1024 * 1024


def hostile_payloads() -> list[bytes]:
    """Maximal hostile payloads, each as large as Zenoh lets through (16 MiB), built to
    expand on decode: one array of 16 M empty maps; arrays of 10,000 empty maps (within
    the per-container limits); a bulk array over the bin limit; one over Zenoh's cap."""
    import msgpack

    n = MIB16 - 16
    flat = b"\xdd" + n.to_bytes(4, "big") + b"\x80" * n
    inner = b"\xdc" + (10_000).to_bytes(2, "big") + b"\x80" * 10_000
    k = (MIB16 - 64) // len(inner)
    nested = b"\xdd" + k.to_bytes(4, "big") + inner * k
    big_bin = msgpack.packb({"v": 2, "t": "particle_subset", "sender": "a2", "filter": "pf",
                             "time": 1.0, "total": 1, "particles": {
                                 "dtype": "<f4", "shape": [MIB16 // 8 - 64, 2],
                                 "data": b"\0" * (MIB16 - 512)}})
    over_cap = b"\x80" * (MIB16 + 1024 * 1024)
    return [flat, nested, big_bin, over_cap]


def vm_hwm_kb(pid: int) -> int:
    """Peak resident set size of process ``pid`` (kB, /proc/PID/status VmHWM)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1])
    raise RuntimeError(f"no VmHWM for pid {pid}")


def _port() -> int:
    return free_port()


def _agent_config(root: Path, keys: Path, zport: int) -> Path:
    """a1's vehicle config (field form) and, in its mission cache, a one-filter mission as
    if the base station had sent it (no base station here)."""
    from agent.mission import from_dict, to_document
    from agent.mission_cache import store
    from protocol.messages import Mission

    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    udp.bind(("127.0.0.1", 0))
    mport = udp.getsockname()[1]
    udp.close()
    m = from_dict({
        "mission": {"name": "hostile"}, "datum": {"lat": 42.0, "lon": -71.0},
        "area": {"xmin": -50.0, "ymin": -50.0, "xmax": 50.0, "ymax": 50.0},
        "agents": {"filters": [{"name": "pf", "kind": "pf",
                                "params": {"num_particles": 500}}]},
        "vehicles": {"a1": {"role": "agent", "start": [0.0, 0.0]},
                     "t": {"role": "target", "start": [10.0, 10.0]}}})
    store(root / "a1.mission", Mission(m.name, 1, to_document(m)))
    cfg = root / "a1.toml"
    cfg.write_text(f"""
run_dir = "{root / 'run'}"
mission_cache = "{root / 'a1.mission'}"
[vehicle]
id = "a1"
[mavlink]
endpoint = "udpout:127.0.0.1:{mport}"
[zenoh]
listen = ["tcp/127.0.0.1:{zport}"]
multicast_scouting = false
[security]
keys_dir = "{keys}"
""")
    return cfg


def run(count: int) -> dict[str, float]:
    """Start a1, send ``count`` hostile payloads, return the figures."""
    from protocol.fleet_security import FleetSecurity
    from protocol.inbox import Inbox
    from protocol.keys import Keys
    from protocol.mesh import Mesh
    from protocol.pki import init_ca, issue

    payloads = hostile_payloads()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        keys = root / "keys"
        init_ca(keys)
        for i, r in (("a1", "agent"), ("a2", "agent")):
            issue(keys, i, r)
        zport = _port()
        agent = subprocess.Popen([sys.executable, "-m", "pfleet_cli", "agent", "--config",
                                  str(_agent_config(root, keys, zport)), "--log-level",
                                  "ERROR"], env={**os.environ}, stdout=subprocess.DEVNULL)
        try:
            spec = {"connect": [f"tcp/127.0.0.1:{zport}"], "multicast_scouting": False}
            k = Keys("pfleet")
            with Mesh(FleetSecurity("a2", "pfleet", keys).zenoh_config(spec), k) as mesh:
                inbox = Inbox()
                mesh.subscribe(k.health("a1"), inbox)
                health = []

                def next_health(timeout: float = 15.0):
                    end = time.time() + timeout
                    while time.time() < end:
                        health.extend(i.message for i in inbox.drain() if i.message)
                        if health:
                            return health.pop()
                        inbox.wait(0.1)
                    raise RuntimeError("a1 sent no health")

                next_health()
                health.clear()
                time.sleep(1.0)
                hwm0 = vm_hwm_kb(agent.pid)
                h0 = next_health()
                pub = mesh.publisher(k.particles("a2", "pf"), command=True)  # reliable
                t0 = time.time()
                for i in range(count):
                    pub.put(payloads[i % len(payloads)])
                sent_s = time.time() - t0
                time.sleep(2.0)
                health.clear()
                h1 = next_health()
                hwm1 = vm_hwm_kb(agent.pid)
        finally:
            agent.terminate()
            agent.wait(10)
    key = "inbox.rejected.particles"
    return {"payloads": count, "send_s": sent_s, "hwm_before_mb": hwm0 / 1024,
            "hwm_after_mb": hwm1 / 1024,
            "rejected": h1.counters.get(key, 0) - h0.counters.get(key, 0),
            "steps_during": h1.counters.get("steps.not_ready", 0)
            - h0.counters.get("steps.not_ready", 0)}


def unlimited_decode_mb(payload: bytes) -> float:
    """Peak MB plain ``msgpack.unpackb`` (no limits) allocates for ``payload``."""
    import msgpack

    tracemalloc.start()
    with contextlib.suppress(Exception):  # a limit of its own: only the peak matters
        msgpack.unpackb(payload)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return peak / 2**20


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim.bench_hostile", description=__doc__)
    p.add_argument("--count", type=int, default=100, help="hostile payloads (default 100)")
    a = p.parse_args(argv)
    r = run(a.count)
    print(json.dumps(r, indent=1))
    print(f"a1 peak RSS {r['hwm_before_mb']:.0f} MB -> {r['hwm_after_mb']:.0f} MB after "
          f"{a.count} hostile 16 MiB payloads; {r['rejected']} rejected by decode, the rest "
          f"dropped by Zenoh's cap")
    print(f"plain msgpack.unpackb of the first payload (no limits): "
          f"{unlimited_decode_mb(hostile_payloads()[1]):.0f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())

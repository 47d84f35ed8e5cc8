"""``pfleet bench mesh [--n 300] [--json]``: consensus latency over Zenoh on loopback.

Two Zenoh peer sessions in this process, linked by ``tcp/127.0.0.1`` on a free port
(multicast scouting off). Messages go one at a time (ping style: the next is sent after
the previous one was handled, 2 ms apart, so queueing never inflates the figures), and
each consensus message is measured **interleaved** with a bare one, so both see the
same machine load:

* **bare**: ``publisher.put(bytes)`` -> subscriber callback, a payload of the PF-100
  message's size;
* **end to end** (e2e), per kind: ``consensus_payload()`` + message + encode + publish
  -> callback (decode, validate, key check, enqueue: ``protocol.mesh``) -> the loop
  takes it (``Inbox.wait``, ``Inbox.drain``) -> ``apply_consensus`` on the receiving
  filter;
* **transport** = the wire part of it: message + encode + ``put`` + Zenoh + decode +
  validation + enqueue, i.e. from the sender's drawn payload to the validated message in
  the receiver's inbox. It leaves out the estimators' own work at both ends (the payload
  draw and apply, timed beside it) and the hand-off to the loop: the agent applies
  consensus at its next step, and gossip waits in the inbox for the loop's next turn
  (``Inbox.wait_urgent``, at most the shell's ``idle_wait_s`` = 0.1 s, what the issue
  calls "applies within a bounded latency"), so a woken loop's hand-off (timed here
  with ``Inbox.wait``, as ``enqueued_to_loop``) is not on the path that matters.
  Split: payload draw, message + encode, put, put -> enqueued, enqueued -> loop;
* **codec floor**: the same PF-100 wire map packed with msgpack, put, unpacked and its
  array viewed in the callback, with no message object, validation or inbox: the least
  any Python codec adds to ``bare`` (``codec_floor_over_bare``).

Kinds: PF subset of 100 and of 1,000 particles (M = 2,000 / 5,000) and a Bayes tile
message (the filter after 20 bearing updates, sparsified as the estimator sends it).
Prints median / p90 / p99 / max in microseconds and the encoded sizes; ``--json`` the
same as one JSON object (``bare_median_us``, ``pf100_transport_median_us``, ...).
Goal (issue 15): PF-100 transport <= 1.5 x bare. No assertions: figures depend on the
machine.
"""

from __future__ import annotations

import argparse
import json
import threading
import time
from collections.abc import Callable
from importlib import metadata
from typing import Any

import msgpack
import numpy as np
import zenoh

from agent.estimators import Area, make_estimator
from agent.feed import consensus_payload
from agent.publish import gossip_message
from protocol.codec import decode, encode, to_wire
from protocol.inbox import Inbox
from protocol.keys import Keys
from protocol.mesh import Mesh
from protocol.messages import Message
from protocol.ports import free_port

AREA = Area(-150.0, -50.0, 150.0, 250.0)  # agent/examples: 300 m x 300 m
AGENT_A, AGENT_B = np.array([-40.0, 0.0]), np.array([40.0, 0.0])
TARGET = np.array([10.0, 60.0])


def _stats(ns: list[int]) -> str:
    us = np.asarray(ns, dtype=float) / 1e3
    p50, p90, p99 = np.percentile(us, [50, 90, 99])
    return f"median {p50:8.1f}  p90 {p90:8.1f}  p99 {p99:8.1f}  max {us.max():8.1f} us"


def _warm(est, pos: np.ndarray, rng: np.random.Generator, steps: int = 20) -> None:
    for _ in range(steps):
        est.predict(pos)
        b = float(np.arctan2(*(TARGET - pos)[::-1]) + rng.normal(0, np.radians(2.0)))
        est.update_bearing(pos, b, np.radians(2.0))


def _tile_message(est, sender: str, key: str, t: float) -> Message:
    return gossip_message(est, sender, key, t, est.consensus_payload())


class _Bare:
    """A bare ``put -> callback`` ping on its own key (the reference figure)."""

    KEY = "bench/bare"

    def __init__(self, pub: zenoh.Session, sub: zenoh.Session, size: int = 0) -> None:
        self._got = threading.Event()
        self._t = [0]
        self._sub = sub.declare_subscriber(self.KEY, self._on_sample)
        self._pub = pub.declare_publisher(self.KEY)
        self._payload = bytes(size)

    def _on_sample(self, _sample: zenoh.Sample) -> None:
        self._t[0] = time.time_ns()
        self._got.set()

    def _payload_now(self, _i: int) -> bytes:
        return self._payload

    def ping(self, i: int = 0) -> int:
        """One message put and waited for; ns from before the payload to the callback."""
        self._got.clear()
        t0 = time.time_ns()
        self._pub.put(self._payload_now(i))
        if not self._got.wait(2.0):
            raise RuntimeError(f"{self.KEY} message lost")
        return self._t[0] - t0

    def close(self) -> None:
        self._pub.undeclare()
        self._sub.undeclare()


class _Floor(_Bare):
    """The least a Python codec can do on the same ping: the PF-100 message's wire map
    (a fresh time, the particle bytes) packed, put, and on arrival unpacked and the array
    viewed, with no message object, no validation and no inbox. What separates it from
    ``bare`` is msgpack and the payload copy; what separates ``transport`` from it is
    pfleet's message, validation and enqueue (docs/performance.md, "Transport")."""

    KEY = "bench/floor"

    def __init__(self, pub: zenoh.Session, sub: zenoh.Session, wire: dict) -> None:
        self._wire = dict(wire)
        self._particles = np.frombuffer(wire["particles"]["data"], "<f4").reshape(-1, 2)
        super().__init__(pub, sub)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        d = msgpack.unpackb(sample.payload.to_bytes())
        np.frombuffer(d["particles"]["data"], "<f4")
        super()._on_sample(sample)

    def _payload_now(self, i: int) -> bytes:
        w = self._wire
        w["time"] = float(i)
        w["particles"] = {"dtype": "<f4", "shape": [len(self._particles), 2],
                          "data": self._particles.tobytes()}
        return msgpack.packb(w)


def bench_floor(bare: _Bare, floor: _Floor, n: int) -> dict[str, list[int]]:
    """``n`` codec-floor pings, each right after a bare one (ns)."""
    out: dict[str, list[int]] = {"bare": [], "floor": []}
    for i in range(n + 10):
        t_bare = bare.ping()
        time.sleep(0.002)
        t_floor = floor.ping(i)
        time.sleep(0.002)
        if i >= 10:
            out["bare"].append(t_bare)
            out["floor"].append(t_floor)
    return out


SPLIT = ("payload", "message_encode", "put", "put_to_enqueued", "enqueued_to_loop")


def bench_interleaved(a: Mesh, b: Mesh, bare: _Bare, key: str, draw: Callable[[], Any],
                      message: Callable[[int, Any], Message], apply: Callable,
                      n: int) -> dict[str, list[int]]:
    """``n`` e2e messages on ``key``, each right after a bare ping; ns per stage.

    ``draw()`` is the sender's ``consensus_payload()``, ``message(i, payload)`` the wire
    message, ``apply(message)`` the receiver's ``apply_consensus``."""
    inbox = Inbox()
    b.subscribe(key, inbox)
    pub = a.publisher(key)
    time.sleep(0.3)  # let the subscription propagate
    out: dict[str, list[int]] = {
        k: [] for k in ("bare", "e2e", "apply", "transport", *SPLIT)}
    for i in range(n + 10):
        t_bare = bare.ping()
        time.sleep(0.002)
        t0 = time.time_ns()
        payload = draw()
        t05 = time.time_ns()
        data = encode(message(i, payload))
        t1 = time.time_ns()
        pub.put(data)
        t2 = time.time_ns()
        items: list = []
        while not items:  # the agent loop: wake on arrival, take what is queued
            if not inbox.wait(2.0):
                raise RuntimeError(f"message {i} lost: {inbox.last_error}")
            items = inbox.drain()
        t3 = time.time_ns()
        item = items[0]
        if item.message is None:
            raise RuntimeError(f"message {i} rejected: {item.error}")
        apply(item.message)
        t4 = time.time_ns()
        time.sleep(0.002)
        if i < 10:
            continue  # warm-up
        for k, v in (("bare", t_bare), ("e2e", t4 - t0), ("apply", t4 - t3),
                     ("transport", item.recv_time_ns - t05), ("payload", t05 - t0),
                     ("message_encode", t1 - t05), ("put", t2 - t1),
                     ("put_to_enqueued", item.recv_time_ns - t2),
                     ("enqueued_to_loop", t3 - item.recv_time_ns)):
            out[k].append(v)
    return out


def _timed(fn: Callable[[], object], n: int) -> list[int]:
    out = []
    for _ in range(n):
        t0 = time.perf_counter_ns()
        fn()
        out.append(time.perf_counter_ns() - t0)
    return out


def _stages(subset, tile_message, bayes_a, bayes_b, pf_b, n: int) -> dict[str, list[int]]:
    """Encode / decode / apply separately, to split the end-to-end figure."""
    out: dict[str, list[int]] = {}
    for m_j in (100, 1000):
        msg = subset(m_j)(0)
        data = encode(msg)
        q = consensus_payload(msg)
        make = subset(m_j)
        out[f"PF {m_j}: payload + encode"] = _timed(lambda make=make: encode(make(0)), n)
        out[f"PF {m_j}: decode + validate"] = _timed(lambda d=data: decode(d), n)
        out[f"PF {m_j}: apply_consensus"] = _timed(
            lambda e=pf_b[m_j], q=q: e.apply_consensus("a1", q), n)
    msg = tile_message(bayes_a, "a1", "bayes", 0)
    data = encode(msg)
    payload = consensus_payload(msg)
    k = max(20, n // 10)
    out["Bayes: payload + encode"] = _timed(
        lambda: encode(tile_message(bayes_a, "a1", "bayes", 0)), k)
    out["Bayes: decode + validate"] = _timed(lambda: decode(data), k)
    out["Bayes: apply_consensus"] = _timed(lambda: bayes_b.apply_consensus("a1", payload), k)
    return out


def _median_us(ns: list[int]) -> float:
    return float(np.median(np.asarray(ns, dtype=float))) / 1e3


GOAL_TRANSPORT_OVER_BARE = 1.5


def run(n: int = 300) -> dict:
    """Every figure of the benchmark as one dict (what ``--json`` prints)."""
    rng = np.random.default_rng(1)
    port = free_port()
    keys = Keys("bench")
    spec_a = {"listen": [f"tcp/127.0.0.1:{port}"], "multicast_scouting": False}
    spec_b = {"connect": [f"tcp/127.0.0.1:{port}"], "multicast_scouting": False}
    pf_a = {m_j: make_estimator("pf", {"M": m, "M_j": m_j}, AREA, np.random.default_rng(2))
            for m_j, m in ((100, 2000), (1000, 5000))}
    pf_b = {m_j: make_estimator("pf", {"M": m, "M_j": m_j}, AREA, np.random.default_rng(3))
            for m_j, m in ((100, 2000), (1000, 5000))}
    bayes_a = make_estimator("bayes", {}, AREA, np.random.default_rng(4))
    bayes_b = make_estimator("bayes", {}, AREA, np.random.default_rng(5))
    uniform = _tile_message(bayes_a, "a1", "bayes", 0.0)
    for est in (*pf_a.values(), bayes_a):
        _warm(est, AGENT_A, rng)
    for est in (*pf_b.values(), bayes_b):
        _warm(est, AGENT_B, rng)

    def subset(m_j: int) -> Callable[[int], Message]:
        est = pf_a[m_j]
        return lambda i: gossip_message(est, "a1", f"pf{m_j}", float(i), est.consensus_payload())

    sizes = {
        "pf_subset_100": len(encode(subset(100)(0))),
        "pf_subset_1000": len(encode(subset(1000)(0))),
        "bayes_tiles_after_20_bearings": len(encode(_tile_message(bayes_a, "a1", "bayes", 0))),
        "bayes_tiles_uniform_prior": len(encode(uniform)),
    }
    kinds: dict[str, dict[str, list[int]]] = {}
    with Mesh(spec_a, keys) as a, Mesh(spec_b, keys) as b:
        bare = _Bare(a.session, b.session, sizes["pf_subset_100"])
        time.sleep(0.3)
        for m_j in (100, 1000):
            est_b = pf_b[m_j]
            est_a = pf_a[m_j]
            kinds[f"pf{m_j}"] = bench_interleaved(
                a, b, bare, keys.particles("a1", f"pf{m_j}"), est_a.consensus_payload,
                lambda i, p, e=est_a, k=f"pf{m_j}": gossip_message(e, "a1", k, float(i), p),
                lambda m, e=est_b: e.apply_consensus(m.sender, consensus_payload(m)), n)
        floor = _Floor(a.session, b.session, to_wire(subset(100)(0)))
        time.sleep(0.3)
        floor_run = bench_floor(bare, floor, n)
        floor.close()
        kinds["bayes"] = bench_interleaved(
            a, b, bare, keys.tiles("a1", "bayes"), bayes_a.consensus_payload,
            lambda i, p: gossip_message(bayes_a, "a1", "bayes", float(i), p),
            lambda m: bayes_b.apply_consensus(m.sender, consensus_payload(m)), max(20, n // 10))
        bare.close()
    stages = _stages(subset, _tile_message, bayes_a, bayes_b, pf_b, n)
    bare_all = [x for k in kinds.values() for x in k["bare"]]
    out: dict = {
        "zenoh": metadata.version("eclipse-zenoh"), "n": n, "link": "tcp/127.0.0.1",
        "bare_median_us": _median_us(bare_all),
        "goal_transport_over_bare": GOAL_TRANSPORT_OVER_BARE,
    }
    for name, f in kinds.items():
        for k in ("e2e", "apply", "transport"):
            out[f"{name}_{k}_median_us"] = _median_us(f[k])
        out[f"{name}_bare_median_us"] = _median_us(f["bare"])
        out[f"{name}_split_median_us"] = {k: _median_us(f[k]) for k in SPLIT}
    out["pf100_transport_over_bare"] = (out["pf100_transport_median_us"]
                                        / out["pf100_bare_median_us"])
    out["codec_floor_median_us"] = _median_us(floor_run["floor"])
    out["codec_floor_bare_median_us"] = _median_us(floor_run["bare"])
    out["codec_floor_over_bare"] = (out["codec_floor_median_us"]
                                    / out["codec_floor_bare_median_us"])
    out["goal_met"] = out["pf100_transport_over_bare"] <= GOAL_TRANSPORT_OVER_BARE
    out["stages_median_us"] = {k: _median_us(v) for k, v in stages.items()}
    out["sizes_bytes"] = sizes
    out["bayes_tiles"] = int(bayes_a.grid.n)
    out["_raw"] = kinds  # for the table; dropped from --json
    out["_raw_floor"] = floor_run
    return out


def _print(r: dict) -> None:
    raw = r["_raw"]
    print(f"eclipse-zenoh {r['zenoh']} loopback {r['link']}, {r['n']} messages each, one at "
          "a time, each e2e message right after a bare one")
    print(f"  {'bare put -> callback (PF-100 size)':<40} "
          f"{_stats([x for k in raw.values() for x in k['bare']])}")
    for name, f in raw.items():
        for k in ("e2e", "apply", "transport"):
            print(f"  {name + ' ' + k:<40} {_stats(f[k])}")
        split = ", ".join(f"{k} {v:.0f}" for k, v in r[f"{name}_split_median_us"].items())
        print(f"  {'':<40} transport split (median us): {split}")
    fl = r["_raw_floor"]
    print(f"  {'bare (codec-floor run)':<40} {_stats(fl['bare'])}")
    print(f"  {'codec floor (msgpack, no validation)':<40} {_stats(fl['floor'])}")
    print(f"Codec floor / bare (same run): {r['codec_floor_over_bare']:.2f}: the least any "
          "Python codec adds")
    print(f"PF-100 transport / bare (same run): {r['pf100_transport_over_bare']:.2f} "
          f"(goal <= {r['goal_transport_over_bare']}: {'met' if r['goal_met'] else 'NOT met'})")
    print("In-process stages (same messages, no network, median us):")
    for name, us in r["stages_median_us"].items():
        print(f"  {name:<40} {us:9.1f}")
    print(f"Encoded sizes (msgpack, float32 arrays; Bayes grid {r['bayes_tiles']} tiles of 1 m "
          f"over {AREA.xmax - AREA.xmin:.0f} m x {AREA.ymax - AREA.ymin:.0f} m):")
    for name, size in r["sizes_bytes"].items():
        print(f"  {name:<40} {size:>9,} B")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="pfleet bench mesh", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=300, help="messages per measurement (>= 1)")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = ap.parse_args(argv)
    if args.n < 1:
        ap.error("--n must be >= 1")
    r = run(args.n)
    if args.json:
        r.pop("_raw")
        r.pop("_raw_floor")
        print(json.dumps(r, indent=2))
    else:
        _print(r)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

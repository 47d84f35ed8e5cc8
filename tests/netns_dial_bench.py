"""Bare two-host reconnection benchmark on the network-namespace lab (root; not a test).

``python -m tests.netns_dial_bench [--trials N]`` runs labs side by side, one per
variant, each with two bare Zenoh peers a1, a2 (pfleet's own ``make_config``, so the
shipped reconnection tuning, plain TCP), both listening on their lab address and
publishing 1 kB at 50 Hz to each other. Each trial takes a2's radio down for 5-9 s
(seeded) and up again, then reports, per receiver, when the Zenoh transport was back and
when the first sample after the return arrived. A return "came back empty" when the
transport was back but no sample followed within 2 s. Variants:

* ``both*``: each peer dials the other (every shipped config before protocol/dialling.py);
* ``ordered*``: one dialler per pair (protocol/dialling.py: a1, the lower address, here
  the host that stays while a2's radio goes down: the worse case);
* ``reverse*``: the other one dials (a2, the host that comes back);

with pfleet's shipped tuning, or the old one (``*-old``: 1 s open timeout, retry
200 / 300 ms), or the open timeout / retry in the name (:data:`VARIANTS`).

Figures: docs/reconnect.md "Dialling direction".
"""

from __future__ import annotations

import argparse
import json
import random
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

from tests.netns_lab import NetnsLab

PEER = r"""
import json, sys, time, zenoh
from protocol.mesh import make_config
me, listen, connect, dur = sys.argv[1], sys.argv[2], json.loads(sys.argv[3]), float(sys.argv[4])
conf = make_config({"listen": [listen], "connect": connect, "multicast_scouting": False})
for key, value in json.loads(sys.argv[5]).items():  # the variant's own tuning
    conf.insert_json5(key, json.dumps(value))
out = sys.stdout
def ev(**k):
    out.write(json.dumps({"t": time.time(), **k}) + "\n"); out.flush()
last = {}
def on_sample(s):
    who = str(s.key_expr).rsplit("/", 1)[-1]
    now = time.time()
    if now - last.get(who, 0.0) > 0.3:
        ev(ev="rx", frm=who, gap=now - last.get(who, now))
    last[who] = now
with zenoh.open(conf) as z:
    z.info.declare_transport_events_listener(
        lambda e: ev(ev="open" if e.kind == zenoh.SampleKind.PUT else "close"), history=True)
    z.declare_subscriber("bench/*", on_sample)
    pub = z.declare_publisher(f"bench/{me}", congestion_control=zenoh.CongestionControl.DROP)
    end = time.time() + dur
    data = bytes(1000)
    while time.time() < end:
        pub.put(data)
        time.sleep(0.02)
"""

BOTH = {"a1": ["a2"], "a2": ["a1"]}
ORDERED = {"a1": ["a2"], "a2": []}
REVERSE = {"a1": [], "a2": ["a1"]}


def _tuning(open_timeout_ms: int, init_ms: int, max_ms: int) -> dict:
    return {"transport/unicast/open_timeout": open_timeout_ms, "connect/retry": {
        "period_init_ms": init_ms, "period_max_ms": max_ms, "period_increase_factor": 1.5}}


#: the tuning before protocol/dialling.py: 1 s open timeout, retry 200 / 300 ms
OLD = _tuning(1000, 200, 300)
#: name: (who dials whom, Zenoh config keys over pfleet's tuning; {} = as shipped)
VARIANTS: dict[str, tuple[dict[str, list[str]], dict]] = {
    "both-old": (BOTH, OLD),
    "ordered-old": (ORDERED, OLD),
    "reverse-old": (REVERSE, OLD),
    "both-t500": (BOTH, _tuning(500, 200, 300)),
    "ordered-t500": (ORDERED, _tuning(500, 200, 300)),
    "ordered-t400": (ORDERED, _tuning(400, 100, 150)),
    "both": (BOTH, {}),
    "ordered": (ORDERED, {}),
    "reverse": (REVERSE, {}),
}


def _run_lab(name: str, variant: tuple[dict[str, list[str]], dict], net: int, trials: int,
             seed: int, out: dict) -> None:
    dials, extra = variant
    root = Path(__file__).resolve().parents[1]
    with NetnsLab(["a1", "a2"], net=net, tag=f"d{net}") as lab:
        dur = 5.0 + trials * 14.0
        procs = {}
        for h in ("a1", "a2"):
            ep = f"tcp/{lab.address[h]}:7447"
            conn = [f"tcp/{lab.address[o]}:7447" for o in dials[h]]
            procs[h] = subprocess.Popen(lab.command(h, [
                sys.executable, "-c", PEER, h, ep, json.dumps(conn), str(dur),
                json.dumps(extra)]),
                stdout=subprocess.PIPE, text=True, cwd=root,
                env={"PYTHONPATH": str(root), "PATH": "/usr/bin:/bin"})
        rng = random.Random(seed)
        returns = []
        time.sleep(4.0)
        for _ in range(trials):
            lab.radio_off(["a2"])
            time.sleep(rng.uniform(5.0, 9.0))
            returns.append(time.time())
            lab.radio_on(["a2"])
            time.sleep(4.5)
        events = {}
        for h, p in procs.items():
            p.wait(timeout=dur + 30)
            events[h] = [json.loads(x) for x in p.stdout.read().splitlines() if x.startswith("{")]
        out[name] = (returns, events)


def analyse(returns: list[float], events: dict[str, list[dict]]) -> list[dict]:
    rows = []
    for i, r in enumerate(returns):
        nxt = returns[i + 1] if i + 1 < len(returns) else float("inf")
        for h, evs in events.items():
            opened = [e["t"] for e in evs if e["ev"] == "open" and r <= e["t"] < nxt]
            rx = [e["t"] for e in evs if e["ev"] == "rx" and r <= e["t"] < nxt]
            t_open = opened[0] - r if opened else None
            t_rx = rx[0] - r if rx else None
            empty = t_open is not None and (t_rx is None or t_rx - t_open > 2.0)
            rows.append({"trial": i, "receiver": h, "transport": t_open, "data": t_rx,
                         "empty": empty})
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=8)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--variants", default="both-old,ordered-old,ordered",
                    help=f"comma-separated, of: {', '.join(VARIANTS)}")
    a = ap.parse_args(argv)
    out: dict = {}
    names = a.variants.split(",")
    threads = [threading.Thread(target=_run_lab, args=(n, VARIANTS[n], 230 + i, a.trials,
                                                        a.seed, out))
               for i, n in enumerate(names)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for n in names:
        rows = analyse(*out[n])
        data = [r["data"] for r in rows if r["data"] is not None]
        empty = sum(r["empty"] for r in rows)
        missing = sum(r["data"] is None for r in rows)
        print(f"{n}: {len(rows)} returns x receivers; first sample after the return: "
              f"median {statistics.median(data):.2f} s, max {max(data):.2f} s; "
              f"came back empty (> 2 s without data): {empty}; no data before the next "
              f"trial: {missing}")
        for r in rows:
            print("   ", json.dumps({k: round(v, 3) if isinstance(v, float) else v
                                     for k, v in r.items()}))
    return 0


if __name__ == "__main__":
    sys.exit(main())

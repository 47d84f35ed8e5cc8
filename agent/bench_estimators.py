"""``pfleet bench [estimators]``: speed of the estimators (issue 2's figures).

For M = 1,000 / 10,000 / 100,000 particles: median ns per particle of predict
(eqs. 1-2), measurement update + resample, consensus update (M_j = M / 20), spreading,
and a full step (predict + spreading + measurement + resample, ``pf-spread`` in dropout
so spreading runs at scale 1); and the median ms of one Bayes step (diffusion +
measurement) over 200 m x 200 m and 1 km x 1 km, with the tile-message sizes.
Consensus fusion per step (issue 15): ms to fuse n = 1, 3, 15 messages in one pass and
one by one, PF (M = 2,000, M_j = 100) and Bayes on the 300 m grid (35,175 tiles).
Goals: full PF step at M = 10,000 <= 1 ms, Bayes 200 m step <= 2 ms, one tile message
<= 1 ms on the 300 m grid.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import platform
import time

import numpy as np

from agent.estimators.api import Area, apply_one_by_one
from agent.estimators.factory import make_estimator
from agent.estimators.spreading import spread
from agent.geo import bearing

AGENT = np.array([-20.0, 0.0])
TARGET = np.array([0.0, 50.0])
GOAL_PF_STEP_MS = 1.0
GOAL_BAYES_MS = 2.0
GOAL_TILE_MESSAGE_MS = 1.0
FUSION_N = (1, 3, 15)  # messages in one step: K = 2, ~K = 16 typical, K = 16 worst case


def _median_ns(fn, repeats: int, setup=None) -> float:
    times = []
    for _ in range(repeats):
        if setup is not None:
            setup()
        t0 = time.perf_counter_ns()
        fn()
        times.append(time.perf_counter_ns() - t0)
    return float(np.median(times))


def _converged_cloud(m: int, rng: np.random.Generator) -> np.ndarray:
    return (TARGET + rng.normal(0.0, [1.5, 4.0], (m, 2))).astype(np.float32)


def bench_pf(m: int, repeats: int, seed: int, resampling: str) -> dict[str, float]:
    area = Area(-100.0, -100.0, 100.0, 100.0)
    rng = np.random.default_rng(seed)
    theta = bearing(AGENT, TARGET)
    params = {"M": m, "M_j": max(1, m // 20), "resampling": resampling}
    f = make_estimator("pf", params, area, rng)
    g = make_estimator("pf-spread", params, area, rng)
    g.set_dropout(True)
    f._p = _converged_cloud(m, rng)
    g._p = _converged_cloud(m, rng)
    other = _converged_cloud(m // 20 or 1, rng)

    def reset_f():
        f._p = _converged_cloud(m, rng)

    out = {
        "predict": _median_ns(lambda: f.predict(AGENT), repeats),
        "update_resample": _median_ns(lambda: f.update_bearing(AGENT, theta), repeats),
        "consensus": _median_ns(lambda: f.apply_consensus("b", other), repeats),
        "spreading": _median_ns(lambda: spread(f._p, AGENT, 1.0, "pad", 0.8), repeats, reset_f),
    }

    def full():
        g.predict(AGENT)
        g.update_bearing(AGENT, theta)

    for _ in range(5):  # let the cloud settle into its steady state
        full()
    out["full_step"] = _median_ns(full, repeats)
    res = {k: v / m for k, v in out.items()}  # ns per particle
    res["full_step_ms"] = out["full_step"] / 1e6
    return res


def bench_bayes(side_m: float, repeats: int, seed: int) -> dict[str, float]:
    half = side_m / 2.0
    area = Area(-half, -half, half, half)
    f = make_estimator("bayes", {}, area, np.random.default_rng(seed))
    dense = f.message_bytes()
    a2 = np.array([20.0, 0.0])
    for _ in range(10):  # two agents' bearings: a converged posterior
        f.update_bearing(AGENT, bearing(AGENT, TARGET))
        f.update_bearing(a2, bearing(a2, TARGET))
    theta = bearing(AGENT, TARGET)

    def step():
        f.predict(AGENT)
        f.update_bearing(AGENT, theta)

    ms = _median_ns(step, repeats) / 1e6
    payload = f.consensus_payload()
    g = make_estimator("bayes", {}, area, np.random.default_rng(seed + 1))
    cons = _median_ns(lambda: g.apply_consensus("a", payload), max(3, repeats // 4)) / 1e6
    return {
        "tiles": int(f.grid.n), "step_ms": ms, "consensus_ms": cons,
        "message_bytes_dense": int(dense), "message_bytes_converged": int(f.message_bytes()),
    }


def _fusion_ms(make, msgs, repeats: int) -> dict[str, float]:
    """Median ms to fuse ``msgs`` into a fresh copy of ``make()``: one pass / one by one."""
    out = {}
    for name, fuse in (("one_pass", lambda f: f.apply_consensus_batch(msgs)),
                       ("one_by_one", lambda f: apply_one_by_one(f, msgs))):
        times = []
        for _ in range(repeats):
            f = make()
            t0 = time.perf_counter_ns()
            fuse(f)
            times.append(time.perf_counter_ns() - t0)
        out[name] = float(np.median(times)) / 1e6
    return out


def bench_fusion(repeats: int, seed: int) -> dict[str, dict[str, dict[str, float]]]:
    """Fusing the n messages of one step, PF and Bayes (300 m grid), ms."""
    rng = np.random.default_rng(seed)
    area = Area(-150.0, -50.0, 150.0, 250.0)
    # 6 filters along a 300 m baseline; senders 2..16 cycle through the last 5 of them
    # (the cost of a message depends on its size, not on who sent it)
    agents = [np.array([-150.0 + 60.0 * k, 0.0]) for k in range(6)]
    target = np.array([10.0, 60.0])
    res: dict[str, dict[str, dict[str, float]]] = {"pf": {}, "bayes": {}}
    for kind in ("pf", "bayes"):
        fs = [make_estimator(kind, {}, area, np.random.default_rng(seed + k)) for k in range(6)]
        for _ in range(10):
            for f, a in zip(fs, agents, strict=True):
                f.predict(a)
                f.update_bearing(a, bearing(a, target) + rng.normal(0.0, np.radians(2.0)))
        msgs = [(f"a{k}", fs[1 + k % 5].consensus_payload()) for k in range(2, 17)]
        base = fs[0]
        for n in FUSION_N:
            res[kind][str(n)] = _fusion_ms(lambda b=base: copy.deepcopy(b), msgs[:n], repeats)
    return res


def run(sizes=(1000, 10000, 100000), repeats: float = 1.0, seed: int = 0,
        resampling: str = "multinomial") -> dict:
    pf = {}
    for m in sizes:
        reps = max(5, int(repeats * min(300, 2_000_000 // m)))
        pf[str(m)] = bench_pf(m, reps, seed, resampling)
    bayes = {
        "200m": bench_bayes(200.0, max(5, int(60 * repeats)), seed),
        "1km": bench_bayes(1000.0, max(3, int(10 * repeats)), seed),
    }
    fusion = bench_fusion(max(3, int(20 * repeats)), seed)
    out = {
        "pf_ns_per_particle": pf, "bayes": bayes, "resampling": resampling,
        "fusion_ms": fusion,
        "goals": {"pf_full_step_ms_at_10000": GOAL_PF_STEP_MS, "bayes_200m_step_ms": GOAL_BAYES_MS,
                  "tile_message_300m_ms": GOAL_TILE_MESSAGE_MS},
        "machine": {"python": platform.python_version(), "numpy": np.__version__,
                    "cpus": os.cpu_count(), "processor": platform.machine()},
    }
    if "10000" in pf:
        out["goals"]["pf_met"] = pf["10000"]["full_step_ms"] <= GOAL_PF_STEP_MS
    out["goals"]["bayes_met"] = bayes["200m"]["step_ms"] <= GOAL_BAYES_MS
    out["goals"]["tile_message_met"] = fusion["bayes"]["1"]["one_pass"] <= GOAL_TILE_MESSAGE_MS
    return out


def _print_table(r: dict) -> None:
    cols = ["predict", "update_resample", "consensus", "spreading", "full_step"]
    print(f"particle filter, median ns/particle ({r['resampling']} resampling)")
    print(f"{'M':>8} " + " ".join(f"{c:>16}" for c in cols) + f" {'full step ms':>13}")
    for m, row in r["pf_ns_per_particle"].items():
        print(f"{int(m):>8} " + " ".join(f"{row[c]:>16.1f}" for c in cols)
              + f" {row['full_step_ms']:>13.3f}")
    print("\nBayes filter (1 m hex tiles), median per step (diffusion + measurement)")
    for name, b in r["bayes"].items():
        print(f"  {name:>5}: {b['tiles']:>7} tiles  step {b['step_ms']:7.3f} ms  "
              f"consensus {b['consensus_ms']:7.3f} ms  message {b['message_bytes_dense']:>9} B "
              f"dense, {b['message_bytes_converged']:>7} B converged (sparsified)")
    print("\nconsensus fusion of the n messages of one step, median ms "
          "(PF M=2,000 M_j=100; Bayes 300 m grid, 35,175 tiles)")
    for kind, rows in r["fusion_ms"].items():
        cells = "  ".join(f"n={n}: {v['one_pass']:6.3f} one pass / {v['one_by_one']:6.3f} "
                          f"one by one" for n, v in rows.items())
        print(f"  {kind:>5}: {cells}")
    g = r["goals"]
    if "pf_met" in g:
        print(f"\ngoal PF full step @ M=10,000 <= {g['pf_full_step_ms_at_10000']} ms: "
              f"{'met' if g['pf_met'] else 'NOT met'}")
    print(f"goal Bayes 200 m step <= {g['bayes_200m_step_ms']} ms: "
          f"{'met' if g['bayes_met'] else 'NOT met'}")
    print(f"goal one tile message (300 m grid) <= {g['tile_message_300m_ms']} ms: "
          f"{'met' if g['tile_message_met'] else 'NOT met'}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="pfleet bench estimators",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000, 100000],
                    help="particle counts M (default: 1000 10000 100000)")
    ap.add_argument("--repeats", type=float, default=1.0, help="scale the repetitions")
    ap.add_argument("--resampling", choices=["multinomial", "systematic"], default="multinomial")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    r = run(tuple(args.sizes), args.repeats, args.seed, args.resampling)
    if args.json:
        print(json.dumps(r, indent=2))
    else:
        _print_table(r)
    return 0

"""``pfleet replay RUN_DIR --as-recorded``: every agent's own log through its core again.

Where the joint replay (:mod:`sim.replay`) rebuilds the fleet in simulated time to
inject dropouts, this re-runs each agent exactly as it ran: its recorded vehicle config
(``local/<id>/config``), the missions it was handed (``local/<id>/mission``, switches
included, at the same steps) and every input it recorded, in call order
(:func:`agent.replaylog.replay`). The estimates must equal the ones it published, bit
for bit; the summary says so per agent and filter.

Output (``--out DIR``): ``DIR/as_recorded.npz`` (``<agent>/<filter>/{t,mean,tiled}``
of the replay) and ``DIR/as_recorded.json`` (per agent and filter: steps, estimates
recorded, replayed, identical).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from agent.replaylog import recorded_config, replay
from protocol.keys import Keys
from protocol.log import read_log
from protocol.messages import Estimate


def replay_agent(path: Path) -> dict[str, Any] | None:
    """Replay one agent's log; per filter: arrays and the comparison (None: not an agent
    log with a recorded config)."""
    cfg = recorded_config(path)
    if cfg is None or not cfg.is_agent:
        return None
    keys = Keys(cfg.prefix)
    recorded: dict[str, list[Estimate]] = {}
    for rec in read_log(path):
        m = rec.message
        if isinstance(m, Estimate) and m.agent == cfg.vehicle.id and \
                rec.topic == keys.estimate(m.agent, m.filter):
            recorded.setdefault(m.filter, []).append(m)
    replayed: dict[str, list[tuple[float, np.ndarray, np.ndarray]]] = {}
    steps = 0
    for out in replay(path, cfg):
        if not out.ready:
            continue
        steps += 1
        for f in out.filters:
            replayed.setdefault(f.name, []).append((out.t, f.estimate.mean,
                                                    f.estimate.tiled_mean))
    filters = {}
    for name in sorted(set(recorded) | set(replayed)):
        rec_f, rep_f = recorded.get(name, []), replayed.get(name, [])
        same = len(rec_f) == len(rep_f) and all(
            np.array_equal(r.mean, p[1]) and np.array_equal(r.tiled_mean, p[2])
            for r, p in zip(rec_f, rep_f, strict=True))
        filters[name] = {"recorded": len(rec_f), "replayed": len(rep_f), "identical": same,
                         "t": np.array([p[0] for p in rep_f]),
                         "mean": np.array([p[1] for p in rep_f]).reshape(-1, 2),
                         "tiled": np.array([p[2] for p in rep_f]).reshape(-1, 2)}
    return {"agent": cfg.vehicle.id, "steps": steps, "filters": filters}


def run(run_dir: str | Path, out_dir: str | Path) -> dict[str, Any]:
    """Replay every agent log of ``run_dir``; writes the outputs, returns the summary."""
    rd, out = Path(run_dir), Path(out_dir)
    if not rd.is_dir():
        raise FileNotFoundError(f"{rd}: no such run directory")
    results = [r for p in sorted(rd.glob("*.mcap")) if (r := replay_agent(p)) is not None]
    if not results:
        raise FileNotFoundError(f"{rd}: no agent log with a recorded config "
                                "(local/<id>/config) to replay as recorded")
    out.mkdir(parents=True, exist_ok=True)
    arrays = {f"{r['agent']}/{f}/{k}": v[k] for r in results for f, v in r["filters"].items()
              for k in ("t", "mean", "tiled")}
    np.savez_compressed(out / "as_recorded.npz", **arrays)
    summary = {"run": str(rd), "agents": {
        r["agent"]: {"steps": r["steps"], "filters": {
            f: {k: v[k] for k in ("recorded", "replayed", "identical")}
            for f, v in r["filters"].items()}} for r in results}}
    summary["identical"] = all(f["identical"] for a in summary["agents"].values()
                               for f in a["filters"].values())
    (out / "as_recorded.json").write_text(json.dumps(summary, indent=1) + "\n")
    return summary

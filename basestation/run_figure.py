"""A picture of one run: tracks, estimates and error over time (``RUN_DIR/run.png``).

``pfleet loopback`` writes it at the end of every run and prints its path;
``pfleet log plot RUN_DIR`` draws it for any run with a ``mission.toml``. Left: the
map in local metres -- each vehicle's track from its own log (the target's is the
ground truth), each filter's estimate track of the first agent, the search area.
Right: each agent's and filter's error (distance of the estimate's mean from the
ground truth at the estimate's time, as in ``summary.json``) over time, with the
link-loss windows shaded. Everything is read from the recorded logs.
"""

from __future__ import annotations

import math
from collections import defaultdict
from pathlib import Path
from typing import Any

from basestation.summary import _interp, _truth
from protocol import Estimate, Keys, VehicleState
from protocol.log import read_log

FILENAME = "run.png"


def _tracks(run_dir: Path, vehicles: list[str], keys: Keys) -> dict[str, list[tuple]]:
    out: dict[str, list[tuple]] = {}
    for v in vehicles:
        p = run_dir / f"{v}.mcap"
        if p.is_file():
            out[v] = sorted((r.message.time, r.message.east, r.message.north)
                            for r in read_log(p, [keys.state(v)])
                            if isinstance(r.message, VehicleState))
    return out


def _estimates(run_dir: Path, agent: str, filters: list[str],
               keys: Keys) -> dict[str, list[tuple]]:
    p = run_dir / f"{agent}.mcap"
    est: dict[str, list[tuple]] = defaultdict(list)
    if p.is_file():
        for r in read_log(p, [keys.estimate(agent, f) for f in filters]):  # decode only these
            m = r.message
            if isinstance(m, Estimate) and m.agent == agent:
                est[m.filter].append((m.time, float(m.mean[0]), float(m.mean[1])))
    return est


def plot_run(run_dir: str | Path, out: str | Path | None = None) -> Path:
    """``pfleet log plot``: the figure of any run directory with a ``mission.toml``.

    Uses the run's ``summary.json`` when there is one (loopback), else computes the
    summary from the logs (a field run, a generated one).
    """
    import json

    from basestation.mission import load
    from basestation.summary import summarize

    run_dir = Path(run_dir)
    mission = load(run_dir / "mission.toml")
    f = run_dir / "summary.json"
    summary = json.loads(f.read_text()) if f.is_file() else summarize(
        run_dir, [v.id for v in mission.agents], mission.target.id,
        [x.name for x in mission.agent.filters], mission.prefix)
    return run_figure(run_dir, summary, mission, out)


def run_figure(run_dir: str | Path, summary: dict[str, Any], mission: Any,
               out: str | Path | None = None) -> Path:
    """Draw ``out`` (default ``RUN_DIR/run.png``) from the logs and ``summary``
    (its t0 and link windows)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run_dir = Path(run_dir)
    keys = Keys(mission.prefix)
    agents = [v.id for v in mission.agents]
    target = mission.target.id
    t0 = float(summary.get("t0") or 0.0)
    times, pts = _truth([run_dir / f"{target}.mcap", run_dir / "base.mcap"], target, keys)
    tracks = _tracks(run_dir, [v.id for v in mission.vehicles], keys)
    fig, (ax_map, ax_err) = plt.subplots(1, 2, figsize=(13, 5.5),
                                         gridspec_kw={"width_ratios": [1, 1.4]})
    a = mission.area
    ax_map.add_patch(plt.Rectangle((a.xmin, a.ymin), a.xmax - a.xmin, a.ymax - a.ymin,
                                   fill=False, ls="--", color="0.5", label="search area"))
    cycle = [c for i, c in enumerate(plt.rcParams["axes.prop_cycle"].by_key()["color"])
             if i != 3]  # C3 is red: the target's
    colour = {v: cycle[i % len(cycle)] for i, v in enumerate(agents)}
    styles = ["-", "--", ":", "-."]
    filters = list(summary.get("filters") or [f.name for f in mission.agent.filters])
    for v in mission.vehicles:
        tr = tracks.get(v.id) or []
        if not tr:
            continue
        c = "tab:red" if v.id == target else colour.get(v.id, "0.4")
        ax_map.plot([x[1] for x in tr], [x[2] for x in tr], color=c, lw=2 if v.id == target
                    else 1.2, label=f"{v.id} ({'truth' if v.id == target else v.role})")
        ax_map.plot(tr[-1][1], tr[-1][2], marker="^", color=c, ms=8)
    for ai, ag in enumerate(agents):
        est = _estimates(run_dir, ag, filters, keys)
        c = colour[ag]
        for fi, f in enumerate(filters):
            e = est.get(f, [])
            if not e:
                continue
            if ai == 0:
                ax_map.plot([x[1] for x in e], [x[2] for x in e], ls=styles[fi % 4], lw=0.8,
                            alpha=0.8, color="0.2", label=f"{ag} {f} estimate")
            errs = []
            for t, ex, ny in e:
                p = _interp(times, pts, t)
                errs.append((t - t0, math.hypot(ex - p[0], ny - p[1]) if p else math.nan))
            ax_err.plot([x[0] for x in errs], [x[1] for x in errs], color=c,
                        ls=styles[fi % 4], lw=1.0, label=f"{ag} {f}")
    ax_map.set_aspect("equal", adjustable="datalim")
    ax_map.set_xlabel("east (m)")
    ax_map.set_ylabel("north (m)")
    ax_map.set_title(f"{mission.name}: tracks and estimates")
    ax_map.legend(fontsize=7, loc="best")
    for k, (w0, w1) in enumerate(summary.get("link_windows") or []):
        end = w1 if w1 is not None else ax_err.get_xlim()[1]
        ax_err.axvspan(w0, end, color="tab:red", alpha=0.12,
                       label="link loss" if k == 0 else None)
    ax_err.set_xlabel("time from start (s)")
    ax_err.set_ylabel("error of the estimate (m)")
    ax_err.set_yscale("log")
    ax_err.set_title("error over time (shaded: link-loss windows)")
    ax_err.grid(True, which="both", alpha=0.3)
    ax_err.legend(fontsize=7, ncol=2, loc="upper right")
    fig.tight_layout()
    out = Path(out) if out is not None else run_dir / FILENAME
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out

"""PNG figures like the paper's Figs. 3-7 (matplotlib, Agg backend, no display).

* ``fig3_trajectories.png``  agent and target tracks per run (paper Fig. 3)
* ``fig4_estimate.png``      agent 1's estimates vs truth, mission 1 (Fig. 4)
* ``fig5_singularity.png``   agent 1's error vs singularity score, mission 3 (Fig. 5)
* ``fig6_dropout_event.png`` error through one injected dropout (Fig. 6)
* ``fig7_dropout_stats.png`` mean peak-to-base ratio and recovery time vs duration (Fig. 7)
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from sim.evaluation.report import FILTER_NAMES, _order  # noqa: E402
from sim.evaluation.results import Series  # noqa: E402

COLORS = {"bayes": "tab:blue", "pf": "tab:orange", "pf-spread": "tab:green",
          "pf-fused": "tab:purple"}


def _save(fig, path: Path) -> Path:
    """Lay out, write as PNG and free the figure."""
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _pick(series: Sequence[Series], mission: int) -> list[Series]:
    """Series of the first run of ``mission`` (or of the first run at all)."""
    runs = [s.run for s in series if s.mission == mission] or [s.run for s in series]
    return [s for s in series if s.run == runs[0]] if runs else []


def _first_agent(ss: Sequence[Series]) -> list[Series]:
    if not ss:
        return []
    a = sorted({s.agent for s in ss})[0]
    return sorted((s for s in ss if s.agent == a), key=lambda s: _order([s.filter]))


def fig_trajectories(series: Sequence[Series], path: Path) -> Path:
    runs = sorted({s.run for s in series})
    n = max(len(runs), 1)
    cols = min(n, 2)
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(5 * cols, 4.5 * rows), squeeze=False)
    for ax, run in zip(axes.flat, runs, strict=False):
        ss = [s for s in series if s.run == run]
        f0 = ss[0].filter
        # Markers at the final positions: a vehicle that holds station (or two agents
        # sharing one orbit) would otherwise not show at all.
        agents = [s for s in ss if s.filter == f0 and s.agent_pos is not None]
        for i, s in enumerate(agents):
            (line,) = ax.plot(s.agent_pos[:, 0], s.agent_pos[:, 1], lw=1.2,
                              ls=("-", "--", "-.", ":")[i % 4], label=s.agent)
            ax.plot(*s.agent_pos[-1], "o", color=line.get_color(), ms=6)
        truth = ss[0].truth
        ax.plot(truth[:, 0], truth[:, 1], "k--", lw=1.0, label="target")
        ax.plot(*truth[-1], "k*", ms=11)
        title = f"mission {ss[0].mission}" if ss[0].mission else run
        ax.set_title(title)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("east (m)")
        ax.set_ylabel("north (m)")
        ax.legend(fontsize=7)
    for ax in list(axes.flat)[len(runs) :]:
        ax.axis("off")
    fig.suptitle("Agent and target trajectories")
    return _save(fig, path)


def fig_estimate(series: Sequence[Series], path: Path) -> Path:
    ss = _first_agent(_pick(series, 1))
    fig, axes = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    if ss:
        for i, lab in enumerate(("east (m)", "north (m)")):
            ax = axes[i]
            ax.plot(ss[0].t, ss[0].truth[:, i], "k", lw=1.5, label="truth")
            for s in ss:
                ax.plot(s.t, s.tiled[:, i], lw=0.9, color=COLORS.get(s.filter),
                        label=FILTER_NAMES.get(s.filter, s.filter))
            ax.set_ylabel(lab)
        axes[0].legend(fontsize=7, ncol=2)
        axes[0].set_title(f"Target estimates of {ss[0].agent}, {ss[0].run} (tiled)")
    axes[1].set_xlabel("time (s)")
    return _save(fig, path)


def fig_singularity(series: Sequence[Series], path: Path) -> Path:
    ss = _first_agent(_pick(series, 3))
    fig, ax = plt.subplots(figsize=(8, 4))
    if ss:
        for s in ss:
            ax.plot(s.t, s.errors("tiled"), lw=0.9, color=COLORS.get(s.filter),
                    label=FILTER_NAMES.get(s.filter, s.filter))
        ax2 = ax.twinx()
        ax2.plot(ss[0].t, ss[0].score, "k:", lw=1.2, label="singularity score")
        ax2.axhline(0.33, color="grey", lw=0.6)
        ax2.set_ylim(0, 1.05)
        ax2.set_ylabel("singularity score")
        ax.set_title(f"Error vs singularity score, {ss[0].agent}, {ss[0].run}")
        ax.legend(fontsize=7, loc="upper left")
        ax2.legend(fontsize=7, loc="upper right")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("error (m)")
    return _save(fig, path)


def fig_dropout_event(sweep: Sequence[Series], path: Path, duration: float = 10.0) -> Path:
    fig, ax = plt.subplots(figsize=(8, 4))
    cand = [s for s in sweep if s.events]
    if cand:
        durs = sorted({s.duration for s in cand})
        dur = min(durs, key=lambda d: abs(d - duration))
        ss = _first_agent(_pick([s for s in cand if s.duration == dur], 1))
        starts = sorted({e.start for s in ss for e in s.events})
        mid = starts[len(starts) // 2]
        ss = [s for s in ss if any(e.start == mid for e in s.events)]
        ev = next(e for e in ss[0].events if e.start == mid)
        lo, hi = ev.start - 10.0, ev.end + 25.0
        for s in ss:
            sel = (s.t >= lo) & (s.t <= hi)
            ax.plot(s.t[sel], s.errors("tiled")[sel], lw=1.0, color=COLORS.get(s.filter),
                    label=FILTER_NAMES.get(s.filter, s.filter))
        ax.axvspan(ev.start, ev.end, color="red", alpha=0.12, label="dropout")
        ax.set_title(f"Error through a {dur:g} s dropout, {ss[0].agent}, {ss[0].run}")
        ax.legend(fontsize=7)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("error (m)")
    return _save(fig, path)


def fig_dropout_stats(doc: dict, path: Path, kind: str = "tiled") -> Path:
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    stats = doc.get("dropout", {}).get(kind, {})
    for f in _order(list(stats)):
        rows = stats[f]
        d = np.array([r["duration_s"] for r in rows], dtype=float)
        for ax, key in zip(axes, ("mean_ratio", "mean_recovery_s"), strict=True):
            y = np.array([np.nan if r[key] is None else r[key] for r in rows], dtype=float)
            ax.plot(d, y, "o-", color=COLORS.get(f), label=FILTER_NAMES.get(f, f))
    axes[0].set_ylabel("mean peak-to-base error ratio")
    axes[1].set_ylabel("mean recovery time (s)")
    for ax in axes:
        ax.set_xlabel("dropout duration (s)")
        if stats:
            ax.legend(fontsize=7)
        else:  # --no-sweep: say so rather than draw an empty, unexplained plot
            ax.text(0.5, 0.5, "no dropout sweep in this evaluation", ha="center",
                    va="center", transform=ax.transAxes)
        ax.grid(alpha=0.3)
    fig.suptitle(f"Dropout statistics ({kind} estimate, {doc.get('dropout_scope', 'all runs')})")
    return _save(fig, path)


def write_all(out_dir: Path | str, nominal: Sequence[Series], sweep: Sequence[Series],
              doc: dict) -> list[Path]:
    """All five figures into ``out_dir``; returns their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    return [
        fig_trajectories(nominal, out / "fig3_trajectories.png"),
        fig_estimate(nominal, out / "fig4_estimate.png"),
        fig_singularity(nominal, out / "fig5_singularity.png"),
        fig_dropout_event(sweep, out / "fig6_dropout_event.png"),
        fig_dropout_stats(doc, out / "fig7_dropout_stats.png"),
    ]

"""Aggregate replayed series into the paper's Results numbers (the ``results.json`` dict).

A :class:`Series` is what one filter of one agent produced over one replay of one run
(continuous and tiled estimates, their covariance, the truth, the singularity score,
the PCRLB, the injected dropouts). :func:`summarise` pools series like the paper does
("across all four missions", both agents) per filter and per estimate kind:

* ``table1`` / ``table2`` / ``pcrlb`` from the replays without dropout;
* ``dropout`` (Figs. 6-7) and the during/after-dropout ``nees`` from the sweep replays:
  as the paper did it, on mission 1 only (``dropout_scope``; all runs when none is
  mission 1), and pooled over every run as an extra (``dropout_pooled``);
* per run (``per_run``) also the efficiency ratio RMSE / sqrt(trace PCRLB) and the NEES
  mean, since a pooled ratio hides missions that differ by a factor of 4.

The dict it returns is what ``results.json`` holds (schema
``sim/evaluation/results.schema.json``) and what ``report.md`` renders, so the two never
disagree.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from sim.evaluation import metrics as m

SCHEMA_ID = "pfleet-results/1"
#: the two estimates every error is computed on (the paper compares "tiled")
ESTIMATES = ("tiled", "continuous")
#: NEES "after a dropout" window: the first 10 s after consensus resumes
AFTER_WINDOW_S = 10.0
#: the paper's dropout experiment: "injected ... multiple times throughout mission 1"
PAPER_DROPOUT_MISSION = 1


@dataclass
class Series:
    """One filter of one agent over one replay of one run (all arrays share ``t``)."""

    run: str
    agent: str
    filter: str
    t: np.ndarray  # (N,) s from mission start
    truth: np.ndarray  # (N, 2) target truth, local metres
    est: np.ndarray  # (N, 2) continuous estimate
    tiled: np.ndarray  # (N, 2) tiled estimate (1 m hex tiles)
    cov: np.ndarray  # (N, 2, 2) covariance of the estimate's distribution
    score: np.ndarray  # (N,) singularity score s = tanh(sigma_min(J))
    pcrlb: np.ndarray | None = None  # (N, 2, 2) PCRLB on the position error
    agent_pos: np.ndarray | None = None  # (N, 2) this agent's position
    events: tuple[m.DropoutEvent, ...] = ()
    duration: float | None = None  # sweep dropout duration; None = no dropout
    mission: int | None = None
    extra: dict = field(default_factory=dict)

    def estimate(self, kind: str) -> np.ndarray:
        """The ``"tiled"`` or ``"continuous"`` estimate."""
        return self.tiled if kind == "tiled" else self.est

    def errors(self, kind: str) -> np.ndarray:
        return m.position_errors(self.estimate(kind), self.truth)


def clean(x):
    """JSON-safe copy: numpy scalars -> Python, NaN/inf -> None, tuples -> lists."""
    if isinstance(x, dict):
        return {str(k): clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [clean(v) for v in x]
    if isinstance(x, np.ndarray):
        return clean(x.tolist())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    return x


def _cat(arrs: Iterable[np.ndarray]) -> np.ndarray:
    arrs = list(arrs)
    return np.concatenate(arrs) if arrs else np.array([])


def _filters(series: Sequence[Series]) -> list[str]:
    return sorted({s.filter for s in series})


def _table1_2(series: Sequence[Series], kind: str) -> tuple[dict, dict, dict]:
    t1, t2, pc = {}, {}, {}
    for f in _filters(series):
        ss = [s for s in series if s.filter == f]
        err = _cat(s.errors(kind) for s in ss)
        score = _cat(s.score for s in ss)
        t1[f] = m.error_stats(err).as_dict()
        sp = m.split_rmse(err, score)
        t2[f] = {
            "spearman": m.spearman(err, score),
            "nominal_rmse": sp.nominal,
            "singular_rmse": sp.singular,
            "n_nominal": sp.n_nominal,
            "n_singular": sp.n_singular,
        }
        with_pc = [s for s in ss if s.pcrlb is not None]
        if with_pc:
            e = _cat(s.errors(kind) for s in with_pc)
            p = np.concatenate([s.pcrlb for s in with_pc])
            pc[f] = {
                "rmse": m.rmse(e),
                "bound_rmse": float(np.sqrt(np.nanmean(m.sqrt_trace(p) ** 2))),
                "ratio": m.pcrlb_ratio(e, p),
            }
    return t1, t2, pc


def _per_run(series: Sequence[Series]) -> list[dict]:
    rows = []
    for run in sorted({s.run for s in series}):
        for f in _filters(series):
            ss = [s for s in series if s.run == run and s.filter == f]
            if not ss:
                continue
            for kind in ESTIMATES:
                err = _cat(s.errors(kind) for s in ss)
                score = _cat(s.score for s in ss)
                st, sp = m.error_stats(err), m.split_rmse(err, score)
                pc = [s for s in ss if s.pcrlb is not None]
                ratio = (m.pcrlb_ratio(_cat(s.errors(kind) for s in pc),
                                       np.concatenate([s.pcrlb for s in pc]))
                         if pc else float("nan"))
                nees = m.nees_summary(_cat(m.nees(s.estimate(kind), s.truth, s.cov)
                                           for s in ss)).mean
                rows.append(
                    {
                        "run": run,
                        "mission": ss[0].mission,
                        "filter": f,
                        "estimate": kind,
                        "rmse": st.rmse,
                        "std": st.std,
                        "max": st.max,
                        "spearman": m.spearman(err, score),
                        "nominal_rmse": sp.nominal,
                        "singular_rmse": sp.singular,
                        "singular_fraction": sp.n_singular / max(st.n, 1),
                        "pcrlb_ratio": ratio,
                        "nees_mean": nees,
                    }
                )
    return rows


def _control(nominal: Series | None, s: Series, kind: str) -> list[float]:
    """Recovery time of each of ``s``'s events measured on the replay *without* dropout
    (same run, agent, filter, baseline and horizon): how long the undisturbed error takes
    to stay within the recovery band for the hold time. A dropout recovery time close
    to it means the filter was back at once; the rest is the error's own fluctuation."""
    if nominal is None or not s.t.size:
        return [float("nan")] * len(s.events)
    hz = float(s.t[-1]) + 1e-9
    return [m.dropout_event(nominal.t, nominal.errors(kind), ev, horizon=hz).recovery_time
            for ev in sorted(s.events, key=lambda ev: ev.start)]


def dropout_rows(sweep: Sequence[Series], nominal: Sequence[Series] = ()) -> list[dict]:
    """Per-event dropout metrics of every sweep series, both estimates (with the
    no-dropout control of :func:`_control` when the ``nominal`` series are given)."""
    rows = []
    base = {(n.run, n.agent, n.filter): n for n in nominal}
    for s in sweep:
        for kind in ESTIMATES:
            ctl = _control(base.get((s.run, s.agent, s.filter)), s, kind)
            evs = sorted(s.events, key=lambda ev: ev.start)
            for d, c in zip(m.dropout_events(s.t, s.errors(kind), evs), ctl, strict=True):
                rows.append(
                    {
                        "run": s.run,
                        "mission": s.mission,
                        "agent": s.agent,
                        "filter": s.filter,
                        "estimate": kind,
                        "duration_s": s.duration,
                        "start_s": d.start,
                        "baseline": d.baseline,
                        "peak": d.peak,
                        "ratio": d.ratio,
                        "recovery_s": d.recovery_time,
                        "recovered": d.recovered,
                        "recovery_first_s": d.first_below,
                        "recovery_control_s": c,
                    }
                )
    return rows


def _nanmean(x: list[float]) -> float:
    a = np.asarray(x, dtype=float)
    a = a[np.isfinite(a)]
    return float(np.mean(a)) if a.size else float("nan")


def dropout_stats(rows: Sequence[dict]) -> dict:
    """Figs. 6-7: mean peak-to-base ratio and mean recovery time per filter and duration.

    Recovery times are averaged over recovered events; ``n_unrecovered`` counts the
    censored ones (no recovery before the next dropout / the end of the run).
    """
    out: dict = {}
    for kind in ESTIMATES:
        out[kind] = {}
        for f in sorted({r["filter"] for r in rows}):
            lst = []
            durs = sorted({r["duration_s"] for r in rows if r["filter"] == f})
            for dur in durs:
                rr = [
                    r for r in rows
                    if r["filter"] == f and r["estimate"] == kind and r["duration_s"] == dur
                ]
                lst.append(
                    {
                        "duration_s": dur,
                        "mean_ratio": _nanmean([r["ratio"] for r in rr]),
                        "median_ratio": float(np.nanmedian([r["ratio"] for r in rr]))
                        if rr and np.isfinite([r["ratio"] for r in rr]).any()
                        else float("nan"),
                        "mean_peak": _nanmean([r["peak"] for r in rr]),
                        "mean_baseline": _nanmean([r["baseline"] for r in rr]),
                        "mean_recovery_s": _nanmean([r["recovery_s"] for r in rr]),
                        "mean_recovery_first_s": _nanmean([r.get("recovery_first_s")
                                                           for r in rr]),
                        "mean_recovery_control_s": _nanmean([r.get("recovery_control_s")
                                                             for r in rr]),
                        "n_events": len(rr),
                        "n_unrecovered": sum(not r["recovered"] for r in rr),
                    }
                )
            out[kind][f] = lst
    return out


def _nees(nominal: Sequence[Series], sweep: Sequence[Series], kind: str) -> dict:
    out = {}
    for f in _filters(list(nominal) + list(sweep)):
        nom = [s for s in nominal if s.filter == f]
        swp = [s for s in sweep if s.filter == f]
        vals_nom = _cat(m.nees(s.estimate(kind), s.truth, s.cov) for s in nom)
        geo_nom = _cat(s.score >= m.SINGULAR_THRESHOLD for s in nom).astype(bool)
        during, after = [], []
        for s in swp:
            v = m.nees(s.estimate(kind), s.truth, s.cov)
            during.append(v[m.dropout_mask(s.t, s.events)])
            after.append(v[m.dropout_mask(s.t, s.events, after=AFTER_WINDOW_S)])
        out[f] = {
            "nominal": m.nees_summary(vals_nom).as_dict(),
            "nominal_geometry": m.nees_summary(vals_nom[geo_nom]).as_dict(),
            "during": m.nees_summary(_cat(during)).as_dict(),
            "after": m.nees_summary(_cat(after)).as_dict(),
        }
    return out


def summarise(
    nominal: Sequence[Series],
    sweep: Sequence[Series],
    *,
    runs: Sequence[dict],
    config: dict,
    timing: dict | None = None,
    include_events: bool = True,
) -> dict:
    """The whole ``results.json`` document (JSON-safe: NaN -> null)."""
    doc: dict = {
        "schema": SCHEMA_ID,
        "runs": list(runs),
        "filters": _filters(list(nominal) + list(sweep)),
        "estimates": list(ESTIMATES),
        "config": dict(config),
        "table1": {},
        "table2": {},
        "pcrlb": {},
        "nees": {},
    }
    for kind in ESTIMATES:
        t1, t2, pc = _table1_2(nominal, kind)
        doc["table1"][kind], doc["table2"][kind], doc["pcrlb"][kind] = t1, t2, pc
        doc["nees"][kind] = _nees(nominal, sweep, kind)
    doc["per_run"] = _per_run(nominal)
    rows = dropout_rows(sweep, nominal)
    paper = [r for r in rows if r["mission"] == PAPER_DROPOUT_MISSION]
    doc["dropout_scope"] = f"mission {PAPER_DROPOUT_MISSION}" if paper else "all runs"
    doc["dropout"] = dropout_stats(paper or rows)
    doc["dropout_pooled"] = dropout_stats(rows)
    if include_events:
        doc["dropout_events"] = rows
    doc["timing"] = dict(timing or {})
    return clean(doc)

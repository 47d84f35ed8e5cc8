"""Regenerate ``docs/results.md``: the four synthetic missions through ``pfleet evaluate``.

``python -m sim.report_results [--work runs/results] [--out docs/results.md]``
(``make results``): generates missions 1-4 (10 min each, two agents, seed 0,
``pfleet generate --inputs-only``) unless already there from the same mission file,
runs ``pfleet evaluate`` on them (full dropout sweep, the missions' four filters, both
cores), and
writes the README's Results section (the paper's Tables I and II beside pfleet's) from
``results.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from sim.evaluation.report import dropout_md, nees_md, pcrlb_md, table1_md, table2_md

#: the paper's three filters (its qualitative claims are checked on these only)
PAPER_FILTERS = ("bayes", "pf", "pf-spread")

COMMAND = "make results"
RECIPE = (
    "$(BIN)/python -m sim.report_results --work runs/results --out docs/results.md"
    " --readme README.md"
)


#: per-mission tables: (header, per_run key, decimals)
ACCURACY_COLUMNS = (("RMSE", "rmse", 3), ("Spearman", "spearman", 3),
                    ("Nom. RMSE", "nominal_rmse", 3), ("Sng. RMSE", "singular_rmse", 3),
                    ("singular share", "singular_fraction", 2))
EFFICIENCY_COLUMNS = (("RMSE", "rmse", 3), ("RMSE / sqrt(tr PCRLB)", "pcrlb_ratio", 2),
                      ("NEES mean", "nees_mean", 2))


def _per_mission(doc: dict, columns=ACCURACY_COLUMNS) -> str:
    """One row per mission and filter (tiled estimate) with ``columns`` of ``per_run``."""
    rows = ["| mission | filter | " + " | ".join(h for h, _, _ in columns) + " |",
            "|---|---|" + "---:|" * len(columns)]
    for r in doc["per_run"]:
        if r["estimate"] != "tiled":
            continue
        cells = ["–" if r.get(k) is None else f"{r[k]:.{nd}f}" for _, k, nd in columns]
        rows.append(f"| {r['mission']} | `{r['filter']}` | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def _spreading_sentence(doc: dict) -> str:
    """Spreading vs no spreading at the longest dropout, from the numbers."""
    d = doc.get("dropout", {}).get("tiled", {})
    if "pf" not in d or "pf-spread" not in d or not d["pf"]:
        return ""
    a, b = d["pf"][-1], d["pf-spread"][-1]
    if None in (a["mean_ratio"], b["mean_ratio"], a["mean_recovery_s"], b["mean_recovery_s"]):
        return ""
    verb = "lowers" if b["mean_ratio"] < a["mean_ratio"] else "does not lower"
    return (
        f" At {a['duration_s']:g} s, spreading {verb} the mean peak-to-base ratio "
        f"({b['mean_ratio']:.2f} vs {a['mean_ratio']:.2f} without) and recovers in "
        f"{b['mean_recovery_s']:.1f} s vs {a['mean_recovery_s']:.1f} s; the paper saw "
        "spreading lower the peak a little and recover marginally faster. With simulated "
        "bearings that are unbiased and a target that keeps its course through the "
        "dropout, the clustered, unspread cloud is not penalised the way the field data "
        "penalised it (a likely reason, not a measured one)."
    )


def _claims(doc: dict) -> tuple[list[str], list[str]]:
    """The paper's qualitative findings, each checked on ``doc``: (held, not held)."""
    t2 = doc["table2"]["tiled"]
    fs = [f for f in PAPER_FILTERS if f in t2]
    held, failed = [], []

    def check(ok: bool, text: str, otherwise: str | None = None) -> None:
        """``text`` states the finding; ``otherwise`` how it failed (default: ``text``)."""
        if ok:
            held.append(text)
        else:
            failed.append(otherwise or text)

    nom = [t2[f]["nominal_rmse"] for f in fs if t2[f]["nominal_rmse"] is not None]
    if nom:
        check(max(nom) - min(nom) < 0.5, "the three filters are within 0.5 m of each other "
              f"on nominal geometry ({min(nom):.2f}-{max(nom):.2f} m RMSE)")
    check(all((t2[f]["spearman"] or 0) < 0 for f in fs), "error rises as the singularity "
          "score falls (negative Spearman for every filter)")
    ratio = {f: (t2[f]["singular_rmse"] or 0) / (t2[f]["nominal_rmse"] or np.inf) for f in fs}
    check(all(r > 2 for r in ratio.values()),
          "singular RMSE is more than twice the nominal one for every filter",
          "singular RMSE is not more than twice the nominal one for every filter ("
          + ", ".join(f"`{f}` {r:.2f}x" for f, r in ratio.items()) + ")")
    d = {f: v for f, v in doc.get("dropout", {}).get("tiled", {}).items() if f in PAPER_FILTERS}
    if d:
        rising = all(all(v[i + 1]["mean_ratio"] > v[i]["mean_ratio"]
                             for i in range(len(v) - 1)) for v in d.values())
        check(rising, "the mean peak-to-base ratio rises with the dropout duration")
        if "bayes" in d:
            rec = {f: np.nanmean([np.nan if r["mean_recovery_s"] is None else r["mean_recovery_s"]
                                  for r in v]) for f, v in d.items()}
            rat = {f: np.nanmean([r["mean_ratio"] for r in v]) for f, v in d.items()}
            check(min(rec, key=rec.get) == "bayes" and min(rat, key=rat.get) == "bayes",
                  "the Bayes filter has the lowest ratio and the fastest recovery")
    return held, failed


def _differences(doc: dict) -> str:
    held, failed = _claims(doc)
    t1 = doc["table1"]["tiled"]
    parts = [
        "The paper's numbers come from field data (GPS/INS truth, a real lake, real "
        "vehicle dynamics); ours from simulated vehicles with the missions' noise "
        "(sigma 1.5 deg, no bias, no GPS error), so the comparison is qualitative."
    ]
    if held:
        parts.append("As in the paper: " + "; ".join(held) + ".")
    if failed:
        parts.append("Unlike the paper: " + "; ".join(failed) + ".")
    sing = doc["table2"]["tiled"].get("bayes") or next(iter(doc["table2"]["tiled"].values()))
    n = sing["n_nominal"] + sing["n_singular"]
    m2 = {r["filter"]: r for r in doc["per_run"]
          if r["estimate"] == "tiled" and r["mission"] == 2}
    text = (f"{sing['n_singular'] / max(n, 1):.0%} of the synthetic samples are singular "
            "(s < 0.33; mission 2's distant target always is), so the pooled Table I "
            "is dominated by singular geometry")
    if "bayes" in m2 and "pf" in m2 and "bayes" in t1:
        nees = doc["nees"]["tiled"].get("bayes", {}).get("nominal", {})
        text += (f": in mission 2 the Bayes filter's RMSE is {m2['bayes']['rmse']:.1f} m "
                 f"against {m2['pf']['rmse']:.1f} m for the particle filter")
        if nees.get("mean") is not None:
            text += (f", and its NEES (mean {nees['mean']:.0f}, "
                     f"{nees['frac_above']:.0%} of samples above the 95 % bound) shows it "
                     "overconfident, as expected when tile probabilities are multiplied at "
                     "every consensus so the same information is counted again and again "
                     "(the estimators' `fusion = \"channel\"` option divides the common part "
                     "out: `pfleet evaluate RUNS --filters bayes --param fusion=channel`; "
                     "it cannot be exact while the grid diffuses, and `fusion = \"chernoff\"`,"
                     " a geometric mean, is consistent by construction; both measured in "
                     "docs/estimators.md); the paper's Table I has Bayes only "
                     "0.12 m behind")
    parts.append(text + ".")
    parts.append(
        "Mission 3's target crosses the agents' baseline obliquely: crossing square-on it "
        "would move only along the well-observed axis while the geometry is singular, and "
        "the singularity would cost nothing (docs/missions.md)."
    )
    fused = _fused_sentence(doc)
    return " ".join(parts) + _spreading_sentence(doc) + (" " + fused if fused else "")


def _mean_recovery(doc: dict, f: str, key: str = "dropout") -> float | None:
    """Mean recovery time (s) over the sweep's durations, tiled estimate."""
    rows = doc.get(key, {}).get("tiled", {}).get(f, [])
    v = [r["mean_recovery_s"] for r in rows if r["mean_recovery_s"] is not None]
    return float(np.mean(v)) if v else None


def _longest(doc: dict, f: str, key: str = "dropout") -> dict | None:
    rows = doc.get(key, {}).get("tiled", {}).get(f, [])
    return rows[-1] if rows else None


def _fused_sentence(doc: dict) -> str:
    """pf-fused against pf and the grid, from the numbers (empty if it was not run)."""
    t1, t2 = doc["table1"]["tiled"], doc["table2"]["tiled"]
    if "pf-fused" not in t1 or "pf" not in t1:
        return ""
    fu, pf = t1["pf-fused"], t1["pf"]
    parts = [
        f"`pf-fused` (bearing exchange, each bearing applied once; docs/estimators.md) has "
        f"a pooled RMSE of {fu['rmse']:.2f} m against {pf['rmse']:.2f} m for `pf`, nominal "
        f"{t2['pf-fused']['nominal_rmse']:.2f} m against {t2['pf']['nominal_rmse']:.2f} m"
    ]
    a, b, c = _longest(doc, "pf-fused"), _longest(doc, "bayes"), _longest(doc, "pf")
    if a and b and c and None not in (a["mean_recovery_s"], b["mean_recovery_s"],
                                      c["mean_recovery_s"]):
        def ctl(r: dict) -> str:
            v = r.get("mean_recovery_control_s")
            return "" if v is None else f" (without dropout {v:.2f} s)"

        parts.append(
            f"after {a['duration_s']:g} s dropouts ({doc.get('dropout_scope')}) it recovers "
            f"in {a['mean_recovery_s']:.2f} s on average{ctl(a)} against "
            f"{b['mean_recovery_s']:.2f} s{ctl(b)} for the grid and "
            f"{c['mean_recovery_s']:.2f} s{ctl(c)} for `pf` (\"without dropout\": the same "
            "measure on the undisturbed replay, the time the error's own fluctuation "
            "takes to stay in the band for 1 s), with a peak-to-base ratio of "
            f"{a['mean_ratio']:.2f} (grid {b['mean_ratio']:.2f}, `pf` {c['mean_ratio']:.2f}:"
            " during a dropout it is a one-agent filter whose baseline is lower, it "
            "keeps no memory of the other agent's old particles, and its cloud along the "
            "line of bearing spreads in velocity as well as position)")
        ca, cb = a.get("mean_recovery_control_s"), b.get("mean_recovery_control_s")
        fa, fb = a.get("mean_recovery_first_s"), b.get("mean_recovery_first_s")
        if None not in (ca, cb, fa, fb):
            verb = "meets" if a["mean_recovery_s"] <= b["mean_recovery_s"] else "misses"
            parts.append(
                f"so by the paper's definition it {verb} the goal of recovering as fast as "
                "the grid on these runs (not reliably on fresh seeds: on 30 of them, "
                "2.56 s against the grid's 2.78 s on the same events, met on 18 of 30 "
                "seeds, docs/estimators.md \"pf-fused catch-up\"); above its own "
                "no-dropout figure it needs "
                f"{a['mean_recovery_s'] - ca:+.2f} s against {b['mean_recovery_s'] - cb:+.2f} s"
                f" for the grid, and its first sample back within 1.1x baseline comes after "
                f"{fa:.2f} s against {fb:.2f} s; its undisturbed error takes {ca:.2f} s "
                f"(grid {cb:.2f} s) to stay in the band for 1 s, a time the definition "
                "charges each filter (with eq. (2)'s random walk instead of pf-fused's "
                "constant-velocity model it was 3-4 s: docs/estimators.md, \"pf-fused "
                "motion\")")
    n = doc["nees"]["tiled"].get("pf-fused", {})
    geo, after = n.get("nominal_geometry", {}), n.get("after", {})
    if geo.get("mean") is not None and after.get("mean") is not None:
        parts.append(f"its NEES mean is {geo['mean']:.2f} in nominal geometry and "
                     f"{after['mean']:.2f} in the 10 s after dropouts")
    pr = {r["mission"]: r["pcrlb_ratio"] for r in doc["per_run"]
          if r["filter"] == "pf-fused" and r["estimate"] == "tiled"}
    if pr:
        parts.append("RMSE / sqrt(trace PCRLB) per mission " + ", ".join(
            f"{k}: {v:.2f}" for k, v in sorted(pr.items()) if v is not None))
    return "; ".join(parts) + "."


EVALUATION_CHANGES = (
    "How the metrics follow the paper: the dropout experiment (Figs. 6-7) is on mission 1 "
    "only, as in the paper (the sweep over all four missions is kept below as an extra); "
    "the peak is the largest error over the dropout and the second after it (the error can "
    "jump when the first consensus arrives); recovery is the first time after the dropout "
    "from which the error stays at or below 1.1x the baseline for at least 1 s (the first "
    "single sample below the line biased recovery short). Efficiency (RMSE / sqrt(trace "
    "PCRLB)) is also given per mission: the pooled ratio hides missions that differ by a "
    "factor of 4. The PCRLB stands in a Gaussian of the same covariance for the uniform "
    "random-walk step of eq. (2), which has no finite Fisher information; among all "
    "step distributions of that covariance the Gaussian gives the largest bound, so the "
    "bound is not strictly a lower bound for the filters' model (a ratio a little below 1 "
    "is possible) and is read as a reference scale."
)


def render(doc: dict) -> str:
    """docs/results.md from an evaluation document."""
    tm = doc["timing"]
    cfg = doc["config"]
    runs = ", ".join(f"mission {r['mission']} ({r['duration_s']:.0f} s)" for r in doc["runs"])
    return "\n".join([
        "# Results",
        "",
        f"Regenerate with `{COMMAND}` (generates the four synthetic missions, 10 minutes "
        "each, two agents, seed 0, then `pfleet evaluate` with the full dropout sweep on "
        "both cores, and rewrites this file).",
        "",
        f"Runs: {runs}; {len(doc['runs'][0]['agents'])} agents; dropouts of "
        f"{', '.join(f'{d:g}' for d in cfg['dropout_durations_s'])} s every "
        f"{cfg['dropout_every_s']:g} s; wall time {tm.get('wall_s')} s on {tm.get('workers')} "
        f"workers; replay {tm.get('replay_speed_factor')}x real time per agent and filter.",
        "",
        "## Table I: error metrics across four missions (tiled estimate, m)",
        "",
        table1_md(doc, "tiled"),
        "",
        "## Table II: singularity, threshold 0.33 (tiled estimate)",
        "",
        table2_md(doc, "tiled"),
        "",
        "The continuous (untiled) estimates and every other number are in "
        "`results.json` / `report.md` of the evaluation directory; per mission:",
        "",
        _per_mission(doc),
        "",
        "## Where and why pfleet's numbers differ from the paper's",
        "",
        _differences(doc),
        "",
        "## What the evaluation does differently from the paper's text, and why",
        "",
        EVALUATION_CHANGES,
        "",
        f"## Dropout sweep, {doc.get('dropout_scope', 'all runs')} (tiled estimate; Figs. 6-7)",
        "",
        dropout_md(doc, "tiled"),
        "",
        "## Dropout sweep, all four missions pooled (not in the paper)",
        "",
        dropout_md(doc, "tiled", "dropout_pooled"),
        "",
        "## Not in the paper: efficiency and consistency",
        "",
        pcrlb_md(doc),
        "",
        "Per mission (tiled estimate, no dropout):",
        "",
        _per_mission(doc, EFFICIENCY_COLUMNS),
        "",
        "NEES (2 dof) of the tiled estimate against the filter's own covariance; a "
        "consistent filter has mean 2 and 2.5 % of samples above 7.38:",
        "",
        nees_md(doc, "tiled"),
        "",
    ])


README_BEGIN = "<!-- results:begin (make results rewrites this block) -->"
README_END = "<!-- results:end -->"


def readme_block(doc: dict) -> str:
    """The README's Results block: Tables I and II beside the paper's, and why they differ."""
    return "\n".join([
        README_BEGIN,
        "",
        "Table I (tiled estimate, m; four synthetic missions of 10 min, two agents):",
        "",
        table1_md(doc, "tiled"),
        "",
        "Table II (singularity threshold 0.33):",
        "",
        table2_md(doc, "tiled"),
        "",
        _differences(doc),
        "",
        "What the evaluation now does as the paper did: the dropout experiment on mission 1 "
        "(the pooled sweep is an extra), the peak over the dropout and the second after "
        "it, recovery = the first time the error stays within 1.1x the baseline for 1 s; "
        "efficiency ratios per mission; the PCRLB's Gaussian stand-in makes it a reference "
        "scale rather than a strict lower bound.",
        "",
        "The dropout sweep (mission 1, as in the paper, and all missions pooled), how the "
        "metrics follow the paper, PCRLB efficiency per mission and NEES consistency: "
        "`docs/results.md`.",
        "",
        README_END,
    ])


def update_readme(path: Path, doc: dict) -> None:
    """Replace the marked Results block of ``path`` (the markers must be there)."""
    text = path.read_text()
    try:
        head, rest = text.split(README_BEGIN, 1)
        _, tail = rest.split(README_END, 1)
    except ValueError:
        raise SystemExit(f"{path}: no '{README_BEGIN}' ... '{README_END}' block") from None
    path.write_text(head + readme_block(doc) + tail)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim.report_results", description=__doc__)
    p.add_argument("--work", default="runs/results", help="runs + evaluation directory")
    p.add_argument("--out", default="docs/results.md", help="markdown file to write")
    p.add_argument("--duration", type=float, default=600.0)
    p.add_argument("--workers", type=int, default=None)
    p.add_argument("--readme", default=None,
                   help="also rewrite the Results block of this README (make results: README.md)")
    p.add_argument("--quiet", action="store_true")
    a = p.parse_args(argv)
    from sim import evaluate, generate, missions

    work = Path(a.work)
    runs = []
    for n in (1, 2, 3, 4):
        d = work / f"mission{n}"
        have = d / "mission.toml"
        stale = not have.exists() or have.read_text() != missions.path(n).read_text()
        if stale:  # (re)generate when missing or when the mission file changed since
            rc = generate.main(["--mission", str(n), "--duration", str(a.duration),
                                "--inputs-only", "--seed", "0", "--run-dir", str(d)])
            if rc:
                return rc
        runs.append(str(d))
    ev = work / "evaluation"
    extra = ["--workers", str(a.workers)] if a.workers else []
    rc = evaluate.main([*runs, "--out", str(ev), *extra] + (["--quiet"] if a.quiet else []))
    if rc:
        return rc
    doc = json.loads((ev / "results.json").read_text())
    Path(a.out).write_text(render(doc))
    print(f"wrote {a.out} (evaluation in {ev})", file=sys.stderr)
    if a.readme:
        update_readme(Path(a.readme), doc)
        print(f"updated the Results block of {a.readme}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

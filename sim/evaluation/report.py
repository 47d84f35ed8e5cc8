"""Write ``report.md`` and ``results.json`` from the :func:`sim.evaluation.results.summarise`
document, so that both hold the same numbers. The paper's Tables I and II
(Noh et al., Results) are printed beside pfleet's for comparison.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

from sim.evaluation.schema import validate_results

#: display names, in the paper's row order
FILTER_NAMES = {
    "bayes": "Bayes",
    "pf": "Particle (No Spreading)",
    "pf-spread": "Particle (Spreading)",
    "pf-fused": "Particle (Fused bearings)",
}
#: Table I of the paper: RMSE, Std Dev, Max Error (m), tiled estimates, 4 missions
PAPER_TABLE1 = {
    "bayes": (1.590, 1.135, 14.713),
    "pf": (1.470, 1.122, 14.968),
    "pf-spread": (1.519, 1.175, 15.204),
}
#: Table II of the paper: Spearman, nominal RMSE, singular RMSE (threshold 0.33)
PAPER_TABLE2 = {
    "bayes": (-0.507, 1.080, 2.684),
    "pf": (-0.454, 1.022, 2.448),
    "pf-spread": (-0.486, 1.019, 2.582),
}


def _f(x, nd: int = 3) -> str:
    return "–" if x is None else f"{x:.{nd}f}"


def _order(filters: Sequence[str]) -> list[str]:
    known = [f for f in FILTER_NAMES if f in filters]
    return known + sorted(set(filters) - set(known))


def _name(f: str) -> str:
    return f"{FILTER_NAMES.get(f, f)} (`{f}`)"


def table1_md(doc: dict, kind: str, paper: bool = True) -> str:
    """Table I (RMSE / std / max error) for one estimate kind, paper columns beside."""
    head = "| filter | RMSE | Std Dev | Max Error |"
    sep = "|---|---:|---:|---:|"
    if paper:
        head += " paper RMSE | paper Std | paper Max |"
        sep += "---:|---:|---:|"
    rows = [head, sep]
    for f in _order(doc["filters"]):
        r = doc["table1"][kind].get(f)
        if r is None:
            continue
        line = f"| {_name(f)} | {_f(r['rmse'])} | {_f(r['std'])} | {_f(r['max'])} |"
        if paper:
            p = PAPER_TABLE1.get(f)
            line += " " + (" | ".join(_f(v) for v in p) if p else "– | – | –") + " |"
        rows.append(line)
    return "\n".join(rows)


def table2_md(doc: dict, kind: str, paper: bool = True) -> str:
    """Table II (Spearman, nominal / singular RMSE) for one estimate kind."""
    head = "| filter | Spearman | Nom. RMSE | Sng. RMSE | singular share |"
    sep = "|---|---:|---:|---:|---:|"
    if paper:
        head += " paper Spearman | paper Nom. | paper Sng. |"
        sep += "---:|---:|---:|"
    rows = [head, sep]
    for f in _order(doc["filters"]):
        r = doc["table2"][kind].get(f)
        if r is None:
            continue
        n = r["n_nominal"] + r["n_singular"]
        share = r["n_singular"] / n if n else None
        line = (
            f"| {_name(f)} | {_f(r['spearman'])} | {_f(r['nominal_rmse'])} | "
            f"{_f(r['singular_rmse'])} | {_f(share, 2)} |"
        )
        if paper:
            p = PAPER_TABLE2.get(f)
            line += " " + (" | ".join(_f(v) for v in p) if p else "– | – | –") + " |"
        rows.append(line)
    return "\n".join(rows)


def dropout_md(doc: dict, kind: str, key: str = "dropout") -> str:
    """Figs. 6-7 as a table: mean peak-to-base ratio / mean recovery time per duration.

    ``key``: ``"dropout"`` (the paper's runs, ``doc["dropout_scope"]``) or
    ``"dropout_pooled"`` (every run)."""
    stats = doc.get(key, {})
    filters = _order(list(stats.get(kind, {})))
    if not filters:
        return "_no dropout sweep_"
    durs = sorted({e["duration_s"] for f in filters for e in stats[kind][f]})
    head = "| filter | " + " | ".join(f"{d:g} s" for d in durs) + " |"
    sep = "|---|" + "---:|" * len(durs)
    out = []
    for title, key, nd in (
        ("mean peak-to-base ratio", "mean_ratio", 2),
        ("mean recovery time (s, recovered events)", "mean_recovery_s", 1),
        ("mean recovery time measured the same way on the replay without dropout "
         "(s; the floor the error's own fluctuation sets)", "mean_recovery_control_s", 1),
        ("mean time to the first sample within 1.1x baseline (s; the old reading)",
         "mean_recovery_first_s", 1),
    ):
        if not any(key in e for f in filters for e in stats[kind][f]):
            continue
        out += [f"*{title}*", "", head, sep]
        for f in filters:
            by = {e["duration_s"]: e for e in stats[kind][f]}
            out.append(
                f"| {_name(f)} | "
                + " | ".join(_f(by[d][key], nd) if d in by else "–" for d in durs)
                + " |"
            )
        out.append("")
    ev = [
        f"{_name(f)}: {sum(e['n_events'] for e in stats[kind][f])} events, "
        f"{sum(e['n_unrecovered'] for e in stats[kind][f])} not recovered"
        for f in filters
    ]
    out.append("Events: " + "; ".join(ev) + ".")
    return "\n".join(out)


def pcrlb_md(doc: dict) -> str:
    rows = ["| filter | estimate | RMSE | sqrt(trace PCRLB) | ratio |", "|---|---|---:|---:|---:|"]
    for kind in doc["estimates"]:
        for f in _order(list(doc["pcrlb"].get(kind, {}))):
            r = doc["pcrlb"][kind][f]
            rows.append(
                f"| {_name(f)} | {kind} | {_f(r['rmse'])} | {_f(r['bound_rmse'])} | "
                f"{_f(r['ratio'], 2)} |"
            )
    return "\n".join(rows) if len(rows) > 2 else "_no PCRLB available_"


def nees_md(doc: dict, kind: str) -> str:
    rows = [
        "| filter | window | mean NEES | median | share > upper | share < lower | n |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for f in _order(list(doc["nees"].get(kind, {}))):
        for w in ("nominal", "nominal_geometry", "during", "after"):
            r = doc["nees"][kind][f].get(w)
            if r is None:
                continue
            rows.append(
                f"| {_name(f)} | {w} | {_f(r['mean'], 2)} | {_f(r['median'], 2)} | "
                f"{_f(r['frac_above'], 3)} | {_f(r['frac_below'], 3)} | {r['n']} |"
            )
    return "\n".join(rows)


def per_run_md(doc: dict, kind: str) -> str:
    rows = [
        "| run | filter | RMSE | Std | Max | Spearman | Nom. RMSE | Sng. RMSE | singular share "
        "| RMSE / sqrt(tr PCRLB) | NEES mean |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in doc["per_run"]:
        if r["estimate"] != kind:
            continue
        rows.append(
            f"| {r['run']} | `{r['filter']}` | {_f(r['rmse'])} | {_f(r['std'])} | "
            f"{_f(r['max'])} | {_f(r['spearman'])} | {_f(r['nominal_rmse'])} | "
            f"{_f(r['singular_rmse'])} | {_f(r['singular_fraction'], 2)} | "
            f"{_f(r.get('pcrlb_ratio'), 2)} | {_f(r.get('nees_mean'), 2)} |"
        )
    return "\n".join(rows)


def render(doc: dict, figures: Sequence[str] = ()) -> str:
    """The whole ``report.md``."""
    cfg = doc["config"]
    runs = ", ".join(
        f"{r['name']} (mission {r.get('mission') or '?'}, {r['duration_s']:.0f} s, "
        f"{len(r['agents'])} agents)"
        for r in doc["runs"]
    )
    lo, hi = 0.051, 7.378
    parts = [
        "# pfleet evaluation",
        "",
        f"Runs: {runs}.",
        "",
        f"Singular threshold s < {cfg['singular_threshold']}; dropout baseline = mean error "
        f"over the {cfg['baseline_window_s']:g} s before a dropout; peak over the dropout "
        f"and the {cfg.get('peak_after_s', 0):g} s after it; recovered = error back within "
        f"{cfg['recovery_factor']:g}x baseline and staying there for "
        f"{cfg.get('recovery_hold_s', 0):g} s (clock starts when consensus resumes); "
        f"dropouts of {', '.join(f'{d:g}' for d in cfg['dropout_durations_s'])} s every "
        f"{cfg['dropout_every_s']:g} s; seed {cfg['seed']}.",
        "",
        "Paper columns: Noh et al., Tables I and II (tiled estimates, field data).",
    ]
    for kind in doc["estimates"]:
        parts += ["", f"## Table I: error metrics ({kind} estimate, m)", "", table1_md(doc, kind)]
    for kind in doc["estimates"]:
        parts += [
            "",
            f"## Table II: singularity ({kind} estimate)",
            "",
            table2_md(doc, kind),
        ]
    scope = doc.get("dropout_scope", "all runs")
    for kind in doc["estimates"]:
        parts += ["", f"## Dropout sweep ({kind} estimate, {scope}, as the paper)", "",
                  dropout_md(doc, kind)]
    if "dropout_pooled" in doc and scope != "all runs":
        parts += ["", "## Dropout sweep (tiled estimate, all runs pooled; not in the paper)",
                  "", dropout_md(doc, "tiled", "dropout_pooled")]
    parts += [
        "",
        "## Efficiency: RMSE / sqrt(trace(PCRLB)) (not in the paper)",
        "",
        pcrlb_md(doc),
    ]
    for kind in doc["estimates"]:
        parts += [
            "",
            f"## Consistency: NEES, 2 dof ({kind} estimate; not in the paper)",
            "",
            f"A consistent filter has mean NEES 2 and 2.5 % of samples above {hi:.2f} "
            f"(below {lo:.3f}); far above = overconfident. 'nominal' = no dropout, "
            "'nominal_geometry' = those samples with singularity score >= 0.33, 'after' = "
            "the 10 s after each dropout.",
            "",
            nees_md(doc, kind),
        ]
    for kind in doc["estimates"]:
        parts += ["", f"## Per run ({kind} estimate)", "", per_run_md(doc, kind)]
    if doc.get("timing"):
        parts += ["", "## Timing", ""]
        parts += [f"- {k}: {v}" for k, v in doc["timing"].items()]
    if figures:
        parts += ["", "## Figures", ""] + [f"![{Path(p).stem}]({Path(p).name})" for p in figures]
    return "\n".join(parts) + "\n"


def write(out_dir: Path | str, doc: dict, figures: Sequence[str] = ()) -> tuple[Path, Path]:
    """Validate ``doc`` against the schema, then write ``results.json`` and ``report.md``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    validate_results(doc)
    rj = out / "results.json"
    rj.write_text(json.dumps(doc, indent=1, allow_nan=False) + "\n")
    rm = out / "report.md"
    rm.write_text(render(doc, figures))
    return rm, rj

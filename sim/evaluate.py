"""``pfleet evaluate``: the paper's Results section (Noh et al.) on any set of runs.

For every run and filter (one task each, spread over worker processes started with
the ``spawn`` method): replay without dropout, then the dropout sweep (durations 2.5
to 15 s, injected every ``--every`` s; see :mod:`sim.evaluation.sweep`). Then, pooled
over runs and agents per filter and for both the tiled and the continuous estimate:
Table I (RMSE, std, max error), Table II (Spearman of error vs singularity score,
nominal / singular RMSE at s < 0.33), the dropout statistics (mean peak-to-base ratio
and recovery time per duration, Figs. 6-7: on mission 1 as in the paper, and pooled
over all runs), RMSE / sqrt(trace(PCRLB)) (pooled and per run) and NEES with
chi-square bounds during and after dropouts.

Writes ``DIR/report.md``, ``DIR/results.json`` (schema:
``sim/evaluation/results.schema.json``, validated before writing) and the figures
``DIR/fig3..fig7_*.png``. A progress bar goes to stderr.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

from agent.clitools import EXIT_USAGE, add_log_level, setup_logging
from sim.evaluation.metrics import (
    BASELINE_WINDOW_S,
    PEAK_AFTER_S,
    RECOVERY_FACTOR,
    RECOVERY_HOLD_S,
    SINGULAR_THRESHOLD,
)
from sim.evaluation.progress import Progress
from sim.evaluation.sweep import DURATIONS_S, SweepConfig, TaskResult, run_doc, run_task
from sim.replay import load_run

#: rough relative cost per filter kind (longest tasks first keeps both cores busy)
_COST = {"pf-fused": 4, "pf-spread": 3, "pf": 2, "bayes": 1}


def _parse_param(text: str) -> tuple[str, object]:
    k, sep, v = text.partition("=")
    if not sep or not k:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, got {text!r}")
    for conv in (int, float):
        try:
            return k, conv(v)
        except ValueError:
            pass
    return k, v


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="pfleet evaluate",
        description="The paper's tables and figures for a set of runs (replay without "
        "dropout + dropout sweep, every filter, both estimates).",
    )
    p.add_argument("runs", nargs="+", metavar="RUN_DIR", help="run directories")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument("--filters", nargs="+", metavar="NAME",
                   help="filters by name or kind (default: each run's mission filters)")
    p.add_argument("--durations", nargs="+", type=float, default=list(DURATIONS_S),
                   metavar="S", help="dropout durations (default 2.5 5 7.5 10 12.5 15)")
    p.add_argument("--every", type=float, default=60.0, metavar="S",
                   help="a dropout starts every S seconds (default 60)")
    p.add_argument("--recovery-window", type=float, default=30.0, metavar="S",
                   help="seconds replayed after each dropout to see recovery (default 30)")
    p.add_argument("--no-sweep", action="store_true", help="skip the dropout sweep")
    p.add_argument("--warmup", type=float, default=10.0, metavar="S",
                   help="leave the first S seconds (convergence from the uniform prior) out "
                   "of Tables I/II (default 10)")
    p.add_argument("--seed", type=int, default=0, help="replay seed (default 0)")
    p.add_argument("--particles", type=int, help="override the particle count")
    p.add_argument("--param", action="append", type=_parse_param, default=[],
                   metavar="NAME=VALUE", help="override an estimator parameter (repeatable)")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                   help="worker processes (default: all cores; 1 = in this process)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--no-events", action="store_true",
                   help="leave the per-event list out of results.json")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_log_level(p, "WARNING")
    return p


def _tasks(runs: list[str], filters: list[str] | None) -> list[tuple[str, str]]:
    from agent.mission import load as load_mission_file
    from sim.replay import select_filters

    tasks = []
    for r in runs:
        mission = load_mission_file(Path(r) / "mission.toml")
        for f in select_filters(mission, filters):
            tasks.append((r, f.name, f.kind))
    tasks.sort(key=lambda x: -_COST.get(x[2], 2))
    return [(r, f) for r, f, _ in tasks]


def run_tasks(tasks: list[tuple[str, str]], cfg: SweepConfig, workers: int,
              progress: Progress) -> list[TaskResult]:
    """Run every (run, filter) task, in this process or in ``spawn`` workers."""
    results: list[TaskResult] = []
    if workers <= 1 or len(tasks) <= 1:
        for r, f in tasks:
            results.append(run_task(r, f, cfg))
            progress.update(label=f"{Path(r).name}/{f}")
        return results
    ctx = mp.get_context("spawn")  # never fork (the Zenoh rule; we open no session anyway)
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        futs = {pool.submit(run_task, r, f, cfg): (r, f) for r, f in tasks}
        for fut in as_completed(futs):
            r, f = futs[fut]
            results.append(fut.result())
            progress.update(label=f"{Path(r).name}/{f}")
    order = {t: i for i, t in enumerate(tasks)}
    results.sort(key=lambda x: order.get((x.run, x.filter), 0))
    return results


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.log_level)
    t_start = time.perf_counter()
    runs = [str(Path(r).resolve()) for r in args.runs]
    for r in runs:
        if not (Path(r) / "mission.toml").exists():
            print(f"pfleet evaluate: {r}: not a run directory (no mission.toml)", file=sys.stderr)
            return EXIT_USAGE
    durations = () if args.no_sweep else tuple(sorted(set(args.durations)))
    cfg = SweepConfig(durations=durations, every=args.every,
                      recovery_window=args.recovery_window, seed=args.seed,
                      particles=args.particles, params=tuple(args.param),
                      warmup=args.warmup)
    try:
        tasks = _tasks(runs, args.filters)
    except ValueError as e:
        print(f"pfleet evaluate: {e}", file=sys.stderr)
        return EXIT_USAGE
    workers = max(1, min(args.workers, len(tasks)))
    progress = Progress(len(tasks), "replaying", enabled=not args.quiet)
    progress.update(0)
    results = run_tasks(tasks, cfg, workers, progress)
    progress.close()
    t_replay = time.perf_counter() - t_start
    nominal = [s for r in results for s in r.nominal]
    sweep = [s for r in results for s in r.sweep]
    replay_wall = sum(r.replay_wall_s for r in results)
    sim_s = sum(r.simulated_agent_filter_s for r in results)
    nom_wall = sum(r.nominal_wall_s for r in results)
    nom_sim = sum(r.nominal_simulated_s * len({s.agent for s in r.nominal}) for r in results)
    docs = {r.run_doc["path"]: r.run_doc for r in results}  # the tasks read the runs
    run_docs = [docs.get(r) or run_doc(load_run(r), r) for r in runs]
    config = {
        "singular_threshold": SINGULAR_THRESHOLD,
        "baseline_window_s": BASELINE_WINDOW_S,
        "recovery_factor": RECOVERY_FACTOR,
        "recovery_hold_s": RECOVERY_HOLD_S,
        "peak_after_s": PEAK_AFTER_S,
        "dropout_durations_s": list(durations),
        "dropout_every_s": args.every,
        "recovery_window_s": args.recovery_window,
        "warmup_s": args.warmup,
        "seed": args.seed,
        "particles": args.particles,
        "param_overrides": {k: v for k, v in args.param},
        "workers": workers,
    }
    from sim.evaluation import report
    from sim.evaluation.results import summarise

    timing = {
        "workers": workers,
        "replay_phase_wall_s": round(t_replay, 2),
        "replay_wall_in_workers_s": round(replay_wall, 2),
        "task_cpu_s": round(sum(r.cpu_s for r in results), 2),
        "simulated_agent_filter_s": round(sim_s, 1),
        "replay_speed_factor": round(sim_s / replay_wall, 1) if replay_wall else None,
        "nominal_replay_speed_factor": round(nom_sim / nom_wall, 1) if nom_wall else None,
        "replay_speed_factor_cpu": round(sim_s / cpu, 1) if (cpu := sum(r.cpu_s for r in results))
        else None,
    }
    doc = summarise(nominal, sweep, runs=run_docs, config=config, timing=timing,
                    include_events=not args.no_events)
    out = Path(args.out)
    figs = []
    if not args.no_figures:
        from sim.evaluation import figures

        figs = [str(p) for p in figures.write_all(out, nominal, sweep, doc)]
    doc["timing"]["wall_s"] = round(time.perf_counter() - t_start, 2)
    rm, rj = report.write(out, doc, figs)
    if not args.quiet:
        print(f"evaluated {len(runs)} runs x {len({f for _, f in tasks})} filters in "
              f"{doc['timing']['wall_s']:.1f} s on {workers} workers (replay "
              f"{timing['replay_speed_factor']}x real time per agent and filter) -> {rm}, {rj}",
              file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""One evaluation task: one filter on one run, without dropout and through the sweep.

The paper's Results (Noh et al.): the filters are evaluated on the recorded data
without dropout (Tables I, II), then "an artificial dropout signal was injected for a
set duration multiple times" (Figs. 6-7). Here the run is replayed once without dropout
(:class:`sim.replay.Replayer`), forked at every dropout start ``s_j`` (``every, 2 every,
...``) and each fork replayed with a dropout of each duration ``D`` over
``[s_j, s_j + D + recovery_window]``. A fork is bit-for-bit the replay from the start
with that one dropout (same seeds and inputs up to ``s_j``), so every event starts from
the undisturbed filter state and the baseline window is the no-dropout replay's. This
is what makes the full sweep (6 durations x ~9 events x 4 missions x 3 filters) cheap
enough for two cores: only ``D + recovery_window`` s per event are replayed.

Pure apart from reading the run directory; no matplotlib here (workers import this).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import cache

import numpy as np

from sim.evaluation.metrics import DropoutEvent
from sim.evaluation.results import Series
from sim.replay import Replayer, RunInputs, load_run, select_filters

#: the paper's sweep: 2.5 s to 15 s in 2.5 s steps
DURATIONS_S = (2.5, 5.0, 7.5, 10.0, 12.5, 15.0)


@dataclass(frozen=True)
class SweepConfig:
    """What every task shares."""

    durations: tuple[float, ...] = DURATIONS_S
    every: float = 60.0  # dropout starts: every, 2 every, ...
    recovery_window: float = 30.0  # s replayed after a dropout ends
    baseline_window: float = 5.0
    seed: int = 0
    particles: int | None = None
    params: tuple[tuple[str, object], ...] = ()  # estimator param overrides
    warmup: float = 10.0  # s from the start left out of the no-dropout statistics


@dataclass
class TaskResult:
    """What a worker sends back."""

    run: str
    filter: str
    nominal: list[Series] = field(default_factory=list)
    sweep: list[Series] = field(default_factory=list)
    replay_wall_s: float = 0.0
    simulated_agent_filter_s: float = 0.0  # sum over agents of simulated seconds replayed
    nominal_wall_s: float = 0.0
    nominal_simulated_s: float = 0.0
    cpu_s: float = 0.0  # process CPU time of the whole task (immune to other load)
    run_doc: dict = field(default_factory=dict)  # results.json "runs" entry of the run


def run_doc(inputs: RunInputs, run_dir: str) -> dict:
    """The ``results.json`` ``runs`` entry of a run."""
    return {"name": inputs.name, "path": run_dir, "mission": inputs.mission_number,
            "agents": sorted(inputs.agents), "duration_s": round(inputs.duration, 3)}


@cache
def _inputs(run_dir: str) -> RunInputs:
    return load_run(run_dir)


def event_starts(duration: float, cfg: SweepConfig) -> list[float]:
    """Dropout starts ``every, 2 every, ...`` leaving room for the longest dropout and
    the recovery window before the end of the run."""
    longest = max(cfg.durations) if cfg.durations else 0.0
    out, s = [], cfg.every
    while s + longest + cfg.recovery_window <= duration + 1e-9:
        out.append(round(s, 6))
        s += cfg.every
    return out


def team_geometry(inputs: RunInputs, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Truth (T, 2) and every agent's position (T, N, 2) at ``t``."""
    truth = inputs.truth_at(t)
    agents = np.stack([inputs.agent_pos_at(a, t) for a in sorted(inputs.agents)], axis=1)
    return truth, agents


def _filter_spec(inputs: RunInputs, name: str, cfg: SweepConfig):
    from dataclasses import replace

    (spec,) = select_filters(inputs.mission, [name])
    if cfg.params:
        from agent.estimators import defaults

        valid = set(defaults(spec.kind)) | ({"num_particles"} if spec.kind != "bayes" else set())
        params = dict(spec.params)
        for k, v in cfg.params:  # an override applies to the filters that have it
            if k in valid:
                params[k] = v
        spec = replace(spec, params=params)
    return spec


def _resolved(inputs: RunInputs, spec, cfg: SweepConfig) -> dict:
    from agent.estimators import resolve_params
    from agent.mission import estimator_params
    from sim.replay import replay_mission

    m = replay_mission(inputs.mission, [spec], cfg.particles)
    f = m.agent.filters[0]
    return resolve_params(f.kind, estimator_params(m.agent, f))


def run_task(run_dir: str, filter_name: str, cfg: SweepConfig) -> TaskResult:
    """Replay ``filter_name`` on ``run_dir``: no-dropout series and sweep series."""
    from agent.estimators import pcrlb, singularity_score

    cpu0 = time.process_time()
    inputs = _inputs(run_dir)
    spec = _filter_spec(inputs, filter_name, cfg)
    out = TaskResult(inputs.name, spec.name, run_doc=run_doc(inputs, run_dir))
    rp = Replayer(inputs, [spec], seed=cfg.seed, particles=cfg.particles)
    t = rp.res.t
    truth, team = team_geometry(inputs, t)
    score = np.asarray(singularity_score(truth, team), dtype=float)
    p = _resolved(inputs, spec, cfg)
    a = inputs.mission.area
    prior = np.diag([(a.xmax - a.xmin) ** 2 / 12.0, (a.ymax - a.ymin) ** 2 / 12.0])
    bound = pcrlb(truth, team, float(np.radians(p["sigma_deg"])), float(p["r_max"]),
                  prior_cov=prior)
    starts = event_starts(float(t[-1]), cfg)
    forks = []
    t0 = time.perf_counter()
    for s in starts:
        rp.run_until(rp.tick_of(s))
        forks.append((s, rp.fork()))
    res = rp.run_until()
    out.nominal_wall_s = time.perf_counter() - t0
    out.nominal_simulated_s = float(t[-1] - t[0])

    def series(r, sl: slice, events=(), duration=None) -> list[Series]:
        return [
            Series(run=inputs.name, agent=ag, filter=spec.name, t=t[sl], truth=truth[sl],
                   est=r.mean[ag, spec.name][sl], tiled=r.tiled[ag, spec.name][sl],
                   cov=r.cov[ag, spec.name][sl], score=score[sl], pcrlb=bound[sl],
                   agent_pos=r.pos[ag][sl], events=tuple(events), duration=duration,
                   mission=inputs.mission_number)
            for ag in rp.ids
        ]

    # the first seconds are the convergence from the uniform prior over the area, not
    # tracking: left out of Tables I/II (the sweep's events all start later)
    out.nominal = series(res, slice(rp.tick_of(cfg.warmup), None))
    sim_s = out.nominal_simulated_s * len(rp.ids)
    t1 = time.perf_counter()
    for d in cfg.durations:
        for s, base in forks:
            fk = base.fork()
            fk.add_links([{"links": ["*"], "model": "dropout", "params": {}, "start": 0.0,
                           "duration": float(d)}], now=s)
            k_end = fk.tick_of(s + d + cfg.recovery_window) + 1
            fk.run_until(k_end)
            k0 = rp.tick_of(s - cfg.baseline_window)
            sl = slice(k0, min(k_end, t.size))
            out.sweep += series(fk.res, sl, [DropoutEvent(s, float(d))], float(d))
            sim_s += (min(k_end, t.size) - base.k) * rp.dt * len(rp.ids)
    out.replay_wall_s = out.nominal_wall_s + (time.perf_counter() - t1)
    out.simulated_agent_filter_s = float(sim_s)
    out.cpu_s = time.process_time() - cpu0
    return out

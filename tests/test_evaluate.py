"""pfleet evaluate on generated runs: the paper's qualitative Results hold, outputs valid.

Fixed seeds throughout; each assertion is about an effect far larger than its
run-to-run spread (noted per test), so the tests are deterministic and not fragile.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

import sim.missions as missions
from agent.mission import load as load_mission_file
from sim.evaluate import main
from sim.evaluation.results import summarise
from sim.evaluation.schema import validate_results
from sim.evaluation.sweep import SweepConfig, event_starts, run_task
from sim.generate import simulate, write_run

R_MAX = (("r_max", 0.8),)  # the factory default (4 v_max dt): the PFs follow a 1.5 m/s target



def _generate(tmp_path, name: str, text: str, duration: float, seed: int = 0):
    f = tmp_path / f"{name}.toml"
    f.write_text(text)
    d = tmp_path / name
    write_run(d, simulate(load_mission_file(f), duration, 2, seed), f, with_filters=False)
    return str(d)


@pytest.fixture(scope="module")
def mission3(tmp_path_factory):
    # The shipped mission 3: the target crosses the agents' baseline obliquely.
    return _generate(tmp_path_factory.mktemp("m3"), "mission3", missions.path(3).read_text(),
                     120.0)


@pytest.fixture(scope="module")
def mission1(tmp_path_factory):
    return _generate(tmp_path_factory.mktemp("m1"), "mission1", missions.path(1).read_text(),
                     160.0, seed=1)


def _cfg(**kw) -> SweepConfig:
    return SweepConfig(**{"seed": 0, "particles": 500, "params": R_MAX, **kw})


def test_mission3_singular_error_exceeds_nominal_and_spearman_is_negative(mission3):
    # Bayes, generator seeds 0-4 (measured): Spearman -0.60 .. -0.71, singular RMSE
    # 1.7x .. 2.2x the nominal one; "> 1.3x" and "< -0.2" keep wide margins.
    r = run_task(mission3, "bayes", _cfg(durations=()))
    doc = summarise(r.nominal, [], runs=[], config={})
    for kind in ("tiled", "continuous"):
        t2 = doc["table2"][kind]["bayes"]
        assert t2["n_singular"] > 50 and t2["n_nominal"] > 500
        assert t2["singular_rmse"] > 1.3 * t2["nominal_rmse"]
        assert t2["spearman"] < -0.2


def test_dropout_sweep_peak_to_base_rises_with_duration(mission1):
    cfg = _cfg(durations=(2.5, 7.5, 15.0), every=35.0, recovery_window=15.0)
    assert event_starts(160.0, cfg) == [35.0, 70.0, 105.0]
    nominal, sweep = [], []
    for f in ("bayes", "pf-spread"):
        r = run_task(mission1, f, cfg)
        nominal += r.nominal
        sweep += r.sweep
        assert len(r.sweep) == 3 * 3 * 2  # durations x events x agents
        assert r.simulated_agent_filter_s > 0 and r.replay_wall_s > 0
    doc = summarise(nominal, sweep, runs=[], config={})
    for kind in ("tiled", "continuous"):
        for f in ("bayes", "pf-spread"):
            rows = doc["dropout"][kind][f]
            assert [x["duration_s"] for x in rows] == [2.5, 7.5, 15.0]
            ratios = [x["mean_ratio"] for x in rows]
            # 6 events per duration; a lone bearing-only agent's error grows with time
            # along its line of bearing. Generator seeds 1-3 (measured): bayes 1.8 /
            # 3.8 / 6.4, pf-spread 2.4 / 4.9 / 8.3, i.e. ~x2 per step vs the x1.2 asserted
            assert ratios[0] > 1.0
            assert ratios[1] > 1.2 * ratios[0] and ratios[2] > 1.2 * ratios[1], ratios
    # NEES during dropouts is reported for every filter and window
    assert doc["nees"]["tiled"]["bayes"]["during"]["n"] > 0


def test_evaluate_cli_writes_valid_report_results_and_figures(mission1, tmp_path, capsys):
    out = tmp_path / "ev"
    rc = main([mission1, "--out", str(out), "--filters", "bayes", "pf", "--particles", "200",
               "--param", "r_max=0.8", "--durations", "2.5", "5", "--every", "60",
               "--recovery-window", "10", "--workers", "2"])
    assert rc == 0
    doc = json.loads((out / "results.json").read_text())
    validate_results(doc)
    assert doc["filters"] == ["bayes", "pf"]
    assert doc["config"]["param_overrides"] == {"r_max": 0.8}
    assert doc["timing"]["workers"] == 2 and doc["timing"]["replay_speed_factor"] > 0
    assert len(doc["dropout"]["tiled"]["pf"]) == 2
    assert all(e["n_events"] == 2 * 2 for e in doc["dropout"]["continuous"]["bayes"])
    report = (out / "report.md").read_text()
    assert "Table I" in report and "fig7_dropout_stats.png" in report
    for name in ("fig3_trajectories", "fig4_estimate", "fig5_singularity",
                 "fig6_dropout_event", "fig7_dropout_stats"):
        png = out / f"{name}.png"
        assert png.read_bytes()[:4] == b"\x89PNG" and png.stat().st_size > 10_000
    err = capsys.readouterr().err
    assert "2/2" in err and "100%" in err  # the progress bar reached the end
    assert np.isfinite(doc["table1"]["tiled"]["bayes"]["rmse"])


def test_evaluate_rejects_a_non_run(tmp_path):
    assert main([str(tmp_path), "--out", str(tmp_path / "o")]) == 2  # bad input

"""Smoke tests: `pfleet bench estimators|mesh|fleet` and the synthetic demo run and
report sane figures (no figure is asserted against a speed goal)."""

import json

import pytest

from agent import bench_estimators as bench
from agent import bench_mesh
from sim import bench as bench_cli
from sim import bench_fleet, demo


def test_bench_json(capsys):
    assert bench.main(["--json", "--sizes", "1000", "--repeats", "0.02"]) == 0
    r = json.loads(capsys.readouterr().out)
    row = r["pf_ns_per_particle"]["1000"]
    assert set(row) >= {"predict", "update_resample", "consensus", "spreading", "full_step"}
    assert all(v > 0 for v in row.values())
    assert r["bayes"]["200m"]["tiles"] == 135 * 117
    assert r["bayes"]["200m"]["message_bytes_dense"] == 8 * 135 * 117
    for kind in ("pf", "bayes"):
        assert set(r["fusion_ms"][kind]) == {"1", "3", "15"}
        assert all(v["one_pass"] > 0 and v["one_by_one"] > 0
                   for v in r["fusion_ms"][kind].values())


def test_bench_dispatch(capsys, monkeypatch):
    """`pfleet bench --json` is still the estimators'; an unknown kind is exit 2."""
    seen = []
    monkeypatch.setattr(bench, "main", lambda argv: seen.append(argv) or 0)
    assert bench_cli.main(["--json", "--sizes", "1000"]) == 0
    assert bench_cli.main(["estimators", "--json"]) == 0
    assert seen == [["--json", "--sizes", "1000"], ["--json"]]
    assert bench_cli.main(["bogus"]) == 2
    assert "unknown benchmark" in capsys.readouterr().err
    assert bench_cli.main(["--help"]) == 0
    assert "fleet" in capsys.readouterr().out
    with pytest.raises(SystemExit) as e:
        bench_cli.main(["fleet", "--agents", "2,17"])
    assert e.value.code == 2


def test_bench_mesh_json_over_real_zenoh(capsys):
    """Two real Zenoh sessions on 127.0.0.1, a few messages: the keys the docs cite."""
    assert bench_cli.main(["mesh", "--n", "3", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    for key in ("bare_median_us", "pf100_transport_median_us", "pf100_apply_median_us",
                "pf100_e2e_median_us", "bayes_transport_median_us", "codec_floor_median_us",
                "codec_floor_bare_median_us"):
        assert r[key] > 0
    assert r["codec_floor_over_bare"] == pytest.approx(
        r["codec_floor_median_us"] / r["codec_floor_bare_median_us"])
    split = r["pf100_split_median_us"]
    assert set(split) == set(bench_mesh.SPLIT)
    assert r["pf100_e2e_median_us"] >= r["pf100_apply_median_us"]
    # transport is one part of e2e (it leaves out the draw, the hand-off and apply)
    assert r["pf100_e2e_median_us"] > r["pf100_transport_median_us"]
    assert r["sizes_bytes"]["pf_subset_100"] < r["sizes_bytes"]["pf_subset_1000"]


def _fake_run(k: int) -> dict:
    rows = [{"process": f"a{i}", "kind": "agent", "pid": i, "cpu_pct": 5.0 + i,
             "rss_mib": 100.0, "step_overruns": i % 2, "steps": 300,
             "consensus_in_per_s": 2.0 * (k - 1)}
            for i in range(k)]
    rows += [{"process": "base", "kind": "base", "pid": 99, "cpu_pct": 4.0, "rss_mib": 80.0,
              "step_overruns": None, "steps": None, "consensus_in_per_s": None},
             {"process": "sim-a0", "kind": "vehicle-sim", "pid": 98, "cpu_pct": None,
              "rss_mib": None, "step_overruns": None, "steps": None,
              "consensus_in_per_s": None}]
    return {"k": k, "rows": rows, "processes": k + 2, "processes_expected": 2 * k + 3,
            "exit": 0, "load_avg": 1.5, "steal_pct": 7.25,
            "rmse": {"a0/pf": 1.0, "a1/pf": 2.5, "a0/bayes": 3.0, "a1/bayes": None}}


def test_bench_fleet_consensus_rate_from_health():
    from protocol import Health

    hs = [Health("a1", "agent", t, {"consensus_in.particles": int(4 * t), "steps": 1}, 0, None,
                 {})
          for t in (10.0, 11.0, 12.0, 13.0)]
    assert bench_fleet.consensus_rate(hs, 11.0) == 4.0
    assert bench_fleet.consensus_rate(hs, 13.0) is None


def test_bench_fleet_counts_overruns_inside_the_window_only():
    """Health counters are cumulative since start: start-up's overruns must not count."""
    from protocol import Health

    def h(t: float, overruns: int, steps: int) -> Health:
        return Health("a1", "agent", t, {"steps": steps}, overruns, None, {})

    hs = [h(1.0, 40, 5), h(10.0, 41, 90), h(11.0, 41, 100), h(20.0, 43, 190), h(30.0, 60, 200)]
    assert bench_fleet.window_steps(hs, 9.5, 25.0) == (2, 100)
    assert bench_fleet.window_steps(hs, 25.0, 35.0) == (None, None)  # one Health only


def test_bench_fleet_curve_from_runs(tmp_path):
    """The per-kind aggregation, the curve table and the figure (pure, no fleet)."""
    p = bench_fleet.aggregate(_fake_run(2))
    assert p["kinds"]["agent"]["cpu_pct_mean"] == 5.5
    assert p["kinds"]["agent"]["cpu_pct_total"] == 11.0
    assert p["kinds"]["vehicle-sim"]["cpu_pct_mean"] is None
    assert p["cpu_pct_total"] == 15.0 and p["rss_mib_total"] == 280.0
    assert p["step_overruns"] == 1 and p["steps"] == 600
    assert p["consensus_in_per_s_per_agent"] == 2.0
    assert p["rmse_worst"] == {"pf": 2.5, "bayes": 3.0}
    points = [p, bench_fleet.aggregate(_fake_run(4))]
    table = bench_fleet.curve_table(points)
    assert table.count("\n") == 3 and "| 4 |" in table
    assert "| 2.50 / - / 3.00 / - | 1.5 | 7.2 |" in table  # worst RMSE, load, steal
    assert bench_fleet.steal_ticks() is None or bench_fleet.steal_ticks() >= 0
    bench_fleet.figure(points, tmp_path / "f.png")
    assert (tmp_path / "f.png").read_bytes()[:4] == b"\x89PNG"


def test_demo_short():
    r = demo.run(duration=8.0, dropout=(5.0, 6.0))
    for kind in ("pf", "pf-spread", "bayes"):
        assert 0.0 < r[kind]["rmse"] < 20.0


def test_demo_ends_before_dropout(capsys):
    r = demo.run(duration=8.0)  # dropout window 30-40 s never reached: no dropout RMSE
    assert all(r[kind]["rmse_dropout"] is None for kind in ("pf", "pf-spread", "bayes"))
    try:
        demo.main(["--duration", "4"])  # shorter than the burn-in: nothing to report
    except SystemExit as exc:
        assert exc.code == 2
    else:
        raise AssertionError("--duration 4 accepted")

"""Smoke tests: `pfleet bench --json` and the synthetic demo run and report sane figures."""

import json

from agent import bench_estimators as bench
from sim import demo


def test_bench_json(capsys):
    assert bench.main(["--json", "--sizes", "1000", "--repeats", "0.02"]) == 0
    r = json.loads(capsys.readouterr().out)
    row = r["pf_ns_per_particle"]["1000"]
    assert set(row) >= {"predict", "update_resample", "consensus", "spreading", "full_step"}
    assert all(v > 0 for v in row.values())
    assert r["bayes"]["200m"]["tiles"] == 135 * 117
    assert r["bayes"]["200m"]["message_bytes_dense"] == 8 * 135 * 117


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

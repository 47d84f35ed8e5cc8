"""Hand-checkable tests of sim.evaluation.metrics (the paper's Results metrics)."""

from __future__ import annotations

import numpy as np
import pytest

from sim.evaluation import metrics as m


def test_position_errors_and_table1_stats():
    est = np.array([[3.0, 4.0], [0.0, 0.0], [1.0, 0.0], [0.0, -2.0]])
    truth = np.zeros((4, 2))
    err = m.position_errors(est, truth)
    np.testing.assert_allclose(err, [5.0, 0.0, 1.0, 2.0])
    s = m.error_stats(err)
    # RMSE = sqrt((25 + 0 + 1 + 4) / 4) = sqrt(7.5)
    assert s.rmse == pytest.approx(np.sqrt(7.5))
    # mean 2, deviations 3, -2, -1, 0 -> var = 14/4
    assert s.std == pytest.approx(np.sqrt(3.5))
    assert s.max == 5.0 and s.n == 4
    # RMSE^2 = mean^2 + std^2, the identity the paper's Table I obeys
    assert s.rmse**2 == pytest.approx(2.0**2 + s.std**2)


def test_position_errors_rejects_bad_shape():
    with pytest.raises(ValueError):
        m.position_errors(np.zeros(3), np.zeros(3))


def test_error_stats_empty_is_nan():
    s = m.error_stats(np.array([]))
    assert np.isnan(s.rmse) and s.n == 0


def test_spearman_monotone_and_degenerate():
    score = np.array([0.1, 0.2, 0.5, 0.9])
    assert m.spearman(np.array([9.0, 3.0, 2.0, 1.0]), score) == pytest.approx(-1.0)
    assert m.spearman(np.array([1.0, 2.0, 3.0, 40.0]), score) == pytest.approx(1.0)
    # ranks (1,3,2,4) vs (1,2,3,4): rho = 1 - 6*2/(4*15) = 0.8
    assert m.spearman(np.array([1.0, 3.0, 2.0, 4.0]), score) == pytest.approx(0.8)
    assert np.isnan(m.spearman(np.ones(4), score))
    assert np.isnan(m.spearman(np.array([1.0, np.nan]), np.array([0.1, 0.2])))


def test_split_rmse_threshold():
    err = np.array([1.0, 1.0, 3.0, 4.0])
    score = np.array([0.9, 0.33, 0.1, 0.329])  # 0.33 itself is nominal
    r = m.split_rmse(err, score)
    assert r.nominal == pytest.approx(1.0) and r.n_nominal == 2
    assert r.singular == pytest.approx(np.sqrt((9 + 16) / 2)) and r.n_singular == 2


def _series():
    # 10 Hz; error 1 until t=10, ramps to 5 at t=15 (dropout 10..15), then decays
    t = np.round(np.arange(0, 40, 0.1), 10)
    err = np.ones_like(t)
    ramp = (t >= 10) & (t <= 15)
    err[ramp] = 1 + 4 * (t[ramp] - 10) / 5
    dec = t > 15
    err[dec] = np.maximum(5 - 1.05 * (t[dec] - 15), 1.0)  # 1.1 at t = 18.71
    return t, err


def test_dropout_event_baseline_peak_recovery():
    t, err = _series()
    r = m.dropout_event(t, err, m.DropoutEvent(10.0, 5.0))
    assert r.baseline == pytest.approx(1.0)
    assert r.peak == pytest.approx(5.0)
    assert r.ratio == pytest.approx(5.0)
    # err <= 1.1 first at the sample t = 18.8 (5 - 1.05 * 3.8 = 1.01) -> 3.8 s after the end
    assert r.recovery_time == pytest.approx(3.8, abs=1e-6)
    assert r.recovered


def test_dropout_event_censored_by_horizon_and_zero_recovery():
    t, err = _series()
    r = m.dropout_event(t, err, m.DropoutEvent(10.0, 5.0), horizon=17.0)
    assert not r.recovered and np.isnan(r.recovery_time)
    flat = np.ones_like(t)
    r0 = m.dropout_event(t, flat, m.DropoutEvent(10.0, 5.0))
    assert r0.recovery_time == 0.0 and r0.ratio == pytest.approx(1.0)


def test_dropout_recovery_must_hold_for_a_second_and_peak_includes_the_second_after():
    """The paper's definitions: one sample under 1.1x baseline is not a recovery (the
    error must stay there for 1 s), and the jump right after the link returns counts
    towards the peak (dropout + 1 s)."""
    t = np.round(np.arange(0.0, 30.0, 0.1), 9)
    err = np.ones_like(t)
    err[(t >= 10.0) & (t < 15.0)] = 3.0  # the dropout
    err[(t >= 15.0) & (t < 18.0)] = 2.0  # slow recovery ...
    err[np.isclose(t, 15.5)] = 1.0  # ... with a single lucky sample
    err[np.isclose(t, 15.8)] = 6.0  # the jump when the link returns
    r = m.dropout_event(t, err, m.DropoutEvent(10.0, 5.0))
    assert r.peak == pytest.approx(6.0)
    assert r.recovery_time == pytest.approx(3.0, abs=1e-6)  # from t = 18, not 15.5
    short = m.dropout_event(t, err, m.DropoutEvent(10.0, 5.0), horizon=18.5)
    assert not short.recovered  # under the line from 18 s, but not for 1 s before 18.5


def test_dropout_events_horizon_is_next_start():
    t, err = _series()
    evs = [m.DropoutEvent(16.0, 1.0), m.DropoutEvent(10.0, 5.0)]
    out = m.dropout_events(t, err, evs)
    assert [o.start for o in out] == [10.0, 16.0]
    assert not out[0].recovered  # horizon 16 cuts the recovery at 18.8


def test_dropout_mask_during_and_after():
    t = np.arange(0, 10, 1.0)
    ev = [m.DropoutEvent(2.0, 3.0)]
    assert m.dropout_mask(t, ev).nonzero()[0].tolist() == [2, 3, 4]
    assert m.dropout_mask(t, ev, after=2.0).nonzero()[0].tolist() == [5, 6]


def test_pcrlb_ratio():
    err = np.array([2.0, 2.0])
    pc = np.array([np.eye(2) * 0.5, np.eye(2) * 0.5])  # trace 1 -> bound RMSE 1
    assert m.pcrlb_ratio(err, pc) == pytest.approx(2.0)
    np.testing.assert_allclose(m.sqrt_trace(pc), [1.0, 1.0])


def test_nees_hand_values():
    est = np.array([[1.0, 0.0], [0.0, 2.0], [1.0, 1.0], [1.0, 0.0]])
    truth = np.zeros((4, 2))
    cov = np.array(
        [
            np.eye(2),
            np.diag([1.0, 4.0]),
            [[2.0, 1.0], [1.0, 2.0]],  # inverse = [[2,-1],[-1,2]]/3 -> (2-2+2)/3
            np.zeros((2, 2)),  # collapsed cloud
        ]
    )
    np.testing.assert_allclose(m.nees(est, truth, cov), [1.0, 1.0, 2.0 / 3.0, np.inf])


def test_chi2_bounds_known_values():
    lo, hi = m.chi2_bounds(1, 2)
    # chi2(2) is exponential with mean 2: quantile q -> -2 ln(1 - q)
    assert lo == pytest.approx(-2 * np.log(0.975))
    assert hi == pytest.approx(-2 * np.log(0.025))
    lo10, hi10 = m.chi2_bounds(10, 2)
    assert lo < lo10 < 2.0 < hi10 < hi  # tighter around the mean 2 with more samples


def test_nees_of_consistent_gaussian_errors_is_within_bounds():
    # fixed seed; 20000 samples: the share above the 97.5 % quantile is 2.5 % +- 0.11 %
    # (binomial sd), so +-0.6 % is a > 5-sigma tolerance
    rng = np.random.default_rng(7)
    cov = np.array([[4.0, 1.0], [1.0, 1.0]])
    e = rng.multivariate_normal([0, 0], cov, size=20000)
    v = m.nees(e, np.zeros_like(e), np.broadcast_to(cov, (20000, 2, 2)))
    s = m.nees_summary(v)
    assert s.mean == pytest.approx(2.0, abs=0.1)
    assert s.frac_above == pytest.approx(0.025, abs=0.006)
    # overconfident: covariance 4x too small -> NEES x4, far more above the bound
    s4 = m.nees_summary(v * 4)
    assert s4.frac_above > 0.2


def test_nees_summary_empty():
    s = m.nees_summary(np.array([]))
    assert s.n == 0 and np.isnan(s.mean)

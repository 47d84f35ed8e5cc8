"""Spreading heuristic, f(lambda_max) and the dispersion matrix E, eq. (3)."""

import numpy as np
import pytest

from agent.estimators import (
    Area,
    EstimatorInputError,
    dispersion_fast,
    dispersion_naive,
    lambda_max,
    make_estimator,
)
from agent.estimators.dispersion import moments
from agent.estimators.spreading import spread, spread_scale


def _ranges_bearings(p, a):
    d = p.astype(np.float64) - a
    return np.hypot(d[:, 0], d[:, 1]), np.arctan2(d[:, 1], d[:, 0])


def test_spread_one_step_by_hand():
    # ranges 10, 11, 15 along +x; pad 1: edges [9, 10.5, 13, 16], centres [9.75, 11.75, 14.5]
    p = np.array([[10.0, 0.0], [15.0, 0.0], [11.0, 0.0]])
    spread(p, np.zeros(2), 1.0, "pad", pad=1.0)
    np.testing.assert_allclose(p[:, 0], [9.75, 14.5, 11.75])
    q = np.array([[10.0, 0.0], [15.0, 0.0], [11.0, 0.0]])
    spread(q, np.zeros(2), 0.5, "mirror")  # mirror: ends fixed; middle moves half way
    np.testing.assert_allclose(q[:, 0], [10.0, 15.0, 11.0 + 0.5 * 0.75])


def test_spread_keeps_bearings_and_evens_ranges():
    rng = np.random.default_rng(0)
    a = np.array([3.0, -4.0])
    m = 60
    ang = rng.uniform(0.2, 0.3, m)
    rad = np.concatenate([rng.normal(40, 0.3, m // 2), rng.normal(48, 0.3, m // 2)])  # clumped
    p = (a + np.stack([rad * np.cos(ang), rad * np.sin(ang)], -1)).astype(np.float64)
    _, b0 = _ranges_bearings(p, a)
    r0 = np.sort(_ranges_bearings(p, a)[0])
    for _ in range(3000):  # Lloyd in 1-D evens out in ~M^2 / pi^2 ~ 400 iterations
        spread(p, a, 1.0, "mirror")
    r, b = _ranges_bearings(p, a)
    np.testing.assert_allclose(b, b0, atol=1e-9)  # every particle stays on its ray
    gaps = np.diff(np.sort(r))
    assert gaps.std() / gaps.mean() < 0.05  # nearly even (clumped start: > 1)
    assert np.diff(r0).std() / np.diff(r0).mean() > 1.0
    assert r.min() == pytest.approx(r0[0]) and r.max() == pytest.approx(r0[-1])  # mirror ends


def test_spread_pad_grows_extent_and_bounds():
    a = np.zeros(2)
    p = np.stack([np.linspace(50, 52, 100), np.zeros(100)], -1)
    free = p.copy()
    spread(free, a, 1.0, "pad", pad=2.0)
    spread(p, a, 1.0, "pad", pad=2.0, max_range=52.5)
    # end cells [s0 - pad, (s0 + s1)/2]: the end particles move out by ~pad/2
    assert free[:, 0].min() == pytest.approx(50.0 - 1.0 + (2 / 99) / 4)
    assert free[:, 0].max() == pytest.approx(52.0 + 1.0 - (2 / 99) / 4)
    # the far edge clipped to the area's farthest corner (52.5): centre (51.99 + 52.5) / 2
    assert p[:, 0].max() == pytest.approx((52.0 - (2 / 99) / 2 + 52.5) / 2)
    p2 = np.array([[0.5, 0.0], [0.0, 0.0], [3.0, 0.0]])  # ranges never go negative
    spread(p2, a, 1.0, "pad", pad=10.0)
    assert np.all(np.isfinite(p2)) and np.all(p2[:, 0] >= 0)


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # the float32 overflow it recovers from
def test_spread_finite_for_absurd_but_finite_particles():
    # a received particle at 1e20 m is finite float32, but its squared range overflows:
    # spreading must not turn the cloud into NaN (a NaN particle never leaves again)
    a = np.array([-20.0, 0.0])
    p = np.array([[0.0, 50.0], [1.0, 52.0], [1e20, 1e20], [2.0, 55.0]], dtype=np.float32)
    _, b0 = _ranges_bearings(p, a)
    spread(p, a, 1.0, "pad", pad=0.8, max_range=200.0)
    assert np.all(np.isfinite(p))
    np.testing.assert_allclose(_ranges_bearings(p, a)[1], b0, atol=1e-6)
    f = make_estimator("pf-spread", {"M": 500}, Area(-100, -100, 100, 100),
                       np.random.default_rng(0))
    # ... and the filter refuses such a payload at its boundary in the first place
    with pytest.raises(EstimatorInputError, match="plausible region"):
        f.apply_consensus("b", np.full((50, 2), 1e20, dtype=np.float32))
    for _ in range(3):
        f.predict(a)
        f.update_bearing(a, np.arctan2(50.0, 20.0))
    assert np.all(np.isfinite(f.particles))


def test_spread_scale_function():
    assert spread_scale(None, 50.0) == 1.0  # no consensus yet: as in dropout
    assert spread_scale(0.0, 50.0) == 0.0
    assert spread_scale(50.0, 50.0, "exp") == pytest.approx(1 - np.exp(-1))
    assert spread_scale(25.0, 50.0, "linear") == pytest.approx(0.5)
    assert spread_scale(1e9, 50.0, "linear") == 1.0
    assert spread_scale(3.0, 50.0, "const") == 1.0


def test_pf_spread_scale_dropout_vs_lambda():
    area = Area(-100, -100, 100, 100)
    rng = np.random.default_rng(1)
    f = make_estimator("pf-spread", {"M": 500, "spread_lambda0": 10.0}, area, rng)
    a = np.zeros(2)
    f.predict(a)
    assert f.estimate().spread_scale == 1.0  # no consensus yet
    f.apply_consensus("a2", f.consensus_payload())
    lam = f.estimate().lambda_max
    f.predict(a)
    assert f.estimate().spread_scale == pytest.approx(1 - np.exp(-lam / 10.0))
    f.set_dropout(True)
    f.predict(a)
    e = f.estimate()
    assert e.spread_scale == 1.0 and e.dropout
    g = make_estimator("pf", {"M": 500}, area, rng)
    g.predict(a)
    assert g.estimate().spread_scale == 0.0


def test_fast_E_equals_naive():
    rng = np.random.default_rng(2)
    p = rng.normal([1000.0, -500.0], [3.0, 1.0], (700, 2))  # far from the origin
    q = rng.normal([1004.0, -498.0], [1.0, 5.0], (90, 2))
    e_fast, e_naive = dispersion_fast(p, q), dispersion_naive(p, q)
    np.testing.assert_allclose(e_fast, e_naive, rtol=1e-9, atol=1e-8)
    assert lambda_max(e_fast) == pytest.approx(np.linalg.eigvalsh(e_naive).max(), rel=1e-9)


def test_moments_are_bit_identical_to_numpy_mean_and_the_covariance_formula():
    # the estimators' published means must not change with the faster sum: values over
    # six decades, where a different summation order would change the last bits
    rng = np.random.default_rng(3)
    for n in (1, 7, 2000, 4999):
        p = rng.normal(size=(n, 2)) * 10 ** rng.uniform(-3, 3, size=(n, 2))
        m, c = moments(p)
        d = p - p.mean(axis=0)
        assert np.array_equal(m, p.mean(axis=0))
        assert np.array_equal(c, (d.T @ d) / n)

"""pf-fused's nearly-constant-velocity motion model (agent/estimators/motion.py) and the
property it was chosen for: a steadier error on a moving target (docs/estimators.md,
"pf-fused motion")."""

from __future__ import annotations

import numpy as np
import pytest

from agent.estimators import Area, make_estimator
from agent.estimators.motion import constant_velocity
from sim.evaluation import metrics as m

AREA = Area(-35.0, 10.0, 85.0, 90.0)
AGENTS = (np.array([0.0, 0.0]), np.array([50.0, 0.0]))
SIGMA = np.radians(1.5)


def test_without_noise_a_particle_moves_at_its_velocity():
    s = np.array([[1.0, 2.0, 0.5, -1.0], [0.0, 0.0, 0.0, 0.0]])
    constant_velocity(s, 0.1, 0.0, 2.0, np.random.default_rng(0))
    assert s == pytest.approx(np.array([[1.05, 1.9, 0.5, -1.0], [0.0, 0.0, 0.0, 0.0]]))


def test_one_step_has_the_white_noise_acceleration_moments():
    """From rest, one step of a ~ N(0, q^2): var(v) = q^2 dt^2, var(x) = q^2 dt^4 / 4,
    cov(x, v) = q^2 dt^3 / 2 per axis. 200 000 samples: a sample variance's relative
    std is sqrt(2 / n) = 0.3 %, so 3 % is > 9 sigma."""
    q, dt, n = 2.0, 0.1, 200_000
    s = np.zeros((n, 4))
    constant_velocity(s, dt, q, 10.0, np.random.default_rng(1))
    for ax in (0, 1):
        c = np.cov(s[:, ax], s[:, 2 + ax])
        assert c[1, 1] == pytest.approx(q * q * dt * dt, rel=0.03)
        assert c[0, 0] == pytest.approx(q * q * dt**4 / 4, rel=0.03)
        assert c[0, 1] == pytest.approx(q * q * dt**3 / 2, rel=0.03)


def test_damping_and_the_speed_bound():
    """``damping`` scales the velocity before the noise; no speed ends above v_max."""
    s = np.tile([0.0, 0.0, 1.0, 0.0], (4, 1))
    constant_velocity(s, 0.1, 0.0, 2.0, np.random.default_rng(0), damping=0.5)
    assert s[:, 2] == pytest.approx(0.5)
    fast = np.random.default_rng(2).normal(0.0, 3.0, (10_000, 4))
    constant_velocity(fast, 0.1, 2.0, 2.0, np.random.default_rng(3))
    assert np.hypot(fast[:, 2], fast[:, 3]).max() <= 2.0 + 1e-9


def _target(k: int) -> np.ndarray:
    """1 m/s east along y = 45 m, reversing every 40 s (mission 1's target, shorter)."""
    s = (k * 0.1) % 80.0
    return np.array([5.0 + (s if s < 40.0 else 80.0 - s), 45.0])


def _errors(motion: str, seed: int, steps: int = 600) -> np.ndarray:
    """Two agents exchanging at 2 Hz; both agents' tiled-estimate errors (steps, 2)."""
    rng = np.random.default_rng([seed, 9])
    fs = [make_estimator("pf-fused", {"sigma_deg": 1.5, "motion": motion, "M": 1000}, AREA,
                         np.random.default_rng([seed, i])) for i in range(2)]
    inbox: list[tuple[int, object]] = []
    err = []
    for k in range(steps):
        for i, f in enumerate(fs):
            f.predict(AGENTS[i])
            d = _target(k) - AGENTS[i]
            f.update_bearing(AGENTS[i], np.arctan2(d[1], d[0]) + SIGMA * rng.standard_normal())
            for j, payload in inbox:
                if j != i:
                    f.apply_consensus(f"a{j}", payload)
        inbox = [(i, f.consensus_payload()) for i, f in enumerate(fs)] if k % 5 == 0 else []
        err.append([np.linalg.norm(f.estimate().tiled_mean - _target(k)) for f in fs])
    return np.array(err)


def _in_band_share(err: np.ndarray) -> float:
    """Share of the steps (after 15 s) from which the error stays <= 1.1x the mean of the
    5 s before for 1 s: the paper's recovery test passing at once, without a dropout."""
    ok = [np.all(e[k:k + 11] <= m.RECOVERY_FACTOR * e[k - 50:k].mean())
          for e in err.T for k in range(150, e.size - 10)]
    return float(np.mean(ok))


def test_constant_velocity_tracks_a_moving_target_closer_and_steadier():
    """The property the model was chosen for. With eq. (2)'s random walk (r_max 0.8 m
    per step, 4x the target's speed) the posterior forgets in a few steps and its error
    jitters around its mean; the damped constant-velocity model follows the target's
    motion, so the error is lower and stays in the recovery band (1.1x the 5 s mean,
    for 1 s) more often. Measured on seeds 0-7 (60 s, M = 1000, both agents): RMSE
    0.89-0.98x the random walk's, in-band share 1.19-2.4x (0.16-0.29 against
    0.08-0.21); asserted on seed 2 (0.94x, 1.59x) with the seeds' worst cases as bounds."""
    cv, rw = _errors("cv", 2), _errors("random_walk", 2)
    w = slice(100, None)  # after 10 s of convergence from the uniform start
    assert m.rmse(cv[w].ravel()) < 0.98 * m.rmse(rw[w].ravel())
    assert _in_band_share(cv) > 1.19 * _in_band_share(rw)

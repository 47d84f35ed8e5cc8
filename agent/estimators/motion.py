"""Motion model of the paper, eqs. (1)-(2): a uniform random walk (and, for
``pf-fused`` only, :func:`constant_velocity`).

``p_{t+1} = p_t + T dt`` with ``T = (r / dt) [cos beta, sin beta]``,
``r ~ U[0, r_max]``, ``beta ~ U[-pi, pi]``, drawn independently per particle, so the
step is simply ``r [cos beta, sin beta]`` (``dt`` cancels).
"""

from __future__ import annotations

import numpy as np

#: default r_max = R_MAX_FACTOR x v_max x dt (see docs/estimators.md, "r_max")
R_MAX_FACTOR = 4.0


def default_r_max(v_max: float, dt: float, factor: float = R_MAX_FACTOR) -> float:
    """Per-step maximum displacement: ``factor * v_max * dt`` metres."""
    return float(factor * v_max * dt)


def step_variance(r_max: float) -> float:
    """Per-axis variance of one random-walk step: ``E[r^2] / 2 = r_max^2 / 6``.

    (``r ~ U[0, r_max]`` gives ``E[r^2] = r_max^2 / 3``, split evenly over the two axes
    by the uniform direction.) Used to match the Bayes diffusion and the PCRLB to eq. (2).
    """
    return r_max * r_max / 6.0


def random_walk(particles: np.ndarray, r_max: float, rng: np.random.Generator) -> None:
    """Apply eqs. (1)-(2) in place to an (M, 2) float array."""
    m, dt = particles.shape[0], particles.dtype.type  # float32 or float64
    r = rng.random(m, dtype=dt)
    r *= dt(r_max)
    beta = rng.random(m, dtype=dt)
    beta *= dt(2.0 * np.pi)
    beta -= dt(np.pi)
    particles[:, 0] += r * np.cos(beta)
    particles[:, 1] += r * np.sin(beta)


def constant_velocity(states: np.ndarray, dt: float, accel_sigma: float, v_max: float,
                      rng: np.random.Generator, damping: float = 1.0) -> None:
    """Nearly-constant-velocity step, in place, on an (M, 4) ``east, north, v_e, v_n``
    float array (not the paper's model; ``pf-fused`` only, docs/estimators.md).

    White-noise acceleration ``a ~ N(0, accel_sigma^2 I)`` held over the step:
    ``x <- x + v dt + a dt^2 / 2``, ``v <- damping v + a dt``, then each speed above
    ``v_max`` is scaled back to ``v_max`` (the mission's top speed bounds the target).
    ``damping = exp(-dt / tau) < 1`` makes the velocity an Ornstein-Uhlenbeck process
    (stationary per-axis std ``accel_sigma dt / sqrt(1 - damping^2)``), so over times
    much longer than ``tau`` the position is a random walk again; 1 = undamped.
    """
    ft = states.dtype.type
    a = rng.standard_normal((states.shape[0], 2), dtype=states.dtype)
    a *= ft(accel_sigma)
    # one axis at a time: numpy loops over an (M, 2) column slice of the (M, 4) array
    # row by row (~15x slower than a 1-D pass); the arithmetic is the same per element
    for i in (0, 1):
        x, v, ai = states[:, i], states[:, 2 + i], a[:, i]
        x += v * ft(dt) + ai * ft(0.5 * dt * dt)
        if damping != 1.0:
            v *= ft(damping)
        v += ai * ft(dt)
    speed = np.hypot(states[:, 2], states[:, 3])
    fast = speed > v_max
    if fast.any():
        states[fast, 2:] *= (ft(v_max) / speed[fast])[:, None]

"""Posterior Cramer-Rao lower bound of the target position (Tichavsky et al. 1998).

Model: the random walk of eqs. (1)-(2), ``x_{k+1} = x_k + w_k`` (F = I), approximated
by Gaussian noise of the same covariance ``Q = q I`` with ``q = r_max^2 / 6`` (the
uniform step has no finite Fisher information of its own, the Gaussian with equal
covariance is the usual stand-in). Caveat: of all step distributions with covariance
``Q`` the Gaussian has the *least* Fisher information (``J >= Q^-1``, equality only for
the Gaussian), so it gives the *largest* bound for that covariance; for the filters'
actual uniform step the bound is therefore not strictly a lower bound, and RMSE /
bound a little below 1 is possible. Read it as a reference scale. Bearings
``theta_i = atan2(x - a_i) + v_i``, ``v_i ~ N(0, sigma^2)``. With F = I and additive
noise the recursion is

    ``J_{k+1} = (Q + J_k^{-1})^{-1} + sum_i u_i u_i^T / (sigma^2 r_i^2)``

with ``u_i`` the unit vector perpendicular to agent i's line of sight and ``r_i`` its
range, evaluated at the true target position at step k+1 (``sum_i u_i u_i^T / (sigma^2
r_i^2) = J^T J / sigma^2`` with ``J`` the bearing Jacobian of eq. (4)). The recursion
starts from ``J_1 = J_z`` (no prior information, the default) or, given a prior
covariance ``P_0``, ``J_1 = (P_0 + Q)^{-1} + J_z``.
"""

from __future__ import annotations

import numpy as np

from .motion import step_variance
from .singularity import bearing_jacobian


def bearing_information(target, agent_positions, sigma: float) -> np.ndarray:
    """Fisher information (..., 2, 2) of one bearing per agent at ``target``: J^T J / sigma^2."""
    j = bearing_jacobian(target, agent_positions)
    return np.einsum("...ni,...nj->...ij", j, j) / (sigma * sigma)


def pcrlb(
    target,
    agent_positions,
    sigma: float,
    r_max: float,
    steps: int | None = None,
    prior_cov=None,
) -> np.ndarray:
    """PCRLB covariance (T, 2, 2) after each of T measurement steps.

    ``target``: (T, 2) true positions per step, or (2,) static (then ``steps`` = T).
    ``agent_positions``: (T, N, 2), or (N, 2) static. ``sigma``: bearing std (rad).
    ``r_max``: the random walk's per-step maximum displacement (m).
    ``prior_cov``: (2, 2) covariance of the prior, or None for no prior information.
    ``sqrt(trace(B[k]))`` bounds the RMSE at step k.
    """
    t = np.asarray(target, dtype=np.float64)
    a = np.asarray(agent_positions, dtype=np.float64)
    if t.ndim == 1:
        if steps is None:
            raise ValueError("static target: give steps")
        t = np.broadcast_to(t, (steps, 2))
    if a.ndim == 2:
        a = np.broadcast_to(a, (t.shape[0],) + a.shape)
    jz = bearing_information(t, a, sigma)  # (T, 2, 2)
    q = step_variance(r_max) * np.eye(2)
    eps = 1e-12 * np.eye(2)  # keeps a rank-deficient information (one agent) invertible
    j = None if prior_cov is None else np.linalg.inv(np.asarray(prior_cov, float))
    out = np.empty_like(jz)
    for k in range(t.shape[0]):  # a recursion over time steps (not particles/tiles)
        j = jz[k] if j is None else np.linalg.inv(q + np.linalg.inv(j + eps)) + jz[k]
        out[k] = np.linalg.inv(j + eps)
    return out


def pcrlb_steady_state(target, agent_positions, sigma: float, r_max: float) -> np.ndarray:
    """Fixed point of the recursion for a static geometry (iterated to convergence)."""
    return pcrlb(target, agent_positions, sigma, r_max, steps=2000)[-1]

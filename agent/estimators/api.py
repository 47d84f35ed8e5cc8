"""The contract every estimator in pfleet keeps (particle filters and the Bayes grid).

The agent core (live) and offline replay drive estimators only through this
interface, so one implementation serves both. Estimators are pure: no I/O, no
clocks; randomness only from the ``numpy.random.Generator`` they are given.

Frames and angles are those of :mod:`agent.geo`: positions are east/north metres
in the mission's local frame, bearings are global math angles (rad, CCW from east).

A step of an agent, in order (the paper's Methods section):
    ``predict(agent_pos)``                 motion model eq. (1)-(2) (+ spreading)
    ``update_bearing(agent_pos, bearing)`` measurement update + resample
    ``consensus_payload()`` / ``apply_consensus(sender, payload)`` when gossiping
    ``estimate()``                         what the agent publishes

Every consensus message that arrived within one step is fused in one call of
:func:`fuse_consensus` (the agent core's entry point): an estimator that defines
``apply_consensus_batch`` fuses them in one pass (docs/performance.md, "One-pass
fusion"); any other applies them one by one with ``apply_consensus``
(:func:`apply_one_by_one`), so every kind keeps working.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

#: The three filters of the paper, by the names configs and keys use, then pfleet's own
#: ``pf-fused`` (bearing exchange, docs/estimators.md "pf-fused").
FILTER_KINDS = ("pf", "pf-spread", "bayes", "pf-fused")


class EstimatorInputError(ValueError):
    """Bad input at an estimator's API boundary (NaN/inf, wrong shape, empty).

    Raised before any state is touched: a rejected input never corrupts a filter.
    """


@dataclass(frozen=True)
class Area:
    """Axis-aligned rectangle of the local frame (metres) the target is searched in."""

    xmin: float
    ymin: float
    xmax: float
    ymax: float

    def contains(self, p: tuple[float, float]) -> bool:
        """Whether ``p`` lies inside (edges included)."""
        return self.xmin <= p[0] <= self.xmax and self.ymin <= p[1] <= self.ymax

    @property
    def centre(self) -> tuple[float, float]:
        """Centre of the rectangle."""
        return ((self.xmin + self.xmax) / 2.0, (self.ymin + self.ymax) / 2.0)


@dataclass(frozen=True)
class Estimate:
    """What an estimator reports after a step."""

    mean: np.ndarray  # (2,) continuous estimate (particle mean / tile-weighted mean)
    cov: np.ndarray  # (2, 2) covariance of the estimate's distribution
    tiled_mean: np.ndarray  # (2,) the paper's tiled estimate (1 m hex tiles)
    lambda_max: float | None  # lambda_max(E) at the last consensus received, None if none yet
    spread_scale: float  # scale applied by spreading at the last predict (0 if none)
    dropout: bool  # whether the estimator is in dropout mode


@dataclass(frozen=True)
class BearingBatch:
    """``pf-fused``'s consensus payload: bearings its sender applied, numbered per sender.

    ``seq`` (N,) int: the sender's bearing numbers (0, 1, ... in the order it applied
    them); ``age`` (N,) float: seconds between applying each bearing and making this
    batch; ``obs`` (N, 4) float: ``east, north`` (m, where it was taken), ``bearing``
    (global, rad), ``sigma`` (rad).
    """

    seq: np.ndarray
    age: np.ndarray
    obs: np.ndarray


class Estimator(Protocol):
    """One filter of one agent."""

    kind: str  # one of FILTER_KINDS

    def predict(self, agent_pos: np.ndarray) -> None:
        """One time step of the motion model (and, for ``pf-spread``, the spreading)."""

    def update_bearing(
        self,
        agent_pos: np.ndarray,
        bearing: float,
        sigma: float | None = None,
        heading: float | None = None,
    ) -> None:
        """Measurement update with one bearing (rad) taken at ``agent_pos``.

        ``bearing`` is a global math angle; if ``heading`` (compass, rad) is given it is
        instead hull-relative (rad, CW from the bow), as a DoA array measures it.
        ``sigma`` (rad) overrides the filter's bearing noise for this measurement.
        """

    def consensus_payload(self) -> np.ndarray | tuple[np.ndarray, np.ndarray] | BearingBatch:
        """What to gossip: PF -> (M_j, 2) float32 positions; Bayes -> (tile indices
        uint32 (K,), probabilities float32 (K,)); pf-fused -> a :class:`BearingBatch`;
        see docs/estimators.md."""

    def apply_consensus(self, sender: str, payload) -> None:
        """Fuse a neighbour's payload (the paper's consensus update).

        Raises :class:`EstimatorInputError` (state untouched) for a malformed payload.
        """

    def apply_consensus_batch(
        self, messages: Sequence[tuple[str, Any]]
    ) -> list[EstimatorInputError | None]:
        """Fuse every ``(sender, payload)`` that arrived within one step, in one pass.

        Returns one entry per message, in order: None if it was fused, else the
        :class:`EstimatorInputError` that refused it (the others are still fused).
        This default (for subclasses of :class:`Estimator`) applies them one by one.
        """
        return apply_one_by_one(self, messages)

    def set_dropout(self, active: bool) -> None:
        """Enter/leave dropout mode (spreading scale 1 while active)."""

    def estimate(self) -> Estimate:
        """The current estimate."""


def apply_one_by_one(
    est: Estimator, messages: Sequence[tuple[str, Any]]
) -> list[EstimatorInputError | None]:
    """``apply_consensus`` on each message in order; a refusal skips that message only."""
    out: list[EstimatorInputError | None] = []
    for sender, payload in messages:
        try:
            est.apply_consensus(sender, payload)
        except EstimatorInputError as e:
            out.append(e)
        else:
            out.append(None)
    return out


def validate_each(
    messages: Sequence[tuple[str, Any]], check: Callable[[str, Any], Any]
) -> tuple[list[EstimatorInputError | None], list[Any]]:
    """``check(sender, payload)`` on every message: (one entry per message, None or the
    error that refused it; the checked payloads of the accepted ones, in order)."""
    errors: list[EstimatorInputError | None] = []
    valid: list[Any] = []
    for sender, payload in messages:
        try:
            valid.append(check(sender, payload))
        except EstimatorInputError as e:
            errors.append(e)
        else:
            errors.append(None)
    return errors, valid


def fuse_consensus(
    est: Estimator, messages: Sequence[tuple[str, Any]]
) -> list[EstimatorInputError | None]:
    """Fuse one step's messages: ``est.apply_consensus_batch`` if it has one, else one
    by one. One entry per message: None (fused) or the error that refused it."""
    if not messages:
        return []
    batch = getattr(est, "apply_consensus_batch", None)
    if batch is None:
        return apply_one_by_one(est, messages)
    return list(batch(messages))

"""What a core step publishes, as protocol messages on their keys (pure).

:func:`step_messages` turns a :class:`~agent.core.StepOutput` into ``(key, Message)``
pairs: one Bearing per bearing used, one Estimate per filter, and the gossip
(ParticleSubset or TileMessage) of every filter whose gossip was due. Used by the live
shell; replay can use it to regenerate what an agent would have published.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from agent.core import AgentCore, StepOutput
from agent.estimators.api import BearingBatch
from protocol.keys import Keys
from protocol.messages import Bearing, Estimate, Message, ParticleSubset, TileMessage


def gossip_message(est: Any, sender: str, key: str, t: float, payload: Any) -> Message:
    """The wire message of ``est``'s consensus ``payload`` (gossip key ``key``)."""
    if isinstance(payload, tuple):
        idx, probs = payload
        grid = est.grid  # type: ignore[attr-defined]  (HexBayesFilter)
        n_rest = grid.n - len(idx)
        rest = max(0.0, 1.0 - float(np.sum(probs, dtype=np.float64)))
        return TileMessage(
            sender, key, t, (float(grid.origin[0]), float(grid.origin[1])), float(grid.side),
            grid.shape, np.asarray(idx, dtype="<u4"), np.asarray(probs, dtype="<f4"),
            default_prob=rest / n_rest if n_rest > 0 else 0.0,
        )
    if isinstance(payload, BearingBatch):  # pf-fused: bearings, no particles
        rows = np.column_stack((payload.age, payload.obs)).astype("<f4").reshape(-1, 5)
        return ParticleSubset(sender, key, t, np.zeros((0, 2), "<f4"), int(est.M),
                              np.asarray(payload.seq, dtype="<u4"), rows)
    total = int(getattr(est, "M", len(payload)))
    particles = np.asarray(payload, dtype="<f4")
    return ParticleSubset(sender, key, t, particles, max(total, len(particles)))


def step_messages(core: AgentCore, keys: Keys, out: StepOutput) -> list[tuple[str, Message]]:
    """Everything ``out`` publishes, in a fixed order (bearings, then per filter)."""
    if not out.ready:
        return []
    me, t = core.id, out.t
    msgs: list[tuple[str, Message]] = []
    for b in out.bearings:
        msgs.append((keys.bearing(me), Bearing(
            me, b.t, b.bearing, b.sigma, float(b.pos[0]), float(b.pos[1]), b.relative, b.heading,
        )))
    for f in out.filters:
        msgs.append((keys.estimate(me, f.key), Estimate.from_estimator(me, f.key, t, f.estimate)))
        if f.gossip is not None:
            msg = gossip_message(core.estimator(f.name), me, f.key, t, f.gossip)
            tiles = isinstance(msg, TileMessage)
            gkey = keys.tiles(me, f.key) if tiles else keys.particles(me, f.key)
            msgs.append((gkey, msg))
    return msgs

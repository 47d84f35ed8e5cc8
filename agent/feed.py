"""How recorded or received messages drive an :class:`~agent.core.AgentCore`.

One mapping, used by the live shell (:mod:`agent.node`) and by offline replay, so a
recorded run replays through exactly the calls the live agent made. Every core call
of the live agent is recorded, in call order, as one log record whose time is the
``t`` passed to the core:

=====================================  ==================  ================================
topic                                  message             core call
=====================================  ==================  ================================
``local/{self}/own_state``             VehicleState        ``on_own_state(t, pos, heading)``
                                                           (every step, from the autopilot)
``P/{other}/state``                    VehicleState        ``on_peer_state`` (+
                                                           ``on_target_truth`` if role
                                                           ``target``); none if the
                                                           sender marks it ``stale``
``P/{other}/filter/{f}/particles``     ParticleSubset      ``on_consensus(t, other, f, xy)``
                                                           (pf-fused: a BearingBatch)
``P/{other}/filter/{f}/tiles``         TileMessage         ``on_consensus(t, other, f,
                                                           (indices, probs))``
``P/{self|all}/cmd/link``              LinkCommand         ``on_link_spec`` / ``clear_links``
``local/{self}/bearing``               Bearing             ``on_bearing(time, ...)`` (a real
                                                           driver's reading at its own
                                                           time, with the pose aligned to
                                                           it; ``relative`` if set)
``local/{self}/dropout``               {"active": bool}    ``set_dropout(active)``
``local/{self}/mission``               Mission             ``on_mission(t, id, version,
                                                           document)`` (from the mesh or,
                                                           at start, the on-disk cache)
``local/{self}/pose``                  {"stale": bool}     ``set_pose_stale(stale)`` (when
                                                           the autopilot link goes stale
                                                           or fresh, agent/lostlink.py)
``local/{self}/step``                  {"t_ns": ns}        ``step(t)``
=====================================  ==================  ================================

``P`` is the fleet prefix. ``t`` is the record's log time (seconds). Anything else
on the log (the agent's own publications, drops, health, ``mission_applied``) is
output, not input. The Mission as received on ``P/{self|all}/cmd/mission`` is recorded
too, but it is the ``local/{self}/mission`` record that drives the core (a re-sent
mission is recorded once there, when handed to the core).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from agent.core import AgentCore, ConsensusVerdict
from agent.estimators.api import BearingBatch
from protocol.keys import Keys
from protocol.messages import (
    Bearing,
    LinkCommand,
    Message,
    Mission,
    ParticleSubset,
    TileMessage,
    VehicleState,
)
from protocol.topics import (
    LOCAL_BEARING,
    LOCAL_DROP,
    LOCAL_DROPOUT,
    LOCAL_MISSION,
    LOCAL_MISSION_APPLIED,
    LOCAL_OWN_STATE,
    LOCAL_POSE,
    LOCAL_REJECT,
    LOCAL_STEP,
    LOCAL_STEP_OUT,
    local_topic,
)

#: Local topics (``local/{vehicle}/{name}``) are defined once, in :mod:`protocol.topics`.
__all__ = ["LOCAL_BEARING", "LOCAL_DROP", "LOCAL_DROPOUT", "LOCAL_MISSION",
           "LOCAL_MISSION_APPLIED", "LOCAL_OWN_STATE", "LOCAL_POSE", "LOCAL_REJECT",
           "LOCAL_STEP", "LOCAL_STEP_OUT", "Fed", "consensus_payload", "feed", "feed_local",
           "local_topic"]


@dataclass(frozen=True)
class Fed:
    """What feeding one message did."""

    kind: str  # "peer_state", "truth", "stale_state", "consensus", "link", "ignored"
    verdict: ConsensusVerdict | None = None
    filter: str | None = None
    sender: str | None = None


def consensus_payload(msg: ParticleSubset | TileMessage) -> Any:
    """The estimator payload carried by a gossip message."""
    if isinstance(msg, ParticleSubset) and msg.bearings is not None:  # pf-fused
        b = np.asarray(msg.bearings, dtype=np.float64)
        return BearingBatch(np.asarray(msg.bearing_seq, dtype=np.int64), b[:, 0], b[:, 1:])
    if isinstance(msg, ParticleSubset):
        return np.asarray(msg.particles, dtype=np.float64)
    return (np.asarray(msg.indices, dtype=np.int64), np.asarray(msg.probs, dtype=np.float64))


def feed(core: AgentCore, keys: Keys, key: str, msg: Message, t: float) -> Fed:
    """Apply one validated mesh message received at ``t`` on ``key`` to ``core``.

    ``msg`` must already have passed ``keys.check(key, msg)`` (the shell does it).
    """
    info = keys.parse(key)
    if info is None:
        return Fed("ignored")
    me = core.id
    if isinstance(msg, VehicleState):
        pos = np.array([msg.east, msg.north])
        if msg.vehicle == me:
            return Fed("ignored")  # our own publication echoed back: own state is local
        if msg.stale:  # its own autopilot data is old or not there yet: no position to use
            # (a target starting up published east/north 0, 0 before its frame was known,
            # stale; taken as truth, it gave a simulated bearing 180 degrees off, which
            # stranded pf-fused ~30 m away for 25 s)
            return Fed("stale_state", sender=msg.vehicle)
        core.on_peer_state(t, msg.vehicle, pos)
        if msg.role == "target":
            core.on_target_truth(t, pos)
            return Fed("truth", sender=msg.vehicle)
        return Fed("peer_state", sender=msg.vehicle)
    if isinstance(msg, ParticleSubset | TileMessage):
        v = core.on_consensus(t, msg.sender, msg.filter, consensus_payload(msg))
        return Fed("consensus", v, msg.filter, msg.sender)
    if isinstance(msg, LinkCommand):
        if msg.action == "clear":
            core.clear_links(t, msg.spec["links"])
        else:
            core.on_link_spec(t, msg.spec)
        return Fed("link")
    return Fed("ignored")


def feed_local(core: AgentCore, name: str, value: Any, t: float) -> Any:
    """Apply one local input record (``local/{self}/{name}``) to ``core``."""
    if name == LOCAL_STEP:
        return core.step(t)
    if name == LOCAL_OWN_STATE and isinstance(value, VehicleState):
        core.on_own_state(t, np.array([value.east, value.north]), value.heading)
        return None
    if name == LOCAL_BEARING and isinstance(value, Bearing):
        # the reading's own time and the pose aligned to it, as the live agent applied it
        pos = np.array([value.agent_east, value.agent_north])
        if value.relative is not None:
            return core.on_bearing(value.time, value.relative, value.sigma, relative=True,
                                   pos=pos, heading=value.heading)
        return core.on_bearing(value.time, value.bearing, value.sigma, pos=pos)
    if name == LOCAL_DROPOUT:
        core.set_dropout(bool(value["active"]))
        return None
    if name == LOCAL_MISSION and isinstance(value, Mission):
        return core.on_mission(t, value.mission_id, value.version, value.document)
    if name == LOCAL_POSE:
        core.set_pose_stale(bool(value["stale"]))
        return None
    return None

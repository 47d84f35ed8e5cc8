"""The shell's side of missions: hand each to the core, record, acknowledge, cache.

:class:`MissionIntake` is what a vehicle process does with a :class:`protocol.Mission`
(from the mesh, or the on-disk cache at start) so that the shell (:mod:`agent.node`)
only calls it: the mission is recorded as the core's input (``local/{id}/mission``),
handed to :meth:`agent.core.AgentCore.on_mission`, acknowledged with the core's
verdict (a refusal names the key), and a new accepted one is cached
(:mod:`agent.mission_cache`). The step that applies it is recorded as
``local/{id}/mission_applied`` (:meth:`MissionIntake.applied`).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

from agent.core import AgentCore, MissionVerdict, StepOutput
from agent.mission_cache import load_cached, store
from protocol.messages import Mission
from protocol.topics import LOCAL_MISSION, LOCAL_MISSION_APPLIED, local_topic

log = logging.getLogger("pfleet.agent")


class MissionIntake:
    """Missions into one vehicle process (``record(topic, payload, t_ns)``,
    ``ack(command_id, ok, detail, t_ns)`` and ``count(name)`` are the shell's)."""

    def __init__(self, core: AgentCore, record: Callable[[str, Any, int], None],
                 ack: Callable[[str, bool, str, int], None],
                 count: Callable[[str], None]) -> None:
        self.core, self.record, self.ack, self.count = core, record, ack, count
        self.cfg = core.cfg

    def offer(self, msg: Mission, t_ns: int, cached: bool = False) -> MissionVerdict:
        """A mission received (or read from the cache at start)."""
        self.record(local_topic(self.cfg.vehicle.id, LOCAL_MISSION), msg, t_ns)
        v = self.core.on_mission(t_ns / 1e9, msg.mission_id, msg.version, msg.document)
        if not v.ok:
            self.count("commands.mission_refused")
            log.warning("%s", v.detail)
        if cached:
            return v
        self.ack(msg.mission_id, v.ok, v.detail, t_ns)
        if v.new:
            try:
                store(self.cfg.mission_cache_path, msg)
            except OSError as e:
                self.count("errors.mission_cache")
                log.warning("cannot cache the mission in %s: %s", self.cfg.mission_cache_path, e)
        return v

    def start(self, t_ns: int) -> None:
        """Hand the cached mission (if any) to the core: a restart goes on without a base."""
        cached, why = load_cached(self.cfg.mission_cache_path)
        if why is not None:
            log.warning("mission cache ignored: %s", why)
        if cached is not None:
            self.offer(cached, t_ns, cached=True)

    def applied(self, out: StepOutput, t_ns: int) -> bool:
        """Record the step that switched missions; whether ``out`` is one."""
        if out.mission is None:
            return False
        self.record(local_topic(self.cfg.vehicle.id, LOCAL_MISSION_APPLIED), {
            "mission_id": out.mission[0], "version": out.mission[1], "t_ns": t_ns}, t_ns)
        return True

"""The vehicle process takes the applied mission's rates, lost-link policy and roster
(agent/node.py ``_use_frame``): the node is built, not opened (no mesh, no log)."""

from __future__ import annotations

import threading

import numpy as np

from agent.commands import CommandRunner
from agent.lostlink import LostLinkPolicy
from agent.node import AgentNode, vehicle_link
from tests.fleetdoc import mission_doc, vehicle


def test_timers_are_retimed_and_policy_and_roster_come_from_the_applied_mission() -> None:
    cfg = vehicle("a1", security={"insecure": True})
    node = AgentNode(cfg, threading.Event())
    assert node._rates_s() == (0.1, 0.2, 1.0)  # before a mission: 10, 5, 1 Hz
    node._rate_timers = tuple(node.every(p, lambda _t: None, n)
                              for p, n in zip(node._rates_s(), ("step", "state", "health"),
                                              strict=True))
    node._vehicle = vehicle_link(cfg, None)  # not started: no socket
    node._runner = CommandRunner(node._vehicle, None)
    try:
        doc = mission_doc(step_hz=4.0, state_hz=2.0, health_hz=0.5)
        doc["lost_link"] = {"after_s": 7.0, "action": "continue"}
        node.core.on_own_state(0.0, np.array([-40.0, 0.0]), 0.0)
        assert node.core.on_mission(0.0, "m", 1, doc).ok
        node._use_frame()  # accepted, not applied yet: nothing changes
        assert node._roster is None and node._rate_timers[0].period_ns == 100_000_000
        assert node.core.step(0.1).mission == ("m", 1)
        node._use_frame()
        assert [t.period_ns for t in node._rate_timers] == [250_000_000, 500_000_000,
                                                            2_000_000_000]
        assert node._lost.policy == LostLinkPolicy(7.0, "continue")
        assert node._roster == frozenset({"a1", "a2", "t"})
        assert node.frame is not None and node._runner.frame is node.frame
    finally:
        node._runner.close()

"""Fleets of K agents from a mission (pure): the documented default layout.

A mission lists one or more agents. A run with K agents uses the first K listed (file
order). When K exceeds the number listed, the missing agents come from the **default
layout** (docs/missions.md):

* ids ``a1``, ``a2``, ... : the lowest ``a<k>`` not already taken;
* MAVLink sysids: the lowest free id from 1 up;
* position: on the line through the first and the last listed agent (the "shore line"
  of the missions), continuing outward at half their distance, alternately beyond the
  last and beyond the first listed agent (for missions 1-3: 75, -25, 100, -50 m along
  the 50 m baseline). With one listed agent the line runs east at 25 m spacing;
* plan: station keeping at that position, radius 3 m, for the whole mission;
* heading: facing ``c``.
"""

from __future__ import annotations

import dataclasses
import math

from agent.mission import MAX_AGENTS, Mission, MissionError, PlanStep, Vehicle

DEFAULT_HOLD_RADIUS = 3.0


def default_agents(mission: Mission, k: int) -> list[Vehicle]:
    """The agents ``len(listed)+1 .. k`` of the default layout."""
    listed = list(mission.agents)
    first, last = listed[0].start, listed[-1].start
    base = math.dist(first, last)
    if base < 1.0:
        ux, uy, step = 1.0, 0.0, 25.0
    else:
        ux, uy, step = (last[0] - first[0]) / base, (last[1] - first[1]) / base, base / 2.0
    cx, cy = mission.area.centre
    used_ids = {v.id for v in mission.vehicles}
    used_sys = {v.sysid for v in mission.vehicles}
    out: list[Vehicle] = []
    for j in range(k - len(listed)):
        n = j // 2 + 1
        anchor, sign = (last, 1.0) if j % 2 == 0 else (first, -1.0)
        pos = (anchor[0] + sign * n * step * ux, anchor[1] + sign * n * step * uy)
        vid = next(f"a{i}" for i in range(1, 100) if f"a{i}" not in used_ids)
        sysid = next(i for i in range(1, 256) if i not in used_sys)
        used_ids.add(vid)
        used_sys.add(sysid)
        heading = math.degrees(math.atan2(cx - pos[0], cy - pos[1])) % 360.0
        hold = PlanStep("station_keep", (pos,), (), radius=DEFAULT_HOLD_RADIUS)
        out.append(Vehicle(vid, "agent", sysid, pos, heading, (hold,)))
    return out


def with_agents(mission: Mission, k: int) -> Mission:
    """The mission with exactly ``k`` agents: the first ``k`` listed, then the default layout."""
    if not 1 <= k <= MAX_AGENTS:
        raise MissionError(f"agents: expected 1 to {MAX_AGENTS} agents, got {k}")
    agents = list(mission.agents)
    kept = {v.id for v in agents[:k]}
    vehicles = [v for v in mission.vehicles if v.role != "agent" or v.id in kept]
    if k > len(agents):
        vehicles += default_agents(mission, k)
    ids = {v.id for v in vehicles if v.role == "agent"}
    dropouts = []
    for d in mission.dropouts:
        links = tuple(x for x in d.links if x == "*" or all(p in ids for p in x.split(">")))
        if links:
            dropouts.append(dataclasses.replace(d, links=links))
    return dataclasses.replace(mission, vehicles=tuple(vehicles), dropouts=tuple(dropouts))

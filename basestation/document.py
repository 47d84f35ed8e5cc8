"""Mission <-> plain document (the TOML shape), for the mesh and for files (pure).

``to_document(mission)`` gives the dict a mission file would parse to (all positions in
local metres), so ``from_dict(to_document(m)) == m``. The base station sends it as the
``document`` of a :class:`protocol.Mission` message: a vehicle process (or any tool with
plain msgpack) sees the exact fleet the base station runs, default-layout agents included.
"""

from __future__ import annotations

from typing import Any

from basestation.mission import Mission, PlanStep


def _step(s: PlanStep) -> dict[str, Any]:
    d: dict[str, Any] = {"type": s.kind, "accept_radius": s.accept_radius}
    pts = [list(p) for p in s.points]
    if s.kind == "goto":
        d |= {"at": pts[0], "speed": s.speeds[0]}
    elif s.kind in ("waypoints", "loop"):
        d |= {"points": pts, "speed": list(s.speeds)}
        if s.kind == "loop":
            d["repeat"] = s.repeat
    elif s.kind == "back_and_forth":
        d |= {"a": pts[0], "b": pts[1], "speed": list(s.speeds), "repeat": s.repeat}
    elif s.kind == "orbit":
        assert s.centre is not None
        d |= {"centre": list(s.centre), "radius": s.radius, "speed": s.speeds[0],
              "repeat": s.repeat, "segments": s.segments, "clockwise": s.clockwise,
              "start_deg": s.start_deg}
    else:  # station_keep
        if pts:
            d["at"] = pts[0]
        d["radius"] = s.radius
        if s.duration is not None:
            d["duration"] = s.duration
    return d


def to_document(m: Mission) -> dict[str, Any]:
    """The mission as a TOML-shaped plain dict (parses back to an equal Mission)."""
    a = m.agent
    return {
        "mission": {"name": m.name, "description": m.description, "duration": m.duration},
        "datum": {"lat": m.datum[0], "lon": m.datum[1]},
        "area": {"xmin": m.area.xmin, "ymin": m.area.ymin, "xmax": m.area.xmax,
                 "ymax": m.area.ymax},
        "mesh": {"prefix": m.prefix},
        "lost_link": {"after_s": m.lost_link[0], "action": m.lost_link[1]},
        "agents": {
            "step_hz": a.step_hz, "gossip_hz": a.gossip_hz, "subset_size": a.subset_size,
            "sigma_deg": a.sigma_deg, "bearing_hz": a.bearing_hz, "state_hz": a.state_hz,
            "health_hz": a.health_hz, "starved_after_s": a.starved_after_s,
            "filters": [{"name": f.name, "kind": f.kind, "params": dict(f.params)}
                        for f in a.filters],
        },
        "vehicles": {
            v.id: {"role": v.role, "sysid": v.sysid, "start": list(v.start),
                   "heading": v.heading_deg, "plan": [_step(s) for s in v.plan]}
            for v in m.vehicles
        },
        "dropout": [d.to_dict() for d in m.dropouts],
    }

"""Safety bounds of vehicle commands, from the mission (pure; docs/security.md).

A VehicleCommand that passed authentication must also stay inside the mission:

* every speed (``speed``, each of ``speeds``) in (0, max speed]; the max speed is the
  mission's ``[mission] max_speed`` (:mod:`agent.mission`; default
  :data:`DEFAULT_MAX_SPEED`, and no plan of the mission may be faster);
* every point (goto, station_keep, waypoints; local east/north or global lat/lon turned
  local with the mission's datum) inside the **geofence**: the mission's search area
  (``area``) grown by :data:`GEOFENCE_MARGIN_M` on every side;
* ``radius`` and ``accept_radius`` in [:data:`MIN_RADIUS`, :data:`MAX_RADIUS`] m.

``stop``, ``mode`` and ``arm`` carry no position or speed and always pass. Before a
mission is applied there are no bounds: the vehicle (:mod:`agent.node`) refuses every
vehicle command then (no datum to place it, no fence).
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any

#: Metres the geofence extends beyond the mission's area on every side.
GEOFENCE_MARGIN_M = 25.0
#: Max speed (m/s) when the mission does not set ``[mission] max_speed``.
DEFAULT_MAX_SPEED = 3.0
MIN_RADIUS = 0.1
MAX_RADIUS = 100.0


@dataclass(frozen=True)
class Bounds:
    """The geofence (local metres, margin included) and the max speed."""

    xmin: float
    ymin: float
    xmax: float
    ymax: float
    max_speed: float = DEFAULT_MAX_SPEED

    def inside(self, east: float, north: float) -> bool:
        return self.xmin <= east <= self.xmax and self.ymin <= north <= self.ymax


def bounds_for(area: Any, document: Mapping[str, Any] | None = None) -> Bounds:
    """Bounds from an area (``xmin..ymax`` attributes) or a mission document's ``area``."""
    a: Any = area
    doc = document or {}
    if isinstance(doc.get("area"), Mapping):
        d = doc["area"]
        try:
            a = type("A", (), {k: float(d[k]) for k in ("xmin", "ymin", "xmax", "ymax")})
        except (KeyError, TypeError, ValueError):
            a = area
    speed = DEFAULT_MAX_SPEED
    ms = doc.get("mission", {}).get("max_speed") if isinstance(doc.get("mission"), Mapping) \
        else None
    if isinstance(ms, int | float) and not isinstance(ms, bool) and 0 < ms < 50:
        speed = float(ms)
    m = GEOFENCE_MARGIN_M
    return Bounds(a.xmin - m, a.ymin - m, a.xmax + m, a.ymax + m, speed)


def _points(p: Mapping[str, Any], to_local: Any) -> Iterator[tuple[float, float]]:
    if "east" in p and "north" in p:
        yield float(p["east"]), float(p["north"])
    elif "lat" in p and "lon" in p:
        yield tuple(map(float, to_local(float(p["lat"]), float(p["lon"]))))  # type: ignore
    for q in p.get("points", ()) or ():
        if p.get("frame", "local") == "global":
            yield tuple(map(float, to_local(float(q[0]), float(q[1]))))  # type: ignore
        else:
            yield float(q[0]), float(q[1])


def violation(kind: str, params: Mapping[str, Any], b: Bounds, to_local: Any) -> str | None:
    """None if a command of ``kind`` with ``params`` is within ``b``; else what is wrong.

    ``to_local(lat, lon) -> (east, north)`` converts global points (the vehicle's datum).
    """
    if kind in ("stop", "mode", "arm"):
        return None
    speeds = ([params["speed"]] if "speed" in params else []) + list(params.get("speeds", []))
    for s in speeds:
        if not isinstance(s, int | float) or isinstance(s, bool) or not 0 < s <= b.max_speed:
            return f"speed {s!r:.20} outside (0, {b.max_speed:g}] m/s"
    for name in ("radius", "accept_radius"):
        if name in params:
            r = params[name]
            if not isinstance(r, int | float) or isinstance(r, bool) or \
                    not MIN_RADIUS <= r <= MAX_RADIUS:
                return f"{name} {r!r:.20} outside [{MIN_RADIUS:g}, {MAX_RADIUS:g}] m"
    for e, n in _points(params, to_local):
        if not (math.isfinite(e) and math.isfinite(n)) or not b.inside(e, n):
            return (f"point ({e:.1f}, {n:.1f}) outside the geofence "
                    f"[{b.xmin:g}, {b.xmax:g}] x [{b.ymin:g}, {b.ymax:g}] m")
    return None

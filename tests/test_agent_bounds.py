"""Safety bounds of vehicle commands (agent.bounds), pure."""

from __future__ import annotations

from types import SimpleNamespace

from agent.bounds import GEOFENCE_MARGIN_M, bounds_for, violation
from agent.geo import LocalFrame

AREA = SimpleNamespace(xmin=-35.0, ymin=10.0, xmax=85.0, ymax=90.0)
FRAME = LocalFrame(42.2935, -71.7480)


def _v(kind, params, doc=None):
    return violation(kind, params, bounds_for(AREA, doc), FRAME.to_local)


def test_points_inside_the_area_plus_margin_pass_outside_fail():
    m = GEOFENCE_MARGIN_M
    assert _v("goto", {"east": 85.0 + m - 0.1, "north": 50.0}) is None
    assert "geofence" in _v("goto", {"east": 85.0 + m + 0.1, "north": 50.0})
    assert "geofence" in _v("station_keep", {"east": 0.0, "north": 10.0 - m - 1})
    assert "geofence" in _v("waypoints", {"points": [[0.0, 50.0], [0.0, 500.0]]})
    lat, lon = FRAME.to_latlon(10.0, 50.0)
    assert _v("goto", {"lat": lat, "lon": lon}) is None
    assert "geofence" in _v("waypoints", {"points": [[0.0, 0.0]], "frame": "global"})  # null island


def test_speed_and_radii_limits_and_the_mission_max_speed():
    assert _v("goto", {"east": 0.0, "north": 50.0, "speed": 3.0}) is None
    assert "speed" in _v("goto", {"east": 0.0, "north": 50.0, "speed": 3.5})
    assert "speed" in _v("waypoints", {"points": [[0.0, 50.0]], "speeds": [1.0, 0.0]})
    doc = {"mission": {"max_speed": 5.0}, "area": {"xmin": 0, "ymin": 0, "xmax": 10, "ymax": 10}}
    assert _v("goto", {"east": 30.0, "north": 5.0, "speed": 4.5}, doc) is None
    assert "geofence" in _v("goto", {"east": 40.0, "north": 5.0}, doc)  # the mission's area
    assert "accept_radius" in _v("waypoints", {"points": [[0.0, 50.0]], "accept_radius": 0.0})
    assert "radius" in _v("station_keep", {"radius": 1000.0})
    assert _v("stop", {}) is None and _v("arm", {"arm": True}) is None

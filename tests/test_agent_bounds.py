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


def test_the_mission_schema_carries_max_speed_to_the_bounds():
    """``[mission] max_speed`` (agent.mission): default 3 m/s, round trip, plans checked."""
    import pytest

    from agent.mission import MissionError, from_dict, to_document
    from tests.fleetdoc import mission_doc

    doc = mission_doc()
    m = from_dict(doc)
    assert m.max_speed == 3.0  # the default; what the bounds used before the key existed
    doc["mission"]["max_speed"] = 1.5
    m = from_dict(doc)
    assert m.max_speed == 1.5 and from_dict(to_document(m)) == m
    b = bounds_for(m.area, to_document(m))  # what agent.node does on applying a mission
    assert b.max_speed == 1.5
    assert "speed" in violation("goto", {"east": 0.0, "north": 0.0, "speed": 2.0}, b,
                                FRAME.to_local)
    doc["vehicles"]["t"]["plan"] = [{"type": "goto", "at": [0.0, 50.0], "speed": 2.0}]
    with pytest.raises(MissionError, match=r"vehicles\.t\.plan\[0\]\.speed: 2 m/s is above"):
        from_dict(doc)

"""agent/geo.py against known values (WGS-84 constants, textbook degree lengths)."""

import numpy as np
import pytest

from agent import geo


def test_wgs84_ecef_known_points():
    # equator / prime meridian -> (a, 0, 0); pole -> (0, 0, b); 90E -> (0, a, 0)
    np.testing.assert_allclose(geo.geodetic_to_ecef(0.0, 0.0), [6378137.0, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(geo.geodetic_to_ecef(90.0, 0.0), [0, 0, 6356752.314245], atol=1e-5)
    np.testing.assert_allclose(geo.geodetic_to_ecef(0.0, 90.0, 100.0), [0, 6378237.0, 0], atol=1e-6)


def test_ecef_roundtrip_mm():
    lat = np.array([-60.0, -12.3, 0.0, 37.5, 51.0, 80.0])
    lon = np.array([-170.0, 45.0, 0.0, -122.0, 7.0, 179.0])
    h = np.array([0.0, 100.0, -20.0, 2000.0, 5.0, 0.0])
    la, lo, hh = geo.ecef_to_geodetic(geo.geodetic_to_ecef(lat, lon, h))
    # Bowring's one-step formula: sub-millimetre for |h| < 10 km (1e-9 deg ~ 0.1 mm)
    np.testing.assert_allclose(la, lat, atol=1e-9)
    np.testing.assert_allclose(lo, lon, atol=1e-9)
    np.testing.assert_allclose(hh, h, atol=1e-3)


@pytest.mark.parametrize(
    "lat, m_per_deg_lat, m_per_deg_lon",
    # textbook WGS-84 lengths of one degree (e.g. the NGA / Wikipedia "Latitude" table)
    [(0.0, 110574.0, 111320.0), (45.0, 111132.0, 78847.0), (60.0, 111412.0, 55800.0)],
)
def test_local_frame_degree_lengths(lat, m_per_deg_lat, m_per_deg_lon):
    f = geo.LocalFrame(lat, 10.0)
    d = 0.001  # small step: chord = arc to 1e-7 relative
    north = f.to_local(lat + d, 10.0)
    east = f.to_local(lat, 10.0 + d)
    # table values are rounded to ~1 m per degree -> 1e-5 relative; allow 2e-5
    assert north[1] / d == pytest.approx(m_per_deg_lat, rel=2e-5)
    assert abs(north[0]) < 1e-6
    assert east[0] / d == pytest.approx(m_per_deg_lon, rel=2e-5)


def test_local_frame_roundtrip_and_origin():
    f = geo.LocalFrame(47.3769, 8.5417)
    np.testing.assert_allclose(f.to_local(47.3769, 8.5417), [0.0, 0.0], atol=1e-9)
    e = np.array([-5000.0, 0.0, 120.5, 3000.0])
    n = np.array([2500.0, 0.0, -80.25, 4000.0])
    lat, lon = f.to_latlon(e, n)
    np.testing.assert_allclose(f.to_local(lat, lon), np.stack([e, n], -1), atol=1e-4)  # 0.1 mm


def test_local_frame_rejects_bad_datum():
    with pytest.raises(ValueError):
        geo.LocalFrame(float("nan"), 0.0)
    with pytest.raises(ValueError):
        geo.LocalFrame(91.0, 0.0)


def test_angles():
    assert geo.wrap_angle(np.pi) == pytest.approx(np.pi)
    assert geo.wrap_angle(-np.pi) == pytest.approx(np.pi)  # (-pi, pi]
    assert geo.wrap_angle(3 * np.pi / 2) == pytest.approx(-np.pi / 2)
    assert geo.bearing([0, 0], [0, 10]) == pytest.approx(np.pi / 2)  # north = +90 deg math
    assert geo.compass_to_math(0.0) == pytest.approx(np.pi / 2)
    assert geo.compass_to_math(np.pi / 2) == pytest.approx(0.0)  # compass east
    assert geo.math_to_compass(np.pi) == pytest.approx(3 * np.pi / 2)  # west = 270 deg
    # heading north, target 90 deg to starboard (CW) -> east
    assert geo.relative_to_global_bearing(np.pi / 2, 0.0) == pytest.approx(0.0)
    # heading east, target dead ahead -> east
    assert geo.relative_to_global_bearing(0.0, np.pi / 2) == pytest.approx(0.0)
    for rel, hdg in [(0.3, 1.0), (-2.0, 5.5), (3.0, 0.1)]:
        g = geo.relative_to_global_bearing(rel, hdg)
        assert geo.global_to_relative_bearing(g, hdg) == pytest.approx(geo.wrap_angle(rel))


def test_ecef_to_geodetic_at_pole():
    la, _lo, hh = geo.ecef_to_geodetic(geo.geodetic_to_ecef(90.0, 0.0, 50.0))
    assert la == pytest.approx(90.0)
    assert hh == pytest.approx(50.0, abs=1e-3)


def test_coincident_decides_as_numpy_allclose_did():
    # the simulated sensor's "no bearing at zero range": the plain-float test must give
    # the same answer as np.allclose (the readings, and so the replays, stay the same)
    rng = np.random.default_rng(0)
    for _ in range(5000):
        a = rng.normal(size=2) * 10 ** rng.uniform(-9, 3)
        b = a + rng.normal(size=2) * 10 ** rng.uniform(-12, 1) * (rng.random() < 0.7)
        assert geo.coincident(a, b) == np.allclose(a, b)
    assert geo.coincident((1.0, 2.0), np.array([1.0, 2.0]))
    assert not geo.coincident((1.0, 2.0), (1.0, float("nan")))

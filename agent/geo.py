"""Geodesy and angle conventions: the one home for frames in pfleet.

Frames
------
* **Local frame**: east ``x``, north ``y`` in metres on the tangent plane (ENU) of a
  mission datum ``(lat0, lon0)``. Conversion is exact on the WGS-84 ellipsoid
  (geodetic -> ECEF -> ENU and back, Bowring/Heikkinen closed form), heights are 0.
* **Bearing** (what the estimators use): the math angle ``atan2(north, east)`` in
  radians from the observer to the target, counter-clockwise from east, global frame.
* **Heading / compass**: clockwise from true north in radians, as MAVLink ``yaw``
  (ATTITUDE) and ``hdg`` (GLOBAL_POSITION_INT, centidegrees) give it.
* **Relative bearing**: what a DoA array on the hull measures: clockwise from the
  bow, radians (the marine convention). ``global = pi/2 - (heading + relative)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

WGS84_A = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)
WGS84_B = WGS84_A * (1.0 - WGS84_F)
_EP2 = (WGS84_A**2 - WGS84_B**2) / WGS84_B**2


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Wrap angles to (-pi, pi]."""
    w = np.pi - np.mod(np.pi - np.asarray(a, dtype=float), 2.0 * np.pi)
    return float(w) if np.ndim(w) == 0 else w


def bearing(frm: np.ndarray, to: np.ndarray) -> np.ndarray | float:
    """Global math bearing (rad, CCW from east) from ``frm`` to ``to`` (..., 2) arrays."""
    d = np.asarray(to, dtype=float) - np.asarray(frm, dtype=float)
    b = np.arctan2(d[..., 1], d[..., 0])
    return float(b) if np.ndim(b) == 0 else b


def coincident(a, b) -> bool:
    """Whether two positions are the same (bearing undefined): ``np.allclose(a, b)``'s
    test, ``|a - b| <= 1e-8 + 1e-5 |b|`` per coordinate, in plain floats (allclose
    costs ~25 us, this ~1, at every simulated reading)."""
    return all(abs(x - y) <= 1e-8 + 1e-5 * abs(y)
               for x, y in zip(map(float, a), map(float, b), strict=True))


def compass_to_math(heading: float) -> float:
    """Compass heading (rad, CW from north) -> math angle (rad, CCW from east)."""
    return float(wrap_angle(np.pi / 2.0 - heading))


def math_to_compass(angle: float) -> float:
    """Math angle (rad, CCW from east) -> compass heading in [0, 2 pi)."""
    return float(np.mod(np.pi / 2.0 - angle, 2.0 * np.pi))


def relative_to_global_bearing(relative: float, heading: float) -> float:
    """Hull-relative bearing (rad, CW from bow) + compass heading -> global math bearing."""
    return float(wrap_angle(np.pi / 2.0 - (heading + relative)))


def global_to_relative_bearing(global_bearing: float, heading: float) -> float:
    """Global math bearing -> hull-relative bearing (rad, CW from bow), wrapped to (-pi, pi]."""
    return float(wrap_angle(np.pi / 2.0 - global_bearing - heading))


def geodetic_to_ecef(lat_deg, lon_deg, h=0.0) -> np.ndarray:
    """WGS-84 geodetic (deg, deg, m) -> ECEF metres, shape (..., 3)."""
    lat, lon = np.radians(lat_deg), np.radians(lon_deg)
    n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)
    x = (n + h) * np.cos(lat) * np.cos(lon)
    y = (n + h) * np.cos(lat) * np.sin(lon)
    z = (n * (1.0 - WGS84_E2) + h) * np.sin(lat)
    return np.stack(np.broadcast_arrays(x, y, z), axis=-1)


def ecef_to_geodetic(xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ECEF metres (..., 3) -> WGS-84 (lat deg, lon deg, h m), Bowring's closed form."""
    x, y, z = np.moveaxis(np.asarray(xyz, dtype=float), -1, 0)
    p = np.hypot(x, y)
    th = np.arctan2(z * WGS84_A, p * WGS84_B)
    lat = np.arctan2(z + _EP2 * WGS84_B * np.sin(th) ** 3, p - WGS84_E2 * WGS84_A * np.cos(th) ** 3)
    lon = np.arctan2(y, x)
    # h = p cos(lat) + z sin(lat) - a sqrt(1 - e^2 sin^2 lat): no 1/cos(lat), exact at the poles
    h = p * np.cos(lat) + z * np.sin(lat) - WGS84_A * np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)
    return np.degrees(lat), np.degrees(lon), h


@dataclass(frozen=True)
class LocalFrame:
    """East/north metres on the tangent plane at the mission datum."""

    lat0: float
    lon0: float

    def __post_init__(self) -> None:
        if not (np.isfinite(self.lat0) and np.isfinite(self.lon0)):
            raise ValueError(f"datum must be finite, got ({self.lat0}, {self.lon0})")
        if not (-90.0 < self.lat0 < 90.0 and -180.0 <= self.lon0 <= 180.0):
            raise ValueError(f"datum out of range: lat {self.lat0}, lon {self.lon0}")

    def _rotation(self) -> np.ndarray:
        lat, lon = np.radians(self.lat0), np.radians(self.lon0)
        sl, cl, so, co = np.sin(lat), np.cos(lat), np.sin(lon), np.cos(lon)
        return np.array([[-so, co, 0.0], [-sl * co, -sl * so, cl], [cl * co, cl * so, sl]])

    def to_local(self, lat_deg, lon_deg) -> np.ndarray:
        """Latitude/longitude (deg) -> (..., 2) east/north metres."""
        d = geodetic_to_ecef(lat_deg, lon_deg) - geodetic_to_ecef(self.lat0, self.lon0)
        enu = d @ self._rotation().T
        return enu[..., :2]

    def to_latlon(self, east, north) -> tuple[np.ndarray | float, np.ndarray | float]:
        """East/north metres (on the tangent plane, up = 0) -> latitude, longitude (deg).

        The exact inverse of :meth:`to_local` (h = 0): an initial guess from the
        tangent-plane point, then Newton steps, so ``to_local(to_latlon(e, n))``
        returns ``(e, n)`` to well under a millimetre at lake scales (tens of km).
        """
        e, n = np.broadcast_arrays(np.asarray(east, float), np.asarray(north, float))
        enu = np.stack([e, n, np.zeros_like(e)], axis=-1)
        origin = geodetic_to_ecef(self.lat0, self.lon0)
        lat, lon, _h = ecef_to_geodetic(origin + enu @ self._rotation())
        lat, lon = _refine(self, lat, lon, e, n)
        if np.ndim(lat) == 0:
            return float(lat), float(lon)
        return lat, lon


def _refine(frame: LocalFrame, lat, lon, e, n, iterations: int = 3):
    """Newton steps on (lat, lon) so that ``frame.to_local(lat, lon) == (e, n)``."""
    m_per_deg_lat = np.radians(1.0) * WGS84_A * (1 - WGS84_E2) / (
        1 - WGS84_E2 * np.sin(np.radians(frame.lat0)) ** 2
    ) ** 1.5
    for _ in range(iterations):
        local = frame.to_local(lat, lon)
        m_per_deg_lon = np.radians(1.0) * WGS84_A * np.cos(np.radians(lat)) / np.sqrt(
            1 - WGS84_E2 * np.sin(np.radians(lat)) ** 2
        )
        lat = lat + (n - local[..., 1]) / m_per_deg_lat
        lon = lon + (e - local[..., 0]) / m_per_deg_lon
    return lat, lon

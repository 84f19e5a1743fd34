"""Geodetic (WGS84 lat/lon/alt) ↔ the mission's local NED frame.

This is the one place in the project that converts latitude/longitude to metres. The frame
is the exact local tangent plane at a fixed origin (chosen once per mission): points go
geodetic → ECEF (WGS84) → rotation to North-East-Down at the origin, and back with an
iterative ECEF → geodetic inversion (converges to well under a millimetre near the surface).

Conventions:

* ``alt_m`` is treated as a height above the WGS84 ellipsoid. Feeding AMSL altitudes
  (MAVLink ``alt``) for both the origin and the points is fine for guidance: the geoid
  undulation changes by well under a metre over a 10 km area.
* ``down`` is the *geometric* tangent-plane coordinate: a point at the origin's altitude
  ``d`` metres away lies ``≈ d²/(2R)`` below the plane (0.08 m at 1 km, 7.8 m at 10 km).
  Command altitude from altitudes, not from ``down``; the horizontal (north, east) pair is
  what the guidance paths use, and its distortion is ``≈ d³/(6R²)`` (mm at 10 km).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

WGS84_A_M = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)


def geodetic_to_ecef(lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float, float]:
    """WGS84 geodetic → Earth-centred Earth-fixed (m)."""
    lat = math.radians(lat_deg)
    lon = math.radians(lon_deg)
    sl, cl = math.sin(lat), math.cos(lat)
    n = WGS84_A_M / math.sqrt(1.0 - WGS84_E2 * sl * sl)
    return ((n + alt_m) * cl * math.cos(lon), (n + alt_m) * cl * math.sin(lon),
            (n * (1.0 - WGS84_E2) + alt_m) * sl)


def ecef_to_geodetic(x_m: float, y_m: float, z_m: float) -> tuple[float, float, float]:
    """ECEF → WGS84 geodetic (deg, deg, m), fixed-point iteration on the latitude."""
    lon = math.atan2(y_m, x_m)
    p = math.hypot(x_m, y_m)
    lat = math.atan2(z_m, p * (1.0 - WGS84_E2))
    h = 0.0
    for _ in range(20):
        sl = math.sin(lat)
        n = WGS84_A_M / math.sqrt(1.0 - WGS84_E2 * sl * sl)
        # height from whichever of cos/sin of the latitude is better conditioned
        h = (p / math.cos(lat) - n if abs(lat) < math.pi / 4.0
             else z_m / sl - n * (1.0 - WGS84_E2))
        new = math.atan2(z_m, p * (1.0 - WGS84_E2 * n / (n + h)))
        if abs(new - lat) < 1e-15:
            lat = new
            break
        lat = new
    return math.degrees(lat), math.degrees(lon), h


@dataclass(frozen=True, slots=True)
class LocalFrame:
    """Local tangent-plane NED frame with its origin at a fixed geodetic point."""

    origin_lat_deg: float
    origin_lon_deg: float
    origin_alt_m: float = 0.0
    _ecef0: tuple[float, float, float] = field(init=False, repr=False, compare=False)
    _rot: tuple[tuple[float, float, float], ...] = field(init=False, repr=False,
                                                          compare=False)

    def __post_init__(self) -> None:
        if not -90.0 <= self.origin_lat_deg <= 90.0:
            raise ValueError(f"origin_lat_deg out of range: {self.origin_lat_deg}")
        if not -180.0 <= self.origin_lon_deg <= 180.0:
            raise ValueError(f"origin_lon_deg out of range: {self.origin_lon_deg}")
        lat = math.radians(self.origin_lat_deg)
        lon = math.radians(self.origin_lon_deg)
        sl, cl = math.sin(lat), math.cos(lat)
        so, co = math.sin(lon), math.cos(lon)
        # rows: unit vectors north, east, down expressed in ECEF
        rot = ((-sl * co, -sl * so, cl), (-so, co, 0.0), (-cl * co, -cl * so, -sl))
        object.__setattr__(self, "_ecef0",
                           geodetic_to_ecef(self.origin_lat_deg, self.origin_lon_deg,
                                            self.origin_alt_m))
        object.__setattr__(self, "_rot", rot)

    def to_ned(self, lat_deg: float, lon_deg: float, alt_m: float) -> np.ndarray:
        """Geodetic point → [north_m, east_m, down_m] relative to the origin."""
        x, y, z = geodetic_to_ecef(lat_deg, lon_deg, alt_m)
        dx, dy, dz = x - self._ecef0[0], y - self._ecef0[1], z - self._ecef0[2]
        r = self._rot
        return np.array([r[0][0] * dx + r[0][1] * dy + r[0][2] * dz,
                         r[1][0] * dx + r[1][1] * dy + r[1][2] * dz,
                         r[2][0] * dx + r[2][1] * dy + r[2][2] * dz])

    def to_geodetic(self, ned: np.ndarray) -> tuple[float, float, float]:
        """[north_m, east_m, down_m] → (lat_deg, lon_deg, alt_m)."""
        n, e, d = float(ned[0]), float(ned[1]), float(ned[2])
        r = self._rot
        x = self._ecef0[0] + r[0][0] * n + r[1][0] * e + r[2][0] * d
        y = self._ecef0[1] + r[0][1] * n + r[1][1] * e + r[2][1] * d
        z = self._ecef0[2] + r[0][2] * n + r[1][2] * e + r[2][2] * d
        return ecef_to_geodetic(x, y, z)

"""The vehicle as the latest telemetry shows it: the engine's intake, in its local frame (pure).

:class:`VehicleView` keeps the last position and velocity (north-east, in the mission's
:class:`~emplan_mav.core.guidance.frames.LocalFrame`), the height above home, the attitude,
the air data and the wind, each updated from its decoded record. A record's non-finite
airspeed or climb rate keeps the previous value (the decoder has already turned sentinels
into ``None`` or NaN, :mod:`emplan_mav.core.records`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from emplan_mav.core.guidance.frames import LocalFrame
from emplan_mav.core.records import AirDataRecord, AttitudeRecord, NavRecord, WindRecord


@dataclass(slots=True)
class VehicleView:
    """What the engine knows of the vehicle's state now; see the module docstring."""

    #: north-east position (m) in the local frame; None before the first position
    pos_ne_m: np.ndarray | None = None
    #: north-east ground velocity (m/s)
    vel_ne_mps: np.ndarray = field(default_factory=lambda: np.zeros(2))
    #: height above home (m); None before the first position
    alt_rel_m: float | None = None
    pitch_rad: float = 0.0
    yaw_rad: float | None = None
    #: the last positive, finite airspeed (None before one)
    airspeed_mps: float | None = None
    climb_mps: float = 0.0
    #: velocity of the air mass, north-east (m/s), where it blows to
    wind_ne_mps: np.ndarray = field(default_factory=lambda: np.zeros(2))

    def position_ne_m(self) -> tuple[float, float]:
        """The north-east position, (0, 0) (the origin) before the first."""
        n = self.pos_ne_m
        return (0.0, 0.0) if n is None else (float(n[0]), float(n[1]))

    def see_nav(self, rec: NavRecord, frame: LocalFrame) -> None:
        ned = frame.to_ned(rec.lat_deg, rec.lon_deg, rec.alt_amsl_m)
        self.pos_ne_m = np.array([ned[0], ned[1]])
        self.vel_ne_mps = np.array([rec.vn_mps, rec.ve_mps])
        self.alt_rel_m = rec.relative_alt_m

    def see_attitude(self, rec: AttitudeRecord) -> None:
        self.pitch_rad, self.yaw_rad = rec.pitch_rad, rec.yaw_rad

    def see_air(self, rec: AirDataRecord) -> None:
        if math.isfinite(rec.airspeed_mps) and rec.airspeed_mps > 0:
            self.airspeed_mps = rec.airspeed_mps
        if math.isfinite(rec.climb_mps):
            self.climb_mps = rec.climb_mps

    def see_wind(self, rec: WindRecord) -> None:
        self.wind_ne_mps = np.array([rec.wind_n_mps, rec.wind_e_mps])

"""Telemetry records: what the shell decodes from MAVLink and hands to the core.

Every record is a frozen dataclass with units in the field names. A field that the
vehicle reported as unknown (a MAVLink sentinel such as -1 or UINT16_MAX) or that is not
finite is ``None``: the core never sees a sentinel, a NaN or a pymavlink object.

``t_s`` is always the vehicle clock (MAVLink ``time_boot_ms`` / 1000), never wall time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class BatteryRecord:
    """BATTERY_STATUS (or SYS_STATUS as a fallback), in SI units."""

    t_s: float
    voltage_v: float | None
    current_a: float | None
    current_consumed_mah: float | None = None
    energy_consumed_j: float | None = None
    remaining_frac: float | None = None
    battery_id: int = 0
    source: str = "BATTERY_STATUS"

    @property
    def power_w(self) -> float | None:
        """Electrical power V·I, or None when either factor is unknown."""
        if self.voltage_v is None or self.current_a is None:
            return None
        return self.voltage_v * self.current_a


@dataclass(frozen=True, slots=True)
class SmartBatteryRecord:
    """SMART_BATTERY_INFO: what a smart battery's fuel gauge says of the pack itself.

    ``capacity_full_mah`` is the full-charge capacity the gauge has learnt (the pack as it
    is now, worn), ``capacity_design_mah`` the manufacturer's; every field the gauge does
    not provide (-1, UINT16_MAX, 0, an empty string) is None.
    """

    t_s: float
    battery_id: int
    capacity_full_mah: float | None
    capacity_design_mah: float | None = None
    cycle_count: int | None = None
    cells_in_series: int | None = None
    serial_number: str | None = None


@dataclass(frozen=True, slots=True)
class ParamValue:
    """PARAM_VALUE: one parameter of a component (the autopilot's, or a payload node's QoS).

    ``value`` is the number (ArduPilot sends ``cast_to_float`` of the parameter, not its
    bytes); ``param_type`` the MAV_PARAM_TYPE; ``index`` None for the answer to a read by
    name (ArduPilot's -1, 65535 on the wire)."""

    t_s: float
    name: str
    value: float
    system_id: int
    component_id: int
    param_type: int = 9  # MAV_PARAM_TYPE_REAL32
    index: int | None = None
    count: int = 0


@dataclass(frozen=True, slots=True)
class NavRecord:
    """GLOBAL_POSITION_INT: position and ground velocity (NED)."""

    t_s: float
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    relative_alt_m: float
    vn_mps: float
    ve_mps: float
    vd_mps: float
    heading_rad: float | None = None


@dataclass(frozen=True, slots=True)
class LocalPositionRecord:
    """LOCAL_POSITION_NED (metres from the vehicle's EKF origin)."""

    t_s: float
    north_m: float
    east_m: float
    down_m: float
    vn_mps: float
    ve_mps: float
    vd_mps: float


@dataclass(frozen=True, slots=True)
class AttitudeRecord:
    """ATTITUDE."""

    t_s: float
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    rollspeed_radps: float = 0.0
    pitchspeed_radps: float = 0.0
    yawspeed_radps: float = 0.0


@dataclass(frozen=True, slots=True)
class AirDataRecord:
    """VFR_HUD."""

    t_s: float
    airspeed_mps: float
    groundspeed_mps: float
    alt_m: float
    climb_mps: float
    throttle_pct: float | None = None


@dataclass(frozen=True, slots=True)
class WindRecord:
    """WIND (ArduPilot): ``direction_from_rad`` is where the wind comes FROM.

    ``wind_n_mps``/``wind_e_mps`` are the velocity of the air mass (where it blows TO).
    """

    t_s: float
    direction_from_rad: float
    speed_mps: float
    speed_z_mps: float = 0.0

    @property
    def wind_n_mps(self) -> float:
        return -self.speed_mps * math.cos(self.direction_from_rad)

    @property
    def wind_e_mps(self) -> float:
        return -self.speed_mps * math.sin(self.direction_from_rad)


@dataclass(frozen=True, slots=True)
class HeartbeatRecord:
    """HEARTBEAT from the vehicle's autopilot component."""

    t_s: float
    system_id: int
    component_id: int
    mav_type: int
    autopilot: int
    base_mode: int
    custom_mode: int
    system_status: int

    @property
    def armed(self) -> bool:
        return bool(self.base_mode & 128)  # MAV_MODE_FLAG_SAFETY_ARMED

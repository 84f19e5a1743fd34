"""Scenario files for the bridge: YAML, strictly validated (unknown keys are errors).

A scenario fixes everything the world does that the mission does not: wind, battery size and
health, payload power noise, sensor noise, the seed, the start point and the initial mode.
See ``scenarios/default.yaml`` for every key with its default. The optional ``faults:``
section (packet loss, delay, duplication, corruption, link cuts, battery-sensor faults,
reboots, floods) is described in :mod:`emplan_sim.faults`; it is validated as strictly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any

import yaml

from emplan_sim.autopilot import PlaneMode
from emplan_sim.battery import BatteryParams
from emplan_sim.faults import FaultError, FaultPlan, parse_faults
from emplan_sim.wind import WindParams

SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"


class ScenarioError(ValueError):
    """The scenario file is wrong (the message names the key)."""


@dataclass(frozen=True, slots=True)
class StartParams:
    lat_deg: float = 55.4700
    lon_deg: float = 10.3300
    ground_amsl_m: float = 20.0
    alt_agl_m: float = 100.0
    heading_deg: float = 0.0
    airspeed_mps: float = 16.0


@dataclass(frozen=True, slots=True)
class QosSpec:
    name: str = "qos"
    default: float = 0.0
    minimum: float = 0.0
    maximum: float = 1.0
    power_w_per_unit: float = 0.0


@dataclass(frozen=True, slots=True)
class PayloadParams:
    component_id: int = 100
    idle_power_w: float = 5.0
    power_noise_std_w: float = 0.0
    power_noise_tc_s: float = 5.0
    qos: tuple[QosSpec, ...] = ()


@dataclass(frozen=True, slots=True)
class SensorParams:
    battery_voltage_noise_v: float = 0.0
    battery_current_noise_a: float = 0.0
    #: the current sensor reads (1 + this) times the true current (a scale error: a shunt
    #: or hall sensor's calibration, BATT_AMP_PERVLT off by a few percent)
    battery_current_scale_error: float = 0.0


@dataclass(frozen=True, slots=True)
class VehicleParams:
    avionics_power_w: float = 2.5
    esc_efficiency: float = 0.95
    loiter_radius_m: float = 60.0
    airspeed_cruise_mps: float = 16.0
    airspeed_min_mps: float = 12.0
    airspeed_max_mps: float = 25.0
    #: ArduPlane's parameters of the same names and defaults: the bank every roll demand is
    #: clamped to (degrees), and the load-factor roll limit near AIRSPEED_MIN (1 on, 0 off;
    #: AIRSPEED_MIN is ``airspeed_min_mps``). docs/ardupilot.md row: the forced roll's limits
    ROLL_LIMIT_DEG: float = 45.0
    STALL_PREVENTION: int = 1
    #: ArduPlane-like battery failsafe: below BATT_LOW_VOLT for BATT_LOW_TIMER
    #: (``battery_low_timer_s``) the action BATT_FS_LOW_ACT (1 RTL, as the SITL always did; 0
    #: none; ArduPlane's own default is 0). BATT_LOW_VOLT is pack volts; None (the default):
    #: ``battery_low_cell_v`` a cell. 0 disables it
    battery_low_cell_v: float = 3.4
    battery_low_timer_s: float = 10.0
    BATT_LOW_VOLT: float | None = None
    BATT_FS_LOW_ACT: int = 1
    #: served to the companion (sim/params.py) with ArduPlane's defaults; the SITL does not
    #: act on them (docs/ardupilot.md row: parameters served by the SITL)
    BATT_LOW_MAH: float = 0.0
    BATT_CRT_VOLT: float = 0.0
    BATT_FS_CRT_ACT: int = 0
    FS_LONG_ACTN: int = 0
    FS_GCS_ENABL: int = 0


@dataclass(frozen=True, slots=True)
class Scenario:
    name: str = "default"
    seed: int = 1
    initial_mode: str = "LOITER"
    #: the autopilot holds a mission with a DO_LAND_START item: MAV_CMD_DO_LAND_START is
    #: ACCEPTED (AUTO), else FAILED (docs/ardupilot.md row: DO_LAND_START)
    autopilot_mission_land_start: bool = False
    #: the autopilot's firmware answers MAV_CMD_REQUEST_MESSAGE for SMART_BATTERY_INFO with
    #: a smart pack's gauge (ArduPilot pull request 16167, not merged); False: as mainline,
    #: which has no ap_message for it and answers FAILED (docs/ardupilot.md row:
    #: SMART_BATTERY_INFO on request)
    autopilot_smart_battery_info: bool = False
    #: the autopilot's MAVLink channel the companion's link is on: 0 is SERIAL0 (USB on a
    #: flight controller, tcp:5760 on ArduPilot's SITL), where a signing key does not stop
    #: unsigned frames; 1 and up a telemetry port (docs/ardupilot.md row: signing)
    autopilot_link_channel: int = 1
    start_unix_s: float = 1_780_000_000.0
    start: StartParams = field(default_factory=StartParams)
    wind: WindParams = field(default_factory=WindParams)
    battery: BatteryParams = field(default_factory=BatteryParams)
    battery_soc0: float = 1.0
    payload: PayloadParams = field(default_factory=PayloadParams)
    sensors: SensorParams = field(default_factory=SensorParams)
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    faults: FaultPlan = field(default_factory=FaultPlan)

    @property
    def mode(self) -> PlaneMode:
        return PlaneMode[self.initial_mode]


_NESTED: dict[str, type] = {"start": StartParams, "wind": WindParams, "battery": BatteryParams,
                            "payload": PayloadParams, "sensors": SensorParams,
                            "vehicle": VehicleParams}


def _build(cls: type, raw: Any, where: str) -> Any:
    if not isinstance(raw, dict):
        raise ScenarioError(f"{where}: expected a mapping")
    assert is_dataclass(cls)
    known = {f.name: f for f in fields(cls)}
    kw: dict[str, Any] = {}
    for key, value in raw.items():
        if key not in known:
            raise ScenarioError(f"{where}.{key}: unknown key (known: {', '.join(sorted(known))})")
        path = f"{where}.{key}"
        default = getattr(cls(), key)
        if cls is Scenario and key == "faults":
            try:
                kw[key] = parse_faults(value, path)
            except FaultError as exc:
                raise ScenarioError(str(exc)) from None
        elif cls is Scenario and key in _NESTED:
            kw[key] = _build(_NESTED[key], value, path)
        elif cls is PayloadParams and key == "qos":
            if not isinstance(value, list):
                raise ScenarioError(f"{path}: expected a list")
            kw[key] = tuple(_build(QosSpec, v, f"{path}[{i}]") for i, v in enumerate(value))
        elif isinstance(default, tuple):
            if not isinstance(value, list) or not all(
                    isinstance(v, int | float) and not isinstance(v, bool) for v in value):
                raise ScenarioError(f"{path}: expected a list of numbers")
            kw[key] = tuple(float(v) for v in value)
        elif isinstance(default, (bool, str)):
            if type(value) is not type(default):
                raise ScenarioError(f"{path}: expected {type(default).__name__}")
            kw[key] = value
        elif isinstance(default, int):
            if isinstance(value, bool) or not isinstance(value, int):
                raise ScenarioError(f"{path}: expected an integer")
            kw[key] = value
        elif default is None:  # an optional number
            if value is not None and (isinstance(value, bool) or not isinstance(
                    value, int | float) or not math.isfinite(float(value))):
                raise ScenarioError(f"{path}: expected a finite number or null")
            kw[key] = None if value is None else float(value)
        elif isinstance(default, float):
            if isinstance(value, bool) or not isinstance(value, int | float) \
                    or not math.isfinite(float(value)):
                raise ScenarioError(f"{path}: expected a finite number")
            kw[key] = float(value)
        else:  # pragma: no cover - all field types are handled above
            raise ScenarioError(f"{path}: unsupported")
    return cls(**kw)


def _check(s: Scenario) -> None:
    if s.initial_mode not in PlaneMode.__members__:
        raise ScenarioError(f"initial_mode: one of {', '.join(PlaneMode.__members__)}")
    b = s.battery
    if b.cells < 1 or b.capacity_ah <= 0 or not 0 < b.capacity_factor <= 1.5:
        raise ScenarioError("battery: cells >= 1, capacity_ah > 0, 0 < capacity_factor <= 1.5")
    if not -0.5 < b.gauge_capacity_error < 0.5:
        raise ScenarioError("battery: -0.5 < gauge_capacity_error < 0.5")
    if min(b.r0_ohm, b.r1_ohm, b.r2_ohm) < 0 or b.r0_ohm == 0 or min(b.tau1_s, b.tau2_s) <= 0:
        raise ScenarioError("battery: r0_ohm > 0, r1/r2 >= 0, tau1_s/tau2_s > 0")
    if len(b.ocv_soc) != len(b.ocv_cell_v) or len(b.ocv_soc) < 2 or any(
            a >= c for a, c in zip(b.ocv_soc, b.ocv_soc[1:], strict=False)):
        raise ScenarioError("battery: ocv_soc increasing, same length as ocv_cell_v")
    if not 0 < s.battery_soc0 <= 1:
        raise ScenarioError("battery_soc0: in (0, 1]")
    if not -0.2 < s.sensors.battery_current_scale_error < 0.2:
        raise ScenarioError("sensors.battery_current_scale_error: in (-0.2, 0.2)")
    if s.wind.turbulence not in ("none", "milspec", "tustin"):
        raise ScenarioError("wind.turbulence: none, milspec or tustin")
    if s.wind.speed_mps < 0 or s.wind.gust_peak_mps < 0 or s.wind.gust_duration_s <= 0:
        raise ScenarioError("wind: speeds >= 0, gust_duration_s > 0")
    if not 1 <= s.payload.component_id <= 255:
        raise ScenarioError("payload.component_id: 1..255")
    if not -90 <= s.start.lat_deg <= 90 or not -180 <= s.start.lon_deg <= 180:
        raise ScenarioError("start: latitude/longitude out of range")
    if s.start.alt_agl_m < 10 or not 10 <= s.start.airspeed_mps <= 30:
        raise ScenarioError("start: alt_agl_m >= 10, airspeed_mps in [10, 30]")
    if not 0 <= s.autopilot_link_channel <= 15:  # MAVLINK_COMM_NUM_BUFFERS at most 16
        raise ScenarioError("autopilot_link_channel: 0..15")
    if not 0 < s.vehicle.esc_efficiency <= 1:
        raise ScenarioError("vehicle.esc_efficiency: in (0, 1]")
    if not 0 < s.vehicle.ROLL_LIMIT_DEG <= 90 or s.vehicle.STALL_PREVENTION not in (0, 1):
        raise ScenarioError("vehicle: ROLL_LIMIT_DEG in (0, 90], STALL_PREVENTION 0 or 1")
    v = s.vehicle
    if min(v.BATT_LOW_MAH, v.BATT_CRT_VOLT, v.BATT_FS_LOW_ACT, v.BATT_FS_CRT_ACT,
           v.FS_LONG_ACTN, v.FS_GCS_ENABL) < 0 or (v.BATT_LOW_VOLT or 0.0) < 0:
        raise ScenarioError("vehicle: BATT_* and FS_* parameters >= 0")
    for i, r in enumerate(s.faults.reboots):
        if r.mode is not None and r.mode not in PlaneMode.__members__:
            raise ScenarioError(f"faults.reboots[{i}].mode: one of "
                                f"{', '.join(PlaneMode.__members__)}")


def from_dict(raw: Any, name: str = "scenario") -> Scenario:
    s: Scenario = _build(Scenario, raw if raw is not None else {}, name)
    _check(s)
    return s


def load_scenario(path: str | Path) -> Scenario:
    p = Path(path)
    if not p.is_file() and not p.suffix and (SCENARIO_DIR / f"{p}.yaml").is_file():
        p = SCENARIO_DIR / f"{p}.yaml"
    try:
        with p.open(encoding="utf-8") as f:
            raw = yaml.safe_load(f)
    except OSError as exc:
        raise ScenarioError(f"{p}: {exc.strerror}") from exc
    except yaml.YAMLError as exc:
        raise ScenarioError(f"{p}: {exc}") from exc
    if isinstance(raw, dict) and "name" not in raw:
        raw = {"name": p.stem, **raw}
    try:
        return from_dict(raw, "scenario")
    except ScenarioError as exc:
        raise ScenarioError(f"{p}: {exc}") from exc

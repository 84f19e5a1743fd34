"""The autopilot's parameters as the SITL serves them (PARAM_REQUEST_READ by name or by
index, PARAM_REQUEST_LIST → PARAM_VALUE from the autopilot component).

ArduPlane's names, MAVLink types and defaults for the parameters the companion's handshake
reads (docs/ardupilot.md, "Parameter handshake"); their values come from the scenario's
``vehicle`` section, whose upper-case keys are the parameters of the same names
(ROLL_LIMIT_DEG, STALL_PREVENTION, BATT_LOW_VOLT, …) and whose lower-case airspeeds and
battery figures give AIRSPEED_MIN/MAX/CRUISE, BATT_CAPACITY and BATT_LOW_TIMER. The SITL
serves only these: ``param_count`` is their number (a real ArduPlane has about a thousand),
and a name not among them gets no answer, as ArduPilot's ``param_io_timer`` sends none for
a name ``AP_Param::find`` does not know.
"""

from __future__ import annotations

from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mav

from emplan_sim.scenario import Scenario

INT8 = mav.MAV_PARAM_TYPE_INT8
INT32 = mav.MAV_PARAM_TYPE_INT32
REAL32 = mav.MAV_PARAM_TYPE_REAL32


@dataclass(frozen=True, slots=True)
class ServedParam:
    name: str
    value: float
    param_type: int


def battery_low_volt(sc: Scenario) -> float:
    """BATT_LOW_VOLT (pack volts): the scenario's, else ``battery_low_cell_v`` a cell."""
    v = sc.vehicle
    return v.BATT_LOW_VOLT if v.BATT_LOW_VOLT is not None else (
        v.battery_low_cell_v * sc.battery.cells)


def autopilot_params(sc: Scenario) -> tuple[ServedParam, ...]:
    """The parameters served, in the order of their index."""
    v = sc.vehicle
    b = sc.battery
    return (
        ServedParam("ROLL_LIMIT_DEG", v.ROLL_LIMIT_DEG, REAL32),
        ServedParam("STALL_PREVENTION", float(v.STALL_PREVENTION), INT8),
        ServedParam("AIRSPEED_CRUISE", v.airspeed_cruise_mps, REAL32),
        ServedParam("AIRSPEED_MIN", v.airspeed_min_mps, REAL32),
        ServedParam("AIRSPEED_MAX", v.airspeed_max_mps, REAL32),
        ServedParam("GUIDED_TIMEOUT", 3.0, REAL32),
        ServedParam("FS_LONG_ACTN", float(v.FS_LONG_ACTN), INT8),
        ServedParam("FS_GCS_ENABL", float(v.FS_GCS_ENABL), INT8),
        ServedParam("BATT_CAPACITY", float(round(b.capacity_ah * 1000.0)), INT32),
        ServedParam("BATT_LOW_TIMER", float(round(v.battery_low_timer_s)), INT8),
        ServedParam("BATT_LOW_VOLT", battery_low_volt(sc), REAL32),
        ServedParam("BATT_LOW_MAH", v.BATT_LOW_MAH, REAL32),
        ServedParam("BATT_CRT_VOLT", v.BATT_CRT_VOLT, REAL32),
        ServedParam("BATT_FS_LOW_ACT", float(v.BATT_FS_LOW_ACT), INT8),
        ServedParam("BATT_FS_CRT_ACT", float(v.BATT_FS_CRT_ACT), INT8),
    )

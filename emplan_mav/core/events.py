"""What the mission engine emits: events (frozen dataclasses, one per thing that happened),
the guidance command, the loiter point, and the engine's status.

Values only; :class:`~emplan_mav.core.engine.MissionEngine` makes them and the shell
reacts to them (the daemon's dispatch table by event type).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True, slots=True)
class MissionStarted:
    t_s: float
    mission: str


@dataclass(frozen=True, slots=True)
class StageChanged:
    t_s: float
    previous: str
    current: str


@dataclass(frozen=True, slots=True)
class MissionComplete:
    t_s: float
    mission: str


@dataclass(frozen=True, slots=True)
class PlanInfeasible:
    t_s: float
    shortfall_j: float


@dataclass(frozen=True, slots=True)
class PlanFallback:
    """A late or failed solve: the previous plan was shifted (or the minimum plan used)."""

    t_s: float
    consecutive_failures: int
    reason: str


@dataclass(frozen=True, slots=True)
class MissionSwapped:
    t_s: float
    previous: str
    current: str


@dataclass(frozen=True, slots=True)
class StageCut:
    """The current stage was ended early: by the plan (``planned``: the energy is worth
    more as QoS than as more of the stage), or by the reserve guard (flying on would eat
    into the reserve; ``shortfall_j`` by how much)."""

    t_s: float
    stage: str
    shortfall_j: float
    planned: bool = False


@dataclass(frozen=True, slots=True)
class BatteryMonitorStuck:
    """The battery monitor repeats one reading (stuck: its samples are now dropped), or,
    with ``stuck=False``, it reads again."""

    t_s: float
    stuck: bool
    dropped: int


@dataclass(frozen=True, slots=True)
class PackReported:
    """A smart battery reported its full-charge capacity: fused into the battery filter
    (``used``), or not, and ``reason`` says why not. Emitted when the outcome changes, not
    for every repeat of the same report."""

    t_s: float
    capacity_full_mah: float | None
    capacity_factor: float | None  # over the mission's label
    used: bool
    reason: str


Event = (MissionStarted | StageChanged | MissionComplete | PlanInfeasible | PlanFallback
         | StageCut | MissionSwapped | BatteryMonitorStuck | PackReported)


# ----------------------------------------------------------------------------------------
# decisions
# ----------------------------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class GuidanceCommand:
    """What the autopilot should fly now (``t_s`` is the vehicle time it refers to)."""

    t_s: float
    roll_rad: float
    course_rad: float
    altitude_m: float  # above the mission origin (relative altitude, as GUIDED uses)
    airspeed_mps: float
    stage: str
    status: str  # guidance status (ok, saturated, wind_too_strong, ...)
    crosstrack_m: float
    #: the lateral acceleration of the mission's bank limit, g·tan(φ_max): course mode sends
    #: it as GUIDED_CHANGE_HEADING's param3, which ArduPlane turns back into its bank limit
    #: atan(param3/g) (docs/ardupilot.md row: GUIDED_CHANGE_HEADING param3)
    lateral_accel_limit_mps2: float
    #: the rate of an airspeed change (GUIDED_CHANGE_SPEED's param3, m/s²; 0: a step, as
    #: fast as ArduPlane allows; docs/ardupilot.md row: GUIDED_CHANGE_SPEED)
    airspeed_accel_mps2: float = 0.0


@dataclass(frozen=True, slots=True)
class GuidedPoint:
    """Where the autopilot's own fallback should loiter (DO_REPOSITION)."""

    lat_deg: float
    lon_deg: float
    altitude_m: float  # relative to the mission origin
    radius_m: float
    clockwise: bool


@dataclass(frozen=True, slots=True)
class EngineStatus:
    t_s: float
    mission: str
    active: bool
    complete: bool
    stage: str
    stage_index: int
    usable_energy_j: float
    usable_std_j: float
    predicted_to_end_j: float
    margin_j: float
    flight_power_w: float
    period_s: float
    plan_status: str
    qos: dict[str, float]
    tee: dict[str, float]
    stages_cut: int = 0  # stages ended early to keep the reserve
    battery_stuck_events: int = 0  # times the battery monitor froze
    battery_dropped: int = 0  # its repeated samples dropped
    battery_current_gated: int = 0  # current / voltage spikes held out
    battery_voltage_gated: int = 0
    battery_records_empty: int = 0  # samples with every field unknown
    capacity_factor: float = 1.0  # pack capacity / declared, as learnt in flight
    capacity_factor_std: float = 0.0
    battery_consumed_j: float = 0.0  # energy drawn from the pack, as counted
    flight_slow_std_w: float = 0.0  # the estimator's slow component, as matched
    #: the usable energy if the pack is at the mission's capacity floor, and its std
    #: (None: no floor, or the learnt capacity is below it)
    usable_floor_j: float | None = None
    usable_floor_std_j: float | None = None
    #: the learnt power–airspeed curve (``MissionEngine.airspeed_curve``), None without an
    #: identification manoeuvre in the mission
    airspeed_curve: dict[str, Any] | None = None

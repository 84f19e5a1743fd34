"""The mission as frozen, typed values (what the YAML loader returns).

Nothing outside ``emplan_mav.core.mission.parse`` reads raw YAML: every other module takes
these values. Units are in the field names. Parameter references use dotted names:
``<node>.<qos>`` for payload QoS (e.g. ``detector.fps``) and ``<path>.<param>`` for tunable
TEE parameters (e.g. ``survey.a_m``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum

import numpy as np


@dataclass(frozen=True, slots=True)
class GeoPoint:
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float = 0.0


@dataclass(frozen=True, slots=True)
class LocalPoint:
    """A horizontal point in the mission's local NED frame (metres from the origin)."""

    north_m: float
    east_m: float


@dataclass(frozen=True, slots=True)
class GuidanceGainsSpec:
    k_e: float
    k_d: float


@dataclass(frozen=True, slots=True)
class AirspeedTunableSpec:
    """Airspeed as a tunable (of the vehicle, or of one stage): bounds within the vehicle's
    ``airspeed_min_mps``..``airspeed_max_mps``, the rate limit of a change (sent as
    GUIDED_CHANGE_SPEED's param3), and an optional value weight for missions whose value
    grows with speed. The planner chooses airspeed within it once the power–airspeed curve
    is learnt (docs/algorithm.md §3 "Airspeed as a decision"); until then, and without a
    manoeuvre to learn it, the engine flies the cruise ``airspeed_mps``."""

    min_mps: float
    max_mps: float
    max_rate_mps_per_s: float
    #: weight of airspeed in the objective (per m/s); None: airspeed is free (spent on energy)
    value_weight: float | None = None


@dataclass(frozen=True, slots=True)
class AirspeedIdentSpec:
    """The airspeed identification manoeuvre a stage permits: at the stage's start the
    engine flies each of ``speeds_mps`` for ``dwell_s`` (the first ``settle_s`` after each
    change are not used by the curve's fit), then goes back to cruise."""

    speeds_mps: tuple[float, ...]
    dwell_s: float
    settle_s: float = 15.0

    @property
    def duration_s(self) -> float:
        return self.dwell_s * len(self.speeds_mps)


@dataclass(frozen=True, slots=True)
class VehicleSpec:
    airspeed_mps: float
    bank_limit_deg: float
    altitude_min_m: float
    altitude_max_m: float
    guidance: GuidanceGainsSpec
    mass_kg: float | None = None
    airspeed_min_mps: float | None = None
    airspeed_max_mps: float | None = None
    #: where the vehicle is based (optional): ``check`` warns when the mission's origin is
    #: implausibly far from it (a latitude/longitude swap, another site's mission)
    home: GeoPoint | None = None
    #: airspeed as a tunable for every stage (a stage's own ``airspeed`` replaces it)
    airspeed: AirspeedTunableSpec | None = None

    @property
    def bank_limit_rad(self) -> float:
        return math.radians(self.bank_limit_deg)


@dataclass(frozen=True, slots=True)
class RcPair:
    r_ohm: float
    c_f: float


@dataclass(frozen=True, slots=True)
class EquivalentCircuit:
    r_internal_ohm: float
    rc_pairs: tuple[RcPair, ...] = ()
    #: open-circuit voltage per cell vs state of charge, ascending in SoC; empty = default LiPo
    ocv_soc: tuple[float, ...] = ()
    ocv_cell_v: tuple[float, ...] = ()


#: the accepted range of ``battery.capacity_std_fraction`` (the label's 1-sigma doubt) and
#: of ``battery.smart_battery.capacity_std_fraction`` (a fuel gauge's)
CAPACITY_STD_FRACTION_RANGE = (0.0, 0.5)
SMART_CAPACITY_STD_FRACTION_RANGE = (0.001, 0.2)


@dataclass(frozen=True, slots=True)
class BatterySpec:
    capacity_wh: float
    cell_count: int
    cutoff_v: float
    reserve_wh: float
    nominal_voltage_v: float
    capacity_mah: float
    circuit: EquivalentCircuit | None = None
    #: how well the pack's capacity is known (1 sigma, fraction of capacity)
    capacity_std_fraction: float = 0.05
    #: the least capacity any pack flown can have, as a fraction of the label (the fleet's
    #: rule: packs are measured on the charger and retired below it); None: no such rule
    capacity_min_fraction: float | None = None
    #: the pack is a smart battery whose fuel gauge reports its full-charge capacity
    #: (SMART_BATTERY_INFO) to this 1-sigma fraction; None: no gauge report is used
    smart_capacity_std_fraction: float | None = None

    @property
    def capacity_j(self) -> float:
        return self.capacity_wh * 3600.0

    @property
    def reserve_j(self) -> float:
        return self.reserve_wh * 3600.0


@dataclass(frozen=True, slots=True)
class EnergyModelSpec:
    fourier_order: int
    #: None means "learn": fit from the first ``learn_window_s`` of flight
    initial_bias_w: float | None
    initial_harmonics_w: tuple[tuple[float, float], ...]
    measurement_std_w: float
    bias_walk_w_per_sqrt_s: float
    harmonic_walk_w_per_sqrt_s: float
    learn_window_s: float
    gate_sigma: float

    @property
    def learn(self) -> bool:
        return self.initial_bias_w is None


class PublishKind(Enum):
    MAVLINK_PARAM = "mavlink"
    UDP_JSON = "udp_json"


@dataclass(frozen=True, slots=True)
class PublishSpec:
    kind: PublishKind
    component_id: int | None = None
    host: str | None = None
    port: int | None = None


@dataclass(frozen=True, slots=True)
class QosParamSpec:
    name: str
    param_id: str
    unit: str
    integer: bool
    min: float
    max: float
    step: float | None
    #: the QoS the node runs at before the planner has spoken, and the "static" baseline
    default: float


@dataclass(frozen=True, slots=True)
class PayloadNodeSpec:
    name: str
    publish: PublishSpec
    qos: tuple[QosParamSpec, ...]


@dataclass(frozen=True, slots=True)
class PowerTableSpec:
    """An N-D grid of computational power over the QoS parameters (powprofiler-style).

    ``parameters`` are dotted QoS names in axis order; ``values_w`` has shape
    ``tuple(len(a) for a in axes)``.
    """

    parameters: tuple[str, ...]
    axes: tuple[tuple[float, ...], ...]
    values_w: tuple[float, ...]  # flattened, C order

    def values_array(self) -> np.ndarray:
        return np.asarray(self.values_w, dtype=float).reshape([len(a) for a in self.axes])


@dataclass(frozen=True, slots=True)
class PayloadSpec:
    nodes: tuple[PayloadNodeSpec, ...]
    power_table: PowerTableSpec

    def qos_names(self) -> tuple[str, ...]:
        return tuple(f"{n.name}.{q.name}" for n in self.nodes for q in n.qos)

    def qos_specs(self) -> tuple[QosParamSpec, ...]:
        return tuple(q for n in self.nodes for q in n.qos)


@dataclass(frozen=True, slots=True)
class TunableSpec:
    """A TEE parameter the planner may change, with its bounds and energy sensitivity."""

    name: str
    nominal: float
    min: float
    max: float
    max_rate_per_s: float
    #: flight power change per unit of the parameter (W/unit); None = learn in flight
    energy_w_per_unit: float | None
    #: relative value of the parameter in the objective is set in ``objective.weights``


class PathKind(Enum):
    ELLIPSE = "ellipse"
    CIRCLE = "circle"
    LINE = "line"


@dataclass(frozen=True, slots=True)
class PathSpec:
    name: str
    kind: PathKind
    centre: LocalPoint  # ellipse/circle centre, or a point on the line
    altitude_m: float
    a_m: float = 0.0  # ellipse semi-axis along the rotated north axis
    b_m: float = 0.0
    radius_m: float = 0.0
    rotation_deg: float = 0.0  # ellipse rotation / line course, from north towards east
    direction: str = "cw"  # "cw" or "ccw" seen from above (north up)
    length_m: float = 0.0  # line length from ``centre`` along ``rotation_deg``
    tunables: tuple[TunableSpec, ...] = ()

    def tunable(self, name: str) -> TunableSpec:
        for t in self.tunables:
            if t.name == name:
                return t
        raise KeyError(name)


#: a line's REACH end also counts as reached when passed within this cross-track distance
#: of its point (the engine's rule; the parser refuses a point that no pass can come near)
LINE_PASS_WIDTH_M = 100.0


class EndKind(Enum):
    DURATION = "duration_s"
    LAPS = "laps"
    REACH = "reach"


@dataclass(frozen=True, slots=True)
class StageEnd:
    kind: EndKind
    duration_s: float = 0.0
    laps: float = 0.0
    point: LocalPoint | None = None
    radius_m: float = 0.0


@dataclass(frozen=True, slots=True)
class Bound:
    min: float
    max: float


@dataclass(frozen=True, slots=True)
class StageSpec:
    name: str
    path: str
    end: StageEnd
    #: per-stage bounds, by dotted name (QoS or TEE); absent names use the global bounds
    bounds: dict[str, Bound] = field(default_factory=dict)
    #: the stage's airspeed tunable (None: the vehicle's, if any)
    airspeed: AirspeedTunableSpec | None = None
    #: the identification manoeuvre this stage permits and flies at its start (None: none)
    identify_airspeed: AirspeedIdentSpec | None = None


@dataclass(frozen=True, slots=True)
class PaparazziBlock:
    """The flight-plan block a stage flies on a Paparazzi autopilot: its name and/or its
    index (SCRIPT_ITEM's ``seq``; docs/paparazzi.md row SCRIPT_ITEM)."""

    name: str | None = None
    index: int | None = None


@dataclass(frozen=True, slots=True)
class PaparazziSpec:
    """The mission's ``paparazzi:`` section (:mod:`.parse_paparazzi`): what the daemon's
    ``autopilot: paparazzi`` profile writes, and where the flight plan holds the rest."""

    #: each stage's block, by stage name (every stage has one)
    blocks: dict[str, PaparazziBlock]
    #: each tunable the planner moves → the autopilot setting's parameter name (by dotted
    #: name, ``survey.a_m``)
    settings: dict[str, str]
    #: each ellipse or circle path flown → the flight plan's waypoint that is its centre
    #: (fixed on board: MAVLink cannot move it)
    centres: dict[str, str]


class PlannerMode(Enum):
    FINISH_MISSION = "finish_mission"
    MAX_ENDURANCE = "max_endurance"


@dataclass(frozen=True, slots=True)
class ObjectiveSpec:
    mode: PlannerMode
    weights: dict[str, float]


@dataclass(frozen=True, slots=True)
class PlannerSpec:
    period_s: float
    horizon_step_s: float
    confidence: float
    time_limit_s: float
    change_penalty: float


@dataclass(frozen=True, slots=True)
class Mission:
    schema: int
    name: str
    source: str
    origin: GeoPoint
    vehicle: VehicleSpec
    battery: BatterySpec
    energy_model: EnergyModelSpec
    payload: PayloadSpec
    paths: dict[str, PathSpec]
    stages: tuple[StageSpec, ...]
    objective: ObjectiveSpec
    planner: PlannerSpec
    #: what the daemon leaves the aircraft doing when the last stage ends, still in GUIDED:
    #: "loiter" (at the last guided point), "rtl" (switch to RTL) or "land_sequence"
    #: (MAV_CMD_DO_LAND_START: the autopilot's mission's landing sequence, in AUTO)
    end_action: str = "loiter"
    #: the ``paparazzi:`` section (None: none; a Paparazzi autopilot's daemon needs one)
    paparazzi: PaparazziSpec | None = None
    #: not of the file: the tunables' bounds the effective bank limit leaves flyable, by
    #: dotted name (:mod:`emplan_mav.core.mission.flyable`); :meth:`bound` keeps every TEE
    #: bound within them. Empty as parsed
    flyable: dict[str, Bound] = field(default_factory=dict)

    def airspeed_tunable(self, stage: StageSpec) -> AirspeedTunableSpec | None:
        """The airspeed tunable in force in ``stage``: its own, else the vehicle's."""
        return stage.airspeed if stage.airspeed is not None else self.vehicle.airspeed

    def bound(self, stage: StageSpec, name: str) -> Bound:
        """The bound of a QoS (``node.qos``) or TEE (``path.param``) variable in ``stage``,
        within :attr:`flyable` (a stage's bounds that miss it entirely: its nearest end)."""
        b = self._declared_bound(stage, name)
        lim = self.flyable.get(name)
        if lim is None:
            return b
        lo, hi = max(b.min, lim.min), min(b.max, lim.max)
        if lo > hi:
            lo = hi = lim.min if b.max < lim.min else lim.max
        return Bound(lo, hi)

    def _declared_bound(self, stage: StageSpec, name: str) -> Bound:
        if name in stage.bounds:
            return stage.bounds[name]
        node, _, param = name.partition(".")
        for n in self.payload.nodes:
            if n.name == node:
                for q in n.qos:
                    if q.name == param:
                        return Bound(q.min, q.max)
        if node in self.paths:
            t = self.paths[node].tunable(param)
            return Bound(t.min, t.max)
        raise KeyError(name)

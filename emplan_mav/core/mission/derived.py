"""Figures derived from a mission without flying it: power at QoS corners, stage times
(the engine's own, :mod:`emplan_mav.core.horizon`).

These are first estimates for ``emplan-mav check`` and for the planner's initial horizon;
in flight the estimator replaces the flight-power guess.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from emplan_mav.core.assembly import build_tee
from emplan_mav.core.energy.compute_power import ComputePowerTable
from emplan_mav.core.horizon import remaining_stage_times_s
from emplan_mav.core.maths import G_MPS2, z_for_confidence
from emplan_mav.core.mission.model import (
    GeoPoint,
    Mission,
    PathKind,
    PathSpec,
    StageSpec,
)

#: rough whole-aircraft figures for a first flight-power guess when the mission has no
#: initial bias: lift-to-drag ratio and electrical-to-propulsive efficiency of a small
#: electric fixed-wing in cruise.
GUESS_LIFT_TO_DRAG = 10.0
GUESS_EFFICIENCY = 0.45


def power_table(mission: Mission) -> ComputePowerTable:
    """The mission's compute-power table as a :class:`ComputePowerTable`."""
    spec = mission.payload.power_table
    return ComputePowerTable(
        axis_names=spec.parameters,
        axes=tuple(np.asarray(a, dtype=float) for a in spec.axes),
        values_w=spec.values_array(),
    )


def qos_vector(mission: Mission, values: dict[str, float]) -> np.ndarray:
    """QoS values by dotted name → the table's axis order."""
    return np.array([values[p] for p in mission.payload.power_table.parameters], dtype=float)


def qos_corner(mission: Mission, stage: StageSpec | None, which: str) -> dict[str, float]:
    """Every QoS at its minimum (``which="min"``) or maximum in ``stage`` (None: global)."""
    out: dict[str, float] = {}
    for node in mission.payload.nodes:
        for q in node.qos:
            name = f"{node.name}.{q.name}"
            if stage is not None:
                b = mission.bound(stage, name)
                out[name] = b.min if which == "min" else b.max
            else:
                out[name] = q.min if which == "min" else q.max
    return out


def flight_power_guess_w(mission: Mission) -> tuple[float, str]:
    """A first flight-power figure and where it came from."""
    em = mission.energy_model
    if em.initial_bias_w is not None:
        return em.initial_bias_w, "energy_model.initial.bias_w"
    if mission.vehicle.mass_kg is not None:
        p = (mission.vehicle.mass_kg * G_MPS2 * mission.vehicle.airspeed_mps
             / (GUESS_LIFT_TO_DRAG * GUESS_EFFICIENCY))
        return p, (f"m·g·V/(L/D·η) with L/D={GUESS_LIFT_TO_DRAG:g}, "
                   f"η={GUESS_EFFICIENCY:g} (energy_model learns in flight)")
    return math.nan, "unknown (no initial bias and no vehicle mass)"


def stage_durations_guess_s(mission: Mission) -> list[float]:
    """Every stage's duration flown from the origin at cruise airspeed in still air, the
    tunables at nominal: :func:`emplan_mav.core.horizon.remaining_stage_times_s`, the
    engine's own stage times, before the first stage has started."""
    tees = {name: build_tee(p) for name, p in mission.paths.items()}
    return [d for _, d in remaining_stage_times_s(
        mission, tees, stage_index=0, elapsed_s=0.0, pos_ne_m=(0.0, 0.0), tee_now={},
        wind_ne_mps=np.zeros(2))]


#: ground speed over airspeed at which turns are checked (wind at half the airspeed)
TURN_CHECK_GROUNDSPEED_FACTOR = 1.5


def tightest_radius_m(path: PathSpec) -> float:
    """Smallest radius of curvature the path can take within its tunable bounds."""
    if path.kind is PathKind.LINE:
        return math.inf
    bounds = {t.name: (t.min, t.max) for t in path.tunables}
    if path.kind is PathKind.CIRCLE:
        return bounds.get("radius_m", (path.radius_m, path.radius_m))[0]
    a_lo, a_hi = bounds.get("a_m", (path.a_m, path.a_m))
    b_lo, b_hi = bounds.get("b_m", (path.b_m, path.b_m))
    # an ellipse's tightest curvature is at the end of its major axis: minor² / major
    return min(b_lo**2 / a_hi, a_lo**2 / b_hi)


def turn_bank_deg(radius_m: float, groundspeed_mps: float) -> float:
    """Bank of a coordinated level turn of ``radius_m`` at ``groundspeed_mps``."""
    if not math.isfinite(radius_m):
        return 0.0
    return math.degrees(math.atan(groundspeed_mps**2 / (G_MPS2 * radius_m)))


#: ``check`` warns when the mission's origin is further than this from ``vehicle.home``: a
#: small electric fixed-wing's missions lie within a few km of where it is launched
HOME_ORIGIN_WARN_M = 10_000.0
EARTH_RADIUS_M = 6_371_008.8  # mean radius (IUGG)


def great_circle_m(a: GeoPoint, b: GeoPoint) -> float:
    """Distance between two points on the mean-radius sphere (haversine)."""
    p1, p2 = math.radians(a.lat_deg), math.radians(b.lat_deg)
    dp, dl = p2 - p1, math.radians(b.lon_deg - a.lon_deg)
    h = math.sin(dp / 2) ** 2 + math.cos(p1) * math.cos(p2) * math.sin(dl / 2) ** 2
    return 2.0 * EARTH_RADIUS_M * math.asin(min(1.0, math.sqrt(h)))


@dataclass(frozen=True, slots=True)
class MissionSummary:
    flight_power_w: float
    flight_power_source: str
    compute_power_min_w: float
    compute_power_max_w: float
    usable_energy_wh: float
    endurance_min_qos_s: float
    endurance_max_qos_s: float
    #: what the planner keeps on top of the reserve for the capacity's uncertainty at the
    #: mission's confidence, z·capacity_std_fraction·capacity (the battery filter carries
    #: it to landing), at most (1 − capacity_min_fraction)·capacity when the mission
    #: declares a floor, and the endurance at minimum QoS that is left after it
    capacity_margin_wh: float
    endurance_min_qos_robust_s: float
    #: the same margin once a smart battery has reported (``battery.smart_battery``): the
    #: capacity's σ is then the label's and the gauge's combined; None without a gauge
    capacity_margin_smart_wh: float | None
    #: the least-energy plan: every stage at its guessed duration with every QoS at that
    #: stage's minimum (by the flight power guess); the planner can keep the reserve and
    #: the margin only if it fits ``usable_energy_wh - capacity_margin_wh``
    least_energy_wh: float
    planned_duration_s: float
    stage_durations_s: tuple[float, ...]
    #: bank needed on the tightest turn of any path, at cruise airspeed in still air and at
    #: 1.5 × airspeed ground speed (wind at half the airspeed); compare with the bank limit
    tightest_turn_bank_deg: float
    tightest_turn_bank_in_wind_deg: float
    #: distance of the origin from ``vehicle.home``, and of the origin with its latitude and
    #: longitude swapped; None without a declared home
    origin_from_home_m: float | None = None
    origin_swapped_from_home_m: float | None = None


def summarize(mission: Mission) -> MissionSummary:
    table = power_table(mission)
    p_min = table.power_w(qos_vector(mission, qos_corner(mission, None, "min")))
    p_max = table.power_w(qos_vector(mission, qos_corner(mission, None, "max")))
    flight, source = flight_power_guess_w(mission)
    usable_wh = mission.battery.capacity_wh - mission.battery.reserve_wh
    durations = stage_durations_guess_s(mission)
    r_min = min(tightest_radius_m(p) for p in mission.paths.values())
    v = mission.vehicle.airspeed_mps
    b = mission.battery
    z = z_for_confidence(mission.planner.confidence)
    def margin_wh(std_frac: float) -> float:
        frac = z * std_frac
        if b.capacity_min_fraction is not None:  # no pack is below the floor
            frac = min(frac, 1.0 - b.capacity_min_fraction)
        return frac * b.capacity_wh

    smart = b.smart_capacity_std_fraction
    o, home = mission.origin, mission.vehicle.home
    label_margin_wh = margin_wh(b.capacity_std_fraction)
    return MissionSummary(
        flight_power_w=flight, flight_power_source=source,
        compute_power_min_w=p_min, compute_power_max_w=p_max,
        usable_energy_wh=usable_wh,
        endurance_min_qos_s=usable_wh * 3600.0 / (flight + p_min),
        endurance_max_qos_s=usable_wh * 3600.0 / (flight + p_max),
        capacity_margin_wh=label_margin_wh,
        endurance_min_qos_robust_s=max(usable_wh - label_margin_wh, 0.0) * 3600.0
        / (flight + p_min),
        capacity_margin_smart_wh=None if smart is None else margin_wh(
            (b.capacity_std_fraction**-2 + smart**-2) ** -0.5),
        least_energy_wh=sum(
            d * (flight + table.power_w(qos_vector(mission, qos_corner(mission, st, "min"))))
            for st, d in zip(mission.stages, durations, strict=True)) / 3600.0,
        planned_duration_s=float(sum(durations)),
        stage_durations_s=tuple(durations),
        tightest_turn_bank_deg=turn_bank_deg(r_min, v),
        tightest_turn_bank_in_wind_deg=turn_bank_deg(r_min, TURN_CHECK_GROUNDSPEED_FACTOR * v),
        origin_from_home_m=None if home is None else great_circle_m(o, home),
        origin_swapped_from_home_m=None if home is None or abs(o.lon_deg) > 90 else
        great_circle_m(GeoPoint(o.lon_deg, o.lat_deg), home),
    )

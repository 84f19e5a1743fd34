"""Planning as a value: what the engine knows at a planning instant, and the problem built
from it.

:class:`~emplan_mav.core.engine.MissionEngine` emits a frozen :class:`PlanInputs`;
:func:`build_request` (pure) turns the mission and those inputs into a :class:`PlanRequest`
(the numeric problem, the stage each horizon step belongs to, the step edges and the
vehicle-time deadline); the solver plans ``request.problem``; the engine adopts the plan with
``apply_plan(t_s, request, plan)``. Nothing of a request is kept on the engine but the plan
it adopts.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from emplan_mav.core.airspeed_ident import AIRSPEED_TEE
from emplan_mav.core.energy.airspeed_power import CurveEstimate, features
from emplan_mav.core.energy.compute_power import ComputePowerTable
from emplan_mav.core.energy.estimate import EnergyEstimate
from emplan_mav.core.horizon import stage_aligned_steps
from emplan_mav.core.maths import G_MPS2, z_for_confidence
from emplan_mav.core.mission.derived import TURN_CHECK_GROUNDSPEED_FACTOR
from emplan_mav.core.mission.model import (
    EndKind,
    Mission,
    PathKind,
    PathSpec,
    PlannerMode,
    StageSpec,
    TunableSpec,
)
from emplan_mav.core.planner import speed_cover
from emplan_mav.core.planner.convex_power import table_power_w
from emplan_mav.core.planner.problem import (
    Plan,
    PlanMode,
    PlanningProblem,
    PlanStatus,
    QosVariables,
    SpeedPower,
    TeeVariables,
)

#: climbs cost m·g·Δh / η ahead of time
CLIMB_EFFICIENCY = 0.45
#: descents are credited DESCENT_CREDIT·m·g·Δh, with this σ: what the SITL's landings saved
#: against level flight, median 1.8 (10th-90th percentile 1.55-2.6) over the 136 of 242
#: agriculture-short landings long enough to finish their 40 m descent (docs/algorithm.md
#: §3): the throttle idles through a descent, which saves the propeller's m·g·Δh at the
#: propulsion's efficiency (1/1.8 = 0.55), not at 1
DESCENT_CREDIT = 1.8
DESCENT_CREDIT_STD = 0.3
#: σ of a reach's flight energy from its time model (:func:`horizon.reach_time_s`, 0.97-1.28
#: times the flown time on those landings, median 1.14: its mean is long already)
REACH_TIME_STD_FRACTION = 0.05
#: consecutive planning instants that must find the recourse short before the reserve
#: guard ends a stage; the guard's window (and the plan's recourse window) is this many
#: planning periods, so a cut confirmed at the last instant is still within the window
#: the previous, passing check covered (docs/algorithm.md §3)
GUARD_CONFIRMATIONS = 2


#: segments the curve needs before the planner chooses airspeed on it (its three
#: coefficients; the manoeuvre's cruise and three speeds give four)
CURVE_MIN_SEGMENTS = 3


def guard_window_s(mission: Mission) -> float:
    """The recourse window: the flight committed before a cut can still be made."""
    return GUARD_CONFIRMATIONS * mission.planner.period_s


def cuttable(mission: Mission, stage: StageSpec) -> bool:
    """Whether ``stage`` may be ended early: every stage but the last (the landing)."""
    return stage is not mission.stages[-1]


@dataclass(frozen=True, slots=True, eq=False)
class PlanInputs:
    """What the engine knows at vehicle time ``t_s``, all a problem is built from."""

    t_s: float
    #: (stage, remaining duration) for the current and every later stage
    stages: tuple[tuple[StageSpec, float], ...]
    #: the path flown now (its tunables' learnt power is referred to nominal)
    flown_path: str
    #: the vehicle's height above home now; None before the first position
    alt_rel_m: float | None
    #: the QoS in use, in the order of ``mission.payload.qos_names()``
    qos_now: tuple[float, ...]
    #: the current (slewed) value of every tunable, by dotted name
    tee_now: Mapping[str, float]
    #: (mean, std) of the usable energy now, and the same at the pack's capacity floor
    usable_j: float
    usable_std_j: float
    usable_floor: tuple[float, float] | None
    #: the energy estimator's estimate at ``t_s``
    estimate: EnergyEstimate
    #: the plan in force (None: none); the warm start when its shape fits the problem
    previous_plan: Plan | None
    #: ``stages`` if the current stage is cut inside the recourse window (the next reach
    #: timed from the worst point flown meanwhile); None: as ``stages``
    stages_if_cut: tuple[tuple[StageSpec, float], ...] | None = None
    #: the learnt power–airspeed curve (None: none; airspeed then stays at the cruise)
    airspeed_curve: CurveEstimate | None = None
    #: the airspeed commanded now, at which ``stages`` were timed (None: the cruise)
    airspeed_now_mps: float | None = None
    #: the wind estimate (north, east, m/s)
    wind_ne_mps: tuple[float, ...] = (0.0, 0.0)
    #: the effective bank limit (None: the mission's)
    bank_limit_deg: float | None = None


@dataclass(frozen=True, slots=True, eq=False)
class PlanRequest:
    """A problem to solve, with what adopting its plan needs back."""

    t_s: float
    problem: PlanningProblem
    #: the stage each horizon step belongs to
    stage_of: tuple[StageSpec, ...]
    #: the end of each step, in seconds after ``t_s``
    edges_s: np.ndarray
    #: the tunables of the problem's TEE columns, by dotted name
    tee_names: tuple[str, ...]
    #: vehicle time by which a plan is wanted (one planning period after ``t_s``)
    deadline_t_s: float
    #: the engine's clock shift by restarts when the request was built (a restart while it
    #: is solved shifts its times on adoption)
    epoch_s: float = 0.0


@dataclass(frozen=True, slots=True, eq=False)
class AdoptedPlan:
    """The plan in force: its steps end ``edges_s`` after vehicle time ``t0_s``; its TEE
    columns are the tunables ``tee_names``."""

    plan: Plan
    t0_s: float
    edges_s: np.ndarray
    tee_names: tuple[str, ...]
    #: the plan ends stage ``cut_stage`` this long after ``t0_s`` (None: it flies it all)
    cut_after_s: float | None = None
    cut_stage: str | None = None

    def step_at(self, t_s: float) -> int:
        """The plan's step that covers ``t_s`` (its last beyond the horizon)."""
        return min(int(np.searchsorted(self.edges_s, t_s - self.t0_s, side="right")),
                   self.plan.n_steps - 1)

    def targets_at(self, t_s: float, mission: Mission, stage: StageSpec
                   ) -> tuple[dict[str, float], dict[str, float]]:
        """The QoS (clipped to ``stage``'s bounds, in ``mission``'s order) and the tunable
        targets of the step that covers ``t_s``."""
        p = self.plan
        k = self.step_at(t_s)
        qos: dict[str, float] = {}
        for j, name in enumerate(mission.payload.qos_names()):
            b = mission.bound(stage, name)
            qos[name] = float(np.clip(p.qos[k, j], b.min, b.max))
        tee = {name: float(p.tee[k, j]) for j, name in enumerate(self.tee_names)
               if j < p.tee.shape[1]}
        return qos, tee

    def cut_due(self, t_s: float, stage: str) -> bool:
        """Whether this plan ends stage ``stage`` by ``t_s``."""
        return (self.cut_after_s is not None and self.cut_stage == stage
                and t_s >= self.t0_s + self.cut_after_s)

    def shifted(self, delta_s: float) -> AdoptedPlan:
        return dataclasses.replace(self, t0_s=self.t0_s + delta_s)

    def to_checkpoint(self) -> dict[str, Any]:
        p = self.plan
        return {
            "t0_s": self.t0_s, "edges_s": self.edges_s.tolist(),
            "qos": p.qos.tolist(), "tee": p.tee.tolist(),
            "tee_names": list(self.tee_names), "status": p.status.value,
            "margin_j": p.margin_j, "shortfall_j": p.shortfall_j,
            "energy_j": p.energy_j.tolist(), "cumulative_j": p.cumulative_j.tolist(),
            "objective": p.objective, "cut_after_s": self.cut_after_s,
            "cut_stage": self.cut_stage}

    @staticmethod
    def from_checkpoint(p: dict[str, Any]) -> AdoptedPlan:
        """The plan of :meth:`to_checkpoint` (``ValueError`` if its steps and edges differ)."""
        plan = Plan(
            status=PlanStatus(p["status"]), qos=np.array(p["qos"], dtype=float),
            tee=np.array(p["tee"], dtype=float).reshape(len(p["qos"]), -1),
            energy_j=np.array(p["energy_j"], dtype=float),
            cumulative_j=np.array(p["cumulative_j"], dtype=float),
            margin_j=float(p["margin_j"]), shortfall_j=float(p["shortfall_j"]),
            objective=float(p["objective"]), solve_time_s=0.0, message="restored")
        edges = np.array(p["edges_s"], dtype=float)
        if edges.size != plan.n_steps:
            raise ValueError("checkpoint plan steps do not match its edges")
        cut = p.get("cut_after_s")
        return AdoptedPlan(plan, float(p["t0_s"]), edges, tuple(p["tee_names"]),
                           None if cut is None else float(cut), p.get("cut_stage"))


def altitude_m(path: PathSpec, tee_now: Mapping[str, float]) -> float:
    """The altitude flown on ``path``: its tunable altitude if it has one, else its own."""
    return tee_now.get(f"{path.name}.altitude_m", path.altitude_m)


def build_request(mission: Mission, table: ComputePowerTable, inputs: PlanInputs
                  ) -> PlanRequest:
    """The planning problem for the rest of ``mission`` as ``inputs`` see it (pure).

    The horizon covers the remaining stages (in ``max_endurance``, as long as the usable
    energy could last at the lowest flight power), in steps that never straddle a stage;
    each step has its stage's QoS and tunable bounds. The flight energy is the estimator's
    prediction referred to the tunables' nominal values, plus the known cost of commanded
    climbs; the budget is the usable energy with its uncertainty.
    """
    m = mission
    t_s = inputs.t_s
    step = m.planner.horizon_step_s
    stages = list(inputs.stages)
    total = sum(d for _, d in stages)
    est = inputs.estimate
    if m.objective.mode is PlannerMode.MAX_ENDURANCE:
        usable = inputs.usable_j - m.battery.reserve_j
        total = max(total, usable / max(est.flight_power_w, 1.0))
    window_s = guard_window_s(m) if cuttable(m, stages[0][0]) else None
    step_s, stage_of = stage_aligned_steps(stages, step, total, first_step_s=window_s)
    n = step_s.size
    cut = np.array([cuttable(m, st) for st in stage_of])
    first_cut = np.flatnonzero(cut)
    recourse_steps = 1 if cut[0] else (int(first_cut[0]) if first_cut.size else n)
    qos_names = m.payload.qos_names()

    # QoS variables
    q_specs = m.payload.qos_specs()
    nq = len(q_specs)
    q_lo = np.empty((n, nq))
    q_hi = np.empty((n, nq))
    for k, st in enumerate(stage_of):
        for j, name in enumerate(qos_names):
            b = m.bound(st, name)
            q_lo[k, j], q_hi[k, j] = b.min, b.max
    qos = QosVariables(
        names=qos_names,
        node_names=tuple(n_.name for n_ in m.payload.nodes for _ in n_.qos),
        lower=q_lo, upper=q_hi,
        weights=np.array([m.objective.weights.get(name, 1.0) for name in qos_names]),
        integer=tuple(q.integer for q in q_specs),
        level_step=np.array([q.step if q.step is not None else 1.0 for q in q_specs]),
    )
    # TEE variables: the tunables of every path still to be flown
    tee_names: list[str] = []
    tee_specs: list[TunableSpec] = []
    for st, _ in stages:
        for t in m.paths[st.path].tunables:
            name = f"{st.path}.{t.name}"
            if name not in tee_names:
                tee_names.append(name)
                tee_specs.append(t)
    nt = len(tee_names)
    t_lo = np.empty((n, nt))
    t_hi = np.empty((n, nt))
    crosses = np.zeros(nt, dtype=bool)
    for k, st in enumerate(stage_of):
        for j, (name, t) in enumerate(zip(tee_names, tee_specs, strict=True)):
            if name.partition(".")[0] == st.path:
                b = m.bound(st, name)
                t_lo[k, j], t_hi[k, j] = b.min, b.max
            else:  # not flown in this step: pinned at nominal, no energy effect
                t_lo[k, j] = t_hi[k, j] = t.nominal
                crosses[j] = True
    max_change = np.array([t.max_rate_per_s * step for t in tee_specs])
    max_change[crosses] = np.inf  # guidance slews across the stage change anyway
    flown = np.array([[name.partition(".")[0] == st.path for name in tee_names]
                      for st in stage_of], dtype=np.float64).reshape(n, nt)
    weights = np.array([m.objective.weights.get(name, 0.0) for name in tee_names])
    sens = np.array([0.0 if t.energy_w_per_unit is None else t.energy_w_per_unit
                     for t in tee_specs])
    nominal = np.array([t.nominal for t in tee_specs])
    tee_now = [inputs.tee_now[nm] for nm in tee_names]
    # flight energy: the estimator's prediction (at the tunables' nominal values, the
    # planner adds the sensitivities), plus the known cost of commanded climbs
    cum, cum_std = est.predict_cumulative(np.cumsum(step_s))
    energy = np.diff(np.concatenate(([0.0], cum)))
    speed = airspeed_column(m, table, inputs, step_s, stage_of,
                            z_alpha=z_for_confidence(m.planner.confidence), column=nt)
    speed_power: tuple[SpeedPower, ...] = ()
    path_names = list(tee_names)
    if speed is not None:
        tee_names.append(AIRSPEED_TEE)
        t_lo = np.hstack([t_lo, speed.lower[:, None]])
        t_hi = np.hstack([t_hi, speed.upper[:, None]])
        max_change = np.append(max_change, speed.max_change)
        flown = np.hstack([flown, np.ones((n, 1))])
        weights = np.append(weights, speed.weight)
        sens, nominal = np.append(sens, 0.0), np.append(nominal, speed.v_ref_mps)
        tee_now.append(speed.v_ref_mps)
        speed_power = speed.terms
        nt += 1
    tee = TeeVariables(
        names=tuple(tee_names), lower=t_lo, upper=t_hi, max_change_per_step=max_change,
        weights=weights, sensitivity_w_per_unit=sens, nominal=nominal, flown=flown,
    )
    energy = energy + nominal_shift_j(inputs, path_names, tee_specs, step_s, stage_of)
    energy = energy + climb_energy_j(m, stage_of, alt_rel_m=inputs.alt_rel_m,
                                     flown_path=inputs.flown_path, tee_now=inputs.tee_now)
    recourse = recourse_terms(m, table, inputs, float(step_s[:recourse_steps].sum()))
    floor = inputs.usable_floor
    prev = inputs.previous_plan
    problem = PlanningProblem(
        step_s=step_s, qos=qos, tee=tee,
        flight_energy_j=np.maximum(energy, 0.0), cumulative_std_j=cum_std,
        usable_energy_j=inputs.usable_j, reserve_j=m.battery.reserve_j,
        z_alpha=z_for_confidence(m.planner.confidence), power_tables=(table,),
        mode=PlanMode(m.objective.mode.value), change_penalty=m.planner.change_penalty,
        battery_std_j=inputs.usable_std_j,
        usable_floor_j=None if floor is None else floor[0],
        battery_floor_std_j=0.0 if floor is None else floor[1],
        qos_now=np.array(inputs.qos_now),
        tee_now=np.array(tee_now) if nt else None,
        previous_plan=(prev if prev is not None and prev.qos.shape[1] == nq
                       and prev.tee.shape[1] == nt else None),
        time_limit_s=m.planner.time_limit_s,
        cuttable=cut, recourse_steps=recourse_steps, continuation_j=recourse.continuation_j,
        recourse_std_j=recourse.recourse_std_j, tail_std_j=recourse.tail_std_j,
        speed_power=speed_power,
    )
    return PlanRequest(t_s=t_s, problem=problem, stage_of=tuple(stage_of),
                       edges_s=np.cumsum(step_s), tee_names=tuple(tee_names),
                       deadline_t_s=t_s + m.planner.period_s)


@dataclass(frozen=True, slots=True)
class AirspeedColumn:
    """The airspeed's TEE column (docs/algorithm.md §3 "Airspeed as a decision")."""

    lower: np.ndarray  # (N,)
    upper: np.ndarray  # (N,)
    max_change: float
    weight: float
    v_ref_mps: float
    terms: tuple[SpeedPower, ...]


def curve_usable(curve: CurveEstimate | None) -> bool:
    """Whether the planner may choose airspeed on ``curve``: it has fitted at least
    ``CURVE_MIN_SEGMENTS`` segments."""
    return curve is not None and curve.segments >= CURVE_MIN_SEGMENTS


def airspeed_bounds(mission: Mission, stage: StageSpec, *, bank_limit_deg: float,
                    wind_mps: float, cruise_mps: float) -> tuple[float, float]:
    """The airspeeds the planner may choose in ``stage``: its airspeed tunable's bounds
    (none: the cruise), above the wind by the ground-speed floor, and within the speeds at
    which the tightest turn of its path (over its flyable box) is flown within the bank
    limit and ArduPlane's stall prevention. None of them: the cruise."""
    tun = mission.airspeed_tunable(stage)
    if tun is None:
        return cruise_mps, cruise_mps
    lo = max(tun.min_mps, wind_mps + speed_cover.GROUND_SPEED_FLOOR_MPS)
    hi = tun.max_mps
    path = mission.paths[stage.path]
    radius = _tightest_radius_m(mission, stage, path)
    ok = None if lo > hi else speed_cover.turn_limited_airspeed(
        lo, hi, radius_m=radius, bank_limit_deg=bank_limit_deg,
        airspeed_min_mps=mission.vehicle.airspeed_min_mps,
        groundspeed_factor=TURN_CHECK_GROUNDSPEED_FACTOR, g_mps2=G_MPS2)
    return (cruise_mps, cruise_mps) if ok is None else ok


def _tightest_radius_m(mission: Mission, stage: StageSpec, path: PathSpec) -> float:
    """The tightest turn of ``path`` over its tunables' bounds in ``stage`` (flyable box
    included), or at its own size."""
    if path.kind is PathKind.LINE:
        return math.inf

    def box(name: str, own: float) -> tuple[float, float]:
        if not any(t.name == name for t in path.tunables):
            return own, own
        b = mission.bound(stage, f"{path.name}.{name}")
        return b.min, b.max

    if path.kind is PathKind.CIRCLE:
        return box("radius_m", path.radius_m)[0]
    a_lo, a_hi = box("a_m", path.a_m)
    b_lo, b_hi = box("b_m", path.b_m)
    return min(b_lo ** 2 / a_hi, a_lo ** 2 / b_hi)


def airspeed_column(mission: Mission, table: ComputePowerTable, inputs: PlanInputs,
                    step_s: np.ndarray, stage_of: list[StageSpec], *, z_alpha: float,
                    column: int) -> AirspeedColumn | None:
    """The airspeed as a decision per step, or None (no curve learnt yet, or no stage left
    with an airspeed tunable): airspeed then stays at the cruise. The column sits after
    the path tunables; its two power terms are the time-ended steps' and the
    distance-ended steps' (:mod:`~emplan_mav.core.planner.speed_cover`)."""
    m = mission
    curve = inputs.airspeed_curve
    if not curve_usable(curve) or step_s.size != len(stage_of):
        return None
    assert curve is not None
    if not any(m.airspeed_tunable(st) is not None for st in stage_of):
        return None
    cruise = m.vehicle.airspeed_mps
    v_ref = cruise if inputs.airspeed_now_mps is None else inputs.airspeed_now_mps
    wind = math.hypot(*inputs.wind_ne_mps)
    bank = m.vehicle.bank_limit_deg if inputs.bank_limit_deg is None else inputs.bank_limit_deg
    per_stage = {id(st): airspeed_bounds(m, st, bank_limit_deg=bank, wind_mps=wind,
                                         cruise_mps=cruise) for st in stage_of}
    lo = np.array([per_stage[id(st)][0] for st in stage_of])
    hi = np.array([per_stage[id(st)][1] for st in stage_of])
    box_lo = float(min(lo.min(), v_ref))
    box_hi = float(max(hi.max(), v_ref))
    if wind + speed_cover.GROUND_SPEED_FLOOR_MPS >= box_lo:
        return None  # the wind leaves no airspeed with a ground speed: fly the cruise
    h_ref = np.asarray(_features_at(curve, v_ref))
    theta, cov = curve.theta_w, curve.cov_w2

    def delta_w(v: np.ndarray) -> np.ndarray:
        d = np.asarray(_features_at(curve, v)) - h_ref
        var = np.einsum("...i,ij,...j->...", d, cov, d)
        out: np.ndarray = d @ theta + z_alpha * np.sqrt(np.maximum(var, 0.0))
        return out

    distance = np.array([st.end.kind is not EndKind.DURATION for st in stage_of])
    terms: list[SpeedPower] = []
    if (~distance).any():
        a, b = speed_cover.time_term(delta_w, box_lo, box_hi)
        terms.append(SpeedPower(column, a, b, (~distance).astype(np.float64)))
    if distance.any():
        base = float(inputs.estimate.flight_power_w)
        g = np.asarray(table.values_w, dtype=np.float64)
        a, b = speed_cover.distance_term(
            delta_w, box_lo, box_hi, v_ref_mps=v_ref, wind_mps=wind,
            base_w=(BASE_POWER_BAND[0] * base + float(g.min()),
                    BASE_POWER_BAND[1] * base + float(g.max())))
        terms.append(SpeedPower(column, a, b, distance.astype(np.float64)))
    tun_rates = [t.max_rate_mps_per_s for st in stage_of
                 if (t := m.airspeed_tunable(st)) is not None]
    weights = [t.value_weight for st in stage_of
               if (t := m.airspeed_tunable(st)) is not None and t.value_weight is not None]
    # the value weight is per m/s; the planner's weights are per normalised range
    weight = (max(weights) * (box_hi - box_lo)) if weights else 0.0
    return AirspeedColumn(lo, hi, min(tun_rates) * float(m.planner.horizon_step_s),
                          weight, v_ref, tuple(terms))


#: the flight power along the path (the Fourier model's lap-periodic part) against its
#: mean, the band a distance-ended step's time ratio multiplies
BASE_POWER_BAND = (0.8, 1.2)


def _features_at(curve: CurveEstimate, v: np.ndarray | float) -> np.ndarray:
    return features(v, curve.v_ref_mps)


@dataclass(frozen=True, slots=True)
class Recourse:
    """The least-energy continuation after the recourse window, and the flight energy's
    std over window and continuation and over the continuation alone (J)."""

    continuation_j: float
    recourse_std_j: float
    tail_std_j: float


def recourse_terms(mission: Mission, table: ComputePowerTable, inputs: PlanInputs,
                   window_s: float) -> Recourse:
    """What flying ``window_s`` more and then only the stages that cannot be cut costs.

    The continuation is every later stage that cannot be cut (the landing), at its real
    duration (not the horizon's, which in max_endurance extends the last stage), at the
    estimator's predicted flight power after the window, with its climbs and descents, the
    table's power at the stage's minimum-value QoS and each tunable at its least-power
    bound."""
    m = mission
    stages = list(inputs.stages if inputs.stages_if_cut is None else inputs.stages_if_cut)
    first = 1 if cuttable(m, stages[0][0]) else next(
        (i for i, (st, _) in enumerate(stages) if cuttable(m, st)), len(stages))
    cont = [(st, d) for st, d in stages[first:] if not cuttable(m, st) and d > 0]
    d_cont = sum(d for _, d in cont)
    est = inputs.estimate
    cum, std = est.predict_cumulative(np.array([window_s, window_s + d_cont]))
    tail_std = float(est.predict_cumulative(np.array([d_cont]))[1][0])
    energy = float(cum[1] - cum[0])
    climbs = climb_energy_j(m, [stages[0][0], *(st for st, _ in cont)],
                            alt_rel_m=inputs.alt_rel_m, flown_path=inputs.flown_path,
                            tee_now=inputs.tee_now)
    energy += float(climbs[1:].sum())
    # the continuation's own models: the reaches' times and the descents' credit
    reach_j = sum(float(est.flight_power_w) * d for st, d in cont
                  if st.end.kind is EndKind.REACH)
    credit_j = -float(np.minimum(climbs[1:], 0.0).sum())
    model_std = math.hypot(REACH_TIME_STD_FRACTION * reach_j,
                           DESCENT_CREDIT_STD / DESCENT_CREDIT * credit_j)
    names = m.payload.qos_names()
    weights = [m.objective.weights.get(nm, 1.0) for nm in names]
    col = {nm: i for i, nm in enumerate(names)}
    for st, d in cont:
        bounds = [m.bound(st, nm) for nm in names]
        qmin = np.array([b.min if w >= 0 else b.max
                         for b, w in zip(bounds, weights, strict=True)])
        energy += d * float(table_power_w(table, qmin[[col[a] for a in table.axis_names]]))
        for t in m.paths[st.path].tunables:
            if t.energy_w_per_unit is None:
                continue
            name = f"{st.path}.{t.name}"
            b = m.bound(st, name)
            s_ = t.energy_w_per_unit
            w_min = min(s_ * (b.min - t.nominal), s_ * (b.max - t.nominal))
            if st.path == inputs.flown_path:  # the level learnt holds x_now's offset
                w_min -= s_ * (inputs.tee_now[name] - t.nominal)
            energy += d * w_min
    return Recourse(max(energy, 0.0), math.hypot(float(std[1]), model_std),
                    math.hypot(tail_std, model_std))


def nominal_shift_j(inputs: PlanInputs, names: list[str], specs: list[TunableSpec],
                    step_s: np.ndarray, stage_of: list[StageSpec]) -> np.ndarray:
    """The estimator learnt the power at the *current* tunable values; refer it to nominal.

    The planner adds ``sensitivity·(x − nominal)``; the measured level already contains
    ``sensitivity·(x_now − nominal)`` for the path flown now, so subtract it there.
    """
    out = np.zeros(step_s.size)
    flown = inputs.flown_path
    for name, t in zip(names, specs, strict=True):
        if t.energy_w_per_unit is None or name.partition(".")[0] != flown:
            continue
        shift_w = t.energy_w_per_unit * (inputs.tee_now[name] - t.nominal)
        for k, st in enumerate(stage_of):
            if st.path == flown:
                out[k] -= shift_w * step_s[k]
    return out


def climb_energy_j(mission: Mission, stage_of: list[StageSpec], *, alt_rel_m: float | None,
                   flown_path: str, tee_now: Mapping[str, float]) -> np.ndarray:
    """m·g·Δh/η charged to the first step of every stage that climbs (known ahead);
    DESCENT_CREDIT·m·g·Δh credited to the first step of every stage that descends.

    The descent supplies m·g·Δh of the propeller's work, which costs about m·g·Δh/η of
    electrical energy in level flight: the throttle idles while the vehicle sinks. A step's
    energy never goes below zero (a stage shorter than its descent saves its whole flight
    power, no more)."""
    out = np.zeros(len(stage_of))
    mass = mission.vehicle.mass_kg
    if mass is None:
        return out
    alt = (alt_rel_m if alt_rel_m is not None
           else altitude_m(mission.paths[flown_path], tee_now))
    previous: StageSpec | None = None
    for k, st in enumerate(stage_of):
        if previous is None or st is not previous:
            target = altitude_m(mission.paths[st.path], tee_now)
            if target > alt:
                out[k] += mass * G_MPS2 * (target - alt) / CLIMB_EFFICIENCY
            else:
                out[k] -= DESCENT_CREDIT * mass * G_MPS2 * (alt - target)
            alt = target
        previous = st
    return out


def energy_to_end_j(mission: Mission, estimate: EnergyEstimate,
                    stages: Sequence[tuple[StageSpec, float]], *, alt_rel_m: float | None,
                    flown_path: str, tee_now: Mapping[str, float],
                    compute_power_w: float) -> float:
    """The mean energy from now to the mission's end as the planner counts it (the status's
    figure): the flight's prediction over the ``stages``' remaining times, the climbs and
    descents still to come (:func:`climb_energy_j`), and the payload at ``compute_power_w``
    throughout."""
    remaining = sum(d for _, d in stages)
    flight_j = estimate.predict_energy_j(remaining)[0] if remaining > 0 else 0.0
    climbs = climb_energy_j(mission, [st for st, d in stages if d > 0], alt_rel_m=alt_rel_m,
                            flown_path=flown_path, tee_now=tee_now)
    return max(flight_j + float(climbs.sum()), 0.0) + compute_power_w * remaining


def planned_cut_s(request: PlanRequest, plan: Plan) -> float | None:
    """When ``plan`` ends the current stage, in seconds after the request's time: the
    flown fractions of its steps in that stage; None when it flies the stage to its end,
    has no fly fractions, or is not an optimal plan for ``request`` (a least-energy plan
    says only that nothing fits: the reserve guard, not the plan, then ends the stage)."""
    phi = plan.fly_fraction
    if (phi is None or plan.status is not PlanStatus.OPTIMAL
            or phi.size != len(request.stage_of)):
        return None
    current = request.stage_of[0]
    idx = np.array([st is current for st in request.stage_of])
    if np.all(phi[idx] >= 1.0):
        return None
    return float(np.sum(phi[idx] * request.problem.step_s[idx]))


def ends_in_window(request: PlanRequest, cut_s: float | None) -> bool:
    """Whether a plan's stage end ``cut_s`` (:func:`planned_cut_s`) falls inside the
    request's recourse window: the plan then is the recourse the reserve guard would force,
    certified by the recourse row, and the guard need not cut before it."""
    p = request.problem
    return (cut_s is not None and p.cuttable is not None
            and cut_s <= float(np.sum(p.step_s[:p.recourse_steps])) + 1e-9)


@dataclass(slots=True)
class ReserveGuard:
    """The reserve guard's count of planning instants in a row that found flying on short
    (the request's recourse shortfall, :func:`~emplan_mav.core.planner.fly_fraction.
    recourse_shortfall_j`): it must persist over ``GUARD_CONFIRMATIONS`` instants before
    the stage is given up, which the guard's window (:func:`guard_window_s`) covers."""

    strikes: int = 0

    def confirmed(self, short_j: float) -> bool:
        """Count one instant's shortfall (not > 0, or NaN: it fits, the count starts
        again); True when the stage must end now."""
        if not short_j > 0.0:
            self.strikes = 0
            return False
        self.strikes += 1
        if self.strikes < GUARD_CONFIRMATIONS:
            return False
        self.strikes = 0
        return True

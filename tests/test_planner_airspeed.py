"""Airspeed as a decision of the planner (docs/algorithm.md §3 "Airspeed as a decision"):
the convex covers of the curve, and the planner's choices on known curves against analytic
optima (the cover's grid is GRID_STEP_MPS, the tolerance of every choice)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import pytest
from mission_helpers import REPO
from scipy.optimize import brentq, minimize_scalar
from test_engine_closed_loop import _engine_at

from emplan_mav.core.airspeed_ident import AIRSPEED_TEE
from emplan_mav.core.energy.airspeed_power import CurveEstimate, features
from emplan_mav.core.mission import parse_mission
from emplan_mav.core.planner import speed_cover
from emplan_mav.core.planner.mpc import PlanCache, plan
from emplan_mav.core.planner.problem import (
    PlanMode,
    PlanningProblem,
    PlanStatus,
    QosVariables,
    SpeedPower,
    TeeVariables,
)
from emplan_mav.core.planning import PlanRequest, airspeed_bounds, build_request

V_REF = 16.0
C3, C1, C0 = 30.0, 50.0, 20.0  # W: an interior minimum-power speed
LO, HI = 12.0, 20.0
TOL = speed_cover.GRID_STEP_MPS


def power_w(v: np.ndarray | float) -> np.ndarray:
    r = np.asarray(v, dtype=np.float64) / V_REF
    out: np.ndarray = C3 * r ** 3 + C1 / r + C0
    return out


def delta_from(v_ref: float):  # type: ignore[no-untyped-def]
    return lambda v: power_w(v) - power_w(v_ref)


V_MIN_POWER = V_REF * (C1 / (3.0 * C3)) ** 0.25  # dP/dV = 0


@dataclass(frozen=True, slots=True)
class Table:
    axis_names: tuple[str, ...]
    axes: tuple[np.ndarray, ...]
    values_w: np.ndarray


def airspeed_problem(n: int, usable_j: float, term: SpeedPower | None = None, *,
                     v_now: float = V_REF, rate: float = math.inf, qos_weight: float = 1.0,
                     speed_weight: float = 0.0, step_s: float = 30.0,
                     base_w: float | None = None, **kw: object) -> PlanningProblem:
    """One QoS (2-10 W linear) and the airspeed column, ``n`` steps, reserve 100 J."""
    qos = QosVariables(("rate",), ("node",), np.zeros((n, 1)), np.full((n, 1), 10.0),
                       np.array([qos_weight]), (False,), np.array([1.0]))
    tee = TeeVariables(("vehicle.airspeed_mps",), np.full((n, 1), LO), np.full((n, 1), HI),
                       np.array([rate]), np.array([speed_weight]), np.zeros(1),
                       np.array([v_now]))
    if term is None:
        a, b = speed_cover.time_term(delta_from(v_now), LO, HI)
        term = SpeedPower(0, a, b, np.ones(n))
    base = float(power_w(v_now)) if base_w is None else base_w
    table = Table(("rate",), (np.linspace(0.0, 10.0, 6),), 2.0 + 0.8 * np.linspace(0, 10, 6))
    kw.setdefault("time_limit_s", 10.0)
    return PlanningProblem(
        step_s=np.full(n, step_s), qos=qos, tee=tee, flight_energy_j=np.full(n, base * step_s),
        cumulative_std_j=np.zeros(n), usable_energy_j=usable_j, reserve_j=100.0, z_alpha=0.0,
        power_tables=(table,), tee_now=np.array([v_now]), qos_now=np.array([5.0]),
        change_penalty=0.0, speed_power=(term,), **kw)  # type: ignore[arg-type]


def test_the_cover_never_under_estimates_the_curve_on_the_box() -> None:
    """The time term (mean plus z·σ of the difference from V_ref, with the learner's
    features and a covariance as a flight's: not convex) and the distance term in wind
    are convex covers at least their function at every point of a 0.1 mm/s grid."""
    cov = np.array([[9.0, -6.0, 2.0], [-6.0, 8.0, -3.0], [2.0, -3.0, 4.0]])
    h_ref = features(V_REF, V_REF)

    def f_time(v: np.ndarray) -> np.ndarray:
        d = features(v, V_REF) - h_ref
        sig = np.sqrt(np.einsum("...i,ij,...j->...", d, cov, d))
        out: np.ndarray = delta_from(V_REF)(v) + 2.33 * sig
        return out

    dense = np.linspace(LO, HI, 80001)
    a, b = speed_cover.time_term(f_time, LO, HI)
    cover = (dense[:, None] * a + b).max(axis=1)
    assert np.all(cover >= f_time(dense))
    assert np.all(np.diff(a) >= -1e-9), "the pieces' slopes rise: the cover is convex"
    assert float(np.max(cover - f_time(dense))) < 3.0  # and it is a cover, not a ceiling
    base = float(power_w(V_REF))
    a, b = speed_cover.distance_term(f_time, LO, HI, v_ref_mps=V_REF, wind_mps=6.0,
                                     base_w=(0.8 * base, 1.2 * base))
    cover = (dense[:, None] * a + b).max(axis=1)
    for w in (-6.0, 6.0):
        for bb in (0.8 * base, 1.2 * base):
            r = speed_cover.distance_ratio(dense, V_REF, w)
            assert np.all(cover >= (r - 1.0) * bb + r * f_time(dense))


def test_a_cross_wind_s_time_ratio_lies_between_the_head_and_tail_winds() -> None:
    """The distance term bounds the time ratio by its head- and tail-wind values: a leg at
    any heading in the wind takes a ratio between them (checked over headings)."""
    w = 6.0
    for v in np.linspace(LO, HI, 17):
        head = speed_cover.distance_ratio(v, V_REF, w)
        tail = speed_cover.distance_ratio(v, V_REF, -w)
        for ang in np.linspace(0.0, math.pi, 37):
            wa, wc = w * math.cos(ang), w * math.sin(ang)  # head and cross components

            def gs(va: float, wa: float = wa, wc: float = wc) -> float:
                return math.sqrt(va * va - wc * wc) - wa

            ratio = gs(V_REF) / gs(float(v))
            assert min(head, tail) - 1e-12 <= ratio <= max(head, tail) + 1e-12


def test_short_energy_flies_the_minimum_power_speed() -> None:
    """Time-ended, no wind, QoS worth more with every joule: the speed is the curve's
    minimum-power speed (within the cover's grid), and the QoS is neither end."""
    n = 12
    t = 30.0 * n
    usable = 100.0 + t * (float(power_w(V_MIN_POWER)) + 2.0 + 0.8 * 4.0)
    problem = airspeed_problem(n, usable)
    p = plan(problem, PlanCache())
    assert p.status is PlanStatus.OPTIMAL
    v = p.tee[:, 0]
    assert np.all(np.abs(v - V_MIN_POWER) <= TOL), (v, V_MIN_POWER)
    assert 1.0 < float(p.qos.mean()) < 9.0
    # … because every joule the speed saves buys QoS: the plan spends the whole budget
    assert float(p.energy_j.sum()) == pytest.approx(float(problem.budget_j[-1]), rel=1e-6)
    # the plan's energy is the cover's: at least the curve's at the flown speeds
    true = 30.0 * (power_w(v) + 2.0 + 0.8 * p.qos[:, 0])
    assert np.all(p.energy_j >= true - 1e-6)
    assert float(p.cumulative_j[-1]) <= usable - 100.0 + 1e-3


def test_a_value_weight_flies_as_fast_as_the_energy_allows() -> None:
    """With a value weight on airspeed and none on the QoS, the speed is the fastest the
    budget pays for: P(V) = the budget's power (solved analytically), from below."""
    n = 10
    t = 30.0 * n
    v_target = 18.2
    usable = 100.0 + t * (float(power_w(v_target)) + 2.0)
    p = plan(airspeed_problem(n, usable, qos_weight=0.0, speed_weight=1.0), PlanCache())
    assert p.status is PlanStatus.OPTIMAL
    v = p.tee[:, 0]
    assert np.all(v <= v_target + 1e-6), "the cover is never optimistic"
    assert np.all(v >= v_target - TOL), (v, v_target)
    # without the weight the speed has no value and the QoS takes what is left
    p0 = plan(airspeed_problem(n, usable), PlanCache())
    assert np.all(p0.tee[:, 0] < v_target - 2 * TOL)


def test_a_distance_ended_stage_in_wind_flies_the_least_energy_per_metre() -> None:
    """A stage that ends on distance, flown now at 20 m/s into a 6 m/s head wind: the
    planner (max_endurance: the least energy) picks the speed minimising P(V)/(V − w),
    an analytic minimisation, not the minimum-power speed."""
    w, v_now = 6.0, HI
    n = 8
    base = float(power_w(v_now))
    a, b = speed_cover.distance_term(delta_from(v_now), LO, HI, v_ref_mps=v_now,
                                     wind_mps=w, base_w=(base, base))
    term = SpeedPower(0, a, b, np.ones(n))
    prob = airspeed_problem(n, 1e6, term, v_now=v_now, mode=PlanMode.MAX_ENDURANCE)
    p = plan(prob, PlanCache())
    best = minimize_scalar(lambda x: float(power_w(x)) / (x - w), bounds=(LO, HI),
                           method="bounded", options={"xatol": 1e-6}).x
    assert best > V_MIN_POWER + 1.0  # the wind moves the best speed up
    assert np.all(np.abs(p.tee[:, 0] - best) <= TOL), (p.tee[:, 0], best)


def test_the_rate_limit_holds_between_steps() -> None:
    """From 20 m/s towards the minimum-power speed at 0.5 m/s a step: never faster."""
    n = 16
    usable = 100.0 + 30.0 * n * (float(power_w(V_MIN_POWER)) + 2.0 + 0.8 * 4.0)
    p = plan(airspeed_problem(n, usable, v_now=HI, rate=0.5), PlanCache())
    v = np.concatenate(([HI], p.tee[:, 0]))
    assert np.all(np.abs(np.diff(v)) <= 0.5 + 1e-6), np.diff(v)
    assert float(v[-1]) < HI - 3.0  # it does slow down


def _turn_need_m(v: float, bank_deg: float, vmin: float | None) -> float:
    """An independent statement of the turn a bank flies (ArduPlane's stall prevention,
    docs/ardupilot.md row: the forced roll's limits)."""
    bank = bank_deg
    if vmin is not None:
        lf = v / vmin
        stall = 25.0 if lf <= 1.0 else max(25.0, math.degrees(math.acos(1.0 / lf ** 2)))
        bank = min(bank, stall)
    return (1.5 * v) ** 2 / (9.80665 * math.tan(math.radians(bank)))


@pytest.mark.parametrize("bank_deg", [45.0, 35.0])
def test_the_bank_limit_and_stall_prevention_bound_the_airspeed(bank_deg: float) -> None:
    """docs/ardupilot.md row: the forced roll's limits. The ellipse's tightest turn (81.7 m:
    140²/240) at 1.5 × airspeed: the bank limit caps the speed, stall prevention near
    AIRSPEED_MIN (13 m/s) raises the least; each end where the turn just fits."""
    radius = 140.0 ** 2 / 240.0
    lim = speed_cover.turn_limited_airspeed(12.0, 22.0, radius_m=radius,
                                            bank_limit_deg=bank_deg, airspeed_min_mps=13.0,
                                            groundspeed_factor=1.5)
    assert lim is not None
    mid = 15.0
    assert _turn_need_m(mid, bank_deg, 13.0) < radius
    hi = brentq(lambda v: _turn_need_m(v, bank_deg, 13.0) - radius, mid, 22.0)
    lo = brentq(lambda v: _turn_need_m(v, bank_deg, 13.0) - radius, 13.01, mid)
    assert lim[1] == pytest.approx(hi, abs=0.05)
    assert lim[0] == pytest.approx(lo, abs=0.05)
    # without stall prevention only the bank limit applies: the least speed is the box's
    free = speed_cover.turn_limited_airspeed(12.0, 22.0, radius_m=radius,
                                             bank_limit_deg=bank_deg, airspeed_min_mps=None,
                                             groundspeed_factor=1.5)
    assert free is not None
    assert free[0] == 12.0


def test_the_planner_keeps_to_the_turn_limited_bound() -> None:
    """A value weight pulls the speed up; the turn-limited upper bound holds it."""
    n = 6
    radius = 140.0 ** 2 / 240.0
    lim = speed_cover.turn_limited_airspeed(LO, HI, radius_m=radius, bank_limit_deg=35.0,
                                            airspeed_min_mps=13.0, groundspeed_factor=1.5)
    assert lim is not None
    assert lim[1] < HI - 1.0
    prob = airspeed_problem(n, 1e6, qos_weight=0.0, speed_weight=1.0)
    bounded = PlanningProblem(**{
        **{f: getattr(prob, f) for f in (
            "step_s", "qos", "flight_energy_j", "cumulative_std_j", "usable_energy_j",
            "reserve_j", "z_alpha", "power_tables", "tee_now", "qos_now", "change_penalty",
            "speed_power", "time_limit_s")},
        "tee": TeeVariables(prob.tee.names, np.full((n, 1), lim[0]), np.full((n, 1), lim[1]),
                            prob.tee.max_change_per_step, prob.tee.weights,
                            prob.tee.sensitivity_w_per_unit, prob.tee.nominal)})
    p = plan(bounded, PlanCache())
    assert np.all(p.tee[:, 0] <= lim[1] + 1e-9)
    assert np.all(p.tee[:, 0] >= lim[1] - 1e-3)


def test_the_cut_form_flies_the_minimum_power_speed_too() -> None:
    """A survey that may be cut (the fly-fraction form, docs/algorithm.md §3), short of
    energy: the steps it flies are at the minimum-power speed (the perspective epigraph),
    and the plan's energy counts the curve at that speed."""
    n = 12
    cut = np.arange(n) < 8
    usable = 100.0 + 30.0 * n * (float(power_w(V_MIN_POWER)) + 2.0 + 0.8 * 2.0)
    prob = airspeed_problem(n, usable, cuttable=cut, recourse_steps=1)
    assert prob.cut_form
    p = plan(prob, PlanCache())
    assert p.status is PlanStatus.OPTIMAL
    assert p.fly_fraction is not None
    flown = p.fly_fraction > 0
    assert np.all(np.abs(p.tee[flown, 0] - V_MIN_POWER) <= TOL), p.tee[:, 0]
    true = p.fly_fraction * 30.0 * (power_w(p.tee[:, 0]) + 2.0 + 0.8 * p.qos[:, 0])
    assert np.all(p.energy_j >= true - 1e-6)


def _curve(v_ref: float, segments: int) -> CurveEstimate:
    """A learnt curve of C3, C1, C0 (at ``v_ref``'s features) with a small covariance."""
    s = np.array([(v_ref / V_REF) ** 3, V_REF / v_ref, 1.0])
    return CurveEstimate(0.0, v_ref, np.array([C3, C1, C0]) * s, np.eye(3) * 0.04, segments)


def _short_of_energy(req: PlanRequest, flight_w: float) -> PlanRequest:
    """The request with a flight power of ``flight_w`` (the engine here has had no battery
    sample: its estimate is zero)."""
    prob = dataclasses.replace(req.problem, flight_energy_j=req.problem.step_s * flight_w)
    return dataclasses.replace(req, problem=prob)


def test_the_request_carries_the_airspeed_and_the_guidance_sends_the_plan_s() -> None:
    """docs/ardupilot.md row: GUIDED_CHANGE_SPEED. With a curve of three segments or more
    the problem has the airspeed column within the tunable's bounds (14-20 m/s, the survey's
    upper end lowered by its tightest turn at 45°, 18.9 m/s), a short pack slows it, and
    the engine's guidance sends the plan's airspeed at the tunable's rate; without a curve
    (or with two segments) there is no column, and the cruise is flown. The same request
    with a full pack keeps the cruise (airspeed has no value of its own)."""
    src = (REPO / "missions" / "agriculture-airspeed.yaml").read_text()
    e = _engine_at(parse_mission(src), 80.0)
    assert e.plan_inputs(0.0).airspeed_curve is None  # the manoeuvre has not flown
    # the curve as if learnt (given below), and no manoeuvre left to fly
    e = _engine_at(parse_mission(src.replace("    identify_airspeed:", "    # ")), 80.0)
    inputs = e.plan_inputs(0.0)
    bare = build_request(e.plan_mission, e.table, inputs)
    assert AIRSPEED_TEE not in bare.tee_names
    few = build_request(e.plan_mission, e.table,
                        dataclasses.replace(inputs, airspeed_curve=_curve(16.0, 2)))
    assert AIRSPEED_TEE not in few.tee_names
    req = _short_of_energy(build_request(
        e.plan_mission, e.table, dataclasses.replace(inputs, airspeed_curve=_curve(16.0, 4))),
        100.0)
    j = req.tee_names.index(AIRSPEED_TEE)
    prob = req.problem
    survey = np.array([st.name == "survey" for st in req.stage_of])
    assert np.all(prob.tee.lower[:, j] >= 14.0 - 1e-9)
    assert np.all(prob.tee.upper[survey, j] == pytest.approx(18.9, abs=0.05))
    assert np.all(prob.tee.upper[~survey, j] == 20.0)  # a line: no turn to fly
    assert len(prob.speed_power) == 2  # the survey's time, the landing's distance
    p = e.solve(prob)
    assert p.status is PlanStatus.OPTIMAL
    v = p.tee[:, j]
    assert float(v[survey].mean()) < 16.0 - 1.0, v  # short of energy: slower
    e.apply_plan(0.0, req, p)
    cmd = e.guidance(0.0)
    assert cmd is not None
    assert cmd.airspeed_mps == pytest.approx(float(v[0]))
    assert cmd.airspeed_accel_mps2 == 0.5
    full = _short_of_energy(req, 60.0)
    assert np.allclose(e.solve(full.problem).tee[:, j], 16.0, atol=1e-3)


def test_the_manoeuvre_s_speeds_are_not_the_plan_s_nor_the_horizon_s() -> None:
    """While the manoeuvre flies a speed, it is commanded whatever the plan's target, the
    planner gets no curve, and the horizon (``manoeuvre=False``) times the later stages at
    the cruise, not at the manoeuvre's speed, which ends with its stage (the first version
    of this code timed the landing at 19 m/s while that leg flew, and on the
    agriculture-airspeed reference flight cut the survey 8 s later); after it, the plan's."""
    src = (REPO / "missions" / "agriculture-airspeed.yaml").read_text()
    e = _engine_at(parse_mission(src), 80.0)
    ident, stage = e.airspeed_ident, e.stage
    ident.start_if_ready(130.0, True, e.estimator.model)
    plan_target = {AIRSPEED_TEE: 15.2}
    t_leg = 130.0 + 3 * 150.0 - 10.0  # the 19 m/s leg
    assert ident.commanded_mps(t_leg, stage, plan_target) == 19.0
    assert ident.commanded_mps(t_leg, stage, plan_target, manoeuvre=False) is None
    assert ident.planning_curve(t_leg) is None
    t_after = 130.0 + 3 * 150.0 + 5.0
    assert ident.commanded_mps(t_after, stage, plan_target) == 15.2
    assert ident.commanded_mps(t_after, stage, plan_target, manoeuvre=False) == 15.2
    assert ident.commanded_mps(t_after, stage, {}) == 16.0  # no plan target: the cruise
    assert ident.planning_curve(t_after) is not None


def test_the_wind_raises_the_least_airspeed_by_the_ground_speed_floor() -> None:
    """A head wind in the worst direction must leave GROUND_SPEED_FLOOR_MPS of ground
    speed: at 12 m/s of wind the survey's least airspeed is 16 m/s, not the tunable's 14;
    the landing's line (no turn) keeps the tunable's 20 m/s at the top."""
    m = parse_mission((REPO / "missions" / "agriculture-airspeed.yaml").read_text())
    survey, landing = m.stages
    calm = airspeed_bounds(m, survey, bank_limit_deg=45.0, wind_mps=0.0, cruise_mps=16.0)
    assert calm == pytest.approx((14.0, 18.9), abs=0.05)
    windy = airspeed_bounds(m, landing, bank_limit_deg=45.0, wind_mps=12.0, cruise_mps=16.0)
    assert windy == pytest.approx((12.0 + speed_cover.GROUND_SPEED_FLOOR_MPS, 20.0))

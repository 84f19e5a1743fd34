"""Layer 2: the whole core (engine: estimator + planner + guidance) in closed loop with the
kinematic aircraft of draft eq. 1 and a synthetic battery, lockstep and seeded."""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from emplan_mav.core.assembly import battery_params
from emplan_mav.core.engine import MissionEngine
from emplan_mav.core.evaluation import score, variable_weights
from emplan_mav.core.events import MissionComplete, StageChanged, StageCut
from emplan_mav.core.guidance.frames import LocalFrame
from emplan_mav.core.guidance.kinematic import KinematicParams, _rk4_kinematic, ground_velocity
from emplan_mav.core.maths import G_MPS2
from emplan_mav.core.mission import Mission, parse_mission
from emplan_mav.core.planner.fly_fraction import recourse_shortfall_j
from emplan_mav.core.planning import DESCENT_CREDIT, guard_window_s
from emplan_mav.core.policies import Policy
from emplan_mav.core.records import AttitudeRecord, BatteryRecord, NavRecord, WindRecord

REPO = Path(__file__).resolve().parents[1]


def _mission(survey_s: float, capacity_mah: float, *, bias_walk: float | None = None,
             capacity_std: float | None = None, big_payload: bool = False) -> Mission:
    text = (REPO / "missions" / "agriculture.yaml").read_text()
    if big_payload:  # an AGX-class board: compute is about a quarter of the power
        assert "power_w: [4.80, 5.90, 7.10, 8.40, 9.80]" in text
        text = text.replace("power_w: [4.80, 5.90, 7.10, 8.40, 9.80]",
                            "power_w: [14.4, 17.7, 21.3, 25.2, 29.4]")
    if capacity_std is not None:  # a pack whose capacity was measured
        text = text.replace("  reserve_fraction: 0.20\n",
                            f"  reserve_fraction: 0.20\n  capacity_std_fraction: {capacity_std}\n")
    if bias_walk is not None:  # the synthetic battery's power level is steady
        assert "bias_walk_w_per_sqrt_s: 0.22" in text
        text = text.replace("bias_walk_w_per_sqrt_s: 0.22", f"bias_walk_w_per_sqrt_s: {bias_walk}")
    assert "end: {duration_s: 1800}" in text
    assert "capacity_mah: 5000" in text
    text = text.replace("end: {duration_s: 1800}", f"end: {{duration_s: {survey_s:g}}}")
    text = text.replace("capacity_mah: 5000", f"capacity_mah: {capacity_mah:g}")
    return parse_mission(text, source="test")


@dataclass
class Flight:
    engine: MissionEngine
    events: list[object]
    qos_log: list[tuple[float, float]]
    crosstrack: list[tuple[float, str, float]]
    energy_used_j: float
    t_end_s: float
    #: (t, the reserve guard's recourse shortfall) at each planning instant
    recourse: list[tuple[float, float]] = dataclasses.field(default_factory=list)


def _fly(mission: Mission, *, wind_ne: tuple[float, float], max_t_s: float,
         seed: int = 1, policy: Policy = "mpc", solver_fails: bool = False) -> Flight:
    """10 Hz lockstep: kinematic aircraft, battery power = flight(turn) + g(QoS) + noise."""
    rng = np.random.default_rng(seed)
    engine = MissionEngine(mission, policy=policy)
    pack = battery_params(mission.battery)
    frame = LocalFrame(mission.origin.lat_deg, mission.origin.lon_deg, mission.origin.alt_amsl_m)
    kp = KinematicParams(airspeed_mps=mission.vehicle.airspeed_mps, wind_n_mps=wind_ne[0],
                         wind_e_mps=wind_ne[1])
    x = np.array([-400.0, 300.0, 0.0, 0.0])
    dt = 0.1
    t = 0.0
    used = 0.0
    events: list[object] = []
    qos_log: list[tuple[float, float]] = []
    xtrack: list[tuple[float, str, float]] = []
    roll_cmd = 0.0
    wind_from = math.atan2(-wind_ne[1], -wind_ne[0])
    events += engine.activate(t)
    recourse: list[tuple[float, float]] = []
    k = 0
    while t < max_t_s and not engine.complete:
        vel = ground_velocity(x, kp)
        lat, lon, alt = frame.to_geodetic(np.array([x[0], x[1], -80.0]))
        events += engine.on_nav(NavRecord(t, lat, lon, alt, 80.0, float(vel[0]), float(vel[1]),
                                          0.0))
        engine.on_attitude(AttitudeRecord(t, float(x[3]), 0.0, float(x[2])))
        if k % 5 == 0:
            engine.on_wind(WindRecord(t, wind_from, math.hypot(*wind_ne)))
        # battery: level flight 80 W, induced power rises with the load factor squared
        n_load = 1.0 / math.cos(float(x[3]))
        qos = engine.qos_now()
        g = engine.table.power_w(np.array([qos["detector.fps"]]))
        power = 55.0 + 25.0 * n_load**2 + g
        used += power * dt
        if k % 2 == 0:  # 5 Hz BATTERY_STATUS
            # a LiPo pack: the open-circuit curve of the battery model, 45 mOhm
            soc = max(1.0 - used / mission.battery.capacity_j, 0.0)
            v = pack.ocv_v(soc) - 0.045 * power / 15.5
            meas = power + rng.normal(0.0, 2.0)
            events += engine.on_battery(BatteryRecord(t, v, meas / v, None, used))
        if engine.planning_due(t):
            if policy == "greedy":
                events += engine.greedy_step(t)
            else:
                request = engine.plan_request(t)
                recourse.append((t, recourse_shortfall_j(request.problem)))
                # a solver that times out on every plan hands back nothing
                plan_ = None if solver_fails else engine.solve(request.problem)
                events += engine.apply_plan(t, request, plan_)
        cmd = engine.guidance(t)
        if cmd is not None:
            roll_cmd = cmd.roll_rad
            if k % 10 == 0:
                qos_log.append((t, engine.qos_now()["detector.fps"]))
                xtrack.append((t, cmd.stage, cmd.crosstrack_m))
        x = _rk4_kinematic(x, roll_cmd, dt, kp)
        t += dt
        k += 1
    return Flight(engine, events, qos_log, xtrack, used, t, recourse)


def test_mission_flies_all_stages_and_converges() -> None:
    m = _mission(survey_s=600.0, capacity_mah=5000.0)
    f = _fly(m, wind_ne=(3.0, -2.0), max_t_s=1500.0)
    kinds = [type(e).__name__ for e in f.events]
    assert "StageChanged" in kinds
    assert isinstance(f.events[-1], MissionComplete)
    survey = [abs(d) for t, s, d in f.crosstrack if s == "survey" and t > 200.0]
    assert survey, "no survey samples after convergence"
    assert float(np.sqrt(np.mean(np.square(survey)))) < 3.0
    # plenty of energy: the planner keeps the detector at its maximum in the survey
    survey_qos = [q for t, q in f.qos_log if 60.0 < t < 550.0]
    assert min(survey_qos) == 10.0
    # landing stage bound (eq. 14): at most 4 FPS
    changed = next(e for e in f.events if isinstance(e, StageChanged))
    landing_qos = [q for t, q in f.qos_log if t > changed.t_s + 1.0]
    assert landing_qos
    assert max(landing_qos) <= 4.0



@pytest.mark.parametrize("bank_deg", [30.0, 45.0, 60.0])
def test_course_command_carries_the_missions_bank_as_a_lateral_acceleration(
        bank_deg: float) -> None:
    """docs/ardupilot.md row: GUIDED_CHANGE_HEADING param3. The command's limit is
    g·tan(bank_limit) of the mission: sent as param3, ArduPlane's atan(param3/g) gives back
    the mission's bank."""
    m = _mission(survey_s=600.0, capacity_mah=5000.0)
    m = dataclasses.replace(m, vehicle=dataclasses.replace(m.vehicle, bank_limit_deg=bank_deg))
    engine = MissionEngine(m)
    frame = LocalFrame(m.origin.lat_deg, m.origin.lon_deg, m.origin.alt_amsl_m)
    engine.activate(0.0)
    lat, lon, alt = frame.to_geodetic(np.array([-400.0, 300.0, -80.0]))
    engine.on_nav(NavRecord(0.0, lat, lon, alt, 80.0, 16.0, 0.0, 0.0))
    engine.on_attitude(AttitudeRecord(0.0, 0.0, 0.0, 0.0))
    cmd = engine.guidance(0.0)
    assert cmd is not None
    assert cmd.lateral_accel_limit_mps2 == pytest.approx(G_MPS2 * math.tan(math.radians(bank_deg)))
    assert math.degrees(math.atan(cmd.lateral_accel_limit_mps2 / G_MPS2)) == pytest.approx(
        bank_deg)


def test_tight_budget_lowers_qos_and_keeps_reserve() -> None:
    """A pack 1 % too small for the static maximum-QoS mission: the plan lowers the frame
    rate and keeps the reserve, where the static mission eats into it."""
    survey_s = 900.0
    kw = {"bias_walk": 0.1, "capacity_std": 0.01, "big_payload": True}
    probe = _fly(_mission(survey_s, 5000.0, **kw), wind_ne=(2.0, 0.0),  # type: ignore[arg-type]
                 max_t_s=2000.0, policy="static")
    need_wh = probe.energy_used_j / 3600.0
    capacity_mah = 0.99 * need_wh / 0.8 / 14.8 * 1000.0  # reserve 20 %, nominal 14.8 V
    m = _mission(survey_s, capacity_mah, **kw)  # type: ignore[arg-type]
    reserve_j = m.battery.reserve_j
    cap = m.battery.capacity_j
    static = _fly(m, wind_ne=(2.0, 0.0), max_t_s=2000.0, policy="static")
    planned = _fly(m, wind_ne=(2.0, 0.0), max_t_s=2000.0)
    assert isinstance(planned.events[-1], MissionComplete)
    assert cap - static.energy_used_j < reserve_j, "scenario must be tight for static QoS"
    assert cap - planned.energy_used_j >= reserve_j
    qs = [q for _, q in planned.qos_log]
    assert min(qs) < 10.0
    # integer QoS: whole frames per second only
    assert all(q == int(q) for q in qs)
    # the planner does not throw value away: some survey time is flown above the minimum
    assert max(q for t, q in planned.qos_log if t < survey_s) > 2.0


def test_checkpoint_round_trip_resumes_state() -> None:
    m = _mission(survey_s=300.0, capacity_mah=5000.0)
    f = _fly(m, wind_ne=(0.0, 0.0), max_t_s=120.0)
    data = json.loads(json.dumps(f.engine.checkpoint(), allow_nan=False))  # as the daemon
    fresh = MissionEngine(m)
    fresh.restore(data)
    a = f.engine.status(f.t_end_s)
    b = fresh.status(f.t_end_s)
    assert b.stage == a.stage
    assert b.qos == a.qos
    assert b.flight_power_w == pytest.approx(a.flight_power_w, rel=1e-9)
    # the battery filter too: what it counted and learnt, not a pack re-read from a voltage
    assert b.usable_energy_j == pytest.approx(a.usable_energy_j, rel=1e-9)
    assert b.usable_std_j == pytest.approx(a.usable_std_j, rel=1e-9)
    assert b.capacity_factor_std == pytest.approx(a.capacity_factor_std, rel=1e-9)
    assert a.capacity_factor_std < m.battery.capacity_std_fraction
    # a checkpoint from before the battery filter was kept still restores (filter afresh)
    legacy = {k: v for k, v in data.items() if k != "battery"}
    old = MissionEngine(m)
    old.restore(legacy)
    assert old.status(f.t_end_s).stage == a.stage
    other = _mission(survey_s=300.0, capacity_mah=5000.0)
    other = parse_mission((REPO / "missions" / "search-and-relay.yaml").read_text(),
                          source="x")
    with pytest.raises(ValueError, match="mission"):
        MissionEngine(other).restore(data)


def test_a_mission_swapped_in_flight_keeps_the_pack_it_flies_on() -> None:
    """A mission uploaded in flight that declares the same pack keeps the battery filter:
    the pack is the one flying, and re-reading its state of charge from a loaded voltage
    would forget what was counted and learnt (the capacity, the resistance). One that
    declares another pack starts its filter afresh."""
    m = _mission(survey_s=300.0, capacity_mah=5000.0)
    f = _fly(m, wind_ne=(0.0, 0.0), max_t_s=120.0)
    e = f.engine
    before = e.status(f.t_end_s)
    assert before.capacity_factor_std < m.battery.capacity_std_fraction  # it has learnt
    e.request_swap(_mission(survey_s=600.0, capacity_mah=5000.0), now=True)
    e._swap(f.t_end_s)
    after = e.status(f.t_end_s)
    assert after.usable_energy_j == pytest.approx(before.usable_energy_j, rel=1e-12)
    assert after.usable_std_j == pytest.approx(before.usable_std_j, rel=1e-12)
    assert after.capacity_factor_std == pytest.approx(before.capacity_factor_std, rel=1e-12)
    e.request_swap(_mission(survey_s=600.0, capacity_mah=4000.0), now=True)
    e._swap(f.t_end_s)
    assert e.battery.state() is None  # another pack: waiting for its first voltage


def test_a_checkpoint_before_the_first_sample_is_strict_json_and_restores() -> None:
    """After a mission swap the battery filter starts afresh, with no state of charge until
    the next voltage, and the daemon writes its checkpoint at once, as strict JSON (no NaN).
    Until session 12 the unknown state of charge (and the estimator's missing time) went in
    as NaN, that write failed, and a daemon killed just after a swap restarted from the
    previous mission's checkpoint (``test_daemon_sitl``'s SIGKILL test, on CI)."""
    m = _mission(survey_s=300.0, capacity_mah=5000.0)
    e = MissionEngine(m)
    e.activate(0.0)
    data = json.loads(json.dumps(e.checkpoint(), allow_nan=False))
    assert data["battery"]["x"][0] is None
    assert data["estimator"]["t_s"] is None
    fresh = MissionEngine(m)
    fresh.restore(data)
    assert fresh.battery.state() is None  # still waiting for its first voltage
    assert fresh.checkpoint() == data
    older = {**data, "estimator": {**data["estimator"], "t_s": math.nan}}
    MissionEngine(m).restore(older)  # the estimator's time as checkpoints had it until now


def _engine_at(m: Mission, alt_m: float,
               wind_ne: tuple[float, float] | None = None) -> MissionEngine:
    """An engine activated at t = 0 over the origin at ``alt_m``, in ``wind_ne`` if given."""
    e = MissionEngine(m)
    e.activate(0.0)
    frame = LocalFrame(m.origin.lat_deg, m.origin.lon_deg, m.origin.alt_amsl_m)
    lat, lon, alt = frame.to_geodetic(np.array([0.0, 0.0, -alt_m]))
    e.on_nav(NavRecord(0.0, lat, lon, alt, alt_m, 16.0, 0.0, 0.0))
    if wind_ne is not None:
        e.on_wind(WindRecord(0.0, math.atan2(-wind_ne[1], -wind_ne[0]), math.hypot(*wind_ne)))
    return e


def test_climb_is_charged_ahead() -> None:
    m = _mission(survey_s=300.0, capacity_mah=5000.0)
    e = _engine_at(m, 20.0)
    prob = e.make_problem(0.0)
    mass = m.vehicle.mass_kg
    assert mass is not None
    climb = mass * G_MPS2 * (80.0 - 20.0) / 0.45
    base = e.estimator.estimate(0.0).predict_steps(m.planner.horizon_step_s, 2)[0][1]
    assert prob.flight_energy_j[0] == pytest.approx(base + climb, rel=0.05)


def test_a_plan_adopted_after_a_stage_change_keeps_its_requests_tee_columns() -> None:
    """A plan's TEE columns are the tunables of the request it was solved for. The stage
    can change while the plan is solved (the daemon solves in a worker thread): the survey's
    request has the survey's a_m and b_m, the landing's path has none. Until this test, the
    engine named the columns after the stages flown when the plan came back (none here), so
    the plan's a_m and b_m were dropped, and misnamed when a later path had tunables."""
    m = _mission(survey_s=300.0, capacity_mah=5000.0)
    e = _engine_at(m, 80.0)
    request = e.plan_request(0.0)
    assert request.tee_names == ("survey.a_m", "survey.b_m")
    plan = e.solve(request.problem)
    lat, lon, alt = e.frame.to_geodetic(np.array([0.0, 0.0, -80.0]))
    events = e.on_nav(NavRecord(301.0, lat, lon, alt, 80.0, 16.0, 0.0, 0.0))
    assert [type(ev) for ev in events] == [StageChanged]
    assert e.stage.name == "landing"
    e.apply_plan(301.0, request, plan)
    saved = e.checkpoint()["plan"]
    assert saved["tee_names"] == ["survey.a_m", "survey.b_m"]
    assert np.asarray(saved["tee"]).shape[1] == 2


def test_descent_is_credited_and_a_reach_is_timed_in_the_wind() -> None:
    """The landing (a line from 80 m down to 40 m, flown east) is credited DESCENT_CREDIT
    m·g·Δh for its descent, and timed by ``horizon.reach_time_s`` from the survey's lap
    (tests/test_horizon_reach.py has the analytic cases): a wind from the west shortens
    it, one from the east lengthens it."""
    m = _mission(survey_s=300.0, capacity_mah=5000.0)
    mass = m.vehicle.mass_kg
    assert mass is not None

    def landing(wind_ne: tuple[float, float]) -> tuple[float, float, float]:
        e = _engine_at(m, 80.0, wind_ne)
        times = e._remaining_stage_times_s(0.0)
        request = e.plan_request(0.0)
        prob = request.problem
        k = next(k for k, st in enumerate(request.stage_of) if st.name == "landing")
        base = e.estimator.estimate(0.0).predict_cumulative(np.cumsum(prob.step_s))[0]
        return times[1][1], prob.flight_energy_j[k], base[k] - (base[k - 1] if k else 0.0)

    calm, e_calm, base_calm = landing((0.0, 0.0))
    assert 0.0 < calm < (700.0 - 30.0) / m.vehicle.airspeed_mps  # joins the line midway
    assert landing((0.0, 6.0))[0] < calm < landing((0.0, -6.0))[0]
    # the 40 m descent is credited to the landing's first step
    assert e_calm == pytest.approx(max(base_calm - DESCENT_CREDIT * mass * G_MPS2 * 40.0, 0.0),
                                   rel=0.02)


def test_the_status_counts_the_climbs_and_descents_to_come_as_the_planner_does() -> None:
    """The status's energy to the end (E_END_WH, the margin) is the planner's: from 40 m,
    the survey's climb to 80 m is still to pay and the landing's descent still to credit;
    from 80 m, only the credit."""
    m = _mission(survey_s=300.0, capacity_mah=5000.0)
    mass = m.vehicle.mass_kg
    assert mass is not None

    def flown(alt_m: float) -> MissionEngine:  # 30 s at 90 W: a flight power to predict
        e = _engine_at(m, alt_m)
        for k in range(31):
            e.on_battery(BatteryRecord(float(k), 15.0, 6.0, energy_consumed_j=90.0 * k))
        return e

    low, high = flown(40.0).status(30.0), flown(80.0).status(30.0)
    climb = mass * G_MPS2 * 40.0 / 0.45
    assert low.predicted_to_end_j - high.predicted_to_end_j == pytest.approx(climb, rel=1e-6)
    flat = flown(80.0)
    est = flat.estimator.estimate(30.0)
    remaining = sum(d for _, d in flat._remaining_stage_times_s(30.0))
    assert high.predicted_to_end_j == pytest.approx(
        est.predict_energy_j(remaining)[0] + flat.compute_power_w() * remaining
        - DESCENT_CREDIT * mass * G_MPS2 * 40.0, rel=1e-6)


def test_static_and_greedy_baselines() -> None:
    survey_s = 600.0
    m = _mission(survey_s, 5000.0)
    static = _fly(m, wind_ne=(2.0, 0.0), max_t_s=1200.0, policy="static")
    assert isinstance(static.events[-1], MissionComplete)
    fps = [q for t, q in static.qos_log]
    # maximum of each stage's bounds: 10 FPS in the survey, 4 FPS on the landing line
    assert set(fps) <= {10.0, 4.0}
    assert max(q for t, q in static.qos_log if t < survey_s) == 10.0
    # the greedy scheme on a pack that is too small lowers the frame rate
    probe = _fly(_mission(survey_s, 5000.0, bias_walk=0.1), wind_ne=(2.0, 0.0),
                 max_t_s=1200.0, policy="static")
    cap_mah = 0.9 * probe.energy_used_j / 3600.0 / 0.8 / 14.8 * 1000.0
    greedy = _fly(_mission(survey_s, cap_mah, bias_walk=0.1), wind_ne=(2.0, 0.0),
                  max_t_s=1200.0, policy="greedy")
    assert min(q for _, q in greedy.qos_log) < 10.0


def test_mission_value_scoring() -> None:
    m = _mission(600.0, 5000.0)
    t = [0.0, 300.0, 600.0]
    full = score(m, t, {"detector.fps": [10, 10, 10]}, 600.0)
    low = score(m, t, {"detector.fps": [2, 2, 2]}, 600.0)
    half = score(m, t, {"detector.fps": [10, 2, 2]}, 600.0)
    w = variable_weights(m)
    share = w["detector.fps"] / sum(abs(x) for x in w.values())
    assert full.value == pytest.approx(share)
    assert low.value == pytest.approx(0.0)
    assert half.value == pytest.approx(share / 2)
    # the survey tunables score only while the survey path is flown
    flown = score(m, t, {"survey.a_m": [240, 240, 240]}, 600.0, ["survey", "approach", "x"])
    assert flown.value == pytest.approx(0.5 * w["survey.a_m"] / sum(w.values()))


@functools.cache
def _static_energy_j(survey_s: float) -> float:
    """The energy the static mission (survey of ``survey_s``, 2 m/s wind) draws: the probe
    the reserve-guard tests size their too-small pack from (flown once for both)."""
    return _fly(_mission(survey_s, 5000.0, bias_walk=0.1), wind_ne=(2.0, 0.0),
                max_t_s=2000.0, policy="static").energy_used_j


def test_reserve_guard_cuts_the_survey_short() -> None:
    """A pack far too small for the mission: even the minimum-energy plan cannot finish the
    survey, so the engine ends it early and flies the landing with the reserve intact."""
    survey_s = 900.0
    capacity_mah = 0.75 * _static_energy_j(survey_s) / 3600.0 / 0.8 / 14.8 * 1000.0
    m = _mission(survey_s, capacity_mah, bias_walk=0.1)
    planned = _fly(m, wind_ne=(2.0, 0.0), max_t_s=2000.0)
    cuts = [e for e in planned.events if isinstance(e, StageCut)]
    assert len(cuts) == 1
    assert cuts[0].stage == "survey"
    assert cuts[0].t_s < survey_s
    assert isinstance(planned.events[-1], MissionComplete)
    assert planned.engine.stages_cut == 1
    assert m.battery.capacity_j - planned.energy_used_j >= m.battery.reserve_j


def test_reserve_guard_cuts_within_its_window_when_every_solve_times_out() -> None:
    """The guard needs no solver: with every plan late (the previous plan, then minimum
    QoS), it still ends the survey, within its window of the first instant at which flying
    the window at least energy and then landing stopped fitting, and the reserve holds."""
    survey_s = 900.0
    capacity_mah = 0.75 * _static_energy_j(survey_s) / 3600.0 / 0.8 / 14.8 * 1000.0
    m = _mission(survey_s, capacity_mah, bias_walk=0.1)
    f = _fly(m, wind_ne=(2.0, 0.0), max_t_s=2000.0, solver_fails=True)
    cuts = [e for e in f.events if isinstance(e, StageCut)]
    assert len(cuts) == 1
    assert not cuts[0].planned
    assert cuts[0].stage == "survey"
    first_short = next(t for t, short in f.recourse if short > 0)
    # the last passing check, one period before, covered the window from then on
    covered_until = first_short - m.planner.period_s + guard_window_s(m)
    assert first_short <= cuts[0].t_s <= covered_until + 1e-6
    assert isinstance(f.events[-1], MissionComplete)
    assert m.battery.capacity_j - f.energy_used_j >= m.battery.reserve_j


@pytest.mark.parametrize("policy", ["floor", "mpc"])
def test_endurance_flies_the_floor_from_the_start(policy: Policy) -> None:
    """``floor`` (the tables' endurance bound) and ``mpc`` in ``max_endurance`` mode fly
    minimum QoS and the least-power ellipse from t = 0, before any plan; ``static`` flies
    maximum QoS at the nominal ellipse."""
    m = parse_mission((REPO / "missions" / "endurance-jetson.yaml").read_text(), source="test")
    engine = MissionEngine(m, policy=policy)
    assert engine.qos_now() == {"detector.fps": 2.0}
    # energy_w_per_unit < 0 for both semi-axes: the largest ellipse costs least
    assert engine.steering.tee_target == {"survey.a_m": 240.0, "survey.b_m": 170.0}
    static = MissionEngine(m, policy="static")
    assert static.qos_now() == {"detector.fps": 10.0}
    assert static.steering.tee_target == {"survey.a_m": 220.0, "survey.b_m": 160.0}
    # a finish_mission mission is not affected: mpc starts at the QoS defaults
    agri = MissionEngine(_mission(600.0, 5000.0), policy="mpc")
    assert agri.qos_now() == {"detector.fps": 10.0}


def test_endurance_gains_from_the_time_to_the_reserve() -> None:
    from emplan_mav.lab.runreport import endurance_gains

    # 100 W against 95 W: the same energy lasts 100/95 as long, 3.16 min more per hour
    figs = {"mpc": {"first_stage_power_w": 95.5}, "static": {"first_stage_power_w": 100.0},
            "floor": {"first_stage_power_w": 95.0}}
    g = endurance_gains(figs)
    assert g["gain_min_per_h"] == pytest.approx(60.0 * (100.0 / 95.5 - 1.0))
    assert g["bound_gain_min_per_h"] == pytest.approx(60.0 * (100.0 / 95.0 - 1.0))
    assert g["fraction_of_bound"] == pytest.approx((100.0 / 95.5 - 1.0) / (100.0 / 95.0 - 1.0))
    assert endurance_gains({"mpc": {"first_stage_power_w": 95.0}})["gain_min_per_h"] is None


def test_max_endurance_loiters_until_the_reserve_then_lands() -> None:
    """max_endurance: the loiter (longer than the pack lasts) is ended by the reserve guard,
    the landing is flown and the reserve is intact; the loiter lasts most of what the pack
    allows at the floor's power (not ended early out of caution alone)."""
    m = parse_mission((REPO / "missions" / "endurance-jetson.yaml").read_text(), source="test")
    f = _fly(m, wind_ne=(2.0, 0.0), max_t_s=3000.0)
    cuts = [e for e in f.events if isinstance(e, StageCut)]
    assert len(cuts) == 1
    assert cuts[0].stage == "loiter"
    assert isinstance(f.events[-1], MissionComplete)
    assert set(q for _, q in f.qos_log) <= {2.0}
    capacity_j = battery_params(m.battery).capacity_j  # the simulated pack's
    left_j = capacity_j - f.energy_used_j
    assert left_j >= m.battery.reserve_j
    # the floor's mean power here is about 84 W (80 W flight + 4.8 W): the pack allows
    # (capacity - reserve) / 84 W of flight; the guard keeps the robust margin on top,
    # z·σ_g·C for the capacity (it does not shrink with the energy left), and lands within
    # two 30 s planning steps of it (one step of granularity, the energy below the cutoff)
    power_w = f.energy_used_j / f.t_end_s
    allowed_s = (capacity_j - m.battery.reserve_j) / power_w
    margin_j = 1.645 * m.battery.capacity_std_fraction * capacity_j
    above_j = left_j - m.battery.reserve_j
    assert margin_j < above_j < margin_j + 2 * 30.0 * power_w, (above_j, margin_j)
    assert f.t_end_s > 0.8 * allowed_s, (f.t_end_s, allowed_s)


def test_a_smart_battery_report_is_used_once_if_it_fits_the_pack() -> None:
    """The engine fuses a smart battery's full-charge capacity only when the mission trusts
    the gauge and the report fits the mission's pack (its cells, within 4 σ of the label,
    the first battery); each outcome is one event, not one per repeat."""
    from emplan_mav.core.events import PackReported
    from emplan_mav.core.records import SmartBatteryRecord

    def report(t: float, mah: float | None = 4550.0, **kw: int) -> SmartBatteryRecord:
        return SmartBatteryRecord(t, kw.get("battery_id", 0), mah, 5000.0, 12,
                                  kw.get("cells", 4), "PK-7")

    plain = MissionEngine(_mission(600.0, 5000.0, capacity_std=0.08))
    [ev] = plain.on_smart_battery(report(1.0))
    assert (ev.used, ev.reason) == (False, "the mission declares no smart battery")
    assert plain.on_smart_battery(report(2.0)) == []  # the same outcome again: no news

    text = (REPO / "missions" / "agriculture.yaml").read_text().replace(
        "  reserve_fraction: 0.20\n", "  reserve_fraction: 0.20\n  capacity_std_fraction: 0.08"
        "\n  smart_battery: {capacity_std_fraction: 0.02}\n")
    e = MissionEngine(parse_mission(text, source="test"))
    refused = [e.on_smart_battery(report(1.0, cells=6)), e.on_smart_battery(report(
        1.5, battery_id=1)), e.on_smart_battery(report(2.0, 3000.0)),
        e.on_smart_battery(report(2.5, None))]
    reasons = [evs[0].reason for evs in refused if isinstance(evs[0], PackReported)]
    assert reasons == ["6 cells in series, the mission's pack has 4", "battery 1, not the first",
                       "3000 mAh is beyond 4 σ of the label's 5000 mAh",
                       "no full-charge capacity"]
    e.on_battery(BatteryRecord(3.0, 16.4, 10.0, energy_consumed_j=0.0))
    assert e.status(3.0).capacity_factor == pytest.approx(1.0)
    [ev] = e.on_smart_battery(report(4.0))
    assert ev.used
    assert ev.capacity_factor == pytest.approx(0.91)
    # a measurement of g/(1 + k), k the current sensor's scale error (prior ±3 %)
    p_gg, p_kk, r = 0.08**2, 0.03**2, 0.02**2
    st = e.status(4.0)
    assert st.capacity_factor == pytest.approx(1.0 + p_gg / (p_gg + p_kk + r) * (0.91 - 1.0))
    assert st.capacity_factor_std == pytest.approx((p_gg - p_gg**2 / (p_gg + p_kk + r)) ** 0.5)
    assert e.on_smart_battery(report(5.0)) == []  # the gauge repeats itself
    [again] = e.on_smart_battery(report(6.0, 4600.0))
    assert (again.used, again.reason) == (False, "a report of this pack was already used "
                                                 "this flight")
    assert e.status(6.0).capacity_factor == st.capacity_factor


def test_the_patterns_period_follows_the_wind_and_the_ellipse() -> None:
    """The engine computes the survey's lap period again only when the ellipse, its
    parameters or the wind changed (guidance asks 25 times a second): each wind, each new
    ellipse and a wind met again give the period the steering function gives for them."""
    from emplan_mav.core.steering import pattern_period_s

    e = MissionEngine(_mission(600, 5000))
    e.activate(0.0)
    path = e.mission.paths["survey"]
    v = e.mission.vehicle.airspeed_mps

    def fresh(wind: np.ndarray) -> float:
        p = pattern_period_s(path, e.tees["survey"], e.steering.params(e.tees["survey"], path), v,
                             wind)
        assert p is not None
        return p

    seen = []
    for k, (speed, a_m) in enumerate([(0.0, None), (8.0, None), (8.0, 260.0), (0.0, None)]):
        if a_m is not None:  # the planner moved the ellipse's semi-axis
            e.steering.tee_now["survey.a_m"] = a_m
        e.on_wind(WindRecord(1.0 + k, math.pi / 2, speed, 0.0))
        want = fresh(np.array([e.view.wind_ne_mps[0], e.view.wind_ne_mps[1]]))
        assert e.estimator.params.period_s == pytest.approx(want, rel=0.03)
        seen.append(e.estimator.params.period_s)
    assert seen[1] > seen[0] * 1.03  # each change was seen
    assert seen[2] != seen[1]

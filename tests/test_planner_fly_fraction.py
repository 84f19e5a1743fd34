"""The survey's end as a decision (planner/fly_fraction.py): analytic optima of the
perspective QP, the recourse row, the least-energy cut, and the solver-free guard figure."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from emplan_mav.core.planner.fly_fraction import recourse_shortfall_j
from emplan_mav.core.planner.mpc import PlanCache, plan, plan_oracle, shift_plan
from emplan_mav.core.planner.problem import (
    PlanningProblem,
    PlanStatus,
    QosVariables,
    TeeVariables,
)


@dataclass(frozen=True, slots=True)
class Table:
    axis_names: tuple[str, ...]
    axes: tuple[np.ndarray, ...]
    values_w: np.ndarray


FLIGHT_W = 10.0
LANDING_J = 2 * 10.0 * (FLIGHT_W + 2.0)  # two 10 s landing steps at q = 0 (g = 2 W)


def survey_problem(spend_j: float, *, time_weight: float, n_survey: int = 10,
                   integer: bool = False, recourse_std_j: float = 0.0, z: float = 0.0,
                   continuation_j: float = LANDING_J, change_penalty: float = 0.0,
                   ) -> PlanningProblem:
    """``n_survey`` cuttable 10 s steps then two 10 s landing steps. One QoS ``rate`` in
    [0, 10] (landing: [0, 0]) costing g = 2 + 0.5·rate W, weight 1; one tunable ``r`` in
    [50, 100] with weight ``time_weight`` and no energy effect, so flying a second at
    r = 100 is worth ``time_weight`` whatever the QoS. ``spend_j`` = usable − reserve."""
    n = n_survey + 2
    lo_q = np.zeros((n, 1))
    hi_q = np.full((n, 1), 10.0)
    hi_q[n_survey:] = 0.0
    qos = QosVariables(("rate",), ("det",), lo_q, hi_q, np.array([1.0]), (integer,),
                       np.array([1.0]))
    flown = np.ones((n, 1))
    flown[n_survey:] = 0.0
    lo_t = np.full((n, 1), 50.0)
    hi_t = np.full((n, 1), 100.0)
    lo_t[n_survey:] = hi_t[n_survey:] = 75.0  # not flown in the landing: pinned
    tee = TeeVariables(("r",), lo_t, hi_t, np.array([np.inf]), np.array([time_weight]),
                       np.zeros(1), np.array([75.0]), flown)
    cut = np.zeros(n, dtype=bool)
    cut[:n_survey] = True
    table = Table(("rate",), (np.linspace(0.0, 10.0, 6),), 2.0 + 0.5 * np.linspace(0, 10, 6))
    return PlanningProblem(
        step_s=np.full(n, 10.0), qos=qos, tee=tee, flight_energy_j=np.full(n, FLIGHT_W * 10),
        cumulative_std_j=np.zeros(n), usable_energy_j=spend_j + 100.0, reserve_j=100.0,
        z_alpha=z, power_tables=(table,), change_penalty=change_penalty, cuttable=cut,
        time_limit_s=10.0,
        recourse_steps=1, continuation_j=continuation_j, recourse_std_j=recourse_std_j)


def flown_s(p: PlanningProblem, fly: np.ndarray) -> float:
    assert p.cuttable is not None
    return float(np.sum(fly[p.cuttable] * p.step_s[p.cuttable]))


def test_qos_worth_more_than_time_flies_high_qos_and_cuts() -> None:
    # 1000 J for the survey: at rate 10 (17 W) a second is worth 1 + 0.5 = 1.5, i.e.
    # 0.088/J; at rate 0 (12 W) 0.5, i.e. 0.042/J: fly rate 10 for 1000/17 s and cut
    p = survey_problem(1000.0 + LANDING_J, time_weight=0.5)
    out = plan(p, PlanCache())
    assert out.status is PlanStatus.OPTIMAL
    assert out.fly_fraction is not None
    assert flown_s(p, out.fly_fraction) == pytest.approx(1000.0 / 17.0, abs=0.05)
    flown = out.fly_fraction[:10] > 0
    np.testing.assert_allclose(out.qos[:10][flown, 0], 10.0, atol=1e-2)
    # flown first, cut once: whole steps, then at most one in part
    assert np.sum((out.fly_fraction[:10] > 1e-3) & (out.fly_fraction[:10] < 1 - 1e-3)) <= 1
    assert float(out.cumulative_j[-1]) == pytest.approx(1000.0 + LANDING_J, rel=1e-5)
    # a stage once cut does not resume
    assert np.all(np.diff(out.fly_fraction[:10]) <= 1e-9)


def test_time_worth_more_than_qos_flies_minimum_qos_longer() -> None:
    # time weight 5: rate 10 is worth 6/17 = 0.35/J, rate 0 5/12 = 0.42/J
    p = survey_problem(1000.0 + LANDING_J, time_weight=5.0)
    out = plan(p, PlanCache())
    assert out.fly_fraction is not None
    assert flown_s(p, out.fly_fraction) == pytest.approx(1000.0 / 12.0, abs=0.05)
    np.testing.assert_allclose(out.qos[:8, 0], 0.0, atol=1e-4)


def test_ample_energy_flies_the_whole_survey_at_the_top() -> None:
    p = survey_problem(5000.0, time_weight=0.5)
    out = plan(p, PlanCache())
    assert out.fly_fraction is not None
    np.testing.assert_allclose(out.fly_fraction, 1.0)
    np.testing.assert_allclose(out.qos[:10, 0], 10.0, atol=1e-4)


def test_the_recourse_row_caps_the_window_not_the_rest() -> None:
    # the window (step 0) plus a 1000 J continuation must fit 1130 J at this confidence,
    # so step 0 may draw 130 J (rate <= 2); the rest of the survey is budgeted at the mean
    p = survey_problem(3000.0, time_weight=0.5, continuation_j=1000.0, z=2.0,
                       recourse_std_j=100.0)
    assert p.recourse_budget_j == pytest.approx(3000.0 - 200.0)
    p = survey_problem(1330.0, time_weight=0.5, continuation_j=1000.0, z=2.0,
                       recourse_std_j=100.0)
    out = plan(p, PlanCache())
    assert out.status is PlanStatus.OPTIMAL
    assert out.fly_fraction is not None
    assert out.fly_fraction[0] == 1.0
    assert out.qos[0, 0] == pytest.approx(2.0, abs=1e-3)
    assert float(out.energy_j[0]) + 1000.0 <= p.recourse_budget_j + 1e-3
    assert recourse_shortfall_j(p) < 0  # the guard agrees: min QoS for the window fits


def test_integer_qos_rounds_down_and_spends_the_rest_on_time() -> None:
    p = survey_problem(1000.0 + LANDING_J, time_weight=0.5, integer=True)
    out = plan(p, PlanCache())
    assert out.status is PlanStatus.OPTIMAL
    assert out.fly_fraction is not None
    flown = out.fly_fraction[:10] > 0
    assert np.all(np.isclose(out.qos[:10][flown, 0], np.round(out.qos[:10][flown, 0])))
    assert float(out.cumulative_j[-1]) <= 1000.0 + LANDING_J + 1e-3
    assert flown_s(p, out.fly_fraction) == pytest.approx(1000.0 / 17.0, abs=0.5)


def test_nothing_fits_cuts_now_and_the_guard_sees_it() -> None:
    # not even the landing fits: the least-energy plan cuts the survey at once
    p = survey_problem(LANDING_J - 50.0, time_weight=0.5)
    out = plan(p, PlanCache())
    assert out.status is PlanStatus.INFEASIBLE_MIN_PLAN
    assert out.fly_fraction is not None
    np.testing.assert_allclose(out.fly_fraction[:10], 0.0, atol=1e-6)
    np.testing.assert_allclose(out.fly_fraction[10:], 1.0)
    # reported: by how much flying one more window (10 s at 12 W) and landing is short
    assert recourse_shortfall_j(p) == pytest.approx(50.0 + 120.0, abs=1e-6)
    assert out.shortfall_j == pytest.approx(recourse_shortfall_j(p))
    # and cutting now still misses the reserve by 50 J: the margin says so
    assert out.margin_j == pytest.approx(-50.0, abs=1.0)


def test_change_penalty_keeps_the_cut_without_a_qos_ramp() -> None:
    # with the penalty on y + (1 - phi) c, a cut at full QoS costs no ramp-down
    p = survey_problem(1000.0 + LANDING_J, time_weight=0.5, change_penalty=0.01)
    p = PlanningProblem(**{**{f: getattr(p, f) for f in (
        "step_s", "qos", "tee", "flight_energy_j", "cumulative_std_j", "usable_energy_j",
        "reserve_j", "z_alpha", "power_tables", "change_penalty", "cuttable",
        "recourse_steps", "continuation_j", "time_limit_s")}, "qos_now": np.array([10.0]),
        "tee_now": np.array([100.0])})
    out = plan(p, PlanCache())
    assert out.fly_fraction is not None
    flown = out.fly_fraction[:10] > 0
    np.testing.assert_allclose(out.qos[:10][flown, 0], 10.0, atol=1e-2)


def test_shift_keeps_the_fly_fractions_aligned() -> None:
    p = survey_problem(1000.0 + LANDING_J, time_weight=0.5)
    out = plan(p, PlanCache())
    s = shift_plan(out, 2)
    assert s.fly_fraction is not None
    assert out.fly_fraction is not None
    np.testing.assert_array_equal(s.fly_fraction[:-2], out.fly_fraction[2:])


def test_the_oracle_pays_the_landing_when_it_cuts() -> None:
    """Clairvoyant or information-matched, the oracle may end the survey early, and then
    flies the landing in full within the budget (it never stops at the reserve unlanded)."""
    p = survey_problem(1000.0 + LANDING_J, time_weight=0.5, z=2.0, recourse_std_j=80.0)
    true_flight = np.asarray(p.flight_energy_j) * 1.05  # the flight drew 5 % more
    for matched in (False, True):
        out = plan_oracle(p, true_flight, true_usable_energy_j=p.usable_energy_j,
                          information_matched=matched)
        assert out.status is PlanStatus.OPTIMAL
        assert out.fly_fraction is not None
        assert flown_s(p, out.fly_fraction) < 100.0  # it cut the survey
        np.testing.assert_allclose(out.fly_fraction[10:], 1.0)  # and landed
        landing_j = float(out.energy_j[10:].sum())
        assert landing_j == pytest.approx(1.05 * 200.0 + 2 * 10.0 * 2.0, rel=1e-6)
        assert float(out.cumulative_j[-1]) <= p.usable_energy_j - p.reserve_j + 1e-3
    # the information-matched oracle keeps no margin for the flight (it knows it), so
    # without a battery σ it spends all the clairvoyant one does
    clair = plan_oracle(p, true_flight, true_usable_energy_j=p.usable_energy_j)
    matched = plan_oracle(p, true_flight, information_matched=True)
    assert matched.objective == pytest.approx(clair.objective, rel=1e-3)


def test_a_stage_that_fits_only_part_of_the_window_ends_inside_it_by_plan() -> None:
    """119 J left for the survey: less than its 10 s window (170 J at 10 FPS). Flying the
    window in full does not fit, so the plan ends the stage inside it (the "end now"
    branch), at the fraction the value chooses: 7 s at 10 FPS (1.5 a second) rather than
    9.9 s at 2 FPS (0.5 a second); an optimal plan, not the least-energy fallback."""
    p = survey_problem(119.0 + LANDING_J, time_weight=0.5)
    out = plan(p, PlanCache())
    assert out.status is PlanStatus.OPTIMAL
    assert out.fly_fraction is not None
    assert out.fly_fraction[0] == pytest.approx(0.7, abs=1e-3)
    np.testing.assert_allclose(out.fly_fraction[1:10], 0.0, atol=1e-6)
    assert out.qos[0, 0] == pytest.approx(10.0, abs=1e-2)
    assert float(out.cumulative_j[-1]) <= 119.0 + LANDING_J + 1e-3
    assert recourse_shortfall_j(p) > 0  # the guard's window at least energy does not fit

"""The robust MPC planner: known optima, an independent LP, tightening and failure paths."""

from __future__ import annotations

import dataclasses
import itertools
from dataclasses import dataclass

import numpy as np
import pytest
from scipy.optimize import linprog
from scipy.sparse import lil_matrix

from emplan_mav.core.planner import mpc
from emplan_mav.core.planner.clarabel_adapter import QpStructure
from emplan_mav.core.planner.convex_power import fit_convex_cover
from emplan_mav.core.planner.mpc import (
    PlanCache,
    oracle_problem,
    plan,
    plan_oracle,
    shift_plan,
)
from emplan_mav.core.planner.problem import (
    PlanMode,
    PlanningProblem,
    PlanStatus,
    QosVariables,
    TeeVariables,
    z_for_confidence,
)


@dataclass(frozen=True, slots=True)
class Table:
    axis_names: tuple[str, ...]
    axes: tuple[np.ndarray, ...]
    values_w: np.ndarray


def linear_table(g0: float, slope: float, lo: float = 0.0, hi: float = 10.0) -> Table:
    ax = np.linspace(lo, hi, 6)
    return Table(("rate",), (ax,), g0 + slope * ax)


def one_qos_problem(n: int, usable_j: float, *, step_s: float = 10.0, flight_w: float = 10.0,
                    integer: bool = False, std: float = 0.0, z: float = 0.0,
                    table: Table | None = None, **kw: object) -> PlanningProblem:
    qos = QosVariables(("rate",), ("node",), np.zeros((n, 1)), np.full((n, 1), 10.0),
                       np.array([1.0]), (integer,), np.array([1.0]))
    tee = TeeVariables((), np.zeros((n, 0)), np.zeros((n, 0)), np.zeros(0), np.zeros(0),
                       np.zeros(0), np.zeros(0))
    kw.setdefault("time_limit_s", 10.0)  # a loaded test machine: no accidental time-out
    return PlanningProblem(
        step_s=np.full(n, step_s), qos=qos, tee=tee,
        flight_energy_j=np.full(n, flight_w * step_s),
        cumulative_std_j=np.full(n, std), usable_energy_j=usable_j, reserve_j=100.0,
        z_alpha=z, power_tables=(table or linear_table(2.0, 0.5),), **kw)  # type: ignore[arg-type]


def random_problem(seed: int, n: int = 12, penalty: float = 0.0) -> PlanningProblem:
    rng = np.random.default_rng(seed)
    a0, a1 = np.array([1.0, 3.0, 5.0, 8.0]), np.array([0.0, 2.0, 4.0])
    vals = 3.0 + rng.random((4, 3)) * 4.0 + np.sqrt(a0)[:, None]
    table = Table(("q0", "q1"), (a0, a1), vals)
    lo_q = np.column_stack([rng.uniform(1.0, 3.0, n), np.zeros(n)])
    hi_q = np.column_stack([rng.uniform(5.0, 8.0, n), np.full(n, 4.0)])
    qos = QosVariables(("q0", "q1"), ("det", "enc"), lo_q, hi_q, rng.uniform(0.2, 1.0, 2),
                       (False, False), np.ones(2))
    tee = TeeVariables(("radius", "alt"), np.tile([50.0, 30.0], (n, 1)),
                       np.tile([100.0, 60.0], (n, 1)), np.array([4.0, 3.0]),
                       np.array([-0.3, 0.2]), np.array([-0.05, 0.1]), np.array([75.0, 45.0]))
    step = np.full(n, 20.0)
    step[-1] = 7.5
    flight = rng.uniform(30.0, 40.0, n) * step
    mid_comp = 6.0 * step.sum()
    usable = flight.sum() + mid_comp + 150.0 + rng.uniform(-0.1, 0.2) * mid_comp
    std = np.sqrt(np.cumsum(step)) * rng.uniform(0.5, 3.0)
    return PlanningProblem(step_s=step, qos=qos, tee=tee, flight_energy_j=flight,
                           cumulative_std_j=std, usable_energy_j=usable, reserve_j=150.0,
                           z_alpha=z_for_confidence(0.9), power_tables=(table,),
                           change_penalty=penalty, battery_std_j=5.0,
                           # a loaded test machine must not turn a solve into a time-out
                           time_limit_s=10.0)


def independent_lp(p: PlanningProblem) -> float:
    """The same planning LP in the dense cumulative form, solved by HiGHS (penalty zero)."""
    table = p.power_tables[0]
    cover = fit_convex_cover(table, p.qos.lower.min(axis=0), p.qos.upper.max(axis=0))
    n, nq, nt = p.n_steps, p.qos.n, p.tee.n
    m = nq + nt + 1  # [qos, tee, t]
    nv = n * m
    frac = p.step_s / p.step_s.sum()
    c = np.zeros(nv)
    bounds: list[tuple[float | None, float | None]] = []
    for k in range(n):
        for i in range(nq):
            span = p.qos.upper[k, i] - p.qos.lower[k, i]
            c[k * m + i] = -frac[k] * p.qos.weights[i] / span
            bounds.append((p.qos.lower[k, i], p.qos.upper[k, i]))
        for j in range(nt):
            span = p.tee.upper[k, j] - p.tee.lower[k, j]
            c[k * m + nq + j] = -frac[k] * p.tee.weights[j] / span
            bounds.append((p.tee.lower[k, j], p.tee.upper[k, j]))
        bounds.append((None, None))
    npc = cover.n_pieces
    rows = n * npc + n + 2 * (n - 1) * nt
    a = lil_matrix((rows, nv))
    b = np.zeros(rows)
    r = 0
    for k in range(n):
        for j in range(npc):
            a[r, k * m: k * m + nq] = cover.slopes[j]
            a[r, k * m + nq + nt] = -1.0
            b[r] = -cover.offsets_w[j]
            r += 1
    s, nom = p.tee.sensitivity_w_per_unit, p.tee.nominal
    for k in range(n):  # cumulative energy <= tightened budget
        for i in range(k + 1):
            a[r, i * m + nq: i * m + nq + nt] = p.step_s[i] * s
            a[r, i * m + nq + nt] = p.step_s[i]
        b[r] = p.budget_j[k] - (p.flight_energy_j[: k + 1]
                                - p.step_s[: k + 1] * float(s @ nom)).sum()
        r += 1
    for k in range(1, n):
        for j in range(nt):
            for sign in (1.0, -1.0):
                a[r, k * m + nq + j] = sign
                a[r, (k - 1) * m + nq + j] = -sign
                b[r] = p.tee.max_change_per_step[j]
                r += 1
    res = linprog(c, A_ub=a.tocsc(), b_ub=b, bounds=bounds, method="highs")
    assert res.status == 0, res.message
    offset = sum(frac[k] * p.qos.weights[i] * p.qos.lower[k, i] / (p.qos.upper[k, i]
                 - p.qos.lower[k, i]) for k in range(n) for i in range(nq))
    offset += sum(frac[k] * p.tee.weights[j] * p.tee.lower[k, j] / (p.tee.upper[k, j]
                  - p.tee.lower[k, j]) for k in range(n) for j in range(nt))
    return float(-res.fun - offset)


# --- known optima -----------------------------------------------------------------------

@pytest.mark.parametrize("k", [0, 3, 7, 10])
def test_budget_for_exactly_k_steps_at_max(k: int) -> None:
    n, step = 10, 10.0
    g_min, g_max = 2.0, 7.0  # linear table 2 + 0.5 q on 0..10: the cover is exact
    usable = 100.0 + n * 100.0 + step * (k * g_max + (n - k) * g_min)
    p = one_qos_problem(n, usable, change_penalty=0.0)
    out = plan(p, PlanCache())
    assert out.status is PlanStatus.OPTIMAL
    assert out.objective == pytest.approx(k / n, abs=1e-6)
    assert out.cumulative_j[-1] == pytest.approx(usable - 100.0, abs=1e-3)
    assert out.margin_j >= -1e-3  # k = 0 fits the minimum plan exactly: a hair is allowed
    assert out.shortfall_j == 0.0


@pytest.mark.parametrize("k", [3, 6])
def test_integer_levels_reach_the_integer_optimum(k: int) -> None:
    n, step = 10, 10.0
    # 1 J to spare (a level costs 5 J), so the integer optimum is k steps at the maximum.
    usable = 1.0 + 100.0 + n * 100.0 + step * (k * 7.0 + (n - k) * 2.0)
    p = one_qos_problem(n, usable, integer=True, change_penalty=0.0)
    out = plan(p, PlanCache())
    assert out.status is PlanStatus.OPTIMAL
    np.testing.assert_allclose(out.qos, np.round(out.qos), atol=1e-9)
    assert out.margin_j >= -1e-6
    assert out.objective == pytest.approx(k / n, abs=1e-6)


def test_integer_rounding_is_feasible_and_below_relaxation() -> None:
    base = random_problem(3, penalty=1e-3)
    qos = dataclasses.replace(base.qos, integer=(True, False),
                              level_step=np.array([1.0, 1.0]))
    p_int = dataclasses.replace(base, qos=qos)
    relaxed = plan(base, PlanCache())
    rounded = plan(p_int, PlanCache())
    assert rounded.status is PlanStatus.OPTIMAL
    np.testing.assert_allclose(rounded.qos[:, 0], np.round(rounded.qos[:, 0]), atol=1e-9)
    assert np.all(rounded.qos[:, 0] >= base.qos.lower[:, 0] - 1e-9)
    assert rounded.margin_j >= -1e-6
    assert rounded.objective <= relaxed.objective + 1e-9


# --- independent formulation --------------------------------------------------------------

@pytest.mark.parametrize("seed", range(6))
def test_matches_independent_lp(seed: int) -> None:
    p = random_problem(seed)
    out = plan(p, PlanCache())
    assert out.status is PlanStatus.OPTIMAL
    assert out.objective == pytest.approx(independent_lp(p), abs=1e-5)
    # Constraints hold on the returned plan.
    assert out.margin_j >= -1e-6
    assert np.all(np.abs(np.diff(out.tee, axis=0)) <= p.tee.max_change_per_step + 1e-7)
    assert np.all(out.qos >= p.qos.lower - 1e-9)
    assert np.all(out.qos <= p.qos.upper + 1e-9)


def test_one_budget_row_when_it_implies_the_others() -> None:
    # Growing sigma and non-negative step energies: the last budget row is the only one.
    p = random_problem(3)
    st = mpc._setup(p, PlanCache())
    assert mpc._final_budget_suffices(p, st, p.qos.lower, p.qos.upper)
    out = plan(p, PlanCache())
    assert out.objective == pytest.approx(independent_lp(p), abs=1e-5)
    assert np.all(out.cumulative_j <= p.budget_j + 1e-6)


@pytest.mark.parametrize("case", ["sigma_shrinks", "negative_energy_possible"])
def test_every_budget_row_when_the_last_does_not_imply_them(case: str) -> None:
    base = random_problem(4)
    n = base.n_steps
    if case == "sigma_shrinks":
        # A tight budget early (large sigma) that relaxes later: an early row binds. The
        # first three steps may spend only a quarter of their QoS energy range (with the
        # TEE parameters at their least-power bounds, where the optimum puts them).
        tee = np.where(base.tee.sensitivity_w_per_unit < 0, base.tee.upper, base.tee.lower)
        c_lo = mpc.evaluate_plan(base, base.qos.lower, tee)[1][2]
        c_hi = mpc.evaluate_plan(base, base.qos.upper, tee)[1][2]
        final = base.usable_energy_j - base.reserve_j
        target = np.where(np.arange(n) < 3, c_lo + 0.25 * (c_hi - c_lo), final)
        std = np.sqrt(np.maximum(((final - target) / base.z_alpha) ** 2
                                 - base.battery_std_j**2, 0.0))
        p = dataclasses.replace(base, cumulative_std_j=std)
    else:
        # A TEE sensitivity so large that some step's energy could be negative in the box.
        tee = dataclasses.replace(base.tee, sensitivity_w_per_unit=np.array([-40.0, 0.2]))
        p = dataclasses.replace(base, tee=tee)
    st = mpc._setup(p, PlanCache())
    assert not mpc._final_budget_suffices(p, st, p.qos.lower, p.qos.upper)
    out = plan(p, PlanCache())
    assert out.status is PlanStatus.OPTIMAL
    assert out.objective == pytest.approx(independent_lp(p), abs=1e-5)
    assert np.all(out.cumulative_j <= p.budget_j + 1e-6)
    if case == "sigma_shrinks":
        # The check matters: the one-row form would overspend an early step here.
        asm = mpc._assemble(p, st, p.qos.lower, p.qos.upper, budget=True,
                            energy_objective=False, pattern=True, final_only=True)
        s = QpStructure(asm.n, asm.p_rows, asm.p_cols, asm.a_rows, asm.a_cols, asm.n_rows,
                        asm.n_eq, time_limit_s=1.0)
        res = s.solve(asm.p_vals, asm.q, asm.a_vals, asm.b)
        m = mpc._block(p, st, accumulate=False)
        x = res.x.reshape(-1, m)[:n]
        margin = mpc.evaluate_plan(p, x[:, :2], x[:, 2:4], covers=st.covers)[2]
        assert margin < -1.0


def test_reused_structure_gives_the_same_answer() -> None:
    cache = PlanCache()
    a = random_problem(1, penalty=1e-3)
    b = dataclasses.replace(a, usable_energy_j=a.usable_energy_j * 0.98)
    first = plan(a, cache)
    plan(b, cache)
    again = plan(a, cache)
    fresh = plan(a, PlanCache())
    assert again.objective == pytest.approx(first.objective, abs=1e-7)
    assert again.objective == pytest.approx(fresh.objective, abs=1e-7)


# --- robustness (chance constraint) -------------------------------------------------------

def test_tightening_grows_with_sigma() -> None:
    n = 20
    usable = 100.0 + n * 100.0 + 10.0 * n * 4.5
    objs, finals = [], []
    for std in (0.0, 20.0, 60.0, 120.0):
        p = one_qos_problem(n, usable, std=std, z=z_for_confidence(0.95))
        out = plan(p, PlanCache())
        assert out.status is PlanStatus.OPTIMAL
        objs.append(out.objective)
        finals.append(out.cumulative_j[-1])
        # The chance constraint: cumulative + z*sigma <= usable - reserve at every step.
        assert np.all(out.cumulative_j + p.z_alpha * p.sigma_j <= usable - 100.0 + 1e-3)
    assert all(a > b for a, b in itertools.pairwise(objs))
    assert all(a > b for a, b in itertools.pairwise(finals))


def test_sigma_combines_root_sum_square() -> None:
    p = dataclasses.replace(one_qos_problem(4, 5000.0, std=3.0), battery_std_j=4.0)
    np.testing.assert_allclose(p.sigma_j, 5.0)


def test_a_capacity_floor_gives_the_larger_of_the_two_budgets() -> None:
    """The usable energy at the capacity floor is a second bound at the same confidence:
    the budget is the larger, step by step, and the plan spends exactly that one. A floor
    whose bound is the lower one changes nothing; the oracle, which knows the pack, has none.
    """
    n, z = 10, z_for_confidence(0.99)
    # flight 1000 J, the QoS 200 J (minimum) to 700 J (maximum) over the horizon
    usable = 100.0 + n * 100.0 + 10.0 * n * 4.5 + 800.0
    cum_std = np.linspace(5.0, 50.0, n)
    base = dataclasses.replace(one_qos_problem(n, usable, z=z), cumulative_std_j=cum_std,
                               battery_std_j=400.0)
    gaussian = usable - 100.0 - z * np.hypot(cum_std, 400.0)
    np.testing.assert_allclose(base.budget_j, gaussian)
    floored = dataclasses.replace(base, usable_floor_j=usable - 600.0, battery_floor_std_j=60.0)
    at_floor = usable - 600.0 - 100.0 - z * np.hypot(cum_std, 60.0)
    assert np.all(at_floor > gaussian)  # 600 J below the mean, with a tenth of its σ
    np.testing.assert_allclose(floored.budget_j, at_floor)
    a, b = plan(base, PlanCache()), plan(floored, PlanCache())
    assert a.status is b.status is PlanStatus.OPTIMAL
    assert b.objective > a.objective + 0.2
    assert b.cumulative_j[-1] == pytest.approx(at_floor[-1], abs=1e-3)
    low = dataclasses.replace(base, usable_floor_j=usable - 2000.0, battery_floor_std_j=60.0)
    np.testing.assert_allclose(low.budget_j, gaussian)
    o = oracle_problem(floored, floored.flight_energy_j)
    assert o.usable_floor_j is None
    np.testing.assert_allclose(o.budget_j, usable - 100.0)


# --- failure paths --------------------------------------------------------------------------

def test_infeasible_returns_min_energy_plan_with_shortfall() -> None:
    n, step = 10, 10.0
    need_min = n * 100.0 + step * n * 2.0  # flight + g(0) for every step
    usable = 100.0 + need_min - 250.0
    out = plan(one_qos_problem(n, usable), PlanCache())
    assert out.status is PlanStatus.INFEASIBLE_MIN_PLAN
    np.testing.assert_allclose(out.qos, 0.0, atol=1e-6)
    assert out.shortfall_j == pytest.approx(250.0, abs=1e-3)
    assert out.margin_j == pytest.approx(-250.0, abs=1e-3)


def test_time_limit_returns_previous_plan_shifted() -> None:
    cache = PlanCache()
    n = 8
    good = plan(one_qos_problem(n, 2500.0), cache)
    assert good.status is PlanStatus.OPTIMAL
    rushed = one_qos_problem(n - 1, 2300.0, time_limit_s=1e-9, previous_plan=good)
    out = plan(rushed, cache)
    assert out.status is PlanStatus.PREVIOUS_SHIFTED
    np.testing.assert_allclose(out.qos, good.qos[1:])
    # Energies are re-evaluated under the new problem.
    assert out.cumulative_j[-1] == pytest.approx(out.energy_j.sum())
    no_prev = plan(dataclasses.replace(rushed, previous_plan=None), cache)
    assert no_prev.status is PlanStatus.FAILED_MIN_PLAN
    np.testing.assert_allclose(no_prev.qos, 0.0)


def test_shift_plan_repeats_the_last_step() -> None:
    out = plan(one_qos_problem(5, 1500.0, change_penalty=0.0), PlanCache())
    s = shift_plan(out, 2)
    assert s.status is PlanStatus.PREVIOUS_SHIFTED
    np.testing.assert_allclose(s.qos[:3], out.qos[2:])
    np.testing.assert_allclose(s.qos[3:], out.qos[-1:].repeat(2, axis=0))


# --- max endurance, TEE rate limits, oracle -----------------------------------------------

def test_max_endurance_flies_at_minimum_value_and_least_power() -> None:
    n, step = 30, 10.0
    qos = QosVariables(("rate",), ("node",), np.full((n, 1), 2.0), np.full((n, 1), 10.0),
                       np.array([1.0]), (False,), np.array([1.0]))
    tee = TeeVariables(("radius",), np.full((n, 1), 50.0), np.full((n, 1), 150.0),
                       np.array([10.0]), np.array([0.5]), np.array([-0.02]), np.array([100.0]))
    flight_w = 20.0
    # Least power: radius 150 saves 1 W; compute at rate 2 is 3 W: 22 W in all.
    usable = 100.0 + 22.0 * 123.0
    p = PlanningProblem(step_s=np.full(n, step), qos=qos, tee=tee,
                        flight_energy_j=np.full(n, flight_w * step),
                        cumulative_std_j=np.zeros(n), usable_energy_j=usable, reserve_j=100.0,
                        z_alpha=0.0, power_tables=(linear_table(2.0, 0.5),),
                        mode=PlanMode.MAX_ENDURANCE, tee_now=np.array([100.0]))
    out = plan(p, PlanCache())
    assert out.status is PlanStatus.OPTIMAL
    np.testing.assert_allclose(out.qos, 2.0, atol=1e-6)
    # Radius ramps up at the rate limit from 100 to 150, then stays.
    np.testing.assert_allclose(out.tee[:5, 0], [110.0, 120.0, 130.0, 140.0, 150.0], atol=1e-4)
    power = flight_w + 3.0 - 0.02 * (out.tee[:, 0] - 100.0)
    cum = np.cumsum(power * step)
    k = int(np.argmax(cum > usable - 100.0))
    expected = k * step + (usable - 100.0 - cum[k - 1]) / power[k]
    assert out.endurance_s == pytest.approx(expected, abs=1e-3)
    assert out.endurance_s == pytest.approx(out.objective)


def test_rate_limit_gives_way_to_a_stage_change() -> None:
    n = 6
    lo = np.array([[50.0]] * 3 + [[120.0]] * 3)
    hi = np.array([[60.0]] * 3 + [[130.0]] * 3)
    qos = QosVariables(("rate",), ("node",), np.zeros((n, 1)), np.full((n, 1), 10.0),
                       np.array([1.0]), (False,), np.array([1.0]))
    tee = TeeVariables(("radius",), lo, hi, np.array([5.0]), np.array([1.0]),
                       np.array([0.0]), np.array([55.0]))
    p = PlanningProblem(step_s=np.full(n, 10.0), qos=qos, tee=tee,
                        flight_energy_j=np.full(n, 100.0), cumulative_std_j=np.zeros(n),
                        usable_energy_j=5000.0, reserve_j=0.0, z_alpha=0.0,
                        power_tables=(linear_table(2.0, 0.5),))
    out = plan(p, PlanCache())
    assert out.status is PlanStatus.OPTIMAL
    assert np.all(out.tee[:3, 0] <= 60.0 + 1e-6)
    assert np.all(out.tee[3:, 0] >= 120.0 - 1e-6)
    assert abs(out.tee[1, 0] - out.tee[0, 0]) <= 5.0 + 1e-6


def test_oracle_uses_true_energy_and_no_uncertainty() -> None:
    p = random_problem(2, penalty=1e-3)
    true_flight = p.flight_energy_j * 1.05
    o = oracle_problem(p, true_flight)
    np.testing.assert_allclose(o.sigma_j, 0.0)
    np.testing.assert_allclose(o.flight_energy_j, true_flight)
    a = plan_oracle(p, true_flight, cache=PlanCache())
    b = plan(o, PlanCache())
    assert a.objective == pytest.approx(b.objective, abs=1e-9)


def test_problem_validation() -> None:
    with pytest.raises(ValueError, match="lower bound above"):
        one_qos_problem(3, 1000.0, table=linear_table(2.0, 0.5)).__class__(
            step_s=np.ones(3),
            qos=QosVariables(("rate",), ("n",), np.full((3, 1), 5.0), np.full((3, 1), 4.0),
                             np.ones(1), (False,), np.ones(1)),
            tee=TeeVariables((), np.zeros((3, 0)), np.zeros((3, 0)), np.zeros(0),
                             np.zeros(0), np.zeros(0), np.zeros(0)),
            flight_energy_j=np.ones(3), cumulative_std_j=np.zeros(3), usable_energy_j=1.0,
            reserve_j=0.0, z_alpha=0.0)
    with pytest.raises(ValueError, match="leave the power table"):
        one_qos_problem(3, 1000.0, table=linear_table(2.0, 0.5, 1.0, 10.0))
    with pytest.raises(ValueError, match="confidence"):
        z_for_confidence(1.0)
    assert z_for_confidence(0.95) == pytest.approx(1.6448536, abs=1e-6)


def test_clarabel_structure_is_updated_in_place() -> None:
    cache = PlanCache()
    a = random_problem(4, penalty=1e-3)
    for scale in (1.0, 0.99, 0.98, 0.97):
        out = plan(dataclasses.replace(a, usable_energy_j=a.usable_energy_j * scale), cache)
        assert out.status is PlanStatus.OPTIMAL
    structures = list(cache._structures.values())
    assert len(structures) == 1
    assert structures[0].rebuilds == 1
    assert structures[0].updates == 3


def test_two_tables_and_a_qos_variable_without_power() -> None:
    n = 8
    t_a = Table(("a",), (np.array([0.0, 5.0, 10.0]),), np.array([1.0, 3.0, 4.0]))
    t_b = Table(("b",), (np.array([0.0, 10.0]),), np.array([0.5, 2.5]))
    qos = QosVariables(("a", "b", "free"), ("na", "nb", "nc"), np.zeros((n, 3)),
                       np.full((n, 3), 10.0), np.array([1.0, 1.0, 0.5]),
                       (False, False, False), np.ones(3))
    tee = TeeVariables((), np.zeros((n, 0)), np.zeros((n, 0)), np.zeros(0), np.zeros(0),
                       np.zeros(0), np.zeros(0))
    p = PlanningProblem(step_s=np.full(n, 10.0), qos=qos, tee=tee,
                        flight_energy_j=np.full(n, 50.0), cumulative_std_j=np.zeros(n),
                        usable_energy_j=n * (50.0 + 10.0 * 4.0), reserve_j=0.0, z_alpha=0.0,
                        power_tables=(t_a, t_b), change_penalty=0.0)
    out = plan(p, PlanCache())
    assert out.status is PlanStatus.OPTIMAL
    np.testing.assert_allclose(out.qos[:, 2], 10.0)  # costs nothing: always at maximum
    # Compute power (cover of both tables) uses the 4 W per step the budget leaves.
    assert out.cumulative_j[-1] == pytest.approx(p.usable_energy_j, abs=1e-3)
    assert out.objective == pytest.approx(independent_two_table_lp(p), abs=1e-5)


def independent_two_table_lp(p: PlanningProblem) -> float:
    """Per-step LP over (a, b, free, t_a, t_b) with the cumulative budget, by HiGHS."""
    covers = [fit_convex_cover(t) for t in p.power_tables]
    n, m = p.n_steps, 5
    c = np.zeros(n * m)
    w = p.qos.weights / 10.0 / n
    rows, b = [], []
    for k in range(n):
        c[k * m: k * m + 3] = -w
        for ti, cov in enumerate(covers):
            for j in range(cov.n_pieces):
                row = np.zeros(n * m)
                row[k * m + ti] = cov.slopes[j, 0]
                row[k * m + 3 + ti] = -1.0
                rows.append(row)
                b.append(-cov.offsets_w[j])
    for k in range(n):
        row = np.zeros(n * m)
        for i in range(k + 1):
            row[i * m + 3: i * m + 5] = p.step_s[i]
        rows.append(row)
        b.append(p.budget_j[k] - p.flight_energy_j[: k + 1].sum())
    bounds = [(0.0, 10.0)] * 3 + [(None, None)] * 2
    res = linprog(c, A_ub=np.array(rows), b_ub=np.array(b), bounds=bounds * n, method="highs")
    assert res.status == 0
    return float(-res.fun)


def test_max_endurance_longer_than_the_horizon() -> None:
    p = dataclasses.replace(one_qos_problem(5, 1e6), mode=PlanMode.MAX_ENDURANCE)
    out = plan(p, PlanCache())
    assert out.endurance_s == pytest.approx(50.0)
    np.testing.assert_allclose(out.qos, 0.0)
    assert out.margin_j > 0


def test_bench_problem_solves_and_matches_cvxpy() -> None:
    pytest.importorskip("cvxpy")
    from emplan_mav.bench import planner as bench

    cache = PlanCache()
    solve_cvx, _ = bench._cvxpy_solver(40, cache)
    p = bench.make_problem(40, 3)
    out = plan(p, cache)
    assert out.status is PlanStatus.OPTIMAL
    assert out.objective == pytest.approx(solve_cvx(p), abs=1e-5)


@pytest.mark.parametrize("seed", range(8))
def test_random_plans_meet_every_constraint(seed: int) -> None:
    """Stage changes, current values, integer QoS, tight or loose budgets: whatever the status,
    the plan stays in bounds, on levels and within rate limits (except where a stage change
    forces a jump), and an OPTIMAL plan keeps the tightened budget."""
    rng = np.random.default_rng(100 + seed)
    base = random_problem(seed, n=16, penalty=float(rng.choice([0.0, 1e-3])))
    n = base.n_steps
    cut = int(rng.integers(4, n - 4))
    t_lo, t_hi = base.tee.lower.copy(), base.tee.upper.copy()
    t_lo[cut:, 0] += 30.0  # a stage change the rate limit cannot follow
    t_hi[cut:, 0] += 30.0
    tee = dataclasses.replace(base.tee, lower=t_lo, upper=t_hi)
    qos = dataclasses.replace(base.qos, integer=(True, bool(rng.integers(0, 2))),
                              level_step=np.array([1.0, 2.0]))
    p = dataclasses.replace(base, tee=tee, qos=qos, tee_now=np.array([70.0, 40.0]),
                            qos_now=np.array([3.0, 2.0]),
                            usable_energy_j=base.usable_energy_j * rng.uniform(0.85, 1.1))
    out = plan(p, PlanCache())
    assert out.status in (PlanStatus.OPTIMAL, PlanStatus.INFEASIBLE_MIN_PLAN)
    assert np.all(out.qos >= p.qos.lower - 1e-9)
    assert np.all(out.qos <= p.qos.upper + 1e-9)
    assert np.all(out.tee >= p.tee.lower - 1e-9)
    assert np.all(out.tee <= p.tee.upper + 1e-9)
    for i, is_int in enumerate(p.qos.integer):
        if is_int:
            lv = out.qos[:, i] / p.qos.level_step[i]
            np.testing.assert_allclose(lv, np.round(lv), atol=1e-9)
    d = np.abs(np.diff(out.tee, axis=0))
    rate = p.tee.max_change_per_step
    # Interior-point accuracy plus snapping onto bounds (1e-6 of the range): 1e-5 of range.
    ok = d <= rate + 1e-5 * (p.tee.upper.max(axis=0) - p.tee.lower.min(axis=0))
    ok[cut - 1, 0] = True  # the forced jump into the new stage
    assert ok.all()
    assert abs(out.tee[0, 1] - 40.0) <= rate[1] + 1e-4
    if out.status is PlanStatus.OPTIMAL:
        assert out.margin_j >= -1e-3
        assert out.shortfall_j == 0.0
    else:
        assert out.shortfall_j > 0.0


# --- the Clarabel adapter on its own ------------------------------------------------------

def test_adapter_small_qp_update_and_statuses() -> None:
    from emplan_mav.core.planner.clarabel_adapter import QpStructure, SolveStatus

    # min 1/2 (x0^2 + x1^2) - x0 - x1  s.t.  x0 + x1 = 1 (zero cone), x0 <= b1, x1 <= b2.
    p_rows, p_cols = np.array([0, 1]), np.array([0, 1])
    a_rows, a_cols = np.array([0, 0, 1, 2]), np.array([0, 1, 0, 1])
    s = QpStructure(2, p_rows, p_cols, a_rows, a_cols, 3, 1, time_limit_s=1.0)
    res = s.solve(np.ones(2), -np.ones(2), np.ones(4), np.array([1.0, 0.2, 5.0]))
    assert res.status is SolveStatus.SOLVED
    np.testing.assert_allclose(res.x, [0.2, 0.8], atol=1e-7)
    res = s.solve(np.ones(2), -np.ones(2), np.ones(4), np.array([1.0, 2.0, 5.0]))
    np.testing.assert_allclose(res.x, [0.5, 0.5], atol=1e-7)
    assert (s.rebuilds, s.updates) == (1, 1)
    res = s.solve(np.ones(2), -np.ones(2), np.ones(4), np.array([1.0, 0.2, 0.2]))
    assert res.status is SolveStatus.PRIMAL_INFEASIBLE
    with pytest.raises(ValueError, match="upper triangular"):
        QpStructure(2, np.array([1]), np.array([0]), a_rows, a_cols, 3, 1, time_limit_s=1.0)
    with pytest.raises(ValueError, match="duplicate"):
        QpStructure(2, p_rows, p_cols, np.array([0, 0]), np.array([1, 1]), 3, 1,
                    time_limit_s=1.0)
    with pytest.raises(ValueError, match="non-finite"):
        s.solve(np.ones(2), np.array([np.nan, 0.0]), np.ones(4), np.array([1.0, 0.2, 5.0]))


def test_shrinking_horizon_reuses_one_structure_per_bucket() -> None:
    from emplan_mav.core.planner.mpc import STEP_BUCKET, padded_steps

    cache = PlanCache()
    full = random_problem(5, n=2 * STEP_BUCKET, penalty=1e-3)
    for k in range(STEP_BUCKET):  # N = 16 .. 9: one bucket
        n = full.n_steps - k
        p = dataclasses.replace(
            full, step_s=full.step_s[k:],
            qos=dataclasses.replace(full.qos, lower=full.qos.lower[k:],
                                    upper=full.qos.upper[k:]),
            tee=dataclasses.replace(full.tee, lower=full.tee.lower[k:],
                                    upper=full.tee.upper[k:]),
            flight_energy_j=full.flight_energy_j[k:], cumulative_std_j=full.cumulative_std_j[k:],
            usable_energy_j=full.usable_energy_j - full.flight_energy_j[:k].sum()
            - 6.0 * full.step_s[:k].sum())
        assert padded_steps(n) == 2 * STEP_BUCKET
        out = plan(p, cache)
        assert out.status is PlanStatus.OPTIMAL
        assert out.qos.shape == (n, 2)
        assert plan(p, PlanCache()).objective == pytest.approx(out.objective, abs=1e-8)
    structures = list(cache._structures.values())
    assert len(structures) == 1
    assert structures[0].rebuilds == 1


def test_minimum_energy_plan_ignores_the_change_penalty() -> None:
    """Infeasible with the QoS at its maximum now: the fallback is the true minimum from the
    first step, not a ramp down held up by the change penalty."""
    n = 10
    table = Table(("det.fps",), (np.array([2.0, 10.0]),), np.array([4.8, 9.8]))
    prob = PlanningProblem(
        step_s=np.full(n, 30.0),
        qos=QosVariables(names=("det.fps",), node_names=("det",),
                         lower=np.full((n, 1), 2.0), upper=np.full((n, 1), 10.0),
                         weights=np.ones(1), integer=(True,), level_step=np.ones(1)),
        tee=TeeVariables(names=(), lower=np.zeros((n, 0)), upper=np.zeros((n, 0)),
                         max_change_per_step=np.zeros(0), weights=np.zeros(0),
                         sensitivity_w_per_unit=np.zeros(0), nominal=np.zeros(0)),
        flight_energy_j=np.full(n, 90.0 * 30.0), cumulative_std_j=np.zeros(n),
        usable_energy_j=10_000.0, reserve_j=0.0, z_alpha=0.0, power_tables=(table,),
        change_penalty=1.0, qos_now=np.array([10.0]))
    p = plan(prob)
    assert p.status is PlanStatus.INFEASIBLE_MIN_PLAN
    np.testing.assert_array_equal(p.qos[:, 0], np.full(n, 2.0))


def test_the_solver_cache_belongs_to_its_engine_not_to_the_module() -> None:
    """No PlanCache at module level in mpc.py (the solve runs in a worker thread: a shared
    cache would be touched by two threads); each MissionEngine solves with its own."""
    from pathlib import Path

    from emplan_mav.core.engine import MissionEngine
    from emplan_mav.shell.missionfile import load_mission

    assert not [k for k, v in vars(mpc).items() if isinstance(v, PlanCache)]
    mission = load_mission(Path(__file__).resolve().parents[1] / "missions"
                           / "agriculture-short.yaml")
    a, b = MissionEngine(mission), MissionEngine(mission)
    assert isinstance(a.plan_cache, PlanCache)
    assert a.plan_cache is not b.plan_cache

"""``emplan-mav bench planner``: solve time of the MPC, direct Clarabel vs cvxpy + Clarabel.

The problem: N steps of 30 s, two QoS nodes (a detector's frame rate and a second node's
level) sharing one 5 x 5 power table shaped like the authors' Jetson table (concave in the
frame rate), two TEE parameters with rate limits, energy sensitivities and a chance
constraint. Each timed call is a new planning period: the usable energy, the flight energy
prediction and its standard deviation change, the shape does not (as within one stage).
``-airspeed`` adds the airspeed as a third TEE column (14-20 m/s, 0.5 m/s² at 30 s steps)
with the learnt curve's convex cover, 12 pieces (docs/algorithm.md §3 "Airspeed as a
decision"), on a budget short enough that it is spent.

``direct-N*`` times :func:`emplan_mav.core.planner.mpc.plan` end to end (problem assembly,
Clarabel with cached structure and data updates, plan evaluation). ``cvxpy-N*`` solves the
same QP through cvxpy with Clarabel, using cvxpy parameters (DPP), i.e. cvxpy's fastest
re-solve path: the canonicalisation is cached and only the parameter values change.
cvxpy is a test/bench-only dependency and is imported lazily.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any

import numpy as np

from emplan_mav.bench import Case, case_from_samples, time_calls
from emplan_mav.core.energy.compute_power import ComputePowerTable
from emplan_mav.core.planner import speed_cover
from emplan_mav.core.planner.mpc import PlanCache, plan
from emplan_mav.core.planner.problem import (
    PlanningProblem,
    PlanStatus,
    QosVariables,
    SpeedPower,
    TeeVariables,
    z_for_confidence,
)

#: the benchmark's power–airspeed curve, P(V) = c3 (V/16)³ + c1 (16/V) + c0 (W)
CURVE_W = (38.0, 11.0, 40.0)


def _delta_w(v: np.ndarray) -> np.ndarray:
    r = np.asarray(v, dtype=np.float64) / 16.0
    c3, c1, _ = CURVE_W
    out: np.ndarray = c3 * (r ** 3 - 1.0) + c1 * (1.0 / r - 1.0)
    return out


def _table() -> ComputePowerTable:
    fps = np.array([2.0, 4.0, 6.0, 8.0, 10.0])
    lvl = np.array([2.0, 4.0, 6.0, 8.0, 10.0])
    f, lv = np.meshgrid(fps, lvl, indexing="ij")
    vals = 4.75 + 0.95 * (f - 2) - 0.04 * (f - 2) ** 2 + 0.06 * (lv - 2)
    return ComputePowerTable(("detector_fps", "encoder_level"), (fps, lvl), vals)


def make_problem(n: int, seed: int, *, airspeed: bool = False) -> PlanningProblem:
    """A benchmark problem (public so tests and the docs can reuse it); ``airspeed``: with
    the airspeed column and its curve."""
    rng = np.random.default_rng(seed)
    step = np.full(n, 30.0)
    step[-1] = 12.0
    qos = QosVariables(("detector_fps", "encoder_level"), ("detector", "encoder"),
                       np.tile([2.0, 2.0], (n, 1)), np.tile([10.0, 10.0], (n, 1)),
                       np.array([1.0, 0.3]), (False, False), np.ones(2))
    tee = TeeVariables(("radius_m", "altitude_m"), np.tile([60.0, 40.0], (n, 1)),
                       np.tile([120.0, 80.0], (n, 1)), np.array([5.0, 2.0]),
                       np.array([-0.2, 0.1]), np.array([-0.05, 0.08]), np.array([80.0, 50.0]))
    flight = 60.0 * step * (1.0 + 0.05 * np.sin(np.arange(n) / 7.0 + seed)
                            + 0.01 * rng.standard_normal(n))
    std = 40.0 * np.sqrt(np.cumsum(step) / 30.0) * (1.0 + 0.1 * rng.random())
    usable = float(flight.sum() + 6.5 * step.sum() + 5000.0) * (1.0 + 0.02 * rng.random())
    tee_now = np.array([80.0, 50.0])
    speed: tuple[SpeedPower, ...] = ()
    if airspeed:
        tee = TeeVariables(
            (*tee.names, "vehicle.airspeed_mps"), np.hstack([tee.lower, np.full((n, 1), 14.0)]),
            np.hstack([tee.upper, np.full((n, 1), 20.0)]),
            np.append(tee.max_change_per_step, 15.0), np.append(tee.weights, 0.0),
            np.append(tee.sensitivity_w_per_unit, 0.0), np.append(tee.nominal, 16.0))
        a, b = speed_cover.time_term(_delta_w, 14.0, 20.0)
        speed = (SpeedPower(2, a, b, np.ones(n)),)
        tee_now = np.append(tee_now, 16.0)
        usable -= 14.0 * float(step.sum())  # short: the airspeed is spent on energy
    return PlanningProblem(step_s=step, qos=qos, tee=tee, flight_energy_j=flight,
                           cumulative_std_j=std, usable_energy_j=usable, reserve_j=5000.0,
                           z_alpha=z_for_confidence(0.95), power_tables=(_table(),),
                           change_penalty=1e-3, battery_std_j=200.0,
                           tee_now=tee_now, time_limit_s=1.0, speed_power=speed)


def _cvxpy_solver(n: int, cache: PlanCache, *, airspeed: bool = False
                  ) -> tuple[Callable[[PlanningProblem], float], Any]:
    try:  # test/bench-only dependency, imported lazily (and untyped here on purpose)
        cp: Any = importlib.import_module("cvxpy")
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise RuntimeError("bench planner needs cvxpy for its baseline: "
                           "pip install 'emplan-mav[test]'") from exc
    p0 = make_problem(n, 0, airspeed=airspeed)
    cover = cache.cover(p0.power_tables[0], p0.qos.lower.min(axis=0), p0.qos.upper.max(axis=0))
    nq, nt = p0.qos.n, p0.tee.n
    q = cp.Variable((n, nq))
    x = cp.Variable((n, nt))
    t = cp.Variable(n)
    flight = cp.Parameter(n)
    budget = cp.Parameter(n)
    q_lo, q_hi = cp.Parameter((n, nq)), cp.Parameter((n, nq))
    x_lo, x_hi = cp.Parameter((n, nt)), cp.Parameter((n, nt))
    cq, cx = cp.Parameter((n, nq)), cp.Parameter((n, nt))
    x_now = cp.Parameter(nt)
    step = p0.step_s
    sens = p0.tee.sensitivity_w_per_unit
    rng_q = p0.qos.upper.max(axis=0) - p0.qos.lower.min(axis=0)
    rng_x = p0.tee.upper.max(axis=0) - p0.tee.lower.min(axis=0)
    energy = flight + cp.multiply(step, x @ sens + t)
    extra = []
    for sp in p0.speed_power:
        u = cp.Variable(n)
        energy = energy + cp.multiply(step * sp.weight, u)
        extra += [u >= x[:, sp.column] * sp.slopes_w_per_mps[j] + sp.offsets_w[j]
                  for j in range(sp.n_pieces)]
    cons = [*extra, cp.cumsum(energy) <= budget, q >= q_lo, q <= q_hi, x >= x_lo, x <= x_hi,
            cp.abs(cp.diff(x, axis=0)) <= np.tile(p0.tee.max_change_per_step, (n - 1, 1)),
            cp.abs(x[0] - x_now) <= p0.tee.max_change_per_step]
    cons += [t >= q @ cover.slopes[j] + cover.offsets_w[j] for j in range(cover.n_pieces)]
    lam = p0.change_penalty
    pen = (cp.sum_squares(cp.diff(q, axis=0) @ np.diag(1 / rng_q))
           + cp.sum_squares(cp.diff(x, axis=0) @ np.diag(1 / rng_x))
           + cp.sum_squares(cp.multiply(x[0] - x_now, 1 / rng_x)))
    prob = cp.Problem(cp.Maximize(cp.sum(cp.multiply(cq, q)) + cp.sum(cp.multiply(cx, x))
                                  - lam * pen), cons)

    def solve(p: PlanningProblem) -> float:
        frac = p.step_s / p.step_s.sum()
        flight.value = p.flight_energy_j - p.step_s * float(sens @ p.tee.nominal)
        budget.value = p.budget_j
        q_lo.value, q_hi.value = p.qos.lower, p.qos.upper
        x_lo.value, x_hi.value = p.tee.lower, p.tee.upper
        cq.value = frac[:, None] * p.qos.weights / (p.qos.upper - p.qos.lower)
        cx.value = frac[:, None] * p.tee.weights / (p.tee.upper - p.tee.lower)
        x_now.value = p.tee_now
        prob.solve(solver=cp.CLARABEL)
        if prob.status != "optimal":
            raise RuntimeError(f"cvxpy: {prob.status}")
        offset = float((frac[:, None] * p.qos.weights * p.qos.lower
                        / (p.qos.upper - p.qos.lower)).sum()
                       + (frac[:, None] * p.tee.weights * p.tee.lower
                          / (p.tee.upper - p.tee.lower)).sum())
        return float(prob.value) - offset

    return solve, prob


def run(quick: bool) -> list[Case]:
    repeats = 30 if quick else 300
    cases: list[Case] = []
    for n, airspeed in ((120, False), (240, False), (120, True)):
        problems = [make_problem(n, s, airspeed=airspeed) for s in range(20)]
        cache = PlanCache()
        tag = f"N{n}" + ("-airspeed" if airspeed else "")
        i = 0

        def direct(problems: list[PlanningProblem] = problems, cache: PlanCache = cache) -> None:
            nonlocal i
            out = plan(problems[i % len(problems)], cache)
            i += 1
            if out.status is not PlanStatus.OPTIMAL:
                raise RuntimeError(f"planner: {out.status}")

        solve_cvx, _ = _cvxpy_solver(n, cache, airspeed=airspeed)
        j = 0

        def via_cvxpy(problems: list[PlanningProblem] = problems,
                      solve_cvx: Callable[[PlanningProblem], float] = solve_cvx) -> None:
            nonlocal j
            solve_cvx(problems[j % len(problems)])
            j += 1

        # Same optimum both ways (sanity check, reported in the note).
        gap = max(abs(plan(p, cache).objective - solve_cvx(p)) for p in problems[:3])
        cvx_samples = time_calls(via_cvxpy, max(10, repeats // 5), warmup=3, unit_scale=1e3)
        base = case_from_samples(f"cvxpy-{tag}", "ms", cvx_samples,
                                 note="cvxpy DPP parameters + Clarabel")
        direct_samples = time_calls(direct, repeats, warmup=5, unit_scale=1e3)
        cases.append(case_from_samples(
            f"direct-{tag}", "ms", direct_samples, baseline=base,
            note=f"plan() end to end; |objective - cvxpy| max {gap:.1e}"))
        cases.append(base)
    return cases

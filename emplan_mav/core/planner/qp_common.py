"""What both forms of the planner's QP share (:mod:`mpc`, :mod:`fly_fraction`): the cache
of solver structures and convex covers, the per-call setup (rate limits reconciled with the
bounds, the energy scale), the horizon's step buckets, and integer QoS levels."""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import math
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from emplan_mav.core.planner.clarabel_adapter import QpStructure, SolveResult, SolveStatus
from emplan_mav.core.planner.convex_power import ConvexCover, fit_convex_cover
from emplan_mav.core.planner.problem import PlanningProblem, PowerTable

log = logging.getLogger(__name__)
FloatArray = np.ndarray
STEP_BUCKET = 8
SNAP = 1e-6  # of a variable's range: interior-point answers this close to a bound are on it
BUDGET_GUARD = 1e-7  # of the energy scale E_s: a hair inside each budget row
#: a solve that ended so is retried once with iterative refinement on
RETRY = (SolveStatus.NUMERICAL_ERROR, SolveStatus.INSUFFICIENT_PROGRESS,
         SolveStatus.MAX_ITERATIONS, SolveStatus.OTHER)


@dataclass(frozen=True, slots=True)
class Assembled:
    """A QP in Clarabel's form: COO triplets in the pattern's fixed order (indices empty
    when only the values were built), the linear cost ``q``, the right side ``b``, the first
    ``n_eq`` rows equalities."""

    n: int
    n_rows: int
    n_eq: int
    p_rows: np.ndarray
    p_cols: np.ndarray
    p_vals: FloatArray
    q: FloatArray
    a_rows: np.ndarray
    a_cols: np.ndarray
    a_vals: FloatArray
    b: FloatArray


class PlanCache:
    """Cached Clarabel structures (per problem shape) and convex covers (per table and box)."""

    def __init__(self, max_entries: int = 16) -> None:
        self._max = max_entries
        self._structures: OrderedDict[tuple[object, ...], QpStructure] = OrderedDict()
        self._covers: OrderedDict[bytes, ConvexCover] = OrderedDict()

    def lookup(self, key: tuple[object, ...], robust: bool = False) -> QpStructure | None:
        s = self._structures.get((*key, robust))
        if s is not None:
            self._structures.move_to_end((*key, robust))
        return s

    def structure(self, key: tuple[object, ...], build: Assembled,
                  time_limit_s: float, robust: bool = False) -> QpStructure:
        key = (*key, robust)
        s = self._structures.get(key)
        if s is None:
            s = QpStructure(build.n, build.p_rows, build.p_cols, build.a_rows, build.a_cols,
                            build.n_rows, build.n_eq, time_limit_s=time_limit_s,
                            robust=robust)
            self._structures[key] = s
            while len(self._structures) > self._max:
                self._structures.popitem(last=False)
        else:
            self._structures.move_to_end(key)
        return s

    def cover(self, table: PowerTable, lower: FloatArray, upper: FloatArray) -> ConvexCover:
        h = hashlib.blake2b(digest_size=16)
        for ax in table.axes:
            h.update(np.ascontiguousarray(ax, dtype=np.float64).tobytes())
            h.update(b"|")
        h.update(np.ascontiguousarray(table.values_w, dtype=np.float64).tobytes())
        h.update(np.asarray(lower, np.float64).tobytes() + np.asarray(upper, np.float64).tobytes())
        h.update("|".join(table.axis_names).encode())
        key = h.digest()
        c = self._covers.get(key)
        if c is None:
            c = fit_convex_cover(table, lower, upper)
            self._covers[key] = c
            while len(self._covers) > self._max:
                self._covers.popitem(last=False)
        return c


@dataclass(frozen=True, slots=True)
class Setup:
    """Per-call numbers derived from the problem (bounds after rate-limit reconciliation)."""

    covers: tuple[ConvexCover, ...]
    cols: tuple[tuple[int, ...], ...]
    rate: FloatArray  # (N, n_tee) effective max change into step k (row 0 unused)
    tee_lo: FloatArray
    tee_hi: FloatArray
    e_scale: float
    ranges: FloatArray  # (n_qos + n_tee,) global range for the change penalty


def setup(problem: PlanningProblem, cache: PlanCache) -> Setup:
    qv, tv = problem.qos, problem.tee
    cols = tuple(tuple(c) for c in problem.table_columns())
    covers = tuple(cache.cover(t, qv.lower[:, list(c)].min(axis=0),
                               qv.upper[:, list(c)].max(axis=0))
                   for t, c in zip(problem.power_tables, cols, strict=True))
    n_steps, nt = problem.n_steps, tv.n
    tee_range = tv.upper.max(axis=0) - tv.lower.min(axis=0) if nt else np.zeros(0)
    base_rate = np.where(np.isfinite(tv.max_change_per_step), tv.max_change_per_step,
                         tee_range + 1.0)
    rate = np.tile(base_rate, (n_steps, 1))
    lo, hi = tv.lower.copy(), tv.upper.copy()
    if nt and problem.tee_now is not None:
        now = problem.tee_now
        lo0, hi0 = np.maximum(lo[0], now - base_rate), np.minimum(hi[0], now + base_rate)
        ok = lo0 <= hi0  # otherwise the stage's bounds force a jump: bounds only
        lo[0], hi[0] = np.where(ok, lo0, lo[0]), np.where(ok, hi0, hi[0])
    if nt and n_steps > 1 and not (np.all(lo[1:] == lo[1]) and np.all(hi[1:] == hi[1])
                                   and np.all(lo[1] <= hi[0] + base_rate)
                                   and np.all(hi[1] >= lo[0] - base_rate)):
        # Reconcile rate limits with changing bounds (stage changes): forward reachable sets;
        # where a stage's bounds cannot be reached at the rate limit, allow the needed jump.
        r_lo, r_hi = lo[0].copy(), hi[0].copy()
        for k in range(1, n_steps):
            gap = np.maximum(lo[k] - (r_hi + rate[k]), (r_lo - rate[k]) - hi[k])
            rate[k] = np.where(gap > 0, rate[k] + gap, rate[k])
            r_lo = np.maximum(lo[k], r_lo - rate[k])
            r_hi = np.minimum(hi[k], r_hi + rate[k])
    span = max(abs(problem.usable_energy_j - problem.reserve_j),
               float(np.abs(problem.flight_energy_j).sum()), 1.0)
    # A power of two: exact scaling, and the same from one period to the next, so the
    # constraint matrix (hence Clarabel's equilibration) does not change within a stage.
    span = float(2.0 ** math.ceil(math.log2(span)))
    ranges = np.concatenate([qv.upper.max(axis=0) - qv.lower.min(axis=0), tee_range])
    return Setup(covers, cols, rate, lo, hi, span, ranges)


def padded_steps(n_steps: int) -> int:
    """Steps in the QP: N rounded up to a multiple of ``STEP_BUCKET``.

    The extra ghost steps have zero length (no energy, no value) and copy the last step's
    bounds, so they do not change the optimum; they let one Clarabel structure serve while
    the shrinking horizon loses up to ``STEP_BUCKET - 1`` steps.
    """
    return -(-n_steps // STEP_BUCKET) * STEP_BUCKET


def snap(x: FloatArray, lo: FloatArray, hi: FloatArray, ranges: FloatArray) -> FloatArray:
    """Clip to the bounds and snap values within the solver's tolerance onto them."""
    tol = SNAP * np.maximum(ranges, 1e-12)[None, :]
    out = np.clip(x, lo, hi)
    out = np.where(out - lo <= tol, lo, out)
    out = np.where(hi - out <= tol, hi, out)
    return np.asarray(out, dtype=np.float64)


def round_down_levels(problem: PlanningProblem, qos: FloatArray) -> FloatArray:
    out = qos.copy()
    qv = problem.qos
    for i, is_int in enumerate(qv.integer):
        if not is_int:
            continue
        s = qv.level_step[i]
        down = np.floor(qos[:, i] / s + 1e-7) * s
        first = np.ceil(qv.lower[:, i] / s - 1e-9) * s
        out[:, i] = np.minimum(np.maximum(down, first), qv.upper[:, i])
    return out


def value_bounds(problem: PlanningProblem) -> tuple[FloatArray, FloatArray]:
    """QoS fixed at the mission's minimum value (lower bound, upper for negative weight)."""
    qv = problem.qos
    at = np.where(qv.weights[None, :] >= 0, qv.lower, qv.upper)
    return round_down_levels(problem, at), round_down_levels(problem, at)


def fallback_greedy(problem: PlanningProblem, st: Setup) -> tuple[FloatArray, FloatArray]:
    """Minimum-energy plan without a solver: QoS at minimum value, TEE at least power."""
    qos = value_bounds(problem)[0]
    sens = problem.tee.sensitivity_w_per_unit
    target = np.where(sens[None, :] > 0, st.tee_lo, st.tee_hi)
    target = least_speed(problem, st.tee_lo, st.tee_hi, target)
    tee = target.copy()
    for k in range(1, problem.n_steps):
        tee[k] = np.clip(target[k], tee[k - 1] - st.rate[k], tee[k - 1] + st.rate[k])
        tee[k] = np.clip(tee[k], st.tee_lo[k], st.tee_hi[k])
    return qos, tee


def least_speed(problem: PlanningProblem, lo: FloatArray, hi: FloatArray,
                target: FloatArray) -> FloatArray:
    """``target`` with each :class:`~.problem.SpeedPower` column at the value of least
    power within ``lo..hi`` (per step, on a grid of 65 points: a solver-free fallback)."""
    if not problem.speed_power:
        return target
    out = target.copy()
    u = np.linspace(0.0, 1.0, 65)
    for col in {sp.column for sp in problem.speed_power}:
        v = lo[:, col, None] + (hi[:, col] - lo[:, col])[:, None] * u[None, :]  # (N, 65)
        w = np.zeros_like(v)
        for sp in problem.speed_power:
            if sp.column == col:
                w += sp.weight[:, None] * sp.power_w(v)
        out[:, col] = v[np.arange(v.shape[0]), np.argmin(w, axis=1)]
    return out


def fix_integers(problem: PlanningProblem, levels: FloatArray, lo: FloatArray,
                  hi: FloatArray) -> tuple[FloatArray, FloatArray]:
    mask = np.array(problem.qos.integer, dtype=bool)[None, :]
    return np.where(mask, levels, lo), np.where(mask, levels, hi)


def solve_cached(cache: PlanCache, key: tuple[object, ...], time_limit_s: float,
                 build: Callable[[bool], Assembled]) -> tuple[SolveResult, Assembled]:
    """Solve the QP ``build`` assembles on the cached structure of ``key``.

    ``build(pattern)`` gives the values, and the pattern's indices only when ``pattern``
    (the structure is not cached yet). Numerical trouble on the fast path is retried once
    with iterative refinement on (its own cached structure); the result counts both solves.
    """
    structure = cache.lookup(key)
    asm = build(structure is None)
    if structure is None:
        structure = cache.structure(key, asm, time_limit_s)
    res = structure.solve(asm.p_vals, asm.q, asm.a_vals, asm.b)
    if res.status in RETRY:
        log.info("planner: retrying with refinement", extra={"solver_status": res.status.value})
        first = res
        robust = cache.lookup(key, robust=True)
        if robust is None:
            robust = cache.structure(key, build(True), time_limit_s, robust=True)
        res = robust.solve(asm.p_vals, asm.q, asm.a_vals, asm.b)
        res = dataclasses.replace(res, solve_time_s=res.solve_time_s + first.solve_time_s,
                                  iterations=res.iterations + first.iterations)
    return res, asm

"""Robust shrinking-horizon MPC over the rest of the mission: :func:`plan`.

Decision vector, step by step (block ``k`` of size ``m = n_qos + n_tee + n_tables + 1``)::

    x_k = [ qos_k (n_qos) | tee_k (n_tee) | t_k (n_tables, W) | c_k (1) ]

``t_k[m]`` is the epigraph variable of table m's convex cover (``t >= f_m(qos)``, see
:mod:`convex_power`), ``c_k`` the cumulative predicted energy in units of ``E_s`` J.

Constraints in Clarabel form (zero cone first, then the non-negative cone, ``A x <= b``)::

    c_k - c_{k-1} - step_k/E_s (sum_j s_j tee_kj + sum_m t_km)
        = (flight_k - step_k sum_j s_j nom_j)/E_s
    c_k <= (usable - reserve - z_alpha sigma_k)/E_s               (chance constraint, per k)
    lower_k <= qos_k, tee_k <= upper_k
    slopes_mj . qos_k[table m] - t_km <= -offset_mj                (every cover piece j)
    |tee_kj - tee_{k-1,j}| <= max_change_j                         (k >= 1)

Objective (minimised): ``-sum_k step_k/T sum_i w_i (x_ki - lower_ki)/(upper_ki - lower_ki)``
plus ``change_penalty * sum_k sum_i ((x_ki - x_{k-1,i})/range_i)^2`` (``x_{-1}`` = the values
in use now, when given). Mode ``max_endurance`` and the minimum-energy plan instead minimise
``sum_k c_k / N`` without the budget rows.
"""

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
from emplan_mav.core.planner.convex_power import ConvexCover, fit_convex_cover, table_power_w
from emplan_mav.core.planner.problem import (
    Plan,
    PlanMode,
    PlanningProblem,
    PlanStatus,
    PowerTable,
)

__all__ = ["Plan", "PlanCache", "PlanStatus", "evaluate_plan", "oracle_problem", "plan",
           "plan_oracle", "shift_plan"]

log = logging.getLogger(__name__)
STEP_BUCKET = 8
_SNAP = 1e-6  # of a variable's range: interior-point answers this close to a bound are on it
_BUDGET_GUARD = 1e-7  # of the energy scale E_s (about 0.1 J on a 1 MJ budget)
_RETRY = (SolveStatus.NUMERICAL_ERROR, SolveStatus.INSUFFICIENT_PROGRESS,
          SolveStatus.MAX_ITERATIONS, SolveStatus.OTHER)
FloatArray = np.ndarray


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

    def structure(self, key: tuple[object, ...], build: _Assembled,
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
class _Assembled:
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


@dataclass(frozen=True, slots=True)
class _Setup:
    """Per-call numbers derived from the problem (bounds after rate-limit reconciliation)."""

    covers: tuple[ConvexCover, ...]
    cols: tuple[tuple[int, ...], ...]
    rate: FloatArray  # (N, n_tee) effective max change into step k (row 0 unused)
    tee_lo: FloatArray
    tee_hi: FloatArray
    e_scale: float
    ranges: FloatArray  # (n_qos + n_tee,) global range for the change penalty


def _setup(problem: PlanningProblem, cache: PlanCache) -> _Setup:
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
    return _Setup(covers, cols, rate, lo, hi, span, ranges)


def padded_steps(n_steps: int) -> int:
    """Steps in the QP: N rounded up to a multiple of ``STEP_BUCKET``.

    The extra ghost steps have zero length (no energy, no value) and copy the last step's
    bounds, so they do not change the optimum; they let one Clarabel structure serve while
    the shrinking horizon loses up to ``STEP_BUCKET - 1`` steps.
    """
    return -(-n_steps // STEP_BUCKET) * STEP_BUCKET


def _t_index(st: _Setup) -> list[int | None]:
    """Epigraph variable slot of each table; None when its cover has one piece (folded)."""
    out: list[int | None] = []
    n = 0
    for cov in st.covers:
        if cov.n_pieces == 1:
            out.append(None)
        else:
            out.append(n)
            n += 1
    return out


def _block(problem: PlanningProblem, st: _Setup, *, accumulate: bool = True) -> int:
    """Variables per step; the cumulative-energy variable ``c_k`` only if ``accumulate``."""
    return (problem.qos.n + problem.tee.n + sum(i is not None for i in _t_index(st))
            + (1 if accumulate else 0))


def _final_budget_suffices(problem: PlanningProblem, st: _Setup, qos_lo: FloatArray,
                           qos_hi: FloatArray) -> bool:
    """True when the last budget row implies all the others (an exact reduction).

    If every step's energy is >= 0 at every point the QP allows, the cumulative energy
    ``c_k`` is non-decreasing; if moreover the tightened budget ``B_k`` is non-increasing
    (the cumulative standard deviation grows along the horizon), then ``c_N <= B_N`` gives
    ``c_k <= c_N <= B_N <= B_k`` for every k. The QP then needs one budget row and no
    accumulator: 2N fewer rows and N fewer variables (docs/algorithm.md, section 2).
    The energy bound is taken over the box: the TEE term at its least-energy corner and, for
    each table, the largest over its cover's planes of the plane's minimum on the QoS box
    (the epigraph variable is at least every plane).
    """
    if np.any(np.diff(problem.budget_j) > 0):
        return False
    step = problem.step_s
    sens, nom = problem.tee.sensitivity_w_per_unit, problem.tee.nominal
    tee_min = (np.minimum(sens * (st.tee_lo - nom), sens * (st.tee_hi - nom)).sum(axis=1)
               if problem.tee.n else np.zeros(problem.n_steps))
    power_min = tee_min
    for cov, cc in zip(st.covers, st.cols, strict=True):
        lo, hi = qos_lo[:, list(cc)], qos_hi[:, list(cc)]
        # (N, pieces): min over the box of each plane; the cover is at least the largest.
        plane_min = (np.minimum(lo[:, None, :] * cov.slopes[None], hi[:, None, :]
                                * cov.slopes[None]).sum(axis=2) + cov.offsets_w[None, :])
        power_min = power_min + plane_min.max(axis=1)
    return bool(np.all(problem.flight_energy_j + step * power_min >= 0.0))


def _assemble(problem: PlanningProblem, st: _Setup, qos_lo: FloatArray, qos_hi: FloatArray,
              *, budget: bool, energy_objective: bool, pattern: bool,
              final_only: bool = False) -> _Assembled:
    """Clarabel data (triplets in a fixed order); row/column indices only if ``pattern``.

    A cover with a single piece is affine: it is folded into the energy row instead of an
    epigraph variable and row. With ``final_only`` (see :func:`_final_budget_suffices`;
    needs ``budget`` and not ``energy_objective``) the budget is one inequality row on the
    total energy and there is no accumulator ``c_k``.
    """
    if final_only and (not budget or energy_objective):
        raise ValueError("final_only needs the budget and the value objective")
    nq, nt = problem.qos.n, problem.tee.n
    n_real = problem.n_steps
    n_steps = padded_steps(n_real)
    ghosts = n_steps - n_real

    def pad(a: FloatArray) -> FloatArray:
        # Ghost steps (zero length) repeat the last real step's bounds and budget.
        return np.concatenate([a, np.repeat(a[-1:], ghosts, axis=0)]) if ghosts else a

    tidx = _t_index(st)
    m = _block(problem, st, accumulate=not final_only)
    n = n_steps * m
    ks = np.arange(n_steps)
    base = ks * m
    step, es = pad(problem.step_s), st.e_scale
    if ghosts:
        step = step.copy()
        step[n_real:] = 0.0
    qos_lo, qos_hi = pad(qos_lo), pad(qos_hi)
    tee_lo, tee_hi, rate = pad(st.tee_lo), pad(st.tee_hi), pad(st.rate)
    sens, nom = problem.tee.sensitivity_w_per_unit, problem.tee.nominal
    rows: list[np.ndarray] = []
    cols: list[np.ndarray] = []
    vals: list[FloatArray] = []
    bs: list[FloatArray] = []
    empty = np.zeros(0, dtype=np.int64)

    def add(rr: np.ndarray | Callable[[], np.ndarray], cc: np.ndarray | Callable[[], np.ndarray],
            vv: FloatArray) -> None:
        # Index arrays may be given lazily: they are only needed to build the pattern.
        vals.append(np.asarray(vv, dtype=np.float64).reshape(-1))
        if pattern:
            ri = rr() if callable(rr) else rr
            ci = cc() if callable(cc) else cc
            rows.append(np.broadcast_to(ri, np.shape(vv)).reshape(-1))
            cols.append(np.broadcast_to(ci, np.shape(vv)).reshape(-1))

    # Energy of step k: const_k + (its terms in tee_k, t_k or the folded qos_k). With the
    # accumulator these are zero-cone rows  c_k - c_{k-1} - terms_k = const_k; with
    # ``final_only`` one row  sum_k terms_k <= B_N - sum_k const_k.
    ic = base + m - 1
    sign = 1.0 if final_only else -1.0
    erow = np.zeros(n_steps, np.int64) if final_only else ks
    if not final_only:
        add(lambda: ks, lambda: ic, np.ones(n_steps))
        add(lambda: ks[1:], lambda: ic[:-1], -np.ones(n_steps - 1))
    if nt:
        add(lambda: erow[:, None], lambda: base[:, None] + nq + np.arange(nt),
            sign * step[:, None] * sens[None, :] / es)
    folded_offset = np.zeros(n_steps)
    for mi, (cov, cc) in enumerate(zip(st.covers, st.cols, strict=True)):
        ti = tidx[mi]
        if ti is None:
            add(erow[:, None], base[:, None] + np.asarray(cc)[None, :],
                sign * step[:, None] * cov.slopes[0][None, :] / es)
            folded_offset += step * float(cov.offsets_w[0])
        else:
            add(erow, base + nq + nt + ti, sign * step / es)
    flight = np.concatenate([problem.flight_energy_j, np.zeros(ghosts)])
    const = (flight - step * float(sens @ nom) + folded_offset) / es
    if final_only:
        # A hair inside the budget so the solver's feasibility tolerance cannot overspend.
        bs.append(np.array([problem.budget_j[-1] / es - float(const.sum()) - _BUDGET_GUARD]))
        r = 1
        n_eq = 0
    else:
        bs.append(const)
        r = n_steps
        n_eq = r
    # Budget (chance constraint), per step on the accumulator.
    if budget and not final_only:
        add(lambda: r + ks, lambda: ic, np.ones(n_steps))
        # A hair inside the budget so the solver's feasibility tolerance cannot overspend.
        bs.append(pad(problem.budget_j) / es - _BUDGET_GUARD)
        r += n_steps
    # Bounds on QoS and TEE.
    nv = nq + nt
    var_all = (base[:, None] + np.arange(nv)).reshape(-1) if nv else empty
    if nv:
        lo = np.hstack([qos_lo, tee_lo])
        hi = np.hstack([qos_hi, tee_hi])
        nb = var_all.size
        r0 = r
        add(lambda: r0 + np.arange(nb), lambda: var_all, np.ones(nb))
        add(lambda: r0 + nb + np.arange(nb), lambda: var_all, -np.ones(nb))
        bs.append(hi.reshape(-1))
        bs.append(-lo.reshape(-1))
        r += 2 * nb
    # Epigraph of each (multi-piece) table cover.
    for mi, (cov, cc) in enumerate(zip(st.covers, st.cols, strict=True)):
        ti = tidx[mi]
        if ti is None:
            continue
        npc, d = cov.slopes.shape
        r0 = r
        add((r0 + np.arange(n_steps * npc)).reshape(n_steps, npc, 1),
            base[:, None, None] + np.asarray(cc)[None, None, :],
            np.broadcast_to(cov.slopes[None, :, :], (n_steps, npc, d)))
        add((r0 + np.arange(n_steps * npc)).reshape(n_steps, npc),
            (base + nq + nt + ti)[:, None], -np.ones((n_steps, npc)))
        bs.append(np.tile(-cov.offsets_w, n_steps))
        r += n_steps * npc
    # Rate limits on TEE parameters between consecutive steps.
    if nt and n_steps > 1:
        nr = (n_steps - 1) * nt
        tcur = (base[1:, None] + nq + np.arange(nt)).reshape(-1)
        for sign in (1.0, -1.0):
            r0 = r
            add(r0 + np.arange(nr), tcur, np.full(nr, sign))
            add(r0 + np.arange(nr), tcur - m, np.full(nr, -sign))
            bs.append(rate[1:].reshape(-1))
            r += nr
    # Objective.
    q = np.zeros(n)
    if energy_objective:
        q[ic[:n_real]] = 1.0 / n_real
    elif nv:
        frac = step / step.sum()
        lo_all = pad(np.hstack([problem.qos.lower, problem.tee.lower]))
        span = pad(np.hstack([problem.qos.upper, problem.tee.upper])) - lo_all
        w = np.concatenate([problem.qos.weights, problem.tee.weights])
        coef = np.where(span > 0, frac[:, None] * w[None, :] / np.where(span > 0, span, 1.0), 0)
        q[var_all] = -coef.reshape(-1)
    # The minimum-energy plan is the minimum: no change penalty may hold the QoS up.
    lam = 0.0 if energy_objective else problem.change_penalty
    rng = st.ranges
    inv2 = np.where(rng > 0, 1.0 / np.where(rng > 0, rng, 1.0) ** 2, 0.0)
    has_now = np.concatenate([
        np.full(nq, problem.qos_now is not None), np.full(nt, problem.tee_now is not None)])
    now = np.concatenate([
        problem.qos_now if problem.qos_now is not None else np.zeros(nq),
        problem.tee_now if problem.tee_now is not None else np.zeros(nt)])
    count = np.full((n_steps, nv), 2.0)
    count[0] = has_now.astype(np.float64) + (1.0 if n_steps > 1 else 0.0)
    if n_steps > 1:
        count[-1] = 1.0
    p_vals = [(2 * lam * count * inv2[None, :]).reshape(-1)]
    p_rows, p_cols = [var_all], [var_all]
    if n_steps > 1 and nv:
        p_vals.append(np.tile(-2 * lam * inv2, n_steps - 1))
        if pattern:
            cur = (base[1:, None] + np.arange(nv)).reshape(-1)
            p_rows.append(cur - m)
            p_cols.append(cur)
    if nv:
        q[base[0] + np.arange(nv)] += np.where(has_now, -2 * lam * now * inv2, 0.0)

    def cat(parts: list[np.ndarray]) -> np.ndarray:
        return np.concatenate(parts).astype(np.int64) if pattern else empty

    return _Assembled(
        n=n, n_rows=r, n_eq=n_eq, p_rows=cat(p_rows), p_cols=cat(p_cols),
        p_vals=np.concatenate(p_vals), q=q, a_rows=cat(rows), a_cols=cat(cols),
        a_vals=np.concatenate(vals), b=np.concatenate(bs))


def _solve(problem: PlanningProblem, st: _Setup, cache: PlanCache, qos_lo: FloatArray,
           qos_hi: FloatArray, *, budget: bool, energy_objective: bool) -> tuple[
               SolveResult, FloatArray, FloatArray]:
    final_only = (budget and not energy_objective
                  and _final_budget_suffices(problem, st, qos_lo, qos_hi))
    key = (padded_steps(problem.n_steps), problem.qos.n, problem.tee.n, st.cols,
           tuple(c.n_pieces for c in st.covers), budget, final_only, problem.time_limit_s)
    structure = cache.lookup(key)
    asm = _assemble(problem, st, qos_lo, qos_hi, budget=budget,
                    energy_objective=energy_objective, pattern=structure is None,
                    final_only=final_only)
    if structure is None:
        structure = cache.structure(key, asm, problem.time_limit_s)
    res = structure.solve(asm.p_vals, asm.q, asm.a_vals, asm.b)
    if res.status in _RETRY:
        # Numerical trouble on the fast path: retry once with iterative refinement on.
        log.info("planner: retrying with refinement", extra={"solver_status": res.status.value})
        first = res
        robust = cache.lookup(key, robust=True)
        if robust is None:
            full = _assemble(problem, st, qos_lo, qos_hi, budget=budget,
                             energy_objective=energy_objective, pattern=True,
                             final_only=final_only)
            robust = cache.structure(key, full, problem.time_limit_s, robust=True)
        res = robust.solve(asm.p_vals, asm.q, asm.a_vals, asm.b)
        res = dataclasses.replace(res, solve_time_s=res.solve_time_s + first.solve_time_s,
                                  iterations=res.iterations + first.iterations)
    m = _block(problem, st, accumulate=not final_only)
    n_pad = padded_steps(problem.n_steps)
    x = (res.x.reshape(n_pad, m) if res.x.size == asm.n else np.full((n_pad, m), np.nan))
    x = x[:problem.n_steps]
    nq, nt = problem.qos.n, problem.tee.n
    qos = _snap(x[:, :nq], qos_lo, qos_hi, st.ranges[:nq])
    tee = _snap(x[:, nq:nq + nt], st.tee_lo, st.tee_hi, st.ranges[nq:])
    return res, qos, tee


def _snap(x: FloatArray, lo: FloatArray, hi: FloatArray, ranges: FloatArray) -> FloatArray:
    """Clip to the bounds and snap values within the solver's tolerance onto them."""
    tol = _SNAP * np.maximum(ranges, 1e-12)[None, :]
    out = np.clip(x, lo, hi)
    out = np.where(out - lo <= tol, lo, out)
    out = np.where(hi - out <= tol, hi, out)
    return np.asarray(out, dtype=np.float64)


def _round_down_levels(problem: PlanningProblem, qos: FloatArray) -> FloatArray:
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


def _fill_up(problem: PlanningProblem, st: _Setup, levels: FloatArray, relaxed: FloatArray,
             tee: FloatArray) -> FloatArray:
    """After rounding down: raise integer QoS back by one level where the slack allows.

    Latest steps first (a raise at step j uses slack of the constraints k >= j only), each
    raise checked against the conservative cover with the relaxed TEE values, so the result
    stays feasible and the re-solve with the levels fixed has a feasible point.
    """
    qv = problem.qos
    out = levels.copy()
    _, cum, _, _ = evaluate_plan(problem, out, tee, covers=st.covers)
    slack = problem.budget_j - cum
    step = problem.step_s
    cols = problem.table_columns()
    for i in (i for i, is_int in enumerate(qv.integer) if is_int):
        if qv.weights[i] <= 0:
            continue
        for k in range(problem.n_steps - 1, -1, -1):
            up = out[k, i] + qv.level_step[i]
            if up > qv.upper[k, i] + 1e-9 or out[k, i] >= relaxed[k, i] - 1e-9:
                continue
            trial = out[k].copy()
            trial[i] = up
            d_e = 0.0
            for cov, c in zip(st.covers, cols, strict=True):
                if i in c:
                    d_e += float(cov.power_w(trial[c]) - cov.power_w(out[k, c])) * step[k]
            if d_e <= float(slack[k:].min()):
                out[k, i] = up
                slack[k:] -= d_e
    return out


def _value_bounds(problem: PlanningProblem) -> tuple[FloatArray, FloatArray]:
    """QoS fixed at the mission's minimum value (lower bound, upper for negative weight)."""
    qv = problem.qos
    at = np.where(qv.weights[None, :] >= 0, qv.lower, qv.upper)
    return _round_down_levels(problem, at), _round_down_levels(problem, at)


def _objective(problem: PlanningProblem, qos: FloatArray, tee: FloatArray,
               ranges: FloatArray) -> float:
    x = np.hstack([qos, tee])
    lo = np.hstack([problem.qos.lower, problem.tee.lower])
    span = np.hstack([problem.qos.upper, problem.tee.upper]) - lo
    w = np.concatenate([problem.qos.weights, problem.tee.weights])
    frac = problem.step_s / problem.step_s.sum()
    norm = np.where(span > 0, (x - lo) / np.where(span > 0, span, 1.0), 0.0)
    value = float((frac[:, None] * w[None, :] * norm).sum())
    inv = np.where(ranges > 0, 1.0 / np.where(ranges > 0, ranges, 1.0), 0.0)
    d = np.diff(x, axis=0) * inv
    pen = float((d**2).sum())
    now_parts = []
    if problem.qos_now is not None:
        now_parts.append((qos[0] - problem.qos_now) * inv[:problem.qos.n])
    if problem.tee_now is not None:
        now_parts.append((tee[0] - problem.tee_now) * inv[problem.qos.n:])
    pen += float(sum((p**2).sum() for p in now_parts))
    return value - problem.change_penalty * pen


def evaluate_plan(problem: PlanningProblem, qos: FloatArray, tee: FloatArray, *,
                  covers: tuple[ConvexCover, ...] | None = None,
                  cache: PlanCache | None = None) -> tuple[FloatArray, FloatArray, float, float]:
    """(energy_j, cumulative_j, margin_j, cover_excess_j) of a plan under ``problem``."""
    cache = PlanCache() if cache is None else cache
    cols = problem.table_columns()
    if covers is None:
        covers = _setup(problem, cache).covers
    step = problem.step_s
    flight = problem.flight_energy_j + step * (
        (tee - problem.tee.nominal[None, :]) @ problem.tee.sensitivity_w_per_unit)
    comp = np.zeros(problem.n_steps)
    excess = 0.0
    for cov, c, table in zip(covers, cols, problem.power_tables, strict=True):
        pts = qos[:, c]
        f = cov.power_w(pts)
        comp += f
        excess += float((step * (f - table_power_w(table, pts))).sum())
    energy = flight + step * comp
    cum = np.cumsum(energy)
    margin = float((problem.budget_j - cum).min())
    return energy, cum, margin, excess


def _make_plan(problem: PlanningProblem, status: PlanStatus, qos: FloatArray,  # noqa: PLR0917
               tee: FloatArray, st: _Setup, solve_time_s: float, iterations: int, *,
               message: str = "", endurance: bool = False) -> Plan:
    energy, cum, margin, excess = evaluate_plan(problem, qos, tee, covers=st.covers)
    endurance_s: float | None = None
    objective = _objective(problem, qos, tee, st.ranges)
    if endurance:
        endurance_s = _endurance_s(problem, energy, cum)
        objective = endurance_s
    for a in (qos, tee, energy, cum):
        a.setflags(write=False)
    return Plan(status=status, qos=qos, tee=tee, energy_j=energy, cumulative_j=cum,
                margin_j=margin,
                # An optimal plan meets the constraint (to the solver's tolerance, ~1e-6 J).
                shortfall_j=0.0 if status is PlanStatus.OPTIMAL else max(0.0, -margin),
                objective=objective,
                solve_time_s=solve_time_s, iterations=iterations, endurance_s=endurance_s,
                cover_excess_j=excess, message=message)


def _endurance_s(problem: PlanningProblem, energy: FloatArray, cum: FloatArray) -> float:
    """Time until the cumulative energy first exceeds the tightened budget (linear in-step)."""
    budget = problem.budget_j
    over = np.flatnonzero(cum > budget)
    if over.size == 0:
        return float(problem.step_s.sum())
    k = int(over[0])
    before = float(problem.step_s[:k].sum())
    prev = float(cum[k - 1]) if k > 0 else 0.0
    room = max(0.0, float(budget[k]) - prev)
    frac = min(1.0, room / energy[k]) if energy[k] > 0 else 0.0
    return before + frac * float(problem.step_s[k])


def shift_plan(plan_: Plan, n: int = 1) -> Plan:
    """Drop the first ``n`` steps (the last step is repeated so the length is kept)."""
    if n < 0:
        raise ValueError("n must be >= 0")
    rows = plan_.n_steps
    idx = np.minimum(np.arange(rows) + n, rows - 1)
    qos, tee = plan_.qos[idx], plan_.tee[idx]
    energy = plan_.energy_j[idx]
    cum = np.cumsum(energy)
    for a in (qos, tee, energy, cum):
        a.setflags(write=False)
    return dataclasses.replace(plan_, status=PlanStatus.PREVIOUS_SHIFTED, qos=qos, tee=tee,
                               energy_j=energy, cumulative_j=cum)


def _fit_rows(a: FloatArray, n_steps: int) -> FloatArray:
    idx = np.minimum(np.arange(n_steps), a.shape[0] - 1)
    out: FloatArray = a[idx].copy()
    return out


def _fallback_greedy(problem: PlanningProblem, st: _Setup) -> tuple[FloatArray, FloatArray]:
    """Minimum-energy plan without a solver: QoS at minimum value, TEE at least power."""
    qos = _value_bounds(problem)[0]
    sens = problem.tee.sensitivity_w_per_unit
    target = np.where(sens[None, :] > 0, st.tee_lo, st.tee_hi)
    tee = target.copy()
    for k in range(1, problem.n_steps):
        tee[k] = np.clip(target[k], tee[k - 1] - st.rate[k], tee[k - 1] + st.rate[k])
        tee[k] = np.clip(tee[k], st.tee_lo[k], st.tee_hi[k])
    return qos, tee


def _min_energy(problem: PlanningProblem, st: _Setup, cache: PlanCache, qos_lo: FloatArray,
                qos_hi: FloatArray) -> tuple[bool, FloatArray, FloatArray, float, int]:
    res, qos, tee = _solve(problem, st, cache, qos_lo, qos_hi, budget=False,
                           energy_objective=True)
    t, it = res.solve_time_s, res.iterations
    if not res.status.ok:
        return False, qos, tee, t, it
    if any(problem.qos.integer):
        fixed = _fix_integers(problem, _round_down_levels(problem, qos), qos_lo, qos_hi)
        res2, qos2, tee2 = _solve(problem, st, cache, fixed[0], fixed[1], budget=False,
                                  energy_objective=True)
        t, it = t + res2.solve_time_s, it + res2.iterations
        if res2.status.ok:
            return True, qos2, tee2, t, it
        return True, _round_down_levels(problem, qos), tee, t, it
    return True, qos, tee, t, it


def _fix_integers(problem: PlanningProblem, levels: FloatArray, lo: FloatArray,
                  hi: FloatArray) -> tuple[FloatArray, FloatArray]:
    mask = np.array(problem.qos.integer, dtype=bool)[None, :]
    return np.where(mask, levels, lo), np.where(mask, levels, hi)


def plan(problem: PlanningProblem, cache: PlanCache | None = None) -> Plan:
    """Plan QoS and TEE parameters for the rest of the mission (see the module docstring).

    ``cache``: the caller's own (a :class:`MissionEngine` holds one; there is no module-wide
    cache to share between threads); None plans with a fresh one, reusing nothing."""
    cache = PlanCache() if cache is None else cache
    st = _setup(problem, cache)
    qv = problem.qos
    if problem.mode is PlanMode.MAX_ENDURANCE:
        lo, hi = _value_bounds(problem)
        ok, qos, tee, t, it = _min_energy(problem, st, cache, lo, hi)
        if not ok:
            qos, tee = _fallback_greedy(problem, st)
            return _make_plan(problem, PlanStatus.FAILED_MIN_PLAN, qos, tee, st, t, it,
                              message="solver failed; greedy minimum plan", endurance=True)
        return _make_plan(problem, PlanStatus.OPTIMAL, qos, tee, st, t, it, endurance=True)

    res, qos, tee = _solve(problem, st, cache, qv.lower, qv.upper, budget=True,
                           energy_objective=False)
    t, it = res.solve_time_s, res.iterations
    rounding_failed = False
    if res.status.ok and any(qv.integer):
        levels = _fill_up(problem, st, _round_down_levels(problem, qos), qos, tee)
        for attempt in range(3):
            lo, hi = _fix_integers(problem, levels, qv.lower, qv.upper)
            res2, qos2, tee2 = _solve(problem, st, cache, lo, hi, budget=True,
                                      energy_objective=False)
            t, it = t + res2.solve_time_s, it + res2.iterations
            if res2.status.ok:
                return _make_plan(problem, PlanStatus.OPTIMAL, qos2, tee2, st, t, it)
            if not res2.status.infeasible:
                res = res2
                break
            # Rounding down raised the cover's power (non-monotone table): one level lower.
            log.info("planner: rounded QoS infeasible, lowering one level",
                     extra={"attempt": attempt})
            levels = _round_down_levels(problem, levels - np.asarray(qv.level_step)[None, :]
                                        * np.array(qv.integer)[None, :])
        else:
            res = dataclasses.replace(res, status=res2.status)
            rounding_failed = True
    if res.status.ok:
        return _make_plan(problem, PlanStatus.OPTIMAL, qos, tee, st, t, it)
    if res.status.infeasible:
        ok, qos, tee, t2, it2 = _min_energy(problem, st, cache, qv.lower, qv.upper)
        if not ok:
            qos, tee = _fallback_greedy(problem, st)
        p = _make_plan(problem, PlanStatus.INFEASIBLE_MIN_PLAN, qos, tee, st, t + t2, it + it2,
                       message="not even the minimum-energy plan fits")
        if p.shortfall_j <= 10 * _BUDGET_GUARD * st.e_scale:
            # Infeasible only by the solver guard (the budget fits exactly the minimum plan),
            # or no rounding of the feasible relaxation fitted: the minimum plan does fit.
            msg = ("integer rounding found no feasible levels; minimum-energy plan"
                   if rounding_failed else "the budget fits only the minimum plan")
            return dataclasses.replace(p, status=PlanStatus.OPTIMAL, shortfall_j=0.0,
                                       message=msg)
        log.warning("planner: infeasible, minimum-energy plan",
                    extra={"shortfall_j": p.shortfall_j})
        return p
    log.warning("planner: solver failed", extra={"solver_status": res.status.value})
    prev = problem.previous_plan
    if prev is not None and prev.qos.shape[1] == qv.n and prev.tee.shape[1] == problem.tee.n:
        shifted = shift_plan(prev, 1)
        qos = np.clip(_fit_rows(shifted.qos, problem.n_steps), qv.lower, qv.upper)
        tee = np.clip(_fit_rows(shifted.tee, problem.n_steps), st.tee_lo, st.tee_hi)
        return _make_plan(problem, PlanStatus.PREVIOUS_SHIFTED, qos, tee, st, t, it,
                          message=f"solver {res.status.value}; previous plan shifted")
    qos, tee = _fallback_greedy(problem, st)
    return _make_plan(problem, PlanStatus.FAILED_MIN_PLAN, qos, tee, st, t, it,
                      message=f"solver {res.status.value}; no previous plan")


def oracle_problem(problem: PlanningProblem, true_flight_energy_j: FloatArray, *,
                   true_usable_energy_j: float | None = None) -> PlanningProblem:
    """The same problem with the true future flight energy (simulation) and no uncertainty
    (so no capacity floor either: the usable energy is known)."""
    return dataclasses.replace(
        problem, flight_energy_j=np.asarray(true_flight_energy_j, dtype=np.float64),
        cumulative_std_j=np.zeros(problem.n_steps), battery_std_j=0.0,
        usable_floor_j=None, battery_floor_std_j=0.0,
        usable_energy_j=(problem.usable_energy_j if true_usable_energy_j is None
                         else float(true_usable_energy_j)),
        previous_plan=None)


def plan_oracle(problem: PlanningProblem, true_flight_energy_j: FloatArray, *,
                true_usable_energy_j: float | None = None,
                cache: PlanCache | None = None) -> Plan:
    """Evaluation yardstick: :func:`plan` on :func:`oracle_problem`."""
    return plan(oracle_problem(problem, true_flight_energy_j,
                               true_usable_energy_j=true_usable_energy_j), cache)


"""Robust shrinking-horizon MPC over the rest of the mission: :func:`plan`.

Decision vector, step by step (block ``k`` of size ``m = n_qos + n_tee + n_tables + 1``)::

    x_k = [ qos_k (n_qos) | tee_k (n_tee) | t_k (n_tables, W) | u_k (n_speed, W) | c_k (1) ]

``t_k[m]`` is the epigraph variable of table m's convex cover (``t >= f_m(qos)``, see
:mod:`convex_power`), ``u_k[s]`` that of the airspeed term s (``u >= a_j V + b_j`` for every
piece j of :class:`~.problem.SpeedPower`, docs/algorithm.md §3 "Airspeed as a decision"),
``c_k`` the cumulative predicted energy in units of ``E_s`` J.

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
import logging
from collections.abc import Callable

import numpy as np

from emplan_mav.core.planner import fly_fraction
from emplan_mav.core.planner.clarabel_adapter import SolveResult
from emplan_mav.core.planner.convex_power import ConvexCover, table_power_w
from emplan_mav.core.planner.problem import (
    Plan,
    PlanMode,
    PlanningProblem,
    PlanStatus,
    speed_energy_j,
)
from emplan_mav.core.planner.qp_common import (
    BUDGET_GUARD,
    STEP_BUCKET,
    PlanCache,
    padded_steps,
    solve_cached,
)
from emplan_mav.core.planner.qp_common import Assembled as _Assembled
from emplan_mav.core.planner.qp_common import Setup as _Setup
from emplan_mav.core.planner.qp_common import fallback_greedy as _fallback_greedy
from emplan_mav.core.planner.qp_common import fix_integers as _fix_integers
from emplan_mav.core.planner.qp_common import round_down_levels as _round_down_levels
from emplan_mav.core.planner.qp_common import setup as _setup
from emplan_mav.core.planner.qp_common import snap as _snap
from emplan_mav.core.planner.qp_common import value_bounds as _value_bounds

__all__ = [
    "STEP_BUCKET",
    "Plan",
    "PlanCache",
    "PlanStatus",
    "evaluate_plan",
    "oracle_problem",
    "padded_steps",
    "plan",
    "plan_oracle",
    "shift_plan",
]

log = logging.getLogger(__name__)
FloatArray = np.ndarray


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
            + len(problem.speed_power) + (1 if accumulate else 0))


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
    for sp in problem.speed_power:
        power_min = power_min + sp.weight * sp.least_w(st.tee_lo[:, sp.column],
                                                       st.tee_hi[:, sp.column])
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
    n_t = sum(i is not None for i in tidx)
    speed_slot = [nq + nt + n_t + si for si in range(len(problem.speed_power))]
    for sp, slot in zip(problem.speed_power, speed_slot, strict=True):
        add(erow, base + slot, sign * step * pad(sp.weight) / es)
    flight = np.concatenate([problem.flight_energy_j, np.zeros(ghosts)])
    const = (flight - step * float(sens @ nom) + folded_offset) / es
    if final_only:
        # A hair inside the budget so the solver's feasibility tolerance cannot overspend.
        bs.append(np.array([problem.budget_j[-1] / es - float(const.sum()) - BUDGET_GUARD]))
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
        bs.append(pad(problem.budget_j) / es - BUDGET_GUARD)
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
    # Epigraph of each airspeed term: a_j V_k - u_k <= -b_j.
    for sp, slot in zip(problem.speed_power, speed_slot, strict=True):
        npc = sp.n_pieces
        r0 = r
        rr = (r0 + np.arange(n_steps * npc)).reshape(n_steps, npc)
        add(rr, (base + nq + sp.column)[:, None],
            np.broadcast_to(sp.slopes_w_per_mps[None, :], (n_steps, npc)))
        add(rr, (base + slot)[:, None], -np.ones((n_steps, npc)))
        bs.append(np.tile(-sp.offsets_w, n_steps))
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
           tuple(c.n_pieces for c in st.covers), budget, final_only, problem.time_limit_s,
           tuple((sp.column, sp.n_pieces) for sp in problem.speed_power))
    res, asm = solve_cached(cache, key, problem.time_limit_s, lambda pattern: _assemble(
        problem, st, qos_lo, qos_hi, budget=budget, energy_objective=energy_objective,
        pattern=pattern, final_only=final_only))
    m = _block(problem, st, accumulate=not final_only)
    n_pad = padded_steps(problem.n_steps)
    x = (res.x.reshape(n_pad, m) if res.x.size == asm.n else np.full((n_pad, m), np.nan))
    x = x[:problem.n_steps]
    nq, nt = problem.qos.n, problem.tee.n
    qos = _snap(x[:, :nq], qos_lo, qos_hi, st.ranges[:nq])
    tee = _snap(x[:, nq:nq + nt], st.tee_lo, st.tee_hi, st.ranges[nq:])
    return res, qos, tee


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
    energy = flight + step * comp + speed_energy_j(problem, tee)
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
    phi = None if plan_.fly_fraction is None else plan_.fly_fraction[idx]
    for a in (qos, tee, energy, cum, *(() if phi is None else (phi,))):
        a.setflags(write=False)
    return dataclasses.replace(plan_, status=PlanStatus.PREVIOUS_SHIFTED, qos=qos, tee=tee,
                               energy_j=energy, cumulative_j=cum, fly_fraction=phi)


def _fit_rows(a: FloatArray, n_steps: int) -> FloatArray:
    idx = np.minimum(np.arange(n_steps), a.shape[0] - 1)
    out: FloatArray = a[idx].copy()
    return out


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

    if problem.cut_form:
        out = fly_fraction.plan_cut(problem, st, cache)
        if isinstance(out, Plan):
            if out.status is PlanStatus.INFEASIBLE_MIN_PLAN:
                log.debug("planner: infeasible, least-energy plan",
                          extra={"shortfall_j": out.shortfall_j})
            return out
        return _solver_failed(problem, st, out.status.value, out.solve_time_s,
                              out.iterations)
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
        if p.shortfall_j <= 10 * BUDGET_GUARD * st.e_scale:
            # Infeasible only by the solver guard (the budget fits exactly the minimum plan),
            # or no rounding of the feasible relaxation fitted: the minimum plan does fit.
            msg = ("integer rounding found no feasible levels; minimum-energy plan"
                   if rounding_failed else "the budget fits only the minimum plan")
            return dataclasses.replace(p, status=PlanStatus.OPTIMAL, shortfall_j=0.0,
                                       message=msg)
        log.debug("planner: infeasible, minimum-energy plan",
                  extra={"shortfall_j": p.shortfall_j})
        return p
    return _solver_failed(problem, st, res.status.value, t, it)


def _solver_failed(problem: PlanningProblem, st: _Setup, why: str, t: float, it: int
                   ) -> Plan:
    """The previous plan shifted by one step (clipped to the new bounds), or without one
    the minimum-energy plan of :func:`_fallback_greedy` (flying every step in full)."""
    log.warning("planner: solver failed", extra={"solver_status": why})
    qv = problem.qos
    prev = problem.previous_plan
    status, message = PlanStatus.FAILED_MIN_PLAN, f"solver {why}; no previous plan"
    if prev is not None and prev.qos.shape[1] == qv.n and prev.tee.shape[1] == problem.tee.n:
        shifted = shift_plan(prev, 1)
        qos = np.clip(_fit_rows(shifted.qos, problem.n_steps), qv.lower, qv.upper)
        tee = np.clip(_fit_rows(shifted.tee, problem.n_steps), st.tee_lo, st.tee_hi)
        phi = (None if shifted.fly_fraction is None
               else _fit_rows(shifted.fly_fraction[:, None], problem.n_steps)[:, 0])
        status, message = PlanStatus.PREVIOUS_SHIFTED, f"solver {why}; previous plan shifted"
    else:
        qos, tee = _fallback_greedy(problem, st)
        phi = None
    if problem.cut_form:
        lo, hi = fly_fraction.phi_bounds(problem)
        phi = np.ones(problem.n_steps) if phi is None else np.clip(phi, lo, hi)
        return fly_fraction.make_plan(problem, st.covers, status, qos, tee, phi, t, it,
                                      message=message)
    return _make_plan(problem, status, qos, tee, st, t, it, message=message)


def oracle_problem(problem: PlanningProblem, true_flight_energy_j: FloatArray, *,
                   true_usable_energy_j: float | None = None,
                   information_matched: bool = False) -> PlanningProblem:
    """The same problem with the true future flight energy (simulation) and no flight
    uncertainty; the continuation after the recourse window is the true one too.

    Clairvoyant (the default): the usable energy is known too (``true_usable_energy_j``),
    so there is no capacity floor. ``information_matched``: the pack is known only as the
    daemon is told it (the problem's usable energy, its std and floor, at the same
    confidence); ``true_usable_energy_j`` is then ignored."""
    flight = np.asarray(true_flight_energy_j, dtype=np.float64)
    zero = np.zeros(problem.n_steps)
    if information_matched:
        out = dataclasses.replace(problem, flight_energy_j=flight, cumulative_std_j=zero,
                                  recourse_std_j=0.0, tail_std_j=0.0, previous_plan=None)
    else:
        out = dataclasses.replace(
            problem, flight_energy_j=flight, cumulative_std_j=zero, battery_std_j=0.0,
            usable_floor_j=None, battery_floor_std_j=0.0, recourse_std_j=0.0, tail_std_j=0.0,
            usable_energy_j=(problem.usable_energy_j if true_usable_energy_j is None
                             else float(true_usable_energy_j)),
            previous_plan=None)
    if out.cuttable is None:
        return out
    later = np.flatnonzero(~np.asarray(out.cuttable, dtype=bool)
                           & (np.arange(out.n_steps) >= out.recourse_steps))
    return dataclasses.replace(
        out, continuation_j=fly_fraction.continuation_min_j(out, later))


def plan_oracle(problem: PlanningProblem, true_flight_energy_j: FloatArray, *,
                true_usable_energy_j: float | None = None, information_matched: bool = False,
                cache: PlanCache | None = None) -> Plan:
    """Evaluation yardstick: :func:`plan` on :func:`oracle_problem`."""
    return plan(oracle_problem(problem, true_flight_energy_j,
                               true_usable_energy_j=true_usable_energy_j,
                               information_matched=information_matched), cache)

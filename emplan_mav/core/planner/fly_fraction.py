"""The survey's end as a decision: the plan with fly fractions (docs/algorithm.md §3).

Used by :func:`emplan_mav.core.planner.mpc.plan` when the problem has cuttable steps
(:attr:`PlanningProblem.cut_form`). Step ``k`` is flown for the fraction ``phi_k`` of its
length; its energy ``phi_k (F_k + dt_k (s·(tee_k − nom) + Σ_m f_m(qos_k))`` is bilinear in
``phi`` and the decisions, so the QP is written in the **perspective** variables
``y_k = phi_k qos_k`` and ``z_k = phi_k tee_k``, in which it is convex and exact:

* energy: ``phi_k (F_k − dt_k s·nom) + dt_k s·z_k + dt_k Σ_m t_km`` with the epigraph
  ``t_km ≥ a_j·y_k + b_j phi_k`` of every piece of the convex cover ``f_m = max_j a_j·x + b_j``
  (the perspective of a maximum of affine functions is the maximum of their perspectives),
  and the same ``u_ks ≥ a_j z_k[col] + b_j phi_k`` for every airspeed term s
  (:class:`~.problem.SpeedPower`), whose energy is ``dt_k weight_sk u_ks``;
* bounds: ``lo_k phi_k ≤ y_k, z_k ≤ hi_k phi_k``; ``phi_k`` in [0, 1] on cuttable steps,
  fixed at 1 elsewhere, and non-increasing between consecutive cuttable steps;
* value: ``dt_k/T Σ_i w_i (y_ki − L_i phi_k)/S_i``, the mission value (``core/evaluation.py``)
  of flying the fraction ``phi_k`` of the step at ``qos_k``, with ``L_i, S_i`` the variable's
  lower bound and span over the horizon;
* change penalty on ``x̃_k = y_k + (1 − phi_k) c`` (``c`` the value in use now): the QoS
  itself where the step is flown, and no jump where it is not;
* the TEE rate limit, exact between two fully flown steps, is relaxed by
  ``M (2 − phi_k − phi_{k−1})`` (``M`` the parameter's largest magnitude) across a cut,
  where the guidance's slew limiter, not the plan, carries the path.

Budget: the recourse row and the mean row of :mod:`problem` (two dense rows, no per-step
accumulator).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from emplan_mav.core.planner.clarabel_adapter import SolveResult
from emplan_mav.core.planner.convex_power import ConvexCover, table_power_w
from emplan_mav.core.planner.problem import Plan, PlanningProblem, PlanStatus, speed_energy_j
from emplan_mav.core.planner.qp_common import (
    BUDGET_GUARD,
    Assembled,
    PlanCache,
    Setup,
    fix_integers,
    padded_steps,
    round_down_levels,
    snap,
    solve_cached,
)

FloatArray = np.ndarray
_PHI_SNAP = 1e-6
_TIE_BREAK = 1e-3


def phi_bounds(problem: PlanningProblem) -> tuple[FloatArray, FloatArray]:
    """(lower, upper) of each step's fly fraction: [0, 1] where cuttable, else [1, 1]."""
    assert problem.cuttable is not None
    cut = np.asarray(problem.cuttable, dtype=bool)
    return np.where(cut, 0.0, 1.0), np.ones(problem.n_steps)


def value_scale(problem: PlanningProblem) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(L, S, mask): each variable's lower bound and span over the horizon, and (N, nv)
    whether it scores in step k (a tunable only while its path is flown)."""
    qv, tv = problem.qos, problem.tee
    lo = np.concatenate([qv.lower.min(axis=0), tv.lower.min(axis=0)])
    span = np.concatenate([qv.upper.max(axis=0), tv.upper.max(axis=0)]) - lo
    mask = np.ones((problem.n_steps, qv.n + tv.n))
    if tv.flown is not None:
        mask[:, qv.n:] = tv.flown
    return lo, span, mask


def continuation_min_j(problem: PlanningProblem, steps: np.ndarray) -> float:
    """The least energy of flying ``steps`` (indices) in full: minimum-value QoS (the
    table's own power there, not the cover's) and each TEE parameter at its least-power
    bound. The reserve guard's figure for the window; no solver involved."""
    if steps.size == 0:
        return 0.0
    qv, tv = problem.qos, problem.tee
    qos = np.where(qv.weights[None, :] >= 0, qv.lower, qv.upper)[steps]
    dt = problem.step_s[steps]
    sens, nom = tv.sensitivity_w_per_unit, tv.nominal
    tee_w = (np.minimum(sens * (tv.lower[steps] - nom), sens * (tv.upper[steps] - nom))
             .sum(axis=1) if tv.n else np.zeros(steps.size))
    comp = np.zeros(steps.size)
    for table, cols in zip(problem.power_tables, problem.table_columns(), strict=True):
        comp += table_power_w(table, qos[:, cols])
    for sp in problem.speed_power:  # the airspeed at its least-power speed
        c = sp.column
        comp += sp.weight[steps] * sp.least_w(tv.lower[steps, c], tv.upper[steps, c])
    return float(np.sum(problem.flight_energy_j[steps] + dt * (tee_w + comp)))


def recourse_shortfall_j(problem: PlanningProblem) -> float:
    """How far flying the recourse window at least energy, then the continuation, overruns
    the recourse budget (J, > 0: it does not fit; NaN without cuttable steps).

    Pure and solver-free: the engine's reserve guard acts on it whatever the solver does.
    """
    if problem.cuttable is None:
        return float("nan")
    window = np.arange(problem.recourse_steps)
    need = continuation_min_j(problem, window) + problem.continuation_j
    return need - problem.recourse_budget_j


def _assemble(problem: PlanningProblem, st: Setup, qos_lo: FloatArray,  # noqa: PLR0917
              qos_hi: FloatArray, phi_lo: FloatArray, phi_hi: FloatArray, *,
              energy_objective: bool) -> tuple[Assembled, int]:
    """The QP (module docstring) in Clarabel's form; one pattern per shape."""
    covers, cols, e_scale, ranges = st.covers, st.cols, st.e_scale, st.ranges
    tee_lo, tee_hi, rate = st.tee_lo, st.tee_hi, st.rate
    n_pad = padded_steps(problem.n_steps)
    qv, tv = problem.qos, problem.tee
    nq, nt = qv.n, tv.n
    nv = nq + nt
    n_real = problem.n_steps
    ghosts = n_pad - n_real

    def pad(a: FloatArray) -> FloatArray:
        return np.concatenate([a, np.repeat(a[-1:], ghosts, axis=0)]) if ghosts else a

    multi = [i for i, c in enumerate(covers) if c.n_pieces > 1]
    t_slot = {mi: s for s, mi in enumerate(multi)}
    n_speed = len(problem.speed_power)
    m = nv + len(multi) + n_speed + 1
    speed_slot = [nv + len(multi) + si for si in range(n_speed)]
    n = n_pad * m
    ks = np.arange(n_pad)
    base = ks * m
    iphi = base + m - 1
    step = pad(problem.step_s).copy()
    step[n_real:] = 0.0
    es = e_scale
    lo_all = np.hstack([pad(qos_lo), pad(tee_lo)])
    hi_all = np.hstack([pad(qos_hi), pad(tee_hi)])
    phi_lo, phi_hi = pad(phi_lo), pad(phi_hi)
    cut = pad(np.asarray(problem.cuttable, dtype=np.float64))
    rows: list[np.ndarray] = []
    colz: list[np.ndarray] = []
    vals: list[FloatArray] = []
    bs: list[FloatArray] = []
    r = 0

    def add(rr: np.ndarray, cc: np.ndarray, vv: FloatArray) -> None:
        vv = np.asarray(vv, dtype=np.float64)
        rows.append(np.broadcast_to(rr, vv.shape).reshape(-1))
        colz.append(np.broadcast_to(cc, vv.shape).reshape(-1))
        vals.append(vv.reshape(-1))

    # bounds in the perspective: y - hi phi <= 0 and lo phi - y <= 0
    var = base[:, None] + np.arange(nv)[None, :]
    nb = n_pad * nv
    if nv:
        rr = r + np.arange(nb).reshape(n_pad, nv)
        add(rr, var, np.ones((n_pad, nv)))
        add(rr, np.broadcast_to(iphi[:, None], (n_pad, nv)), -hi_all)
        rr = r + nb + np.arange(nb).reshape(n_pad, nv)
        add(rr, var, -np.ones((n_pad, nv)))
        add(rr, np.broadcast_to(iphi[:, None], (n_pad, nv)), lo_all)
        bs.append(np.zeros(2 * nb))
        r += 2 * nb
    add(r + ks, iphi, np.ones(n_pad))
    add(r + n_pad + ks, iphi, -np.ones(n_pad))
    bs += [phi_hi, -phi_lo]
    r += 2 * n_pad
    # epigraph of each multi-piece cover, in the perspective
    for mi in multi:
        cov, cc = covers[mi], np.asarray(cols[mi])
        npc, d = cov.slopes.shape
        rr = r + np.arange(n_pad * npc).reshape(n_pad, npc)
        add(rr[:, :, None], base[:, None, None] + cc[None, None, :],
            np.broadcast_to(cov.slopes[None], (n_pad, npc, d)))
        add(rr, np.broadcast_to(iphi[:, None], (n_pad, npc)),
            np.broadcast_to(cov.offsets_w[None, :], (n_pad, npc)))
        add(rr, np.broadcast_to((base + nv + t_slot[mi])[:, None], (n_pad, npc)),
            -np.ones((n_pad, npc)))
        bs.append(np.zeros(n_pad * npc))
        r += n_pad * npc
    for sp, slot in zip(problem.speed_power, speed_slot, strict=True):
        npc = sp.n_pieces
        rr = r + np.arange(n_pad * npc).reshape(n_pad, npc)
        add(rr, np.broadcast_to((base + nq + sp.column)[:, None], (n_pad, npc)),
            np.broadcast_to(sp.slopes_w_per_mps[None, :], (n_pad, npc)))
        add(rr, np.broadcast_to(iphi[:, None], (n_pad, npc)),
            np.broadcast_to(sp.offsets_w[None, :], (n_pad, npc)))
        add(rr, np.broadcast_to((base + slot)[:, None], (n_pad, npc)), -np.ones((n_pad, npc)))
        bs.append(np.zeros(n_pad * npc))
        r += n_pad * npc
    # TEE rate limits, relaxed across a cut
    if nt and n_pad > 1:
        big = np.maximum(np.abs(tv.lower).max(axis=0), np.abs(tv.upper).max(axis=0)) + 1.0
        zc = base[1:, None] + nq + np.arange(nt)[None, :]
        nr = (n_pad - 1) * nt
        for sign in (1.0, -1.0):
            rr = r + np.arange(nr).reshape(n_pad - 1, nt)
            add(rr, zc, np.full((n_pad - 1, nt), sign))
            add(rr, zc - m, np.full((n_pad - 1, nt), -sign))
            add(rr, np.broadcast_to(iphi[1:, None], (n_pad - 1, nt)),
                np.broadcast_to(big[None, :], (n_pad - 1, nt)))
            add(rr, np.broadcast_to(iphi[:-1, None], (n_pad - 1, nt)),
                np.broadcast_to(big[None, :], (n_pad - 1, nt)))
            bs.append((pad(rate)[1:] + 2.0 * big[None, :]).reshape(-1))
            r += nr
    # a stage once cut does not resume: phi_k <= phi_{k-1} between cuttable steps
    if n_pad > 1:
        mono = r + np.arange(n_pad - 1)
        add(mono, iphi[1:], np.ones(n_pad - 1))
        add(mono, iphi[:-1], -np.ones(n_pad - 1))
        bs.append(np.where((cut[1:] > 0) & (cut[:-1] > 0), 0.0, 1.0))
        r += n_pad - 1
    # each step's energy as coefficients on its variables (units of E_s)
    sens, nom = tv.sensitivity_w_per_unit, tv.nominal
    flight = np.concatenate([problem.flight_energy_j, np.zeros(ghosts)])
    phi_coef = flight - step * float(sens @ nom)
    e_rows: list[tuple[np.ndarray, FloatArray]] = []
    if nt:
        e_rows.append((base[:, None] + nq + np.arange(nt)[None, :],
                       step[:, None] * sens[None, :]))
    for mi, (cov, cols_m) in enumerate(zip(covers, cols, strict=True)):
        if mi in t_slot:
            e_rows.append(((base + nv + t_slot[mi])[:, None], step[:, None]))
        else:  # one piece: affine, folded into the energy
            e_rows.append((base[:, None] + np.asarray(cols_m)[None, :],
                           step[:, None] * cov.slopes[0][None, :]))
            phi_coef = phi_coef + step * float(cov.offsets_w[0])
    for sp, slot in zip(problem.speed_power, speed_slot, strict=True):
        e_rows.append(((base + slot)[:, None], (step * pad(sp.weight))[:, None]))
    e_rows.append((iphi[:, None], phi_coef[:, None]))
    in_window = (ks < problem.recourse_steps).astype(np.float64)
    if not energy_objective:
        for row, weight, budget in ((r, in_window, problem.recourse_budget_j
                                     - problem.continuation_j),
                                    (r + 1, np.ones(n_pad), problem.mean_budget_j)):
            for cc_, vv in e_rows:
                add(np.full(cc_.shape, row), cc_, vv * weight[:, None] / es)
            bs.append(np.array([budget / es - BUDGET_GUARD]))
        r += 2
    # objective
    q = np.zeros(n)
    if energy_objective:
        for cc_, vv in e_rows:
            np.add.at(q, cc_.reshape(-1), (vv / es / n_real).reshape(-1))
    lam = 0.0 if energy_objective else problem.change_penalty
    lg, span, mask = value_scale(problem)
    if not energy_objective and nv:
        w = np.concatenate([qv.weights, tv.weights])
        coef = np.where(span > 0, w / np.where(span > 0, span, 1.0), 0.0)
        frac = (step / step.sum())[:, None] * pad(mask) * coef[None, :]
        q[var.reshape(-1)] -= frac.reshape(-1)
        q[iphi] += (frac * lg[None, :]).sum(axis=1)
    if not energy_objective:
        # among plans of equal value, the one that flies first and cuts once (not every
        # step in part): a tie-break well below any value term
        q[iphi] -= _TIE_BREAK * (step / step.sum()) * (n_pad - ks) / n_pad
    has_now = np.concatenate([np.full(nq, problem.qos_now is not None),
                              np.full(nt, problem.tee_now is not None)])
    now = np.concatenate([problem.qos_now if problem.qos_now is not None else lg[:nq],
                          problem.tee_now if problem.tee_now is not None else lg[nq:]])
    inv2 = np.where(ranges > 0, 1.0 / np.where(ranges > 0, ranges, 1.0) ** 2, 0.0)
    a = 2.0 * lam * inv2  # (nv,)
    count = np.full((n_pad, nv), 2.0)
    count[0] = has_now.astype(np.float64) + (1.0 if n_pad > 1 else 0.0)
    if n_pad > 1:
        count[-1] = 1.0
    pr: list[np.ndarray] = []
    pc: list[np.ndarray] = []
    pv: list[FloatArray] = []

    def padd(rr: np.ndarray, cc: np.ndarray, vv: FloatArray) -> None:
        vv = np.asarray(vv, dtype=np.float64)
        pr.append(np.broadcast_to(rr, vv.shape).reshape(-1))
        pc.append(np.broadcast_to(cc, vv.shape).reshape(-1))
        pv.append(vv.reshape(-1))

    if nv:
        iphi_b = np.broadcast_to(iphi[:, None], (n_pad, nv))
        padd(var, var, a[None, :] * count)
        padd(var, iphi_b, -now[None, :] * a[None, :] * count)
        padd(iphi, iphi, (count * (now**2 * a)[None, :]).sum(axis=1))
        if n_pad > 1:
            padd(var[:-1], var[1:], np.broadcast_to(-a[None, :], (n_pad - 1, nv)))
            padd(iphi_b[:-1], var[1:], np.broadcast_to((now * a)[None, :], (n_pad - 1, nv)))
            padd(var[:-1], iphi_b[1:], np.broadcast_to((now * a)[None, :], (n_pad - 1, nv)))
            padd(iphi[:-1], iphi[1:], np.full(n_pad - 1, -float(np.sum(now**2 * a))))
    p_rows = np.concatenate(pr).astype(np.int64) if pr else np.zeros(0, np.int64)
    p_cols = np.concatenate(pc).astype(np.int64) if pc else np.zeros(0, np.int64)
    p_vals = np.concatenate(pv) if pv else np.zeros(0)
    return Assembled(n=n, n_rows=r, n_eq=0, p_rows=p_rows, p_cols=p_cols, p_vals=p_vals,
                     q=q, a_rows=np.concatenate(rows).astype(np.int64),
                     a_cols=np.concatenate(colz).astype(np.int64),
                     a_vals=np.concatenate(vals), b=np.concatenate(bs)), m


def recover(problem: PlanningProblem, st: Setup, x: FloatArray, block: int,  # noqa: PLR0917
            qos_lo: FloatArray, qos_hi: FloatArray, phi_lo: FloatArray, phi_hi: FloatArray
            ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(qos, tee, phi) from the perspective solution: the decisions are y/phi and z/phi
    where a step is flown; where it is not, the minimum-value QoS and the last flown TEE."""
    nq, nt = problem.qos.n, problem.tee.n
    xs = x.reshape(-1, block)[:problem.n_steps]
    phi = np.clip(xs[:, -1], phi_lo, phi_hi)
    phi = np.where(phi <= _PHI_SNAP, 0.0, np.where(phi >= 1.0 - _PHI_SNAP, 1.0, phi))
    flown = phi > 0
    div = np.where(flown, phi, 1.0)[:, None]
    qmin = np.where(problem.qos.weights[None, :] >= 0, qos_lo, qos_hi)
    qos = np.where(flown[:, None], snap(xs[:, :nq] / div, qos_lo, qos_hi, st.ranges[:nq]),
                   qmin)
    tee_lo, tee_hi = st.tee_lo, st.tee_hi
    tee = snap(xs[:, nq:nq + nt] / div, tee_lo, tee_hi, st.ranges[nq:])
    for k in range(1, problem.n_steps):
        if not flown[k]:
            tee[k] = np.clip(tee[k - 1], tee_lo[k], tee_hi[k])
    return qos, tee, phi


def evaluate(problem: PlanningProblem, covers: tuple[ConvexCover, ...], qos: FloatArray,
             tee: FloatArray, phi: FloatArray) -> tuple[FloatArray, FloatArray, float, float]:
    """(energy_j, cumulative_j, margin_j, cover_excess_j) of a plan with fly fractions;
    the margin is the smaller slack of the recourse row and the mean row."""
    step = problem.step_s
    tv = problem.tee
    power = problem.flight_energy_j / step + (tee - tv.nominal[None, :]) @ tv.sensitivity_w_per_unit
    excess = 0.0
    for cov, c, table in zip(covers, problem.table_columns(), problem.power_tables,
                             strict=True):
        f = cov.power_w(qos[:, c])
        power = power + f
        excess += float((phi * step * (f - table_power_w(table, qos[:, c]))).sum())
    energy = phi * (step * power + speed_energy_j(problem, tee))
    cum = np.cumsum(energy)
    window = float(cum[problem.recourse_steps - 1]) + problem.continuation_j
    margin = min(problem.recourse_budget_j - window, problem.mean_budget_j - float(cum[-1]))
    return energy, cum, margin, excess


def flown_value(problem: PlanningProblem, qos: FloatArray, tee: FloatArray,
                phi: FloatArray) -> float:
    """The plan's normalised mission value (the QP's value term, without the penalty)."""
    lg, span, mask = value_scale(problem)
    x = np.hstack([qos, tee])
    w = np.concatenate([problem.qos.weights, problem.tee.weights])
    xn = np.where(span > 0, (x - lg) / np.where(span > 0, span, 1.0), 0.0)
    frac = problem.step_s / problem.step_s.sum()
    return float((frac[:, None] * phi[:, None] * mask * w[None, :] * xn).sum())


def make_plan(problem: PlanningProblem, covers: tuple[ConvexCover, ...],  # noqa: PLR0917
              status: PlanStatus, qos: FloatArray, tee: FloatArray, phi: FloatArray,
              solve_time_s: float, iterations: int, message: str = "") -> Plan:
    energy, cum, margin, excess = evaluate(problem, covers, qos, tee, phi)
    for arr in (qos, tee, phi, energy, cum):
        arr.setflags(write=False)
    return Plan(status=status, qos=qos, tee=tee, energy_j=energy, cumulative_j=cum,
                margin_j=margin,
                shortfall_j=0.0 if status is PlanStatus.OPTIMAL else max(0.0, -margin),
                objective=flown_value(problem, qos, tee, phi), solve_time_s=solve_time_s,
                iterations=iterations, cover_excess_j=excess, message=message,
                fly_fraction=phi)


def _solve(problem: PlanningProblem, st: Setup, cache: PlanCache,  # noqa: PLR0917
           qos_lo: FloatArray, qos_hi: FloatArray, phi_lo: FloatArray, phi_hi: FloatArray, *,
           energy_objective: bool) -> tuple[SolveResult, FloatArray, FloatArray, FloatArray]:
    key = ("fly_fraction", padded_steps(problem.n_steps), problem.qos.n, problem.tee.n,
           st.cols, tuple(c.n_pieces for c in st.covers), energy_objective,
           problem.time_limit_s, tuple((sp.column, sp.n_pieces) for sp in problem.speed_power))
    qp, block = _assemble(problem, st, qos_lo, qos_hi, phi_lo, phi_hi,
                          energy_objective=energy_objective)
    # (the pattern is always built here: one assembly serves both solves)
    res, _ = solve_cached(cache, key, problem.time_limit_s, lambda _pattern: qp)
    x = res.x if res.x.size == qp.n else np.full(qp.n, np.nan)
    qos, tee, phi = recover(problem, st, np.nan_to_num(x), block, qos_lo, qos_hi, phi_lo,
                            phi_hi)
    return res, qos, tee, phi


def _branch(problem: PlanningProblem, st: Setup, cache: PlanCache, phi_lo: FloatArray,
            phi_hi: FloatArray) -> tuple[Plan | SolveResult, float, int]:
    """The optimal plan within these fly-fraction bounds (a :class:`SolveResult` when the
    solver failed or the bounds leave no feasible plan), with the solve time and iterations.

    Integer QoS: the relaxation's ``y/phi`` rounded down to levels, then re-solved with the
    levels fixed (``y = level·phi``), so the energy rounding frees goes to flying longer;
    a level lower at most three times if rounding raised the cover's power.
    """
    qv = problem.qos
    res, qos, tee, phi = _solve(problem, st, cache, qv.lower, qv.upper, phi_lo, phi_hi,
                                energy_objective=False)
    t, it = res.solve_time_s, res.iterations
    if res.status.ok and any(qv.integer):
        levels = round_down_levels(problem, qos)
        for _ in range(3):
            lo, hi = fix_integers(problem, levels, qv.lower, qv.upper)
            res, qos, tee, phi = _solve(problem, st, cache, lo, hi, phi_lo, phi_hi,
                                        energy_objective=False)
            t, it = t + res.solve_time_s, it + res.iterations
            if not res.status.infeasible:
                break
            levels = round_down_levels(problem, levels - np.asarray(qv.level_step)[None, :]
                                       * np.array(qv.integer)[None, :])
    if not res.status.ok:
        return res, t, it
    return make_plan(problem, st.covers, PlanStatus.OPTIMAL, qos, tee, phi, t, it), t, it


def plan_cut(problem: PlanningProblem, st: Setup, cache: PlanCache
             ) -> Plan | SolveResult:
    """Plan with fly fractions; a :class:`SolveResult` when the solver failed (the caller
    falls back on the previous plan), else the plan.

    When the current stage may be cut inside the recourse window (step 0), the union of
    "fly the window, decide later" and "end the stage inside the window" is not convex:
    its hull holds plans that fly part of the window and the stage after it, which the
    recourse row would under-count. So the two are solved apart: **continue** (phi_0 = 1,
    the window flown; the stage may end at any later step) and, when that is infeasible or
    ends the stage in the very next step, **end now** (phi_k = 0 after step 0: the stage
    ends within the window, at the fraction phi_0 the plan chooses). The better plan by
    value is the plan; both rows are exact in both.
    """
    lo, hi = phi_bounds(problem)
    cut = np.asarray(problem.cuttable, dtype=bool)
    if problem.recourse_steps == 1 and cut[0]:
        go_lo = lo.copy()
        go_lo[0] = 1.0
        go, t, it = _branch(problem, st, cache, go_lo, hi)
        best = go if isinstance(go, Plan) else None
        if (best is None or best.fly_fraction is None or best.n_steps < 2
                or best.fly_fraction[1] < 1.0):
            stop_hi = hi.copy()
            stop_hi[1:][cut[1:]] = 0.0
            stop, t2, it2 = _branch(problem, st, cache, lo, stop_hi)
            t, it = t + t2, it + it2
            if isinstance(stop, Plan) and (best is None or stop.objective > best.objective):
                best = stop
        failed = go if not isinstance(go, Plan) else None
    else:
        only, t, it = _branch(problem, st, cache, lo, hi)
        best = only if isinstance(only, Plan) else None
        failed = only if not isinstance(only, Plan) else None
    if best is not None:
        return dataclasses.replace(best, solve_time_s=t, iterations=it)
    assert failed is not None
    if not failed.status.infeasible:
        return failed
    # not even ending the stage now and flying the rest at least energy fits: the
    # least-energy plan
    res3, qos, tee, phi = _solve(problem, st, cache, problem.qos.lower, problem.qos.upper,
                                 lo, hi, energy_objective=True)
    t, it = t + res3.solve_time_s, it + res3.iterations
    if not res3.status.ok:
        return res3
    qos = round_down_levels(problem, qos)
    # Infeasible means the window at least energy and the continuation do not fit, nor
    # ending the stage within the window: the reserve guard's condition, and the guard
    # (with its confirmation) ends the stage; the shortfall reported is the guard's
    # figure, by how much flying on is short.
    p = make_plan(problem, st.covers, PlanStatus.INFEASIBLE_MIN_PLAN, qos, tee, phi, t, it,
                  message="flying on does not keep the reserve: the stage is to be cut")
    return dataclasses.replace(p, shortfall_j=max(p.shortfall_j,
                                                  recourse_shortfall_j(problem), 0.0))

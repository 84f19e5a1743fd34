"""The airspeed's power terms of the planning problem, as convex piecewise-linear covers
(docs/algorithm.md §3 "Airspeed as a decision"); plain numbers and callables, no mission.

A term is a function ``f(V)`` (W) over an airspeed interval ``[lo, hi]``; the planner needs
it convex and never below ``f``. :func:`lifted_cover` samples ``f`` on a grid of
``GRID_STEP_MPS``, takes the convex hull from above of the samples (each value raised to the
largest of the chords through consecutive samples: a convex sequence at least every
sample), whose chords are the pieces (merged where one chord is within ``MERGE_TOL_W`` of
several), and lifts every piece by the largest excess of ``f``
over them on a grid ``REFINE`` times finer (0 when ``f`` is convex: its chords are above
it), plus ``(L + |a|)·h/2`` with ``h`` the fine grid's step, ``L`` the largest slope of
``f`` between fine-grid points and ``|a|`` the pieces' largest: between two fine-grid
points at which the cover is at least ``f``, a function of slope at most ``L`` exceeds a
line of slope ``a`` by at most that. The cover is then convex by construction and at least
``f`` on the interval wherever ``f``'s slope between fine-grid points is what its
differences there show (``z·σ_Δ`` has a kink at ``V_ref``, not a cusp: ``σ_Δ`` is a norm
of ``φ(V) − φ(V_ref)``, Lipschitz in V).

Two terms (:func:`time_term`, :func:`distance_term`): a step that ends on time flies its
seconds whatever the airspeed, and adds ``ΔP(V) = P(V) − P(V_ref) + z·σ_Δ(V)`` to the flight
power (``σ_Δ`` the std of that difference from the curve's covariance: the curve's error is
the same in every step, so it adds linearly along the horizon, and ``σ_total ≤ σ_rest +
σ_Δ`` makes the linear addition conservative). A step of a stage that ends on distance
(laps, a reach) covers the distance its seconds cover at ``V_ref``; at ``V`` it takes
``r(V)`` times as long, ``r = Vg(V_ref)/Vg(V)``, and its energy per nominal second is
``r·(B + ΔP(V)) − B`` with ``B`` the flight and compute power at ``V_ref``. Along a path the
ratio lies between its tail-wind and head-wind values ``(V_ref ± w)/(V ± w)`` (a
cross-wind's is their geometric mean), and the expression is affine in ``r`` and in ``B``:
the term is its maximum over ``w`` in ``{−w_max, +w_max}`` and ``B`` in ``[B_lo, B_hi]``.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

FloatArray = np.ndarray
#: the cover's grid (m/s): the planner's choice is within one interval of the optimum
GRID_STEP_MPS = 0.5
#: the largest over-statement (W) a merge of consecutive pieces into one chord may add
MERGE_TOL_W = 0.15
#: the check grid's refinement over the cover's grid
REFINE = 32
#: the least ground speed (m/s) in the worst wind direction (and V − w above it)
GROUND_SPEED_FLOOR_MPS = 4.0

Curve = Callable[[FloatArray], FloatArray]


def convex_over(v: FloatArray, u: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Slopes and offsets of the chords through ``(v, c)``, ``c`` the samples ``u`` each
    raised to the largest chord of consecutive samples there: a convex sequence, so the
    maximum of its chords is its piecewise-linear interpolation, at least every sample.
    Consecutive chords are merged where one chord is within ``MERGE_TOL_W`` of them
    (:func:`_knots`): fewer pieces, fewer rows in the QP."""
    v = np.asarray(v, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    if v.size < 2:
        return np.zeros(1), np.array([float(u.max())])
    a = np.diff(u) / np.diff(v)
    b = u[:-1] - a * v[:-1]
    c = np.maximum(np.max(a[None, :] * v[:, None] + b[None, :], axis=1), u)
    knots = _knots(v, c)
    vk, ck = v[knots], c[knots]
    slopes = np.diff(ck) / np.diff(vk)
    return slopes, ck[:-1] - slopes * vk[:-1]


def _knots(v: FloatArray, c: FloatArray, tol_w: float | None = None) -> list[int]:
    """The samples kept as the cover's knots: from each knot, the farthest sample whose
    chord is within ``MERGE_TOL_W`` above every sample between (a chord of a convex
    sequence is above it: merging only raises the cover, by at most the tolerance)."""
    tol = MERGE_TOL_W if tol_w is None else tol_w
    out, i, n = [0], 0, v.size
    while i < n - 1:
        k = i + 1
        while k + 1 < n:
            j = np.arange(i + 1, k + 2)
            chord = c[i] + (c[k + 1] - c[i]) * (v[j] - v[i]) / (v[k + 1] - v[i])
            if float(np.max(chord[:-1] - c[j[:-1]])) > tol:
                break
            k += 1
        out.append(k)
        i = k
    return out


def lifted_cover(f: Curve, lo_mps: float, hi_mps: float,
                 step_mps: float = GRID_STEP_MPS) -> tuple[FloatArray, FloatArray]:
    """A convex piecewise-linear cover of ``f`` on ``[lo, hi]`` (module docstring)."""
    if not (math.isfinite(lo_mps) and math.isfinite(hi_mps)) or hi_mps < lo_mps:
        raise ValueError("the interval must be finite and ordered")
    n = max(2, math.ceil((hi_mps - lo_mps) / step_mps - 1e-9) + 1)
    if hi_mps - lo_mps <= 1e-9:
        return np.zeros(1), np.array([float(np.max(f(np.array([lo_mps]))))])
    grid = np.linspace(lo_mps, hi_mps, n)
    a, b = convex_over(grid, f(grid))
    fine = np.linspace(lo_mps, hi_mps, (n - 1) * REFINE + 1)
    cover = np.max(fine[:, None] * a[None, :] + b[None, :], axis=1)
    values = f(fine)
    h = float(fine[1] - fine[0])
    slope = float(np.max(np.abs(np.diff(values)))) / h
    gap = max(0.0, float(np.max(values - cover))) + 0.5 * h * (slope + float(np.max(np.abs(a))))
    return a, b + gap * (1.0 + 1e-9) + 1e-9


def time_term(delta_w: Curve, lo_mps: float, hi_mps: float) -> tuple[FloatArray, FloatArray]:
    """The cover of ``ΔP(V)`` (``delta_w``: mean difference plus z·σ), per second flown."""
    return lifted_cover(delta_w, lo_mps, hi_mps)


def distance_ratio(v_mps: FloatArray, v_ref_mps: float, w_mps: float) -> FloatArray:
    """``(V_ref − w)/(V − w)``: the time at ``V`` over that at ``V_ref`` in a head wind
    ``w`` (negative: a tail wind)."""
    v = np.asarray(v_mps, dtype=np.float64)
    out: FloatArray = (v_ref_mps - w_mps) / (v - w_mps)
    return out


def distance_term(delta_w: Curve, lo_mps: float, hi_mps: float, *, v_ref_mps: float,
                  wind_mps: float, base_w: tuple[float, float]
                  ) -> tuple[FloatArray, FloatArray]:
    """The cover of a distance-ended step's extra power per nominal second (module
    docstring); ``lo`` must exceed ``wind_mps`` (the ground-speed floor)."""
    w = abs(wind_mps)
    if lo_mps <= w or v_ref_mps <= w:
        raise ValueError("the airspeeds must exceed the wind")
    b_lo, b_hi = base_w

    def f(v: FloatArray) -> FloatArray:
        d = delta_w(v)
        out = np.full(np.shape(v), -np.inf)
        for ww in (-w, w):
            r = distance_ratio(v, v_ref_mps, ww)
            for b in (b_lo, b_hi):
                out = np.maximum(out, (r - 1.0) * b + r * d)
        return out

    return lifted_cover(f, lo_mps, hi_mps)


def turn_limited_airspeed(lo_mps: float, hi_mps: float, *, radius_m: float,
                          bank_limit_deg: float, airspeed_min_mps: float | None,
                          groundspeed_factor: float, stall_floor_deg: float = 25.0,
                          g_mps2: float = 9.80665) -> tuple[float, float] | None:
    """The airspeeds of ``[lo, hi]`` at which a turn of ``radius_m`` is flown within the
    bank limit at ``groundspeed_factor`` × airspeed, the bank also held to ArduPlane's
    stall prevention (``airspeed_min_mps`` given: at most 25° at or below AIRSPEED_MIN,
    else acos((AIRSPEED_MIN/V)²), never under 25°; docs/ardupilot.md row: the forced
    roll's limits), on a 0.05 m/s grid: the run of feasible speeds that is widest (None:
    none)."""
    if not math.isfinite(radius_m):
        return lo_mps, hi_mps
    n = max(2, math.ceil((hi_mps - lo_mps) / 0.05) + 1)
    v = np.linspace(lo_mps, hi_mps, n)
    bank = np.full(n, min(bank_limit_deg, 89.0))
    if airspeed_min_mps is not None:
        lf = v / max(airspeed_min_mps, 1.0)
        stall = np.where(lf <= 1.0, stall_floor_deg, np.maximum(
            stall_floor_deg, np.degrees(np.arccos(np.minimum(1.0, 1.0 / np.maximum(lf, 1.0)
                                                             ** 2)))))
        bank = np.minimum(bank, stall)
    need = (groundspeed_factor * v) ** 2 / (g_mps2 * np.tan(np.radians(bank)))
    ok = need <= radius_m
    if not ok.any():
        return None
    # the widest run of feasible grid points
    best, start, best_run = (0, 0), None, -1
    for i, flag in enumerate([*ok.tolist(), False]):
        if flag and start is None:
            start = i
        elif not flag and start is not None:
            if i - start > best_run:
                best, best_run = (start, i - 1), i - start
            start = None
    return float(v[best[0]]), float(v[best[1]])

"""A convex, conservative cover of the piecewise-multilinear computational power g(QoS).

The planner needs ``g`` inside a convex program, but the powprofiler table interpolated
multilinearly is in general neither convex nor concave (on the authors' Jetson table it is
concave in the detection rate). We replace it by

    f(x) = max_j (slopes[j] . x + offsets_w[j])      (convex, piecewise linear)

with the guarantee ``f(x) >= g(x)`` for every ``x`` in the box, so the energy constraint
built with ``f`` is never optimistic. In the QP, ``t >= slopes[j] . x + offsets_w[j]`` for
all ``j`` is the epigraph of ``f``.

Why the guarantee holds: on one cell of the (refined) grid, ``g`` is multilinear, and an
affine function minus a multilinear function is multilinear, hence attains its minimum over
the cell at a vertex. So an affine piece that is ``>= g`` at the ``2^d`` vertices of a cell
is ``>= g`` on the whole cell. The fit keeps, for every cell, one piece that dominates g at
that cell's vertices (checked after the fit, with a lift of the offset to absorb LP
round-off), which makes ``f >= g`` on the union of cells, i.e. the box.

The fit (one LP, scipy HiGHS): one candidate piece per cell, constrained to dominate g at
its own cell's vertices, minimising ``sum_x f(x)`` over the grid points and cell centres
(``f(x)`` enters as an epigraph variable ``t_x >= a_c(x)`` for all cells c). A greedy set
cover then drops pieces not needed to dominate some cell (dropping pieces only lowers f).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Any, cast

import numpy as np
from scipy.optimize import linprog
from scipy.sparse import coo_matrix

from emplan_mav.core.planner.problem import PowerTable

FloatArray = np.ndarray

_SAFETY = 1e-9  # relative lift of every piece (W per W of table scale)
_MAX_LP_ENTRIES = 400_000  # n_cells * n_objective_points above which we fit one global plane


@dataclass(frozen=True, slots=True)
class ConvexCover:
    """``f(x) = max_j slopes[j] . x + offsets_w[j]``, valid (f >= g) on ``lower..upper``."""

    axis_names: tuple[str, ...]
    slopes: FloatArray  # (n_pieces, d), W per unit of each QoS variable
    offsets_w: FloatArray  # (n_pieces,)
    lower: FloatArray  # (d,)
    upper: FloatArray  # (d,)

    @property
    def n_pieces(self) -> int:
        return int(self.offsets_w.size)

    def power_w(self, x: FloatArray) -> FloatArray:
        """``f`` at points ``x`` of shape (..., d)."""
        pts = np.asarray(x, dtype=np.float64)
        vals = pts @ self.slopes.T + self.offsets_w
        out: FloatArray = vals.max(axis=-1)
        return out


@dataclass(frozen=True, slots=True)
class CoverReport:
    """How much the cover over-estimates the table (W), from grid points and samples."""

    max_over_w: float
    mean_over_w: float
    max_rel: float  # max over-estimate relative to g
    mean_rel: float
    min_over_w: float  # >= 0 up to round-off, else the cover is wrong
    n_points: int


def table_power_w(table: PowerTable, x: FloatArray) -> FloatArray:
    """Multilinear interpolation of the table at points ``x`` (..., d); error outside.

    Same values as ``scipy.interpolate.interpn(..., method="linear")`` (the tests check it),
    written out because the planner calls it every period on a few hundred points.
    """
    axes = [np.asarray(a, dtype=np.float64) for a in table.axes]
    values = np.asarray(table.values_w, dtype=np.float64)
    pts = np.asarray(x, dtype=np.float64)
    d = len(axes)
    if pts.shape[-1:] != (d,):
        raise ValueError(f"points must have {d} coordinates")
    flat = pts.reshape(-1, d)
    lo_idx = np.zeros((flat.shape[0], d), dtype=np.int64)
    frac = np.zeros((flat.shape[0], d))
    for i, a in enumerate(axes):
        xi = flat[:, i]
        tol = 1e-12 * max(1.0, float(np.abs(a).max()))
        if np.any(xi < a[0] - tol) or np.any(xi > a[-1] + tol) or np.any(np.isnan(xi)):
            raise ValueError(f"point out of bounds on table axis {table.axis_names[i]!r} "
                             f"[{a[0]}, {a[-1]}]")
        if a.size == 1:
            continue
        j = np.clip(np.searchsorted(a, xi, side="right") - 1, 0, a.size - 2)
        lo_idx[:, i] = j
        frac[:, i] = np.clip((xi - a[j]) / (a[j + 1] - a[j]), 0.0, 1.0)
    out = np.zeros(flat.shape[0])
    for corner in itertools.product((0, 1), repeat=d):
        w = np.ones(flat.shape[0])
        idx = []
        for i, c in enumerate(corner):
            if axes[i].size == 1:
                if c:
                    w = w * 0.0
                idx.append(np.zeros(flat.shape[0], dtype=np.int64))
                continue
            w = w * (frac[:, i] if c else 1.0 - frac[:, i])
            idx.append(lo_idx[:, i] + c)
        out += w * values[tuple(idx)]
    result: FloatArray = out.reshape(pts.shape[:-1])
    return result


def _sub_grid(table: PowerTable, lower: FloatArray,
              upper: FloatArray) -> tuple[list[FloatArray], FloatArray]:
    """The table's grid restricted to the box (bounds added as nodes) and g on it."""
    nodes: list[FloatArray] = []
    for ax, lo, hi in zip(table.axes, lower, upper, strict=True):
        a = np.asarray(ax, dtype=np.float64)
        inner = a[(a > lo) & (a < hi)]
        nodes.append(np.unique(np.concatenate(([lo], inner, [hi]))))
    mesh = np.stack(np.meshgrid(*nodes, indexing="ij"), axis=-1)
    return nodes, table_power_w(table, mesh)


def fit_convex_cover(table: PowerTable, lower: FloatArray | None = None,
                     upper: FloatArray | None = None) -> ConvexCover:
    """Fit a conservative convex cover of ``table`` on the box ``lower..upper``.

    The box defaults to the table's range; a smaller box (the QoS bounds in force) gives a
    tighter cover. Raises ``ValueError`` if the box leaves the table.
    """
    axes = [np.asarray(a, dtype=np.float64) for a in table.axes]
    d = len(axes)
    lo = np.array([a[0] for a in axes]) if lower is None else np.asarray(lower, np.float64)
    hi = np.array([a[-1] for a in axes]) if upper is None else np.asarray(upper, np.float64)
    if lo.shape != (d,) or hi.shape != (d,) or np.any(lo > hi):
        raise ValueError("cover box: lower/upper must be (d,) with lower <= upper")
    for a, lo_i, hi_i, name in zip(axes, lo, hi, table.axis_names, strict=True):
        if lo_i < a[0] - 1e-12 or hi_i > a[-1] + 1e-12:
            raise ValueError(f"cover box leaves the table on axis {name!r}")
    lo = np.maximum(lo, [a[0] for a in axes])
    hi = np.minimum(hi, [a[-1] for a in axes])
    nodes, g = _sub_grid(table, lo, hi)
    active = [i for i in range(d) if nodes[i].size > 1]
    names = tuple(table.axis_names)
    if not active:
        return _cover(names, np.zeros((1, d)), np.array([float(g.reshape(-1)[0])]), lo, hi)
    # Work in unit coordinates u = (x - lo) / (hi - lo) on the active axes.
    span = hi[active] - lo[active]
    unodes = [(nodes[i] - lo[i]) / (hi[i] - lo[i]) for i in active]
    gact = g.reshape(tuple(n.size for n in unodes))
    slopes_u, offsets = _fit_pieces(unodes, gact)
    slopes = np.zeros((offsets.size, d))
    slopes[:, active] = slopes_u / span
    offsets_x = offsets - slopes[:, active] @ lo[active]
    return _cover(names, slopes, offsets_x, lo, hi)


def _cover(names: tuple[str, ...], slopes: FloatArray, offsets: FloatArray, lo: FloatArray,
           hi: FloatArray) -> ConvexCover:
    for a in (slopes, offsets, lo, hi):
        a.setflags(write=False)
    return ConvexCover(names, slopes, offsets, lo, hi)


def _fit_pieces(unodes: list[FloatArray], g: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Pieces (slopes in unit coordinates, offsets) dominating g cell by cell."""
    d = len(unodes)
    shape = tuple(n.size for n in unodes)
    cells = list(itertools.product(*(range(s - 1) for s in shape)))
    corners = list(itertools.product((0, 1), repeat=d))
    grid_pts = np.stack(np.meshgrid(*unodes, indexing="ij"), axis=-1).reshape(-1, d)
    centres = np.array([[0.5 * (unodes[i][c[i]] + unodes[i][c[i] + 1]) for i in range(d)]
                        for c in cells])
    # Cell vertices (coordinates and g) for each cell.
    vert_x = np.empty((len(cells), len(corners), d))
    vert_g = np.empty((len(cells), len(corners)))
    for ci, c in enumerate(cells):
        for vi, off in enumerate(corners):
            idx = tuple(c[i] + off[i] for i in range(d))
            vert_x[ci, vi] = [unodes[i][idx[i]] for i in range(d)]
            vert_g[ci, vi] = g[idx]
    obj_pts = np.vstack([grid_pts, centres])
    n_cells, n_pts = len(cells), obj_pts.shape[0]
    if n_cells * n_pts > _MAX_LP_ENTRIES:
        return _fit_global_plane(grid_pts, g.reshape(-1))
    nv = n_cells * (d + 1)  # piece c: [w (d), b]
    rows: list[FloatArray] = []
    cols: list[FloatArray] = []
    vals: list[FloatArray] = []
    b_ub: list[FloatArray] = []
    r = 0
    # Domination on own cell: -(w_c . v + b_c) <= -g_v.
    for ci in range(n_cells):
        nvx = len(corners)
        rr = np.repeat(np.arange(r, r + nvx), d + 1)
        cc = np.tile(ci * (d + 1) + np.arange(d + 1), nvx)
        vv = -np.hstack([vert_x[ci], np.ones((nvx, 1))]).reshape(-1)
        rows.append(rr)
        cols.append(cc)
        vals.append(vv)
        b_ub.append(-vert_g[ci])
        r += nvx
    # Epigraph: w_c . x + b_c - t_x <= 0 for all cells c and objective points x.
    xa = np.hstack([obj_pts, np.ones((n_pts, 1))])  # (n_pts, d+1)
    for ci in range(n_cells):
        rr = np.repeat(np.arange(r, r + n_pts), d + 2)
        cc = np.hstack([np.tile(ci * (d + 1) + np.arange(d + 1), (n_pts, 1)),
                        (nv + np.arange(n_pts))[:, None]]).reshape(-1)
        vv = np.hstack([xa, -np.ones((n_pts, 1))]).reshape(-1)
        rows.append(rr)
        cols.append(cc)
        vals.append(vv)
        b_ub.append(np.zeros(n_pts))
        r += n_pts
    a_ub = coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(r, nv + n_pts)).tocsc()
    cost = np.concatenate([np.zeros(nv), np.ones(n_pts)])
    res = linprog(cost, A_ub=cast("Any", a_ub), b_ub=np.concatenate(b_ub), bounds=(None, None),
                  method="highs")
    if res.status != 0 or res.x is None:
        return _fit_global_plane(grid_pts, g.reshape(-1))
    coef = np.asarray(res.x)[:nv].reshape(n_cells, d + 1)
    w, b = coef[:, :d].copy(), coef[:, d].copy()
    # Which pieces dominate which cells (tolerance for LP round-off, fixed by a lift below).
    scale = max(1.0, float(np.abs(g).max()))
    tol = 1e-7 * scale
    piece_at = np.einsum("cvd,pd->pcv", vert_x, w) + b[:, None, None]  # (p, c, v)
    deficit = (vert_g[None, :, :] - piece_at).max(axis=2)  # (p, c)
    dominates = deficit <= tol
    chosen: list[int] = []
    uncovered = np.ones(n_cells, dtype=bool)
    while uncovered.any():
        gain = (dominates & uncovered[None, :]).sum(axis=1)
        p = int(np.argmax(gain))
        if gain[p] == 0:  # cannot happen (each piece dominates its own cell)
            p = int(np.flatnonzero(uncovered)[0])
        chosen.append(p)
        uncovered &= ~dominates[p]
    sel = np.array(chosen)
    # Assign every cell to its least-deficit chosen piece and lift to remove round-off.
    assign = sel[np.argmin(deficit[sel], axis=0)]
    for p in sel:
        mine = assign == p
        if mine.any():
            b[p] += max(0.0, float(deficit[p, mine].max()))
    b += _SAFETY * scale  # absorbs floating-point round-off of the evaluation
    return w[sel], b[sel]


def _fit_global_plane(pts: FloatArray, g: FloatArray) -> tuple[FloatArray, FloatArray]:
    """One affine upper bound tight in the L1 sense at the grid points (valid everywhere)."""
    n, d = pts.shape
    xa = np.hstack([pts, np.ones((n, 1))])
    res = linprog(xa.sum(axis=0), A_ub=-xa, b_ub=-g, bounds=(None, None), method="highs")
    if res.status != 0:
        raise RuntimeError(f"cover fit failed: {res.message}")
    coef = np.asarray(res.x)
    lift = max(0.0, float((g - xa @ coef).max()))
    scale = max(1.0, float(np.abs(g).max()))
    return coef[None, :d], np.array([coef[d] + lift + _SAFETY * scale])


def cover_report(cover: ConvexCover, table: PowerTable, *, n_samples: int = 20000,
                 seed: int = 0) -> CoverReport:
    """Over-estimate of ``cover`` vs the table at its grid points and uniform samples."""
    rng = np.random.default_rng(seed)
    d = cover.lower.size
    samples = cover.lower + rng.random((n_samples, d)) * (cover.upper - cover.lower)
    nodes, _ = _sub_grid(table, np.asarray(cover.lower), np.asarray(cover.upper))
    grid = np.stack(np.meshgrid(*nodes, indexing="ij"), axis=-1).reshape(-1, d)
    pts = np.vstack([grid, samples])
    g = table_power_w(table, pts)
    over = cover.power_w(pts) - g
    rel = over / np.maximum(np.abs(g), 1e-12)
    return CoverReport(max_over_w=float(over.max()), mean_over_w=float(over.mean()),
                       max_rel=float(rel.max()), mean_rel=float(rel.mean()),
                       min_over_w=float(over.min()), n_points=int(pts.shape[0]))

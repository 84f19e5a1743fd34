"""The convex cover of the computational power table never under-estimates it."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.interpolate import RegularGridInterpolator

from emplan_mav.core.planner.convex_power import (
    cover_report,
    fit_convex_cover,
    table_power_w,
)

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
AUTHORS_CSV = (SHARED / "reference-data" / "energy-planning-paper" / "data" / "simulation1"
               / "computational_energy.csv")


@dataclass(frozen=True, slots=True)
class Table:
    axis_names: tuple[str, ...]
    axes: tuple[np.ndarray, ...]
    values_w: np.ndarray


def _check_never_under(table: Table, lower: np.ndarray, upper: np.ndarray,
                       n: int, seed: int) -> None:
    cover = fit_convex_cover(table, lower, upper)
    rng = np.random.default_rng(seed)
    d = len(table.axes)
    pts = lower + rng.random((n, d)) * (upper - lower)
    # Also the box corners and points on the cell faces (where pieces switch).
    corners = np.array(np.meshgrid(*zip(lower, upper, strict=True),
                                   indexing="ij")).reshape(d, -1).T
    face = pts.copy()
    for i, ax in enumerate(table.axes):
        inside = ax[(ax >= lower[i]) & (ax <= upper[i])]
        if inside.size:
            face[: n // 2, i] = rng.choice(inside, n // 2)
    pts = np.vstack([pts, corners, face])
    truth = RegularGridInterpolator(table.axes, table.values_w, method="linear")(pts)
    over = cover.power_w(pts) - truth
    assert over.min() >= 0.0, f"under-estimates by {-over.min()} W"


def _synthetic(kind: str, d: int, seed: int = 0) -> Table:
    rng = np.random.default_rng(seed)
    axes = tuple(np.sort(rng.choice(np.arange(1.0, 13.0), size=4, replace=False))
                 for _ in range(d))
    mesh = np.meshgrid(*axes, indexing="ij")
    if kind == "concave":
        vals = sum(5 * np.sqrt(m) for m in mesh) + 1.0
    elif kind == "convex":
        vals = sum(0.1 * m**2 for m in mesh) + 2.0
    elif kind == "saddle":
        vals = 10 + mesh[0] * (mesh[1] if d > 1 else 1.0) * 0.3 - mesh[0]
    else:
        vals = 5 + 3 * rng.random(tuple(a.size for a in axes))
    return Table(tuple(f"q{i}" for i in range(d)), axes, np.asarray(vals, dtype=np.float64))


@pytest.mark.parametrize("kind", ["concave", "convex", "saddle", "random"])
@pytest.mark.parametrize("d", [1, 2, 3])
def test_never_under_estimates_synthetic(kind: str, d: int) -> None:
    t = _synthetic(kind, d, seed=d)
    lo = np.array([a[0] for a in t.axes])
    hi = np.array([a[-1] for a in t.axes])
    _check_never_under(t, lo, hi, 4000, seed=1)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000), d=st.integers(1, 3), sub=st.booleans())
def test_never_under_estimates_property(seed: int, d: int, sub: bool) -> None:
    rng = np.random.default_rng(seed)
    axes = tuple(np.cumsum(0.5 + rng.random(int(rng.integers(2, 5)))) for _ in range(d))
    vals = rng.normal(0.0, 3.0, tuple(a.size for a in axes)) + 10.0
    t = Table(tuple(f"q{i}" for i in range(d)), axes, vals)
    lo = np.array([a[0] for a in axes])
    hi = np.array([a[-1] for a in axes])
    if sub:  # a sub-box that cuts through cells
        a, b = rng.random(d), rng.random(d)
        lo, hi = lo + np.minimum(a, b) * (hi - lo), lo + np.maximum(a, b) * (hi - lo)
    _check_never_under(t, lo, hi, 1500, seed=seed)


def test_separable_convex_table_is_tight_at_grid_points() -> None:
    # g = x^2 + y^2 sampled: the multilinear interpolant is convex and separable, so a convex
    # piecewise-linear cover can (and should) match it at every grid point.
    ax = np.array([0.0, 1.0, 2.0, 3.0, 4.0])
    mesh = np.meshgrid(ax, ax, indexing="ij")
    t = Table(("a", "b"), (ax, ax), mesh[0] ** 2 + mesh[1] ** 2)
    cover = fit_convex_cover(t)
    grid = np.stack(mesh, axis=-1).reshape(-1, 2)
    over = cover.power_w(grid) - table_power_w(t, grid)
    assert over.max() < 1e-6
    assert cover.n_pieces > 1


@pytest.mark.parametrize("d", [1, 2, 3])
def test_interpolation_matches_scipy(d: int) -> None:
    t = _synthetic("random", d, seed=11)
    rng = np.random.default_rng(5)
    lo = np.array([a[0] for a in t.axes])
    hi = np.array([a[-1] for a in t.axes])
    pts = lo + rng.random((500, d)) * (hi - lo)
    pts[:d] = lo  # the corners are included
    pts[d:2 * d] = hi
    ref = RegularGridInterpolator(t.axes, t.values_w, method="linear")(pts)
    np.testing.assert_allclose(table_power_w(t, pts), ref, rtol=1e-12, atol=1e-12)


def test_linear_table_gives_one_exact_piece() -> None:
    ax0, ax1 = np.array([2.0, 4.0, 6.0]), np.array([1.0, 5.0])
    mesh = np.meshgrid(ax0, ax1, indexing="ij")
    t = Table(("a", "b"), (ax0, ax1), 3.0 + 0.5 * mesh[0] - 0.25 * mesh[1])
    cover = fit_convex_cover(t)
    assert cover.n_pieces == 1
    np.testing.assert_allclose(cover.slopes[0], [0.5, -0.25], atol=1e-7)
    rep = cover_report(cover, t, n_samples=500)
    assert rep.max_over_w < 1e-6


def test_sub_box_is_tighter_and_outside_is_an_error() -> None:
    t = _synthetic("concave", 2)
    full = fit_convex_cover(t)
    lo = np.array([a[0] for a in t.axes])
    hi = np.array([a[-1] for a in t.axes])
    mid = 0.5 * (lo + hi)
    small = fit_convex_cover(t, lo, mid)
    r_full = cover_report(full, t, n_samples=3000)
    r_small = cover_report(small, t, n_samples=3000)
    assert r_small.mean_over_w < r_full.mean_over_w
    with pytest.raises(ValueError, match="leaves the table"):
        fit_convex_cover(t, lo - 1.0, hi)
    with pytest.raises(ValueError, match="out of bounds"):
        table_power_w(t, np.array([[hi[0] + 1.0, hi[1]]]))


def _authors_table() -> Table:
    if not AUTHORS_CSV.is_file():
        pytest.skip("../shared/reference-data is not present")
    data = np.loadtxt(AUTHORS_CSV, delimiter=",")
    a0, a1 = np.unique(data[:, 0]), np.unique(data[:, 1])
    vals = np.full((a0.size, a1.size), np.nan)
    for x, y, v in data:
        vals[np.searchsorted(a0, x), np.searchsorted(a1, y)] = v
    return Table(("detection_fps", "second_node"), (a0, a1), vals)


@pytest.mark.refdata
def test_authors_table_cover() -> None:
    t = _authors_table()
    g = table_power_w(t, np.array([[2.0, 2.0], [10.0, 2.0], [10.0, 10.0]]))
    np.testing.assert_allclose(g, [4.75376, 9.75462, 10.2112], atol=1e-9)
    lo = np.array([2.0, 2.0])
    hi = np.array([10.0, 10.0])
    _check_never_under(t, lo, hi, 20000, seed=7)
    rep = cover_report(fit_convex_cover(t), t, n_samples=20000, seed=3)
    assert rep.min_over_w >= 0.0
    # The table is concave in the detection rate, so any convex cover is loose at the ends;
    # the figures go to docs/_algo_planner.md. Bound them loosely against a regression.
    assert rep.mean_over_w < 0.1 * float(t.values_w.mean())
    assert rep.max_over_w < 0.25 * float(t.values_w.max())

"""TEEs: gradient/Hessian vs finite differences, normalisation, distance, length, lap period."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import quad
from scipy.optimize import brentq, minimize_scalar

from emplan_mav.core.guidance.paths import Circle, Direction, Ellipse, Line, Tee

SETTINGS = settings(max_examples=60, deadline=None, derandomize=True, database=None)

coord = st.floats(-2000.0, 2000.0, allow_nan=False)
semi = st.floats(20.0, 600.0, allow_nan=False)
angle = st.floats(-math.pi, math.pi, allow_nan=False)
DIRECTIONS: tuple[Direction, ...] = ("cw", "ccw")
direction = st.sampled_from(DIRECTIONS)


@st.composite
def ellipses(draw: st.DrawFn) -> Ellipse:
    return Ellipse(draw(coord), draw(coord), draw(semi), draw(semi), draw(angle),
                   draw(direction))


@st.composite
def circles(draw: st.DrawFn) -> Circle:
    return Circle(draw(coord), draw(coord), draw(semi), draw(direction))


@st.composite
def lines(draw: st.DrawFn) -> Line:
    return Line(draw(coord), draw(coord), draw(angle))


any_tee = st.one_of(ellipses(), circles(), lines())


def _local_point(tee: Tee, rel: float, ang: float) -> np.ndarray:
    """A point at ``rel`` times the path's size from its centre (or anchor for a line)."""
    if isinstance(tee, Ellipse):
        c, r = np.array([tee.centre_n_m, tee.centre_e_m]), max(tee.a_m, tee.b_m)
    elif isinstance(tee, Circle):
        c, r = np.array([tee.centre_n_m, tee.centre_e_m]), tee.radius_m
    else:
        assert isinstance(tee, Line)
        c, r = np.array([tee.point_n_m, tee.point_e_m]), 300.0
    return c + rel * r * np.array([math.cos(ang), math.sin(ang)])


def _fd_grad(tee: Tee, p: np.ndarray, params: np.ndarray, h: float) -> np.ndarray:
    g = np.empty(2)
    for i in range(2):
        dp = np.zeros(2)
        dp[i] = h
        g[i] = (tee.phi(p + dp, params) - tee.phi(p - dp, params)) / (2 * h)
    return g


def _fd_hess(tee: Tee, p: np.ndarray, params: np.ndarray, h: float) -> np.ndarray:
    H = np.empty((2, 2))
    for i in range(2):
        dp = np.zeros(2)
        dp[i] = h
        H[:, i] = (tee.grad(p + dp, params) - tee.grad(p - dp, params)) / (2 * h)
    return H


def _ellipse_point(el: Ellipse, a: float, b: float, th: float) -> np.ndarray:
    x, y = a * math.cos(th), b * math.sin(th)
    c, s = math.cos(el.rotation_rad), math.sin(el.rotation_rad)
    return np.array([el.centre_n_m + c * x - s * y, el.centre_e_m + s * x + c * y])


@SETTINGS
@given(any_tee, st.floats(0.2, 3.0), angle)
def test_gradient_and_hessian_match_finite_differences(tee: Tee, rel: float,
                                                       ang: float) -> None:
    p = _local_point(tee, rel, ang)
    params = tee.nominal_params()
    h = 1e-3
    g = tee.grad(p, params)
    np.testing.assert_allclose(g, _fd_grad(tee, p, params, h), rtol=1e-6, atol=1e-8)
    H = tee.hess(p, params)
    assert H[0, 1] == H[1, 0]
    scale = max(1.0, float(np.abs(H).max()))
    np.testing.assert_allclose(H, _fd_hess(tee, p, params, h), rtol=1e-5, atol=1e-8 * scale)


@SETTINGS
@given(ellipses(), st.floats(0.5, 2.0), st.floats(0.5, 2.0), angle)
def test_ellipse_derivatives_follow_the_params_argument(el: Ellipse, fa: float, fb: float,
                                                        th: float) -> None:
    """The tunable params are an input: φ vanishes on the *resized* ellipse."""
    params = np.array([el.a_m * fa, el.b_m * fb])
    p = _ellipse_point(el, params[0], params[1], th)
    assert abs(el.phi(p, params)) < 1e-9 * max(params)
    assert abs(el.distance_m(p, params)) < 1e-7 * max(params)
    np.testing.assert_allclose(el.grad(p, params), _fd_grad(el, p, params, 1e-3), rtol=1e-6,
                               atol=1e-9)


@SETTINGS
@given(ellipses(), st.floats(0.0, 4.0), angle)
def test_ellipse_normalisation_brackets_the_true_distance(el: Ellipse, rel: float,
                                                          ang: float) -> None:
    """|∇φ| ∈ [√(b/a), √(a/b)] everywhere, hence √(b/a)·|d| ≤ |φ| ≤ √(a/b)·|d|."""
    p = _local_point(el, rel, ang)
    params = el.nominal_params()
    lo = math.sqrt(min(el.a_m, el.b_m) / max(el.a_m, el.b_m))
    gnorm = float(np.linalg.norm(el.grad(p, params)))
    assert lo * (1 - 1e-9) <= gnorm <= (1 + 1e-9) / lo
    phi = el.phi(p, params)
    d = el.distance_m(p, params)
    assert math.copysign(1.0, phi) == math.copysign(1.0, d) or abs(d) < 1e-9
    assert lo * abs(d) * (1 - 1e-7) - 1e-9 <= abs(phi) <= abs(d) / lo * (1 + 1e-7) + 1e-9


@SETTINGS
@given(circles(), st.floats(0.0, 4.0), angle)
def test_circle_phi_is_the_signed_distance(c: Circle, rel: float, ang: float) -> None:
    p = _local_point(c, rel, ang)
    exact = math.hypot(p[0] - c.centre_n_m, p[1] - c.centre_e_m) - c.radius_m
    assert c.phi(p, c.nominal_params()) == pytest.approx(exact, abs=1e-9)
    assert c.distance_m(p, c.nominal_params()) == pytest.approx(exact, abs=1e-9)


def _brute_distance(el: Ellipse, p: np.ndarray) -> float:
    """Dense parametric sampling, then bounded refinement around every local minimum."""
    n = 4000
    ths = np.linspace(0.0, 2 * math.pi, n, endpoint=False)
    pts = np.array([_ellipse_point(el, el.a_m, el.b_m, t) for t in ths])
    dd = np.hypot(pts[:, 0] - p[0], pts[:, 1] - p[1])
    local = np.flatnonzero((dd <= np.roll(dd, 1)) & (dd <= np.roll(dd, -1)))
    step = 2 * math.pi / n

    def dist(t: float) -> float:
        q = _ellipse_point(el, el.a_m, el.b_m, t)
        return float(math.hypot(q[0] - p[0], q[1] - p[1]))

    best = float(dd.min())
    for k in local:
        res = minimize_scalar(dist, bounds=(ths[k] - 2 * step, ths[k] + 2 * step),
                              method="bounded", options={"xatol": 1e-13})
        best = min(best, float(res.fun))
    return best


@settings(max_examples=40, deadline=None, derandomize=True, database=None)
@given(ellipses(), st.floats(0.0, 3.0), angle)
def test_ellipse_distance_matches_brute_force(el: Ellipse, rel: float, ang: float) -> None:
    p = _local_point(el, rel, ang)
    d = el.distance_m(p, el.nominal_params())
    assert abs(d) == pytest.approx(_brute_distance(el, p), abs=1e-6)


def test_ellipse_distance_on_the_axes() -> None:
    el = Ellipse(0.0, 0.0, 300.0, 100.0, 0.0)
    params = el.nominal_params()
    assert el.distance_m(np.array([0.0, 0.0]), params) == pytest.approx(-100.0)
    assert el.distance_m(np.array([400.0, 0.0]), params) == pytest.approx(100.0)
    assert el.distance_m(np.array([0.0, 150.0]), params) == pytest.approx(50.0)
    # (almost) at the centre: the minor semi-axis, whichever axis is the longer
    tall = Ellipse(0.0, 0.0, 20.0, 35.0, 0.0)
    assert tall.distance_m(np.array([1e-14, 3e-14]), tall.nominal_params()) == pytest.approx(
        -20.0, abs=1e-9)
    # almost on the major axis, inside: the closest point is off the axis
    wide = Ellipse(0.0, 0.0, 29.0, 20.0, 0.0)
    x0 = 29.0**2 * 14.5 / (29.0**2 - 20.0**2)
    exact = math.hypot(x0 - 14.5, 20.0 * math.sqrt(1 - (x0 / 29.0) ** 2))
    for y in (0.0, 1e-200, 1e-13, 1e-9):
        assert wide.distance_m(np.array([14.5, y]), wide.nominal_params()) == pytest.approx(
            -exact, abs=1e-8)
    # inside, on the major axis, off-centre: closest point is off the axis
    p = np.array([100.0, 0.0])
    assert abs(el.distance_m(p, params)) == pytest.approx(_brute_distance(el, p), abs=1e-6)


@SETTINGS
@given(semi, semi)
def test_ellipse_length_is_the_perimeter(a: float, b: float) -> None:
    el = Ellipse(0.0, 0.0, a, b)
    exact, _ = quad(lambda t: math.hypot(a * math.sin(t), b * math.cos(t)), 0.0, 2 * math.pi,
                    epsabs=1e-10, limit=200)
    assert el.length_m(el.nominal_params()) == pytest.approx(exact, rel=1e-9)
    h = ((a - b) / (a + b)) ** 2  # Ramanujan II, within ~1e-5 relative for these shapes
    ram = math.pi * (a + b) * (1 + 3 * h / (10 + math.sqrt(4 - 3 * h)))
    assert el.length_m(el.nominal_params()) == pytest.approx(ram, rel=1e-4)


def test_circle_length_and_calm_lap_period() -> None:
    c = Circle(10.0, -5.0, 150.0, "ccw")
    assert c.length_m(c.nominal_params()) == pytest.approx(2 * math.pi * 150.0)
    assert c.lap_period_s(c.nominal_params(), 16.0, np.zeros(2)) == pytest.approx(
        2 * math.pi * 150.0 / 16.0, rel=1e-12)


def _lap_period_by_heading_search(el: Ellipse, s: float, wind: np.ndarray) -> float:
    """Independent lap time: at each point solve for the heading whose ground velocity is
    along the tangent (brentq), then integrate ds / V_g with adaptive quadrature."""
    sgn = 1.0 if el.direction == "cw" else -1.0

    def inv_vg(th: float) -> float:
        a, b = el.a_m, el.b_m
        c, sn = math.cos(el.rotation_rad), math.sin(el.rotation_rad)
        tx, ty = -a * math.sin(th), b * math.cos(th)
        tn, te = sgn * (c * tx - sn * ty), sgn * (sn * tx + c * ty)
        ds = math.hypot(tn, te)
        tn, te = tn / ds, te / ds
        chi = math.atan2(te, tn)

        def cross(psi: float) -> float:  # ground velocity × tangent, zero when aligned
            gn, ge = s * math.cos(psi) + wind[0], s * math.sin(psi) + wind[1]
            return float(tn * ge - te * gn)

        psi = brentq(cross, chi - math.pi / 2 + 1e-9, chi + math.pi / 2 - 1e-9, xtol=1e-14)
        vg = (s * math.cos(psi) + wind[0]) * tn + (s * math.sin(psi) + wind[1]) * te
        assert vg > 0
        return float(ds / vg)

    val, _ = quad(inv_vg, 0.0, 2 * math.pi, epsabs=1e-9, limit=400)
    return float(val)


@settings(max_examples=15, deadline=None, derandomize=True, database=None)
@given(ellipses(), st.floats(0.0, 0.9), angle)
def test_lap_period_in_wind_matches_independent_integration(el: Ellipse, wf: float,
                                                            wdir: float) -> None:
    s = 16.0
    wind = wf * s * np.array([math.cos(wdir), math.sin(wdir)])
    t = el.lap_period_s(el.nominal_params(), s, wind)
    assert t == pytest.approx(_lap_period_by_heading_search(el, s, wind), rel=1e-6)
    calm = el.lap_period_s(el.nominal_params(), s, np.zeros(2))
    assert calm == pytest.approx(el.length_m(el.nominal_params()) / s, rel=1e-9)
    assert t >= calm * (1 - 1e-12)  # wind never shortens a closed lap


def test_lap_period_is_infinite_when_wind_reaches_airspeed() -> None:
    el = Ellipse(0.0, 0.0, 200.0, 100.0)
    assert el.lap_period_s(el.nominal_params(), 16.0, np.array([16.0, 0.0])) == math.inf
    c = Circle(0.0, 0.0, 100.0)
    assert c.lap_period_s(c.nominal_params(), 16.0, np.array([0.0, -20.0])) == math.inf


def test_line_geometry_and_segment_period() -> None:
    ln = Line(0.0, 0.0, math.radians(90.0), segment_length_m=1600.0)  # flying east
    params = ln.nominal_params()
    assert params.shape == (0,)
    assert ln.phi(np.array([-30.0, 500.0]), params) == pytest.approx(30.0)  # south = right
    assert ln.distance_m(np.array([30.0, 500.0]), params) == pytest.approx(-30.0)
    np.testing.assert_allclose(ln.hess(np.array([1.0, 2.0]), params), np.zeros((2, 2)))
    assert ln.length_m(params) == 1600.0
    # 4 m/s headwind (air moving west): ground speed 12 m/s
    assert ln.lap_period_s(params, 16.0, np.array([0.0, -4.0])) == pytest.approx(1600.0 / 12)
    # pure crosswind: crab, ground speed √(16² − 6²)
    assert ln.lap_period_s(params, 16.0, np.array([6.0, 0.0])) == pytest.approx(
        1600.0 / math.sqrt(16.0**2 - 36.0))
    assert Line(0.0, 0.0, 0.0).lap_period_s(params, 16.0, np.zeros(2)) == math.inf


def test_invalid_geometry_is_rejected() -> None:
    with pytest.raises(ValueError, match="semi-axes"):
        Ellipse(0.0, 0.0, -1.0, 10.0)
    with pytest.raises(ValueError, match="direction"):
        Circle(0.0, 0.0, 10.0, "clockwise")  # type: ignore[arg-type]
    el = Ellipse(0.0, 0.0, 100.0, 50.0)
    with pytest.raises(ValueError, match="semi-axes"):
        el.phi(np.zeros(2), np.array([100.0, 0.0]))
    assert Ellipse.param_names == ("a_m", "b_m")
    assert Circle.param_names == ("radius_m",)
    assert Line.param_names == ()


def test_lap_points_go_the_way_the_path_is_flown_and_take_its_lap_period() -> None:
    """Clockwise seen from above goes north → east; each path's points take its lap."""
    wind = np.array([3.0, -2.0])
    for tee in (Circle(0.0, 0.0, 100.0, "cw"), Ellipse(0.0, 0.0, 100.0, 100.0, 0.0, "cw"),
                Circle(0.0, 0.0, 100.0, "ccw"), Ellipse(0.0, 0.0, 150.0, 90.0, 0.7, "ccw")):
        lap = tee.lap_points(tee.nominal_params(), 16.0, wind, n=256)
        assert lap is not None
        pts, dt = lap
        k = int(np.argmax(pts[:, 0]))  # the northernmost point
        step_east = pts[(k + 1) % len(pts), 1] - pts[k, 1]
        assert (step_east > 0) == (tee.direction == "cw"), tee
        assert dt.sum() == pytest.approx(
            tee.lap_period_s(tee.nominal_params(), 16.0, wind), rel=1e-3)
    line = Line(0.0, 0.0, 0.0, 100.0)
    assert line.lap_points(line.nominal_params(), 16.0, wind) is None

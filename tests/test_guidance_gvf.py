"""GVF guidance law: local checks (eq. 4 vs finite differences, signs, statuses, slew)
and closed-loop properties on the kinematic model of draft eq. 1 with roll dynamics."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from emplan_mav.bench.guidance import reference_step_numpy
from emplan_mav.core.guidance.gvf import (
    GuidanceGains,
    GuidanceStatus,
    Setpoint,
    guidance_step,
    resize_rate_limit_mps,
    slew_params,
)
from emplan_mav.core.guidance.kinematic import (
    KinematicParams,
    SimResult,
    f,
    ground_velocity,
    rk4_step,
    simulate,
)
from emplan_mav.core.guidance.paths import Circle, Direction, Ellipse, Line, Tee
from emplan_mav.core.maths import G_MPS2

AIRSPEED = 16.0
GAINS = GuidanceGains(k_e=0.03, k_d=1.5)
DT = 0.04  # 25 Hz guidance
ROLL_TAU = 0.3
DIRECTIONS: tuple[Direction, ...] = ("cw", "ccw")

LOCAL = settings(max_examples=60, deadline=None, derandomize=True, database=None)
CLOSED_LOOP = settings(max_examples=12, deadline=None, derandomize=True, database=None)


# ---------------------------------------------------------------- local checks


@st.composite
def tee_and_state(draw: st.DrawFn) -> tuple[Tee, np.ndarray, np.ndarray]:
    kind = draw(st.sampled_from(["ellipse", "circle", "line"]))
    d: Direction = draw(st.sampled_from(DIRECTIONS))
    tee: Tee
    if kind == "ellipse":
        tee = Ellipse(0.0, 0.0, draw(st.floats(80, 400)), draw(st.floats(80, 400)),
                      draw(st.floats(-3.1, 3.1)), d)
    elif kind == "circle":
        tee = Circle(0.0, 0.0, draw(st.floats(80, 400)), d)
    else:
        tee = Line(0.0, 0.0, draw(st.floats(-3.1, 3.1)))
    r = draw(st.floats(0.3, 4.0)) * 200.0
    ang = draw(st.floats(-3.1, 3.1))
    pos = r * np.array([math.cos(ang), math.sin(ang)])
    vg = draw(st.floats(5.0, 28.0))
    crs = draw(st.floats(-3.1, 3.1))
    return tee, pos, vg * np.array([math.cos(crs), math.sin(crs)])


def _course_d(tee: Tee, pos: np.ndarray, vel: np.ndarray) -> float:
    return guidance_step(0.0, pos, vel, 0.0, tee, tee.nominal_params(), GAINS, AIRSPEED,
                         math.radians(40)).course_rad


@LOCAL
@given(tee_and_state())
def test_course_rate_is_the_derivative_of_the_course_setpoint(
        case: tuple[Tee, np.ndarray, np.ndarray]) -> None:
    """eq. 4 as implemented: χ̇_d = d/dt atan2(ṗ_d(p(t))) along the actual velocity."""
    tee, pos, vel = case
    sp = guidance_step(0.0, pos, vel, 0.0, tee, tee.nominal_params(), GAINS, AIRSPEED,
                       math.radians(40))
    h = 1e-4
    fd = math.remainder(_course_d(tee, pos + h * vel, vel) - _course_d(tee, pos - h * vel, vel),
                        2 * math.pi) / (2 * h)
    assert sp.course_rate_radps == pytest.approx(fd, rel=1e-4, abs=1e-7)


@LOCAL
@given(tee_and_state())
def test_field_points_towards_the_path(case: tuple[Tee, np.ndarray, np.ndarray]) -> None:
    """Off the path the course setpoint has a component down the gradient of |Φ|."""
    tee, pos, vel = case
    params = tee.nominal_params()
    sp = guidance_step(0.0, pos, vel, 0.0, tee, params, GAINS, AIRSPEED, math.radians(40))
    g = tee.grad(pos, params)
    along = math.cos(sp.course_rad) * g[0] + math.sin(sp.course_rad) * g[1]
    assert sp.phi == pytest.approx(tee.phi(pos, params))
    if abs(sp.phi) > 1e-6:
        assert along * sp.phi < 0.0


@pytest.mark.parametrize(("direction", "sign"), [("cw", 1.0), ("ccw", -1.0)])
def test_on_a_circle_roll_is_the_coordinated_turn(direction: str, sign: float) -> None:
    """At the north point of a circle, on track, calm air: cw flies east and banks right
    by atan(V²/(gR)); ccw flies west and banks left."""
    radius = 150.0
    c = Circle(0.0, 0.0, radius, direction)  # type: ignore[arg-type]
    pos = np.array([radius, 0.0])
    vel = sign * np.array([0.0, AIRSPEED])
    sp = guidance_step(3.5, pos, vel, 0.0, c, c.nominal_params(), GAINS, AIRSPEED,
                       math.radians(45), yaw_rad=math.atan2(vel[1], vel[0]))
    assert sp.t_s == 3.5
    assert sp.status is GuidanceStatus.OK
    assert sp.course_rad == pytest.approx(sign * math.pi / 2)
    assert sp.course_rate_radps == pytest.approx(sign * AIRSPEED / radius)
    assert sp.roll_rad == pytest.approx(sign * math.atan(AIRSPEED**2 / (G_MPS2 * radius)))
    # pitch: tan φ scales with 1 / cos θ
    sp2 = guidance_step(3.5, pos, vel, 0.3, c, c.nominal_params(), GAINS, AIRSPEED,
                        math.radians(45), yaw_rad=math.atan2(vel[1], vel[0]))
    assert math.tan(sp2.roll_rad) == pytest.approx(math.tan(sp.roll_rad) / math.cos(0.3))


def test_crab_angle_enters_the_roll() -> None:
    """Same ground track, heading crabbed by γ: tan φ grows by 1/cos γ (eq. 5)."""
    c = Circle(0.0, 0.0, 200.0, "cw")
    pos, vel = np.array([200.0, 0.0]), np.array([0.0, 14.0])
    gamma = 0.4
    base = guidance_step(0.0, pos, vel, 0.0, c, c.nominal_params(), GAINS, AIRSPEED, 1.0,
                         yaw_rad=math.pi / 2)
    crab = guidance_step(0.0, pos, vel, 0.0, c, c.nominal_params(), GAINS, AIRSPEED, 1.0,
                         yaw_rad=math.pi / 2 - gamma)
    assert math.tan(crab.roll_rad) == pytest.approx(math.tan(base.roll_rad) / math.cos(gamma))


def test_heading_error_beyond_90_degrees_turns_at_full_rate() -> None:
    ln = Line(0.0, 0.0, 0.0)  # northbound line through the origin, aircraft on it
    params = ln.nominal_params()
    for crs, expect in [(math.radians(179.0), -1.0), (math.radians(-179.0), 1.0),
                        (math.radians(120.0), -1.0)]:
        vel = 15.0 * np.array([math.cos(crs), math.sin(crs)])
        sp = guidance_step(0.0, np.zeros(2), vel, 0.0, ln, params, GuidanceGains(0.03, 0.5),
                           AIRSPEED, math.radians(80))
        # |ε| = 1, turning the short way round: tan φ = V_g·(χ̇_d ± k_d)/g
        assert math.tan(sp.roll_rad) == pytest.approx(
            15.0 * (sp.course_rate_radps + expect * 0.5) / G_MPS2)


def test_statuses() -> None:
    c = Circle(0.0, 0.0, 100.0, "cw")
    params = c.nominal_params()
    pos, vel = np.array([100.0, 0.0]), np.array([0.0, 16.0])
    small = guidance_step(0.0, pos, vel, 0.0, c, params, GAINS, AIRSPEED, math.radians(5))
    assert small.status is GuidanceStatus.SATURATED
    assert small.roll_rad == pytest.approx(math.radians(5))
    # wind ≥ airspeed: from a wind estimate, or inferred from yaw and ground velocity
    strong = guidance_step(0.0, pos, vel, 0.0, c, params, GAINS, AIRSPEED, 1.0,
                           wind_ne_mps=np.array([0.0, 16.0]))
    assert strong.status is GuidanceStatus.WIND_TOO_STRONG
    inferred = guidance_step(0.0, pos, np.array([-3.0, 0.0]), 0.0, c, params, GAINS,
                             AIRSPEED, 1.0, yaw_rad=math.pi / 2)  # flying east, going south
    assert inferred.status is GuidanceStatus.WIND_TOO_STRONG
    below = guidance_step(0.0, pos, vel, 0.0, c, params, GAINS, AIRSPEED, 1.0,
                          wind_ne_mps=np.array([0.0, 15.9]))
    assert below.status is GuidanceStatus.OK
    slow = guidance_step(0.0, pos, np.array([0.1, 0.2]), 0.0, c, params, GAINS, AIRSPEED,
                         1.0, yaw_rad=0.0)
    assert slow.status is GuidanceStatus.LOW_GROUNDSPEED
    assert math.isfinite(slow.roll_rad)
    with pytest.raises(ValueError, match="non-finite"):
        guidance_step(0.0, np.array([math.nan, 0.0]), vel, 0.0, c, params, GAINS, AIRSPEED,
                      1.0)
    with pytest.raises(ValueError, match="non-finite"):
        guidance_step(0.0, pos, vel, 0.0, c, params, GAINS, AIRSPEED, 1.0, yaw_rad=math.inf)
    with pytest.raises(ValueError, match="non-finite"):
        guidance_step(0.0, pos, vel, 0.0, c, params, GAINS, AIRSPEED, 1.0,
                      wind_ne_mps=np.array([math.nan, 0.0]))
    with pytest.raises(ValueError, match="bank_limit"):
        guidance_step(0.0, pos, vel, 0.0, c, params, GAINS, AIRSPEED, 0.0)
    # the centre of a closed curve is a valid (if singular) input
    centre = guidance_step(0.0, np.zeros(2), vel, 0.0, Ellipse(0, 0, 200, 100), np.array(
        [200.0, 100.0]), GAINS, AIRSPEED, 0.7)
    assert math.isfinite(centre.roll_rad)
    assert abs(centre.roll_rad) <= 0.7


def test_slew_params() -> None:
    cur = np.array([100.0, 50.0])
    tgt = np.array([130.0, 40.0])
    out = slew_params(1.5, 1.0, cur, tgt, 2.0)
    np.testing.assert_allclose(out, [101.0, 49.0])
    np.testing.assert_allclose(slew_params(100.0, 1.0, cur, tgt, 2.0), tgt)
    np.testing.assert_allclose(slew_params(0.5, 1.0, cur, tgt, 2.0), cur)  # clock went back
    np.testing.assert_allclose(slew_params(2.0, 1.0, cur, tgt, np.array([1.0, 20.0])),
                               [101.0, 40.0])
    assert slew_params(2.0, 1.0, cur, tgt, 2.0) is not cur
    with pytest.raises(ValueError, match="shape"):
        slew_params(2.0, 1.0, cur, np.array([1.0]), 2.0)


def test_resize_rate_limit_formula() -> None:
    r = resize_rate_limit_mps(GAINS, 25.0, math.radians(10), grad_max=1.2, cos_crab_min=0.8)
    assert r == pytest.approx(math.radians(10) * G_MPS2 * 0.8 / (25.0 * 1.5 * 0.03 * 1.2))


def test_fast_rk4_matches_generic_rk4() -> None:
    kp = KinematicParams(AIRSPEED, 3.0, -2.0, roll_tau_s=ROLL_TAU)
    x0 = np.array([10.0, -20.0, 0.7, 0.2])
    fast = simulate(lambda t, x: np.array([0.5]), x0, t0_s=0.0, dt_s=DT, n_steps=50, params=kp)

    def generic(t: float, x: np.ndarray, u: np.ndarray, p: KinematicParams) -> np.ndarray:
        return f(t, x, u, p)

    slow = simulate(lambda t, x: np.array([0.5]), x0, t0_s=0.0, dt_s=DT, n_steps=50,
                    params=kp, fun=generic)
    np.testing.assert_allclose(fast.x, slow.x, rtol=1e-12, atol=1e-9)
    # and RK4 converges: halving the step changes the end state by a tiny amount
    fine = simulate(lambda t, x: np.array([0.5]), x0, t0_s=0.0, dt_s=DT, n_steps=50,
                    params=kp, substeps=2)
    assert np.abs(fine.x[-1] - fast.x[-1]).max() < 1e-4
    one = rk4_step(f, 0.0, x0, np.array([0.5]), kp, dt=DT)
    np.testing.assert_allclose(one, fast.x[1], atol=1e-12)


@LOCAL
@given(tee_and_state(), st.floats(-0.3, 0.3), st.floats(-0.5, 0.5))
def test_matches_the_matrix_form_of_eqs_3_to_5(case: tuple[Tee, np.ndarray, np.ndarray],
                                               pitch: float, crab: float) -> None:
    """The float kernel equals an independent numpy transcription with E and H matrices."""
    tee, pos, vel = case
    yaw = math.atan2(vel[1], vel[0]) + crab
    params = tee.nominal_params()
    sp = guidance_step(0.0, pos, vel, pitch, tee, params, GAINS, AIRSPEED, math.radians(40),
                       yaw_rad=yaw)
    roll, course, rate = reference_step_numpy(pos, vel, pitch_rad=pitch, path=tee,
                                              params=params, gains=GAINS,
                                              airspeed_mps=AIRSPEED,
                                              bank_limit_rad=math.radians(40), yaw_rad=yaw)
    assert sp.roll_rad == pytest.approx(roll, abs=1e-12)
    assert sp.course_rad == pytest.approx(course, abs=1e-12)
    assert sp.course_rate_radps == pytest.approx(rate, rel=1e-9, abs=1e-12)


# ---------------------------------------------------------------- closed loop


def _fly(tee: Tee, params_at: Callable[[float], np.ndarray], kp: KinematicParams,
         x0: np.ndarray, duration_s: float, bank_rad: float,
         log: list[Setpoint] | None = None) -> SimResult:
    def ctrl(t: float, x: np.ndarray) -> np.ndarray:
        sp = guidance_step(t, x[:2], ground_velocity(x, kp), 0.0, tee, params_at(t), GAINS,
                           kp.airspeed_mps, bank_rad, yaw_rad=float(x[2]))
        if log is not None:
            log.append(sp)
        return np.array([sp.roll_rad])

    return simulate(ctrl, x0, t0_s=0.0, dt_s=DT, n_steps=round(duration_s / DT), params=kp)


@st.composite
def flyable_ellipse_in_wind(draw: st.DrawFn) -> tuple[Ellipse, KinematicParams, float]:
    """16 m/s, wind ≤ 60 % of airspeed, bank limit 35–45°, semi-axes 100–300 m, restricted
    to ellipses whose tightest radius b²/a can be flown at the worst-case ground speed
    s(1 + w) and crab cos γ = √(1 − w²) with 20 % bank margin."""
    wf = draw(st.floats(0.0, 0.6))
    bank = math.radians(draw(st.floats(35.0, 45.0)))
    vg_max = AIRSPEED * (1 + wf)
    r_req = 1.2 * vg_max**2 / (G_MPS2 * math.tan(bank) * math.sqrt(1 - wf**2))
    a = draw(st.floats(max(100.0, r_req), 300.0))
    b = draw(st.floats(max(100.0, math.sqrt(r_req * a)), a))
    if draw(st.booleans()):
        a, b = b, a
    el = Ellipse(draw(st.floats(-500, 500)), draw(st.floats(-500, 500)), a, b,
                 draw(st.floats(-math.pi, math.pi)), draw(st.sampled_from(DIRECTIONS)))
    wdir = draw(st.floats(-math.pi, math.pi))
    kp = KinematicParams(AIRSPEED, wf * AIRSPEED * math.cos(wdir),
                         wf * AIRSPEED * math.sin(wdir), roll_tau_s=ROLL_TAU)
    return el, kp, bank


def _distances(tee: Tee, params: np.ndarray, xs: np.ndarray) -> np.ndarray:
    return np.array([tee.distance_m(p, params) for p in xs[:, :2]])


@CLOSED_LOOP
@given(flyable_ellipse_in_wind(), st.floats(0.0, 1.0), st.floats(-math.pi, math.pi),
       st.floats(-math.pi, math.pi))
def test_converges_from_1_km_and_then_tracks_within_1_m(
        case: tuple[Ellipse, KinematicParams, float], frac: float, ang0: float,
        yaw0: float) -> None:
    """Start anywhere within 1 km of the ellipse (up to 1 km + the larger semi-axis from
    its centre, the centre included), any heading; after 250 s, one full lap within 1 m."""
    el, kp, bank = case
    params = el.nominal_params()
    r0 = frac * (1000.0 + max(el.a_m, el.b_m))
    start = np.array([el.centre_n_m + r0 * math.cos(ang0), el.centre_e_m + r0 * math.sin(ang0),
                      yaw0, 0.0])
    lap = el.lap_period_s(params, AIRSPEED, np.array([kp.wind_n_mps, kp.wind_e_mps]))
    settle = 250.0
    res = _fly(el, lambda t: params, kp, start, settle + 1.1 * lap, bank)
    tail = res.x[int(settle / DT):]
    d = _distances(el, params, tail)
    assert np.abs(d).max() < 1.0, f"max |d| over the last lap {np.abs(d).max():.2f} m"
    # direction of travel: cw ⇔ the bearing from the centre increases (n·v_e − e·v_n > 0)
    rel = tail[:, :2] - np.array([el.centre_n_m, el.centre_e_m])
    vel = np.array([ground_velocity(x, kp) for x in tail])
    ang_mom = rel[:, 0] * vel[:, 1] - rel[:, 1] * vel[:, 0]
    want = 1.0 if el.direction == "cw" else -1.0
    assert np.all(ang_mom * want > 0.0)


@CLOSED_LOOP
@given(flyable_ellipse_in_wind(), st.sampled_from([1.3, 0.7]))
def test_30_percent_resize_is_tracked_without_overshoot(
        case: tuple[Ellipse, KinematicParams, float], factor: float) -> None:
    el, kp, bank = case
    nominal = el.nominal_params()
    target = factor * nominal
    # the shrunk ellipse must still be flyable: scale up so that it is
    if factor < 1.0:
        el = Ellipse(el.centre_n_m, el.centre_e_m, el.a_m / factor, el.b_m / factor,
                     el.rotation_rad, el.direction)
        nominal, target = el.nominal_params(), el.nominal_params() * factor
    wf = math.hypot(kp.wind_n_mps, kp.wind_e_mps) / AIRSPEED
    ratio = max(el.a_m, el.b_m) / min(el.a_m, el.b_m)
    budget = math.radians(10.0)
    rate = resize_rate_limit_mps(GAINS, AIRSPEED * (1 + wf), budget,
                                 grad_max=math.sqrt(ratio), cos_crab_min=math.sqrt(1 - wf**2))
    t_resize = 120.0
    last_t = [0.0]
    current = [nominal.copy()]

    def params_at(t: float) -> np.ndarray:
        if t >= t_resize:
            current[0] = slew_params(t, last_t[0], current[0], target, rate)
        last_t[0] = t
        return current[0]

    # start just outside the nominal ellipse, on the major-axis end, flying along it
    p0 = np.array([el.centre_n_m, el.centre_e_m]) + (el.a_m + 20.0) * np.array(
        [math.cos(el.rotation_rad), math.sin(el.rotation_rad)])
    yaw0 = el.rotation_rad + (math.pi / 2 if el.direction == "cw" else -math.pi / 2)
    slew_s = float(np.abs(target - nominal).max()) / rate
    log: list[Setpoint] = []
    res = _fly(el, params_at, kp, np.array([p0[0], p0[1], yaw0, 0.0]),
               t_resize + slew_s + 120.0, bank, log)
    k0 = int(t_resize / DT)
    d_target = _distances(el, target, res.x[k0:])
    overshoot = d_target.max() if factor > 1.0 else -d_target.min()
    assert overshoot < 5.0
    assert np.abs(d_target[-int(30.0 / DT):]).max() < 1.0
    # the resize never makes the roll command jump: its rate stays within what it was in
    # steady tracking plus twice the budget the slew rate was derived from
    roll = np.array([s.roll_rad for s in log])
    before = np.abs(np.diff(roll[int(60.0 / DT):k0])).max() / DT
    during = np.abs(np.diff(roll[k0 - 1:])).max() / DT
    assert during <= before + 2 * budget


def test_a_step_resize_does_make_the_roll_jump() -> None:
    """The counterpart of the test above: without the slew the command jumps."""
    el = Ellipse(0.0, 0.0, 200.0, 160.0, 0.3, "cw")
    kp = KinematicParams(AIRSPEED, 4.0, 2.0, roll_tau_s=ROLL_TAU)
    log: list[Setpoint] = []
    target = 1.3 * el.nominal_params()
    _fly(el, lambda t: el.nominal_params() if t < 80.0 else target, kp,
         np.array([220.0, 0.0, 0.3 + math.pi / 2, 0.0]), 82.0, math.radians(40), log)
    roll = np.array([s.roll_rad for s in log])
    k0 = int(80.0 / DT)
    assert np.abs(np.diff(roll[k0 - 1:k0 + 2])).max() / DT > math.radians(60.0)


@CLOSED_LOOP
@given(st.floats(-math.pi, math.pi), st.floats(0.0, 0.6), st.floats(-math.pi, math.pi),
       st.floats(-800.0, 800.0))
def test_line_in_crosswind(course: float, wf: float, wdir: float, offset: float) -> None:
    ln = Line(0.0, 0.0, course)
    kp = KinematicParams(AIRSPEED, wf * AIRSPEED * math.cos(wdir),
                         wf * AIRSPEED * math.sin(wdir), roll_tau_s=ROLL_TAU)
    start = np.array([-offset * math.sin(course), offset * math.cos(course), course + 2.0, 0.0])
    res = _fly(ln, lambda t: ln.nominal_params(), kp, start, 220.0, math.radians(40))
    tail = res.x[int(200.0 / DT):]
    assert np.abs(_distances(ln, ln.nominal_params(), tail)).max() < 1.0
    vel = np.array([ground_velocity(x, kp) for x in tail])
    along = vel[:, 0] * math.cos(course) + vel[:, 1] * math.sin(course)
    assert np.all(along > 0.0)


@settings(max_examples=8, deadline=None, derandomize=True, database=None)
@given(st.floats(1.001, 1.5), st.floats(-math.pi, math.pi))
def test_wind_too_strong_is_flagged_in_flight(wf: float, wdir: float) -> None:
    c = Circle(0.0, 0.0, 150.0, "cw")
    kp = KinematicParams(AIRSPEED, wf * AIRSPEED * math.cos(wdir),
                         wf * AIRSPEED * math.sin(wdir), roll_tau_s=ROLL_TAU)
    log: list[Setpoint] = []
    res = _fly(c, lambda t: c.nominal_params(), kp, np.array([150.0, 0.0, 1.0, 0.0]), 30.0,
               math.radians(40), log)
    assert np.all(np.isfinite(res.x))
    assert all(s.status is GuidanceStatus.WIND_TOO_STRONG for s in log)
    assert all(abs(s.roll_rad) <= math.radians(40) + 1e-12 for s in log)

"""The power–airspeed curve (core/energy/airspeed_power.py) and the identification
manoeuvre's schedule (core/airspeed_ident.py): pure units, synthetic data."""

from __future__ import annotations

import math

import numpy as np
import pytest

from emplan_mav.core.airspeed_ident import legs
from emplan_mav.core.energy.airspeed_power import (
    CurveEstimate,
    CurveParams,
    PowerCurveLearner,
    cover_segments,
    features,
)
from emplan_mav.core.mission.model import AirspeedIdentSpec

V_REF = 16.0
#: a curve of the emx8's shape: 0.0092 V³ + 181/V + 40 W (the issue's aerodynamic table
#: over an efficiency, plus a constant)
TRUE_C = (0.0092 * 1.8, 181.0 * 1.8, 5.0)


def true_power_w(v: float | np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return TRUE_C[0] * v ** 3 + TRUE_C[1] / v + TRUE_C[2]


def _fly(learner: PowerCurveLearner, speeds: list[float], *, dwell_s: float = 120.0,
         noise_w: float = 3.0, periodic_w: float = 0.0, period_s: float = 75.0,
         seed: int = 1) -> None:
    """Samples at 2 Hz, each speed a segment: the true power, white noise, and a lap-periodic
    part (the wind along the path) of amplitude ``periodic_w``."""
    rng = np.random.default_rng(seed)
    t = 0.0
    for v in speeds:
        for _ in range(int(dwell_s * 2)):
            vv = v + 0.2 * rng.standard_normal()
            p = float(true_power_w(vv)) + noise_w * rng.standard_normal() + periodic_w * \
                math.sin(2 * math.pi * t / period_s)
            learner.sample(t, vv, p, v)
            t += 0.5
        learner.close(t, period_s)
        t += 20.0  # the next speed's ramp and settling: no samples


def test_features_and_physical_coefficients() -> None:
    phi = features(np.array([8.0, 16.0, 32.0]), V_REF)
    assert phi.tolist() == [[0.125, 2.0, 1.0], [1.0, 1.0, 1.0], [8.0, 0.5, 1.0]]
    est = CurveEstimate(0.0, V_REF, np.array([40.0, 10.0, 5.0]), np.eye(3), 0)
    c, _ = est.coefficients()
    # P(V) = c3 V³ + c_1/V + c0 gives the same figure as θ·φ(V)
    assert c[0] * 20.0 ** 3 + c[1] / 20.0 + c[2] == pytest.approx(est.predict(20.0)[0])


def test_three_speeds_learn_the_curve_within_its_sigma() -> None:
    learner = PowerCurveLearner(CurveParams.for_cruise(V_REF, 90.0))
    _fly(learner, [14.0, 16.0, 19.0], periodic_w=4.0)
    est = learner.estimate(500.0)
    assert est.segments == 3
    for v in (14.0, 16.0, 19.0):
        mean, std = est.predict(v)
        truth = float(true_power_w(v))
        assert abs(mean - truth) < 0.02 * truth
        assert abs(mean - truth) < 3 * std
        assert std < 2.0


def test_a_single_speed_leaves_the_shape_to_the_prior() -> None:
    """One speed pins P there and nowhere else: the σ away from it stays wide."""
    learner = PowerCurveLearner(CurveParams.for_cruise(V_REF, 90.0))
    _fly(learner, [16.0])
    est = learner.estimate(200.0)
    m16, s16 = est.predict(16.0)
    assert m16 == pytest.approx(float(true_power_w(16.0)), rel=0.02)
    _, s20 = est.predict(20.0)
    assert s20 > 5 * s16


def test_transients_climbs_and_short_segments_are_left_out() -> None:
    learner = PowerCurveLearner(CurveParams.for_cruise(V_REF, 90.0))
    assert not learner.sample(0.0, 19.0, 150.0, 16.0)  # 3 m/s off its target: a ramp
    assert not learner.sample(0.5, 16.0, 150.0, 16.0, climb_mps=2.0)
    assert not learner.sample(1.0, None, 150.0, 16.0)
    for k in range(20):  # 10 s: shorter than min_segment_s
        assert learner.sample(2.0 + 0.5 * k, 16.0, 90.0, 16.0)
    assert not learner.close(20.0, 75.0)
    assert learner.segments == 0
    assert learner.rejected_samples == 3


def test_a_segment_is_trimmed_to_whole_laps() -> None:
    """A lap-periodic part over 1.4 laps biases a plain mean; over one whole lap it
    cancels."""
    learner = PowerCurveLearner(CurveParams(V_REF, (60.0, 20.0, 10.0), (50.0, 50.0, 50.0),
                                            floor_std_w=0.01))
    period = 100.0
    for k in range(280):  # 140 s at 2 Hz, 1.4 laps of a 20 W sine
        t = 0.5 * k
        learner.sample(t, 16.0, 90.0 + 20.0 * math.sin(2 * math.pi * t / period), 16.0)
    assert learner.close(140.0, period)
    _, z, _ = learner.points[-1]
    assert z == pytest.approx(90.0, abs=0.5)


def test_convex_cover_is_convex_and_above_mean_plus_z_sigma() -> None:
    learner = PowerCurveLearner(CurveParams.for_cruise(V_REF, 90.0))
    _fly(learner, [14.0, 19.0])  # two speeds: the shape between is uncertain
    est = learner.estimate(300.0)
    grid = np.linspace(13.0, 20.0, 8)
    v, cover = est.convex_cover(grid, 2.33)
    m, s = est.predict_many(v)
    assert np.all(cover >= m + 2.33 * s - 1e-9)
    slopes, _ = cover_segments(v, cover)
    assert np.all(np.diff(slopes) >= -1e-9)  # convex
    fine = np.linspace(13.0, 20.0, 200)
    fm, _ = est.predict_many(fine)
    assert np.all(np.interp(fine, v, cover) >= fm - 1e-6)  # covers the mean between points
    with pytest.raises(ValueError, match="increasing"):
        est.convex_cover(np.array([14.0, 14.0]), 1.0)


def test_the_random_walk_widens_the_curve_between_segments() -> None:
    learner = PowerCurveLearner(CurveParams.for_cruise(V_REF, 90.0))
    _fly(learner, [14.0, 16.0, 19.0])
    early, late = learner.estimate(600.0), learner.estimate(6000.0)
    assert late.predict(16.0)[1] > early.predict(16.0)[1]


def test_manoeuvre_legs_ramp_at_the_rate_limit_then_settle() -> None:
    spec = AirspeedIdentSpec(speeds_mps=(14.0, 19.0), dwell_s=100.0, settle_s=10.0)
    lg = legs(spec, 50.0, 16.0, 0.5)
    assert [(x.index, x.airspeed_mps, x.t0_s, x.steady_s, x.t1_s) for x in lg] == [
        (0, 14.0, 50.0, 50.0 + 4.0 + 10.0, 150.0),
        (1, 19.0, 150.0, 150.0 + 10.0 + 10.0, 250.0),
        (-1, 16.0, 250.0, 250.0 + 6.0 + 10.0, math.inf)]
    step = legs(spec, 0.0, 16.0, None)
    assert step[0].steady_s == 10.0


def test_the_slow_component_widens_a_segment() -> None:
    """The flight power's slow component (the energy estimator's slow_std_w, slow_tau_s)
    adds the variance of its mean over the segment: 2τ(T − τ(1 − e^(−T/τ)))·σ²/T²."""
    def one(slow_std_w: float) -> float:
        learner = PowerCurveLearner(CurveParams.for_cruise(V_REF, 90.0))
        for k in range(241):  # 120 s at 2 Hz, constant power: no spread of its own
            learner.sample(0.5 * k, 16.0, 90.0, 16.0)
        assert learner.close(120.0, None, slow_std_w=slow_std_w, slow_tau_s=60.0)
        return learner.points[-1][2]

    assert one(0.0) == pytest.approx(0.5)  # the floor
    span, tau = 120.0, 60.0
    gain = 2 * tau * (span + tau * math.expm1(-span / tau)) / span ** 2
    assert one(10.0) == pytest.approx(math.sqrt(0.25 + 100.0 * gain))


def test_the_prior_is_recentred_on_the_measured_cruise_power_before_any_segment() -> None:
    learner = PowerCurveLearner(CurveParams.for_cruise(V_REF, 60.0))  # the mission's guess
    learner.reset_prior(95.0)  # the energy estimator's flight power at cruise
    mean, std = learner.estimate(0.0).predict(V_REF)
    assert mean == pytest.approx(95.0)
    assert std == pytest.approx(math.sqrt(3) * 47.5)
    _fly(learner, [16.0])
    with pytest.raises(ValueError, match="before any segment"):
        learner.reset_prior(80.0)


def test_segments_that_disagree_with_the_curve_widen_it() -> None:
    """Four segments, three coefficients: a 16 m/s visit 15 W off the others' curve scales
    the covariance by χ²/(n − 3); consistent segments leave it alone."""
    def learn(offset_w: float) -> PowerCurveLearner:
        learner = PowerCurveLearner(CurveParams.for_cruise(V_REF, 90.0))
        for i, v in enumerate((16.0, 14.0, 16.0, 19.0)):
            for k in range(121):
                t = 200.0 * i + 0.5 * k
                p = float(true_power_w(v)) + (offset_w if i == 0 else 0.0)
                learner.sample(t, v, p + (1.0 if k % 2 else -1.0), v)
            learner.close(200.0 * i + 60.0, None)
        return learner

    good, bad = learn(0.0), learn(15.0)
    assert good.consistency() < 1.0
    assert bad.consistency() > 4.0
    _, s_good = good.estimate(800.0).predict(16.0)
    _, s_bad = bad.estimate(800.0).predict(16.0)
    raw = math.sqrt(float(features(16.0, V_REF) @ bad.cov @ features(16.0, V_REF)))
    assert s_bad == pytest.approx(raw * math.sqrt(bad.consistency()), rel=1e-3)
    assert s_bad > 2 * s_good

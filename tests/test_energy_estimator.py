"""EnergyEstimator: recovery of a periodic signal, robustness, PD covariance, checkpoints."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest
from filterpy.kalman import update as fp_update

from emplan_mav.core.energy import fourier_model as fm
from emplan_mav.core.energy.estimator import (
    EnergyEstimator,
    EstimatorParams,
    UpdateOutcome,
    _joseph_update,
)

PERIOD = 60.0
A0, AN, BN = 70.0, np.array([9.0, -4.0]), np.array([3.0, 2.5])


def truth_w(t: np.ndarray | float) -> np.ndarray:
    t = np.asarray(t, dtype=np.float64)
    w = 2 * math.pi / PERIOD
    out: np.ndarray = A0 + sum(AN[n] * np.cos((n + 1) * w * t)
                               + BN[n] * np.sin((n + 1) * w * t) for n in range(2))
    return out


def truth_energy_j(t0: float, h: float) -> float:
    w = 2 * math.pi / PERIOD
    e = A0 * h
    for n in range(2):
        k = (n + 1) * w
        e += AN[n] * (math.sin(k * (t0 + h)) - math.sin(k * t0)) / k
        e -= BN[n] * (math.cos(k * (t0 + h)) - math.cos(k * t0)) / k
    return e


def synthetic(n: int, seed: int, noise_w: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    t = 100.0 + np.cumsum(rng.uniform(0.2, 0.8, n))  # non-uniform Δt
    return t, truth_w(t) + rng.normal(0.0, noise_w, n)


def test_periodic_signal_recovered_and_prediction_improves() -> None:
    t, z = synthetic(2400, seed=10)  # ≈ 1200 s = 20 periods
    params = EstimatorParams(order=2, period_s=PERIOD, learn_window_s=2 * PERIOD)
    est = EnergyEstimator(params)
    errs: list[tuple[float, float]] = []
    for tk, zk in zip(t, z, strict=True):
        est.update(float(tk), float(zk) + 4.0, 4.0)  # 4 W compute power, known
        if len(errs) < 10_000 and (tk - t[0]) % 20.0 < 0.8:
            e = est.estimate(float(tk))
            pred, _ = e.predict_energy_j(60.0)
            errs.append((tk - t[0], abs(pred - truth_energy_j(float(tk), 60.0))))
    e = est.estimate(float(t[-1]))
    ref = fm.state_from_coefficients(float(t[-1]), A0, AN, BN, e.model)
    np.testing.assert_allclose(e.q[:5], ref[:5], atol=1.0)
    assert e.flight_power_w == pytest.approx(float(truth_w(t[-1])), abs=2.0)
    assert e.learned
    err = np.array(errs)
    early = err[(err[:, 0] > 5) & (err[:, 0] < 60), 1].mean()
    late = err[err[:, 0] > 600, 1].mean()
    assert late < 0.5 * early
    assert late < 0.01 * A0 * 60.0  # < 1 % of the 60-s energy


def test_prediction_std_is_calibrated_on_the_models_own_process() -> None:
    params = EstimatorParams(order=1, period_s=40.0, q0=(50.0, 5.0, 0.0, 0.0),
                             disturbance_std_w=4.0, bias_psd_w2ps=0.2, gate_chi2=1e9)
    model = params.fourier()
    rng = np.random.default_rng(11)
    dt = 0.5
    f, qd = fm.discretize(dt, model)
    chol = np.linalg.cholesky(qd + 1e-12 * np.eye(4))
    c = fm.output_matrix(model)
    x = np.array(params.q0)
    ts, ys = [], []
    for k in range(12_000):
        x = f @ x + chol @ rng.standard_normal(4)
        ts.append(k * dt)
        ys.append(float(c @ x) + rng.normal(0, 1.0))
    ts_a, ys_a = np.array(ts), np.array(ys)
    e_cum = np.concatenate(([0.0], np.cumsum(0.5 * (ys_a[1:] + ys_a[:-1]) * dt)))
    est = EnergyEstimator(params)
    z_scores = []
    for k in range(ts_a.size):
        est.update(ts_a[k], ys_a[k], 0.0)
        if k > 400 and k % 40 == 0 and k + 120 < ts_a.size:
            mean, std = est.estimate(ts_a[k]).predict_energy_j(60.0)
            z_scores.append((e_cum[k + 120] - e_cum[k] - mean) / std)
    zs = np.array(z_scores)
    assert abs(zs.mean()) < 0.3
    assert 0.75 < zs.std() < 1.3


def test_invalid_inputs_never_reach_the_filter() -> None:
    est = EnergyEstimator(EstimatorParams(order=1, period_s=30.0, q0=(60.0, 0.0, 0.0, 0.0)))
    assert est.update(0.0, 60.0, 0.0) is UpdateOutcome.ACCEPTED
    before = est.estimate(0.0)
    bad: list[tuple[float, float | None, float | None]] = [
        (1.0, math.nan, 0.0), (2.0, math.inf, 0.0), (3.0, None, 0.0), (4.0, 60.0, math.nan),
        (5.0, 60.0, None), (6.0, -500.0, 0.0), (7.0, 1e9, 0.0), (math.nan, 60.0, 0.0),
    ]
    outcomes = [est.update(t, p, g) for t, p, g in bad]
    assert outcomes.count(UpdateOutcome.REJECTED_NAN) == 6
    assert outcomes.count(UpdateOutcome.REJECTED_RANGE) == 2
    after = est.estimate(0.0)
    np.testing.assert_array_equal(before.q, after.q)
    np.testing.assert_array_equal(before.P, after.P)
    c = after.counters
    assert (c.rejected_nan, c.rejected_range, c.accepted) == (6, 2, 1)
    assert est.update(0.0, 61.0, 0.0) is UpdateOutcome.REJECTED_OUT_OF_ORDER
    assert est.estimate(0.0).counters.rejected_out_of_order == 1


def test_vehicle_clock_restart_is_a_gap_not_a_lock_out() -> None:
    est = EnergyEstimator(EstimatorParams(order=1, period_s=30.0, q0=(60.0, 0.0, 0.0, 0.0)))
    t = _steady(est, 1000.0, 1300.0, 60.0, seed=16)
    p_level = est.estimate(t).P[0, 0]
    # autopilot reboot: time_boot restarts near 0; samples must keep flowing in
    assert est.update(2.0, 60.0, 0.0).accepted
    e = est.estimate(2.0)
    assert e.counters.clock_resets == 1
    assert e.counters.gaps == 1
    assert e.P[0, 0] > p_level
    assert est.update(2.3, 61.0, 0.0).accepted


def _steady(est: EnergyEstimator, t0: float, t1: float, level: float, seed: int,
            dt: float = 0.3, std: float = 3.0, tau: float = 3.0) -> float:
    """Feed ``level`` + coloured noise (AR(1), correlation time ``tau``) as the model assumes."""
    rng = np.random.default_rng(seed)
    phi = math.exp(-dt / tau)
    d = rng.normal(0, std)
    t = t0
    while t < t1:
        d = phi * d + rng.normal(0, std * math.sqrt(1 - phi * phi))
        est.update(t, level + d + rng.normal(0, 1.0), 0.0)
        t += dt
    return t


def test_spikes_are_gated_and_counted_but_a_real_step_is_tracked() -> None:
    params = EstimatorParams(order=0, period_s=60.0, q0=(60.0, 0.0),
                             disturbance_std_w=3.0)
    est, twin = EnergyEstimator(params), EnergyEstimator(params)
    t = _steady(est, 0.0, 300.0, 60.0, seed=1)
    _steady(twin, 0.0, 300.0, 60.0, seed=1)
    # isolated spikes (a sensor glitch, 1 sample each); the twin never sees them
    for k in range(5):
        t += 0.3
        assert est.update(t, 400.0, 0.0) is UpdateOutcome.REJECTED_GATE
        _steady(twin, t + 0.3, t + 10.0, 60.0, seed=10 + k)
        t = _steady(est, t + 0.3, t + 10.0, 60.0, seed=10 + k)
    e = est.estimate(t)
    assert e.counters.rejected_gate == 5 + twin.estimate(t).counters.rejected_gate
    assert e.flight_power_w == pytest.approx(twin.estimate(t).flight_power_w, abs=0.2)
    # a sustained step of +100 W (e.g. a long climb at full throttle) is re-admitted
    t_step = t
    t = _steady(est, t, t + 20.0, 160.0, seed=3)
    e = est.estimate(t)
    assert e.counters.readmitted >= 1
    assert e.flight_power_w == pytest.approx(160.0, abs=5.0)
    # and so is a moderate sustained change below the gate (level detector)
    t = _steady(est, t, t + 200.0, 160.0, seed=4)
    changes = est.estimate(t).counters.level_changes
    t = _steady(est, t, t + 60.0, 154.0, seed=5)
    e = est.estimate(t)
    assert e.counters.level_changes > changes
    assert e.q[0] == pytest.approx(154.0, abs=1.5)
    assert t_step > 0


def test_long_gap_inflates_covariance() -> None:
    params = EstimatorParams(order=1, period_s=60.0, q0=(60.0, 0.0, 0.0, 0.0))
    a, b = EnergyEstimator(params), EnergyEstimator(params)
    t = _steady(a, 0.0, 200.0, 60.0, seed=2)
    _steady(b, 0.0, 200.0, 60.0, seed=2)
    p_before = a.estimate(t).P[0, 0]
    gap = 60.0
    sa = a.estimate(t + gap)
    # an estimate across a gap is less certain than the plain random walk would say
    plain = p_before + params.bias_psd_w2ps * gap
    assert sa.P[0, 0] > plain * 1.5
    a.update(t + gap, 60.0, 0.0)
    assert a.estimate(t + gap).counters.gaps == 1


def test_covariance_stays_symmetric_positive_definite_over_1e5_updates() -> None:
    rng = np.random.default_rng(7)
    est = EnergyEstimator(EstimatorParams(order=3, period_s=90.0))
    t = 0.0
    for k in range(100_000):
        u = rng.random()
        t += 0.3 if u > 0.001 else rng.uniform(5.0, 120.0)  # occasional gaps
        if u < 0.002:
            p: float | None = math.nan
        elif u < 0.004:
            p = 1000.0  # spike
        elif u < 0.0045:
            p = None
        else:
            p = 70.0 + 10 * math.sin(t / 14.0) + rng.normal(0, 8.0) + (30.0 if (t // 900) % 2
                                                                       else 0.0)
        est.update(t, p, 3.0)
        if k % 20_000 == 19_999:
            est.set_period(t, float(rng.uniform(60.0, 140.0)))
    e = est.estimate(t)
    assert np.array_equal(e.P, e.P.T)
    assert np.linalg.eigvalsh(e.P).min() > 0.0
    assert np.all(np.isfinite(e.q))
    assert e.counters.accepted > 90_000


def test_scalar_update_equals_filterpy_joseph_update() -> None:
    rng = np.random.default_rng(8)
    n = 8
    m = rng.normal(size=(n, n))
    p = m @ m.T + np.eye(n)
    x = rng.normal(size=n)
    h = np.array([1, 1, 0, 1, 0, 1, 0, 1], dtype=float)
    r = 2.5
    z = 3.0
    x_ref, p_ref = fp_update(x, p, z, np.array([[r]]), h.reshape(1, -1))
    s = float(h @ p @ h) + r
    x2, p2 = _joseph_update(x, p, p @ h, h, z - float(h @ x), s=s, r=r)
    np.testing.assert_allclose(x2, x_ref, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(p2, p_ref, rtol=1e-9, atol=1e-10)


def test_compute_power_is_a_feedthrough() -> None:
    params = EstimatorParams(order=0, period_s=60.0, q0=(50.0, 0.0), disturbance_std_w=2.0)
    switching, constant = EnergyEstimator(params), EnergyEstimator(params)
    rng = np.random.default_rng(9)
    t = 0.0
    phi = math.exp(-0.3 / params.disturbance_tau_s)
    d = 0.0
    for k in range(3000):
        g = 4.75 if (k // 300) % 2 == 0 else 9.75  # QoS switching every 90 s
        d = phi * d + rng.normal(0, 2.0 * math.sqrt(1 - phi * phi))
        flight = 50.0 + d + rng.normal(0, 1.0)
        switching.update(t, flight + g, g)
        constant.update(t, flight + 4.75, 4.75)
        t += 0.3
    a, b = switching.estimate(t), constant.estimate(t)
    # the state holds flight power only: QoS switches leave no trace in it
    np.testing.assert_allclose(a.q, b.q, atol=1e-9)
    assert a.counters == b.counters
    assert a.counters.level_changes == 0
    assert a.flight_power_w == pytest.approx(50.0, abs=2.5)


def test_predict_steps_is_consistent_with_predict_energy() -> None:
    t, z = synthetic(800, seed=12)
    est = EnergyEstimator(EstimatorParams(order=2, period_s=PERIOD))
    for tk, zk in zip(t, z, strict=True):
        est.update(float(tk), float(zk), 0.0)
    e = est.estimate(float(t[-1]) + 1.0)
    per_step, cum_std = e.predict_steps(15.0, 20)
    assert per_step.shape == (20,)
    assert cum_std.shape == (20,)
    mean, std = e.predict_energy_j(300.0)
    assert per_step.sum() == pytest.approx(mean, rel=1e-12)
    assert cum_std[-1] == pytest.approx(std, rel=1e-12)
    assert np.all(np.diff(cum_std) > 0)
    with pytest.raises(ValueError, match=r"readonly|read-only"):
        e.q[0] = 1.0


def test_checkpoint_round_trip_and_snapshot_immutability() -> None:
    t, z = synthetic(1000, seed=13)
    params = EstimatorParams(order=2, period_s=PERIOD, learn_window_s=100.0)
    a = EnergyEstimator(params)
    for tk, zk in zip(t[:600], z[:600], strict=True):
        a.update(float(tk), float(zk), 0.0)
    snap = a.estimate(float(t[599]))
    data = json.loads(json.dumps(a.to_checkpoint()))
    b = EnergyEstimator.from_checkpoint(params, data)
    for tk, zk in zip(t[600:], z[600:], strict=True):
        assert a.update(float(tk), float(zk), 0.0) == b.update(float(tk), float(zk), 0.0)
    ea, eb = a.estimate(float(t[-1])), b.estimate(float(t[-1]))
    np.testing.assert_allclose(ea.q, eb.q, rtol=1e-12)
    np.testing.assert_allclose(ea.P, eb.P, rtol=1e-12)
    assert ea.counters == eb.counters
    assert snap.t_s == pytest.approx(float(t[599]))
    assert not np.allclose(snap.q, ea.q)  # the old snapshot did not move
    with pytest.raises(ValueError, match="order"):
        EnergyEstimator.from_checkpoint(EstimatorParams(order=1, period_s=PERIOD), data)


def test_set_period_keeps_the_power_estimate() -> None:
    t, z = synthetic(600, seed=14)
    est = EnergyEstimator(EstimatorParams(order=2, period_s=PERIOD))
    for tk, zk in zip(t, z, strict=True):
        est.update(float(tk), float(zk), 0.0)
    before = est.estimate(float(t[-1]))
    est.set_period(float(t[-1]), 75.0)
    after = est.estimate(float(t[-1]))
    assert after.period_s == 75.0
    assert after.flight_power_w == pytest.approx(before.flight_power_w, abs=1e-9)


def test_noise_learned_on_the_ground_is_relearned_after_take_off() -> None:
    rng = np.random.default_rng(15)
    est = EnergyEstimator(EstimatorParams(order=1, period_s=120.0))
    t, d, phi = 0.0, 0.0, math.exp(-0.3 / 4.0)
    gated_at_600 = 0
    while t < 900.0:
        if t < 200.0:
            z = 5.0 + rng.normal(0, 0.3)  # on the ground: quiet
        elif t < 260.0:
            z = 250.0 + rng.normal(0, 10.0)  # take-off
        else:
            d = phi * d + rng.normal(0, 20.0 * math.sqrt(1 - phi * phi))
            z = 70.0 + d + rng.normal(0, 1.0)  # cruise: noisy
        est.update(t, z, 0.0)
        t += 0.3
        if gated_at_600 == 0 and t >= 600.0:
            gated_at_600 = est.estimate(t).counters.rejected_gate
    e = est.estimate(t)
    assert e.learned
    assert e.model.disturbance_std_w > 8.0  # not the ground's 0.3 W
    # in the last 300 s of cruise the gate almost never fires
    assert e.counters.rejected_gate - gated_at_600 < 0.01 * 1000
    assert e.q[0] == pytest.approx(70.0, abs=6.0)


def test_a_step_late_in_the_learning_window_ends_it_instead_of_restarting_it() -> None:
    """In 8 m/s turbulence (about 45 W, τ 0.5 s) the default noise (10 W, τ 3 s) gates out
    most samples, and a step (here a 15 s climb at 80 s) re-admitted after enough of the
    window restarted it: learning came a window later, and in a SITL flight never before the
    survey was cut on the unlearned filter's swings. Now the window held before the step is
    learned from at the step."""
    rng = np.random.default_rng(3)
    est = EnergyEstimator(EstimatorParams(order=3, period_s=95.0))
    t, d, phi = 0.0, 0.0, math.exp(-0.1 / 0.5)
    learned_at = None
    gated_at_200 = 0
    while t < 300.0:
        d = phi * d + rng.normal(0, 45.0 * math.sqrt(1 - phi * phi))
        climb = 150.0 if 80.0 <= t < 95.0 else 0.0
        est.update(t, 100.0 + climb + d + rng.normal(0, 1.0), 0.0)
        e = est.estimate(t)
        if learned_at is None and e.learned:
            learned_at = t
        if t < 200.0:
            gated_at_200 = e.counters.rejected_gate
        t += 0.1
    e = est.estimate(t)
    assert learned_at is not None
    assert 80.0 < learned_at < 100.0  # at the step (it was 211 s)
    assert e.model.disturbance_std_w > 30.0
    assert e.counters.rejected_gate - gated_at_200 < 10  # the gate now lets the flight in


def _slow_process(seed: int, slow_std_w: float, duration_s: float = 2400.0, dt: float = 0.2
                  ) -> tuple[np.ndarray, np.ndarray]:
    """80 W + a fast Gauss–Markov part (τ 0.5 s, 20 W) + a slow one (τ 60 s, the default
    ``slow_tau_s``) + sensor noise."""
    rng = np.random.default_rng(seed)
    n = int(duration_s / dt)
    t = dt * np.arange(n)
    fast = np.zeros(n)
    slow = np.zeros(n)
    af, as_ = math.exp(-dt / 0.5), math.exp(-dt / 60.0)
    for k in range(1, n):
        fast[k] = af * fast[k - 1] + 20.0 * math.sqrt(1 - af * af) * rng.standard_normal()
        slow[k] = as_ * slow[k - 1] + slow_std_w * math.sqrt(1 - as_ * as_) \
            * rng.standard_normal()
    return t, 80.0 + fast + slow + rng.normal(0.0, 1.0, n)


def _z_scores(est: EnergyEstimator, t: np.ndarray, z: np.ndarray, horizon_s: float,
              from_s: float) -> np.ndarray:
    dt = float(t[1] - t[0])
    e_cum = np.concatenate(([0.0], np.cumsum(0.5 * (z[1:] + z[:-1]) * dt)))
    lag = round(horizon_s / dt)
    out = []
    for k in range(t.size):
        est.update(float(t[k]), float(z[k]), 0.0)
        if t[k] >= from_s and k % 50 == 0 and k + lag < t.size:
            mean, std = est.estimate(float(t[k])).predict_energy_j(horizon_s)
            out.append((e_cum[k + lag] - e_cum[k] - mean) / std)
    return np.array(out)


def test_a_slow_component_the_window_cannot_see_is_matched_on_the_predictions() -> None:
    # the learning window's 1/e time is the fast part's (0.5 s): without the matching the
    # 60 s prediction's errors are about twice its σ, as in 8 m/s of turbulence in the SITL
    t, z = _slow_process(seed=21, slow_std_w=15.0)
    base = EstimatorParams(order=1, period_s=80.0, learn_window_s=120.0)
    off = _z_scores(EnergyEstimator(replace(base, slow_tau_s=0.0)), t, z, 60.0, 400.0)
    est = EnergyEstimator(base)
    on = _z_scores(est, t, z, 60.0, 400.0)
    assert est.estimate(float(t[-1])).learned
    assert float(np.mean(off**2)) > 2.0
    assert 0.6 < float(np.mean(on**2)) < 1.6
    assert 9.0 < est.model.slow_std_w < 22.0  # 15 W in truth
    # the 300 s prediction inherits it through the Gauss–Markov shape. Not all of it: on
    # this process the filter's level follows part of the slow component and carries it
    # over the horizon, which the stationary form leaves out (docs/algorithm.md §1)
    z300 = _z_scores(EnergyEstimator(base), t, z, 300.0, 400.0)
    z300_off = _z_scores(EnergyEstimator(replace(base, slow_tau_s=0.0)), t, z, 300.0, 400.0)
    assert float(np.mean(z300**2)) < 0.4 * float(np.mean(z300_off**2))


def test_no_slow_component_is_invented_where_there_is_none() -> None:
    t, z = _slow_process(seed=22, slow_std_w=0.0)
    est = EnergyEstimator(EstimatorParams(order=1, period_s=80.0, learn_window_s=120.0))
    zs = _z_scores(est, t, z, 60.0, 400.0)
    assert est.model.slow_std_w < 4.0
    assert float(np.mean(zs**2)) < 1.5


def test_the_slow_component_survives_a_checkpoint() -> None:
    t, z = _slow_process(seed=23, slow_std_w=15.0, duration_s=600.0)
    params = EstimatorParams(order=1, period_s=80.0, learn_window_s=120.0)
    a = EnergyEstimator(params)
    for tk, zk in zip(t, z, strict=True):
        a.update(float(tk), float(zk), 0.0)
    assert a.model.slow_std_w > 0.0
    data = json.loads(json.dumps(a.to_checkpoint()))
    b = EnergyEstimator.from_checkpoint(params, data)
    assert b.model.slow_std_w == a.model.slow_std_w
    assert b.estimate(float(t[-1])).predict_energy_j(300.0) == pytest.approx(
        a.estimate(float(t[-1])).predict_energy_j(300.0), rel=1e-9)
    old = {k: v for k, v in data.items() if not k.startswith("slow_")}
    assert EnergyEstimator.from_checkpoint(params, old).model.slow_std_w == 0.0
    with pytest.raises(ValueError, match="slow_std_w"):
        EnergyEstimator.from_checkpoint(params, {**data, "slow_std_w": -1.0})

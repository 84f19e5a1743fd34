"""Fourier state-space model: exact discretisation, energy integrals, period change, LS fit."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.integrate import quad
from scipy.linalg import expm

from emplan_mav.core.energy import fourier_fit as ff
from emplan_mav.core.energy import fourier_model as fm

MODELS = [
    fm.FourierParams(order=0, period_s=60.0, bias_psd=0.1, disturbance_tau_s=0.0),
    fm.FourierParams(order=1, period_s=45.0, bias_psd=0.05, harmonic_psd=0.01,
                     disturbance_tau_s=0.0),
    fm.FourierParams(order=3, period_s=123.0, bias_psd=0.05, harmonic_psd=0.002,
                     disturbance_tau_s=3.0, disturbance_std_w=12.0),
]


def _van_loan(a: np.ndarray, qc: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """F and Q by Van Loan's block exponential over a step h = dt/2^k with ‖a‖h ≤ 1, then
    doubled k times (F(2h) = F(h)², Q(2h) = F(h) Q(h) F(h)ᵀ + Q(h), exact). Over the whole
    dt at once the block exponential holds e^(+dt/τ) beside e^(−dt/τ): at dt = 250 s and
    τ = 3 s that is 1e36, and its cancellation gave a reference Q of −1.6e57 on one machine."""
    n = a.shape[0]
    k = max(0, math.ceil(math.log2(max(dt * np.linalg.norm(a, np.inf), 1.0))))
    h = dt / 2**k
    m = np.zeros((2 * n, 2 * n))
    m[:n, :n] = -a
    m[:n, n:] = qc
    m[n:, n:] = a.T
    e = expm(m * h)
    f = e[n:, n:].T
    q = f @ e[:n, n:]
    for _ in range(k):
        q = f @ q @ f.T + q
        f = f @ f
    return f, q


@pytest.mark.parametrize("params", MODELS)
@pytest.mark.parametrize("dt", [1e-3, 0.05, 0.3, 1.7, 13.0, 250.0])
def test_discretisation_matches_expm(params: fm.FourierParams, dt: float) -> None:
    a, _, qc = fm.continuous_matrices(params)
    f_ref, q_ref = _van_loan(a, qc, dt)
    f, q = fm.discretize(dt, params)
    np.testing.assert_allclose(f, expm(a * dt), atol=1e-12)
    np.testing.assert_allclose(q, q_ref, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(f, f_ref, atol=1e-12)


def test_block_is_a_rotation_with_the_right_frequency() -> None:
    params = fm.FourierParams(order=3, period_s=37.0, disturbance_tau_s=0.0)
    a, c, _ = fm.continuous_matrices(params)
    rng = np.random.default_rng(1)
    a0, an, bn = 50.0, rng.normal(size=3), rng.normal(size=3)
    q0 = fm.state_from_coefficients(0.0, a0, an, bn, params)
    w = 2 * math.pi / 37.0
    for t in (0.0, 3.3, 17.0, 80.0):
        y = c @ expm(a * t) @ q0
        ref = a0 + sum(an[n] * math.cos((n + 1) * w * t) + bn[n] * math.sin((n + 1) * w * t)
                       for n in range(3))
        assert y == pytest.approx(ref, abs=1e-9)
        # the state at t is the same series with the phase reference moved to t
        qt = fm.state_from_coefficients(t, a0, an, bn, params)
        np.testing.assert_allclose(expm(a * t) @ q0, qt, atol=1e-9)
    # the draft's block [[0, n/ξ], [−n²/ξ², 0]] would not oscillate at n/ξ for n > 1
    xi = 37.0 / (2 * math.pi)
    draft = np.array([[0.0, 2 / xi], [-4 / xi**2, 0.0]])
    assert abs(np.linalg.eigvals(draft)[0].imag - 2 / xi) > 1e-3


@pytest.mark.parametrize("params", MODELS)
@pytest.mark.parametrize("horizon", [0.5, 7.0, 60.0, 300.0])
def test_energy_gain_and_noise_integrals(params: fm.FourierParams, horizon: float) -> None:
    a, c, qc = fm.continuous_matrices(params)
    rng = np.random.default_rng(2)
    q = rng.normal(size=c.size) * 10
    mean_ref, _ = quad(lambda s: float(c @ expm(a * s) @ q), 0.0, horizon, limit=200)
    assert fm.energy_gain(horizon, params) @ q == pytest.approx(mean_ref, rel=1e-7, abs=1e-7)

    def gamma(v: float) -> np.ndarray:
        return fm.energy_gain(v, params)

    var_ref, _ = quad(lambda v: float(gamma(v) @ qc @ gamma(v)), 0.0, horizon, limit=200)
    assert fm.energy_noise_var(horizon, params) == pytest.approx(var_ref, rel=1e-6, abs=1e-9)


def test_energy_variance_by_monte_carlo() -> None:
    params = MODELS[2]
    f, qd = fm.discretize(0.5, params)
    c = fm.output_matrix(params)
    rng = np.random.default_rng(3)
    n_paths, n_steps = 4000, 120  # 60 s
    chol = np.linalg.cholesky(qd + 1e-12 * np.eye(c.size))
    x = np.zeros((n_paths, c.size))
    e = np.zeros(n_paths)
    y_prev = x @ c
    for _ in range(n_steps):
        x = x @ f.T + rng.standard_normal((n_paths, c.size)) @ chol.T
        y = x @ c
        e += 0.25 * (y_prev + y)  # trapezoid, dt = 0.5
        y_prev = y
    var = fm.energy_noise_var(60.0, params)
    assert np.var(e) == pytest.approx(var, rel=0.12)


def test_change_period_keeps_output_and_phase_continuous() -> None:
    p1 = fm.FourierParams(order=2, period_s=100.0, disturbance_tau_s=0.0)
    q = np.array([60.0, 5.0, -3.0, 1.0, 2.0])
    p = np.eye(5)
    q2, p2, p_new = fm.change_period(10.0, q, p, 80.0, p1)
    assert p_new.period_s == 80.0
    assert fm.power_w(q2, p_new) == pytest.approx(fm.power_w(q, p1))
    np.testing.assert_allclose(fm.harmonic_amplitudes_w(q2, p_new),
                               fm.harmonic_amplitudes_w(q, p1))
    assert p2[0, 0] == p[0, 0]
    assert p2[1, 1] > p[1, 1]
    # after a quarter of the new first-harmonic period the first harmonic is in quadrature
    f, _ = fm.discretize(20.0, p_new)
    q3 = f @ q2
    assert q3[1] == pytest.approx(q2[2], abs=1e-9)
    with pytest.raises(ValueError, match="period_s"):
        fm.change_period(0.0, q, p, -1.0, p1)


def test_least_squares_fit_recovers_coefficients() -> None:
    rng = np.random.default_rng(4)
    t = np.sort(rng.uniform(0.0, 400.0, 1500))  # non-uniform sampling
    period = 90.0
    a0, an, bn = 70.0, np.array([8.0, -3.0, 1.5]), np.array([2.0, 4.0, -1.0])
    y = ff.design_matrix(t, period, 3) @ np.r_[a0, np.c_[an, bn].ravel()]
    y = y + rng.normal(0.0, 2.0, t.size)
    fit = ff.fit_fourier(t, y, period, 3)
    assert fit.a0_w == pytest.approx(a0, abs=0.3)
    np.testing.assert_allclose(fit.a_w, an, atol=0.3)
    np.testing.assert_allclose(fit.b_w, bn, atol=0.3)
    assert math.sqrt(fit.residual_var_w2) == pytest.approx(2.0, rel=0.1)
    assert fit.robust_residual_std_w == pytest.approx(2.0, rel=0.15)
    assert fit.harmonic_explained_frac > 0.8
    with pytest.raises(ValueError, match="samples"):
        ff.fit_fourier(t[:5], y[:5], period, 3)


def test_period_estimate_and_correlation_time() -> None:
    rng = np.random.default_rng(5)
    t = np.arange(0.0, 600.0, 0.3)
    y = 60 + 6 * np.sin(2 * math.pi * t / 75.0) + rng.normal(0, 3, t.size)
    assert ff.estimate_period_s(t, y, 20.0, 300.0) == pytest.approx(75.0, rel=0.03)
    # AR(1) with correlation time 4 s sampled at 0.3 s
    tau = 4.0
    phi = math.exp(-0.3 / tau)
    x = np.zeros(t.size)
    for k in range(1, t.size):
        x[k] = phi * x[k - 1] + rng.normal()
    assert ff.residual_correlation_time_s(t, x) == pytest.approx(tau, rel=0.35)


def test_params_validation() -> None:
    with pytest.raises(ValueError, match="order"):
        fm.FourierParams(order=-1, period_s=10.0)
    with pytest.raises(ValueError, match="period"):
        fm.FourierParams(order=1, period_s=0.0)
    with pytest.raises(ValueError, match="bias_psd"):
        fm.FourierParams(order=1, period_s=10.0, bias_psd=math.nan)


@pytest.mark.parametrize("tau_s", [5.0, 20.0, 60.0])
def test_slow_component_variance_is_the_double_integral_of_its_covariance(tau_s: float) -> None:
    # Var ∫_0^H d = σ² ∫∫ e^{−|u−v|/τ} du dv, by quadrature on a grid
    for horizon in (1.0, 30.0, 300.0):
        u = np.linspace(0.0, horizon, 801)
        cov = np.exp(-np.abs(u[:, None] - u[None, :]) / tau_s)
        num = float(np.trapezoid(np.trapezoid(cov, u, axis=1), u))
        gain = float(fm.slow_energy_var_gain(np.array(horizon), tau_s))
        assert gain == pytest.approx(num, rel=2e-3)
    # and it adds to the prediction's variance only through energy_noise_vars
    base = fm.FourierParams(order=1, period_s=60.0, disturbance_std_w=3.0)
    slow = dataclasses.replace(base, slow_std_w=10.0, slow_tau_s=tau_s)
    h = np.array([60.0, 300.0])
    np.testing.assert_allclose(fm.energy_noise_vars(h, slow) - fm.energy_noise_vars(h, base),
                               100.0 * fm.slow_energy_var_gain(h, tau_s), rtol=1e-12)
    np.testing.assert_array_equal(fm.discretize(1.0, slow)[1], fm.discretize(1.0, base)[1])

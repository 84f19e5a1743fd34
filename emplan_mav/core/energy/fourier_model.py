"""Flight power as a Fourier series written as a linear state-space model.

Continuous time (draft eq. 7–9, corrected)::

    q = [b, α_1, β_1, …, α_r, β_r, (d)]          state, W
    q̇ = A q + w,     w ~ white, spectral density Q_c
    y = C q,         C = [1, 1, 0, …, 1, 0, (1)]

* ``b`` is the slowly varying power level (bias): ``ḃ = w_b`` (random walk, density
  ``bias_psd`` W²/s).
* harmonic n = 1..r with ω_n = n·2π/T: ``[α̇_n, β̇_n] = [[0, ω_n], [−ω_n, 0]] [α_n, β_n]``,
  so that α_n(t) = a_n cos ω_n t + b_n sin ω_n t and β_n is its quadrature. Each oscillator
  state receives white noise of density ``harmonic_psd`` (W²/s); this lets the waveform
  drift slowly.
* optional coloured disturbance ``d`` (first-order Gauss–Markov / Ornstein–Uhlenbeck):
  ``ḋ = −d/τ + w_d`` with stationary standard deviation ``disturbance_std_w`` — the
  short-term correlated part of the measured power (throttle activity, gusts), which is
  neither level nor harmonic. Without it a Kalman filter treats correlated samples as
  independent and becomes over-confident. ``disturbance_tau_s = 0`` removes the state.
* an optional slow, unmodelled component (``slow_std_w``, ``slow_tau_s``): a second
  Gauss–Markov process that is *not* a filter state. It only adds its integral's variance
  to the energy predictions. It stands for what the filter cannot see in its learning
  window but that moves the energy over minutes: the long-wavelength part of turbulence
  (in the SITL's MIL-spec turbulence the power's 30 s means wander by ±30 W for one to
  two minutes). The estimator sets ``slow_std_w`` by matching its own matured
  predictions (``EnergyEstimator``).

The draft's block ``[[0, n/ξ], [−n²/ξ², 0]]`` is not a rotation (its eigenvalues are
±i·n^{3/2}/ξ^{3/2}, not ±i·n/ξ: wrong frequency for n > 1, elliptical orbit) and its ``1``
for the bias in *continuous* time would make
the bias grow as eᵗ; both are misprints. The correct block is ``[[0, ω_n], [−ω_n, 0]]`` with
ω_n = n/ξ = n·2π/T, and the bias block is 0.

Exact discretisation over any Δt (block diagonal):

    F = diag(1, R(ω_1Δt), …, R(ω_rΔt), e^{−Δt/τ}),   R(θ) = [[cos θ, sin θ], [−sin θ, cos θ]]
    Q_d = diag(q_b Δt, q_h Δt I₂, …, q_h Δt I₂, σ_d² (1 − e^{−2Δt/τ}))

(the rotation blocks keep isotropic noise isotropic: ∫ R q I Rᵀ = q Δt I).

Integrated output (energy) over [t, t+H] with the state q = q(t):

    E = Γ(H) q + ∫_0^H Γ(H−u) w(u) du,
    Γ(H) = [H, …, sin(ω_n H)/ω_n, (1 − cos ω_n H)/ω_n, …, τ(1 − e^{−H/τ})]
    Var E = Γ P Γᵀ + V(H),
    V(H) = q_b H³/3 + Σ_n q_h (2H − 2 sin(ω_n H)/ω_n)/ω_n²
           + q_d τ² (H − 2τ(1 − e^{−H/τ}) + τ(1 − e^{−2H/τ})/2),   q_d = 2σ_d²/τ
           + 2σ_s² τ_s (H − τ_s(1 − e^{−H/τ_s}))     (the slow component, stationary).

Both terms are exact for this model (no bound needed). White measurement noise is a sensor
error, not energy, and does not enter E.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

__all__ = [
    "FourierParams",
    "change_period",
    "continuous_matrices",
    "discretize",
    "energy_gain",
    "energy_gains",
    "energy_noise_var",
    "energy_noise_vars",
    "harmonic_amplitudes_w",
    "output_matrix",
    "power_w",
    "predict_energy_j",
    "slow_energy_var_gain",
    "state_dim",
    "state_from_coefficients",
]


@dataclass(frozen=True, slots=True)
class FourierParams:
    """Model settings. ``bias_psd`` and ``harmonic_psd`` in W²/s; ``period_s`` > 0."""

    order: int
    period_s: float
    bias_psd: float = 0.05
    harmonic_psd: float = 0.002
    disturbance_tau_s: float = 3.0
    disturbance_std_w: float = 0.0
    slow_std_w: float = 0.0   # the slow, unmodelled component (prediction variance only)
    slow_tau_s: float = 60.0

    def __post_init__(self) -> None:
        if self.order < 0:
            raise ValueError(f"order must be >= 0, got {self.order}")
        if not (math.isfinite(self.period_s) and self.period_s > 0.0):
            raise ValueError(f"period_s must be finite and > 0, got {self.period_s}")
        for name in ("bias_psd", "harmonic_psd", "disturbance_tau_s", "disturbance_std_w",
                     "slow_std_w", "slow_tau_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"{name} must be finite and >= 0, got {v}")

    @property
    def has_disturbance(self) -> bool:
        return self.disturbance_tau_s > 0.0

    @property
    def omegas_radps(self) -> np.ndarray:
        """ω_n = n·2π/T for n = 1..r."""
        return np.arange(1, self.order + 1, dtype=np.float64) * (2.0 * math.pi / self.period_s)


def state_dim(params: FourierParams) -> int:
    return 1 + 2 * params.order + (1 if params.has_disturbance else 0)


def output_matrix(params: FourierParams) -> np.ndarray:
    """C = [1, 1, 0, …, 1, 0, (1)] as a 1-D array."""
    c = np.zeros(state_dim(params))
    c[0] = 1.0
    c[1 : 1 + 2 * params.order : 2] = 1.0
    if params.has_disturbance:
        c[-1] = 1.0
    return c


def _disturbance_psd(params: FourierParams) -> float:
    return 2.0 * params.disturbance_std_w**2 / params.disturbance_tau_s


def continuous_matrices(params: FourierParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A, C, Q_c) of the continuous model; C is 1-D."""
    n = state_dim(params)
    a = np.zeros((n, n))
    qc = np.zeros((n, n))
    qc[0, 0] = params.bias_psd
    for k, w in enumerate(params.omegas_radps):
        i = 1 + 2 * k
        a[i, i + 1] = w
        a[i + 1, i] = -w
        qc[i, i] = qc[i + 1, i + 1] = params.harmonic_psd
    if params.has_disturbance:
        a[-1, -1] = -1.0 / params.disturbance_tau_s
        qc[-1, -1] = _disturbance_psd(params)
    return a, output_matrix(params), qc


def discretize(dt_s: float, params: FourierParams,
               out_f: np.ndarray | None = None,
               out_q: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Exact (F, Q_d) over ``dt_s`` ≥ 0. ``out_f``/``out_q`` (zeroed n×n) avoid allocation."""
    n = state_dim(params)
    f = np.zeros((n, n)) if out_f is None else out_f
    q = np.zeros((n, n)) if out_q is None else out_q
    f[0, 0] = 1.0
    q[0, 0] = params.bias_psd * dt_s
    qh = params.harmonic_psd * dt_s
    base = 2.0 * math.pi / params.period_s * dt_s
    for k in range(params.order):
        i = 1 + 2 * k
        th = (k + 1) * base
        c, s = math.cos(th), math.sin(th)
        f[i, i] = c
        f[i, i + 1] = s
        f[i + 1, i] = -s
        f[i + 1, i + 1] = c
        q[i, i] = q[i + 1, i + 1] = qh
    if params.has_disturbance:
        e = math.exp(-dt_s / params.disturbance_tau_s)
        f[-1, -1] = e
        q[-1, -1] = params.disturbance_std_w**2 * (1.0 - e * e)
    return f, q


def power_w(q: np.ndarray, params: FourierParams) -> float:
    """Modelled flight power y = C q."""
    return float(output_matrix(params) @ q)


def energy_gains(horizons_s: np.ndarray, params: FourierParams) -> np.ndarray:
    """Γ(H) for each horizon: shape (m, n); row i maps q(t) to ∫_t^{t+H_i} y."""
    h = np.asarray(horizons_s, dtype=np.float64).reshape(-1)
    g = np.zeros((h.size, state_dim(params)))
    g[:, 0] = h
    for k, w in enumerate(params.omegas_radps):
        i = 1 + 2 * k
        g[:, i] = np.sin(w * h) / w
        g[:, i + 1] = (1.0 - np.cos(w * h)) / w
    if params.has_disturbance:
        tau = params.disturbance_tau_s
        g[:, -1] = tau * (-np.expm1(-h / tau))
    return g


def energy_gain(horizon_s: float, params: FourierParams) -> np.ndarray:
    """Γ(H) as a 1-D array."""
    out: np.ndarray = energy_gains(np.array([horizon_s]), params)[0]
    return out


def energy_noise_vars(horizons_s: np.ndarray, params: FourierParams) -> np.ndarray:
    """V(H) = ∫_0^H Γ(v) Q_c Γ(v)ᵀ dv: variance of E from future process noise (J²)."""
    h = np.asarray(horizons_s, dtype=np.float64).reshape(-1)
    v = params.bias_psd * h**3 / 3.0
    for w in params.omegas_radps:
        v = v + params.harmonic_psd * (2.0 * h - 2.0 * np.sin(w * h) / w) / (w * w)
    if params.has_disturbance:
        tau = params.disturbance_tau_s
        qd = _disturbance_psd(params)
        v = v + qd * tau**2 * (h + 2.0 * tau * np.expm1(-h / tau)
                               - 0.5 * tau * np.expm1(-2.0 * h / tau))
    if params.slow_std_w > 0.0 and params.slow_tau_s > 0.0:
        v = v + params.slow_std_w**2 * slow_energy_var_gain(h, params.slow_tau_s)
    out: np.ndarray = np.maximum(v, 0.0)
    return out


def slow_energy_var_gain(horizons_s: np.ndarray, tau_s: float) -> np.ndarray:
    """Var ∫_0^H d / σ² for a stationary Gauss–Markov d of correlation time τ:
    2τ(H − τ(1 − e^{−H/τ})) (≈ H² for H ≪ τ, ≈ 2τH for H ≫ τ).

    The slow component is independent of the filter's state here. The filter's level in
    fact follows part of it (the level detector fires on it), and a prediction carries
    that part over the whole horizon. A persistence forecast's error, (H − τa)² + 2τ(H −
    τa) − τ²a² with a = 1 − e^{−H/τ}, bounds that, but on the SITL's turbulence it gave
    300 s σ 1.7–2.2 times the rms errors, where this form gives 1.0–1.2 times
    (docs/algorithm.md §1, "The slow component").
    """
    h = np.asarray(horizons_s, dtype=np.float64)
    out: np.ndarray = 2.0 * tau_s * (h + tau_s * np.expm1(-h / tau_s))
    return out


def energy_noise_var(horizon_s: float, params: FourierParams) -> float:
    return float(energy_noise_vars(np.array([horizon_s]), params)[0])


def predict_energy_j(t_s: float, q: np.ndarray, p: np.ndarray, horizon_s: float,
                     params: FourierParams) -> tuple[float, float]:
    """(mean, std) of the flight energy over [t_s, t_s + horizon_s] given q(t_s) ~ N(q, P).

    ``t_s`` only documents the start: the model is time invariant in q.
    """
    del t_s
    if horizon_s < 0.0:
        raise ValueError(f"horizon_s must be >= 0, got {horizon_s}")
    g = energy_gain(horizon_s, params)
    mean = float(g @ q)
    var = float(g @ p @ g) + energy_noise_var(horizon_s, params)
    return mean, math.sqrt(max(var, 0.0))


def state_from_coefficients(t_s: float, a0: float, a: np.ndarray, b: np.ndarray,
                            params: FourierParams) -> np.ndarray:
    """State q(t_s) of y(t) = a0 + Σ a_n cos ω_n t + b_n sin ω_n t (t on the same clock).

    α_n(t) = a_n cos ω_n t + b_n sin ω_n t, β_n(t) = −a_n sin ω_n t + b_n cos ω_n t;
    the disturbance state (if any) starts at 0.
    """
    q = np.zeros(state_dim(params))
    q[0] = a0
    for k, w in enumerate(params.omegas_radps):
        c, s = math.cos(w * t_s), math.sin(w * t_s)
        q[1 + 2 * k] = a[k] * c + b[k] * s
        q[2 + 2 * k] = -a[k] * s + b[k] * c
    return q


def harmonic_amplitudes_w(q: np.ndarray, params: FourierParams) -> np.ndarray:
    """|harmonic n| = sqrt(α_n² + β_n²), n = 1..r."""
    h = q[1 : 1 + 2 * params.order].reshape(-1, 2)
    out: np.ndarray = np.sqrt((h * h).sum(axis=1))
    return out


def change_period(t_s: float, q: np.ndarray, p: np.ndarray, new_period_s: float,
                  params: FourierParams, *, inflate: bool = True
                  ) -> tuple[np.ndarray, np.ndarray, FourierParams]:
    """Carry (q, P) over to a new period at ``t_s``.

    The state holds each harmonic's present value and quadrature, i.e. its phase on the
    lap. Keeping (α_n, β_n) unchanged keeps y continuous and the lap phase continuous;
    only the rate at which the phase advances changes (a stretched lap). Because the
    waveform itself may change with the new pattern, each harmonic block's covariance is
    inflated by |ΔT|/T·(α_n² + β_n²) (``inflate``); the bias and disturbance are untouched.
    """
    del t_s
    new = replace(params, period_s=float(new_period_s))  # validates
    q2 = q.copy()
    p2 = p.copy()
    if inflate and params.order > 0:
        rel = abs(new.period_s - params.period_s) / params.period_s
        amp2 = harmonic_amplitudes_w(q, params) ** 2
        for k in range(params.order):
            i = 1 + 2 * k
            p2[i, i] += rel * amp2[k]
            p2[i + 1, i + 1] += rel * amp2[k]
    return q2, p2, new

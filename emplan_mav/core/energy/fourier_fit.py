"""Least-squares Fourier fit of a power trace: learns q0 and noise from the first periods.

Model: y(t) = a0 + Σ_{n=1}^{r} a_n cos(ω_n t) + b_n sin(ω_n t), ω_n = n·2π/T, fitted by
ordinary least squares on samples at arbitrary (non-uniform) times. The residual scale is
reported twice: the plain RMS and a robust one (1.4826·MAD) that a take-off transient
or a few spikes cannot inflate. The residual correlation time is the lag where the
residual autocorrelation first drops below 1/e (used for the coloured-disturbance state).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["FourierFit", "design_matrix", "estimate_period_s", "fit_fourier",
           "residual_correlation_time_s"]


@dataclass(frozen=True, slots=True)
class FourierFit:
    """Coefficients on the clock of the fitted ``t`` (phase reference t = 0)."""

    period_s: float
    a0_w: float
    a_w: np.ndarray            # (r,) cosine coefficients
    b_w: np.ndarray            # (r,) sine coefficients
    residual_var_w2: float     # unbiased residual variance
    robust_residual_std_w: float
    coef_cov: np.ndarray       # (2r+1, 2r+1) covariance of [a0, a1, b1, …]
    explained_frac: float      # 1 − var(residual)/var(y): the harmonics' and level's share
    harmonic_explained_frac: float  # share of var(y) explained by the harmonics alone
    n_samples: int

    def evaluate_w(self, t_s: np.ndarray) -> np.ndarray:
        out: np.ndarray = design_matrix(np.asarray(t_s, dtype=np.float64), self.period_s,
                                        self.a_w.size) @ self.coefficients
        return out

    @property
    def coefficients(self) -> np.ndarray:
        """[a0, a1, b1, …, ar, br]."""
        c = np.empty(1 + 2 * self.a_w.size)
        c[0] = self.a0_w
        c[1::2] = self.a_w
        c[2::2] = self.b_w
        return c


def design_matrix(t_s: np.ndarray, period_s: float, order: int) -> np.ndarray:
    """Columns [1, cos ω_1 t, sin ω_1 t, …]."""
    t = np.asarray(t_s, dtype=np.float64).reshape(-1)
    m = np.empty((t.size, 1 + 2 * order))
    m[:, 0] = 1.0
    w0 = 2.0 * math.pi / period_s
    for n in range(1, order + 1):
        m[:, 2 * n - 1] = np.cos(n * w0 * t)
        m[:, 2 * n] = np.sin(n * w0 * t)
    return m


def fit_fourier(t_s: np.ndarray, y_w: np.ndarray, period_s: float, order: int) -> FourierFit:
    """OLS fit; needs more samples than the 2r+1 coefficients, all finite."""
    t = np.asarray(t_s, dtype=np.float64).reshape(-1)
    y = np.asarray(y_w, dtype=np.float64).reshape(-1)
    if t.size != y.size:
        raise ValueError("t_s and y_w must have the same length")
    ok = np.isfinite(t) & np.isfinite(y)
    t, y = t[ok], y[ok]
    k = 1 + 2 * order
    if t.size <= k:
        raise ValueError(f"need more than {k} finite samples for order {order}, got {t.size}")
    m = design_matrix(t, period_s, order)
    coef, *_ = np.linalg.lstsq(m, y, rcond=None)
    res = y - m @ coef
    dof = t.size - k
    rv = float(res @ res) / dof
    mtm_inv = np.linalg.pinv(m.T @ m)
    var_y = float(np.var(y))
    var_r = float(np.var(res))
    level_only = float(np.var(y - y.mean()))
    explained = 0.0 if var_y <= 0 else 1.0 - var_r / var_y
    harm = 0.0 if level_only <= 0 else max(0.0, 1.0 - var_r / level_only)
    mad = float(np.median(np.abs(res - np.median(res))))
    return FourierFit(period_s=float(period_s), a0_w=float(coef[0]),
                      a_w=coef[1::2].copy(), b_w=coef[2::2].copy(),
                      residual_var_w2=rv, robust_residual_std_w=1.4826 * mad,
                      coef_cov=rv * mtm_inv, explained_frac=explained,
                      harmonic_explained_frac=harm, n_samples=int(t.size))


def residual_correlation_time_s(t_s: np.ndarray, r_w: np.ndarray, max_lag_s: float = 60.0
                                ) -> float:
    """Lag at which the autocorrelation of r (resampled on its median step) drops below 1/e."""
    t = np.asarray(t_s, dtype=np.float64)
    r = np.asarray(r_w, dtype=np.float64)
    if t.size < 8:
        return 0.0
    dt = float(np.median(np.diff(t)))
    if not dt > 0:
        return 0.0
    grid = np.arange(t[0], t[-1], dt)
    x = np.interp(grid, t, r)
    x = x - x.mean()
    n = x.size
    den = float(x @ x)
    if den <= 0:
        return 0.0
    spec = np.fft.rfft(x, 2 * n)
    ac = np.fft.irfft(spec * np.conj(spec))[: min(n, int(max_lag_s / dt) + 2)] / den
    below = np.nonzero(ac < math.exp(-1.0))[0]
    if below.size == 0:
        return max_lag_s
    j = int(below[0])
    # linear interpolation between lags j−1 and j
    a0, a1 = ac[j - 1], ac[j]
    frac = (a0 - math.exp(-1.0)) / (a0 - a1) if a0 != a1 else 0.0
    return float((j - 1 + frac) * dt)


def estimate_period_s(t_s: np.ndarray, y_w: np.ndarray, min_period_s: float,
                      max_period_s: float, n_candidates: int = 400) -> float:
    """Period of the strongest single harmonic in [min, max] (least-squares periodogram).

    Useful when the flown pattern's period is unknown (e.g. replaying a log without the
    mission). On a trace whose power barely repeats the answer is weak: check the fit's
    ``harmonic_explained_frac`` before trusting it.
    """
    t = np.asarray(t_s, dtype=np.float64)
    y = np.asarray(y_w, dtype=np.float64)
    y = y - y.mean()
    periods = np.geomspace(min_period_s, max_period_s, n_candidates)
    best, best_p = -1.0, float(periods[0])
    for p in periods:
        w = 2.0 * math.pi / p
        c, s = np.cos(w * t), np.sin(w * t)
        m = np.column_stack([c, s])
        coef, *_ = np.linalg.lstsq(m, y, rcond=None)
        power = float(np.sum((m @ coef) ** 2))
        if power > best:
            best, best_p = power, float(p)
    return best_p

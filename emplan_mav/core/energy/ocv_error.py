"""The generic OCV table's error as a function of the state of charge (issue 29 item 6).

A pack's own open-circuit curve differs from the generic table by an amount that depends on
the state of charge, not on the time: at the same s the error is the same, flight after
flight. It is modelled as a linear spline over ``KNOTS`` (hat functions φ_j(s)),

    e(s) = Σ_j c_j·φ_j(s)   (pack volts),

with the coefficients c_j states of the battery filter (docs/algorithm.md §1, "Battery").
Readings at nearly the same s then see nearly the same c_j: they are correlated through the
coefficients, and cannot count as independent evidence about the capacity, as they did when
the table's error was a Gauss–Markov process in time.

* **Prior**: c ~ N(μ, Σ), μ = 0 (the generic table) and
  Σ_jk = (N·σ_cell)²·exp(−|s_j − s_k|/ℓ), N cells, σ_cell = ``std_v_per_cell``, ℓ =
  ``length_soc``. No data set of real packs' rested OCV against a generic table was at hand
  (``shared/reference-data`` holds one loaded flight), so σ_cell comes from the SITL's pack
  model: its table (``sim/battery.py``) lies 0 to +0.08 V a cell off the generic one, RMS
  0.04 V over the table's points, which is also the size quoted for real LiPo packs
  (docs/algorithm.md); σ_cell = 0.06 V puts its largest deviation at 1.3σ. ℓ = 0.25 (one
  knot spacing) correlates neighbouring knots by e⁻¹. A pack logbook replaces (μ, Σ) by
  what the pack's earlier flights learnt, with the coefficients' covariance with g.
* **Walk**: each coefficient walks slowly, q = ``walk_v_per_sqrt_s``²·Δt (temperature,
  ageing within a flight): 0.01 V over 10 minutes on a 4S pack, small beside the prior.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["KNOTS", "OcvErrorModel", "basis", "basis_slope"]

#: the spline's knots in state of charge
KNOTS: tuple[float, ...] = (0.0, 0.25, 0.5, 0.75, 1.0)
N_KNOTS = len(KNOTS)


@dataclass(frozen=True, slots=True)
class OcvErrorModel:
    """The prior and walk of the table-error coefficients (see the module docstring).

    ``prior_mean_v`` / ``prior_cov_v2`` (row-major, ``N_KNOTS``²), both or neither: a pack's
    own prior (the logbook's), in pack volts; None: the generic prior. ``prior_cov_g_v``
    (``N_KNOTS``, optional with them): the coefficients' covariance with the capacity factor
    g, which one flight's voltage makes strong (the curve's error and the capacity are read
    together); a logbook that kept the two marginals only would count the same evidence
    again on the next flight."""

    std_v_per_cell: float = 0.06
    length_soc: float = 0.25
    walk_v_per_sqrt_s: float = 2e-4
    prior_mean_v: tuple[float, ...] | None = None
    prior_cov_v2: tuple[float, ...] | None = None
    prior_cov_g_v: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        if not (self.std_v_per_cell > 0 and self.length_soc > 0
                and self.walk_v_per_sqrt_s >= 0):
            raise ValueError("OCV error: std and length > 0, walk >= 0")
        if (self.prior_mean_v is None) != (self.prior_cov_v2 is None):
            raise ValueError("OCV error: prior mean and covariance go together")
        if self.prior_mean_v is not None and self.prior_cov_v2 is not None:
            mu = np.asarray(self.prior_mean_v, dtype=np.float64)
            cov = np.asarray(self.prior_cov_v2, dtype=np.float64)
            if mu.shape != (N_KNOTS,) or cov.shape != (N_KNOTS * N_KNOTS,) or not (
                    np.all(np.isfinite(mu)) and np.all(np.isfinite(cov))):
                raise ValueError(f"OCV error prior: {N_KNOTS} means and {N_KNOTS}² "
                                 "covariances, finite")
            m = cov.reshape(N_KNOTS, N_KNOTS)
            if not np.allclose(m, m.T, atol=1e-12) or np.min(np.linalg.eigvalsh(m)) < -1e-12:
                raise ValueError("OCV error prior covariance must be symmetric PSD")
        if self.prior_cov_g_v is not None and (
                self.prior_mean_v is None or len(self.prior_cov_g_v) != N_KNOTS
                or not all(math.isfinite(v) for v in self.prior_cov_g_v)):
            raise ValueError(f"OCV error prior: {N_KNOTS} finite covariances with g, "
                             "with the mean and covariance")

    def generic_cov_v2(self, cell_count: int) -> np.ndarray:
        """Σ of the generic prior, pack volts²."""
        k = np.asarray(KNOTS)
        sig = cell_count * self.std_v_per_cell
        return np.asarray(sig * sig * np.exp(-np.abs(k[:, None] - k[None, :]) / self.length_soc))

    def prior(self, cell_count: int) -> tuple[np.ndarray, np.ndarray]:
        """(μ, Σ) the filter starts from."""
        if self.prior_mean_v is None or self.prior_cov_v2 is None:
            return np.zeros(N_KNOTS), self.generic_cov_v2(cell_count)
        return (np.asarray(self.prior_mean_v, dtype=np.float64),
                np.asarray(self.prior_cov_v2, dtype=np.float64).reshape(N_KNOTS, N_KNOTS))

    def walk_var_v2(self, dt_s: float) -> float:
        return self.walk_v_per_sqrt_s**2 * max(dt_s, 0.0)


def basis(soc: float) -> np.ndarray:
    """φ_j(s): the hat functions at ``soc`` (clamped to [0, 1]); they sum to 1."""
    s = min(max(soc, KNOTS[0]), KNOTS[-1])
    out = np.zeros(N_KNOTS)
    k = min(int(np.searchsorted(KNOTS, s, side="right")) - 1, N_KNOTS - 2)
    w = (s - KNOTS[k]) / (KNOTS[k + 1] - KNOTS[k])
    out[k], out[k + 1] = 1.0 - w, w
    return out


def basis_slope(soc: float) -> np.ndarray:
    """dφ_j/ds at ``soc`` (0 outside [0, 1], where the error is held flat like the table)."""
    out = np.zeros(N_KNOTS)
    if not 0.0 <= soc <= 1.0 or math.isnan(soc):
        return out
    k = min(int(np.searchsorted(KNOTS, soc, side="right")) - 1, N_KNOTS - 2)
    d = 1.0 / (KNOTS[k + 1] - KNOTS[k])
    out[k], out[k + 1] = -d, d
    return out

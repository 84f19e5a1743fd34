"""What :class:`~emplan_mav.core.energy.estimator.EnergyEstimator` hands out: an
immutable snapshot of the flight power at a time, its uncertainty and the model, with the
flight-energy predictions made from it; and the estimator's sample counters."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from emplan_mav.core.energy import fourier_model as fm


@dataclass(frozen=True, slots=True)
class EstimatorCounters:
    accepted: int = 0
    readmitted: int = 0
    rejected_nan: int = 0
    rejected_range: int = 0
    rejected_gate: int = 0
    rejected_out_of_order: int = 0
    level_changes: int = 0
    gaps: int = 0
    clock_resets: int = 0

    @property
    def rejected(self) -> int:
        return (self.rejected_nan + self.rejected_range + self.rejected_gate
                + self.rejected_out_of_order)



@dataclass(frozen=True, slots=True, eq=False)
class EnergyEstimate:
    """Immutable snapshot at ``t_s``: flight power, its uncertainty and the model."""

    t_s: float
    flight_power_w: float
    flight_power_std_w: float
    period_s: float
    q: np.ndarray
    P: np.ndarray
    counters: EstimatorCounters
    model: fm.FourierParams
    learned: bool = False
    initialised: bool = True

    def predict_energy_j(self, horizon_s: float) -> tuple[float, float]:
        """(mean, std) of flight energy over [t_s, t_s + horizon_s], J."""
        return fm.predict_energy_j(self.t_s, self.q, self.P, horizon_s, self.model)

    def predict_steps(self, step_s: float, n_steps: int) -> tuple[np.ndarray, np.ndarray]:
        """Per-step flight energy over n steps of ``step_s``, and the std of the cumulative sum.

        ``energy[k]`` = E over [t + k·step, t + (k+1)·step]; ``cumulative_std[k]`` = std of
        E over [t, t + (k+1)·step] (state uncertainty and future process noise).
        """
        if not step_s > 0 or n_steps < 0:
            raise ValueError("step_s must be > 0 and n_steps >= 0")
        h = step_s * np.arange(1, n_steps + 1, dtype=np.float64)
        cum, std = self.predict_cumulative(h)
        return np.diff(np.concatenate(([0.0], cum))), std

    def predict_cumulative(self, horizons_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean and std of the flight energy over [t_s, t_s + h] for each h (increasing)."""
        h = np.asarray(horizons_s, dtype=np.float64)
        if h.ndim != 1 or np.any(h < 0):
            raise ValueError("horizons_s must be a 1-D array of non-negative horizons")
        g = fm.energy_gains(h, self.model)
        cum = g @ self.q
        var = np.einsum("ij,jk,ik->i", g, self.P, g) + fm.energy_noise_vars(h, self.model)
        return cum, np.sqrt(np.maximum(var, 0.0))

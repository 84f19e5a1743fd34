"""Constants and small maths the core shares across its parts (mission figures, guidance,
the planner, the SITL's inner loops): one definition each."""

from __future__ import annotations

from scipy.stats import norm

#: standard gravity (m/s²)
G_MPS2 = 9.80665


def z_for_confidence(alpha: float) -> float:
    """``z_alpha = Phi^-1(alpha)`` for a one-sided confidence level ``alpha`` in (0, 1)."""
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"confidence level must be in (0, 1), got {alpha}")
    return float(norm.ppf(alpha))

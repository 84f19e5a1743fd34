"""The flight power as a function of airspeed, learnt in flight with its uncertainty (pure).

Model (linear in its parameters θ = (c₃, c₋₁, c₀), in watts, with V_ref the cruise)::

    P(V) = c₃·(V/V_ref)³ + c₋₁·(V_ref/V) + c₀

A parabolic drag polar C_D = C_D0 + K·C_L² (the SITL's emx8 table is one: C_D(α) is close
to a parabola about its minimum, and C_L is linear in α below the stall) gives the
aerodynamic power D·V = ½ρS·C_D0·V³ + 2K·W²/(ρS·V): a parasite term in V³ and an induced
term in 1/V. The electrical flight power is that over the propulsive efficiency, plus the
avionics: c₀ takes the avionics and the part of the efficiency's change that is locally
constant. With c₃ ≥ 0 and c₋₁ ≥ 0 the curve is convex in V > 0; the planner's convex form
is :meth:`CurveEstimate.convex_cover`.

Learning: a Kalman filter on θ (a random walk of ``walk_w_per_sqrt_s`` per coefficient:
the curve drifts slowly, with the pack's voltage and the aircraft's mass), updated with one
scalar measurement per **segment**: a stretch of steady flight at one commanded airspeed
(after the change's ramp and ``settle_s``; samples in a climb or with the airspeed off its
target are left out). Because the model is linear, the segment's mean power is exactly
θ·(mean of the features over the same samples): the measurement is (mean φ, mean P). The
segment is trimmed to a whole number of the flown pattern's laps when it holds at least one
(the lap-periodic part of the flight power, the wind's effect along the path, then averages
out), and its variance is that of the mean of its ``block_s`` block means (the turbulence and
throttle activity within the segment: the block means' spread over their number), floored
at ``floor_std_w``², plus the variance of the segment's mean of the flight power's slow
component (the energy estimator's covariance-matched ``slow_std_w`` and ``slow_tau_s``: in
the SITL's turbulence the power at one airspeed moves by ±15 % between 30 s windows, the
vertical gusts TECS climbs through, and one visit's mean carries that). With more segments
than coefficients, the handed-out covariance is scaled by χ²/(n − 3) of the segments
against the curve when that exceeds 1 (:meth:`PowerCurveLearner.consistency`). Wind enters only
through the airspeed (the features use airspeed, not ground speed) and through the lap
averaging.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

__all__ = ["CurveEstimate", "CurveParams", "PowerCurveLearner", "features"]

_N = 3


def features(airspeed_mps: float | np.ndarray, v_ref_mps: float) -> np.ndarray:
    """φ(V) = ((V/V_ref)³, V_ref/V, 1); shape (..., 3)."""
    r = np.asarray(airspeed_mps, dtype=np.float64) / v_ref_mps
    return np.stack([r ** 3, 1.0 / r, np.ones_like(r)], axis=-1)


@dataclass(frozen=True, slots=True)
class CurveParams:
    """The learner's settings. The prior is on θ (W), independent per coefficient."""

    v_ref_mps: float
    prior_mean_w: tuple[float, float, float]
    prior_std_w: tuple[float, float, float]
    walk_w_per_sqrt_s: float = 0.02
    floor_std_w: float = 0.5
    block_s: float = 10.0
    min_segment_s: float = 30.0
    max_climb_mps: float = 0.5
    max_airspeed_error_mps: float = 1.0

    @classmethod
    def for_cruise(cls, v_ref_mps: float, power_ref_w: float) -> CurveParams:
        """The prior: P(V_ref) = ``power_ref_w`` split 0.65 parasite, 0.20 induced, 0.15
        constant (the emx8's aerodynamic power at 16 m/s is 77 % parasite, 23 % induced:
        the issue's table; the avionics and the efficiency's offset about 15 %), each
        coefficient with a standard deviation of half ``power_ref_w``: weak, the data
        decides wherever two speeds or more were flown."""
        p = power_ref_w if math.isfinite(power_ref_w) and power_ref_w > 0 else 100.0
        return cls(v_ref_mps=v_ref_mps, prior_mean_w=(0.65 * p, 0.20 * p, 0.15 * p),
                   prior_std_w=(0.5 * p, 0.5 * p, 0.5 * p))


@dataclass(frozen=True, slots=True, eq=False)
class CurveEstimate:
    """The curve at ``t_s``: θ's mean and covariance (W, W²) and how many segments fed it."""

    t_s: float
    v_ref_mps: float
    theta_w: np.ndarray
    cov_w2: np.ndarray
    segments: int
    #: (mean airspeed, mean power, its std) of every segment used, in order
    segment_points: tuple[tuple[float, float, float], ...] = ()

    def predict(self, airspeed_mps: float) -> tuple[float, float]:
        """(mean, std) of the flight power at ``airspeed_mps``, W."""
        h = features(airspeed_mps, self.v_ref_mps)
        var = float(h @ self.cov_w2 @ h)
        return float(h @ self.theta_w), math.sqrt(max(var, 0.0))

    def predict_many(self, airspeeds_mps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        h = features(np.asarray(airspeeds_mps, dtype=np.float64), self.v_ref_mps)
        var = np.einsum("ij,jk,ik->i", h, self.cov_w2, h)
        return h @ self.theta_w, np.sqrt(np.maximum(var, 0.0))

    def summary(self) -> dict[str, Any]:
        """The estimate as plain values (the status's ``airspeed_curve``, the run log's)."""
        c, cov = self.coefficients()
        return {"v_ref_mps": self.v_ref_mps, "theta_w": [float(x) for x in self.theta_w],
                "cov_w2": [[float(x) for x in r] for r in self.cov_w2],
                "c3_w_per_mps3": float(c[0]), "c_1_w_mps": float(c[1]), "c0_w": float(c[2]),
                "coefficients_std": [math.sqrt(max(float(cov[i, i]), 0.0)) for i in range(3)],
                "segments": self.segments,
                "segment_points": [list(pt) for pt in self.segment_points]}

    def coefficients(self) -> tuple[np.ndarray, np.ndarray]:
        """θ in physical units, (c₃ in W/(m/s)³, c₋₁ in W·m/s, c₀ in W), and its covariance:
        P(V) = c₃V³ + c₋₁/V + c₀."""
        s = np.array([self.v_ref_mps ** -3, self.v_ref_mps, 1.0])
        return self.theta_w * s, self.cov_w2 * np.outer(s, s)

    def convex_cover(self, grid_mps: np.ndarray, z: float) -> tuple[np.ndarray, np.ndarray]:
        """A convex, conservative piecewise-linear cover of mean + z·σ on ``grid_mps``
        (increasing, ≥ 2 points): the values at the grid points of the maximum of the
        lines through consecutive points (mean_i + z·σ_i). That maximum is convex and at
        least every chord, so the piecewise-linear interpolation of the returned values is
        convex, at least mean + z·σ at every grid point, and, between points, at least the
        chord. The planner's epigraph: e ≥ a_k·V + b_k for each segment k
        (:func:`cover_segments`)."""
        v = np.asarray(grid_mps, dtype=np.float64)
        if v.ndim != 1 or v.size < 2 or np.any(np.diff(v) <= 0):
            raise ValueError("grid_mps must be 1-D, increasing, with at least 2 points")
        m, s = self.predict_many(v)
        u = m + z * s
        a = np.diff(u) / np.diff(v)
        b = u[:-1] - a * v[:-1]
        cover = np.max(a[None, :] * v[:, None] + b[None, :], axis=1)
        return v, np.maximum(cover, u)


def cover_segments(grid_mps: np.ndarray, values_w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Slopes and intercepts (a_k, b_k) of the piecewise-linear function through
    (``grid_mps``, ``values_w``): one line per interval."""
    a = np.diff(values_w) / np.diff(grid_mps)
    return a, values_w[:-1] - a * grid_mps[:-1]


@dataclass(slots=True)
class _Segment:
    target_mps: float
    t_s: list[float]
    v_mps: list[float]
    p_w: list[float]


class PowerCurveLearner:
    """The Kalman filter on θ and the segment in progress (see the module docstring)."""

    def __init__(self, params: CurveParams) -> None:
        self.params = params
        self.theta = np.asarray(params.prior_mean_w, dtype=np.float64)
        self.cov = np.diag(np.asarray(params.prior_std_w, dtype=np.float64) ** 2)
        self._t_s: float | None = None
        self._segment: _Segment | None = None
        self.segments = 0
        self.points: list[tuple[float, float, float]] = []
        self.rejected_samples = 0

    def reset_prior(self, power_ref_w: float) -> None:
        """The prior again, for P(V_ref) = ``power_ref_w`` (``CurveParams.for_cruise``'s
        split and spread), before any segment (the measured cruise power replaces the
        mission's guess)."""
        if self.segments:
            raise ValueError("the prior can only be reset before any segment is fitted")
        p = CurveParams.for_cruise(self.params.v_ref_mps, power_ref_w)
        self.params = replace(self.params, prior_mean_w=p.prior_mean_w,
                              prior_std_w=p.prior_std_w)
        self.theta = np.asarray(p.prior_mean_w, dtype=np.float64)
        self.cov = np.diag(np.asarray(p.prior_std_w, dtype=np.float64) ** 2)

    def sample(self, t_s: float, airspeed_mps: float | None, flight_power_w: float | None,
               target_mps: float, *, climb_mps: float = 0.0) -> bool:
        """A steady-flight sample at the commanded ``target_mps`` (the caller passes only
        samples after the change's settling time). Left out (False): no airspeed or power,
        a climb, or the airspeed off its target. A new target closes the segment first."""
        p = self.params
        seg = self._segment
        if seg is not None and seg.target_mps != target_mps:
            self.close(t_s, None)
            seg = None
        if (airspeed_mps is None or flight_power_w is None or not math.isfinite(airspeed_mps)
                or not math.isfinite(flight_power_w) or airspeed_mps <= 1.0
                or abs(climb_mps) > p.max_climb_mps
                or abs(airspeed_mps - target_mps) > p.max_airspeed_error_mps):
            self.rejected_samples += 1
            return False
        if seg is None:
            seg = self._segment = _Segment(target_mps, [], [], [])
        seg.t_s.append(t_s)
        seg.v_mps.append(airspeed_mps)
        seg.p_w.append(flight_power_w)
        return True

    def segment_mean_w(self) -> float | None:
        """The mean power of the segment in progress (None: none, or no sample)."""
        s = self._segment
        return None if s is None or not s.p_w else float(np.mean(s.p_w))

    def segment_age_s(self) -> float:
        s = self._segment
        return 0.0 if s is None or not s.t_s else s.t_s[-1] - s.t_s[0]

    def close(self, t_s: float, period_s: float | None, *, slow_std_w: float = 0.0,
              slow_tau_s: float = 60.0) -> bool:
        """End the segment in progress; fit it if it is long enough (True when it was).
        ``period_s``: the flown pattern's lap, to trim the segment to whole laps;
        ``slow_std_w``, ``slow_tau_s``: the flight power's slow component (the energy
        estimator's, covariance-matched: vertical turbulence held by TECS at minutes'
        scale), whose mean over the segment adds to the segment's variance (the
        manoeuvre passes the one matched before its first speed change)."""
        seg, self._segment = self._segment, None
        if seg is None or len(seg.t_s) < 2:
            return False
        p = self.params
        t = np.asarray(seg.t_s)
        if t[-1] - t[0] < p.min_segment_s:
            return False
        keep = np.ones(t.size, dtype=bool)
        if period_s is not None and math.isfinite(period_s) and period_s > 0:
            laps = math.floor((t[-1] - t[0]) / period_s)
            if laps >= 1:
                keep = t > t[-1] - laps * period_s
        t = t[keep]
        v = np.asarray(seg.v_mps)[keep]
        pw = np.asarray(seg.p_w)[keep]
        blocks = np.floor((t - t[0]) / p.block_s).astype(int)
        ids = np.unique(blocks)
        phi = features(v, p.v_ref_mps)
        # the mean over the samples; its variance from the block means
        z, h = float(pw.mean()), phi.mean(axis=0)
        bp = np.array([pw[blocks == i].mean() for i in ids])
        var = float(bp.var(ddof=1)) / bp.size if bp.size >= 3 else math.inf
        r = max(var if math.isfinite(var) else float(pw.var()), p.floor_std_w ** 2)
        span = float(t[-1] - t[0])
        if slow_std_w > 0 and slow_tau_s > 0 and span > 0:
            # Var of the mean over the span of a Gauss–Markov process (fourier_model's
            # slow_energy_var_gain / span²)
            gain = 2.0 * slow_tau_s * (span + slow_tau_s * math.expm1(-span / slow_tau_s))
            r += slow_std_w ** 2 * gain / span ** 2
        self._predict_to(float(t[-1]))
        ph = self.cov @ h
        s = float(h @ ph) + r
        k = ph / s
        self.theta = self.theta + k * (z - float(h @ self.theta))
        ikh = np.eye(_N) - np.outer(k, h)
        self.cov = ikh @ self.cov @ ikh.T + r * np.outer(k, k)  # Joseph form
        self.cov = 0.5 * (self.cov + self.cov.T)
        self.segments += 1
        self.points.append((float(v.mean()), z, math.sqrt(r)))
        return True

    def _predict_to(self, t_s: float) -> None:
        if self._t_s is not None and t_s > self._t_s:
            self.cov = self.cov + np.eye(_N) * (self.params.walk_w_per_sqrt_s ** 2
                                                * (t_s - self._t_s))
        self._t_s = t_s if self._t_s is None else max(self._t_s, t_s)

    def consistency(self) -> float:
        """χ²/(n − 3) of the fitted segments against the curve (their own σ), with n the
        segments; 1 with fewer than four (no degree of freedom to judge by)."""
        n = len(self.points)
        if n <= _N:
            return 1.0
        v = np.array([pt[0] for pt in self.points])
        z = np.array([pt[1] for pt in self.points])
        sd = np.array([pt[2] for pt in self.points])
        r = (z - features(v, self.params.v_ref_mps) @ self.theta) / sd
        return float(r @ r) / (n - _N)

    def estimate(self, t_s: float) -> CurveEstimate:
        """The curve now (the random walk since the last segment included). When the
        segments disagree with the curve by more than their σ say (:meth:`consistency`
        above 1: in turbulence, one visit's mean moves with the slow gusts more than its
        own spread shows), the covariance is scaled by that ratio (the Birge ratio²)."""
        cov = self.cov * max(1.0, self.consistency())
        if self._t_s is not None and t_s > self._t_s:
            cov = cov + np.eye(_N) * self.params.walk_w_per_sqrt_s ** 2 * (t_s - self._t_s)
        return CurveEstimate(t_s, self.params.v_ref_mps, self.theta.copy(), cov.copy(),
                             self.segments, tuple(self.points))

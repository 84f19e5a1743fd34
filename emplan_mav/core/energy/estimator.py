"""Kalman filter on measured battery power: the flight power's state and its prediction.

Measurement (compute power as a KNOWN feedthrough, not a state)::

    z_k = V·I = C q(t_k) + g(QoS_k) + v_k,    v_k ~ N(0, measurement_var_w2)

so the filter sees the flight power z − g and its state holds only flight power (see
:mod:`emplan_mav.core.energy.fourier_model` for q, the exact discretisation and the
energy integrals). filterpy is the adapter for the time update
(``filterpy.kalman.predict``); the scalar measurement update is the Joseph form
(equivalent to ``filterpy.kalman.update``, checked in the tests) written out for a scalar
measurement because filterpy's general form costs > 50 µs per call on the target CPU.

Robustness, in the order applied to each sample:

1. non-finite / None power or compute power → ``REJECTED_NAN``; outside
   [``min_power_w``, ``max_power_w``] → ``REJECTED_RANGE``; time not increasing →
   ``REJECTED_OUT_OF_ORDER``. None of these touches the filter. Time going back by more
   than ``clock_reset_s`` is an autopilot reboot: the clock is re-based and the unknown
   interval is treated as a gap of ``reset_gap_s`` (``clock_resets``).
2. time update over Δt. Over a gap longer than ``max_gap_s`` the level's random-walk
   density is multiplied by ``gap_psd_factor`` for the excess time: we do not know what
   happened meanwhile (climb, stage change), so we must not trust the stale level.
3. innovation gate: ν²/S > ``gate_chi2`` → ``REJECTED_GATE`` (a spike). After
   consecutive gate rejections spanning ``readmit_after_s`` (and at least
   ``readmit_min_samples``) the sample is admitted anyway with the level variance inflated
   by ν² (``READMITTED``): a real step (end of take-off, new stage) is not locked out for
   longer than that, while bursts shorter than a couple of disturbance correlation times
   (throttle activity, a gust) stay spikes.
4. level-change detector: an exponential mean m of accepted innovations (time constant
   ``level_window_s``) is tested against its variance under the model (white innovations
   of variance S: v ← (1−α)²v + α²S);
   m²/var(m) > ``level_chi2`` adds m² to the level variance, so a moderate sustained
   change is tracked in seconds while the quiet-time filter averages over minutes.

Learning (``q0 = None``): the samples of the first ``learn_window_s`` of steady flight are
buffered while the filter runs from the prior. The window restarts (at most twice per
round) after a re-admitted step or a level change, and a re-admitted step after learning
has finished (a new regime, e.g. take-off after minutes on the ground) starts a new round.
At the end of the window a least-squares Fourier fit of the buffer gives the residual
noise: the coloured disturbance's standard deviation (robust residual scale) and its
correlation time. The filter is then re-run over the buffer from the prior with the learned
settings; that run is the Bayesian, recursive form of the same least-squares fit, so the
state is learned from the window once and its covariance is
consistent with the learned noise.

The slow component (covariance matching): the window is too short to see the
long-wavelength part of turbulence, which the 120 s Fourier fit absorbs and the 1/e
correlation time (the fast, throttle-loop part, τ ≈ 0.5 s) misses; in 8 m/s of wind the
60 s and 300 s predictions' errors were twice their σ (NEES ≈ 3, docs/algorithm.md §1).
Outside a learning window (the noise learned, or given), and over the re-filtered window
from a quarter in, every ``slow_match_every_s`` the filter records its own prediction of
the next ``slow_match_horizon_s`` (mean, and variance without the slow part) and the
flight energy measured so far (trapezoid over accepted samples). When a prediction
matures, e² − var is averaged (running mean over the last ``slow_match_count``). Its
positive part, over the slow component's variance gain at that horizon, is the model's
``slow_std_w``² (``fourier_model``: a Gauss–Markov process of ``slow_tau_s``, prediction
variance only). A gap or a re-admitted step discards the predictions in flight. A level
change does not: in turbulence the level detector fires every 20–40 s on the slow
component itself, and keeping only the predictions no level change crossed kept the small
errors (the matched σ fell to 0 with the 60 s NEES at 2.5).
"""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass, field, replace
from enum import StrEnum

import numpy as np
from filterpy.kalman import predict as _kf_predict
from scipy.linalg.blas import dger as _dger

from emplan_mav.core.energy import fourier_fit as ff
from emplan_mav.core.energy import fourier_model as fm
from emplan_mav.core.energy.estimate import EnergyEstimate, EstimatorCounters

__all__ = ["EnergyEstimate", "EnergyEstimator", "EstimatorCounters", "EstimatorParams",
           "UpdateOutcome"]

_log = logging.getLogger(__name__)

_CACHE_MAX = 512
_SYMMETRISE_EVERY = 64
_LEARN_RESTARTS = 2
#: a step after this fraction of the learning window ends it early (learned from)
_LEARN_EARLY_FRACTION = 0.5
_MIN_DIST_STD_W = 0.5
_TAU_BOUNDS_S = (0.05, 30.0)
#: the re-filtered learning window is matched for the slow component from this fraction on
_SLOW_SETTLE_FRACTION = 0.25


class UpdateOutcome(StrEnum):
    ACCEPTED = "accepted"
    READMITTED = "readmitted"
    REJECTED_NAN = "rejected_nan"
    REJECTED_RANGE = "rejected_range"
    REJECTED_GATE = "rejected_gate"
    REJECTED_OUT_OF_ORDER = "rejected_out_of_order"

    @property
    def accepted(self) -> bool:
        return self in (UpdateOutcome.ACCEPTED, UpdateOutcome.READMITTED)


@dataclass(frozen=True, slots=True)
class EstimatorParams:
    """Estimator settings (defaults for a ~50–200 W electric fixed wing; see docs).

    Units: W, W² (variances), W²/s (white-noise densities), s.
    """

    order: int = 3
    period_s: float = 120.0
    q0: tuple[float, ...] | None = None          # None: learn from the first window
    p0_diag: tuple[float, ...] | None = None     # None: level 100 W, harmonics below
    harmonic_prior_std_w: float = 5.0            # prior std of each α_n, β_n
    bias_psd_w2ps: float = 0.05                  # level random walk: ≈3.9 W std per 300 s
    harmonic_psd_w2ps: float = 0.002             # waveform drift: ≈0.8 W per 300 s
    disturbance_tau_s: float = 3.0               # coloured residual correlation time
    disturbance_std_w: float = 10.0              # its stationary std (learned if q0 None)
    measurement_var_w2: float = 1.0              # sensor white noise (V·I quantisation)
    gate_chi2: float = 15.13                     # χ²(1) at p = 1e-4
    readmit_after_s: float = 6.0                 # gate rejects lasting this long → re-admit
    readmit_min_samples: int = 3                 # … and at least this many in a row
    level_window_s: float = 30.0                 # level-change detector time constant
    level_chi2: float = 10.83                    # χ²(1) at p = 1e-3
    max_gap_s: float = 5.0
    gap_psd_factor: float = 20.0
    clock_reset_s: float = 10.0                  # time going back further = clock restart
    reset_gap_s: float = 30.0                    # gap assumed across a clock restart
    learn_window_s: float = 120.0
    learn_noise: bool = True
    slow_tau_s: float = 60.0                     # slow component: correlation time (0: off)
    slow_match_horizon_s: float = 60.0           # … matched on predictions this long
    slow_match_every_s: float = 5.0              # … made this often
    slow_match_count: int = 60                   # … averaged over the last this many
    slow_match_min: int = 4                      # … used once this many have matured
    min_power_w: float = -20.0                   # small negative: current-sensor offset
    max_power_w: float = 20_000.0

    def __post_init__(self) -> None:
        self.fourier()  # validates order/period/densities
        n = fm.state_dim(self.fourier())
        if self.q0 is not None and len(self.q0) != n:
            raise ValueError(f"q0 must have {n} entries, got {len(self.q0)}")
        if self.p0_diag is not None and (len(self.p0_diag) != n
                                         or any(not v > 0 for v in self.p0_diag)):
            raise ValueError(f"p0_diag must have {n} positive entries")
        for name in ("measurement_var_w2", "gate_chi2", "level_chi2", "max_gap_s",
                     "level_window_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0")
        if self.readmit_min_samples < 1 or not self.readmit_after_s >= 0:
            raise ValueError("readmit_min_samples must be >= 1 and readmit_after_s >= 0")
        if self.gap_psd_factor < 1:
            raise ValueError("gap_psd_factor must be >= 1")
        if not (self.slow_match_horizon_s > 0 and self.slow_match_every_s > 0
                and self.slow_match_count >= 1 and self.slow_match_min >= 1):
            raise ValueError("slow_match_* settings must be positive")

    def fourier(self) -> fm.FourierParams:
        return fm.FourierParams(order=self.order, period_s=self.period_s,
                                bias_psd=self.bias_psd_w2ps,
                                harmonic_psd=self.harmonic_psd_w2ps,
                                disturbance_tau_s=self.disturbance_tau_s,
                                disturbance_std_w=self.disturbance_std_w,
                                slow_tau_s=self.slow_tau_s)

    def initial_covariance(self) -> np.ndarray:
        fp = self.fourier()
        if self.p0_diag is not None:
            return np.diag(np.array(self.p0_diag, dtype=np.float64))
        d = np.full(fm.state_dim(fp), self.harmonic_prior_std_w**2)
        d[0] = 100.0**2
        if fp.has_disturbance:
            d[-1] = max(self.disturbance_std_w, _MIN_DIST_STD_W) ** 2
        return np.diag(d)


_COUNTER_NAMES = tuple(EstimatorCounters.__dataclass_fields__)


def _joseph_update(x: np.ndarray, p: np.ndarray, ph: np.ndarray, h: np.ndarray, nu: float,
                   *, s: float, r: float) -> tuple[np.ndarray, np.ndarray]:
    """Scalar Kalman update (Joseph form).

    ``ph`` = P h and ``s`` = hᵀ P h + r are passed in (already computed for the gate).
    k = P h / s, x⁺ = x + k ν and P⁺ = (I − k hᵀ) P (I − k hᵀ)ᵀ + r k kᵀ, which for the
    optimal gain (s = hᵀPh + r) expands exactly to P − u uᵀ with u = P h / √s. That form
    is cheap and symmetric to the last bit; if rounding ever makes a diagonal entry
    non-positive the full Joseph product is used instead (it is PD by construction).
    """
    x2 = x + ph * (nu / s)
    u = ph * (1.0 / math.sqrt(s))
    p2 = _dger(-1.0, u, u, a=p)  # P − u uᵀ (BLAS rank-1 update on a copy)
    if p2.diagonal().min() <= 0.0:
        k = ph / s
        ikh = np.eye(x.size) - np.outer(k, h)
        p2 = ikh @ p @ ikh.T + r * np.outer(k, k)
        p2 = 0.5 * (p2 + p2.T)
    return x2, p2


@dataclass(slots=True)
class _SlowMatch:
    """The slow component's covariance matching (module docstring): predictions in
    flight, the measured flight energy, and the running mean of e² − var."""

    pending: deque[tuple[float, float, float, float]] = field(default_factory=deque)
    energy_j: float = 0.0                  # measured since the matcher started
    last: tuple[float, float, float] | None = None  # (t, z, energy_j) of the last sample
    next_t_s: float = -math.inf
    excess_j2: float = 0.0                 # running mean of e² − var (J²)
    n: int = 0                             # matured predictions averaged

    def discard(self) -> None:
        """A gap or a step: the predictions in flight no longer compare like with like."""
        self.pending.clear()
        self.last = None


@dataclass(slots=True)
class _Learn:
    t: list[float] = field(default_factory=list)
    z: list[float] = field(default_factory=list)
    t_start: float = math.nan
    done: bool = False
    restarts_left: int = _LEARN_RESTARTS


class EnergyEstimator:
    """Stateful filter; feed samples in vehicle-time order, read immutable estimates."""

    def __init__(self, params: EstimatorParams) -> None:
        self.params = params
        self._model = params.fourier()
        self._h = fm.output_matrix(self._model)
        self._n = self._h.size
        self._q = np.zeros(self._n)
        self._p = params.initial_covariance()
        self._t: float | None = None
        self._counts = dict.fromkeys(_COUNTER_NAMES, 0)
        self._m = 0.0                # level-detector mean innovation
        self._m_var = 0.0            # its variance under the model
        self._consecutive = 0        # consecutive gate rejections
        self._dt = 0.0               # Δt of the sample being measured
        self._n_since_sym = 0
        self._replaying = False      # re-filtering the learn window
        self._reject_since = 0.0     # time of the first of the consecutive rejections
        self._cache: dict[float, tuple[np.ndarray, np.ndarray]] = {}
        self._learn = _Learn(done=params.q0 is not None)
        #: a window cut short by a step after enough steady flight: learned from at the end
        #: of the update that found the step (and whether a new round starts after it)
        self._early: tuple[_Learn, bool] | None = None
        self._learned = False
        self._slow = _SlowMatch()
        self._slow_key: fm.FourierParams | None = None  # the model _slow_cached is for
        self._slow_cached: tuple[np.ndarray, float, float] = (np.zeros(self._n), 0.0, 1.0)
        if params.q0 is not None:
            self._q = np.array(params.q0, dtype=np.float64)

    # ----------------------------------------------------------------- model pieces
    @property
    def model(self) -> fm.FourierParams:
        return self._model

    def _discrete(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        hit = self._cache.get(dt)
        if hit is not None:
            return hit
        f, q = fm.discretize(dt, self._model)
        if len(self._cache) >= _CACHE_MAX:
            self._cache.clear()
        self._cache[dt] = (f, q)
        return f, q

    def _time_update(self, dt: float) -> None:
        if dt <= 0.0:
            return
        f, q = self._discrete(dt)
        if dt > self.params.max_gap_s:
            self._counts["gaps"] += 1
            q = q.copy()
            q[0, 0] += (self.params.gap_psd_factor - 1.0) * self._model.bias_psd * (
                dt - self.params.max_gap_s)
        self._q, p = _kf_predict(self._q, self._p, f, q)
        # F P Fᵀ + Q is symmetric only up to rounding; re-symmetrise periodically (cheap)
        # and in every snapshot/checkpoint, so the asymmetry never exceeds a few ulps.
        self._n_since_sym += 1
        if self._n_since_sym >= _SYMMETRISE_EVERY:
            p = 0.5 * (p + p.T)
            self._n_since_sym = 0
        self._p = p

    def _rebuild(self, model: fm.FourierParams) -> None:
        self._model = model
        self._h = fm.output_matrix(model)
        self._cache.clear()

    # ----------------------------------------------------------------- public API
    def update(self, t_s: float, measured_power_w: float | None,
               compute_power_w: float | None = 0.0) -> UpdateOutcome:
        """Feed one battery-power sample (V·I) taken at vehicle time ``t_s``."""
        pr = self.params
        if (measured_power_w is None or compute_power_w is None or t_s is None
                or not math.isfinite(measured_power_w) or not math.isfinite(compute_power_w)
                or not math.isfinite(t_s)):
            self._counts["rejected_nan"] += 1
            return UpdateOutcome.REJECTED_NAN
        if not pr.min_power_w <= measured_power_w <= pr.max_power_w:
            self._counts["rejected_range"] += 1
            return UpdateOutcome.REJECTED_RANGE
        if self._t is not None and t_s <= self._t:
            if self._t - t_s <= pr.clock_reset_s:
                self._counts["rejected_out_of_order"] += 1
                return UpdateOutcome.REJECTED_OUT_OF_ORDER
            # the vehicle clock restarted (autopilot reboot): re-base it, and treat the
            # unknown time between as a gap of reset_gap_s
            self._counts["clock_resets"] += 1
            self._t = float(t_s) - pr.reset_gap_s
            self._learn = _Learn(done=True) if self._learn.done else _Learn(t_start=self._t)
        z = float(measured_power_w) - float(compute_power_w)
        if self._t is None:
            self._t = float(t_s)
            self._dt = 0.0
            if pr.q0 is None:
                self._q[0] = z
            self._learn.t_start = float(t_s)
        else:
            self._dt = t_s - self._t
            self._time_update(self._dt)
            self._t = float(t_s)
        outcome = self._measure(z)
        if self._learn.done and not self._early:
            self._match_slow(float(t_s), z, outcome)
        if self._early is not None:
            (window, new_round), self._early = self._early, None
            window.t.append(float(t_s))
            window.z.append(z)
            self._learn = window
            self._finish_learning()
            if new_round:
                self._learn = _Learn(t_start=float(t_s))
        elif not self._learn.done:
            self._learn.t.append(float(t_s))
            self._learn.z.append(z)
            if t_s - self._learn.t_start >= pr.learn_window_s:
                self._finish_learning()
        return outcome

    def _measure(self, z: float) -> UpdateOutcome:
        pr = self.params
        h, p = self._h, self._p
        ph = p.dot(h)
        r = pr.measurement_var_w2
        s = h.dot(ph) + r
        nu = z - h.dot(self._q)
        outcome = UpdateOutcome.ACCEPTED
        inflate = 0.0
        if nu * nu > pr.gate_chi2 * s:
            t_now = self._t if self._t is not None else 0.0
            if self._consecutive == 0:
                self._reject_since = t_now
            self._consecutive += 1
            if (self._consecutive < pr.readmit_min_samples
                    or t_now - self._reject_since < pr.readmit_after_s):
                self._counts["rejected_gate"] += 1
                return UpdateOutcome.REJECTED_GATE
            # Persistent for readmit_after_s: not a spike. Admit it, with the level as
            # uncertain as the jump (a step such as the end of take-off).
            inflate = nu * nu
            self._m = 0.0
            self._m_var = 0.0
            self._consecutive = 0
            self._counts["readmitted"] += 1
            self._restart_learning(regime_change=True)
            outcome = UpdateOutcome.READMITTED
        else:
            self._consecutive = 0
            self._counts["accepted"] += 1
            dt = self._dt
            alpha = -math.expm1(-dt / pr.level_window_s) if dt > 0 else 1.0
            m = self._m + alpha * (nu - self._m)
            # variance of m if the innovations are white with variance s (model correct)
            b = 1.0 - alpha
            v = b * b * self._m_var + alpha * alpha * s
            if m * m > pr.level_chi2 * v:
                inflate = m * m
                m = 0.0
                v = 0.0
                self._counts["level_changes"] += 1
                self._restart_learning()
            self._m = m
            self._m_var = v
        if inflate > 0.0:
            # P ← P + δ e₀e₀ᵀ: since h₀ = 1, P h gains δ e₀ and s gains δ
            p = p.copy()
            p[0, 0] += inflate
            ph[0] += inflate
            s += inflate
        self._q, self._p = _joseph_update(self._q, p, ph, h, nu, s=s, r=r)
        return outcome

    def _match_slow(self, t_s: float, z: float, outcome: UpdateOutcome) -> None:
        """Advance the slow component's matching by one sample (module docstring)."""
        pr, m = self.params, self._slow
        if pr.slow_tau_s <= 0.0:
            return
        if outcome is UpdateOutcome.READMITTED:
            m.discard()
        if not outcome.accepted:
            return
        if m.last is not None and 0.0 < t_s - m.last[0] <= pr.max_gap_s:
            m.energy_j += 0.5 * (z + m.last[1]) * (t_s - m.last[0])
        else:
            m.discard()
        prev = m.last
        m.last = (t_s, z, m.energy_j)
        h = pr.slow_match_horizon_s
        while m.pending and m.pending[0][0] + h <= t_s and prev is not None:
            t0, e0, mean, var = m.pending.popleft()
            t1 = t0 + h
            # the measured energy at t0 + H, between the previous sample and this one
            frac = 0.0 if t_s <= prev[0] else (t1 - prev[0]) / (t_s - prev[0])
            e1 = prev[2] + min(max(frac, 0.0), 1.0) * (m.energy_j - prev[2])
            err = (e1 - e0) - mean
            m.n += 1
            m.excess_j2 += (err * err - var - m.excess_j2) / min(m.n, pr.slow_match_count)
            if m.n >= pr.slow_match_min:
                std = math.sqrt(max(m.excess_j2, 0.0) / self._slow_gain()[2])
                self._model = replace(self._model, slow_std_w=std)
        if t_s >= m.next_t_s:
            m.next_t_s = t_s + pr.slow_match_every_s
            g, noise_var, _ = self._slow_gain()
            var = float(g @ self._p @ g) + noise_var
            m.pending.append((t_s, m.energy_j, float(g @ self._q), var))

    def _slow_gain(self) -> tuple[np.ndarray, float, float]:
        """At the matching horizon: Γ(H), V(H) without the slow part, and the slow part's
        variance gain, for the present model (cached: they change with the period and the
        learnt noise only)."""
        key = replace(self._model, slow_std_w=0.0)
        if self._slow_key != key:
            h = self.params.slow_match_horizon_s
            self._slow_key = key
            self._slow_cached = (fm.energy_gain(h, key), fm.energy_noise_var(h, key),
                                 float(fm.slow_energy_var_gain(np.array(h), key.slow_tau_s)))
        return self._slow_cached

    def set_period(self, t_s: float, period_s: float) -> None:
        """Switch to a new pattern period at ``t_s`` (state carried over, see fourier_model)."""
        if self._t is not None and t_s > self._t:
            self._time_update(t_s - self._t)
            self._t = float(t_s)
        self._q, self._p, model = fm.change_period(t_s, self._q, self._p, period_s,
                                                   self._model)
        self._rebuild(model)
        self.params = replace(self.params, period_s=float(period_s))

    @property
    def learned(self) -> bool:
        """Whether the noise has been learned from a window of flight (as in
        :meth:`estimate`'s ``learned``, without propagating the filter)."""
        return self._learned

    def estimate(self, t_s: float) -> EnergyEstimate:
        """Snapshot propagated (without changing the filter) to ``t_s`` ≥ last sample."""
        q, p = self._q, self._p
        t_ref = t_s
        if self._t is not None:
            dt = t_s - self._t
            if dt > 0:
                f, qd = fm.discretize(dt, self._model)
                if dt > self.params.max_gap_s:
                    qd[0, 0] += (self.params.gap_psd_factor - 1.0) * self._model.bias_psd * (
                        dt - self.params.max_gap_s)
                q, p = _kf_predict(q, p, f, qd)
            else:
                t_ref = self._t if dt < 0 else t_s
        q = np.array(q, dtype=np.float64)
        p = 0.5 * (np.asarray(p, dtype=np.float64) + np.asarray(p, dtype=np.float64).T)
        q.setflags(write=False)
        p.setflags(write=False)
        var = float(self._h @ p @ self._h)
        return EnergyEstimate(t_s=float(t_ref), flight_power_w=float(self._h @ q),
                              flight_power_std_w=math.sqrt(max(var, 0.0)),
                              period_s=self._model.period_s, q=q, P=p,
                              counters=EstimatorCounters(**self._counts), model=self._model,
                              learned=self._learned, initialised=self._t is not None)

    # ----------------------------------------------------------------- learning
    def _restart_learning(self, *, regime_change: bool = False) -> None:
        """A step invalidates the learning window: learn from steady flight after it.

        A re-admitted step (``regime_change``: take-off, landing, a new stage) also
        restarts learning that had finished, when the noise is learned at all: noise
        learned on the ground or in another regime is wrong for the new one.
        """
        if self._t is None or self._replaying:
            return
        if not self._learn.done:
            held = self._learn.t[-1] - self._learn.t_start if self._learn.t else 0.0
            if self.params.learn_noise and held >= _LEARN_EARLY_FRACTION * (
                    self.params.learn_window_s):
                # Enough steady flight before the step: learn from it now. A filter on the
                # default noise gates out what it should follow (70 % of the samples in
                # 8 m/s turbulence), and the steps that makes would restart the window
                # until the survey was cut on its swings (docs/algorithm.md §1).
                self._early = (self._learn, regime_change)
                self._learn = _Learn(done=True)
                return
            # a round restarts at most ``_LEARN_RESTARTS`` times: steps that keep coming are
            # a symptom of noise settings that do not fit, which only learning can fix
            if self._learn.restarts_left > 0:
                self._learn = _Learn(t_start=self._t,
                                     restarts_left=self._learn.restarts_left - 1)
        elif regime_change and self.params.q0 is None and self.params.learn_noise:
            self._learn = _Learn(t_start=self._t)

    def _finish_learning(self) -> None:
        pr = self.params
        t = np.array(self._learn.t)
        z = np.array(self._learn.z)
        self._learn = _Learn(done=True)
        if t.size <= 4 * (1 + 2 * pr.order):
            return
        rel = t - t[0]
        fit = ff.fit_fourier(rel, z, pr.period_s, pr.order)
        model = self._model
        if pr.learn_noise:
            res = z - fit.evaluate_w(rel)
            tau = ff.residual_correlation_time_s(rel, res)
            tau = min(max(tau, _TAU_BOUNDS_S[0]), _TAU_BOUNDS_S[1])
            std = math.sqrt(max(fit.robust_residual_std_w**2 - pr.measurement_var_w2, 0.0))
            std = max(std, _MIN_DIST_STD_W)
            if model.has_disturbance:
                model = replace(model, disturbance_std_w=std, disturbance_tau_s=tau)
            _log.info("energy estimator learned noise",
                      extra={"disturbance_std_w": std, "disturbance_tau_s": tau,
                             "harmonic_explained_frac": fit.harmonic_explained_frac,
                             "n_samples": fit.n_samples})
        # Re-filter the window from the prior with the learned noise. The filter from a
        # prior is the Bayesian (recursive) form of the same least-squares fit, so the
        # state is learned from the window exactly once (starting from the batch fit and
        # then re-filtering would count the window twice).
        q0 = np.zeros(fm.state_dim(model))
        q0[0] = z[0]
        p0 = replace(pr, disturbance_std_w=model.disturbance_std_w).initial_covariance()
        self._rebuild(model)
        self.params = replace(pr, disturbance_std_w=model.disturbance_std_w,
                              disturbance_tau_s=model.disturbance_tau_s)
        counts = dict(self._counts)
        self._q, self._p = q0, p0
        self._m = 0.0
        self._m_var = 0.0
        self._consecutive = 0
        self._replaying = True
        # the slow component is matched on the re-filtered window too, from when the filter
        # has settled, so that the first plan already has it
        self._slow = _SlowMatch()
        settled = t[0] + _SLOW_SETTLE_FRACTION * (t[-1] - t[0])
        for k in range(t.size):
            self._dt = float(t[k] - t[k - 1]) if k > 0 else 0.0
            self._time_update(self._dt)
            outcome = self._measure(float(z[k]))
            if t[k] >= settled:
                self._match_slow(float(t[k]), float(z[k]), outcome)
        self._replaying = False
        self._counts = counts
        self._learned = True

    # ----------------------------------------------------------------- checkpoint
    def to_checkpoint(self) -> dict[str, list[float] | float | None]:
        """Plain-number snapshot (JSON-safe: no NaN, ``t_s`` None before the first sample);
        the learn buffer is not kept."""
        out: dict[str, list[float] | float | None] = {
            "t_s": self._t,
            "period_s": self._model.period_s,
            "order": float(self._model.order),
            "q": [float(v) for v in self._q],
            "P": [float(v) for v in (0.5 * (self._p + self._p.T)).reshape(-1)],
            "disturbance_std_w": self._model.disturbance_std_w,
            "disturbance_tau_s": self._model.disturbance_tau_s,
            "level_mean_w": self._m,
            "level_mean_var_w2": self._m_var,
            "consecutive_rejects": float(self._consecutive),
            "reject_since_s": self._reject_since,
            "learned": 1.0 if self._learned else 0.0,
            "slow_std_w": self._model.slow_std_w,
            "slow_excess_j2": self._slow.excess_j2,
            "slow_n": float(self._slow.n),
        }
        for k, v in self._counts.items():
            out[f"count_{k}"] = float(v)
        return out

    @classmethod
    def from_checkpoint(cls, params: EstimatorParams,
                        data: dict[str, list[float] | float | None]) -> EnergyEstimator:
        def num(key: str) -> float:
            v = data[key]
            if isinstance(v, list) or v is None:
                raise ValueError(f"checkpoint field {key!r} must be a number")
            return float(v)

        def vec(key: str) -> np.ndarray:
            v = data[key]
            if not isinstance(v, list):
                raise ValueError(f"checkpoint field {key!r} must be a list")
            return np.array(v, dtype=np.float64)

        if int(num("order")) != params.order:
            raise ValueError("checkpoint order differs from params.order")
        p2 = replace(params, period_s=num("period_s"), q0=None,
                     disturbance_std_w=num("disturbance_std_w"),
                     disturbance_tau_s=num("disturbance_tau_s"))
        est = cls(p2)
        n = est._n
        q = vec("q")
        p = vec("P")
        if q.size != n or p.size != n * n or not (np.all(np.isfinite(q))
                                                  and np.all(np.isfinite(p))):
            raise ValueError("checkpoint state has the wrong size or is not finite")
        est._q = q
        pm = p.reshape(n, n)
        est._p = 0.5 * (pm + pm.T)
        t = None if data["t_s"] is None else num("t_s")  # NaN: an older checkpoint's None
        est._t = None if t is None or math.isnan(t) else t
        est._m = num("level_mean_w")
        est._m_var = num("level_mean_var_w2")
        est._consecutive = int(num("consecutive_rejects"))
        est._reject_since = num("reject_since_s")
        est._learned = num("learned") > 0.5
        est._learn = _Learn(done=True)
        if "slow_std_w" in data:  # absent in checkpoints written before the slow component
            slow = (num("slow_std_w"), num("slow_excess_j2"), num("slow_n"))
            if not (all(math.isfinite(v) for v in slow) and slow[0] >= 0.0 and slow[2] >= 0):
                raise ValueError("checkpoint fields 'slow_std_w', 'slow_excess_j2' and "
                                 "'slow_n' must be finite, the first and last >= 0")
            est._model = replace(est._model, slow_std_w=slow[0])
            est._slow.excess_j2 = slow[1]
            est._slow.n = int(slow[2])
        for k in _COUNTER_NAMES:
            key = f"count_{k}"
            if key in data:
                est._counts[k] = int(num(key))
        return est

"""Usable battery energy from BATTERY_STATUS: energy counting fused with an OCV model.

Equivalent circuit (Rint): V_term = N·OCV(s) − I·R, with s the state of charge as a
fraction of the pack's true *energy* g·``capacity_j`` (∫ N·OCV dQ over the full range), N
cells and g the capacity factor, learnt in flight from its prior 1 ± ``capacity_std_frac``.

* Counting (``counting.py``): the delivered energy ΔE comes from ``energy_consumed_j``
  when the autopilot reports it, else from ``current_consumed_mah`` × V, else ∫V·I dt
  (trapezoid), a floored counter's steps filled in by ∫V·I; the
  cells lose ΔE·OCV/V_term (delivered energy plus the I²R loss), so s decreases by
  (1 + k) times that over g·``capacity_j``: k is the current sensor's scale error, a
  constant state of prior ±``counting_error_frac`` (not white noise per sample, which
  would grow like √N instead of with the energy drawn).
* Voltage: V = N·OCV(s) + e(s) − I·(R + r) + b + noise: e(s) = φ(s)·c the generic table's
  error as a function of the state of charge, a linear spline whose coefficients c are
  states (``ocv_error.py``: readings at the same s see the same error, so they are not
  independent evidence about the capacity), b an error in time (the dynamics the Rint
  model misses, τ 60 s; a state, so it is not averaged away) and r the error of the declared
  resistance. The filter is an EKF on [s, g, b, r, k, c₀…c₄] (:class:`BatteryEstimator`);
  only (1 + k)/g is observed (nearly collinear: the filter keeps their correlation). The
  first sample initialises s from the voltage (again within ``init_window_s`` if the load
  becomes lighter).
* Usable energy (``deliverable.py``): what the pack delivers at the load's mean power P̄
  (averaged over ``load_mean_tc_s``) until the loaded voltage hits ``cutoff_v`` at s_cut,
  the current rising to P̄/V_cut there (R as learnt, the OCV on the curve as learnt):
  (s − s_cut)·g·capacity·(1 − ℓ) over 1 + k (in the sensor's units, as the planner's
  predicted power is). Not at the present current, which swings with every climb, turn
  and gust (±40 W on a survey). The reserve is the caller's business.
* A drop of ``energy_consumed_j`` (autopilot reboot resets its counter) is detected: the
  counter's offset is re-based and the variance of s is widened by ``reset_soc_std``².
* Spikes are gated. A current sample further than ``max(current_gate_a,
  current_gate_frac·|I|)`` from the last accepted current ``I`` is held out (the last
  accepted current stays in use); a voltage sample whose innovation against the predicted
  terminal voltage exceeds ``gate_chi2`` in χ² terms (its innovation variance) is not
  used. Outliers that persist for ``readmit_after_s`` and
  at least ``readmit_min_samples`` samples are a real change, not a spike: the current is
  adopted, the voltage admitted with the state's variance widened by the innovation².
  ``current_gated`` and ``voltage_gated`` count what was held out.

:class:`FrozenReadingGate` (``frozen_gate.py``, used in front of the estimators by the
engine) turns a stuck monitor, the same voltage and current repeated bit for bit under load,
into a dropout.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from emplan_mav.core.energy.counting import EnergyCounter
from emplan_mav.core.energy.deliverable import discharge_at_power
from emplan_mav.core.energy.frozen_gate import FrozenReadingGate, OutlierRun
from emplan_mav.core.energy.ocv_error import N_KNOTS, OcvErrorModel, basis, basis_slope
from emplan_mav.core.records import BatteryRecord

__all__ = ["LIPO_OCV_SOC", "LIPO_OCV_V_PER_CELL", "BatteryEstimator", "BatteryParams",
           "BatteryState", "FrozenReadingGate"]

#: a typical LiPo open-circuit voltage per cell vs state of charge (3.3–4.2 V)
LIPO_OCV_SOC: tuple[float, ...] = (0.0, 0.05, 0.10, 0.20, 0.30, 0.40, 0.50, 0.60, 0.70,
                                   0.80, 0.90, 1.00)
LIPO_OCV_V_PER_CELL: tuple[float, ...] = (3.30, 3.50, 3.60, 3.68, 3.73, 3.77, 3.80, 3.84,
                                          3.90, 3.97, 4.06, 4.20)


N_BASE = 5  #: [s, g, b, r, k] (BatteryEstimator), then the table error's coefficients c
N_STATES = N_BASE + N_KNOTS


@dataclass(frozen=True, slots=True)
class BatteryParams:
    capacity_j: float
    cell_count: int
    cutoff_v: float                       # pack voltage under load at which we must land
    r_internal_ohm: float = 0.02          # pack resistance
    ocv_soc: tuple[float, ...] = LIPO_OCV_SOC
    ocv_v_per_cell: tuple[float, ...] = LIPO_OCV_V_PER_CELL
    capacity_std_frac: float = 0.05       # capacity known to ±5 %
    capacity_prior_factor: float = 1.0    # … around this factor of capacity_j (a logbook's)
    capacity_min_frac: float | None = None  # no pack below this fraction (None: no floor)
    counting_error_frac: float = 0.03     # current-sensor scale error k, 1 σ (a constant)
    voltage_std_v: float = 0.15           # voltage model error in time (dynamics), 1 σ
    voltage_error_tc_s: float = 60.0      # … and its correlation time
    ocv_error: OcvErrorModel = dataclasses.field(default_factory=OcvErrorModel)  # ocv_error.py
    voltage_noise_v: float = 0.06         # white noise of one voltage sample (set so that
    #                                     # the innovations on the real flight average χ² ≈ 1)
    resistance_std_frac: float = 0.5      # R known to ±50 % (at least ±0.01 Ω)
    resistance_walk_ohm_per_sqrt_s: float = 1e-4  # R drifts (temperature, state of charge)
    load_mean_tc_s: float = 60.0          # the usable energy is at the load averaged this long
    load_sample_max_s: float = 2.5        # … a record weighing at most this interval in it
    init_window_s: float = 60.0           # s is re-initialised from a sample in this window …
    init_current_step_a: float = 2.0      # … whose current is this much below the first's
    reset_soc_std: float = 0.05           # added when the consumed counter jumps back
    max_dt_s: float = 10.0                # longer gaps are not integrated with V·I
    current_gate_a: float = 10.0          # a current jump larger than this …
    current_gate_frac: float = 1.0        # … and than this fraction of the current is a spike
    gate_chi2: float = 15.13              # voltage innovation gate, χ²(1) at p = 1e-4
    readmit_after_s: float = 1.0          # outliers persisting this long are real …
    readmit_min_samples: int = 3          # … if they are at least this many in a row

    def __post_init__(self) -> None:
        if not self.capacity_j > 0 or self.cell_count < 1 or not self.cutoff_v > 0:
            raise ValueError("capacity_j, cell_count and cutoff_v must be positive")
        if not (self.current_gate_a > 0 and self.current_gate_frac >= 0
                and self.gate_chi2 > 0 and self.readmit_after_s >= 0
                and self.readmit_min_samples >= 1):
            raise ValueError("battery gate settings must be positive")
        s = np.asarray(self.ocv_soc)
        v = np.asarray(self.ocv_v_per_cell)
        if s.size != v.size or s.size < 2 or np.any(np.diff(s) <= 0) or np.any(np.diff(v) <= 0):
            raise ValueError("OCV table must be strictly increasing in both SoC and voltage")
        if self.r_internal_ohm < 0:
            raise ValueError("r_internal_ohm must be >= 0")
        if not 0.5 <= self.capacity_prior_factor <= 1.5:
            raise ValueError("capacity_prior_factor must be in [0.5, 1.5]")
        if self.capacity_min_frac is not None and not 0 < self.capacity_min_frac <= 1.5:
            raise ValueError("capacity_min_frac must be in (0, 1.5]")

    @staticmethod
    def energy_of_charge_j(charge_c: float, cell_count: int,
                           ocv_soc: tuple[float, ...] = LIPO_OCV_SOC,
                           ocv_v_per_cell: tuple[float, ...] = LIPO_OCV_V_PER_CELL) -> float:
        """Open-circuit energy of a full pack, Q·N·∫₀¹ OCV(s) ds (the table held flat
        outside its range): what ``capacity_j`` means, since s is a fraction of energy."""
        s = np.concatenate(([0.0], np.asarray(ocv_soc, dtype=np.float64), [1.0]))
        v = np.concatenate(([ocv_v_per_cell[0]], np.asarray(ocv_v_per_cell), [ocv_v_per_cell[-1]]))
        return charge_c * cell_count * float(np.sum(0.5 * (v[1:] + v[:-1]) * np.diff(s)))

    def ocv_v(self, soc: float) -> float:
        """Pack open-circuit voltage at ``soc`` (clamped to the table)."""
        return self.cell_count * float(np.interp(soc, self.ocv_soc, self.ocv_v_per_cell))

    def soc_from_ocv(self, ocv_pack_v: float) -> float:
        return float(np.interp(ocv_pack_v / self.cell_count, self.ocv_v_per_cell, self.ocv_soc))

    def ocv_slope_v(self, soc: float) -> float:
        """d(pack OCV)/ds at ``soc`` (piecewise linear table)."""
        s = np.asarray(self.ocv_soc)
        v = np.asarray(self.ocv_v_per_cell)
        k = int(np.clip(np.searchsorted(s, soc) - 1, 0, s.size - 2))
        return self.cell_count * float((v[k + 1] - v[k]) / (s[k + 1] - s[k]))


@dataclass(frozen=True, slots=True)
class BatteryState:
    t_s: float
    soc: float
    soc_std: float
    ocv_v: float
    loaded_voltage_v: float
    cutoff_soc: float
    usable_energy_j: float
    usable_std_j: float
    consumed_j: float
    consumed_mah: float | None
    resets: int
    voltage_used: bool
    current_gated: int = 0
    voltage_gated: int = 0
    capacity_factor: float = 1.0      # true capacity / nominal, as learnt
    capacity_factor_std: float = 0.0
    resistance_ohm: float = math.nan  # pack resistance, as learnt
    voltage_nis: float = math.nan     # last voltage innovation² / its variance (consistency)
    mean_current_a: float = math.nan  # the load the usable energy is at (load_mean_tc_s)
    #: the usable energy at the capacity floor, the rest of the state given it, and its std
    #: (NaN: no floor, or the learnt capacity below it, which contradicts the rule)
    usable_floor_j: float = math.nan
    usable_floor_std_j: float = math.nan
    resistance_std_ohm: float = math.nan  # … and its std
    #: the OCV table's error as learnt (ocv_error.KNOTS, pack volts) and its covariance
    #: (row-major): what a pack logbook keeps for the pack's next flight
    ocv_error_v: tuple[float, ...] = ()
    ocv_error_cov_v2: tuple[float, ...] = ()
    ocv_error_cov_g_v: tuple[float, ...] = ()  # … and its covariance with g


class BatteryEstimator:
    """Extended Kalman filter on x = [s, g, b, r, k, c] (docs/algorithm.md §1, "Battery").

    s: state of charge (fraction of the *true* energy g·``capacity_j``); g: capacity factor
    (prior ``capacity_prior_factor`` ± ``capacity_std_frac``); b: the voltage model's slow
    error (Gauss–Markov, ``voltage_std_v``, ``voltage_error_tc_s``); r: the resistance's
    error (± ``resistance_std_frac``·R, a slow walk); k: the current sensor's scale error
    (± ``counting_error_frac``); c: the table's error over s (``ocv_error``). Counting moves
    s by −(1 + k)·ΔE/(g·C); the voltage measures N·OCV(s) + φ(s)·c − I·(R + r) + b (white
    noise ``voltage_noise_v``). As b is a state, voltage
    samples do not average it away: g is learnt only as far as the discharge tells it."""

    def __init__(self, params: BatteryParams) -> None:
        self.params = params
        self._reset()

    def _reset(self) -> None:
        """Every state as before the first record."""
        params = self.params
        mu, _ = params.ocv_error.prior(params.cell_count)
        self._x = np.concatenate(([math.nan, params.capacity_prior_factor, 0.0, 0.0, 0.0], mu))
        self._p = np.zeros((N_STATES, N_STATES))
        self._t: float | None = None
        self._counter = EnergyCounter(params.capacity_j,
                                      params.capacity_j / (3.6 * params.ocv_v(0.5)),
                                      params.max_dt_s)
        self._consumed_j = 0.0
        self._current_a = 0.0
        self._mean_current_a: float | None = None  # the load, averaged (load_mean_tc_s)
        self._mean_power_w = 0.0  # … and its power (with the mean current: set together)
        self._resets = 0
        self._current_run = OutlierRun(params.readmit_min_samples, params.readmit_after_s)
        self._voltage_run = OutlierRun(params.readmit_min_samples, params.readmit_after_s)
        self._init: tuple[float, float] | None = None  # (time, current) of the s init
        self._nis = math.nan
        self._restored = False  # from a checkpoint, until its first record is checked
        #: a measurement of the capacity factor (mean, std), fused once per flight: at the
        #: filter's initialisation if it came before, else when it came
        self._capacity_report: tuple[float, float] | None = None
        self._capacity_fused = False

    @property
    def _soc(self) -> float:
        return float(self._x[0])

    def _ocv_v(self, soc: float) -> float:
        """The pack's OCV at ``soc`` as learnt: the table plus its error φ(s)·c."""
        return self.params.ocv_v(soc) + float(basis(soc) @ self._x[N_BASE:])

    def _slope_v(self, soc: float) -> float:
        """d(pack OCV)/ds as learnt (never below 1 mV)."""
        err = float(basis_slope(soc) @ self._x[N_BASE:])
        return max(self.params.ocv_slope_v(soc) + err, 1e-3)

    @property
    def _r_ohm(self) -> float:
        """Resistance as learnt, R + r (never below 0)."""
        return max(self.params.r_internal_ohm + float(self._x[3]), 0.0)

    def _accept_current(self, t_s: float, i: float) -> None:
        p = self.params
        ref = self._current_a
        if (math.isnan(self._soc)  # nothing accepted yet
                or abs(i - ref) <= max(p.current_gate_a, p.current_gate_frac * abs(ref))
                or self._current_run.real(t_s)):
            self._current_run.clear()
            self._current_a = i

    def _load_power_w(self, i_a: float) -> float:
        """The power the pack delivers at current ``i_a`` as the model has it: I·(OCV(s) −
        I·(R + r)) on the curve as learnt (the current gated, the voltage model's: not the
        sample's V·I, which a spike of either would carry)."""
        i = max(i_a, 0.0)
        return i * max(self._ocv_v(min(max(self._soc, 0.0), 1.0)) - i * self._r_ohm, 0.0)

    def _average_load(self, t_s: float, i_now: float) -> None:
        """Ī ← Ī + (1 − e^(−Δt/τ))·(I − Ī), and the same for the load's power P̄, from the
        (last) initialisation's current on. Δt is the record's interval, at most
        ``load_sample_max_s``: after a dropout the first record is one sample of the load,
        not the gap's mean (at a 40 s gap it would weigh 0.49)."""
        if self._mean_current_a is None or self._t is None:
            self._mean_current_a, self._mean_power_w = i_now, self._load_power_w(i_now)
            return
        dt = min(max(t_s - self._t, 0.0), self.params.load_sample_max_s)
        a = 1.0 - math.exp(-dt / self.params.load_mean_tc_s)
        self._mean_current_a += a * (i_now - self._mean_current_a)
        self._mean_power_w += a * (self._load_power_w(i_now) - self._mean_power_w)

    def _init_from_voltage(self, v: float, i_now: float) -> None:
        """First voltage: s by inverting the OCV as the prior has it (table plus e(s)). Its
        error −(b + e(s) − I·r + w)/slope comes from the model error, the table's error, the
        noise and the resistance error at this current (large at a take-off current), so P
        starts with those covariances."""
        p = self.params
        mu, cov = p.ocv_error.prior(p.cell_count)
        self._x = np.concatenate(([math.nan, p.capacity_prior_factor, 0.0, 0.0, 0.0], mu))
        target = v + i_now * p.r_internal_ohm
        soc = p.soc_from_ocv(target)
        for _ in range(3):
            soc = p.soc_from_ocv(target - float(basis(soc) @ mu))
        self._x[0] = soc
        slope = self._slope_v(soc)
        pr = np.zeros((N_STATES, N_STATES))
        pr[1, 1], pr[2, 2] = p.capacity_std_frac**2, p.voltage_std_v**2
        pr[3, 3], pr[4, 4] = self._r_std_ohm() ** 2, p.counting_error_frac**2
        pr[N_BASE:, N_BASE:] = cov
        cross = p.ocv_error.prior_cov_g_v
        if cross is not None:  # a logbook's joint prior of the capacity and the curve
            pr[1, N_BASE:] = pr[N_BASE:, 1] = cross
            if np.min(np.linalg.eigvalsh(pr[1:, 1:])) < 0.0:  # not with this σ_g: drop it
                pr[1, N_BASE:] = pr[N_BASE:, 1] = 0.0
        h = np.concatenate(([0.0, 0.0, 1.0, -i_now, 0.0], basis(soc)))
        ph = pr @ h
        pr[0, :] = pr[:, 0] = -ph / slope  # (P_sg too, through the curve's covariance with g)
        pr[0, 0] = (float(h @ ph) + p.voltage_noise_v**2) / slope**2 + 0.02**2
        self._p = pr
        # g is back at its prior: a report of the pack is fused into it (again, if this is
        # a re-initialisation, which forgets what the earlier fusion did)
        self._capacity_fused = False
        self._fuse_capacity()

    def measure_capacity(self, capacity_factor: float, std_frac: float) -> bool:
        """Take an independent measurement of g, the pack's capacity over the label (a
        smart battery's full-charge capacity, ±``std_frac``): a scalar Kalman update of
        g/(1 + k), the capacity in the units of the gauge's own current sensor
        (docs/algorithm.md §1, "Battery", a smart battery's capacity).

        Once per flight: the gauge repeats the same learnt figure, and fusing it again would
        count one measurement as many. False (nothing done) for a second report, or for a
        value that is not a capacity factor (not finite, outside [0.5, 1.5], std ≤ 0). A
        report before the first voltage waits for the filter's initialisation, and one just
        after a restore for the next record, which tells whether the flight is the same.
        """
        if (self._capacity_report is not None or not math.isfinite(capacity_factor)
                or not 0.5 <= capacity_factor <= 1.5 or not std_frac > 0
                or not math.isfinite(std_frac)):
            return False
        self._capacity_report = (capacity_factor, std_frac)
        if not math.isnan(self._soc) and not self._restored:
            self._fuse_capacity()  # (after a restore: once the next record tells the flight)
        return True

    def _fuse_capacity(self) -> None:
        if self._capacity_report is None or self._capacity_fused:
            return
        # the gauge counts its full charge with its own current sensor, the one whose
        # readings are counted here: it reports the capacity in the sensor's units,
        # g/(1 + k), linearised
        g_meas, std = self._capacity_report
        g, sensor = float(self._x[1]), 1.0 + float(self._x[4])
        h = np.zeros(N_STATES)
        h[1], h[4] = 1.0 / sensor, -g / sensor**2
        self._scalar_update(h, g_meas - g / sensor, float(h @ self._p @ h) + std * std,
                            std * std)
        self._capacity_fused = True

    def _r_std_ohm(self) -> float:
        p = self.params
        return max(p.resistance_std_frac * p.r_internal_ohm, 0.01)

    def _predict(self, d_cells_j: float, dt_s: float) -> None:
        """Counting step: s −= (1 + k)·ΔE/(g·C); b decays towards 0 (Gauss–Markov); r
        and the table error's coefficients walk; g and k are constants."""
        p = self.params
        g = float(self._x[1])
        scale = 1.0 + float(self._x[4])
        dt_s = max(dt_s, 0.0)
        f = np.eye(N_STATES)
        f[0, 1] = scale * d_cells_j / (g * g * p.capacity_j)
        f[0, 4] = -d_cells_j / (g * p.capacity_j)
        phi = math.exp(-dt_s / p.voltage_error_tc_s)
        f[2, 2] = phi
        self._x[0] -= scale * d_cells_j / (g * p.capacity_j)
        self._x[2] *= phi
        q = np.diag([0.0, 0.0, (1.0 - phi * phi) * p.voltage_std_v**2,
                     p.resistance_walk_ohm_per_sqrt_s**2 * dt_s, 0.0,
                     *[p.ocv_error.walk_var_v2(dt_s)] * N_KNOTS])
        self._p = f @ self._p @ f.T + q

    def _voltage_update(self, t_s: float, v: float, i_now: float) -> bool:
        """Fuse the voltage unless it is a spike; True if it was used."""
        p = self.params
        soc = min(max(self._soc, 0.0), 1.0)
        slope = self._slope_v(soc)
        h = np.concatenate(([slope, 0.0, 1.0, -i_now, 0.0], basis(soc)))
        nu_v = v - (self._ocv_v(soc) - i_now * self._r_ohm + float(self._x[2]))
        s_v = float(h @ self._p @ h) + p.voltage_noise_v**2
        self._nis = nu_v * nu_v / s_v
        if nu_v * nu_v > p.gate_chi2 * s_v:
            if not self._voltage_run.real(t_s):
                return False
            # a real change, of the state of charge or of the model (a cold pack, a
            # sensor offset): both may take it, as the samples that follow tell
            self._p[0, 0] += (nu_v / slope) ** 2
            self._p[2, 2] += nu_v * nu_v
            s_v = float(h @ self._p @ h) + p.voltage_noise_v**2
        else:
            self._voltage_run.clear()
        self._scalar_update(h, nu_v, s_v, p.voltage_noise_v**2)
        return True

    def _scalar_update(self, h: np.ndarray, nu: float, s: float, noise_var: float) -> None:
        """One scalar measurement (row ``h``, innovation ``nu`` of variance ``s``, noise
        variance ``noise_var``): x ← x + k·ν kept in bounds (s in [0, 1] by projection, g in
        [0.5, 1.5]), P by the Joseph form, which stays symmetric positive semi-definite over
        thousands of samples."""
        k = self._p @ h / s
        self._x = self._x + k * nu
        self._project_soc()
        self._x[1] = min(max(float(self._x[1]), 0.5), 1.5)
        self._x[4] = min(max(float(self._x[4]), -0.3), 0.3)
        ikh = np.eye(N_STATES) - np.outer(k, h)
        self._p = ikh @ self._p @ ikh.T + np.outer(k, k) * noise_var

    def _project_soc(self) -> None:
        """Keep s in [0, 1]: a pack is never more than full nor less than empty.

        Beyond the table's ends the OCV is flat, so an s outside would no longer move the
        predicted voltage, and the updates would push it further out (a launch transient
        did: s = 1.57, g = 1.21 a minute later, σ_s 0.4). The estimate is projected onto the
        bound along its covariance, x ← x − P[:, 0]·(s − bound)/P_ss, so the states
        correlated with s (the resistance, the model error) move with it; clipping s alone
        had left them where the out-of-range s had put them."""
        s = float(self._x[0])
        bound = min(max(s, 0.0), 1.0)
        if s != bound and self._p[0, 0] > 0.0:
            self._x = self._x - self._p[:, 0] * ((s - bound) / self._p[0, 0])
        self._x[0] = bound

    def _cutoff_soc(self, current_a: float) -> float:
        p = self.params
        target = p.cutoff_v + max(current_a, 0.0) * self._r_ohm
        if target <= self._ocv_v(p.ocv_soc[0]):
            return float(p.ocv_soc[0])
        s = p.soc_from_ocv(target)
        for _ in range(4):  # on the pack's curve as learnt (a contraction: |e'| < OCV')
            s = p.soc_from_ocv(target - float(basis(s) @ self._x[N_BASE:]))
        return s

    def update(self, rec: BatteryRecord) -> BatteryState:
        if self._restored:
            self._restored = False
            if not self._same_flight(rec):
                # a new flight: afresh, but a report of the pack received since the restore
                # is of the pack now flying
                report = self._capacity_report if not self._capacity_fused else None
                self._reset()
                self._capacity_report = report
            else:
                self._fuse_capacity()
        p = self.params
        self._nis = math.nan
        v, i = rec.voltage_v, rec.current_a
        if i is not None and math.isfinite(i):
            self._accept_current(rec.t_s, i)
        i_now = self._current_a
        # ---- energy counting (delivered energy ∫V·I)
        counted = self._counter.count(rec, self._t)
        if counted.restarted:
            self._resets += 1
        if counted.restarted or counted.gap:  # on from where we were, less sure
            self._p[0, 0] += p.reset_soc_std**2
        d_e = counted.delivered_j
        self._consumed_j += d_e
        used_v = False
        fresh = math.isnan(self._soc)
        if (not fresh and v is not None and math.isfinite(v) and self._init is not None
                and rec.t_s - self._init[0] <= p.init_window_s
                and abs(i_now) < abs(self._init[1]) - p.init_current_step_a):
            fresh = True  # a lighter load than the first sample's: less sag to mistake
        if fresh:
            if v is None or not math.isfinite(v):
                return self._state(rec.t_s, i_now, used_v)
            # the window runs from the first initialisation; the current is the latest's
            self._init = (rec.t_s if self._init is None else self._init[0], i_now)
            self._init_from_voltage(v, i_now)
            # nor is a take-off current the mean load
            self._mean_current_a, self._mean_power_w = i_now, self._load_power_w(i_now)
            used_v = True
        else:
            self._average_load(rec.t_s, i_now)
            # ---- predict: delivered energy plus the I²R loss is what leaves the cells
            ocv = self._ocv_v(min(max(self._soc, 0.0), 1.0))
            loss = ocv / max(ocv - max(i_now, 0.0) * self._r_ohm, 0.5 * ocv)
            dt = 0.0 if self._t is None else max(rec.t_s - self._t, 0.0)
            self._predict(d_e * loss, dt)
            # ---- voltage update
            if v is not None and math.isfinite(v):
                used_v = self._voltage_update(rec.t_s, v, i_now)
        self._t = rec.t_s
        return self._state(rec.t_s, i_now, used_v)

    def ocv_error(self) -> tuple[np.ndarray, np.ndarray]:
        """The table error's coefficients as learnt (pack volts, at ``ocv_error.KNOTS``) and
        their covariance: what a pack logbook keeps for the pack's next flight."""
        return self._x[N_BASE:].copy(), self._p[N_BASE:, N_BASE:].copy()

    def state(self) -> BatteryState | None:
        """The estimate as of the last sample (None before the first); what :meth:`update`
        returned then, without the per-sample fields (``voltage_used``, ``voltage_nis``)."""
        if self._t is None or math.isnan(self._soc):
            return None
        return dataclasses.replace(self._state(self._t, self._current_a, False),
                                   voltage_nis=math.nan)

    # -- checkpoint -------------------------------------------------------------------------
    def to_checkpoint(self) -> dict[str, Any]:
        """JSON-safe snapshot of the filter and its counters, so that a restarted daemon
        goes on counting from the autopilot's energy counter instead of re-reading the state
        of charge from a loaded voltage (and forgetting the capacity and resistance learnt)."""
        def num(v: float | None) -> float | None:
            return None if v is None else float(v)

        return {  # no NaN: before the first voltage the state of charge is None
            "x": [None if math.isnan(v) else float(v) for v in self._x],
            "P": [float(v) for v in self._p.reshape(-1)],
            "t_s": num(self._t), **self._counter.to_checkpoint(),
            "consumed_j": self._consumed_j, "mean_power_w": self._mean_power_w,
            "current_a": self._current_a, "mean_current_a": num(self._mean_current_a),
            "resets": self._resets,
            "init": None if self._init is None else [float(v) for v in self._init],
            "current_gated": self._current_run.gated, "voltage_gated": self._voltage_run.gated,
            "capacity_report": (None if self._capacity_report is None
                                else [float(v) for v in self._capacity_report]),
            "capacity_fused": self._capacity_fused,
        }

    @classmethod
    def from_checkpoint(cls, params: BatteryParams, data: dict[str, Any]) -> BatteryEstimator:
        """Inverse of :meth:`to_checkpoint`; ``ValueError`` when ``data`` does not fit."""
        def opt(key: str) -> float | None:
            v = data[key]
            if v is None:
                return None
            f = float(v)
            if not math.isfinite(f):
                raise ValueError(f"battery checkpoint field {key!r} is not finite")
            return f

        est = cls(params)
        x = np.array([math.nan if v is None else v for v in data["x"]], dtype=np.float64)
        p = np.array(data["P"], dtype=np.float64)
        for n in (4, N_BASE):  # before the scale-error state k, the table error's c: add
            if x.shape == (n,) and p.shape == (n * n,):
                x, p = cls._grown(params, x, p.reshape(n, n))
        if (x.shape != (N_STATES,) or p.shape != (N_STATES * N_STATES,)
                or not np.all(np.isfinite(p))):
            raise ValueError("battery checkpoint state has the wrong size or is not finite")
        if not math.isnan(float(x[0])) and not np.all(np.isfinite(x)):
            raise ValueError("battery checkpoint state is not finite")
        est._x = x
        est._p = p.reshape(N_STATES, N_STATES)
        est._t = opt("t_s")
        # sub_j and mean_power_w are absent in older checkpoints: 0, and the mean current's
        est._counter.restore(opt("last_counter_j"), opt("last_power_w"), opt("mah"),
                             float(data.get("sub_j", 0.0)))
        est._consumed_j = float(data["consumed_j"])
        est._current_a = float(data["current_a"])
        est._mean_current_a = opt("mean_current_a")
        mean_w = data.get("mean_power_w")
        est._mean_power_w = (float(mean_w) if mean_w is not None and math.isfinite(float(mean_w))
                             else est._load_power_w(est._mean_current_a or 0.0))
        est._resets = int(data["resets"])
        init = data["init"]
        if init is not None:
            a, b = (float(v) for v in init)
            est._init = (a, b)
        est._current_run.gated = int(data["current_gated"])
        est._voltage_run.gated = int(data["voltage_gated"])
        report = data.get("capacity_report")  # absent in checkpoints before session 9
        if report is not None:
            g_meas, std = (float(v) for v in report)
            if not (math.isfinite(g_meas) and math.isfinite(std)):
                raise ValueError("battery checkpoint capacity report is not finite")
            est._capacity_report = (g_meas, std)
            est._capacity_fused = bool(data.get("capacity_fused", False))
        est._restored = True
        return est

    @staticmethod
    def _grown(params: BatteryParams, x: np.ndarray,
               p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """An older checkpoint's state (4: [s, g, b, r]; 5: with k) with the states added
        since at their priors (none while s is unset)."""
        mu, cov = params.ocv_error.prior(params.cell_count)
        n = x.size
        add = np.array([0.0, *mu]) if n == 4 else mu
        grown = np.zeros((N_STATES, N_STATES))
        grown[:n, :n] = p
        if not math.isnan(float(x[0])):
            grown[N_BASE:, N_BASE:] = cov
            if n == 4:
                grown[4, 4] = params.counting_error_frac**2
        return np.concatenate((x, add)), grown.reshape(-1)

    def _same_flight(self, rec: BatteryRecord) -> bool:
        """Whether the first record after a restore continues the checkpoint's flight: the
        vehicle clock and the energy counter have not gone back (else the autopilot
        rebooted, most likely for a new flight on another pack). The mAh counter is no
        sign of it: a fuel gauge's (full-charge less remaining) goes back when the gauge
        re-learns the pack."""
        if self._t is not None and rec.t_s < self._t:
            return False
        counter = rec.energy_consumed_j
        return not (counter is not None and math.isfinite(counter)
                    and self._counter.counter_back(counter))

    def _state(self, t_s: float, current_a: float, used_v: bool) -> BatteryState:
        p = self.params
        if math.isnan(self._soc):
            return BatteryState(t_s, math.nan, math.inf, math.nan, math.nan, math.nan, 0.0,
                                math.inf, self._consumed_j, self._counter.mah, self._resets, False,
                                self._current_run.gated, self._voltage_run.gated)
        soc = min(max(self._soc, 0.0), 1.0)
        g = float(self._x[1])
        scale = 1.0 + float(self._x[4])
        ocv = self._ocv_v(soc)
        loaded = ocv - max(current_a, 0.0) * self._r_ohm
        # at the mean load, not this sample's gust, as a power (core/energy/deliverable.py)
        mean_w = (self._load_power_w(current_a) if self._mean_current_a is None
                  else self._mean_power_w)
        rest = discharge_at_power(p, ocv_v=ocv, r_ohm=self._r_ohm, power_w=mean_w,
                                  cutoff_soc=self._cutoff_soc)
        s_cut, eff = rest.cutoff_soc, rest.efficiency
        load_a = current_a if self._mean_current_a is None else self._mean_current_a
        span = max(soc - s_cut, 0.0)
        usable = span * g * p.capacity_j * eff / scale
        # usable = (s − s_cut)·g·C·eff/(1 + k), in the sensor's units, linearised; the
        # table's error moves s_cut by −φ(s_cut)·dc/slope
        cut_c = (g * basis(s_cut) / self._slope_v(s_cut) if span > 0 and s_cut > p.ocv_soc[0]
                 else np.zeros(N_KNOTS))
        grad = np.concatenate(([g, span, 0.0, 0.0, -span * g / scale], cut_c)) \
            * p.capacity_j * eff / scale
        std = math.sqrt(max(float(grad @ self._p @ grad), 0.0))
        floor_j, floor_std = self._usable_at_floor(soc, g, s_cut, eff)
        return BatteryState(t_s=t_s, soc=soc, soc_std=math.sqrt(max(self._p[0, 0], 0.0)),
                            ocv_v=ocv, loaded_voltage_v=loaded, cutoff_soc=s_cut,
                            usable_energy_j=usable, usable_std_j=std,
                            consumed_j=self._consumed_j, consumed_mah=self._counter.mah,
                            resets=self._resets, voltage_used=used_v,
                            current_gated=self._current_run.gated,
                            voltage_gated=self._voltage_run.gated, capacity_factor=g,
                            capacity_factor_std=math.sqrt(max(self._p[1, 1], 0.0)),
                            resistance_ohm=self._r_ohm, voltage_nis=self._nis,
                            mean_current_a=load_a, usable_floor_j=floor_j,
                            usable_floor_std_j=floor_std,
                            resistance_std_ohm=math.sqrt(max(self._p[3, 3], 0.0)),
                            ocv_error_v=tuple(float(v) for v in self._x[N_BASE:]),
                            ocv_error_cov_v2=tuple(
                                float(v) for v in self._p[N_BASE:, N_BASE:].reshape(-1)),
                            ocv_error_cov_g_v=tuple(float(v) for v in self._p[1, N_BASE:]))

    def _usable_at_floor(self, soc: float, g: float, s_cut: float,
                         eff: float) -> tuple[float, float]:
        """(usable, std) at g = g_min, the rest of the state conditioned on it.

        With x ~ N(x̂, P), s given g is N(ŝ + P_sg/P_gg·(g_min − ĝ), P_ss − P_sg²/P_gg), and
        the usable energy (s − s_cut)·g_min·C·eff. It grows with g, so if no pack is below
        the floor, the usable energy's quantile is at least this one's (docs/algorithm.md
        §1, "Battery", the capacity floor). The sensor's scale error k is conditioned on
        g = g_min the same way (the voltage observes (1 + k)/g, so the two are correlated),
        and its spread given g is added to the std, as is the table error's at the cut-off.
        """
        p = self.params
        g_min = p.capacity_min_frac
        if g_min is None or g < g_min:
            return math.nan, math.nan
        # x | g = g_min: x̂ + P[:, g]/P_gg·(g_min − ĝ), P − P[:, g]·P[g, :]/P_gg
        col = self._p[:, 1] / self._p[1, 1] if self._p[1, 1] > 0 else np.zeros(N_STATES)
        x_c = self._x + col * (g_min - g)
        p_c = self._p - np.outer(col, self._p[1, :])
        s_floor = min(max(float(x_c[0]), 0.0), 1.0)
        sensor = 1.0 + float(x_c[4])
        scale = g_min * p.capacity_j * eff / sensor
        usable = max(s_floor - s_cut, 0.0) * scale
        # d usable / d s = scale, d usable / d k = −usable/(1 + k), and the table's error
        # at the cut-off as in _state
        grad = np.zeros(N_STATES)
        grad[0], grad[4] = scale, -usable / sensor
        if usable > 0 and s_cut > p.ocv_soc[0]:
            grad[N_BASE:] = scale * basis(s_cut) / self._slope_v(s_cut)
        var = float(grad @ p_c @ grad)
        return usable, math.sqrt(max(var, 0.0))

"""Usable battery energy from BATTERY_STATUS: energy counting fused with an OCV model.

Equivalent circuit (Rint): V_term = N·OCV(s) − I·R, with s the state of charge as a
fraction of the pack's *energy* ``capacity_j`` (∫ N·OCV dQ over the full range) and N cells.

* Counting: the delivered energy ΔE comes from ``energy_consumed_j`` when the autopilot
  reports it, else from ``current_consumed_mah`` × V, else ∫V·I dt (trapezoid); the
  cells lose ΔE·OCV/V_term (delivered energy plus the I²R loss), so s decreases by that
  over ``capacity_j``. Counting error grows as ``counting_error_frac``·ΔE (current-sensor
  scale error).
* Voltage: OCV = (V + I·R)/N inverted through the OCV table gives s_v, with variance
  (σ_V / (N·dOCV/ds))² — large on the flat part of the curve, so the voltage only corrects
  the counting where it is informative (top and bottom of the curve). The two are fused by
  a scalar Kalman filter on s. The first sample initialises s from the voltage.
* Usable energy: the loaded voltage N·OCV(s) − I·R hits ``cutoff_v`` at s_cut; the energy
  the load can still get is (s − s_cut)·capacity·(1 − I·R/(N·OCV)), i.e. minus the I²R
  loss at the present current. The reserve is the caller's business.
* A drop of ``energy_consumed_j`` (autopilot reboot resets its counter) is detected: the
  counter's offset is re-based and the state's variance is widened by ``reset_soc_std``².
* Spikes are gated. A current sample further than ``max(current_gate_a,
  current_gate_frac·|I|)`` from the last accepted current ``I`` is held out (the last
  accepted current stays in use); a voltage sample whose innovation against the predicted
  terminal voltage N·OCV(s) − I·R exceeds ``gate_chi2`` in χ² terms (variance
  σ_V² + (dOCV/ds)²·var(s)) is not used. Outliers that persist for ``readmit_after_s`` and
  at least ``readmit_min_samples`` samples are a real change, not a spike: the current is
  adopted, the voltage admitted with the state's variance widened by the innovation².
  ``current_gated`` and ``voltage_gated`` count what was held out.

:class:`FrozenReadingGate` (used in front of the estimators by the engine) turns a stuck
monitor, the same voltage and current repeated bit for bit under load, into a dropout.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from emplan_mav.core.records import BatteryRecord

__all__ = ["LIPO_OCV_SOC", "LIPO_OCV_V_PER_CELL", "BatteryEstimator", "BatteryParams",
           "BatteryState", "FrozenReadingGate"]

#: a typical LiPo open-circuit voltage per cell vs state of charge (3.3–4.2 V)
LIPO_OCV_SOC: tuple[float, ...] = (0.0, 0.05, 0.10, 0.20, 0.30, 0.40, 0.50, 0.60, 0.70,
                                   0.80, 0.90, 1.00)
LIPO_OCV_V_PER_CELL: tuple[float, ...] = (3.30, 3.50, 3.60, 3.68, 3.73, 3.77, 3.80, 3.84,
                                          3.90, 3.97, 4.06, 4.20)


@dataclass(frozen=True, slots=True)
class BatteryParams:
    capacity_j: float
    cell_count: int
    cutoff_v: float                       # pack voltage under load at which we must land
    r_internal_ohm: float = 0.02          # pack resistance
    ocv_soc: tuple[float, ...] = LIPO_OCV_SOC
    ocv_v_per_cell: tuple[float, ...] = LIPO_OCV_V_PER_CELL
    capacity_std_frac: float = 0.05       # capacity known to ±5 %
    counting_error_frac: float = 0.03     # current-sensor scale error
    voltage_std_v: float = 0.15           # pack voltage error incl. unmodelled dynamics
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


class _Persistence:
    """Consecutive outliers of one signal: when they last long enough they are real."""

    def __init__(self, params: BatteryParams) -> None:
        self._p = params
        self._count = 0
        self._since = 0.0
        self.gated = 0

    def clear(self) -> None:
        self._count = 0

    def real(self, t_s: float) -> bool:
        """Record an outlier at ``t_s``; True when the run of outliers is a real change."""
        if self._count == 0:
            self._since = t_s
        self._count += 1
        if (self._count >= self._p.readmit_min_samples
                and t_s - self._since >= self._p.readmit_after_s):
            self._count = 0
            return True
        self.gated += 1
        return False


class BatteryEstimator:
    def __init__(self, params: BatteryParams) -> None:
        self.params = params
        self._soc = math.nan
        self._var = 0.0
        self._t: float | None = None
        self._last_counter_j: float | None = None
        self._consumed_j = 0.0
        self._last_power_w: float | None = None
        self._current_a = 0.0
        self._resets = 0
        self._mah: float | None = None
        self._current_run = _Persistence(params)
        self._voltage_run = _Persistence(params)

    def _accept_current(self, t_s: float, i: float) -> None:
        p = self.params
        ref = self._current_a
        if (math.isnan(self._soc)  # nothing accepted yet
                or abs(i - ref) <= max(p.current_gate_a, p.current_gate_frac * abs(ref))
                or self._current_run.real(t_s)):
            self._current_run.clear()
            self._current_a = i

    def _voltage_update(self, t_s: float, v: float, i_now: float) -> bool:
        """Fuse the voltage into s unless it is a spike; True if it was used."""
        p = self.params
        slope = max(p.ocv_slope_v(self._soc), 1e-3)
        soc = min(max(self._soc, 0.0), 1.0)
        nu_v = v - (p.ocv_v(soc) - i_now * p.r_internal_ohm)
        s_v = p.voltage_std_v**2 + slope**2 * self._var
        if nu_v * nu_v > p.gate_chi2 * s_v:
            if not self._voltage_run.real(t_s):
                return False
            self._var += (nu_v / slope) ** 2  # a real change: let the voltage pull
        else:
            self._voltage_run.clear()
        soc_v = p.soc_from_ocv(v + i_now * p.r_internal_ohm)
        r = (p.voltage_std_v / slope) ** 2
        k = self._var / (self._var + r)
        self._soc += k * (soc_v - self._soc)
        self._var *= 1.0 - k
        return True

    def _cutoff_soc(self, current_a: float) -> float:
        p = self.params
        target = p.cutoff_v + max(current_a, 0.0) * p.r_internal_ohm
        lo_v = p.ocv_v(p.ocv_soc[0])
        if target <= lo_v:
            return float(p.ocv_soc[0])
        return p.soc_from_ocv(target)

    def _count(self, rec: BatteryRecord) -> float:
        """Energy delivered since the last record: energy counter > mAh counter > ∫V·I."""
        p = self.params
        counter = rec.energy_consumed_j
        mah = rec.current_consumed_mah
        if counter is not None and math.isfinite(counter):
            if mah is not None and math.isfinite(mah):
                self._mah = mah
            last = self._last_counter_j
            self._last_counter_j = counter
            if last is None:
                return 0.0
            if counter < last - max(100.0, 0.01 * p.capacity_j):
                # reboot: the counter restarted; continue from where we were
                self._resets += 1
                self._var += p.reset_soc_std**2
                return 0.0
            return max(counter - last, 0.0)
        if mah is not None and math.isfinite(mah) and rec.voltage_v is not None:
            last_mah = self._mah
            self._mah = mah
            if last_mah is None:
                return 0.0
            nominal_mah = p.capacity_j / (3.6 * p.ocv_v(0.5))
            if mah < last_mah - max(10.0, 0.01 * nominal_mah):
                self._resets += 1
                self._var += p.reset_soc_std**2
                return 0.0
            return max(mah - last_mah, 0.0) * 3.6 * rec.voltage_v
        pw = rec.power_w
        if self._t is not None and rec.t_s - self._t > p.max_dt_s:
            self._var += p.reset_soc_std**2  # unobserved gap
            return 0.0
        if pw is not None and self._last_power_w is not None and self._t is not None \
                and rec.t_s > self._t:
            return max(0.5 * (pw + self._last_power_w) * (rec.t_s - self._t), 0.0)
        return 0.0

    def update(self, rec: BatteryRecord) -> BatteryState:
        p = self.params
        v, i = rec.voltage_v, rec.current_a
        if i is not None and math.isfinite(i):
            self._accept_current(rec.t_s, i)
        i_now = self._current_a
        # ---- energy counting (delivered energy ∫V·I)
        d_e = self._count(rec)
        if rec.power_w is not None:
            self._last_power_w = rec.power_w
        self._consumed_j += d_e
        # ---- predict
        used_v = False
        if math.isnan(self._soc):
            if v is None:
                return self._state(rec.t_s, i_now, used_v)
            self._soc = p.soc_from_ocv(v + i_now * p.r_internal_ohm)
            slope = max(p.ocv_slope_v(self._soc), 1e-3)
            self._var = (p.voltage_std_v / slope) ** 2 + 0.02**2
            used_v = True
        else:
            # delivered energy plus the I²R loss is what leaves the cells: ×OCV/V_term
            ocv = p.ocv_v(min(max(self._soc, 0.0), 1.0))
            loss = ocv / max(ocv - max(i_now, 0.0) * p.r_internal_ohm, 0.5 * ocv)
            self._soc -= d_e * loss / p.capacity_j
            self._var += (p.counting_error_frac * d_e / p.capacity_j) ** 2
            # ---- voltage update
            if v is not None and math.isfinite(v):
                used_v = self._voltage_update(rec.t_s, v, i_now)
        self._t = rec.t_s
        return self._state(rec.t_s, i_now, used_v)

    def _state(self, t_s: float, current_a: float, used_v: bool) -> BatteryState:
        p = self.params
        if math.isnan(self._soc):
            return BatteryState(t_s, math.nan, math.inf, math.nan, math.nan, math.nan, 0.0,
                                math.inf, self._consumed_j, self._mah, self._resets, False,
                                self._current_run.gated, self._voltage_run.gated)
        soc = min(max(self._soc, 0.0), 1.0)
        ocv = p.ocv_v(soc)
        loaded = ocv - max(current_a, 0.0) * p.r_internal_ohm
        s_cut = self._cutoff_soc(current_a)
        eff = max(0.0, 1.0 - max(current_a, 0.0) * p.r_internal_ohm / ocv)
        span = max(soc - s_cut, 0.0)
        usable = span * p.capacity_j * eff
        soc_std = math.sqrt(self._var)
        std = math.hypot(soc_std * p.capacity_j * eff, usable * p.capacity_std_frac)
        return BatteryState(t_s=t_s, soc=soc, soc_std=soc_std, ocv_v=ocv,
                            loaded_voltage_v=loaded, cutoff_soc=s_cut, usable_energy_j=usable,
                            usable_std_j=std, consumed_j=self._consumed_j,
                            consumed_mah=self._mah, resets=self._resets, voltage_used=used_v,
                            current_gated=self._current_run.gated,
                            voltage_gated=self._voltage_run.gated)


class FrozenReadingGate:
    """A stuck battery monitor becomes a dropout.

    A real sensor under load is noisy: the same voltage *and* current, bit for bit, sample
    after sample, means the monitor froze. Records that repeat the last distinct reading
    (under load, ``|I| >= min_current_a``) are held back; if a different reading comes
    within ``hold_s`` they were genuine and are released in order, with it; if the repeats
    last ``hold_s`` they are discarded, and so is every further repeat, until the reading
    changes. The estimators then see a gap from the first repeat on, as in a dropout, and
    widen their uncertainty (a frozen value would have made them more confident). Records
    with an unknown voltage or current pass through.
    """

    def __init__(self, hold_s: float = 2.0, min_current_a: float = 0.5) -> None:
        if not hold_s > 0 or min_current_a < 0:
            raise ValueError("hold_s must be > 0 and min_current_a >= 0")
        self.hold_s = hold_s
        self.min_current_a = min_current_a
        self._last: tuple[float, float] | None = None
        self._held: list[BatteryRecord] = []
        self._frozen = False
        self.stuck_events = 0
        self.dropped = 0

    @property
    def frozen(self) -> bool:
        return self._frozen

    def admit(self, rec: BatteryRecord) -> list[BatteryRecord]:
        """The records to process now, in order (possibly none)."""
        v, i = rec.voltage_v, rec.current_a
        if v is None or i is None:
            return [rec]
        key = (v, i)
        if key == self._last and abs(i) >= self.min_current_a:
            if self._frozen:
                self.dropped += 1
                return []
            self._held.append(rec)
            if rec.t_s - self._held[0].t_s >= self.hold_s:
                self._frozen = True
                self.stuck_events += 1
                self.dropped += len(self._held)
                self._held = []
            return []
        self._last = key
        self._frozen = False
        out, self._held = [*self._held, rec], []
        return out

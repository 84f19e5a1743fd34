"""The energy a pack delivered between two battery records, from the autopilot's counts (pure).

:class:`EnergyCounter` takes, in order of preference, the energy counter
(``energy_consumed_j``), the charge counter times the voltage (``current_consumed_mah``),
else ∫V·I dt (trapezoid, not over a gap longer than ``max_dt_s``). ArduPilot floors both
counters (hJ and whole mAh: ``send_battery_status`` passes floats to the message's int32
fields, docs/ardupilot.md row "BATTERY_STATUS units and sentinels"), so between a
counter's steps the energy drawn since it last moved is ∫V·I, at most one step; when it
moves, what was drawn past its new value is somewhere in that record's ∫V·I (a whole step
after a gap), and its middle is taken. The count then follows the draw within the
integration's error, where the counter alone lags it by up to a step in a sawtooth.

A counter that goes back (an autopilot reboot, or a fuel gauge that re-learnt the pack) is
said, and the count goes on from where it was; so is a gap that ∫V·I cannot bridge. The
battery filter (:class:`~emplan_mav.core.energy.battery.BatteryEstimator`) widens its
state of charge's variance on either.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from emplan_mav.core.records import BatteryRecord

#: the resolution of BATTERY_STATUS's counters: energy_consumed in hJ, current_consumed in mAh
ENERGY_TICK_J = 100.0
MAH_TICK = 1.0


@dataclass(frozen=True, slots=True)
class Counted:
    """What one record delivered, and whether the count lost track."""

    delivered_j: float
    #: a counter went back: the autopilot rebooted (or a gauge re-learnt the pack)
    restarted: bool = False
    #: a gap too long to integrate with V·I and no counter
    gap: bool = False


class EnergyCounter:
    """The delivered energy, record by record; see the module docstring."""

    def __init__(self, capacity_j: float, nominal_mah: float, max_dt_s: float) -> None:
        self.capacity_j, self.nominal_mah, self.max_dt_s = capacity_j, nominal_mah, max_dt_s
        self.last_counter_j: float | None = None
        self.mah: float | None = None
        self.last_power_w: float | None = None
        self.sub_j = 0.0  # drawn since the counter last moved (``_ticked``)

    def count(self, rec: BatteryRecord, last_t_s: float | None) -> Counted:
        """The energy delivered since the last record (at ``last_t_s``, None: none)."""
        try:
            return self._count(rec, last_t_s)
        finally:
            if rec.power_w is not None:
                self.last_power_w = rec.power_w

    def _count(self, rec: BatteryRecord, last_t_s: float | None) -> Counted:
        counter, mah = rec.energy_consumed_j, rec.current_consumed_mah
        if counter is not None and math.isfinite(counter):
            if mah is not None and math.isfinite(mah):
                self.mah = mah
            last, went_back = self.last_counter_j, self.counter_back(counter)
            self.last_counter_j = counter
            if last is None or went_back:  # the first, or a reboot: on from where we were
                self.sub_j = 0.0
                return Counted(0.0, restarted=went_back)
            return Counted(self._ticked(max(counter - last, 0.0), rec, last_t_s,
                                        ENERGY_TICK_J))
        if mah is not None and math.isfinite(mah) and rec.voltage_v is not None:
            last_mah, went_back = self.mah, self._mah_back(mah)
            self.mah = mah
            if last_mah is None or went_back:
                self.sub_j = 0.0
                return Counted(0.0, restarted=went_back)
            mah_j = 3.6 * rec.voltage_v
            return Counted(self._ticked(max(mah - last_mah, 0.0) * mah_j, rec, last_t_s,
                                        MAH_TICK * mah_j))
        if last_t_s is not None and rec.t_s - last_t_s > self.max_dt_s:
            return Counted(0.0, gap=True)  # unobserved
        return Counted(self._integrated_j(rec, last_t_s) or 0.0)

    def _integrated_j(self, rec: BatteryRecord, last_t_s: float | None) -> float | None:
        """∫V·I since the last record (trapezoid); None over a gap or without two powers."""
        pw, last = rec.power_w, self.last_power_w
        if (pw is None or last is None or last_t_s is None
                or not 0.0 < rec.t_s - last_t_s <= self.max_dt_s):
            return None
        return max(0.5 * (pw + last) * (rec.t_s - last_t_s), 0.0)

    def _ticked(self, moved_j: float, rec: BatteryRecord, last_t_s: float | None,
                tick_j: float) -> float:
        """The energy delivered by a counter of resolution ``tick_j`` that moved by
        ``moved_j``: between its steps ∫V·I, at most a step; at a step, the middle of
        this record's ∫V·I (of a whole step after a gap) as what was drawn past it."""
        old, since = self.sub_j, self._integrated_j(rec, last_t_s)
        if moved_j > 0.0:
            self.sub_j = 0.5 * (tick_j if since is None else min(since, tick_j))
            return max(moved_j - old + self.sub_j, 0.0)
        self.sub_j = min(old + (since or 0.0), tick_j)
        return self.sub_j - old

    def counter_back(self, counter_j: float) -> bool:
        """The energy counter fell below its last value by more than its jitter (a reboot)."""
        last = self.last_counter_j
        return last is not None and counter_j < last - max(100.0, 0.01 * self.capacity_j)

    def _mah_back(self, mah: float) -> bool:
        """The same for the mAh counter (a reboot, or a fuel gauge that re-learnt the pack:
        either way the counting goes on from where it was, with the state of charge less
        sure)."""
        return self.mah is not None and mah < self.mah - max(10.0, 0.01 * self.nominal_mah)

    def to_checkpoint(self) -> dict[str, Any]:
        """The counters' part of the battery filter's checkpoint (its keys as before)."""
        return {"last_counter_j": self.last_counter_j, "last_power_w": self.last_power_w,
                "mah": self.mah, "sub_j": self.sub_j}

    def restore(self, last_counter_j: float | None, last_power_w: float | None,
                mah: float | None, sub_j: float) -> None:
        """Inverse of :meth:`to_checkpoint` (values validated by the caller)."""
        self.last_counter_j, self.last_power_w, self.mah = last_counter_j, last_power_w, mah
        self.sub_j = sub_j

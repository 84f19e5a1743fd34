"""The battery samples' gates, moved out of ``battery.py`` (which imports them back, so that
``from emplan_mav.core.energy.battery import FrozenReadingGate`` still works): a stuck
monitor becomes a dropout; a run of outliers that lasts is a real change."""

from __future__ import annotations

from emplan_mav.core.records import BatteryRecord

__all__ = ["FrozenReadingGate", "OutlierRun"]


class OutlierRun:
    """Consecutive outliers of one signal: when they last ``min_samples`` samples and
    ``after_s`` seconds they are real."""

    def __init__(self, min_samples: int, after_s: float) -> None:
        self._min, self._after = min_samples, after_s
        self._count, self._since, self.gated = 0, 0.0, 0

    def clear(self) -> None:
        self._count = 0

    def real(self, t_s: float) -> bool:
        """Record an outlier at ``t_s``; True when the run of outliers is a real change."""
        if self._count == 0:
            self._since = t_s
        self._count += 1
        if self._count >= self._min and t_s - self._since >= self._after:
            self._count = 0
            return True
        self.gated += 1
        return False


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

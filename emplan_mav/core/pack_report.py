"""Whether a smart battery's report of its pack is believed: its full-charge capacity, if
the mission trusts the gauge (``battery.smart_battery``) and the figure fits the mission's
pack, is fused once into the battery filter as a measurement of the capacity factor."""

from __future__ import annotations

from emplan_mav.core.energy.battery import BatteryEstimator
from emplan_mav.core.events import PackReported
from emplan_mav.core.mission.model import BatterySpec
from emplan_mav.core.records import SmartBatteryRecord

#: a smart battery's full-charge capacity further than this many of the label's σ
#: (``capacity_std_fraction``) from the label is not believed: another pack's gauge, or a
#: figure the gauge has not learnt
SMART_CAPACITY_SIGMAS = 4.0


class PackReports:
    """The outcome of the last report, so a repeated report or outcome is no news."""

    def __init__(self) -> None:
        #: (full-charge capacity, used, why not) of the last report judged
        self.last: tuple[float | None, bool, str] | None = None

    def judge(self, rec: SmartBatteryRecord, spec: BatterySpec, battery: BatteryEstimator
              ) -> PackReported | None:
        """Fuse ``rec`` into ``battery`` if it fits ``spec``; the event to emit (None: the
        same report or outcome again)."""
        last = self.last
        full = rec.capacity_full_mah
        if last is not None and last[1] and full == last[0]:
            return None  # the gauge repeats the report already used: no news
        std = spec.smart_capacity_std_fraction
        factor = None if full is None else full / spec.capacity_mah
        reason = ""
        if std is None:
            reason = "the mission declares no smart battery"
        elif rec.battery_id != 0:
            reason = f"battery {rec.battery_id}, not the first"
        elif rec.cells_in_series is not None and rec.cells_in_series != spec.cell_count:
            reason = (f"{rec.cells_in_series} cells in series, the mission's pack has "
                      f"{spec.cell_count}")
        elif factor is None:
            reason = "no full-charge capacity"
        elif (abs(factor - 1.0) > SMART_CAPACITY_SIGMAS * spec.capacity_std_fraction
              or not 0.5 <= factor <= 1.5):
            reason = (f"{full:.0f} mAh is beyond {SMART_CAPACITY_SIGMAS:g} σ of the "
                      f"label's {spec.capacity_mah:.0f} mAh")
        elif not battery.measure_capacity(factor, std):
            reason = "a report of this pack was already used this flight"
        outcome = (full, not reason, reason)
        if outcome == last:
            return None  # the same outcome again
        self.last = outcome
        return PackReported(rec.t_s, full, factor, not reason, reason)

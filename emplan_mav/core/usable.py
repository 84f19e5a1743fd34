"""The usable energy now: the battery filter's estimate as of its last sample, less what
was drawn since at the estimated power. One implementation, for the plans and the status.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from emplan_mav.core.energy.battery import BatteryParams, BatteryState
from emplan_mav.core.energy.estimator import EnergyEstimator
from emplan_mav.core.energy.frozen_gate import FrozenReadingGate

#: (mean, std) of the usable energy, and the same at the pack's capacity floor (or None)
UsableBounds = tuple[tuple[float, float], tuple[float, float] | None]


@dataclass(slots=True)
class GapDraw:
    """Energy taken off the last battery sample's usable energy, up to ``t_s``."""

    battery_t_s: float
    t_s: float
    drawn_j: float = 0.0
    std_j: float = 0.0


def usable_bounds(battery: BatteryState | None, params: BatteryParams, gap: GapDraw | None,
                  estimator: EnergyEstimator, *, compute_power_w: float, t_s: float
                  ) -> tuple[UsableBounds, GapDraw | None]:
    """(mean, std) of the usable energy at ``t_s``, and the same if the pack is at the
    mission's capacity floor (None without a floor, or while the learnt capacity is
    below it); with the draw since the last sample (``gap``, carried from call to call).

    The battery estimate is as of its last sample; the energy drawn since (a telemetry
    dropout, or simply the sample's age) is taken off at the estimated power (the flight's,
    plus ``compute_power_w``), and its uncertainty added, so a silent sensor can only make
    the plan more conservative. The draw is accumulated slice by slice, each slice at the
    model as it is when the slice is taken off: a model that changes within the gap (its
    noise learned, a regime change) changes the rate from then on, never the energy already
    taken off, so the usable energy never rises while the monitor is silent.
    """
    b = battery
    if b is None:  # no sample yet: a full pack of the filter's capacity, at its prior
        return ((params.capacity_prior_factor * params.capacity_j,
                 params.capacity_std_frac * params.capacity_j), None), gap
    if gap is None or gap.battery_t_s != b.t_s:
        gap = GapDraw(battery_t_s=b.t_s, t_s=b.t_s)
    if t_s > gap.t_s:
        cum_j, std_j = estimator.estimate(b.t_s).predict_cumulative(
            np.array([gap.t_s - b.t_s, t_s - b.t_s]))
        gap.drawn_j += (max(float(cum_j[1] - cum_j[0]), 0.0)
                        + compute_power_w * (t_s - gap.t_s))
        gap.std_j = max(gap.std_j, float(std_j[1]))
        gap.t_s = t_s
    usable = (max(b.usable_energy_j - gap.drawn_j, 0.0),
              math.hypot(b.usable_std_j, gap.std_j))
    if not math.isfinite(b.usable_floor_j):
        return (usable, None), gap
    return (usable, (max(b.usable_floor_j - gap.drawn_j, 0.0),
                     math.hypot(b.usable_floor_std_j, gap.std_j))), gap


def battery_status(b: BatteryState | None, params: BatteryParams, gate: FrozenReadingGate,
                   records_empty: int) -> dict[str, float | int]:
    """The battery filter's and the monitor's fields of the engine's status (before the
    first sample: the filter's prior)."""
    return {
        "battery_stuck_events": gate.stuck_events, "battery_dropped": gate.dropped,
        "battery_current_gated": 0 if b is None else b.current_gated,
        "battery_voltage_gated": 0 if b is None else b.voltage_gated,
        "battery_records_empty": records_empty,
        "capacity_factor": params.capacity_prior_factor if b is None else b.capacity_factor,
        "capacity_factor_std": (params.capacity_std_frac if b is None
                                else b.capacity_factor_std),
        "battery_consumed_j": 0.0 if b is None else b.consumed_j}

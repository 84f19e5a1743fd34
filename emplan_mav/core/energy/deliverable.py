"""What the pack still delivers at the load's mean power, down to the cut-off (pure).

The usable energy is what the pack delivers at the load's mean power P̄ until the loaded
voltage reaches the cut-off, as the SITL's truth defines it (``sim/battery.py``,
``deliverable_energy_j``). At a constant power the current rises as the voltage falls:
from P̄ at the loaded voltage now to I_cut = P̄/V_cut at the cut-off, where the loaded
voltage OCV(s_cut) − I_cut·R reaches V_cut. The I²R loss ℓ is the mean of its fractions
I·R/OCV at the two (docs/algorithm.md §1, "Battery").
:class:`~emplan_mav.core.energy.battery.BatteryEstimator` multiplies it out with its state
and covariance, on the OCV curve as it has learnt it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from emplan_mav.core.energy.battery import BatteryParams


@dataclass(frozen=True, slots=True)
class Discharge:
    """The rest of a discharge at a constant power: where it ends and what it loses."""

    #: the state of charge at which the loaded voltage reaches the cut-off
    cutoff_soc: float
    #: the delivered fraction of the energy the cells give up, 1 − ℓ
    efficiency: float


def current_for_power(power_w: float, ocv_v: float, r_ohm: float) -> float:
    """The current I with I·(OCV − I·R) = ``power_w`` (the lower root; the maximum power's
    current where the pack cannot deliver it)."""
    if power_w <= 0.0:
        return 0.0
    if r_ohm <= 0.0:
        return power_w / ocv_v
    disc = ocv_v * ocv_v - 4.0 * r_ohm * power_w
    return (ocv_v - math.sqrt(max(disc, 0.0))) / (2.0 * r_ohm)


def discharge_at_power(params: BatteryParams, *, ocv_v: float, r_ohm: float, power_w: float,
                       cutoff_soc: Callable[[float], float]) -> Discharge:
    """The rest of the discharge at ``power_w`` from a pack at open-circuit ``ocv_v`` with
    resistance ``r_ohm``; ``cutoff_soc(I)`` is where the loaded voltage at I reaches the
    cut-off (the filter's, on its curve)."""
    now_a = current_for_power(power_w, ocv_v, r_ohm)
    cut_a = max(power_w / params.cutoff_v, now_a)
    loss = 0.5 * (now_a * r_ohm / ocv_v + cut_a * r_ohm / (params.cutoff_v + cut_a * r_ohm))
    return Discharge(cutoff_soc(cut_a), max(0.0, 1.0 - loss))

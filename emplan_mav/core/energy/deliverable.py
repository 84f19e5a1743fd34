"""What the pack still delivers, from the battery filter's state (pure).

The usable energy is what the pack delivers at the load's mean power P̄ until the loaded
voltage reaches the cut-off, as the SITL's truth defines it (``sim/battery.py``,
``deliverable_energy_j``). At a constant power the current rises as the voltage falls:
from P̄ at the loaded voltage now to I_cut = P̄/V_cut at the cut-off, where N·OCV(s_cut) −
I_cut·R = V_cut. The I²R loss ℓ is the mean of its fractions I·R/OCV at the two
(docs/algorithm.md §1, "Battery"). :class:`~emplan_mav.core.energy.battery.
BatteryEstimator` multiplies it out with its state and covariance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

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


def cutoff_soc(params: BatteryParams, current_a: float, r_ohm: float) -> float:
    """The state of charge at which N·OCV(s) − I·R reaches the cut-off at ``current_a``."""
    target = params.cutoff_v + max(current_a, 0.0) * r_ohm
    if target <= params.ocv_v(params.ocv_soc[0]):
        return float(params.ocv_soc[0])
    return params.soc_from_ocv(target)


def discharge_at_power(params: BatteryParams, *, ocv_v: float, r_ohm: float,
                       power_w: float) -> Discharge:
    """The rest of the discharge at ``power_w`` from a pack at open-circuit ``ocv_v``."""
    now_a = current_for_power(power_w, ocv_v, r_ohm)
    cut_a = max(power_w / params.cutoff_v, now_a)
    loss = 0.5 * (now_a * r_ohm / ocv_v + cut_a * r_ohm / (params.cutoff_v + cut_a * r_ohm))
    return Discharge(cutoff_soc(params, cut_a, r_ohm), max(0.0, 1.0 - loss))


def usable_at_floor(params: BatteryParams, x: np.ndarray, p: np.ndarray, *, soc: float,
                    discharge: Discharge) -> tuple[float, float]:
    """(usable, std) at g = g_min, the rest of the filter's state x ~ N(x̂, P) (x = [s, g,
    b, r, k]) conditioned on it; (NaN, NaN) without a floor or with ĝ below it.

    s given g is N(ŝ + P_sg/P_gg·(g_min − ĝ), P_ss − P_sg²/P_gg), and the usable energy
    (s − s_cut)·g_min·C·(1 − ℓ). It grows with g, so if no pack is below the floor, the
    usable energy's quantile is at least this one's (docs/algorithm.md §1, "Battery", the
    capacity floor). The sensor's scale error k is conditioned on g = g_min the same way
    (the voltage observes (1 + k)/g, so the two are correlated), and its spread given g is
    added to the std.
    """
    g, g_min = float(x[1]), params.capacity_min_frac
    if g_min is None or g < g_min:
        return math.nan, math.nan
    p_ss, p_sg, p_gg = float(p[0, 0]), float(p[0, 1]), float(p[1, 1])
    gain = p_sg / p_gg if p_gg > 0 else 0.0
    s_floor = min(max(soc + gain * (g_min - g), 0.0), 1.0)
    var_s = max(p_ss - gain * p_sg, 0.0)
    p_kk, p_gk, p_sk = float(p[4, 4]), float(p[1, 4]), float(p[0, 4])
    gain_k = p_gk / p_gg if p_gg > 0 else 0.0
    sensor = 1.0 + float(x[4]) + gain_k * (g_min - g)
    var_k = max(p_kk - gain_k * p_gk, 0.0)
    cov_sk = p_sk - gain * p_gk
    scale = g_min * params.capacity_j * discharge.efficiency / sensor
    usable = max(s_floor - discharge.cutoff_soc, 0.0) * scale
    # d usable / d s = scale, d usable / d k = −usable/(1 + k)
    dk = usable / sensor
    var = var_s * scale**2 + var_k * dk**2 - 2.0 * cov_sk * scale * dk
    return usable, math.sqrt(max(var, 0.0))

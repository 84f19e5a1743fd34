"""Thevenin equivalent circuit of a LiPo pack (pure; explicit ``(t, x, u, params)`` style).

    V_term = OCV(SoC) − R0·I − v1 − v2,    v̇_k = −v_k/τ_k + (R_k/τ_k)·I,    SoĊ = −I/Q

The RC pairs are integrated exactly for a current held over the step (zero-order hold):
``v_k ← v_k·e^{−dt/τ_k} + R_k·(1 − e^{−dt/τ_k})·I``.  The load is a power demand (the motor
controller and the payload are constant-power loads), so the current solves
``R0·I² − E·I + P = 0`` with ``E = OCV − v1 − v2`` (the smaller root; at the voltage-collapse
point the current is clipped to ``E / (2·R0)``).

Health enters as ``capacity_factor`` (fraction of nominal capacity left) and
``resistance_factor`` (multiplies R0, R1, R2).
"""

from __future__ import annotations

import bisect
import itertools
import math
import random
from dataclasses import dataclass, field

#: Open-circuit voltage of one LiPo cell vs state of charge (typical public discharge data).
DEFAULT_OCV_SOC = (0.0, 0.05, 0.10, 0.20, 0.30, 0.40, 0.50, 0.60, 0.70, 0.80, 0.90, 1.00)
DEFAULT_OCV_CELL_V = (3.30, 3.55, 3.68, 3.73, 3.77, 3.80, 3.84, 3.87, 3.92, 3.98, 4.08, 4.20)


@dataclass(frozen=True, slots=True)
class BatteryParams:
    cells: int = 4
    capacity_ah: float = 5.0
    capacity_factor: float = 1.0
    r0_ohm: float = 0.040
    r1_ohm: float = 0.015
    tau1_s: float = 30.0
    r2_ohm: float = 0.010
    tau2_s: float = 400.0
    resistance_factor: float = 1.0
    ocv_soc: tuple[float, ...] = DEFAULT_OCV_SOC
    ocv_cell_v: tuple[float, ...] = DEFAULT_OCV_CELL_V
    #: a smart battery: its fuel gauge answers a request for SMART_BATTERY_INFO with the
    #: full-charge capacity it has learnt, off the truth by ``gauge_capacity_error``
    #: (a fraction; the gauge's own error)
    smart: bool = False
    gauge_capacity_error: float = 0.0

    @property
    def gauge_capacity_full_mah(self) -> float:
        """What the fuel gauge reports as the full-charge capacity, mAh."""
        return self.capacity_ah * self.capacity_factor * (1.0 + self.gauge_capacity_error) \
            * 1000.0

    @property
    def capacity_c(self) -> float:
        """Usable charge (coulombs) after the health factor."""
        return self.capacity_ah * self.capacity_factor * 3600.0

    def ocv_v(self, soc: float) -> float:
        """Pack open-circuit voltage: linear interpolation of the cell table, clamped."""
        xs, ys = self.ocv_soc, self.ocv_cell_v
        if soc <= xs[0]:
            return self.cells * ys[0]
        if soc >= xs[-1]:
            return self.cells * ys[-1]
        k = bisect.bisect_right(xs, soc)
        w = (soc - xs[k - 1]) / (xs[k] - xs[k - 1])
        return self.cells * (ys[k - 1] + w * (ys[k] - ys[k - 1]))


@dataclass(frozen=True, slots=True)
class BatteryState:
    soc: float = 1.0
    v1_v: float = 0.0
    v2_v: float = 0.0
    charge_used_c: float = 0.0
    energy_used_j: float = 0.0
    current_a: float = 0.0
    voltage_v: float = field(default=0.0)


def initial_state(params: BatteryParams, soc: float = 1.0) -> BatteryState:
    return BatteryState(soc=soc, voltage_v=params.ocv_v(soc))


def current_for_power(params: BatteryParams, x: BatteryState, power_w: float,
                      ocv_v: float | None = None) -> float:
    """Current drawn by a constant-power load ``power_w`` at the present state."""
    r0 = params.r0_ohm * params.resistance_factor
    e = (params.ocv_v(x.soc) if ocv_v is None else ocv_v) - x.v1_v - x.v2_v
    disc = e * e - 4.0 * r0 * power_w
    if disc <= 0.0:
        return e / (2.0 * r0)
    return (e - math.sqrt(disc)) / (2.0 * r0)


def step(t_s: float, dt_s: float, x: BatteryState, power_w: float,
         params: BatteryParams) -> BatteryState:
    """Advance the pack by ``dt_s`` under a constant power demand ``power_w`` (W).

    Returns the new state with ``current_a`` and ``voltage_v`` (terminal) of the step and
    ``energy_used_j`` accumulated as ∫ V_term·I dt (what a power monitor integrates).
    """
    del t_s  # time-invariant model; kept for the (t, x, u, params) signature
    rf = params.resistance_factor
    ocv = params.ocv_v(x.soc)
    i = current_for_power(params, x, max(power_w, 0.0), ocv)
    v_term = ocv - params.r0_ohm * rf * i - x.v1_v - x.v2_v
    a1 = math.exp(-dt_s / params.tau1_s)
    a2 = math.exp(-dt_s / params.tau2_s)
    v1 = x.v1_v * a1 + params.r1_ohm * rf * (1.0 - a1) * i
    v2 = x.v2_v * a2 + params.r2_ohm * rf * (1.0 - a2) * i
    soc = max(x.soc - i * dt_s / params.capacity_c, 0.0)
    return BatteryState(soc=soc, v1_v=v1, v2_v=v2, charge_used_c=x.charge_used_c + i * dt_s,
                        energy_used_j=x.energy_used_j + v_term * i * dt_s, current_a=i,
                        voltage_v=v_term)


def open_circuit_energy_j(params: BatteryParams, soc: float) -> float:
    """Energy left at open circuit: ``Q · ∫₀^SoC OCV(s) ds`` (no resistive losses)."""
    xs = (0.0, *[x for x in params.ocv_soc if 0.0 < x < soc], soc)
    e = 0.0
    for a, b in itertools.pairwise(xs):
        e += 0.5 * (params.ocv_v(a) + params.ocv_v(b)) * (b - a)
    return e * params.capacity_c


def deliverable_energy_j(params: BatteryParams, x: BatteryState, power_w: float,
                         cutoff_v: float, steps: int = 400) -> float:
    """Energy the pack still delivers to a constant load ``power_w`` before the loaded
    terminal voltage reaches ``cutoff_v``: the usable energy the planner reasons about
    (above the cutoff, net of the resistive losses at that load), from the present state
    including its RC polarisation. About ``steps`` steps of :func:`step` (at least 1 s
    each); the crossing step is interpolated linearly. At no load, the open-circuit energy
    above the state of charge where the OCV equals ``cutoff_v``."""
    oc_j = open_circuit_energy_j(params, x.soc)
    if power_w <= 0.0:
        lo = 0.0
        for s_a, s_b in itertools.pairwise((0.0, *params.ocv_soc, 1.0)):
            if params.ocv_v(s_b) <= cutoff_v:
                lo = s_b
            elif params.ocv_v(s_a) < cutoff_v:
                va, vb = params.ocv_v(s_a), params.ocv_v(s_b)
                lo = s_a + (cutoff_v - va) / (vb - va) * (s_b - s_a)
        return max(oc_j - open_circuit_energy_j(params, lo), 0.0) if x.soc > lo else 0.0
    dt_s = max(1.0, oc_j / power_w / steps)
    e = 0.0
    for _ in range(4 * steps):
        y = step(0.0, dt_s, x, power_w, params)
        if y.voltage_v <= cutoff_v or y.soc <= 0.0:
            drop = x.voltage_v - y.voltage_v
            frac = (x.voltage_v - cutoff_v) / drop if drop > 0 else 0.0
            return e + min(max(frac, 0.0), 1.0) * (y.energy_used_j - x.energy_used_j)
        e += y.energy_used_j - x.energy_used_j
        x = y
    return e


def endurance_s(params: BatteryParams, power_w: float, cutoff_cell_v: float = 3.3,
                dt_s: float = 1.0, soc0: float = 1.0) -> float:
    """Time until the loaded voltage reaches ``cutoff_cell_v`` per cell at constant power."""
    x = initial_state(params, soc0)
    t = 0.0
    while t < 7.0 * 86400.0:
        x = step(t, dt_s, x, power_w, params)
        t += dt_s
        if x.voltage_v <= cutoff_cell_v * params.cells or x.soc <= 0.0:
            return t
    return t


#: the spread of a pack's own curve against its table, V a cell: each of the deviation's
#: three terms (offset, tilt, curvature) is drawn uniformly within ± this
PACK_OCV_TERM_SPREAD_V = 0.03


def pack_ocv_deviation(seed: int, spread_v: float = PACK_OCV_TERM_SPREAD_V
                       ) -> tuple[float, float, float]:
    """A pack's own OCV deviation, seeded: (a₀, a₁, a₂), V a cell, each uniform in
    ±``spread_v``; the deviation at state of charge s is a₀ + a₁·x + a₂·(3x² − 1)/2 with
    x = 2s − 1 (Legendre terms: an offset, a tilt, a curvature), so within ±3·``spread_v``
    (±0.09 V a cell by default, ±0.04 V typically): the size of the SITL's own table's
    deviation from the daemon's generic one (0 to +0.08 V), with a shape of its own."""
    rng = random.Random(seed)
    a0, a1, a2 = (rng.uniform(-spread_v, spread_v) for _ in range(3))
    return a0, a1, a2


def deviated_table(ocv_soc: tuple[float, ...], ocv_cell_v: tuple[float, ...],
                   terms: tuple[float, float, float]) -> tuple[float, ...]:
    """``ocv_cell_v`` with the deviation ``terms`` (:func:`pack_ocv_deviation`) added at
    each of ``ocv_soc``; the curvature is scaled down if the table would no longer rise
    (a curve that falls with the charge is no LiPo's)."""
    a0, a1, a2 = terms
    for shrink in (1.0, 0.5, 0.25, 0.0):
        out = tuple(v + a0 + a1 * (2 * s - 1) + shrink * a2 * (3 * (2 * s - 1) ** 2 - 1) / 2
                    for s, v in zip(ocv_soc, ocv_cell_v, strict=True))
        if all(b > a for a, b in itertools.pairwise(out)):
            return out
    raise ValueError("the OCV table does not rise even with the deviation's offset and tilt")

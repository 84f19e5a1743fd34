"""The mission, translated into the components' settings: the energy estimator's, the
battery estimator's, and the guidance paths (TEEs).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Literal

from emplan_mav.core.energy.battery import BatteryParams
from emplan_mav.core.energy.estimator import EstimatorParams
from emplan_mav.core.energy.pack_logbook import PackPrior
from emplan_mav.core.guidance.paths import Circle, Ellipse, Line, Tee
from emplan_mav.core.mission.model import BatterySpec, Mission, PathKind, PathSpec


def estimator_params(mission: Mission) -> EstimatorParams:
    """The estimator's settings from the mission's ``energy_model`` section."""
    em = mission.energy_model
    q0: tuple[float, ...] | None = None
    if em.initial_bias_w is not None:
        n_h = em.fourier_order
        missing = n_h - len(em.initial_harmonics_w)
        harmonics = list(em.initial_harmonics_w) + [(0.0, 0.0)] * missing
        q = [em.initial_bias_w]
        for a, b in harmonics:
            q.extend((a, b))
        base = EstimatorParams(order=em.fourier_order)
        n_state = len(base.initial_covariance())
        q0 = tuple(q + [0.0] * (n_state - len(q)))
    return EstimatorParams(
        order=em.fourier_order,
        q0=q0,
        bias_psd_w2ps=em.bias_walk_w_per_sqrt_s ** 2,
        harmonic_psd_w2ps=em.harmonic_walk_w_per_sqrt_s ** 2,
        measurement_var_w2=em.measurement_std_w ** 2,
        gate_chi2=em.gate_sigma ** 2,
        learn_window_s=em.learn_window_s,
    )


def battery_params(spec: BatterySpec, prior: PackPrior | None = None) -> BatteryParams:
    """The battery estimator's settings from the mission's ``battery`` section.

    The energy capacity is the charge times the OCV table's mean voltage, not the nominal
    voltage on the label: the estimator's s is a fraction of open-circuit energy
    (docs/algorithm.md §1, "Battery").

    With a pack's ``prior`` (the pack logbook's, issue 30) the capacity factor starts at
    the prior's mean and σ instead of 1 ± ``capacity_std_fraction``, the OCV table's error
    at the prior's curve when it has one (jointly with the capacity), and the resistance at
    the prior's R0 and σ when it has one; without, the label's settings, as before.
    """
    c = spec.circuit
    table: dict[str, Any] = {}
    r = None
    if c is not None:
        r = c.r_internal_ohm + sum(p.r_ohm for p in c.rc_pairs)  # steady-state resistance
        if c.ocv_soc:
            table = {"ocv_soc": c.ocv_soc, "ocv_v_per_cell": c.ocv_cell_v}
    capacity_j = BatteryParams.energy_of_charge_j(spec.capacity_mah * 3.6, spec.cell_count,
                                                  **table)
    base = BatteryParams(capacity_j=capacity_j, cell_count=spec.cell_count,
                         cutoff_v=spec.cutoff_v, capacity_std_frac=spec.capacity_std_fraction,
                         capacity_min_frac=spec.capacity_min_fraction, **table)
    if r is not None:
        base = dataclasses.replace(base, r_internal_ohm=r)
    if prior is None:
        return base
    base = dataclasses.replace(base, capacity_prior_factor=prior.capacity_factor,
                               capacity_std_frac=prior.capacity_factor_std,
                               ocv_error=prior.ocv_error_model(base.ocv_error))
    if prior.resistance_ohm is None or prior.resistance_std_ohm is None:
        return base
    return dataclasses.replace(
        base, r_internal_ohm=prior.resistance_ohm,
        resistance_std_frac=prior.resistance_std_ohm / max(prior.resistance_ohm, 1e-6))


def build_tee(path: PathSpec) -> Tee:
    """The guidance TEE for a mission path (nominal geometry; tunables are inputs)."""
    direction: Literal["cw", "ccw"] = "cw" if path.direction == "cw" else "ccw"
    if path.kind is PathKind.ELLIPSE:
        return Ellipse(path.centre.north_m, path.centre.east_m, path.a_m, path.b_m,
                       math.radians(path.rotation_deg), direction)
    if path.kind is PathKind.CIRCLE:
        return Circle(path.centre.north_m, path.centre.east_m, path.radius_m, direction)
    return Line(path.centre.north_m, path.centre.east_m, math.radians(path.rotation_deg),
                path.length_m)


def default_qos(mission: Mission) -> dict[str, float]:
    """Every QoS at its default, by dotted name (``node.qos``)."""
    return {f"{n.name}.{q.name}": q.default for n in mission.payload.nodes for q in n.qos}


def nominal_tunables(mission: Mission) -> dict[str, float]:
    """Every path's tunables at their nominal values, by dotted name (``path.tunable``)."""
    return {f"{p.name}.{t.name}": t.nominal for p in mission.paths.values() for t in p.tunables}

"""``--mission``: take what the simulated world shares with the mission file.

The mission (parsed by the pure ``emplan_mav.core.mission.parse_mission``; this module reads
the files, as a separate program may) supplies:

* the payload: every QoS parameter of every node that publishes by MAVLink, with its
  ``param_id`` on its node's component id, and g(QoS) from the mission's compute-power table
  (``emplan_mav.core.energy.compute_power``, multilinear).  QoS of nodes that publish by UDP
  JSON cannot be set over MAVLink: they stay at their defaults;
* the battery's nominal figures (cells, capacity, equivalent circuit, OCV table); the
  scenario's health factors (``capacity_factor``, ``resistance_factor``) still apply, so a
  scenario can fly a pack that is worse than the mission believes;
* the start point (the mission origin, at the first stage's path altitude) and the vehicle's
  airspeeds and bank limit.

The aircraft itself stays the emx8 model (the mission's ``mass_kg`` is the planner's belief,
not the simulated airframe).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from emplan_mav.core.energy.compute_power import ComputePowerTable
from emplan_mav.core.mission import Mission, parse_mission
from emplan_mav.core.mission.model import PublishKind
from emplan_mav.core.mission.parse import MAX_MISSION_BYTES
from emplan_sim.payload import PowerTable, QosParam
from emplan_sim.scenario import Scenario


def load_mission_file(path: str | Path) -> Mission:
    """Read and parse a mission file; CSV power tables are read next to it.

    Raises ``emplan_mav.core.mission.MissionError`` (bad mission) or ``OSError``.
    """
    p = Path(path)
    data = p.read_bytes()
    if len(data) > MAX_MISSION_BYTES:
        raise OSError(f"{p} is larger than {MAX_MISSION_BYTES} bytes")

    def read_text(rel: str) -> str:
        return (p.parent / rel).read_text(encoding="utf-8", errors="replace")

    return parse_mission(data.decode("utf-8", errors="replace"), source=str(p),
                         read_text=read_text)


def payload_from_mission(m: Mission) -> tuple[tuple[QosParam, ...], PowerTable]:
    """QoS parameters (in the power table's axis order) and g(QoS) of the mission."""
    table_spec = m.payload.power_table
    table = ComputePowerTable(axis_names=table_spec.parameters,
                              axes=tuple(np.asarray(a) for a in table_spec.axes),
                              values_w=table_spec.values_array())
    by_name = {}
    for node in m.payload.nodes:
        comp = node.publish.component_id if node.publish.kind == PublishKind.MAVLINK_PARAM \
            else None
        for q in node.qos:
            by_name[f"{node.name}.{q.name}"] = (q, comp)
    params = []
    for name, (lo, hi) in zip(table_spec.parameters, table.bounds(), strict=True):
        q, comp = by_name[name]
        lo_q, hi_q = max(q.min, lo), min(q.max, hi)
        default = min(max(q.default, lo_q), hi_q)
        if comp is None:  # not settable over MAVLink: pinned at the default
            lo_q = hi_q = default
        params.append(QosParam(q.param_id, default, lo_q, hi_q,
                               comp if comp is not None else 0, q.integer))

    def g(qos: np.ndarray) -> float:
        return table.power_w(qos)

    return tuple(params), g


def scenario_with_mission(sc: Scenario, m: Mission) -> Scenario:
    """The scenario with the mission's battery, start point and vehicle speeds, and the
    autopilot's ROLL_LIMIT_DEG the stricter of the scenario's and the mission's
    ``bank_limit_deg`` (an autopilot set up for the mission, unless the scenario's is set
    stricter: docs/ardupilot.md row "The forced roll's limits")."""
    b = sc.battery
    bs = m.battery
    battery = replace(b, cells=bs.cell_count, capacity_ah=bs.capacity_mah / 1000.0)
    if bs.circuit is not None:
        c = bs.circuit
        pairs = list(c.rc_pairs[:2])
        r = [p.r_ohm for p in pairs] + [0.0] * (2 - len(pairs))
        tau = [p.r_ohm * p.c_f for p in pairs] + [1.0] * (2 - len(pairs))
        battery = replace(battery, r0_ohm=max(c.r_internal_ohm, 1e-4), r1_ohm=r[0],
                          tau1_s=tau[0], r2_ohm=r[1], tau2_s=tau[1])
        if c.ocv_soc:
            battery = replace(battery, ocv_soc=tuple(c.ocv_soc), ocv_cell_v=tuple(c.ocv_cell_v))
    first_path = m.paths[m.stages[0].path]
    start = replace(sc.start, lat_deg=m.origin.lat_deg, lon_deg=m.origin.lon_deg,
                    ground_amsl_m=m.origin.alt_amsl_m, alt_agl_m=first_path.altitude_m,
                    airspeed_mps=m.vehicle.airspeed_mps)
    v = m.vehicle
    vehicle = replace(sc.vehicle, airspeed_cruise_mps=v.airspeed_mps,
                      ROLL_LIMIT_DEG=min(v.bank_limit_deg, sc.vehicle.ROLL_LIMIT_DEG),
                      airspeed_min_mps=v.airspeed_min_mps or sc.vehicle.airspeed_min_mps,
                      airspeed_max_mps=v.airspeed_max_mps or sc.vehicle.airspeed_max_mps)
    return replace(sc, battery=battery, start=start, vehicle=vehicle)

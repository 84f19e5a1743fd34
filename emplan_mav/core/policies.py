"""The policies a :class:`~emplan_mav.core.engine.MissionEngine` can fly, in one table.

``mpc`` is the product; the others are evaluation baselines flown beside it by
``emplan-mav sim`` and ``campaign``. Every question the engine, the daemon or the lab asks of
a policy is a field of its :class:`PolicyRule`: no policy name is compared anywhere else.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np

from emplan_mav.core.mission.model import Mission, PlannerMode, StageSpec
from emplan_mav.core.planner.mpc import PlanCache, plan
from emplan_mav.core.planner.problem import Plan, PlanningProblem
from emplan_mav.core.planning import PlanInputs, PlanRequest


class Planning(enum.Enum):
    """How a policy re-plans, every planning period while a mission flies."""

    NONE = "none"  # never: its settings are fixed at each stage's start
    SOLVE = "solve"  # the robust MPC: a problem solved in a worker thread, its plan followed
    IN_LOOP = "in_loop"  # a cheap step run in the daemon's loop (the greedy baseline)


class Settings(enum.Enum):
    """What a policy sets at the start of each stage, before (or instead of) any plan."""

    KEEP = "keep"  # nothing: the plan decides
    MAXIMUM = "maximum"  # every QoS at the stage's maximum, tunables at nominal
    FLOOR = "floor"  # every QoS at its minimum value, tunables at their least-power bound
    #: ``FLOOR`` in a ``max_endurance`` mission until the first plan (whose QoS and path it
    #: is anyway); ``KEEP`` otherwise
    FLOOR_UNTIL_PLANNED_FOR_ENDURANCE = "floor_until_planned_for_endurance"


#: a policy's name (the type of a config's ``policy``); each has one row in POLICY_RULES
Policy = Literal["mpc", "static", "greedy", "floor"]
#: the names, for argument and config choices, in the order the lab flies and reports them
POLICIES: tuple[Policy, ...] = get_args(Policy)


@dataclass(frozen=True, slots=True)
class PolicyRule:
    name: Policy
    planning: Planning
    settings: Settings
    #: flown as a baseline beside the product by ``emplan-mav sim --baselines``
    baseline: bool
    summary: str

    @property
    def follows_plan(self) -> bool:
        """Its QoS and tunables come from the MPC's plan, step by step; the reserve guard
        (ending a stage the budget cannot fly) watches that plan."""
        return self.planning is Planning.SOLVE


#: every policy, by name (tests/test_quality.py checks one row per name)
POLICY_RULES: dict[Policy, PolicyRule] = {r.name: r for r in (
    PolicyRule("mpc", Planning.SOLVE, Settings.FLOOR_UNTIL_PLANNED_FOR_ENDURANCE, False,
               "the robust MPC over the rest of the mission (the product)"),
    PolicyRule("static", Planning.NONE, Settings.MAXIMUM, True,
               "maximum QoS and nominal path, no planning (today's state of practice)"),
    PolicyRule("greedy", Planning.IN_LOOP, Settings.KEEP, True,
               "the draft paper's scheme: QoS by a short-horizon MPC on a proportional "
               "share of the energy, path parameters stepped by a drain-time check"),
    PolicyRule("floor", Planning.NONE, Settings.FLOOR, True,
               "every QoS at the mission's minimum value and every path parameter at its "
               "least-power bound from the start, no planning: the endurance bound the "
               "power tables allow (a yardstick for max_endurance)"),
)}
#: the product's policy, the one every baseline is compared with
PRODUCT: Policy = next(n for n, r in POLICY_RULES.items() if not r.baseline)
#: the baselines, in table order
BASELINES: tuple[Policy, ...] = tuple(n for n, r in POLICY_RULES.items() if r.baseline)


def policy_rule(name: str) -> PolicyRule:
    """The rule of policy ``name``; ``ValueError`` naming the known ones otherwise."""
    for policy, rule in POLICY_RULES.items():
        if policy == name:
            return rule
    raise ValueError(f"unknown policy {name!r} (expected one of {POLICIES})")


# ------------------------------------------------------------------ what they set and do

def stage_start_settings(rule: PolicyRule, mission: Mission, stage: StageSpec, *,
                         planned: bool) -> tuple[dict[str, float], dict[str, float]]:
    """(QoS, tunable targets) a policy sets at the start of ``stage`` (by dotted name; empty:
    nothing), ``planned`` whether a plan is in force.

    ``static``: every QoS at the stage's maximum, tunables at nominal. ``floor``, and
    ``mpc`` in ``max_endurance`` mode until its first plan (whose QoS and path it is
    anyway): every QoS at the minimum value, tunables at their least-power bound.
    """
    m = mission
    qos_names = m.payload.qos_names()
    settings = rule.settings
    if settings is Settings.MAXIMUM:
        return {name: m.bound(stage, name).max for name in qos_names}, {}
    if not (settings is Settings.FLOOR or (
            settings is Settings.FLOOR_UNTIL_PLANNED_FOR_ENDURANCE and not planned
            and m.objective.mode is PlannerMode.MAX_ENDURANCE)):
        return {}, {}
    qos: dict[str, float] = {}
    for name in qos_names:
        b = m.bound(stage, name)
        qos[name] = b.min if m.objective.weights.get(name, 1.0) >= 0 else b.max
    tee: dict[str, float] = {}
    path = m.paths[stage.path]
    for t in path.tunables:
        name = f"{path.name}.{t.name}"
        b = m.bound(stage, name)
        if t.energy_w_per_unit:
            tee[name] = b.min if t.energy_w_per_unit > 0 else b.max
    return qos, tee


#: the greedy baseline's MPC horizon (the draft planned QoS over 6 s)
GREEDY_HORIZON_S = 6.0
#: the greedy baseline's path-parameter notch, as a fraction of each tunable's range
GREEDY_NOTCH = 0.1


@dataclass(frozen=True, slots=True, eq=False)
class GreedyStep:
    """The greedy baseline's decision: new tunable targets and QoS, by dotted name, and
    the one-step plan they came from."""

    tee_target: dict[str, float]
    qos: dict[str, float]
    plan: Plan


def greedy_step(mission: Mission, stage: StageSpec, inputs: PlanInputs, *,
                request: PlanRequest, tee_target: Mapping[str, float], compute_power_w: float,
                cache: PlanCache) -> GreedyStep:
    """The greedy baseline's planning step (the draft's scheme): the flown path's tunables
    one notch towards less (or more) power by a drain-time check, and the QoS by a one-step
    MPC over the next few seconds on the proportional share of the energy. ``request`` is
    the full problem at ``inputs``, whose QoS bounds, tables and values now it borrows."""
    m = mission
    remaining = sum(d for _, d in inputs.stages)
    est = inputs.estimate
    available = inputs.usable_j - m.battery.reserve_j
    power = est.flight_power_w + compute_power_w
    drain_s = available / max(power, 1.0)
    # path parameters: one notch towards less (or more) power by the drain-time check
    direction = -1.0 if drain_s < remaining else (1.0 if drain_s > 1.1 * remaining else 0.0)
    path = m.paths[stage.path]
    targets: dict[str, float] = {}
    for t in path.tunables:
        if not t.energy_w_per_unit:
            continue
        name = f"{path.name}.{t.name}"
        b = m.bound(stage, name)
        notch = GREEDY_NOTCH * (b.max - b.min)
        cheaper = -math.copysign(1.0, t.energy_w_per_unit)
        targets[name] = float(np.clip(
            tee_target[name] + direction * cheaper * notch, b.min, b.max))
    # QoS: a one-step MPC over the next few seconds on the proportional energy share
    full = request.problem
    share = available * GREEDY_HORIZON_S / max(remaining, GREEDY_HORIZON_S)
    energy, _ = est.predict_steps(GREEDY_HORIZON_S, 1)
    tee_now = full.tee_now
    short = PlanningProblem(
        step_s=np.array([GREEDY_HORIZON_S]),
        qos=dataclasses.replace(full.qos, lower=full.qos.lower[:1], upper=full.qos.upper[:1]),
        tee=dataclasses.replace(full.tee, lower=full.tee.lower[:1] * 0 + (
            tee_now if tee_now is not None else full.tee.nominal),
            upper=full.tee.upper[:1] * 0 + (
                tee_now if tee_now is not None else full.tee.nominal),
            flown=None if full.tee.flown is None else full.tee.flown[:1]),
        flight_energy_j=np.maximum(energy, 0.0), cumulative_std_j=np.zeros(1),
        usable_energy_j=m.battery.reserve_j + share, reserve_j=m.battery.reserve_j,
        z_alpha=0.0, power_tables=full.power_tables, change_penalty=0.0,
        qos_now=full.qos_now, tee_now=tee_now, time_limit_s=m.planner.time_limit_s)
    p = plan(short, cache)
    return GreedyStep(tee_target=targets,
                      qos={name: float(p.qos[0, j])
                           for j, name in enumerate(m.payload.qos_names())},
                      plan=p)

"""The policies a :class:`~emplan_mav.core.engine.MissionEngine` can fly, in one table.

``mpc`` is the product; the others are evaluation baselines flown beside it by
``emplan-mav sim`` and ``campaign``. Every question the engine, the daemon or the lab asks of
a policy is a field of its :class:`PolicyRule`: no policy name is compared anywhere else.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Literal, get_args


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

"""What the engine keeps of its planning between two plans (pure).

:class:`PlanKeeper` holds the plan in force (:class:`~emplan_mav.core.planning.AdoptedPlan`),
the vehicle time from which the next plan is due, the late or failed solves in a row, and
the reserve guard's count. It decides what a plan, or its absence, does to those; the
engine (:class:`~emplan_mav.core.engine.MissionEngine`) applies what follows to the stage,
the QoS and the tunables, which are its own:

* :meth:`PlanKeeper.adopt`: a plan solved for a request is in force from now; its events;
* :meth:`PlanKeeper.failed`: no plan this period; the previous one flies on, shifted, or
  after ``MAX_PLAN_FAILURES`` in a row none does, and the engine flies the minimum-energy
  QoS;
* :meth:`PlanKeeper.guard_shortfall_j`: the reserve guard's verdict on a request
  (docs/algorithm.md §3).
"""

from __future__ import annotations

import math

from emplan_mav.core.events import Event, PlanFallback, PlanInfeasible
from emplan_mav.core.planner.fly_fraction import recourse_shortfall_j
from emplan_mav.core.planner.problem import Plan, PlanStatus
from emplan_mav.core.planning import AdoptedPlan, PlanRequest, ReserveGuard

#: more than this many consecutive late/failed solves: fall back to the minimum-energy plan
MAX_PLAN_FAILURES = 3


class PlanKeeper:
    """The plan in force and the planning schedule; see the module docstring."""

    def __init__(self) -> None:
        #: the plan in force (None: none)
        self.adopted: AdoptedPlan | None = None
        #: the vehicle time from which the next plan is due
        self.next_plan_t_s = -math.inf
        #: late or failed solves in a row
        self.failures = 0
        self._guard = ReserveGuard()

    @property
    def plan(self) -> Plan | None:
        """The plan in force (None: none)."""
        return None if self.adopted is None else self.adopted.plan

    def due_at(self, t_s: float) -> None:
        """The next plan is due from ``t_s`` (at once: a start, a new stage, a swap; a
        restored checkpoint's ``-inf``; a greedy step's next period)."""
        self.next_plan_t_s = t_s

    def drop(self) -> None:
        """No plan in force (another mission)."""
        self.adopted = None

    def shift(self, delta_s: float) -> None:
        """The vehicle clock restarted: every time kept moves by ``delta_s``."""
        self.next_plan_t_s += delta_s
        if self.adopted is not None:
            self.adopted = self.adopted.shifted(delta_s)

    def adopt(self, t_s: float, request: PlanRequest, plan: Plan, *, cut_s: float | None,
              epoch_s: float, period_s: float) -> list[Event]:
        """``plan``, solved for ``request``, is in force from ``t_s``; it ends the request's
        first stage ``cut_s`` after the request's time (None: it does not). ``epoch_s`` is
        the clock's total shift by restarts now: the request's times move by what it
        shifted since the request was built. The next plan is due a ``period_s`` on."""
        self.next_plan_t_s = t_s + period_s
        self.failures = 0
        self.adopted = AdoptedPlan(plan, request.t_s + (epoch_s - request.epoch_s),
                                   request.edges_s, request.tee_names, cut_s,
                                   None if cut_s is None else request.stage_of[0].name)
        if plan.status is PlanStatus.INFEASIBLE_MIN_PLAN:
            return [PlanInfeasible(t_s, plan.shortfall_j)]
        if plan.status in (PlanStatus.PREVIOUS_SHIFTED, PlanStatus.FAILED_MIN_PLAN):
            return [PlanFallback(t_s, 0, plan.message or plan.status.value)]
        return []

    def failed(self, t_s: float, *, period_s: float) -> tuple[PlanFallback, bool]:
        """No plan at ``t_s`` (a late or failed solve, or no problem): the event, and
        whether the minimum-energy QoS is to be flown (after ``MAX_PLAN_FAILURES`` in a
        row, or with no plan to shift; the plan in force is then dropped)."""
        self.next_plan_t_s = t_s + period_s
        self.failures += 1
        if self.adopted is not None and self.failures < MAX_PLAN_FAILURES:
            return PlanFallback(t_s, self.failures,
                                "late or failed solve: previous plan shifted"), False
        self.adopted = None
        return PlanFallback(t_s, self.failures,
                            "repeated planner failure: minimum-energy QoS"), True

    def guard_shortfall_j(self, request: PlanRequest) -> float | None:
        """The reserve guard on ``request``: the shortfall of flying its recourse window at
        least energy, then the landing (:func:`recourse_shortfall_j`, solver-free), when it
        has persisted over ``GUARD_CONFIRMATIONS`` instants in a row and the stage must
        end now; None otherwise."""
        short_j = recourse_shortfall_j(request.problem)
        return short_j if self._guard.confirmed(short_j) else None

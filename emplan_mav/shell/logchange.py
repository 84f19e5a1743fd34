"""Logging what changes, once: the QoS in force and conditions that last (a spell).

The daemon decides nothing here; these helpers only decide what is worth a log line.

* :class:`QosChangeLog`: the QoS the daemon publishes, logged when a value changes, with the
  reason of the change (a stage's start, the reserve guard, the infeasible fallback, a plan
  whose room for QoS fell or rose, …), never again while it stays.
* :class:`Spell`: a condition that holds over many planning periods (e.g. "not even the
  minimum-energy plan fits"), logged once when it starts, again when its meaning changes (the
  stage, or an amount moved by more than a tolerance from the one last logged) and once when
  it ends.
* :func:`plan_energy` and :func:`plan_reason`: the energy figures of a planning problem and
  the sentence that says why its plan moved the QoS.

All of it is pure (no clock, no I/O): the daemon logs what these return.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

import numpy as np

from emplan_mav.core.planner.problem import PlanningProblem

#: QoS values closer than this (relative) are the same value (as the sinks compare)
SAME_REL = 1e-4


def _same(a: float, b: float) -> bool:
    if not (math.isfinite(a) and math.isfinite(b)):
        return (math.isnan(a) and math.isnan(b)) or a == b
    return abs(a - b) <= SAME_REL * max(1.0, abs(a))


@dataclass(frozen=True, slots=True)
class QosChange:
    """The QoS values that changed: ``previous`` (None at the first publication) → ``current``."""

    previous: dict[str, float] | None
    current: dict[str, float]
    reason: str

    def extra(self) -> dict[str, object]:
        return {"qos": self.current, "previous": self.previous, "reason": self.reason}


class QosChangeLog:
    """The QoS last logged; :meth:`step` returns a :class:`QosChange` when a value differs."""

    def __init__(self) -> None:
        self._last: dict[str, float] | None = None

    def step(self, qos: dict[str, float], reason: str) -> QosChange | None:
        last = self._last
        if last is not None and qos.keys() == last.keys() and all(
                _same(last[k], v) for k, v in qos.items()):
            return None
        if last is None:
            changed = dict(qos)
            before = None
        else:
            changed = {k: v for k, v in qos.items() if k not in last or not _same(last[k], v)}
            before = {k: last[k] for k in changed if k in last}
        self._last = dict(qos)
        return QosChange(before, changed, reason)

    def forget(self) -> None:
        """A new mission or flight: the next publication is logged whole."""
        self._last = None


class Transition(Enum):
    STARTED = "started"
    CHANGED = "changed"
    ENDED = "ended"


class Spell:
    """A lasting condition, logged at its start, when its meaning changes, and at its end.

    :meth:`step` takes the condition's meaning (``None``: it does not hold), e.g. the stage
    it holds in, and an amount (e.g. the shortfall, J); the meaning changes when ``key``
    differs from the one last logged or ``amount`` moved from the one last logged by more
    than ``tolerance`` (absolute) and ``rel_tolerance`` (relative to the larger) together:
    a hysteresis on the log, not on the condition.
    """

    def __init__(self, *, tolerance: float = 0.0, rel_tolerance: float = 0.0) -> None:
        self.tolerance = tolerance
        self.rel_tolerance = rel_tolerance
        self.key: str | None = None
        self.amount = 0.0
        self.repeats = 0  # steps since the last transition in which the condition held

    @property
    def active(self) -> bool:
        return self.key is not None

    def step(self, key: str | None, amount: float = 0.0) -> Transition | None:
        if key is None:
            if self.key is None:
                return None
            self.key = None
            return Transition.ENDED
        if self.key is None:
            self.key, self.amount, self.repeats = key, amount, 0
            return Transition.STARTED
        moved = abs(amount - self.amount)
        if key != self.key or (moved > self.tolerance
                               and moved > self.rel_tolerance * max(abs(amount),
                                                                    abs(self.amount))):
            self.key, self.amount, self.repeats = key, amount, 0
            return Transition.CHANGED
        self.repeats += 1
        return None


@dataclass(frozen=True, slots=True)
class PlanEnergy:
    """A planning problem's energy figures (J), to the end of its horizon.

    ``confidence_margin_j`` is what the planner keeps back at the end of the mission against
    the uncertainty of the usable energy and of the flight energy: usable − reserve − budget,
    where the budget is the problem's mean-row budget when a stage may be cut (z·σ of the
    continuation and the usable energy), else its ``budget_j`` at its last step (z·σ, or the
    capacity floor's bound when it is the larger). ``room_j`` is what the budget leaves for the
    payload and the path's tunables once the predicted flight energy is paid.
    """

    usable_j: float
    reserve_j: float
    budget_j: float
    flight_j: float

    @property
    def confidence_margin_j(self) -> float:
        return self.usable_j - self.reserve_j - self.budget_j

    @property
    def room_j(self) -> float:
        return self.budget_j - self.flight_j


def plan_energy(problem: PlanningProblem) -> PlanEnergy:
    return PlanEnergy(usable_j=float(problem.usable_energy_j), reserve_j=float(problem.reserve_j),
                      budget_j=float(problem.mean_budget_j if problem.cut_form
                                     else problem.budget_j[-1]),
                      flight_j=float(np.sum(problem.flight_energy_j)))


def _wh(j: float) -> str:
    return f"{j / 3600.0:+.2f} Wh"


def plan_reason(status: str, now: PlanEnergy, before: PlanEnergy | None) -> str:
    """Why a plan of ``status`` moved the QoS, from its problem's energy and the previous
    plan's (``before``; None for the flight's first plan)."""
    if status == "infeasible_min_plan":
        return ("infeasible: not even the minimum-energy plan fits (with a stage that may "
                "be cut: flying on does not), minimum-energy plan flown")
    if status in ("previous_shifted", "failed_min_plan"):
        return f"planner fallback ({status})"
    if before is None:
        return f"first plan ({status}): room for QoS {now.room_j / 3600.0:.2f} Wh"
    d = now.room_j - before.room_j
    verb = "fell" if d < 0 else "rose"
    return (f"plan ({status}): room for QoS {verb} {abs(d) / 3600.0:.2f} Wh to "
            f"{now.room_j / 3600.0:.2f} Wh (usable {_wh(now.usable_j - before.usable_j)}, "
            f"flight to the end {_wh(now.flight_j - before.flight_j)}, confidence margin "
            f"{_wh(now.confidence_margin_j - before.confidence_margin_j)})")

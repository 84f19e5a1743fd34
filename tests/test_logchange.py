"""What changes is logged once (emplan_mav/shell/logchange.py): pure units on the helpers."""

from __future__ import annotations

import numpy as np
import pytest

from emplan_mav.core.planner.problem import PlanningProblem, QosVariables, TeeVariables
from emplan_mav.shell.logchange import (
    PlanEnergy,
    QosChangeLog,
    Spell,
    Transition,
    plan_energy,
    plan_reason,
)


def test_a_qos_change_is_logged_once_with_its_reason() -> None:
    q = QosChangeLog()
    first = q.step({"det.fps": 10.0, "det.res": 1.0}, "mission start")
    assert first is not None
    assert first.previous is None
    assert first.reason == "mission start"
    # the same values again, published at every planning period: nothing to log
    for _ in range(5):
        assert q.step({"det.fps": 10.0, "det.res": 1.0}, "plan (optimal)") is None
    change = q.step({"det.fps": 9.0, "det.res": 1.0}, "plan: room for QoS fell")
    assert change is not None
    assert change.previous == {"det.fps": 10.0}
    assert change.current == {"det.fps": 9.0}
    assert change.extra()["reason"] == "plan: room for QoS fell"
    assert q.step({"det.fps": 9.0 + 1e-6, "det.res": 1.0}, "x") is None  # the sinks' _same
    q.forget()
    again = q.step({"det.fps": 9.0, "det.res": 1.0}, "mission swapped: b")
    assert again is not None
    assert again.previous is None


def test_the_flapping_frame_rate_gives_one_line_per_change() -> None:
    """10→9→7→6→10→8, each held over several planning periods: six lines, not one a period."""
    q = QosChangeLog()
    lines = [c for fps in (10, 10, 9, 9, 9, 7, 6, 6, 10, 10, 8, 8)
             if (c := q.step({"det.fps": float(fps)}, "r")) is not None]
    assert [c.current["det.fps"] for c in lines] == [10, 9, 7, 6, 10, 8]


def test_a_spell_is_logged_at_its_start_change_of_meaning_and_end() -> None:
    s = Spell(tolerance=1800.0, rel_tolerance=0.5)
    assert s.step(None) is None
    assert s.step("survey", 3000.0) is Transition.STARTED
    # 135 planning periods of the same condition: nothing more, the shortfall wandering
    assert all(s.step("survey", 3000.0 + 500.0 * np.sin(k)) is None for k in range(135))
    assert s.repeats == 135
    assert s.step("survey", 4000.0) is None  # moved 1000 J: under the 1800 J tolerance
    assert s.step("survey", 9000.0) is Transition.CHANGED  # 6000 J and twice the logged one
    assert s.step("landing", 9000.0) is Transition.CHANGED  # another stage
    assert s.step(None) is Transition.ENDED
    assert not s.active
    assert s.step("landing", 100.0) is Transition.STARTED


def test_a_spell_needs_both_tolerances_to_log_a_change() -> None:
    s = Spell(tolerance=1800.0, rel_tolerance=0.5)
    s.step("survey", 100_000.0)
    assert s.step("survey", 120_000.0) is None  # 20 kJ but 17 % of it
    assert s.step("survey", 250_000.0) is Transition.CHANGED


def _problem(usable_j: float, flight_j: float, std_j: float) -> PlanningProblem:
    n = 3
    qos = QosVariables(("det.fps",), ("det",), np.full((n, 1), 2.0), np.full((n, 1), 10.0),
                       np.array([1.0]), (True,), np.array([1.0]))
    tee = TeeVariables((), np.zeros((n, 0)), np.zeros((n, 0)), np.zeros(0), np.zeros(0),
                       np.zeros(0), np.zeros(0))
    return PlanningProblem(step_s=np.full(n, 30.0), qos=qos, tee=tee,
                           flight_energy_j=np.full(n, flight_j / n),
                           cumulative_std_j=np.linspace(std_j / 3, std_j, n),
                           usable_energy_j=usable_j, reserve_j=10_000.0, z_alpha=2.0)


def test_plan_energy_is_the_problems_budget_at_its_end() -> None:
    e = plan_energy(_problem(100_000.0, 60_000.0, 1_000.0))
    assert e.confidence_margin_j == pytest.approx(2_000.0)  # z·σ at the last step
    assert e.budget_j == pytest.approx(100_000.0 - 10_000.0 - 2_000.0)
    assert e.room_j == pytest.approx(88_000.0 - 60_000.0)


def test_plan_reason_says_what_moved_the_room_for_qos() -> None:
    before = PlanEnergy(usable_j=100_000.0, reserve_j=10_000.0, budget_j=88_000.0,
                        flight_j=60_000.0)
    now = PlanEnergy(usable_j=99_000.0, reserve_j=10_000.0, budget_j=86_200.0,
                     flight_j=59_000.0)
    r = plan_reason("optimal", now, before)
    assert r.startswith("plan (optimal): room for QoS fell 0.22 Wh to 7.56 Wh")
    assert "usable -0.28 Wh" in r
    assert "flight to the end -0.28 Wh" in r
    assert "confidence margin +0.22 Wh" in r
    assert "rose" in plan_reason("optimal", before, now)
    assert plan_reason("infeasible_min_plan", now, before).startswith("infeasible")
    assert plan_reason("previous_shifted", now, before) == "planner fallback (previous_shifted)"
    assert plan_reason("optimal", now, None).startswith("first plan")

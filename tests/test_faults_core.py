"""Battery-telemetry faults at the core (issue 9): pure, fast, seeded.

Two engines fly the same synthetic battery (agriculture mission, 10 Hz, a steady 110 W
± 1 W noise, Rint cell model with the mission's own OCV table; steady, because the usable
energy depends on the instantaneous current, ~0.9 kJ per A here, so a power pattern would
compare unlike moments): one gets the true
telemetry, the other the same telemetry with a fault (dropout, stuck readings, current or
voltage spikes, an energy_consumed reset, a vehicle clock restart). At the same vehicle
time both build their planning problem; under a fault the problem must be at least as
conservative as without it: every step's tightened budget (``PlanningProblem.budget_j``,
usable − reserve − z·sigma) no higher; where the fault hides information the uncertainty
(``sigma_j``) must also be no smaller.

Where the core is not conservative the test is ``xfail(strict=True)`` with the reason and
the figures measured here, so a fix turns it into a failure that asks for the mark to go.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import numpy as np
import pytest

from emplan_mav.core.assembly import battery_params
from emplan_mav.core.energy.battery import BatteryEstimator
from emplan_mav.core.energy.estimator import UpdateOutcome
from emplan_mav.core.engine import MissionEngine
from emplan_mav.core.mission import Mission, parse_mission
from emplan_mav.core.planner.problem import PlanningProblem
from emplan_mav.core.records import BatteryRecord

REPO = Path(__file__).resolve().parents[1]
DT_S = 0.1
T_FAULT_S = 150.0  # after the estimator's 120 s learning window
FAULT_S = 40.0
QUERIES_S = (T_FAULT_S + 0.1, T_FAULT_S + 20.0, T_FAULT_S + FAULT_S + 1.0)
SPIKE_EVERY_S = 2.0


@cache
def _mission() -> Mission:
    return parse_mission((REPO / "missions" / "agriculture.yaml").read_text(), source="test")


class Truth:
    """Pack at 95 % with the mission's OCV and resistance; a steady power draw."""

    def __init__(self, seed: int, power_w: float = 110.0) -> None:
        self.bp = battery_params(_mission().battery)
        self.power_w = power_w
        self.rng = np.random.default_rng(seed)
        self.soc = 0.95
        self.energy_j = 0.0
        self.mah = 0.0

    def step(self, t_s: float) -> tuple[float, float]:
        del t_s
        p = self.power_w + 1.0 * float(self.rng.standard_normal())
        ocv = self.bp.ocv_v(self.soc)
        r = self.bp.r_internal_ohm
        i = (ocv - math.sqrt(ocv * ocv - 4.0 * r * p)) / (2.0 * r)  # V·I = p, V = OCV − I·R
        v = ocv - i * r
        self.soc -= (p + i * i * r) * DT_S / self.bp.capacity_j
        self.energy_j += p * DT_S
        self.mah += i * DT_S / 3.6
        return v, i


@dataclass(frozen=True)
class Pair:
    clean: PlanningProblem
    faulty: PlanningProblem
    engine: MissionEngine


def _record(t: float, v: float, i: float, energy_j: float, mah: float) -> BatteryRecord:
    # ArduPilot: energy_consumed in hJ (100 J), current_consumed in whole mAh
    return BatteryRecord(t, v, i, current_consumed_mah=float(math.floor(mah)),
                         energy_consumed_j=math.floor(energy_j / 100.0) * 100.0)


def _fly(fault: str, query_s: float, seed: int = 1) -> Pair:
    return _flight(fault, seed)[query_s]


@cache
def _flight(fault: str, seed: int = 1) -> dict[float, Pair]:
    """Both engines to the last of ``QUERIES_S``, their problems at each; the fault acts
    over [T_FAULT_S, T_FAULT_S + FAULT_S)."""
    truth = Truth(seed)
    clean = MissionEngine(_mission())
    faulty = MissionEngine(_mission())
    clean.activate(0.0)
    faulty.activate(0.0)
    stuck: tuple[float, float] | None = None
    base = (0.0, 0.0)
    out: dict[float, Pair] = {}
    for k in range(round(QUERIES_S[-1] / DT_S) + 1):
        t = round(k * DT_S, 6)
        v, i = truth.step(t)
        clean.on_battery(_record(t, v, i, truth.energy_j, truth.mah))
        during = T_FAULT_S <= t < T_FAULT_S + FAULT_S
        spike = during and math.isclose((t - T_FAULT_S) % SPIKE_EVERY_S, 0.0, abs_tol=1e-6)
        if fault == "reset" and math.isclose(t, T_FAULT_S):
            base = (truth.energy_j, truth.mah)  # the autopilot rebooted: counters from 0
        if fault == "stuck" and during:
            stuck = stuck or (v, i)
            v, i = stuck
        if fault == "current_spikes" and spike:
            i += 80.0
        if fault == "voltage_spikes" and spike:
            v += 3.0
        if not (fault == "dropout" and during):
            faulty.on_battery(_record(t, v, i, truth.energy_j - base[0], truth.mah - base[1]))
        for q in QUERIES_S:
            if math.isclose(t, q):
                out[q] = Pair(clean.make_problem(q), faulty.make_problem(q), faulty)
    assert len(out) == len(QUERIES_S)
    return out


def _conservative(p: Pair, *, sigma: bool = False, tol_j: float = 0.0,
                  sigma_tol_j: float = 0.0) -> tuple[bool, str]:
    db = p.faulty.budget_j - p.clean.budget_j - tol_j
    ds = p.faulty.sigma_j - p.clean.sigma_j + sigma_tol_j
    msg = (f"budget higher by up to {db.max():.0f} J, sigma lower by up to {-ds.min():.0f} J "
           f"(usable {p.faulty.usable_energy_j - p.clean.usable_energy_j:+.0f} J)")
    return bool(db.max() <= 0.0 and (not sigma or ds.min() >= 0.0)), msg


def _assert_conservative(p: Pair, *, sigma: bool = False, tol_j: float = 0.0,
                         sigma_tol_j: float = 0.0) -> None:
    assert p.faulty.n_steps == p.clean.n_steps
    ok, msg = _conservative(p, sigma=sigma, tol_j=tol_j, sigma_tol_j=sigma_tol_j)
    assert ok, msg


# ----------------------------------------------------------------------------- no fault


def test_the_pair_agrees_without_a_fault() -> None:
    p = _fly("none", QUERIES_S[1])
    np.testing.assert_array_equal(p.faulty.budget_j, p.clean.budget_j)
    assert _conservative(p)[0]
    # the check can fail: two different flights are not both conservative w.r.t. each other
    other = _fly("none", QUERIES_S[1], seed=2).clean
    assert not (_conservative(Pair(p.clean, other, p.engine))[0]
                and _conservative(Pair(other, p.clean, p.engine))[0])


# ----------------------------------------------------------------------------- dropout


def test_dropout_counts_a_gap_and_widens_sigma_after_it() -> None:
    p = _fly("dropout", QUERIES_S[2])
    counters = p.engine.estimator.estimate(QUERIES_S[2]).counters
    assert counters.gaps == 1
    ds = p.faulty.sigma_j - p.clean.sigma_j
    assert ds.min() > 0.0
    assert ds[-1] > 10.0  # 1 s after 40 s unobserved (tens of J wider at the mission end)


def test_dropout_end_of_mission_budget_is_tighter_during_the_dropout() -> None:
    p = _fly("dropout", QUERIES_S[1])
    assert p.faulty.budget_j[-1] < p.clean.budget_j[-1] - 100.0
    assert p.faulty.sigma_j[-1] > p.clean.sigma_j[-1] + 100.0


#: what 40 s of samples the fault hid move the fault-free filter's estimate by: about a
#: joule each either way (test_voltage_spikes_are_conservative), √400 ≈ 20 J. Measured
#: over seeds 1–6 at QUERIES_S[1:], the faulty budget is at most 9.3 J above the
#: fault-free one after a dropout or a stuck monitor; the faults these tests are for
#: moved it by hundreds of joules (the stuck monitor ungated, the gap re-taken at a new
#: rate, a counter's 100 J step at the dropout's start)
HIDDEN_SAMPLES_J = 25.0


def test_dropout_every_step_is_conservative() -> None:
    # σ within 1 J of the clean one's at least (of 14.7 kJ): the battery's σ is linearised
    # at the estimate, and the table error's share at the cut-off (φ(s_cut)/slope, issue
    # 29 item 6) moves with it: 0.18 J lower on one step, 1.2 kJ higher at most
    _assert_conservative(_fly("dropout", QUERIES_S[1]), sigma=True, sigma_tol_j=1.0)
    _assert_conservative(_fly("dropout", QUERIES_S[2]), sigma=True, sigma_tol_j=1.0,
                         tol_j=HIDDEN_SAMPLES_J)


def test_a_model_that_changes_during_a_dropout_never_gives_energy_back() -> None:
    # The SITL's stuck-monitor flight: the flight-power model re-learnt its noise inside the
    # gap, its power at the last sample fell, and the whole gap's draw was re-taken at the
    # new rate, so the usable energy rose while nothing was measured. Now each
    # slice of the gap is taken off at the model of its time.
    def engine(power_w: float) -> MissionEngine:
        truth, e = Truth(1, power_w), MissionEngine(_mission())
        e.activate(0.0)
        for k in range(round(T_FAULT_S / DT_S)):
            t = round(k * DT_S, 6)
            v, i = truth.step(t)
            e.on_battery(_record(t, v, i, truth.energy_j, truth.mah))
        return e

    e, lighter = engine(110.0), engine(30.0)  # battery power, the payload's included
    t0 = T_FAULT_S - DT_S  # the last sample
    at_sample = e.make_problem(t0).usable_energy_j
    mid = e.make_problem(t0 + 10.0).usable_energy_j
    assert at_sample - mid == pytest.approx(10.0 * 110.0, rel=0.02)
    e.estimator = lighter.estimator  # the model now says ~30 W at the last sample
    after = e.make_problem(t0 + 20.0).usable_energy_j
    assert mid - after == pytest.approx(10.0 * 30.0, rel=0.05)
    # re-taking the whole gap at the new rate would have given ~0.5 kJ back
    assert at_sample - 20.0 * 30.0 > mid + 400.0


# ----------------------------------------------------------------------------- stuck


def test_stuck_reading_widens_sigma() -> None:
    # A frozen monitor is a dropout from its first repeat (FrozenReadingGate): without the
    # gate the filters grew confident on the frozen value (sigma ~5 J below the fault-free
    # one 20 s in) and the budget was ~240 J above it 1 s after the fault.
    _assert_conservative(_fly("stuck", QUERIES_S[1]), sigma=True)
    p = _fly("stuck", QUERIES_S[2])
    _assert_conservative(p, sigma=True, tol_j=HIDDEN_SAMPLES_J)
    gate = p.engine.frozen_gate  # the engine as it is at the end of the flight
    assert gate.stuck_events == 1
    assert not gate.frozen
    assert gate.dropped >= (FAULT_S - gate.hold_s) / DT_S


# ----------------------------------------------------------------------------- spikes


def test_current_spikes_are_gated_by_the_energy_estimator() -> None:
    p = _fly("current_spikes", QUERIES_S[2])
    c = p.engine.estimator.estimate(QUERIES_S[2]).counters
    assert c.rejected_gate >= FAULT_S / SPIKE_EVERY_S
    assert c.readmitted == 0


def test_current_spike_is_conservative() -> None:
    _assert_conservative(_fly("current_spikes", QUERIES_S[1]))


def test_single_current_spike_does_not_empty_the_battery() -> None:
    # Ungated, one 80 A sample put the cut-off SoC above full: usable ~220 kJ -> ~0.
    p = _fly("current_spikes", QUERIES_S[1])  # the last sample is a spike
    assert p.faulty.usable_energy_j > 0.9 * p.clean.usable_energy_j
    b = p.engine._battery_state
    assert b is not None
    assert b.current_gated >= FAULT_S / 2 / SPIKE_EVERY_S


def test_voltage_spikes_are_conservative() -> None:
    # Ungated, +3 V spikes pulled the SoC up: the budget was ~100 J above the fault-free one.
    # Gated, each spike is a missing voltage sample: the fault-free filter used one more
    # sample, which moves its estimate by about a joule either way (of 274 kJ), hence 5 J.
    p = _fly("voltage_spikes", QUERIES_S[1])
    _assert_conservative(p, tol_j=5.0)
    b = p.engine._battery_state
    assert b is not None
    assert b.voltage_gated >= FAULT_S / 2 / SPIKE_EVERY_S
    _assert_conservative(_fly("voltage_spikes", QUERIES_S[2]), tol_j=5.0)


# ----------------------------------------------------------------------------- reset


def test_energy_counter_reset_is_detected_and_widens_the_battery_std() -> None:
    p = _fly("reset", QUERIES_S[0])
    assert p.engine._battery_state is not None
    assert p.engine._battery_state.resets == 1
    assert p.faulty.battery_std_j > p.clean.battery_std_j + 30.0
    # the consumed count goes on from where it was (no jump of the used energy)
    assert abs(p.faulty.usable_energy_j - p.clean.usable_energy_j) < 200.0


def test_energy_counter_reset_is_conservative() -> None:
    _assert_conservative(_fly("reset", QUERIES_S[1]), sigma=True)


def test_battery_estimator_reset_detection_direct() -> None:
    """The battery estimator alone: a counter drop is a reset, a small jitter is not."""
    est = BatteryEstimator(battery_params(_mission().battery))
    truth = Truth(3)
    std, soc_std = [], []
    for k in range(600):
        t = k * DT_S
        v, i = truth.step(t)
        e = truth.energy_j if k < 300 else truth.energy_j - 20_000.0
        st = est.update(_record(t, v, i, e, truth.mah))
        std.append(st.usable_std_j)
        soc_std.append(st.soc_std)
    assert st.resets == 1
    # less certain at the reset (the same record's voltage already pulls s back part way)
    assert std[300] > std[299]
    # (by 1.9 %: 2 % or more while the table's error was a process in time, before the
    # same record's voltage, now read on the curve as learnt, pulled it back)
    assert soc_std[300] > 1.01 * soc_std[299]


# ----------------------------------------------------------------------------- reboot clock


def _rebooted_engine() -> tuple[MissionEngine, float]:
    """150 s of flight, an autopilot reboot (3 s down), then 30 s on the new clock."""
    truth = Truth(1)
    e = MissionEngine(_mission())
    e.activate(0.0)
    for k in range(1501):
        t = k * DT_S
        v, i = truth.step(t)
        e.on_battery(_record(t, v, i, truth.energy_j, truth.mah))
        if e.planning_due(t):
            e.plan_failed(t)
    base = (truth.energy_j, truth.mah)
    tb = 0.0
    for k in range(1, 301):
        tb = 3.0 + k * DT_S
        v, i = truth.step(153.0 + tb)
        e.on_battery(_record(tb, v, i, truth.energy_j - base[0], truth.mah - base[1]))
    return e, tb


def test_vehicle_clock_restart_is_seen_by_both_estimators() -> None:
    e, tb = _rebooted_engine()
    assert e.estimator.estimate(tb).counters.clock_resets == 1
    assert e._battery_state is not None
    assert e._battery_state.resets == 1
    outcome = e.estimator.update(tb + 0.1, 120.0, e.compute_power_w())
    assert outcome in (UpdateOutcome.ACCEPTED, UpdateOutcome.REJECTED_GATE)


def test_engine_keeps_planning_after_a_vehicle_clock_restart() -> None:
    e, tb = _rebooted_engine()
    assert e.planning_due(tb)
    remaining = sum(d for _, d in e._remaining_stage_times_s(tb))
    assert remaining < 1800.0 - 150.0 + 60.0

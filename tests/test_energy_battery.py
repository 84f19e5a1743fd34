"""Battery: energy counting + OCV fusion, voltage sag at cut-off, counter resets."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from emplan_mav.core.energy.battery import (
    BatteryEstimator,
    BatteryParams,
    BatteryState,
)
from emplan_mav.core.energy.frozen_gate import FrozenReadingGate
from emplan_mav.core.records import BatteryRecord

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
FLIGHT = (SHARED / "reference-data/energy-planning-paper/data/flightsw1/"
          "uav_2020-09-10-1253_HEID-0162_battery_status_0.csv")

PACK = BatteryParams(capacity_j=200_000.0, cell_count=4, cutoff_v=13.6, r_internal_ohm=0.05)


def rec(t: float, v: float | None, i: float | None, e: float | None = None,
        mah: float | None = None) -> BatteryRecord:
    return BatteryRecord(t_s=t, voltage_v=v, current_a=i, energy_consumed_j=e,
                         current_consumed_mah=mah)


def test_full_pack_at_rest() -> None:
    b = BatteryEstimator(PACK)
    s = b.update(rec(0.0, 16.8, 0.0, 0.0))
    assert s.soc == pytest.approx(1.0, abs=1e-6)
    assert s.ocv_v == pytest.approx(16.8)
    # at rest the cut-off is reached at OCV = 13.6 V = 3.4 V/cell → s_cut = 0.025
    assert s.cutoff_soc == pytest.approx(0.025, abs=1e-6)
    assert s.usable_energy_j == pytest.approx(0.975 * 200_000.0, rel=1e-6)
    assert 0 < s.usable_std_j < 0.1 * s.usable_energy_j


def test_energy_counting_and_voltage_sag() -> None:
    b = BatteryEstimator(PACK)
    b.update(rec(0.0, 16.8, 0.0, 0.0))
    # draw 50 kJ (a quarter) at 10 A; voltage consistent with OCV(0.75) − I·R
    ocv = PACK.ocv_v(0.75)
    s = b.update(rec(600.0, ocv - 10 * 0.05, 10.0, 50_000.0))
    # the counter is floored (hJ): after a gap, what was drawn past it is somewhere in the
    # step, and its middle is counted (BatteryEstimator._ticked)
    assert s.consumed_j == pytest.approx(50_000.0 + 50.0)
    assert s.soc == pytest.approx(0.75, abs=0.01)
    # more current → higher cut-off SoC → less usable energy (sag and I²R loss)
    low = BatteryEstimator(PACK)
    low.update(rec(0.0, 16.8, 0.0, 0.0))
    s_low = low.update(rec(600.0, ocv - 2 * 0.05, 2.0, 50_000.0))
    assert s.cutoff_soc > s_low.cutoff_soc
    assert s.usable_energy_j < s_low.usable_energy_j
    assert s.resistance_ohm == pytest.approx(0.05, rel=0.1)  # learnt, from its prior
    assert s.loaded_voltage_v == pytest.approx(s.ocv_v - 10.0 * s.resistance_ohm)


def _cruise(b: BatteryEstimator, t0: float, n: int, i: float = 8.0, soc: float = 0.8,
            dt: float = 0.1) -> float:
    """Feed ``n`` consistent samples at ``i`` A (no counter: SoC stays); return the time."""
    t = t0
    for k in range(n):
        b.update(rec(t, PACK.ocv_v(soc) - i * PACK.r_internal_ohm + 0.01 * (k % 3 - 1), i))
        t += dt
    return t


def test_current_spike_is_gated_and_a_real_step_is_adopted() -> None:
    b = BatteryEstimator(PACK)
    t = _cruise(b, 0.0, 20)
    before = b.update(rec(t, PACK.ocv_v(0.8) - 0.4, 8.0))
    spike = b.update(rec(t + 0.1, PACK.ocv_v(0.8) - 0.4, 88.0))
    assert spike.current_gated == 1
    assert spike.cutoff_soc == pytest.approx(before.cutoff_soc, abs=1e-3)
    assert spike.usable_energy_j == pytest.approx(before.usable_energy_j, rel=0.01)
    # full throttle for real: held out for readmit_after_s, then adopted
    t += 0.2
    states = []
    for _ in range(15):
        states.append(b.update(rec(t, PACK.ocv_v(0.8) - 30 * PACK.r_internal_ohm, 30.0)))
        t += 0.1
    assert states[0].cutoff_soc == pytest.approx(before.cutoff_soc, abs=1e-3)
    assert states[0].mean_current_a == pytest.approx(before.mean_current_a)
    assert states[-1].voltage_used
    assert states[-1].mean_current_a > before.mean_current_a  # adopted: the mean follows
    # the usable energy is at the mean load: a minute and more of full throttle raises s_cut
    for _ in range(180):
        last = b.update(rec(t, PACK.ocv_v(0.8) - 30 * PACK.r_internal_ohm, 30.0))
        t += 1.0
    assert last.mean_current_a == pytest.approx(30.0, rel=0.05)
    assert last.cutoff_soc > before.cutoff_soc + 0.05


def test_usable_energy_is_at_the_mean_load() -> None:
    """Climbs, turns and gusts swing the current; the energy the rest of the mission can
    draw depends on its mean load, so the estimate does not swing with them (it did by
    several kJ between two plans, making the plan's status flip)."""
    b = BatteryEstimator(PACK)
    usable, at_present = [], []
    for k in range(600):
        t = 1.0 * k
        i = 8.0 + 6.0 * math.sin(2.0 * math.pi * t / 20.0)  # 8 A ± 6 A every 20 s
        # a counter standing still: only the load moves (the state of charge stays at 0.8)
        st = b.update(rec(t, PACK.ocv_v(0.8) - i * PACK.r_internal_ohm, i, 0.0))
        if k >= 300:
            usable.append(st.usable_energy_j)
            # what it would be at the present current
            span = st.soc - PACK.soc_from_ocv(PACK.cutoff_v + i * st.resistance_ohm)
            at_present.append(span * st.capacity_factor * PACK.capacity_j
                              * (1.0 - i * st.resistance_ohm / st.ocv_v))
        mean_a = st.mean_current_a
    assert mean_a == pytest.approx(8.0, abs=0.5)
    swing, swing_present = np.ptp(usable), np.ptp(at_present)
    assert swing_present > 2000.0  # the effect is real at this pack size …
    # … and the mean load takes it out: 0.076 of it here (the earlier rule, the higher of
    # the mean and the present current, left the upward half: 0.63)
    assert swing < 0.1 * swing_present, (swing, swing_present)


def test_voltage_spike_is_gated_and_a_persistent_shift_is_admitted() -> None:
    b = BatteryEstimator(PACK)
    t = _cruise(b, 0.0, 20)
    soc0 = b.update(rec(t, PACK.ocv_v(0.8) - 0.4, 8.0)).soc
    spike = b.update(rec(t + 0.1, PACK.ocv_v(0.8) - 0.4 + 3.0, 8.0))
    assert not spike.voltage_used
    assert spike.voltage_gated == 1
    assert spike.soc == pytest.approx(soc0, abs=1e-4)  # counting only (12 J)
    # the pack really is lower than the state says (e.g. a cold pack): admitted after 1 s
    t += 0.2
    low = PACK.ocv_v(0.5) - 0.4
    states = []
    for _ in range(30):
        states.append(b.update(rec(t, low, 8.0)))
        t += 0.1
    assert not states[0].voltage_used
    assert states[-1].voltage_used
    assert states[-1].soc < soc0 - 0.1
    assert states[-1].voltage_gated < 15


def test_frozen_reading_gate_holds_releases_and_drops() -> None:
    g = FrozenReadingGate(hold_s=2.0, min_current_a=0.5)
    assert g.admit(rec(0.0, 15.0, 8.0)) == [rec(0.0, 15.0, 8.0)]
    # a repeat or two is held, then released with the next distinct reading
    assert g.admit(rec(0.1, 15.0, 8.0)) == []
    assert g.admit(rec(0.2, 15.0, 8.0)) == []
    out = g.admit(rec(0.3, 15.01, 8.0))
    assert [r.t_s for r in out] == [0.1, 0.2, 0.3]
    # repeats for 2 s: the monitor froze; they and every further repeat are dropped
    t = 0.4
    while t < 3.0:
        assert g.admit(rec(t, 15.01, 8.0)) == []
        t = round(t + 0.1, 6)
    assert g.frozen
    assert g.stuck_events == 1
    assert g.dropped == 26
    assert g.admit(rec(3.0, 14.9, 7.9)) == [rec(3.0, 14.9, 7.9)]
    assert not g.frozen
    # at rest (no load) identical readings are normal; unknown fields pass through
    assert g.admit(rec(3.1, 16.8, 0.0)) == [rec(3.1, 16.8, 0.0)]
    assert g.admit(rec(3.2, 16.8, 0.0)) == [rec(3.2, 16.8, 0.0)]
    assert g.admit(rec(3.3, None, None)) == [rec(3.3, None, None)]
    with pytest.raises(ValueError, match="hold_s"):
        FrozenReadingGate(hold_s=0.0)


def test_integrates_power_when_no_energy_counter() -> None:
    b = BatteryEstimator(PACK)
    t = 0.0
    b.update(rec(t, 16.0, 5.0))
    for _ in range(100):
        t += 1.0
        s = b.update(rec(t, 16.0, 5.0))
    assert s.consumed_j == pytest.approx(80.0 * 100.0)
    # a long silent gap is not integrated but widens the uncertainty
    std_before = s.soc_std
    s2 = b.update(rec(t + 60.0, 16.0, 5.0))
    assert s2.consumed_j == pytest.approx(s.consumed_j)
    assert s2.soc_std > std_before


def test_a_floored_counter_is_filled_in_between_its_steps() -> None:
    """ArduPilot floors BATTERY_STATUS's counters (hJ, whole mAh: the float's conversion
    to the int32 field, docs/ardupilot.md row "BATTERY_STATUS units and sentinels"). The
    count follows the energy drawn between the steps, by ∫V·I; the counter alone lags it
    by up to a step in a sawtooth (50 J on average)."""
    for field, step_j in (("energy", 100.0), ("mah", 3.6 * 15.0)):
        b = BatteryEstimator(PACK)
        drawn_j, err = 0.0, []
        for k in range(3000):
            t, i = 0.1 * k, 8.0 + 2.0 * math.sin(0.1 * k)  # 120 W ± 30 W at 15 V
            if k:
                drawn_j += 15.0 * i * 0.1  # the same rectangle rule as the SITL's tick
            counter = math.floor(drawn_j / step_j)
            st = b.update(rec(t, 15.0, i, counter * 100.0 if field == "energy" else None,
                              counter * 1.0 if field == "mah" else None))
            if k > 10:
                err.append(st.consumed_j - drawn_j)
        err_a = np.abs(np.array(err))
        # within a tenth of a step, where the counter alone is off by a step's half on average
        assert float(np.mean(err_a)) < 0.1 * step_j, (field, float(np.mean(err_a)))
        assert float(np.max(err_a)) < 0.5 * step_j, (field, float(np.max(err_a)))


def test_charge_counter_when_no_energy_counter() -> None:
    b = BatteryEstimator(PACK)
    b.update(rec(0.0, 16.0, 5.0, None, 0.0))
    s = b.update(rec(3600.0, 16.0, 5.0, None, 1000.0))  # 1 Ah at 16 V = 57.6 kJ
    # … and half a floored mAh's step (57.6 J) after the hour unintegrated
    assert s.consumed_j == pytest.approx(57_600.0 + 28.8)
    assert s.consumed_mah == 1000.0
    s2 = b.update(rec(3601.0, 16.0, 5.0, None, 3.0))  # reboot of the charge counter
    assert s2.resets == 1
    assert s2.consumed_j == pytest.approx(s.consumed_j)


def test_counter_reset_is_detected_and_widens_uncertainty() -> None:
    b, twin = BatteryEstimator(PACK), BatteryEstimator(PACK)
    for est in (b, twin):
        est.update(rec(0.0, 16.4, 5.0, 0.0))
        s1 = est.update(rec(100.0, 16.3, 5.0, 20_000.0))
    # autopilot rebooted: the counter restarts (no voltage yet in this record, so the
    # widening is seen before the next voltage sample pulls s back)
    s2 = b.update(rec(101.0, None, 5.0, 50.0))
    t2 = twin.update(rec(101.0, None, 5.0, 20_050.0))
    assert s2.resets == 1
    assert t2.resets == 0
    assert s2.consumed_j == pytest.approx(s1.consumed_j)
    assert s2.soc_std > 1.2 * t2.soc_std
    s3 = b.update(rec(201.0, 16.2, 5.0, 8_050.0))
    # 8 kJ counted from the reboot's record, and what was drawn past the step the counter
    # shows now: its middle (100 s unintegrated)
    assert s3.consumed_j == pytest.approx(s1.consumed_j + 8_000.0 + 50.0)


def test_near_cutoff_nothing_usable() -> None:
    b = BatteryEstimator(PACK)
    s = b.update(rec(0.0, 13.7, 20.0))  # loaded 13.7 V at 20 A: OCV 14.7 V
    s_cut = s.cutoff_soc
    assert s.soc > s_cut
    s2 = b.update(rec(1.0, 13.0, 20.0, None))
    assert s2.usable_energy_j < s.usable_energy_j
    assert s2.usable_energy_j >= 0.0


def test_unknown_voltage_first() -> None:
    b = BatteryEstimator(PACK)
    s = b.update(rec(0.0, None, 3.0))
    assert math.isnan(s.soc)
    assert s.usable_energy_j == 0.0
    assert math.isinf(s.usable_std_j)
    s = b.update(rec(1.0, 16.0, 3.0))
    assert 0.0 < s.soc < 1.0


@pytest.mark.refdata
@pytest.mark.skipif(not FLIGHT.exists(), reason="../shared reference data absent")
def test_real_flight_energy_counting_and_consistency() -> None:
    """The real 4S flight (PX4 log, starts at take-off at 33 A, 34.7 min): the counting
    matches the log, the take-off sag is not mistaken for a part-empty pack, and the
    voltage innovations are as large as the filter says they should be (normalised
    innovation squared ≈ 1 on average; few samples gated)."""
    b = BatteryEstimator(BatteryParams(
        capacity_j=BatteryParams.energy_of_charge_j(5000 * 3.6, 4), cell_count=4,
        cutoff_v=13.2, r_internal_ohm=0.03))
    t0 = None
    nis, n = [], 0
    soc_60s = math.nan
    with FLIGHT.open() as fh:
        for row in csv.DictReader(fh):
            t = float(row["timestamp"]) * 1e-6
            t0 = t if t0 is None else t0
            s = b.update(rec(t - t0, float(row["voltage_v"]), float(row["current_a"])))
            n += 1
            if math.isfinite(s.voltage_nis):
                nis.append(s.voltage_nis)
            if t - t0 <= 60.0:
                soc_60s = s.soc
    # the README: V·I integrated over the log is about 39.7 Wh
    assert s.consumed_j / 3600.0 == pytest.approx(39.7, abs=0.3)
    assert soc_60s > 0.85  # the pack shows 16.2 V at 2.5 A soon after take-off
    assert 0.3 < s.soc < 0.8
    assert s.usable_energy_j > 0.0
    assert 0.5 < float(np.mean(nis)) < 1.5
    assert s.voltage_gated < 0.01 * n
    assert 0.03 < s.resistance_ohm < 0.2  # learnt from the 33 A take-off and the turns


def test_a_take_off_current_is_not_the_mean_load() -> None:
    """The SITL's first samples after launch: 140 A at 11.2 V, then 21 A, then cruise. The
    mean load restarts with each initialisation; seeded with 140 A it would have put s_cut
    near the top of the pack for minutes (search-and-relay cut its survey at 32 s on it)."""
    b = BatteryEstimator(PACK)
    first = [(0.0, 11.18, 140.6), (0.5, 15.94, 21.4), (0.5, 16.39, 10.4)]
    for t, v, i in first:
        b.update(rec(t, v, i, 0.0))
    t, st = 0.5, None
    for _ in range(20):
        t += 1.0
        st = b.update(rec(t, PACK.ocv_v(1.0) - 9.0 * PACK.r_internal_ohm, 9.0, 0.0))
    assert st is not None
    assert st.mean_current_a < 10.5
    # 0.89 of the capacity: the mean power (147 W) drawn down to the cut-off, at 10.8 A
    # there (with the take-off's 140 A kept as the mean load it is nil)
    assert st.usable_energy_j > 0.85 * PACK.capacity_j


def test_a_full_pack_reading_above_the_table_stays_full_not_fuller() -> None:
    """The first 90 s of BATTERY_STATUS from a SITL flight (tests/data: campaign
    calm-cap090 seed 6, a 90 % pack of 4S 1600 mAh): 187 A at 8.4 V at launch, 44 A at
    14.8 V, then a cruise whose sag is at first smaller than the declared resistance makes
    (the pack's RC pair is not yet charged), so it reads above the full-pack OCV. The state
    of charge stays at most 1 and follows the energy drawn. With s clipped alone, it ran
    to 1.57 inside the filter, g to 1.21 and σ_s to 0.19 in these 90 s, and the planner cut
    the survey at 151 s with 61 kJ still usable."""
    declared = BatteryParams(capacity_j=BatteryParams.energy_of_charge_j(1600 * 3.6, 4),
                             cell_count=4, cutoff_v=13.2, r_internal_ohm=0.06,
                             capacity_std_frac=0.08)
    est = BatteryEstimator(declared)
    with (Path(__file__).parent / "data" / "sitl-launch-battery.csv").open() as f:
        for row in csv.DictReader(f):
            st = est.update(BatteryRecord(float(row["t_s"]), float(row["voltage_v"]),
                                          float(row["current_a"]),
                                          float(row["current_consumed_mah"]),
                                          float(row["energy_consumed_j"])))
    assert st.t_s > 89.0
    assert st.soc == pytest.approx(0.894, abs=0.03)  # the SITL's truth at 90 s
    assert st.soc_std < 0.05
    assert abs(st.capacity_factor - 1.0) < 0.05  # not observable yet: near its prior
    assert st.voltage_gated <= 5
    # the truth's usable energy then is 67.5 kJ (a 90 % pack): within 2 σ
    assert abs(st.usable_energy_j - 67_457.0) < 2.0 * st.usable_std_j


def test_checkpoint_resumes_the_filter() -> None:
    """A daemon restarted mid-flight goes on from the checkpoint: exactly the filter that
    never stopped, and after 30 s down within a hair of it (the autopilot's counter kept
    counting the energy drawn meanwhile), not a state of charge re-read from a loaded
    voltage with the capacity and resistance learnt so far forgotten."""
    rng = np.random.default_rng(3)

    def sample(k: int) -> BatteryRecord:
        t = 1.0 * k
        i = 8.0 + 3.0 * math.sin(t / 20.0) + (25.0 if k < 20 else 0.0)  # a climb, then turns
        e = 8.0 * 15.5 * t
        v = PACK.ocv_v(1.0 - e / PACK.capacity_j) - i * 0.07 + rng.normal(0.0, 0.01)
        return rec(t, v, i, e)

    samples = [sample(k) for k in range(900)]
    steady = BatteryEstimator(PACK)
    for r in samples[:400]:
        steady.update(r)
    data = json.loads(json.dumps(steady.to_checkpoint()))  # as the daemon stores it
    at_once = BatteryEstimator.from_checkpoint(PACK, data)
    after_gap = BatteryEstimator.from_checkpoint(PACK, data)
    a_state, b_state = steady.state(), at_once.state()
    assert a_state is not None
    assert b_state is not None
    assert b_state.usable_energy_j == a_state.usable_energy_j
    assert b_state.usable_std_j == a_state.usable_std_j
    for r in samples[400:430]:  # after_gap's daemon is down for these 30 s
        assert at_once.update(r) == steady.update(r)
    stds = []
    for k, r in enumerate(samples[430:]):
        a, b = steady.update(r), after_gap.update(r)
        stds.append(b.usable_std_j)
        assert b.consumed_j == pytest.approx(a.consumed_j, rel=1e-12)
        # its mean load missed the 30 s (the first record after them weighs one sample's
        # interval in it, not the gap's), and the voltage samples that teach it the ratio
        # of the sensor's scale to the capacity and the table's error where they were
        # read: within 2 % at once (1.81 % here), 1 % two minutes on (0.77 %)
        assert b.usable_energy_j == pytest.approx(a.usable_energy_j,
                                                  rel=2e-2 if k < 120 else 1e-2)
        assert b.usable_std_j == pytest.approx(a.usable_std_j, rel=0.05)
        assert b.capacity_factor == pytest.approx(a.capacity_factor, abs=2e-3)
    # what a restart without the checkpoint costs: a fresh filter is less sure of the pack
    fresh = BatteryEstimator(PACK)
    worse = [fresh.update(r).usable_std_j / after_gap_std
             for r, after_gap_std in zip(samples[430:], stds, strict=True)]
    assert worse[0] > 2.0  # 2.9 here: a planner would drop the QoS or cut the stage on it
    assert min(worse) > 1.0
    assert BatteryEstimator(PACK).state() is None
    # a checkpoint from an earlier flight (the vehicle clock and its energy counter start
    # again from 0, on a fresh pack) is not carried over: the filter starts afresh
    new_flight = BatteryEstimator.from_checkpoint(PACK, data)
    first = new_flight.update(rec(0.0, PACK.ocv_v(1.0), 0.0, 0.0))
    assert first.consumed_j == 0.0
    assert first.soc == pytest.approx(1.0, abs=1e-6)
    with pytest.raises(ValueError, match="size"):
        BatteryEstimator.from_checkpoint(PACK, dict(data, P=[0.0] * 9))
    with pytest.raises(ValueError, match="finite"):
        BatteryEstimator.from_checkpoint(PACK, dict(data, t_s=math.inf))


def _fly_sitl_pack(health: float, seconds: float = 700.0) -> list[tuple[float, float, float]]:
    """A survey's discharge of the SITL's Thevenin pack (its own OCV table, RC pairs) at
    `health` × the declared capacity, reported at 1 Hz like BATTERY_STATUS; every 20 s
    (estimated usable, its σ, the true energy still deliverable above the cutoff)."""
    return [(s.usable_energy_j, s.usable_std_j, truth)
            for s, truth in _fly_sitl_pack_states(health, seconds)]


def _fly_sitl_pack_states(health: float, seconds: float = 700.0,
                          capacity_min_frac: float | None = None,
                          capacity_std_frac: float = 0.05,
                          report: tuple[float, float, float] | None = None,
                          sensor_scale: float = 1.0,
                          ) -> list[tuple[BatteryState, float]]:
    """:func:`_fly_sitl_pack`'s flight: every 20 s the estimator's state and the truth;
    ``report`` (t_s, capacity factor, std): a smart battery's report of the pack then;
    ``sensor_scale``: the current sensor reads this times the true current, and the truth
    is given in its units (what the planner's predictions of the sensor's power spend)."""
    from emplan_sim import battery as sim_bat

    declared = BatteryParams(capacity_j=BatteryParams.energy_of_charge_j(1600 * 3.6, 4),
                             cell_count=4, cutoff_v=13.2, r_internal_ohm=0.06,
                             capacity_min_frac=capacity_min_frac,
                             capacity_std_frac=capacity_std_frac)
    pack = sim_bat.BatteryParams(cells=4, capacity_ah=1.6, capacity_factor=health,
                                 r0_ohm=0.045, r1_ohm=0.015, tau1_s=30.0, r2_ohm=0.0)
    est = BatteryEstimator(declared)
    rng = np.random.default_rng(7)
    x, t, sensed_j, mean_w = sim_bat.initial_state(pack), 0.0, 0.0, 95.0
    out: list[tuple[BatteryState, float]] = []
    for k in range(round(seconds / 0.1)):
        power_w = 95.0 + 12.0 * math.sin(2 * math.pi * t / 75.0)  # turns of an ellipse
        x = sim_bat.step(t, 0.1, x, power_w, pack)
        t = (k + 1) * 0.1
        v, i = (x.voltage_v + rng.normal(0, 0.01),
                sensor_scale * x.current_a + rng.normal(0, 0.05))
        sensed_j += v * i * 0.1
        mean_w += (power_w - mean_w) * 0.1 / 60.0
        if report is not None and k == round(report[0] / 0.1):
            assert est.measure_capacity(report[1], report[2])
        if (k + 1) % 10 == 0:
            s = est.update(BatteryRecord(t, v, i, None, float(int(sensed_j / 100) * 100)))
            if (k + 1) % 200 == 0:
                truth = sim_bat.deliverable_energy_j(pack, x, mean_w, declared.cutoff_v)
                out.append((s, truth * sensor_scale))
    return out


@pytest.mark.parametrize("sensor_scale", [0.97, 1.03])
def test_a_current_sensor_scale_error_is_covered_with_the_energy_drawn(
        sensor_scale: float) -> None:
    """A current sensor 3 % off (its prior σ): the scale error is one constant state, so the
    usable energy (in the sensor's units) stays within 2σ of the truth from take-off to
    landing; a white error per sample, as the filter had it before, grows like √N (77 J
    over 66.5 kJ drawn, against 2 kJ for this error). Its σ keeps the scale's share of the
    energy left: never below 2 % of it on this 3 % prior, since only (1 + k)/g is
    observed."""
    rows = _fly_sitl_pack_states(1.0, sensor_scale=sensor_scale)
    for s, truth in rows:
        assert abs(s.usable_energy_j - truth) <= 2.0 * s.usable_std_j, (s.t_s, truth)
        assert s.usable_std_j >= 0.02 * s.usable_energy_j
    # the same flight with a true sensor is estimated much closer
    exact = _fly_sitl_pack_states(1.0)
    err_exact = max(abs(s.usable_energy_j - t) / s.usable_std_j for s, t in exact)
    err_off = max(abs(s.usable_energy_j - t) / s.usable_std_j for s, t in rows)
    assert err_exact < err_off


@pytest.mark.parametrize("health", [0.9, 1.0, 1.1])
def test_a_soc_shaped_table_error_keeps_the_capacity_within_two_sigma(health: float) -> None:
    """The SITL's pack has its own OCV curve, off the filter's generic table by a
    SoC-shaped error (+0.05 V a cell at 5 %, +0.08 at 10 %, +0.01-0.04 above 20 %, 0 at
    full): over a near-full discharge, the capacity factor's normalised error stays within
    ±2σ on 90-110 % packs. (It drifts: on the 90 % pack from +1.25σ to +1.56σ while σ_g
    falls from 8 % to 6.6 %; +1.7σ and 5.7 % with the table's error as a process in time.
    More shapes, and a loiter: test_battery_ocv_error.py.)"""
    rows = _fly_sitl_pack_states(health, capacity_std_frac=0.08)
    z = [(s.capacity_factor - health) / s.capacity_factor_std for s, _ in rows]
    assert max(abs(v) for v in z) < 2.0, z


def test_the_counting_error_grows_with_the_energy_drawn() -> None:
    """Counting alone (no voltage: a monitor that reports only current and energy): the
    state of charge's variance grows with the square of the energy drawn, the sensor's
    scale error being one constant, not with the number of samples (a white error per
    sample, as the filter had it before, gives a variance linear in the energy)."""
    b = BatteryEstimator(PACK)
    b.update(rec(0.0, PACK.ocv_v(0.95), 0.0, 0.0))
    var0 = b.state().soc_std ** 2  # type: ignore[union-attr]
    grown = []
    power_w, drawn = 90.0, 0.0
    for k in range(1, 1201):  # 600 s at 2 Hz, 90 W
        drawn += power_w * 0.5
        s = b.update(BatteryRecord(0.5 * k, None, 6.0, None, drawn))
        if k in (600, 1200):
            grown.append(s.soc_std**2 - var0)
    assert grown[1] / grown[0] == pytest.approx(4.0, rel=0.05)
    # and it is the capacity's and the sensor scale's prior share of the energy drawn
    # (both act on s as (1 + k)/g·ΔE/C)
    frac = math.hypot(PACK.capacity_std_frac, PACK.counting_error_frac) * drawn / PACK.capacity_j
    assert math.sqrt(grown[1]) == pytest.approx(frac, rel=0.1)


@pytest.mark.parametrize(("health", "max_z"), [(0.9, 3.0), (1.0, 1.5), (1.1, 3.0)])
def test_capacity_error_is_covered_to_landing(health: float, max_z: float) -> None:
    """A pack two prior σ (10 %) off its declared capacity: the error in usable energy
    stays within 3σ from take-off to landing, because σ keeps the capacity term
    (1 − s_cut)·C·σ_g instead of shrinking with the energy left. (The session-1 filter,
    s alone over a fixed capacity, reached 5.8σ on the 90 % pack and 7σ on the 110 % one.)
    """
    rows = _fly_sitl_pack(health)
    errs = np.array([(u - truth) / std for u, std, truth in rows])
    assert np.all(np.abs(errs) <= max_z), errs.round(2)
    if health != 1.0:  # the capacity error is real and of the expected sign
        assert np.sign(np.median(errs)) == np.sign(1.0 - health)
    # σ keeps most of the capacity term σ_g·C·(1 − s_cut) to landing (old filter: 0.27 of it)
    assert rows[-1][1] > 0.6 * 0.05 * BatteryParams.energy_of_charge_j(1600 * 3.6, 4) * 0.98


@pytest.mark.parametrize("health", [0.9, 1.0, 1.1])
def test_a_capacity_floor_bounds_the_usable_energy_and_tightens_the_quantile(
        health: float) -> None:
    """Packs are never below 90 % of the label (the fleet's rule): the usable energy at the
    floor, the rest of the state conditioned on g = 0.9, is a lower bound of the truth at
    the planner's 0.99 quantile on every pack within the rule, and, with the campaign's prior
    (8 %), mostly the tighter of the two bounds: the Gaussian quantile, at 2.33 σ, plans
    for an 81 % pack."""
    z = 2.326
    gaussian = _fly_sitl_pack_states(health, capacity_std_frac=0.08)
    floored = _fly_sitl_pack_states(health, capacity_min_frac=0.9, capacity_std_frac=0.08)
    assert all(math.isnan(s.usable_floor_j) for s, _ in gaussian)
    for (s0, _), (s, truth) in zip(gaussian, floored, strict=True):
        assert s.usable_energy_j == s0.usable_energy_j  # the floor changes no estimate
        floor_q = s.usable_floor_j - z * s.usable_floor_std_j
        gauss_q = s.usable_energy_j - z * s.usable_std_j
        assert max(floor_q, gauss_q) <= truth, (floor_q, gauss_q, truth)
        assert s.usable_floor_j < s.usable_energy_j
    # the floor is the tighter bound on the pack at the floor for most of the flight, and
    # on every pack for a third of it at least, until the voltage has taught the filter a
    # capacity well above it; near the end the Gaussian bound is the tighter even at the
    # floor, because the floor's bound keeps the current sensor's scale error (±3 %, not
    # fixed by knowing g) on the energy left while the voltage has narrowed the Gaussian's.
    # (Before the table's error was a function of the state of charge: on every pack for
    # the first quarter; now both bounds carry that error at the cut-off, which a floor on
    # g does not narrow, and in the first 80 s the Gaussian one is the tighter on 100-110 %
    # packs)
    tighter = [s.usable_floor_j - z * s.usable_floor_std_j > s.usable_energy_j
               - z * s.usable_std_j for s, _ in floored]
    assert (all(tighter[: 3 * len(tighter) // 4]) if health == 0.9
            else sum(tighter) >= len(tighter) // 3)
    # on a pack at the floor, the conditioned estimate is the truth within its own σ
    if health == 0.9:
        errs = [abs(s.usable_floor_j - truth) / s.usable_floor_std_j for s, truth in floored]
        assert max(errs) < 1.0, errs


def test_a_capacity_floor_the_filter_contradicts_is_not_used() -> None:
    """A floor above what the filter believes (the rule does not hold for this pack) gives
    no bound: the Gaussian quantile alone is used."""
    rows = _fly_sitl_pack_states(1.0, seconds=100.0, capacity_min_frac=1.05)
    assert all(math.isnan(s.usable_floor_j) and math.isnan(s.usable_floor_std_j)
               for s, _ in rows)


def test_a_smart_battery_report_is_one_measurement_of_the_capacity() -> None:
    """The gauge's full-charge capacity is a measurement of g/(1 + k), the capacity in the
    units of its own current sensor: before the first voltage it waits, then g's posterior
    is the Kalman update of the prior N(1, 0.08²), with k ~ N(0, 0.03²), on the report
    N(0.91, 0.02²), exactly (g and k are uncorrelated with the rest at initialisation, and
    g − k is g/(1 + k) at g = 1, k = 0, where it is linearised). A second
    report is not fused (the gauge repeats one figure); a re-initialisation of s keeps the
    report; the checkpoint carries it, and nothing is fused twice after a restore."""
    params = dataclasses.replace(PACK, capacity_std_frac=0.08)
    b = BatteryEstimator(params)
    for bad in ((math.nan, 0.02), (0.3, 0.02), (1.7, 0.02), (0.9, 0.0), (0.9, math.inf)):
        assert not b.measure_capacity(*bad)
    assert b.measure_capacity(0.91, 0.02)
    assert b.state() is None  # nothing to fuse into yet
    p_gg, p_kk, r = 0.08**2, params.counting_error_frac**2, 0.02**2
    mean = 1.0 + p_gg / (p_gg + p_kk + r) * (0.91 - 1.0)
    std = (p_gg - p_gg**2 / (p_gg + p_kk + r)) ** 0.5
    s = b.update(rec(0.0, PACK.ocv_v(0.8) - 30.0 * PACK.r_internal_ohm, 30.0))  # take-off
    assert (s.capacity_factor, s.capacity_factor_std) == (pytest.approx(mean, abs=1e-12),
                                                           pytest.approx(std, rel=1e-9))
    assert not b.measure_capacity(0.95, 0.01)  # a second report of the same flight
    s = b.update(rec(5.0, PACK.ocv_v(0.8) - 8.0 * PACK.r_internal_ohm, 8.0))  # re-init
    assert (s.capacity_factor, s.capacity_factor_std) == (pytest.approx(mean, abs=1e-12),
                                                           pytest.approx(std, rel=1e-9))
    _cruise(b, 6.0, 50)
    data = json.loads(json.dumps(b.to_checkpoint()))
    restored = BatteryEstimator.from_checkpoint(params, data)
    assert not restored.measure_capacity(0.91, 0.02)
    state, again = b.state(), restored.state()
    assert state is not None
    assert again is not None
    assert again.capacity_factor_std == state.capacity_factor_std
    # a restore into a new flight (the clock went back) forgets the old flight's report but
    # keeps one that came after the restore: it is the pack now flying
    fresh = BatteryEstimator.from_checkpoint(params, dict(data, capacity_report=None,
                                                          capacity_fused=False))
    assert fresh.measure_capacity(0.97, 0.02)
    s = fresh.update(rec(0.0, PACK.ocv_v(1.0), 0.0, 0.0))
    assert s.capacity_factor == pytest.approx(
        1.0 + p_gg / (p_gg + p_kk + r) * (0.97 - 1.0), abs=1e-12)


@pytest.mark.parametrize(("health", "gauge_error"), [(0.9, 0.015), (1.1, -0.02)])
def test_a_smart_battery_report_tightens_the_usable_energy_it_still_covers(
        health: float, gauge_error: float) -> None:
    """With the campaign's prior (8 %) and a gauge good to 2 % reporting 30 s into the
    flight (s and g already correlated by the counting), the usable energy's σ falls to
    0.39-0.74 of the label-only σ, and its 0.99 bound still lies below the truth all the way
    to landing (what is left of the error, about 1 σ, is the OCV table's, not the pack's).
    (0.35-0.55 before the table's error was a function of the state of charge: its share at
    the cut-off, which the gauge does not tell, is now in the σ.)"""
    z = 2.326
    plain = _fly_sitl_pack_states(health, capacity_std_frac=0.08)
    told = _fly_sitl_pack_states(health, capacity_std_frac=0.08,
                                 report=(30.0, health * (1 + gauge_error), 0.02))
    for (s0, _), (s, truth) in zip(plain[2:], told[2:], strict=True):
        assert s.usable_energy_j - z * s.usable_std_j <= truth
        assert s.usable_std_j < 0.75 * s0.usable_std_j
        assert abs(s.usable_energy_j - truth) < 3.0 * s.usable_std_j
    # the bound moves towards the truth: less margin kept than without the report
    end0, (end, truth) = plain[-1][0], told[-1]
    assert truth - (end.usable_energy_j - z * end.usable_std_j) < \
        truth - (end0.usable_energy_j - z * end0.usable_std_j)

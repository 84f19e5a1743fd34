"""Plausibility of the emx8 aircraft, the inner loop and the battery model (no MAVLink)."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from emplan_sim import battery as bat
from emplan_sim.autopilot import PlaneMode
from emplan_sim.bridge import Bridge
from emplan_sim.fdm import FdmError, JsbsimFdm
from emplan_sim.scenario import ScenarioError, from_dict, load_scenario


def _calm(**kw: object) -> Bridge:
    sc = load_scenario("calm")
    return Bridge(replace(sc, **kw))  # type: ignore[arg-type]


def _flight_power(bridge: Bridge, roll_deg: float | None, settle_s: float = 25.0,
                  measure_s: float = 15.0) -> tuple[float, float, float]:
    """Mean propulsion+avionics power, mean load factor and altitude spread."""
    p, nz, alt = [], [], []
    ticks = int((settle_s + measure_s) / 0.02)
    for k in range(ticks):
        if roll_deg is not None:
            bridge.force_attitude(math.radians(roll_deg), None, None)
        bridge.step()
        if k * 0.02 >= settle_s:
            p.append(bridge.motor_power_w + bridge.scenario.vehicle.avionics_power_w)
            nz.append(bridge.state.nz_g)
            alt.append(bridge.state.alt_agl_m)
    return float(np.mean(p)), float(np.mean(nz)), float(np.ptp(alt))


@pytest.fixture(scope="module")
def cruise_power_w() -> float:
    b = _calm(initial_mode="FBWA")
    power, _, spread = _flight_power(b, None)
    assert spread < 1.0
    assert abs(b.state.airspeed_mps - 16.0) < 0.3
    return power


def test_model_loads_and_wrong_path_raises(tmp_path: Path) -> None:
    with pytest.raises(FdmError):
        JsbsimFdm("emx8", root_dir=tmp_path)
    (tmp_path / "aircraft" / "emx8").mkdir(parents=True)
    (tmp_path / "aircraft" / "emx8" / "emx8.xml").write_text("<fdm_config/>")
    with pytest.raises(FdmError):
        JsbsimFdm("emx8", root_dir=tmp_path)


def test_level_cruise_power_in_band(cruise_power_w: float) -> None:
    # issue 6: level cruise at 16 m/s draws 70–110 W electrical
    assert 70.0 <= cruise_power_w <= 110.0


def test_turn_power_rises_with_load_factor(cruise_power_w: float) -> None:
    results = {}
    for roll in (30.0, 45.0):
        b = _calm(initial_mode="GUIDED")
        results[roll] = _flight_power(b, roll)
    (p30, n30, s30), (p45, n45, s45) = results[30.0], results[45.0]
    assert s30 < 3.0
    assert s45 < 3.0
    assert n30 == pytest.approx(1 / math.cos(math.radians(30)), rel=0.05)
    assert n45 == pytest.approx(1 / math.cos(math.radians(45)), rel=0.05)
    assert cruise_power_w < p30 < p45
    # induced power scales with n^2: P(n) = P0 (1 + f (n^2 - 1)); f from 30° predicts 45°
    f30 = (p30 / cruise_power_w - 1) / (n30**2 - 1)
    f45 = (p45 / cruise_power_w - 1) / (n45**2 - 1)
    assert 0.05 < f30 < 1.0
    assert f45 == pytest.approx(f30, rel=0.3)


def test_endurance_on_default_pack(cruise_power_w: float) -> None:
    sc = load_scenario("default")
    assert (sc.battery.cells, sc.battery.capacity_ah) == (4, 5.0)
    minutes = bat.endurance_s(sc.battery, cruise_power_w + 5.0) / 60.0
    assert 40.0 <= minutes <= 60.0
    weak = replace(sc.battery, capacity_factor=0.8, resistance_factor=2.0)
    assert bat.endurance_s(weak, cruise_power_w + 5.0) / 60.0 < 0.85 * minutes


def test_battery_constant_power_and_recovery() -> None:
    p = bat.BatteryParams()
    x = bat.initial_state(p)
    for k in range(600):
        x = bat.step(k * 0.1, 0.1, x, 150.0, p)
        assert x.voltage_v * x.current_a == pytest.approx(150.0, rel=1e-9)
    assert x.energy_used_j == pytest.approx(150.0 * 60.0, rel=1e-9)
    sag = x.voltage_v
    x_rest = x
    for k in range(3000):
        x_rest = bat.step(k * 0.1, 0.1, x_rest, 0.0, p)
    # after the load the RC pairs relax: voltage recovers towards OCV(SoC)
    assert x_rest.voltage_v > sag + p.r0_ohm * x.current_a + 0.05
    assert x_rest.voltage_v == pytest.approx(p.ocv_v(x_rest.soc), abs=0.02)
    assert x_rest.soc == pytest.approx(x.soc)
    assert x.soc == pytest.approx(1 - x.charge_used_c / p.capacity_c)


def test_loiter_holds_circle_and_altitude() -> None:
    b = Bridge(load_scenario("default"))  # wind, gusts and turbulence
    b.run_for(60.0)
    r, alt = [], []
    for _ in range(60):
        b.run_for(1.0)
        r.append(math.hypot(b.state.north_m, b.state.east_m))
        alt.append(b.state.alt_agl_m)
    assert b.nav.mode == PlaneMode.LOITER
    assert abs(float(np.mean(r)) - 60.0) < 8.0
    assert max(abs(a - 100.0) for a in alt) < 6.0


def test_windy_loiter_stays_safe() -> None:
    b = Bridge(load_scenario("windy"))  # 8 m/s wind, 4 m/s gusts, moderate turbulence
    alts, speeds = [], []
    for _ in range(int(120 / 0.2)):
        b.run_for(0.2)
        alts.append(b.state.alt_agl_m)
        speeds.append(b.state.airspeed_mps)
    assert max(abs(a - 100.0) for a in alts) < 12.0
    assert min(speeds) > 11.0


def test_stall_protection_raises_low_airspeed_demand() -> None:
    b = _calm(initial_mode="GUIDED")
    b.nav = replace(b.nav, airspeed_target_mps=6.0)  # below stall: must not be flown
    for _ in range(int(30 / 0.02)):
        b.force_attitude(math.radians(40.0), None, None)
        b.step()
    assert b.state.airspeed_mps > 12.0
    assert b.state.alt_agl_m > 90.0


def test_the_aircraft_starts_flying_with_its_propeller_turning() -> None:
    """The scenario starts in the air at cruise speed: the propeller has been run up before
    t = 0, so the first ticks draw a cruise current, not a stalled motor's 140-190 A (which
    sagged the pack to 8-11 V in the first telemetry)."""
    b = _calm()
    assert b.state.prop_rpm > 3000.0
    assert b.state.t_s == 0.0
    assert b.state.alt_agl_m == pytest.approx(b.scenario.start.alt_agl_m, abs=0.01)
    assert b.state.airspeed_mps == pytest.approx(b.scenario.start.airspeed_mps, abs=0.01)
    currents, volts = [], []
    for _ in range(int(2.0 / 0.02)):
        b.step()
        currents.append(b.battery.current_a)
        volts.append(b.battery.voltage_v)
    assert max(currents) < 30.0
    assert min(volts) > 15.5


def test_scenario_is_strict() -> None:
    for name in ("default", "calm", "windy"):
        assert load_scenario(name).start.lat_deg == pytest.approx(55.47)
    with pytest.raises(ScenarioError, match=r"wind\.speed"):
        from_dict({"wind": {"speed": 3.0}})
    with pytest.raises(ScenarioError, match="unknown key"):
        from_dict({"colour": "red"})
    with pytest.raises(ScenarioError, match="expected a finite number"):
        from_dict({"battery": {"r0_ohm": "low"}})
    with pytest.raises(ScenarioError, match="initial_mode"):
        from_dict({"initial_mode": "ACRO"})


def test_a_malformed_scenario_file_is_refused_with_its_file_and_place(tmp_path: Path) -> None:
    """``emplan-mav sim`` refuses it before starting anything: the SITL's loader names the
    file, and the line (YAML) or the field (schema)."""
    from emplan_mav.lab.simrun import flight_scenario

    broken = tmp_path / "broken.yaml"
    broken.write_text("seed: 1\nwind: {speed_mps: [\n")
    misspelt = tmp_path / "misspelt.yaml"
    misspelt.write_text("wind:\n  speed_mps: 3.0\n  gust: 2.0\n")
    with pytest.raises(ScenarioError, match=r"(?s)broken\.yaml: .*line 3, column 1"):
        flight_scenario(broken, tmp_path)
    with pytest.raises(ScenarioError, match=r"misspelt\.yaml: scenario\.wind\.gust: unknown key"):
        flight_scenario(misspelt, tmp_path)
    assert not (tmp_path / "scenario.yaml").exists()


def test_battery_failsafe_switches_to_rtl() -> None:
    b = _calm(battery_soc0=0.02, initial_mode="GUIDED")
    b.run_for(9.0)
    assert not b.failsafe  # below the threshold, but not yet for BATT_LOW_TIMER
    b.run_for(3.0)
    assert b.failsafe
    assert b.nav.mode == PlaneMode.RTL
    healthy = _calm(initial_mode="GUIDED")
    healthy.run_for(12.0)
    assert not healthy.failsafe


def test_truth_row_energy_is_the_integral_of_power() -> None:
    b = _calm()
    e = 0.0
    for _ in range(500):
        b.step()
        e += b.battery.voltage_v * b.battery.current_a * 0.02
    row = b.truth_row()
    assert row["energy_j"] == pytest.approx(e, rel=1e-9)
    assert float(row["power_w"]) == pytest.approx(
        b.motor_power_w + b.payload_power_w + b.scenario.vehicle.avionics_power_w)
    full = bat.open_circuit_energy_j(b.scenario.battery, 1.0) / 3600.0
    assert 70.0 < full < 80.0  # 4S 5000 mAh ≈ 74 Wh
    assert float(row["remaining_wh"]) < full
    assert 0.0 < float(row["usable_wh"]) < float(row["remaining_wh"])


@pytest.mark.parametrize(("power_w", "health"), [(90.0, 1.0), (150.0, 0.9), (40.0, 1.1)])
def test_deliverable_energy_is_what_a_discharge_to_cutoff_delivers(power_w: float,
                                                                    health: float) -> None:
    """The truth log's usable energy, from a part-used pack with RC polarisation, equals
    the energy a fine-step constant-power discharge delivers before the loaded voltage hits
    the cutoff, and it is less than the open-circuit energy (losses, energy below cutoff)."""
    p = replace(bat.BatteryParams(), capacity_factor=health)
    x = bat.initial_state(p)
    for k in range(3000):  # 5 min at a different load: the RC pairs are charged
        x = bat.step(k * 0.1, 0.1, x, 120.0, p)
    cutoff_v = 4 * 3.4
    predicted = bat.deliverable_energy_j(p, x, power_w, cutoff_v)
    y, e = x, 0.0
    while True:
        z = bat.step(0.0, 0.05, y, power_w, p)
        if z.voltage_v <= cutoff_v:
            break
        e, y = e + (z.energy_used_j - y.energy_used_j), z
    assert predicted == pytest.approx(e, rel=5e-3)
    assert predicted < bat.open_circuit_energy_j(p, x.soc)
    # no load: the open-circuit energy above the state of charge whose OCV is the cutoff
    at_rest = bat.deliverable_energy_j(p, x, 0.0, cutoff_v)
    assert predicted < at_rest < bat.open_circuit_energy_j(p, x.soc)


MISSIONS = Path(__file__).resolve().parents[1] / "missions"


@pytest.mark.skipif(not (MISSIONS / "agriculture.yaml").is_file(), reason="no missions/")
def test_mission_sets_payload_battery_and_start() -> None:
    from emplan_sim.mission import load_mission_file, payload_from_mission, scenario_with_mission

    m = load_mission_file(MISSIONS / "agriculture.yaml")
    sc = scenario_with_mission(load_scenario("calm"), m)
    params, table = payload_from_mission(m)
    assert sc.start.lat_deg == m.origin.lat_deg
    assert sc.battery.cells == m.battery.cell_count
    assert sc.battery.capacity_ah == pytest.approx(m.battery.capacity_mah / 1000.0)
    spec = m.payload.power_table
    for p in params:
        assert 1 <= p.component_id <= 255
        assert p.minimum <= p.default <= p.maximum
    # g(QoS) is the mission's table: at a grid point it returns the tabulated value
    grid_point = np.array([a[0] for a in spec.axes])
    assert table(grid_point) == pytest.approx(spec.values_array().reshape(-1)[0])
    b = Bridge(sc, power_table=table, qos_params=params)
    b.run_for(5.0)
    assert b.payload_power_w == pytest.approx(table(b.payload.qos), abs=1e-9)


@pytest.mark.skipif(not (MISSIONS / "agriculture.yaml").is_file(), reason="no missions/")
def test_a_mission_sets_roll_limit_deg_unless_the_scenario_s_is_stricter() -> None:
    """The SITL's autopilot is set up for the mission (ROLL_LIMIT_DEG its bank_limit_deg),
    unless the scenario's ROLL_LIMIT_DEG is stricter (sim/scenarios/roll-limit-30.yaml).
    docs/ardupilot.md row: "The forced roll's limits"."""
    import dataclasses

    from emplan_sim.mission import load_mission_file, scenario_with_mission

    m = load_mission_file(MISSIONS / "agriculture.yaml")
    assert m.vehicle.bank_limit_deg == 45.0
    loose = load_scenario("calm")
    loose = dataclasses.replace(loose, vehicle=dataclasses.replace(loose.vehicle,
                                                                   ROLL_LIMIT_DEG=60.0))
    assert scenario_with_mission(loose, m).vehicle.ROLL_LIMIT_DEG == 45.0
    strict = scenario_with_mission(load_scenario("roll-limit-30"), m)
    assert strict.vehicle.ROLL_LIMIT_DEG == 30.0
    assert strict.vehicle.STALL_PREVENTION == 1

"""Decode: sentinel mapping per field, units, vehicle clock, reboot; tlog round trip."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest

from emplan_mav.core.records import (
    AirDataRecord,
    AttitudeRecord,
    BatteryRecord,
    HeartbeatRecord,
    LocalPositionRecord,
    NavRecord,
    SmartBatteryRecord,
    WindRecord,
)
from emplan_mav.shell.link.codec import Codec, Message
from emplan_mav.shell.link.decode import (
    CommandAck,
    Decoder,
    LinkLost,
    LinkMonitor,
    LinkRestored,
    MessageInterval,
    ParamValue,
    VehicleClock,
    VehicleRebooted,
)
from emplan_mav.shell.link.tlog import (
    TlogWriter,
    iter_frames,
    iter_records,
    iter_timed_records,
)

U16 = 0xFFFF
_VEHICLE = Codec(1, 1)
_PAYLOAD = Codec(1, 42)
_RX = Codec(255, 191)


def msg(name: str, src: Codec = _VEHICLE, **fields: Any) -> Message:
    out = _RX.feed(src.encode_message(name, **fields))
    assert len(out) == 1
    return out[0]


def att(t_ms: int, roll: float = 0.1, **kw: float) -> Message:
    f: dict[str, Any] = {"roll": roll, "pitch": 0.0, "yaw": 0.0, "rollspeed": 0.0,
                         "pitchspeed": 0.0, "yawspeed": 0.0, **kw}
    return msg("ATTITUDE", time_boot_ms=t_ms, **f)


def battery(**over: Any) -> Message:
    f: dict[str, Any] = dict(id=0, battery_function=0, type=0, temperature=2500,
                             voltages=[4000, 4100, 4200] + [U16] * 7, current_battery=1234,
                             current_consumed=500, energy_consumed=50, battery_remaining=80,
                             voltages_ext=[0, 0, 0, 0])
    f.update(over)
    return msg("BATTERY_STATUS", **f)


def sys_status(**over: Any) -> Message:
    f: dict[str, Any] = dict(onboard_control_sensors_present=0,
                             onboard_control_sensors_enabled=0,
                             onboard_control_sensors_health=0, load=0, voltage_battery=12000,
                             current_battery=500, battery_remaining=70, drop_rate_comm=0,
                             errors_comm=0, errors_count1=0, errors_count2=0, errors_count3=0,
                             errors_count4=0)
    f.update(over)
    return msg("SYS_STATUS", **f)


def gpi(t_ms: int = 1000, **over: Any) -> Message:
    f: dict[str, Any] = dict(lat=473977419, lon=85455938, alt=488_123, relative_alt=120_500,
                             vx=1500, vy=-250, vz=-30, hdg=9000)
    f.update(over)
    return msg("GLOBAL_POSITION_INT", time_boot_ms=t_ms, **f)


def decode1(dec: Decoder, m: Message) -> Any:
    out = dec.decode(m)
    assert len(out) == 1, (out, dec.stats())
    return out[0]


@pytest.fixture
def dec() -> Decoder:
    d = Decoder(vehicle_system_id=1)
    d.decode(att(10_000))  # start the vehicle clock at 10 s
    return d


# ------------------------------------------------------------------ battery


def test_battery_status_units(dec: Decoder) -> None:
    """docs/ardupilot.md row: BATTERY_STATUS units and sentinels."""
    r = decode1(dec, battery())
    assert isinstance(r, BatteryRecord)
    assert r.t_s == 10.0
    assert r.voltage_v == pytest.approx(12.3)  # 4.0 + 4.1 + 4.2; UINT16_MAX cells ignored
    assert r.current_a == pytest.approx(12.34)  # cA
    assert r.current_consumed_mah == 500.0
    assert r.energy_consumed_j == pytest.approx(5000.0)  # hJ
    assert r.remaining_frac == pytest.approx(0.8)
    assert r.power_w == pytest.approx(12.3 * 12.34)
    assert r.source == "BATTERY_STATUS"


def test_battery_status_voltage_split_and_ext_cells(dec: Decoder) -> None:
    # ArduPilot without cell monitoring: cell 0 = min(total, 65534), cell 1 = remainder
    r = decode1(dec, battery(voltages=[65534, 1466] + [U16] * 8))
    assert r.voltage_v == pytest.approx(67.0)
    r = decode1(dec, battery(voltages=[3900] * 10, voltages_ext=[3800, 3700, 0, 0]))
    assert r.voltage_v == pytest.approx(39.0 + 7.5)


@pytest.mark.parametrize(("field", "value", "attr"), [
    ("voltages", [U16] * 10, "voltage_v"),
    ("current_battery", -1, "current_a"),
    ("current_consumed", -1, "current_consumed_mah"),
    ("energy_consumed", -1, "energy_consumed_j"),
    ("battery_remaining", -1, "remaining_frac"),
])
def test_battery_status_sentinels(dec: Decoder, field: str, value: Any, attr: str) -> None:
    """docs/ardupilot.md row: BATTERY_STATUS units and sentinels (-1: unknown)."""
    r = decode1(dec, battery(**{field: value}))
    assert getattr(r, attr) is None
    others = {"voltage_v", "current_a", "current_consumed_mah", "energy_consumed_j",
              "remaining_frac"} - {attr}
    assert all(getattr(r, o) is not None for o in others)


def smart_battery(**over: Any) -> Message:
    f: dict[str, Any] = dict(
        id=0, battery_function=0, type=0, capacity_full_specification=1600,
        capacity_full=1452, cycle_count=37, serial_number=b"PK-0042", device_name=b"x",
        weight=0, discharge_minimum_voltage=U16, charging_minimum_voltage=U16,
        resting_minimum_voltage=U16, charging_maximum_voltage=4200, cells_in_series=4,
        discharge_maximum_current=0, discharge_maximum_burst_current=0, manufacture_date=b"")
    f.update(over)
    return msg("SMART_BATTERY_INFO", **f)


def test_smart_battery_info_and_its_sentinels(dec: Decoder) -> None:
    """As ArduPilot's send_mavlink_smart_battery_info fills it: -1 for a capacity the gauge
    does not know, UINT16_MAX for the cycle count, 0 cells, an empty serial number."""
    r = decode1(dec, smart_battery())
    assert r == SmartBatteryRecord(t_s=10.0, battery_id=0, capacity_full_mah=1452.0,
                                   capacity_design_mah=1600.0, cycle_count=37,
                                   cells_in_series=4, serial_number="PK-0042")
    r = decode1(dec, smart_battery(capacity_full=-1, capacity_full_specification=-1,
                                   cycle_count=U16, cells_in_series=0, serial_number=b""))
    assert (r.capacity_full_mah, r.capacity_design_mah, r.cycle_count, r.cells_in_series,
            r.serial_number) == (None, None, None, None, None)
    assert decode1(dec, smart_battery(capacity_full=0)).capacity_full_mah is None
    assert dec.decode(smart_battery(src=_PAYLOAD)) == []  # not the autopilot's


def test_zero_volts_means_no_sensor(dec: Decoder) -> None:
    assert decode1(dec, battery(voltages=[0] + [U16] * 9)).voltage_v is None
    d = Decoder(sys_status_battery="always")
    d.decode(att(1000))
    assert decode1(d, sys_status(voltage_battery=0)).voltage_v is None


def test_sys_status_sentinels_and_fallback() -> None:
    d = Decoder(sys_status_battery="always")
    d.decode(att(5_000))
    r = decode1(d, sys_status())
    assert (r.voltage_v, r.current_a, r.remaining_frac, r.source) == (
        pytest.approx(12.0), pytest.approx(5.0), pytest.approx(0.7), "SYS_STATUS")
    r = decode1(d, sys_status(voltage_battery=U16, current_battery=-1, battery_remaining=-1))
    assert (r.voltage_v, r.current_a, r.remaining_frac) == (None, None, None)

    fb = Decoder()
    fb.decode(att(5_000))
    assert isinstance(decode1(fb, sys_status()), BatteryRecord)  # no BATTERY_STATUS yet
    fb.decode(battery())
    assert fb.decode(sys_status()) == []
    assert fb.stats().superseded == 1
    fb.decode(att(11_000))  # 6 s without BATTERY_STATUS: the fallback resumes
    assert decode1(fb, sys_status()).source == "SYS_STATUS"


# ------------------------------------------------------------------ navigation


def test_global_position_int_units(dec: Decoder) -> None:
    r = decode1(dec, gpi(12_340))
    assert isinstance(r, NavRecord)
    assert r.t_s == pytest.approx(12.34)  # its own time_boot_ms
    assert [r.lat_deg, r.lon_deg] == pytest.approx([47.3977419, 8.5455938])
    assert [r.alt_amsl_m, r.relative_alt_m] == pytest.approx([488.123, 120.5])
    assert [r.vn_mps, r.ve_mps, r.vd_mps] == pytest.approx([15.0, -2.5, -0.3])
    assert r.heading_rad == pytest.approx(math.pi / 2)
    assert decode1(dec, gpi(12_400, hdg=U16)).heading_rad is None


def test_global_position_without_fix_is_dropped(dec: Decoder) -> None:
    assert dec.decode(gpi(10_500, lat=0, lon=0)) == []
    assert dec.stats().no_position == 1


def test_local_position_attitude_vfr_hud(dec: Decoder) -> None:
    lp = decode1(dec, msg("LOCAL_POSITION_NED", time_boot_ms=10_100, x=1.0, y=-2.0, z=-50.0,
                          vx=10.0, vy=0.5, vz=-0.1))
    assert isinstance(lp, LocalPositionRecord)
    assert (lp.north_m, lp.east_m, lp.down_m, lp.vn_mps) == (1.0, -2.0, -50.0, 10.0)
    a = decode1(dec, att(10_200, roll=-0.5, rollspeed=0.25))
    assert isinstance(a, AttitudeRecord)
    assert (a.t_s, a.roll_rad, a.rollspeed_radps) == (10.2, -0.5, 0.25)
    h = decode1(dec, msg("VFR_HUD", airspeed=17.5, groundspeed=20.25, heading=90,
                         throttle=45, alt=130.0, climb=0.5))
    assert isinstance(h, AirDataRecord)
    assert (h.t_s, h.airspeed_mps, h.groundspeed_mps, h.alt_m, h.climb_mps,
            h.throttle_pct) == (10.2, 17.5, 20.25, 130.0, 0.5, 45.0)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_nonfinite_records_dropped(dec: Decoder, bad: float) -> None:
    assert dec.decode(att(10_300, roll=bad)) == []
    assert dec.decode(att(10_300, yawspeed=bad)) == []
    assert dec.decode(msg("VFR_HUD", airspeed=bad, groundspeed=1.0, heading=0, throttle=0,
                          alt=1.0, climb=0.0)) == []
    assert dec.decode(msg("LOCAL_POSITION_NED", time_boot_ms=10_300, x=bad, y=0.0, z=0.0,
                          vx=0.0, vy=0.0, vz=0.0)) == []
    assert dec.decode(msg("WIND", direction=bad, speed=3.0, speed_z=0.0)) == []
    assert dec.stats().nonfinite == 5


def test_wind_direction_is_where_it_comes_from(dec: Decoder) -> None:
    # ArduPlane sends degrees(atan2(-wind_e, -wind_n)) in -180..180
    w = decode1(dec, msg("WIND", direction=-90.0, speed=5.0, speed_z=0.2))
    assert isinstance(w, WindRecord)
    assert w.direction_from_rad == pytest.approx(1.5 * math.pi)  # from the west
    assert w.wind_e_mps == pytest.approx(5.0)  # so the air moves east
    assert w.wind_n_mps == pytest.approx(0.0, abs=1e-9)
    n = decode1(dec, msg("WIND", direction=0.0, speed=4.0, speed_z=0.0))
    assert n.wind_n_mps == pytest.approx(-4.0)  # from the north, blowing south


def test_heartbeat_any_component_and_armed(dec: Decoder) -> None:
    h = decode1(dec, msg("HEARTBEAT", type=1, autopilot=3, base_mode=128 | 1,
                         custom_mode=15, system_status=4))
    assert isinstance(h, HeartbeatRecord)
    assert (h.t_s, h.armed, h.custom_mode, h.component_id) == (10.0, True, 15, 1)
    p = decode1(dec, msg("HEARTBEAT", src=_PAYLOAD, type=18, autopilot=8, base_mode=0,
                         custom_mode=0, system_status=4))
    assert (p.component_id, p.armed) == (42, False)


def test_telemetry_only_from_the_autopilot(dec: Decoder) -> None:
    assert dec.decode(msg("ATTITUDE", src=_PAYLOAD, time_boot_ms=1, roll=0.0, pitch=0.0,
                          yaw=0.0, rollspeed=0.0, pitchspeed=0.0, yawspeed=0.0)) == []
    other = Decoder(vehicle_system_id=2)
    assert other.decode(att(1000)) == []
    assert (dec.stats().not_autopilot, other.stats().not_autopilot) == (1, 1)
    assert dec.clock.t_s == 10.0  # the payload's own boot time did not move the clock


def test_events() -> None:
    d = Decoder()
    d.decode(att(2000))
    ack = decode1(d, msg("COMMAND_ACK", command=511, result=0))
    assert isinstance(ack, CommandAck)
    assert ack.accepted
    pv = decode1(d, msg("PARAM_VALUE", src=_PAYLOAD, param_id="QOS_LEVEL", param_value=2.0,
                        param_type=9, param_count=1, param_index=0))
    assert pv == ParamValue(2.0, "QOS_LEVEL", 2.0, 1, 42, 9, 0, 1)
    # the answer to a read by name: index -1, 65535 in the uint16 field (docs/ardupilot.md
    # row: parameter handshake)
    pv = decode1(d, msg("PARAM_VALUE", param_id="BATT_FS_LOW_ACT", param_value=1.0,
                        param_type=2, param_count=900, param_index=65535))
    assert pv == ParamValue(2.0, "BATT_FS_LOW_ACT", 1.0, 1, 1, 2, None, 900)
    mi = decode1(d, msg("MESSAGE_INTERVAL", message_id=33, interval_us=40_000))
    assert isinstance(mi, MessageInterval)
    assert (mi.t_s, mi.msg_id, mi.rate_hz) == (2.0, 33, 25.0)
    assert decode1(d, msg("MESSAGE_INTERVAL", message_id=33, interval_us=-1)).rate_hz is None


# ------------------------------------------------------------------ clock


def test_no_clock_until_a_timed_message() -> None:
    d = Decoder()
    assert d.decode(battery()) == []
    assert d.stats().no_clock == 1
    hb = decode1(d, msg("HEARTBEAT", type=1, autopilot=3, base_mode=0, custom_mode=0,
                        system_status=3))
    assert hb.t_s == 0.0  # heartbeats are never dropped
    d.decode(msg("SYSTEM_TIME", time_unix_usec=0, time_boot_ms=7_500))
    assert decode1(d, battery()).t_s == 7.5


def test_clock_reorder_and_reboot() -> None:
    d = Decoder(reboot_threshold_s=3.0)
    d.decode(att(100_000))
    late = decode1(d, att(99_000))  # a reordered datagram: 1 s back
    assert late.t_s == 99.0
    assert d.clock.t_s == 100.0
    assert decode1(d, battery()).t_s == 100.0
    out = d.decode(att(1_500))  # 98.5 s back: the autopilot rebooted
    assert out[0] == VehicleRebooted(t_s=1.5, previous_t_s=100.0)
    assert isinstance(out[1], AttitudeRecord)
    assert decode1(d, battery()).t_s == 1.5
    assert d.stats().reboots == 1


def test_vehicle_clock_alone() -> None:
    c = VehicleClock(reboot_threshold_s=5.0)
    assert c.t_s is None
    assert c.observe(10_000) is None
    assert c.observe(6_000) is None  # 4 s back: below threshold
    assert c.t_s == 10.0
    assert c.observe(4_000) == VehicleRebooted(4.0, 10.0)


def test_link_monitor() -> None:
    lm = LinkMonitor(timeout_s=2.0)
    assert lm.poll(0.0) is None  # never seen: nothing to lose
    lm.heartbeat(1.0)
    assert lm.up
    assert lm.poll(2.9) is None
    lost = lm.poll(3.5)
    assert isinstance(lost, LinkLost)
    assert lost.silence_s == 2.5
    assert lm.poll(4.0) is None  # reported once
    assert not lm.up
    assert lm.heartbeat(6.0) == LinkRestored(outage_s=5.0)
    assert lm.up


# ------------------------------------------------------------------ tlog


def _flight_frames() -> tuple[list[bytes], Codec]:
    vehicle = Codec(1, 1)
    daemon = Codec(1, 191)
    frames: list[bytes] = [vehicle.encode_message("HEARTBEAT", type=1, autopilot=3,
                                                  base_mode=129, custom_mode=15,
                                                  system_status=4)]
    for k in range(20):
        t = 1000 + 40 * k
        frames.append(vehicle.encode_message("ATTITUDE", time_boot_ms=t, roll=0.01 * k,
                                             pitch=0.0, yaw=0.0, rollspeed=0.0,
                                             pitchspeed=0.0, yawspeed=0.0))
        frames.append(daemon.set_attitude_target_roll(1, 1, 0.02 * k))
        if k % 5 == 0:
            frames.append(vehicle.encode_message(
                "BATTERY_STATUS", id=0, battery_function=0, type=0, temperature=0,
                voltages=[12000] + [U16] * 9, current_battery=1000, current_consumed=k,
                energy_consumed=k, battery_remaining=90, voltages_ext=[0] * 4))
    return frames, daemon


def test_tlog_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "flight.tlog"
    frames, _ = _flight_frames()
    with TlogWriter(path) as w:
        for k, f in enumerate(frames):
            w.write(f, t_unix_s=1.7e9 + 0.01 * k)
    entries = list(iter_frames(path))
    assert [f for _, f in entries] == frames
    assert entries[3][0] == pytest.approx(1.7e9 + 0.03)
    items = list(iter_records(path))
    timed = list(iter_timed_records(path))
    assert [i for _, i in timed] == items
    assert timed[0][0] == pytest.approx(1.7e9)
    atts = [r for r in items if isinstance(r, AttitudeRecord)]
    bats = [r for r in items if isinstance(r, BatteryRecord)]
    assert len(atts) == 20
    assert [r.roll_rad for r in atts] == pytest.approx([0.01 * k for k in range(20)])
    assert [r.t_s for r in bats] == pytest.approx([1.0, 1.2, 1.4, 1.6])
    assert [r.current_consumed_mah for r in bats] == [0.0, 5.0, 10.0, 15.0]


def test_tlog_readable_by_pymavlink(tmp_path: Path) -> None:
    from pymavlink import mavutil

    path = tmp_path / "flight.tlog"
    frames, _ = _flight_frames()
    with TlogWriter(path) as w:
        for k, f in enumerate(frames):
            w.write(f, t_unix_s=1.7e9 + 0.01 * k)
    conn = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    seen: list[tuple[str, int, float]] = []
    while (m := conn.recv_match()) is not None:
        seen.append((m.get_type(), m.get_srcComponent(), m._timestamp))
    conn.close()
    assert [s[0] for s in seen].count("SET_ATTITUDE_TARGET") == 20
    assert {s[1] for s in seen if s[0] == "SET_ATTITUDE_TARGET"} == {191}
    assert len(seen) == len(frames)
    assert seen[-1][2] == pytest.approx(1.7e9 + 0.01 * (len(frames) - 1), abs=1e-5)


def test_tlog_damage_skipped(tmp_path: Path) -> None:
    path = tmp_path / "damaged.tlog"
    frames, _ = _flight_frames()
    with TlogWriter(path) as w:
        for k, f in enumerate(frames):
            w.write(f, t_unix_s=1.7e9 + k)
    data = bytearray(path.read_bytes())
    mid = len(data) // 2
    data[mid:mid] = b"\x00garbage\x13\x37"
    path.write_bytes(bytes(data[:-5]))  # and a torn last entry
    got = [r for r in iter_records(path) if isinstance(r, AttitudeRecord)]
    assert 17 <= len(got) <= 20
    assert [r.t_s for r in got] == sorted(r.t_s for r in got)

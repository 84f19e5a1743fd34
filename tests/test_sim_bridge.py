"""The bridge seen from a plain pymavlink client over loopback UDP (lockstep, in-process).

The bridge sends to the client's UDP port (like MAVProxy ``--out``); the client answers to the
address it heard from.  The test advances simulated time in small chunks and drains the
client's socket in between, so the run is deterministic and fast.
"""

from __future__ import annotations

import hashlib
import itertools
import math
import os
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav

from emplan_sim.bridge import Bridge
from emplan_sim.mavlink_endpoint import UdpOut
from emplan_sim.scenario import load_scenario

ROLL_ONLY_MASK = 0b11000110  # attitude ignored, roll-rate bit clear: roll from q only


class Client:
    def __init__(self, scenario_name: str = "default", **kw: Any) -> None:
        self.conn = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255,
                                               source_component=190, dialect="ardupilotmega")
        port = self.conn.port.getsockname()[1]
        self.transport = UdpOut("127.0.0.1", port)
        self.bridge = Bridge(replace(load_scenario(scenario_name), **kw), self.transport)
        self.msgs: list[Any] = []
        self.advance(1.0)  # first packets: the client learns the bridge's address

    def drain(self) -> list[Any]:
        out = []
        while (m := self.conn.recv_match(blocking=False)) is not None:
            if m.get_type() != "BAD_DATA":
                out.append(m)
        self.msgs.extend(out)
        return out

    def advance(self, seconds: float, chunk_s: float = 0.1) -> list[Any]:
        out = []
        for _ in range(round(seconds / chunk_s)):
            self.bridge.run_for(chunk_s)
            out.extend(self.drain())
        return out

    def ack(self, command: int, within_s: float = 0.2) -> int:
        for m in self.advance(within_s, 0.02):
            if m.get_type() == "COMMAND_ACK" and m.command == command:
                return int(m.result)
        raise AssertionError(f"no COMMAND_ACK for {command}")

    def set_mode(self, mode: int) -> int:
        self.conn.mav.command_long_send(1, 1, mav.MAV_CMD_DO_SET_MODE, 0,
                                        mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode,
                                        0, 0, 0, 0, 0)
        return self.ack(mav.MAV_CMD_DO_SET_MODE)

    def close(self) -> None:
        self.conn.close()
        self.transport.close()


@pytest.fixture
def client() -> Iterator[Client]:
    c = Client()
    yield c
    c.close()


def _last(msgs: list[Any], kind: str) -> Any:
    return [m for m in msgs if m.get_type() == kind][-1]


def _q_roll(roll_rad: float) -> list[float]:
    return [math.cos(roll_rad / 2), math.sin(roll_rad / 2), 0.0, 0.0]


def test_heartbeat_and_streams(client: Client) -> None:
    msgs = client.advance(4.0)
    kinds = {m.get_type() for m in msgs}
    for k in ("HEARTBEAT", "SYS_STATUS", "BATTERY_STATUS", "GLOBAL_POSITION_INT",
              "LOCAL_POSITION_NED", "ATTITUDE", "VFR_HUD", "WIND", "SYSTEM_TIME"):
        assert k in kinds
    hb = [m for m in msgs if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1][-1]
    assert (hb.type, hb.autopilot, hb.custom_mode) == (
        mav.MAV_TYPE_FIXED_WING, mav.MAV_AUTOPILOT_ARDUPILOTMEGA, 12)
    assert any(m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 100 for m in msgs)
    att = [m for m in msgs if m.get_type() == "ATTITUDE"]
    assert 36 <= len(att) <= 44  # 10 Hz default over 4 s
    # the simulated clock: time_boot_ms and SYSTEM_TIME follow sim time
    st = _last(msgs, "SYSTEM_TIME")
    assert st.time_boot_ms == pytest.approx(client.bridge.t_s * 1000, abs=1100)
    assert st.time_unix_usec - st.time_boot_ms * 1000 == int(1_780_000_000 * 1e6)
    wind = _last(msgs, "WIND")
    assert wind.direction == pytest.approx(-90.0, abs=45.0)  # default wind FROM the west


def test_set_message_interval_as_arduplane(client: Client) -> None:
    """docs/ardupilot.md row: SET_MESSAGE_INTERVAL. The interval in µs is cast to an
    integer: 0 is the default, -1 stops, any other negative is DENIED, under 1000 µs is
    1 ms, over 60 s is 60 s; param3 not 0 and a message with no ap_message are DENIED."""
    c = client.conn.mav
    smi = mav.MAV_CMD_SET_MESSAGE_INTERVAL
    att = mav.MAVLINK_MSG_ID_ATTITUDE

    def ask(mid: int, us: float, p3: float = 0.0) -> int:
        c.command_long_send(1, 1, smi, 0, mid, us, p3, 0, 0, 0, 0)
        return client.ack(smi)

    assert ask(att, 40_000.0) == mav.MAV_RESULT_ACCEPTED
    assert client.bridge.endpoint._intervals_ms[att] == 40
    got = [m for m in client.advance(2.0) if m.get_type() == "ATTITUDE"]
    assert 45 <= len(got) <= 55  # 25 Hz
    assert ask(att, 40_000.0, p3=1.0) == mav.MAV_RESULT_DENIED
    assert ask(att, -2.0) == mav.MAV_RESULT_DENIED
    assert ask(mav.MAVLINK_MSG_ID_SMART_BATTERY_INFO, 1e6) == mav.MAV_RESULT_DENIED
    assert ask(att, 500.0) == mav.MAV_RESULT_ACCEPTED
    assert client.bridge.endpoint._intervals_ms[att] == 1
    assert ask(att, 9e7) == mav.MAV_RESULT_ACCEPTED
    assert client.bridge.endpoint._intervals_ms[att] == 60_000
    assert ask(att, -1.0) == mav.MAV_RESULT_ACCEPTED
    client.advance(0.3)
    assert not [m for m in client.advance(2.0) if m.get_type() == "ATTITUDE"]
    assert ask(att, 0.0) == mav.MAV_RESULT_ACCEPTED  # back to the default, 10 Hz
    got = [m for m in client.advance(2.0) if m.get_type() == "ATTITUDE"]
    assert 17 <= len(got) <= 23


def test_mode_change_to_guided_is_acknowledged(client: Client) -> None:
    assert client.set_mode(15) == mav.MAV_RESULT_ACCEPTED
    assert client.set_mode(99) == mav.MAV_RESULT_FAILED
    client.conn.mav.set_mode_send(1, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 12)
    assert client.ack(mav.MAVLINK_MSG_ID_SET_MODE) == mav.MAV_RESULT_ACCEPTED  # as ArduPilot
    client.conn.mav.set_mode_send(1, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 15)
    client.ack(mav.MAVLINK_MSG_ID_SET_MODE)
    msgs = client.advance(1.2)
    hb = [m for m in msgs if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1][-1]
    assert hb.custom_mode == 15


def test_roll_only_attitude_target_then_loiter_after_timeout(client: Client) -> None:
    """docs/ardupilot.md row: GUIDED_TIMEOUT. The forced roll is flown for GUIDED_TIMEOUT
    (3 s, its default) after the last SET_ATTITUDE_TARGET, then the loiter at the guided
    point."""
    assert client.set_mode(15) == mav.MAV_RESULT_ACCEPTED
    entry = _last(client.msgs, "LOCAL_POSITION_NED")
    alt0 = _last(client.msgs, "GLOBAL_POSITION_INT").relative_alt / 1000.0
    roll_cmd = math.radians(30.0)
    rolls: list[tuple[float, float]] = []
    alts: list[float] = []
    t_start = client.bridge.t_s
    for _ in range(100):  # 10 s at 10 Hz
        client.conn.mav.set_attitude_target_send(0, 1, 1, ROLL_ONLY_MASK, _q_roll(roll_cmd),
                                                 0, 0, 0, 0)
        for m in client.advance(0.1):
            if m.get_type() == "ATTITUDE":
                rolls.append((m.time_boot_ms / 1000.0 - t_start, m.roll))
            elif m.get_type() == "GLOBAL_POSITION_INT":
                alts.append(m.relative_alt / 1000.0)
    reached = [t for t, r in rolls if abs(r - roll_cmd) < math.radians(3.0)]
    assert reached
    assert reached[0] < 2.0
    assert all(abs(r - roll_cmd) < math.radians(4.0) for t, r in rolls if t > 2.5)
    assert max(abs(a - alt0) for a in alts) < 3.0
    # stream stops: still banked for the 3 s timeout, then loiters about the guided point
    t_stop = client.bridge.t_s
    after = client.advance(2.5)
    assert all(abs(m.roll - roll_cmd) < math.radians(5.0) for m in after
               if m.get_type() == "ATTITUDE" and m.time_boot_ms / 1000.0 > t_stop + 0.5)
    assert client.bridge.nav_target_source() == "forced"
    client.advance(1.0)
    assert client.bridge.nav_target_source() == "loiter"
    client.advance(45.0)
    pos = [m for m in client.advance(20.0) if m.get_type() == "LOCAL_POSITION_NED"]
    r = [math.hypot(m.x - entry.x, m.y - entry.y) for m in pos]
    assert abs(sum(r) / len(r) - 60.0) < 10.0
    hb = [m for m in client.msgs if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1]
    assert hb[-1].custom_mode == 15


def test_attitude_mask_semantics(client: Client) -> None:
    """docs/ardupilot.md row: SET_ATTITUDE_TARGET's type_mask and quaternion (ignored
    outside GUIDED; all angles, roll only; the throttle)."""
    b = client.bridge
    client.conn.mav.set_attitude_target_send(0, 1, 1, ROLL_ONLY_MASK, _q_roll(0.3), 0, 0, 0, 0)
    client.advance(0.1)
    assert b.nav.forced_roll_t_s < 0  # ignored outside GUIDED
    client.set_mode(15)
    q = [math.cos(0.1), math.sin(0.1), 0.0, 0.0]  # roll 0.2 rad
    client.conn.mav.set_attitude_target_send(0, 1, 1, 0b00000111, q, 0, 0, 0, 0.7)
    client.advance(0.1)
    assert b.nav.forced_roll_rad == pytest.approx(0.2, abs=1e-5)
    assert b.nav.forced_pitch_t_s > 0
    assert b.nav.forced_throttle == pytest.approx(0.7)
    t_pitch = b.nav.forced_pitch_t_s
    client.conn.mav.set_attitude_target_send(0, 1, 1, ROLL_ONLY_MASK, _q_roll(-0.4), 0, 0, 0,
                                             0)
    client.advance(0.1)
    assert b.nav.forced_roll_rad == pytest.approx(-0.4, abs=1e-5)
    assert b.nav.forced_pitch_t_s == t_pitch  # roll only


def test_guided_commands_ack_like_arduplane(client: Client) -> None:
    """docs/ardupilot.md rows: GUIDED_CHANGE_SPEED (FAILED outside GUIDED or the airspeed
    envelope, DENIED for another speed type), DO_REPOSITION's radius (80 m flown),
    GUIDED_CHANGE_ALTITUDE, GUIDED_CHANGE_HEADING param1-3."""
    c = client.conn.mav
    speed = mav.MAV_CMD_GUIDED_CHANGE_SPEED
    c.command_int_send(1, 1, 0, speed, 0, 0, 0, 20.0, 0, 0, 0, 0, 0)
    assert client.ack(speed) == mav.MAV_RESULT_FAILED  # not in GUIDED
    lat, lon = 55.4700 + 200 / 111_320, 10.3300
    repo = mav.MAV_CMD_DO_REPOSITION
    c.command_int_send(1, 1, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, repo, 0, 0, -1, 0, 80, 0,
                       int(lat * 1e7), int(lon * 1e7), 110.0)
    assert client.ack(repo) == mav.MAV_RESULT_FAILED  # no CHANGE_MODE flag, not GUIDED
    c.command_int_send(1, 1, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, repo, 0, 0, -1,
                       mav.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE, 80, 0,
                       int(lat * 1e7), int(lon * 1e7), 110.0)
    assert client.ack(repo) == mav.MAV_RESULT_ACCEPTED
    assert client.bridge.custom_mode == 15
    c.command_int_send(1, 1, 0, speed, 0, 0, 0, 20.0, 0, 0, 0, 0, 0)
    assert client.ack(speed) == mav.MAV_RESULT_ACCEPTED
    c.command_int_send(1, 1, 0, speed, 0, 0, 0, 40.0, 0, 0, 0, 0, 0)
    assert client.ack(speed) == mav.MAV_RESULT_FAILED  # outside the airspeed envelope
    c.command_int_send(1, 1, 0, speed, 0, 0, 1, 15.0, 0, 0, 0, 0, 0)
    assert client.ack(speed) == mav.MAV_RESULT_DENIED  # ground speed: unsupported type
    alt = mav.MAV_CMD_GUIDED_CHANGE_ALTITUDE
    c.command_int_send(1, 1, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, alt, 0, 0, 0, 0, 0, 0,
                       0, 0, 0.0)
    assert client.ack(alt) == mav.MAV_RESULT_DENIED
    hdg = mav.MAV_CMD_GUIDED_CHANGE_HEADING
    c.command_int_send(1, 1, 0, hdg, 0, 0, 1, 400.0, 0, 0, 0, 0, 0)
    assert client.ack(hdg) == mav.MAV_RESULT_DENIED
    client.advance(70.0)
    pos = [m for m in client.advance(25.0) if m.get_type() == "GLOBAL_POSITION_INT"]
    d = [math.hypot((m.lat * 1e-7 - lat) * 111_320,
                    (m.lon * 1e-7 - lon) * 111_320 * math.cos(math.radians(lat))) for m in pos]
    assert abs(sum(d) / len(d) - 80.0) < 12.0
    assert abs(pos[-1].relative_alt / 1000.0 - 110.0) < 4.0
    vfr = _last(client.msgs, "VFR_HUD")
    assert vfr.airspeed == pytest.approx(20.0, abs=1.5)
    # a course over ground replaces the loiter until HEADING_TYPE_DEFAULT (param3: the
    # lateral acceleration of a 45° bank)
    c.command_int_send(1, 1, 0, hdg, 0, 0, 0, 90.0, 9.80665, 0, 0, 0, 0)
    assert client.ack(hdg) == mav.MAV_RESULT_ACCEPTED
    client.advance(20.0)
    gpi = [m for m in client.advance(5.0) if m.get_type() == "GLOBAL_POSITION_INT"]
    course = [math.degrees(math.atan2(m.vy, m.vx)) for m in gpi]
    assert all(abs(cg - 90.0) < 12.0 for cg in course)
    c.command_int_send(1, 1, 0, hdg, 0, 0, 2, 0.0, 0, 0, 0, 0, 0)
    assert client.ack(hdg) == mav.MAV_RESULT_ACCEPTED
    assert client.bridge.nav_target_source() == "loiter"



def _heading(client: Client, param1: int, deg: float, param3: float) -> None:
    hdg = mav.MAV_CMD_GUIDED_CHANGE_HEADING
    client.conn.mav.command_int_send(1, 1, 0, hdg, 0, 0, param1, deg, param3, 0, 0, 0, 0)
    assert client.ack(hdg) == mav.MAV_RESULT_ACCEPTED


def _fly_sampled(client: Client, seconds: float) -> dict[str, list[float]]:
    """Advance ``seconds``; the truth each 0.1 s: roll, yaw and course over ground (deg)."""
    out: dict[str, list[float]] = {"roll": [], "yaw": [], "course": []}
    for _ in range(round(seconds / 0.1)):
        client.advance(0.1)
        s = client.bridge.state
        out["roll"].append(math.degrees(s.roll_rad))
        out["yaw"].append(math.degrees(s.yaw_rad) % 360.0)
        out["course"].append(math.degrees(math.atan2(s.ve_mps, s.vn_mps)) % 360.0)
    return out


def test_change_heading_banks_at_most_atan_param3_over_g() -> None:
    """docs/ardupilot.md row: GUIDED_CHANGE_HEADING param3. As ArduPlane's
    ModeGuided::update, the bank towards a heading target is clamped at
    atan(max(param3, 0.05)/g): param3 = 0 (what course mode used to send) is 0.29° of bank,
    a 90° turn at it takes minutes; g·tan(30°) turns at 30°, and not beyond."""
    client = Client("calm")
    try:
        assert client.set_mode(15) == mav.MAV_RESULT_ACCEPTED
        client.advance(30.0)  # loitering at the guided point, banked
        course0 = math.degrees(math.atan2(client.bridge.state.ve_mps, client.bridge.state.vn_mps))
        _heading(client, 0, (course0 + 90.0) % 360.0, 0.0)
        _fly_sampled(client, 8.0)  # the loiter's bank unwinds
        slow = _fly_sampled(client, 20.0)
        assert max(abs(r) for r in slow["roll"]) < 0.5, max(abs(r) for r in slow["roll"])
        assert abs(math.degrees(math.atan(0.05 / 9.80665)) - 0.29) < 0.01
        # 0.29° at 16 m/s is 0.18°/s: the course hardly moved
        turned = (slow["course"][-1] - slow["course"][0] + 180.0) % 360.0 - 180.0
        assert abs(turned) < 8.0, turned
        _heading(client, 0, (course0 + 90.0) % 360.0, 9.80665 * math.tan(math.radians(30.0)))
        fast = _fly_sampled(client, 10.0)
        peak = max(abs(r) for r in fast["roll"])
        assert 26.0 < peak < 32.0, peak
        assert client.bridge.nav_target_source() == "heading"
    finally:
        client.close()


@pytest.mark.parametrize("param1", [0, 1])
def test_change_heading_type_course_over_ground_or_heading(param1: int) -> None:
    """docs/ardupilot.md rows: GUIDED_CHANGE_HEADING param1, the heading target's lack of a
    timeout. In 8 m/s from the north, a target of 90° is the course over ground for type 0
    (the nose crabs 30° into the wind) and the yaw for type 1 (the track drifts 27° south of
    it); the target is held for a minute without another command, until a DO_REPOSITION
    clears it (handle_command_int_do_reposition)."""
    calm = load_scenario("calm")
    client = Client("calm", wind=replace(calm.wind, speed_mps=8.0, direction_from_deg=0.0))
    try:
        assert client.set_mode(15) == mav.MAV_RESULT_ACCEPTED
        client.advance(5.0)
        _heading(client, param1, 90.0, 9.80665)
        _fly_sampled(client, 40.0)
        held = _fly_sampled(client, 60.0)  # no command for a minute: no timeout
        yaw = sum(held["yaw"]) / len(held["yaw"])
        course = sum(held["course"]) / len(held["course"])
        flown = course if param1 == 0 else yaw
        assert abs(flown - 90.0) < 3.0, (yaw, course)
        assert yaw + 20.0 < course, (yaw, course)  # crabbed into the wind, or drifting
        assert client.bridge.nav_target_source() == "heading"
        repo = mav.MAV_CMD_DO_REPOSITION
        lat, lon = 55.4700, 10.3300
        client.conn.mav.command_int_send(1, 1, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, repo, 0,
                                         0, -1, 0, 80, 0, int(lat * 1e7), int(lon * 1e7),
                                         100.0)
        assert client.ack(repo) == mav.MAV_RESULT_ACCEPTED
        assert client.bridge.nav_target_source() == "loiter"
    finally:
        client.close()


@pytest.mark.parametrize("scenario", ["calm", "default"])
def test_battery_status_units_and_energy_integral(scenario: str) -> None:
    """docs/ardupilot.md row: BATTERY_STATUS units and sentinels (as send_battery_status
    for a monitor without cell voltages)."""
    client = Client(scenario)
    try:
        _battery_status_checks(client, noisy=scenario != "calm")
    finally:
        client.close()


def _battery_status_checks(client: Client, noisy: bool) -> None:
    c = client.conn.mav
    c.command_long_send(1, 1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                        mav.MAVLINK_MSG_ID_BATTERY_STATUS, 100_000, 0, 0, 0, 0, 0)
    assert client.ack(mav.MAV_CMD_SET_MESSAGE_INTERVAL) == mav.MAV_RESULT_ACCEPTED
    msgs = client.advance(60.0)
    # BATTERY_STATUS has no timestamp: take the ATTITUDE sent in the same 20 ms tick after it
    bs, times = [], []
    for i, m in enumerate(msgs):
        if m.get_type() == "BATTERY_STATUS":
            nxt = next((a for a in msgs[i:] if a.get_type() == "ATTITUDE"), None)
            if nxt is not None:
                bs.append(m)
                times.append(nxt.time_boot_ms / 1000.0)
    assert 588 <= len(bs) <= 610  # 10 Hz honoured
    last = bs[-1]
    b = client.bridge
    tol_mv, tol_ca = (60, 25) if noisy else (10, 5)
    assert last.voltages[0] == pytest.approx(b.sensed_voltage_v * 1000, abs=tol_mv)  # mV
    assert 12_000 < last.voltages[0] < 17_000
    assert list(last.voltages[1:]) == [65535] * 9
    assert list(last.voltages_ext) == [0, 0, 0, 0]
    assert last.temperature == 32767
    if not noisy:  # steady flight: the last report is the present current
        assert last.current_battery == pytest.approx(b.battery.current_a * 100, abs=tol_ca)
    assert 300 < last.current_battery < 1000
    assert last.current_consumed == pytest.approx(b.sensed_mah, abs=1.0)  # mAh
    assert last.battery_remaining == int(100 * (1 - b.sensed_mah / 5000.0))
    assert last.time_remaining == 0
    sys = _last(msgs, "SYS_STATUS")
    assert sys.voltage_battery == pytest.approx(last.voltages[0], abs=60)
    # energy_consumed (hJ) agrees with the integral of V·I over the stream
    e_int = 0.0
    assert all(t1 - t0 == pytest.approx(0.1, abs=1e-6) for t0, t1 in itertools.pairwise(times))
    for k, (a, z) in enumerate(itertools.pairwise(bs)):
        dt = times[k + 1] - times[k]
        e_int += dt * 0.5 * (a.voltages[0] * a.current_battery + z.voltages[0]
                             * z.current_battery) * 1e-5
    e_rep = (bs[-1].energy_consumed - bs[0].energy_consumed) * 100.0
    # the report is whole hJ: ±100 J quantisation at each end, plus 0.5 % for 10 Hz sampling
    assert e_rep == pytest.approx(e_int, abs=200.0 + 0.005 * e_int)
    assert 40.0 < e_int / 60.0 < 140.0  # watts: the aircraft is really flying on it
    c.command_long_send(1, 1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                        mav.MAVLINK_MSG_ID_BATTERY_STATUS, -1, 0, 0, 0, 0, 0)
    client.ack(mav.MAV_CMD_SET_MESSAGE_INTERVAL)
    assert not [m for m in client.advance(3.0) if m.get_type() == "BATTERY_STATUS"]


def test_a_smart_battery_reports_like_ardupilots_smbus_monitor() -> None:
    """A smart pack's BATTERY_STATUS is an SMBus monitor's: no energy counter, the consumed
    charge the gauge's full-charge less its remaining capacity, the percentage of the
    gauge's capacity; SMART_BATTERY_INFO on request carries that full-charge capacity."""
    sc = load_scenario("calm")
    client = Client("calm", battery=replace(sc.battery, smart=True, gauge_capacity_error=0.03),
                    battery_soc0=0.9, autopilot_smart_battery_info=True)
    try:
        c = client.conn.mav
        full_mah = client.bridge.scenario.battery.gauge_capacity_full_mah
        bs = [m for m in client.advance(30.0) if m.get_type() == "BATTERY_STATUS"]
        assert len(bs) > 20
        assert {m.energy_consumed for m in bs} == {-1}
        sensed = client.bridge.gauge_mah
        assert 30 < sensed < 150  # the aircraft is really flying on it (about 6 A)
        left_mah = int(full_mah * 0.9 - sensed)
        assert bs[-1].current_consumed == pytest.approx(full_mah - left_mah, abs=2.0)
        assert bs[-1].battery_remaining == pytest.approx(100 * left_mah / full_mah, abs=1.0)
        c.command_long_send(1, 1, mav.MAV_CMD_REQUEST_MESSAGE, 0,
                            mav.MAVLINK_MSG_ID_SMART_BATTERY_INFO, 0, 0, 0, 0, 0, 0)
        infos = []
        for m in client.advance(0.5, 0.02):
            if m.get_type() == "COMMAND_ACK" and m.command == mav.MAV_CMD_REQUEST_MESSAGE:
                assert m.result == mav.MAV_RESULT_ACCEPTED
            if m.get_type() == "SMART_BATTERY_INFO":
                infos.append(m)
        assert [m.capacity_full for m in infos] == [round(full_mah)]
        b = sc.battery  # the gauge's error is on the pack's true capacity
        assert full_mah == pytest.approx(b.capacity_ah * b.capacity_factor * 1030.0)
    finally:
        client.close()


def test_mainline_refuses_smart_battery_info_even_for_a_smart_pack() -> None:
    """Mainline ArduPilot maps no ap_message to SMART_BATTERY_INFO
    (``mavlink_id_to_ap_message_id``), so ``handle_command_request_message`` answers FAILED
    and sends nothing, whatever the pack; the pack is still an SMBus monitor in
    BATTERY_STATUS. docs/ardupilot.md row: "SMART_BATTERY_INFO on request"."""
    sc = load_scenario("calm")
    assert sc.autopilot_smart_battery_info is False  # mainline by default
    client = Client("calm", battery=replace(sc.battery, smart=True))
    try:
        c = client.conn.mav
        c.command_long_send(1, 1, mav.MAV_CMD_REQUEST_MESSAGE, 0,
                            mav.MAVLINK_MSG_ID_SMART_BATTERY_INFO, 0, 0, 0, 0, 0, 0)
        got = client.advance(1.0, 0.02)
        acks = [m.result for m in got if m.get_type() == "COMMAND_ACK"
                and m.command == mav.MAV_CMD_REQUEST_MESSAGE]
        assert acks == [mav.MAV_RESULT_FAILED]
        assert not [m for m in got if m.get_type() == "SMART_BATTERY_INFO"]
        assert {m.energy_consumed for m in got if m.get_type() == "BATTERY_STATUS"} == {-1}
    finally:
        client.close()


def test_payload_component_params_and_power(client: Client) -> None:
    c = client.conn.mav
    b = client.bridge
    p_before = b.payload.power_w(0.0)
    c.param_set_send(1, 100, b"QOS_RATE", 3.0, mav.MAV_PARAM_TYPE_REAL32)
    pv = [m for m in client.advance(0.2) if m.get_type() == "PARAM_VALUE"]
    assert pv
    assert pv[-1].get_srcComponent() == 100
    assert (pv[-1].param_id, pv[-1].param_value, pv[-1].param_count) == ("QOS_RATE", 3.0, 1)
    assert b.payload.power_w(0.0) == pytest.approx(p_before + 4.0, abs=1.0)
    c.param_set_send(1, 100, b"QOS_RATE", 9.0, mav.MAV_PARAM_TYPE_REAL32)  # out of range
    pv = [m for m in client.advance(0.2) if m.get_type() == "PARAM_VALUE"]
    assert pv[-1].param_value == 3.0
    c.param_request_list_send(1, 100)
    c.param_request_read_send(1, 100, b"QOS_RATE", -1)
    pv = [m for m in client.advance(0.2) if m.get_type() == "PARAM_VALUE"]
    assert [(m.param_id, m.param_value, m.param_index) for m in pv] == [("QOS_RATE", 3.0, 0)] * 2
    c.param_set_send(1, 1, b"QOS_RATE", 0.0, mav.MAV_PARAM_TYPE_REAL32)  # not the payload
    client.advance(0.2)
    assert float(b.payload.qos[0]) == 3.0


def _telemetry_digest(seed: int, seconds: float) -> str:
    """SHA-256 of every byte the bridge sends, with the same inputs at the same ticks."""
    h = hashlib.sha256()
    sc = replace(load_scenario("default"), seed=seed)
    b = Bridge(sc, None, tap=h.update)
    enc = mav.MAVLink(None, srcSystem=255, srcComponent=190)
    b.run_for(min(seconds, 60.0))
    b.endpoint.feed(enc.command_long_encode(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, 15, 0, 0, 0,
                                            0, 0).pack(enc), b.telemetry())
    for _ in range(100):
        b.endpoint.feed(enc.set_attitude_target_encode(0, 1, 1, ROLL_ONLY_MASK,
                                                       _q_roll(-0.4), 0, 0, 0, 0).pack(enc),
                        b.telemetry())
        b.run_for(0.1)
    b.run_for(max(seconds - b.t_s, 0.0))
    return h.hexdigest()


def test_ten_minute_flight_is_reproducible_bit_for_bit() -> None:
    a = _telemetry_digest(3, 600.0)
    assert a == _telemetry_digest(3, 600.0)
    assert _telemetry_digest(3, 30.0) != _telemetry_digest(4, 30.0)


def test_tcp_server_endpoint() -> None:
    from emplan_sim.mavlink_endpoint import TcpServer

    server = TcpServer(0)
    bridge = Bridge(load_scenario("calm"), server)
    conn = mavutil.mavlink_connection(f"tcp:127.0.0.1:{server.local_port}",
                                      source_system=255, dialect="ardupilotmega")
    try:
        bridge.run_for(1.0)
        conn.mav.command_long_send(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, 15, 0, 0, 0, 0, 0)
        got = []
        for _ in range(20):
            bridge.run_for(0.1)
            while (m := conn.recv_match(blocking=False)) is not None:
                got.append(m)
        assert any(m.get_type() == "COMMAND_ACK" and m.result == 0 for m in got)
        assert bridge.custom_mode == 15
    finally:
        conn.close()
        server.close()


def test_cli_streams_to_udp_with_mission_and_truth_log(tmp_path: Path) -> None:
    import csv
    import socket
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": f"{root}{os.pathsep}{root / '.devpath'}"}
    # the subcommand module alone (configure/run), as emplan_mav.cli drives it
    runner = ("import argparse, sys; from emplan_sim import cli; "
              "p = argparse.ArgumentParser(); cli.configure(p); "
              "sys.exit(cli.run(p.parse_args(sys.argv[1:])))")
    mission = root / "missions" / "agriculture.yaml"
    extra = ["--mission", str(mission)] if mission.is_file() else []
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    sink.settimeout(20.0)
    port = sink.getsockname()[1]
    truth = tmp_path / "truth.csv"
    try:
        proc = subprocess.run(
            [sys.executable, "-c", runner, "--scenario", "calm", "--speedup", "0",
             "--duration", "5", "--seed", "5", "--out", f"udp:127.0.0.1:{port}",
             "--truth-log", str(truth), "--stop-on-failsafe", *extra],
            env=env, cwd=root, capture_output=True, timeout=60, check=False)
        assert proc.returncode == 0, proc.stderr
        parser = mav.MAVLink(None)
        msgs = parser.parse_buffer(sink.recv(65536)) or []
        assert any(m.get_type() == "HEARTBEAT" for m in msgs)
    finally:
        sink.close()
    rows = list(csv.DictReader(truth.open()))
    assert [float(r["t_s"]) for r in rows] == [float(k) for k in range(5)]
    assert float(rows[-1]["energy_j"]) > 200.0
    bad = subprocess.run(
        [sys.executable, "-c", runner, "--mission", str(tmp_path / "missing.yaml"),
         "--speedup", "0", "--duration", "1"],
        env=env, cwd=root, capture_output=True, timeout=60, check=False)
    assert bad.returncode == 2
    assert b"missing.yaml" in bad.stderr


def test_setpoint_age_is_measured_on_the_vehicle_clock(client: Client) -> None:
    """A roll setpoint stamped with the vehicle time of the state it came from: the SITL
    logs its age (the whole loop's lag). Stamps on another clock are ignored."""
    assert client.set_mode(15) == mav.MAV_RESULT_ACCEPTED
    assert math.isnan(client.bridge.truth_row()["setpoint_age_s"])
    state_ms = _last(client.msgs, "ATTITUDE").time_boot_ms
    client.advance(0.3)
    client.conn.mav.set_attitude_target_send(state_ms, 1, 1, ROLL_ONLY_MASK, _q_roll(0.2),
                                             0, 0, 0, 0)
    client.advance(0.1)
    age = client.bridge.setpoint_age_s
    assert 0.3 <= age <= 0.5
    assert client.bridge.truth_row()["setpoint_age_s"] == age
    ahead_ms = round(client.bridge.t_s * 1000.0) + 5000  # not this vehicle's clock
    client.conn.mav.set_attitude_target_send(ahead_ms, 1, 1, ROLL_ONLY_MASK, _q_roll(0.2),
                                             0, 0, 0, 0)
    client.advance(0.1)
    assert client.bridge.setpoint_age_s == age


@pytest.mark.parametrize(("vehicle", "expect"), [
    ({"ROLL_LIMIT_DEG": 30.0}, "roll_limit"),
    ({"airspeed_min_mps": 14.0}, "load_factor"),
    ({"airspeed_min_mps": 14.0, "STALL_PREVENTION": 0}, "roll_limit"),
])
def test_forced_roll_is_limited_like_arduplane(vehicle: dict[str, Any], expect: str) -> None:
    """docs/ardupilot.md row: the forced roll's limits. A forced roll of 45° streamed over
    MAVLink at cruise (16 m/s): with ROLL_LIMIT_DEG 30 the aircraft banks 30°; with
    AIRSPEED_MIN 14 and STALL_PREVENTION on, at acos((14/V)²) of its airspeed V (40.0° at
    16 m/s), under the 45° of ROLL_LIMIT_DEG; with STALL_PREVENTION 0, 45°."""
    sc = load_scenario("calm")
    client = Client("calm", vehicle=replace(sc.vehicle, **vehicle))
    try:
        assert client.set_mode(15) == mav.MAV_RESULT_ACCEPTED
        rolls, speeds = [], []
        for k in range(150):  # 15 s at 10 Hz; the last 5 s are measured
            client.conn.mav.set_attitude_target_send(0, 1, 1, ROLL_ONLY_MASK,
                                                     _q_roll(math.radians(45.0)), 0, 0, 0, 0)
            client.advance(0.1)
            if k >= 100:
                rolls.append(math.degrees(client.bridge.state.roll_rad))
                speeds.append(client.bridge.state.airspeed_mps)
        roll, v = sum(rolls) / len(rolls), sum(speeds) / len(speeds)
        assert client.bridge.nav_target_source() == "forced"
        assert 14.5 < v < 17.0, v
        if expect == "load_factor":
            limit = math.degrees(math.acos((14.0 / v) ** 2))
            assert 30.0 < limit < 44.0, limit
            assert roll == pytest.approx(limit, abs=1.5), (roll, limit)
        else:
            limit = client.bridge.scenario.vehicle.ROLL_LIMIT_DEG
            assert roll == pytest.approx(limit, abs=1.5), (roll, limit)
    finally:
        client.close()


def test_set_mode_without_the_custom_mode_flag_is_denied(client: Client) -> None:
    """docs/ardupilot.md row: DO_SET_MODE. As ``GCS_MAVLINK::_set_mode_common``: without
    MAV_MODE_FLAG_CUSTOM_MODE_ENABLED a mode change is DENIED (was UNSUPPORTED here) and the
    mode stays; the safety-switch form (base_mode DECODE_POSITION_SAFETY alone, custom 0/1)
    is ACCEPTED and changes no mode; with the flag the custom mode is taken."""
    cmd = mav.MAV_CMD_DO_SET_MODE
    client.conn.mav.command_long_send(1, 1, cmd, 0, 0, 15, 0, 0, 0, 0, 0)
    assert client.ack(cmd) == mav.MAV_RESULT_DENIED
    client.conn.mav.command_long_send(1, 1, cmd, 0, mav.MAV_MODE_FLAG_GUIDED_ENABLED, 15,
                                      0, 0, 0, 0, 0)
    assert client.ack(cmd) == mav.MAV_RESULT_DENIED
    client.conn.mav.set_mode_send(1, mav.MAV_MODE_FLAG_SAFETY_ARMED, 15)
    assert client.ack(mav.MAVLINK_MSG_ID_SET_MODE) == mav.MAV_RESULT_DENIED
    client.conn.mav.command_long_send(1, 1, cmd, 0, mav.MAV_MODE_FLAG_DECODE_POSITION_SAFETY, 0,
                                      0, 0, 0, 0, 0)
    assert client.ack(cmd) == mav.MAV_RESULT_ACCEPTED
    client.conn.mav.command_long_send(1, 1, cmd, 0, mav.MAV_MODE_FLAG_DECODE_POSITION_SAFETY, 2,
                                      0, 0, 0, 0, 0)
    assert client.ack(cmd) == mav.MAV_RESULT_DENIED
    assert client.bridge.custom_mode == 12  # still LOITER
    assert client.set_mode(15) == mav.MAV_RESULT_ACCEPTED
    assert client.bridge.custom_mode == 15


@pytest.mark.parametrize(("mode", "guided_flag"), [
    (12, True), (15, True), (11, True), (10, True), (1, True), (5, False), (0, False)])
def test_heartbeat_base_mode_as_arduplane(mode: int, guided_flag: bool) -> None:
    """docs/ardupilot.md row: HEARTBEAT base_mode. As ``GCS_MAVLINK_Plane::base_mode``:
    never AUTO_ENABLED; GUIDED_ENABLED in AUTO/RTL/LOITER/GUIDED/CIRCLE only; CUSTOM_MODE,
    STABILIZE and MANUAL_INPUT (stick mixing on by default) set; SAFETY_ARMED as armed (the
    SITL flies armed)."""
    client = Client("calm")
    try:
        if mode != 12:
            assert client.set_mode(mode) == mav.MAV_RESULT_ACCEPTED
        msgs = client.advance(1.5)
        hb = [m for m in msgs if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1][-1]
        assert hb.custom_mode == mode
        expected = (mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav.MAV_MODE_FLAG_STABILIZE_ENABLED
                    | mav.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | mav.MAV_MODE_FLAG_SAFETY_ARMED
                    | (mav.MAV_MODE_FLAG_GUIDED_ENABLED if guided_flag else 0))
        assert hb.base_mode == expected, (bin(hb.base_mode), bin(expected))
        assert not hb.base_mode & mav.MAV_MODE_FLAG_AUTO_ENABLED
    finally:
        client.close()


def test_change_altitude_sticks_until_a_mode_change_over_a_later_reposition() -> None:
    """docs/ardupilot.md row: GUIDED_CHANGE_ALTITUDE. As ArduPlane's: the target of
    GUIDED_CHANGE_ALTITUDE (``guided_state.target_location``) is flown by
    ``ModeGuided::update_target_altitude`` instead of the guided point's altitude, so a later
    DO_REPOSITION moves the loiter but not the altitude; a mode change (``Mode::enter``)
    clears it, and the next DO_REPOSITION's altitude is flown."""
    client = Client("calm")
    try:
        c = client.conn.mav
        assert client.set_mode(15) == mav.MAV_RESULT_ACCEPTED
        lat, lon = 55.4700 + 200 / 111_320, 10.3300
        alt_cmd, repo = mav.MAV_CMD_GUIDED_CHANGE_ALTITUDE, mav.MAV_CMD_DO_REPOSITION
        c.command_int_send(1, 1, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, alt_cmd, 0, 0, 0, 0, 0,
                           0, 0, 0, 120.0)
        assert client.ack(alt_cmd) == mav.MAV_RESULT_ACCEPTED
        c.command_int_send(1, 1, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, repo, 0, 0, -1, 0, 80, 0,
                           int(lat * 1e7), int(lon * 1e7), 90.0)
        assert client.ack(repo) == mav.MAV_RESULT_ACCEPTED
        client.advance(40.0)
        gpi = [m for m in client.advance(10.0) if m.get_type() == "GLOBAL_POSITION_INT"]
        assert all(abs(m.relative_alt / 1000.0 - 120.0) < 3.0 for m in gpi), \
            gpi[-1].relative_alt / 1000.0
        # the reposition did move the loiter: about 80 m around the new point
        d = [math.hypot((m.lat * 1e-7 - lat) * 111_320,
                        (m.lon * 1e-7 - lon) * 111_320 * math.cos(math.radians(lat)))
             for m in gpi]
        assert max(d) < 150.0
        # a SET_MODE to GUIDED while in GUIDED is no mode change: the target stays
        assert client.set_mode(15) == mav.MAV_RESULT_ACCEPTED
        assert client.bridge.nav.alt_target_m is not None
        # a mode change clears it; back in GUIDED the reposition's altitude is flown
        assert client.set_mode(12) == mav.MAV_RESULT_ACCEPTED
        assert client.set_mode(15) == mav.MAV_RESULT_ACCEPTED
        assert client.bridge.nav.alt_target_m is None
        c.command_int_send(1, 1, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, repo, 0, 0, -1, 0, 80, 0,
                           int(lat * 1e7), int(lon * 1e7), 90.0)
        assert client.ack(repo) == mav.MAV_RESULT_ACCEPTED
        client.advance(40.0)
        gpi = [m for m in client.advance(10.0) if m.get_type() == "GLOBAL_POSITION_INT"]
        assert all(abs(m.relative_alt / 1000.0 - 90.0) < 3.0 for m in gpi), \
            gpi[-1].relative_alt / 1000.0
    finally:
        client.close()


@pytest.mark.parametrize("has_land_start", [False, True])
def test_do_land_start_answers_as_arduplane(has_land_start: bool) -> None:
    """MAV_CMD_DO_LAND_START: FAILED, the mode unchanged, when the autopilot's mission has no
    DO_LAND_START item (the scenario's ``autopilot_mission_land_start``); ACCEPTED and AUTO
    when it has. docs/ardupilot.md row: DO_LAND_START."""
    c = Client(autopilot_mission_land_start=has_land_start)
    try:
        assert c.set_mode(15) == mav.MAV_RESULT_ACCEPTED
        c.conn.mav.command_long_send(1, 1, mav.MAV_CMD_DO_LAND_START, 0, 0, 0, 0, 0, 0, 0, 0)
        result = c.ack(mav.MAV_CMD_DO_LAND_START)
        c.advance(1.5)
        hb = [m for m in c.msgs if m.get_type() == "HEARTBEAT"
              and m.get_srcComponent() == 1][-1]  # the autopilot's, not the payload's
        if has_land_start:
            assert result == mav.MAV_RESULT_ACCEPTED
            assert c.bridge.custom_mode == 10
            assert hb.custom_mode == 10  # AUTO
        else:
            assert result == mav.MAV_RESULT_FAILED
            assert c.bridge.custom_mode == 15
            assert hb.custom_mode == 15  # still GUIDED
    finally:
        c.close()


def test_a_current_sensor_scale_error_scales_the_reported_current() -> None:
    """sensors.battery_current_scale_error: BATTERY_STATUS reports (1 + ε) times the pack's
    true current, and the consumed charge counts that (the daemon's counting must learn ε);
    the truth log's current stays the true one."""
    from emplan_sim.scenario import SensorParams

    client = Client("calm", sensors=SensorParams(battery_current_scale_error=0.04))
    try:
        client.advance(20.0)
        b = client.bridge
        assert b.sensed_current_a == pytest.approx(1.04 * b.battery.current_a, rel=1e-9)
        assert b.battery.energy_used_j > 0
        assert b.sensed_wh * 3600.0 == pytest.approx(1.04 * b.battery.energy_used_j, rel=0.01)
    finally:
        client.close()


def test_autopilot_parameters_served_like_arduplane() -> None:
    """docs/ardupilot.md row: parameters served by the SITL. PARAM_REQUEST_READ by name is
    answered from the autopilot component with index -1 (65535 in the uint16 field), by
    index with that index; a name
    that does not exist gets no answer; PARAM_REQUEST_LIST sends every one, indexed; the
    values are the scenario's (vehicle.ROLL_LIMIT_DEG, vehicle.BATT_*), the types
    ArduPlane's."""
    sc = load_scenario("default")
    client = Client(vehicle=replace(sc.vehicle, ROLL_LIMIT_DEG=30.0, BATT_LOW_VOLT=15.5,
                                    BATT_FS_LOW_ACT=2))
    try:
        c = client.conn.mav
        client.drain()
        for name in (b"ROLL_LIMIT_DEG", b"BATT_LOW_VOLT", b"BATT_FS_LOW_ACT",
                     b"BATT_CAPACITY", b"NO_SUCH_PARAM", b"ARSPD_FBW_MIN"):
            c.param_request_read_send(1, 1, name, -1)
        pv = [m for m in client.advance(0.3) if m.get_type() == "PARAM_VALUE"]
        got = {m.param_id: (m.param_value, m.param_type, m.param_index) for m in pv}
        assert all(m.get_srcComponent() == 1 for m in pv)
        assert got == {
            "ROLL_LIMIT_DEG": (30.0, mav.MAV_PARAM_TYPE_REAL32, 65535),
            "BATT_LOW_VOLT": (15.5, mav.MAV_PARAM_TYPE_REAL32, 65535),
            "BATT_FS_LOW_ACT": (2.0, mav.MAV_PARAM_TYPE_INT8, 65535),
            "BATT_CAPACITY": (5000.0, mav.MAV_PARAM_TYPE_INT32, 65535),
        }  # no answer for a name the autopilot does not have (newer names only here)
        c.param_request_read_send(1, 1, b"", 0)
        (first,) = [m for m in client.advance(0.3) if m.get_type() == "PARAM_VALUE"]
        assert (first.param_id, first.param_index) == ("ROLL_LIMIT_DEG", 0)
        c.param_request_list_send(1, 1)
        pv = [m for m in client.advance(0.3) if m.get_type() == "PARAM_VALUE"]
        assert [m.param_index for m in pv] == list(range(first.param_count))
        names = {m.param_id: m.param_value for m in pv}
        # the defaults: ArduPlane's, and the SITL's own failsafe at 3.4 V a cell
        assert names["STALL_PREVENTION"] == 1.0
        assert names["FS_GCS_ENABL"] == 0.0
        assert names["GUIDED_TIMEOUT"] == 3.0
        assert names["AIRSPEED_MIN"] == sc.vehicle.airspeed_min_mps
        assert load_scenario("default").vehicle.BATT_LOW_VOLT is None
        c.param_request_read_send(1, 100, b"ROLL_LIMIT_DEG", -1)  # not the payload's
        assert not [m for m in client.advance(0.3) if m.get_type() == "PARAM_VALUE"]
    finally:
        client.close()


def test_battery_failsafe_follows_batt_low_volt_and_its_action() -> None:
    """docs/ardupilot.md row: parameters served by the SITL. BATT_LOW_VOLT above the pack's
    voltage with BATT_FS_LOW_ACT 1 switches to RTL after BATT_LOW_TIMER; with action 0 it
    does not."""
    sc = load_scenario("default")
    for act, mode in ((1, 11), (0, None)):
        client = Client(vehicle=replace(sc.vehicle, BATT_LOW_VOLT=20.0, BATT_FS_LOW_ACT=act,
                                        battery_low_timer_s=2.0))
        try:
            client.advance(4.0)
            assert client.bridge.failsafe is (mode is not None)
            if mode is not None:
                assert client.bridge.custom_mode == mode
        finally:
            client.close()


def test_change_speed_slews_at_param3_and_a_mode_change_clears_it(client: Client) -> None:
    """docs/ardupilot.md row: GUIDED_CHANGE_SPEED. param3 is the slew rate (m/s²) of the
    target TECS flies (0: a step); the same target again changes nothing; a mode change
    clears the target and AIRSPEED_CRUISE is flown again. Over MAVLink, real JSBSim."""
    b = client.bridge
    c = client.conn.mav
    speed = mav.MAV_CMD_GUIDED_CHANGE_SPEED
    assert client.set_mode(15) == mav.MAV_RESULT_ACCEPTED
    cruise = b.params.airspeed_cruise_mps
    client.advance(5.0)
    assert b.nav.airspeed_target_mps == cruise
    c.command_int_send(1, 1, 0, speed, 0, 0, 0, cruise - 3.0, 0.5, 0, 0, 0, 0)
    assert client.ack(speed) == mav.MAV_RESULT_ACCEPTED
    t0, v0 = b.t_s, b.nav.airspeed_target_mps
    client.advance(2.0)
    # 0.5 m/s² for the 2 s since: 1 m/s down, not yet the 3 m/s asked
    assert v0 - b.nav.airspeed_target_mps == pytest.approx(0.5 * (b.t_s - t0), abs=0.03)
    client.advance(5.0)
    assert b.nav.airspeed_target_mps == cruise - 3.0  # not past the guided target
    c.command_int_send(1, 1, 0, speed, 0, 0, 0, cruise - 3.0, 0.0, 0, 0, 0, 0)
    assert client.ack(speed) == mav.MAV_RESULT_ACCEPTED
    assert b.nav.airspeed_accel_mps2 == pytest.approx(-0.5)  # the same target: unchanged
    client.advance(30.0)
    assert b.state.airspeed_mps == pytest.approx(cruise - 3.0, abs=0.7)  # TECS flew it
    c.command_int_send(1, 1, 0, speed, 0, 0, 0, cruise + 2.0, 0.0, 0, 0, 0, 0)
    assert client.ack(speed) == mav.MAV_RESULT_ACCEPTED
    client.advance(0.1)
    assert b.nav.airspeed_target_mps == cruise + 2.0  # param3 0: a step
    assert client.set_mode(12) == mav.MAV_RESULT_ACCEPTED  # LOITER: target cleared
    client.advance(0.1)
    assert b.nav.airspeed_target_mps == cruise
    assert client.set_mode(15) == mav.MAV_RESULT_ACCEPTED  # back in GUIDED: still cruise
    client.advance(0.1)
    assert b.nav.airspeed_guided_mps is None
    assert b.nav.airspeed_target_mps == cruise
    row = b.truth_row()
    assert row["airspeed_target_mps"] == cruise
    assert row["flight_w"] == pytest.approx(float(row["motor_w"])
                                            + b.scenario.vehicle.avionics_power_w)

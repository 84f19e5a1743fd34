"""The SITL's Paparazzi profile seen from a ground station over loopback UDP (in-process).

The bridge flies the JSBSim model and speaks as Paparazzi's ``mavlink`` module
(sim/paparazzi_endpoint.py) over real MAVLink bytes (pymavlink's paparazzi dialect, which
has SCRIPT_*); the test advances simulated time in chunks and drains its socket in between,
so each run is deterministic and fast. Each test names the docs/paparazzi.md row it checks.
"""

from __future__ import annotations

import itertools
import math
import socket
import subprocess
import sys
import threading
from collections import Counter
from dataclasses import replace
from typing import Any

import pytest
from pymavlink.dialects.v20 import paparazzi as ppz

from emplan_sim.fdm import EARTH_RADIUS_M
from emplan_sim.mavlink_endpoint import UdpOut
from emplan_sim.paparazzi_bridge import PaparazziBridge
from emplan_sim.scenario import load_scenario

AC_ID = 1
#: read in mavlink.c's mavlink_periodic (docs/paparazzi.md row: Streams), not taken from sim/
MODULE_PRESCALERS = {
    "HEARTBEAT": 2, "SYS_STATUS": 5, "SYSTEM_TIME": 20, "ATTITUDE": 10,
    "ATTITUDE_QUATERNION": 5, "LOCAL_POSITION_NED": 4, "GLOBAL_POSITION_INT": 5,
    "GPS_RAW_INT": 6, "RC_CHANNELS": 5, "BATTERY_STATUS": 21, "AUTOPILOT_VERSION": 32,
    "GPS_GLOBAL_ORIGIN": 33, "GPS_STATUS": 10, "VFR_HUD": 10}
REAL32 = ppz.MAV_PARAM_TYPE_REAL32


class _Out:
    def __init__(self, ground: Ground) -> None:
        self.ground = ground

    def write(self, data: bytes) -> None:
        assert self.ground.addr is not None, "the SITL has not been heard yet"
        self.ground.sock.sendto(data, self.ground.addr)


class Ground:
    """A ground station on its own UDP socket; the bridge sends to it (``--out``)."""

    def __init__(self, **scenario_changes: Any) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.transport = UdpOut("127.0.0.1", self.sock.getsockname()[1])
        self.scenario = replace(load_scenario("default"), **scenario_changes)
        self.bridge = PaparazziBridge(self.scenario, self.transport)
        self.rx = ppz.MAVLink(None)
        self.rx.robust_parsing = True
        self.tx = ppz.MAVLink(_Out(self), srcSystem=255, srcComponent=190)
        self.addr: tuple[str, int] | None = None
        #: (simulated time of receipt, message) of everything heard
        self.heard: list[tuple[float, Any]] = []

    def drain(self) -> list[Any]:
        out = []
        while True:
            try:
                data, self.addr = self.sock.recvfrom(65536)
            except BlockingIOError:
                break
            for m in self.rx.parse_buffer(data) or []:
                if m.get_type() != "BAD_DATA":
                    out.append(m)
                    self.heard.append((self.bridge.t_s, m))
        return out

    def advance(self, seconds: float, chunk_s: float = 0.1) -> list[Any]:
        out = []
        for _ in range(round(seconds / chunk_s)):
            self.bridge.run_for(chunk_s)
            out.extend(self.drain())
        return out

    def of(self, msgs: list[Any], kind: str) -> list[Any]:
        return [m for m in msgs if m.get_type() == kind and m.get_srcComponent() == 1]

    def ne_m(self, gpi: Any) -> tuple[float, float]:
        """GLOBAL_POSITION_INT as metres north and east of the start (the flight plan's
        origin)."""
        st = self.scenario.start
        north = math.radians(gpi.lat * 1e-7 - st.lat_deg) * EARTH_RADIUS_M
        east = (math.radians(gpi.lon * 1e-7 - st.lon_deg) * EARTH_RADIUS_M
                * math.cos(math.radians(st.lat_deg)))
        return north, east

    def distance_to(self, wp: str, gpi: Any) -> float:
        w = self.bridge.flight_plan.waypoint(wp)
        n, e = self.ne_m(gpi)
        return math.hypot(n - w.y_m, e - w.x_m)

    def param_set(self, name: str, value: float, *, param_type: int = REAL32,
                  target: int = AC_ID) -> list[Any]:
        """PARAM_SET, then the PARAM_VALUEs heard within 1 s."""
        self.tx.param_set_send(target, 1, name.encode(), value, param_type)
        return self.of(self.advance(1.0, 0.02), "PARAM_VALUE")

    def close(self) -> None:
        self.sock.close()
        self.transport.close()


@pytest.fixture
def ground() -> Any:
    g = Ground()
    g.advance(0.2)  # the first frames: the ground station learns the SITL's address
    yield g
    g.close()


def test_streams_at_the_module_rates_over_a_simulated_minute() -> None:
    """docs/paparazzi.md rows: Streams without a telemetry Mavlink process (the hard-coded
    RunOnceEvery prescalers of the 10 Hz periodic), HEARTBEAT, SYS_STATUS and
    BATTERY_STATUS, time_boot_ms; SCRIPT_CURRENT (block 0 at boot is never reported)."""
    g = Ground()
    try:
        msgs = g.advance(60.0)
    finally:
        g.close()
    own = [m for m in msgs if m.get_srcComponent() == 1]
    counts = Counter(m.get_type() for m in own)
    # mavlink_periodic's RunOnceEvery(n) at 10 Hz: 600 cycles, 600 // n of each
    expected = {kind: 600 // n for kind, n in MODULE_PRESCALERS.items()}
    assert set(counts) == set(expected), counts  # nothing else: no WIND, no SCRIPT_CURRENT
    for kind, n in expected.items():
        assert abs(counts[kind] - n) <= 1, (kind, counts[kind], n)
    assert counts["HEARTBEAT"] == 300
    assert counts["GLOBAL_POSITION_INT"] == 120
    assert counts["BATTERY_STATUS"] == 28  # every 21st cycle: 0.476 Hz
    hb = g.of(msgs, "HEARTBEAT")[-1]
    assert (hb.type, hb.autopilot, hb.custom_mode, hb.system_status) == (
        ppz.MAV_TYPE_FIXED_WING, ppz.MAV_AUTOPILOT_PPZ, 0, ppz.MAV_STATE_ACTIVE)
    assert hb.base_mode == ppz.MAV_MODE_FLAG_AUTO_ENABLED | ppz.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.get_srcSystem() == AC_ID
    ss = g.of(msgs, "SYS_STATUS")[-1]
    assert ss.battery_remaining == -1
    assert ss.load == 0xFFFF
    assert 14_000 < ss.voltage_battery < 17_500
    assert ss.current_battery > 100
    bs = g.of(msgs, "BATTERY_STATUS")[-1]
    assert bs.voltages[0] > 14_000
    assert list(bs.voltages[1:]) == [0] * 9
    assert list(bs.voltages_ext) == [0] * 4
    assert bs.temperature == 0x7FFF
    assert bs.battery_remaining == -1
    assert bs.current_consumed > 0
    assert bs.energy_consumed > 0
    assert bs.charge_state == ppz.MAV_BATTERY_CHARGE_STATE_UNDEFINED
    # time_boot_ms (ms) or time_usec (GPS_RAW_INT, GPS_GLOBAL_ORIGIN) on the simulated clock
    for t_s, m in g.heard:
        if m.get_srcComponent() != 1:
            continue
        if hasattr(m, "time_boot_ms"):
            assert t_s - 0.12 <= m.time_boot_ms / 1000.0 <= t_s, m
        if m.get_type() in ("GPS_RAW_INT", "GPS_GLOBAL_ORIGIN"):
            assert t_s - 0.12 <= m.time_usec / 1e6 <= t_s, m
    assert g.of(msgs, "SYSTEM_TIME")[-1].time_unix_usec == 0
    vfr = g.of(msgs, "VFR_HUD")[-1]
    assert -180 <= vfr.heading <= 180  # degrees of psi, not wrapped to 0..360


def test_param_set_of_a_moves_the_flown_ellipse(ground: Ground) -> None:
    """docs/paparazzi.md rows: PARAM_SET (answered with the value read back), The ellipse,
    The navigation loop (a setting is flown from the next cycle), The GVF law and its
    gains."""
    g = ground
    g.tx.script_item_send(AC_ID, 1, 1, b"")
    g.advance(90.0)  # to the survey ellipse, 300 m north, and onto it
    before = g.of(g.advance(30.0), "GLOBAL_POSITION_INT")
    d0 = [g.distance_to("SURVEY", m) for m in before]
    assert 72.0 < min(d0) <= max(d0) < 88.0, (min(d0), max(d0))  # the default a = b = 80
    answers = g.param_set("gvf_ell_par_a", 140.0)
    assert [(a.param_id, a.param_value, a.param_type, a.param_count, a.param_index)
            for a in answers] == [("gvf_ell_par_a", 140.0, REAL32, 17, 3)]
    call = g.bridge.navigator.last_call
    assert call is not None
    assert call.a_m == 140.0
    assert call.b_m == 80.0
    g.advance(120.0)  # about three laps of the new ellipse
    after = g.of(g.advance(50.0), "GLOBAL_POSITION_INT")  # one lap (~700 m at 16 m/s)
    centre = g.bridge.flight_plan.waypoint("SURVEY")
    rho = []
    for m in after:
        n, e = g.ne_m(m)
        x, y = e - centre.x_m, n - centre.y_m  # ENU; alpha = 0: a along x (east)
        rho.append(math.hypot(x / 140.0, y / 80.0))
    assert 0.9 < min(rho) <= max(rho) < 1.1, (min(rho), max(rho))
    d1 = [g.distance_to("SURVEY", m) for m in after]
    assert min(d1) < 90.0, d1  # across: b = 80 still
    assert max(d1) > 130.0, d1  # along: the new a = 140


def test_alpha_and_malformed_writes_are_dropped_unanswered(ground: Ground) -> None:
    """docs/paparazzi.md rows: The lookup (gvf_ell_par_alp stops at gvf_ell_par_a: -1),
    PARAM_SET (AC_ID and REAL32 only, silence otherwise), PARAM_REQUEST_READ (alpha
    readable by its index)."""
    g = ground
    g.tx.script_item_send(AC_ID, 1, 1, b"")
    g.advance(2.0)
    assert g.param_set("gvf_ell_par_alp", 0.5) == []
    assert g.param_set("gvf_ell_par_b", 120.0, param_type=ppz.MAV_PARAM_TYPE_INT32) == []
    assert g.param_set("gvf_ell_par_b", 120.0, target=AC_ID + 1) == []
    g.tx.param_request_read_send(AC_ID, 1, b"", 5)
    g.tx.param_request_read_send(AC_ID, 1, b"gvf_ell_par_b", -1)
    read = g.of(g.advance(0.5, 0.02), "PARAM_VALUE")
    assert [(r.param_id, r.param_value, r.param_index) for r in read] == [
        ("gvf_ell_par_alp", 0.0, 5), ("gvf_ell_par_b", 80.0, 4)]
    call = g.bridge.navigator.last_call
    assert call is not None
    assert (call.alpha_rad, call.b_m) == (0.0, 80.0)


def test_param_request_list_is_paced_at_5_hz(ground: Ground) -> None:
    """docs/paparazzi.md row: PARAM_REQUEST_LIST (every setting in index order, one each
    second 10 Hz cycle; REQUEST_DATA_STREAM answered DATA_STREAM off)."""
    g = ground
    g.tx.param_request_list_send(AC_ID, 1)
    g.tx.request_data_stream_send(AC_ID, 1, 0, 4, 1)
    start = g.bridge.t_s
    g.advance(5.0, 0.02)
    listed = [(t, m) for t, m in g.heard if t > start and m.get_type() == "PARAM_VALUE"]
    assert [m.param_index for _, m in listed] == list(range(17))
    assert [m.param_id for _, m in listed][1:6] == [
        "gvf_ell_par_ke", "gvf_ell_par_kn", "gvf_ell_par_a", "gvf_ell_par_b",
        "gvf_ell_par_alp"]
    gaps = {round(b[0] - a[0], 2) for a, b in itertools.pairwise(listed)}
    assert gaps == {0.2}, gaps
    ds = [m for t, m in g.heard if t > start and m.get_type() == "DATA_STREAM"]
    assert [(m.stream_id, m.message_rate, m.on_off) for m in ds] == [(0, 0, 0)]


def test_script_item_switches_block_and_script_current_confirms(ground: Ground) -> None:
    """docs/paparazzi.md rows: SCRIPT_ITEM, SCRIPT_CURRENT (once, on the change), The flight
    plan (standby circle and survey ellipse, flown)."""
    g = ground
    standby = g.of(g.advance(40.0), "GLOBAL_POSITION_INT")[-50:]
    assert all(abs(g.distance_to("STDBY", m) - 80.0) < 8.0 for m in standby)
    assert g.of([m for _, m in g.heard], "SCRIPT_CURRENT") == []
    for seq, wp in ((1, "SURVEY"), (0, "STDBY")):
        g.tx.script_item_send(AC_ID, 1, seq, b"")
        first = g.advance(1.0, 0.02)
        assert [m.seq for m in g.of(first, "SCRIPT_CURRENT")] == [seq]
        msgs = first + g.advance(79.0)
        assert g.of(msgs, "SCRIPT_CURRENT")[1:] == []  # only on the change
        flown = g.of(msgs, "GLOBAL_POSITION_INT")[-50:]  # the last 10 s
        assert all(abs(g.distance_to(wp, m) - 80.0) < 8.0 for m in flown), wp
    # to the block flown: restarted, nothing said; for another system: ignored
    g.tx.script_item_send(AC_ID, 1, 0, b"")
    g.tx.script_item_send(AC_ID + 1, 1, 1, b"")
    assert g.of(g.advance(1.0), "SCRIPT_CURRENT") == []
    assert g.bridge.block_name == "standby"


def test_block_list_over_the_link(ground: Ground) -> None:
    """docs/paparazzi.md row: SCRIPT_ITEM (SCRIPT_REQUEST_LIST → SCRIPT_COUNT, SCRIPT_REQUEST
    → SCRIPT_ITEM with the block's name, a MISSION_ACK ends the transaction)."""
    g = ground
    g.tx.script_request_list_send(AC_ID, 1)
    count = g.of(g.advance(0.2, 0.02), "SCRIPT_COUNT")
    assert [(c.target_system, c.target_component, c.count) for c in count] == [(255, 190, 2)]
    names = []
    for seq in (0, 1):
        g.tx.script_request_send(AC_ID, 1, seq)
        names += [(m.seq, m.name) for m in g.of(g.advance(0.2, 0.02), "SCRIPT_ITEM")]
    assert names == [(0, "standby"), (1, "survey")]
    g.tx.script_item_send(AC_ID, 1, 1, b"")  # held off: the transaction is open
    assert g.of(g.advance(0.5), "SCRIPT_CURRENT") == []
    g.tx.mission_ack_send(AC_ID, 1, 0)
    g.tx.script_item_send(AC_ID, 1, 1, b"")
    assert [m.seq for m in g.of(g.advance(0.5), "SCRIPT_CURRENT")] == [1]


def _flight_with(commands: bool) -> tuple[list[tuple[Any, ...]], Counter[str], list[Any]]:
    g = Ground()
    try:
        g.advance(2.0)
        for k in range(100):  # 10 s of every command a fixed-wing Paparazzi ignores
            if commands:
                tx = g.tx
                tx.command_long_send(AC_ID, 1, ppz.MAV_CMD_DO_SET_MODE, 0,
                                     ppz.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 15, 0, 0, 0, 0, 0)
                tx.command_long_send(AC_ID, 1, ppz.MAV_CMD_NAV_GUIDED_ENABLE, 0, 1, 0, 0, 0,
                                     0, 0, 0)
                tx.command_int_send(AC_ID, 1, 0, ppz.MAV_CMD_DO_REPOSITION, 0, 0, -1, 1, 50,
                                    0, 554800000, 103300000, 80)
                tx.set_mode_send(AC_ID, ppz.MAV_MODE_FLAG_GUIDED_ENABLED
                                 | ppz.MAV_MODE_FLAG_SAFETY_ARMED, 0)
                r = math.radians(40.0 if k % 2 else -40.0)
                tx.set_attitude_target_send(k, AC_ID, 1, 0b11000110,
                                            [math.cos(r / 2), math.sin(r / 2), 0, 0],
                                            0, 0, 0, 0.9)
                tx.set_position_target_local_ned_send(k, AC_ID, 1, ppz.MAV_FRAME_LOCAL_NED,
                                                      0b0000111111111000, 100, 100, -50,
                                                      0, 0, 0, 0, 0, 0, 0, 0)
                tx.mission_count_send(AC_ID, 1, 1)
                tx.mission_item_int_send(AC_ID, 1, 0, ppz.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                         ppz.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, 0,
                                         554800000, 103300000, 80)
            g.advance(0.1)
        g.advance(10.0)
        flown = [tuple(sorted(m.to_dict().items())) for _, m in g.heard
                 if m.get_type() in ("ATTITUDE", "ATTITUDE_QUATERNION", "GLOBAL_POSITION_INT")]
        heard = [m for _, m in g.heard]
        return flown, g.bridge.endpoint.ignored, heard  # type: ignore[attr-defined]
    finally:
        g.close()


def test_commands_a_fixed_wing_ignores_change_nothing() -> None:
    """docs/paparazzi.md row: Not on a fixed-wing (COMMAND_LONG, COMMAND_INT, SET_MODE,
    SET_ATTITUDE_TARGET, SET_POSITION_TARGET_*, MISSION_* writes: no answer, no effect).
    The same seed with and without them flies the same attitude and track, bit for bit."""
    quiet, none_ignored, _ = _flight_with(commands=False)
    loud, ignored, heard = _flight_with(commands=True)
    assert none_ignored == Counter()
    assert all(ignored[k] == 100 for k in (
        "COMMAND_INT", "SET_MODE", "SET_ATTITUDE_TARGET", "SET_POSITION_TARGET_LOCAL_NED",
        "MISSION_COUNT", "MISSION_ITEM_INT")), ignored
    assert ignored["COMMAND_LONG"] == 200
    answers = {m.get_type() for m in heard} & {
        "COMMAND_ACK", "MISSION_ACK", "MISSION_REQUEST", "MISSION_REQUEST_INT"}
    assert answers == set()
    assert len(loud) == len(quiet) > 100
    assert loud == quiet


def test_lockstep_is_kept_and_a_timesync_request_is_not_answered(ground: Ground) -> None:
    """docs/paparazzi.md row: The lockstep (harness only): the SITL's TIMESYNC requests and
    the wait for their answers as in the ArduPlane profile; the module itself has no
    TIMESYNC, so a companion's request gets no answer."""
    g = ground
    g.tx.timesync_send(0, 12345)  # a companion asking the autopilot's clock
    assert [m for m in g.advance(1.0) if m.get_type() == "TIMESYNC"] == []
    assert g.bridge.endpoint.ignored["TIMESYNC"] == 1  # type: ignore[attr-defined]
    lock = g.bridge.use_lockstep(timeout_s=2.0, handshake_timeout_s=10.0)
    stop = threading.Event()

    def companion() -> None:  # answers every request, as the daemon does
        rx = ppz.MAVLink(None)
        while not stop.is_set():
            try:
                data, addr = g.sock.recvfrom(65536)
            except BlockingIOError:
                stop.wait(0.001)
                continue
            for m in rx.parse_buffer(data) or []:
                if m.get_type() == "TIMESYNC" and m.tc1 == 0:
                    g.sock.sendto(g.tx.timesync_encode(1, m.ts1).pack(g.tx), addr)

    th = threading.Thread(target=companion, daemon=True)
    th.start()
    try:
        g.bridge.run(3.0, speedup=0.0)
    finally:
        stop.set()
        th.join(5)
    # one sync per tick that said something: most of the 30 cycles of 3 s (not those where
    # no prescaler fires)
    assert lock.connected
    assert lock.stats.syncs >= 15
    assert lock.stats.timeouts == 0
    assert lock.stats.free_ticks == 0
    assert g.bridge.t_s == pytest.approx(4.2)


def test_cli_sitl_speaks_as_paparazzi() -> None:
    """``emplan-mav sitl --autopilot paparazzi``: docs/paparazzi.md row HEARTBEAT."""
    from sitl_helpers import ENV, SITL

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(30.0)
    try:
        proc = subprocess.run(
            [sys.executable, "-c", SITL, "--autopilot", "paparazzi", "--speedup", "0",
             "--duration", "3", "--out", f"udp:127.0.0.1:{sock.getsockname()[1]}"],
            env=ENV, capture_output=True, timeout=60, check=False)
        assert proc.returncode == 0, proc.stderr.decode(errors="replace")
        assert b"as Paparazzi" in proc.stderr
        rx = ppz.MAVLink(None)
        kinds: Counter[tuple[str, int]] = Counter()
        sock.settimeout(0.5)
        while True:
            try:
                data = sock.recv(65536)
            except TimeoutError:
                break
            for m in rx.parse_buffer(data) or []:
                kinds[(m.get_type(), getattr(m, "autopilot", -1))] += 1
    finally:
        sock.close()
    assert kinds[("HEARTBEAT", ppz.MAV_AUTOPILOT_PPZ)] >= 10
    assert kinds[("HEARTBEAT", ppz.MAV_AUTOPILOT_ARDUPILOTMEGA)] == 0


def test_flight_plan_from_yaml(tmp_path: Any) -> None:
    """docs/paparazzi.md row: The flight plan (``--flight-plan FILE``: blocks by name, in
    order, each a circle or a gvf_ellipse on a waypoint given in ENU metres)."""
    from emplan_sim.paparazzi_nav import load_flight_plan

    good = tmp_path / "plan.yaml"
    good.write_text("waypoints: {HOME: {x_m: 0, y_m: 0}, FIELD: {x_m: 250, y_m: -100}}\n"
                    "blocks:\n  - {name: wait, circle: HOME, radius_m: 70}\n"
                    "  - {name: field, gvf_ellipse: FIELD}\n  - {name: home, circle: HOME}\n",
                    encoding="utf-8")
    plan = load_flight_plan(good)
    assert plan.block_names == ("wait", "field", "home")
    assert [(b.kind, b.wp, b.radius_m) for b in plan.blocks] == [
        ("circle", "HOME", 70.0), ("gvf_ellipse", "FIELD", 80.0), ("circle", "HOME", 80.0)]
    assert (plan.waypoint("FIELD").x_m, plan.waypoint("FIELD").y_m) == (250.0, -100.0)
    for text, why in (("blocks: [{name: a, circle: NOWHERE}]\n", "no waypoint"),
                      ("waypoints: {A: {x_m: 0, y_m: 0}}\nblocks: [{name: a}]\n", "one of"),
                      ("waypoints: {A: {x_m: 0, y_m: 0}}\nblocks: []\n", "at least one"),
                      ("wayponts: {}\n", "keys")):
        bad = tmp_path / "bad.yaml"
        bad.write_text(text, encoding="utf-8")
        with pytest.raises(ValueError, match=why):
            load_flight_plan(bad)

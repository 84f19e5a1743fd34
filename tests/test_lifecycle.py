"""The flight lifecycle (issue 31): a checkpoint resumes only the flight still in progress;
a disarm, an autopilot reboot on the ground or a restart on another boot ends the flight,
its record moves to ``state/flights/<id>/`` and the next flight starts from a fresh
estimate.

The decision is a pure function (tested here case by case). The daemon's side is driven
with the records its decoder makes of the vehicle's HEARTBEAT (base_mode, system_status)
and time-stamped messages; the SITL flights are in test_daemon_sitl.py.
docs/ardupilot.md rows: "HEARTBEAT armed flag", "HEARTBEAT system_status".
"""

from __future__ import annotations

import asyncio
import json
import time
from pathlib import Path

import pytest

from emplan_mav.core.lifecycle import (
    MAV_STATE_ACTIVE,
    MAV_STATE_STANDBY,
    CheckpointFlight,
    Resume,
    Retire,
    resume_decision,
)
from emplan_mav.core.records import BatteryRecord, HeartbeatRecord, NavRecord
from emplan_mav.shell.config import DaemonConfig
from emplan_mav.shell.daemon import CHECKPOINT_NAME, FLIGHTS_DIR, Daemon, read_checkpoint
from emplan_mav.shell.link.decode import VehicleRebooted
from emplan_mav.shell.missionfile import load_mission, read_mission_text

REPO = Path(__file__).resolve().parents[1]
MISSION = REPO / "missions" / "agriculture.yaml"
MAV_STATE_CRITICAL = 5
WALL = 1_000_000.0

FLYING = CheckpointFlight(t_s=600.0, wall_unix_s=WALL, active=True, complete=False)


def _decide(cp: CheckpointFlight = FLYING, *, t: float = 605.0, armed: bool = True,
            status: int = MAV_STATE_ACTIVE, wall: float = WALL + 3.0) -> Resume | Retire:
    return resume_decision(cp, vehicle_t_s=t, armed=armed, system_status=status, wall_s=wall)


def test_same_boot_armed_and_flying_resumes() -> None:
    assert isinstance(_decide(), Resume)
    # a failsafe is reported over flying (MAV_STATE_CRITICAL): still the same flight
    assert isinstance(_decide(status=MAV_STATE_CRITICAL), Resume)
    # the SITL's clock runs ahead of the wall (speed-up): the same boot
    assert isinstance(_decide(t=630.0, wall=WALL + 3.0), Resume)
    # a checkpoint of an older daemon has no wall time: the vehicle clock alone decides
    old = CheckpointFlight(t_s=600.0, wall_unix_s=None, active=True, complete=False)
    assert isinstance(_decide(old), Resume)


@pytest.mark.parametrize(("kw", "words"), [
    ({"t": 12.0}, "autopilot rebooted"),  # the clock went back: another boot
    # a new boot that has run past the checkpoint's time, but less long than the wall
    # clock has run since it was written
    ({"t": 700.0, "wall": WALL + 900.0}, "autopilot rebooted"),
    ({"armed": False}, "disarmed"),
    ({"status": MAV_STATE_STANDBY}, "on the ground"),
])
def test_another_boot_a_disarm_or_the_ground_retires(kw: dict[str, float], words: str) -> None:
    d = _decide(**kw)  # type: ignore[arg-type]
    assert isinstance(d, Retire)
    assert words in d.reason


def test_a_complete_mission_resumes_only_as_complete_and_unstarted_retires() -> None:
    done = CheckpointFlight(t_s=600.0, wall_unix_s=WALL, active=True, complete=True)
    assert isinstance(_decide(done), Resume)  # still in the air on this boot: nothing to fly
    assert isinstance(_decide(done, t=5.0), Retire)  # the next flight, on a new boot
    idle = CheckpointFlight(t_s=600.0, wall_unix_s=WALL, active=False, complete=False)
    assert isinstance(_decide(idle), Retire)


# ------------------------------------------------------------------------ the daemon


class _Link:
    """What the daemon sends, kept (the daemon's heartbeat handler needs a link)."""

    def __init__(self) -> None:
        self.sent: list[bytes] = []

    def accept_sender(self) -> None:
        pass

    def send(self, frame: bytes) -> None:
        self.sent.append(frame)


def _daemon(state: Path) -> Daemon:
    cfg = DaemonConfig(connection="udpin:127.0.0.1:0", mission=MISSION, state_dir=state,
                       control_socket=state / "c.sock")
    d = Daemon(cfg, load_mission(MISSION), read_mission_text(MISSION))
    d.link = _Link()  # type: ignore[assignment]
    return d


def _hb(t_s: float, armed: bool, status: int = MAV_STATE_ACTIVE) -> HeartbeatRecord:
    base = 1 | (128 if armed else 0)  # CUSTOM_MODE_ENABLED, SAFETY_ARMED
    return HeartbeatRecord(t_s, 1, 1, 1, 3, base, 15, status)


def _fly(d: Daemon, t0: float, seconds: float, amps: float = 12.0) -> None:
    """Armed in GUIDED: heartbeats, positions and battery samples; the daemon guides."""
    o = d.mission.origin
    for k in range(int(seconds * 10)):
        t = t0 + k / 10.0
        if k % 10 == 0:
            d._dispatch(_hb(t, True), 0.0)
        d._dispatch(NavRecord(t, o.lat_deg + 0.001, o.lon_deg, o.alt_amsl_m + 80, 80.0, 16.0,
                              0.0, 0.0), 0.0)
        i = amps + 0.5 * (k % 7)  # a live monitor: readings that move
        d._dispatch(BatteryRecord(t, 15.6 - 0.01 * (k % 5), i,
                                  energy_consumed_j=15.6 * amps * (t - t0)), 0.0)
        d.clock.advance(t)
        d.nav_clock.advance(t)
        d.guidance_step(t)


def _start(d: Daemon) -> None:
    d.restore_checkpoint()
    d.mode, d.link_up = 15, True


def test_a_disarm_ends_the_flight_and_the_next_arming_starts_afresh(tmp_path: Path) -> None:
    d = _daemon(tmp_path)
    _start(d)
    _fly(d, 0.0, 40.0)
    assert d.engine.active
    assert d.setpoints > 0
    fid = d.flight_id
    assert fid is not None
    used = d.engine.status(40.0).battery_consumed_j
    assert used > 1000.0
    d._dispatch(_hb(40.1, False, MAV_STATE_STANDBY), 0.0)  # landed and disarmed
    st = d.status_dict()
    assert not st["engine"]["active"]
    assert st["flight"]["id"] is None
    assert st["flight"]["last_ended"]["reason"] == "vehicle disarmed"
    record = tmp_path / FLIGHTS_DIR / fid
    body = read_checkpoint(record / CHECKPOINT_NAME)
    assert body is not None
    assert body["engine"]["active"]
    assert json.loads((record / "end.json").read_text())["reason"] == "vehicle disarmed"
    # the checkpoint left in the state directory is the new, unflown one
    left = read_checkpoint(tmp_path / CHECKPOINT_NAME)
    assert left is not None
    assert not left["engine"]["active"]
    # the next arming in GUIDED is a new flight, its battery filter from a fresh start
    _fly(d, 50.0, 5.0)
    assert d.engine.active
    assert d.flight_id not in (None, fid)
    assert d.engine.status(55.0).battery_consumed_j < 0.2 * used


def test_an_autopilot_reboot_on_the_ground_ends_the_flight(tmp_path: Path) -> None:
    """The link was down through the landing (the disarm unseen): the vehicle comes back on
    a new boot, disarmed. A reboot in the air (armed, flying) keeps the flight."""
    d = _daemon(tmp_path)
    _start(d)
    _fly(d, 100.0, 20.0)
    fid = d.flight_id
    d._dispatch(VehicleRebooted(t_s=0.5, previous_t_s=120.0), 0.0)
    d.clock.reset(0.5)
    d.nav_clock.reset(0.5)
    d.guidance_step(0.5)  # not judged yet: nothing is commanded
    assert not d._guided
    d._dispatch(_hb(0.6, True), 0.0)  # armed and flying: the flight goes on
    assert d.engine.active
    assert d.flight_id == fid
    d._dispatch(VehicleRebooted(t_s=0.2, previous_t_s=30.0), 0.0)
    d._dispatch(_hb(0.3, False, MAV_STATE_STANDBY), 0.0)
    assert not d.engine.active
    assert d.last_ended is not None
    assert d.last_ended["reason"] == "autopilot rebooted on the ground"
    assert (tmp_path / FLIGHTS_DIR / str(fid) / CHECKPOINT_NAME).exists()


def test_a_restart_on_a_finished_flight_from_another_boot_starts_afresh(tmp_path: Path) -> None:
    """Issue 31: a finished run's state/, a daemon started on it, a new pack on a new boot:
    not complete, not the old pack's energy, and the same mission's upload is not "already
    running" a finished flight."""
    d = _daemon(tmp_path)
    _start(d)
    _fly(d, 0.0, 30.0)
    d.engine.complete = True  # the mission's last stage done (the SITL test flies one)
    fid = d.flight_id
    d.checkpoint_now()
    old = d.engine.status(30.0)
    fresh = _daemon(tmp_path)
    _start(fresh)
    assert not fresh.decided
    fresh._dispatch(_hb(0.0, True), 0.0)
    decision = fresh.decide(2.0, True, MAV_STATE_ACTIVE, time.time())  # a new boot
    assert isinstance(decision, Retire)
    assert "rebooted" in decision.reason
    st = fresh.status_dict()
    assert not st["engine"]["complete"]
    assert not st["engine"]["active"]
    assert st["restored_from_t_s"] is None
    assert (tmp_path / FLIGHTS_DIR / str(fid) / CHECKPOINT_NAME).exists()
    _fly(fresh, 2.0, 5.0, amps=3.0)
    assert fresh.engine.active
    assert fresh.engine.status(7.0).battery_consumed_j < 0.2 * old.battery_consumed_j


def test_an_upload_while_not_flying_is_swapped_in_at_once(tmp_path: Path) -> None:
    d = _daemon(tmp_path)
    _start(d)
    text = read_mission_text(MISSION).replace("name: agriculture-survey", "name: next-survey")
    ok, detail = asyncio.run(d.on_upload(text, "upload", False))
    assert ok
    assert "at once" in detail
    st = d.status_dict()
    assert st["mission"] == "next-survey"
    assert st["pending_swap"] is None


def test_end_action_is_loiter_by_default_rtl_or_land_sequence_on_request() -> None:
    from emplan_mav.core.mission import MissionError
    from emplan_mav.shell.missionfile import parse_uploaded

    text = read_mission_text(MISSION)
    assert parse_uploaded(text, source="m", base_dir=MISSION.parent).end_action == "loiter"
    rtl = parse_uploaded(text + "\nend_action: rtl\n", source="m", base_dir=MISSION.parent)
    assert rtl.end_action == "rtl"
    land = parse_uploaded(text + "\nend_action: land_sequence\n", source="m",
                          base_dir=MISSION.parent)
    assert land.end_action == "land_sequence"
    with pytest.raises(MissionError, match="expected one of loiter, rtl, land_sequence"):
        parse_uploaded(text + "\nend_action: land\n", source="m", base_dir=MISSION.parent)

"""Integration: the SITL bridge and the daemon as separate processes over loopback UDP.

One flight per module (speed-up 10): the tests run in order against it. Everything is
judged from the outside: the daemon's .tlog (every frame it received and sent), its control
socket, and its checkpoint.
"""

from __future__ import annotations

import functools
import json
import math
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from sitl_helpers import ENV, SITL, DaemonRun, stop

from emplan_mav.bench.daemon import free_udp_port, sitl_mission_text
from emplan_mav.core.engine import MissionEngine
from emplan_mav.shell.control import request
from emplan_mav.shell.daemon import read_checkpoint
from emplan_mav.shell.missionfile import load_mission

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
SPEEDUP = 10.0
_free_udp_port = free_udp_port
_mission_text = functools.partial(sitl_mission_text,
                                  source=REPO / "missions" / "agriculture.yaml")


@dataclass
class Flight(DaemonRun):
    """The module's flight: the daemon may be restarted (one log per start)."""

    logs: list[Path] = field(default_factory=list)

    def start_daemon(self) -> None:
        log = self.root / f"daemon{len(self.logs)}.log"
        self.logs.append(log)
        with log.open("wb") as out:
            self.daemon = subprocess.Popen(
                [sys.executable, "-m", "emplan_mav.shell.daemon", "--config",
                 str(self.root / "daemon.yaml")], stdout=out, stderr=subprocess.STDOUT,
                env=ENV, cwd=self.root)

    def log(self) -> str:
        return "\n".join(p.read_text(errors="replace")[-3000:] for p in self.logs)

    def check_alive(self) -> None:
        assert self.sitl is not None
        assert self.sitl.poll() is None, "SITL exited"
        super().check_alive()

    def upload(self, text: str, now: bool = True) -> dict[str, Any]:
        body = text.encode()
        return request(self.socket, {"cmd": "upload", "name": "u.yaml", "size": len(body),
                                     "now": now}, body, timeout_s=20)


def _start_sitl(root: Path, port: int, n: int = 0) -> subprocess.Popen[bytes]:
    """A SITL process: a new autopilot boot (time_boot_ms from 0) on a full pack, in
    lockstep with the daemon (docs/architecture.md, "Lockstep": a busy machine cannot
    starve the guidance) at SPEEDUP at most (the module's tests follow one flight in wall
    time: unbounded, it ended its mission before the last of them), and at SPEEDUP once
    the daemon has been silent for 1 s (killed, restarting)."""
    with (root / f"sitl{n}.log").open("wb") as sitl_log:
        return subprocess.Popen(
            [sys.executable, "-c", SITL, "--scenario", str(root / "scenario.yaml"),
             "--lockstep", "--lockstep-timeout", "1", "--lockstep-max-speedup", str(SPEEDUP),
             "--speedup", str(SPEEDUP),
             "--duration", "3000", "--out",
             f"udp:127.0.0.1:{port}"],
            stdout=sitl_log, stderr=subprocess.STDOUT, env=ENV, cwd=root)


def _fly(root: Path, guidance: str = "roll", survey_s: float = 900.0,
         extra: str = "", scenario_extra: str = "") -> Iterator[Flight]:
    """The SITL at speed-up 10 in GUIDED and the daemon on it, stopped at the end."""
    (root / "mission.yaml").write_text(_mission_text(survey_s=survey_s) + extra)
    scenario = (REPO / "sim" / "scenarios" / "default.yaml").read_text()
    (root / "scenario.yaml").write_text(
        scenario.replace("initial_mode: LOITER", "initial_mode: GUIDED") + scenario_extra)
    port = _free_udp_port()
    (root / "daemon.yaml").write_text(
        f"connection: udpin:127.0.0.1:{port}\nmission: mission.yaml\nstate_dir: state\n"
        f"tlog: state/flight.tlog\ncheckpoint_period_s: 2\nguidance: {guidance}\n")
    f = Flight(root, port, _start_sitl(root, port))
    f.start_daemon()
    try:
        yield f
    finally:
        stop(f.daemon, f.sitl)


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Flight]:
    yield from _fly(tmp_path_factory.mktemp("sitl"))


def test_emplan_mav_status_shows_the_flight(flight: Flight) -> None:
    """``emplan-mav status`` against the running daemon (docs/status.md): the vehicle, the
    stage, the energy with its margin once the mission flies, the plan and the pack."""
    flight.wait(lambda s: s["guiding"] and s.get("margin_known"), 60, "the mission flying")
    r = subprocess.run([sys.executable, "-m", "emplan_mav", "status", "--socket",
                        str(flight.socket)], capture_output=True, text=True, env=ENV,
                       timeout=60, check=False)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert lines[0].startswith("mission   sitl-survey   flight ")
    assert "link up, GUIDED, armed, guiding" in lines[1]
    assert any(ln.startswith("energy    usable ") and " Wh ± " in ln for ln in lines)
    assert any("to the end " in ln and "margin " in ln and "unknown" not in ln
               for ln in lines)
    assert any(ln.startswith("plan      ") and "QoS detector.rate" in ln for ln in lines)
    assert any(ln.startswith("pack      capacity ") for ln in lines)


def _vehicle_times(frames: list[Any]) -> np.ndarray:
    return np.array([m.get("time_boot_ms") / 1000.0 for m in frames
                     if m.name == "GLOBAL_POSITION_INT" and m.component_id == 1])


def test_heartbeat_and_roll_stream(flight: Flight) -> None:
    st = flight.wait(lambda s: s["t_s"] > 60 and s["guiding"], 60, "60 s of guidance")
    assert st["link_up"]
    assert st["mode"] == "GUIDED"
    frames = flight.messages()
    ours = [m for m in frames if m.component_id == 191]
    hb = [m for m in ours if m.name == "HEARTBEAT"]
    assert hb, "no heartbeat from component 191"
    assert all(m.get("type") == 18 for m in hb)  # MAV_TYPE_ONBOARD_CONTROLLER
    acks = [m for m in frames if m.name == "COMMAND_ACK" and m.component_id == 1]
    assert acks, "the vehicle never acknowledged a command"
    assert all(m.get("result") == 0 for m in acks), [m.fields() for m in acks]
    t = _vehicle_times(frames)
    n_roll = sum(1 for m in ours if m.name == "SET_ATTITUDE_TARGET")
    rate = n_roll / (t[-1] - t[0])
    assert 23.0 <= rate <= 26.0, rate
    assert all(m.get("type_mask") == 0xC6 for m in ours if m.name == "SET_ATTITUDE_TARGET")
    streams = st["streams_hz"]
    assert streams["GLOBAL_POSITION_INT"] == pytest.approx(25.0, rel=0.1)
    assert streams["BATTERY_STATUS"] >= 5.0
    # docs/ardupilot.md row: SET_MESSAGE_INTERVAL. A stream no consumer reads is stopped
    # (-1, acknowledged as above): the SITL's 1 Hz SYSTEM_TIME comes until the daemon's
    # request after the first heartbeat, and never in the minute after it
    vehicle = [m for m in frames if m.component_id == 1]
    sys_time_ms = [m.get("time_boot_ms") for m in vehicle if m.name == "SYSTEM_TIME"]
    assert len(sys_time_ms) <= 3, sys_time_ms
    assert t[-1] - t[0] > 55.0


def _ellipse_errors_m(flight: Flight, status: dict[str, Any], after_ms: int) -> list[float]:
    """Distance of each vehicle position after ``after_ms`` to the ellipse as sized now."""
    mission = load_mission(flight.root / "mission.yaml")
    engine = MissionEngine(mission)
    tee = engine.tees["survey"]
    # the ellipse as the planner has sized it (its tunables slew within the first minute)
    sized = status["engine"]["tee"]
    params = np.array([sized["survey.a_m"], sized["survey.b_m"]])
    errs = []
    for m in flight.messages():
        if m.name == "GLOBAL_POSITION_INT" and m.component_id == 1 and m.get(
                "time_boot_ms") > after_ms:
            ned = engine.frame.to_ned(m.get("lat") * 1e-7, m.get("lon") * 1e-7,
                                      m.get("alt") / 1000.0)
            errs.append(float(tee.distance_m(np.array([ned[0], ned[1]]), params)))
    return errs


def test_converges_to_the_ellipse(flight: Flight) -> None:
    status = flight.wait(lambda s: s["t_s"] > 150, 60, "150 s of flight")
    errs = _ellipse_errors_m(flight, status, 100_000)
    assert errs
    assert float(np.median(errs)) < 15.0, np.percentile(errs, [50, 90, 100])


def test_course_mode_guides_with_change_heading(tmp_path: Path) -> None:
    """``guidance: course``: the GVF's course goes out as MAV_CMD_GUIDED_CHANGE_HEADING
    (COMMAND_INT), no roll stream, and the aircraft converges to the ellipse on its own
    heading controller."""
    for f in _fly(tmp_path, guidance="course"):
        status = f.wait(lambda s: s["t_s"] > 150, 60, "150 s of flight")
        frames = f.messages()
        ours = [m for m in frames if m.system_id != 1 or m.component_id != 1]
        change = [m for m in ours if m.name == "COMMAND_INT"
                  and m.get("command") == 43002]  # MAV_CMD_GUIDED_CHANGE_HEADING
        assert len(change) > 100
        assert not [m for m in ours if m.name == "SET_ATTITUDE_TARGET"]
        # HEADING_TYPE_COURSE_OVER_GROUND (0), the angle in degrees [0, 360)
        assert all(m.get("param1") == 0 and 0.0 <= m.get("param2") < 360.0 for m in change)
        errs = _ellipse_errors_m(f, status, 100_000)
        assert errs
        assert float(np.median(errs)) < 15.0, np.percentile(errs, [50, 90, 100])


def _positions_after(port: int, wall_s: float) -> list[tuple[float, float]]:
    """The SITL's GLOBAL_POSITION_INT (lat, lon) heard on the daemon's port once it is gone:
    the streams it asked for go on."""
    from pymavlink import mavutil
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", dialect="ardupilotmega")
    out = []
    try:
        deadline = time.monotonic() + wall_s
        while time.monotonic() < deadline:
            m = conn.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=0.5)
            if m is not None:
                out.append((m.lat * 1e-7, m.lon * 1e-7))
    finally:
        conn.close()
    return out


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL], ids=["SIGTERM", "SIGKILL"])
def test_course_mode_stop_leaves_the_aircraft_loitering(tmp_path: Path,
                                                         sig: signal.Signals) -> None:
    """docs/ardupilot.md rows: clean stop in course mode, the heading target's lack of a
    timeout. SIGTERM in course mode: after its last GUIDED_CHANGE_HEADING the daemon sends a
    DO_REPOSITION to the guided point, acknowledged, and the aircraft loiters there (within
    its radius ± 25 m for 80 s). SIGKILL (the daemon dies): the heading target stays, and
    the aircraft flies on in a straight line, away from the guided point."""
    for f in _fly(tmp_path, guidance="course"):
        f.wait(lambda s: s["t_s"] > 60 and s["guiding"], 60, "60 s of course guidance")
        assert f.daemon is not None
        f.daemon.send_signal(sig)
        assert f.daemon.wait(15) == (0 if sig == signal.SIGTERM else -signal.SIGKILL)
        frames = f.messages()
        ours = [m for m in frames if m.system_id != 1 or m.component_id != 1]
        cmds = [m for m in ours if m.name == "COMMAND_INT"]
        heading = [i for i, m in enumerate(cmds) if m.get("command") == 43002]
        repos = [i for i, m in enumerate(cmds) if m.get("command") == 192]
        assert heading
        assert repos
        gp = cmds[repos[-1]]
        lat0, lon0, radius = gp.get("x") * 1e-7, gp.get("y") * 1e-7, gp.get("param3")
        pos = _positions_after(f.port, 8.0)  # 80 s of flight at speed-up 10
        assert len(pos) > 500, len(pos)
        d = np.array([math.hypot((la - lat0) * 111_320.0,
                                 (lo - lon0) * 111_320.0 * math.cos(math.radians(lat0)))
                      for la, lo in pos[len(pos) // 4:]])  # after 20 s to settle
        if sig == signal.SIGTERM:
            assert repos[-1] > heading[-1], "no DO_REPOSITION after the last heading"
            acks = [m for m in frames if m.name == "COMMAND_ACK" and m.component_id == 1
                    and m.get("command") == 192]
            assert acks
            assert acks[-1].get("result") == 0
            assert "heading target released" in f.log()
            assert float(np.max(np.abs(d - radius))) < 25.0, (radius, d.min(), d.max())
        else:
            assert repos[-1] < heading[-1]
            assert d[-1] > d[0] + 500.0, (d[0], d[-1])  # 60 s at 16 m/s on one heading


def test_broken_upload_rejected_old_mission_goes_on(flight: Flight) -> None:
    before = flight.status()
    broken = _mission_text("broken").replace("cell_count: 4", "cell_count: four")
    answer = flight.upload(broken)
    assert not answer["ok"]
    assert "battery.cell_count" in answer["error"]
    after = flight.wait(lambda s: s["setpoints"] > before["setpoints"] + 25, 20,
                        "guidance going on")
    assert after["mission"] == "sitl-survey"
    assert after["pending_swap"] is None


def test_upload_with_a_cut_budget_changes_the_payload_qos(flight: Flight) -> None:
    answer = flight.upload(_mission_text("sitl-tight", reserve=0.90), now=True)
    assert answer["ok"], answer
    st = flight.wait(lambda s: s["mission"] == "sitl-tight"
                     and s["engine"]["qos"]["detector.rate"] < 4.0, 40,
                     "the tight mission flying with a lower QoS")
    assert st["guiding"]
    # the payload component (100) confirmed the lowered value over MAVLink
    deadline = time.monotonic() + 20
    echoed: list[float] = []
    low = st["engine"]["qos"]["detector.rate"]
    while time.monotonic() < deadline:
        low = flight.status()["engine"]["qos"]["detector.rate"]
        echoed = [m.get("param_value") for m in flight.messages()
                  if m.name == "PARAM_VALUE" and m.component_id == 100]
        if echoed and echoed[-1] == low:
            break
        time.sleep(0.5)
    assert echoed, "no PARAM_VALUE from the payload"
    assert echoed[-1] == low
    assert low < 4.0
    assert max(echoed) > low  # it ran higher before the budget was cut


def test_sighup_reload(flight: Flight) -> None:
    assert flight.daemon is not None
    mission_file = flight.root / "mission.yaml"
    mission_file.write_text(_mission_text("sitl-reloaded").replace("cutoff_v: 13.2",
                                                                   "cutoff_v: [13.2]"))
    flight.daemon.send_signal(signal.SIGHUP)  # invalid: the running mission goes on
    time.sleep(1.0)
    st = flight.status()
    assert st["mission"] == "sitl-tight"
    assert st["pending_swap"] is None
    mission_file.write_text(_mission_text("sitl-reloaded"))
    flight.daemon.send_signal(signal.SIGHUP)
    st = flight.wait(lambda s: s["pending_swap"] == "sitl-reloaded"
                     or s["mission"] == "sitl-reloaded", 20, "the reloaded mission")
    assert "reload rejected" in flight.log()


def test_sigkill_restart_resumes_from_checkpoint(flight: Flight) -> None:
    assert flight.daemon is not None
    before = flight.status()
    t_kill = before["t_s"]
    flight.daemon.send_signal(signal.SIGKILL)
    flight.daemon.wait(10)
    flight.start_daemon()
    st = flight.wait(lambda s: s["guiding"] and s["setpoints"] > 25, 60,
                     "the restarted daemon guiding")
    restored = st["restored_from_t_s"]
    assert restored is not None, flight.log()
    assert t_kill - restored <= 3.0 + 0.5, (t_kill, restored)  # status itself is polled
    assert st["engine"]["active"]
    # the running mission, or the swap it had pending (SIGHUP above), which may take effect
    # at a stage boundary after the restart: the tight mission's survey can be cut short
    assert st["mission"] in (before["mission"], before["pending_swap"]), (before, st["mission"])
    assert math.isfinite(st["engine"]["flight_power_w"])
    # the battery filter resumed too: it goes on counting the energy drawn (a fresh one
    # starts from 0 and re-reads the state of charge from the loaded voltage)
    assert st["engine"]["battery_consumed_j"] > before["engine"]["battery_consumed_j"] > 0, (
        before["engine"]["battery_consumed_j"], st["engine"]["battery_consumed_j"])


def test_a_finished_flight_is_not_resumed_on_a_new_pack(tmp_path: Path) -> None:
    """Issue 31: flight 1 completes; the daemon is restarted on its state directory, the
    aircraft on a new boot with a new (full) pack: the checkpoint is retired to the flight
    history and flight 2 is flown from a fresh estimate, not resumed as complete on the old
    pack's energy. docs/ardupilot.md row: "HEARTBEAT armed flag"."""
    for f in _fly(tmp_path, survey_s=40.0):
        done = f.wait(lambda s: s["engine"]["complete"], 120, "flight 1 complete")
        fid = done["flight"]["id"]
        assert fid is not None
        used_1 = done["engine"]["battery_consumed_j"]
        assert used_1 > 0
        record = f.root / "state" / "flights" / fid
        assert json.loads((record / "end.json").read_text())["reason"] == "mission complete"
        stop(f.daemon, f.sitl)
        f.sitl = _start_sitl(f.root, f.port, 1)  # a new boot, a full pack
        f.start_daemon()
        st = f.wait(lambda s: s["guiding"] and s["engine"]["active"]
                    and s["engine"]["battery_consumed_j"] > 0, 60, "flight 2 flying")
        assert not st["engine"]["complete"]
        assert st["engine"]["stage"] == "survey"
        assert st["restored_from_t_s"] is None
        assert "rebooted" in st["flight"]["last_ended"]["reason"]
        assert st["flight"]["id"] not in (None, fid)
        # the battery filter counts this pack from its start, not the old pack's draw
        assert st["engine"]["battery_consumed_j"] < 0.5 * used_1, (st["engine"], used_1)
        kept = read_checkpoint(record / "checkpoint.json")
        assert kept is not None
        assert kept["engine"]["complete"]
        assert "checkpoint not resumed" in f.log()


def test_after_the_mission_the_aircraft_loiters_at_the_last_guided_point(
        tmp_path: Path) -> None:
    """The mission over, the daemon gives control back in GUIDED: in course mode the last
    GUIDED_CHANGE_HEADING would be flown on with no timeout, straight away from the field;
    the daemon re-sends the guided point (DO_REPOSITION clears the course) and the aircraft
    loiters there. docs/ardupilot.md row: "GUIDED after the last setpoint"."""
    for f in _fly(tmp_path, guidance="course", survey_s=40.0):
        done = f.wait(lambda s: s["engine"]["complete"], 120, "the mission complete")
        t_done = done["t_s"]
        f.wait(lambda s, t0=t_done: s["t_s"] > t0 + 60.0, 60, "60 s after the mission")
        frames = f.messages()
        ours = [m for m in frames if m.system_id != 1 or m.component_id != 1]
        repos = [m for m in ours if m.name == "COMMAND_INT" and m.get("command") == 192]
        assert repos
        last = repos[-1]
        mission = load_mission(f.root / "mission.yaml")
        frame = MissionEngine(mission).frame
        point = frame.to_ned(last.get("x") * 1e-7, last.get("y") * 1e-7, 0.0)
        radius = last.get("param3")
        dist = [math.hypot(*(np.array(frame.to_ned(m.get("lat") * 1e-7, m.get("lon") * 1e-7,
                                                   0.0)[:2]) - point[:2]))
                for m in frames if m.name == "GLOBAL_POSITION_INT" and m.component_id == 1
                and m.get("time_boot_ms") > (t_done + 30.0) * 1000]
        assert dist
        # 16 m/s on a fixed course would be ~500 m away by now
        assert max(dist) < radius + 80.0, (max(dist), radius)


def test_end_action_rtl_switches_to_rtl_when_the_mission_ends(tmp_path: Path) -> None:
    """``end_action: rtl``: the last stage over, the daemon commands RTL (DO_SET_MODE with
    the custom mode) and the autopilot takes it. docs/ardupilot.md row: "DO_SET_MODE"."""
    for f in _fly(tmp_path, survey_s=40.0, extra="\nend_action: rtl\n"):
        st = f.wait(lambda s: s["engine"]["complete"] and s["mode"] == "RTL", 120,
                    "the mission complete and the vehicle in RTL")
        assert st["mode"] == "RTL"
        sent = [m for m in f.messages() if m.name == "COMMAND_LONG"
                and m.get("command") == 176 and m.component_id == 191]
        assert sent
        assert sent[-1].get("param2") == 11  # ArduPlane RTL
        acks = [m for m in f.messages() if m.name == "COMMAND_ACK" and m.get("command") == 176]
        assert acks
        assert acks[-1].get("result") == 0


@pytest.mark.parametrize("has_land_start", [True, False])
def test_end_action_land_sequence_asks_the_autopilot_and_reports_its_answer(
        tmp_path: Path, has_land_start: bool) -> None:
    """``end_action: land_sequence``: the last stage over, the daemon sends
    MAV_CMD_DO_LAND_START. An autopilot whose mission has a DO_LAND_START item accepts and
    flies it in AUTO; one without answers FAILED, and the daemon says so (a WARNING
    STATUSTEXT, in status's warnings) and leaves the aircraft loitering in GUIDED.
    docs/ardupilot.md row: "DO_LAND_START"."""
    flag = "true" if has_land_start else "false"
    for f in _fly(tmp_path, survey_s=40.0, extra="\nend_action: land_sequence\n",
                  scenario_extra=f"\nautopilot_mission_land_start: {flag}\n"):
        st = f.wait(lambda s: s["engine"]["complete"] and (
            s["mode"] == "AUTO" or any("landing sequence refused" in w["text"]
                                       for w in s["warnings"])), 120,
            "the mission complete and the autopilot's answer reported")
        # the tlog is flushed once a wall-clock second: wait for the frames to be in it
        deadline = time.monotonic() + 5.0
        while True:
            msgs = f.messages()
            sent = [m for m in msgs if m.name == "COMMAND_LONG"
                    and m.get("command") == 189 and m.component_id == 191]
            acks = [m for m in msgs if m.name == "COMMAND_ACK" and m.get("command") == 189]
            if (sent and acks) or time.monotonic() > deadline:
                break
            time.sleep(0.2)
        assert sent
        assert acks
        if has_land_start:
            assert acks[-1].get("result") == 0
            assert st["mode"] == "AUTO"
            assert "landing sequence started" in f.log()
        else:
            assert acks[-1].get("result") == 4  # MAV_RESULT_FAILED
            assert st["mode"] == "GUIDED"
            [warning] = [w for w in st["warnings"] if "landing sequence refused" in w["text"]]
            assert "FAILED" in warning["text"]
            # still in GUIDED 20 s later: the loiter at the last guided point
            t0 = st["t_s"]
            later = f.wait(lambda s, t0=t0: s["t_s"] > t0 + 20.0, 60, "20 s on")
            assert later["mode"] == "GUIDED"

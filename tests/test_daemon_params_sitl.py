"""The parameter handshake flown: the SITL (serving ArduPlane's parameters from the
scenario) and the daemon as separate processes over loopback UDP, judged from the daemon's
tlog and its control socket.

docs/ardupilot.md rows: "Parameter handshake", "Parameters served by the SITL",
"Take-over refused", "The forced roll's limits" (the planner's path sizes).
"""

from __future__ import annotations

import csv
import json
import math
import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from sitl_helpers import stop
from test_daemon_sitl import REPO, Flight, _free_udp_port, _mission_text, _start_sitl

from emplan_mav.core.mission import parse_mission
from emplan_mav.core.mission.flyable import required_radius_m

pytestmark = pytest.mark.slow


def _fly(root: Path, vehicle: dict[str, float]) -> Iterator[Flight]:
    """The module's mission (agriculture, over the SITL's field: 45°, 4S 5000 mAh, 20 %
    reserve) on the default scenario in GUIDED, its ``vehicle`` keys set to ``vehicle``."""
    (root / "mission.yaml").write_text(_mission_text(survey_s=900.0))
    scenario = (REPO / "sim" / "scenarios" / "default.yaml").read_text()
    scenario = scenario.replace("initial_mode: LOITER", "initial_mode: GUIDED")
    for key, value in vehicle.items():
        scenario, n = re.subn(rf"^  {key}: .*$", f"  {key}: {value}", scenario, flags=re.M)
        assert n == 1, key
    (root / "scenario.yaml").write_text(scenario)
    port = _free_udp_port()
    (root / "daemon.yaml").write_text(
        f"connection: udpin:127.0.0.1:{port}\nmission: mission.yaml\nstate_dir: state\n"
        "tlog: state/flight.tlog\ncheckpoint_period_s: 2\n")
    f = Flight(root, port, _start_sitl(root, port))
    f.start_daemon()
    try:
        yield f
    finally:
        stop(f.daemon, f.sitl)


def _ours(f: Flight) -> list:
    return [m for m in f.messages() if m.system_id != 1 or m.component_id != 1]


def _statustexts(f: Flight) -> list[str]:
    out: list[str] = []
    for m in _ours(f):
        if m.name == "STATUSTEXT":
            if m.get("chunk_seq") == 0:
                out.append("")
            out[-1] += str(m.get("text"))
    return out


def test_a_low_battery_failsafe_above_the_reserve_is_refused_at_take_over(
        tmp_path: Path) -> None:
    """BATT_LOW_VOLT 15.5 V with BATT_FS_LOW_ACT 1 (RTL): above the pack's 14.70 V at the
    mission's 14.8 Wh reserve. The daemon reads them from the SITL, does not take control
    (no setpoint, no mission started) and says why, naming both values."""
    for f in _fly(tmp_path, {"BATT_LOW_VOLT": 15.5, "BATT_FS_LOW_ACT": 1}):
        st = f.wait(lambda s: s["autopilot"]["takeover_refused"] is not None, 60,
                    "the take-over refused")
        refused = st["autopilot"]["takeover_refused"]
        assert "BATT_LOW_VOLT 15.5 V with BATT_FS_LOW_ACT 1 (RTL)" in refused
        assert "14.70 V" in refused
        assert "14.8 Wh" in refused
        t0 = st["t_s"]
        st = f.wait(lambda s, t0=t0: s["t_s"] > t0 + 20, 60, "20 s more")
        assert not st["guiding"]
        assert st["setpoints"] == 0
        assert st["engine"]["active"] is False
        ours = _ours(f)
        assert not [m for m in ours if m.name == "SET_ATTITUDE_TARGET"]
        reads = {m.get("param_id") for m in ours if m.name == "PARAM_REQUEST_READ"}
        assert {"BATT_LOW_VOLT", "BATT_FS_LOW_ACT", "ROLL_LIMIT_DEG"} <= reads
        said = [t for t in _statustexts(f) if "take-over refused" in t]
        assert said
        assert "15.5" in said[0]
        assert "14.70 V" in said[0]


def test_roll_limit_30_is_applied_to_the_roll_command(tmp_path: Path) -> None:
    """ROLL_LIMIT_DEG 30 on the autopilot, the mission's bank_limit_deg 45: the handshake
    finds it stricter, says so, and every roll setpoint sent is within 30° while the
    convergence to the ellipse holds it there (the same flight with ArduPlane's default 45,
    test_daemon_sitl's module flight, commanded up to 45°: 2663 of its 31121 roll
    setpoints above 30°, measured at b3cec1d)."""
    for f in _fly(tmp_path, {"ROLL_LIMIT_DEG": 30.0}):
        st = f.wait(lambda s: s["t_s"] > 90 and s["setpoints"] > 500, 120, "90 s guided")
        ap = st["autopilot"]
        assert ap["params"] == "read"
        assert ap["bank_limit_deg"] == 30.0
        assert ap["absent"] == []
        assert any(x["param"] == "ROLL_LIMIT_DEG" and x["severity"] == "stricter"
                   for x in ap["findings"])
        rolls = [_roll_deg(m.get("q")) for m in _ours(f) if m.name == "SET_ATTITUDE_TARGET"]
        assert len(rolls) > 500
        assert max(abs(r) for r in rolls) <= 30.0 + 1e-3
        assert sum(abs(r) > 29.9 for r in rolls) >= 10, sorted(abs(r) for r in rolls)[-5:]
        said = [t for t in _statustexts(f) if "ROLL_LIMIT_DEG 30" in t]
        assert said
        assert "45" in said[0]


def _roll_deg(q: list[float]) -> float:
    w, x, y, z = q
    return math.degrees(math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)))


@pytest.mark.timeout(600)
def test_the_planner_flies_no_ellipse_the_autopilots_bank_limit_cannot_fly(
        tmp_path: Path) -> None:
    """agriculture-short on sim/scenarios/roll-limit-30.yaml (ROLL_LIMIT_DEG 30,
    STALL_PREVENTION 1: 30° is the effective limit at 16 m/s), its objective valuing a
    narrow ellipse (survey.b_m's weight -0.3), so that the planner goes for the tightest
    turn it may: the box's b_m 140 with a_m 240, an 81.7 m turn, 35.7° at 1.5 × airspeed,
    before the planner took the autopilot's limit. Every survey sample's ellipse turns no
    tighter than the 101.7 m that 30° flies there, and the planner does go to that edge
    (the limit binds: the test would see the old box)."""
    text = (REPO / "missions" / "agriculture-short.yaml").read_text()
    old = "survey.a_m: 0.3, survey.b_m: 0.3}"
    assert old in text
    mission = tmp_path / "agriculture-short-narrow.yaml"
    mission.write_text(text.replace(old, "survey.a_m: 0.3, survey.b_m: -0.3}"))
    out = tmp_path / "run"
    r = subprocess.run(
        [sys.executable, "-m", "emplan_mav", "sim", str(mission), "--scenario",
         "roll-limit-30", "--seed", "1", "--baselines", "", "--max-sim-s", "240",
         "--out", str(out), "--json"],
        capture_output=True, text=True, cwd=tmp_path, timeout=560, check=False)
    assert r.returncode == 0, r.stderr[-3000:]
    assert json.loads(r.stdout)["clock"] == "lockstep"
    with (out / "mpc" / "run.csv").open(newline="") as fh:
        rows = [x for x in csv.DictReader(fh) if x["stage"] == "survey"]
    planned = [x for x in rows if x["plan_status"] == "optimal"]
    assert len(planned) > 60, len(planned)
    need_m = required_radius_m(parse_mission(mission.read_text()), 30.0)
    assert need_m == pytest.approx(101.73, abs=0.01)
    tightest = [min(b * b / a, a * a / b) for a, b in (
        (float(x["tee:survey.a_m"]), float(x["tee:survey.b_m"])) for x in rows)]
    assert min(tightest) >= need_m * (1.0 - 1e-4), min(tightest)
    assert min(tightest) <= need_m * 1.005, min(tightest)  # at the edge: the limit binds
    log = (out / "mpc" / "daemon.log").read_text()
    assert "path sizes limited by the bank limit" in log
    assert "b_m 152.2-170.0 m (was 140-170)" in log

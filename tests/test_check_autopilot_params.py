"""``emplan-mav check MISSION --autopilot-params FILE``: the handshake's checks offline on
a ground station's parameter file (docs/ardupilot.md row: ".param files").
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SHORT = REPO / "missions" / "agriculture-short.yaml"


def _check(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "emplan_mav", "check", str(SHORT), *args],
                          capture_output=True, text=True, timeout=60, cwd=REPO, check=False)


def test_a_good_file_in_both_formats(tmp_path: Path) -> None:
    """MAVProxy's NAME VALUE and Mission Planner's NAME,VALUE, with comments: ArduPlane's
    defaults and a GCS failsafe on. Nothing unsafe (exit 0); the stricter AIRSPEED_MAX is
    listed with both values."""
    p = tmp_path / "plane.param"
    p.write_text("# saved by MAVProxy\nROLL_LIMIT_DEG   45\nSTALL_PREVENTION 1\n"
                 "AIRSPEED_MIN 9\nAIRSPEED_MAX,20  # Mission Planner's form\n"
                 "BATT_CAPACITY,1600\nBATT_LOW_VOLT 14.0\nBATT_FS_LOW_ACT 1\n"
                 "FS_GCS_ENABL 1\n")
    r = _check("--autopilot-params", str(p))
    assert r.returncode == 0, r.stderr
    assert f"autopilot parameters ({p}): no reason to refuse the take-over" in r.stdout
    assert ("stricter: autopilot AIRSPEED_MAX 20 m/s below the mission's airspeed_max_mps "
            "22 m/s") in r.stdout
    assert "unsafe" not in r.stdout
    j = json.loads(_check("--autopilot-params", str(p), "--json").stdout)
    ap = j["missions"][0]["autopilot"]
    assert ap["unsafe"] is False
    assert ap["bank_limit_deg"] == 45.0


def test_an_unsafe_file_exits_1_naming_both_values(tmp_path: Path) -> None:
    p = tmp_path / "plane.param"
    p.write_text("ROLL_LIMIT_DEG 30\nBATT_LOW_VOLT 15.5\nBATT_FS_LOW_ACT 1\n")
    r = _check("--autopilot-params", str(p))
    assert r.returncode == 1, r.stdout + r.stderr
    assert "UNSAFE: the daemon would refuse to take control" in r.stdout
    assert ("unsafe: BATT_LOW_VOLT 15.5 V with BATT_FS_LOW_ACT 1 (RTL) fires before the "
            "mission's reserve: at or above the pack's open-circuit voltage at the mission's "
            "reserve 4.7 Wh (14.70 V)") in r.stdout
    assert ("stricter: autopilot bank limit 30.0° (ROLL_LIMIT_DEG 30°) below the mission's "
            "bank_limit_deg 45°") in r.stdout
    # the tightest turn in wind (36°) against the autopilot's 30°: the planner's box is
    # tightened (docs/algorithm.md, "Flyable path sizes"), not a saturation warning
    assert ("warning: the tightest turn needs 36° with wind at half the airspeed, more than "
            "the autopilot's 30.0°; the planner's path sizes: survey: a_m 180.0-227.8 m (was "
            "180-240), b_m 152.2-170.0 m (was 140-170)") in r.stdout
    assert "guidance will saturate there" not in r.stdout
    j = json.loads(_check("--autopilot-params", str(p), "--json").stdout)["missions"][0]
    assert j["flyable"] == []  # the mission's own 45° flies its box
    assert len(j["autopilot"]["flyable"]) == 1


def test_a_malformed_file_names_file_and_line(tmp_path: Path) -> None:
    p = tmp_path / "bad.param"
    p.write_text("# comment\nROLL_LIMIT_DEG 30\nBATT_LOW_VOLT fifteen\n")
    r = _check("--autopilot-params", str(p))
    assert r.returncode == 2
    assert r.stderr == f"error: {p}:3: BATT_LOW_VOLT: expected a number, got 'fifteen'\n"
    assert r.stdout == ""
    missing = _check("--autopilot-params", str(tmp_path / "none.param"))
    assert missing.returncode == 2
    assert f"{tmp_path / 'none.param'}: cannot read" in missing.stderr


def test_fs_gcs_enabl_0_is_a_warning_for_course_mode_only(tmp_path: Path) -> None:
    """docs/ardupilot.md row: "Parameter handshake: the checks" (FS_GCS_ENABL by mode)."""
    p = tmp_path / "plane.param"
    p.write_text("FS_GCS_ENABL 0\n")
    roll = _check("--autopilot-params", str(p))
    course = _check("--autopilot-params", str(p), "--guidance", "course")
    assert roll.returncode == course.returncode == 0
    assert "FS_GCS_ENABL" not in roll.stdout  # information is not listed
    assert "warning: FS_GCS_ENABL 0: the GCS failsafe is disabled, and in course mode" \
        in course.stdout

"""The parameter handshake's checks and the .param parser: pure units
(emplan_mav/core/autopilot_params.py).

docs/ardupilot.md rows: "Parameter handshake: the checks", "the forced roll's limits"
(the STALL_PREVENTION floor), ".param files".
"""

from __future__ import annotations

import math

import pytest
from mission_helpers import REPO

from emplan_mav.core.autopilot_params import (
    HANDSHAKE_PARAMS,
    ParamFileError,
    Severity,
    autopilot_bank_limit_deg,
    limit_command,
    parse_param_text,
    review,
)
from emplan_mav.core.events import GuidanceCommand
from emplan_mav.shell.missionfile import load_mission

#: 45°, 13..22 m/s, 4S 1600 mAh, 20 % reserve
MISSION = load_mission(REPO / "missions" / "agriculture-short.yaml")

#: ArduPlane's defaults (docs/ardupilot.md row: parameters served by the SITL)
DEFAULTS = {"ROLL_LIMIT_DEG": 45.0, "STALL_PREVENTION": 1.0, "AIRSPEED_MIN": 9.0,
            "AIRSPEED_MAX": 22.0, "AIRSPEED_CRUISE": 12.0, "BATT_CAPACITY": 1600.0,
            "BATT_LOW_VOLT": 0.0, "BATT_LOW_MAH": 0.0, "BATT_CRT_VOLT": 0.0,
            "BATT_FS_LOW_ACT": 0.0, "BATT_FS_CRT_ACT": 0.0, "FS_LONG_ACTN": 0.0,
            "FS_GCS_ENABL": 1.0}


def by_param(r, name):
    return [f for f in r.findings if f.param == name]


def test_defaults_are_safe_and_leave_the_missions_limits():
    r = review(MISSION, DEFAULTS)
    assert r.unsafe == ()
    assert r.bank_limit_deg == 45.0
    assert all(f.severity is Severity.INFO for f in r.findings)


def test_roll_limit_30_is_stricter_and_wins():
    r = review(MISSION, {**DEFAULTS, "ROLL_LIMIT_DEG": 30.0})
    (f,) = by_param(r, "ROLL_LIMIT_DEG")
    assert f.severity is Severity.STRICTER
    assert "30" in f.message
    assert "45" in f.message
    assert r.bank_limit_deg == 30.0
    assert r.unsafe == ()


def test_older_firmwares_names_are_the_fall_back():
    old = {k: v for k, v in DEFAULTS.items()
           if k not in ("ROLL_LIMIT_DEG", "AIRSPEED_MIN", "AIRSPEED_MAX")}
    r = review(MISSION, {**old, "LIM_ROLL_CD": 3000.0, "ARSPD_FBW_MIN": 17.0,
                         "ARSPD_FBW_MAX": 22.0, "STALL_PREVENTION": 0.0})
    assert r.bank_limit_deg == 30.0
    (f,) = by_param(r, "AIRSPEED_MIN")
    assert f.severity is Severity.UNSAFE
    assert "17" in f.message
    assert "16" in f.message


def test_stall_prevention_limits_the_bank_near_airspeed_min():
    """acos((Vmin/V)²), never under 25°, 25° at or below AIRSPEED_MIN (docs/ardupilot.md
    row: the forced roll's limits)."""
    p = {"ROLL_LIMIT_DEG": 45.0, "STALL_PREVENTION": 1.0, "AIRSPEED_MIN": 14.0}
    lim, how = autopilot_bank_limit_deg(p, 16.0)
    assert lim == pytest.approx(math.degrees(math.acos((14 / 16) ** 2)))  # 40.0°
    assert "STALL_PREVENTION" in how
    assert autopilot_bank_limit_deg({**p, "AIRSPEED_MIN": 15.5}, 16.0)[0] == 25.0
    assert autopilot_bank_limit_deg({**p, "AIRSPEED_MIN": 16.0}, 16.0)[0] == 25.0
    assert autopilot_bank_limit_deg({**p, "STALL_PREVENTION": 0.0,
                                     "AIRSPEED_MIN": 16.0}, 16.0)[0] == 45.0
    r = review(MISSION, {**DEFAULTS, "AIRSPEED_MIN": 14.0})
    assert r.bank_limit_deg == pytest.approx(40.0, abs=0.1)


def test_low_voltage_failsafe_above_the_reserve_is_unsafe():
    # 4S: the OCV at the 20 % reserve is about 3.7-3.8 V a cell, ~15 V
    r = review(MISSION, {**DEFAULTS, "BATT_LOW_VOLT": 15.5, "BATT_FS_LOW_ACT": 1.0})
    (f,) = r.unsafe
    assert f.param == "BATT_LOW_VOLT"
    assert "15.5" in f.message
    assert "BATT_FS_LOW_ACT 1 (RTL)" in f.message
    assert f.mission_value is not None
    assert f.mission_value < 15.5
    assert f"{f.mission_value:.2f} V" in f.message
    # the same threshold with no action is a warning; a low one is fine
    assert review(MISSION, {**DEFAULTS, "BATT_LOW_VOLT": 15.5}).unsafe == ()
    assert review(MISSION, {**DEFAULTS, "BATT_LOW_VOLT": 14.0,
                            "BATT_FS_LOW_ACT": 1.0}).unsafe == ()


def test_low_mah_failsafe_counts_from_batt_capacity():
    # the plan may draw 80 % of 1600 = 1280 mAh: 320 mAh left at the reserve
    ok = review(MISSION, {**DEFAULTS, "BATT_LOW_MAH": 300.0, "BATT_FS_LOW_ACT": 1.0})
    assert ok.unsafe == ()
    bad = review(MISSION, {**DEFAULTS, "BATT_LOW_MAH": 400.0, "BATT_FS_LOW_ACT": 2.0})
    (f,) = bad.unsafe
    assert "400" in f.message
    assert "320" in f.message
    assert "Land" in f.message
    # an autopilot that thinks the pack smaller fires earlier
    small = review(MISSION, {**DEFAULTS, "BATT_CAPACITY": 1500.0, "BATT_LOW_MAH": 300.0,
                             "BATT_FS_LOW_ACT": 1.0})
    assert [f.param for f in small.unsafe] == ["BATT_LOW_MAH"]
    assert [f.severity for f in by_param(small, "BATT_CAPACITY")] == [Severity.WARNING]


def test_critical_voltage_with_its_action():
    r = review(MISSION, {**DEFAULTS, "BATT_CRT_VOLT": 15.5, "BATT_FS_CRT_ACT": 1.0})
    assert [f.param for f in r.unsafe] == ["BATT_CRT_VOLT"]


def test_gcs_failsafe_disabled_is_information_in_roll_mode():
    """FS_GCS_ENABL 0 (ArduPlane's default) in roll mode: the forced roll times out after
    GUIDED_TIMEOUT and the aircraft loiters at the guided point, so a daemon that dies is
    recovered without the GCS failsafe: information, no mismatch (no STATUSTEXT).
    docs/ardupilot.md rows: "GUIDED_TIMEOUT", "Parameter handshake: the checks"."""
    r = review(MISSION, {**DEFAULTS, "FS_GCS_ENABL": 0.0})
    (f,) = by_param(r, "FS_GCS_ENABL")
    assert f.severity is Severity.INFO
    assert "GUIDED_TIMEOUT" in f.message
    assert r.mismatches == ()
    assert r.unsafe == ()
    assert by_param(review(MISSION, {**DEFAULTS, "FS_GCS_ENABL": 0.0}, guidance="roll"),
                    "FS_GCS_ENABL")[0].severity is Severity.INFO


def test_gcs_failsafe_disabled_is_a_warning_in_course_mode():
    """In course mode a heading target has no timeout: a daemon that dies leaves the
    aircraft on its heading; FS_GCS_ENABL 0 is a warning (a mismatch: STATUSTEXT).
    docs/ardupilot.md rows: "The heading target has no timeout", "Parameter handshake: the
    checks"."""
    r = review(MISSION, {**DEFAULTS, "FS_GCS_ENABL": 0.0}, guidance="course")
    (f,) = by_param(r, "FS_GCS_ENABL")
    assert f.severity is Severity.WARNING
    assert "holds its heading" in f.message
    assert [m.param for m in r.mismatches] == ["FS_GCS_ENABL"]
    assert r.unsafe == ()
    # with the failsafe on, nothing to say in either mode
    for mode in ("roll", "course"):
        assert by_param(review(MISSION, DEFAULTS, guidance=mode), "FS_GCS_ENABL") == []


def test_absent_parameters_are_info_and_keep_the_missions_limits():
    r = review(MISSION, {})
    assert r.unsafe == ()
    assert r.mismatches == ()
    assert r.bank_limit_deg == 45.0
    assert any("absent" in f.message for f in by_param(r, "ROLL_LIMIT_DEG"))


def test_airspeed_bounds():
    r = review(MISSION, {**DEFAULTS, "AIRSPEED_MAX": 20.0})
    (f,) = by_param(r, "AIRSPEED_MAX")
    assert f.severity is Severity.STRICTER
    assert "20" in f.message
    assert "22" in f.message
    r = review(MISSION, {**DEFAULTS, "AIRSPEED_MAX": 15.0})
    assert [f.param for f in r.unsafe] == ["AIRSPEED_MAX"]


def test_limit_command_clamps_the_roll_and_the_lateral_acceleration():
    cmd = GuidanceCommand(t_s=1.0, roll_rad=math.radians(40), course_rad=0.0,
                          altitude_m=60.0, airspeed_mps=16.0, stage="s", status="ok",
                          crosstrack_m=0.0, lateral_accel_limit_mps2=9.80665)
    out = limit_command(cmd, 30.0)
    assert out.roll_rad == pytest.approx(math.radians(30))
    assert out.lateral_accel_limit_mps2 == pytest.approx(9.80665 * math.tan(math.radians(30)))
    assert out.status == "saturated"
    assert limit_command(cmd, 45.0) is cmd
    neg = limit_command(GuidanceCommand(**{**_fields(cmd), "roll_rad": -1.0}), 30.0)
    assert neg.roll_rad == pytest.approx(-math.radians(30))


def _fields(cmd):
    return {k: getattr(cmd, k) for k in cmd.__dataclass_fields__}


def test_handshake_asks_for_the_issues_parameters_and_the_older_names():
    for name in ("ROLL_LIMIT_DEG", "STALL_PREVENTION", "AIRSPEED_MIN", "AIRSPEED_MAX",
                 "AIRSPEED_CRUISE", "GUIDED_TIMEOUT", "BATT_CAPACITY", "BATT_LOW_VOLT",
                 "BATT_LOW_MAH", "BATT_CRT_VOLT", "BATT_FS_LOW_ACT", "FS_LONG_ACTN",
                 "FS_GCS_ENABL", "ARSPD_FBW_MIN", "ARSPD_FBW_MAX"):
        assert name in HANDSHAKE_PARAMS
    assert all(len(n) <= 16 for n in HANDSHAKE_PARAMS)


def test_param_file_both_formats_and_comments():
    text = ("# saved by MAVProxy\nROLL_LIMIT_DEG 30\nBATT_LOW_VOLT\t14.2  # volts\n\n"
            "FS_GCS_ENABL,1\nAIRSPEED_MIN, 12.5\n")
    assert parse_param_text(text) == {"ROLL_LIMIT_DEG": 30.0, "BATT_LOW_VOLT": 14.2,
                                      "FS_GCS_ENABL": 1.0, "AIRSPEED_MIN": 12.5}


@pytest.mark.parametrize(("text", "line", "what"), [
    ("ROLL_LIMIT_DEG 30\nBATT_LOW_VOLT\n", 2, "expected NAME VALUE"),
    ("ROLL_LIMIT_DEG thirty\n", 1, "expected a number"),
    ("# c\nROLL_LIMIT_DEG nan\n", 2, "finite"),
    ("A 1\nB 2 3\n", 2, "expected NAME VALUE"),
    ("THIS_NAME_IS_TOO_LONG 1\n", 1, "parameter name"),
    ("X 1\nX 2\n", 2, "twice (first on line 1)"),
])
def test_param_file_errors_name_the_line(text, line, what):
    with pytest.raises(ParamFileError) as e:
        parse_param_text(text)
    assert e.value.line == line
    assert what in str(e.value)


def test_param_reader_retries_on_vehicle_time_and_tells_absent_from_no_answer():
    """docs/ardupilot.md row: parameter handshake (no answer for a name ArduPilot does not
    have: absent after the retries; no answer at all: the mission's limits)."""
    from emplan_mav.core.autopilot_params import ParamReader

    r = ParamReader(("A", "B", "C"), attempts=3, retry_s=1.0)
    assert r.start(10.0) == ["A", "B", "C"]
    assert r.on_value("A", 1.0)
    assert not r.on_value("Z", 1.0)  # not asked for
    assert r.poll(10.5) == []  # the retry is not due
    assert r.poll(11.0) == ["B", "C"]
    assert r.on_value("B", 2.0)
    assert r.poll(12.0) == ["C"]
    assert r.poll(13.0) == []  # three attempts spent
    assert r.done
    assert r.answered
    assert r.absent == ("C",)
    assert r.values == {"A": 1.0, "B": 2.0}
    silent = ParamReader(("A",), attempts=2, retry_s=1.0)
    silent.start(0.0)
    assert silent.poll(1.0) == ["A"]
    assert silent.poll(2.0) == []
    assert silent.done
    assert not silent.answered
    assert silent.absent == ()
    full = ParamReader(("A",))
    full.start(0.0)
    full.on_value("A", 3.0)
    assert full.done
    # an older name is not waited for once its newer one answered; asked again otherwise
    old = ParamReader(("NEW", "OLD", "X"), fallback_for={"OLD": "NEW"})
    old.start(0.0)
    old.on_value("NEW", 1.0)
    assert not old.done
    assert old.poll(1.0) == ["X"]
    old.on_value("X", 1.0)
    assert old.done
    assert old.absent == ()
    older = ParamReader(("NEW", "OLD"), fallback_for={"OLD": "NEW"}, attempts=2)
    older.start(0.0)
    older.on_value("OLD", 2.0)
    assert older.poll(1.0) == ["NEW"]
    assert older.poll(2.0) == []
    assert older.absent == ("NEW",)


def test_a_very_short_guided_timeout_is_a_warning():
    r = review(MISSION, {**DEFAULTS, "GUIDED_TIMEOUT": 0.2})
    (f,) = by_param(r, "GUIDED_TIMEOUT")
    assert f.severity is Severity.WARNING
    assert "0.2 s" in f.message
    assert by_param(review(MISSION, {**DEFAULTS, "GUIDED_TIMEOUT": 3.0}), "GUIDED_TIMEOUT") == []

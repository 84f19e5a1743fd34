"""The daemon's side of the parameter handshake and the take-over checks, driven with the
records its decoder makes (the SITL flights are in test_daemon_sitl.py).

docs/ardupilot.md rows: "Parameter handshake", "Take-over refused".
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from test_lifecycle import MISSION, _fly, _hb, _Link

from emplan_mav.core.autopilot_params import HANDSHAKE_PARAMS, READ_ATTEMPTS
from emplan_mav.core.records import HeartbeatRecord, NavRecord, ParamValue
from emplan_mav.shell.config import DaemonConfig
from emplan_mav.shell.daemon import Daemon
from emplan_mav.shell.link.codec import Codec
from emplan_mav.shell.missionfile import load_mission, read_mission_text

#: ArduPlane's parameters as a current firmware answers them: the older names are absent
NEWER = {"ROLL_LIMIT_DEG": 45.0, "STALL_PREVENTION": 1.0, "AIRSPEED_MIN": 12.0,
         "AIRSPEED_MAX": 25.0, "AIRSPEED_CRUISE": 16.0, "GUIDED_TIMEOUT": 3.0,
         "BATT_CAPACITY": 5000.0, "BATT_LOW_VOLT": 13.6, "BATT_LOW_MAH": 0.0,
         "BATT_CRT_VOLT": 0.0, "BATT_FS_LOW_ACT": 1.0, "BATT_FS_CRT_ACT": 0.0,
         "FS_LONG_ACTN": 0.0, "FS_GCS_ENABL": 1.0}


def _daemon(state: Path, **cfg_kw: object) -> Daemon:
    cfg = DaemonConfig(connection="udpin:127.0.0.1:0", mission=MISSION, state_dir=state,
                       control_socket=state / "c.sock", **cfg_kw)  # type: ignore[arg-type]
    d = Daemon(cfg, load_mission(MISSION), read_mission_text(MISSION))
    d.link = _Link()  # type: ignore[assignment]
    d.mode, d.link_up = 15, True
    return d


def _answer(d: Daemon, values: dict[str, float], t_s: float = 0.0) -> None:
    for name, v in values.items():
        d._dispatch(ParamValue(t_s, name, v, 1, 1), 0.0)


def _sent(d: Daemon) -> list:
    codec = Codec(datagram=True)
    return [m for f in d.link.sent for m in codec.feed(f)]  # type: ignore[union-attr]


def _texts(d: Daemon) -> list[str]:
    """The STATUSTEXTs sent, their 50-byte chunks joined."""
    out: list[str] = []
    for m in _sent(d):
        if m.name == "STATUSTEXT":
            if m.get("chunk_seq") == 0:
                out.append("")
            out[-1] += str(m.get("text"))
    return out


def test_no_answer_flies_the_missions_own_limits_after_the_retries(tmp_path: Path) -> None:
    """An autopilot that answers nothing: every name asked READ_ATTEMPTS times, 1 s of
    vehicle time apart; then "no answer" is said and the mission is flown on its own
    limits (the take-over waited for the handshake: about 3 s)."""
    d = _daemon(tmp_path)
    _fly(d, 0.0, 8.0)
    reads = [m for m in _sent(d) if m.name == "PARAM_REQUEST_READ"]
    assert len(reads) == READ_ATTEMPTS * len(HANDSHAKE_PARAMS)
    assert {m.get("param_id") for m in reads} == set(HANDSHAKE_PARAMS)
    assert all(m.get("param_index") == -1 and m.get("target_component") == 1 for m in reads)
    st = d.status_dict()["autopilot"]
    assert st["params"] == "no answer"
    assert st["bank_limit_deg"] == d.mission.vehicle.bank_limit_deg
    assert any("no answer" in t for t in _texts(d))
    assert d.engine.active
    assert 2.9 <= d.engine._activated_t_s <= 3.5


def test_absent_parameters_are_not_an_error(tmp_path: Path) -> None:
    """A firmware without GUIDED_TIMEOUT (before ArduPilot pull request 31032): no answer
    for it (ArduPilot's param_io_timer sends none), absent after the retries, and the
    take-over goes on. The older names (ARSPD_FBW_MIN, …) are not waited for: their newer
    names answered."""
    d = _daemon(tmp_path)
    d.start_param_handshake()
    _answer(d, {k: v for k, v in NEWER.items() if k != "GUIDED_TIMEOUT"})
    _fly(d, 0.0, 6.0)
    st = d.status_dict()["autopilot"]
    assert st["params"] == "read"
    assert st["absent"] == ["GUIDED_TIMEOUT"]
    assert st["takeover_refused"] is None
    assert d.engine.active
    asked = [m.get("param_id") for m in _sent(d) if m.name == "PARAM_REQUEST_READ"]
    assert asked.count("GUIDED_TIMEOUT") == READ_ATTEMPTS
    assert asked.count("ROLL_LIMIT_DEG") == 1  # answered the first time: not asked again
    assert asked.count("ARSPD_FBW_MIN") == 1


def test_a_current_firmware_answering_everything_is_taken_over_at_once(
        tmp_path: Path) -> None:
    d = _daemon(tmp_path)
    d.start_param_handshake()
    _answer(d, NEWER)
    assert d.params.done
    _fly(d, 0.0, 1.0)
    assert d.engine.active
    assert d.engine._activated_t_s == 0.0


def test_unsafe_low_battery_failsafe_refuses_the_take_over(tmp_path: Path) -> None:
    """BATT_LOW_VOLT 15.5 V with BATT_FS_LOW_ACT 1 fires above the pack's voltage at the
    mission's reserve: the daemon does not take control, and says why naming both values;
    once the vehicle leaves GUIDED the parameters are read again."""
    d = _daemon(tmp_path)
    d.start_param_handshake()
    _answer(d, {**NEWER, "BATT_LOW_VOLT": 15.5})
    _fly(d, 0.0, 5.0)
    assert not d.engine.active
    assert d.setpoints == 0
    refused = d.status_dict()["autopilot"]["takeover_refused"]
    assert refused is not None
    assert "BATT_LOW_VOLT 15.5 V" in refused
    assert "BATT_FS_LOW_ACT 1 (RTL)" in refused
    rv = d.autopilot_review
    assert rv is not None
    (f,) = rv.unsafe
    assert f.mission_value is not None
    assert f"{f.mission_value:.2f} V" in refused
    said = [t for t in _texts(d) if t.startswith("emplan: take-over refused: BATT_LOW_VOLT")]
    assert said
    assert "15.5" in said[0]
    assert f"{f.mission_value:.2f} V" in said[0]  # both values, within STATUSTEXT's 200
    # out of GUIDED and back after fixing the parameter: read again, taken over
    d._dispatch(HeartbeatRecord(5.0, 1, 1, 1, 3, 129, 12, 4), 0.0)  # armed in LOITER
    assert d.takeover_refused is None
    _answer(d, NEWER, 5.0)
    _fly(d, 5.0, 3.0)
    assert d.engine.active


def _turning(d: Daemon, seconds: float) -> list[float]:
    """Flown heading south, away from the ellipse (the field asks for its full bank), in
    GUIDED: the rolls sent (degrees)."""
    o = d.mission.origin
    for k in range(int(seconds * 10)):
        t = k / 10.0
        if k % 10 == 0:
            d._dispatch(_hb(t, True), 0.0)
        d._dispatch(NavRecord(t, o.lat_deg + 0.001, o.lon_deg, o.alt_amsl_m + 80, 80.0,
                              -16.0, 0.0, 0.0), 0.0)
        d.clock.advance(t)
        d.nav_clock.advance(t)
        d.guidance_step(t)
    return [_roll(m) for m in _sent(d) if m.name == "SET_ATTITUDE_TARGET"]


def test_a_stricter_roll_limit_clamps_the_roll_command(tmp_path: Path) -> None:
    """ROLL_LIMIT_DEG 30 under the mission's 45°: the turn towards the ellipse that the
    guiding vector field commands at 45° with ArduPlane's default ROLL_LIMIT_DEG 45 is sent
    at 30°, and the mismatch is said naming both values."""
    rolls = {}
    for lim in (45.0, 30.0):
        d = _daemon(tmp_path / str(lim))
        d.start_param_handshake()
        _answer(d, {**NEWER, "ROLL_LIMIT_DEG": lim})
        rolls[lim] = _turning(d, 2.0)
        assert d.status_dict()["autopilot"]["bank_limit_deg"] == lim
    assert len(rolls[30.0]) == len(rolls[45.0]) == 20
    assert min(rolls[45.0]) == pytest.approx(-45.0)
    assert min(rolls[30.0]) == pytest.approx(-30.0)
    assert max(abs(r) for r in rolls[30.0]) <= 30.0 + 1e-6
    assert any("ROLL_LIMIT_DEG 30" in t and "45" in t for t in _texts(d))


@pytest.mark.parametrize(("guidance", "said"), [("roll", False), ("course", True)])
def test_fs_gcs_enabl_0_is_said_in_course_mode_only(tmp_path: Path, guidance: str,
                                                     said: bool) -> None:
    """ArduPlane's default FS_GCS_ENABL 0: in roll mode the daemon's death is recovered by
    the forced roll's GUIDED_TIMEOUT (a log line at INFO, no STATUSTEXT); in course mode the
    heading target has no timeout, and the daemon says it (a WARNING STATUSTEXT).
    docs/ardupilot.md rows: "GUIDED_TIMEOUT", "The heading target has no timeout",
    "Parameter handshake: the checks"."""
    d = _daemon(tmp_path, guidance=guidance)
    d.start_param_handshake()
    _answer(d, {**NEWER, "FS_GCS_ENABL": 0.0})
    rv = d.current_review()
    assert rv is not None
    (f,) = [f for f in rv.findings if f.param == "FS_GCS_ENABL"]
    assert f.severity.value == ("warning" if said else "info")
    assert any("FS_GCS_ENABL 0" in t for t in _texts(d)) is said
    assert d.status_dict()["autopilot"]["findings"] == (
        [{"param": "FS_GCS_ENABL", "severity": "warning", "text": f.message}] if said else [])


def _roll(m: object) -> float:
    w, x, y, z = m.get("q")  # type: ignore[attr-defined]
    return math.degrees(math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)))


def test_take_over_refused_when_the_vehicle_is_far_from_the_missions_origin(
        tmp_path: Path) -> None:
    """takeover_max_distance_m (default 5 km): a vehicle 6.7 km north of the origin is not
    taken over; the message gives the distance and both positions."""
    d = _daemon(tmp_path)
    d.start_param_handshake()
    _answer(d, NEWER)
    o = d.mission.origin
    d._dispatch(_hb(0.0, True), 0.0)
    d._dispatch(NavRecord(0.0, o.lat_deg + 0.06, o.lon_deg, o.alt_amsl_m + 80, 80.0, 16.0,
                          0.0, 0.0), 0.0)
    d.guidance_step(0.0)
    refused = d.takeover_refused
    assert refused is not None
    assert "6.7 km" in refused
    assert f"{o.lat_deg + 0.06:.5f}" in refused
    assert f"{o.lat_deg:.5f}, {o.lon_deg:.5f}" in refused
    assert not d.engine.active
    far = _daemon(tmp_path / "b", takeover_max_distance_m=10_000.0)
    far.start_param_handshake()
    _answer(far, NEWER)
    far._dispatch(_hb(0.0, True), 0.0)
    far._dispatch(NavRecord(0.0, o.lat_deg + 0.06, o.lon_deg, o.alt_amsl_m + 80, 80.0,
                            16.0, 0.0, 0.0), 0.0)
    far.guidance_step(0.0)
    assert far.takeover_refused is None
    assert far.engine.active

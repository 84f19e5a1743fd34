"""What ``check`` refuses, with the exact message it prints (issue 31, part 4).

Each case is a one-line edit of ``missions/agriculture-short.yaml`` (or of the daemon's
example config); the message is asserted whole: file, line, column, field and text."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from emplan_mav.core.mission import MissionError
from emplan_mav.shell.config import parse_config
from emplan_mav.shell.missionfile import load_mission

REPO = Path(__file__).resolve().parents[1]
SHORT = REPO / "missions" / "agriculture-short.yaml"


def _edited(tmp_path: Path, old: str, new: str, *, base: Path = SHORT) -> tuple[Path, int]:
    """``base`` with ``old`` replaced by ``new`` (once), and the 1-based line of ``new``."""
    text = base.read_text()
    assert text.count(old) == 1, old
    text = text.replace(old, new)
    path = tmp_path / base.name
    path.write_text(text)
    line = text[:text.index(new)].count("\n") + 1
    return path, line


def _error(path: Path) -> str:
    with pytest.raises(MissionError) as info:
        load_mission(path)
    return str(info.value)


def _check_stderr(path: Path) -> str:
    r = subprocess.run([sys.executable, "-m", "emplan_mav", "check", str(path)],
                       capture_output=True, text=True, cwd=REPO, timeout=120, check=False)
    assert r.returncode == 2, r.stdout
    return r.stderr


# ------------------------------------------------------------------ typos in optional keys

BATTERY_KEYS = ("capacity_mah, capacity_min_fraction, capacity_std_fraction, capacity_wh, "
                "cell_count, cutoff_v, equivalent_circuit, nominal_voltage_v, "
                "reserve_fraction, reserve_wh, smart_battery")


def test_an_optional_key_typo_gets_did_you_mean_and_every_valid_key(tmp_path: Path) -> None:
    path, line = _edited(tmp_path, "  capacity_std_fraction: 0.08", "  capacity_std_fracton: 0.08")
    msg = (f"{path}:{line}:3: battery.capacity_std_fracton: unknown key "
           f"'capacity_std_fracton' (did you mean 'capacity_std_fraction'? expected one of: "
           f"{BATTERY_KEYS})")
    assert _error(path) == msg
    assert _check_stderr(path) == f"error: {msg}\n"


def test_a_tunable_key_typo_lists_the_tunable_keys(tmp_path: Path) -> None:
    old = "b_m: {min: 140.0, max: 170.0, max_rate_per_s: 1.0, energy_w_per_unit: -0.02}"
    path, line = _edited(tmp_path, old, old.replace("per_unit", "per_units"))
    assert _error(path) == (
        f"{path}:{line}:58: paths.survey.tunable.b_m.energy_w_per_units: unknown key "
        "'energy_w_per_units' (did you mean 'energy_w_per_unit'? expected one of: "
        "energy_w_per_unit, max, max_rate_per_s, min)")


def test_a_reserve_typo_is_pointed_at_not_reported_as_a_missing_choice(tmp_path: Path) -> None:
    path, line = _edited(tmp_path, "  reserve_fraction: 0.20", "  reserve_fracton: 0.20")
    assert _error(path) == (f"{path}:{line}:3: battery.reserve_fracton: unknown key "
                            "'reserve_fracton' (did you mean 'reserve_fraction'?)")


def test_a_capacity_typo_is_pointed_at(tmp_path: Path) -> None:
    path, line = _edited(tmp_path, "  capacity_mah: 1600", "  capacity_mha: 1600")
    assert _error(path) == (f"{path}:{line}:3: battery.capacity_mha: unknown key "
                            "'capacity_mha' (did you mean 'capacity_mah'?)")


def test_a_stage_end_typo_is_pointed_at(tmp_path: Path) -> None:
    path, line = _edited(tmp_path, "end: {duration_s: 600}", "end: {duraton_s: 600}")
    assert _error(path) == (f"{path}:{line}:11: stages[0].end.duraton_s: unknown key "
                            "'duraton_s' (did you mean 'duration_s'?)")


def test_an_unknown_key_with_no_near_match_lists_the_valid_keys(tmp_path: Path) -> None:
    path, line = _edited(tmp_path, "  mass_kg: 2.5\n", "  mass_kg: 2.5\n  max_g: 3.0\n")
    assert _error(path) == (
        f"{path}:{line + 1}:3: vehicle.max_g: unknown key 'max_g' (expected one of: "
        "airspeed, airspeed_max_mps, airspeed_min_mps, airspeed_mps, altitude_max_m, "
        "altitude_min_m, bank_limit_deg, guidance, home, mass_kg)")


CONFIG = """\
connection: udpin:0.0.0.0:14550
mission: m.yaml
state_dir: state
"""


def test_config_typos_get_did_you_mean(tmp_path: Path) -> None:
    def err(text: str) -> str:
        with pytest.raises(MissionError) as info:
            parse_config(text, source="c.yaml", base_dir=tmp_path)
        return str(info.value)

    assert err(CONFIG.replace("connection", "conection")) == (
        "c.yaml:1:1: conection: unknown key 'conection' (did you mean 'connection'?)")
    assert err(CONFIG + "control_sockt: x.sock\n") == (
        "c.yaml:4:1: control_sockt: unknown key 'control_sockt' (did you mean "
        "'control_socket'? expected one of: autopilot, battery, checkpoint_period_s, "
        "component_id, connection, control_socket, guidance, link_timeout_s, mission, "
        "planner_deadline_s, policy, run_log, signing, sinks, state_dir, system_id, "
        "takeover_max_distance_m, tlog, vehicle_system_id)")
    assert err(CONFIG + "signing: {key_fle: k}\n") == (
        "c.yaml:4:11: signing.key_fle: unknown key 'key_fle' (did you mean 'key_file'?)")


# ------------------------------------------------------------------ a stage that never ends

LANDING_POINT = "point: {north_m: 250.0, east_m: 350.0}"


def test_a_reach_point_off_its_line_is_refused_with_both_figures(tmp_path: Path) -> None:
    """The approach runs east along north = 250 m; a point at north = 827 m is 577 m off it,
    and the engine ends a line stage only within LINE_PASS_WIDTH_M (100 m) of the line."""
    path, line = _edited(tmp_path, LANDING_POINT, "point: {north_m: 827.0, east_m: 350.0}")
    msg = (f"{path}:{line}:26: stages[1].end.reach.point: the reach point is 577 m off the "
           "line 'approach', but a line stage ends only within 100 m of its line "
           "(LINE_PASS_WIDTH_M) or within radius_m = 30 m of the point: this stage would "
           "never end")
    assert _error(path) == msg
    assert _check_stderr(path) == f"error: {msg}\n"


@pytest.mark.parametrize(("north_m", "radius_m", "refused"), [
    (349.0, 30.0, False), (351.0, 30.0, True), (400.0, 160.0, False), (400.0, 140.0, True)])
def test_the_line_refusal_is_at_the_pass_width_or_the_radius(
        tmp_path: Path, north_m: float, radius_m: float, refused: bool) -> None:
    old = f"end: {{reach: {{{LANDING_POINT}, radius_m: 30.0}}}}"
    new = f"end: {{reach: {{point: {{north_m: {north_m}, east_m: 350.0}}, radius_m: {radius_m}}}}}"
    path, _ = _edited(tmp_path, old, new)
    if refused:
        assert "this stage would never end" in _error(path)
    else:
        load_mission(path)


def test_a_reach_point_far_from_an_ellipse_at_every_size_is_refused(tmp_path: Path) -> None:
    """The survey ellipse (a 180-240 m, b 140-170 m, centred on the origin) passes no nearer
    than 2293 m to a point 2.5 km north; 150 m N, 100 m E lies on its smallest size
    (a = 180 m along the 30° axis) and stays valid."""
    text = SHORT.read_text().replace("path: approach", "path: survey")
    base = tmp_path / "src" / SHORT.name
    base.parent.mkdir()
    base.write_text(text)
    path, line = _edited(tmp_path, LANDING_POINT, "point: {north_m: 2500.0, east_m: 350.0}",
                         base=base)
    assert _error(path) == (
        f"{path}:{line}:26: stages[1].end.reach.point: the reach point is 2293 m from the "
        "ellipse 'survey' at any of its tunable sizes, but the stage ends only within "
        "radius_m = 30 m of the point: this stage would never end")
    path, _ = _edited(tmp_path, LANDING_POINT, "point: {north_m: 150.0, east_m: 100.0}",
                      base=base)
    load_mission(path)


def test_a_reach_point_inside_a_circle_at_every_radius_is_refused(tmp_path: Path) -> None:
    """search-and-relay's hold circle has radius 100 m about the origin: its centre is 100 m
    from the circle, beyond a 30 m reach radius; a point on the circle stays valid."""
    base = REPO / "missions" / "search-and-relay.yaml"
    old = "end: {laps: 3}"
    path, line = _edited(tmp_path, old, "end: {reach: {point: {north_m: 0, east_m: 0}}}",
                         base=base)
    assert _error(path) == (
        f"{path}:{line}:26: stages[1].end.reach.point: the reach point is 100 m from the "
        "circle 'home' (radius 100 m), but the stage ends only within radius_m = 30 m of the "
        "point: this stage would never end")
    path, _ = _edited(tmp_path, old, "end: {reach: {point: {north_m: 0, east_m: 100}}}",
                      base=base)
    load_mission(path)


# ------------------------------------------------------------------ battery unit slips


def test_a_capacity_in_wh_that_is_the_mah_figure_is_refused(tmp_path: Path) -> None:
    path, line = _edited(tmp_path, "capacity_mah: 1600", "capacity_wh: 6000")
    msg = (f"{path}:{line}:16: battery.capacity_wh: 6000 Wh is 2400 Wh per kg of the "
           "vehicle's 2.5 kg, more than any flight pack (bounds 2 to 500 Wh/kg, "
           "missions/README.md): is 6000 the mAh figure? capacity_mah: 6000 is 88.8 Wh at "
           "14.8 V")
    assert _error(path) == msg
    assert _check_stderr(path) == f"error: {msg}\n"


def test_a_capacity_in_mah_that_is_the_ah_figure_is_refused(tmp_path: Path) -> None:
    path, line = _edited(tmp_path, "capacity_mah: 1600", "capacity_mah: 6.0")
    assert _error(path) == (
        f"{path}:{line}:17: battery.capacity_mah: 6 mAh at 14.8 V is 0.0888 Wh, 0.0355 Wh "
        "per kg of the vehicle's 2.5 kg, less than any flight pack (bounds 2 to 500 Wh/kg, "
        "missions/README.md): is 6 the Ah figure? capacity_mah: 6000 is 88.8 Wh at 14.8 V")


def test_without_a_mass_the_endurance_names_the_slip(tmp_path: Path) -> None:
    """No vehicle mass, a flight power of 80 W (initial bias) + 4.8 W at 2 FPS: 6000 Wh
    would fly 56.6 h and 6 mAh 3 s."""
    text = SHORT.read_text().replace("  mass_kg: 2.5\n", "").replace(
        "initial: learn", "initial: {bias_w: 80}")
    base = tmp_path / "src" / SHORT.name
    base.parent.mkdir()
    base.write_text(text)
    path, line = _edited(tmp_path, "capacity_mah: 1600", "capacity_wh: 6000", base=base)
    assert _error(path) == (
        f"{path}:{line}:16: battery.capacity_wh: the pack lasts 56.6 h at minimum QoS (4800 "
        "Wh above the reserve at 84.8 W, the flight power guess and the least compute "
        "power), outside 1 min to 24 h (missions/README.md): is 6000 the mAh figure? "
        "capacity_mah: 6000 is 88.8 Wh at 14.8 V")
    path, line = _edited(tmp_path, "capacity_mah: 1600", "capacity_mah: 6.0", base=base)
    assert _error(path) == (
        f"{path}:{line}:17: battery.capacity_mah: the pack lasts 3 s at minimum QoS (0.071 "
        "Wh above the reserve at 84.8 W, the flight power guess and the least compute "
        "power), outside 1 min to 24 h (missions/README.md): is 6 the Ah figure? "
        "capacity_mah: 6000 is 88.8 Wh at 14.8 V")
    load_mission(base)  # 1600 mAh: 16.7 min


# ------------------------------------------------------------------ origin and vehicle home

HOME = "  mass_kg: 2.5\n  home: {lat_deg: 55.4725, lon_deg: 10.3240}\n"
ORIGIN = "origin: {lat_deg: 55.4720, lon_deg: 10.3250, alt_amsl_m: 20.0}"


def _check_stdout(path: Path) -> str:
    r = subprocess.run([sys.executable, "-m", "emplan_mav", "check", str(path)],
                       capture_output=True, text=True, cwd=REPO, timeout=120, check=False)
    assert r.returncode == 0, r.stderr
    return r.stdout


def test_an_origin_with_latitude_and_longitude_swapped_is_warned_of(tmp_path: Path) -> None:
    base = tmp_path / "src" / SHORT.name
    base.parent.mkdir()
    base.write_text(SHORT.read_text().replace("  mass_kg: 2.5\n", HOME))
    assert "warning: the origin" not in _check_stdout(base)  # 84 m from home
    path, _ = _edited(tmp_path, ORIGIN, ORIGIN.replace("55.4720", "X").replace(
        "10.3250", "55.4720").replace("X", "10.3250"), base=base)
    assert ("  warning: the origin (10.3250, 55.4720) is 6,366 km from the vehicle's home "
            "(55.4725, 10.3240, vehicle.home), more than 10 km; with its latitude and "
            "longitude swapped it would be 84 m from it: check origin.lat_deg and "
            "origin.lon_deg\n") in _check_stdout(path)


def test_an_origin_far_from_home_is_warned_of_without_a_swap_hint(tmp_path: Path) -> None:
    base = tmp_path / "src" / SHORT.name
    base.parent.mkdir()
    base.write_text(SHORT.read_text().replace("  mass_kg: 2.5\n", HOME))
    path, _ = _edited(tmp_path, ORIGIN, ORIGIN.replace("55.4720", "56.4720"), base=base)
    out = _check_stdout(path)
    assert ("  warning: the origin (56.4720, 10.3250) is 111 km from the vehicle's home "
            "(55.4725, 10.3240, vehicle.home), more than 10 km\n") in out
    assert "warning: the origin" not in _check_stdout(SHORT)  # no home: nothing to judge by

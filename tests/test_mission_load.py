"""Mission files: the examples load, the broken corpus is rejected with line and field."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
from mission_helpers import trusting_a_smart_battery

from emplan_mav.core.mission import MissionError, parse_mission
from emplan_mav.core.mission.model import EndKind, PathKind, PlannerMode, PublishKind
from emplan_mav.shell.missionfile import load_mission

REPO = Path(__file__).resolve().parents[1]
BAD = sorted((REPO / "tests" / "missions_bad").iterdir())
EXAMPLES = sorted((REPO / "missions").glob("*.yaml"))


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "emplan_mav", *args], capture_output=True,
                          text=True, cwd=REPO, timeout=120, check=False)


def test_examples_exist() -> None:
    names = {p.name for p in EXAMPLES}
    assert "agriculture.yaml" in names
    assert len(EXAMPLES) >= 2


@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: p.name)
def test_example_missions_load(path: Path) -> None:
    m = load_mission(path)
    assert m.schema == 1
    assert m.stages
    for st in m.stages:
        assert st.path in m.paths


def test_agriculture_content() -> None:
    m = load_mission(REPO / "missions" / "agriculture.yaml")
    assert m.battery.cell_count == 4
    assert m.battery.capacity_wh == pytest.approx(74.0)
    assert m.battery.reserve_wh == pytest.approx(0.2 * 74.0)
    assert m.vehicle.airspeed_mps == 16.0
    survey = m.paths[m.stages[0].path]
    assert survey.kind is PathKind.ELLIPSE
    assert m.paths[m.stages[-1].path].kind is PathKind.LINE
    fps = m.payload.nodes[0].qos[0]
    assert (fps.min, fps.max, fps.integer) == (2.0, 10.0, True)
    assert m.payload.nodes[0].publish.kind is PublishKind.MAVLINK_PARAM
    assert m.objective.mode is PlannerMode.FINISH_MISSION
    # per-stage bounds override the global ones (draft eq. 14)
    assert m.bound(m.stages[1], "detector.fps").max == 4.0
    assert m.bound(m.stages[0], "detector.fps").max == 10.0
    assert m.stages[1].end.kind is EndKind.REACH


def test_two_node_example() -> None:
    m = load_mission(REPO / "missions" / "search-and-relay.yaml")
    assert len(m.payload.nodes) == 2
    assert m.payload.power_table.values_array().shape == (4, 3, 2)
    assert {n.publish.kind for n in m.payload.nodes} == {PublishKind.MAVLINK_PARAM,
                                                         PublishKind.UDP_JSON}
    # the search circle's centre was given in lat/lon: about 220 m N, 310 m E of the origin
    c = m.paths["search"].centre
    assert 200 < c.north_m < 245
    assert 290 < c.east_m < 340


def test_mission_values_are_frozen() -> None:
    m = load_mission(REPO / "missions" / "agriculture.yaml")
    with pytest.raises(AttributeError):
        m.vehicle.airspeed_mps = 30.0  # type: ignore[misc]


def _expectations(path: Path) -> tuple[int, str | None, str | None]:
    """(line of the ``#<-- ERROR`` marker or 1, expected field, expected message)."""
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        return 1, None, "not a UTF-8 text file"
    line = 1
    for i, ln in enumerate(text.splitlines(), start=1):
        if "#<-- ERROR" in ln:
            line = i
    field = re.search(r"^# expect-field: (.+)$", text, re.M)
    msg = re.search(r"^# expect-message: (.+)$", text, re.M)
    return line, field and field.group(1), msg and msg.group(1)


@pytest.mark.parametrize("path", BAD, ids=lambda p: p.name)
def test_broken_mission_rejected_with_line_and_field(path: Path) -> None:
    line, field, message = _expectations(path)
    with pytest.raises(MissionError) as info:
        load_mission(path)
    err = info.value
    assert err.source == str(path)
    assert err.line == line, str(err)
    if field is not None:
        assert err.field == field, str(err)
        assert f" {field}:" in str(err)
    if message is not None:
        assert message in str(err), str(err)
    assert str(err).startswith(f"{path}:{line}")


def test_cli_check_examples_pass() -> None:
    r = _cli("check", *map(str, EXAMPLES))
    assert r.returncode == 0, r.stderr
    assert "agriculture-survey" in r.stdout
    assert "at minimum QoS" in r.stdout


def test_cli_check_json() -> None:
    r = _cli("check", "--json", str(REPO / "missions" / "agriculture.yaml"))
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    s = doc["missions"][0]["summary"]
    assert s["compute_power_min_w"] == pytest.approx(4.8)
    assert s["compute_power_max_w"] == pytest.approx(9.8)
    assert s["endurance_min_qos_s"] > s["endurance_max_qos_s"] > 0
    # 1.645 · 5 % · 74 Wh kept for the capacity; 30.7 min still fit after it
    assert s["capacity_margin_wh"] == pytest.approx(1.6449 * 0.05 * 74.0, rel=1e-3)
    assert s["planned_duration_s"] < s["endurance_min_qos_robust_s"] < s["endurance_min_qos_s"]
    assert s["least_energy_wh"] < s["usable_energy_wh"] - s["capacity_margin_wh"]
    # the least-energy plan holds each stage's own minimum (the search's frame rate >= 5)
    r = _cli("check", "--json", str(REPO / "missions" / "search-and-relay.yaml"))
    s = json.loads(r.stdout)["missions"][0]["summary"]
    global_min_wh = s["planned_duration_s"] * (s["flight_power_w"] + s["compute_power_min_w"])
    assert s["least_energy_wh"] > global_min_wh / 3600.0 + 1.0


def test_cli_check_warns_when_the_robust_margin_does_not_fit() -> None:
    """agriculture-short declares its packs to ±8 % and plans at 0.99: the 4.4 Wh the planner
    keeps for that leaves less endurance at minimum QoS than the survey needs (the campaign
    cuts it)."""
    tight = _cli("check", str(REPO / "missions" / "agriculture-short.yaml"))
    assert tight.returncode == 0, tight.stderr
    assert "warning: at its confidence the planner keeps 4.4 Wh" in tight.stdout
    roomy = _cli("check", str(REPO / "missions" / "agriculture.yaml"))
    assert roomy.returncode == 0, roomy.stderr
    assert "warning: at its confidence" not in roomy.stdout
    assert "smart battery" not in tight.stdout


def test_cli_check_shows_the_margin_a_smart_battery_leaves(tmp_path: Path) -> None:
    """The same mission on a smart battery trusted to ±2 %: until it reports, the label's
    8 % stands (the warning), and once it has, the capacity's σ is the two combined,
    (0.08⁻² + 0.02⁻²)^(-1/2) = 1.94 %: 2.326 · 1.94 % · 23.7 Wh = 1.1 Wh, and the plan fits."""
    path = trusting_a_smart_battery(tmp_path / "smart.yaml")
    r = _cli("check", str(path))
    assert r.returncode == 0, r.stderr
    assert "warning: at its confidence the planner keeps 4.4 Wh" in r.stdout
    assert "(once the smart battery reports, the margin is 1.1 Wh: the plan fits)" in r.stdout
    s = json.loads(_cli("check", "--json", str(path)).stdout)["missions"][0]["summary"]
    assert s["capacity_margin_smart_wh"] == pytest.approx(
        2.3263 * (0.08**-2 + 0.02**-2) ** -0.5 * s["usable_energy_wh"] / 0.8, rel=1e-3)


@pytest.mark.parametrize("path", BAD, ids=lambda p: p.name)
def test_cli_check_broken_exit_2(path: Path) -> None:
    line, field, _ = _expectations(path)
    r = _cli("check", str(path))
    assert r.returncode == 2
    assert f"{path}:{line}" in r.stderr
    if field is not None:
        assert field in r.stderr


def test_broken_among_good_still_exit_2() -> None:
    r = _cli("check", str(EXAMPLES[0]), str(BAD[0]))
    assert r.returncode == 2
    assert EXAMPLES[0].name in r.stdout


def test_inline_text_without_file_access_rejects_csv_table() -> None:
    text = (REPO / "missions" / "agriculture.yaml").read_text()
    text = text.replace(
        "    axes: [[2, 4, 6, 8, 10]]\n    power_w: [4.80, 5.90, 7.10, 8.40, 9.80]\n",
        "    powprofiler_csv: table.csv\n")
    with pytest.raises(MissionError, match="cannot be read here"):
        parse_mission(text, source="upload")


def test_powprofiler_csv_table(tmp_path: Path) -> None:
    text = (REPO / "missions" / "agriculture.yaml").read_text()
    text = text.replace(
        "    axes: [[2, 4, 6, 8, 10]]\n    power_w: [4.80, 5.90, 7.10, 8.40, 9.80]\n",
        "    powprofiler_csv: table.csv\n")
    (tmp_path / "m.yaml").write_text(text)
    (tmp_path / "table.csv").write_text("2,4.8\n4,5.9\n6,7.1\n8,8.4\n10,9.8\n")
    m = load_mission(tmp_path / "m.yaml")
    assert m.payload.power_table.axes == ((2.0, 4.0, 6.0, 8.0, 10.0),)
    assert m.payload.power_table.values_w[-1] == pytest.approx(9.8)
    (tmp_path / "table.csv").write_text("2,4.8\n4,five\n")
    with pytest.raises(MissionError, match=r"table\.csv"):
        load_mission(tmp_path / "m.yaml")


def test_airspeed_tunable_and_identification_manoeuvre_load() -> None:
    """The vehicle's airspeed tunable, a stage's own, and the identification manoeuvre the
    stage permits (missions/README.md, "Airspeed")."""
    text = (REPO / "missions" / "agriculture-short.yaml").read_text(encoding="utf-8")
    text = text.replace(
        "  airspeed_max_mps: 22.0\n",
        "  airspeed_max_mps: 22.0\n"
        "  airspeed: {min: 13.0, max: 20.0, max_rate_mps_per_s: 0.5}\n", 1)
    text = text.replace(
        "    end: {duration_s: 600}\n",
        "    end: {duration_s: 600}\n"
        "    airspeed: {min: 14.0, max: 19.0, max_rate_mps_per_s: 1.0, value_weight: 0.2}\n"
        "    identify_airspeed: {speeds_mps: [14, 16, 19], dwell_s: 60, settle_s: 20}\n", 1)
    m = parse_mission(text, source="airspeed.yaml")
    assert m.vehicle.airspeed is not None
    assert (m.vehicle.airspeed.min_mps, m.vehicle.airspeed.max_mps) == (13.0, 20.0)
    assert m.vehicle.airspeed.value_weight is None
    survey, landing = m.stages
    own = m.airspeed_tunable(survey)
    assert own is not None
    assert (own.min_mps, own.max_mps, own.max_rate_mps_per_s, own.value_weight) == (
        14.0, 19.0, 1.0, 0.2)
    assert m.airspeed_tunable(landing) is m.vehicle.airspeed
    ident = survey.identify_airspeed
    assert ident is not None
    assert (ident.speeds_mps, ident.dwell_s, ident.settle_s, ident.duration_s) == (
        (14.0, 16.0, 19.0), 60.0, 20.0, 180.0)
    assert landing.identify_airspeed is None

"""The mission's ``paparazzi:`` section and ``emplan-mav check`` on a Paparazzi mission.

docs/paparazzi.md rows: "The lookup" (alpha and 16-character names refused), "Not on a
fixed-wing" (the centre refused: no waypoint write), "SCRIPT_ITEM" (a stage without a block
refused); and "Which parameters cannot be written over MAVLink, and why".
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from emplan_mav.core.mission import MissionError, parse_mission
from emplan_mav.core.mission.parse_paparazzi import GVF_ELLIPSE_NAMES, blocked_by
from emplan_mav.shell.config import parse_config

REPO = Path(__file__).resolve().parents[1]
MISSION = REPO / "missions" / "agriculture-paparazzi.yaml"
TEXT = MISSION.read_text()
SETTINGS = """  settings:  # the defaults, written out
    survey.a_m: gvf_ell_par_a
    survey.b_m: gvf_ell_par_b
"""


def _err(text: str) -> MissionError:
    with pytest.raises(MissionError) as info:
        parse_mission(text, source="m.yaml")
    return info.value


def _check(tmp_path: Path, text: str) -> subprocess.CompletedProcess[str]:
    p = tmp_path / "m.yaml"
    p.write_text(text)
    return subprocess.run([sys.executable, "-m", "emplan_mav", "check", str(p)],
                          capture_output=True, text=True, cwd=REPO, timeout=120, check=False)


def test_the_mission_parses_with_its_section() -> None:
    m = parse_mission(TEXT, source=str(MISSION))
    pz = m.paparazzi
    assert pz is not None
    assert {k: (b.name, b.index) for k, b in pz.blocks.items()} == {
        "survey": ("survey", 3), "landing": ("land", 4)}
    assert pz.settings == {"survey.a_m": "gvf_ell_par_a", "survey.b_m": "gvf_ell_par_b"}
    assert pz.centres == {"survey": "SURVEY"}
    # agriculture-short's content: the same paths and stages
    short = parse_mission((REPO / "missions" / "agriculture-short.yaml").read_text())
    assert m.paths == short.paths
    assert m.stages == short.stages
    assert short.paparazzi is None


def test_settings_default_to_the_gvf_modules() -> None:
    m = parse_mission(TEXT.replace(SETTINGS, ""))
    assert m.paparazzi is not None
    assert m.paparazzi.settings == {"survey.a_m": "gvf_ell_par_a",
                                    "survey.b_m": "gvf_ell_par_b"}


def test_alpha_is_refused_with_the_lookup_reason() -> None:
    """docs/paparazzi.md row: The lookup. gvf_ell_par_a comes first and is a prefix."""
    e = _err(TEXT.replace("survey.b_m: gvf_ell_par_b", "survey.b_m: gvf_ell_par_alp"))
    assert e.field == "paparazzi.settings.survey.b_m"
    assert e.line is not None
    assert "earlier setting 'gvf_ell_par_a'" in e.message
    assert "dropped unanswered" in e.message
    e = _err(TEXT.replace("survey.b_m: gvf_ell_par_b", "survey.rotation_deg: gvf_ell_par_alp"))
    assert e.field == "paparazzi.settings.survey.rotation_deg"
    assert "alpha (gvf_ell_par_alp)" in e.message
    assert "gvf_ell_par_a" in e.message


def test_the_centre_is_refused_and_its_waypoint_required() -> None:
    """docs/paparazzi.md row: Not on a fixed-wing (MISSION_ITEM* only #ifndef AP)."""
    e = _err(TEXT.replace("survey.b_m: gvf_ell_par_b", "survey.centre: WP_SURVEY"))
    assert e.field == "paparazzi.settings.survey.centre"
    assert "#ifndef AP" in e.message
    assert "waypoint" in e.message
    e = _err(TEXT.replace("    survey: SURVEY\n", "    {}\n").replace(
        "  centres:\n    {}", "  centres: {}"))
    assert e.field == "paparazzi.centres"
    assert "no centre waypoint" in e.message


def test_a_stage_without_a_block_is_refused() -> None:
    """docs/paparazzi.md row: SCRIPT_ITEM (the daemon switches blocks by index)."""
    e = _err(TEXT.replace("    landing: {name: land, index: 4}\n", ""))
    assert e.field == "paparazzi.blocks"
    assert "'landing' has no flight-plan block" in e.message
    e = _err(TEXT.replace("landing: {name: land, index: 4}", "landing: {}"))
    assert e.field == "paparazzi.blocks.landing"
    assert "'name', 'index' or both" in e.message
    e = _err(TEXT.replace("landing: {name: land, index: 4}", "landng: {index: 4}"))
    assert "unknown stage 'landng'" in e.message


def test_sixteen_characters_and_unmapped_tunables_are_refused() -> None:
    e = _err(TEXT.replace("survey.b_m: gvf_ell_par_b", "survey.b_m: v_ctl_aut_thr_cr"))
    assert "16 characters is never found" in e.message
    # an altitude tunable has no default setting: it must be given one
    text = TEXT.replace("    altitude_m: 80.0\n    tunable:\n",
                        "    altitude_m: 80.0\n    tunable:\n"
                        "      altitude_m: {min: 60.0, max: 100.0, max_rate_per_s: 1.0}\n")
    e = _err(text)
    assert "tunable survey.altitude_m has no autopilot setting" in e.message
    e = _err(TEXT.replace("survey.b_m: gvf_ell_par_b", "survey.b_m: gvf_ell_par_a"))
    assert "both written to 'gvf_ell_par_a'" in e.message


def test_blocked_by_is_the_modules_lookup() -> None:
    """docs/paparazzi.md row: The lookup (an earlier proper prefix; 16 characters)."""
    names = GVF_ELLIPSE_NAMES
    assert blocked_by("gvf_ell_par_alp", names[:names.index("gvf_ell_par_alp")]) is not None
    assert blocked_by("gvf_ell_par_a", names[:names.index("gvf_ell_par_a")]) is None
    assert blocked_by("gvf_ell_par_b", names[:names.index("gvf_ell_par_b")]) is None
    assert blocked_by("x" * 16, ()) is not None
    assert blocked_by("x" * 15, ()) is None


def test_check_refuses_with_the_reason(tmp_path: Path) -> None:
    r = _check(tmp_path, TEXT.replace("survey.b_m: gvf_ell_par_b",
                                      "survey.b_m: gvf_ell_par_alp"))
    assert r.returncode == 2
    assert "m.yaml:" in r.stderr
    assert "paparazzi.settings.survey.b_m" in r.stderr
    assert "gvf_ell_par_a" in r.stderr
    r = _check(tmp_path, TEXT)
    assert r.returncode == 0, r.stderr
    assert ("paparazzi: blocks survey -> survey/3, landing -> land/4; settings survey.a_m "
            "-> gvf_ell_par_a, survey.b_m -> gvf_ell_par_b; centres survey at waypoint "
            "SURVEY (fixed by the flight plan)") in r.stdout
    p = tmp_path / "m.yaml"
    r = subprocess.run([sys.executable, "-m", "emplan_mav", "check", "--json", str(p)],
                       capture_output=True, text=True, cwd=REPO, timeout=120, check=False)
    d = json.loads(r.stdout)["missions"][0]
    assert d["paparazzi"]["blocks"]["landing"] == {"name": "land", "index": 4}


def test_config_autopilot(tmp_path: Path) -> None:
    base = "connection: udpin:127.0.0.1:14550\nmission: m.yaml\nstate_dir: s\n"
    assert parse_config(base, base_dir=tmp_path).autopilot == "ardupilot"
    cfg = parse_config(base + "autopilot: paparazzi\n", base_dir=tmp_path)
    assert cfg.autopilot == "paparazzi"
    with pytest.raises(MissionError) as info:
        parse_config(base + "autopilot: px4\n", source="c.yaml", base_dir=tmp_path)
    assert info.value.field == "autopilot"

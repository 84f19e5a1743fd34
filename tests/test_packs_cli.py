"""``emplan-mav packs`` and ``emplan-mav check --pack`` (issue 30) on a logbook made here."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from emplan_mav.cli import main
from emplan_mav.core.energy.pack_logbook import AgeingModel, FlightSummary, record_flight
from emplan_mav.shell import logbook_file

REPO = Path(__file__).resolve().parents[1]
MISSION = REPO / "missions" / "agriculture.yaml"  # 5000 mAh


def _state(tmp_path: Path) -> Path:
    recs = {}
    for pid, g in (("B07", 0.92), ("B08", 1.04)):
        rec = None
        for k in range(2):
            rec = record_flight(rec, pid, FlightSummary(
                f"2026122{k}T1000Z", "agriculture-survey", 1.8e9 + k, g, 0.015, 0.06, 0.006,
                50.0, 0.3, 0.02, 16.7), 1.8e9 + k)
        assert rec is not None
        recs[pid] = rec
    logbook_file.save(logbook_file.logbook_path(tmp_path), recs)
    return tmp_path


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    rc = main(list(argv))
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_list_and_show(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    sd = str(_state(tmp_path))
    rc, out, _ = _run(capsys, "packs", "--state-dir", sd, "list")
    assert rc == 0
    lines = out.splitlines()
    assert lines[0].split()[:2] == ["pack", "capacity"]
    assert lines[1].startswith("B07")
    assert "92.0 %" in lines[1]
    assert lines[2].startswith("B08")
    assert "104.0 %" in lines[2]
    rc, out, _ = _run(capsys, "packs", "--state-dir", sd, "--json", "list")
    body = json.loads(out)
    assert [p["id"] for p in body["packs"]] == ["B07", "B08"]
    assert body["packs"][0]["cycles"] == 2
    assert body["packs"][0]["prior_now"]["capacity_factor_std"] > 0.015
    rc, out, _ = _run(capsys, "packs", "--state-dir", sd, "show", "B07")
    assert rc == 0
    assert "2 cycles" in out
    assert "20261221T1000Z" in out
    assert "16.70" in out
    rc, _, err = _run(capsys, "packs", "--state-dir", sd, "show", "B99")
    assert rc == 2
    assert "'B99' is not in" in err


def test_charged_and_forget(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    sd = str(_state(tmp_path))
    # the last flight ended at 30 %: 0.7 × 0.95 × 5000 mAh put back says g ≈ 0.95
    rc, out, err = _run(capsys, "packs", "--state-dir", sd, "--json", "charged", "B07",
                        "--mah", "3325", "--mission", str(MISSION))
    assert rc == 0, err
    body = json.loads(out)
    assert body["before"]["capacity_factor"] == 0.92
    assert 0.92 < body["pack"]["capacity_factor"] < 0.95
    assert body["pack"]["capacity_factor_std"] < 0.015
    rc, _, err = _run(capsys, "packs", "--state-dir", sd, "charged", "B07", "--mah", "3325",
                      "--mission", str(MISSION))
    assert rc == 2
    assert "already recorded" in err
    rc, out, _ = _run(capsys, "packs", "--state-dir", sd, "forget", "B08")
    assert rc == 0
    assert set(logbook_file.load(logbook_file.logbook_path(tmp_path))) == {"B07"}


def test_a_damaged_logbook_is_refused_with_its_field(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = logbook_file.logbook_path(_state(tmp_path))
    path.write_text(path.read_text().replace('"cycles": 2', '"cycles": "two"', 1))
    rc, _, err = _run(capsys, "packs", "--state-dir", str(tmp_path), "list")
    assert rc == 2
    assert str(path) in err
    assert "field packs.B07.cycles" in err


def test_check_plans_on_the_pack_figure(tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    sd = str(_state(tmp_path))
    rc, out, _ = _run(capsys, "check", "--json", str(MISSION))
    label = json.loads(out)["missions"][0]["summary"]
    rc, out, err = _run(capsys, "check", "--json", "--pack", "B07", "--state-dir", sd,
                        str(MISSION))
    assert rc == 0, err
    m = json.loads(out)["missions"][0]
    # the logbook's 92 % less the stated fade of one cycle (one flight fits no fade)
    assert m["pack"]["capacity_factor"] == pytest.approx(0.92 - AgeingModel().fade_per_cycle)
    packed = m["summary"]
    assert packed["usable_energy_wh"] < label["usable_energy_wh"]
    # the logbook knows the pack better than the label: less margin for its doubt
    assert packed["capacity_margin_wh"] < label["capacity_margin_wh"]
    rc, out, _ = _run(capsys, "check", "--pack", "B07", "--state-dir", sd, str(MISSION))
    assert "pack B07: capacity 92.0 % of the label" in out  # 91.95 %
    rc, _, err = _run(capsys, "check", "--pack", "B99", "--state-dir", sd, str(MISSION))
    assert rc == 2
    assert "'B99' is not in" in err


def test_sim_carries_the_logbook_and_refuses_half_a_pack(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``emplan-mav sim --pack-id ID --logbook FILE``: the logbook goes into the flight's
    state directory and comes back as the flight left it; one flag without the other, or a
    damaged logbook, is refused before anything flies."""
    from emplan_mav.lab import simrun

    book = tmp_path / "book.json"
    recs = logbook_file.load(logbook_file.logbook_path(_state(tmp_path)))
    logbook_file.save(book, recs)
    state = tmp_path / "flight" / "state"
    simrun._logbook_in(book, state)
    assert logbook_file.load(state / "packs.json") == recs
    logbook_file.save(state / "packs.json", {"B07": recs["B07"]})  # as a flight may leave it
    simrun._logbook_out(state, book)
    assert set(logbook_file.load(book)) == {"B07"}
    rc, _, err = _run(capsys, "sim", str(MISSION), "--pack-id", "B07", "--out",
                      str(tmp_path / "r1"))
    assert rc == 2
    assert "--pack-id and --logbook go together" in err
    book.write_text("{")
    rc, _, err = _run(capsys, "sim", str(MISSION), "--pack-id", "B07", "--logbook",
                      str(book), "--out", str(tmp_path / "r2"))
    assert rc == 2
    assert "line 1" in err

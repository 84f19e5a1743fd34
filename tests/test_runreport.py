"""The flight report's yardsticks on synthetic logs: the oracle and the reserve check use
the energy the pack can still deliver above the cutoff (``usable_wh``)."""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from emplan_mav.core.mission.derived import summarize
from emplan_mav.lab.campaign import configure, run_specs
from emplan_mav.lab.runreport import FlightLogs, flight_figures, oracle_value
from emplan_mav.lab.simrun import RunFolderError, claim_run_folder
from emplan_mav.shell.missionfile import load_mission

REPO = Path(__file__).resolve().parents[1]
MISSION = REPO / "missions" / "agriculture-short.yaml"
FLIGHT_W = 95.0


def _write(path: Path, rows: list[dict[str, float | str]]) -> None:
    with path.open("w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def _logs(folder: Path, usable_start_wh: float, remaining_start_wh: float,
          cut_at_s: float | None = None, stall_at_s: float | None = None,
          stall_s: int = 5) -> FlightLogs:
    """A flight at a steady 95 W (+ 8 W payload) over the mission's planned time; the
    usable energy falls with the energy drawn. With ``cut_at_s`` the survey is cut there
    and the landing glided at 10 W. The roll setpoints are 0.15 s old, except for
    ``stall_s`` from ``stall_at_s``, when the daemon falls behind and they age to 2 s."""
    mission = load_mission(MISSION)
    end_s = summarize(mission).planned_duration_s + 30.0
    folder.mkdir(parents=True)
    o = mission.origin
    truth, run = [], []
    drawn_wh = 0.0
    for k in range(int(end_s) + 1):
        cut = cut_at_s is not None and k >= cut_at_s
        flight_w = 10.0 if cut else FLIGHT_W
        drawn_wh += 0.0 if k == 0 else (flight_w + 8.0) / 3600.0
        truth.append({"t_s": float(k), "mode": "GUIDED", "lat_deg": o.lat_deg,
                      "lon_deg": o.lon_deg, "alt_m": o.alt_amsl_m + 80.0, "rel_alt_m": 80.0,
                      "power_w": flight_w + 8.0, "payload_w": 8.0,
                      "energy_j": 3600.0 * drawn_wh,
                      "remaining_wh": remaining_start_wh - drawn_wh,
                      "usable_wh": usable_start_wh - drawn_wh,
                      "setpoint_age_s": (2.0 if stall_at_s is not None
                                         and stall_at_s <= k < stall_at_s + stall_s
                                         else 0.15)})
        run.append({"t_s": float(k), "stage": mission.stages[1 if cut else 0].name,
                    "active": 1.0 if k < end_s - 30.0 else 0.0, "complete": 1.0,
                    "stages_cut": 0.0, "crosstrack_m": 0.5, "predicted_60s_j": "nan"})
    _write(folder / "truth.csv", truth)
    _write(folder / "run.csv", run)
    return FlightLogs("mpc", folder, 0, 0)


def test_reserve_is_checked_on_usable_energy_not_open_circuit(tmp_path: Path) -> None:
    mission = load_mission(MISSION)
    need_wh = summarize(mission).planned_duration_s * (FLIGHT_W + 8.0) / 3600.0
    # the open-circuit energy would keep the reserve, the usable energy does not
    reserve = mission.battery.reserve_wh
    logs = _logs(tmp_path / "f", reserve + need_wh - 0.5, reserve + need_wh + 2.0)
    fig = flight_figures(mission, logs)
    assert fig["reserve_left_wh"] < reserve
    assert fig["reserve_violated"] is True


def test_oracle_that_cannot_keep_the_reserve_stops_when_it_is_reached(tmp_path: Path) -> None:
    """When not even the least-energy plan fits, the clairvoyant yardstick flies it only
    until the reserve is reached: its value grows with the energy, from 0 at the reserve."""
    mission = load_mission(MISSION)
    need_wh = summarize(mission).planned_duration_s * FLIGHT_W / 3600.0  # < least energy
    reserve = mission.battery.reserve_wh
    values = []
    for k, frac in enumerate((0.0, 0.4, 0.8)):
        logs = _logs(tmp_path / f"f{k}", reserve + frac * need_wh, 100.0)
        values.append(oracle_value(mission, logs))
    assert values[0] == 0.0
    assert values[1] is not None
    assert values[2] is not None
    assert 0.0 < values[1] < values[2]
    assert values[1] == pytest.approx(0.5 * values[2], rel=0.15)
    ample = oracle_value(mission, _logs(tmp_path / "ample", reserve + 2.0 * need_wh, 100.0))
    assert ample is not None
    assert ample > values[2]


def test_oracle_is_not_flattered_by_a_cut_flights_landing(tmp_path: Path) -> None:
    """The oracle takes its future flight power from the flight it scores; after a stage
    cut that flight glided down at 10 W, which must not make the rest of the survey look
    cheap: the oracle is the same as for the flight that flew the whole survey."""
    mission = load_mission(MISSION)
    need_wh = summarize(mission).planned_duration_s * (FLIGHT_W + 8.0) / 3600.0
    usable = mission.battery.reserve_wh + 0.9 * need_wh  # tight: not every QoS at maximum
    whole = oracle_value(mission, _logs(tmp_path / "whole", usable, 100.0))
    cut = oracle_value(mission, _logs(tmp_path / "cut", usable, 100.0, cut_at_s=300.0))
    assert whole is not None
    assert cut is not None
    assert cut == pytest.approx(whole, abs=0.01)


def test_campaign_table_counts_crashes_and_sets_infeasible_runs_apart() -> None:
    from emplan_mav.lab.campaign import tabulate

    runs = [
        {"scenario": "x.yaml", "seed": 1, "crashed": False, "completed": True,
         "value_ratio": 0.9, "oracle_completes": True, "reserve_violated": False,
         "crosstrack_rms_m": 0.5},
        {"scenario": "x.yaml", "seed": 2, "crashed": False, "completed": False,
         "value_ratio": 1.2, "oracle_completes": False, "reserve_violated": False,
         "crosstrack_rms_m": 1.5},
        {"scenario": "x.yaml", "seed": 4, "crashed": False, "completed": True,
         "value_ratio": 0.5, "oracle_completes": True, "reserve_violated": True,
         "crosstrack_rms_m": 0.7},
        {"crashed": True, "scenario": "x.yaml", "seed": 3, "error": "exit 1"},
    ]
    t = tabulate(runs)
    assert (t["runs"], t["crashed"]) == (4, 1)
    assert t["completion_rate"] == pytest.approx(0.5)
    assert t["reserve_violations"] == 1
    assert t["value_ratio_median"] == pytest.approx(0.9)
    assert t["oracle_completes"] == 2
    assert t["value_ratio_median_where_oracle_completes"] == pytest.approx(0.7)
    assert t["value_ratio_worst_where_oracle_completes"] == pytest.approx(0.5)
    assert t["crashes"] == [{"scenario": "x.yaml", "seed": 3, "error": "exit 1"}]
    assert t["baselines"] == {}


def test_campaign_table_gives_each_baseline_its_own_figures() -> None:
    from emplan_mav.lab.campaign import tabulate

    def run(static: dict[str, Any], greedy: dict[str, Any] | None = None) -> dict[str, Any]:
        b = {"static": static} | ({} if greedy is None else {"greedy": greedy})
        return {"scenario": "x.yaml", "seed": 1 if greedy else 2, "crashed": False,
                "completed": False, "value_ratio": 0.5, "reserve_violated": False,
                "flight_time_s": 540.0, "baselines": b}

    t = tabulate([
        run({"completed": True, "reserve_violated": True, "value_ratio": 0.9,
             "flight_time_s": 600.0},
            {"completed": True, "reserve_violated": False, "value_ratio": 0.7}),
        run({"completed": True, "reserve_violated": False, "value_ratio": 0.8,
             "flight_time_s": 660.0}),
        {"crashed": True, "scenario": "x.yaml", "seed": 3, "error": "exit 1"},
    ])
    assert t["reserve_violations"] == 0
    assert t["baselines"]["static"] == pytest.approx({
        "runs": 2, "completion_rate": 1.0, "reserve_violations": 1, "value_ratio_median": 0.85,
        "value_ratio_worst": 0.8, "value_ratio_matched_median": None,
        "value_ratio_matched_worst": None})
    assert t["baselines"]["greedy"]["runs"] == 1
    assert t["baselines"]["greedy"]["reserve_violations"] == 0
    assert t["extension_vs_static_min_median"] == pytest.approx(-1.5)


def _flown(scenario: str, seed: int, *, left_wh: float, ratio: float | None,
           completed: bool = True, mission: str = "agriculture-short") -> dict[str, Any]:
    """A run record as ``run_one`` returns it (the summary's figures that the table reads)."""
    return {"scenario": f"/abs/sim/scenarios/{scenario}.yaml", "seed": seed,
            "out_dir": f"/abs/runs/{scenario}-seed{seed}", "crashed": False, "exit": 0,
            "mission": mission, "completed": completed, "reserve_left_wh": left_wh,
            "reserve_required_wh": 4.74, "reserve_violated": left_wh < 4.74,
            "value_ratio": ratio, "value_ratio_matched": None if ratio is None else ratio + 0.1,
            "oracle_completes": True, "crosstrack_rms_m": 0.5}


def test_campaign_table_gives_each_scenario_its_own_figures() -> None:
    """What every campaign's closing note needs: the planner's figures scenario by scenario,
    with how close each came to the reserve (negative: into it)."""
    from emplan_mav.lab.campaign import tabulate

    t = tabulate([
        _flown("calm", 1, left_wh=6.4, ratio=0.46, completed=False),
        _flown("calm", 2, left_wh=6.0, ratio=0.50),
        _flown("w8", 1, left_wh=4.5, ratio=1.1),
        {"crashed": True, "scenario": "/abs/sim/scenarios/w8.yaml", "seed": 2,
         "error": "timed out"},
    ])
    calm, w8 = t["scenarios"]["calm"], t["scenarios"]["w8"]
    assert list(t["scenarios"]) == ["calm", "w8"]
    assert calm == pytest.approx({
        "runs": 2, "crashed": 0, "completion_rate": 0.5, "reserve_violations": 0,
        "value_ratio_median": 0.48, "value_ratio_worst": 0.46,
        "value_ratio_matched_median": 0.58, "value_ratio_matched_worst": 0.56,
        "reserve_margin_min_wh": 6.0 - 4.74, "reserve_margin_median_wh": 6.2 - 4.74,
        "crosstrack_rms_m_median": 0.5})
    assert (w8["runs"], w8["crashed"], w8["completion_rate"]) == (2, 1, 0.5)
    assert w8["reserve_violations"] == 1
    assert w8["reserve_margin_min_wh"] == pytest.approx(4.5 - 4.74)
    assert t["completion_rate"] == pytest.approx(0.5)  # the crash counts as not completed


def _part(folder: Path, runs: list[dict[str, Any]]) -> str:
    """A campaign folder as ``emplan-mav campaign`` leaves it."""
    from emplan_mav.lab.campaign import tabulate

    folder.mkdir()
    (folder / "campaign.json").write_text(json.dumps({"table": tabulate(runs), "runs": runs}))
    return str(folder)


def test_a_campaign_flown_in_parts_tabulates_as_one(
        tmp_path: Path, capsys: pytest.CaptureFixture[str],
        monkeypatch: pytest.MonkeyPatch) -> None:
    """``--first-seed`` splits a campaign between machines or sessions; ``--tabulate`` gives
    the one table over its parts, flying nothing, and refuses parts that do not add up."""
    from emplan_mav.lab.campaign import run, tabulate

    first = [_flown("calm", 1, left_wh=6.4, ratio=0.46), _flown("w8", 1, left_wh=4.5,
                                                                 ratio=1.1)]
    more = [_flown("calm", 2, left_wh=6.0, ratio=0.50), _flown("w8", 2, left_wh=5.0,
                                                                ratio=0.9)]
    a, b = _part(tmp_path / "a", first), _part(tmp_path / "b", more)
    parser = argparse.ArgumentParser()
    configure(parser)
    monkeypatch.chdir(tmp_path)
    assert run(parser.parse_args(["--tabulate", a, b, "--json"])) == 0
    table = json.loads(capsys.readouterr().out)
    assert table == json.loads(json.dumps(tabulate(first + more)))
    assert (table["runs"], table["reserve_violations"]) == (4, 1)
    assert table["scenarios"]["w8"]["value_ratio_median"] == pytest.approx(1.0)
    assert not (tmp_path / "runs").exists()  # nothing flown into the default --out

    again = _part(tmp_path / "again", [_flown("w8", 2, left_wh=5.1, ratio=0.8)])
    with pytest.raises(SystemExit, match=r"again/campaign.json: w8 seed 2 was flown in .*b/"):
        run(parser.parse_args(["--tabulate", a, b, again]))
    other = _part(tmp_path / "other", [_flown("w8", 3, left_wh=5.1, ratio=0.8,
                                               mission="agriculture-survey")])
    with pytest.raises(SystemExit, match="different missions: agriculture-short"):
        run(parser.parse_args(["--tabulate", a, other]))
    with pytest.raises(SystemExit, match=r"unfinished/campaign.json: not a finished campaign"):
        run(parser.parse_args(["--tabulate", a, str(tmp_path / "unfinished")]))
    (tmp_path / "garbled").mkdir()
    (tmp_path / "garbled" / "campaign.json").write_text('{"runs": [{"seed": 1}]}')
    with pytest.raises(SystemExit, match=r"garbled/campaign.json: not a finished campaign"):
        run(parser.parse_args(["--tabulate", str(tmp_path / "garbled")]))


def test_a_flown_campaign_is_rescored_against_the_pack_blind_oracle(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``--tabulate --oracle-pack F``: the oracle on the same flight power, planning on F of
    the label, is the oracle of the same flight on a pack with F / (true fraction) of its
    usable energy; at the true fraction it is the oracle itself."""
    from emplan_mav.lab.campaign import run
    from emplan_mav.lab.runreport import oracle

    mission = load_mission(MISSION)
    need_wh = summarize(mission).planned_duration_s * (FLIGHT_W + 8.0) / 3600.0
    usable = mission.battery.reserve_wh + 0.95 * need_wh  # tight: value falls with energy
    scenario = REPO / "sim" / "scenarios" / "campaign-w3-cap110.yaml"  # a 110 % pack
    folder = tmp_path / "camp" / "campaign-w3-cap110-seed1"
    logs = _logs(folder / "mpc", usable, 100.0)
    (folder / "scenario.yaml").write_text(scenario.read_text())
    best = oracle_value(mission, logs)
    assert best is not None
    record = {**_flown("campaign-w3-cap110", 1, left_wh=6.0, ratio=0.5), "mission_value":
              0.5 * best, "oracle_value": best, "out_dir": str(folder)}
    camp = _part(tmp_path / "camp2", [record])
    parser = argparse.ArgumentParser()
    configure(parser)

    def blind(fraction: str) -> dict[str, Any]:
        args = ["--tabulate", camp, "--mission", str(MISSION), "--oracle-pack", fraction]
        assert run(parser.parse_args([*args, "--json"])) == 0
        table: dict[str, Any] = json.loads(capsys.readouterr().out)["pack_blind"]
        assert table["scenarios"]["campaign-w3-cap110"] == {
            k: v for k, v in table.items() if k not in ("label_fraction", "scenarios")}
        return table

    same = blind("1.1")
    assert same["oracle_ratio_median"] == pytest.approx(1.0)
    assert same["value_ratio_median"] == pytest.approx(0.5)
    lower = blind("0.9")
    # the same flight on a pack of 0.9/1.1 of its usable energy (first sample after
    # activation onwards, as the oracle reads it)
    drawn_wh = (FLIGHT_W + 8.0) / 3600.0
    smaller = _logs(tmp_path / "smaller", 0.9 / 1.1 * (usable - drawn_wh) + drawn_wh, 100.0)
    expected = oracle(mission, smaller)
    assert expected is not None
    assert 0.0 < expected.value < best
    assert lower["oracle_ratio_median"] == pytest.approx(expected.value / best, rel=1e-6)
    assert lower["value_ratio_median"] == pytest.approx(0.5 * best / expected.value, rel=1e-6)
    assert run(parser.parse_args(["--tabulate", camp, "--mission", str(MISSION),
                                  "--oracle-pack", "0.9"])) == 0
    assert "against the pack-blind oracle (0.9 of the label), all:" in capsys.readouterr().out

    with pytest.raises(SystemExit, match=r"flew mission agriculture-short, not .*agriculture"):
        run(parser.parse_args(["--tabulate", camp, "--mission", str(
            REPO / "missions" / "agriculture.yaml"), "--oracle-pack", "0.9"]))
    with pytest.raises(SystemExit, match=r"in \[0.5, 1.5\], not 0"):
        run(parser.parse_args(["--tabulate", camp, "--oracle-pack", "0"]))
    with pytest.raises(SystemExit, match="give them with --tabulate"):
        run(parser.parse_args(["--oracle-pack", "0.9"]))
    (folder / "scenario.yaml").unlink()
    with pytest.raises(SystemExit, match=r"campaign-w3-cap110-seed1: cannot re-score"):
        run(parser.parse_args(["--tabulate", camp, "--mission", str(MISSION),
                               "--oracle-pack", "0.9"]))


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_an_interrupted_campaign_keeps_its_runs_and_resumes(
        sig: str, tmp_path: Path, capsys: pytest.CaptureFixture[str],
        monkeypatch: pytest.MonkeyPatch, request: pytest.FixtureRequest) -> None:
    """Ctrl-C (SIGINT) or ``kill`` (SIGTERM), twice, while the third of four runs flies:
    the fourth is not flown, the journal keeps the two finished runs and the interrupted
    one's record (the second signal does not cut the wait for it short), campaign.json
    has no table yet (so ``--tabulate`` refuses it), and ``--resume`` flies only what is
    missing, the interrupted run again in a fresh folder (its old one set aside), to the
    table of one campaign. While runs fly, each finished one is a line of the journal and
    campaign.json is not rewritten. The simulator is replaced by a stand-in that returns
    records: this is the campaign's bookkeeping, not a flight (the signals reaching real
    runs: ``test_sim_end_to_end.py::test_a_campaign_stops_its_runs_in_flight``)."""
    import signal
    import time

    from emplan_mav.lab import campaign

    # as in a terminal (a shell starts background jobs, perhaps CI, with SIGINT ignored)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    request.addfinalizer(lambda: signal.signal(signal.SIGINT, previous))

    flown: list[tuple[str, int]] = []

    camp = tmp_path / "camp"
    seen: list[tuple[dict[str, Any], list[str]]] = []

    def fly(spec: campaign.RunSpec) -> dict[str, Any]:
        flown.append((Path(spec.scenario).stem, spec.seed))
        seen.append((json.loads((camp / "campaign.json").read_text()),
                     (camp / "runs.jsonl").read_text().splitlines()))
        Path(spec.out_dir).mkdir(parents=True)
        if len(flown) == 3:  # the signal reaches the campaign while this run flies
            os.kill(os.getpid(), getattr(signal, sig))
            time.sleep(0.2)
            os.kill(os.getpid(), getattr(signal, sig))  # impatient: a second Ctrl-C
            time.sleep(0.8)  # the campaign cancels what has not started meanwhile
            return campaign._crash(spec, "exit 1: KeyboardInterrupt")
        stem = Path(spec.scenario).stem
        return {**_flown(stem, spec.seed, left_wh=6.0, ratio=0.5),
                "scenario": spec.scenario, "out_dir": spec.out_dir}

    monkeypatch.setattr(campaign, "run_one", fly)
    monkeypatch.chdir(tmp_path)
    (tmp_path / "sc").mkdir()
    for name in ("a", "b"):
        (tmp_path / "sc" / f"{name}.yaml").write_text("seed: 1\n")
    parser = argparse.ArgumentParser()
    configure(parser)
    argv = ["--mission", "m.yaml", "--scenarios", "sc/*.yaml", "--seeds", "2",
            "--baselines", "", "--out", "camp", "--json"]

    assert campaign.run(parser.parse_args(argv)) == 130
    assert flown == [("a", 1), ("a", 2), ("b", 1)]
    settings = seen[0][0]["settings"]
    assert [doc for doc, _ in seen] == [{"settings": settings}] * 3
    doc = json.loads((camp / "campaign.json").read_text())
    assert doc == {"settings": settings}
    lines = (camp / "runs.jsonl").read_text().splitlines()
    # appended to, never rewritten (how far it was when a run started is the threads' race)
    assert all(seen_lines == lines[:len(seen_lines)] and len(seen_lines) <= i
               for i, (_, seen_lines) in enumerate(seen))
    journal = [json.loads(line) for line in lines]
    assert [(Path(r["scenario"]).stem, r["seed"], r["crashed"]) for r in journal] == [
        ("a", 1, False), ("a", 2, False), ("b", 1, True)]
    err = capsys.readouterr().err
    assert "runs.jsonl; the same command with --resume flies the rest" in err
    assert "stopping already" in err
    with pytest.raises(SystemExit, match=r"camp/campaign.json: not a finished campaign "
                                         r"\(interrupted after 3 runs"):
        campaign.run(parser.parse_args(["--tabulate", "camp"]))
    with pytest.raises(SystemExit, match="holds a campaign already"):
        campaign.run(parser.parse_args(argv))
    with pytest.raises(SystemExit, match=r"other settings \(speedup\)"):
        campaign.run(parser.parse_args([*argv, "--resume", "--speedup", "20"]))

    assert campaign.run(parser.parse_args([*argv, "--resume"])) == 0
    assert flown[3:] == [("b", 1), ("b", 2)]
    assert seen[3][1] == lines[:2]  # resumed: the crash is not kept
    assert (camp / "b-seed1.interrupted-1").is_dir()
    doc = json.loads((camp / "campaign.json").read_text())
    assert [(Path(r["scenario"]).stem, r["seed"], r["crashed"]) for r in doc["runs"]] == [
        ("a", 1, False), ("a", 2, False), ("b", 1, False), ("b", 2, False)]
    table = json.loads(capsys.readouterr().out)
    assert table == doc["table"] == json.loads(json.dumps(campaign.tabulate(doc["runs"])))
    assert (table["runs"], table["crashed"]) == (4, 0)


def test_a_resumed_campaign_reads_a_damaged_journal_or_an_old_folder(
        tmp_path: Path, capsys: pytest.CaptureFixture[str],
        monkeypatch: pytest.MonkeyPatch) -> None:
    """The journal's last line cut short (the machine went down as it was written): the
    line is dropped with a warning and its run flown again. A damaged line before it: the
    resume is refused with the file and line, and the journal is left as it was. A
    campaign folder from before the journal (its runs in campaign.json, no table): resumed
    from those runs."""
    from emplan_mav.lab import campaign

    flown: list[tuple[str, int]] = []

    def fly(spec: campaign.RunSpec) -> dict[str, Any]:
        flown.append((Path(spec.scenario).stem, spec.seed))
        return {**_flown(Path(spec.scenario).stem, spec.seed, left_wh=6.0, ratio=0.5),
                "scenario": spec.scenario, "out_dir": spec.out_dir}

    monkeypatch.setattr(campaign, "run_one", fly)
    monkeypatch.chdir(tmp_path)
    (tmp_path / "sc").mkdir()
    (tmp_path / "sc" / "a.yaml").write_text("seed: 1\n")
    parser = argparse.ArgumentParser()
    configure(parser)

    def argv(out: str) -> list[str]:
        return ["--mission", "m.yaml", "--scenarios", "sc/*.yaml", "--seeds", "3",
                "--baselines", "", "--out", out, "--json", "--resume"]

    settings = campaign._settings(parser.parse_args(argv("x")))
    records = [{**_flown("a", seed, left_wh=6.0, ratio=0.5),
                "scenario": str(tmp_path / "sc" / "a.yaml"),
                "out_dir": str(tmp_path / f"{name}" / f"a-seed{seed}")}
               for name in ("torn", "damaged", "old") for seed in (1, 2)]
    for name, runs in (("torn", records[0:2]), ("damaged", records[2:4])):
        (tmp_path / name).mkdir()
        (tmp_path / name / "campaign.json").write_text(json.dumps({"settings": settings}))
        lines = [json.dumps(r) for r in runs]
        if name == "torn":
            text = lines[0] + "\n" + lines[1][:40]
        else:
            text = lines[0][:40] + "\n" + lines[1] + "\n"
        (tmp_path / name / "runs.jsonl").write_text(text)
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "campaign.json").write_text(
        json.dumps({"settings": settings, "runs": records[4:6]}))

    assert campaign.run(parser.parse_args(argv("torn"))) == 0
    assert flown == [("a", 2), ("a", 3)]
    assert "torn/runs.jsonl:2: the last record was cut short" in capsys.readouterr().err
    doc = json.loads((tmp_path / "torn" / "campaign.json").read_text())
    assert [r["seed"] for r in doc["runs"]] == [1, 2, 3]
    assert doc["table"]["runs"] == 3

    before = (tmp_path / "damaged" / "runs.jsonl").read_text()
    with pytest.raises(SystemExit, match=r"damaged/runs.jsonl:1: .*choose a new --out"):
        campaign.run(parser.parse_args(argv("damaged")))
    assert (tmp_path / "damaged" / "runs.jsonl").read_text() == before
    with pytest.raises(SystemExit, match=r"damaged/campaign.json: not a finished campaign "
                                         r"\(.*damaged/runs.jsonl:1: "):
        campaign.run(parser.parse_args(["--tabulate", "damaged"]))

    flown.clear()
    assert campaign.run(parser.parse_args(argv("old"))) == 0
    assert flown == [("a", 3)]
    doc = json.loads((tmp_path / "old" / "campaign.json").read_text())
    assert [r["seed"] for r in doc["runs"]] == [1, 2, 3]


def test_campaign_seeds_extend_without_repeating() -> None:
    parser = argparse.ArgumentParser()
    configure(parser)
    glob = str(MISSION.parents[1] / "sim" / "scenarios" / "campaign-w*.yaml")
    first = run_specs(parser.parse_args(["--scenarios", glob, "--seeds", "4"]))
    more = run_specs(parser.parse_args(["--scenarios", glob, "--seeds", "4",
                                        "--first-seed", "5"]))
    assert {s.seed for s in first} == {1, 2, 3, 4}
    assert {s.seed for s in more} == {5, 6, 7, 8}
    assert len(first) == len(more) == 4 * len({s.scenario for s in first}) > 4
    assert not {s.out_dir for s in first} & {s.out_dir for s in more}


def test_campaign_without_arguments_is_the_default_campaign(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """``emplan-mav campaign`` run from the repository with no arguments flies what
    docs/campaigns.md calls the default campaign: agriculture-short on the five campaign
    scenarios (winds 0-8 m/s, packs at 90-110 % of label), seeds 1-20."""
    monkeypatch.chdir(MISSION.parents[1])
    parser = argparse.ArgumentParser()
    configure(parser)
    specs = run_specs(parser.parse_args([]))
    assert {s.mission for s in specs} == {str(MISSION)}
    assert sorted(Path(s.scenario).stem for s in specs[::20]) == [
        "campaign-calm-cap090", "campaign-w3-cap110", "campaign-w5-cap100",
        "campaign-w8-cap090", "campaign-w8-cap095"]
    assert all(Path(s.scenario).is_file() for s in specs)
    assert len(specs) == 100
    assert {s.seed for s in specs} == set(range(1, 21))
    doc = (MISSION.parents[1] / "docs" / "campaigns.md").read_text()
    assert "emplan-mav campaign --baselines '' --workers 2" in doc


def test_a_run_whose_worker_died_is_a_crash_in_the_table(tmp_path: Path) -> None:
    """A future that raises (a Dask worker killed under the run, a simulator that could not
    start) becomes a crash record of that run; the campaign goes on and tabulates it."""
    from concurrent.futures import Future

    from emplan_mav.lab.campaign import RunSpec, _outcome, tabulate

    spec = RunSpec("m.yaml", "s.yaml", 7, 10.0, "", str(tmp_path / "s-seed7"))
    died: Future[dict[str, object]] = Future()
    died.set_exception(RuntimeError("worker tcp://10.0.0.5:4711 died"))
    res = _outcome(spec, died)
    assert res["crashed"] is True
    assert res["seed"] == 7
    assert "worker tcp://10.0.0.5:4711 died" in res["error"]
    assert tabulate([res])["crashes"] == [
        {"scenario": "s.yaml", "seed": 7, "error": res["error"]}]


def test_campaign_paths_are_absolute_for_workers_elsewhere(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    parser = argparse.ArgumentParser()
    configure(parser)
    (tmp_path / "sc").mkdir()
    (tmp_path / "sc" / "a.yaml").write_text("seed: 1\n")
    monkeypatch.chdir(tmp_path)
    specs = run_specs(parser.parse_args(["--mission", "m.yaml", "--scenarios", "sc/*.yaml",
                                         "--out", "camp", "--seeds", "1"]))
    assert [(s.mission, s.scenario, s.out_dir) for s in specs] == [
        (str(tmp_path / "m.yaml"), str(tmp_path / "sc" / "a.yaml"),
         str(tmp_path / "camp" / "a-seed1"))]
    named = run_specs(parser.parse_args(["--scenarios", "default", "--seeds", "1"]))
    assert named[0].scenario == "default"


def test_a_run_whose_guidance_came_late_is_flagged(tmp_path: Path) -> None:
    """The SITL logs how old the state was that each roll setpoint came from. A daemon that
    fell behind (an overloaded machine at 10x) is flagged in the run and in the campaign
    table, so its figures are not taken for the planner's."""
    from emplan_mav.lab.campaign import tabulate

    mission = load_mission(MISSION)
    reserve = mission.battery.reserve_wh
    quiet = flight_figures(mission, _logs(tmp_path / "quiet", reserve + 30.0, 100.0))
    busy = flight_figures(mission, _logs(tmp_path / "busy", reserve + 30.0, 100.0,
                                         stall_at_s=300.0))
    hitch = flight_figures(mission, _logs(tmp_path / "hitch", reserve + 30.0, 100.0,
                                          stall_at_s=300.0, stall_s=2))
    assert quiet["guidance_late"] is False
    assert quiet["setpoint_age_max_s"] == pytest.approx(0.15)
    assert busy["guidance_late"] is True
    assert busy["setpoint_late_s"] == 5
    assert busy["setpoint_age_max_s"] == pytest.approx(2.0)
    assert hitch["guidance_late"] is False  # 2 s of late setpoints: a hitch, not a lag
    assert hitch["setpoint_late_s"] == 2
    runs = [{**quiet, "crashed": False, "scenario": "a.yaml", "seed": 1},
            {**busy, "crashed": False, "scenario": "a.yaml", "seed": 2}]
    assert tabulate(runs)["late_guidance"] == [
        {"scenario": "a.yaml", "seed": 2, "setpoint_age_max_s": pytest.approx(2.0)}]


def test_a_run_folder_takes_one_run(tmp_path: Path) -> None:
    """Two ``emplan-mav sim`` in one folder interleaved their logs (a campaign started
    twice); a folder with an earlier run in it would have its daemon checkpoint resumed."""
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    with claim_run_folder(fresh):
        assert (fresh / ".lock").read_text().strip() == str(os.getpid())
        with pytest.raises(RunFolderError, match="in use by another run"):
            claim_run_folder(fresh)
    with claim_run_folder(fresh):  # released with its file
        pass
    used = tmp_path / "used"
    (used / "mpc" / "state").mkdir(parents=True)
    (used / "mpc" / "flight.tlog").write_bytes(b"")
    with pytest.raises(RunFolderError, match=r"earlier run \(mpc/flight.tlog, mpc/state\)"):
        claim_run_folder(used)


def test_a_measured_pack_is_declared_to_the_daemon_only(tmp_path: Path) -> None:
    """``--pack-measured``: the daemon's copy of the mission states the scenario's true
    capacity, off by the seed's draw and known to ±STD, and keeps the label's reserve in Wh;
    the draw is the seed's, so every policy and every rerun declares the same pack."""
    from emplan_mav.lab.simrun import declared_mission

    source = MISSION
    mission = load_mission(source)
    scenario = MISSION.parents[1] / "sim" / "scenarios" / "campaign-w8-cap090.yaml"
    got = {}
    for seed, folder in ((3, "a"), (3, "b"), (4, "c")):
        (tmp_path / folder).mkdir()
        path, declared = declared_mission(source, mission, scenario, seed,
                                          std_fraction=0.03, out_dir=tmp_path / folder)
        got[folder] = (load_mission(path).battery, declared)
    bat, declared = got["a"]
    assert got["b"] == got["a"]
    assert got["c"][1] != declared
    assert bat.capacity_mah == pytest.approx(1600 * 0.9 * (1 + declared["error_fraction"]),
                                             abs=0.01)
    assert declared["capacity_mah"] == pytest.approx(bat.capacity_mah, abs=0.1)
    assert 0.0 < abs(declared["error_fraction"]) < 0.15
    assert bat.capacity_std_fraction == 0.03
    assert bat.reserve_wh == pytest.approx(mission.battery.reserve_wh, abs=1e-4)
    assert bat.capacity_wh < mission.battery.capacity_wh * 0.95
    assert load_mission(source).battery == mission.battery  # the SITL's mission as written


def test_a_smart_battery_reports_the_same_measured_pack_and_the_mission_keeps_its_label(
        tmp_path: Path) -> None:
    """``--smart-battery``: the same seeded measurement as ``--pack-measured``, but the
    flight's scenario gets the gauge that reports it, and the daemon's mission keeps its
    label and reserve and only trusts the gauge to ±STD."""
    from emplan_mav.lab.simrun import declared_mission
    from emplan_sim.scenario import load_scenario

    mission = load_mission(MISSION)
    source = MISSION.parents[1] / "sim" / "scenarios" / "campaign-w8-cap090.yaml"
    flown = tmp_path / "scenario.yaml"
    flown.write_text(source.read_text())
    (tmp_path / "m").mkdir()
    _, measured = declared_mission(MISSION, mission, source, 3, std_fraction=0.03,
                                   out_dir=tmp_path / "m")
    path, reported = declared_mission(MISSION, mission, flown, 3, std_fraction=0.03,
                                      out_dir=tmp_path, smart=True)
    assert reported == {**measured, "source": "smart_battery"}
    bat = load_mission(path).battery
    assert bat == dataclasses.replace(mission.battery, smart_capacity_std_fraction=0.03)
    sc = load_scenario(flown)
    assert sc.battery.smart
    # (the SITL flies the mission's pack, 1.6 Ah, at the scenario's capacity factor)
    assert 1600 * sc.battery.capacity_factor * (1 + sc.battery.gauge_capacity_error) == \
        pytest.approx(reported["capacity_mah"], abs=0.1)
    assert not load_scenario(source).battery.smart  # the scenario as written


def test_the_oracle_lands_at_what_the_landing_cost_and_surveys_at_the_survey_power() -> None:
    """Truth sample by sample: the planned survey steps cost the truth where the survey was
    flown and the survey's mean power where it was not (cut at 580 s, the glide down
    after it must not make the survey look cheap), and the landing, a stage that ends at a
    point, costs what it cost when flown (20 s at 15 W), not its planned duration at any
    mean power."""
    from emplan_mav.lab.runreport import _true_flight_energy_j

    mission = load_mission(MISSION)
    survey_s, landing_s = summarize(mission).stage_durations_s
    assert survey_s == 600.0
    assert landing_s > 30.0
    tt = np.arange(0.0, 700.0, 0.5)
    flight_w = np.where(tt < 580.0, 90.0 + 10.0 * np.sin(tt / 9.0), 15.0)
    t_run = np.arange(0.0, 640.0, 1.0)
    run = {"t_s": [str(t) for t in t_run],
           "stage": ["survey" if t < 580.0 else "landing" for t in t_run],
           "active": ["1" if t < 600.0 else "0" for t in t_run],
           "complete": ["1" if t >= 600.0 else "0" for t in t_run]}
    edges = np.concatenate((np.arange(0.0, 601.0, 30.0), [600.0 + landing_s]))
    out = _true_flight_energy_j(mission, run, tt, flight_w, edges)
    assert out.size == 21
    survey_mean_w = float(np.mean(flight_w[tt < 580.0]))
    for k in range(19):  # flown: the truth's energy of the step
        sel = (tt >= edges[k]) & (tt < edges[k + 1])
        assert out[k] == pytest.approx(float(np.sum(flight_w[sel])) * 0.5, rel=0.02)
    # 570-580 s flown, 580-600 s not: at the survey's mean, not the glide's 15 W
    assert out[19] == pytest.approx(float(np.sum(flight_w[(tt >= 570) & (tt < 580)])) * 0.5
                                    + 20.0 * survey_mean_w, rel=0.02)
    assert out[20] == pytest.approx(20.0 * 15.0, rel=0.05)


def test_report_md_defines_its_value_figures(tmp_path: Path,
                                            monkeypatch: pytest.MonkeyPatch) -> None:
    """Issue 31: report.md printed mission_value, value_ratio and the oracle's value
    without saying what they are. (No flight: the figures, drawn from flights, are off.)"""
    from emplan_mav.lab import runreport

    monkeypatch.setattr(runreport, "_figures", lambda *a: [])
    write_report = runreport.write_report
    mission = load_mission(MISSION)
    summary = {"baselines": {"static": {"mission_value": 0.5}}, "mission_value": 0.6,
               "oracle_value": 0.7, "value_ratio": 0.6 / 0.7}
    text = write_report(mission, [], summary, tmp_path).read_text()
    assert "| mission_value | value_ratio |" in text
    for defined in ("mission_value: the time integral", "oracle value: the same for the "
                    "planner's problem at mission start", "value_ratio: mission_value / "
                    "oracle value"):
        assert defined in text


@pytest.mark.parametrize(("greedy", "why"), [
    ({"reserve_violated": True, "reserve_left_wh": 3.1, "reserve_required_wh": 4.7},
     "it broke the reserve (left 3.1 Wh of 4.7): its value was bought with the energy the "
     "planner keeps."),
    ({"reserve_left_wh": 4.9},
     "it kept less margin: it ended with 4.9 Wh left, the planner with 6.2 Wh, kept "
     "against the uncertainty of the pack and of the flight power."),
    ({"reserve_left_wh": 6.1},
     "it ended with no less energy left: the planner gave value away in this flight."),
    ({"completed": False, "reserve_left_wh": 6.5}, "it did not complete the mission."),
    ({"mine": {"completed": False}, "reserve_left_wh": 4.9},
     "the planner's flight did not complete the mission (cut short, e.g. by --max-sim-s): "
     "over the part flown the planner holds QoS back for the stages it plans for, so the "
     "values compare unfinished flights.")])
def test_report_md_says_why_a_baseline_beat_the_planner(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, greedy: dict[str, Any],
        why: str) -> None:
    from emplan_mav.lab import runreport

    monkeypatch.setattr(runreport, "_figures", lambda *a: [])
    greedy = dict(greedy)
    mine = greedy.pop("mine", {})
    summary = {"mission_value": 0.6, "reserve_left_wh": 6.2, "completed": True, **mine,
               "baselines": {"static": {"mission_value": 0.5},
                             "greedy": {"mission_value": 0.8, "completed": True,
                                        "reserve_violated": False, **greedy}}}
    text = runreport.write_report(load_mission(MISSION), [], summary, tmp_path).read_text()
    assert f"**greedy beat the planner** on mission_value (0.8 against 0.6): {why}" in text
    assert "static beat" not in text


def test_report_md_defines_the_margins_its_margin_figure_draws(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Issue 31: the report draws the confidence margin the planner keeps, so that a QoS
    drop is explained by the figure, and report.md says what the margins are."""
    from emplan_mav.lab import runreport

    monkeypatch.setattr(runreport, "_figures", lambda *a: [])
    text = runreport.write_report(load_mission(MISSION), [], {"baselines": {}},
                                  tmp_path).read_text()
    assert runreport.MARGIN_DEFINITION in text
    for defined in ("margin (margin.png): usable − reserve − predicted to the end",
                    "confidence margin: what the planner keeps back against the "
                    "uncertainty", "z·σ"):
        assert defined in text


@pytest.mark.parametrize("planned", [True, False])
def test_the_margin_figure_is_drawn_from_the_run_log(tmp_path: Path, planned: bool) -> None:
    """margin.png from run.csv's usable, predicted-to-end, margin and confidence-margin
    columns and the QoS; a policy without plans (no confidence_margin_j) still gets one."""
    plt = pytest.importorskip("matplotlib.pyplot")
    from emplan_mav.lab import runreport

    n = 200
    t = np.arange(n, dtype=float)
    usable = 80_000.0 - 300.0 * t
    conf = np.where(t < 60, np.nan, 14_000.0)
    margin = np.where(t < 100, 20_000.0, 13_000.0)
    run: dict[str, list[str]] = {
        "t_s": [f"{v}" for v in t], "active": ["1"] * n,
        "usable_energy_j": [f"{v}" for v in usable],
        "predicted_to_end_j": [f"{u - 17_000.0 - m}" for u, m in zip(usable, margin,
                                                                     strict=True)],
        "margin_j": [f"{v}" for v in margin],
        "plan_status": ["none"] * 60 + ["optimal"] * 40 + ["infeasible_min_plan"] * 100,
        "qos:detector.fps": ["10"] * 100 + ["2"] * 100}
    if planned:
        run["confidence_margin_j"] = ["" if math.isnan(v) else f"{v}" for v in conf]
    path = runreport._margin_figure(plt, load_mission(MISSION), "mpc", run, tmp_path)
    assert path == tmp_path / "margin.png"
    img = plt.imread(path)
    assert img.shape[0] > 500
    assert img.shape[1] > 500

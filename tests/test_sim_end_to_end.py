"""Layer 3 regression subset: a 10-minute mission, the SITL bridge and the daemon as separate
processes over loopback UDP, for two seeds: seed 1 by ``emplan-mav sim``, seed 2 by
``emplan-mav campaign`` on a local Dask cluster, beside a run that crashes."""

from __future__ import annotations

import csv
import itertools
import json
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from mission_helpers import trusting_a_smart_battery

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def ten_minute_mission(tmp_path_factory: pytest.TempPathFactory) -> Path:
    text = (REPO / "missions" / "agriculture.yaml").read_text()
    assert "end: {duration_s: 1800}" in text
    text = text.replace("end: {duration_s: 1800}", "end: {duration_s: 540}")
    path = tmp_path_factory.mktemp("mission") / "agriculture-10min.yaml"
    path.write_text(text)
    return path


def _assert_regression_bounds(summary: dict[str, Any]) -> None:
    assert summary["completed"] is True
    assert summary["reserve_violated"] is False
    assert summary["reserve_left_wh"] >= summary["reserve_required_wh"]
    assert summary["crosstrack_rms_m"] < 2.0
    assert 0.0 < summary["mission_value"] <= 1.0
    assert summary["prediction_mape_60s"] < 25.0
    assert summary["prediction_mape_300s"] < 25.0
    # the daemon kept up with the SITL: the figures are the planner's, not the machine's
    assert summary["guidance_late"] is False


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_ten_minute_mission_regression(ten_minute_mission: Path, tmp_path: Path) -> None:
    seed = 1
    out = tmp_path / "run"
    r = subprocess.run(
        [sys.executable, "-m", "emplan_mav", "sim", str(ten_minute_mission), "--scenario",
         "default", "--seed", str(seed), "--baselines", "", "--out", str(out), "--json"],
        capture_output=True, text=True, cwd=tmp_path, timeout=560, check=False)
    assert r.returncode == 0, r.stderr[-3000:]
    summary = json.loads(r.stdout)
    assert summary == json.loads((out / "summary.json").read_text())
    # in lockstep (sim's default) the figures are the seed's, whatever the machine's load
    assert summary["clock"] == "lockstep"
    assert summary["lockstep"]["mpc"]["timeouts"] == 0
    _assert_regression_bounds(summary)
    for name in ("flight.tlog", "run.csv", "truth.csv", "daemon.log"):
        assert (out / "mpc" / name).stat().st_size > 0
    assert (out / "report.md").read_text().startswith("# emplan-mav simulated flight")
    # the log carries the predictions' σ and the slow component, for a NEES from the log
    with (out / "mpc" / "run.csv").open(newline="") as fh:
        rows = [r for r in csv.DictReader(fh) if r["stage"] == "survey"
                and float(r["t_s"]) > 150.0]
    assert rows
    for r in rows:
        s60, s300 = float(r["predicted_60s_std_j"]), float(r["predicted_300s_std_j"])
        assert 0.0 < s60 < s300
        assert 0.0 <= float(r["flight_slow_std_w"]) < 100.0


@pytest.fixture
def dask_scheduler(tmp_path: Path) -> Iterator[str]:
    """A Dask scheduler and one worker, as separate processes the way ``dask scheduler`` and
    ``dask worker`` start them; the worker runs in a directory of its own."""
    pytest.importorskip("distributed")
    address_file = tmp_path / "scheduler.json"
    worker_dir = tmp_path / "worker"
    worker_dir.mkdir()
    procs = [subprocess.Popen(
        [sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1",
         "--port", "0", "--dashboard-address", ":0", "--scheduler-file", str(address_file)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    procs.append(subprocess.Popen(
        [sys.executable, "-m", "distributed.cli.dask_worker", "--scheduler-file",
         str(address_file), "--nworkers", "1", "--nthreads", "2", "--no-dashboard"],
        cwd=worker_dir, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
    try:
        deadline = time.monotonic() + 60.0
        while not address_file.is_file() or not address_file.read_text().strip():
            if time.monotonic() > deadline or procs[0].poll() is not None:
                pytest.fail("the Dask scheduler did not start")
            time.sleep(0.2)
        yield str(json.loads(address_file.read_text())["address"])
    finally:
        for p in reversed(procs):
            p.terminate()
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_campaign_on_a_dask_cluster_flies_and_reports_a_crashed_run(
        ten_minute_mission: Path, tmp_path: Path, dask_scheduler: str) -> None:
    """Seed 2 of the regression subset, flown by ``emplan-mav campaign --dask`` (the
    campaign's paths are relative to its own directory, not the worker's). A second
    scenario is malformed: its run fails and the campaign reports it (exit 1) instead of
    dropping it or stopping."""
    scenarios = tmp_path / "scenarios"
    scenarios.mkdir()
    (scenarios / "a-default.yaml").write_text(
        (REPO / "sim" / "scenarios" / "default.yaml").read_text())
    (scenarios / "b-malformed.yaml").write_text("wind: {speed_mps: [\n")
    (tmp_path / "mission.yaml").write_text(ten_minute_mission.read_text())
    r = subprocess.run(
        [sys.executable, "-m", "emplan_mav", "campaign", "--mission", "mission.yaml",
         "--scenarios", "scenarios/*.yaml", "--seeds", "1", "--first-seed", "2",
         "--baselines", "", "--out", "campaign", "--dask", dask_scheduler, "--json"],
        capture_output=True, text=True, cwd=tmp_path, timeout=560, check=False)
    assert r.returncode == 1, r.stderr[-3000:]
    table = json.loads(r.stdout)
    assert (table["runs"], table["crashed"]) == (2, 1)
    crash = table["crashes"][0]
    assert crash["scenario"].endswith("b-malformed.yaml")
    assert crash["seed"] == 2
    assert "b-malformed.yaml" in crash["error"]
    assert "line 2" in crash["error"]
    assert table["reserve_violations"] == 0
    assert table["completion_rate"] == 0.5
    runs = json.loads((tmp_path / "campaign" / "campaign.json").read_text())["runs"]
    flown = next(run for run in runs if not run["crashed"])
    assert flown["seed"] == 2
    assert Path(flown["out_dir"]) == tmp_path / "campaign" / "a-default-seed2"
    summary = json.loads((Path(flown["out_dir"]) / "summary.json").read_text())
    assert {k: flown[k] for k in summary} == summary
    _assert_regression_bounds(summary)


#: ``emplan-mav ARGS`` started as a shell starts a background job: SIGINT ignored (SIG_IGN
#: is kept across exec)
_BACKGROUND = ("import os, signal, sys; signal.signal(signal.SIGINT, signal.SIG_IGN); "
               "os.execv(sys.executable, [sys.executable, '-m', 'emplan_mav', *sys.argv[1:]])")


def _wait_until_flying(proc: subprocess.Popen[str], run_csv: Path) -> None:
    """Until the daemon that ``proc`` started has logged a few seconds of flight."""
    deadline = time.monotonic() + 60.0
    while not (run_csv.is_file() and len(run_csv.read_text().splitlines()) > 5):
        assert proc.poll() is None, "it ended before it flew"
        assert time.monotonic() < deadline, "it never flew"
        time.sleep(0.5)


def _cleared(proc: subprocess.Popen[str], flight: list[int]) -> list[int]:
    """The pids of ``flight`` still running, each then killed, as ``proc`` is if it still
    runs: a failed stop leaves no flight behind."""
    import os
    import signal

    if proc.poll() is None:
        proc.kill()
        proc.communicate()
    left = _running(flight)
    for pid in left:
        os.kill(pid, signal.SIGKILL)
    return left


def _running(pids: list[int]) -> list[int]:
    return [pid for pid in pids if Path(f"/proc/{pid}").exists()]


def _descendants(pid: int) -> list[int]:
    out = []
    for child in _children(pid):
        out += [child, *_descendants(child)]
    return out


def _children(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


@pytest.mark.slow
@pytest.mark.timeout(120)
@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM", "SIGINT twice"])
def test_an_interrupted_sim_stops_its_daemon_and_sitl(
        ten_minute_mission: Path, tmp_path: Path, sig: str) -> None:
    """A campaign stops its runs in flight with SIGINT, and ``kill`` sends SIGTERM. The
    sim here starts with SIGINT ignored, as a shell starts a background job (and so
    everything a campaign in the background starts): it still stops, flight and all. A
    second Ctrl-C while it stops them does not cut that short."""
    import os
    import signal

    proc = subprocess.Popen(
        [sys.executable, "-c", _BACKGROUND, "sim", str(ten_minute_mission), "--seed", "1",
         "--baselines", "", "--out", str(tmp_path / "run"), "--json"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    flight: list[int] = []
    try:
        _wait_until_flying(proc, tmp_path / "run" / "mpc" / "run.csv")
        flight = _children(proc.pid)
        assert len(flight) == 2  # the daemon and the SITL
        name, _, twice = sig.partition(" ")
        proc.send_signal(getattr(signal, name))
        if twice:
            time.sleep(0.1)  # the sim is stopping its daemon
            proc.send_signal(getattr(signal, name))
        _, err = proc.communicate(timeout=40)
    finally:
        left = _cleared(proc, flight)
    assert proc.returncode == 130, err[-2000:]
    assert "emplan-mav sim: interrupted" in err
    assert not left
    assert os.path.getsize(tmp_path / "run" / "mpc" / "flight.tlog") > 0


@pytest.mark.slow
@pytest.mark.timeout(120)
@pytest.mark.parametrize("sig", ["SIGINT", "SIGKILL"])
def test_a_campaign_stops_its_runs_in_flight(
        ten_minute_mission: Path, tmp_path: Path, sig: str) -> None:
    """A campaign in the background (SIGINT ignored), its run in flight. ``kill -INT`` on
    the campaign's pid alone stops the run, its daemon and its SITL, and the campaign
    records it and exits 130. ``kill -9`` on the campaign leaves no run flying either: the
    run notices that its parent is gone and stops its daemon and SITL."""
    import os
    import signal

    out = tmp_path / "camp"
    proc = subprocess.Popen(
        [sys.executable, "-c", _BACKGROUND, "campaign", "--mission", str(ten_minute_mission),
         "--scenarios", "default", "--seeds", "1", "--speedup", "10", "--baselines", "",
         "--out", str(out), "--json"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    flight: list[int] = []
    try:
        _wait_until_flying(proc, out / "default-seed1" / "mpc" / "run.csv")
        flight = _descendants(proc.pid)
        assert len(flight) == 3  # the run, its daemon and its SITL
        proc.send_signal(getattr(signal, sig))
        _, err = proc.communicate(timeout=40)
        deadline = time.monotonic() + 40.0
        while _running(flight) and time.monotonic() < deadline:
            time.sleep(0.5)
    finally:
        left = _cleared(proc, flight)
    assert not left
    assert os.path.getsize(out / "default-seed1" / "mpc" / "flight.tlog") > 0
    journal = (out / "runs.jsonl").read_text().splitlines()
    if sig == "SIGKILL":
        assert proc.returncode == -signal.SIGKILL
        assert journal == []
        return
    assert proc.returncode == 130, err[-2000:]
    assert "the same command with --resume flies the rest" in err
    [record] = [json.loads(line) for line in journal]
    assert record["crashed"] is True
    assert "emplan-mav sim: interrupted" in record["error"]


def _short_flight(out: Path, mission: Path, *extra: str) -> dict[str, Any]:
    """A minute of ``mission`` in calm on a 90 % pack, by ``emplan-mav sim``."""
    r = subprocess.run(
        [sys.executable, "-m", "emplan_mav", "sim", str(mission), "--scenario",
         str(REPO / "sim" / "scenarios" / "campaign-calm-cap090.yaml"),
         "--seed", "3", "--baselines", "", "--max-sim-s", "60",
         "--out", str(out), "--json", *extra],
        capture_output=True, text=True, timeout=280, check=False)
    assert r.returncode == 0, r.stderr[-3000:]
    summary: dict[str, Any] = json.loads(r.stdout)
    return summary


def _capacity_rows(out: Path) -> list[tuple[float, float]]:
    with (out / "mpc" / "run.csv").open(newline="") as fh:
        return [(float(r["capacity_factor"]), float(r["capacity_factor_std"]))
                for r in csv.DictReader(fh) if float(r["t_s"]) > 15.0]


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_a_smart_battery_reports_the_pack_over_mavlink(tmp_path: Path) -> None:
    """``--smart-battery 0.02``: the daemon asks for SMART_BATTERY_INFO, the SITL's gauge
    answers (real bytes, in the tlog), and the battery filter's capacity is the gauge's
    from then on: the gauge measures the capacity in its own current sensor's units,
    g/(1 + k), so g's σ falls from the label's 8 % to √(8² − 8⁴/(8² + 3² + 2²)) = 3.3 %
    (the sensor's ±3 % scale error stays in it) and g is the gauge's within that. Without
    a gauge the vehicle refuses the request and the flight goes on with the label's 8 %."""
    from emplan_mav.shell.link.codec import Codec
    from emplan_mav.shell.link.tlog import iter_frames

    short = REPO / "missions" / "agriculture-short.yaml"
    summary = _short_flight(tmp_path / "smart", short, "--smart-battery", "0.02")
    pack = summary["declared_pack"]
    assert pack["source"] == "smart_battery"
    gauge = 0.9 * (1.0 + pack["error_fraction"])
    codec = Codec(datagram=True)
    msgs = [m for _, f in iter_frames(tmp_path / "smart" / "mpc" / "flight.tlog")
            for m in codec.feed(f)]
    infos = [m for m in msgs if m.name == "SMART_BATTERY_INFO"]
    assert infos
    # an SMBus monitor has no energy counter: the daemon counted on the gauge's mAh
    assert {int(m.get("energy_consumed")) for m in msgs if m.name == "BATTERY_STATUS"} == {-1}
    assert {int(m.get("capacity_full")) for m in infos} == {round(1600 * gauge)}
    assert "smart battery capacity used" in (tmp_path / "smart" / "mpc" /
                                             "daemon.log").read_text()
    rows = _capacity_rows(tmp_path / "smart")
    assert rows
    assert all(std < 0.034 and abs(g - gauge) < 0.035 for g, std in rows), (gauge, rows[:3])

    # the mission trusts a gauge the pack lacks
    trusting = trusting_a_smart_battery(tmp_path / "trusting.yaml")
    _short_flight(tmp_path / "plain", trusting)
    log = (tmp_path / "plain" / "mpc" / "daemon.log").read_text()
    assert "command refused by the vehicle" in log
    assert log.count("REQUEST_MESSAGE SMART_BATTERY_INFO") == 1  # refused: not asked again
    assert "the vehicle has no smart battery report" in log
    assert all(std > 0.07 for _, std in _capacity_rows(tmp_path / "plain"))


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_mainline_firmware_refuses_the_gauge_and_the_plan_keeps_the_label(
        tmp_path: Path) -> None:
    """A smart pack on a mainline firmware (the scenario's ``autopilot_smart_battery_info``
    false, as ArduPilot without pull request 16167): the one REQUEST_MESSAGE for
    SMART_BATTERY_INFO is answered FAILED, the daemon does not ask again nor wait for it,
    says so once, and plans on the label's 8 % all flight. docs/ardupilot.md row:
    "SMART_BATTERY_INFO on request"."""
    from emplan_mav.shell.link.codec import Codec
    from emplan_mav.shell.link.tlog import iter_frames

    scenario = tmp_path / "smart-mainline.yaml"
    text = (REPO / "sim" / "scenarios" / "campaign-calm-cap090.yaml").read_text()
    assert "  capacity_factor: 0.9\n" in text
    scenario.write_text(text.replace("  capacity_factor: 0.9\n",
                                     "  capacity_factor: 0.9\n  smart: true\n"))
    trusting = trusting_a_smart_battery(tmp_path / "trusting.yaml")
    out = tmp_path / "run"
    r = subprocess.run(
        [sys.executable, "-m", "emplan_mav", "sim", str(trusting), "--scenario",
         str(scenario), "--seed", "3", "--baselines", "", "--max-sim-s", "60",
         "--out", str(out), "--json"],
        capture_output=True, text=True, timeout=280, check=False)
    assert r.returncode == 0, r.stderr[-3000:]
    codec = Codec(datagram=True)
    msgs = [m for _, f in iter_frames(out / "mpc" / "flight.tlog") for m in codec.feed(f)]
    # the pack is smart (an SMBus monitor: no energy counter) ...
    assert {int(m.get("energy_consumed")) for m in msgs if m.name == "BATTERY_STATUS"} == {-1}
    # ... the firmware has no SMART_BATTERY_INFO: every request FAILED, nothing sent. One
    # request, and at most the command tracker's retransmissions of it (3 attempts, 1 s of
    # vehicle time apart: measured, one retransmission went out before the FAILED was
    # dispatched); not the daemon's own asking again (PACK_INFO_REQUESTS, 5 s apart)
    asks = [m for m in msgs if m.name == "COMMAND_LONG" and int(m.get("command")) == 512
            and int(m.get("param1")) == 370]
    assert 1 <= len(asks) <= 3, asks
    acks = [int(m.get("result")) for m in msgs if m.name == "COMMAND_ACK"
            and int(m.get("command")) == 512]
    assert acks == [4] * len(asks)  # MAV_RESULT_FAILED
    assert not [m for m in msgs if m.name == "SMART_BATTERY_INFO"]
    log = (out / "mpc" / "daemon.log").read_text()
    assert log.count("the vehicle has no smart battery report") == 1
    assert "smart battery capacity used" not in log
    rows = _capacity_rows(out)
    assert rows
    assert all(std > 0.07 for _, std in rows)


def _log_records(log: Path, message: str) -> list[str]:
    return [line for line in log.read_text().splitlines() if f" {message} " in f"{line} "]


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_qos_changes_and_the_infeasible_spell_are_logged_once(tmp_path: Path) -> None:
    """agriculture-short made a single 25-minute survey with no landing stage to end it
    for (so nothing can be cut, and the plan keeps the per-step chance constraints), on
    campaign-w5-cap100 (seed 3), 200 s: from the first plan (about 120 s) not even the
    minimum-energy plan fits, at every planning period. The daemon logs that spell once
    (and the planner's own warning once), not once a period; each QoS change is one
    "qos changed" line with its reason, and the lines follow the QoS in force. The run log
    carries the confidence margin of the plan in force, which margin.png draws."""
    text = (REPO / "missions" / "agriculture-short.yaml").read_text()
    assert "end: {duration_s: 600}" in text
    head, _, tail = text.partition("  - name: landing\n")
    long_survey = tmp_path / "long-survey.yaml"
    long_survey.write_text(head.replace("end: {duration_s: 600}", "end: {duration_s: 1500}")
                           + tail[tail.index("objective:"):])
    out = tmp_path / "run"
    r = subprocess.run(
        [sys.executable, "-m", "emplan_mav", "sim", str(long_survey),
         "--scenario", str(REPO / "sim" / "scenarios" / "campaign-w5-cap100.yaml"),
         "--seed", "3", "--baselines", "", "--max-sim-s", "200", "--out", str(out), "--json"],
        capture_output=True, text=True, timeout=500, check=False)
    assert r.returncode == 0, r.stderr[-3000:]
    with (out / "mpc" / "run.csv").open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    infeasible_s = sum(1 for row in rows if row["plan_status"] == "infeasible_min_plan")
    assert infeasible_s >= 40  # four planning periods of it at least: repeats were possible
    log = out / "mpc" / "daemon.log"
    spell = _log_records(log, "plan infeasible: minimum-energy plan")
    assert 1 <= len(spell) <= 3, spell
    assert "transition=started" in spell[0]
    assert len(_log_records(log, "planner: infeasible, minimum-energy plan")) <= len(spell)
    changes = _log_records(log, "qos changed")
    assert changes
    assert all(" reason=" in line for line in changes)
    values = [json.loads(line.split("qos=", 1)[1].split(" previous=", 1)[0])["detector.fps"]
              for line in changes]
    assert all(a != b for a, b in itertools.pairwise(values))  # never repeated
    flown = [float(row["qos:detector.fps"]) for row in rows if row["qos:detector.fps"]]
    assert values[-1] == flown[-1]
    assert len(changes) >= len({*flown})  # every value flown was logged
    assert "infeasible" in changes[-1]
    # the report draws the confidence margin the planner kept: in the log from the first
    # plan on, z·σ of a pack and a flight power not yet known to better than a few Wh
    planned = [row for row in rows if row["plan_status"] != "none"]
    assert planned
    assert all(float(row["confidence_margin_j"]) > 1800.0 for row in planned)
    assert all(row["confidence_margin_j"] == "" for row in rows[:rows.index(planned[0])])
    assert "![margin](margin.png)" in (out / "report.md").read_text()
    assert (out / "margin.png").stat().st_size > 0

"""A pack named by its smart battery's serial over a real flight (issue 30): the SITL
(JSBSim, MAVLink over loopback, lockstep) has a smart pack whose gauge answers
SMART_BATTERY_INFO with serial ``SITL<seed>`` (a firmware with the sender: the scenario's
``autopilot_smart_battery_info``); the daemon names no pack, so the serial names it,
``sn:SITL<seed>``, and the flight starts from the logbook's prior for that pack and
writes its posterior to it.

docs/ardupilot.md rows: "SMART_BATTERY_INFO on request", "SMART_BATTERY_INFO serial_number
as the pack's identity"."""

from __future__ import annotations

import functools
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from sitl_helpers import ENV, SITL, DaemonRun, stop

from emplan_mav.bench.daemon import free_udp_port, sitl_mission_text
from emplan_mav.core.energy.pack_logbook import FlightSummary, prior_for_flight, record_flight
from emplan_mav.shell import logbook_file

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
SPEEDUP = 10.0
SEED = 7
PACK = f"sn:SITL{SEED}"
_mission_text = functools.partial(sitl_mission_text,
                                  source=REPO / "missions" / "agriculture.yaml")


def _sitl(root: Path, port: int) -> subprocess.Popen[bytes]:
    with (root / "sitl.log").open("wb") as out:
        return subprocess.Popen(
            [sys.executable, "-c", SITL, "--scenario", str(root / "scenario.yaml"),
             "--lockstep", "--lockstep-timeout", "1", "--lockstep-max-speedup", str(SPEEDUP),
             "--speedup", str(SPEEDUP), "--duration", "3000", "--out",
             f"udp:127.0.0.1:{port}"], stdout=out, stderr=subprocess.STDOUT, env=ENV, cwd=root)


def test_the_smart_batterys_serial_names_the_pack_and_its_prior_is_used(
        tmp_path: Path) -> None:
    root = tmp_path
    line = "  reserve_fraction: 0.20\n"
    text = _mission_text(survey_s=40.0)
    assert line in text
    (root / "mission.yaml").write_text(
        text.replace(line, line + "  smart_battery: {capacity_std_fraction: 0.03}\n"))
    sc = yaml.safe_load((REPO / "sim" / "scenarios" / "default.yaml").read_text())
    sc.update(seed=SEED, initial_mode="GUIDED", autopilot_smart_battery_info=True)
    sc["battery"].update(smart=True, capacity_factor=0.96)
    (root / "scenario.yaml").write_text(yaml.safe_dump(sc, sort_keys=False))
    # the logbook knows the pack by its serial: three flights at 96 % of the label
    t0 = time.time() - 3600.0
    rec = None
    for k in range(3):
        rec = record_flight(rec, PACK, FlightSummary(
            f"F{k}", "agriculture-survey", t0, 0.96, 0.012, 0.05, 0.005, 30.0, 0.4, 0.02),
            t0, f"SITL{SEED}")
    assert rec is not None
    (root / "state").mkdir()
    logbook_file.save(logbook_file.logbook_path(root / "state"), {PACK: rec})
    expected = prior_for_flight(rec, PACK, time.time(), 0.05)
    port = free_udp_port()
    (root / "daemon.yaml").write_text(
        f"connection: udpin:127.0.0.1:{port}\nmission: mission.yaml\nstate_dir: state\n"
        "tlog: state/flight.tlog\ncheckpoint_period_s: 2\n")  # no battery.pack_id
    run = DaemonRun(root, port, _sitl(root, port))
    with (root / "daemon.log").open("ab") as out:
        run.daemon = subprocess.Popen(
            [sys.executable, "-m", "emplan_mav.shell.daemon", "--config",
             str(root / "daemon.yaml")], stdout=out, stderr=subprocess.STDOUT, env=ENV,
            cwd=root)
    try:
        st = run.wait(lambda s: s.get("pack") is not None, 90, "the serial names the pack")
        pack = st["pack"]
        assert (pack["id"], pack["identity"], pack["serial_number"]) == (
            PACK, "serial", f"SITL{SEED}")
        prior = pack["prior"]
        assert prior["source"] == "logbook", pack
        assert prior["cycles"] == 3
        # the record's 96 % less the stated fade of one cycle, its σ walked an hour and a
        # cycle (not the label's ±5 %)
        assert prior["capacity_factor"] == pytest.approx(expected.capacity_factor)
        assert prior["capacity_factor_std"] == pytest.approx(expected.capacity_factor_std,
                                                             rel=0.01)
        assert prior["capacity_factor_std"] < 0.02
        flying = run.wait(lambda s: s["engine"]["active"]
                          and s["engine"]["battery_consumed_j"] > 0, 90, "flying")
        assert flying["pack"]["id"] == PACK
        done = run.wait(lambda s: s["engine"]["complete"], 180, "mission complete")
        fid = done["flight"]["id"]
        after = logbook_file.load(logbook_file.logbook_path(root / "state"))[PACK]
        assert after.cycles == 4
        assert after.flights[-1].flight_id == fid
        assert after.serial_number == f"SITL{SEED}"
        assert after.flights[-1].prior_capacity_factor == pytest.approx(
            prior["capacity_factor"])
        assert "smart battery capacity used" in (root / "daemon.log").read_text()
    finally:
        stop(run.daemon, run.sitl)

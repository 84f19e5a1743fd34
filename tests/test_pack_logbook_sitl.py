"""The pack logbook over a real flight (issue 30): the SITL (JSBSim, MAVLink over loopback,
lockstep) flies a short mission with the daemon configured for pack B07; at the mission's
end the logbook holds the flight's posterior, and the next flight, on a new boot, starts
from it. docs/ardupilot.md rows: "HEARTBEAT armed flag", "HEARTBEAT system_status"."""

from __future__ import annotations

import functools
import subprocess
import sys
from pathlib import Path

import pytest
from sitl_helpers import ENV, SITL, DaemonRun, stop

from emplan_mav.bench.daemon import free_udp_port, sitl_mission_text
from emplan_mav.core.energy.pack_logbook import AgeingModel
from emplan_mav.shell import logbook_file

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
SPEEDUP = 10.0
_mission_text = functools.partial(sitl_mission_text,
                                  source=REPO / "missions" / "agriculture.yaml")


def _sitl(root: Path, port: int, n: int) -> subprocess.Popen[bytes]:
    """A new autopilot boot on a full pack, in lockstep with the daemon (as in
    test_daemon_sitl.py)."""
    with (root / f"sitl{n}.log").open("wb") as out:
        return subprocess.Popen(
            [sys.executable, "-c", SITL, "--scenario", str(root / "scenario.yaml"),
             "--lockstep", "--lockstep-timeout", "1", "--lockstep-max-speedup", str(SPEEDUP),
             "--speedup", str(SPEEDUP), "--duration", "3000", "--out",
             f"udp:127.0.0.1:{port}"], stdout=out, stderr=subprocess.STDOUT, env=ENV, cwd=root)


def _daemon(run: DaemonRun) -> None:
    with (run.root / "daemon.log").open("ab") as out:
        run.daemon = subprocess.Popen(
            [sys.executable, "-m", "emplan_mav.shell.daemon", "--config",
             str(run.root / "daemon.yaml")], stdout=out, stderr=subprocess.STDOUT, env=ENV,
            cwd=run.root)


def test_a_flight_writes_the_logbook_and_the_next_starts_from_it(tmp_path: Path) -> None:
    root = tmp_path
    (root / "mission.yaml").write_text(_mission_text(survey_s=40.0))
    scenario = (REPO / "sim" / "scenarios" / "default.yaml").read_text()
    (root / "scenario.yaml").write_text(
        scenario.replace("initial_mode: LOITER", "initial_mode: GUIDED"))
    port = free_udp_port()
    (root / "daemon.yaml").write_text(
        f"connection: udpin:127.0.0.1:{port}\nmission: mission.yaml\nstate_dir: state\n"
        "tlog: state/flight.tlog\ncheckpoint_period_s: 2\nbattery: {pack_id: B07}\n")
    run = DaemonRun(root, port, _sitl(root, port, 0))
    _daemon(run)
    try:
        st = run.wait(lambda s: s.get("pack") is not None, 60, "daemon up")
        assert st["pack"]["prior"]["source"] == "label"  # a pack the logbook does not know
        done = run.wait(lambda s: s["engine"]["complete"], 180, "flight 1 complete")
        fid = done["flight"]["id"]
        assert fid is not None
        rec = logbook_file.load(root / "state" / "packs.json")["B07"]
        assert rec.cycles == 1
        assert [f.flight_id for f in rec.flights] == [fid]
        # the posterior is the filter's at the end of the flight: it learnt something
        assert rec.capacity_factor_std < 0.05
        assert rec.flights[0].consumed_wh > 1.0
        assert 0.0 < rec.flights[0].end_soc < 1.0
        stop(run.daemon, run.sitl)
        # a new boot on a full pack (the SITL's default one: the same pack B07)
        run.sitl = _sitl(root, port, 1)
        _daemon(run)
        st = run.wait(lambda s: s["guiding"] and s["engine"]["active"]
                      and s["engine"]["battery_consumed_j"] > 0, 90, "flight 2 flying")
        # flight 1's last checkpoint (it loitered on after the mission), retired at
        # start-up, updated its record: one cycle still, its end the checkpoint's
        rec = logbook_file.load(root / "state" / "packs.json")["B07"]
        assert rec.cycles == 1
        assert [f.flight_id for f in rec.flights] == [fid]
        prior = st["pack"]["prior"]
        assert prior["source"] == "logbook", st["pack"]
        # less the stated fade of one cycle (one flight fits no fade)
        assert prior["capacity_factor"] == pytest.approx(rec.capacity_factor
                                                         - AgeingModel().fade_per_cycle)
        # walked one cycle, never looser than the label's ±5 % (a 40 s survey learns little)
        assert rec.capacity_factor_std < prior["capacity_factor_std"] <= 0.05
        assert st["engine"]["capacity_factor"] == pytest.approx(prior["capacity_factor"],
                                                                abs=0.01)
        assert prior["cycles"] == 1
        assert st["flight"]["id"] not in (None, fid)
    finally:
        stop(run.daemon, run.sitl)

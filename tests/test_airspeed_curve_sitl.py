"""The power–airspeed curve learnt in a real flight (issue 26): the SITL (JSBSim, MAVLink
over loopback, lockstep) flies a short survey in 5 m/s of wind with turbulence and gusts
while the daemon flies the identification manoeuvre; the learnt curve is compared with the
SITL's truth at each airspeed flown. docs/ardupilot.md row: GUIDED_CHANGE_SPEED (param3,
the rate limit the manoeuvre's changes are sent with)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from emplan_mav.lab.airspeed_report import TARGET_ERROR_FRAC, compare
from emplan_mav.lab.runreport import floats, read_csv
from emplan_mav.lab.simrun import FlightSpec, flight_scenario, fly

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
SPEEDS = (14.0, 16.0, 19.0)


def _mission(tmp: Path) -> Path:
    """missions/agriculture-airspeed.yaml with a 420 s survey: 120 s for the energy
    estimator to learn, then 100 s at each speed (settle 15 s) at 0.5 m/s²."""
    text = (REPO / "missions" / "agriculture-airspeed.yaml").read_text(encoding="utf-8")
    old = ("    end: {duration_s: 600}\n"
           "    identify_airspeed: {speeds_mps: [14.0, 16.0, 19.0], dwell_s: 150, "
           "settle_s: 20}\n")
    assert old in text
    text = text.replace(old, "    end: {duration_s: 420}\n"
                             "    identify_airspeed: {speeds_mps: [14.0, 16.0, 19.0], "
                             "dwell_s: 100, settle_s: 15}\n")
    path = tmp / "mission.yaml"
    path.write_text(text, encoding="utf-8")
    return path


def test_the_learnt_curve_meets_the_truth_at_the_speeds_flown(tmp_path: Path) -> None:
    # as emplan-mav sim flies it: the operator has switched to GUIDED
    scenario = flight_scenario(REPO / "sim" / "scenarios" / "campaign-w5-cap100.yaml",
                               tmp_path)
    spec = FlightSpec(policy="mpc", mission_path=_mission(tmp_path), scenario=str(scenario),
                      seed=3, speedup=None, max_sim_s=480.0, out_dir=tmp_path / "run")
    logs = fly(spec, show_progress=False)
    folder = logs.folder
    curve, points = compare(folder, settle_s=15.0, stage="survey")
    assert curve is not None, (folder / "daemon.log").read_text()[-3000:]
    assert curve.segments >= 3
    assert [p.airspeed_mps for p in points] == list(SPEEDS)
    for p in points:
        # within 5 % of the truth, with a σ that says something (under 15 % itself), and
        # the truth inside 2σ (the issue's ±1σ is reported by replay: docs/algorithm.md)
        assert abs(p.error_frac) < TARGET_ERROR_FRAC, p
        assert p.learnt_std_w < 0.15 * p.truth_w, p
        assert abs(p.learnt_w - p.truth_w) < 2.0 * p.learnt_std_w, p
    # the manoeuvre's changes were flown at the tunable's 0.5 m/s² (GUIDED_CHANGE_SPEED
    # param3), not as steps
    truth = read_csv(folder / "truth.csv")
    t, target = floats(truth, "t_s"), floats(truth, "airspeed_target_mps")
    rate = np.abs(np.diff(target)) / np.diff(t)
    assert 0.4 < float(rate.max()) <= 0.5 + 1e-6
    assert set(SPEEDS) <= set(np.round(target, 3).tolist())

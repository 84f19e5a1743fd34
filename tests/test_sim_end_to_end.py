"""Layer 3 regression subset: ``emplan-mav sim`` flies a 10-minute mission, the SITL bridge
and the daemon as separate processes over loopback UDP, for two seeds."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def ten_minute_mission(tmp_path_factory: pytest.TempPathFactory) -> Path:
    text = (REPO / "missions" / "agriculture.yaml").read_text()
    assert "end: {duration_s: 1800}" in text
    text = text.replace("end: {duration_s: 1800}", "end: {duration_s: 540}")
    path = tmp_path_factory.mktemp("mission") / "agriculture-10min.yaml"
    path.write_text(text)
    return path


@pytest.mark.slow
@pytest.mark.timeout(600)
@pytest.mark.parametrize("seed", [1, 2])
def test_ten_minute_mission_regression(ten_minute_mission: Path, tmp_path: Path,
                                       seed: int) -> None:
    out = tmp_path / "run"
    r = subprocess.run(
        [sys.executable, "-m", "emplan_mav", "sim", str(ten_minute_mission), "--scenario",
         "default", "--seed", str(seed), "--speedup", "10", "--baselines", "", "--out",
         str(out), "--json"],
        capture_output=True, text=True, cwd=tmp_path, timeout=560, check=False)
    assert r.returncode == 0, r.stderr[-3000:]
    summary = json.loads(r.stdout)
    assert summary == json.loads((out / "summary.json").read_text())
    assert summary["completed"] is True
    assert summary["reserve_violated"] is False
    assert summary["reserve_left_wh"] >= summary["reserve_required_wh"]
    assert summary["crosstrack_rms_m"] < 2.0
    assert 0.0 < summary["mission_value"] <= 1.0
    assert summary["prediction_mape_60s"] < 25.0
    for name in ("flight.tlog", "run.csv", "truth.csv", "daemon.log"):
        assert (out / "mpc" / name).stat().st_size > 0
    assert (out / "report.md").read_text().startswith("# emplan-mav simulated flight")

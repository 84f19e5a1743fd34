"""Checkpoints: atomic, checksummed, corrupted ones ignored; the engine resumes from one."""

from __future__ import annotations

import asyncio
import json
import os
import time
from pathlib import Path

import pytest

from emplan_mav.core.lifecycle import MAV_STATE_ACTIVE, Resume, Retire
from emplan_mav.core.records import BatteryRecord, NavRecord
from emplan_mav.shell.config import DaemonConfig
from emplan_mav.shell.daemon import (
    CHECKPOINT_NAME,
    FLIGHTS_DIR,
    PENDING_MISSION_NAME,
    Daemon,
    read_checkpoint,
    write_checkpoint,
)
from emplan_mav.shell.missionfile import load_mission, read_mission_text

REPO = Path(__file__).resolve().parents[1]
MISSION = REPO / "missions" / "agriculture.yaml"
BODY = {"format": "emplan-mav-checkpoint", "version": 1, "mission": "m",
        "mission_sha256": "x", "t_s": 12.0, "engine": {"a": [1.0, 2.0]}}


def test_roundtrip_and_no_temp_left(tmp_path: Path) -> None:
    path = tmp_path / "cp.json"
    write_checkpoint(path, BODY)
    assert read_checkpoint(path) == BODY
    assert os.listdir(tmp_path) == ["cp.json"]
    assert (path.stat().st_mode & 0o777) == 0o600


def test_replace_is_atomic_against_a_failed_write(tmp_path: Path) -> None:
    path = tmp_path / "cp.json"
    write_checkpoint(path, BODY)
    with pytest.raises(ValueError, match="Out of range float"):
        write_checkpoint(path, {**BODY, "t_s": float("nan")})  # fails before touching disk
    assert read_checkpoint(path) == BODY


@pytest.mark.parametrize("damage", ["truncate", "flip", "garbage", "empty", "no-digest",
                                    "wrong-format"])
def test_corrupted_checkpoint_is_ignored_with_a_log_line(
        tmp_path: Path, damage: str, caplog: pytest.LogCaptureFixture) -> None:
    path = tmp_path / "cp.json"
    write_checkpoint(path, BODY)
    data = path.read_bytes()
    if damage == "truncate":
        data = data[: len(data) // 2]
    elif damage == "flip":
        i = data.index(b"12.0")
        data = data[:i] + b"13.0" + data[i + 4:]
    elif damage == "garbage":
        data = bytes(range(256))
    elif damage == "empty":
        data = b""
    elif damage == "no-digest":
        data = data.split(b"\n")[0] + b"\n"
    else:
        line = json.dumps({**BODY, "format": "other"})
        import hashlib
        data = f"{line}\n{hashlib.sha256(line.encode()).hexdigest()}\n".encode()
    path.write_bytes(data)
    with caplog.at_level("WARNING"):
        assert read_checkpoint(path) is None
    assert any("checkpoint corrupted" in r.getMessage() for r in caplog.records)


def _daemon(state: Path) -> Daemon:
    cfg = DaemonConfig(connection="udpin:127.0.0.1:0", mission=MISSION, state_dir=state,
                       control_socket=state / "c.sock")
    return Daemon(cfg, load_mission(MISSION), read_mission_text(MISSION))


def _fly(d: Daemon, seconds: float) -> None:
    e = d.engine
    e.activate(0.0)
    o = d.mission.origin
    for k in range(int(seconds * 10)):
        t = k / 10.0
        e.on_nav(NavRecord(t, o.lat_deg + 0.001, o.lon_deg, o.alt_amsl_m + 80, 80.0, 16.0,
                           0.0, 0.0))
        e.on_battery(BatteryRecord(t, 15.8, 6.0 + 0.5 * (k % 7), energy_consumed_j=90.0 * t))


def _heard(d: Daemon, t_s: float, armed: bool = True,
           status: int = MAV_STATE_ACTIVE) -> Resume | Retire:
    """The restarted daemon hears the vehicle: same boot when ``t_s`` continues the
    checkpoint's clock (written a moment ago on the wall clock)."""
    return d.decide(t_s, armed, status, time.time())


def test_daemon_resumes_from_its_checkpoint(tmp_path: Path) -> None:
    d = _daemon(tmp_path)
    _fly(d, 30.0)
    d.clock.advance(30.0)
    write_checkpoint(tmp_path / CHECKPOINT_NAME, d.checkpoint_body())
    fresh = _daemon(tmp_path)
    fresh.restore_checkpoint()
    assert not fresh.decided  # nothing is commanded nor written before the vehicle is heard
    fresh.mode, fresh.link_up = 15, True
    fresh.guidance_step(30.5)
    assert fresh.setpoints == 0
    assert not fresh._guided
    assert isinstance(_heard(fresh, 32.0), Resume)
    assert fresh.restored_from == 30.0
    assert fresh.engine.active
    before, after = d.engine.status(30.0), fresh.engine.status(30.0)
    assert after.flight_power_w == pytest.approx(before.flight_power_w)
    assert after.stage == before.stage


def test_checkpoint_of_another_mission_is_ignored(tmp_path: Path,
                                                  caplog: pytest.LogCaptureFixture) -> None:
    d = _daemon(tmp_path)
    _fly(d, 5.0)
    body = d.checkpoint_body()
    body["mission_sha256"] = "0" * 64
    write_checkpoint(tmp_path / CHECKPOINT_NAME, body)
    fresh = _daemon(tmp_path)
    with caplog.at_level("WARNING"):
        fresh.restore_checkpoint()
    assert fresh.decided
    assert fresh.restored_from is None
    assert not fresh.engine.active
    assert any("another mission" in r.getMessage() for r in caplog.records)
    # not lost: moved to the history with the reason
    (record,) = (tmp_path / FLIGHTS_DIR).iterdir()
    assert read_checkpoint(record / CHECKPOINT_NAME) == body
    assert "another mission" in json.loads((record / "end.json").read_text())["reason"]
    assert not (tmp_path / CHECKPOINT_NAME).exists()


def test_corrupted_daemon_checkpoint_starts_fresh(tmp_path: Path) -> None:
    (tmp_path / CHECKPOINT_NAME).write_bytes(b"{\"format\": \"emplan-mav-checkpoint\"\n00\n")
    fresh = _daemon(tmp_path)
    fresh.restore_checkpoint()
    assert fresh.restored_from is None
    assert not fresh.engine.active


def test_a_mission_waiting_for_the_stage_end_survives_a_restart(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """An upload accepted for the end of the stage is kept in the state directory: after a
    crash the resumed daemon swaps it in as it would have; once swapped it is gone, and a
    stale one is not applied to a fresh start."""
    d = _daemon(tmp_path)
    _fly(d, 30.0)
    d.clock.advance(30.0)
    text = read_mission_text(MISSION).replace("name: agriculture-survey", "name: next-survey")
    assert "name: next-survey" in text
    ok, detail = asyncio.run(d.on_upload(text, "upload", False))
    assert ok, detail
    assert d.status_dict()["pending_swap"] == "next-survey"
    write_checkpoint(tmp_path / CHECKPOINT_NAME, d.checkpoint_body())
    # SIGKILL: a new process on the same state
    fresh = _daemon(tmp_path)
    fresh.restore_checkpoint()
    assert isinstance(_heard(fresh, 31.0), Resume)
    assert fresh.restored_from == 30.0
    assert fresh.status_dict()["pending_swap"] == "next-survey"
    assert fresh.mission.name == "agriculture-survey"  # still flying the stage it was in
    swapped = fresh.engine._swap(31.0)
    fresh._events(swapped)
    assert fresh.mission.name == "next-survey"
    assert fresh.status_dict()["pending_swap"] is None
    assert not (tmp_path / PENDING_MISSION_NAME).exists()
    # a pending upload whose flight is over is not dropped: with no flight to wait for,
    # it is swapped in at once, and status shows it
    (tmp_path / PENDING_MISSION_NAME).write_text(text)
    (tmp_path / CHECKPOINT_NAME).unlink()
    cold = _daemon(tmp_path)
    cold.restore_checkpoint()
    st = cold.status_dict()
    assert st["pending_swap"] is None
    assert st["mission"] == "next-survey"
    assert not (tmp_path / PENDING_MISSION_NAME).exists()
    # one that is no longer valid is refused with the reason, and kept
    (tmp_path / PENDING_MISSION_NAME).write_text(text.replace("cell_count: 4",
                                                              "cell_count: four"))
    with caplog.at_level("WARNING"):
        broken = _daemon(tmp_path)
        broken.restore_checkpoint()
    assert broken.mission.name == "agriculture-survey"
    assert (tmp_path / "pending-refused.yaml").exists()
    assert any("pending mission refused" in r.getMessage() and "cell_count" in
               str(getattr(r, "error", "")) for r in caplog.records)

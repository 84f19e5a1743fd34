"""The daemon's side of the pack logbook (issue 30): the config's ``battery.pack_id``, the
flight's prior from the logbook, the posterior written when the flight ends, the power-on
check of the rested voltage, a damaged logbook. Driven, as in test_lifecycle.py, with the
records the decoder makes of the vehicle's messages; the SITL flight is in
test_pack_logbook_sitl.py. docs/ardupilot.md rows: "HEARTBEAT armed flag",
"HEARTBEAT system_status"."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from test_lifecycle import _fly, _hb, _Link

from emplan_mav.core.energy.pack_logbook import AgeingModel, FlightSummary, record_flight
from emplan_mav.core.lifecycle import MAV_STATE_STANDBY
from emplan_mav.core.mission import MissionError
from emplan_mav.core.records import BatteryRecord
from emplan_mav.shell import logbook_file
from emplan_mav.shell.config import DaemonConfig, parse_config
from emplan_mav.shell.daemon import CHECKPOINT_NAME, Daemon, read_checkpoint
from emplan_mav.shell.missionfile import load_mission, read_mission_text

REPO = Path(__file__).resolve().parents[1]
MISSION = REPO / "missions" / "agriculture.yaml"  # 4 cells, 5000 mAh, ±5 %
T0 = 1_800_000_000.0
#: the next flight's prior of _logbook's pack: its 92 % less the stated fade of one cycle
#: (its flights were logged without their prior: no fade is fitted)
G = 0.92 - AgeingModel().fade_per_cycle


def _daemon(state: Path, pack_id: str | None = "B07") -> Daemon:
    cfg = DaemonConfig(connection="udpin:127.0.0.1:0", mission=MISSION, state_dir=state,
                       control_socket=state / "c.sock", pack_id=pack_id)
    d = Daemon(cfg, load_mission(MISSION), read_mission_text(MISSION),
               unix_time=lambda: T0 + 3600.0)
    d.link = _Link()  # type: ignore[assignment]
    d.restore_checkpoint()
    d.mode, d.link_up = 15, True
    return d


def _logbook(state: Path, g: float = 0.92, rest_v: float = 16.70) -> None:
    rec = None
    for k in range(3):
        s = FlightSummary(f"F{k}", "m", T0, g, 0.015, 0.06, 0.006, 50.0, 0.3, 0.02,
                          rest_v + 0.01 * k)
        rec = record_flight(rec, "B07", s, T0)
    assert rec is not None
    logbook_file.save(logbook_file.logbook_path(state), {"B07": rec})


def test_the_config_names_the_pack() -> None:
    base = "connection: udpin:0.0.0.0:14550\nmission: m.yaml\nstate_dir: s\n"
    assert parse_config(base).pack_id is None
    assert parse_config(base + "battery: {pack_id: B07}\n").pack_id == "B07"
    with pytest.raises(MissionError, match=r"battery\.pack_id.*expected a pack id"):
        parse_config(base + "battery: {pack_id: 'B 07/x'}\n")
    with pytest.raises(MissionError, match="unknown key 'pack'"):
        parse_config(base + "battery: {pack: B07}\n")


def test_the_command_line_names_the_pack() -> None:
    import argparse

    from emplan_mav.shell.config import add_override_arguments, apply_overrides

    p = argparse.ArgumentParser()
    add_override_arguments(p)
    base = ["--connection", "udpin:127.0.0.1:14550", "--mission", "m.yaml", "--state-dir", "s"]
    assert apply_overrides(None, p.parse_args(base)).pack_id is None
    assert apply_overrides(None, p.parse_args([*base, "--pack-id", "B07"])).pack_id == "B07"
    with pytest.raises(MissionError, match="pack-id"):
        apply_overrides(None, p.parse_args([*base, "--pack-id", "B 07"]))


def test_without_a_pack_nothing_changes(tmp_path: Path) -> None:
    d = _daemon(tmp_path, None)
    assert d.engine.pack_prior is None
    assert "pack" not in d.checkpoint_body()
    assert d.status_dict()["pack"] is None
    _fly(d, 0.0, 5.0)
    d._dispatch(_hb(5.1, False, MAV_STATE_STANDBY), 0.0)
    assert not logbook_file.logbook_path(tmp_path).exists()


def test_a_flight_starts_from_the_logbook_and_writes_its_posterior(tmp_path: Path) -> None:
    _logbook(tmp_path)
    d = _daemon(tmp_path)
    p = d.engine.pack_prior
    assert p is not None
    assert p.source == "logbook"
    assert p.capacity_factor == pytest.approx(G)
    assert 0.015 < p.capacity_factor_std < 0.05  # walked one cycle and an hour, not the label
    assert d.engine.battery.params.capacity_prior_factor == p.capacity_factor
    assert d.engine.battery.params.capacity_std_frac == p.capacity_factor_std
    assert d.engine.battery.params.r_internal_ohm == 0.06
    assert d.status_dict()["pack"]["prior"]["capacity_factor"] == p.capacity_factor
    _fly(d, 0.0, 40.0)
    st = d.engine.status(40.0)
    assert st.capacity_factor == pytest.approx(0.92, abs=0.05)
    assert d.checkpoint_body()["pack"]["prior"]["source"] == "logbook"
    fid = d.flight_id
    assert fid is not None
    d._dispatch(_hb(40.1, False, MAV_STATE_STANDBY), 0.0)
    rec = logbook_file.load(logbook_file.logbook_path(tmp_path))["B07"]
    assert rec.cycles == 4
    assert rec.flights[-1].flight_id == fid
    assert rec.flights[-1].rest_voltage_v is None  # it was never rested in this test
    assert rec.capacity_factor == pytest.approx(st.capacity_factor, abs=0.01)
    # the next flight starts from that posterior
    nxt = d.engine.pack_prior
    assert nxt is not None
    assert nxt.capacity_factor == pytest.approx(rec.capacity_factor - nxt.fade_per_cycle)
    assert nxt.fade_per_cycle > 0
    assert nxt.cycles == 4


def test_a_pack_swapped_under_the_same_id_is_caught_at_power_on(tmp_path: Path) -> None:
    _logbook(tmp_path, rest_v=16.70)
    d = _daemon(tmp_path)
    logged_std = d.engine.battery.params.capacity_std_frac
    d._dispatch(_hb(1.0, False, MAV_STATE_STANDBY), 0.0)
    d._dispatch(BatteryRecord(1.0, 16.05, 0.3), 0.0)  # rested, far below 16.7 V
    texts = [w["text"] for w in d.warnings]
    assert any("pack B07: rested voltage 16.05 V" in t and "another pack" in t
               for t in texts), texts
    assert d.engine.pack_prior is not None
    assert d.engine.pack_prior.source == "widened"
    assert d.engine.battery.params.capacity_std_frac > max(logged_std, 0.05)
    assert d.status_dict()["pack"]["rest_check"]["agrees"] is False


def test_the_same_pack_rested_as_logged_keeps_its_prior(tmp_path: Path) -> None:
    _logbook(tmp_path, rest_v=16.70)
    d = _daemon(tmp_path)
    d._dispatch(_hb(1.0, False, MAV_STATE_STANDBY), 0.0)
    d._dispatch(BatteryRecord(1.0, 16.72, 0.3), 0.0)
    assert not d.warnings
    assert d.engine.pack_prior is not None
    assert d.engine.pack_prior.source == "logbook"
    _fly(d, 2.0, 10.0)
    d._dispatch(_hb(12.1, False, MAV_STATE_STANDBY), 0.0)
    rec = logbook_file.load(logbook_file.logbook_path(tmp_path))["B07"]
    assert rec.flights[-1].rest_voltage_v == 16.72


def test_a_damaged_logbook_is_refused_and_the_flight_flies_on_the_label(
        tmp_path: Path) -> None:
    _logbook(tmp_path)
    path = logbook_file.logbook_path(tmp_path)
    body = json.loads(path.read_text())
    body["packs"]["B07"]["cycles"] = -1
    damaged = json.dumps(body)
    path.write_text(damaged)
    d = _daemon(tmp_path)
    st = d.status_dict()["pack"]
    assert "packs.B07.cycles" in st["error"]
    assert str(path) in st["error"]
    assert st["prior"]["source"] == "label (logbook refused)"
    assert d.engine.battery.params.capacity_prior_factor == 1.0
    assert d.engine.battery.params.capacity_std_frac == 0.05  # the mission's label
    _fly(d, 0.0, 10.0)
    d._dispatch(_hb(10.1, False, MAV_STATE_STANDBY), 0.0)  # flight ends: not written over
    assert path.read_text() == damaged
    left = read_checkpoint(tmp_path / CHECKPOINT_NAME)
    assert left is not None


def test_status_shows_the_pack_and_its_prior(tmp_path: Path) -> None:
    from emplan_mav.shell import status

    _logbook(tmp_path)
    d = _daemon(tmp_path)
    st = d.status_dict()
    assert st["pack"]["id"] == "B07"
    assert st["engine"]["capacity_factor"] == pytest.approx(G)  # before a sample: the prior
    text = status.render(st)
    assert "B07: prior 92.0 % ± " in text
    assert "(logbook, 3 cycles)" in text


def test_complete_then_landed_is_one_cycle_ending_at_the_landing(tmp_path: Path) -> None:
    """Logged at mission complete, then again at the disarm: one cycle, whose end state of
    charge is the landing's (what the charger will put back)."""
    from emplan_mav.core.events import MissionComplete

    _logbook(tmp_path)
    d = _daemon(tmp_path)
    _fly(d, 0.0, 20.0)
    d.engine.complete = True  # the mission's last stage done (the SITL test flies one)
    d._on_mission_complete(MissionComplete(20.0, d.mission.name))
    at_complete = logbook_file.load(logbook_file.logbook_path(tmp_path))["B07"]
    assert at_complete.cycles == 4
    _fly(d, 20.1, 30.0, amps=20.0)  # loiter and land on the same pack
    d._dispatch(_hb(50.2, False, MAV_STATE_STANDBY), 0.0)
    landed = logbook_file.load(logbook_file.logbook_path(tmp_path))["B07"]
    assert landed.cycles == 4
    assert landed.flights[-1].flight_id == at_complete.flights[-1].flight_id
    assert landed.flights[-1].consumed_wh > at_complete.flights[-1].consumed_wh
    assert landed.flights[-1].end_soc < at_complete.flights[-1].end_soc

"""A smart battery's serial as the pack's identity (issue 30): the rules
(core/energy/pack_logbook.py serial_text, serial_pack_id, serial_check, the record's
``serial_number`` in the logbook's version 2, a version-1 logbook still read) and the
daemon's seam (shell/daemon.py _pack_identity, shell/pack_use.py on_serial), driven as in
test_pack_daemon.py with the records the decoder makes. The SITL flight is in
test_pack_serial_sitl.py. docs/ardupilot.md row: "SMART_BATTERY_INFO on request"."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from mission_helpers import trusting_a_smart_battery
from test_lifecycle import _fly, _hb, _Link

from emplan_mav.core.energy.pack_logbook import (
    LOGBOOK_VERSION,
    FlightSummary,
    LogbookError,
    PackRecord,
    from_json,
    record_flight,
    serial_check,
    serial_pack_id,
    serial_text,
    to_json,
    valid_record_id,
)
from emplan_mav.core.lifecycle import MAV_STATE_STANDBY
from emplan_mav.core.records import BatteryRecord, SmartBatteryRecord
from emplan_mav.shell import logbook_file
from emplan_mav.shell.config import DaemonConfig
from emplan_mav.shell.daemon import Daemon
from emplan_mav.shell.missionfile import load_mission, read_mission_text

T0 = 1_800_000_000.0


def _summary(fid: str, g: float = 0.93, rest_v: float | None = 16.7) -> FlightSummary:
    return FlightSummary(fid, "m", T0, g, 0.015, 0.06, 0.006, 50.0, 0.3, 0.02, rest_v)


@pytest.mark.parametrize(("raw", "text"), [
    ("SITL3", "SITL3"), ("  AB-12.x_9  ", "AB-12.x_9"), ("SN 1234/5", "SN_1234_5"),
    ("A\x00\x00", "A"), (None, None), ("", None), ("\x00" * 16, None), ("    ", None),
    ("0000000000", None), ("----", None), ("\ufffd\ufffd", None),
])
def test_a_serial_is_an_identity_unless_blank(raw: str | None, text: str | None) -> None:
    assert serial_text(raw) == text
    assert serial_pack_id(raw) == (None if text is None else f"sn:{text}")


def test_a_long_serial_fits_a_record_id() -> None:
    pid = serial_pack_id("X" * 40)
    assert pid is not None
    assert len(pid) == 32
    assert valid_record_id(pid)
    assert valid_record_id("B07")
    assert not valid_record_id("sn:")
    assert not valid_record_id("sn:a b")
    assert not valid_record_id("B 07")


def test_a_serial_differing_from_the_records_is_reported() -> None:
    rec = record_flight(None, "B07", _summary("F0"), T0, "ABC1")
    assert rec.serial_number == "ABC1"
    assert serial_check(rec, "ABC1") is None
    assert serial_check(None, "ABC1") is None
    reason = serial_check(rec, "ZZZ9")
    assert reason is not None
    assert "ZZZ9" in reason
    assert "ABC1" in reason
    # a flight with no serial reported keeps the record's; one with another replaces it
    assert record_flight(rec, "B07", _summary("F1"), T0).serial_number == "ABC1"
    assert record_flight(rec, "B07", _summary("F2"), T0, "ZZZ9").serial_number == "ZZZ9"


def test_the_serial_round_trips_and_a_version_1_logbook_is_read() -> None:
    rec = record_flight(None, "sn:ABC1", _summary("F0"), T0, "ABC1")
    body = to_json({"sn:ABC1": rec})
    assert body["version"] == LOGBOOK_VERSION == 2
    assert from_json(json.loads(json.dumps(body))) == {"sn:ABC1": rec}
    # version 1: no serial, no flight priors
    old = json.loads(json.dumps(to_json({"B07": record_flight(None, "B07", _summary("F0"),
                                                                T0)})))
    old["version"] = 1
    del old["packs"]["B07"]["serial_number"]
    for f in old["packs"]["B07"]["flights"]:
        del f["prior_capacity_factor"], f["prior_capacity_factor_std"]
    read = from_json(old)["B07"]
    assert read.serial_number is None
    assert read.flights[0].prior_capacity_factor is None
    bad = json.loads(json.dumps(body))
    bad["packs"]["sn:ABC1"]["serial_number"] = "a b"
    with pytest.raises(LogbookError, match=r"packs\.sn:ABC1\.serial_number"):
        from_json(bad)
    bad["packs"]["sn:ABC1"]["serial_number"] = "ABC1"
    bad["version"] = 3
    with pytest.raises(LogbookError, match="unsupported version 3"):
        from_json(bad)


# ------------------------------------------------------------------ the daemon's seam


def _daemon(state: Path, pack_id: str | None = None) -> Daemon:
    path = trusting_a_smart_battery(state / "smart.yaml")
    cfg = DaemonConfig(connection="udpin:127.0.0.1:0", mission=path, state_dir=state,
                       control_socket=state / "c.sock", pack_id=pack_id)
    d = Daemon(cfg, load_mission(path), read_mission_text(path),
               unix_time=lambda: T0 + 3600.0)
    d.link = _Link()  # type: ignore[assignment]
    d.restore_checkpoint()
    d.mode, d.link_up = 15, True
    return d


def _logbook(state: Path, pid: str, serial: str | None, g: float = 0.92) -> PackRecord:
    rec = None
    for k in range(3):
        rec = record_flight(rec, pid, _summary(f"F{k}", g, 16.70 + 0.01 * k), T0, serial)
    assert rec is not None
    logbook_file.save(logbook_file.logbook_path(state), {pid: rec})
    return rec


def _smart(t_s: float, serial: str | None, full_mah: float | None = 1550.0
           ) -> SmartBatteryRecord:
    return SmartBatteryRecord(t_s, 0, full_mah, 1600.0, None, None, serial)


def test_with_no_pack_named_the_serial_names_it_and_its_prior_is_used(tmp_path: Path) -> None:
    rec = _logbook(tmp_path, "sn:SITL3", "SITL3")
    d = _daemon(tmp_path)
    assert d.pack is None
    d._dispatch(_hb(1.0, False, MAV_STATE_STANDBY), 0.0)
    d._dispatch(BatteryRecord(1.0, 16.72, 0.3), 0.0)  # rested, as logged
    d._dispatch(_smart(2.0, "SITL3"), 0.0)
    assert d.pack is not None
    st = d.status_dict()["pack"]
    assert (st["id"], st["identity"], st["serial_number"]) == ("sn:SITL3", "serial", "SITL3")
    assert st["prior"]["source"] == "logbook"
    assert d.engine.pack_prior is not None
    assert d.engine.pack_prior.cycles == rec.cycles
    assert d.engine.battery.params.capacity_prior_factor == st["prior"]["capacity_factor"]
    # the power-on check ran on the rested voltage already seen, and agreed
    assert st["rest_check"]["agrees"] is True
    # the gauge's capacity is still fused, after the prior (not lost to its restart)
    assert d.engine._pack_reports.last is not None
    assert d.engine._pack_reports.last[1] is True
    # the flight's posterior goes to the serial's record, the serial kept
    _fly(d, 3.0, 10.0)
    d._dispatch(_hb(13.1, False, MAV_STATE_STANDBY), 0.0)
    after = logbook_file.load(logbook_file.logbook_path(tmp_path))["sn:SITL3"]
    assert after.cycles == rec.cycles + 1
    assert after.serial_number == "SITL3"
    assert after.flights[-1].prior_capacity_factor == st["prior"]["capacity_factor"]


def test_a_new_serial_starts_from_the_label_and_a_blank_one_is_no_identity(
        tmp_path: Path) -> None:
    d = _daemon(tmp_path)
    d._dispatch(_smart(1.0, "\x00" * 16), 0.0)
    assert d.pack is None
    assert d.status_dict()["pack"] is None
    d._dispatch(_smart(2.0, "NEW7"), 0.0)
    assert d.pack is not None
    assert d.pack.pack_id == "sn:NEW7"
    assert d.pack.prior.source == "label"
    # another serial before the flight: another pack
    d._dispatch(_smart(3.0, "OTHER8"), 0.0)
    assert d.pack.pack_id == "sn:OTHER8"


def test_a_serial_after_the_start_does_not_change_the_pack(tmp_path: Path) -> None:
    d = _daemon(tmp_path)
    _fly(d, 0.0, 5.0)
    assert d.engine.active
    d._dispatch(_smart(5.5, "LATE1"), 0.0)
    assert d.pack is None


def test_a_named_pack_keeps_its_serial_and_a_different_one_widens_the_prior(
        tmp_path: Path) -> None:
    _logbook(tmp_path, "B07", "ABC1")
    d = _daemon(tmp_path, "B07")
    logged = d.engine.battery.params.capacity_std_frac
    d._dispatch(_smart(1.0, "ABC1"), 0.0)
    assert not d.warnings
    assert d.pack is not None
    assert d.pack.prior.source == "logbook"
    other = tmp_path / "x"
    other.mkdir()
    _logbook(other, "B07", "ABC1")
    d2 = _daemon(other, "B07")
    d2._dispatch(_smart(1.0, "ZZZ9"), 0.0)
    texts = [w["text"] for w in d2.warnings]
    assert any("pack B07: smart battery serial ZZZ9, the logbook has ABC1" in t
               and "widened" in t for t in texts), texts
    assert d2.engine.pack_prior is not None
    assert d2.engine.pack_prior.source == "widened"
    assert d2.engine.battery.params.capacity_std_frac > max(logged, 0.05)
    assert d2.status_dict()["pack"]["serial_disagrees"] is not None
    # a rested voltage that disagrees too does not widen it twice
    std = d2.engine.pack_prior.capacity_factor_std
    d2._dispatch(_hb(1.5, False, MAV_STATE_STANDBY), 0.0)
    d2._dispatch(BatteryRecord(1.5, 16.05, 0.3), 0.0)
    assert d2.engine.pack_prior.capacity_factor_std == std
    # the flight's end keeps the serial flown
    _fly(d2, 2.0, 10.0)
    d2._dispatch(_hb(12.1, False, MAV_STATE_STANDBY), 0.0)
    rec = logbook_file.load(logbook_file.logbook_path(other))["B07"]
    assert rec.serial_number == "ZZZ9"


def test_packs_show_gives_the_serial(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                     ) -> None:
    from emplan_mav.cli import main

    _logbook(tmp_path, "sn:SITL3", "SITL3")
    assert main(["packs", "--state-dir", str(tmp_path), "show", "sn:SITL3"]) == 0
    out = capsys.readouterr().out
    assert "serial    SITL3" in out
    assert "fade      0.05 % of the label a cycle" in out  # the stated prior: no fit yet
    assert main(["packs", "--state-dir", str(tmp_path), "--json", "show", "sn:SITL3"]) == 0
    assert json.loads(capsys.readouterr().out)["pack"]["serial_number"] == "SITL3"
    _logbook(tmp_path, "B07", None)
    assert main(["packs", "--state-dir", str(tmp_path), "show", "B07"]) == 0
    assert "serial    - (none reported)" in capsys.readouterr().out

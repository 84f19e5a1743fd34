"""The pack logbook (issue 30): the pure model (core/energy/pack_logbook.py) and its file
(shell/logbook_file.py)."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from emplan_mav.core.energy.pack_logbook import (
    AgeingModel,
    ChargeRefusedError,
    FlightSummary,
    PackRecord,
    prior_for_flight,
    record_charge,
    record_flight,
    rest_check,
    widened,
)
from emplan_mav.shell import logbook_file

DAY = 86400.0
T0 = 1_800_000_000.0


def _summary(fid: str, g: float = 0.93, std: float = 0.02, *, end_soc: float = 0.3,
             rest_v: float | None = 16.8, t: float = T0) -> FlightSummary:
    return FlightSummary(flight_id=fid, mission="m", ended_unix_s=t, capacity_factor=g,
                         capacity_factor_std=std, resistance_ohm=0.05,
                         resistance_std_ohm=0.005, consumed_wh=40.0, end_soc=end_soc,
                         end_soc_std=0.02, rest_voltage_v=rest_v)


def _flown(n: int = 1, **kw: float) -> PackRecord:
    rec = None
    for k in range(n):
        rec = record_flight(rec, "B07", _summary(f"F{k}", **kw), T0)  # type: ignore[arg-type]
    assert rec is not None
    return rec


def test_unknown_pack_starts_from_the_label() -> None:
    p = prior_for_flight(None, "B07", T0, 0.08)
    assert (p.capacity_factor, p.capacity_factor_std, p.resistance_ohm, p.source) == (
        1.0, 0.08, None, "label")


def test_the_prior_is_the_posterior_walked_one_cycle() -> None:
    m = AgeingModel()
    rec = _flown()
    p = prior_for_flight(rec, "B07", T0, 0.08, m)
    # one flight fits no fade: the stated prior's fade is taken off, its σ added
    assert p.capacity_factor == pytest.approx(0.93 - m.fade_per_cycle)
    assert (p.fade_per_cycle, p.fade_per_cycle_std) == (m.fade_per_cycle, m.fade_per_cycle_std)
    assert p.source == "logbook"
    assert p.capacity_factor_std == pytest.approx(math.sqrt(
        0.02**2 + m.capacity_per_sqrt_cycle**2 + m.fade_per_cycle_std**2))
    assert p.resistance_ohm == 0.05
    assert p.resistance_std_ohm == pytest.approx(
        math.hypot(0.005, m.resistance_frac_per_sqrt_cycle * 0.05))


def test_the_prior_widens_with_idle_time() -> None:
    rec = _flown()
    stds = [prior_for_flight(rec, "B07", T0 + d * DAY, 0.08).capacity_factor_std
            for d in (0, 1, 30, 365)]
    assert stds == sorted(stds)
    assert len(set(stds)) == 4
    m = AgeingModel()
    assert stds[2] == pytest.approx(math.sqrt(0.02**2 + m.capacity_per_sqrt_cycle**2
                                              + m.capacity_per_sqrt_day**2 * 30
                                              + m.fade_per_cycle_std**2))
    # never looser than the label: the logbook knows at least as much
    assert prior_for_flight(rec, "B07", T0 + 1e4 * DAY, 0.08).capacity_factor_std == 0.08


def test_a_flight_is_counted_once() -> None:
    rec = _flown(3)
    assert rec.cycles == 3
    assert [f.flight_id for f in rec.flights] == ["F0", "F1", "F2"]
    # an older flight again: nothing changes
    assert record_flight(rec, "B07", _summary("F0", g=0.5), T0) == rec
    # the last flight again (mission complete, then landed): the same cycle, seen later
    later = record_flight(rec, "B07", _summary("F2", g=0.91, end_soc=0.2, rest_v=None),
                          T0 + 600)
    assert later.cycles == 3
    assert later.capacity_factor == 0.91
    assert later.flights[-1].end_soc == 0.2
    assert later.flights[-1].rest_voltage_v == 16.8  # the power-on voltage is kept
    assert len(later.flights) == 3


def test_the_charger_figure_is_a_measurement() -> None:
    rec = _flown(end_soc=0.3)
    label_mah = 5000.0
    true_g = 0.95
    charged = (1 - 0.3) * true_g * label_mah
    after = record_charge(rec, charged, label_mah, T0 + 3600)
    assert rec.capacity_factor < after.capacity_factor < true_g
    assert after.capacity_factor_std < rec.capacity_factor_std
    assert after.flights[-1].charged_mah == charged
    assert after.cycles == rec.cycles
    with pytest.raises(ChargeRefusedError, match="already recorded"):
        record_charge(after, charged, label_mah, T0 + 7200)
    with pytest.raises(ChargeRefusedError, match="not this pack"):
        record_charge(rec, 100.0, label_mah, T0)
    with pytest.raises(ChargeRefusedError, match="no flight"):
        record_charge(dataclasses.replace(rec, flights=()), charged, label_mah, T0)


def test_a_swapped_pack_is_caught_by_its_rested_voltage() -> None:
    rec = _flown(3, rest_v=16.80)
    assert rest_check(rec, 16.78, 4).agrees
    swapped = rest_check(rec, 16.2, 4)  # another pack, or one not charged to full
    assert not swapped.agrees
    assert "another pack" in swapped.reason
    assert swapped.expected_v == pytest.approx(16.8)
    assert rest_check(None, 12.0, 4).agrees  # nothing logged: nothing to disagree with
    p = widened(prior_for_flight(rec, "B07", T0, 0.08), 0.08)
    assert p.capacity_factor_std > 0.08
    assert p.resistance_ohm is None
    assert p.source == "widened"


# ------------------------------------------------------------------ the file


def test_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "packs.json"
    recs = {"B07": record_charge(_flown(2), 3300.0, 5000.0, T0),
            "B08": dataclasses.replace(_flown(1), pack_id="B08")}
    logbook_file.save(path, recs)
    assert logbook_file.load(path) == recs
    assert logbook_file.load(tmp_path / "none.json") == {}


def test_a_damaged_file_is_refused_with_its_line_or_field(tmp_path: Path) -> None:
    path = tmp_path / "packs.json"
    logbook_file.save(path, {"B07": _flown(2)})
    text = path.read_text()
    path.write_text(text[: len(text) // 2])  # cut short
    with pytest.raises(logbook_file.LogbookFileError, match=r"line \d+, column \d+") as ei:
        logbook_file.load(path)
    assert ei.value.path == path
    body = json.loads(text)
    body["packs"]["B07"]["flights"][1]["capacity_factor"] = "ninety"
    path.write_text(json.dumps(body))
    with pytest.raises(logbook_file.LogbookFileError,
                       match=r"field packs\.B07\.flights\[1\]\.capacity_factor"):
        logbook_file.load(path)
    body["version"] = 99
    path.write_text(json.dumps(body))
    with pytest.raises(logbook_file.LogbookFileError, match="field version: unsupported"):
        logbook_file.load(path)
    # a damaged logbook is never overwritten by an update
    with pytest.raises(logbook_file.LogbookFileError):
        logbook_file.update(path, lambda r: {})
    assert json.loads(path.read_text())["version"] == 99


_WRITER = """
import sys
from pathlib import Path
from emplan_mav.core.energy.pack_logbook import FlightSummary, record_flight
from emplan_mav.shell import logbook_file
path = Path(sys.argv[1]); start = int(sys.argv[2])
k = start
while True:
    s = FlightSummary(f"F{k:06d}", "m", 1.8e9 + k, 0.9, 0.02, 0.05, 0.005, 40.0, 0.3,
                      0.02, 16.8)
    # one pack per flight: the file grows, so each write takes longer
    logbook_file.update(path, lambda r, s=s, k=k: {**r, f"P{k}": record_flight(
        r.get(f"P{k}"), f"P{k}", s, 1.8e9 + k)})
    print(k, flush=True)
    k += 1
"""


def test_sigkill_during_a_write_loses_nothing_stored(tmp_path: Path) -> None:
    """A real process writing the logbook in a loop, killed with SIGKILL at several points
    of its loop: every record it had reported stored is in the file, which parses."""
    path = tmp_path / "packs.json"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    stored = -1
    for round_ in range(6):
        proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(path), str(stored + 1)],
                                stdout=subprocess.PIPE, text=True, env=env)
        assert proc.stdout is not None
        target = 3 + 5 * round_
        for line in proc.stdout:
            stored = int(line)
            if stored >= target:
                break
        time.sleep(0.001 * round_)  # land the kill at different points of a write
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        for line in proc.stdout:  # what it printed before it died was stored too
            stored = int(line)
        proc.stdout.close()
        recs = logbook_file.load(path)
        missing = [k for k in range(stored + 1) if f"P{k}" not in recs]
        assert not missing, f"round {round_}: lost {missing}"
    assert stored >= 28

"""``emplan-mav replay``: formats, outputs, and the real PX4 flight against the baselines."""

from __future__ import annotations

import argparse
import csv
import json
import math
import struct
from pathlib import Path

import numpy as np
import pytest

from emplan_mav.core.energy.estimator import EstimatorParams
from emplan_mav.lab import replay

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
FLIGHT = (SHARED / "reference-data/energy-planning-paper/data/flightsw1/"
          "uav_2020-09-10-1253_HEID-0162_battery_status_0.csv")
BASELINES = ("last-sample", "px4-lowpass-50s", "mean-last-60s")


def _args(log: Path, **kw: object) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    replay.configure(p)
    argv = [str(log)]
    for k, v in kw.items():
        flag = "--" + k.replace("_", "-")
        argv += [flag] if v is True else [flag, str(v)]
    return p.parse_args(argv)


def _synthetic_csv(path: Path, seconds: float = 900.0) -> None:
    rng = np.random.default_rng(0)
    t = np.arange(0.0, seconds, 0.3)
    power = 70 + 8 * np.sin(2 * math.pi * t / 90.0) + rng.normal(0, 3, t.size)
    volt = 16.0 - t / seconds
    cur = power / volt
    cur[50] = -1.0  # PX4 "unknown"
    with path.open("w") as fh:
        fh.write("timestamp,voltage_v,voltage_filtered_v,current_a,discharged_mah\n")
        for k in range(t.size):
            fh.write(f"{int(1e8 + t[k] * 1e6)},{volt[k]:.4f},{volt[k]:.4f},{cur[k]:.4f},0\n")


def test_px4_csv_outputs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "bat.csv"
    _synthetic_csv(log)
    tr = replay.read_px4_csv(log.read_text())
    assert tr.t_s[0] == 0.0
    assert math.isnan(tr.current_a[50])
    out = tmp_path / "pred.csv"
    assert replay.run(_args(log, predictions=out, json=True, period=90.0)) == 0
    doc = json.loads(capsys.readouterr().out)
    assert set(doc["metrics"]) == {"estimator", "estimator-r0", *BASELINES}
    rows = list(csv.reader(out.open()))
    assert rows[0] == ["t_s", "horizon_s", "predicted_j"]
    ts = sorted({float(r[0]) for r in rows[1:]})
    assert ts[0] == 120.0
    assert np.allclose(np.diff(ts), 10.0)
    assert {float(r[1]) for r in rows[1:]} == {60.0, 300.0}
    # a clean periodic signal: the harmonic model is clearly better than the baselines
    m = doc["metrics"]
    for h in ("60", "300"):
        assert m["estimator"][h]["mape_pct"] < min(m[b][h]["mape_pct"] for b in BASELINES)
    assert m["estimator"]["60"]["mape_pct"] < m["estimator-r0"]["60"]["mape_pct"]
    assert doc["harmonic_explained_frac"] > 0.5
    assert replay.run(_args(log, period=90.0)) == 0
    text = capsys.readouterr().out
    assert "MAPE@" in text
    # the footer defines every figure and name the table and the counters print (issue 31)
    footer = text[text.index("\nMAPE@Hs: "):]
    for name in ["P95@Hs", *doc["metrics"], *doc["counters"]]:
        word = "estimator-rK" if name.startswith("estimator-r") else name
        assert f"{word}:" in footer or f"{word}," in footer or f" {word} " in footer, name


def test_bad_inputs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "x.csv"
    bad.write_text("a,b\n1,2\n")
    assert replay.run(_args(bad)) == 1
    assert "timestamp" in capsys.readouterr().err
    assert replay.run(_args(tmp_path / "missing.csv")) == 1


def test_tlog_battery_status(tmp_path: Path) -> None:
    from pymavlink.dialects.v20 import ardupilotmega as mav

    enc = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    path = tmp_path / "flight.tlog"
    with path.open("wb") as fh:
        for k in range(50):
            t_us = int(1.7e15) + k * 500_000
            # the vehicle clock (time_boot_ms) comes from SYSTEM_TIME, as a vehicle sends it
            clock = enc.system_time_encode(t_us, 10_000 + k * 500)
            fh.write(struct.pack(">Q", t_us) + clock.pack(enc))
            cells = [4000, 4000, 4000, 4000] + [65535] * 6
            msg = enc.battery_status_encode(0, 0, 0, 0, cells, 500 if k != 7 else -1,
                                            k, k * 10, 80)
            fh.write(struct.pack(">Q", t_us) + msg.pack(enc))
            sysmsg = enc.sys_status_encode(0, 0, 0, 0, 16000, 500, 80, 0, 0, 0, 0, 0, 0)
            fh.write(struct.pack(">Q", t_us + 1) + sysmsg.pack(enc))
    tr = replay.read_tlog(str(path))
    assert tr.source == "tlog-battery_status"
    assert tr.t_s.size == 50
    assert tr.t_s[-1] == pytest.approx(24.5)
    assert tr.voltage_v[0] == pytest.approx(16.0)
    assert tr.current_a[0] == pytest.approx(5.0)
    assert math.isnan(tr.current_a[7])


@pytest.mark.refdata
@pytest.mark.skipif(not FLIGHT.exists(), reason="../shared reference data absent")
def test_real_flight_beats_every_baseline() -> None:
    tr = replay.load(str(FLIGHT))
    # the lap period from the GPS track (README: ~123 s) and the data-driven default
    for period in (123.0, replay._period_from_log(tr, 120.0)):
        res = replay.evaluate(tr, EstimatorParams(order=3, period_s=period), extra_orders=(0,))
        m = res["metrics"]
        for est in ("estimator", "estimator-r0"):
            for h in ("60", "300"):
                ours = m[est][h]["mape_pct"]
                best = min(m[b][h]["mape_pct"] for b in BASELINES)
                assert ours < best, (period, est, h, ours, best)
                assert m[est][h]["n"] > 150
    # the harmonics explain only a few per cent of the variance on this flight
    assert res["harmonic_explained_frac"] < 0.1
    assert res["counters"]["rejected_nan"] == 0


def _write_dataflash(path: Path, t_s: np.ndarray, volt: np.ndarray, curr: np.ndarray) -> None:
    """A DataFlash .bin as ArduPilot writes it: FMT for FMT and for BAT, then BAT messages
    (docs/ardupilot.md row: DataFlash BAT; the newer format, with RemPct)."""
    import struct

    def fmt(msg_id: int, length: int, name: str, form: str, cols: str) -> bytes:
        return b"\xa3\x95\x80" + struct.pack("<BB4s16s64s", msg_id, length, name.encode(),
                                             form.encode(), cols.encode())

    body = "<QBfffffhfB"  # QBfffffcfB: 'c' is an int16 in hundredths
    out = bytearray(fmt(0x80, 89, "FMT", "BBnNZ", "Type,Length,Name,Format,Columns"))
    out += fmt(147, 3 + struct.calcsize(body), "BAT", "QBfffffcfB",
               "TimeUS,Instance,Volt,VoltR,Curr,CurrTot,EnrgTot,Temp,Res,RemPct")
    for t, v, i in zip(t_s, volt, curr, strict=True):
        for inst, scale in ((0, 1.0), (1, 0.1)):  # a second battery that must be ignored
            out += b"\xa3\x95\x93" + struct.pack(body, int(t * 1e6), inst, v * scale,
                                                 v * scale, i, 0.0, 0.0, 2500, 0.01, 90)
    path.write_bytes(bytes(out))


def test_an_ardupilot_dataflash_log_is_read(tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    """Issue 31: a .bin gave "'utf-8' codec can't decode byte 0xa4"."""
    t = 30.0 + np.arange(500) * 1.0
    volt = 16.0 - 0.002 * np.arange(500)
    curr = 6.0 + 2.0 * np.sin(2.0 * np.pi * t / 90.0)
    log = tmp_path / "00000042.BIN"
    _write_dataflash(log, t, volt, curr)
    tr = replay.load(str(log))
    assert tr.source == "dataflash-bat"
    assert np.allclose(tr.t_s, t - 30.0)
    assert np.allclose(tr.voltage_v, volt, atol=1e-5)
    assert np.allclose(tr.current_a, curr, atol=1e-5)
    assert replay.run(_args(log, json=True, period=90.0)) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["source"] == "dataflash-bat"
    assert doc["metrics"]["estimator"]["60"]["mape_pct"] < 2.0


def test_a_binary_log_replay_cannot_read_says_so(tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    ulg = tmp_path / "log.ulg"
    ulg.write_bytes(b"ULog\x01\x12\x35\xa4\xff" * 20)
    assert replay.run(_args(ulg)) == 1
    assert capsys.readouterr().err == (
        f"emplan-mav replay: {ulg}: not a log replay reads (a PX4 battery_status CSV, a "
        "MAVLink .tlog or an ArduPilot DataFlash .bin); a PX4 .ulg must first be exported "
        "with ulog2csv\n")


def test_airspeed_curve_against_the_truth(tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    """replay --airspeed-curve: the run log's last curve at each airspeed target flown
    steadily in the stage, against the truth log's mean flight power there (transients
    after a change, other modes and other stages left out)."""
    from emplan_mav.shell.runlog import CURVE_COLUMNS

    theta = (60.0, 20.0, 10.0)  # P(16) = 90 W; P(V) = 60 (V/16)³ + 20·16/V + 10
    cov = ("4", "0", "0", "4", "0", "4")
    with (tmp_path / "run.csv").open("w") as f:
        f.write("t_s,stage,active," + ",".join(CURVE_COLUMNS) + "\n")
        for t in range(0, 400, 10):
            stage = "survey" if t < 300 else "landing"
            f.write(f"{t},{stage},1,16,16,{theta[0]},{theta[1]},{theta[2]},"
                    + ",".join(cov) + ",3\n")

    def p(v: float) -> float:
        return theta[0] * (v / 16) ** 3 + theta[1] * 16 / v + theta[2]
    with (tmp_path / "truth.csv").open("w") as f:
        f.write("t_s,mode,airspeed_mps,airspeed_target_mps,flight_w\n")
        for t in range(400):
            target = 14.0 if t < 150 else 19.0
            power = p(target) + (50.0 if t % 150 < 10 else 0.0)  # the change's transient
            mode = "GUIDED" if t != 100 else "RTL"
            power += 1000.0 if mode == "RTL" or t >= 300 else 0.0  # not counted
            f.write(f"{t},{mode},{target},{target},{power}\n")
    args = _args(tmp_path, airspeed_curve=True, stage="survey", settle_s=10, json=True)
    assert replay.run(args) == 0
    doc = json.loads(capsys.readouterr().out)
    pts = {q["airspeed_mps"]: q for q in doc["points"]}
    assert sorted(pts) == [14.0, 19.0]
    for v, q in pts.items():
        assert q["truth_w"] == pytest.approx(p(v))
        assert q["learnt_w"] == pytest.approx(p(v))
        assert q["within_1sigma"]
    assert pts[14.0]["truth_rows"] == 150 - 10 - 1  # settled, GUIDED
    assert doc["coefficients"]["c0_w"] == pytest.approx(10.0)
    assert replay.run(_args(tmp_path, airspeed_curve=True, stage="survey")) == 0
    assert "| 19.0 |" in capsys.readouterr().out

"""``emplan-mav replay LOG``: run the energy estimator over a recorded flight.

Formats: a PX4 ``battery_status`` CSV exported from a ULog (``timestamp`` µs,
``voltage_v``, ``current_a``, …), a MAVLink telemetry log (``.tlog``: BATTERY_STATUS,
fallback SYS_STATUS) and an ArduPilot DataFlash log (``.bin``: BAT, battery instance 0).
Our own run logs: not yet (format to be agreed). ``--airspeed-curve FOLDER`` reads a
simulated flight's folder instead (the daemon's ``run.csv`` and the SITL's ``truth.csv``)
and prints the learnt power–airspeed curve against the truth (``lab/airspeed_report.py``).

Every ``--every-s`` (10 s) from ``--start-s`` (120 s) after the first sample it predicts the
energy over the next H = 60 s and 300 s and compares with the actual trapezoidal ∫V·I, next
to causal baselines computed in the same run: last power sample × H; PX4-style current
low-pass (τ = 50 s) × voltage × H; mean power of the last 60 s × H. The log's power is
total battery power, so the compute power is taken as 0 (the payload is in the "flight"
power here).
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import sys
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from emplan_mav.core.energy import fourier_fit as ff
from emplan_mav.core.energy.estimator import EnergyEstimator, EstimatorParams

_PX4_TAU_S = 50.0
_MEAN_WINDOW_S = 60.0


@dataclass(frozen=True, slots=True)
class Trace:
    """Battery samples: t_s from the first sample; NaN where unknown."""

    t_s: np.ndarray
    voltage_v: np.ndarray
    current_a: np.ndarray
    source: str

    @property
    def power_w(self) -> np.ndarray:
        out: np.ndarray = self.voltage_v * self.current_a
        return out


def read_px4_csv(text: str) -> Trace:
    rows = csv.DictReader(io.StringIO(text))
    fields = rows.fieldnames or []
    for col in ("timestamp", "voltage_v", "current_a"):
        if col not in fields:
            raise ValueError(f"PX4 battery_status CSV needs column {col!r}; has {fields}")
    t, v, i = [], [], []

    def num(s: str | None) -> float:
        try:
            return float(s) if s not in (None, "") else math.nan
        except ValueError:
            return math.nan

    for r in rows:
        t.append(num(r["timestamp"]) * 1e-6)
        v.append(num(r["voltage_v"]))
        i.append(num(r["current_a"]))
    ta = np.array(t)
    va = np.array(v)
    ia = np.array(i)
    ok = np.isfinite(ta)
    ta, va, ia = ta[ok], va[ok], ia[ok]
    # PX4 reports an unknown current as −1 and a disconnected voltage as 0.
    ia[ia < -0.5] = math.nan
    va[va <= 0.0] = math.nan
    order = np.argsort(ta, kind="stable")
    ta, va, ia = ta[order], va[order], ia[order]
    return Trace(ta - ta[0], va, ia, "px4-csv")


def read_tlog(path: str) -> Trace:
    """Battery samples from a .tlog (ours or MAVProxy's), on the vehicle clock.

    Decoded by the link layer (the project's one pymavlink adapter): BATTERY_STATUS, with
    SYS_STATUS as the fallback the decoder applies when no BATTERY_STATUS is heard.
    """
    from emplan_mav.core.records import BatteryRecord
    from emplan_mav.shell.link.tlog import iter_records

    rows: list[tuple[float, float, float]] = []
    sources: set[str] = set()
    for item in iter_records(path):
        if isinstance(item, BatteryRecord) and item.battery_id == 0:
            rows.append((item.t_s,
                         math.nan if item.voltage_v is None else item.voltage_v,
                         math.nan if item.current_a is None else item.current_a))
            sources.add(item.source)
    if not rows:
        raise ValueError(f"{path}: no BATTERY_STATUS or SYS_STATUS messages")
    a = np.array(rows)
    a = a[np.isfinite(a[:, 0])]
    a = a[np.argsort(a[:, 0], kind="stable")]
    source = "tlog-battery_status" if "BATTERY_STATUS" in sources else "tlog-sys_status"
    return Trace(a[:, 0] - a[0, 0], a[:, 1], a[:, 2], source)


def read_dataflash(path: str) -> Trace:
    """Battery samples (BAT, instance 0) from an ArduPilot DataFlash ``.bin`` log, on the
    autopilot's boot clock (docs/ardupilot.md row "DataFlash BAT")."""
    from emplan_mav.shell.link.dataflash import iter_battery

    rows = [(r.t_s, math.nan if r.voltage_v is None else r.voltage_v,
             math.nan if r.current_a is None else r.current_a)
            for r in iter_battery(path) if r.battery_id == 0]
    if not rows:
        raise ValueError(f"{path}: no BAT messages (battery instance 0) in the DataFlash log")
    a = np.array(rows)
    a = a[np.argsort(a[:, 0], kind="stable")]
    return Trace(a[:, 0] - a[0, 0], a[:, 1], a[:, 2], "dataflash-bat")


def load(path: str) -> Trace:
    """A trace from a PX4 battery_status CSV, a .tlog or an ArduPilot DataFlash .bin."""
    from emplan_mav.shell.link.dataflash import is_dataflash

    p = Path(path)
    if p.suffix.lower() == ".tlog":
        return read_tlog(path)
    if p.suffix.lower() == ".bin" or is_dataflash(p):
        return read_dataflash(path)
    data = p.read_bytes()
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a log replay reads (a PX4 battery_status CSV, a "
                         "MAVLink .tlog or an ArduPilot DataFlash .bin); a PX4 .ulg must "
                         "first be exported with ulog2csv") from None
    return read_px4_csv(text)


# --------------------------------------------------------------------------- evaluation
def _cumulative_energy(t: np.ndarray, p: np.ndarray) -> np.ndarray:
    ok = np.isfinite(p)
    tt, pp = t[ok], p[ok]
    e = np.concatenate(([0.0], np.cumsum(0.5 * (pp[1:] + pp[:-1]) * np.diff(tt))))
    out: np.ndarray = np.interp(t, tt, e)
    return out


def evaluate(trace: Trace, params: EstimatorParams, horizons_s: tuple[float, ...] = (60., 300.),
             start_s: float = 120.0, every_s: float = 10.0, *, extra_orders: tuple[int, ...] = ()
             ) -> dict[str, Any]:
    """Run estimator(s) and baselines; return metrics and the predictions."""
    t, v, i = trace.t_s, trace.voltage_v, trace.current_a
    p = v * i
    e_cum = _cumulative_energy(t, p)
    t_end = float(t[-1])
    evals = np.arange(start_s, t_end, every_s)
    methods = ["estimator"] + [f"estimator-r{r}" for r in extra_orders] + [
        "last-sample", "px4-lowpass-50s", "mean-last-60s"]
    ests = [EnergyEstimator(params)] + [EnergyEstimator(replace(params, order=r))
                                        for r in extra_orders]
    preds: dict[str, dict[float, list[float]]] = {m: {h: [] for h in horizons_s}
                                                  for m in methods}
    actual: dict[float, list[float]] = {h: [] for h in horizons_s}
    rows: list[tuple[float, float, float]] = []
    i_lp = math.nan
    last_p = math.nan
    last_v = math.nan
    t_prev: float | None = None
    k = 0
    n = t.size
    for te in evals:
        while k < n and t[k] <= te:
            pk = float(p[k])
            for est in ests:
                est.update(float(t[k]), pk if math.isfinite(pk) else None, 0.0)
            if math.isfinite(i[k]):
                if math.isnan(i_lp) or t_prev is None:
                    i_lp = float(i[k])
                else:
                    i_lp += -math.expm1(-(t[k] - t_prev) / _PX4_TAU_S) * (float(i[k]) - i_lp)
                t_prev = float(t[k])
            if math.isfinite(pk):
                last_p = pk
            if math.isfinite(v[k]):
                last_v = float(v[k])
            k += 1
        snaps = [est.estimate(float(te)) for est in ests]
        w0 = max(te - _MEAN_WINDOW_S, 0.0)
        mean_p = (float(np.interp(te, t, e_cum)) - float(np.interp(w0, t, e_cum))) / (te - w0)
        for h in horizons_s:
            mean_j = snaps[0].predict_energy_j(h)[0]
            rows.append((float(te), float(h), mean_j))
            if te + h > t_end:
                continue
            actual[h].append(float(np.interp(te + h, t, e_cum)) - float(np.interp(te, t, e_cum)))
            for m, s in zip(methods[: len(ests)], snaps, strict=True):
                preds[m][h].append(s.predict_energy_j(h)[0])
            preds["last-sample"][h].append(last_p * h)
            preds["px4-lowpass-50s"][h].append(i_lp * last_v * h)
            preds["mean-last-60s"][h].append(mean_p * h)
    metrics: dict[str, dict[str, dict[str, float]]] = {}
    for m in methods:
        metrics[m] = {}
        for h in horizons_s:
            a = np.array(actual[h])
            pr = np.array(preds[m][h])
            ape = np.abs(pr - a) / np.abs(a) * 100.0
            metrics[m][f"{h:g}"] = {"mape_pct": float(np.mean(ape)) if ape.size else math.nan,
                                    "p95_ape_pct": float(np.percentile(ape, 95))
                                    if ape.size else math.nan,
                                    "n": float(ape.size)}
    final = ests[0].estimate(t_end)
    # the harmonics' share of the power variance after take-off (batch fit, for the record)
    flying = (t >= start_s) & np.isfinite(p)
    harm = math.nan
    if flying.sum() > 10 * (1 + 2 * params.order) and params.order > 0:
        fit = ff.fit_fourier(t[flying], p[flying], final.period_s, params.order)
        harm = fit.harmonic_explained_frac
    return {
        "source": trace.source,
        "samples": int(n),
        "duration_s": t_end,
        "mean_power_w": float(e_cum[-1] / t_end) if t_end > 0 else math.nan,
        "order": params.order,
        "period_s": final.period_s,
        "harmonic_explained_frac": harm,
        "counters": {f: getattr(final.counters, f)
                     for f in final.counters.__dataclass_fields__},
        "metrics": metrics,
        "predictions": rows,
    }


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", metavar="LOG",
                        help="PX4 battery_status CSV, MAVLink .tlog or ArduPilot DataFlash "
                             ".bin; with --airspeed-curve, a simulated flight's folder")
    parser.add_argument("--airspeed-curve", action="store_true",
                        help="LOG is a flight folder of emplan-mav sim (run.csv, truth.csv): "
                             "print the learnt power-airspeed curve against the SITL's truth")
    parser.add_argument("--stage", default=None,
                        help="with --airspeed-curve: the stage that flew the manoeuvre "
                             "(default: every active row)")
    parser.add_argument("--settle-s", type=float, default=15.0, metavar="S",
                        help="with --airspeed-curve: truth rows from S s after each airspeed "
                             "change (default 15)")
    parser.add_argument("--predictions", metavar="OUT.csv",
                        help="write t_s,horizon_s,predicted_j")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--order", type=int, default=3, help="Fourier order r (default 3)")
    parser.add_argument("--period", type=float, default=None, metavar="S",
                        help="pattern period in s (default: strongest periodogram peak in "
                             "30–300 s of the first 600 s after --start-s)")
    parser.add_argument("--start-s", type=float, default=120.0, metavar="S",
                        help="first prediction S seconds after the log's first sample, "
                             "once the estimator has learnt (default 120)")
    parser.add_argument("--every-s", type=float, default=10.0, metavar="S",
                        help="predict every S seconds of log time from --start-s on "
                             "(default 10)")
    parser.add_argument("--compare-orders", default="0",
                        help="comma-separated extra orders to run side by side ('' for none)")


def _period_from_log(trace: Trace, start_s: float) -> float:
    p = trace.power_w
    m = (trace.t_s >= start_s) & (trace.t_s <= start_s + 600.0) & np.isfinite(p)
    if m.sum() < 100:
        return 120.0
    return ff.estimate_period_s(trace.t_s[m], p[m], 30.0, 300.0)


def _airspeed_curve(args: argparse.Namespace) -> int:
    from emplan_mav.lab.airspeed_report import compare, table

    curve, points = compare(Path(args.log), settle_s=args.settle_s, stage=args.stage)
    if curve is None:
        sys.stderr.write(f"emplan-mav replay: {args.log}: no learnt airspeed curve in its "
                         "run.csv (a mission without identify_airspeed?)\n")
        return 1
    if args.json:
        c, cov = curve.coefficients()
        sys.stdout.write(json.dumps({
            "coefficients": {"c3_w_per_mps3": float(c[0]), "c_1_w_mps": float(c[1]),
                             "c0_w": float(c[2])},
            "coefficients_cov": cov.tolist(), "segments": curve.segments,
            "points": [{"airspeed_mps": p.airspeed_mps, "learnt_w": p.learnt_w,
                        "learnt_std_w": p.learnt_std_w, "truth_w": p.truth_w,
                        "error_frac": p.error_frac, "within_1sigma": p.within_1sigma,
                        "truth_rows": p.truth_samples} for p in points]}) + "\n")
        return 0
    sys.stdout.write(table(curve, points) + "\n")
    sys.stdout.write("learnt: the daemon's curve at the flight's end, mean ± 1σ; truth: the "
                     "SITL's flight power (ESC plus avionics), averaged over the steady "
                     "flight at that airspeed target.\n")
    return 0


def run(args: argparse.Namespace) -> int:
    if args.airspeed_curve:
        return _airspeed_curve(args)
    try:
        trace = load(args.log)
    except (OSError, ValueError) as exc:
        sys.stderr.write(f"emplan-mav replay: {exc}\n")
        return 1
    if trace.t_s.size < 10:
        sys.stderr.write("emplan-mav replay: fewer than 10 samples\n")
        return 1
    period = args.period if args.period is not None else _period_from_log(trace, args.start_s)
    params = EstimatorParams(order=args.order, period_s=period)
    extra = tuple(int(x) for x in str(args.compare_orders).split(",") if x.strip() != ""
                  and int(x) != args.order)
    res = evaluate(trace, params, start_s=args.start_s, every_s=args.every_s,
                   extra_orders=extra)
    if args.predictions:
        with open(args.predictions, "w", newline="") as fh:
            fh.write("t_s,horizon_s,predicted_j\n")
            for te, h, pj in res["predictions"]:
                fh.write(f"{te:.3f},{h:g},{pj:.3f}\n")
    res.pop("predictions")
    if args.json:
        sys.stdout.write(json.dumps(res) + "\n")
        return 0
    out = sys.stdout
    out.write(f"{args.log}: {res['samples']} samples ({res['source']}), "
              f"{res['duration_s']:.1f} s, mean {res['mean_power_w']:.1f} W; "
              f"order {res['order']}, period {res['period_s']:.1f} s\n")
    out.write(f"harmonics explain {100 * res['harmonic_explained_frac']:.2f} % of the power "
              f"variance after {args.start_s:g} s\n")
    hs = list(next(iter(res["metrics"].values())).keys())
    out.write(f"{'method':22s}" + "".join(f"  MAPE@{h:>4s}s  P95@{h:>4s}s" for h in hs) + "\n")
    for m, by_h in res["metrics"].items():
        out.write(f"{m:22s}" + "".join(
            f"  {by_h[h]['mape_pct']:9.2f}%  {by_h[h]['p95_ape_pct']:8.2f}%" for h in hs) + "\n")
    c = res["counters"]
    out.write("estimator counters: " + ", ".join(f"{k}={v}" for k, v in c.items()) + "\n")
    out.write(_FOOTER.format(order=res["order"]))
    return 0


#: what the printed table's names mean (issue 31: the output explains itself)
_FOOTER = """\
MAPE@Hs: mean absolute percentage error of the energy each method predicts for the next H s,
  against the energy the log shows over them (trapezoidal integral of V*I); P95@Hs: the 95th
  percentile of the same errors. estimator: the Fourier energy estimator at order {order}
  (--order); estimator-rK: the same at order K (--compare-orders); last-sample,
  px4-lowpass-50s, mean-last-60s: the baselines (emplan-mav replay --help, module docstring).
counters: accepted: power samples the estimator used; readmitted: a level step admitted after
  gate rejections lasting readmit_after_s; rejected_gate: samples refused as spikes (the
  innovation beyond the chi-square gate); rejected_nan, rejected_range, rejected_out_of_order:
  no value, outside the plausible power range, time not increasing; level_changes, gaps,
  clock_resets: level steps detected, gaps in the samples, vehicle clock restarts.
"""

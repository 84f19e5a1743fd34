"""The learnt power–airspeed curve against the SITL's truth (``replay --airspeed-curve``,
the sim report).

The learnt curve is the daemon's last in its run log (``run.csv``, ``shell/runlog.py``
``CURVE_COLUMNS``). The truth at each airspeed flown is the SITL's ``flight_w`` (the ESC's
electrical power plus the avionics: the battery's power less the payload's) averaged over
the truth log's rows (``truth.csv``, 1 Hz) in GUIDED at that airspeed target, from
``settle_s`` after the target last changed, the airspeed within 1 m/s of it and the climb
rate (from the truth's altitude) within 0.5 m/s, while the run log's stage is the one that
flew the manoeuvre: steady flight at that airspeed, as the curve learns it, measured without
the sensors.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from emplan_mav.core.energy.airspeed_power import CurveEstimate
from emplan_mav.lab.runreport import floats, read_csv

#: truth rows within this of the target, and climbing or sinking at most this, count as
#: steady (the learner's own rules: ``CurveParams``)
STEADY_AIRSPEED_MPS = 1.0
STEADY_CLIMB_MPS = 0.5
#: the issue's target: the learnt mean within 5 % of the truth
TARGET_ERROR_FRAC = 0.05


@dataclass(frozen=True, slots=True)
class CurvePoint:
    airspeed_mps: float
    learnt_w: float
    learnt_std_w: float
    truth_w: float
    truth_samples: int

    @property
    def error_frac(self) -> float:
        return (self.learnt_w - self.truth_w) / self.truth_w

    @property
    def within_1sigma(self) -> bool:
        return abs(self.learnt_w - self.truth_w) <= self.learnt_std_w


def learnt_curve(run: dict[str, list[str]]) -> CurveEstimate | None:
    """The run log's last curve (None: no curve columns, or never filled)."""
    theta = [floats(run, f"curve_theta{i}_w") for i in range(3)]
    if any(x.size == 0 for x in theta):
        return None
    ok = np.flatnonzero(np.all(np.isfinite(np.stack(theta)), axis=0))
    if ok.size == 0:
        return None
    k = int(ok[-1])
    cov = np.zeros((3, 3))
    for i, j in ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)):
        cov[i, j] = cov[j, i] = floats(run, f"curve_cov{i}{j}_w2")[k]
    return CurveEstimate(t_s=float(floats(run, "t_s")[k]),
                         v_ref_mps=float(floats(run, "curve_v_ref_mps")[k]),
                         theta_w=np.array([float(x[k]) for x in theta]), cov_w2=cov,
                         segments=int(floats(run, "curve_segments")[k]))


def truth_by_airspeed(truth: dict[str, list[str]], run: dict[str, list[str]], *,
                      settle_s: float, stage: str | None = None
                      ) -> list[tuple[float, float, int]]:
    """(airspeed target, mean true flight power, rows) for each target flown steadily."""
    t = floats(truth, "t_s")
    target = floats(truth, "airspeed_target_mps")
    if t.size == 0 or target.size != t.size:
        return []
    v = floats(truth, "airspeed_mps")
    flight = floats(truth, "flight_w")
    guided = np.array([m == "GUIDED" for m in truth.get("mode", [])])
    changed = np.concatenate([[True], np.diff(target) != 0])
    since = np.empty_like(t)
    last = t[0]
    for i in range(t.size):
        if changed[i]:
            last = t[i]
        since[i] = t[i] - last
    alt = floats(truth, "alt_m")
    climb = np.gradient(alt, t) if alt.size == t.size and t.size > 1 else np.zeros_like(t)
    sel = (guided & (since >= settle_s) & (np.abs(v - target) <= STEADY_AIRSPEED_MPS)
           & (np.abs(climb) <= STEADY_CLIMB_MPS))
    if stage is not None:
        rt = floats(run, "t_s")
        in_stage = np.array([s == stage for s in run.get("stage", [])]) & (
            floats(run, "active") > 0.5)
        idx = np.flatnonzero(in_stage)
        if idx.size == 0:
            return []
        sel &= (t >= rt[idx[0]]) & (t <= rt[idx[-1]])
    out = []
    for tv in sorted(set(np.round(target[sel], 3).tolist())):
        m = sel & (np.abs(target - tv) < 1e-3)
        out.append((float(tv), float(np.mean(flight[m])), int(m.sum())))
    return out


def compare(folder: Path, *, settle_s: float, stage: str | None = None,
            min_rows: int = 20) -> tuple[CurveEstimate | None, list[CurvePoint]]:
    """The learnt curve of the flight in ``folder`` and, at each airspeed flown steadily
    for at least ``min_rows`` truth rows, its prediction against the truth."""
    run = read_csv(folder / "run.csv")
    curve = learnt_curve(run)
    if curve is None:
        return None, []
    points = []
    for v, truth_w, n in truth_by_airspeed(read_csv(folder / "truth.csv"), run,
                                           settle_s=settle_s, stage=stage):
        if n < min_rows:
            continue
        mean, std = curve.predict(v)
        points.append(CurvePoint(v, mean, std, truth_w, n))
    return curve, points


def table(curve: CurveEstimate, points: list[CurvePoint]) -> str:
    """A markdown table, then the coefficients."""
    lines = ["| airspeed (m/s) | learnt (W) | truth (W) | error | truth within ±1σ |",
             "|---|---|---|---|---|"]
    for p in points:
        lines.append(f"| {p.airspeed_mps:.1f} | {p.learnt_w:.1f} ± {p.learnt_std_w:.1f} | "
                     f"{p.truth_w:.1f} | {100 * p.error_frac:+.1f} % | "
                     f"{'yes' if p.within_1sigma else 'no'} |")
    c, cov = curve.coefficients()
    sd = [math.sqrt(max(float(cov[i, i]), 0.0)) for i in range(3)]
    lines.append("")
    lines.append(f"P(V) = c3·V³ + c_1/V + c0 with c3 = {c[0]:.5f} ± {sd[0]:.5f} W/(m/s)³, "
                 f"c_1 = {c[1]:.0f} ± {sd[1]:.0f} W·m/s, c0 = {c[2]:.1f} ± {sd[2]:.1f} W "
                 f"({curve.segments} segments)")
    return "\n".join(lines)

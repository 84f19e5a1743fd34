"""The daemon's run log: a CSV of its estimates, predictions and decisions (1 Hz vehicle time).

The predictions' σ (``predicted_60s_std_j``, ``predicted_300s_std_j``) and the estimator's
slow component (``flight_slow_std_w``, docs/algorithm.md §1) are logged so that a flight's
prediction NEES can be read from the log and the SITL's truth.

Read by ``emplan-mav sim`` (``lab/runreport.py``) and ``emplan-mav replay``; columns
``qos:<node.qos>`` and ``tee:<path.param>`` carry the decisions; ``confidence_margin_j`` the
margin the plan in force keeps against the uncertainty (empty without a plan). A mission
with an airspeed identification manoeuvre adds ``CURVE_COLUMNS``: the commanded airspeed
and the learnt power–airspeed curve (its θ and covariance, ``core/energy/airspeed_power``),
which ``replay --airspeed-curve`` and the sim report compare with the SITL's truth.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import IO

import numpy as np

from emplan_mav.core.engine import MissionEngine
from emplan_mav.core.events import GuidanceCommand

FIXED_COLUMNS = ("t_s", "stage", "active", "complete", "measured_power_w", "flight_power_w",
                 "compute_power_w", "predicted_60s_j", "predicted_300s_j", "usable_energy_j",
                 "usable_std_j", "predicted_to_end_j", "margin_j", "plan_status",
                 "crosstrack_m", "roll_cmd_rad", "stages_cut", "capacity_factor",
                 "capacity_factor_std", "predicted_60s_std_j", "predicted_300s_std_j",
                 "flight_slow_std_w", "usable_floor_j", "usable_floor_std_j",
                 "confidence_margin_j")


#: a manoeuvre's columns: θ's three coefficients and the upper triangle of its covariance
CURVE_COLUMNS = ("airspeed_cmd_mps", "curve_v_ref_mps", "curve_theta0_w", "curve_theta1_w",
                 "curve_theta2_w", "curve_cov00_w2", "curve_cov01_w2", "curve_cov02_w2",
                 "curve_cov11_w2", "curve_cov12_w2", "curve_cov22_w2", "curve_segments")
_UPPER = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))

#: the horizons of ``predicted_60s_j`` and ``predicted_300s_j``
_HORIZONS_S = np.array([60.0, 300.0])


class RunLog:
    """Append-only CSV; the header is fixed by the mission the log was opened with."""

    def __init__(self, path: Path, engine: MissionEngine) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self._fh: IO[str] = path.open("w", newline="", encoding="utf-8")
        self._qos = tuple(engine.qos_now())
        self._tee = tuple(engine.status(0.0).tee)
        self._curve = engine.airspeed_ident.enabled
        self._writer = csv.writer(self._fh)
        self._writer.writerow([*FIXED_COLUMNS, *(f"qos:{n}" for n in self._qos),
                               *(f"tee:{n}" for n in self._tee),
                               *(CURVE_COLUMNS if self._curve else ())])

    def write(self, t_s: float, engine: MissionEngine, measured_power_w: float | None,
              cmd: GuidanceCommand | None, confidence_margin_j: float | None = None) -> None:
        """One row; ``confidence_margin_j`` is what the plan in force keeps back at the end
        against the uncertainty (usable − reserve − its budget, ``shell/logchange.py``
        PlanEnergy), None for a policy that solves no problem."""
        s = engine.status(t_s)
        (p60, p300), (p60_std, p300_std) = engine.predict_energy_j(t_s, _HORIZONS_S)
        row: list[object] = [
            f"{t_s:.3f}", s.stage, int(s.active), int(s.complete),
            _num(measured_power_w), _num(s.flight_power_w), _num(engine.compute_power_w()),
            _num(p60), _num(p300), _num(s.usable_energy_j), _num(s.usable_std_j),
            _num(s.predicted_to_end_j), _num(s.margin_j), s.plan_status,
            _num(None if cmd is None else cmd.crosstrack_m),
            _num(None if cmd is None else cmd.roll_rad), s.stages_cut,
            _num(s.capacity_factor), _num(s.capacity_factor_std), _num(p60_std),
            _num(p300_std), _num(s.flight_slow_std_w), _num(s.usable_floor_j),
            _num(s.usable_floor_std_j), _num(confidence_margin_j)]
        row += [_num(s.qos.get(n)) for n in self._qos]
        row += [_num(s.tee.get(n)) for n in self._tee]
        if self._curve:
            c = s.airspeed_curve
            row.append(_num(None if cmd is None else cmd.airspeed_mps))
            if c is None:
                row += [""] * (len(CURVE_COLUMNS) - 1)
            else:
                row += [_num(c["v_ref_mps"]), *(_num(x) for x in c["theta_w"]),
                        *(_num(c["cov_w2"][i][j]) for i, j in _UPPER), str(c["segments"])]
        self._writer.writerow(row)
        self._fh.flush()

    def close(self) -> None:
        self._fh.close()


def _num(v: float | None) -> str:
    return "" if v is None or not math.isfinite(v) else f"{v:.6g}"

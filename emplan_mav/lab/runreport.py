"""Scoring simulated flights from their logs: ``summary.json`` and ``report.md``.

Inputs per flight (see :mod:`emplan_mav.lab.simrun`): ``truth.csv`` written by the SITL
bridge (ground truth: position, true power, energy drawn, energy left in the pack) and
``run.csv`` written by the daemon (its estimates, predictions, plan and decisions).
"""

from __future__ import annotations

import csv
import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from emplan_mav.core.engine import MissionEngine
from emplan_mav.core.evaluation import score
from emplan_mav.core.guidance.frames import LocalFrame
from emplan_mav.core.horizon import remaining_stage_times_s
from emplan_mav.core.mission.derived import summarize
from emplan_mav.core.mission.model import Mission, PlannerMode
from emplan_mav.core.planner.mpc import plan_oracle
from emplan_mav.core.planner.problem import PlanningProblem, PlanStatus
from emplan_mav.core.planning import build_request
from emplan_mav.core.policies import PRODUCT

#: cross-track error is reported after the aircraft had this long to join the path
CONVERGENCE_S = 120.0
#: the estimator's predictions are scored after this much flight
PREDICTION_WARMUP_S = 120.0
#: a roll setpoint computed from a state older than this (vehicle time) came late (on a
#: quiet machine at 10x they are 0.02 s old, with one sample of 0.4-0.78 s at the end of
#: the estimator's learning window, when its noise fit and the first plan run) ...
LATE_SETPOINT_S = 0.5
#: ... and a flight with this many seconds of late setpoints (1 Hz truth samples) did not
#: have the daemon it measures: a single hitch is not a lagging loop
LATE_GUIDANCE_MIN_S = 3


@dataclass(frozen=True, slots=True)
class FlightLogs:
    policy: str
    folder: Path
    daemon_rc: int
    sitl_rc: int


def read_csv(path: Path) -> dict[str, list[str]]:
    """Columns of a CSV file by header name (empty when the file is missing)."""
    if not path.exists():
        return {}
    with path.open(newline="", encoding="utf-8") as f:
        rows = list(csv.reader(f))
    if not rows:
        return {}
    header = rows[0]
    cols: dict[str, list[str]] = {h: [] for h in header}
    for r in rows[1:]:
        if len(r) != len(header):
            continue  # a torn last line of a killed process
        for h, v in zip(header, r, strict=True):
            cols[h].append(v)
    return cols


def floats(cols: dict[str, list[str]], name: str) -> np.ndarray:
    return np.array([float(v) if v not in ("", "nan", "None") else math.nan
                     for v in cols.get(name, [])], dtype=np.float64)


def _active_window(run: dict[str, list[str]]) -> tuple[float, float] | None:
    t = floats(run, "t_s")
    active = floats(run, "active")
    idx = np.flatnonzero(active > 0.5)
    if idx.size == 0:
        return None
    return float(t[idx[0]]), float(t[idx[-1]])


def _energy_between(truth_t: np.ndarray, truth_e: np.ndarray, t0: float, t1: float) -> float:
    return float(np.interp(t1, truth_t, truth_e) - np.interp(t0, truth_t, truth_e))


def _stage_power_w(run: dict[str, list[str]], stage: str, truth_t: np.ndarray,
                   truth_e: np.ndarray) -> float | None:
    """True mean power while ``stage`` was flown (its first and last active rows)."""
    t = floats(run, "t_s")
    sel = np.flatnonzero((floats(run, "active") > 0.5)
                         & np.array([s == stage for s in run["stage"]]))
    if sel.size < 2 or t[sel[-1]] <= t[sel[0]]:
        return None
    t0, t1 = float(t[sel[0]]), float(t[sel[-1]])
    return _energy_between(truth_t, truth_e, t0, t1) / (t1 - t0)


#: the truth log's usable energy needs this long after the start to reflect the flight's
#: load (its first seconds hold the launch transient)
USABLE_SETTLE_S = 30.0


def flight_figures(mission: Mission, logs: FlightLogs) -> dict[str, Any]:
    """The per-flight figures of ``summary.json``."""
    run = read_csv(logs.folder / "run.csv")
    truth = read_csv(logs.folder / "truth.csv")
    planned_s = summarize(mission).planned_duration_s
    out: dict[str, Any] = {"policy": logs.policy, "daemon_exit": logs.daemon_rc,
                           "sitl_exit": logs.sitl_rc}
    window = _active_window(run) if run else None
    if not truth or window is None:
        out.update(completed=False, error="no flight data (see daemon.log / sitl.log)")
        return out
    t_run = floats(run, "t_s")
    complete = floats(run, "complete")
    tt = floats(truth, "t_s")
    energy_j = floats(truth, "energy_j")
    # the reserve is usable energy: what the pack still delivers above the cutoff voltage
    # at its load (the open-circuit ``remaining_wh`` also counts the energy below it)
    usable_wh = floats(truth, "usable_wh")
    t0, t1 = window
    cut = floats(run, "stages_cut")
    stages_cut = int(cut[-1]) if cut.size and math.isfinite(cut[-1]) else 0
    # completed: every stage flown to its end (a stage cut short to keep the reserve is not,
    # except in max_endurance, where the loiter is meant to end so)
    endurance = mission.objective.mode is PlannerMode.MAX_ENDURANCE
    completed = bool(complete.size and complete[-1] > 0.5) and (stages_cut == 0 or endurance)
    reserve_left = float(usable_wh[-1])
    # endurance: when the pack's true remaining energy first reached the reserve
    below = np.flatnonzero((usable_wh <= mission.battery.reserve_wh)
                           & (tt >= tt[0] + USABLE_SETTLE_S))  # not the launch transient
    reserve_reached_s: float | None = None
    if below.size and below[0] > 0:
        k = int(below[0])
        t_cross = float(np.interp(mission.battery.reserve_wh, usable_wh[k - 1:k + 1][::-1],
                                  tt[k - 1:k + 1][::-1]))
        reserve_reached_s = t_cross - float(tt[0])
    out.update(
        completed=completed,
        stages_cut=stages_cut,
        flight_time_s=float(tt[-1] - tt[0]),
        mission_time_s=t1 - t0,
        energy_used_wh=float(energy_j[-1] / 3600.0),
        reserve_left_wh=reserve_left,
        reserve_required_wh=mission.battery.reserve_wh,
        reserve_violated=bool(reserve_left < mission.battery.reserve_wh),
        reserve_reached_s=reserve_reached_s,
        first_stage_power_w=_stage_power_w(run, mission.stages[0].name, tt, energy_j),
        failsafe=_ended_in_failsafe(truth),
    )
    # mission value from the decisions the daemon published
    values = {k[4:]: floats(run, k).tolist() for k in run if k.startswith("qos:")}
    values.update({k[4:]: floats(run, k).tolist() for k in run if k.startswith("tee:")})
    stage_path = {s.name: s.path for s in mission.stages}
    active = floats(run, "active") > 0.5
    sel = np.flatnonzero(active)
    flown = [stage_path.get(run["stage"][i], "") for i in sel]
    sc = score(mission, t_run[sel].tolist(),
               {k: [v[i] for i in sel] for k, v in values.items()}, planned_s, flown)
    out["mission_value"] = sc.value
    # cross-track error on the first stage after convergence
    xt = floats(run, "crosstrack_m")
    first = mission.stages[0].name
    mask = np.array([s == first for s in run["stage"]]) & active & (t_run > t0 + CONVERGENCE_S)
    out["crosstrack_rms_m"] = (float(np.sqrt(np.nanmean(xt[mask] ** 2)))
                               if mask.any() else None)
    # the estimator's 60 s and 300 s predictions against the true energy drawn
    for horizon_s in (60, 300):
        key = f"predicted_{horizon_s}s_j"
        if key not in run:  # a run log without that column (an older daemon's)
            out[f"prediction_mape_{horizon_s}s"] = None
            continue
        pred = floats(run, key)
        errs = []
        for t, p in zip(t_run, pred, strict=True):
            if (t < t0 + PREDICTION_WARMUP_S or t + horizon_s > tt[-1]
                    or not math.isfinite(p)):
                continue
            actual = _energy_between(tt, energy_j, t, t + horizon_s)
            if actual > 0:
                errs.append(abs(p - actual) / actual)
        out[f"prediction_mape_{horizon_s}s"] = float(100.0 * np.mean(errs)) if errs else None
    # the guidance loop's lag: how old the state was that the roll setpoint the SITL last
    # received had been computed from. At 10x speed-up a 0.1 s stall of the daemon (a busy
    # machine) is 1 s of flight; a run that shows it measured the machine, not the planner
    ages = floats(truth, "setpoint_age_s") if "setpoint_age_s" in truth else np.array([])
    ages = ages[np.isfinite(ages)]
    late_s = int(np.count_nonzero(ages > LATE_SETPOINT_S))
    out["setpoint_age_p99_s"] = float(np.quantile(ages, 0.99)) if ages.size else None
    out["setpoint_age_max_s"] = float(ages.max()) if ages.size else None
    # no setpoints at all (a Paparazzi flight: its own navigation steers): n/a, not 0
    out["setpoint_late_s"] = late_s if ages.size else None
    out["guidance_late"] = late_s >= LATE_GUIDANCE_MIN_S if ages.size else None
    return out


def _ended_in_failsafe(truth: dict[str, list[str]]) -> bool:
    """The flight ended in the autopilot's failsafe: ArduPlane's mode left GUIDED and
    LOITER (RTL); a Paparazzi flight stays in AUTO2 (its failsafe blocks are not modelled),
    so there the SITL's own failsafe flag says it."""
    modes = truth.get("mode")
    if not modes:
        return False
    if modes[-1] == "AUTO2":
        flags = truth.get("failsafe") or ["0"]
        return flags[-1] not in ("0", "False", "")
    return modes[-1] not in ("GUIDED", "LOITER")


def oracle_value(mission: Mission, logs: FlightLogs) -> float | None:
    """The planner's problem at mission start, solved with the true flight power."""
    o = oracle(mission, logs)
    return None if o is None else o.value


@dataclass(frozen=True, slots=True)
class Oracle:
    value: float
    #: whether the plan keeps the reserve, the landing paid (with a cut where it chose
    #: one); when not even cutting at once does, the value is that least-energy plan's
    completes: bool
    #: the plan ended a stage before its end (a decision: the energy bought more QoS)
    cuts: bool = False


def oracle(mission: Mission, logs: FlightLogs, *, usable_scale: float = 1.0,
           information_matched: bool = False) -> Oracle | None:
    """The planner's problem at mission start, solved with the true flight power and wind.

    Clairvoyant (the default) on the pack too: its true usable energy at activation.
    ``information_matched``: it knows the pack only as the daemon is told it (the declared
    capacity, its σ and floor, the same reserve at the same confidence), so the gap to the
    clairvoyant one is the price of not knowing the pack. Either is free to end a stage
    early, as the planner is, and pays the landing in every case.

    ``usable_scale`` scales the pack's true usable energy at activation: the same
    clairvoyant plan on the same flight power, on another pack (the reserve, in Wh, stays).
    ``label_fraction / true capacity factor`` is the pack-blind oracle, which knows the
    flight's power but not the pack, and plans on ``label_fraction`` of the label.
    """
    run = read_csv(logs.folder / "run.csv")
    truth = read_csv(logs.folder / "truth.csv")
    window = _active_window(run) if run else None
    if not truth or window is None:
        return None
    t0 = window[0]
    tt = floats(truth, "t_s")
    flight_w = floats(truth, "power_w") - floats(truth, "payload_w")
    engine = MissionEngine(mission)
    engine.activate(t0)
    # the first truth sample after activation (the row at t = 0 precedes any load, so its
    # usable energy has no sag and no resistive loss in it)
    i0 = min(int(np.searchsorted(tt, t0, side="right")), tt.size - 1)
    lat, lon = floats(truth, "lat_deg")[i0], floats(truth, "lon_deg")[i0]
    alt = floats(truth, "alt_m")[i0]
    rel = floats(truth, "rel_alt_m")[i0]
    # the true mean wind over the flight, for the stage times (a clairvoyant oracle knows it)
    wind = np.array([_mean_or_zero(floats(truth, "wind_n_mps")),
                     _mean_or_zero(floats(truth, "wind_e_mps"))])
    # the plan the engine would make at activation, with the vehicle where the truth has it
    # (the same functions as the engine's own plans, on its inputs then)
    ned = engine.frame.to_ned(float(lat), float(lon), float(alt))
    at_start = engine.plan_inputs(t0)
    stages = remaining_stage_times_s(
        mission, engine.tees, stage_index=engine.stage_index, elapsed_s=0.0,
        pos_ne_m=(float(ned[0]), float(ned[1])), tee_now=at_start.tee_now,
        wind_ne_mps=wind)
    request = build_request(mission, engine.table, dataclasses.replace(
        at_start, stages=tuple(stages), stages_if_cut=None, alt_rel_m=float(rel)))
    problem = request.problem
    edges = t0 + np.concatenate(([0.0], np.cumsum(problem.step_s)))
    # the planner's flight energy is at the tunables' nominal values (it adds their
    # sensitivities itself): refer the flown power to nominal the same way
    flight_w = flight_w - np.interp(tt, floats(run, "t_s"), _tee_offset_w(mission, run, problem))
    true_flight = _true_flight_energy_j(mission, run, tt, flight_w, edges)
    # the usable energy at activation: read 30 s later, when the truth log's mean load is
    # the flight's (its first seconds hold the launch transient), plus what was drawn since
    i_ref = min(int(np.searchsorted(tt, t0 + USABLE_SETTLE_S)), tt.size - 1)
    energy_j = floats(truth, "energy_j")
    usable_j = usable_scale * (float(floats(truth, "usable_wh")[i_ref]) * 3600.0 + float(
        energy_j[i_ref] - energy_j[i0]))
    p = plan_oracle(problem, true_flight, true_usable_energy_j=usable_j,
                    information_matched=information_matched)
    fly = p.fly_fraction if p.fly_fraction is not None else np.ones(p.n_steps)
    n = problem.n_steps
    if p.fly_fraction is None and p.status is PlanStatus.INFEASIBLE_MIN_PLAN:
        # (no stage may be cut: max_endurance) not even the least-energy plan keeps the
        # reserve: the oracle flies it until the reserve is reached, scoring the time flown
        over = np.flatnonzero(p.cumulative_j > usable_j - problem.reserve_j)
        n = int(over[0]) if over.size else n
        if n == 0:
            return Oracle(0.0, completes=False)
    # the timeline flown: each step for its flown fraction, in order
    keep = np.flatnonzero(fly[:n] > 0)
    if keep.size == 0:
        return Oracle(0.0, completes=False)
    times = np.concatenate(([0.0], np.cumsum(fly[keep] * problem.step_s[keep])))
    values: dict[str, list[float]] = {}
    for j, name in enumerate(problem.qos.names):
        values[name] = [*p.qos[keep, j].tolist(), float(p.qos[keep[-1], j])]
    for j, name in enumerate(problem.tee.names):
        values[name] = [*p.tee[keep, j].tolist(), float(p.tee[keep[-1], j])]
    paths = [request.stage_of[k].path for k in keep]
    planned_s = summarize(mission).planned_duration_s
    return Oracle(score(mission, times.tolist(), values, planned_s, [*paths, paths[-1]]).value,
                  completes=(n == problem.n_steps
                             and p.status is not PlanStatus.INFEASIBLE_MIN_PLAN),
                  cuts=bool(np.any(fly < 1.0)))


def _mean_or_zero(x: np.ndarray) -> float:
    """The mean of the finite values of ``x`` (0 when there are none: an older truth log)."""
    ok = x[np.isfinite(x)]
    return float(ok.mean()) if ok.size else 0.0


def _tee_offset_w(mission: Mission, run: dict[str, list[str]],
                  problem: PlanningProblem) -> np.ndarray:
    """Per row of ``run.csv``: Σ sensitivity·(x − nominal) over the tunables of the path
    being flown, the flight power the tunables' settings added (W, negative when they saved)."""
    path_of = {st.name: st.path for st in mission.stages}
    tee = problem.tee
    out = np.zeros(len(run.get("t_s", [])))
    for j, name in enumerate(tee.names):
        x = floats(run, f"tee:{name}")
        if x.size != out.size:
            continue
        on = np.array([path_of.get(st) == name.partition(".")[0] for st in run["stage"]])
        dx = np.where(on & np.isfinite(x), x - tee.nominal[j], 0.0)
        out += tee.sensitivity_w_per_unit[j] * dx
    return out


def _true_flight_energy_j(mission: Mission, run: dict[str, list[str]], tt: np.ndarray,
                          flight_w: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """The flight's true energy over each planned step [edges[k], edges[k+1]).

    Each step belongs to a stage of the planned timeline. Within the step, the truth log's
    energy wherever the flight was flying that stage at that moment (truth sample by
    sample); the rest of the step at the true mean flight power of that stage while it was
    flown (the first stage's if it never was): a landing's glide must not make the rest of
    a survey look cheap to the oracle. A stage that ends at a point (a landing approach)
    and was flown to it costs what the flight's own flight of it cost, whenever that was,
    spread over its planned steps: its length is the path's, not the planned guess of its
    duration, and its descent at idle is no mean power to fly on at after the flight ended.
    """
    t_run = floats(run, "t_s")
    stage_run = np.array(run["stage"])
    row = np.clip(np.searchsorted(t_run, tt, side="right") - 1, 0, t_run.size - 1)
    active = (floats(run, "active") > 0.5)[row] & (tt <= t_run[-1])
    stage_tt = stage_run[row]
    complete = floats(run, "complete")
    # energy and length of each truth interval, charged to the stage flown at its start
    dt = np.diff(tt)
    e = 0.5 * (flight_w[1:] + flight_w[:-1]) * dt
    ends = np.cumsum(summarize(mission).stage_durations_s)
    names = [st.name for st in mission.stages]
    mids = 0.5 * (edges[:-1] + edges[1:]) - edges[0]
    planned = [names[min(int(np.searchsorted(ends, x)), len(names) - 1)] for x in mids]
    lengths = np.diff(edges)
    out = np.empty(lengths.size)
    fallback = math.nan
    for i, st in enumerate(mission.stages):
        flown = active[:-1] & (stage_tt[:-1] == st.name) & np.isfinite(e)
        rate = float(e[flown].sum() / dt[flown].sum()) if dt[flown].sum() > 0 else math.nan
        if i == 0:
            fallback = rate if math.isfinite(rate) else float(np.nanmean(flight_w))
        mine = np.array([p == st.name for p in planned])
        if not mine.any():
            continue
        later_rows = np.isin(stage_run, names[i + 1:]) | (complete > 0.5)
        last = np.flatnonzero(stage_run == st.name)
        reached = (st.end.point is not None and last.size > 0
                   and bool(later_rows[last[-1]:].any()))
        if reached:
            out[mine] = float(e[flown].sum()) * lengths[mine] / lengths[mine].sum()
            continue
        rate = rate if math.isfinite(rate) else fallback
        for k in np.flatnonzero(mine):
            inside = flown & (tt[:-1] >= edges[k]) & (tt[:-1] < edges[k + 1])
            out[k] = float(e[inside].sum()) + max(lengths[k] - float(dt[inside].sum()), 0.0) * rate
    return out


def summarize_runs(mission: Mission, flights: list[FlightLogs]) -> dict[str, Any]:
    figures = {f.policy: flight_figures(mission, f) for f in flights}
    main = figures.get(PRODUCT, {})
    o = oracle(mission, flights[0]) if flights else None
    matched = oracle(mission, flights[0], information_matched=True) if flights else None
    best = None if o is None else o.value
    out: dict[str, Any] = dict(main)
    out["oracle_value"] = best
    out["oracle_completes"] = None if o is None else o.completes
    out["oracle_cuts"] = None if o is None else o.cuts
    fair = None if matched is None else matched.value
    out["matched_oracle_value"] = fair
    value = main.get("mission_value")
    out["value_ratio"] = (value / best if value is not None and best else None)
    out["value_ratio_matched"] = (value / fair if value is not None and fair else None)
    out["baselines"] = {k: v for k, v in figures.items() if k != PRODUCT}
    for v in out["baselines"].values():
        if v.get("mission_value") is not None and best:
            v["value_ratio"] = v["mission_value"] / best
        if v.get("mission_value") is not None and fair:
            v["value_ratio_matched"] = v["mission_value"] / fair
    out["mission"] = mission.name
    if mission.objective.mode is PlannerMode.MAX_ENDURANCE:
        out["endurance"] = endurance_gains(figures)
    return out


def endurance_gains(figures: dict[str, dict[str, Any]]) -> dict[str, float | None]:
    """Flight time gained over ``static`` on the same energy, in minutes per hour of its
    flight, for the planner and for the ``floor`` bound (when flown), and the planner's
    share of the bound.

    On the same usable energy the flight time is inversely proportional to the mean power,
    so the gain is ``60 (P_static / P - 1)``, with ``P`` the true mean power over the loiter
    (the first stage). This compares what each policy controls, its power draw, whatever
    decides the end of its flight (the planner lands with the reserve and its robust margin
    intact, ``static`` and ``floor`` fly on to the autopilot's failsafe).
    """
    def gain(policy: str) -> float | None:
        p = figures.get(policy, {}).get("first_stage_power_w")
        p0 = figures.get("static", {}).get("first_stage_power_w")
        return None if not p or not p0 else 60.0 * (p0 / p - 1.0)

    mpc, bound = gain(PRODUCT), gain("floor")
    return {"gain_min_per_h": mpc, "bound_gain_min_per_h": bound,
            "fraction_of_bound": (mpc / bound if mpc is not None and bound else None)}


def _fmt(v: Any) -> str:
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"
    return "–" if v is None else str(v)


def write_report(mission: Mission, flights: list[FlightLogs], summary: dict[str, Any],
                 out_dir: Path) -> Path:
    """``report.md`` with a results table and, when matplotlib is there, PNG figures."""
    rows = [("planner (mpc)", summary)] + [(k, v) for k, v in summary["baselines"].items()]
    keys = ["completed", "flight_time_s", "energy_used_wh", "reserve_left_wh",
            "reserve_required_wh", "reserve_violated", "mission_value", "value_ratio",
            "value_ratio_matched", "crosstrack_rms_m", "prediction_mape_60s",
            "prediction_mape_300s",
            "setpoint_age_max_s"]
    lines = [f"# emplan-mav simulated flight: {mission.name}", "",
             f"oracle value: {_fmt(summary.get('oracle_value'))}"
             + ("" if summary.get("oracle_completes", True)
                else " (even the oracle cannot keep the reserve: no upper bound)")
             + (" (it ends the survey early)" if summary.get("oracle_cuts") else ""),
             f"information-matched oracle value: {_fmt(summary.get('matched_oracle_value'))}",
             "",
             "| policy | " + " | ".join(keys) + " |",
             "|---" * (len(keys) + 1) + "|"]
    for name, fig in rows:
        lines.append(f"| {name} | " + " | ".join(_fmt(fig.get(k)) for k in keys) + " |")
    lines += ["", "mission_value: the time integral, over the mission's planned duration, of "
              "each QoS and path variable the policy set, scaled to 0 at its minimum and 1 at "
              "its maximum (reversed for a negative weight), weighted by the mission's "
              "objective weights; 1 is every variable at its best for the whole planned "
              "time. oracle value: the same for the planner's problem at mission start "
              "solved with the flight's true power and wind and the pack's true energy "
              "(clairvoyant), free to end a stage early and paying the landing. "
              "information-matched oracle: the same, but knowing the pack only as the "
              "daemon is told it (declared capacity, its σ and floor, the same reserve at "
              "the same confidence). value_ratio: mission_value / oracle value; "
              "value_ratio_matched: mission_value / information-matched oracle value.", "",
              MARGIN_DEFINITION]
    lines += _baselines_ahead(summary)
    clock = summary.get("clock")
    if clock == "lockstep":
        lapses = {k: v["timeouts"] for k, v in (summary.get("lockstep") or {}).items()
                  if v and v.get("timeouts")}
        lines += ["", "Clock: lockstep. The SITL stepped only once the daemon had answered "
                  "for each tick, so these figures depend on the seed, not on the machine's "
                  "load." + ("" if not lapses else
                             f" **Except**: the daemon stayed silent and the SITL ran free "
                             f"({', '.join(f'{k}: {n}x' for k, n in lapses.items())}).")]
    elif clock is not None:
        lines += ["", f"Clock: {clock} real time, by the wall clock; the daemon followed as "
                  "fast as the machine let it."]
    late = [name for name, fig in rows if fig.get("guidance_late")]
    if late:
        lines += ["", f"**Guidance came late** ({', '.join(late)}): for "
                  f"{LATE_GUIDANCE_MIN_S} s of flight or more, roll setpoints were computed "
                  f"from states more than {LATE_SETPOINT_S:g} s old. The daemon did "
                  "not keep up with the SITL (a busy machine, or too high a speed-up); these "
                  "figures measure the machine, not the planner. Fly again on a quieter one."]
    gains = summary.get("endurance")
    if gains is not None:
        power = ", ".join(f"{name} {_fmt(fig.get('first_stage_power_w'))} W"
                          for name, fig in rows)
        lines += ["", f"Mean power over the loiter: {power}. Gained over static: planner "
                  f"{_fmt(gains['gain_min_per_h'])} min/h, the tables' bound (`floor`) "
                  f"{_fmt(gains['bound_gain_min_per_h'])} min/h, fraction of the bound "
                  f"{_fmt(gains['fraction_of_bound'])}."]
    lines += airspeed_curve_lines(mission, flights)
    figs = _figures(mission, flights, out_dir)
    if figs:
        lines += ["", "## Figures", ""] + [f"![{p.stem}]({p.name})" for p in figs]
    else:
        lines += ["", "(install the `plot` extra for figures: `pip install '.[plot]'`)"]
    path = out_dir / "report.md"
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def airspeed_curve_lines(mission: Mission, flights: list[FlightLogs]) -> list[str]:
    """The section on the learnt power–airspeed curve against the truth, for each flight
    whose run log has one (a mission with an identification manoeuvre)."""
    from emplan_mav.lab.airspeed_report import compare, table

    ident = [s for s in mission.stages if s.identify_airspeed is not None]
    if not ident:
        return []
    stage = ident[0]
    assert stage.identify_airspeed is not None
    out: list[str] = []
    for f in flights:
        curve, points = compare(f.folder, settle_s=stage.identify_airspeed.settle_s,
                                stage=stage.name)
        if curve is None:
            continue
        out += ["", f"## Power against airspeed ({f.policy}, stage {stage.name})", "",
                table(curve, points), "",
                "learnt: the daemon's curve at the flight's end (mean ± 1σ of its "
                "prediction); truth: the SITL's flight power (ESC plus avionics) averaged "
                "over the steady flight at that airspeed target in the stage "
                "(docs/algorithm.md, \"Power against airspeed\")."]
    return out


#: less energy left than the planner by more than this is a margin not kept, in the
#: sentence on a baseline that beat the planner
MARGIN_NOT_KEPT_WH = 0.25


def _baselines_ahead(summary: dict[str, Any]) -> list[str]:
    """A paragraph for each baseline whose mission_value beat the planner's, and why."""
    mine = summary.get("mission_value")
    if mine is None:
        return []
    out: list[str] = []
    for name, fig in summary["baselines"].items():
        theirs = fig.get("mission_value")
        if theirs is None or theirs <= mine:
            continue
        left, my_left = fig.get("reserve_left_wh"), summary.get("reserve_left_wh")
        if fig.get("reserve_violated"):
            why = (f"it broke the reserve (left {_fmt(left)} Wh of "
                   f"{_fmt(fig.get('reserve_required_wh'))}): its value was bought with "
                   "the energy the planner keeps")
        elif not summary.get("completed"):
            why = ("the planner's flight did not complete the mission (cut short, e.g. by "
                   "--max-sim-s): over the part flown the planner holds QoS back for the "
                   "stages it plans for, so the values compare unfinished flights")
        elif not fig.get("completed"):
            why = "it did not complete the mission"
        elif left is not None and my_left is not None and left < my_left - MARGIN_NOT_KEPT_WH:
            why = (f"it kept less margin: it ended with {_fmt(left)} Wh left, the planner "
                   f"with {_fmt(my_left)} Wh, kept against the uncertainty of the pack and "
                   "of the flight power")
        else:
            why = ("it ended with no less energy left: the planner gave value away "
                   "in this flight")
        out += ["", f"**{name} beat the planner** on mission_value ({_fmt(theirs)} against "
                f"{_fmt(mine)}): {why}."]
    return out


def _figures(mission: Mission, flights: list[FlightLogs], out_dir: Path) -> list[Path]:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return []
    frame = LocalFrame(mission.origin.lat_deg, mission.origin.lon_deg, mission.origin.alt_amsl_m)
    out: list[Path] = []
    # ground track
    fig, ax = plt.subplots(figsize=(6, 6))
    for f in flights:
        truth = read_csv(f.folder / "truth.csv")
        if not truth:
            continue
        lat, lon = floats(truth, "lat_deg"), floats(truth, "lon_deg")
        ne = np.array([frame.to_ned(a, b, 0.0)[:2] for a, b in zip(lat, lon, strict=True)])
        ax.plot(ne[:, 1], ne[:, 0], lw=0.6, label=f.policy)
    for p in mission.paths.values():
        if p.kind.value == "line":
            c = math.radians(p.rotation_deg)
            ax.plot([p.centre.east_m, p.centre.east_m + p.length_m * math.sin(c)],
                    [p.centre.north_m, p.centre.north_m + p.length_m * math.cos(c)], "k--",
                    lw=1)
        else:
            th = np.linspace(0, 2 * math.pi, 200)
            a, b = (p.a_m, p.b_m) if p.kind.value == "ellipse" else (p.radius_m, p.radius_m)
            r = math.radians(p.rotation_deg)
            n = a * np.cos(th) * math.cos(r) - b * np.sin(th) * math.sin(r)
            e = a * np.cos(th) * math.sin(r) + b * np.sin(th) * math.cos(r)
            ax.plot(p.centre.east_m + e, p.centre.north_m + n, "k--", lw=1)
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_aspect("equal")
    ax.legend()
    ax.set_title(f"{mission.name}: ground track of every policy flown (dashed: nominal "
                 "paths)", fontsize=9)
    out.append(_save(fig, out_dir / "ground_track.png"))
    # power, energy, decisions, cross-track for the planner's flight
    main = flights[0]
    run = read_csv(main.folder / "run.csv")
    truth = read_csv(main.folder / "truth.csv")
    if run and truth:
        t = floats(run, "t_s")
        fig, axs = plt.subplots(4, 1, figsize=(8, 11), sharex=True)
        fig.suptitle(f"{mission.name}: the {main.policy} flight (power, energy, decisions, "
                     "cross-track)")
        measured = floats(truth, "power_w")
        axs[0].plot(floats(truth, "t_s"), measured, lw=0.4, label="measured")
        axs[0].plot(t, floats(run, "flight_power_w") + floats(run, "compute_power_w"),
                    label="estimator")
        axs[0].set_ylim(0.0, _axis_top(measured, 1.4))
        axs[0].set_ylabel("power [W]")
        axs[0].legend()
        reserve_wh = mission.battery.reserve_wh
        usable_wh = floats(run, "usable_energy_j") / 3600
        usable_std_wh = floats(run, "usable_std_j") / 3600
        axs[1].plot(t, usable_wh, label="usable (estimated)")
        axs[1].fill_between(t, usable_wh - usable_std_wh, usable_wh + usable_std_wh,
                            alpha=0.2, label="usable ± 1 σ")
        floor_j = floats(run, "usable_floor_j") if "usable_floor_j" in run else None
        if floor_j is not None and np.isfinite(floor_j).any():
            axs[1].plot(t, floor_j / 3600, ls=":", label="usable at the capacity floor")
        axs[1].plot(floats(truth, "t_s"), floats(truth, "usable_wh"), lw=0.8,
                    label="usable (true)")
        axs[1].plot(t, reserve_wh + floats(run, "predicted_to_end_j") / 3600,
                    label="needed: reserve + predicted to end")
        axs[1].axhline(reserve_wh, color="r", ls="--", label="reserve")
        # before the estimator has learnt, its prediction can be far off: the axis is the
        # pack's, so the plan can be read against it
        axs[1].set_ylim(0.0, 1.15 * mission.battery.capacity_wh)
        axs[1].set_ylabel("energy [Wh]")
        axs[1].legend()
        qos_ax, tee_ax = axs[2], axs[2].twinx()
        decisions = [k for k in run if k.startswith(("qos:", "tee:"))]
        for i, k in enumerate(decisions):  # one colour cycle over both axes
            ax, ls = (qos_ax, "-") if k.startswith("qos:") else (tee_ax, "--")
            ax.plot(t, floats(run, k), ls=ls, color=f"C{i % 10}", label=k[4:])
        qos_ax.set_ylabel("QoS (solid)")
        tee_ax.set_ylabel("path parameters (dashed)")
        handles = [h for ax in (qos_ax, tee_ax) for h in ax.get_legend_handles_labels()[0]]
        if handles:
            qos_ax.legend(handles=handles, loc="best")
        xt = floats(run, "crosstrack_m")
        axs[3].plot(t, xt)
        # joining a new path starts far from it: the axis shows the tracking, not the joins
        lim = _axis_top(np.abs(xt), 3.0, quantile=0.9, floor=5.0)
        axs[3].set_ylim(-lim, lim)
        axs[3].set_ylabel("cross-track [m] (joins clipped)")
        axs[3].set_xlabel("vehicle time [s]")
        out.append(_save(fig, out_dir / "flight.png"))
        out.append(_margin_figure(plt, mission, main.policy, run, out_dir))
    return out


#: report.md's definition of the margins ``margin.png`` draws
MARGIN_DEFINITION = (
    "margin (margin.png): usable − reserve − predicted to the end, where usable is the "
    "battery filter's usable energy (down to the mission's cutoff voltage) and predicted to "
    "the end the energy the rest of the plan in force needs (flight and payload), as the "
    "daemon predicts it each second (status `engine.margin_j`, NAMED_VALUE_FLOAT "
    "MARGIN_WH). confidence margin: what the planner keeps back against the uncertainty, "
    "usable − reserve − its budget at the end of the mission, the budget being usable − "
    "reserve − z·σ (σ the root-sum-square of the usable energy's and of the predicted "
    "flight energy's standard deviations, z of the mission's `planner.confidence`; when "
    "a stage may be cut, only the continuation's flight energy, the landing, enters σ, "
    "docs/algorithm.md §3), or the "
    "capacity floor's bound when it is the larger (run.csv `confidence_margin_j`, from the "
    "last plan's problem). The planner spends the rest: while the margin exceeds the "
    "confidence margin it can raise the QoS, and when the margin falls to it (a smaller "
    "usable energy, a larger predicted flight energy, or a larger σ) the QoS drops; with "
    "\"infeasible\" plans the margin is below the confidence margin even at minimum QoS.")


def _margin_figure(plt: Any, mission: Mission, policy: str, run: dict[str, list[str]],
                   out_dir: Path) -> Path:
    """``margin.png``: usable energy, the prediction to the end and the margins of the
    ``policy`` flight, with its QoS, so that a QoS change can be read against them."""
    t = floats(run, "t_s")
    reserve_wh = mission.battery.reserve_wh
    usable_wh = floats(run, "usable_energy_j") / 3600
    needed_wh = reserve_wh + floats(run, "predicted_to_end_j") / 3600
    margin_wh = floats(run, "margin_j") / 3600
    conf_wh = (floats(run, "confidence_margin_j") / 3600 if "confidence_margin_j" in run
               else np.full(t.shape, np.nan))
    has_conf = bool(np.isfinite(conf_wh).any())
    fig, axs = plt.subplots(2, 1, figsize=(8, 7.5), sharex=True)
    fig.suptitle(f"{mission.name}: the {policy} flight: usable energy, predicted energy to "
                 "the end and the margin the planner keeps"
                 + ("" if has_conf else f"\n({policy} solves no plan: no confidence margin)"),
                 fontsize=10)
    axs[0].plot(t, usable_wh, label="usable (estimated)")
    axs[0].plot(t, needed_wh, label="reserve + predicted to the end")
    if has_conf:
        axs[0].plot(t, needed_wh + conf_wh, ls="--",
                    label="reserve + predicted to the end + confidence margin")
    axs[0].axhline(reserve_wh, color="r", ls=":", label="reserve")
    axs[0].set_ylim(0.0, 1.15 * mission.battery.capacity_wh)
    axs[0].set_ylabel("energy [Wh]")
    axs[0].legend(fontsize=8)
    axs[1].plot(t, margin_wh, label="margin: usable − reserve − predicted to the end")
    if has_conf:
        axs[1].plot(t, conf_wh, ls="--", label="confidence margin the planner keeps")
    axs[1].axhline(0.0, color="k", lw=0.6)
    active = floats(run, "active") > 0
    shown = margin_wh[active & np.isfinite(margin_wh)]
    if shown.size:
        lo, hi = float(np.quantile(shown, 0.02)), float(np.quantile(shown, 0.98))
        top = max(hi, float(np.nanmax(conf_wh)) if has_conf else hi)
        pad = 0.15 * max(top - min(lo, 0.0), 0.5)
        axs[1].set_ylim(min(lo, 0.0) - pad, top + pad)
    axs[1].set_ylabel("margin [Wh]")
    infeasible = np.array([s == "infeasible_min_plan" for s in run["plan_status"]])
    if infeasible.any():
        axs[1].fill_between(t, 0, 1, where=infeasible, transform=axs[1].get_xaxis_transform(),
                            color="r", alpha=0.08, label="plan infeasible (minimum QoS)")
    qos_ax = axs[1].twinx()
    for i, k in enumerate(k for k in run if k.startswith("qos:")):
        qos_ax.step(t, floats(run, k), where="post", color=f"C{(i + 3) % 10}", lw=0.9,
                    label=f"QoS {k[4:]} (right)")
    qos_ax.set_ylabel("QoS")
    handles = [h for ax in (axs[1], qos_ax) for h in ax.get_legend_handles_labels()[0]]
    axs[1].legend(handles=handles, fontsize=8, loc="best")
    axs[1].set_xlabel("vehicle time [s]")
    return _save(fig, out_dir / "margin.png")


def _axis_top(values: Any, factor: float, quantile: float = 0.995,
              floor: float = 1.0) -> float:
    """An axis limit that shows the bulk of a series, not its transients."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    return max(floor, factor * float(np.quantile(v, quantile))) if v.size else floor


def _save(fig: Any, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path

"""The horizon: how long each remaining stage will take, and the planner's steps over it.

One implementation, used by the engine (its plans, its status, the greedy baseline) and by
the lab's oracle.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from emplan_mav.core.guidance.paths import Tee, ground_speed_along
from emplan_mav.core.mission.model import (
    LINE_PASS_WIDTH_M,
    EndKind,
    Mission,
    PathKind,
    PathSpec,
    StageSpec,
)

#: horizon cap (steps) so one solve stays within the companion board's budget
MAX_STEPS = 480


def tee_params(tee: Tee, path_name: str, tee_now: Mapping[str, float]) -> np.ndarray:
    """The parameters of ``tee`` (path ``path_name``) at the tunables' values now; nominal
    for those ``tee_now`` does not hold."""
    return np.array([tee_now.get(f"{path_name}.{n}", float(v))
                     for n, v in zip(tee.param_names, tee.nominal_params(), strict=True)],
                    dtype=np.float64)


def remaining_stage_times_s(mission: Mission, tees: Mapping[str, Tee], *, stage_index: int,
                            elapsed_s: float, pos_ne_m: tuple[float, float],
                            tee_now: Mapping[str, float], wind_ne_mps: np.ndarray,
                            cut_within_s: float | None = None,
                            airspeed_mps: float | None = None
                            ) -> list[tuple[StageSpec, float]]:
    """(stage, remaining duration) for stage ``stage_index`` (flown for ``elapsed_s``, the
    vehicle at ``pos_ne_m``) and every later stage, at ``airspeed_mps`` (None: the cruise;
    the engine's: the airspeed commanded now, the plan's when it chooses one) in the wind.

    A duration is what it says; laps take the lap period of the path as tuned now in the
    wind (its length at airspeed if no lap can be flown); a reach is timed by
    :func:`reach_time_s` from where it starts: the vehicle's position for the current
    stage, the previous stage's end point, or, after a stage flown on a closed path (which
    may end anywhere on it), the mean over one lap of the times from each of its points.
    With ``cut_within_s``, the current stage is taken to end within that many seconds (a
    cut inside the recourse window): the next reach is then timed from the worst of the
    points the vehicle passes meanwhile.
    """
    out: list[tuple[StageSpec, float]] = []
    v = mission.vehicle.airspeed_mps if airspeed_mps is None else airspeed_mps
    starts: _Starts = ((pos_ne_m,), (1.0,))
    for i in range(stage_index, len(mission.stages)):
        st = mission.stages[i]
        path = mission.paths[st.path]
        tee = tees[path.name]
        params = tee_params(tee, path.name, tee_now)
        following = mission.stages[i + 1] if i + 1 < len(mission.stages) else None
        if st.end.kind is EndKind.DURATION:
            dur = st.end.duration_s
        elif st.end.kind is EndKind.LAPS:
            try:
                lap = tee.lap_period_s(params, v, wind_ne_mps)
            except ValueError:
                lap = tee.length_m(params) / v
            dur = st.end.laps * lap
        else:
            times = [reach_time_s(st, path, p, v, wind_ne_mps) for p in starts[0]]
            dur = (max(times) if i == stage_index + 1 and cut_within_s is not None
                   else float(np.dot(times, starts[1])))
        if i == stage_index and st.end.kind is not EndKind.REACH:
            dur -= elapsed_s
        out.append((st, max(dur, 0.0)))
        if st.end.point is not None:
            starts = (((st.end.point.north_m, st.end.point.east_m),), (1.0,))
        elif following is not None and following.end.kind is EndKind.REACH:
            # only a reach that follows needs to know where this stage may end
            starts = _start_points(tee, params, v, wind_ne_mps, pos_ne_m,
                                   current=i == stage_index, cut_within_s=cut_within_s)
    return out


#: start points of the next reach and their weights (summing to 1)
_Starts = tuple[tuple[tuple[float, float], ...], tuple[float, ...]]


def _start_points(tee: Tee, params: np.ndarray, airspeed_mps: float,
                  wind_ne_mps: np.ndarray, pos_ne_m: tuple[float, float], *, current: bool,
                  cut_within_s: float | None) -> _Starts:
    """Where a stage flown on ``tee`` may end: one lap's points weighted by the time spent
    near each (the stage ends at no phase in particular); for the current stage cut within
    ``cut_within_s``, the vehicle's position and the points it passes until then. An open
    path (or no lap in this wind): the vehicle's position."""
    lap = tee.lap_points(params, airspeed_mps, wind_ne_mps)
    if lap is None:
        return (pos_ne_m,), (1.0,)
    pts, dt = lap
    if current and cut_within_s is not None:
        k0 = int(np.argmin(np.hypot(pts[:, 0] - pos_ne_m[0], pts[:, 1] - pos_ne_m[1])))
        order = np.roll(np.arange(len(pts)), -k0)
        ahead = order[np.cumsum(dt[order]) - dt[order] <= cut_within_s]
        chosen = [pos_ne_m, *((float(pts[k, 0]), float(pts[k, 1])) for k in ahead)]
        return tuple(chosen), tuple([1.0 / len(chosen)] * len(chosen))
    w = dt / dt.sum()
    return (tuple((float(p[0]), float(p[1])) for p in pts),
            tuple(float(x) for x in w))


def reach_time_s(stage: StageSpec, path: PathSpec, start_ne_m: tuple[float, float],
                 airspeed_mps: float, wind_ne_mps: np.ndarray) -> float:
    """The time to reach ``stage``'s end point from ``start_ne_m`` at constant airspeed in
    the wind. On a line: across to it, then along it to the point's circle, each leg at its
    ground speed (the field turns the vehicle onto the line almost square when it is far
    from it); otherwise straight to the circle. A ground speed is at least 0.3 × airspeed.

    Checked against 242 SITL landings of agriculture-short (docs/algorithm.md §4): from the
    position at the stage's start it takes 0.97-1.28 times the flown time (median 1.14)."""
    end = stage.end
    assert end.point is not None
    e = np.array([end.point.north_m, end.point.east_m])
    p = np.array(start_ne_m, dtype=np.float64)
    if path.kind is PathKind.LINE:
        c = math.radians(path.rotation_deg)
        u = np.array([math.cos(c), math.sin(c)])
        n = np.array([-u[1], u[0]])
        s0 = np.array([path.centre.north_m, path.centre.east_m])
        along = max(float((e - s0) @ u) - float((p - s0) @ u) - end.radius_m, 0.0)
        across = float((p - s0) @ n)
        t = along / _ground_speed(u, airspeed_mps, wind_ne_mps)
        if abs(across) > 0.0:
            t += abs(across) / _ground_speed(-math.copysign(1.0, across) * n, airspeed_mps,
                                             wind_ne_mps)
        return t
    d = e - p
    dist = float(np.hypot(d[0], d[1]))
    if dist <= end.radius_m:
        return 0.0
    return (dist - end.radius_m) / _ground_speed(d / dist, airspeed_mps, wind_ne_mps)


def _ground_speed(course: np.ndarray, airspeed_mps: float, wind_ne_mps: np.ndarray) -> float:
    """Ground speed along the unit vector ``course`` while crabbing into the wind
    (:func:`~emplan_mav.core.guidance.paths.ground_speed_along`), at least 0.3 × airspeed
    (and that when the cross wind exceeds the airspeed)."""
    with np.errstate(invalid="ignore"):  # a cross wind above the airspeed: no solution
        g = float(ground_speed_along(course[:1], course[1:], airspeed_mps,
                                     np.asarray(wind_ne_mps, dtype=np.float64))[0])
    return max(g, 0.3 * airspeed_mps) if math.isfinite(g) else 0.3 * airspeed_mps


def stage_aligned_steps(stages: list[tuple[StageSpec, float]], step_s: float, total_s: float,
                        first_step_s: float | None = None
                        ) -> tuple[np.ndarray, list[StageSpec]]:
    """Horizon steps of ``step_s`` that never straddle a stage boundary.

    Each remaining stage gets whole steps and one partial last step, so every step has one
    stage's bounds. Beyond ``MAX_STEPS`` the step is lengthened; a horizon longer than the
    stages (``max_endurance``) extends the last stage. ``first_step_s``: the current
    stage's first step is that long (the reserve guard's window), if the stage lasts longer.
    """
    if first_step_s is not None and stages and stages[0][1] > first_step_s + 1.0:
        head, d0 = stages[0]
        rest, rest_owner = stage_aligned_steps([(head, d0 - first_step_s), *stages[1:]],
                                               step_s, total_s - first_step_s)
        return (np.concatenate(([first_step_s], rest))[:MAX_STEPS],
                [head, *rest_owner][:MAX_STEPS])
    durations = [d for _, d in stages]
    extra = max(total_s - sum(durations), 0.0)
    if extra > 0:
        durations[-1] += extra
    n_needed = sum(max(1, math.ceil(d / step_s - 1e-9)) for d in durations if d > 0)
    if n_needed > MAX_STEPS:
        step_s *= n_needed / MAX_STEPS * 1.05
    lengths: list[float] = []
    owner: list[StageSpec] = []
    for (st, _), d in zip(stages, durations, strict=True):
        if d <= 0:
            continue
        k = max(1, math.ceil(d / step_s - 1e-9))
        part = [step_s] * (k - 1) + [max(d - step_s * (k - 1), 1.0)]
        lengths += part
        owner += [st] * k
    if not lengths:  # nothing left to fly: one short step in the current stage
        lengths, owner = [1.0], [stages[0][0]]
    return np.array(lengths[:MAX_STEPS]), owner[:MAX_STEPS]


def stage_done(stage: StageSpec, path: PathSpec, *, elapsed_s: float, lap_period_s: float,
               pos_ne_m: np.ndarray | None) -> bool:
    """Whether ``stage`` (flown on ``path`` for ``elapsed_s``, laps of ``lap_period_s``, the
    vehicle at ``pos_ne_m``, None before a position) has ended."""
    end = stage.end
    if end.kind is EndKind.DURATION:
        return elapsed_s >= end.duration_s
    if end.kind is EndKind.LAPS:
        return elapsed_s >= end.laps * lap_period_s
    if pos_ne_m is None or end.point is None:
        return False
    dn = float(pos_ne_m[0]) - end.point.north_m
    de = float(pos_ne_m[1]) - end.point.east_m
    if math.hypot(dn, de) <= end.radius_m:
        return True
    if path.kind is PathKind.LINE:
        # passed the point along the line (a wide miss still ends the transit)
        c = math.radians(path.rotation_deg)
        along = dn * math.cos(c) + de * math.sin(c)
        across = -dn * math.sin(c) + de * math.cos(c)
        return along >= 0.0 and abs(across) <= LINE_PASS_WIDTH_M
    return False

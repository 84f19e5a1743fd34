"""The horizon: how long each remaining stage will take, and the planner's steps over it.

One implementation, used by the engine (its plans, its status, the greedy baseline) and by
the lab's oracle.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from emplan_mav.core.guidance.paths import Tee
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
                            tee_now: Mapping[str, float], wind_ne_mps: np.ndarray
                            ) -> list[tuple[StageSpec, float]]:
    """(stage, remaining duration) for stage ``stage_index`` (flown for ``elapsed_s``, the
    vehicle at ``pos_ne_m``) and every later stage, at cruise airspeed in the wind.

    A duration is what it says; laps take the lap period of the path as tuned now in the
    wind (its length at airspeed if no lap can be flown); a reach is the straight distance
    to the end point's circle (a line's from its start, unless it is the current stage),
    at airspeed less the wind speed, whatever the course (at least 0.3 × airspeed).
    """
    out: list[tuple[StageSpec, float]] = []
    v_ground = mission.vehicle.airspeed_mps
    pos = pos_ne_m
    for i in range(stage_index, len(mission.stages)):
        st = mission.stages[i]
        path = mission.paths[st.path]
        if st.end.kind is EndKind.DURATION:
            dur = st.end.duration_s
        elif st.end.kind is EndKind.LAPS:
            tee = tees[path.name]
            try:
                lap = tee.lap_period_s(tee_params(tee, path.name, tee_now),
                                       mission.vehicle.airspeed_mps, wind_ne_mps)
            except ValueError:
                lap = tee.length_m(tee_params(tee, path.name, tee_now)) / v_ground
            dur = st.end.laps * lap
        else:
            assert st.end.point is not None
            start = pos if i == stage_index else (
                (path.centre.north_m, path.centre.east_m) if path.kind is PathKind.LINE
                else pos)
            dur = max(0.0, math.hypot(st.end.point.north_m - start[0],
                                      st.end.point.east_m - start[1])
                      - st.end.radius_m) / max(v_ground - float(np.hypot(
                          *wind_ne_mps)), 0.3 * v_ground)
        if i == stage_index and st.end.kind is not EndKind.REACH:
            dur -= elapsed_s
        out.append((st, max(dur, 0.0)))
        if st.end.point is not None:
            pos = (st.end.point.north_m, st.end.point.east_m)
    return out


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

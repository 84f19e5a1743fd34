"""Scoring a flown mission: the same value the planner maximises, and the oracle's yardstick.

The mission value of a trajectory of decisions is

    V = Σ_k Δt_k Σ_i w_i · x̄_i(t_k)  /  (T_mission · Σ_i |w_i|)

where x̄_i ∈ [0, 1] is variable i (a QoS or a tunable TEE parameter) normalised on its
global bounds (for a negative weight, 1 − x̄_i, so "smaller is better" also scores in
[0, 1]), and T_mission the planned mission time. A mission that stops early scores only the
time it flew. This mirrors the planner's objective (docs/algorithm.md) without the change
penalty, so the flown value, the planner's and the oracle's are comparable.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from emplan_mav.core.mission.model import Mission


@dataclass(frozen=True, slots=True)
class Scored:
    value: float  # in [0, 1]
    flown_s: float


def variable_weights(mission: Mission) -> dict[str, float]:
    """Weight of every decision variable (QoS default 1, tunables default 0)."""
    out: dict[str, float] = {}
    for name in mission.payload.qos_names():
        out[name] = mission.objective.weights.get(name, 1.0)
    for p in mission.paths.values():
        for t in p.tunables:
            name = f"{p.name}.{t.name}"
            out[name] = mission.objective.weights.get(name, 0.0)
    return out


def _normalised(mission: Mission, name: str, x: np.ndarray) -> np.ndarray:
    node, _, param = name.partition(".")
    lo = hi = 0.0
    for n in mission.payload.nodes:
        for q in n.qos:
            if n.name == node and q.name == param:
                lo, hi = q.min, q.max
    if node in mission.paths:
        t = mission.paths[node].tunable(param)
        lo, hi = t.min, t.max
    out: np.ndarray = np.clip((x - lo) / (hi - lo), 0.0, 1.0)
    return out


def score(mission: Mission, t_s: Sequence[float], values: Mapping[str, Sequence[float]],
          mission_time_s: float, flown_path: Sequence[str] | None = None) -> Scored:
    """Value of decisions sampled at ``t_s`` (each held until the next sample).

    ``values[name]`` holds the variable's value at each sample; ``flown_path[k]`` names the
    path flown at sample k, so a tunable only scores while its path is flown.
    """
    t = np.asarray(t_s, dtype=np.float64)
    if t.size < 2 or mission_time_s <= 0:
        return Scored(0.0, 0.0)
    dt = np.diff(t)
    weights = variable_weights(mission)
    total_w = sum(abs(w) for w in weights.values())
    if total_w == 0:
        return Scored(0.0, float(t[-1] - t[0]))
    acc = 0.0
    for name, w in weights.items():
        if w == 0 or name not in values:
            continue
        x = np.asarray(values[name], dtype=np.float64)[:-1]
        xn = _normalised(mission, name, x)
        if w < 0:
            xn = 1.0 - xn
        mask = np.ones(dt.size)
        owner = name.partition(".")[0]
        if owner in mission.paths and flown_path is not None:
            mask = np.array([p == owner for p in flown_path[:-1]], dtype=np.float64)
        acc += abs(w) * float(np.sum(dt * xn * mask))
    return Scored(acc / (mission_time_s * total_w), float(t[-1] - t[0]))

"""The mission engine's checkpoint, written from a value (:meth:`EngineCheckpoint.to_dict`)
and read back into one, validated before the engine takes it
(:meth:`~emplan_mav.core.engine.MissionEngine.restore`), so a checkpoint that does not fit
the mission changes nothing."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from emplan_mav.core.energy.battery import BatteryEstimator, BatteryParams
from emplan_mav.core.energy.estimator import EnergyEstimator, EstimatorParams
from emplan_mav.core.mission import Mission
from emplan_mav.core.planning import AdoptedPlan


@dataclass(frozen=True, slots=True)
class EngineCheckpoint:
    """What :meth:`MissionEngine.checkpoint` wrote, as the engine's own objects."""

    estimator: EnergyEstimator
    battery: BatteryEstimator
    active: bool
    complete: bool
    stage_index: int
    stage_start_t_s: float
    stages_cut: int
    qos: dict[str, float]
    tee_now: dict[str, float]
    tee_target: dict[str, float]
    plan: AdoptedPlan | None

    def to_dict(self, mission: str) -> dict[str, Any]:
        """JSON-serialisable, for ``mission``: what :func:`read_engine_checkpoint` reads."""
        return {
            "mission": mission, "estimator": self.estimator.to_checkpoint(),
            "battery": self.battery.to_checkpoint(), "active": self.active,
            "complete": self.complete, "stage_index": self.stage_index,
            "stage_start_t_s": self.stage_start_t_s, "stages_cut": self.stages_cut,
            "qos": dict(self.qos), "tee_now": dict(self.tee_now),
            "tee_target": dict(self.tee_target),
            "plan": None if self.plan is None else self.plan.to_checkpoint()}


def read_engine_checkpoint(data: Mapping[str, Any], mission: Mission,
                           estimator_params: EstimatorParams, battery_params: BatteryParams,
                           qos_names: set[str]) -> EngineCheckpoint:
    """``data`` for ``mission`` (raises ``ValueError`` if it does not fit)."""
    if data.get("mission") != mission.name:
        raise ValueError(f"checkpoint is for mission {data.get('mission')!r}, "
                         f"not {mission.name!r}")
    est = EnergyEstimator.from_checkpoint(estimator_params, data["estimator"])
    # a checkpoint written before the battery filter was kept: it starts afresh
    battery = (BatteryEstimator.from_checkpoint(battery_params, data["battery"])
               if data.get("battery") is not None else BatteryEstimator(battery_params))
    stage_index = int(data["stage_index"])
    if not 0 <= stage_index < len(mission.stages):
        raise ValueError("checkpoint stage index out of range")
    qos = {k: float(v) for k, v in data["qos"].items()}
    if set(qos) != qos_names:
        raise ValueError("checkpoint QoS names do not match the mission")
    p = data.get("plan")
    return EngineCheckpoint(
        estimator=est, battery=battery, active=bool(data["active"]),
        complete=bool(data["complete"]), stage_index=stage_index,
        stage_start_t_s=float(data["stage_start_t_s"]),
        stages_cut=int(data.get("stages_cut", 0)), qos=qos,
        tee_now={k: float(v) for k, v in data["tee_now"].items()},
        tee_target={k: float(v) for k, v in data["tee_target"].items()},
        plan=None if p is None else AdoptedPlan.from_checkpoint(p))

"""The airspeed identification manoeuvre and the power–airspeed curve it teaches (pure).

A stage that declares ``identify_airspeed`` (missions/README.md, "Airspeed") flies, once the
energy estimator is ready (its learning window is then flown at cruise, undisturbed), each
of the manoeuvre's speeds for ``dwell_s`` counted from its command, then the cruise again.
The stage's cruise before the manoeuvre (from ``settle_s`` after the stage's start) is a
segment of the curve too.
The engine's guidance command carries the speed (:meth:`AirspeedIdent.airspeed_mps`) and
the airspeed tunable's rate limit, which the daemon sends as GUIDED_CHANGE_SPEED (param3).

The curve (:mod:`emplan_mav.core.energy.airspeed_power`) learns, in that stage only, from
the samples ``settle_s`` after each speed's ramp (the change at the rate limit) until the
next command: each dwell is one segment, and after the manoeuvre the cruise is one segment
per ``CRUISE_SEGMENT_S``. A mission without the manoeuvre learns nothing and flies as it
did: nothing here runs.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from emplan_mav.core.energy.airspeed_power import CurveEstimate, CurveParams, PowerCurveLearner
from emplan_mav.core.energy.fourier_model import FourierParams
from emplan_mav.core.mission.derived import flight_power_guess_w
from emplan_mav.core.mission.model import AirspeedIdentSpec, Mission, StageSpec

#: the planner's TEE column of the airspeed (m/s), when a curve is learnt
AIRSPEED_TEE = "vehicle.airspeed_mps"

_log = logging.getLogger(__name__)

#: after the manoeuvre, the cruise's segments are this long (whole laps of it are used)
CRUISE_SEGMENT_S = 180.0


@dataclass(frozen=True, slots=True)
class Leg:
    """One commanded airspeed of the manoeuvre, from ``t0_s``; steady from ``steady_s``."""

    index: int  # -1: the cruise after the manoeuvre
    airspeed_mps: float
    t0_s: float
    steady_s: float
    t1_s: float  # the next command (inf for the cruise after)


def legs(spec: AirspeedIdentSpec, start_t_s: float, cruise_mps: float,
         rate_mps_per_s: float | None) -> tuple[Leg, ...]:
    """The manoeuvre's legs from ``start_t_s``, and the cruise after it. A change at
    ``rate_mps_per_s`` (None: a step) ramps for |ΔV|/rate before ``settle_s`` counts."""
    out: list[Leg] = []
    prev, t = cruise_mps, start_t_s
    speeds = [*spec.speeds_mps, cruise_mps]
    for i, v in enumerate(speeds):
        ramp = 0.0 if not rate_mps_per_s else abs(v - prev) / rate_mps_per_s
        last = i == len(speeds) - 1
        out.append(Leg(-1 if last else i, v, t, t + ramp + spec.settle_s,
                       math.inf if last else t + spec.dwell_s))
        prev, t = v, t + spec.dwell_s
    return tuple(out)


class AirspeedIdent:
    """The engine's manoeuvre and curve; inert (no learner) for a mission without one."""

    def __init__(self, mission: Mission) -> None:
        self.mission = mission
        self.enabled = any(s.identify_airspeed is not None for s in mission.stages)
        self.learner: PowerCurveLearner | None = None
        if self.enabled:
            guess, _ = flight_power_guess_w(mission)
            self.learner = PowerCurveLearner(CurveParams.for_cruise(
                mission.vehicle.airspeed_mps, guess))
        self._stage: StageSpec | None = None
        self._legs: tuple[Leg, ...] = ()
        self._pending = False
        #: the flight power's slow component (std, τ) as the energy estimator had matched
        #: it when the manoeuvre started: its later matching sees the manoeuvre's own
        #: speed changes as unmodelled power and grows with them
        self._slow: tuple[float, float] | None = None

    def _close(self, t_s: float, model: FourierParams) -> None:
        assert self.learner is not None
        std, tau = (model.slow_std_w, model.slow_tau_s) if self._slow is None else self._slow
        if self.learner.close(t_s, model.period_s, slow_std_w=std, slow_tau_s=tau):
            v, p, sd = self.learner.points[-1]
            _log.info("airspeed curve segment", extra={
                "t_s": t_s, "airspeed_mps": round(v, 2), "power_w": round(p, 2),
                "std_w": round(sd, 2), "segments": self.learner.segments})

    def on_stage(self, t_s: float, stage: StageSpec, model: FourierParams) -> None:
        """A stage starts: the manoeuvre is pending if it declares one (until it starts,
        the stage's cruise is a segment too); the previous stage's segment is closed (the
        curve learns only in a manoeuvre's stage)."""
        if self.learner is None:
            return
        self._close(t_s, model)
        self._stage = stage
        self._legs = ()
        self._slow = None
        self._pending = stage.identify_airspeed is not None
        if stage.identify_airspeed is not None:
            v = self.mission.vehicle.airspeed_mps
            self._legs = (Leg(-2, v, t_s, t_s + stage.identify_airspeed.settle_s, math.inf),)

    def end(self, t_s: float, model: FourierParams) -> None:
        """The mission is complete: the segment in progress is fitted, nothing more."""
        if self.learner is not None:
            self._close(t_s, model)
        self._stage, self._legs, self._pending = None, (), False

    @property
    def pending(self) -> bool:
        """A manoeuvre waits for the energy estimator to be ready."""
        return self._pending

    def start_if_ready(self, t_s: float, ready: bool, model: FourierParams) -> None:
        """Start the pending manoeuvre once the energy estimator is ready (``model``: its
        model then, whose slow component is kept for the manoeuvre's segments). While no
        segment has been fitted, the mean power of the stage's cruise so far re-centres the
        curve's prior (the mission's guess is a guess)."""
        stage = self._stage
        if not self._pending or not ready or stage is None or stage.identify_airspeed is None:
            return
        assert self.learner is not None
        cruise_w = self.learner.segment_mean_w()
        if self.learner.segments == 0 and cruise_w is not None and cruise_w > 0:
            self.learner.reset_prior(cruise_w)
        self._close(t_s, model)  # the cruise before it
        self._slow = (model.slow_std_w, model.slow_tau_s)
        self._pending = False
        tun = self.mission.airspeed_tunable(stage)
        self._legs = legs(stage.identify_airspeed, t_s, self.mission.vehicle.airspeed_mps,
                          None if tun is None else tun.max_rate_mps_per_s)

    def leg(self, t_s: float) -> Leg | None:
        """The leg flown at ``t_s`` (None: no manoeuvre in this stage, or not yet)."""
        for lg in self._legs:
            if lg.t0_s <= t_s < lg.t1_s:
                return lg
        return None

    def airspeed_mps(self, t_s: float) -> float | None:
        """The airspeed the manoeuvre commands now (None: nothing to command)."""
        lg = self.leg(t_s)
        return None if lg is None else lg.airspeed_mps

    def commanded_mps(self, t_s: float, stage: StageSpec, targets: Mapping[str, float],
                      manoeuvre: bool = True) -> float | None:
        """The airspeed to command at ``t_s`` in ``stage``: the manoeuvre's, but after its
        speeds the plan's target (``targets[AIRSPEED_TEE]``) where the stage has an airspeed
        tunable (docs/algorithm.md §3 "Airspeed as a decision"); None: nothing to command.
        Without ``manoeuvre``, the plan's target only (the speed the horizon's later stages
        are timed at: a manoeuvre's speed ends with its stage)."""
        planned = (targets.get(AIRSPEED_TEE)
                   if self.mission.airspeed_tunable(stage) is not None else None)
        lg = self.leg(t_s)
        if planned is not None and (lg is None or lg.index == -1):
            return planned
        return None if lg is None or not manoeuvre else lg.airspeed_mps

    def planning_curve(self, t_s: float) -> CurveEstimate | None:
        """The curve the planner may choose airspeed on at ``t_s``: None while a manoeuvre
        is pending or flies one of its speeds (its speeds are not the plan's to change)."""
        lg = self.leg(t_s)
        if self._pending or (lg is not None and lg.index >= 0):
            return None
        return self.estimate(t_s)

    def on_sample(self, t_s: float, airspeed_mps: float | None, flight_power_w: float | None,
                  climb_mps: float, model: FourierParams, *,
                  commanded_mps: float | None = None) -> None:
        """A battery sample's flight power (measured less the compute power); ``model``:
        the energy estimator's (its lap period and slow component); ``commanded_mps``: the
        airspeed commanded (after the manoeuvre, the plan's: its segments are at it)."""
        lg = self.leg(t_s)
        if self.learner is None or lg is None:
            return
        if t_s < lg.steady_s:
            # still ramping or settling: the previous leg's segment, if any, is over
            self._close(t_s, model)
            return
        if lg.index < 0 and self.learner.segment_age_s() >= CRUISE_SEGMENT_S:
            self._close(t_s, model)
        target = lg.airspeed_mps
        if lg.index == -1 and commanded_mps is not None:
            target = commanded_mps
        self.learner.sample(t_s, airspeed_mps, flight_power_w, target, climb_mps=climb_mps)

    def estimate(self, t_s: float) -> CurveEstimate | None:
        return None if self.learner is None else self.learner.estimate(t_s)

    def summary(self, t_s: float) -> dict[str, Any] | None:
        """The learnt power–airspeed curve at ``t_s`` (``CurveEstimate.summary``), None
        without an identification manoeuvre in the mission."""
        est = self.estimate(t_s)
        return None if est is None else est.summary()

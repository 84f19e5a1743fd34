"""The mission engine: the pure core the daemon drives.

``MissionEngine`` owns the mission's progress (stages), the energy estimator, the battery
estimator, the active plan and the guidance state. The shell feeds it decoded telemetry
records and the vehicle time ``t_s``; it answers with decisions (guidance commands, QoS,
planning problems) and events (frozen dataclasses). It never touches sockets, files or
clocks. Planning is split so the shell can solve in a worker thread:

    if engine.planning_due(t_s):
        request = engine.plan_request(t_s)                # loop thread, cheap
        plan = engine.solve(request.problem)              # worker thread, pure
        events = engine.apply_plan(t_s, request, plan)    # loop thread (None: late/failed)

A shell that waits instead of asking at every tick awaits ``engine.planning_wake_t_s()``
and looks again whenever telemetry or a command has moved the engine's state.

The request is a value (:mod:`emplan_mav.core.planning`): built by a pure function from the
mission and the engine's frozen :class:`~emplan_mav.core.planning.PlanInputs`, and handed
back with its plan; the engine keeps only the plan it adopts.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from emplan_mav.core.airspeed_ident import AirspeedIdent
from emplan_mav.core.assembly import (
    battery_params,
    build_tee,
    default_qos,
    estimator_params,
    nominal_tunables,
)
from emplan_mav.core.energy.battery import BatteryEstimator, BatteryState
from emplan_mav.core.energy.compute_power import ComputePowerTable, PowerLookup
from emplan_mav.core.energy.estimator import EnergyEstimator
from emplan_mav.core.energy.frozen_gate import FrozenReadingGate
from emplan_mav.core.energy.pack_logbook import PackPrior
from emplan_mav.core.engine_checkpoint import EngineCheckpoint, read_engine_checkpoint
from emplan_mav.core.events import (
    BatteryMonitorStuck,
    EngineStatus,
    Event,
    GuidanceCommand,
    GuidedPoint,
    MissionComplete,
    MissionStarted,
    MissionSwapped,
    PlanInfeasible,
    StageChanged,
    StageCut,
)
from emplan_mav.core.guidance.frames import LocalFrame
from emplan_mav.core.guidance.paths import Tee
from emplan_mav.core.horizon import remaining_stage_times_s, stage_done
from emplan_mav.core.mission.derived import power_table, qos_corner, qos_vector
from emplan_mav.core.mission.flyable import Flyable, flyable_tunables, limited
from emplan_mav.core.mission.model import (
    Mission,
    PathSpec,
    StageSpec,
)
from emplan_mav.core.pack_report import PackReports
from emplan_mav.core.plan_keeper import PlanKeeper
from emplan_mav.core.planner.mpc import PlanCache, plan
from emplan_mav.core.planner.problem import (
    Plan,
    PlanningProblem,
    PlanStatus,
)
from emplan_mav.core.planning import (
    PlanInputs,
    PlanRequest,
    build_request,
    ends_in_window,
    energy_to_end_j,
    guard_window_s,
    planned_cut_s,
)
from emplan_mav.core.policies import (
    PRODUCT,
    Planning,
    Policy,
    PolicyRule,
    greedy_step,
    policy_rule,
    stage_start_settings,
)
from emplan_mav.core.records import (
    AirDataRecord,
    AttitudeRecord,
    BatteryRecord,
    NavRecord,
    SmartBatteryRecord,
    WindRecord,
)
from emplan_mav.core.steering import PatternPeriod, Steering
from emplan_mav.core.usable import GapDraw, UsableBounds, battery_status, usable_bounds
from emplan_mav.core.vehicle_view import VehicleView

#: the vehicle clock going back by more than this is a restart (reboot), not jitter
CLOCK_RESTART_S = 10.0
#: relative change of the flown pattern's period that rebuilds the Fourier model
PERIOD_CHANGE = 0.03


class MissionEngine:
    """Pure mission state machine; see the module docstring for the calling pattern."""

    def __init__(self, mission: Mission, *, policy: Policy = PRODUCT,
                 pack_prior: PackPrior | None = None) -> None:
        #: the pack's prior from the pack logbook (None: the mission's label)
        self.pack_prior = pack_prior
        #: what the policy does, from the one table (core/policies.py)
        self.rule: PolicyRule = policy_rule(policy)
        self.policy: Policy = policy
        #: the plan in force, the next plan's time, the failures in a row, the guard's count
        self.plans = PlanKeeper()
        #: the solver's structures and convex covers, this engine's own: its solves run one
        #: at a time (a worker thread's, or the loop's greedy step), never two engines' at once
        self.plan_cache = PlanCache()
        #: the autopilot's bank limit where the parameter handshake found it stricter
        #: (None: the mission's own)
        self._autopilot_bank_deg: float | None = None
        #: the tunables flown now and their targets, by dotted name, and the guidance
        self.steering = Steering({})
        self._set_mission(mission)
        self.estimator = EnergyEstimator(estimator_params(mission))
        self.battery = BatteryEstimator(battery_params(mission.battery, pack_prior))
        self._battery_state: BatteryState | None = None
        self._gap: GapDraw | None = None  # energy taken off since the last battery sample
        self.battery_records_empty = 0
        self.frozen_gate = FrozenReadingGate()
        self.stages_cut = 0
        self._cut_requested = False
        self._activated_t_s = 0.0
        self.active = False
        self.complete = False
        self.stage_index = 0
        self.stage_start_t_s = 0.0
        #: the vehicle as the latest telemetry shows it
        self.view = VehicleView()
        self._period = PatternPeriod()
        self._last_t_s = 0.0
        #: the vehicle clock's total shift by restarts (see :meth:`_rebase`)
        self._epoch_s = 0.0
        self._pending: Mission | None = None
        self._pending_now = False
        self._pack_reports = PackReports()

    # -- mission and its derived pieces ---------------------------------------------------
    def _set_mission(self, mission: Mission) -> None:
        self.mission = mission
        self._limit_tunables()
        self.frame = LocalFrame(mission.origin.lat_deg, mission.origin.lon_deg,
                                mission.origin.alt_amsl_m)
        self.tees: dict[str, Tee] = {name: build_tee(p) for name, p in mission.paths.items()}
        self.table: ComputePowerTable = power_table(mission)
        self._power = PowerLookup(self.table)
        self.qos_names: tuple[str, ...] = mission.payload.qos_names()
        self._qos: dict[str, float] = default_qos(mission)
        self.steering.reset(nominal_tunables(mission))
        self._apply_fixed(mission.stages[0])
        #: the airspeed identification manoeuvre and its curve (inert without one)
        self.airspeed_ident = AirspeedIdent(mission)

    def limit_bank(self, bank_limit_deg: float) -> Flyable:
        """The effective bank limit (the stricter of the mission's and the autopilot's,
        :func:`~emplan_mav.core.autopilot_params.review`) bounds the path sizes the planner
        and the baselines may pick from now on (:mod:`~emplan_mav.core.mission.flyable`)."""
        self._autopilot_bank_deg = bank_limit_deg
        return self._limit_tunables()

    def _limit_tunables(self) -> Flyable:
        bank = self.mission.vehicle.bank_limit_deg
        if self._autopilot_bank_deg is not None:
            bank = min(bank, self._autopilot_bank_deg)
        self.flyable = flyable_tunables(self.mission, bank)
        #: the mission as the planner sees it: its tunables within :attr:`flyable`
        self.plan_mission = limited(self.mission, self.flyable)
        return self.flyable

    @property
    def _plan(self) -> Plan | None:
        """The plan in force (None: none)."""
        return self.plans.plan

    @property
    def stage(self) -> StageSpec:
        return self.mission.stages[min(self.stage_index, len(self.mission.stages) - 1)]

    def _path(self) -> PathSpec:
        return self.mission.paths[self.stage.path]

    def compute_power_w(self) -> float:
        """g(QoS) of the QoS in use now, from the mission's table."""
        return self._power.power_w(qos_vector(self.mission, self._qos))

    # -- telemetry in -------------------------------------------------------------------
    def on_battery(self, rec: BatteryRecord) -> list[Event]:
        self._tick(rec.t_s)
        # A stuck monitor's repeats are held back, then dropped: a dropout, not news.
        gate = self.frozen_gate
        was = gate.frozen
        for admitted in gate.admit(rec):
            self._battery_sample(admitted)
        if gate.frozen != was:
            return [BatteryMonitorStuck(rec.t_s, gate.frozen, gate.dropped)]
        return []

    def _battery_sample(self, rec: BatteryRecord) -> None:
        self.estimator.update(rec.t_s, rec.power_w, self.compute_power_w())
        if self.airspeed_ident.enabled and self.active and not self.complete:
            ident, p = self.airspeed_ident, rec.power_w
            if ident.pending and rec.t_s >= self._estimator_ready_t_s():
                ident.start_if_ready(rec.t_s, True, self.estimator.model)
            ident.on_sample(rec.t_s, self.view.airspeed_mps,
                            None if p is None else p - self.compute_power_w(),
                            self.view.climb_mps, self.estimator.model,
                            commanded_mps=self._airspeed_cmd_mps(rec.t_s))
        if (rec.voltage_v is None and rec.current_a is None and rec.energy_consumed_j is None
                and rec.current_consumed_mah is None):
            # every field unknown (a sensor dropout reported as sentinels): nothing to learn,
            # and the last real sample's time must stay, so its age is accounted for
            self.battery_records_empty += 1
            return
        self._battery_state = self.battery.update(rec)

    def on_smart_battery(self, rec: SmartBatteryRecord) -> list[Event]:
        """A smart battery's report of itself (:mod:`emplan_mav.core.pack_report`)."""
        self._tick(rec.t_s)
        event = self._pack_reports.judge(rec, self.mission.battery, self.battery)
        if event is not None and event.used:  # fused: the filter's state has moved
            self._battery_state = self.battery.state() or self._battery_state
        return [] if event is None else [event]

    def on_nav(self, rec: NavRecord) -> list[Event]:
        self._tick(rec.t_s)
        self.view.see_nav(rec, self.frame)
        return self._advance_stage(rec.t_s)

    def on_attitude(self, rec: AttitudeRecord) -> None:
        self._tick(rec.t_s)
        self.view.see_attitude(rec)

    def on_air(self, rec: AirDataRecord) -> None:
        self._tick(rec.t_s)
        self.view.see_air(rec)

    def on_wind(self, rec: WindRecord) -> None:
        self._tick(rec.t_s)
        self.view.see_wind(rec)
        self._update_period(rec.t_s)

    def _tick(self, t_s: float) -> None:
        if t_s < self._last_t_s - CLOCK_RESTART_S:
            self._rebase(t_s - self._last_t_s)
        self._last_t_s = max(self._last_t_s, t_s)

    def _rebase(self, delta_s: float) -> None:
        """The vehicle clock restarted (autopilot reboot): shift every time the engine keeps
        by ``delta_s`` (the estimator re-bases itself: it treats the restart as a gap)."""
        self.stage_start_t_s += delta_s
        self.plans.shift(delta_s)
        self._activated_t_s += delta_s
        self._epoch_s += delta_s
        self.steering.shift(delta_s)
        self._last_t_s += delta_s

    # -- mission control ------------------------------------------------------------------
    def activate(self, t_s: float) -> list[Event]:
        """Start (or resume) flying the mission; stage time counts from the first start."""
        if self.active or self.complete:
            return []
        self.active = True
        self.stage_start_t_s = t_s
        self._activated_t_s = t_s
        self.plans.due_at(t_s)
        self._update_period(t_s)
        self.airspeed_ident.on_stage(t_s, self.stage, self.estimator.model)
        return [MissionStarted(t_s, self.mission.name)]

    def set_pack_prior(self, prior: PackPrior | None) -> bool:
        """Another prior for the pack (the power-on check widened it), before the mission
        starts (False, nothing done, after): the battery filter starts afresh from it."""
        if not (self.active or self.complete):
            self.pack_prior, self._battery_state, self._gap = prior, None, None
            self.battery = BatteryEstimator(battery_params(self.mission.battery, prior))
        return not (self.active or self.complete)

    def request_swap(self, mission: Mission, *, now: bool = False) -> None:
        """Swap in ``mission`` at the next stage boundary (or at once with ``now``)."""
        self._pending = mission
        self._pending_now = now

    def swap_if_idle(self, t_s: float) -> list[Event]:
        """Swap in the requested mission now if none flies (else at its stage's end)."""
        if self._pending is None or (self.active and not self.complete):
            return []
        return self._swap(t_s)

    def _swap(self, t_s: float) -> list[Event]:
        assert self._pending is not None
        previous = self.mission.name
        same_pack = battery_params(self._pending.battery, self.pack_prior) == self.battery.params
        self._set_mission(self._pending)
        self._pending = None
        if self.active:
            self.airspeed_ident.on_stage(t_s, self.stage, self.estimator.model)
        self.estimator.params = dataclasses.replace(
            self.estimator.params, measurement_var_w2=estimator_params(
                self.mission).measurement_var_w2)
        if not same_pack:
            # another pack declared: its filter starts afresh. The same declaration is the
            # same pack in flight: what was counted and learnt of it is kept
            self.battery = BatteryEstimator(battery_params(self.mission.battery, self.pack_prior))
            self._battery_state = None
            self._gap = None
        self.stage_index = 0
        self.stage_start_t_s = t_s
        self.complete = False
        self.plans.drop()
        self.plans.due_at(t_s)
        self._update_period(t_s)
        return [MissionSwapped(t_s, previous, self.mission.name)]

    def _advance_stage(self, t_s: float) -> list[Event]:
        events: list[Event] = []
        if self._pending is not None and (self._pending_now or not self.active or self.complete):
            events += self._swap(t_s)
        if not self.active or self.complete:
            return events
        a = self.plans.adopted
        if (not self._cut_requested and self.rule.follows_plan and a is not None
                and a.cut_due(t_s, self.stage.name)
                and self.stage_index < len(self.mission.stages) - 1):
            events += self._cut(t_s, 0.0, planned=True)
        if self._cut_requested or stage_done(
                self.stage, self._path(), elapsed_s=t_s - self.stage_start_t_s,
                lap_period_s=self.estimator.params.period_s,
                pos_ne_m=self.view.pos_ne_m):
            self._cut_requested = False
            previous = self.stage.name
            if self._pending is not None:
                events += self._swap(t_s)
                return events
            self.stage_index += 1
            self.stage_start_t_s = t_s
            if self.stage_index >= len(self.mission.stages):
                self.complete = True
                self.stage_index = len(self.mission.stages) - 1
                self.airspeed_ident.end(t_s, self.estimator.model)
                events.append(MissionComplete(t_s, self.mission.name))
            else:
                events.append(StageChanged(t_s, previous, self.stage.name))
                self._apply_fixed(self.stage)
                self.plans.due_at(t_s)  # re-plan at once for the new stage
                self.airspeed_ident.on_stage(t_s, self.stage, self.estimator.model)
                self._update_period(t_s)
        return events

    def _update_period(self, t_s: float) -> None:
        """Period of the flown pattern: one lap at the commanded airspeed (the cruise, or
        the identification manoeuvre's) in the current wind."""
        path = self._path()
        period = self._period(path, self.tees[path.name],
                              self.steering.params(self.tees[path.name], path),
                              self._airspeed_cmd_mps(t_s)
                              or self.mission.vehicle.airspeed_mps, self.view.wind_ne_mps)
        now = self.estimator.params.period_s
        if period is not None and abs(period - now) > PERIOD_CHANGE * now:
            self.estimator.set_period(max(t_s, self._last_t_s), period)

    def _airspeed_cmd_mps(self, t_s: float, manoeuvre: bool = True) -> float | None:
        """The airspeed commanded at ``t_s`` (:meth:`AirspeedIdent.commanded_mps`)."""
        return self.airspeed_ident.commanded_mps(t_s, self.stage, self.steering.tee_target,
                                                 manoeuvre)

    # -- planning ---------------------------------------------------------------------------
    def planning_due(self, t_s: float) -> bool:
        return t_s >= self.planning_wake_t_s()

    def _estimator_ready_t_s(self) -> float:
        """From when the energy estimate can be planned on: at once when it is given in the
        mission or learned, else when the first ``learn_window_s`` of flight are over
        (until then the QoS stays at its defaults: a plan on the first few samples would be
        noise)."""
        em = self.mission.energy_model
        if not em.learn or self.estimator.learned:
            return -math.inf
        return self._activated_t_s + em.learn_window_s

    def planning_wake_t_s(self) -> float:
        """The vehicle time from which planning is due, as far as the engine's state says
        now (``inf``: not while nothing flies, or the policy never plans): one planning
        period after the last plan, once the estimate can be planned on. The state can
        move it earlier: a start, a new stage, a swap, the estimator having learned, a
        vehicle reboot; a caller that waits for it looks again after each of those."""
        if self.rule.planning is Planning.NONE or not self.active or self.complete:
            return math.inf
        return max(self.plans.next_plan_t_s, self._estimator_ready_t_s())

    def _apply_fixed(self, stage: StageSpec) -> None:
        """The policy's settings at the start of ``stage`` (:func:`stage_start_settings`)."""
        qos, tee = stage_start_settings(self.rule, self.plan_mission, stage,
                                        planned=self._plan is not None)
        self._qos.update(qos)
        self.steering.tee_target.update(tee)

    def greedy_step(self, t_s: float) -> list[Event]:
        """The greedy baseline's planning step (:func:`emplan_mav.core.policies.greedy_step`)."""
        self.plans.due_at(t_s + self.mission.planner.period_s)
        inputs = self.plan_inputs(t_s)
        step = greedy_step(self.plan_mission, self.stage, inputs,
                           request=build_request(self.plan_mission, self.table, inputs),
                           tee_target=self.steering.tee_target,
                           compute_power_w=self.compute_power_w(), cache=self.plan_cache)
        self.steering.tee_target.update(step.tee_target)
        self._qos.update(step.qos)
        p = step.plan
        return [PlanInfeasible(t_s, p.shortfall_j)] if p.status is PlanStatus.INFEASIBLE_MIN_PLAN \
            else []

    def _remaining_stage_times_s(self, t_s: float, cut_within_s: float | None = None
                                 ) -> list[tuple[StageSpec, float]]:
        """(stage, remaining duration) for the current and every later stage (the current
        one cut within ``cut_within_s``: :func:`horizon.remaining_stage_times_s`)."""
        return remaining_stage_times_s(
            self.mission, self.tees, stage_index=self.stage_index,
            elapsed_s=t_s - self.stage_start_t_s, pos_ne_m=self.view.position_ne_m(),
            tee_now=self.steering.tee_now, wind_ne_mps=self.view.wind_ne_mps,
            cut_within_s=cut_within_s, airspeed_mps=self._airspeed_cmd_mps(t_s, manoeuvre=False))

    def plan_inputs(self, t_s: float) -> PlanInputs:
        """What a plan at ``t_s`` is built from (:mod:`emplan_mav.core.planning`)."""
        (usable_j, usable_std_j), floor = self._usable_bounds(t_s)
        return PlanInputs(
            t_s=t_s, stages=tuple(self._remaining_stage_times_s(t_s)),
            flown_path=self.stage.path,
            alt_rel_m=self.view.alt_rel_m,
            qos_now=tuple(self._qos[nm] for nm in self.qos_names),
            tee_now=dict(self.steering.tee_now), usable_j=usable_j, usable_std_j=usable_std_j,
            usable_floor=floor, estimate=self.estimator.estimate(t_s),
            previous_plan=self._plan, stages_if_cut=tuple(self._remaining_stage_times_s(
                t_s, cut_within_s=guard_window_s(self.mission))),
            airspeed_curve=self.airspeed_ident.planning_curve(t_s),
            airspeed_now_mps=self._airspeed_cmd_mps(t_s, manoeuvre=False),
            bank_limit_deg=self.flyable.bank_limit_deg, wind_ne_mps=tuple(self.view.wind_ne_mps))

    def plan_request(self, t_s: float) -> PlanRequest:
        """The planning problem at ``t_s``, to solve (:meth:`solve`, in a worker thread) and
        hand back with its plan to :meth:`apply_plan`. Nothing of it is kept here."""
        request = build_request(self.plan_mission, self.table, self.plan_inputs(t_s))
        return dataclasses.replace(request, epoch_s=self._epoch_s)

    def make_problem(self, t_s: float) -> PlanningProblem:
        """``plan_request(t_s).problem``."""
        return self.plan_request(t_s).problem

    def _usable_bounds(self, t_s: float) -> UsableBounds:
        """The usable energy at ``t_s`` and at the capacity floor (:mod:`.usable`)."""
        bounds, self._gap = usable_bounds(self._battery_state, self.battery.params, self._gap,
                                          self.estimator, compute_power_w=self.compute_power_w(),
                                          t_s=t_s)
        return bounds

    def solve(self, problem: PlanningProblem) -> Plan:
        """Pure but for the engine's own :attr:`plan_cache`; safe to run in a worker thread
        (one solve at a time per engine)."""
        return plan(problem, self.plan_cache)

    def plan_failed(self, t_s: float) -> list[Event]:
        """No plan this period (a late or failed solve, or no problem): the previous plan
        shifted, or after ``MAX_PLAN_FAILURES`` in a row the minimum-energy QoS."""
        event, minimum = self.plans.failed(t_s, period_s=self.mission.planner.period_s)
        if minimum:
            self._qos.update(qos_corner(self.mission, self.stage, "min"))
        return [event]

    def apply_plan(self, t_s: float, request: PlanRequest, plan_: Plan | None
                   ) -> list[Event]:
        """Adopt ``plan_``, solved for ``request``; ``None`` means the solve was late or
        failed (:meth:`plan_failed`). The reserve guard acts on the request either way,
        unless the plan ends the stage inside the recourse window (it is the recourse)."""
        cut_s = None if plan_ is None else planned_cut_s(request, plan_)
        events = [] if ends_in_window(request, cut_s) else self._reserve_guard(t_s, request)
        if plan_ is None:
            return events + self.plan_failed(t_s)
        events += self.plans.adopt(t_s, request, plan_, cut_s=cut_s, epoch_s=self._epoch_s,
                                   period_s=self.mission.planner.period_s)
        self._follow_plan(t_s)
        return events

    def _reserve_guard(self, t_s: float, request: PlanRequest) -> list[Event]:
        """End the stage if flying its recourse window at least energy, then the landing, no
        longer keeps the reserve on ``GUARD_CONFIRMATIONS`` instants in a row: solver-free
        (:func:`recourse_shortfall_j` on the request), inside the window the last passing
        check covered (docs/algorithm.md §3)."""
        if (not self.rule.follows_plan or self.complete
                or self.stage_index >= len(self.mission.stages) - 1
                or request.stage_of[0] is not self.stage):
            return []
        short_j = self.plans.guard_shortfall_j(request)
        return [] if short_j is None else self._cut(t_s, short_j)

    def _cut(self, t_s: float, short_j: float, *, planned: bool = False) -> list[Event]:
        """End the current stage at the next step (by the plan, or by the reserve guard)."""
        self._cut_requested = True
        self.stages_cut += 1
        return [StageCut(t_s, self.stage.name, short_j, planned)]

    def _follow_plan(self, t_s: float) -> None:
        """Set the QoS and tunable targets from the plan's step that covers ``t_s``."""
        a = self.plans.adopted
        if a is None or not self.rule.follows_plan:
            return
        qos, tee = a.targets_at(t_s, self.mission, self.stage)
        self._qos.update(qos)
        self.steering.tee_target.update(tee)

    # -- decisions out ----------------------------------------------------------------------
    def guidance(self, t_s: float) -> GuidanceCommand | None:
        """The guidance command now (:mod:`.steering`), the flown path's tunables first
        slewed towards the plan's targets; None before a position or a start."""
        if self.view.pos_ne_m is None or not self.active:
            return None
        self._follow_plan(t_s)
        # at the manoeuvre's speed, else the plan's (else the cruise)
        cmd = self.steering.command(t_s, self.mission, self.stage, self.tees[self.stage.path],
                                    view=self.view, airspeed_mps=self._airspeed_cmd_mps(t_s))
        self._update_period(t_s)
        return cmd

    def guided_point(self) -> GuidedPoint:
        """The loiter point of the stage flown (:meth:`Steering.guided_point`)."""
        path = self._path()
        return self.steering.guided_point(self.frame, self.stage, path, self.tees[path.name])

    def predict_energy_j(self, t_s: float, horizons_s: np.ndarray
                         ) -> tuple[np.ndarray, np.ndarray]:
        """(mean, std) of the battery energy over [t_s, t_s + h] at the QoS in use, for each
        h of ``horizons_s`` (1-D, increasing): the flight's prediction plus g(QoS)·h."""
        h = np.asarray(horizons_s, dtype=np.float64)
        mean, std = self.estimator.estimate(max(t_s, self._last_t_s)).predict_cumulative(h)
        return mean + self.compute_power_w() * h, std

    def qos_now(self) -> dict[str, float]:
        """The QoS each node should run now, by dotted name (``node.qos``)."""
        return dict(self._qos)

    def status(self, t_s: float) -> EngineStatus:
        est = self.estimator.estimate(max(t_s, self._last_t_s))
        p = self._plan
        predicted = energy_to_end_j(
            self.mission, est, self._remaining_stage_times_s(t_s) if self.active else [],
            alt_rel_m=self.view.alt_rel_m, flown_path=self.stage.path,
            tee_now=self.steering.tee_now, compute_power_w=self.compute_power_w())
        (usable, std), floor = self._usable_bounds(t_s)
        b = self._battery_state
        return EngineStatus(
            t_s=t_s, mission=self.mission.name, active=self.active, complete=self.complete,
            stage=self.stage.name, stage_index=self.stage_index,
            usable_energy_j=usable, usable_std_j=std, predicted_to_end_j=predicted,
            margin_j=usable - self.mission.battery.reserve_j - predicted,
            flight_power_w=est.flight_power_w, period_s=est.period_s,
            plan_status="none" if p is None else p.status.value,
            qos=dict(self._qos), tee=dict(self.steering.tee_now), stages_cut=self.stages_cut,
            **battery_status(b, self.battery.params, self.frozen_gate,  # type: ignore[arg-type]
                             self.battery_records_empty),
            flight_slow_std_w=est.model.slow_std_w,
            usable_floor_j=None if floor is None else floor[0],
            usable_floor_std_j=None if floor is None else floor[1],
            airspeed_curve=self.airspeed_ident.summary(max(t_s, self._last_t_s)))

    # -- checkpoint -------------------------------------------------------------------------
    def checkpoint(self) -> dict[str, Any]:
        """JSON-serialisable state (estimators, stage, plan, QoS and tunables)."""
        return EngineCheckpoint(
            self.estimator, self.battery, self.active, self.complete, self.stage_index,
            self.stage_start_t_s, self.stages_cut, self._qos, self.steering.tee_now,
            self.steering.tee_target, self.plans.adopted).to_dict(self.mission.name)

    def restore(self, data: dict[str, Any]) -> None:
        """Resume from :meth:`checkpoint` output (raises ``ValueError`` if it does not fit,
        having changed nothing)."""
        cp = read_engine_checkpoint(data, self.mission, self.estimator.params,
                                    self.battery.params, set(self._qos))
        self.estimator, self.battery = cp.estimator, cp.battery
        self._battery_state = cp.battery.state()
        self._gap = None
        self.active, self.complete = cp.active, cp.complete
        self.stage_index, self.stage_start_t_s = cp.stage_index, cp.stage_start_t_s
        self.stages_cut, self._qos = cp.stages_cut, cp.qos
        st = self.steering
        for src, dst in ((cp.tee_now, st.tee_now), (cp.tee_target, st.tee_target)):
            dst.update({k: v for k, v in src.items() if k in dst})
        if cp.plan is not None:
            self.plans.adopted = cp.plan
        self.plans.due_at(-math.inf)

    def fly_confirmed_tunables(self, flown: dict[str, float]) -> dict[str, float]:
        """An autopilot that flies the tunables itself confirmed these values
        (:meth:`Steering.fly_confirmed`); the plan's targets, for its next writes."""
        return self.steering.fly_confirmed(flown)

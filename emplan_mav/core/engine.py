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
from dataclasses import dataclass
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
from emplan_mav.core.energy.battery import (
    BatteryEstimator,
    BatteryState,
    FrozenReadingGate,
)
from emplan_mav.core.energy.compute_power import ComputePowerTable
from emplan_mav.core.energy.estimator import EnergyEstimator
from emplan_mav.core.energy.pack_logbook import PackPrior
from emplan_mav.core.engine_checkpoint import read_engine_checkpoint
from emplan_mav.core.events import (
    BatteryMonitorStuck,
    EngineStatus,
    Event,
    GuidanceCommand,
    GuidedPoint,
    MissionComplete,
    MissionStarted,
    MissionSwapped,
    PlanFallback,
    PlanInfeasible,
    StageChanged,
    StageCut,
)
from emplan_mav.core.guidance.frames import LocalFrame
from emplan_mav.core.guidance.paths import Tee
from emplan_mav.core.horizon import remaining_stage_times_s, stage_done, tee_params
from emplan_mav.core.mission.derived import power_table, qos_corner, qos_vector
from emplan_mav.core.mission.flyable import Flyable, flyable_tunables, limited
from emplan_mav.core.mission.model import (
    Mission,
    PathSpec,
    StageSpec,
)
from emplan_mav.core.pack_report import PackReports
from emplan_mav.core.planner.fly_fraction import recourse_shortfall_j
from emplan_mav.core.planner.mpc import PlanCache, plan
from emplan_mav.core.planner.problem import (
    Plan,
    PlanningProblem,
    PlanStatus,
)
from emplan_mav.core.planning import (
    AdoptedPlan,
    PlanInputs,
    PlanRequest,
    ReserveGuard,
    altitude_m,
    build_request,
    climb_energy_j,
    ends_in_window,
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
from emplan_mav.core.steering import (
    PatternPeriod,
    guidance_command,
    guided_point,
    slewed_tunables,
)
from emplan_mav.core.usable import GapDraw, UsableBounds, battery_status, usable_bounds


@dataclass(slots=True)
class _Nav:
    t_s: float
    pos_ne_m: np.ndarray
    vel_ne_mps: np.ndarray
    alt_rel_m: float



#: more than this many consecutive late/failed solves: fall back to the minimum-energy plan
MAX_PLAN_FAILURES = 3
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
        #: the plan in force (None: none)
        self._adopted: AdoptedPlan | None = None
        #: the solver's structures and convex covers, this engine's own: its solves run one
        #: at a time (a worker thread's, or the loop's greedy step), never two engines' at once
        self.plan_cache = PlanCache()
        #: the autopilot's bank limit where the parameter handshake found it stricter
        #: (None: the mission's own)
        self._autopilot_bank_deg: float | None = None
        self._set_mission(mission)
        self.estimator = EnergyEstimator(estimator_params(mission))
        self.battery = BatteryEstimator(battery_params(mission.battery, pack_prior))
        self._battery_state: BatteryState | None = None
        self._gap: GapDraw | None = None  # energy taken off since the last battery sample
        self.battery_records_empty = 0
        self.frozen_gate = FrozenReadingGate()
        self.stages_cut = 0
        self._cut_requested = False
        self._guard = ReserveGuard()
        self._activated_t_s = 0.0
        self.active = False
        self.complete = False
        self.stage_index = 0
        self.stage_start_t_s = 0.0
        self._nav: _Nav | None = None
        self._pitch_rad = 0.0
        self._yaw_rad: float | None = None
        self._airspeed_mps: float | None = None
        self._climb_mps = 0.0
        self._wind_ne_mps = np.zeros(2)
        self._period = PatternPeriod()
        self._last_t_s = 0.0
        self._plan_failures = 0
        #: the vehicle clock's total shift by restarts (see :meth:`_rebase`)
        self._epoch_s = 0.0
        self._next_plan_t_s = -math.inf
        self._pending: Mission | None = None
        self._pending_now = False
        self._guidance_t_s: float | None = None
        self._pack_reports = PackReports()

    # -- mission and its derived pieces ---------------------------------------------------
    def _set_mission(self, mission: Mission) -> None:
        self.mission = mission
        self._limit_tunables()
        self.frame = LocalFrame(mission.origin.lat_deg, mission.origin.lon_deg,
                                mission.origin.alt_amsl_m)
        self.tees: dict[str, Tee] = {name: build_tee(p) for name, p in mission.paths.items()}
        self.table: ComputePowerTable = power_table(mission)
        #: g(QoS) of the last QoS looked up, by (table, QoS vector): asked at every
        #: battery sample, it changes only with the plan
        self._compute_power: tuple[ComputePowerTable, bytes, float] | None = None
        self.qos_names: tuple[str, ...] = mission.payload.qos_names()
        self._qos: dict[str, float] = default_qos(mission)
        # current (slewed) and target values of every tunable, by dotted name
        self._tee_now: dict[str, float] = nominal_tunables(mission)
        self._tee_target = dict(self._tee_now)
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
        return None if self._adopted is None else self._adopted.plan

    @property
    def stage(self) -> StageSpec:
        return self.mission.stages[min(self.stage_index, len(self.mission.stages) - 1)]

    def _path(self) -> PathSpec:
        return self.mission.paths[self.stage.path]

    def _tee_params(self, path: PathSpec) -> np.ndarray:
        return tee_params(self.tees[path.name], path.name, self._tee_now)

    def _altitude_m(self, path: PathSpec) -> float:
        return altitude_m(path, self._tee_now)

    def compute_power_w(self) -> float:
        """g(QoS) of the QoS in use now, from the mission's table."""
        q = qos_vector(self.mission, self._qos)
        last = self._compute_power
        if last is None or last[0] is not self.table or last[1] != q.tobytes():
            last = self._compute_power = (self.table, q.tobytes(), self.table.power_w(q))
        return last[2]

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
            if ident.pending and self.estimator_ready(rec.t_s):
                ident.start_if_ready(rec.t_s, True, self.estimator.model)
            ident.on_sample(rec.t_s, self._airspeed_mps,
                            None if p is None else p - self.compute_power_w(),
                            self._climb_mps, self.estimator.model,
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
        ned = self.frame.to_ned(rec.lat_deg, rec.lon_deg, rec.alt_amsl_m)
        self._nav = _Nav(rec.t_s, np.array([ned[0], ned[1]]),
                         np.array([rec.vn_mps, rec.ve_mps]), rec.relative_alt_m)
        return self._advance_stage(rec.t_s)

    def on_attitude(self, rec: AttitudeRecord) -> None:
        self._tick(rec.t_s)
        self._pitch_rad = rec.pitch_rad
        self._yaw_rad = rec.yaw_rad

    def on_air(self, rec: AirDataRecord) -> None:
        self._tick(rec.t_s)
        if math.isfinite(rec.airspeed_mps) and rec.airspeed_mps > 0:
            self._airspeed_mps = rec.airspeed_mps
        if math.isfinite(rec.climb_mps):
            self._climb_mps = rec.climb_mps

    def on_wind(self, rec: WindRecord) -> None:
        self._tick(rec.t_s)
        self._wind_ne_mps = np.array([rec.wind_n_mps, rec.wind_e_mps])
        self._update_period(rec.t_s)

    def _tick(self, t_s: float) -> None:
        if t_s < self._last_t_s - CLOCK_RESTART_S:
            self._rebase(t_s - self._last_t_s)
        self._last_t_s = max(self._last_t_s, t_s)

    def _rebase(self, delta_s: float) -> None:
        """The vehicle clock restarted (autopilot reboot): shift every time the engine keeps
        by ``delta_s`` (the estimator re-bases itself: it treats the restart as a gap)."""
        self.stage_start_t_s += delta_s
        self._next_plan_t_s += delta_s
        self._activated_t_s += delta_s
        if self._adopted is not None:
            self._adopted = self._adopted.shifted(delta_s)
        self._epoch_s += delta_s
        if self._guidance_t_s is not None:
            self._guidance_t_s += delta_s
        self._last_t_s += delta_s

    # -- mission control ------------------------------------------------------------------
    def activate(self, t_s: float) -> list[Event]:
        """Start (or resume) flying the mission; stage time counts from the first start."""
        if self.active or self.complete:
            return []
        self.active = True
        self.stage_start_t_s = t_s
        self._activated_t_s = t_s
        self._next_plan_t_s = t_s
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
        self._adopted = None
        self._next_plan_t_s = t_s
        self._update_period(t_s)
        return [MissionSwapped(t_s, previous, self.mission.name)]

    def _advance_stage(self, t_s: float) -> list[Event]:
        events: list[Event] = []
        if self._pending is not None and (self._pending_now or not self.active or self.complete):
            events += self._swap(t_s)
        if not self.active or self.complete:
            return events
        a = self._adopted
        if (not self._cut_requested and self.rule.follows_plan and a is not None
                and a.cut_due(t_s, self.stage.name)
                and self.stage_index < len(self.mission.stages) - 1):
            events += self._cut(t_s, 0.0, planned=True)
        if self._cut_requested or stage_done(
                self.stage, self._path(), elapsed_s=t_s - self.stage_start_t_s,
                lap_period_s=self.estimator.params.period_s,
                pos_ne_m=None if self._nav is None else self._nav.pos_ne_m):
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
                self._next_plan_t_s = t_s  # re-plan at once for the new stage
                self.airspeed_ident.on_stage(t_s, self.stage, self.estimator.model)
                self._update_period(t_s)
        return events

    def _update_period(self, t_s: float) -> None:
        """Period of the flown pattern: one lap at the commanded airspeed (the cruise, or
        the identification manoeuvre's) in the current wind."""
        path = self._path()
        period = self._period(path, self.tees[path.name], self._tee_params(path),
                              self._airspeed_cmd_mps(t_s)
                              or self.mission.vehicle.airspeed_mps, self._wind_ne_mps)
        now = self.estimator.params.period_s
        if period is not None and abs(period - now) > PERIOD_CHANGE * now:
            self.estimator.set_period(max(t_s, self._last_t_s), period)

    def _airspeed_cmd_mps(self, t_s: float, manoeuvre: bool = True) -> float | None:
        """The airspeed commanded at ``t_s`` (:meth:`AirspeedIdent.commanded_mps`)."""
        return self.airspeed_ident.commanded_mps(t_s, self.stage, self._tee_target, manoeuvre)

    # -- planning ---------------------------------------------------------------------------
    def planning_due(self, t_s: float) -> bool:
        return t_s >= self.planning_wake_t_s()

    def estimator_ready(self, t_s: float) -> bool:
        """Whether the energy estimate can be planned on at ``t_s``."""
        return t_s >= self._estimator_ready_t_s()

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
        return max(self._next_plan_t_s, self._estimator_ready_t_s())

    def _apply_fixed(self, stage: StageSpec) -> None:
        """The policy's settings at the start of ``stage`` (:func:`stage_start_settings`)."""
        qos, tee = stage_start_settings(self.rule, self.plan_mission, stage,
                                        planned=self._plan is not None)
        self._qos.update(qos)
        self._tee_target.update(tee)

    def greedy_step(self, t_s: float) -> list[Event]:
        """The greedy baseline's planning step (:func:`emplan_mav.core.policies.greedy_step`)."""
        self._next_plan_t_s = t_s + self.mission.planner.period_s
        inputs = self.plan_inputs(t_s)
        step = greedy_step(self.plan_mission, self.stage, inputs,
                           request=build_request(self.plan_mission, self.table, inputs),
                           tee_target=self._tee_target, compute_power_w=self.compute_power_w(),
                           cache=self.plan_cache)
        self._tee_target.update(step.tee_target)
        self._qos.update(step.qos)
        p = step.plan
        return [PlanInfeasible(t_s, p.shortfall_j)] if p.status is PlanStatus.INFEASIBLE_MIN_PLAN \
            else []

    def _remaining_stage_times_s(self, t_s: float, cut_within_s: float | None = None
                                 ) -> list[tuple[StageSpec, float]]:
        """(stage, remaining duration) for the current and every later stage (the current
        one cut within ``cut_within_s``: :func:`horizon.remaining_stage_times_s`)."""
        n = self._nav
        pos = (0.0, 0.0) if n is None else (float(n.pos_ne_m[0]), float(n.pos_ne_m[1]))
        return remaining_stage_times_s(
            self.mission, self.tees, stage_index=self.stage_index,
            elapsed_s=t_s - self.stage_start_t_s, pos_ne_m=pos, tee_now=self._tee_now,
            wind_ne_mps=self._wind_ne_mps, cut_within_s=cut_within_s,
            airspeed_mps=self._airspeed_cmd_mps(t_s, manoeuvre=False))

    def plan_inputs(self, t_s: float) -> PlanInputs:
        """What a plan at ``t_s`` is built from (:mod:`emplan_mav.core.planning`)."""
        (usable_j, usable_std_j), floor = self._usable_bounds(t_s)
        return PlanInputs(
            t_s=t_s, stages=tuple(self._remaining_stage_times_s(t_s)),
            flown_path=self.stage.path,
            alt_rel_m=None if self._nav is None else self._nav.alt_rel_m,
            qos_now=tuple(self._qos[nm] for nm in self.qos_names),
            tee_now=dict(self._tee_now), usable_j=usable_j, usable_std_j=usable_std_j,
            usable_floor=floor, estimate=self.estimator.estimate(t_s),
            previous_plan=self._plan, stages_if_cut=tuple(self._remaining_stage_times_s(
                t_s, cut_within_s=guard_window_s(self.mission))),
            airspeed_curve=self.airspeed_ident.planning_curve(t_s),
            airspeed_now_mps=self._airspeed_cmd_mps(t_s, manoeuvre=False),
            bank_limit_deg=self.flyable.bank_limit_deg, wind_ne_mps=tuple(self._wind_ne_mps))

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
        self._next_plan_t_s = t_s + self.mission.planner.period_s
        self._plan_failures += 1
        if self._plan is not None and self._plan_failures < MAX_PLAN_FAILURES:
            reason = "late or failed solve: previous plan shifted"
        else:
            self._adopted = None
            reason = "repeated planner failure: minimum-energy QoS"
            self._qos.update(qos_corner(self.mission, self.stage, "min"))
        return [PlanFallback(t_s, self._plan_failures, reason)]

    def apply_plan(self, t_s: float, request: PlanRequest, plan_: Plan | None
                   ) -> list[Event]:
        """Adopt ``plan_``, solved for ``request``; ``None`` means the solve was late or
        failed (:meth:`plan_failed`). The reserve guard acts on the request either way,
        unless the plan ends the stage inside the recourse window (it is the recourse)."""
        cut_s = None if plan_ is None else planned_cut_s(request, plan_)
        events = [] if ends_in_window(request, cut_s) else self._reserve_guard(t_s, request)
        if plan_ is None:
            return events + self.plan_failed(t_s)
        self._next_plan_t_s = t_s + self.mission.planner.period_s
        self._plan_failures = 0
        # the request's times, shifted by any clock restart since it was built
        self._adopted = AdoptedPlan(plan_, request.t_s + (self._epoch_s - request.epoch_s),
                                    request.edges_s, request.tee_names, cut_s,
                                    None if cut_s is None else request.stage_of[0].name)
        if plan_.status is PlanStatus.INFEASIBLE_MIN_PLAN:
            events.append(PlanInfeasible(t_s, plan_.shortfall_j))
        elif plan_.status in (PlanStatus.PREVIOUS_SHIFTED, PlanStatus.FAILED_MIN_PLAN):
            events.append(PlanFallback(t_s, 0, plan_.message or plan_.status.value))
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
        short_j = recourse_shortfall_j(request.problem)
        return self._cut(t_s, short_j) if self._guard.confirmed(short_j) else []

    def _cut(self, t_s: float, short_j: float, *, planned: bool = False) -> list[Event]:
        """End the current stage at the next step (by the plan, or by the reserve guard)."""
        self._cut_requested = True
        self.stages_cut += 1
        return [StageCut(t_s, self.stage.name, short_j, planned)]

    def _follow_plan(self, t_s: float) -> None:
        """Set the QoS and tunable targets from the plan's step that covers ``t_s``."""
        if self._adopted is None or not self.rule.follows_plan:
            return
        qos, tee = self._adopted.targets_at(t_s, self.mission, self.stage)
        self._qos.update(qos)
        self._tee_target.update(tee)

    # -- decisions out ----------------------------------------------------------------------
    def guidance(self, t_s: float) -> GuidanceCommand | None:
        """The guidance command now (:mod:`.steering`), the flown path's tunables first
        slewed towards the plan's targets; None before a position or a start."""
        if self._nav is None or not self.active:
            return None
        self._follow_plan(t_s)
        path = self._path()
        last = t_s if self._guidance_t_s is None else self._guidance_t_s
        self._tee_now.update(slewed_tunables(path, self._tee_now, self._tee_target, t_s, last))
        self._guidance_t_s = t_s
        cmd = guidance_command(
            self.mission, self.stage, self.tees[path.name], self._tee_params(path), t_s=t_s,
            pos_ne_m=self._nav.pos_ne_m, vel_ne_mps=self._nav.vel_ne_mps,
            pitch_rad=self._pitch_rad, yaw_rad=self._yaw_rad, airspeed_mps=self._airspeed_mps,
            wind_ne_mps=self._wind_ne_mps, altitude_m=self._altitude_m(path))
        v = self._airspeed_cmd_mps(t_s)
        tun = self.mission.airspeed_tunable(self.stage)
        if v is not None or tun is not None:
            # the manoeuvre's speed, else the plan's (else the cruise), changed at the airspeed
            # tunable's rate limit (GUIDED_CHANGE_SPEED's param3; no tunable: a step)
            cmd = dataclasses.replace(
                cmd, airspeed_mps=cmd.airspeed_mps if v is None else v,
                airspeed_accel_mps2=0.0 if tun is None else tun.max_rate_mps_per_s)
        self._update_period(t_s)
        return cmd

    def guided_point(self) -> GuidedPoint:
        """The loiter point of the stage flown (:func:`~emplan_mav.core.steering.guided_point`)."""
        path = self._path()
        return guided_point(self.frame, self.stage, path, self._tee_params(path),
                            self._altitude_m(path))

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
        stages = self._remaining_stage_times_s(t_s) if self.active else []
        remaining = sum(d for _, d in stages)
        flight_j, _ = est.predict_energy_j(max(remaining, 0.0)) if remaining > 0 else (0.0, 0.0)
        # the climbs and descents still to come, as the planner counts them
        climbs = climb_energy_j(self.mission, [st for st, d in stages if d > 0],
                                alt_rel_m=None if self._nav is None else self._nav.alt_rel_m,
                                flown_path=self.stage.path, tee_now=self._tee_now)
        predicted = max(flight_j + float(climbs.sum()), 0.0) + self.compute_power_w() * remaining
        (usable, std), floor = self._usable_bounds(t_s)
        b = self._battery_state
        return EngineStatus(
            t_s=t_s, mission=self.mission.name, active=self.active, complete=self.complete,
            stage=self.stage.name, stage_index=self.stage_index,
            usable_energy_j=usable, usable_std_j=std, predicted_to_end_j=predicted,
            margin_j=usable - self.mission.battery.reserve_j - predicted,
            flight_power_w=est.flight_power_w, period_s=est.period_s,
            plan_status="none" if p is None else p.status.value,
            qos=dict(self._qos), tee=dict(self._tee_now), stages_cut=self.stages_cut,
            **battery_status(b, self.battery.params, self.frozen_gate,  # type: ignore[arg-type]
                             self.battery_records_empty),
            flight_slow_std_w=est.model.slow_std_w,
            usable_floor_j=None if floor is None else floor[0],
            usable_floor_std_j=None if floor is None else floor[1],
            airspeed_curve=self.airspeed_curve(t_s))

    def airspeed_curve(self, t_s: float) -> dict[str, Any] | None:
        """The learnt power–airspeed curve now (``CurveEstimate.summary``), None without an
        identification manoeuvre in the mission."""
        est = self.airspeed_ident.estimate(max(t_s, self._last_t_s))
        return None if est is None else est.summary()

    # -- checkpoint -------------------------------------------------------------------------
    def checkpoint(self) -> dict[str, Any]:
        """JSON-serialisable state (estimators, stage, plan, QoS and tunables)."""
        return {
            "mission": self.mission.name, "estimator": self.estimator.to_checkpoint(),
            "battery": self.battery.to_checkpoint(), "active": self.active,
            "complete": self.complete, "stage_index": self.stage_index,
            "stage_start_t_s": self.stage_start_t_s, "stages_cut": self.stages_cut,
            "qos": dict(self._qos), "tee_now": dict(self._tee_now),
            "tee_target": dict(self._tee_target),
            "plan": None if self._adopted is None else self._adopted.to_checkpoint()}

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
        for src, dst in ((cp.tee_now, self._tee_now), (cp.tee_target, self._tee_target)):
            dst.update({k: v for k, v in src.items() if k in dst})
        if cp.plan is not None:
            self._adopted = cp.plan
        self._next_plan_t_s = -math.inf

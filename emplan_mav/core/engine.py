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

from emplan_mav.core.assembly import battery_params, build_tee, estimator_params
from emplan_mav.core.energy.battery import (
    BatteryEstimator,
    BatteryState,
    FrozenReadingGate,
)
from emplan_mav.core.energy.compute_power import ComputePowerTable
from emplan_mav.core.energy.estimator import EnergyEstimator
from emplan_mav.core.energy.pack_logbook import PackPrior
from emplan_mav.core.events import (
    BatteryMonitorStuck,
    EngineStatus,
    Event,
    GuidanceCommand,
    GuidedPoint,
    MissionComplete,
    MissionStarted,
    MissionSwapped,
    PackReported,
    PlanFallback,
    PlanInfeasible,
    StageChanged,
    StageCut,
)
from emplan_mav.core.guidance.frames import LocalFrame
from emplan_mav.core.guidance.paths import Tee
from emplan_mav.core.horizon import remaining_stage_times_s, tee_params
from emplan_mav.core.mission.derived import power_table, qos_vector
from emplan_mav.core.mission.model import (
    LINE_PASS_WIDTH_M,
    EndKind,
    Mission,
    PathKind,
    PathSpec,
    PlannerMode,
    StageSpec,
)
from emplan_mav.core.planner.mpc import PlanCache, plan
from emplan_mav.core.planner.problem import (
    Plan,
    PlanningProblem,
    PlanStatus,
    z_for_confidence,
)
from emplan_mav.core.planning import (
    AdoptedPlan,
    PlanInputs,
    PlanRequest,
    altitude_m,
    build_request,
    stage_shortfall_j,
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
from emplan_mav.core.steering import guidance_command, guided_point, slewed_tunables


@dataclass(slots=True)
class _Nav:
    t_s: float
    pos_ne_m: np.ndarray
    vel_ne_mps: np.ndarray
    alt_rel_m: float



#: a smart battery's full-charge capacity further than this many of the label's σ
#: (``capacity_std_fraction``) from the label is not believed: another pack's gauge, or a
#: figure the gauge has not learnt
SMART_CAPACITY_SIGMAS = 4.0
#: more than this many consecutive late/failed solves: fall back to the minimum-energy plan
MAX_PLAN_FAILURES = 3
#: consecutive plans that must find the shortfall before the reserve guard ends a stage
GUARD_CONFIRMATIONS = 3
#: the vehicle clock going back by more than this is a restart (reboot), not jitter
CLOCK_RESTART_S = 10.0
#: relative change of the flown pattern's period that rebuilds the Fourier model
PERIOD_CHANGE = 0.03


@dataclass(slots=True)
class _GapDraw:
    """Energy taken off the last battery sample's usable energy, up to ``t_s``."""

    battery_t_s: float
    t_s: float
    drawn_j: float = 0.0
    std_j: float = 0.0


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
        self._set_mission(mission)
        self.estimator = EnergyEstimator(estimator_params(mission))
        self.battery = BatteryEstimator(battery_params(mission.battery, pack_prior))
        self._battery_state: BatteryState | None = None
        self._gap: _GapDraw | None = None  # energy taken off since the last battery sample
        self.battery_records_empty = 0
        self.frozen_gate = FrozenReadingGate()
        self.stages_cut = 0
        self._cut_requested = False
        self._guard_strikes = 0
        self._activated_t_s = 0.0
        self.active = False
        self.complete = False
        self.stage_index = 0
        self.stage_start_t_s = 0.0
        self._nav: _Nav | None = None
        self._pitch_rad = 0.0
        self._yaw_rad: float | None = None
        self._airspeed_mps: float | None = None
        self._wind_ne_mps = np.zeros(2)
        self._last_t_s = 0.0
        self._plan_failures = 0
        #: the vehicle clock's total shift by restarts (see :meth:`_rebase`)
        self._epoch_s = 0.0
        self._next_plan_t_s = -math.inf
        self._pending: Mission | None = None
        self._pending_now = False
        self._guidance_t_s: float | None = None
        self._laps_done = 0.0
        self._pack_outcome: tuple[float | None, bool, str] | None = None

    # -- mission and its derived pieces ---------------------------------------------------
    def _set_mission(self, mission: Mission) -> None:
        self.mission = mission
        self.frame = LocalFrame(mission.origin.lat_deg, mission.origin.lon_deg,
                                mission.origin.alt_amsl_m)
        self.tees: dict[str, Tee] = {name: build_tee(p) for name, p in mission.paths.items()}
        self.table: ComputePowerTable = power_table(mission)
        #: g(QoS) of the last QoS looked up, by (table, QoS vector): asked at every
        #: battery sample, it changes only with the plan
        self._compute_power: tuple[ComputePowerTable, bytes, float] | None = None
        self.qos_names: tuple[str, ...] = mission.payload.qos_names()
        self._qos: dict[str, float] = {
            f"{n.name}.{q.name}": q.default for n in mission.payload.nodes for q in n.qos}
        # current (slewed) and target values of every tunable, by dotted name
        self._tee_now: dict[str, float] = {}
        for p in mission.paths.values():
            for t in p.tunables:
                self._tee_now[f"{p.name}.{t.name}"] = t.nominal
        self._tee_target = dict(self._tee_now)
        self._apply_fixed(mission.stages[0])
        self._z_alpha = z_for_confidence(mission.planner.confidence)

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
        if (rec.voltage_v is None and rec.current_a is None and rec.energy_consumed_j is None
                and rec.current_consumed_mah is None):
            # every field unknown (a sensor dropout reported as sentinels): nothing to learn,
            # and the last real sample's time must stay, so its age is accounted for
            self.battery_records_empty += 1
            return
        self._battery_state = self.battery.update(rec)

    def on_smart_battery(self, rec: SmartBatteryRecord) -> list[Event]:
        """A smart battery's report of itself: its full-charge capacity, if the mission
        trusts the gauge (``battery.smart_battery``) and the figure fits the mission's pack,
        is fused once into the battery filter as a measurement of the capacity factor."""
        self._tick(rec.t_s)
        last = self._pack_outcome
        full = rec.capacity_full_mah
        if last is not None and last[1] and full == last[0]:
            return []  # the gauge repeats the report already used: no news
        spec = self.mission.battery
        std = spec.smart_capacity_std_fraction
        factor = None if full is None else full / spec.capacity_mah
        reason = ""
        if std is None:
            reason = "the mission declares no smart battery"
        elif rec.battery_id != 0:
            reason = f"battery {rec.battery_id}, not the first"
        elif rec.cells_in_series is not None and rec.cells_in_series != spec.cell_count:
            reason = (f"{rec.cells_in_series} cells in series, the mission's pack has "
                      f"{spec.cell_count}")
        elif factor is None:
            reason = "no full-charge capacity"
        elif (abs(factor - 1.0) > SMART_CAPACITY_SIGMAS * spec.capacity_std_fraction
              or not 0.5 <= factor <= 1.5):
            reason = (f"{full:.0f} mAh is beyond {SMART_CAPACITY_SIGMAS:g} σ of the "
                      f"label's {spec.capacity_mah:.0f} mAh")
        elif not self.battery.measure_capacity(factor, std):
            reason = "a report of this pack was already used this flight"
        else:
            state = self.battery.state()
            if state is not None:
                self._battery_state = state
        outcome = (full, not reason, reason)
        if outcome == last:
            return []  # the same outcome again
        self._pack_outcome = outcome
        return [PackReported(rec.t_s, full, factor, not reason, reason)]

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
        by ``delta_s`` so stage timing and the planning schedule continue where they were.
        The estimator re-bases itself (it treats the restart as a gap)."""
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
        return [MissionStarted(t_s, self.mission.name)]

    def set_pack_prior(self, prior: PackPrior | None) -> bool:
        """Another prior for the pack (the power-on check widened it): the battery filter
        starts afresh from it. Only before the mission starts (False, nothing done, after)."""
        if self.active or self.complete:
            return False
        self.pack_prior = prior
        self.battery = BatteryEstimator(battery_params(self.mission.battery, prior))
        self._battery_state = None
        self._gap = None
        return True

    def request_swap(self, mission: Mission, *, now: bool = False) -> None:
        """Swap in ``mission`` at the next stage boundary (or at once with ``now``)."""
        self._pending = mission
        self._pending_now = now

    def swap_if_idle(self, t_s: float) -> list[Event]:
        """Swap in the requested mission at once when none is flying (not started, or
        complete); a mission in flight keeps it for the end of its stage."""
        if self._pending is None or (self.active and not self.complete):
            return []
        return self._swap(t_s)

    def _swap(self, t_s: float) -> list[Event]:
        assert self._pending is not None
        previous = self.mission.name
        same_pack = (battery_params(self._pending.battery, self.pack_prior)
                     == self.battery.params)
        self._set_mission(self._pending)
        self._pending = None
        self.estimator.params = dataclasses.replace(
            self.estimator.params, measurement_var_w2=estimator_params(
                self.mission).measurement_var_w2)
        if not same_pack:
            # another pack declared: its filter starts afresh. The same declaration is the
            # same pack in flight: what was counted and learnt of it is kept
            self.battery = BatteryEstimator(battery_params(self.mission.battery,
                                                           self.pack_prior))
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
        if self._stage_done(t_s) or self._cut_requested:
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
                events.append(MissionComplete(t_s, self.mission.name))
            else:
                events.append(StageChanged(t_s, previous, self.stage.name))
                self._apply_fixed(self.stage)
                self._next_plan_t_s = t_s  # re-plan at once for the new stage
                self._update_period(t_s)
        return events

    def _stage_done(self, t_s: float) -> bool:
        end = self.stage.end
        elapsed = t_s - self.stage_start_t_s
        if end.kind is EndKind.DURATION:
            return elapsed >= end.duration_s
        if end.kind is EndKind.LAPS:
            return elapsed >= end.laps * self.estimator.params.period_s
        if self._nav is None or end.point is None:
            return False
        dn = float(self._nav.pos_ne_m[0]) - end.point.north_m
        de = float(self._nav.pos_ne_m[1]) - end.point.east_m
        if math.hypot(dn, de) <= end.radius_m:
            return True
        path = self._path()
        if path.kind is PathKind.LINE:
            # passed the point along the line (a wide miss still ends the transit)
            c = math.radians(path.rotation_deg)
            along = dn * math.cos(c) + de * math.sin(c)
            across = -dn * math.sin(c) + de * math.cos(c)
            return along >= 0.0 and abs(across) <= LINE_PASS_WIDTH_M
        return False

    def _airspeed(self) -> float:
        return self.mission.vehicle.airspeed_mps

    def _update_period(self, t_s: float) -> None:
        """Period of the flown pattern: one lap at cruise airspeed in the current wind."""
        path = self._path()
        if path.kind is PathKind.LINE:
            return  # a transit has no period: keep the last one
        tee = self.tees[path.name]
        try:
            period = tee.lap_period_s(self._tee_params(path), self._airspeed(), self._wind_ne_mps)
        except ValueError:
            return
        if not math.isfinite(period) or period <= 0:
            return
        now = self.estimator.params.period_s
        if abs(period - now) > PERIOD_CHANGE * now:
            self.estimator.set_period(max(t_s, self._last_t_s), period)

    # -- planning ---------------------------------------------------------------------------
    def planning_due(self, t_s: float) -> bool:
        return (self.rule.planning is not Planning.NONE and self.active and not self.complete
                and t_s >= self._next_plan_t_s and self.estimator_ready(t_s))

    def estimator_ready(self, t_s: float) -> bool:
        """Whether the energy estimate can be planned on: given in the mission, or learned
        from the first ``learn_window_s`` of flight (until then the QoS stays at its
        defaults: a plan on the first few samples would be noise)."""
        em = self.mission.energy_model
        if not em.learn:
            return True
        return (self.estimator.estimate(max(t_s, self._last_t_s)).learned
                or t_s - self._activated_t_s >= em.learn_window_s)

    def _apply_fixed(self, stage: StageSpec) -> None:
        """The policy's settings at the start of ``stage`` (:func:`stage_start_settings`)."""
        qos, tee = stage_start_settings(self.rule, self.mission, stage,
                                        planned=self._plan is not None)
        self._qos.update(qos)
        self._tee_target.update(tee)

    def greedy_step(self, t_s: float) -> list[Event]:
        """The greedy baseline's planning step (:func:`emplan_mav.core.policies.greedy_step`)."""
        self._next_plan_t_s = t_s + self.mission.planner.period_s
        inputs = self.plan_inputs(t_s)
        step = greedy_step(self.mission, self.stage, inputs,
                           request=build_request(self.mission, self.table, inputs),
                           tee_target=self._tee_target, compute_power_w=self.compute_power_w(),
                           cache=self.plan_cache)
        self._tee_target.update(step.tee_target)
        self._qos.update(step.qos)
        p = step.plan
        return [PlanInfeasible(t_s, p.shortfall_j)] if p.status is PlanStatus.INFEASIBLE_MIN_PLAN \
            else []

    def _remaining_stage_times_s(self, t_s: float) -> list[tuple[StageSpec, float]]:
        """(stage, remaining duration) for the current and every later stage."""
        pos = (0.0, 0.0) if self._nav is None else (float(self._nav.pos_ne_m[0]),
                                                      float(self._nav.pos_ne_m[1]))
        return remaining_stage_times_s(
            self.mission, self.tees, stage_index=self.stage_index,
            elapsed_s=t_s - self.stage_start_t_s, pos_ne_m=pos, tee_now=self._tee_now,
            wind_ne_mps=self._wind_ne_mps)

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
            previous_plan=self._plan)

    def plan_request(self, t_s: float) -> PlanRequest:
        """The planning problem at ``t_s``, to solve (:meth:`solve`, in a worker thread) and
        hand back with its plan to :meth:`apply_plan`. Nothing of it is kept here."""
        request = build_request(self.mission, self.table, self.plan_inputs(t_s))
        return dataclasses.replace(request, epoch_s=self._epoch_s)

    def make_problem(self, t_s: float) -> PlanningProblem:
        """``plan_request(t_s).problem``."""
        return self.plan_request(t_s).problem

    def _usable_bounds(self, t_s: float
                       ) -> tuple[tuple[float, float], tuple[float, float] | None]:
        """(mean, std) of the usable energy at ``t_s``, and the same if the pack is at the
        mission's capacity floor (None without a floor, or while the learnt capacity is
        below it).

        The battery estimate is as of its last sample; the energy drawn since (a telemetry
        dropout, or simply the sample's age) is taken off at the estimated power, and its
        uncertainty added, so a silent sensor can only make the plan more conservative.
        The draw is accumulated slice by slice, each slice at the model as it is when the
        slice is taken off: a model that changes within the gap (its noise learned, a
        regime change) changes the rate from then on, never the energy already taken off,
        so the usable energy never rises while the monitor is silent.
        """
        b = self._battery_state
        if b is None:  # no sample yet: a full pack of the filter's capacity, at its prior
            bp = self.battery.params
            return (bp.capacity_prior_factor * bp.capacity_j,
                    bp.capacity_std_frac * bp.capacity_j), None
        gap = self._gap
        if gap is None or gap.battery_t_s != b.t_s:
            gap = self._gap = _GapDraw(battery_t_s=b.t_s, t_s=b.t_s)
        if t_s > gap.t_s:
            cum_j, std_j = self.estimator.estimate(b.t_s).predict_cumulative(
                np.array([gap.t_s - b.t_s, t_s - b.t_s]))
            gap.drawn_j += (max(float(cum_j[1] - cum_j[0]), 0.0)
                            + self.compute_power_w() * (t_s - gap.t_s))
            gap.std_j = max(gap.std_j, float(std_j[1]))
            gap.t_s = t_s
        usable = (max(b.usable_energy_j - gap.drawn_j, 0.0),
                  math.hypot(b.usable_std_j, gap.std_j))
        if not math.isfinite(b.usable_floor_j):
            return usable, None
        return usable, (max(b.usable_floor_j - gap.drawn_j, 0.0),
                        math.hypot(b.usable_floor_std_j, gap.std_j))

    def _usable_j(self, t_s: float) -> float:
        return self._usable_bounds(t_s)[0][0]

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
            for name in self.qos_names:
                self._qos[name] = self.mission.bound(self.stage, name).min
        return [PlanFallback(t_s, self._plan_failures, reason)]

    def apply_plan(self, t_s: float, request: PlanRequest, plan_: Plan | None
                   ) -> list[Event]:
        """Adopt ``plan_``, solved for ``request``; ``None`` means the solve was late or
        failed (:meth:`plan_failed`)."""
        if plan_ is None:
            return self.plan_failed(t_s)
        events: list[Event] = []
        self._next_plan_t_s = t_s + self.mission.planner.period_s
        self._plan_failures = 0
        # the request's times, shifted by any clock restart since it was built
        self._adopted = AdoptedPlan(plan_, request.t_s + (self._epoch_s - request.epoch_s),
                                    request.edges_s, self._current_tee_names())
        if plan_.status is PlanStatus.INFEASIBLE_MIN_PLAN:
            events.append(PlanInfeasible(t_s, plan_.shortfall_j))
            events += self._reserve_guard(t_s, request, plan_)
        elif (self.mission.objective.mode is PlannerMode.MAX_ENDURANCE
              and plan_.status is PlanStatus.OPTIMAL):
            # Endurance: stay in the stage while one more step of it and the later stages
            # (the landing) still fit the budget; then go on with the reserve intact.
            events += self._reserve_guard(t_s, request, plan_)
        else:
            self._guard_strikes = 0
            if plan_.status in (PlanStatus.PREVIOUS_SHIFTED, PlanStatus.FAILED_MIN_PLAN):
                events.append(PlanFallback(t_s, 0, plan_.message or plan_.status.value))
        self._follow_plan(t_s)
        return events

    def _reserve_guard(self, t_s: float, request: PlanRequest, plan_: Plan) -> list[Event]:
        """End the current stage now if even the minimum-energy plan cannot fly one more step
        of it and still fly the later stages (the landing) with the reserve intact.

        The mission is then not completed, but the reserve is kept: what a pilot would do
        when the battery will not last (docs/algorithm.md §4).
        """
        if (not self.rule.follows_plan or self.complete
                or self.stage_index >= len(self.mission.stages) - 1
                or len(request.stage_of) != plan_.n_steps):
            return []
        short_j = stage_shortfall_j(request, plan_, self.stage)
        if short_j is None:
            self._guard_strikes = 0
            return []
        # a shortfall must persist over several plans before the stage is given up
        self._guard_strikes += 1
        if self._guard_strikes < GUARD_CONFIRMATIONS:
            return []
        self._guard_strikes = 0
        self._cut_requested = True
        self.stages_cut += 1
        return [StageCut(t_s, self.stage.name, short_j)]

    def _current_tee_names(self) -> tuple[str, ...]:
        names: list[str] = []
        for st in self.mission.stages[self.stage_index:]:
            for t in self.mission.paths[st.path].tunables:
                name = f"{st.path}.{t.name}"
                if name not in names:
                    names.append(name)
        return tuple(names)

    def _follow_plan(self, t_s: float) -> None:
        """Set the QoS and tunable targets from the plan's step that covers ``t_s``."""
        adopted = self._adopted
        if adopted is None or not self.rule.follows_plan:
            return
        p = adopted.plan
        k = adopted.step_at(t_s)
        for j, name in enumerate(self.qos_names):
            b = self.mission.bound(self.stage, name)
            self._qos[name] = float(np.clip(p.qos[k, j], b.min, b.max))
        for j, name in enumerate(adopted.tee_names):
            if j < p.tee.shape[1]:
                self._tee_target[name] = float(p.tee[k, j])

    # -- decisions out ----------------------------------------------------------------------
    def guidance(self, t_s: float) -> GuidanceCommand | None:
        """The guidance command now (:mod:`emplan_mav.core.steering`), the flown path's
        tunables first slewed towards the plan's targets; None before a position or a
        start."""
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
        h of ``horizons_s`` (1-D, increasing): the estimator's flight-energy prediction plus
        g(QoS)·h, from one estimate."""
        h = np.asarray(horizons_s, dtype=np.float64)
        mean, std = self.estimator.estimate(max(t_s, self._last_t_s)).predict_cumulative(h)
        return mean + self.compute_power_w() * h, std

    def qos_now(self) -> dict[str, float]:
        """The QoS each node should run now, by dotted name (``node.qos``)."""
        return dict(self._qos)

    def status(self, t_s: float) -> EngineStatus:
        est = self.estimator.estimate(max(t_s, self._last_t_s))
        p = self._plan
        remaining = sum(d for _, d in self._remaining_stage_times_s(t_s)) if self.active else 0.0
        flight_j, _ = est.predict_energy_j(max(remaining, 0.0)) if remaining > 0 else (0.0, 0.0)
        predicted = flight_j + self.compute_power_w() * remaining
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
            battery_stuck_events=self.frozen_gate.stuck_events,
            battery_dropped=self.frozen_gate.dropped,
            battery_current_gated=0 if b is None else b.current_gated,
            battery_voltage_gated=0 if b is None else b.voltage_gated,
            battery_records_empty=self.battery_records_empty,
            capacity_factor=(self.battery.params.capacity_prior_factor if b is None
                             else b.capacity_factor),
            capacity_factor_std=(self.battery.params.capacity_std_frac if b is None
                                 else b.capacity_factor_std),
            battery_consumed_j=0.0 if b is None else b.consumed_j,
            flight_slow_std_w=est.model.slow_std_w,
            usable_floor_j=None if floor is None else floor[0],
            usable_floor_std_j=None if floor is None else floor[1])

    # -- checkpoint -------------------------------------------------------------------------
    def checkpoint(self) -> dict[str, Any]:
        """JSON-serialisable state (estimators, stage, plan, QoS and tunables)."""
        return {
            "mission": self.mission.name,
            "estimator": self.estimator.to_checkpoint(),
            "battery": self.battery.to_checkpoint(),
            "active": self.active, "complete": self.complete,
            "stage_index": self.stage_index, "stage_start_t_s": self.stage_start_t_s,
            "stages_cut": self.stages_cut,
            "qos": dict(self._qos), "tee_now": dict(self._tee_now),
            "tee_target": dict(self._tee_target),
            "plan": None if self._adopted is None else self._adopted.to_checkpoint(),
        }

    def restore(self, data: dict[str, Any]) -> None:
        """Resume from :meth:`checkpoint` output (raises ``ValueError`` if it does not fit)."""
        if data.get("mission") != self.mission.name:
            raise ValueError(f"checkpoint is for mission {data.get('mission')!r}, "
                             f"not {self.mission.name!r}")
        est = EnergyEstimator.from_checkpoint(self.estimator.params, data["estimator"])
        # a checkpoint written before the battery filter was kept: it starts afresh
        battery = (BatteryEstimator.from_checkpoint(self.battery.params, data["battery"])
                   if data.get("battery") is not None
                   else BatteryEstimator(self.battery.params))
        stage_index = int(data["stage_index"])
        if not 0 <= stage_index < len(self.mission.stages):
            raise ValueError("checkpoint stage index out of range")
        qos = {k: float(v) for k, v in data["qos"].items()}
        if set(qos) != set(self._qos):
            raise ValueError("checkpoint QoS names do not match the mission")
        self.estimator = est
        self.battery = battery
        self._battery_state = battery.state()
        self._gap = None
        self.active = bool(data["active"])
        self.complete = bool(data["complete"])
        self.stage_index = stage_index
        self.stage_start_t_s = float(data["stage_start_t_s"])
        self.stages_cut = int(data.get("stages_cut", 0))
        self._qos = qos
        for src, dst in (("tee_now", self._tee_now), ("tee_target", self._tee_target)):
            for k, v in data[src].items():
                if k in dst:
                    dst[k] = float(v)
        p = data.get("plan")
        if p is not None:
            self._adopted = AdoptedPlan.from_checkpoint(p)
        self._next_plan_t_s = -math.inf

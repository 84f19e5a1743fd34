"""The numeric planning problem handed to :func:`emplan_mav.core.planner.mpc.plan`.

Everything here is plain numbers: the glue from the mission YAML, the energy estimator and
the battery estimator to a :class:`PlanningProblem` lives elsewhere. A problem covers the
rest of the mission in ``N`` steps of ``step_s[k]`` seconds (the last step may be partial).

Per step ``k`` the planner chooses

* ``qos[k, i]`` for every QoS variable ``i`` (a ROS parameter of a payload node), within
  ``qos.lower[k, i] .. qos.upper[k, i]`` (draft eq. 14); integer QoS variables take values
  that are whole multiples of ``qos.level_step[i]``;
* ``tee[k, j]`` for every tunable TEE parameter ``j`` (draft eq. 15), within
  ``tee.lower[k, j] .. tee.upper[k, j]`` and at most ``tee.max_change_per_step[j]`` away from
  the previous step's value.

Energy of step k (J)::

    E_k = flight_energy_j[k]
          + step_s[k] * sum_j sensitivity_w_per_unit[j] * (tee[k, j] - nominal[j])
          + step_s[k] * sum_m g_m(qos[k, vars of table m])

where ``flight_energy_j`` is the estimator's prediction at the nominal TEE parameters and
``g_m`` is the computational power (W) of table ``m``; several QoS variables (of one or more
nodes) may share one N-D table, and the total computational power is the sum over tables.
A TEE column may also carry a convex piecewise-linear power term (:class:`SpeedPower`, the
airspeed's: docs/algorithm.md §3 "Airspeed as a decision"), which adds
``step_s[k] * weight[k] * max_j(slope_j * tee[k, column] + offset_j)`` to ``E_k``.

Uncertainty: ``cumulative_std_j[k]`` is the standard deviation of the predicted cumulative
energy ``sum_{i<=k} E_i`` from the estimator's covariance and ``battery_std_j`` that of the
usable energy. They are assumed independent and combined root-sum-square in
:attr:`PlanningProblem.sigma_j` (pass ``battery_std_j=0`` if the caller already combined).

A capacity floor (no pack below a declared fraction of its label) gives a second bound:
``usable_floor_j``, the usable energy if the pack is at the floor, with its own std
``battery_floor_std_j``. Both bounds hold at the confidence z_alpha, so the budget is the
larger of the two (:attr:`PlanningProblem.budget_j`).

Cutting (``cuttable``, docs/algorithm.md §3 "The survey's end as a decision"): a step marked
cuttable may be flown only in part, the fraction ``phi_k`` in [0, 1] of it, non-increasing
along the steps of a stage (a stage that ends early does not resume). Its energy and value
are then ``phi_k`` times the step's. With cuttable steps the budget has two rows instead of
one per step, each tightened only by what replanning cannot correct:

* the **recourse** row: the plan's energy over the first ``recourse_steps`` steps (the
  window until the next point at which a cut can still be made), plus
  ``continuation_j`` (the least-energy continuation from there: the stages that cannot be
  cut, at minimum QoS), within :attr:`PlanningProblem.recourse_budget_j`, tightened by
  z_alpha times ``recourse_std_j`` (the flight energy's std over window and continuation)
  root-sum-square with the usable energy's;
* the **mean** row: the whole plan's energy within :attr:`PlanningProblem.mean_budget_j`,
  tightened only by ``tail_std_j`` (the continuation's own std) and the usable energy's;
  the rest of the plan's uncertainty resolves in flight and is corrected by replanning.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

# re-exported for the planner's callers: it lives in core/maths.py
from emplan_mav.core.maths import z_for_confidence as z_for_confidence  # noqa: PLC0414

FloatArray = np.ndarray


class PowerTable(Protocol):
    """A powprofiler-style N-D table: ``values_w[i0, i1, ...]`` at ``axes[0][i0], ...``.

    Structurally matches ``emplan_mav.core.energy.compute_power.ComputePowerTable``.
    """

    @property
    def axis_names(self) -> tuple[str, ...]: ...

    @property
    def axes(self) -> tuple[np.ndarray, ...]: ...

    @property
    def values_w(self) -> np.ndarray: ...


class PlanMode(enum.Enum):
    FINISH_MISSION = "finish_mission"
    MAX_ENDURANCE = "max_endurance"


class PlanStatus(enum.Enum):
    OPTIMAL = "optimal"
    """Solved to optimality (integer QoS rounded down to levels and re-checked)."""
    INFEASIBLE_MIN_PLAN = "infeasible_min_plan"
    """Not even the minimum-energy plan fits: that plan is returned, see ``shortfall_j``."""
    PREVIOUS_SHIFTED = "previous_shifted"
    """Time limit or numerical failure: the previous plan shifted by one step."""
    FAILED_MIN_PLAN = "failed_min_plan"
    """Time limit or numerical failure and no previous plan: a minimum-energy plan."""


def _frozen(a: object, shape: tuple[int, ...], name: str) -> FloatArray:
    arr = np.array(a, dtype=np.float64, copy=True)
    if arr.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: values must be finite")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, slots=True)
class QosVariables:
    """QoS decision variables (one column per variable, all nodes together)."""

    names: tuple[str, ...]
    node_names: tuple[str, ...]
    lower: FloatArray  # (N, n_qos)
    upper: FloatArray  # (N, n_qos)
    weights: FloatArray  # (n_qos,) mission value weight of the normalised variable
    integer: tuple[bool, ...]
    level_step: FloatArray  # (n_qos,) integer variables take multiples of this

    @property
    def n(self) -> int:
        return len(self.names)


@dataclass(frozen=True, slots=True)
class TeeVariables:
    """Tunable TEE (path) parameters."""

    names: tuple[str, ...]
    lower: FloatArray  # (N, n_tee)
    upper: FloatArray  # (N, n_tee)
    max_change_per_step: FloatArray  # (n_tee,), may be inf (no rate limit)
    weights: FloatArray  # (n_tee,) (negative: smaller values are worth more)
    sensitivity_w_per_unit: FloatArray  # (n_tee,) flight power change per unit from nominal
    nominal: FloatArray  # (n_tee,) value at which flight_energy_j was predicted
    #: (N, n_tee) whether parameter j's path is flown in step k (it scores only then);
    #: None: always
    flown: FloatArray | None = None

    @property
    def n(self) -> int:
        return len(self.names)


@dataclass(frozen=True, slots=True)
class SpeedPower:
    """A convex piecewise-linear power term of one TEE column (the airspeed's): in step k it
    adds ``step_s[k] * weight[k] * max_j(slopes_w_per_mps[j] * V_k + offsets_w[j])`` J to the
    step's energy, ``V_k = tee[k, column]``; in the QP an epigraph variable per step, one
    row per piece (docs/algorithm.md §3 "Airspeed as a decision")."""

    column: int
    slopes_w_per_mps: FloatArray  # (n_pieces,)
    offsets_w: FloatArray  # (n_pieces,)
    weight: FloatArray  # (N,) 0 where the term does not apply

    @property
    def n_pieces(self) -> int:
        return int(self.offsets_w.size)

    def power_w(self, v_mps: FloatArray) -> FloatArray:
        """The term's power (W, before ``weight``) at airspeeds ``v_mps`` (any shape)."""
        v = np.asarray(v_mps, dtype=np.float64)
        out: FloatArray = (v[..., None] * self.slopes_w_per_mps + self.offsets_w).max(axis=-1)
        return out

    def least_w(self, lo_mps: FloatArray, hi_mps: FloatArray) -> FloatArray:
        """A lower bound of the term over ``[lo, hi]`` (elementwise): every piece is at
        least its own minimum at an end, the maximum of pieces at least the largest."""
        lo = np.asarray(lo_mps, dtype=np.float64)[..., None]
        hi = np.asarray(hi_mps, dtype=np.float64)[..., None]
        a, b = self.slopes_w_per_mps, self.offsets_w
        out: FloatArray = np.minimum(a * lo + b, a * hi + b).max(axis=-1)
        return out


def speed_energy_j(problem: PlanningProblem, tee: FloatArray) -> FloatArray:
    """(N,) the energy of the problem's :class:`SpeedPower` terms at the TEE values ``tee``."""
    out = np.zeros(problem.n_steps)
    for sp in problem.speed_power:
        out += problem.step_s * sp.weight * sp.power_w(tee[:, sp.column])
    return out


@dataclass(frozen=True, slots=True)
class Plan:
    """A plan over the problem's N steps (row k = step k)."""

    status: PlanStatus
    qos: FloatArray  # (N, n_qos)
    tee: FloatArray  # (N, n_tee)
    energy_j: FloatArray  # (N,) predicted energy per step (conservative compute cover)
    cumulative_j: FloatArray  # (N,)
    margin_j: float  # min_k (budget_k - cumulative_k), budget tightened by z*sigma
    shortfall_j: float  # max(0, -margin_j) when infeasible, else 0
    objective: float  # normalised mission value minus change penalty (max_endurance: s)
    # Clarabel's reported time, summed over this call's solves. On a reused (updated) solver
    # Clarabel still counts its original setup, so this is an upper bound (the bench times
    # wall clock); the core has no clock of its own.
    solve_time_s: float
    iterations: int = 0
    endurance_s: float | None = None  # max_endurance: time the budget lasts
    cover_excess_j: float = 0.0  # how much the convex cover over-states the table's energy
    message: str = ""
    #: (N,) the fraction of each step flown (1 where the problem has no cuttable step)
    fly_fraction: FloatArray | None = None

    @property
    def n_steps(self) -> int:
        return int(self.qos.shape[0])


@dataclass(frozen=True, slots=True)
class PlanningProblem:
    """One planning period's problem (see the module docstring for the energy model)."""

    step_s: FloatArray  # (N,)
    qos: QosVariables
    tee: TeeVariables
    flight_energy_j: FloatArray  # (N,)
    cumulative_std_j: FloatArray  # (N,)
    usable_energy_j: float
    reserve_j: float
    z_alpha: float
    power_tables: tuple[PowerTable, ...] = ()
    mode: PlanMode = PlanMode.FINISH_MISSION
    change_penalty: float = 1e-3
    battery_std_j: float = 0.0
    usable_floor_j: float | None = None  # the usable energy at the capacity floor
    battery_floor_std_j: float = 0.0
    qos_now: FloatArray | None = None  # values in use now (rate limit / penalty of step 0)
    tee_now: FloatArray | None = None
    previous_plan: Plan | None = None
    time_limit_s: float = 0.05
    #: (N,) steps that may be flown only in part (module docstring); None: none
    cuttable: FloatArray | None = None
    recourse_steps: int = 1
    continuation_j: float = 0.0
    recourse_std_j: float = 0.0
    tail_std_j: float = 0.0
    #: convex power terms of TEE columns (the airspeed's); () : none
    speed_power: tuple[SpeedPower, ...] = ()
    sigma_j: FloatArray = field(init=False)
    #: the tightened cumulative budget (J), (N,): ``usable - reserve - z_alpha * sigma_k``,
    #: or the same at the capacity floor when that is larger
    budget_j: FloatArray = field(init=False)
    #: the recourse row's and the mean row's budgets (J; NaN without cuttable steps)
    recourse_budget_j: float = field(init=False)
    mean_budget_j: float = field(init=False)

    def __post_init__(self) -> None:
        step = np.array(self.step_s, dtype=np.float64)
        if step.ndim != 1 or step.size == 0:
            raise ValueError("step_s must be a non-empty 1-D array")
        n_steps = step.size
        if not np.all(np.isfinite(step)) or np.any(step <= 0):
            raise ValueError("step_s must be finite and > 0")
        object.__setattr__(self, "step_s", _frozen(step, (n_steps,), "step_s"))
        object.__setattr__(self, "qos", _check_qos(self.qos, n_steps))
        object.__setattr__(self, "tee", _check_tee(self.tee, n_steps))
        object.__setattr__(self, "flight_energy_j",
                           _frozen(self.flight_energy_j, (n_steps,), "flight_energy_j"))
        std = _frozen(self.cumulative_std_j, (n_steps,), "cumulative_std_j")
        if np.any(std < 0):
            raise ValueError("cumulative_std_j must be >= 0")
        object.__setattr__(self, "cumulative_std_j", std)
        for name in ("usable_energy_j", "reserve_j", "z_alpha", "change_penalty",
                     "battery_std_j", "battery_floor_std_j", "time_limit_s"):
            v = float(getattr(self, name))
            if not math.isfinite(v):
                raise ValueError(f"{name} must be finite")
            object.__setattr__(self, name, v)
        if (self.reserve_j < 0 or self.battery_std_j < 0 or self.battery_floor_std_j < 0
                or self.change_penalty < 0):
            raise ValueError("reserve_j, the battery stds and change_penalty must be >= 0")
        if self.usable_floor_j is not None:
            floor = float(self.usable_floor_j)
            if not math.isfinite(floor):
                raise ValueError("usable_floor_j must be finite (or None)")
            object.__setattr__(self, "usable_floor_j", floor)
        if self.time_limit_s <= 0:
            raise ValueError("time_limit_s must be > 0")
        if not isinstance(self.mode, PlanMode):
            object.__setattr__(self, "mode", PlanMode(self.mode))
        if self.qos_now is not None:
            object.__setattr__(self, "qos_now",
                               _frozen(self.qos_now, (self.qos.n,), "qos_now"))
        if self.tee_now is not None:
            object.__setattr__(self, "tee_now",
                               _frozen(self.tee_now, (self.tee.n,), "tee_now"))
        object.__setattr__(self, "power_tables", tuple(self.power_tables))
        _check_tables(self.power_tables, self.qos)
        object.__setattr__(self, "speed_power", tuple(
            _check_speed(sp, n_steps, self.tee.n) for sp in self.speed_power))
        sigma = np.sqrt(std**2 + self.battery_std_j**2)
        sigma.setflags(write=False)
        object.__setattr__(self, "sigma_j", sigma)
        budget = self.usable_energy_j - self.reserve_j - self.z_alpha * sigma
        if self.usable_floor_j is not None:
            at_floor = (self.usable_floor_j - self.reserve_j
                        - self.z_alpha * np.sqrt(std**2 + self.battery_floor_std_j**2))
            budget = np.maximum(budget, at_floor)
        budget.setflags(write=False)
        object.__setattr__(self, "budget_j", budget)
        for name in ("continuation_j", "recourse_std_j", "tail_std_j"):
            v = float(getattr(self, name))
            if not math.isfinite(v) or v < 0:
                raise ValueError(f"{name} must be finite and >= 0")
            object.__setattr__(self, name, v)
        recourse = mean = math.nan
        if self.cuttable is not None:
            cut = np.array(self.cuttable, dtype=bool).reshape(-1)
            if cut.shape != (n_steps,):
                raise ValueError(f"cuttable: expected shape ({n_steps},), got {cut.shape}")
            cut.setflags(write=False)
            object.__setattr__(self, "cuttable", cut)
            if not 1 <= int(self.recourse_steps) <= n_steps:
                raise ValueError("recourse_steps must be within 1..N")
            object.__setattr__(self, "recourse_steps", int(self.recourse_steps))
            recourse = self.budget_at_std(self.recourse_std_j)
            mean = self.budget_at_std(self.tail_std_j)
        object.__setattr__(self, "recourse_budget_j", recourse)
        object.__setattr__(self, "mean_budget_j", mean)

    @property
    def cut_form(self) -> bool:
        """Whether the plan may leave steps unflown (finish_mission with cuttable steps)."""
        return (self.cuttable is not None and self.mode is PlanMode.FINISH_MISSION
                and bool(np.any(self.cuttable)))

    def budget_at_std(self, flight_std_j: float) -> float:
        """The energy that may be spent (J), the flight's part of the uncertainty being
        ``flight_std_j``: usable − reserve − z·√(σ_flight² + σ_usable²), or the same at the
        capacity floor when that is larger."""
        b = self.usable_energy_j - self.reserve_j - self.z_alpha * math.hypot(
            flight_std_j, self.battery_std_j)
        if self.usable_floor_j is not None:
            b = max(b, self.usable_floor_j - self.reserve_j - self.z_alpha * math.hypot(
                flight_std_j, self.battery_floor_std_j))
        return float(b)

    @property
    def n_steps(self) -> int:
        return int(self.step_s.size)

    def table_columns(self) -> list[list[int]]:
        """For each power table, the QoS column index of each of its axes."""
        index = {n: i for i, n in enumerate(self.qos.names)}
        return [[index[a] for a in t.axis_names] for t in self.power_tables]


def _check_bounds(lo: object, hi: object, n_steps: int, n: int,
                  what: str) -> tuple[FloatArray, FloatArray]:
    lower = _frozen(lo, (n_steps, n), f"{what}.lower")
    upper = _frozen(hi, (n_steps, n), f"{what}.upper")
    if np.any(lower > upper):
        raise ValueError(f"{what}: lower bound above upper bound")
    return lower, upper


def _check_qos(q: QosVariables, n_steps: int) -> QosVariables:
    n = len(q.names)
    if len(set(q.names)) != n or len(q.node_names) != n or len(q.integer) != n:
        raise ValueError("qos: names must be unique; node_names/integer one per variable")
    lower, upper = _check_bounds(q.lower, q.upper, n_steps, n, "qos")
    weights = _frozen(q.weights, (n,), "qos.weights")
    level = _frozen(q.level_step, (n,), "qos.level_step")
    integer = tuple(bool(b) for b in q.integer)
    for i in range(n):
        if not integer[i]:
            continue
        if level[i] <= 0:
            raise ValueError(f"qos {q.names[i]}: level_step must be > 0")
        first = np.ceil(lower[:, i] / level[i] - 1e-9) * level[i]
        if np.any(first > upper[:, i] + 1e-9 * level[i]):
            raise ValueError(f"qos {q.names[i]}: no multiple of {level[i]} within the bounds")
    return QosVariables(tuple(q.names), tuple(q.node_names), lower, upper, weights, integer,
                        level)


def _check_tee(t: TeeVariables, n_steps: int) -> TeeVariables:
    n = len(t.names)
    if len(set(t.names)) != n:
        raise ValueError("tee: names must be unique")
    lower, upper = _check_bounds(t.lower, t.upper, n_steps, n, "tee")
    rate = np.array(t.max_change_per_step, dtype=np.float64)
    if rate.shape != (n,) or np.any(np.isnan(rate)) or np.any(rate <= 0):
        raise ValueError("tee.max_change_per_step: one value > 0 (or inf) per parameter")
    rate.setflags(write=False)
    flown = None if t.flown is None else _frozen(
        np.asarray(t.flown, dtype=np.float64), (n_steps, n), "tee.flown")
    return TeeVariables(tuple(t.names), lower, upper, rate,
                        _frozen(t.weights, (n,), "tee.weights"),
                        _frozen(t.sensitivity_w_per_unit, (n,), "tee.sensitivity_w_per_unit"),
                        _frozen(t.nominal, (n,), "tee.nominal"), flown)


def _check_speed(sp: SpeedPower, n_steps: int, n_tee: int) -> SpeedPower:
    if not 0 <= int(sp.column) < n_tee:
        raise ValueError(f"speed_power: column {sp.column} is not a TEE column")
    a = np.array(sp.slopes_w_per_mps, dtype=np.float64).reshape(-1)
    b = np.array(sp.offsets_w, dtype=np.float64).reshape(-1)
    if a.size < 1 or a.shape != b.shape:
        raise ValueError("speed_power: one offset per slope, at least one piece")
    return SpeedPower(int(sp.column), _frozen(a, a.shape, "speed_power.slopes"),
                      _frozen(b, b.shape, "speed_power.offsets_w"),
                      _frozen(sp.weight, (n_steps,), "speed_power.weight"))


def _check_tables(tables: tuple[PowerTable, ...], qos: QosVariables) -> None:
    seen: set[str] = set()
    index = {n: i for i, n in enumerate(qos.names)}
    for t in tables:
        names = tuple(t.axis_names)
        axes = tuple(np.asarray(a, dtype=np.float64) for a in t.axes)
        values = np.asarray(t.values_w, dtype=np.float64)
        if len(axes) != len(names) or values.shape != tuple(a.size for a in axes):
            raise ValueError(f"power table {names}: axes and values do not match")
        for name, ax in zip(names, axes, strict=True):
            if name not in index:
                raise ValueError(f"power table axis {name!r} is not a QoS variable")
            if name in seen:
                raise ValueError(f"QoS variable {name!r} appears in two power tables")
            seen.add(name)
            if ax.size < 1 or np.any(np.diff(ax) <= 0):
                raise ValueError(f"power table axis {name!r} must be strictly increasing")
            i = index[name]
            if qos.lower[:, i].min() < ax[0] - 1e-12 or qos.upper[:, i].max() > ax[-1] + 1e-12:
                raise ValueError(f"QoS {name!r} bounds leave the power table's range "
                                 f"[{ax[0]}, {ax[-1]}]")
        if not np.all(np.isfinite(values)):
            raise ValueError(f"power table {names}: values must be finite")

"""The pack logbook (issue 30): what each battery pack showed on its earlier flights.

Pure: records are frozen values, every time is an argument (``unix_s``, the companion's
wall clock as the shell read it); the file is the shell's (``shell/logbook_file.py``).

One :class:`PackRecord` per pack: its capacity factor g (true capacity over the label,
the battery filter's state g) and internal resistance R0 (the filter's R + r), each as a
Gaussian (mean, std), its OCV curve's deviation from the generic table (the filter's
spline coefficients c at ``ocv_error.KNOTS``, pack volts, with their covariance; format
version 2), the cycle count, the last flights' summaries and the time of the last update.

* **Posterior → next flight's prior** (:func:`prior_for_flight`). A pack does not keep
  its figures between flights: it ages with the cycles and with time on the shelf. The
  record's variances grow as a stated random walk, per day idle and per cycle flown:
  σ²(g) ← σ²(g) + q_g,day·days + q_g,cycle·1 (the flight about to start is one cycle), and
  the same for R0 (as a fraction of its mean) and for each OCV coefficient (its covariance
  grows by q·I: a random walk of each knot, independent), so an ageing pack is never
  trusted more than it has been measured lately (:class:`AgeingModel`, the figures stated
  there). A record without OCV coefficients (format version 1, or a flight that did not
  report them) gives the generic prior (``None``).
* **End-of-flight update** (:func:`record_flight`). The flight started from the record's
  prior, so the battery filter's final (g, R0) is already the posterior of everything the
  logbook knew plus what the flight showed; it replaces the record's figures (fusing it
  with the prior again would count the prior twice). A flight that started from the
  label (the pack's first) is the first record.
* **The charger's figure** (:func:`record_charge`). What the charger put back, Q mAh, is
  the charge from the last flight's end to full: Q = (1 − s_end)·g·Q_label, with s_end the
  filter's final state of charge. So g_meas = Q / ((1 − s_end)·Q_label), with the
  relative variance of the charger's figure (``charger_std_frac``) plus that of
  (1 − s_end); it is fused as a scalar Kalman update. The correlation of s_end with g
  in the filter is not kept (a stated approximation: it makes the update slightly
  over-confident when s_end is low). Once per flight: a second charge after the same
  flight is refused, as is one with no flight logged.
* **Rested voltage at power-on** (:func:`rest_check`). A pack charged to full rests at
  the same voltage every time (its charger's end voltage, less its own self-discharge);
  the logbook keeps each flight's power-on rested voltage. One that disagrees with the
  recent ones beyond ``REST_SIGMAS`` of their spread (with a floor for the monitor's
  noise) means another pack under the same name, or one not charged: it is reported and
  the prior widens to the label's (:func:`widened`), the OCV curve back to the generic.
* **Fade of the mean** (:func:`fade_estimate`). A pack's capacity falls with its cycles:
  g(k) = a − d·k, d the fade per cycle (a fraction of the label). Each flight logs the prior
  it started from beside its posterior, so the flight's own measurement of g at its cycle is
  their Gaussian quotient (the posterior's information less the prior's); a weighted
  least-squares line through those, with the stated prior N(d₀, s₀²) on d
  (:class:`AgeingModel`), gives (d̂, σ_d). The next flight's prior mean is the record's
  less max(d̂, 0) for its one cycle, and σ_d² is added to its variance: the mean only ever
  moves down and σ only widens, so the fade cannot make the prior more optimistic than the
  record's (docs/algorithm.md, "Pack logbook").
* **Identity by serial** (:func:`serial_pack_id`, :func:`serial_check`). A smart battery's
  serial (SMART_BATTERY_INFO) names a pack no config names, ``sn:<serial>``; for a named
  pack it is kept in the record, and one that differs from the kept one is another pack
  under the same name, or a swapped gauge: reported, and the prior widened.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from emplan_mav.core.energy.ocv_error import N_KNOTS, OcvErrorModel

__all__ = ["LOGBOOK_FORMAT", "LOGBOOK_VERSION", "MAX_FLIGHTS", "READ_VERSIONS", "REST_SIGMAS",
           "SERIAL_PREFIX", "AgeingModel", "ChargeRefusedError", "Fade", "FlightSummary",
           "LogbookError", "PackPrior", "PackRecord", "RestCheck", "fade_estimate",
           "from_json", "label_prior", "new_record", "prior_for_flight", "record_charge",
           "record_flight", "rest_check", "serial_check", "serial_pack_id", "serial_text",
           "to_json", "valid_pack_id", "valid_record_id", "widened"]

LOGBOOK_FORMAT = "emplan-mav pack logbook"
#: 2: the pack's serial, each flight's prior and the OCV curve's deviation (a version-1
#: logbook is read, without them: its records give the generic curve)
LOGBOOK_VERSION = 2
READ_VERSIONS = (1, 2)
#: a pack named by its smart battery's serial is ``sn:<serial>``
SERIAL_PREFIX = "sn:"
#: a flight whose own measurement of the capacity factor is looser than this (1 σ) is
#: left out of the fade's fit (it says nothing of a fade of tenths of a percent a cycle)
FADE_MAX_MEASUREMENT_STD = 0.1
#: the flights' summaries kept per pack (the oldest dropped)
MAX_FLIGHTS = 20
#: a power-on rested voltage this many σ from the pack's recent ones is reported
REST_SIGMAS = 3.0
#: the rested voltage's σ is never taken below this per cell (monitor noise, temperature)
REST_FLOOR_V_PER_CELL = 0.02
#: a sample counts as rested below this current
REST_CURRENT_A = 1.5
SECONDS_PER_DAY = 86400.0


class LogbookError(ValueError):
    """A logbook (or one of its records) that does not fit the format: ``field`` names
    where (``packs.B07.capacity_factor``), the message says why."""

    def __init__(self, field: str, reason: str) -> None:
        super().__init__(f"{field}: {reason}" if field else reason)
        self.field = field
        self.reason = reason


class ChargeRefusedError(ValueError):
    """A charger's figure that cannot be related to the pack's capacity (with why)."""


@dataclass(frozen=True, slots=True)
class AgeingModel:
    """How fast a pack's figures become uncertain: random-walk standard deviations.

    The defaults are stated guesses for hobby LiPo packs, not measurements: capacity fades
    by 10-20 % over 200-300 cycles (about 0.05 % a cycle on average, with spread), and
    changes little on the shelf; so 0.5 % of the label per √cycle and 0.3 % per √day keep
    a pack flown daily at about ±1 % after many flights rather than converging to nothing,
    and a pack left a year at ±6 %. Resistance rises faster and with temperature: 3 % of
    its value per √cycle, 2 % per √day.
    """

    capacity_per_sqrt_cycle: float = 0.005
    capacity_per_sqrt_day: float = 0.003
    resistance_frac_per_sqrt_cycle: float = 0.03
    resistance_frac_per_sqrt_day: float = 0.02
    #: each OCV coefficient (pack volts) per √cycle and per √day: a curve's shape changes
    #: as the pack ages, slowly against the generic prior (0.24 V on a 4S pack): 0.02 V per
    #: √cycle keeps a pack flown daily from being trusted below ±0.02-0.03 V
    ocv_v_per_sqrt_cycle: float = 0.02
    ocv_v_per_sqrt_day: float = 0.01
    #: the charger's figure, 1 σ as a fraction of its reading (hobby chargers count to a few %)
    charger_std_frac: float = 0.03
    #: the capacity's fade per cycle, as a fraction of the label: its prior mean (the
    #: 10-20 % over 200-300 cycles above: 0.03-0.1 % a cycle, 0.05 % taken) and 1 σ (0.3 %
    #: a cycle, so a pack worn fast, 1 % a cycle, is 3 σ out and learnt within a few flights)
    fade_per_cycle: float = 0.0005
    fade_per_cycle_std: float = 0.003

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{f.name} must be finite and >= 0")


@dataclass(frozen=True, slots=True)
class FlightSummary:
    """One flight of a pack, as the battery filter ended it."""

    flight_id: str
    mission: str
    ended_unix_s: float
    capacity_factor: float
    capacity_factor_std: float
    resistance_ohm: float
    resistance_std_ohm: float
    consumed_wh: float
    end_soc: float
    end_soc_std: float
    #: the pack's rested voltage at power-on (None: not rested, or not seen)
    rest_voltage_v: float | None = None
    #: the charger's figure recorded after this flight (None: none)
    charged_mah: float | None = None
    #: the capacity prior the flight started from (None: not logged, a version-1 record)
    prior_capacity_factor: float | None = None
    prior_capacity_factor_std: float | None = None
    #: the OCV coefficients and their covariance (row-major) as the flight ended them
    #: (None: not reported)
    ocv_error_v: tuple[float, ...] | None = None
    ocv_error_cov_v2: tuple[float, ...] | None = None
    ocv_error_cov_g_v: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        _fix_ocv(self)


def _fix_ocv(obj: Any) -> None:
    """The OCV fields of ``obj`` as tuples (from JSON lists): the coefficients and their
    covariance both or neither, their covariance with g optional with them; a valid prior
    (``ValueError`` otherwise)."""
    mu, cov, cross = obj.ocv_error_v, obj.ocv_error_cov_v2, obj.ocv_error_cov_g_v
    if mu is None and cov is None and cross is None:
        return
    if mu is None or cov is None:
        raise ValueError("ocv_error_v and ocv_error_cov_v2 go together")
    mu_t, cov_t = tuple(float(v) for v in mu), tuple(float(v) for v in cov)
    cross_t = None if cross is None else tuple(float(v) for v in cross)
    # sizes, finite, symmetric PSD
    OcvErrorModel(prior_mean_v=mu_t, prior_cov_v2=cov_t, prior_cov_g_v=cross_t)
    object.__setattr__(obj, "ocv_error_v", mu_t)
    object.__setattr__(obj, "ocv_error_cov_v2", cov_t)
    object.__setattr__(obj, "ocv_error_cov_g_v", cross_t)


@dataclass(frozen=True, slots=True)
class PackRecord:
    """What the logbook knows of one pack (as of ``updated_unix_s``)."""

    pack_id: str
    capacity_factor: float
    capacity_factor_std: float
    resistance_ohm: float
    resistance_std_ohm: float
    cycles: int
    updated_unix_s: float
    flights: tuple[FlightSummary, ...] = ()
    #: the smart battery's serial last reported with this pack (None: none reported)
    serial_number: str | None = None
    #: the OCV curve's deviation (see :class:`FlightSummary`; None: not learnt yet)
    ocv_error_v: tuple[float, ...] | None = None
    ocv_error_cov_v2: tuple[float, ...] | None = None
    ocv_error_cov_g_v: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        _fix_ocv(self)

    @property
    def last_flight(self) -> FlightSummary | None:
        return self.flights[-1] if self.flights else None


@dataclass(frozen=True, slots=True)
class PackPrior:
    """What a flight starts from: the capacity factor and R0 as Gaussians.

    ``resistance_ohm`` None keeps the mission's declared resistance and its doubt.
    """

    pack_id: str
    capacity_factor: float
    capacity_factor_std: float
    resistance_ohm: float | None
    resistance_std_ohm: float | None
    #: where it came from: "logbook" (walked forward), "label" (a pack the logbook does not
    #: know yet), "widened" (the power-on check disagreed), "label (logbook refused)"
    source: str
    cycles: int = 0
    #: the fade per cycle taken off the mean (max(d̂, 0)) and the fit's σ (added to the σ)
    fade_per_cycle: float = 0.0
    fade_per_cycle_std: float = 0.0
    #: the OCV coefficients' prior (pack volts, walked forward; None: the generic prior)
    ocv_error_v: tuple[float, ...] | None = None
    ocv_error_cov_v2: tuple[float, ...] | None = None
    ocv_error_cov_g_v: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        _fix_ocv(self)
        if not (math.isfinite(self.capacity_factor) and 0.5 <= self.capacity_factor <= 1.5):
            raise ValueError("capacity_factor must be in [0.5, 1.5]")
        if not (math.isfinite(self.capacity_factor_std) and self.capacity_factor_std > 0):
            raise ValueError("capacity_factor_std must be > 0")
        if (self.resistance_ohm is None) != (self.resistance_std_ohm is None):
            raise ValueError("resistance_ohm and resistance_std_ohm go together")
        if self.resistance_ohm is not None and not (
                math.isfinite(self.resistance_ohm) and self.resistance_ohm >= 0):
            raise ValueError("resistance_ohm must be >= 0")

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def ocv_error_model(self, base: OcvErrorModel) -> OcvErrorModel:
        """``base`` (the battery filter's settings) with this prior of the coefficients, or
        ``base`` itself when there is none (the generic prior)."""
        if self.ocv_error_v is None or self.ocv_error_cov_v2 is None:
            return base
        return dataclasses.replace(base, prior_mean_v=self.ocv_error_v,
                                   prior_cov_v2=self.ocv_error_cov_v2,
                                   prior_cov_g_v=self.ocv_error_cov_g_v)


def label_prior(pack_id: str, capacity_std_frac: float, source: str = "label") -> PackPrior:
    """The label's prior (1 ± ``capacity_std_frac``, the mission's resistance)."""
    return PackPrior(pack_id, 1.0, max(capacity_std_frac, 1e-6), None, None, source)


def new_record(pack_id: str, unix_s: float) -> PackRecord:
    """A pack the logbook has not seen fly (its figures are the first flight's)."""
    return PackRecord(pack_id, math.nan, math.nan, math.nan, math.nan, 0, unix_s)


def _known(rec: PackRecord) -> bool:
    return math.isfinite(rec.capacity_factor) and math.isfinite(rec.capacity_factor_std)


def _walked(rec: PackRecord, unix_s: float, cycles: int,
            model: AgeingModel) -> tuple[float, float]:
    """(σ_g, σ_R) of ``rec`` walked ``cycles`` and the idle time to ``unix_s``."""
    days = max(unix_s - rec.updated_unix_s, 0.0) / SECONDS_PER_DAY
    var_g = (rec.capacity_factor_std ** 2 + model.capacity_per_sqrt_cycle ** 2 * cycles
             + model.capacity_per_sqrt_day ** 2 * days)
    r = rec.resistance_ohm
    var_r = (rec.resistance_std_ohm ** 2
             + (model.resistance_frac_per_sqrt_cycle * r) ** 2 * cycles
             + (model.resistance_frac_per_sqrt_day * r) ** 2 * days)
    return math.sqrt(var_g), math.sqrt(var_r)


@dataclass(frozen=True, slots=True)
class Fade:
    """The capacity's fade per cycle (a fraction of the label), as the pack's flights show
    it: ``per_cycle`` d̂ (positive: the capacity falls), ``std`` σ_d, from ``flights`` of
    the logged flights (0: the prior's figures)."""

    per_cycle: float
    std: float
    flights: int


def _measurement(f: FlightSummary) -> tuple[float, float] | None:
    """What flight ``f`` alone measured of the capacity factor (mean, variance): its
    posterior's Gaussian quotient by its prior; None when unknown or too loose."""
    gp, sp = f.prior_capacity_factor, f.prior_capacity_factor_std
    if gp is None or sp is None or not sp > 0 or not f.capacity_factor_std > 0:
        return None
    info_post, info_prior = f.capacity_factor_std ** -2, sp ** -2
    info = info_post - info_prior
    if not info > FADE_MAX_MEASUREMENT_STD ** -2:
        return None
    return (f.capacity_factor * info_post - gp * info_prior) / info, 1.0 / info


def fade_estimate(rec: PackRecord, model: AgeingModel | None = None) -> Fade:
    """The fade per cycle d of g(k) = a − d·k, fitted to each logged flight's own
    measurement of g (:func:`_measurement`) at its cycle k, by weighted least squares
    with the prior N(``fade_per_cycle``, ``fade_per_cycle_std``²) on d and none on a.

    Each point's variance is its measurement's plus one cycle's random walk
    (``capacity_per_sqrt_cycle``²): the walk's drift is taken as white scatter about the
    line (a stated approximation; it keeps a short run of lucky flights from fitting a
    steep line with confidence)."""
    m = model or AgeingModel()
    n = len(rec.flights)
    pts = []
    for idx, f in enumerate(rec.flights):
        meas = _measurement(f)
        if meas is not None:
            pts.append((float(rec.cycles - (n - 1 - idx)), meas[0],
                        1.0 / (meas[1] + m.capacity_per_sqrt_cycle ** 2)))
    info_prior = m.fade_per_cycle_std ** -2 if m.fade_per_cycle_std > 0 else math.inf
    if len(pts) < 2 or math.isinf(info_prior):
        return Fade(m.fade_per_cycle, m.fade_per_cycle_std, len(pts))
    w_sum = sum(w for _, _, w in pts)
    k_mean = sum(k * w for k, _, w in pts) / w_sum
    sxx = sum(w * (k - k_mean) ** 2 for k, _, w in pts)
    sxz = sum(w * (k - k_mean) * z for k, z, w in pts)
    info = sxx + info_prior
    # g = a − d·(k − k̄): the normal equation of d, the intercept's decoupled by centring
    d = (-sxz + m.fade_per_cycle * info_prior) / info
    return Fade(d, math.sqrt(1.0 / info), len(pts))


def prior_for_flight(rec: PackRecord | None, pack_id: str, unix_s: float,
                     label_std_frac: float, model: AgeingModel | None = None) -> PackPrior:
    """The next flight's prior: the record walked forward to ``unix_s`` and one cycle, its
    mean less the fade of that cycle (:func:`fade_estimate`: max(d̂, 0), σ_d² added to the
    variance); the label's when the pack has no record yet. The capacity σ is never above
    the label's doubt (the logbook knows at least as much as the label)."""
    m = model or AgeingModel()
    if rec is None or not _known(rec):
        return label_prior(pack_id, label_std_frac)
    s_g, s_r = _walked(rec, unix_s, 1, m)
    fade = fade_estimate(rec, m)
    s_g = min(math.hypot(s_g, fade.std), max(label_std_frac, 1e-6))
    have_r = math.isfinite(rec.resistance_ohm) and math.isfinite(s_r)
    down = max(fade.per_cycle, 0.0)
    g = min(max(rec.capacity_factor - down, 0.5), 1.5)
    return PackPrior(pack_id, g, s_g, rec.resistance_ohm if have_r else None,
                     s_r if have_r else None, "logbook", rec.cycles, down, fade.std,
                     rec.ocv_error_v, _walked_ocv(rec, unix_s, 1, m), rec.ocv_error_cov_g_v)


def _walked_ocv(rec: PackRecord, unix_s: float, cycles: int,
                model: AgeingModel) -> tuple[float, ...] | None:
    """The OCV coefficients' covariance of ``rec`` walked like :func:`_walked`: q·I added,
    q = q_cycle·cycles + q_day·days (None: the record has none)."""
    if rec.ocv_error_cov_v2 is None:
        return None
    days = max(unix_s - rec.updated_unix_s, 0.0) / SECONDS_PER_DAY
    q = model.ocv_v_per_sqrt_cycle ** 2 * cycles + model.ocv_v_per_sqrt_day ** 2 * days
    return tuple(v + (q if k % (N_KNOTS + 1) == 0 else 0.0)
                 for k, v in enumerate(rec.ocv_error_cov_v2))


def widened(prior: PackPrior, label_std_frac: float, source: str = "widened") -> PackPrior:
    """The prior when the pack may not be the one logged: the mean kept, the capacity σ
    widened to cover the label's doubt about it too (√(σ² + σ_label²)), R0 back to the
    mission's declaration."""
    std = math.hypot(prior.capacity_factor_std, label_std_frac)
    return dataclasses.replace(prior, capacity_factor_std=std, resistance_ohm=None,
                               resistance_std_ohm=None, source=source, ocv_error_v=None,
                               ocv_error_cov_v2=None, ocv_error_cov_g_v=None)


def record_flight(rec: PackRecord | None, pack_id: str, summary: FlightSummary,
                  unix_s: float, serial_number: str | None = None) -> PackRecord:
    """The record after a flight: the filter's posterior replaces the figures (the flight
    started from the record's prior), the cycle counted, the summary kept (the last
    ``MAX_FLIGHTS``).

    The last flight logged again (its mission completed, then it landed and disarmed) is
    the same cycle seen later: its summary and the figures are replaced, the cycle not
    counted again, so the end state of charge is the landing's (what the charger refills).
    An older flight logged again changes nothing. ``serial_number`` (the smart battery's,
    when one was reported this flight) replaces the kept one: the record is now of the
    pack flown."""
    base = rec or new_record(pack_id, unix_s)
    last = base.last_flight
    again = last is not None and last.flight_id == summary.flight_id
    if not again and any(f.flight_id == summary.flight_id for f in base.flights):
        return base
    if again:
        assert last is not None
        summary = dataclasses.replace(summary, rest_voltage_v=summary.rest_voltage_v
                                      if summary.rest_voltage_v is not None
                                      else last.rest_voltage_v)
        flights = (*base.flights[:-1], summary)
    else:
        flights = (*base.flights, summary)[-MAX_FLIGHTS:]
    r_ok = math.isfinite(summary.resistance_ohm) and math.isfinite(summary.resistance_std_ohm)
    ocv_ok = summary.ocv_error_v is not None
    return dataclasses.replace(
        base, ocv_error_v=summary.ocv_error_v if ocv_ok else base.ocv_error_v,
        ocv_error_cov_v2=summary.ocv_error_cov_v2 if ocv_ok else base.ocv_error_cov_v2,
        ocv_error_cov_g_v=summary.ocv_error_cov_g_v if ocv_ok else base.ocv_error_cov_g_v,
        capacity_factor=summary.capacity_factor,
        capacity_factor_std=summary.capacity_factor_std,
        resistance_ohm=summary.resistance_ohm if r_ok else base.resistance_ohm,
        resistance_std_ohm=summary.resistance_std_ohm if r_ok else base.resistance_std_ohm,
        cycles=base.cycles + (0 if again else 1), updated_unix_s=unix_s, flights=flights,
        serial_number=serial_number if serial_number is not None else base.serial_number)


def record_charge(rec: PackRecord, charged_mah: float, label_mah: float, unix_s: float,
                  model: AgeingModel | None = None) -> PackRecord:
    """Fuse what the charger put back after the last flight (see the module docstring);
    :class:`ChargeRefusedError` when it cannot be related to the capacity."""
    m = model or AgeingModel()
    if not (math.isfinite(charged_mah) and charged_mah > 0):
        raise ChargeRefusedError(f"{charged_mah!r} mAh is not a positive charge")
    last = rec.last_flight
    if last is None or not _known(rec):
        raise ChargeRefusedError(f"pack {rec.pack_id} has no flight logged: the charge put back "
                            "is relative to a flight's end")
    if last.charged_mah is not None:
        raise ChargeRefusedError(f"a charge of {last.charged_mah:.0f} mAh is already recorded "
                            f"after flight {last.flight_id}")
    depth = 1.0 - last.end_soc
    if not depth > 0.05:
        raise ChargeRefusedError(f"flight {last.flight_id} ended at {last.end_soc:.0%} state of "
                            "charge: too little was drawn to measure the capacity")
    g_meas = charged_mah / (depth * label_mah)
    if not 0.5 <= g_meas <= 1.5:
        raise ChargeRefusedError(f"{charged_mah:.0f} mAh after a flight that ended at "
                            f"{last.end_soc:.0%} is {g_meas:.0%} of the label's "
                            f"{label_mah:.0f} mAh: not this pack's charge")
    rel_var = m.charger_std_frac ** 2 + (last.end_soc_std / depth) ** 2
    var_meas = (g_meas ** 2) * rel_var
    s_g, s_r = _walked(rec, unix_s, 0, m)
    var_g = s_g * s_g
    gain = var_g / (var_g + var_meas)
    g = rec.capacity_factor + gain * (g_meas - rec.capacity_factor)
    std = math.sqrt((1.0 - gain) * var_g)
    flights = (*rec.flights[:-1], dataclasses.replace(last, charged_mah=charged_mah))
    return dataclasses.replace(rec, capacity_factor=g, capacity_factor_std=std,
                               resistance_std_ohm=s_r if math.isfinite(s_r)
                               else rec.resistance_std_ohm,
                               updated_unix_s=max(unix_s, rec.updated_unix_s),
                               flights=flights)


@dataclass(frozen=True, slots=True)
class RestCheck:
    """The power-on check of the rested voltage against the pack's recent ones."""

    agrees: bool
    voltage_v: float
    expected_v: float | None  # None: nothing to compare with (no rested voltage logged)
    std_v: float | None
    reason: str


def rest_check(rec: PackRecord | None, voltage_v: float, cell_count: int) -> RestCheck:
    """Whether ``voltage_v`` (rested, at power-on) fits the pack's logged rested voltages:
    within ``REST_SIGMAS`` of their mean, σ their spread and the mean's own doubt, never
    below ``REST_FLOOR_V_PER_CELL`` per cell."""
    vs = [f.rest_voltage_v for f in (rec.flights if rec is not None else ())
          if f.rest_voltage_v is not None]
    if not vs:
        return RestCheck(True, voltage_v, None, None, "no rested voltage logged for the pack")
    vs = vs[-5:]
    mean = sum(vs) / len(vs)
    spread = (math.sqrt(sum((v - mean) ** 2 for v in vs) / (len(vs) - 1))
              if len(vs) > 1 else 0.0)
    floor = REST_FLOOR_V_PER_CELL * cell_count
    std = math.hypot(max(spread, floor), max(spread, floor) / math.sqrt(len(vs)))
    dev = voltage_v - mean
    if abs(dev) <= REST_SIGMAS * std:
        return RestCheck(True, voltage_v, mean, std, "rested voltage as logged")
    return RestCheck(False, voltage_v, mean, std,
                     f"rested voltage {voltage_v:.2f} V, the logbook has {mean:.2f} ± "
                     f"{std:.2f} V ({dev / std:+.1f} σ): another pack under this name, or "
                     "not charged")


def serial_text(serial: str | None) -> str | None:
    """A smart battery's reported serial as an identity, None when it is none: absent,
    blank or NULs, no letter or digit, or only zeros (gauges that were never given one).
    Characters a pack id does not take become ``_``; at most 29 are kept (``sn:`` + 29)."""
    if serial is None:
        return None
    s = serial.replace("\x00", "").strip()
    if not any(c.isascii() and c.isalnum() for c in s) or set(s) <= {"0"}:
        return None
    return "".join(c if c.isascii() and (c.isalnum() or c in "-_.") else "_"
                   for c in s)[:32 - len(SERIAL_PREFIX)]


def serial_pack_id(serial: str | None) -> str | None:
    """The pack id a reported serial names (``sn:<serial>``), None when it is no identity."""
    text = serial_text(serial)
    return None if text is None else SERIAL_PREFIX + text


def serial_check(rec: PackRecord | None, serial: str) -> str | None:
    """Why ``serial`` (as :func:`serial_text` gave it) is not the serial the record keeps;
    None when it is, or the record keeps none."""
    kept = None if rec is None else rec.serial_number
    if kept is None or kept == serial:
        return None
    return (f"smart battery serial {serial}, the logbook has {kept}: another pack under "
            "this name, or another gauge")


# ------------------------------------------------------------------ JSON form


def _num(d: dict[str, Any], key: str, where: str, *, optional: bool = False,
         finite: bool = True) -> float | None:
    if key not in d:
        if optional:
            return None
        raise LogbookError(f"{where}.{key}", "missing")
    v = d[key]
    if v is None and (optional or not finite):
        return None if optional else math.nan
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise LogbookError(f"{where}.{key}", f"expected a number, got {v!r}")
    f = float(v)
    if not math.isfinite(f):
        raise LogbookError(f"{where}.{key}", "not finite")
    return f


def _req(d: dict[str, Any], key: str, where: str, *, nan_ok: bool = False) -> float:
    v = _num(d, key, where, finite=not nan_ok)
    assert v is not None
    return v


def _flight_from(d: object, where: str) -> FlightSummary:
    if not isinstance(d, dict):
        raise LogbookError(where, "expected an object")
    fid, mission = d.get("flight_id"), d.get("mission")
    if not isinstance(fid, str) or not fid:
        raise LogbookError(f"{where}.flight_id", "expected a non-empty string")
    if not isinstance(mission, str):
        raise LogbookError(f"{where}.mission", "expected a string")
    return FlightSummary(
        flight_id=fid, mission=mission, ended_unix_s=_req(d, "ended_unix_s", where),
        capacity_factor=_req(d, "capacity_factor", where),
        capacity_factor_std=_req(d, "capacity_factor_std", where),
        resistance_ohm=_req(d, "resistance_ohm", where, nan_ok=True),
        resistance_std_ohm=_req(d, "resistance_std_ohm", where, nan_ok=True),
        consumed_wh=_req(d, "consumed_wh", where), end_soc=_req(d, "end_soc", where),
        end_soc_std=_req(d, "end_soc_std", where),
        rest_voltage_v=_num(d, "rest_voltage_v", where, optional=True),
        charged_mah=_num(d, "charged_mah", where, optional=True),
        prior_capacity_factor=_num(d, "prior_capacity_factor", where, optional=True),
        prior_capacity_factor_std=_num(d, "prior_capacity_factor_std", where,
                                       optional=True), **_ocv_from(d, where))


def _ocv_from(d: dict[str, Any], where: str) -> dict[str, Any]:
    """The OCV fields of a record or flight (absent in format version 1: None)."""
    keys = (("ocv_error_v", N_KNOTS), ("ocv_error_cov_v2", N_KNOTS**2),
            ("ocv_error_cov_g_v", N_KNOTS))
    if all(d.get(key) is None for key, _ in keys):
        return {}
    out: dict[str, Any] = {}
    for key, n in keys:
        v = d.get(key)
        if v is None and key == "ocv_error_cov_g_v":
            out[key] = None
            continue
        if not (isinstance(v, list) and len(v) == n and all(
                isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
                for x in v)):
            raise LogbookError(f"{where}.{key}", f"expected {n} finite numbers")
        out[key] = tuple(float(x) for x in v)
    try:
        OcvErrorModel(prior_mean_v=out["ocv_error_v"], prior_cov_v2=out["ocv_error_cov_v2"],
                      prior_cov_g_v=out["ocv_error_cov_g_v"])
    except ValueError as exc:
        raise LogbookError(f"{where}.ocv_error_cov_v2", str(exc)) from None
    return out


def _record_from(pack_id: str, d: object, where: str) -> PackRecord:
    if not isinstance(d, dict):
        raise LogbookError(where, "expected an object")
    cycles = d.get("cycles")
    if isinstance(cycles, bool) or not isinstance(cycles, int) or cycles < 0:
        raise LogbookError(f"{where}.cycles", f"expected a count >= 0, got {cycles!r}")
    flights = d.get("flights", [])
    if not isinstance(flights, list):
        raise LogbookError(f"{where}.flights", "expected a list")
    serial = d.get("serial_number")
    if serial is not None and (not isinstance(serial, str) or serial_text(serial) != serial):
        raise LogbookError(f"{where}.serial_number", f"not a serial number: {serial!r}")
    rec = PackRecord(
        pack_id=pack_id, capacity_factor=_req(d, "capacity_factor", where, nan_ok=True),
        capacity_factor_std=_req(d, "capacity_factor_std", where, nan_ok=True),
        resistance_ohm=_req(d, "resistance_ohm", where, nan_ok=True),
        resistance_std_ohm=_req(d, "resistance_std_ohm", where, nan_ok=True),
        cycles=cycles, updated_unix_s=_req(d, "updated_unix_s", where),
        flights=tuple(_flight_from(f, f"{where}.flights[{k}]") for k, f in enumerate(flights)),
        serial_number=serial, **_ocv_from(d, where))
    if _known(rec) and not (0.5 <= rec.capacity_factor <= 1.5
                            and rec.capacity_factor_std > 0):
        raise LogbookError(f"{where}.capacity_factor",
                           "a capacity factor in [0.5, 1.5] with a std > 0 expected")
    return rec


def _safe(v: float) -> float | None:
    return v if math.isfinite(v) else None


def to_json(records: dict[str, PackRecord]) -> dict[str, Any]:
    """The logbook as a JSON-safe object (NaN as null)."""
    def flight(f: FlightSummary) -> dict[str, Any]:
        d = dataclasses.asdict(f)
        return {k: (_safe(v) if isinstance(v, float) else list(v) if isinstance(v, tuple)
                    else v) for k, v in d.items()}

    def ocv(r: PackRecord) -> dict[str, Any]:
        if r.ocv_error_v is None or r.ocv_error_cov_v2 is None:
            return {}
        return {"ocv_error_v": list(r.ocv_error_v), "ocv_error_cov_v2": list(r.ocv_error_cov_v2),
                "ocv_error_cov_g_v": (None if r.ocv_error_cov_g_v is None
                                      else list(r.ocv_error_cov_g_v))}

    packs = {}
    for pid in sorted(records):
        r = records[pid]
        packs[pid] = {"capacity_factor": _safe(r.capacity_factor),
                      "capacity_factor_std": _safe(r.capacity_factor_std),
                      "resistance_ohm": _safe(r.resistance_ohm),
                      "resistance_std_ohm": _safe(r.resistance_std_ohm),
                      "cycles": r.cycles, "updated_unix_s": r.updated_unix_s,
                      "serial_number": r.serial_number,
                      "flights": [flight(f) for f in r.flights], **ocv(r)}
    return {"format": LOGBOOK_FORMAT, "version": LOGBOOK_VERSION, "packs": packs}


def valid_pack_id(pack_id: str) -> bool:
    """A pack id: 1-32 characters, letters, digits, ``-``, ``_`` or ``.``."""
    return (0 < len(pack_id) <= 32 and pack_id.isascii()
            and all(c.isalnum() or c in "-_." for c in pack_id))


def valid_record_id(pack_id: str) -> bool:
    """A logbook record's id: a pack id, or ``sn:`` and a serial (:func:`serial_pack_id`)."""
    if pack_id.startswith(SERIAL_PREFIX):
        return serial_pack_id(pack_id[len(SERIAL_PREFIX):]) == pack_id
    return valid_pack_id(pack_id)


def from_json(body: object) -> dict[str, PackRecord]:
    """Inverse of :func:`to_json`; :class:`LogbookError` naming the field that does not fit."""
    if not isinstance(body, dict):
        raise LogbookError("", "the logbook is not a JSON object")
    if body.get("format") != LOGBOOK_FORMAT:
        raise LogbookError("format", f"not an emplan-mav pack logbook ({body.get('format')!r})")
    version = body.get("version")
    if isinstance(version, bool) or version not in READ_VERSIONS:
        raise LogbookError("version", f"unsupported version {version!r} "
                           f"(this daemon reads {', '.join(map(str, READ_VERSIONS))})")
    packs = body.get("packs")
    if not isinstance(packs, dict):
        raise LogbookError("packs", "expected an object")
    out = {}
    for pid, d in packs.items():
        if not valid_record_id(pid):
            raise LogbookError(f"packs.{pid}", "not a pack id (1-32 of A-Z a-z 0-9 - _ ., "
                               "or sn: and a serial)")
        out[pid] = _record_from(pid, d, f"packs.{pid}")
    return out

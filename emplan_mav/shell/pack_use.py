"""The pack flown, as the daemon sees it (issue 30): its identity (``battery.pack_id`` of
the daemon config, else the serial its smart battery reports, ``sn:<serial>``; a named
pack's reported serial is kept in its record and checked against it), the prior its flight
starts from (the pack logbook's,
``core/energy/pack_logbook.py``), the power-on check of its rested voltage, and the
end-of-flight write of its posterior to ``state_dir/packs.json``.

Nothing here raises into the daemon: a logbook that cannot be read or written is logged
(file and reason) and the flight goes on with the label's prior.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

from emplan_mav.core.energy.battery import BatteryState
from emplan_mav.core.energy.pack_logbook import (
    REST_CURRENT_A,
    FlightSummary,
    PackPrior,
    PackRecord,
    RestCheck,
    label_prior,
    prior_for_flight,
    record_flight,
    rest_check,
    serial_check,
    widened,
)
from emplan_mav.core.records import BatteryRecord
from emplan_mav.shell import logbook_file

log = logging.getLogger(__name__)

__all__ = ["PackInUse", "prior_from_dict"]


def prior_from_dict(d: object) -> PackPrior | None:
    """A prior kept in a checkpoint (:meth:`PackPrior.as_dict`), None when it does not fit."""
    if not isinstance(d, dict):
        return None
    try:
        return PackPrior(**d)
    except (TypeError, ValueError):
        return None


class PackInUse:
    """One daemon's pack: ``pack_id`` in ``state_dir``'s logbook."""

    def __init__(self, pack_id: str, state_dir: Path, label_std_frac: float,
                 cell_count: int, *, by_serial: bool = False) -> None:
        self.pack_id = pack_id
        #: named by its smart battery's serial (``sn:<serial>``), not by the config
        self.by_serial = by_serial
        #: the serial its smart battery reported on this boot (None: none yet), kept in the
        #: record at the flight's end, and why it disagrees with the record's (None: it agrees)
        self.serial_number: str | None = None
        self.serial_disagrees: str | None = None
        self.path = logbook_file.logbook_path(state_dir)
        self.label_std_frac = label_std_frac
        self.cell_count = cell_count
        #: why the logbook was not used (None: it was), for status and the operator
        self.error: str | None = None
        self.prior: PackPrior = label_prior(pack_id, label_std_frac)
        #: the rested voltage seen at this flight's power-on, and the check's outcome
        self.rest_voltage_v: float | None = None
        self.check: RestCheck | None = None
        self.checked = False

    def _record(self) -> PackRecord | None:
        recs = logbook_file.load(self.path)
        return recs.get(self.pack_id)

    def next_prior(self, unix_s: float) -> PackPrior:
        """The prior of the next flight, from the logbook as it is now (the label's when the
        pack is new, or the logbook refused); the power-on check starts again."""
        self.rest_voltage_v = None
        self.check = None
        self.checked = False
        try:
            rec = self._record()
            self.error = None
        except logbook_file.LogbookFileError as exc:
            self.error = f"logbook refused: {exc}"
            log.error("pack logbook refused: flying on the label's prior", extra={
                "path": str(exc.path), "error": exc.reason, "pack_id": self.pack_id})
            self.prior = label_prior(self.pack_id, self.label_std_frac,
                                     "label (logbook refused)")
            return self.prior
        self.prior = prior_for_flight(rec, self.pack_id, unix_s, self.label_std_frac)
        log.info("pack prior", extra={"pack_id": self.pack_id, **self._fields(self.prior)})
        return self.prior

    @staticmethod
    def _fields(p: PackPrior) -> dict[str, Any]:
        return {"source": p.source, "capacity_factor": round(p.capacity_factor, 4),
                "capacity_factor_std": round(p.capacity_factor_std, 4),
                "resistance_ohm": p.resistance_ohm, "cycles": p.cycles}

    def power_on(self, rec: BatteryRecord) -> PackPrior | None:
        """The first battery record of a flight not yet started: if rested, its voltage
        against the logbook's. A new (widened) prior when they disagree, else None."""
        if self.checked:
            return None
        v, i = rec.voltage_v, rec.current_a
        if v is None or not math.isfinite(v):
            return None  # wait for a voltage
        self.checked = True
        if i is None or not abs(i) < REST_CURRENT_A:
            log.info("pack not rested at power-on: rested voltage not checked",
                     extra={"pack_id": self.pack_id, "current_a": i})
            return None
        self.rest_voltage_v = v
        try:
            rec_ = self._record()
        except logbook_file.LogbookFileError:
            return None  # already said at next_prior
        self.check = rest_check(rec_, v, self.cell_count)
        if self.check.agrees:
            log.info("pack rested voltage", extra={
                "pack_id": self.pack_id, "voltage_v": v, "expected_v": self.check.expected_v,
                "std_v": self.check.std_v})
            return None
        self._widen()
        log.warning("pack rested voltage disagrees with the logbook: prior widened", extra={
            "pack_id": self.pack_id, "voltage_v": v, "expected_v": self.check.expected_v,
            "std_v": self.check.std_v, **self._fields(self.prior)})
        return self.prior

    def _widen(self) -> None:
        """Widen the prior for a pack that may not be the one logged (once a flight: a
        second reason to doubt it is the same doubt)."""
        if self.prior.source != "widened":
            self.prior = widened(self.prior, self.label_std_frac)

    def on_serial(self, serial: str) -> PackPrior | None:
        """The smart battery's serial (:func:`serial_text`'s), before the flight: kept for
        the record; a new (widened) prior when it differs from the record's, else None."""
        if serial == self.serial_number:
            return None
        self.serial_number = serial
        try:
            rec = self._record()
        except logbook_file.LogbookFileError:
            return None  # already said at next_prior
        self.serial_disagrees = serial_check(rec, serial)
        if self.serial_disagrees is None:
            log.info("pack serial", extra={"pack_id": self.pack_id, "serial_number": serial,
                                           "logged": rec is not None
                                           and rec.serial_number is not None})
            return None
        self._widen()
        log.warning("pack serial disagrees with the logbook: prior widened", extra={
            "pack_id": self.pack_id, "serial_number": serial,
            "logged_serial_number": None if rec is None else rec.serial_number,
            **self._fields(self.prior)})
        return self.prior

    def log_flight(self, flight_id: str, mission: str, state: BatteryState | None,
                   unix_s: float, rest_voltage_v: float | None = None, *,
                   prior: PackPrior | None = None) -> bool:
        """Write the flight's posterior (the battery filter's final state) to the logbook,
        beside the prior it started from (``prior``, else this flight's) and the serial
        reported; False when there is nothing to write or it could not be written (logged)."""
        start = prior or self.prior
        if state is None or not math.isfinite(state.capacity_factor) or math.isnan(state.soc):
            return False
        summary = FlightSummary(
            flight_id=flight_id, mission=mission, ended_unix_s=unix_s,
            capacity_factor=state.capacity_factor,
            capacity_factor_std=state.capacity_factor_std,
            resistance_ohm=state.resistance_ohm, resistance_std_ohm=state.resistance_std_ohm,
            consumed_wh=state.consumed_j / 3600.0, end_soc=state.soc,
            end_soc_std=state.soc_std,
            rest_voltage_v=rest_voltage_v if rest_voltage_v is not None
            else self.rest_voltage_v, prior_capacity_factor=start.capacity_factor,
            prior_capacity_factor_std=start.capacity_factor_std,
            # the OCV curve as the filter ended it, with its covariance (and with g's)
            ocv_error_v=state.ocv_error_v or None, ocv_error_cov_v2=state.ocv_error_cov_v2 or None,
            ocv_error_cov_g_v=state.ocv_error_cov_g_v or None)
        try:
            recs = logbook_file.update(self.path, lambda r: {**r, self.pack_id: record_flight(
                r.get(self.pack_id), self.pack_id, summary, unix_s, self.serial_number)})
        except (logbook_file.LogbookFileError, OSError) as exc:
            log.error("pack logbook not written", extra={
                "path": str(self.path), "error": str(exc), "pack_id": self.pack_id,
                "flight_id": flight_id})
            return False
        rec = recs[self.pack_id]
        log.info("pack logbook written", extra={
            "pack_id": self.pack_id, "flight_id": flight_id, "cycles": rec.cycles,
            "capacity_factor": round(rec.capacity_factor, 4),
            "capacity_factor_std": round(rec.capacity_factor_std, 4)})
        return True

    def status(self) -> dict[str, Any]:
        c = self.check
        return {"id": self.pack_id, "identity": "serial" if self.by_serial else "config",
                "serial_number": self.serial_number, "serial_disagrees": self.serial_disagrees,
                "prior": self.prior.as_dict(), "logbook": str(self.path),
                "error": self.error, "rest_voltage_v": self.rest_voltage_v,
                "rest_check": None if c is None else {
                    "agrees": c.agrees, "expected_v": c.expected_v, "std_v": c.std_v,
                    "reason": c.reason}}

    def checkpoint(self) -> dict[str, Any]:
        """What a checkpoint keeps of the pack: the flight's prior (a resumed flight keeps
        it) and its rested voltage (a flight retired from its checkpoint is logged with it)."""
        return {"id": self.pack_id, "prior": self.prior.as_dict(),
                "rest_voltage_v": self.rest_voltage_v, "serial_number": self.serial_number}

"""ArduPilot DataFlash logs (``.bin``, the flight controller's SD-card log), read with
pymavlink's DFReader.

Only the battery is read: the BAT message (``AP_BattMonitor_Backend::Log_Write_BAT``, one
per battery instance): ``TimeUS`` (µs since the autopilot booted), ``Instance``, ``Volt``
(V), ``Curr`` (A, NaN without a current sensor), ``CurrTot`` (mAh consumed), ``EnrgTot``
(Wh consumed), ``RemPct`` (%, newer firmware). docs/ardupilot.md row "DataFlash BAT".
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator

from emplan_mav.core.records import BatteryRecord

#: the first two bytes of every DataFlash message (HEAD_BYTE1, HEAD_BYTE2)
DATAFLASH_MAGIC = b"\xa3\x95"


def is_dataflash(path: str | os.PathLike[str]) -> bool:
    with open(path, "rb") as fh:
        return fh.read(2) == DATAFLASH_MAGIC


def _num(msg: object, name: str) -> float | None:
    x = getattr(msg, name, None)
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def iter_battery(path: str | os.PathLike[str]) -> Iterator[BatteryRecord]:
    """Every BAT message of the log as a :class:`BatteryRecord`, on the autopilot's clock."""
    from pymavlink import DFReader

    try:
        log = DFReader.DFReader_binary(os.fspath(path), zero_time_base=True)
    except Exception as exc:  # pymavlink raises whatever its parser met
        raise ValueError(f"{path}: not a readable DataFlash log ({exc})") from None
    while True:
        try:
            msg = log.recv_match(type="BAT")
        except Exception as exc:
            raise ValueError(f"{path}: DataFlash log cut short or corrupt ({exc})") from None
        if msg is None:
            return
        t_us = _num(msg, "TimeUS")
        if t_us is None:
            continue
        mah, wh, pct = _num(msg, "CurrTot"), _num(msg, "EnrgTot"), _num(msg, "RemPct")
        yield BatteryRecord(
            t_s=t_us * 1e-6, voltage_v=_num(msg, "Volt"), current_a=_num(msg, "Curr"),
            current_consumed_mah=mah, energy_consumed_j=None if wh is None else wh * 3600.0,
            remaining_frac=None if pct is None or pct > 100 else pct / 100.0,
            battery_id=int(getattr(msg, "Instance", getattr(msg, "Inst", 0)) or 0),
            source="DataFlash BAT")

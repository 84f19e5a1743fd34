"""``emplan-mav packs list | show ID | forget ID | charged ID --mah N``: the pack logbook
(``state_dir/packs.json``, issue 30) as tables, or one JSON object with ``--json``.

The state directory is ``--state-dir``, else the daemon config's (``--config``); the
label a charge is measured against is the config's mission, or ``--mission``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

from emplan_mav.core.energy.ocv_error import KNOTS
from emplan_mav.core.energy.pack_logbook import (
    AgeingModel,
    ChargeRefusedError,
    PackRecord,
    prior_for_flight,
    record_charge,
    to_json,
)
from emplan_mav.core.mission import MissionError
from emplan_mav.shell import logbook_file
from emplan_mav.shell.config import load_config
from emplan_mav.shell.missionfile import load_mission

DEFAULT_CONFIG = Path("/etc/emplan-mav/config.yaml")


def add_location_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--state-dir", type=Path, metavar="DIR",
                        help="the daemon's state directory (default: the config's)")
    parser.add_argument("--config", type=Path, metavar="FILE", default=None,
                        help=f"the daemon config (default {DEFAULT_CONFIG} when no "
                             "--state-dir is given)")


def configure(parser: argparse.ArgumentParser) -> None:
    add_location_arguments(parser)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    sub = parser.add_subparsers(dest="packs_command", metavar="ACTION", required=True)
    sub.add_parser("list", help="every pack: capacity, R0, cycles, last flight")
    show = sub.add_parser("show", help="one pack and its last flights")
    show.add_argument("pack_id", metavar="ID")
    forget = sub.add_parser("forget", help="drop a pack's record (a retired pack)")
    forget.add_argument("pack_id", metavar="ID")
    charged = sub.add_parser("charged", help="record what the charger put back after the "
                             "pack's last flight (a measurement of its capacity)")
    charged.add_argument("pack_id", metavar="ID")
    charged.add_argument("--mah", type=float, required=True, metavar="N",
                         help="the charge put back, mAh")
    charged.add_argument("--std-frac", type=float, default=AgeingModel().charger_std_frac,
                         metavar="F", help="the charger's 1-σ error as a fraction of its "
                         "reading (default %(default)g)")
    charged.add_argument("--mission", type=Path, metavar="FILE",
                         help="the mission whose battery label the pack has (default: the "
                              "config's mission)")


class RefusedError(Exception):
    """What the command cannot do (a pack not in the logbook, a charge refused), with why."""


def state_dir_of(args: argparse.Namespace) -> Path:
    if args.state_dir is not None:
        sd: Path = args.state_dir
        return sd
    try:
        return load_config(args.config or DEFAULT_CONFIG).state_dir
    except MissionError as exc:
        raise RefusedError(f"no --state-dir, and the config: {exc}") from None


def _label_mah(args: argparse.Namespace) -> float:
    try:
        path = args.mission or load_config(args.config or DEFAULT_CONFIG).mission
        return load_mission(path).battery.capacity_mah
    except MissionError as exc:
        raise RefusedError(f"the pack's label (--mission or the config's): {exc}") from None


def _utc(unix_s: float) -> str:
    return time.strftime("%Y-%m-%d %H:%M", time.gmtime(unix_s))


def _pct(v: float) -> str:
    return "-" if not math.isfinite(v) else f"{100 * v:.1f} %"


def _mohm(v: float) -> str:
    return "-" if not math.isfinite(v) else f"{1000 * v:.0f} mΩ"


def record_dict(rec: PackRecord, now_s: float) -> dict[str, Any]:
    d = to_json({rec.pack_id: rec})["packs"][rec.pack_id]
    prior = prior_for_flight(rec, rec.pack_id, now_s, 1.0)
    return {"id": rec.pack_id, **d, "prior_now": prior.as_dict()}


def _ocv(r: PackRecord) -> str:
    """The curve's deviation from the generic table at the knots, with its σ."""
    if r.ocv_error_v is None or r.ocv_error_cov_v2 is None:
        return "the generic table (no curve learnt yet)"
    n = len(KNOTS)
    stds = [math.sqrt(max(r.ocv_error_cov_v2[k * n + k], 0.0)) for k in range(n)]
    return ", ".join(f"{v:+.2f} ± {s:.2f} V at {100 * k:.0f} %"
                     for v, s, k in zip(r.ocv_error_v, stds, KNOTS, strict=True))


def _table(rows: list[list[str]]) -> str:
    widths = [max(len(r[k]) for r in rows) for k in range(len(rows[0]))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip()
                     for r in rows)


def _list_text(recs: dict[str, PackRecord], now_s: float) -> str:
    if not recs:
        return "no packs in the logbook"
    rows = [["pack", "capacity", "± σ", "next flight ±", "R0", "cycles", "last flight",
             "updated (UTC)"]]
    for pid in sorted(recs):
        r = recs[pid]
        p = prior_for_flight(r, pid, now_s, 1.0)
        last = r.last_flight
        rows.append([pid, _pct(r.capacity_factor), _pct(r.capacity_factor_std),
                     _pct(p.capacity_factor_std), _mohm(r.resistance_ohm), str(r.cycles),
                     "-" if last is None else last.flight_id, _utc(r.updated_unix_s)])
    return _table(rows)


def _show_text(r: PackRecord, now_s: float) -> str:
    p = prior_for_flight(r, r.pack_id, now_s, 1.0)
    out = [f"pack      {r.pack_id}, {r.cycles} cycles, updated {_utc(r.updated_unix_s)} UTC",
           f"capacity  {_pct(r.capacity_factor)} of the label ± {_pct(r.capacity_factor_std)}"
           f" (next flight: ± {_pct(p.capacity_factor_std)})",
           f"R0        {_mohm(r.resistance_ohm)} ± {_mohm(r.resistance_std_ohm)}",
           f"fade      {100 * p.fade_per_cycle:.2f} % of the label a cycle ± "
           f"{100 * p.fade_per_cycle_std:.2f} %",
           f"serial    {r.serial_number or '- (none reported)'}",
           f"OCV       {_ocv(r)}"]
    if r.flights:
        rows = [["flight", "mission", "ended (UTC)", "capacity", "± σ", "R0", "drawn",
                 "end SoC", "rested V", "charged"]]
        for f in r.flights:
            rows.append([f.flight_id, f.mission, _utc(f.ended_unix_s),
                         _pct(f.capacity_factor), _pct(f.capacity_factor_std),
                         _mohm(f.resistance_ohm), f"{f.consumed_wh:.1f} Wh",
                         _pct(f.end_soc),
                         "-" if f.rest_voltage_v is None else f"{f.rest_voltage_v:.2f}",
                         "-" if f.charged_mah is None else f"{f.charged_mah:.0f} mAh"])
        out += ["", _table(rows)]
    return "\n".join(out)


def _emit(args: argparse.Namespace, obj: dict[str, Any], text: str) -> None:
    sys.stdout.write((json.dumps(obj) if args.json else text) + "\n")


def run(args: argparse.Namespace) -> int:
    now_s = time.time()
    try:
        state_dir = state_dir_of(args)
        path = logbook_file.logbook_path(state_dir)
        cmd = args.packs_command
        if cmd == "list":
            recs = logbook_file.load(path)
            _emit(args, {"logbook": str(path),
                         "packs": [record_dict(recs[k], now_s) for k in sorted(recs)]},
                  _list_text(recs, now_s))
            return 0
        pid: str = args.pack_id
        if cmd == "show":
            rec = logbook_file.load(path).get(pid)
            if rec is None:
                raise RefusedError(f"pack {pid!r} is not in {path}")
            _emit(args, {"logbook": str(path), "pack": record_dict(rec, now_s)},
                  _show_text(rec, now_s))
            return 0
        if cmd == "forget":
            def drop(recs: dict[str, PackRecord]) -> dict[str, PackRecord]:
                if pid not in recs:
                    raise RefusedError(f"pack {pid!r} is not in {path}")
                return {k: v for k, v in recs.items() if k != pid}
            logbook_file.update(path, drop)
            _emit(args, {"logbook": str(path), "forgot": pid}, f"pack {pid} forgotten")
            return 0
        assert cmd == "charged"
        if not (math.isfinite(args.std_frac) and 0 < args.std_frac < 0.5):
            raise RefusedError("--std-frac must be in (0, 0.5)")
        label = _label_mah(args)
        model = dataclasses.replace(AgeingModel(), charger_std_frac=args.std_frac)
        before: list[PackRecord] = []

        def charge(recs: dict[str, PackRecord]) -> dict[str, PackRecord]:
            rec = recs.get(pid)
            if rec is None:
                raise RefusedError(f"pack {pid!r} is not in {path}")
            before.append(rec)
            try:
                return {**recs, pid: record_charge(rec, args.mah, label, now_s, model)}
            except ChargeRefusedError as exc:
                raise RefusedError(str(exc)) from None
        after = logbook_file.update(path, charge)[pid]
        b = before[0]
        _emit(args, {"logbook": str(path), "pack": record_dict(after, now_s),
                     "before": record_dict(b, now_s)},
              f"pack {pid}: {args.mah:.0f} mAh recorded after flight "
              f"{after.flights[-1].flight_id}; capacity {_pct(b.capacity_factor)} ± "
              f"{_pct(b.capacity_factor_std)} -> {_pct(after.capacity_factor)} ± "
              f"{_pct(after.capacity_factor_std)} of the label's {label:.0f} mAh")
        return 0
    except (RefusedError, logbook_file.LogbookFileError, OSError) as exc:
        if args.json:
            sys.stdout.write(json.dumps({"error": str(exc)}) + "\n")
        sys.stderr.write(f"error: {exc}\n")
        return 2

"""``emplan-mav check MISSION...``: validate missions and print a short summary.

With ``--autopilot-params FILE`` (a ground station's ``.param`` file: MAVProxy's
``NAME VALUE`` or Mission Planner's ``NAME,VALUE``) each valid mission is also checked
against the autopilot's parameters, as the daemon's handshake checks them in flight
(``emplan_mav.core.autopilot_params``). Exit status: 2 for an invalid mission or a
malformed parameter file (its line named), 1 when a mission is unsafe with those
parameters (the daemon would refuse the take-over), else 0.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

from emplan_mav.core.autopilot_params import ParamFileError, Severity, parse_param_text, review
from emplan_mav.core.energy.pack_logbook import PackPrior, prior_for_flight
from emplan_mav.core.mission import Mission, MissionError
from emplan_mav.core.mission.derived import HOME_ORIGIN_WARN_M, summarize
from emplan_mav.core.mission.flyable import flyable_tunables
from emplan_mav.shell import logbook_file
from emplan_mav.shell.missionfile import load_mission


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("missions", nargs="+", metavar="MISSION", help="mission YAML files")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--autopilot-params", metavar="FILE", default=None,
                        help="check each mission against the autopilot's parameters saved "
                        "by a ground station (.param: NAME VALUE or NAME,VALUE)")
    parser.add_argument("--guidance", choices=("roll", "course"), default="roll",
                        help="the daemon's guidance mode the autopilot's parameters are "
                        "checked for (with --autopilot-params; default roll)")
    parser.add_argument("--pack", metavar="ID", help="plan on this pack's figure in the pack "
                        "logbook (its next flight's prior) instead of the mission's label")
    parser.add_argument("--state-dir", type=Path, metavar="DIR",
                        help="the state directory holding the logbook (with --pack; default: "
                             "the config's)")
    parser.add_argument("--config", type=Path, metavar="FILE",
                        help="the daemon config whose state directory to use (with --pack)")


def read_param_file(path: str) -> dict[str, float]:
    """A ``.param`` file's parameters; ``MissionError`` naming the file (and line)."""
    try:
        with Path(path).open("rb") as fh:
            raw = fh.read(1_000_000)
    except OSError as exc:
        raise MissionError(f"cannot read: {exc.strerror or exc}", source=path) from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise MissionError("not a UTF-8 text file", source=path) from None
    try:
        return parse_param_text(text)
    except ParamFileError as exc:
        raise MissionError(exc.reason, source=path, line=exc.line) from None


def _pack_prior(args: argparse.Namespace, label_std_frac: float) -> PackPrior:
    """The next flight's prior of ``--pack`` from the logbook (``MissionError``-free:
    :class:`ValueError` with why, when the logbook cannot be used)."""
    from emplan_mav.shell import packs  # the config reader: only with --pack

    try:
        state_dir = packs.state_dir_of(args)
    except packs.RefusedError as exc:
        raise ValueError(str(exc)) from None
    path = logbook_file.logbook_path(state_dir)
    rec = logbook_file.load(path).get(args.pack)
    if rec is None:
        raise ValueError(f"pack {args.pack!r} is not in {path}")
    return prior_for_flight(rec, args.pack, time.time(), label_std_frac)


def with_pack(mission: Mission, prior: PackPrior) -> Mission:
    """The mission as the flight on this pack will plan it: the label scaled by the pack's
    capacity factor, its doubt the prior's σ (as a fraction of the scaled capacity)."""
    b = mission.battery
    g = prior.capacity_factor
    return dataclasses.replace(mission, battery=dataclasses.replace(
        b, capacity_wh=b.capacity_wh * g, capacity_mah=b.capacity_mah * g,
        capacity_std_fraction=prior.capacity_factor_std / g))


def _describe(mission: Mission) -> dict[str, Any]:
    s = summarize(mission)
    stages = []
    for st, dur in zip(mission.stages, s.stage_durations_s, strict=True):
        bounds = {}
        names = list(mission.payload.qos_names()) + [
            f"{st.path}.{t.name}" for t in mission.paths[st.path].tunables]
        for name in names:
            b = mission.bound(st, name)
            bounds[name] = [b.min, b.max]
        stages.append({"name": st.name, "path": st.path,
                       "path_type": mission.paths[st.path].kind.value,
                       "end": st.end.kind.value, "duration_guess_s": dur, "bounds": bounds})
    return {"name": mission.name, "source": mission.source, "mode": mission.objective.mode.value,
            "bank_limit_deg": mission.vehicle.bank_limit_deg,
            "origin": [mission.origin.lat_deg, mission.origin.lon_deg],
            "home": None if (h := mission.vehicle.home) is None else [h.lat_deg, h.lon_deg],
            "stages": stages, "summary": asdict(s),
            "paparazzi": None if (pz := mission.paparazzi) is None else {
                "blocks": {k: asdict(b) for k, b in pz.blocks.items()},
                "settings": dict(pz.settings), "centres": dict(pz.centres)},
            # the path sizes the planner may pick at the mission's own bank limit
            "flyable": list(flyable_tunables(mission, mission.vehicle.bank_limit_deg).notes)}


def _fmt_km(metres: float) -> str:
    return f"{metres:.0f} m" if metres < 1000 else f"{metres / 1000:,.0f} km"


def _fmt_min(seconds: float) -> str:
    return "unknown" if not math.isfinite(seconds) else f"{seconds / 60.0:.1f} min"


def run(args: argparse.Namespace) -> int:
    results: list[dict[str, Any]] = []
    errors: list[str] = []
    params: dict[str, float] | None = None
    if args.autopilot_params is not None:
        try:
            params = read_param_file(args.autopilot_params)
        except MissionError as exc:
            if args.json:
                sys.stdout.write(json.dumps({"valid": False, "error": str(exc)}) + "\n")
            sys.stderr.write(f"error: {exc}\n")
            return 2
    unsafe = False
    for path in args.missions:
        try:
            mission = load_mission(path)
        except MissionError as exc:
            errors.append(str(exc))
            results.append({"source": path, "valid": False, "error": str(exc)})
            continue
        if args.pack is not None:
            try:
                prior = _pack_prior(args, mission.battery.capacity_std_fraction)
            except (ValueError, OSError, logbook_file.LogbookFileError) as exc:
                errors.append(f"--pack {args.pack}: {exc}")
                results.append({"source": path, "valid": False, "error": str(exc)})
                continue
            mission = with_pack(mission, prior)
        d = _describe(mission)
        d["valid"] = True
        if params is not None:
            rv = review(mission, params, guidance=args.guidance)
            unsafe |= bool(rv.unsafe)
            d["autopilot"] = {"source": args.autopilot_params, "unsafe": bool(rv.unsafe),
                              "bank_limit_deg": rv.bank_limit_deg,
                              "flyable": list(flyable_tunables(mission,
                                                               rv.bank_limit_deg).notes),
                              "findings": [{"param": f.param, "severity": f.severity.value,
                                            "text": f.message} for f in rv.findings]}
        if args.pack is not None:
            d["pack"] = prior.as_dict()
        results.append(d)
    if args.json:
        sys.stdout.write(json.dumps({"valid": not errors, "missions": results}) + "\n")
    else:
        for d in results:
            if not d["valid"]:
                continue
            s = d["summary"]
            out = [f"{d['source']}: {d['name']} — valid ({d['mode']})"]
            if "pack" in d:
                pk = d["pack"]
                out.append(f"  pack {pk['pack_id']}: capacity {100 * pk['capacity_factor']:.1f}"
                           f" % of the label ± {100 * pk['capacity_factor_std']:.1f} % "
                           f"({pk['source']}, {pk['cycles']} cycles)")
            for st in d["stages"]:
                b = ", ".join(f"{k} [{v[0]:g}, {v[1]:g}]" for k, v in st["bounds"].items())
                out.append(f"  stage {st['name']}: {st['path_type']} '{st['path']}', "
                           f"ends by {st['end']} (~{_fmt_min(st['duration_guess_s'])}); {b}")
            out.append(f"  compute power: {s['compute_power_min_w']:.2f} W at minimum QoS, "
                       f"{s['compute_power_max_w']:.2f} W at maximum QoS")
            out.append(f"  flight power guess: {s['flight_power_w']:.1f} W "
                       f"({s['flight_power_source']})")
            out.append(f"  usable energy {s['usable_energy_wh']:.1f} Wh above the reserve: "
                       f"endurance ~{_fmt_min(s['endurance_min_qos_s'])} at minimum QoS, "
                       f"~{_fmt_min(s['endurance_max_qos_s'])} at maximum QoS; "
                       f"mission needs ~{_fmt_min(s['planned_duration_s'])}")
            left_wh = s["usable_energy_wh"] - s["capacity_margin_wh"]
            if d["mode"] == "finish_mission" and s["least_energy_wh"] > left_wh:
                out.append(f"  warning: at its confidence the planner keeps "
                           f"{s['capacity_margin_wh']:.1f} Wh on top of the reserve for the "
                           f"capacity's uncertainty; that leaves {left_wh:.1f} Wh, and the "
                           f"least-energy plan (every QoS at its stage's minimum) needs "
                           f"~{s['least_energy_wh']:.1f} Wh by the flight power guess: "
                           "expect a stage to be cut short to keep the reserve (a "
                           "better-known pack, a lower confidence or a shorter mission)")
                smart_wh = s["capacity_margin_smart_wh"]
                if smart_wh is not None:
                    out.append(f"  (once the smart battery reports, the margin is "
                               f"{smart_wh:.1f} Wh: "
                               + ("the plan fits" if s["least_energy_wh"]
                                  <= s["usable_energy_wh"] - smart_wh else "still short")
                               + ")")
            limit = d["bank_limit_deg"]
            out.append(f"  tightest turn: {s['tightest_turn_bank_deg']:.0f}° bank in still air, "
                       f"{s['tightest_turn_bank_in_wind_deg']:.0f}° with wind at half the "
                       f"airspeed (bank limit {limit:g}°)")
            if s["tightest_turn_bank_in_wind_deg"] > 0.8 * limit:
                out.append("  warning: in strong wind the tightest turn needs more than 80 % of "
                           "the bank limit; guidance will saturate there (larger radii or a "
                           "higher limit)")
            out.extend(f"  the planner's path sizes: {n}" for n in d["flyable"])
            pz = d["paparazzi"]
            if pz is not None:
                out.append("  paparazzi: blocks " + ", ".join(
                    f"{k} -> " + "/".join(str(v) for v in (b["name"], b["index"])
                                         if v is not None) for k, b in pz["blocks"].items())
                    + "; settings " + (", ".join(f"{k} -> {v}" for k, v
                                                 in pz["settings"].items()) or "none")
                    + "; centres " + (", ".join(f"{k} at waypoint {v}" for k, v
                                                in pz["centres"].items()) or "none")
                    + " (fixed by the flight plan)")
            far_m = s["origin_from_home_m"]
            if far_m is not None and far_m > HOME_ORIGIN_WARN_M:
                o, h = d["origin"], d["home"]
                swapped_m = s["origin_swapped_from_home_m"]
                hint = ("; with its latitude and longitude swapped it would be "
                        f"{_fmt_km(swapped_m)} from it: check origin.lat_deg and "
                        "origin.lon_deg" if swapped_m is not None
                        and swapped_m <= HOME_ORIGIN_WARN_M else "")
                out.append(f"  warning: the origin ({o[0]:.4f}, {o[1]:.4f}) is "
                           f"{_fmt_km(far_m)} from the vehicle's home ({h[0]:.4f}, "
                           f"{h[1]:.4f}, vehicle.home), more than "
                           f"{_fmt_km(HOME_ORIGIN_WARN_M)}{hint}")
            ap = d.get("autopilot")
            if ap is not None:
                out.append(f"  autopilot parameters ({ap['source']}): "
                           + ("UNSAFE: the daemon would refuse to take control"
                              if ap["unsafe"] else "no reason to refuse the take-over"))
                out.extend(f"    {f['severity']}: {f['text']}" for f in ap["findings"]
                           if f["severity"] != Severity.INFO.value)
                if (ap["bank_limit_deg"] < limit and not ap["flyable"]
                        and s["tightest_turn_bank_in_wind_deg"] > 0.8 * ap["bank_limit_deg"]):
                    out.append(f"    warning: the tightest turn needs "
                               f"{s['tightest_turn_bank_in_wind_deg']:.0f}° with wind at half "
                               f"the airspeed, more than 80 % of the autopilot's "
                               f"{ap['bank_limit_deg']:.1f}°: guidance will saturate there")
                out.extend(f"    warning: the tightest turn needs "
                           f"{s['tightest_turn_bank_in_wind_deg']:.0f}° with wind at half the "
                           f"airspeed, more than the autopilot's {ap['bank_limit_deg']:.1f}°; "
                           f"the planner's path sizes: {n}" for n in ap["flyable"])
            sys.stdout.write("\n".join(out) + "\n")
    for e in errors:
        sys.stderr.write(f"error: {e}\n")
    return 2 if errors else 1 if unsafe else 0

"""``emplan-mav status``: the running daemon, on one screen (docs/status.md names every field).

It asks the daemon's control socket for ``{"cmd": "status"}`` and shows the stage, the plan,
the energy (usable ± σ, predicted to the end, the margin), the link, the pack and the last
warnings. ``--json`` prints the daemon's answer as it came; ``--watch`` asks again every
``S`` seconds until Ctrl-C.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from emplan_mav.shell.control import DEFAULT_SOCKET, ProtocolError, request

_WH = 3600.0


def _wh(j: object) -> str:
    return f"{float(j) / _WH:.1f} Wh" if isinstance(j, (int, float)) else "?"


def render(status: dict[str, Any]) -> str:
    """The one-screen summary of a daemon's status (pure: a status dict in, text out)."""
    flight = status.get("flight") or {}
    e = status.get("engine") or {}
    link = "up" if status.get("link_up") else "DOWN (not commanding)"
    mode = status.get("mode") or "?"
    armed = "armed" if status.get("armed") else "disarmed"
    guiding = "guiding" if status.get("guiding") else "not guiding"
    lines = [
        f"mission   {status.get('mission')}   flight {flight.get('id') or '-'}"
        + ("" if flight.get("decided", True) else " (checkpoint not yet judged)"),
        f"vehicle   link {link}, {mode}, {armed}, {guiding}; t = {status.get('t_s', 0):.1f} s",
    ]
    if e:
        state = ("complete" if e.get("complete") else "flying" if e.get("active")
                 else "not started")
        lines.append(f"stage     {e.get('stage')} ({e.get('stage_index', 0) + 1}), {state}"
                     + (f", {e['stages_cut']} cut to keep the reserve"
                        if e.get("stages_cut") else ""))
        lines.append(f"energy    usable {_wh(e.get('usable_energy_j'))} "
                     f"± {_wh(e.get('usable_std_j'))}")
        if status.get("margin_known", True):
            lines.append(f"          to the end {_wh(e.get('predicted_to_end_j'))}, "
                         f"margin {_wh(e.get('margin_j'))}")
        else:
            lines.append("          to the end unknown, margin unknown (nothing is "
                         "predicted before the mission starts)")
        qos = ", ".join(f"{k} {v:g}" for k, v in (e.get("qos") or {}).items()) or "-"
        lines.append(f"plan      {e.get('plan_status')}; QoS {qos}")
        cf, cfs = e.get("capacity_factor"), e.get("capacity_factor_std")
        if isinstance(cf, (int, float)) and isinstance(cfs, (int, float)):
            lines.append(f"pack      capacity {100 * cf:.1f} % of the label "
                         f"± {100 * cfs:.1f} %, drawn {_wh(e.get('battery_consumed_j'))}")
        pk = status.get("pack")
        if isinstance(pk, dict) and isinstance(pk.get("prior"), dict):
            pr = pk["prior"]
            lines.append(f"          {pk.get('id')}: prior {100 * pr['capacity_factor']:.1f} % "
                         f"± {100 * pr['capacity_factor_std']:.1f} % ({pr['source']}, "
                         f"{pr['cycles']} cycles)"
                         + (f"; {pk['error']}" if pk.get("error") else ""))
    elif status.get("engine_error"):
        lines.append(f"engine    error: {status['engine_error']}")
    last = flight.get("last_ended")
    if last:
        lines.append(f"ended     {json.dumps(last)}")
    warnings = status.get("warnings") or []
    lines.append("warnings  none" if not warnings else "warnings")
    for w in warnings[-5:]:
        t = w.get("t_s")
        when = "?" if t is None else f"{t:.0f} s"
        lines.append(f"  {when:>8}  {w.get('text')}")
    return "\n".join(lines)


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--socket", type=Path, default=DEFAULT_SOCKET, metavar="PATH",
                        help=f"the daemon's control socket (default {DEFAULT_SOCKET})")
    parser.add_argument("--json", action="store_true",
                        help="print the daemon's status answer as JSON")
    parser.add_argument("--watch", type=float, nargs="?", const=1.0, default=None,
                        metavar="S", help="ask again every S seconds (default 1) until Ctrl-C")


def run(args: argparse.Namespace) -> int:
    if args.watch is not None and not args.watch > 0:
        sys.stderr.write("emplan-mav status: --watch needs a period > 0\n")
        return 2
    clear = args.watch is not None and sys.stdout.isatty() and not args.json
    try:
        while True:
            try:
                answer = request(args.socket, {"cmd": "status"}, timeout_s=10.0)
            except (OSError, ProtocolError, json.JSONDecodeError) as exc:
                sys.stderr.write(f"emplan-mav status: {args.socket}: {exc}\n")
                return 1
            if not answer.get("ok"):
                sys.stderr.write(f"emplan-mav status: {answer.get('error')}\n")
                return 1
            if args.json:
                sys.stdout.write(json.dumps(answer["status"]) + "\n")
            else:
                sys.stdout.write(("\x1b[H\x1b[2J" if clear else "")
                                 + render(answer["status"]) + "\n")
            sys.stdout.flush()
            if args.watch is None:
                return 0
            if not clear and not args.json:
                sys.stdout.write("\n")
            time.sleep(args.watch)
    except KeyboardInterrupt:
        return 0


__all__ = ["configure", "render", "run"]

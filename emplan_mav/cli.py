"""The one entry point: ``emplan-mav SUBCOMMAND ...``.

Each subcommand lives in its own module exposing ``configure(parser)`` and ``run(args)``;
modules are imported lazily so that ``emplan-mav check`` does not pay for JSBSim or Clarabel.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

from emplan_mav import __version__

#: subcommand → (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "check": ("emplan_mav.shell.check", "validate mission files and print a summary"),
    "run": ("emplan_mav.shell.daemon", "run the companion daemon against a vehicle"),
    "upload": ("emplan_mav.shell.control", "upload a mission to a running daemon"),
    "status": ("emplan_mav.shell.status", "show a running daemon's status on one screen"),
    "packs": ("emplan_mav.shell.packs", "the pack logbook: list, show, forget, charged"),
    "sitl": ("emplan_sim.cli", "start the JSBSim SITL bridge (an ArduPlane-like vehicle)"),
    "sim": ("emplan_mav.lab.simrun", "fly a mission: SITL + daemon, with baselines and report"),
    "replay": ("emplan_mav.lab.replay", "run the energy estimator over a recorded flight"),
    "bench": ("emplan_mav.bench.cli", "run a benchmark and print figures against a baseline"),
    "campaign": ("emplan_mav.lab.campaign", "run many simulated missions and tabulate them"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="emplan-mav",
        description="Energy-aware mission planner for small electric fixed-wing UAVs.",
    )
    parser.add_argument("--version", action="version", version=f"emplan-mav {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0,
                        help="more logging (repeat for debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module_name, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(_module=module_name)
        try:
            module = importlib.import_module(module_name)
            module.configure(p)
        except Exception as exc:  # one broken subcommand must not take the others down
            p.set_defaults(_missing=f"{type(exc).__name__}: {exc}")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.WARNING - 10 * min(args.verbose, 2),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    if args.command is None:
        parser.print_help()
        return 2
    missing = getattr(args, "_missing", None)
    if missing is not None:
        sys.stderr.write(f"emplan-mav {args.command}: not available in this build ({missing})\n")
        return 2
    module = importlib.import_module(args._module)
    result: int = module.run(args)
    return result


if __name__ == "__main__":
    raise SystemExit(main())

"""``emplan-mav bench NAME [--json] [--quick]``."""

from __future__ import annotations

import argparse
import importlib
import json
import sys

from emplan_mav.bench import BENCHMARKS, Case, report


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("name", choices=BENCHMARKS, help="which benchmark")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--quick", action="store_true", help="fewer repetitions (smoke test)")


def run(args: argparse.Namespace) -> int:
    module = importlib.import_module(f"emplan_mav.bench.{args.name}")
    cases: list[Case] = module.run(quick=bool(args.quick))
    doc = report(args.name, cases)
    if args.json:
        sys.stdout.write(json.dumps(doc) + "\n")
    else:
        for c in cases:
            line = f"{c.name:24s} p50 {c.p50:10.3f} {c.unit:3s}  p99 {c.p99:10.3f} {c.unit}"
            if c.baseline is not None and c.ratio_to_baseline is not None:
                line += f"  ×{c.ratio_to_baseline:.2f} vs {c.baseline}"
            sys.stdout.write(line + "\n")
    return 0

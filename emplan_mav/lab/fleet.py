"""``emplan-mav campaign --fleet N --flights-per-pack K``: N packs, each flown K times in
sequence, one pack logbook carried from flight to flight (issue 30).

Each pack ``P1``..``PN`` gets a true capacity drawn uniformly within ±10 % of the label
(seeded by ``--first-seed``), fixed for the pack, less ``--fade-per-cycle`` per flight
flown. Flight j of pack n flies the campaign's scenarios in rotation, its battery's
``capacity_factor`` replaced by the pack's, with seed ``first_seed + n·K + j``: one
``emplan-mav sim --pack-id Pn --logbook FLEET/packs.json --baselines ''`` process, in
sequence (a pack's flights must follow each other; the packs do too: the logbook is copied
whole into each flight's state directory and back). Each pack is taken as recharged to
full between flights (the SITL starts full); no charger figure is recorded. Each pack has
its own OCV curve, fixed for the pack: the scenario's table plus a seeded SoC-shaped
deviation (``emplan_sim.battery.pack_ocv_deviation``: an offset, a tilt and a curvature,
each within ±0.03 V a cell), so that the logbook's per-pack OCV correction is put to the
test.

The table, flight by flight per pack: the true capacity, the prior the flight started
from, the posterior it left, the normalised error (posterior − truth)/σ, completion,
reserve violation and value ratio. ``fleet.json`` in ``--out`` holds it.

``--logbook-off`` flies the same packs, scenarios and seeds with no pack named: every
flight from the label, as without the logbook (no posterior in the table).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from emplan_mav.core.energy.pack_logbook import prior_for_flight
from emplan_mav.shell import logbook_file
from emplan_mav.shell.missionfile import load_mission

FLEET_FILE = "fleet.json"


def pack_capacities(n: int, seed: int, spread: float = 0.10) -> list[float]:
    """Each pack's true capacity over its label, within ±``spread`` (seeded)."""
    rng = np.random.default_rng(seed)
    return [float(v) for v in rng.uniform(1.0 - spread, 1.0 + spread, size=n)]


def pack_ocv_terms(n: int, seed: int) -> list[tuple[float, float, float]]:
    """Each pack's OCV deviation from the scenario's table (seeded, one per pack)."""
    from emplan_sim import battery as sim_battery

    return [sim_battery.pack_ocv_deviation(seed * 1000 + p) for p in range(n)]


def flight_scenario(source: str, capacity_factor: float, dest: Path,
                    ocv_terms: tuple[float, float, float] | None = None) -> Path:
    """A copy of ``source`` whose pack is at ``capacity_factor`` of its label and, with
    ``ocv_terms``, has its own OCV curve (the scenario's table deviated by them)."""
    with Path(source).open(encoding="utf-8") as f:
        raw = yaml.safe_load(f)
    if not isinstance(raw, dict) or not isinstance(raw.get("battery"), dict):
        raise ValueError(f"{source}: no battery section to set the pack's capacity in")
    from emplan_sim import battery as sim_battery

    bat = raw["battery"]
    bat["capacity_factor"] = round(capacity_factor, 6)
    if ocv_terms is not None:
        soc = tuple(float(v) for v in bat.get("ocv_soc", sim_battery.DEFAULT_OCV_SOC))
        cell_v = tuple(float(v) for v in bat.get("ocv_cell_v", sim_battery.DEFAULT_OCV_CELL_V))
        bat["ocv_soc"] = list(soc)
        bat["ocv_cell_v"] = [round(v, 6) for v in
                             sim_battery.deviated_table(soc, cell_v, ocv_terms)]
    raw.setdefault("name", Path(source).stem)
    dest.parent.mkdir(parents=True, exist_ok=True)
    dest.write_text(yaml.safe_dump(raw, sort_keys=False), encoding="utf-8")
    return dest


def sim_command(mission: str, scenario: Path, seed: int, *, pack_id: str | None,
                logbook: Path, out_dir: Path) -> list[str]:
    """The ``emplan-mav sim`` of one flight; ``pack_id`` None: the label (logbook off)."""
    pack = [] if pack_id is None else ["--pack-id", pack_id, "--logbook", str(logbook)]
    return [sys.executable, "-m", "emplan_mav", "sim", mission, "--scenario", str(scenario),
            "--seed", str(seed), "--baselines", "", "--out", str(out_dir), "--json",
            "--jobs", "1", *pack, "--parent-pid", str(os.getpid())]


def _fly(cmd: list[str]) -> dict[str, Any]:
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=7200, check=False)
    try:
        summary: dict[str, Any] = json.loads(proc.stdout.strip().splitlines()[-1])
    except (IndexError, json.JSONDecodeError):
        return {"crashed": True, "error": f"exit {proc.returncode}: {proc.stderr[-500:]}"}
    return {"crashed": False, **summary}


def _row(pack_id: str, j: int, truth: float, prior: dict[str, Any],
         run: dict[str, Any]) -> dict[str, Any]:
    post = run.get("pack") or {}
    g, s = post.get("capacity_factor"), post.get("capacity_factor_std")
    z = None if g is None or s is None or not s > 0 else (g - truth) / s
    return {"pack": pack_id, "flight": j + 1, "true_capacity": truth,
            "prior_capacity": prior["capacity_factor"],
            "prior_std": prior["capacity_factor_std"], "prior_source": prior["source"],
            "posterior_capacity": g, "posterior_std": s, "normalised_error": z,
            "completed": run.get("completed"), "reserve_violated": run.get("reserve_violated"),
            "value_ratio": run.get("value_ratio"), "crashed": run.get("crashed", True),
            "error": run.get("error")}


def _fmt(v: object, pct: bool = False) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{100 * v:.1f} %" if pct else f"{v:+.2f}" if not math.isnan(v) else "-"
    return str(v)


def table_text(rows: list[dict[str, Any]]) -> str:
    head = ["pack", "flight", "truth", "prior", "± σ", "posterior", "± σ", "z", "completed",
            "violated", "value ratio"]
    body = [[r["pack"], str(r["flight"]), _fmt(r["true_capacity"], True),
             _fmt(r["prior_capacity"], True), _fmt(r["prior_std"], True),
             _fmt(r["posterior_capacity"], True), _fmt(r["posterior_std"], True),
             _fmt(r["normalised_error"]),
             "crashed" if r["crashed"] else _fmt(r["completed"]),
             _fmt(r["reserve_violated"]),
             "-" if r["value_ratio"] is None else f"{r['value_ratio']:.2f}"] for r in rows]
    widths = [max(len(x[k]) for x in [head, *body]) for k in range(len(head))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(x, widths, strict=True)).rstrip()
                     for x in [head, *body])


def run_fleet(args: argparse.Namespace, scenarios: list[str]) -> int:
    n, k = args.fleet, args.flights_per_pack
    if n < 1 or k < 1 or not 0 <= args.fade_per_cycle < 0.1:
        sys.stderr.write("error: --fleet and --flights-per-pack >= 1, --fade-per-cycle in "
                         "[0, 0.1)\n")
        return 2
    out = Path(args.out).resolve()
    if (out / FLEET_FILE).exists():
        sys.stderr.write(f"error: {out} holds a fleet campaign already\n")
        return 2
    out.mkdir(parents=True, exist_ok=True)
    mission = str(Path(args.mission).resolve())
    label_std = load_mission(mission).battery.capacity_std_fraction
    logbook = out / "packs.json"
    truths = pack_capacities(n, args.first_seed)
    ocv_terms = pack_ocv_terms(n, args.first_seed)
    rows: list[dict[str, Any]] = []
    for p in range(n):
        pid = f"P{p + 1}"
        for j in range(k):
            truth = truths[p] * (1.0 - args.fade_per_cycle) ** j
            source = scenarios[(p * k + j) % len(scenarios)]
            folder = out / f"{pid}-flight{j + 1}"
            scenario = flight_scenario(source, truth, out / "scenarios" / f"{folder.name}.yaml",
                                       ocv_terms[p])
            rec = (logbook_file.load(logbook).get(pid)
                   if logbook.exists() and not args.logbook_off else None)
            prior = prior_for_flight(rec, pid, time.time(), label_std).as_dict()
            sys.stderr.write(f"emplan-mav campaign: {pid} flight {j + 1}/{k} on "
                             f"{Path(source).stem}, pack at {truth:.3f} of its label, prior "
                             f"{prior['capacity_factor']:.3f} ± "
                             f"{prior['capacity_factor_std']:.3f}\n")
            result = _fly(sim_command(mission, scenario, args.first_seed + p * k + j,
                                      pack_id=None if args.logbook_off else pid,
                                      logbook=logbook, out_dir=folder))
            rows.append(_row(pid, j, truth, prior, result))
            (out / FLEET_FILE).write_text(json.dumps({"rows": rows}, indent=1) + "\n")
    if args.json:
        sys.stdout.write(json.dumps({"rows": rows}) + "\n")
    else:
        sys.stdout.write(table_text(rows) + "\n")
    return 0 if not any(r["crashed"] for r in rows) else 1

"""``emplan-mav campaign``: many simulated missions, one table.

Each run is one ``emplan-mav sim`` process (the SITL bridge and the daemon as separate
processes inside it), so a campaign exercises exactly what a single run does. Runs go to
local worker processes by default, or to a Dask distributed cluster with ``--dask``
(optional: ``pip install distributed``). A run that crashes is reported in the table, never
dropped: whether the simulator failed, the run timed out, or the worker running it died.

Paths in a run's spec are absolute, so a Dask worker started in another directory finds the
mission and scenario files and writes the run folder where the campaign asked; on a
cluster of several machines those paths must be on a shared file system.

The campaign folder holds ``campaign.json`` (the settings; once finished, the table and
every run too) and ``runs.jsonl``, the journal: one line per run, appended as it ends, so
an interrupted campaign keeps what it flew and ``--resume`` flies the rest. Each run costs
one line, whatever the campaign's size; ``campaign.json`` is written twice, at the start
and at the end.

Each run's ``emplan-mav sim`` is in a session of its own: a terminal's Ctrl-C reaches the
campaign alone, which stops its runs in flight (SIGINT to each; ``kill -INT`` and SIGTERM
do the same), and a campaign that dies without stopping them (SIGKILL) is noticed by its
runs, which then stop their SITL and daemon (``emplan-mav sim --parent-pid``).
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import signal
import statistics
import subprocess
import sys
import threading
from collections.abc import Callable, Iterable
from concurrent.futures import Future, ThreadPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

#: The default campaign (docs/campaigns.md), the evidence behind issue #8's targets: the
#: 10-minute survey on five scenarios with winds of 0-8 m/s and packs of 90-110 % of label.
DEFAULT_MISSION = "missions/agriculture-short.yaml"
DEFAULT_SCENARIOS = "sim/scenarios/campaign-*.yaml"


@dataclass(frozen=True, slots=True)
class RunSpec:
    mission: str
    scenario: str
    seed: int
    #: ``emplan-mav sim --speedup``; None: lockstep (sim's default)
    speedup: float | None
    baselines: str
    out_dir: str
    #: ``emplan-mav sim --pack-measured``: the pack declared as measured to ±this fraction
    pack_measured: float | None = None
    #: ``emplan-mav sim --smart-battery``: the pack reported by its gauge to ±this fraction
    smart_battery: float | None = None
    #: ``emplan-mav sim --current-scale-std``: the current sensor's seeded scale error
    current_scale_std: float | None = None


def run_one(spec: RunSpec) -> dict[str, Any]:
    """One simulated mission; returns its summary or a record of the crash."""
    cmd = [sys.executable, "-m", "emplan_mav", "sim", spec.mission, "--scenario",
           spec.scenario, "--seed", str(spec.seed),
           *(() if spec.speedup is None else ("--speedup", f"{spec.speedup:g}")),
           "--baselines", spec.baselines, "--out", spec.out_dir, "--json", "--jobs", "1",
           "--parent-pid", str(os.getpid())]
    if spec.pack_measured is not None:
        cmd += ["--pack-measured", f"{spec.pack_measured:g}"]
    if spec.smart_battery is not None:
        cmd += ["--smart-battery", f"{spec.smart_battery:g}"]
    if spec.current_scale_std is not None:
        cmd += ["--current-scale-std", f"{spec.current_scale_std:g}"]
    if _STOPPING.is_set():  # a worker took this run as the campaign was interrupted
        return _crash(spec, "not flown: the campaign was interrupted")
    # a session of its own: the campaign alone decides when its runs stop (below)
    with subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                          text=True, start_new_session=True) as proc:
        with _RUNNING_LOCK:
            _RUNNING.add(proc)
            if _STOPPING.is_set():
                proc.send_signal(signal.SIGINT)
        try:
            stdout, stderr = proc.communicate(timeout=7200)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()
            return _crash(spec, "timed out")
        finally:
            with _RUNNING_LOCK:
                _RUNNING.discard(proc)
    try:
        summary: dict[str, Any] = json.loads(stdout.strip().splitlines()[-1])
    except (IndexError, json.JSONDecodeError):
        return _crash(spec, f"exit {proc.returncode}: {stderr.strip()[-500:]}")
    return {**_run_id(spec), "crashed": False, "exit": proc.returncode, **summary}


#: the ``emplan-mav sim`` processes this process has in flight (for the signals, below),
#: and whether the campaign is stopping (no run starts any more)
_RUNNING: set[subprocess.Popen[str]] = set()
_RUNNING_LOCK = threading.Lock()
_STOPPING = threading.Event()


def _stop_on_signal(signum: int, frame: object) -> None:
    """SIGINT (a terminal's Ctrl-C, ``kill -INT``) or SIGTERM (``kill``) stops the campaign:
    its runs in flight, each in a session of its own that no terminal signal reaches, get
    a SIGINT, and each stops its own SITL and daemon and ends. Once: a second signal while
    the campaign waits for them neither repeats it nor cuts the wait short (their records
    are still to come); SIGKILL does, and the runs notice (``emplan-mav sim --parent-pid``)."""
    with _RUNNING_LOCK:
        if _STOPPING.is_set():
            sys.stderr.write("emplan-mav campaign: stopping already; waiting for the "
                             f"{len(_RUNNING)} runs in flight to end\n")
            return
        _STOPPING.set()
        for proc in _RUNNING:
            proc.send_signal(signal.SIGINT)
    raise KeyboardInterrupt


def _run_id(spec: RunSpec) -> dict[str, Any]:
    return {"scenario": spec.scenario, "seed": spec.seed, "out_dir": spec.out_dir}


def _crash(spec: RunSpec, error: str) -> dict[str, Any]:
    return {**_run_id(spec), "crashed": True, "error": error}


def _outcome(spec: RunSpec, future: Any) -> dict[str, Any]:
    """A finished future's summary, or a crash record when the run raised instead of
    returning one (a worker that died, a simulator that could not be started)."""
    try:
        res: dict[str, Any] = future.result()
    except Exception as e:  # every failure of a run is reported, not raised
        return _crash(spec, f"{type(e).__name__}: {e}")
    return res


def _median(xs: list[float]) -> float | None:
    return statistics.median(xs) if xs else None


def _figures(flown: list[dict[str, Any]]) -> dict[str, Any]:
    """Completion, reserve violations and value ratio of some flights of one policy (a
    crash record counts as a flight that did not complete)."""
    ratios = [r["value_ratio"] for r in flown if r.get("value_ratio") is not None]
    matched = [r["value_ratio_matched"] for r in flown
               if r.get("value_ratio_matched") is not None]
    return {
        "value_ratio_matched_median": _median(matched),
        "value_ratio_matched_worst": min(matched) if matched else None,
        "runs": len(flown),
        "completion_rate": sum(1 for r in flown if r.get("completed")) / len(flown)
        if flown else None,
        "reserve_violations": sum(1 for r in flown if r.get("reserve_violated")),
        "value_ratio_median": _median(ratios),
        "value_ratio_worst": min(ratios) if ratios else None,
    }


def _baselines(ok: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per baseline policy: its flights, completion, reserve violations and value ratio."""
    names = sorted({name for r in ok for name in r.get("baselines", {})})
    return {name: _figures([r["baselines"][name] for r in ok
                            if name in r.get("baselines", {})])
            for name in names}


def _per_scenario(results: list[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    """The runs of each scenario (its file's stem), by name."""
    names = sorted({Path(r["scenario"]).stem for r in results})
    return {n: [r for r in results if Path(r["scenario"]).stem == n] for n in names}


def _by_scenario(results: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per scenario (its file's stem): the planner's figures, its closest approach to the
    reserve (true energy left less the reserve, Wh; negative is a violation) and its
    cross-track error. Crashed runs count in ``runs`` and ``crashed``."""
    out: dict[str, dict[str, Any]] = {}
    for name, mine in _per_scenario(results).items():
        ok = [r for r in mine if not r.get("crashed")]
        margins = [r["reserve_left_wh"] - r["reserve_required_wh"] for r in ok
                   if r.get("reserve_left_wh") is not None
                   and r.get("reserve_required_wh") is not None]
        xt = [r["crosstrack_rms_m"] for r in ok if r.get("crosstrack_rms_m") is not None]
        out[name] = {**_figures(mine), "crashed": len(mine) - len(ok),
                     "reserve_margin_min_wh": min(margins) if margins else None,
                     "reserve_margin_median_wh": _median(margins),
                     "crosstrack_rms_m_median": _median(xt)}
    return out


def tabulate(results: list[dict[str, Any]]) -> dict[str, Any]:
    """The campaign's figures over all runs (crashed runs count as failures)."""
    n = len(results)
    ok = [r for r in results if not r.get("crashed")]
    mine = _figures(results)
    # where even the clairvoyant plan cannot fly the whole mission with the reserve kept,
    # its value is no upper bound: those runs are counted apart
    feasible = [r["value_ratio"] for r in ok
                if r.get("value_ratio") is not None and r.get("oracle_completes")]
    xt = [r["crosstrack_rms_m"] for r in ok if r.get("crosstrack_rms_m") is not None]
    ext = []
    for r in ok:
        st = r.get("baselines", {}).get("static", {})
        if st.get("flight_time_s") and r.get("flight_time_s"):
            ext.append((r["flight_time_s"] - st["flight_time_s"]) / 60.0)
    return {
        "runs": n,
        "crashed": n - len(ok),
        "completion_rate": mine["completion_rate"],
        "reserve_violations": mine["reserve_violations"],
        "value_ratio_median": mine["value_ratio_median"],
        "value_ratio_worst": mine["value_ratio_worst"],
        "value_ratio_matched_median": mine["value_ratio_matched_median"],
        "value_ratio_matched_worst": mine["value_ratio_matched_worst"],
        "oracle_completes": len(feasible),
        "value_ratio_median_where_oracle_completes": _median(feasible),
        "value_ratio_worst_where_oracle_completes": min(feasible) if feasible else None,
        "extension_vs_static_min_median": _median(ext),
        "crosstrack_rms_m_median": _median(xt),
        "crosstrack_rms_m_worst": max(xt) if xt else None,
        # the baselines flown beside the planner, on the same scenarios and seeds
        "baselines": _baselines(ok),
        "scenarios": _by_scenario(results),
        "crashes": [{"scenario": r["scenario"], "seed": r["seed"], "error": r.get("error")}
                    for r in results if r.get("crashed")],
        # runs whose guidance came late (an overloaded machine): their figures measured the
        # machine; fly them again on a quieter one
        "late_guidance": [{"scenario": r["scenario"], "seed": r["seed"],
                           "setpoint_age_max_s": r.get("setpoint_age_max_s")}
                          for r in ok if r.get("guidance_late")],
    }


def _local(specs: list[RunSpec], workers: int,
           progress: Callable[[dict[str, Any]], None]) -> None:
    # threads are enough: each run is its own set of processes
    with ThreadPoolExecutor(max_workers=workers) as pool:
        futures: dict[Future[dict[str, Any]], RunSpec] = {
            pool.submit(run_one, s): s for s in specs}
        reported: set[Future[dict[str, Any]]] = set()
        try:
            for f in as_completed(futures):
                reported.add(f)
                progress(_outcome(futures[f], f))
        except KeyboardInterrupt:
            # the runs in flight were told to stop (``_stop_on_signal``): the runs not yet
            # started are not flown, those in flight are recorded as they end
            _STOPPING.set()
            for f in futures:
                f.cancel()
            for f in as_completed([f for f in futures if not f.cancelled()]):
                if f not in reported:
                    progress(_outcome(futures[f], f))
            raise


def _dask(specs: list[RunSpec], address: str,
          progress: Callable[[dict[str, Any]], None]) -> None:
    try:
        from distributed import Client
        from distributed import as_completed as dask_completed
    except ImportError:
        raise SystemExit("emplan-mav campaign --dask needs the 'distributed' package "
                         "(pip install distributed)") from None
    try:
        client = Client(address, timeout=30)
    except OSError as exc:  # no scheduler there within the timeout: fail, do not wait on
        raise SystemExit(f"emplan-mav campaign: no Dask scheduler at {address}: {exc}") from None
    try:
        futures = client.map(run_one, specs, pure=False)
        by_key = {f.key: s for f, s in zip(futures, specs, strict=True)}
        try:
            for f in dask_completed(futures):
                progress(_outcome(by_key[f.key], f))
        except KeyboardInterrupt:
            # the runs not started are not flown; Dask does not interrupt a running task,
            # so those in flight on the workers fly to their end
            client.cancel(futures)
            raise
    finally:
        client.close()


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--mission", default=DEFAULT_MISSION,
                        help=f"the mission flown (default {DEFAULT_MISSION}: with the other "
                             "defaults, the default campaign of docs/campaigns.md)")
    parser.add_argument("--scenarios", default=DEFAULT_SCENARIOS,
                        help="glob of scenario files, or a bundled name such as default "
                             f"(default {DEFAULT_SCENARIOS})")
    parser.add_argument("--seeds", type=int, default=20, metavar="N",
                        help="seeds FIRST..FIRST+N-1 per scenario (default 20)")
    parser.add_argument("--first-seed", type=int, default=1, metavar="FIRST",
                        help="the first seed (default 1): to extend a campaign, or split it "
                             "between machines, without flying a seed twice")
    parser.add_argument("--workers", type=int, default=1, metavar="K",
                        help="local runs in parallel (each uses about one core)")
    parser.add_argument("--dask", metavar="SCHEDULER_ADDRESS",
                        help="run on a Dask distributed cluster instead")
    parser.add_argument("--speedup", type=float, default=None, metavar="X",
                        help="fly each run paced at X times real time instead of in "
                             "lockstep (emplan-mav sim --speedup)")
    parser.add_argument("--baselines", default="static",
                        help="comma-separated baselines each run flies besides the planner "
                             "(static, greedy, floor; empty for none; default static)")
    parser.add_argument("--out", default="runs/campaign", metavar="DIR",
                        help="the campaign folder: campaign.json, the runs.jsonl journal and "
                             "one folder per run (default runs/campaign)")
    parser.add_argument("--pack-measured", type=float, default=None, metavar="STD",
                        help="every run's pack declared as measured to ±STD (see "
                             "emplan-mav sim --pack-measured)")
    parser.add_argument("--current-scale-std", type=float, default=None, metavar="STD",
                        help="every run's current sensor off by a seeded N(0, STD) scale "
                             "error (see emplan-mav sim --current-scale-std)")
    parser.add_argument("--smart-battery", type=float, default=None, metavar="STD",
                        help="every run's pack a smart battery reporting it to ±STD (see "
                             "emplan-mav sim --smart-battery)")
    parser.add_argument("--resume", action="store_true",
                        help="fly what the campaign in --out lacks (an interrupted one, or "
                             "more seeds) and tabulate it with the runs it holds")
    parser.add_argument("--tabulate", nargs="+", metavar="DIR",
                        help="fly nothing: one table over campaigns already flown (their "
                             "DIR/campaign.json), e.g. the parts of one split by --first-seed")
    parser.add_argument("--oracle-pack", type=float, default=None, metavar="FRACTION",
                        help="with --tabulate: also score each run against an oracle that "
                             "knows the flight's power but not the pack, planning on FRACTION "
                             "of the label's capacity (e.g. 0.9); --mission is the mission "
                             "they flew")
    parser.add_argument("--fleet", type=int, default=None, metavar="N",
                        help="fly N packs, each --flights-per-pack times in sequence, one "
                             "pack logbook carried from flight to flight (issue 30)")
    parser.add_argument("--flights-per-pack", type=int, default=4, metavar="K",
                        help="with --fleet: flights per pack (default %(default)s)")
    parser.add_argument("--fade-per-cycle", type=float, default=0.0, metavar="F",
                        help="with --fleet: the packs' capacity fades by this fraction per "
                             "flight (default 0)")
    parser.add_argument("--logbook-off", action="store_true",
                        help="with --fleet: the same flights, each from the label (no pack "
                             "named, no logbook)")
    parser.add_argument("--json", action="store_true",
                        help="print the table as one JSON object on stdout, without the "
                             "progress lines on stderr")


def _scenarios(pattern: str) -> Iterable[str]:
    """The scenario files the glob matches (absolute), or the pattern itself: a bundled
    name such as ``default``, or a missing file that its runs will report."""
    matches = sorted(glob.glob(pattern))
    return [str(Path(m).resolve()) for m in matches] if matches else [pattern]


def run_specs(args: argparse.Namespace) -> list[RunSpec]:
    """One run per scenario and seed, each in its own folder under ``--out``."""
    out = Path(args.out).resolve()
    return [RunSpec(str(Path(args.mission).resolve()), sc, seed, args.speedup,
                    args.baselines, str(out / f"{Path(sc).stem}-seed{seed}"),
                    args.pack_measured, args.smart_battery, args.current_scale_std)
            for sc in _scenarios(args.scenarios)
            for seed in range(args.first_seed, args.first_seed + args.seeds)]


def flown_runs(dirs: Iterable[str]) -> list[dict[str, Any]]:
    """The runs of campaigns already flown, from each folder's ``campaign.json``, as one
    list. Refuses (SystemExit, naming the file) a folder without one, a scenario and seed
    flown twice (it would count twice) and runs of different missions."""
    runs: list[dict[str, Any]] = []
    seen: dict[tuple[str, int], str] = {}
    missions: dict[str, str] = {}
    for d in dirs:
        path = Path(d) / CAMPAIGN_FILE
        try:
            doc = json.loads(path.read_text())
            finished = "table" in doc
            part = doc["runs"] if finished else []
            keys = [(Path(r["scenario"]).stem, int(r["seed"])) for r in part]
        except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
            raise SystemExit(f"emplan-mav campaign --tabulate: {path}: not a finished "
                             f"campaign ({type(exc).__name__}: {exc})") from None
        if not finished:
            try:
                why = (f"interrupted after {len(_journal(Path(d), doc))} runs: the command "
                       "that flew it, with --resume, flies the rest")
            except CampaignFolderError as exc:
                why = str(exc)
            raise SystemExit(f"emplan-mav campaign --tabulate: {path}: not a finished "
                             f"campaign ({why})")
        for key, r in zip(keys, part, strict=True):
            if key in seen:
                raise SystemExit(f"emplan-mav campaign --tabulate: {path}: {key[0]} seed "
                                 f"{key[1]} was flown in {seen[key]} too")
            seen[key] = str(path)
            if r.get("mission") is not None:
                missions.setdefault(r["mission"], str(path))
            runs.append(r)
    if len(missions) > 1:
        raise SystemExit("emplan-mav campaign --tabulate: the campaigns flew different "
                         "missions: " + ", ".join(f"{m} ({p})" for m, p in missions.items()))
    return runs


def pack_blind(runs: list[dict[str, Any]], mission_path: str,
               label_fraction: float) -> list[dict[str, Any]]:
    """Each run re-scored against the pack-blind oracle: clairvoyant on the flight's power,
    as the oracle is, but knowing of the pack only that it holds ``label_fraction`` of its
    label (e.g. 0.9, the default campaign's lowest pack), so it plans on that pack's usable
    energy (:func:`~emplan_mav.lab.runreport.oracle`, ``usable_scale``). Adds
    ``pack_blind_oracle_value``, ``value_ratio_pack_blind`` (the flown value over it) and
    ``pack_blind_oracle_ratio`` (it over the oracle: what knowing the pack is worth to the
    oracle). Reads each run's folder (its ``scenario.yaml`` for the true capacity, and the
    planner's logs); refuses, naming it, a run of another mission or a folder it cannot read.
    """
    from emplan_mav.core.policies import PRODUCT
    from emplan_mav.lab.runreport import FlightLogs, oracle
    from emplan_mav.shell.missionfile import load_mission
    from emplan_sim.scenario import ScenarioError, load_scenario

    mission = load_mission(mission_path)
    out = []
    for r in runs:
        if r.get("crashed") or r.get("mission_value") is None:
            out.append(r)
            continue
        folder = Path(r["out_dir"])
        if r.get("mission") not in (None, mission.name):
            raise SystemExit(f"emplan-mav campaign --oracle-pack: {folder} flew mission "
                             f"{r['mission']}, not {mission_path} ({mission.name}): give "
                             "the mission it flew with --mission")
        try:
            true_fraction = load_scenario(folder / "scenario.yaml").battery.capacity_factor
            o = oracle(mission, FlightLogs(PRODUCT, folder / PRODUCT, 0, 0),
                       usable_scale=label_fraction / true_fraction)
        except (OSError, ScenarioError, KeyError, ValueError) as exc:
            raise SystemExit(f"emplan-mav campaign --oracle-pack: {folder}: cannot re-score "
                             f"({type(exc).__name__}: {exc})") from None
        blind = None if o is None else o.value
        best = r.get("oracle_value")
        out.append({**r, "pack_blind_oracle_value": blind,
                    "value_ratio_pack_blind": r["mission_value"] / blind if blind else None,
                    "pack_blind_oracle_ratio": blind / best if blind is not None and best
                    else None})
    return out


def _pack_blind_table(runs: list[dict[str, Any]], label_fraction: float) -> dict[str, Any]:
    """The figures of :func:`pack_blind` over all runs and per scenario."""
    def figures(flown: list[dict[str, Any]]) -> dict[str, Any]:
        ratios = [r["value_ratio_pack_blind"] for r in flown
                  if r.get("value_ratio_pack_blind") is not None]
        worth = [r["pack_blind_oracle_ratio"] for r in flown
                 if r.get("pack_blind_oracle_ratio") is not None]
        return {"value_ratio_median": _median(ratios),
                "value_ratio_worst": min(ratios) if ratios else None,
                "oracle_ratio_median": _median(worth)}

    return {"label_fraction": label_fraction, **figures(runs),
            "scenarios": {n: figures(mine) for n, mine in _per_scenario(runs).items()}}


def _shown(v: Any) -> Any:
    return v if v is not None else "–"


def _write_table(table: dict[str, Any], as_json: bool) -> None:
    if as_json:
        sys.stdout.write(json.dumps(table) + "\n")
        return
    groups = {"baselines": "baseline", "scenarios": "scenario"}
    for k, v in table.items():
        if k not in ("crashes", "late_guidance", "pack_blind", *groups):
            sys.stdout.write(f"{k:34s} {_shown(v)}\n")
    for key, label in groups.items():
        for name, figures in table[key].items():
            sys.stdout.write(f"{label} {name}: " + ", ".join(
                f"{k} {_shown(v)}" for k, v in figures.items()) + "\n")
    if "pack_blind" in table:
        blind = dict(table["pack_blind"])
        label = f"against the pack-blind oracle ({blind.pop('label_fraction'):g} of the label)"
        for name, figures in {"all": blind, **blind.pop("scenarios")}.items():
            sys.stdout.write(f"{label}, {name}: " + ", ".join(
                f"{k} {_shown(v)}" for k, v in figures.items()) + "\n")
    for c in table["crashes"]:
        sys.stdout.write(f"crashed: {c['scenario']} seed {c['seed']}: {c['error']}\n")
    for c in table["late_guidance"]:
        sys.stdout.write(f"late guidance (machine overloaded?): {c['scenario']} seed "
                         f"{c['seed']}: setpoints up to {c['setpoint_age_max_s']:.2f} s old\n")


def run(args: argparse.Namespace) -> int:
    if args.fleet is not None:
        from emplan_mav.lab.fleet import run_fleet

        return run_fleet(args, list(_scenarios(args.scenarios)))
    if args.tabulate:
        if args.oracle_pack is not None and not 0.5 <= args.oracle_pack <= 1.5:
            raise SystemExit("emplan-mav campaign --oracle-pack: a fraction of the label "
                             f"in [0.5, 1.5], not {args.oracle_pack:g}")
        runs = flown_runs(args.tabulate)
        if args.oracle_pack is not None:
            runs = pack_blind(runs, args.mission, args.oracle_pack)
        table = tabulate(runs)
        if args.oracle_pack is not None:
            table["pack_blind"] = _pack_blind_table(runs, args.oracle_pack)
        _write_table(table, args.json)
        return 0 if table["crashed"] == 0 else 1
    if args.oracle_pack is not None:
        raise SystemExit("emplan-mav campaign: --oracle-pack re-scores campaigns already "
                         "flown: give them with --tabulate")
    out = Path(args.out)
    settings = _settings(args)
    results = _resumed(out, settings) if args.resume else _fresh(out)
    done = {r["out_dir"] for r in results}
    specs = [s for s in run_specs(args) if s.out_dir not in done]
    for s in specs:
        _set_aside(Path(s.out_dir))
    out.mkdir(parents=True, exist_ok=True)
    # the journal first: until campaign.json is rewritten, it holds a finished campaign's
    # runs as well (``_journal`` counts each once)
    _write_journal(out / JOURNAL_FILE, results)
    _write_json(out / CAMPAIGN_FILE, {"settings": settings})

    with (out / JOURNAL_FILE).open("a", encoding="utf-8") as journal:
        def progress(r: dict[str, Any]) -> None:
            results.append(r)
            _append(journal, r)  # an interrupted campaign keeps what it flew
            if not args.json:
                state = "CRASHED" if r.get("crashed") else (
                    "completed" if r.get("completed") else "not completed")
                sys.stderr.write(f"  {r['scenario']} seed {r['seed']}: {state}\n")

        _STOPPING.clear()
        handlers = {sig: signal.signal(sig, _stop_on_signal)
                    for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            if args.dask:
                _dask(specs, args.dask, progress)
            else:
                _local(specs, max(1, args.workers), progress)
        except KeyboardInterrupt:
            sys.stderr.write(f"emplan-mav campaign: interrupted with {len(results)} runs in "
                             f"{out / JOURNAL_FILE}; the same command with --resume flies "
                             "the rest\n")
            return 130
        finally:
            for sig, handler in handlers.items():
                signal.signal(sig, handler)
    table = tabulate(results)
    _write_json(out / CAMPAIGN_FILE, {"settings": settings, "table": table, "runs": results})
    _write_table(table, args.json)
    return 0 if table["crashed"] == 0 else 1


def _settings(args: argparse.Namespace) -> dict[str, Any]:
    """What every run of one campaign shares (its seeds and scenarios may grow)."""
    return {"mission": str(Path(args.mission).resolve()), "speedup": args.speedup,
            "baselines": args.baselines, "pack_measured": args.pack_measured,
            "current_scale_std": args.current_scale_std,
            "smart_battery": args.smart_battery}


#: a campaign folder's summary (settings; once finished, the table and the runs) and its
#: journal (a run per line, appended as each ends)
CAMPAIGN_FILE = "campaign.json"
JOURNAL_FILE = "runs.jsonl"


def _write_json(path: Path, doc: dict[str, Any]) -> None:
    """``path`` replaced whole (a reader sees the old file or the new one, never a part)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=2) + "\n")
    tmp.replace(path)


def _write_journal(path: Path, runs: list[dict[str, Any]]) -> None:
    """The journal replaced by ``runs`` (at the start: the runs a resumed campaign keeps)."""
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w", encoding="utf-8") as fh:
        for r in runs:
            _append(fh, r)
    tmp.replace(path)


def _append(journal: IO[str], run: dict[str, Any]) -> None:
    """One run, one line, on disk before the next run is recorded."""
    journal.write(json.dumps(run) + "\n")
    journal.flush()
    os.fsync(journal.fileno())


class CampaignFolderError(Exception):
    """A campaign folder's records cannot be read (a file edited or damaged by hand)."""


def _journal(out: Path, summary: dict[str, Any]) -> list[dict[str, Any]]:
    """Every run the campaign in ``out`` recorded, in order, the last record of a run
    folder standing for it (a resumed campaign records a crashed run again): those of its
    ``campaign.json``, read by the caller as ``summary`` (a finished campaign; an
    interrupted one from before the journal), then the journal's. A last line cut short
    (the machine went down as it was written) is dropped with a warning, and its run is
    flown again; any other line that is not a run's record is refused with its line
    number (CampaignFolderError)."""
    path = out / JOURNAL_FILE
    try:
        records = [_record(r) for r in summary.get("runs", [])]
    except (ValueError, AttributeError, TypeError) as exc:
        raise CampaignFolderError(f"{out / CAMPAIGN_FILE}: unreadable ({type(exc).__name__}: "
                                  f"{exc})") from None
    try:
        lines = path.read_text(encoding="utf-8").split("\n")
    except FileNotFoundError:
        lines = []
    for n, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            records.append(_record(json.loads(line)))
        except ValueError as exc:
            if n == len(lines):  # no newline after it: cut short as it was written
                sys.stderr.write(f"emplan-mav campaign: {path}:{n}: the last record was cut "
                                 "short and is dropped; its run is flown again\n")
                continue
            raise CampaignFolderError(f"{path}:{n}: {exc}") from None
    by_dir: dict[str, dict[str, Any]] = {}
    for r in records:
        by_dir.pop(r["out_dir"], None)  # the latest record last, in the order flown
        by_dir[r["out_dir"]] = r
    return list(by_dir.values())


def _record(r: Any) -> dict[str, Any]:
    """``r`` if it is a run's record (ValueError if not)."""
    if not isinstance(r, dict) or not all(isinstance(r.get(k), str)
                                          for k in ("out_dir", "scenario")):
        raise ValueError("not a run's record (out_dir, scenario)")
    return r


def _holds_campaign(out: Path) -> bool:
    return (out / CAMPAIGN_FILE).exists() or (out / JOURNAL_FILE).exists()


def _fresh(out: Path) -> list[dict[str, Any]]:
    if _holds_campaign(out):
        raise SystemExit(f"emplan-mav campaign: {out} holds a campaign already: choose "
                         "a new --out, or add --resume to fly only what it lacks")
    return []


def _resumed(out: Path, settings: dict[str, Any]) -> list[dict[str, Any]]:
    """The runs of the campaign in ``out`` worth keeping: every one that did not crash, if
    it was flown with the same settings (a crashed run is flown again)."""
    path = out / CAMPAIGN_FILE
    if not _holds_campaign(out):
        return []  # nothing flown yet: the whole campaign
    try:
        doc = json.loads(path.read_text())
        flown_with = doc.get("settings")
    except (OSError, json.JSONDecodeError, AttributeError) as exc:
        raise SystemExit(f"emplan-mav campaign --resume: {path}: unreadable "
                         f"({type(exc).__name__}: {exc}); choose a new --out") from None
    if flown_with != settings:
        differ = sorted(k for k in settings if (flown_with or {}).get(k) != settings[k])
        raise SystemExit(f"emplan-mav campaign --resume: {path} was flown with other "
                         f"settings ({', '.join(differ)}); resume it with the same ones")
    try:
        return [r for r in _journal(out, doc) if not r.get("crashed")]
    except CampaignFolderError as exc:
        raise SystemExit(f"emplan-mav campaign --resume: {exc}; choose a new "
                         "--out") from None


def _set_aside(run_dir: Path) -> None:
    """A run about to be flown into a folder that an interrupted or crashed run left: that
    folder is renamed, not deleted, and the run gets a fresh one."""
    if not run_dir.exists():
        return
    n = 1
    while run_dir.with_name(f"{run_dir.name}.interrupted-{n}").exists():
        n += 1
    run_dir.rename(run_dir.with_name(f"{run_dir.name}.interrupted-{n}"))

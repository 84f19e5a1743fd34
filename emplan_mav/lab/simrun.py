"""``emplan-mav sim``: fly a mission against the SITL with the daemon, plus baselines, and report.

Each policy (the planner ``mpc`` and the baselines ``static`` and ``greedy``) is flown in
its own pair of processes, the SITL bridge and the daemon, talking MAVLink over loopback
UDP exactly as on the aircraft, on the same scenario and seed. The clairvoyant ``oracle``
is the planner's problem solved once with the true flight power of the ``mpc`` flight.

The run folder holds, per policy, ``flight.tlog``, ``run.csv`` (the daemon's estimates and
plans, 1 Hz vehicle time), ``truth.csv`` (the simulator's ground truth), then
``summary.json`` and ``report.md`` (with PNG figures when matplotlib is installed).

``--pack-measured STD`` flies the pack as an operator who measured it (a charger's
discharge test, or a logbook) would declare it: the daemon's copy of the mission
(``mission-declared.yaml``) states the scenario's true capacity off by a seeded draw from
N(0, STD), known to ±STD, with the reserve kept in Wh; the SITL and the evaluation keep
the mission as written. ``--smart-battery STD`` measures the pack the same way, but the
SITL's smart battery reports it over MAVLink (SMART_BATTERY_INFO, on a firmware that has
the message: the scenario's ``autopilot_smart_battery_info``, which mainline ArduPilot
lacks) and the daemon's mission keeps its label and trusts the gauge to ±STD
(``battery.smart_battery``).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import contextlib
import fcntl
import importlib.resources
import json
import logging
import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import yaml

from emplan_mav.core.mission import Mission, MissionError
from emplan_mav.core.mission.model import (
    CAPACITY_STD_FRACTION_RANGE,
    SMART_CAPACITY_STD_FRACTION_RANGE,
)
from emplan_mav.core.policies import BASELINES, PRODUCT
from emplan_mav.lab.runreport import FlightLogs, summarize_runs, write_report
from emplan_mav.shell.config import GUIDANCE_MODES
from emplan_mav.shell.missionfile import load_mission

log = logging.getLogger(__name__)

DEFAULT_MISSION = Path("missions") / "agriculture.yaml"
DEFAULT_SCENARIO = "default"
#: a speed-up at which the daemon keeps up with the telemetry on a 2-core machine
DEFAULT_SPEEDUP = 10.0  # the paced mode's, and the lockstep's pace while the daemon is silent
#: wall-clock allowance per simulated second at the requested speed-up, plus start-up
WALL_MARGIN = 3.0
#: the SITL's lockstep counters, in each policy's folder
LOCKSTEP_STATS = "lockstep.json"
STARTUP_S = 60.0
#: the SITL's Paparazzi profile's AC_ID (sim/paparazzi_bridge.py): the daemon's vehicle
PAPARAZZI_SITL_AC_ID = 1


def flight_plan_for(mission_name: str) -> Path | None:
    """The SITL's bundled Paparazzi flight plan for a mission, by its name
    (``sim/flight_plans/<name>.yaml``), or None (the SITL's default plan)."""
    path = (Path(str(importlib.resources.files("emplan_sim"))) / "flight_plans"
            / f"{mission_name}.yaml")
    return path if path.is_file() else None


@dataclass(frozen=True, slots=True)
class FlightSpec:
    policy: str
    mission_path: Path
    scenario: str
    seed: int | None
    #: the SITL's pace, ``speedup`` × real time; None: lockstep with the daemon
    speedup: float | None
    max_sim_s: float
    out_dir: Path
    #: the daemon's mission, when it differs from the SITL's (``--pack-measured``,
    #: ``--smart-battery``)
    daemon_mission_path: Path | None = None
    #: ``--parent-pid``: the flight stops when this process is no longer the parent
    parent_pid: int | None = None
    #: the daemon's ``--guidance``: roll setpoints or course (GUIDED_CHANGE_HEADING)
    guidance: str = "roll"
    #: ``--pack-id`` and ``--logbook``: the daemon flies this pack from this pack logbook,
    #: copied into its state directory before the flight and back after it
    pack_id: str | None = None
    logbook: Path | None = None
    #: the SITL's ``--autopilot``: the firmware it speaks as (the daemon is started alike)
    autopilot: str = "ardupilot"
    #: with ``autopilot`` paparazzi: the SITL's ``--flight-plan`` (None: its default plan)
    flight_plan: Path | None = None


class ParentGoneError(Exception):
    """The process that started this run (``--parent-pid``, a campaign) has ended."""


def resolve_scenario(name_or_path: str) -> Path:
    """A scenario file, or the name of one bundled with the SITL (``default``, ``windy``…)."""
    p = Path(name_or_path)
    if p.is_file():
        return p
    bundled = Path(str(importlib.resources.files("emplan_sim"))) / "scenarios" / f"{p}.yaml"
    if not p.suffix and bundled.is_file():
        return bundled
    raise FileNotFoundError(f"no scenario {name_or_path!r} (a file, or one of the bundled "
                            "names: default, calm, windy)")


def flight_scenario(source: Path, out_dir: Path) -> Path:
    """The scenario as flown: the operator has switched the vehicle to GUIDED at the start.

    Written to the run folder, so the folder records exactly what was flown. The file is
    validated first by the SITL's own loader, so a malformed scenario is refused here with
    its file, line and field, before any process starts.
    """
    from emplan_sim.scenario import load_scenario

    load_scenario(source)
    raw = yaml.safe_load(source.read_text(encoding="utf-8"))
    raw.setdefault("name", source.stem)
    raw["initial_mode"] = "GUIDED"
    path = out_dir / "scenario.yaml"
    path.write_text(yaml.safe_dump(raw, sort_keys=False), encoding="utf-8")
    return path


def current_scale_error(scenario: Path, seed: int | None, std_fraction: float) -> float:
    """Give the flight's scenario file a current-sensor scale error ε ~ N(0, std), drawn
    from the scenario's name and the flight's seed (clipped to ±3 std), so every policy and
    every rerun of a flight flies the same sensor, and every scenario of a campaign another;
    returns ε."""
    from emplan_sim.scenario import load_scenario

    sc = load_scenario(scenario)
    flight_seed = sc.seed if seed is None else seed
    eps = random.Random(f"current-scale:{sc.name}:{flight_seed}").gauss(0.0, std_fraction)
    eps = max(-3.0 * std_fraction, min(3.0 * std_fraction, eps))
    flown = yaml.safe_load(scenario.read_text(encoding="utf-8"))
    flown.setdefault("sensors", {})["battery_current_scale_error"] = round(eps, 6)
    scenario.write_text(yaml.safe_dump(flown, sort_keys=False), encoding="utf-8")
    load_scenario(scenario)
    return round(eps, 6)


def declared_mission(source: Path, mission: Mission, scenario: Path, seed: int | None, *,
                     std_fraction: float, out_dir: Path, smart: bool = False
                     ) -> tuple[Path, dict[str, Any]]:
    """The mission as the daemon is given it when the pack was measured to ±``std_fraction``.

    The measured capacity is the scenario's true one (label × ``capacity_factor``) times
    1 + ε, ε ~ N(0, ``std_fraction``) drawn from the flight's seed, so every policy and
    every rerun of a seed measures the same pack. Declared (``smart`` False): the mission's
    capacity is the measured one, known to ±``std_fraction``, and the reserve is written in
    Wh, the label's, so that a smaller pack does not shrink the energy the landing keeps.
    Reported (``smart``): the mission keeps its label and trusts a smart battery to
    ±``std_fraction`` (``battery.smart_battery``), and the flight's ``scenario`` file gets
    the gauge, which reports the measured capacity over MAVLink (SMART_BATTERY_INFO).
    """
    from emplan_sim.scenario import load_scenario

    sc = load_scenario(scenario)
    flight_seed = sc.seed if seed is None else seed
    eps = random.Random(f"pack-measured:{flight_seed}").gauss(0.0, std_fraction)
    factor = sc.battery.capacity_factor * (1.0 + eps)
    raw = yaml.safe_load(source.read_text(encoding="utf-8"))
    bat = raw["battery"]
    if smart:
        bat["smart_battery"] = {"capacity_std_fraction": std_fraction}
        flown = yaml.safe_load(scenario.read_text(encoding="utf-8"))
        flown.setdefault("battery", {}).update(smart=True, gauge_capacity_error=eps)
        # a firmware that has the message (mainline refuses it: docs/ardupilot.md row
        # "SMART_BATTERY_INFO on request")
        flown["autopilot_smart_battery_info"] = True
        scenario.write_text(yaml.safe_dump(flown, sort_keys=False), encoding="utf-8")
        load_scenario(scenario)
    else:
        for key in ("capacity_mah", "capacity_wh"):
            if key in bat:
                bat[key] = round(float(bat[key]) * factor, 3)
        bat.pop("reserve_fraction", None)
        bat["reserve_wh"] = round(mission.battery.reserve_wh, 4)
        bat["capacity_std_fraction"] = std_fraction
    path = out_dir / "mission-declared.yaml"
    path.write_text(yaml.safe_dump(raw, sort_keys=False), encoding="utf-8")
    load_mission(path)  # what the daemon will load must load
    declared = {"capacity_mah": round(mission.battery.capacity_mah * factor, 1),
                "capacity_std_fraction": std_fraction, "error_fraction": round(
                    factor / sc.battery.capacity_factor - 1.0, 6),
                "source": "smart_battery" if smart else "mission"}
    return path.resolve(), declared


def flight_jobs(jobs: int | None, speedup: float | None, n_policies: int) -> int:
    """How many policies fly at once: ``--jobs``, else all of them in lockstep (where the
    machine's load changes no figure; a flight's two processes take turns, so one flight
    keeps about one core busy) and one at a time when paced (where the load does)."""
    if jobs is not None:
        return max(1, min(jobs, n_policies))
    return n_policies if speedup is None else 1


def clock_name(speedup: float | None) -> str:
    """How a flight's SITL kept time, as summary.json and the report say it."""
    return "lockstep" if speedup is None else f"paced {speedup:g}x"


def lockstep_stats(folder: Path) -> dict[str, Any] | None:
    """The SITL's lockstep counters of a flight (None when it wrote none)."""
    try:
        body: dict[str, Any] = json.loads((folder / LOCKSTEP_STATS).read_text())
    except (OSError, ValueError):
        return None
    return body


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def _stop(proc: subprocess.Popen[bytes], timeout_s: float = 10.0) -> int:
    """SIGINT, then SIGTERM, then SIGKILL: every child is reaped."""
    if proc.poll() is None:
        for sig, wait in ((signal.SIGINT, timeout_s), (signal.SIGTERM, 5.0)):
            proc.send_signal(sig)
            try:
                return proc.wait(wait)
            except subprocess.TimeoutExpired:
                continue
        proc.kill()
    return proc.wait()


def _progress_line(run_csv: Path) -> str | None:
    try:
        with run_csv.open("rb") as f:
            f.seek(0, os.SEEK_END)
            size = f.tell()
            f.seek(max(0, size - 4096))
            lines = f.read().decode("utf-8", errors="replace").splitlines()
        header = run_csv.open(encoding="utf-8").readline().strip().split(",")
    except OSError:
        return None
    if len(lines) < 2:
        return None
    row = dict(zip(header, lines[-1].split(","), strict=False))
    try:
        return (f"t={float(row['t_s']):7.0f} s  stage={row.get('stage', '?'):10s} "
                f"usable={float(row['usable_energy_j']) / 3600:6.1f} Wh  "
                f"margin={float(row['margin_j']) / 3600:6.1f} Wh")
    except (KeyError, ValueError):
        return None


def _pack_summary(pack_id: str, logbook: Path) -> dict[str, Any] | None:
    """The pack's record after the flight (None: the flight left none)."""
    from emplan_mav.shell import logbook_file

    rec = logbook_file.load(logbook).get(pack_id)
    if rec is None:
        return None
    return {"id": pack_id, "logbook": str(logbook), "capacity_factor": rec.capacity_factor,
            "capacity_factor_std": rec.capacity_factor_std,
            "resistance_ohm": rec.resistance_ohm, "cycles": rec.cycles,
            "last_flight": None if rec.last_flight is None else rec.last_flight.flight_id}


def _logbook_in(logbook: Path, state_dir: Path) -> None:
    """The pack logbook carried into the flight's state directory (as on the board)."""
    from emplan_mav.shell import logbook_file

    state_dir.mkdir(parents=True, exist_ok=True)
    logbook_file.save(logbook_file.logbook_path(state_dir), logbook_file.load(logbook))


def _logbook_out(state_dir: Path, logbook: Path) -> None:
    """... and back, as the flight left it (refused if the daemon left it damaged)."""
    from emplan_mav.shell import logbook_file

    logbook_file.save(logbook, logbook_file.load(logbook_file.logbook_path(state_dir)))


def fly(spec: FlightSpec, *, show_progress: bool) -> FlightLogs:
    """Fly one policy: start the bridge and the daemon, wait for the end, stop both."""
    out = spec.out_dir / spec.policy
    out.mkdir(parents=True, exist_ok=True)
    port = free_udp_port()
    py = sys.executable
    clock = (["--lockstep", "--speedup", f"{DEFAULT_SPEEDUP:g}", "--lockstep-stats",
              str(out / LOCKSTEP_STATS)] if spec.speedup is None
             else ["--speedup", f"{spec.speedup:g}"])
    sitl_cmd = [py, "-m", "emplan_mav", "sitl", "--mission", str(spec.mission_path),
                "--scenario", spec.scenario, *clock,
                "--out", f"udp:127.0.0.1:{port}", "--duration", f"{spec.max_sim_s:g}",
                "--truth-log", str(out / "truth.csv"), "--stop-on-failsafe"]
    if spec.seed is not None:
        sitl_cmd += ["--seed", str(spec.seed)]
    if spec.autopilot != "ardupilot":
        sitl_cmd += ["--autopilot", spec.autopilot]
    if spec.flight_plan is not None:
        sitl_cmd += ["--flight-plan", str(spec.flight_plan)]
    daemon_cmd = [py, "-m", "emplan_mav", "run", "--connection", f"udpin:127.0.0.1:{port}",
                  "--mission", str(spec.daemon_mission_path or spec.mission_path),
                  "--state-dir", str(out / "state"),
                  "--socket", str(out / "control.sock"), "--tlog", str(out / "flight.tlog"),
                  "--policy", spec.policy, "--run-log", str(out / "run.csv"),
                  "--guidance", spec.guidance, "--exit-on-complete"]
    if spec.autopilot == "paparazzi":  # the daemon's profile, and the SITL's AC_ID
        daemon_cmd += ["--autopilot", "paparazzi",
                       "--vehicle-system-id", str(PAPARAZZI_SITL_AC_ID)]
    if spec.pack_id is not None and spec.logbook is not None:
        daemon_cmd += ["--pack-id", spec.pack_id]
        _logbook_in(spec.logbook, out / "state")
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    with (out / "daemon.log").open("wb") as dlog, (out / "sitl.log").open("wb") as slog:
        daemon = subprocess.Popen(daemon_cmd, stdout=dlog, stderr=subprocess.STDOUT, env=env)
        time.sleep(0.5)  # the daemon listens before the vehicle starts talking
        sitl = subprocess.Popen(sitl_cmd, stdout=slog, stderr=subprocess.STDOUT, env=env)
        wall_limit = STARTUP_S + WALL_MARGIN * spec.max_sim_s / max(spec.speedup or 0.0, 20.0)
        start = time.monotonic()
        last_progress = 0.0
        try:
            while daemon.poll() is None and sitl.poll() is None:
                if _STOP.is_set():  # SIGINT or SIGTERM: the flights fly in threads
                    raise KeyboardInterrupt
                if spec.parent_pid is not None and os.getppid() != spec.parent_pid:
                    raise ParentGoneError(f"the process that started it (pid "
                                          f"{spec.parent_pid}) has ended")
                if time.monotonic() - start > wall_limit:
                    log.error("flight timed out", extra={"policy": spec.policy})
                    break
                if show_progress and time.monotonic() - last_progress > 2.0:
                    line = _progress_line(out / "run.csv")
                    if line:
                        sys.stderr.write(f"  [{spec.policy:6s}] {line}\n")
                    last_progress = time.monotonic()
                time.sleep(0.2)
        finally:
            daemon_rc = _stop(daemon)
            sitl_rc = _stop(sitl)
            if spec.pack_id is not None and spec.logbook is not None:
                _logbook_out(out / "state", spec.logbook)
    return FlightLogs(policy=spec.policy, folder=out, daemon_rc=daemon_rc, sitl_rc=sitl_rc)


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("mission", nargs="?", type=Path, default=DEFAULT_MISSION,
                        help=f"mission file (default: {DEFAULT_MISSION})")
    parser.add_argument("--scenario", default=DEFAULT_SCENARIO,
                        help="scenario file or bundled name (default: default, with wind)")
    parser.add_argument("--out", type=Path, default=None, metavar="DIR",
                        help="run folder (default: runs/<mission>-<time>)")
    parser.add_argument("--speedup", type=float, default=None, metavar="X",
                        help="pace the SITL at X times real time instead of the default "
                             "lockstep (the SITL steps once the daemon has answered for "
                             "each tick, as fast as the two allow, and the flight does not "
                             "depend on the machine's load). Paced, the daemon follows as "
                             "long as it keeps up (at 10x about a quarter of a core; 0, as "
                             "fast as possible, it falls behind), and the report measures "
                             "how late its setpoints came")
    parser.add_argument("--seed", type=int, default=None, help="scenario seed override")
    parser.add_argument("--jobs", type=int, default=None, metavar="N",
                        help="fly N policies at once (default: all of them in lockstep, "
                             "one at a time with --speedup)")
    parser.add_argument("--baselines", default="static,greedy",
                        help="comma-separated baselines to fly besides the planner "
                             "(static, greedy, floor; empty for none)")
    parser.add_argument("--max-sim-s", type=float, default=None, metavar="S",
                        help="stop a flight after S simulated seconds (default: mission time "
                             "+ 50 %%)")
    parser.add_argument("--pack-measured", type=float, default=None, metavar="STD",
                        help="declare the pack to the daemon as measured to ±STD (a fraction, "
                             "e.g. 0.03 for a charger's discharge test): its true capacity "
                             "off by a seeded N(0, STD) draw (default: the mission's label)")
    parser.add_argument("--smart-battery", type=float, default=None, metavar="STD",
                        help="fly a smart battery whose gauge reports the pack measured the "
                             "same way over MAVLink (an autopilot firmware with "
                             "SMART_BATTERY_INFO, which mainline lacks), and a mission that "
                             "trusts it to ±STD")
    parser.add_argument("--current-scale-std", type=float, default=None, metavar="STD",
                        help="give the SITL's current sensor a scale error drawn from the "
                             "seed, N(0, STD) (a fraction, e.g. 0.03; default: the "
                             "scenario's own, none in the bundled ones)")
    parser.add_argument("--guidance", choices=GUIDANCE_MODES, default="roll",
                        help="the daemon's guidance: roll setpoints (default) or course "
                             "(GUIDED_CHANGE_HEADING, flown by the autopilot's heading "
                             "controller)")
    parser.add_argument("--autopilot", choices=("ardupilot", "paparazzi"), default="ardupilot",
                        help="the firmware the SITL speaks as (its --autopilot; "
                             "docs/paparazzi.md); with paparazzi the daemon is started with "
                             "its autopilot: paparazzi profile and the SITL's AC_ID 1")
    parser.add_argument("--flight-plan", type=Path, default=None, metavar="FILE",
                        help="with --autopilot paparazzi: the SITL's flight plan (default: "
                             "the bundled sim/flight_plans/<mission name>.yaml if there is "
                             "one, else the SITL's default plan)")
    parser.add_argument("--pack-id", metavar="ID", default=None,
                        help="the planner's flight flies this pack from --logbook (the pack "
                             "logbook, README 'Pack logbook'), copied into its state directory "
                             "and back; the baselines fly the label")
    parser.add_argument("--logbook", type=Path, default=None, metavar="FILE",
                        help="the pack logbook carried from flight to flight (with --pack-id; "
                             "created if missing)")
    parser.add_argument("--json", action="store_true", help="print summary.json on stdout")
    parser.add_argument("--parent-pid", type=int, default=None, metavar="PID",
                        help="stop the flight, as on SIGTERM, once process PID is no longer "
                             "this one's parent: a campaign that dies (SIGKILL) leaves no "
                             "run flying (emplan-mav campaign passes its own pid)")


def run(args: argparse.Namespace) -> int:
    from emplan_sim.cli import NO_JSBSIM, jsbsim_missing
    if jsbsim_missing():
        sys.stderr.write(f"error: {NO_JSBSIM}\n")
        return 2
    try:
        mission: Mission = load_mission(args.mission)
    except MissionError as exc:
        sys.stderr.write(f"error: {exc}\n")
        return 2
    from emplan_mav.core.mission.derived import summarize

    planned_s = summarize(mission).planned_duration_s
    max_sim = args.max_sim_s if args.max_sim_s is not None else 1.5 * planned_s + 300.0
    out_dir = args.out or Path("runs") / f"{mission.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    out_dir.mkdir(parents=True, exist_ok=True)
    try:
        lock = claim_run_folder(out_dir)
    except RunFolderError as exc:
        sys.stderr.write(f"error: {exc}\n")
        return 2
    # SIGINT and SIGTERM stop the run as Ctrl-C would, also where this process was started
    # with SIGINT ignored (a shell's background job, a campaign in one): the flight's
    # daemon and SITL are stopped on the way out (``fly``)
    _STOP.clear()
    handlers = {sig: signal.signal(sig, _interrupt) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        with lock:
            return _fly_all(args, mission, out_dir, max_sim)
    except KeyboardInterrupt:
        sys.stderr.write(f"emplan-mav sim: interrupted; {out_dir} holds the flight so far\n")
        return 130
    except ParentGoneError as exc:
        with contextlib.suppress(OSError):  # its stderr was most likely the parent's pipe
            sys.stderr.write(f"emplan-mav sim: stopped: {exc}; {out_dir} holds the flight "
                             "so far\n")
        return 1
    finally:
        for sig, handler in handlers.items():
            signal.signal(sig, handler)


def _interrupt(signum: int, frame: object) -> None:
    """The first SIGINT or SIGTERM stops the run; those after it are ignored, so that a
    second Ctrl-C cannot cut the stop of the flight's daemon and SITL short (``_stop``
    bounds it: each is SIGKILLed after 15 s at most)."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)
    _STOP.set()
    raise KeyboardInterrupt


#: set by the first SIGINT or SIGTERM: every flight in flight stops its daemon and SITL
_STOP = threading.Event()


class RunFolderError(Exception):
    """The run folder cannot be used: another run holds it, or an earlier run is in it."""


#: what an earlier run leaves in a run folder (per policy: its logs and the daemon's state)
_RUN_MARKERS = ("summary.json", "*/flight.tlog", "*/state")


def claim_run_folder(out_dir: Path) -> IO[str]:
    """Lock ``out_dir`` for this run (the returned open file holds the lock).

    Refused when another ``emplan-mav sim`` holds it (two runs in one folder interleave
    their logs) or when an earlier run is in it: its daemon checkpoint would be resumed by
    the new flight's daemon, which would then start with the earlier flight's energy drawn.
    """
    lock = (out_dir / ".lock").open("a+", encoding="utf-8")
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        lock.seek(0)
        holder = lock.read().strip() or "?"
        lock.close()
        raise RunFolderError(f"{out_dir}: in use by another run (pid {holder})") from None
    earlier = sorted(str(p.relative_to(out_dir)) for m in _RUN_MARKERS for p in out_dir.glob(m))
    if earlier:
        lock.close()
        raise RunFolderError(f"{out_dir}: holds an earlier run ({', '.join(earlier)}); "
                             "choose a new --out (its daemon would resume that checkpoint)")
    lock.seek(0)
    lock.truncate()
    lock.write(f"{os.getpid()}\n")
    lock.flush()
    return lock


def _fly_all(args: argparse.Namespace, mission: Mission, out_dir: Path,
             max_sim: float) -> int:
    try:
        scenario = flight_scenario(resolve_scenario(args.scenario), out_dir)
    except (OSError, ValueError, yaml.YAMLError) as exc:
        sys.stderr.write(f"error: {exc}\n")
        return 2
    declared: dict[str, Any] | None = None
    scale_error: float | None = None
    if args.current_scale_std is not None:
        if not 0.0 <= args.current_scale_std <= 0.06:
            sys.stderr.write("error: --current-scale-std expects a fraction in [0, 0.06]\n")
            return 2
        scale_error = current_scale_error(scenario, args.seed, args.current_scale_std)
    daemon_mission = None
    if args.pack_measured is not None and args.smart_battery is not None:
        sys.stderr.write("error: --pack-measured and --smart-battery are two ways to know "
                         "the pack; choose one\n")
        return 2
    measured = args.pack_measured if args.smart_battery is None else args.smart_battery
    if measured is not None:
        lo, hi = (CAPACITY_STD_FRACTION_RANGE if args.smart_battery is None
                  else SMART_CAPACITY_STD_FRACTION_RANGE)
        if not lo <= measured <= hi:
            flag = "--pack-measured" if args.smart_battery is None else "--smart-battery"
            sys.stderr.write(f"error: {flag} expects a fraction in [{lo:g}, {hi:g}]\n")
            return 2
        try:
            daemon_mission, declared = declared_mission(
                args.mission, mission, scenario, args.seed, std_fraction=measured,
                out_dir=out_dir, smart=args.smart_battery is not None)
        except (OSError, ValueError, MissionError) as exc:
            sys.stderr.write(f"error: {exc}\n")
            return 2
    baselines = [b for b in args.baselines.split(",") if b]
    for b in baselines:
        if b not in BASELINES:
            sys.stderr.write(f"error: unknown baseline {b!r} (expected one of "
                             f"{', '.join(BASELINES)})\n")
            return 2
    policies = [PRODUCT, *baselines]
    jobs = flight_jobs(args.jobs, args.speedup, len(policies))
    sys.stderr.write(f"emplan-mav sim: flying {mission.name} with {', '.join(policies)} "
                     f"(scenario {args.scenario}, up to {max_sim:.0f} s simulated, "
                     f"{clock_name(args.speedup)}, {jobs} at a time)\n")
    if (args.pack_id is None) != (args.logbook is None):
        sys.stderr.write("error: --pack-id and --logbook go together\n")
        return 2
    logbook = None if args.logbook is None else args.logbook.resolve()
    if logbook is not None:
        from emplan_mav.shell import logbook_file
        try:
            logbook_file.load(logbook)
        except logbook_file.LogbookFileError as exc:
            sys.stderr.write(f"error: {exc}\n")
            return 2
    flight_plan = getattr(args, "flight_plan", None)
    if flight_plan is not None and args.autopilot != "paparazzi":
        sys.stderr.write("error: --flight-plan needs --autopilot paparazzi\n")
        return 2
    if args.autopilot == "paparazzi" and flight_plan is None:
        flight_plan = flight_plan_for(mission.name)
    specs = [FlightSpec(policy, args.mission.resolve(), str(scenario), args.seed,
                        args.speedup, max_sim, out_dir, daemon_mission, args.parent_pid,
                        args.guidance,
                        pack_id=args.pack_id if policy == PRODUCT else None,
                        logbook=logbook if policy == PRODUCT else None,
                        autopilot=args.autopilot,
                        flight_plan=None if flight_plan is None else flight_plan.resolve())
             for policy in policies]
    with concurrent.futures.ThreadPoolExecutor(max_workers=jobs) as pool:
        flights = list(pool.map(lambda spec: fly(spec, show_progress=not args.json), specs))
    summary: dict[str, Any] = summarize_runs(mission, flights)
    summary["clock"] = clock_name(args.speedup)
    if args.speedup is None:
        summary["lockstep"] = {f.policy: lockstep_stats(f.folder) for f in flights}
    if declared is not None:
        summary["declared_pack"] = declared
    if scale_error is not None:
        summary["current_scale_error"] = scale_error
    if args.guidance != "roll":
        summary["guidance"] = args.guidance
    if args.autopilot != "ardupilot":
        summary["autopilot"] = args.autopilot
        if flight_plan is not None:
            summary["flight_plan"] = str(flight_plan)
    if logbook is not None:
        summary["pack"] = _pack_summary(args.pack_id, logbook)
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    report = write_report(mission, flights, summary, out_dir)
    if args.json:
        sys.stdout.write(json.dumps(summary) + "\n")
    else:
        sys.stdout.write(report.read_text(encoding="utf-8").split("\n## ", 1)[0] + "\n")
        sys.stdout.write(f"run folder: {out_dir}\n")
    ok = all(f.daemon_rc == 0 for f in flights[:1])
    return 0 if ok else 1

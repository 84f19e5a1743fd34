"""``emplan-mav sitl``: start the JSBSim SITL bridge (an ArduPlane-like vehicle on MAVLink)."""

from __future__ import annotations

import argparse
import csv
import json
import logging
import math
import signal
import sys
from dataclasses import replace
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING

from emplan_sim.faults import (
    BATTERY_KINDS,
    BatteryFault,
    Cut,
    FaultPlan,
    Flood,
    Reboot,
)
from emplan_sim.scenario import SCENARIO_DIR, Scenario, ScenarioError, load_scenario

if TYPE_CHECKING:
    from emplan_sim.bridge import Bridge

log = logging.getLogger(__name__)


def _parse_out(text: str) -> tuple[str, int]:
    kind, _, rest = text.partition(":")
    host, _, port = rest.rpartition(":")
    if kind != "udp" or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise argparse.ArgumentTypeError(f"expected udp:HOST:PORT, got {text!r}")
    return host, int(port)


def _prob(text: str) -> float:
    v = _finite(text)
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"expected a probability in [0, 1], got {text!r}")
    return v


def _finite(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(v) or v < 0:
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0, got {text!r}")
    return v


def _fields(text: str, n_min: int, n_max: int, what: str) -> list[str]:
    parts = text.split(":")
    if not n_min <= len(parts) <= n_max:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
    return parts


def _cut(text: str) -> Cut:
    at, dur = (_finite(x) for x in _fields(text, 2, 2, "AT_S:DURATION_S"))
    return Cut(at, dur)


def _battery(text: str) -> BatteryFault:
    parts = _fields(text, 3, 5, "KIND:AT_S:DURATION_S[:SPIKE_A[:EVERY_S]]")
    if parts[0] not in BATTERY_KINDS:
        raise argparse.ArgumentTypeError(f"battery fault kind: one of {', '.join(BATTERY_KINDS)}")
    spike_a = float(parts[3]) if len(parts) > 3 else 0.0
    if parts[0] == "spikes" and not spike_a:
        raise argparse.ArgumentTypeError("spikes:AT_S:DURATION_S:SPIKE_A[:EVERY_S]")
    every = _finite(parts[4]) if len(parts) > 4 else 1.0
    if every < 0.02:
        raise argparse.ArgumentTypeError("spike interval must be >= 0.02 s")
    return BatteryFault(parts[0], _finite(parts[1]), _finite(parts[2]), spike_a=spike_a,
                        spike_every_s=every)


def _reboot(text: str) -> Reboot:
    parts = _fields(text, 1, 3, "AT_S[:DOWN_S[:MODE]]")
    return Reboot(_finite(parts[0]), _finite(parts[1]) if len(parts) > 1 else 2.0,
                  parts[2].upper() if len(parts) > 2 else None)


def _flood(text: str) -> Flood:
    at, dur, rate = (_finite(x) for x in _fields(text, 3, 3, "AT_S:DURATION_S:RATE_HZ"))
    return Flood(at, dur, rate)


def with_fault_flags(scenario: Scenario, args: argparse.Namespace) -> Scenario:
    """The scenario's fault plan with the command-line fault flags applied on top."""
    f = scenario.faults
    link = f.link
    changes = {k: getattr(args, f"fault_{k}") for k in ("loss", "delay_ms", "duplicate",
                                                        "corrupt", "truncate")
               if getattr(args, f"fault_{k}", None) is not None}
    if changes:
        link = replace(link, **changes)
    plan = FaultPlan(
        seed=args.fault_seed if getattr(args, "fault_seed", None) is not None else f.seed,
        link=link,
        cuts=f.cuts + tuple(getattr(args, "fault_cut", None) or ()),
        battery=f.battery + tuple(getattr(args, "fault_battery", None) or ()),
        reboots=f.reboots + tuple(getattr(args, "fault_reboot", None) or ()),
        floods=f.floods + tuple(getattr(args, "fault_flood", None) or ()))
    return replace(scenario, faults=plan)


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--mission", metavar="FILE",
                        help="mission file (its compute-power table drives the payload)")
    parser.add_argument("--scenario", metavar="FILE", default=str(SCENARIO_DIR / "default.yaml"),
                        help="scenario YAML, or a bundled name: default, calm, windy")
    parser.add_argument("--autopilot", choices=("ardupilot", "paparazzi"), default="ardupilot",
                        help="the firmware the SITL speaks as: ArduPlane (default) or a "
                             "Paparazzi fixed-wing's mavlink module flying its own GVF "
                             "(docs/paparazzi.md)")
    parser.add_argument("--flight-plan", type=Path, metavar="FILE",
                        help="with --autopilot paparazzi: the flight plan YAML (default: "
                             "block 0 standby, block 1 survey; sim/paparazzi_nav.py)")
    parser.add_argument("--speedup", type=float, default=1.0, metavar="X",
                        help="simulated seconds per wall second; 0 = as fast as possible")
    link = parser.add_mutually_exclusive_group()
    link.add_argument("--out", type=_parse_out, default=("127.0.0.1", 14550),
                      metavar="udp:HOST:PORT",
                      help="send MAVLink to this UDP port (replies come back to our socket)")
    link.add_argument("--tcp", type=int, metavar="PORT", help="serve MAVLink on a TCP port")
    parser.add_argument("--lockstep", action="store_true",
                        help="step only once the companion has answered TIMESYNC for the "
                             "ticks so far (its daemon does); --speedup then paces only a "
                             "stretch where it stays silent for --lockstep-timeout")
    parser.add_argument("--lockstep-timeout", type=float, default=5.0, metavar="S",
                        help="wall seconds of a silent companion before running free "
                             "(default 5)")
    parser.add_argument("--lockstep-max-speedup", type=float, default=None, metavar="X",
                        help="in lockstep, step at most X times real time (default: as fast "
                             "as the SITL and its companion allow)")
    parser.add_argument("--lockstep-stats", type=Path, metavar="JSON",
                        help="write the lockstep's counters (syncs, timeouts, ...) here")
    parser.add_argument("--duration", type=float, metavar="S",
                        help="stop after S simulated seconds (default: run until interrupted)")
    parser.add_argument("--seed", type=int, help="override the scenario's seed")
    parser.add_argument("--truth-log", metavar="CSV",
                        help="write the simulator's ground truth (1 Hz sim time) to this CSV")
    parser.add_argument("--stop-on-failsafe", action="store_true",
                        help="stop when the battery failsafe triggers (RTL)")
    sig = parser.add_mutually_exclusive_group()
    sig.add_argument("--signing-key-file", type=Path, metavar="FILE",
                     help="MAVLink 2 signing key (32 raw bytes or 64 hex digits): sign every "
                          "frame and ignore frames not signed with it")
    sig.add_argument("--signing-passphrase", metavar="TEXT",
                     help="signing key = SHA-256 of the passphrase (as MAVProxy)")
    fl = parser.add_argument_group(
        "fault injection (simulated time; added to the scenario's faults: section)")
    fl.add_argument("--fault-loss", type=_prob, metavar="P", help="lose each frame with P")
    fl.add_argument("--fault-delay-ms", type=_finite, metavar="MS", help="delay every datagram")
    fl.add_argument("--fault-duplicate", type=_prob, metavar="P", help="send a frame twice")
    fl.add_argument("--fault-corrupt", type=_prob, metavar="P", help="flip a bit in a frame")
    fl.add_argument("--fault-truncate", type=_prob, metavar="P", help="cut a frame short")
    fl.add_argument("--fault-cut", type=_cut, action="append", metavar="AT_S:DURATION_S",
                    help="cut the link both ways (repeatable)")
    fl.add_argument("--fault-battery", type=_battery, action="append",
                    metavar="KIND:AT_S:DUR_S[:SPIKE_A[:EVERY_S]]",
                    help=f"battery sensor fault, KIND one of {', '.join(BATTERY_KINDS)}")
    fl.add_argument("--fault-reboot", type=_reboot, action="append",
                    metavar="AT_S[:DOWN_S[:MODE]]", help="reboot the autopilot")
    fl.add_argument("--fault-flood", type=_flood, action="append",
                    metavar="AT_S:DURATION_S:RATE_HZ", help="flood the link with extra frames")
    fl.add_argument("--fault-seed", type=int, metavar="N",
                    help="seed of the fault draws (default: the scenario's)")
    fl.add_argument("--fault-stats", type=Path, metavar="JSON",
                    help="write the counts of injected faults here when the run ends")


#: what to say when the SITL's flight model is not installed (the board's install leaves it out)
NO_JSBSIM = ("the SITL needs JSBSim, which the aircraft's install leaves out: "
             "pip install -c constraints.txt '.[sim]' (or emplan-mav[sim])")


def jsbsim_missing() -> bool:
    import importlib.util
    return importlib.util.find_spec("jsbsim") is None


def run(args: argparse.Namespace) -> int:
    if jsbsim_missing():
        sys.stderr.write(f"emplan-mav sitl: {NO_JSBSIM}\n")
        return 2
    from emplan_sim.bridge import Bridge
    from emplan_sim.fdm import FdmError
    from emplan_sim.lockstep import LockstepError
    from emplan_sim.mavlink_endpoint import TcpServer, Transport, UdpOut

    try:
        scenario = load_scenario(args.scenario)
    except ScenarioError as exc:
        sys.stderr.write(f"emplan-mav sitl: {exc}\n")
        return 2
    if args.seed is not None:
        scenario = replace(scenario, seed=args.seed)
    scenario = with_fault_flags(scenario, args)
    for r in scenario.faults.reboots:
        if r.mode is not None and r.mode not in ap_modes():
            sys.stderr.write(f"emplan-mav sitl: unknown reboot mode {r.mode!r}\n")
            return 2
    signing_key: bytes | None = None
    if getattr(args, "signing_key_file", None) is not None:
        try:
            signing_key = _load_key_file(args.signing_key_file)
        except (OSError, ValueError) as exc:
            sys.stderr.write(f"emplan-mav sitl: {exc}\n")
            return 2
    elif getattr(args, "signing_passphrase", None) is not None:
        import hashlib
        signing_key = hashlib.sha256(args.signing_passphrase.encode("utf-8")).digest()
    qos_params = power_table = None
    cutoff_v: float | None = None
    if args.mission is not None:
        from emplan_mav.core.mission import MissionError
        from emplan_sim.mission import (
            load_mission_file,
            payload_from_mission,
            scenario_with_mission,
        )
        try:
            mission = load_mission_file(args.mission)
        except MissionError as exc:
            sys.stderr.write(f"emplan-mav sitl: {exc}\n")
            return 2
        except OSError as exc:
            sys.stderr.write(f"emplan-mav sitl: {args.mission}: {exc.strerror or exc}\n")
            return 2
        scenario = scenario_with_mission(scenario, mission)
        qos_params, power_table = payload_from_mission(mission)
        cutoff_v = mission.battery.cutoff_v
    if args.speedup < 0:
        sys.stderr.write("emplan-mav sitl: --speedup must be >= 0\n")
        return 2
    if args.lockstep and not (args.speedup > 0 and args.lockstep_timeout > 0
                              and (args.lockstep_max_speedup or 1.0) > 0):
        sys.stderr.write("emplan-mav sitl: --lockstep needs --speedup > 0 (the pace while "
                         "the companion is silent) and --lockstep-timeout > 0\n")
        return 2
    paparazzi = getattr(args, "autopilot", "ardupilot") == "paparazzi"
    plan = None
    if paparazzi:
        from emplan_sim.paparazzi_nav import DEFAULT_FLIGHT_PLAN, load_flight_plan
        if signing_key is not None:
            sys.stderr.write("emplan-mav sitl: the Paparazzi profile does not sign (its "
                             "module's signing is not modelled)\n")
            return 2
        plan = DEFAULT_FLIGHT_PLAN
        if args.flight_plan is not None:
            try:
                plan = load_flight_plan(args.flight_plan)
            except (OSError, ValueError, KeyError, TypeError) as exc:
                sys.stderr.write(f"emplan-mav sitl: {args.flight_plan}: {exc}\n")
                return 2
    elif getattr(args, "flight_plan", None) is not None:
        sys.stderr.write("emplan-mav sitl: --flight-plan needs --autopilot paparazzi\n")
        return 2
    transport: Transport
    if args.tcp is not None:
        server = TcpServer(args.tcp)
        transport = server
        where = f"tcp:127.0.0.1:{server.local_port}"
    else:
        host, port = args.out
        transport = UdpOut(host, port)
        where = f"udp:{host}:{port}"
    stop = {"flag": False}

    def _stop(signum: int, frame: FrameType | None) -> None:
        del signum, frame
        stop["flag"] = True

    old = signal.signal(signal.SIGINT, _stop)
    old_term = signal.signal(signal.SIGTERM, _stop)
    truth_file = None
    made: list[Bridge] = []
    try:
        if paparazzi:
            from emplan_sim.paparazzi_bridge import PaparazziBridge
            assert plan is not None
            bridge: Bridge = PaparazziBridge(scenario, transport, flight_plan=plan,
                                             power_table=power_table,
                                             qos_params=qos_params, cutoff_v=cutoff_v)
        else:
            bridge = Bridge(scenario, transport, power_table=power_table,
                            qos_params=qos_params, signing_key=signing_key, cutoff_v=cutoff_v)
        made.append(bridge)
        if args.lockstep:
            bridge.use_lockstep(timeout_s=args.lockstep_timeout, free_speedup=args.speedup,
                                max_speedup=args.lockstep_max_speedup)
        clock = "lockstep" if args.lockstep else f"speed-up {args.speedup:g}"
        log.info("sitl_started", extra={"link": where, "scenario": scenario.name,
                                           "seed": scenario.seed, "speedup": args.speedup,
                                           "lockstep": args.lockstep,
                                           "autopilot": getattr(args, "autopilot",
                                                                "ardupilot")})
        as_what = " as Paparazzi" if paparazzi else ""
        sys.stderr.write(f"emplan-mav sitl: scenario {scenario.name}, seed {scenario.seed}, "
                         f"MAVLink on {where}{as_what}, {clock}\n")
        every = None
        if args.truth_log is not None:
            truth_file = open(args.truth_log, "w", newline="", encoding="utf-8")  # noqa: SIM115
            fields = list(bridge.truth_row())
            writer = csv.DictWriter(truth_file, fieldnames=fields)
            writer.writeheader()

            def log_truth(b: Bridge) -> None:
                writer.writerow(b.truth_row())
                assert truth_file is not None
                truth_file.flush()

            every = (1.0, log_truth)

        def should_stop() -> bool:
            return stop["flag"] or bridge.crashed or (args.stop_on_failsafe and bridge.failsafe)

        bridge.run(args.duration, args.speedup, should_stop, every)
        if bridge.crashed:
            sys.stderr.write(f"emplan-mav sitl: the aircraft hit the ground at "
                             f"t = {bridge.t_s:.1f} s\n")
            return 1
        if bridge.failsafe:
            sys.stderr.write(f"emplan-mav sitl: battery failsafe (RTL) at t = "
                             f"{bridge.t_s:.1f} s\n")
    except (FdmError, LockstepError) as exc:
        sys.stderr.write(f"emplan-mav sitl: {exc}\n")
        return 1
    finally:
        _write_lockstep_stats(args, made[0] if made else None)
        signal.signal(signal.SIGINT, old)
        signal.signal(signal.SIGTERM, old_term)
        transport.close()
        _write_fault_stats(args, made[0] if made else None)
        if truth_file is not None:
            truth_file.close()
    return 0


def ap_modes() -> tuple[str, ...]:
    from emplan_sim.autopilot import PlaneMode
    return tuple(PlaneMode.__members__)


def _write_lockstep_stats(args: argparse.Namespace, bridge: Bridge | None) -> None:
    path = args.lockstep_stats
    if path is None or bridge is None or bridge.lockstep is None:
        return
    body = {"t_s": bridge.t_s, **bridge.lockstep.stats.as_dict()}
    try:
        Path(path).write_text(json.dumps(body, sort_keys=True) + "\n", encoding="utf-8")
    except OSError as exc:
        sys.stderr.write(f"emplan-mav sitl: {path}: {exc}\n")


def _write_fault_stats(args: argparse.Namespace, bridge: object) -> None:
    path = getattr(args, "fault_stats", None)
    faults = getattr(bridge, "faults", None)
    if path is None:
        return
    stats = {} if faults is None else faults.stats.as_dict()
    endpoint = getattr(bridge, "endpoint", None)
    body = {"t_s": getattr(bridge, "t_s", 0.0), "faults": stats,
            "total": 0 if faults is None else faults.stats.total,
            "vehicle_received": getattr(endpoint, "received", 0),
            "vehicle_rejected": getattr(endpoint, "rejected", 0)}
    try:
        Path(path).write_text(json.dumps(body, sort_keys=True) + "\n", encoding="utf-8")
    except OSError as exc:
        sys.stderr.write(f"emplan-mav sitl: {path}: {exc}\n")


def _load_key_file(path: Path) -> bytes:
    """32 raw bytes or 64 hex digits, readable by its owner only (as the daemon requires)."""
    import stat
    mode = path.stat().st_mode
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise ValueError(f"{path}: signing key must be readable only by its owner")
    data = path.read_bytes()
    if len(data) == 32:
        return data
    try:
        key = bytes.fromhex(data.strip().decode("ascii"))
    except (UnicodeDecodeError, ValueError):
        key = b""
    if len(key) != 32:
        raise ValueError(f"{path}: signing key must be 32 raw bytes or 64 hex digits")
    return key

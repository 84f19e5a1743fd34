"""``emplan-mav sitl``: start the JSBSim SITL bridge (an ArduPlane-like vehicle on MAVLink)."""

from __future__ import annotations

import argparse
import csv
import logging
import signal
import sys
from dataclasses import replace
from types import FrameType

from emplan_sim.scenario import SCENARIO_DIR, ScenarioError, load_scenario

log = logging.getLogger(__name__)


def _parse_out(text: str) -> tuple[str, int]:
    kind, _, rest = text.partition(":")
    host, _, port = rest.rpartition(":")
    if kind != "udp" or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise argparse.ArgumentTypeError(f"expected udp:HOST:PORT, got {text!r}")
    return host, int(port)


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--mission", metavar="FILE",
                        help="mission file (its compute-power table drives the payload)")
    parser.add_argument("--scenario", metavar="FILE", default=str(SCENARIO_DIR / "default.yaml"),
                        help="scenario YAML, or a bundled name: default, calm, windy")
    parser.add_argument("--speedup", type=float, default=1.0, metavar="X",
                        help="simulated seconds per wall second; 0 = as fast as possible")
    link = parser.add_mutually_exclusive_group()
    link.add_argument("--out", type=_parse_out, default=("127.0.0.1", 14550),
                      metavar="udp:HOST:PORT",
                      help="send MAVLink to this UDP port (replies come back to our socket)")
    link.add_argument("--tcp", type=int, metavar="PORT", help="serve MAVLink on a TCP port")
    parser.add_argument("--duration", type=float, metavar="S",
                        help="stop after S simulated seconds (default: run until interrupted)")
    parser.add_argument("--seed", type=int, help="override the scenario's seed")
    parser.add_argument("--truth-log", metavar="CSV",
                        help="write the simulator's ground truth (1 Hz sim time) to this CSV")
    parser.add_argument("--stop-on-failsafe", action="store_true",
                        help="stop when the battery failsafe triggers (RTL)")


def run(args: argparse.Namespace) -> int:
    from emplan_sim.bridge import Bridge
    from emplan_sim.fdm import FdmError
    from emplan_sim.mavlink_endpoint import TcpServer, Transport, UdpOut

    try:
        scenario = load_scenario(args.scenario)
    except ScenarioError as exc:
        sys.stderr.write(f"emplan-mav sitl: {exc}\n")
        return 2
    if args.seed is not None:
        scenario = replace(scenario, seed=args.seed)
    qos_params = power_table = None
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
    if args.speedup < 0:
        sys.stderr.write("emplan-mav sitl: --speedup must be >= 0\n")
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
    try:
        bridge = Bridge(scenario, transport, power_table=power_table, qos_params=qos_params)
        log.info("sitl_started", extra={"link": where, "scenario": scenario.name,
                                           "seed": scenario.seed, "speedup": args.speedup})
        sys.stderr.write(f"emplan-mav sitl: scenario {scenario.name}, seed {scenario.seed}, "
                         f"MAVLink on {where}, speed-up {args.speedup:g}\n")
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
    except FdmError as exc:
        sys.stderr.write(f"emplan-mav sitl: {exc}\n")
        return 1
    finally:
        signal.signal(signal.SIGINT, old)
        signal.signal(signal.SIGTERM, old_term)
        transport.close()
        if truth_file is not None:
            truth_file.close()
    return 0

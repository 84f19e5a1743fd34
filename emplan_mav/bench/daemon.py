"""``emplan-mav bench daemon``: the daemon's CPU per second of flight and setpoint latency.

The SITL bridge and the daemon run as separate processes over loopback UDP, the SITL at a
speed-up. CPU is read from ``/proc/PID/stat`` (utime + stime of the daemon process) and
normalised per *simulated* second, so it is the share of one core the daemon would use
in real time (a figure of 2 % is 20 ms of CPU per second of flight). The three flights run
one after the other in one bench run, so they share the host's load; each is ``windows``
windows of ``window_sim_s`` simulated seconds after 10 s of warm-up. Cases:

* ``cpu-percent`` — guidance on (vehicle in GUIDED, 25 Hz roll stream, planner, sinks);
  baseline ``cpu-percent-idle``: the same daemon, vehicle in LOITER (telemetry decoded and
  estimated, nothing commanded). ``ratio_to_baseline`` = idle / guided.
* ``cpu-percent-idle``; baseline ``cpu-percent-decode``: the decoding floor
  (:mod:`emplan_mav.bench.floor`), a process with the daemon's link, codec and decoder only,
  asking for the daemon's streams, flown against the same SITL. ``ratio_to_baseline`` =
  floor / idle.
* ``setpoint-latency`` — from the moment the reader takes a position datagram off the
  link to the SET_ATTITUDE_TARGET it causes being handed to the socket (the daemon's own
  perf_counter ring, read over the control socket); baseline ``decode-position``: the raw
  cost of codec + decoder for one GLOBAL_POSITION_INT datagram, measured in this process.
"""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from emplan_mav.bench import Case, case_from_samples, time_calls
from emplan_mav.lab.simrun import free_udp_port, resolve_scenario

#: the example mission, relative to the repository root (run the bench from there)
MISSION = Path("missions") / "agriculture.yaml"
SPEEDUP = 5.0

_SITL = ("import argparse, sys\nfrom emplan_sim import cli\np = argparse.ArgumentParser()\n"
         "cli.configure(p)\nsys.exit(cli.run(p.parse_args(sys.argv[1:])))\n")


def sitl_mission_text(name: str = "sitl-survey", reserve: float = 0.20,
                      survey_s: float = 900.0, *, source: Path = MISSION) -> str:
    """``missions/agriculture.yaml`` moved over the SITL's field, with the SITL payload's
    parameter (QOS_RATE 0..4 on component 100)."""
    s = source.read_text()
    s = s.replace("name: agriculture-survey", f"name: {name}")
    s = s.replace("origin: {lat_deg: 55.4720, lon_deg: 10.3250, alt_amsl_m: 20.0}",
                  "origin: {lat_deg: 55.4700, lon_deg: 10.3300, alt_amsl_m: 20.0}")
    s = s.replace("{name: fps, param_id: DET_FPS, unit: Hz, integer: true, min: 2, max: 10, "
                  "step: 1}",
                  "{name: rate, param_id: QOS_RATE, unit: Hz, integer: true, min: 0, max: 4, "
                  "step: 1}")
    s = s.replace("axes: [[2, 4, 6, 8, 10]]", "axes: [[0, 1, 2, 3, 4]]")
    s = s.replace("power_w: [4.80, 5.90, 7.10, 8.40, 9.80]",
                  "power_w: [5.0, 7.0, 9.0, 11.0, 13.0]")
    s = s.replace("detector.fps: [2, 4]", "detector.rate: [0, 2]")
    s = s.replace("detector.fps", "detector.rate")
    s = s.replace("end: {duration_s: 1800}", f"end: {{duration_s: {survey_s:g}}}")
    s = s.replace("reserve_fraction: 0.20", f"reserve_fraction: {reserve:.2f}")
    if "QOS_RATE" not in s or f"name: {name}" not in s:
        raise RuntimeError("missions/agriculture.yaml changed: update sitl_mission_text")
    return s


def child_env() -> dict[str, str]:
    return {**os.environ, "PYTHONUNBUFFERED": "1"}


def process_cpu_s(pid: int) -> float:
    """The CPU time process ``pid`` has used so far, user and system, in s (Linux)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    ticks = int(fields[11]) + int(fields[12])  # utime, stime (fields 14, 15)
    return ticks / os.sysconf("SC_CLK_TCK")


def _status(sock: Path) -> dict[str, Any]:
    from emplan_mav.shell.control import request

    answer = request(sock, {"cmd": "status"}, timeout_s=10)
    st: dict[str, Any] = answer["status"]
    return st


def _fly(mode: str, windows: int, window_sim_s: float, *,
         floor: bool = False) -> tuple[np.ndarray, dict[str, Any]]:
    """CPU % per window of simulated time, and the last status (``{}`` for the floor, whose
    vehicle time is read from the file it writes)."""
    with tempfile.TemporaryDirectory(prefix="emplan-bench-") as tmp:
        root = Path(tmp)
        (root / "mission.yaml").write_text(sitl_mission_text())
        scenario = resolve_scenario("default").read_text()
        (root / "scenario.yaml").write_text(
            scenario.replace("initial_mode: LOITER", f"initial_mode: {mode}"))
        port = free_udp_port()
        (root / "daemon.yaml").write_text(
            f"connection: udpin:127.0.0.1:{port}\nmission: mission.yaml\nstate_dir: state\n")
        sock = root / "state" / "control.sock"
        clock_file = root / "floor-clock.txt"
        cmd = ([sys.executable, "-m", "emplan_mav.bench.floor", f"udpin:127.0.0.1:{port}",
                str(clock_file)] if floor else
               [sys.executable, "-m", "emplan_mav.shell.daemon", "--config",
                str(root / "daemon.yaml")])

        def vehicle_t_s() -> float:
            if floor:
                return float(clock_file.read_text() or "0")
            return float(_status(sock)["t_s"])

        daemon = subprocess.Popen(cmd, stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL, env=child_env(), cwd=root)
        sitl = subprocess.Popen(
            [sys.executable, "-c", _SITL, "--scenario", str(root / "scenario.yaml"),
             "--speedup", str(SPEEDUP), "--duration", "100000", "--out",
             f"udp:127.0.0.1:{port}"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            env=child_env(), cwd=root)
        try:
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline:  # warm up: 10 s of flight
                time.sleep(0.2)
                try:
                    t = vehicle_t_s()
                except (OSError, ValueError):
                    continue
                if t > 10.0:
                    break
            else:
                raise RuntimeError("the daemon never saw 10 s of flight")
            out = []
            for _ in range(windows):
                c0, t0 = process_cpu_s(daemon.pid), vehicle_t_s()
                time.sleep(window_sim_s / SPEEDUP)
                c1, t1 = process_cpu_s(daemon.pid), vehicle_t_s()
                out.append(100.0 * (c1 - c0) / max(t1 - t0, 1e-9))
            return np.array(out), ({} if floor else _status(sock))
        finally:
            for p in (daemon, sitl):
                p.send_signal(signal.SIGTERM)
            for p in (daemon, sitl):
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()


def _decode_baseline() -> np.ndarray:
    from emplan_mav.shell.link.codec import Codec
    from emplan_mav.shell.link.decode import Decoder

    tx = Codec(system_id=1, component_id=1)
    rx = Codec(system_id=1, datagram=True)
    dec = Decoder(vehicle_system_id=1)
    frame = tx.encode_message("GLOBAL_POSITION_INT", time_boot_ms=1000, lat=554700000,
                              lon=103300000, alt=100000, relative_alt=80000, vx=1600, vy=0,
                              vz=0, hdg=9000)

    def once() -> None:
        for m in rx.feed(frame):
            dec.decode(m)

    return time_calls(once, 2000, unit_scale=1e3)


def run(quick: bool) -> list[Case]:
    windows, window_s = (3, 10.0) if quick else (6, 20.0)
    floor, _ = _fly("LOITER", windows, window_s, floor=True)
    floor_case = case_from_samples(
        "cpu-percent-decode", "%", floor,
        note="the decoding floor: link, codec and decoder only, the daemon's streams")
    idle, _ = _fly("LOITER", windows, window_s)
    idle_case = case_from_samples("cpu-percent-idle", "%", idle, baseline=floor_case,
                                  note="vehicle in LOITER: decoding and estimation only")
    guided, st = _fly("GUIDED", windows, window_s)
    if not st.get("guiding"):
        raise RuntimeError("the daemon was not guiding during the measurement")
    cpu = case_from_samples("cpu-percent", "%", guided,
                            note=f"GUIDED, 25 Hz roll stream; SITL at {SPEEDUP:g}x, % of one "
                                 "core per simulated second")
    cpu = dataclasses.replace(cpu, baseline=idle_case.name,
                              ratio_to_baseline=idle_case.p50 / cpu.p50 if cpu.p50 > 0 else None)
    base = case_from_samples("decode-position", "ms", _decode_baseline(),
                             note="codec + decoder of one GLOBAL_POSITION_INT datagram")
    lat = st.get("setpoint_latency_ms")
    if lat is None:
        raise RuntimeError("the daemon reported no setpoint latency")
    latency = Case(name="setpoint-latency", unit="ms", p50=float(lat["p50"]),
                   p99=float(lat["p99"]), baseline=base.name,
                   ratio_to_baseline=base.p50 / float(lat["p50"]) if lat["p50"] > 0 else None,
                   samples=int(lat["n"]),
                   note="position datagram taken off the link → setpoint handed to the socket")
    return [cpu, idle_case, floor_case, latency, base]


__all__ = ["free_udp_port", "run", "sitl_mission_text"]

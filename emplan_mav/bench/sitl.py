"""``emplan-mav bench sitl``: real-time factor of the SITL bridge, alone and in closed loop.

Case ``realtime-factor`` (unit ``x``, simulated seconds per wall second): the whole bridge
(JSBSim, inner loops, battery, payload) with the MAVLink endpoint streaming at its default
rates to a loopback UDP port.  Baseline ``fdm-only``: JSBSim stepped alone at the same rate,
measured in the same process.  ``ratio_to_baseline`` = case / baseline (the share of the bare
FDM speed that the full bridge keeps; ≤ 1).

Case ``closed-loop-realtime-factor`` (unit ``x``): one whole flight of
``missions/agriculture-short.yaml`` (the first 120 s with ``--quick``) by ``emplan-mav sim
--baselines ''``, the daemon and the SITL as two processes in lockstep over loopback UDP:
vehicle seconds flown per wall second of the command, start-up included. Its baseline is
``realtime-factor`` (the bridge alone, this run): the ratio is the share of the SITL's own
speed that the closed loop keeps.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from emplan_mav.bench import Case


def _chunk_rate(fn_step: object, sim_s: float, repeats: int) -> np.ndarray:
    out = np.empty(repeats)
    for i in range(repeats):
        t0 = time.perf_counter()
        fn_step()  # type: ignore[operator]
        out[i] = sim_s / (time.perf_counter() - t0)
    return out


def run(quick: bool) -> list[Case]:
    from emplan_sim.bridge import FDM_RATE_HZ, Bridge
    from emplan_sim.fdm import InitialCondition, JsbsimFdm
    from emplan_sim.mavlink_endpoint import UdpOut
    from emplan_sim.scenario import SCENARIO_DIR, load_scenario

    chunk_s = 5.0
    repeats = 4 if quick else 12
    scenario = load_scenario(SCENARIO_DIR / "default.yaml")

    fdm = JsbsimFdm(dt_s=1.0 / FDM_RATE_HZ)
    st = scenario.start
    fdm.initialise(InitialCondition(st.lat_deg, st.lon_deg, st.ground_amsl_m + st.alt_agl_m,
                                    st.ground_amsl_m, st.airspeed_mps, 0.0, 0.048))
    fdm.set_controls(0.0, 0.0, 0.45)
    n = int(chunk_s * FDM_RATE_HZ)

    def fdm_chunk() -> None:
        fdm.step(n)
        fdm.state()

    base = _chunk_rate(fdm_chunk, chunk_s, repeats)
    baseline = Case(name="fdm-only", unit="x", p50=float(np.percentile(base, 50)),
                    p99=float(np.percentile(base, 1)), samples=int(base.size),
                    note="JSBSim alone at 200 Hz; p99 column is the slowest 1 %")

    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)  # hold a chunk's datagrams
    sink.bind(("127.0.0.1", 0))
    sink.setblocking(False)
    transport = UdpOut("127.0.0.1", int(sink.getsockname()[1]))
    bridge = Bridge(scenario, transport)
    received = [0]

    def bridge_chunk() -> None:
        bridge.run_for(chunk_s)
        while True:
            try:
                received[0] += len(sink.recv(65536))
            except BlockingIOError:
                return

    bridge_chunk()  # warm-up
    rates = _chunk_rate(bridge_chunk, chunk_s, repeats)
    transport.close()
    sink.close()
    p50 = float(np.percentile(rates, 50))
    case = Case(name="realtime-factor", unit="x", p50=p50,
                p99=float(np.percentile(rates, 1)), baseline=baseline.name,
                ratio_to_baseline=p50 / baseline.p50 if baseline.p50 > 0 else None,
                samples=int(rates.size),
                note=f"full bridge, MAVLink streaming to loopback UDP ({received[0]} bytes "
                     "received); target >= 50x; p99 column is the slowest 1 %")
    return [baseline, case, closed_loop(case, quick)]


CLOSED_LOOP_MISSION = Path("missions/agriculture-short.yaml")


def closed_loop(bridge_alone: Case, quick: bool) -> Case:
    """The closed-loop case (module docstring); run from the repository root."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        cmd = [sys.executable, "-m", "emplan_mav", "sim", str(CLOSED_LOOP_MISSION),
               "--baselines", "", "--out", str(out), "--json",
               *(["--max-sim-s", "120"] if quick else [])]
        t0 = time.perf_counter()
        r = subprocess.run(cmd, capture_output=True, text=True, check=False)
        wall_s = time.perf_counter() - t0
        if r.returncode != 0:
            raise RuntimeError(f"closed-loop flight failed: {r.stderr[-2000:]}")
        summary = json.loads(r.stdout)
    stats = (summary.get("lockstep") or {}).get("mpc") or {}
    flown_s = float(stats.get("t_s", 0.0))
    rate = flown_s / wall_s
    return Case(name="closed-loop-realtime-factor", unit="x", p50=rate, p99=rate,
                baseline=bridge_alone.name,
                ratio_to_baseline=rate / bridge_alone.p50 if bridge_alone.p50 > 0 else None,
                samples=1,
                note=f"{flown_s:.0f} s of {CLOSED_LOOP_MISSION.name} by emplan-mav sim in "
                     f"lockstep, {wall_s:.1f} s wall with start-up; lockstep timeouts "
                     f"{stats.get('timeouts')}; target >= 50x")

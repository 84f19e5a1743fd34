"""Lockstep: the SITL steps once the daemon has answered TIMESYNC for the ticks so far.

Units first (the daemon's quiescence, the TIMESYNC bytes both ways, the SITL's wait with a
companion that stops answering), then the property it is for: a flight flown twice with the
same seed, the second with every core busy, gives the same figures
(docs/architecture.md, "Lockstep"; docs/ardupilot.md row "TIMESYNC").
"""

from __future__ import annotations

import asyncio
import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from pymavlink import mavutil

from emplan_mav.shell.daemon import Ticker, VehicleTimer
from emplan_mav.shell.link.codec import Codec
from emplan_mav.shell.link.decode import Decoder, TimesyncRequest
from emplan_sim.bridge import Bridge
from emplan_sim.mavlink_endpoint import UdpOut
from emplan_sim.scenario import load_scenario

REPO = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------ the daemon's side


def test_a_woken_task_keeps_the_daemon_unsettled_until_it_waits_again() -> None:
    """A guidance-like task: woken by the clock, it works (here: awaits a future that
    stands for a solve) and waits again; ``settled`` returns only after that."""
    async def body() -> list[str]:
        timer = VehicleTimer()
        q = timer.quiescence
        work: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        seen: list[str] = []

        async def task() -> None:
            ticker = Ticker(timer, 0.04)
            while True:
                t = await ticker.tick()
                seen.append(f"tick {t:.2f}")
                if t >= 0.04:
                    await work  # a solve in a thread, say: not a wait on the clock
                    seen.append("worked")

        runner = asyncio.create_task(task())
        await asyncio.sleep(0)
        assert q.busy == 0  # waiting for the first vehicle time
        timer.advance(0.0)
        await q.settled()
        assert seen == ["tick 0.00"]
        timer.advance(0.04)
        assert q.busy == 1  # marked at the wake-up, before the task has even run
        settled = asyncio.create_task(q.settled())
        for _ in range(5):
            await asyncio.sleep(0)
        assert not settled.done(), "settled while the woken task was still at work"
        work.set_result(None)
        await asyncio.wait_for(settled, 1.0)
        assert q.busy == 0
        runner.cancel()
        return seen

    assert asyncio.run(body()) == ["tick 0.00", "tick 0.04", "worked"]


def test_a_task_that_ends_while_busy_does_not_hold_the_daemon() -> None:
    async def body() -> None:
        timer = VehicleTimer()

        async def once() -> None:
            await timer.until(1.0)
            raise RuntimeError("a bug")

        t = asyncio.create_task(once())
        await asyncio.sleep(0)
        timer.advance(1.0)
        with pytest.raises(RuntimeError):
            await t
        await asyncio.wait_for(timer.quiescence.settled(), 1.0)

    asyncio.run(body())


def test_timesync_requests_are_decoded_and_answers_encoded() -> None:
    """ArduPilot's ``GCS_MAVLINK::send_timesync``: tc1 0, ts1 its time in ns + sysid."""
    vehicle = Codec(system_id=1, component_id=1)
    daemon = Codec(system_id=1, component_id=191)
    dec = Decoder(vehicle_system_id=1)
    items = [it for m in daemon.feed(vehicle.timesync(0, 6_320_000_001))
             for it in dec.decode(m)]
    assert items == [TimesyncRequest(0.0, 6_320_000_001)]
    # an answer (tc1 != 0) is not a request
    assert [it for m in daemon.feed(vehicle.timesync(5, 6_320_000_001))
            for it in dec.decode(m)] == []
    # another component's TIMESYNC is not the autopilot's
    other = Codec(system_id=1, component_id=100)
    assert [it for m in daemon.feed(other.timesync(0, 7)) for it in dec.decode(m)] == []


# ------------------------------------------------------------------ the SITL's side


class Companion:
    """A companion that answers the SITL's TIMESYNC requests while ``answering``."""

    def __init__(self) -> None:
        self.conn = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=1,
                                               source_component=191,
                                               dialect="ardupilotmega")
        self.port = int(self.conn.port.getsockname()[1])
        self.answering = threading.Event()
        self.answering.set()
        self.answers = 0
        self.vehicle_answer: Any = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            m = self.conn.recv_match(type="TIMESYNC", blocking=True, timeout=0.05)
            if m is None:
                continue
            if m.tc1 != 0:
                self.vehicle_answer = m  # the vehicle answered our own request
            elif self.answering.is_set():
                self.conn.mav.timesync_send(1, m.ts1)
                self.answers += 1

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.conn.close()


@pytest.fixture
def companion() -> Iterator[Companion]:
    c = Companion()
    yield c
    c.close()


def test_the_sitl_waits_for_its_companion_runs_free_when_it_is_silent_and_relocks(
        companion: Companion) -> None:
    transport = UdpOut("127.0.0.1", companion.port)
    bridge = Bridge(load_scenario("calm"), transport)
    ls = bridge.use_lockstep(timeout_s=0.3, handshake_timeout_s=10.0, free_speedup=50.0)
    try:
        bridge.run(2.0, 0.0)
        assert ls.stats.timeouts == 0
        assert not ls.free
        locked_syncs = ls.stats.syncs
        assert locked_syncs >= 2.0 * 10  # at least at ATTITUDE's ticks (10 Hz by default)
        assert companion.answers >= locked_syncs  # every sync was answered
        companion.answering.clear()  # the daemon dies
        t0 = time.monotonic()
        bridge.run(2.0, 0.0)
        assert ls.stats.timeouts == 1
        assert ls.free
        # after the 0.3 s timeout the rest runs free, paced at 50x: about 0.04 s
        assert time.monotonic() - t0 < 5.0
        companion.answering.set()  # a daemon answers again
        bridge.run(1.0, 0.0)
        assert not ls.free
        assert ls.stats.timeouts == 1
    finally:
        transport.close()


def test_in_lockstep_the_sitl_keeps_its_maximum_speed_up(companion: Companion) -> None:
    """As ArduPilot's SITL keeps its speed-up in lockstep: ``max_speedup`` bounds the pace
    while every tick is still answered."""
    transport = UdpOut("127.0.0.1", companion.port)
    bridge = Bridge(load_scenario("calm"), transport)
    ls = bridge.use_lockstep(handshake_timeout_s=10.0, max_speedup=4.0)
    try:
        bridge.run(0.2, 0.0)  # the handshake and a first tick
        t0 = time.monotonic()
        bridge.run(2.0, 0.0)
        wall_s = time.monotonic() - t0
    finally:
        transport.close()
    assert wall_s >= 2.0 / 4.0 - 0.05, wall_s
    assert ls.stats.timeouts == 0
    assert not ls.free


def test_the_sitl_answers_a_timesync_request_as_ardupilot_does(companion: Companion) -> None:
    """``GCS_MAVLINK::handle_timesync``: tc1 our time in ns, ts1 echoed."""
    transport = UdpOut("127.0.0.1", companion.port)
    bridge = Bridge(load_scenario("calm"), transport)
    try:
        bridge.run_for(0.5)  # the companion learns the vehicle's address
        # Asked again every 0.2 s, as a requester would: under load the companion's
        # thread may not have heard the vehicle yet, and pymavlink's ``udpin`` then
        # drops what it is asked to send (it has no address to send it to).
        deadline = time.monotonic() + 10.0
        next_ask = 0.0
        while companion.vehicle_answer is None and time.monotonic() < deadline:
            if time.monotonic() >= next_ask:
                companion.conn.mav.timesync_send(0, 123456789)
                next_ask = time.monotonic() + 0.2
            bridge.run_for(0.02)
            time.sleep(0.01)
        m = companion.vehicle_answer
        assert m is not None
        assert m.ts1 == 123456789
        assert m.tc1 == pytest.approx(bridge.t_s * 1e9, abs=0.1e9)
    finally:
        transport.close()


def test_a_handshake_nobody_answers_fails() -> None:
    from emplan_sim.lockstep import LockstepError
    sink = mavutil.mavlink_connection("udpin:127.0.0.1:0", dialect="ardupilotmega")
    transport = UdpOut("127.0.0.1", int(sink.port.getsockname()[1]))
    bridge = Bridge(load_scenario("calm"), transport)
    bridge.use_lockstep(handshake_timeout_s=0.5)
    try:
        with pytest.raises(LockstepError, match="no companion answered"):
            bridge.run(1.0, 0.0)
        assert bridge.t_s == 0.0  # not a tick flown without the companion
        kinds = {m.get_type() for m in iter(lambda: sink.recv_match(blocking=False), None)}
        assert {"HEARTBEAT", "TIMESYNC"} <= kinds
    finally:
        transport.close()
        sink.close()


# ------------------------------------------------------------------ the property


def _hog() -> subprocess.Popen[bytes]:
    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


def _fly(out: Path) -> dict[str, Any]:
    r = subprocess.run(
        [sys.executable, "-m", "emplan_mav", "sim", str(REPO / "missions" /
                                                        "agriculture-short.yaml"),
         "--scenario", str(REPO / "sim" / "scenarios" / "campaign-w5-cap100.yaml"),
         "--seed", "3", "--baselines", "", "--max-sim-s", "150", "--out", str(out),
         "--json"],
        capture_output=True, text=True, timeout=500, check=False)
    assert r.returncode == 0, r.stderr[-3000:]
    summary: dict[str, Any] = json.loads(r.stdout)
    return summary


#: the figures that measure the machine, not the flight: the lockstep's counters (how long
#: and how often the SITL waited) are wall-clock ones
WALL_CLOCK_FIGURES = ("lockstep",)


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_a_lockstep_flight_is_the_same_on_a_busy_machine(tmp_path: Path) -> None:
    """The same seed twice; the second flight with a busy-loop hog on every core for its
    whole length. Every figure of summary.json agrees but the wall-clock ones."""
    quiet = _fly(tmp_path / "quiet")
    hogs = [_hog() for _ in range(os.cpu_count() or 2)]
    try:
        busy = _fly(tmp_path / "busy")
    finally:
        for h in hogs:
            h.kill()
            h.wait()
    assert quiet["clock"] == busy["clock"] == "lockstep"
    for run in (quiet, busy):
        assert run["lockstep"]["mpc"]["timeouts"] == 0, run["lockstep"]
        assert run["flight_time_s"] > 100.0  # a flight, with plans in it
    differ = {k: (quiet.get(k), busy.get(k)) for k in set(quiet) | set(busy)
              if k not in WALL_CLOCK_FIGURES and quiet.get(k) != busy.get(k)}
    assert not differ, f"figures that moved with the machine's load: {differ}"
    report = (tmp_path / "busy" / "report.md").read_text()
    assert "Clock: lockstep" in report

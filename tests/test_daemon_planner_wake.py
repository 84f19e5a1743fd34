"""The daemon plans when the engine says planning is due, not on a ticker's grid.

The planner task awaits ``MissionEngine.planning_wake_t_s`` on the vehicle clock, and is
woken early when a record or a command moves that time earlier (the mission's start, a new
stage, the estimator having learned). So each plan is made at the first vehicle time at
which it is due: a new stage is planned at the very sample that starts it.
Driven here as the lockstep drives it: records in, clock advanced, then the daemon settled.
"""

from __future__ import annotations

import asyncio
from pathlib import Path

from test_lifecycle import _hb, _Link, _start

from emplan_mav.core.events import StageChanged
from emplan_mav.core.records import BatteryRecord, NavRecord
from emplan_mav.shell.config import DaemonConfig
from emplan_mav.shell.daemon import Daemon, VehicleTimer
from emplan_mav.shell.missionfile import load_mission, read_mission_text

REPO = Path(__file__).resolve().parents[1]
STEP_S = 0.05  # telemetry at 20 Hz, off the old 0.25 s ticker's grid after a stage change


def _mission(tmp: Path) -> Path:
    text = (REPO / "missions" / "agriculture-short.yaml").read_text()
    text = text.replace("end: {duration_s: 600}", "end: {duration_s: 31.37}")
    text = text.replace("learn_window_s: 120", "learn_window_s: 10")
    path = tmp / "short.yaml"
    path.write_text(text)
    return path


def test_a_woken_wait_ends_at_once_and_leaves_nothing_behind() -> None:
    async def body() -> None:
        timer = VehicleTimer()
        timer.advance(0.0)

        async def wait() -> None:
            await timer.until(100.0)

        task = asyncio.create_task(wait())
        await asyncio.sleep(0)
        assert not timer.wake(None)
        assert timer.wake(task)
        assert timer.quiescence.busy == 1  # woken counts as busy, as at a deadline
        await asyncio.wait_for(task, 1.0)
        assert timer._heap == []
        assert not timer.wake(task)

    asyncio.run(body())


def test_each_plan_is_made_at_the_first_sample_it_is_due(tmp_path: Path) -> None:
    mission = _mission(tmp_path)
    cfg = DaemonConfig(connection="udpin:127.0.0.1:0", mission=mission, state_dir=tmp_path,
                       control_socket=tmp_path / "c.sock")
    d = Daemon(cfg, load_mission(mission), read_mission_text(mission))
    d.link = _Link()  # type: ignore[assignment]
    lags: list[tuple[float, float]] = []  # (plan time, plan time - first sample due)
    due_since: list[float] = []  # the first sample at which planning was due, until planned
    request = d.engine.plan_request

    def recorded(t_s: float):  # type: ignore[no-untyped-def]
        assert due_since, f"planned at {t_s} when no sample had found planning due"
        lags.append((t_s, t_s - due_since.pop()))
        return request(t_s)

    d.engine.plan_request = recorded  # type: ignore[method-assign]

    async def body() -> None:
        _start(d)
        o = d.mission.origin
        async with asyncio.TaskGroup() as tg:
            d._tg = tg
            planner = tg.create_task(d._planner(), name="planner")
            t0 = 600.013
            for k in range(int(45.0 / STEP_S)):
                t = t0 + k * STEP_S
                if k % 20 == 0:
                    d._dispatch(_hb(t, True), 0.0)
                d._dispatch(NavRecord(t, o.lat_deg + 0.001, o.lon_deg, o.alt_amsl_m + 80,
                                      80.0, 16.0, 0.0, 0.0), 0.0)
                i = 12.0 + 0.5 * (k % 7)
                d._dispatch(BatteryRecord(t, 15.6 - 0.01 * (k % 5), i,
                                          energy_consumed_j=15.6 * 12.0 * (t - t0)), 0.0)
                d.clock.advance(t)
                d.nav_clock.advance(t)
                d.guidance_step(t)  # the take-over at the first step (the guidance task's)
                if not due_since and d.engine.planning_due(t):
                    due_since.append(t)
                await asyncio.sleep(0)
                await asyncio.wait_for(d.quiescence.settled(), 10.0)
            planner.cancel()

    events: list[StageChanged] = []
    handler = d._on_event[StageChanged]

    def on_stage(ev: StageChanged) -> None:
        events.append(ev)
        handler(ev)

    d._on_event[StageChanged] = on_stage
    asyncio.run(body())
    assert d.engine.active, (d.engine.complete, events, lags, d.flight_id)
    assert len(events) == 1, "the survey did not end"
    assert len(lags) >= 3, lags
    # every plan at the sample where it fell due: never a ticker step (0.25 s) later
    assert max(lag for _, lag in lags) < STEP_S + 1e-9, lags
    # the new stage is planned at the sample that started it
    assert any(abs(t - events[0].t_s) < 1e-9 for t, _ in lags), (events[0].t_s, lags)

"""``emplan-mav run``: the companion daemon (asyncio).

One :class:`asyncio.TaskGroup` owns every task; nothing is fire-and-forget:

* **reader**: link bytes → :class:`Codec` → :class:`Decoder` → records → ``engine.on_*``
  (every battery message updates the estimator); vehicle heartbeat, mode and armed state;
  COMMAND_ACK / PARAM_VALUE / MESSAGE_INTERVAL routing; the .tlog of every frame.
* **guidance**: at 25 Hz of *vehicle* time, woken by position messages, while the vehicle
  is in GUIDED (ArduPlane custom_mode 15), the link is up and the mission is active:
  SET_ATTITUDE_TARGET roll-only (or GUIDED_CHANGE_HEADING in course mode, its lateral
  acceleration limit g·tan of the mission's bank limit), speed and altitude with
  GUIDED_CHANGE_* when they change, DO_REPOSITION to the guided point on entering GUIDED
  and on stage changes; in course mode also at mission complete and on a clean stop (the
  heading target has no timeout on ArduPlane; the DO_REPOSITION clears it). Outside GUIDED
  the vehicle is never commanded.
  With ``autopilot: paparazzi`` the task runs ``shell/paparazzi.py``'s output instead
  (the on-board GVF's settings and the flight plan's blocks, only while the flight plan is
  in the mission's blocks); ArduPlane's streams, parameter handshake and smart-battery
  request are not asked for.
* **planner**: every planning period of vehicle time, ``plan_request`` in the loop,
  ``solve`` of its problem in a worker thread until the request's vehicle-time deadline;
  ``apply_plan(t, request, plan)``, a late or failed solve's plan None. QoS changes go to
  the sinks.
* **telemetry** (1 Hz vehicle time): NAMED_VALUE_FLOAT energy figures and QoS; systemd
  STATUS.
* **checkpoint**: every ``checkpoint_period_s`` of vehicle time, an atomic write (tmp +
  fsync + rename + directory fsync) with a SHA-256 checksum. One found at start-up is judged
  when the vehicle is first heard (``emplan_mav.core.lifecycle``): it resumes only the
  flight still in progress (same autopilot boot, armed, not on the ground), else it moves
  to ``flights/<flight id>/``; a disarm or an autopilot reboot on the ground ends the flight
  the same way while running, and a completed mission moves its record there at once.
  The mission flying and one accepted for the end of the stage are kept beside it
  (``active-mission.yaml``, ``pending-mission.yaml``), so a crash loses neither.
* **heartbeat**: 1 Hz (vehicle time, and at least every wall second when the vehicle is
  silent) as MAV_TYPE_ONBOARD_CONTROLLER from component 191.
* **watch** (wall clock, link timeouts only): link loss after 2 s without a vehicle
  heartbeat (streaming stops; on recovery: STATUSTEXT, stream rates re-requested, guided
  point re-sent), command and PARAM_SET retries, systemd WATCHDOG.
* **control**: the Unix control socket (upload, status); SIGHUP reloads the mission file.
* **parameter handshake** (no task of its own: the first heartbeat starts it, the retries
  task polls it): the autopilot's parameters that bound what the daemon may do, read by
  name and checked against the mission (``emplan_mav.core.autopilot_params``); the
  take-over waits for it and is refused when a finding is unsafe or the vehicle is beyond
  ``takeover_max_distance_m`` of the mission's origin; a stricter bank limit clamps the
  roll command.

Vehicle time: periodic tasks wait on a :class:`VehicleTimer` advanced by the decoded
``time_boot_ms`` and act once vehicle time has passed their next deadline, so the daemon
runs unchanged at any SITL speed-up.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import contextlib
import functools
import hashlib
import heapq
import itertools
import json
import logging
import math
import os
import signal
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from emplan_mav.core.assembly import battery_params
from emplan_mav.core.autopilot_params import (
    ParamReader,
    Review,
    Severity,
    limit_command,
    review,
)
from emplan_mav.core.energy.battery import BatteryEstimator
from emplan_mav.core.energy.pack_logbook import SERIAL_PREFIX, serial_text, valid_record_id
from emplan_mav.core.engine import MissionEngine
from emplan_mav.core.events import (
    BatteryMonitorStuck,
    Event,
    GuidanceCommand,
    MissionComplete,
    MissionStarted,
    MissionSwapped,
    PackReported,
    PlanFallback,
    PlanInfeasible,
    StageChanged,
    StageCut,
)
from emplan_mav.core.lifecycle import (
    CheckpointFlight,
    Decision,
    Resume,
    Retire,
    on_ground,
    resume_decision,
)
from emplan_mav.core.mission import Mission, MissionError
from emplan_mav.core.mission.derived import great_circle_m
from emplan_mav.core.mission.model import GeoPoint
from emplan_mav.core.plan_keeper import MAX_PLAN_FAILURES
from emplan_mav.core.planner.problem import Plan, PlanningProblem, PlanStatus
from emplan_mav.core.policies import Planning
from emplan_mav.core.records import (
    AirDataRecord,
    AttitudeRecord,
    BatteryRecord,
    HeartbeatRecord,
    NavRecord,
    SmartBatteryRecord,
    WindRecord,
)
from emplan_mav.shell.atomicfile import atomic_write
from emplan_mav.shell.config import (
    DaemonConfig,
    add_override_arguments,
    apply_overrides,
    load_config,
)
from emplan_mav.shell.control import ControlServer
from emplan_mav.shell.link.codec import (
    Codec,
    SigningConfig,
    key_from_passphrase,
    load_key_file,
    message_id,
    plane_mode_name,
)
from emplan_mav.shell.link.decode import (
    CommandAck,
    Decoder,
    LinkMonitor,
    MessageInterval,
    ParamValue,
    ScriptCount,
    ScriptCurrent,
    ScriptItemName,
    StatusText,
    TimesyncRequest,
    VehicleRebooted,
)
from emplan_mav.shell.link.tlog import TlogWriter
from emplan_mav.shell.link.transport import Link, LinkError, open_link, parse_url
from emplan_mav.shell.logchange import (
    PlanEnergy,
    QosChangeLog,
    Spell,
    Transition,
    plan_energy,
    plan_reason,
)
from emplan_mav.shell.missionfile import load_mission, parse_uploaded, read_mission_text
from emplan_mav.shell.pack_use import PackInUse, prior_from_dict
from emplan_mav.shell.paparazzi import PaparazziOutput, require_section
from emplan_mav.shell.runlog import RunLog
from emplan_mav.shell.service import Notifier
from emplan_mav.shell.sinks import QosPublisher, SinkReport

log = logging.getLogger("emplan_mav.daemon")

PLANE_MODE_GUIDED = 15
PLANE_MODE_RTL = 11
MAV_COMP_ID_AUTOPILOT1 = 1
GUIDANCE_RATE_HZ = 25.0
SEV_CRITICAL, SEV_ERROR, SEV_WARNING, SEV_NOTICE, SEV_INFO = 2, 3, 4, 5, 6

#: what we ask the vehicle for (message name → Hz), each for its consumer: the position
#: wakes guidance (25 Hz) and feeds the stage logic; the attitude's pitch and yaw enter each
#: guidance step; the battery feeds the energy filters; the wind the pattern's period and
#: guidance; VFR_HUD the airspeed. HEARTBEAT (1 Hz) and SYS_STATUS (1 Hz, the battery's
#: fallback) come at the autopilot's own rates.
STREAM_RATES_HZ: dict[str, float] = {
    "GLOBAL_POSITION_INT": 25.0,
    "ATTITUDE": 25.0,
    "BATTERY_STATUS": 10.0,
    "WIND": 2.0,
    "VFR_HUD": 5.0,
}
#: what we ask the vehicle to stop (SET_MESSAGE_INTERVAL -1): what ArduPlane and the SITL
#: send by default and no consumer reads (docs/ardupilot.md row: SET_MESSAGE_INTERVAL).
#: LOCAL_POSITION_NED (4 Hz) is not read either, but its time_boot_ms moves the vehicle clock
#: at instants no other stream has (x.25 s, x.75 s), on which the 0.25 s retry ticker fires:
#: stopping it moves those retries by up to 30 ms and changes the greedy baseline's
#: prediction error in the 7th digit in the reference flight, so it stays until a change of
#: behaviour is wanted (docs/architecture.md, "Where the daemon's CPU goes")
STREAMS_STOPPED: tuple[str, ...] = ("SYSTEM_TIME",)
#: a stream below this fraction of the requested rate is "not honoured"
RATE_TOLERANCE = 0.7
RATE_WINDOW_S = 5.0
#: while the vehicle is silent, "waiting for the vehicle" is logged this often (wall s)
WAITING_LOG_S = 60.0
#: a serial device not there yet is looked for again this often (wall s)
SERIAL_WAIT_S = 1.0

CMD_SET_MESSAGE_INTERVAL = 511
CMD_REQUEST_MESSAGE = 512
CMD_DO_REPOSITION = 192
CMD_DO_SET_MODE = 176
CMD_DO_LAND_START = 189
#: MAV_RESULT names, for the operator's messages
_MAV_RESULTS = {0: "ACCEPTED", 1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED",
                4: "FAILED", 5: "IN_PROGRESS", 6: "CANCELLED"}
CMD_GUIDED_CHANGE_SPEED = 43000
CMD_GUIDED_CHANGE_ALTITUDE = 43001
#: a clean stop in course mode waits this long (wall clock) for the vehicle to acknowledge
#: the DO_REPOSITION that clears its heading target (three attempts, 1 s apart)
RELEASE_WAIT_S = 3.5
#: a mission that trusts a smart battery asks for SMART_BATTERY_INFO this many times at
#: most, this far apart (wall clock), until a report comes or the vehicle refuses; then it
#: plans on the label
PACK_INFO_REQUESTS = 5
PACK_INFO_RETRY_S = 5.0

CHECKPOINT_FORMAT = "emplan-mav-checkpoint"
CHECKPOINT_VERSION = 1
CHECKPOINT_NAME = "checkpoint.json"
ACTIVE_MISSION_NAME = "active-mission.yaml"
#: an accepted mission waiting for the end of the stage (kept so that a crash loses nothing)
PENDING_MISSION_NAME = "pending-mission.yaml"
#: ended flights: ``flights/<flight id>/`` holds its last checkpoint and ``end.json``
FLIGHTS_DIR = "flights"
#: an infeasible spell is logged again when its shortfall moved by more than this (and by
#: more than half of itself) from the one last logged
INFEASIBLE_RELOG_J = 1800.0


# ======================================================================== vehicle time


class Quiescence:
    """Which tasks a vehicle-time deadline has woken and that have not waited on the clock
    again: while one of them runs (a guidance step, a solve that the plan waits for, a
    checkpoint), the daemon has not yet answered for the vehicle time so far.

    The daemon answers the autopilot's TIMESYNC once :meth:`settled`: a lockstep SITL,
    which waits for that answer before it steps, sees every setpoint and plan stamped for
    the telemetry it sent (docs/architecture.md, "Lockstep").
    """

    def __init__(self) -> None:
        self._busy: set[asyncio.Task[Any]] = set()
        self._idle = asyncio.Event()
        self._idle.set()

    def woke(self, task: asyncio.Task[Any] | None) -> None:
        if task is None or task.done() or task in self._busy:
            return
        self._busy.add(task)
        self._idle.clear()
        task.add_done_callback(self.waiting)

    def waiting(self, task: asyncio.Task[Any] | None) -> None:
        if task is not None:
            self._busy.discard(task)
        if not self._busy:
            self._idle.set()

    @property
    def busy(self) -> int:
        return len(self._busy)

    async def settled(self) -> None:
        while self._busy:
            await self._idle.wait()


class VehicleTimer:
    """Wakes waiters when the vehicle clock reaches their deadline (``t_s`` seconds).

    A task that waits with :meth:`until` counts as busy in ``quiescence`` from its wake-up
    until it waits on the clock again (or ends).
    """

    def __init__(self, quiescence: Quiescence | None = None) -> None:
        self.t_s: float | None = None
        self.quiescence = quiescence or Quiescence()
        self._heap: list[tuple[float, int, asyncio.Future[None],
                               asyncio.Task[Any] | None]] = []
        self._seq = itertools.count()

    def _fire(self, fut: asyncio.Future[None], owner: asyncio.Task[Any] | None) -> bool:
        if fut.done():
            return False
        fut.set_result(None)
        self.quiescence.woke(owner)
        return True

    def advance(self, t_s: float) -> bool:
        """Move the clock forward (never back); True when a waiter was woken."""
        if self.t_s is not None and t_s < self.t_s:
            return False
        self.t_s = t_s
        fired = False
        heap = self._heap
        while heap and heap[0][0] <= t_s:
            _, _, fut, owner = heapq.heappop(heap)
            fired |= self._fire(fut, owner)
        return fired

    def wake(self, owner: asyncio.Task[Any] | None) -> bool:
        """Wake ``owner``'s waits now, before their deadlines (its reason to wait has
        changed); True when one was waiting. It counts as busy, as at a deadline."""
        if owner is None:
            return False
        mine = [entry for entry in self._heap if entry[3] is owner]
        if not mine:
            return False
        self._heap = [entry for entry in self._heap if entry[3] is not owner]
        heapq.heapify(self._heap)
        fired = False
        for _, _, fut, _ in mine:
            fired |= self._fire(fut, owner)
        return fired

    def reset(self, t_s: float) -> None:
        """The vehicle rebooted: the clock goes back; every waiter is woken to re-plan."""
        self.t_s = t_s
        while self._heap:
            _, _, fut, owner = heapq.heappop(self._heap)
            self._fire(fut, owner)

    def at(self, t_s: float, owner: asyncio.Task[Any] | None = None) -> asyncio.Future[None]:
        fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        if self.t_s is not None and self.t_s >= t_s:
            self._fire(fut, owner)
        else:
            heapq.heappush(self._heap, (t_s, next(self._seq), fut, owner))
        return fut

    async def until(self, t_s: float) -> None:
        task = asyncio.current_task()
        self.quiescence.waiting(task)
        fut = self.at(t_s, task)
        try:
            await fut
        finally:
            fut.cancel()


class Ticker:
    """Periodic deadlines on a :class:`VehicleTimer`; never bursts to catch up."""

    def __init__(self, timer: VehicleTimer, period_s: float) -> None:
        self.timer = timer
        self.period_s = period_s
        self.slack_s = 0.25 * period_s  # a sample a hair early still counts
        self.next_s: float | None = None

    async def tick(self) -> float:
        while True:
            t = self.timer.t_s
            if t is None:
                await self.timer.until(-math.inf)
                continue
            if self.next_s is None or self.next_s - t > 2.0 * self.period_s:
                self.next_s = t  # first tick, or the clock went back (vehicle reboot)
            if t >= self.next_s - self.slack_s:
                self.next_s += self.period_s
                if self.next_s <= t:
                    self.next_s = t + self.period_s  # fell behind: skip, do not burst
                return t
            await self.timer.until(self.next_s - self.slack_s)


# ======================================================================== checkpoint


def write_checkpoint(path: Path, body: dict[str, Any]) -> None:
    """Atomically replace ``path``: JSON line, SHA-256 line; tmp + fsync + rename."""
    line = json.dumps(body, separators=(",", ":"), sort_keys=True, allow_nan=False)
    digest = hashlib.sha256(line.encode()).hexdigest()
    data = f"{line}\n{digest}\n".encode()
    atomic_write(path, data)


def read_checkpoint(path: Path) -> dict[str, Any] | None:
    """The checkpoint body, or None (missing, truncated, corrupted: each logged)."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return None
    except OSError as exc:
        log.warning("checkpoint unreadable: ignored", extra={"path": str(path),
                                                             "error": str(exc)})
        return None
    try:
        text = data.decode("utf-8")
        line, digest, rest = text.split("\n", 2)
        if rest or hashlib.sha256(line.encode()).hexdigest() != digest:
            raise ValueError("checksum mismatch")
        body = json.loads(line)
        if not isinstance(body, dict) or body.get("format") != CHECKPOINT_FORMAT:
            raise ValueError("not an emplan-mav checkpoint")
        if body.get("version") != CHECKPOINT_VERSION:
            raise ValueError(f"unsupported checkpoint version {body.get('version')!r}")
        if not isinstance(body.get("engine"), dict):
            raise ValueError("no engine state")
    except (UnicodeDecodeError, ValueError) as exc:
        log.warning("checkpoint corrupted: ignored", extra={"path": str(path),
                                                            "error": str(exc)})
        return None
    return body


def mission_digest(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


# ======================================================================== small helpers


@dataclass(slots=True)
class _PendingCommand:
    command: int
    frame: Callable[[], bytes]
    what: str
    sent_wall_s: float
    attempts: int


class CommandTracker:
    """COMMAND_INT/LONG awaiting COMMAND_ACK; retried on the wall clock, then reported."""

    def __init__(self, send: Callable[[bytes], None], *, retry_s: float = 1.0,
                 max_attempts: int = 3, clock: Callable[[], float] = time.monotonic) -> None:
        self._send = send
        self._retry_s = retry_s
        self._max = max_attempts
        self._clock = clock
        self._pending: collections.deque[_PendingCommand] = collections.deque(maxlen=64)
        self.denied = 0
        self.unanswered = 0

    def send(self, command: int, frame: Callable[[], bytes], what: str, *,
             replace: bool = True) -> None:
        if replace:  # a newer value of the same command supersedes the old one
            self._pending = collections.deque(
                (p for p in self._pending if p.command != command), maxlen=64)
        self._pending.append(_PendingCommand(command, frame, what, self._clock(), 1))
        self._send(frame())

    def pending(self, command: int) -> bool:
        """A ``command`` sent and not yet answered (nor given up on)."""
        return any(p.command == command for p in self._pending)

    def on_ack(self, ack: CommandAck) -> None:
        for p in self._pending:
            if p.command == ack.command:
                self._pending.remove(p)
                if ack.in_progress:
                    self._pending.appendleft(p)
                elif not ack.accepted:
                    self.denied += 1
                    log.warning("command refused by the vehicle",
                                extra={"command": p.what, "result": ack.result})
                return

    def poll(self) -> None:
        now = self._clock()
        for p in list(self._pending):
            if now - p.sent_wall_s < self._retry_s:
                continue
            if p.attempts >= self._max:
                self._pending.remove(p)
                self.unanswered += 1
                log.warning("command not acknowledged", extra={"command": p.what,
                                                               "attempts": p.attempts})
                continue
            p.attempts += 1
            p.sent_wall_s = now
            self._send(p.frame())

    def clear(self) -> None:
        self._pending.clear()


class RateMonitor:
    """Counts each requested stream over windows of vehicle time; flags slow streams."""

    def __init__(self, requested_hz: dict[int, float], names: dict[int, str]) -> None:
        self.requested_hz = requested_hz
        self.names = names
        self._counts: dict[int, int] = dict.fromkeys(requested_hz, 0)
        self._window_start: float | None = None
        self.measured_hz: dict[int, float] = {}
        self.not_honoured: set[int] = set()

    def restart(self, t_s: float | None) -> None:
        self._window_start = t_s
        self._counts = dict.fromkeys(self.requested_hz, 0)

    def count(self, msg_id: int, t_s: float) -> list[int] | None:
        """Count one message; at the end of a window return the ids below tolerance."""
        if msg_id in self._counts:
            self._counts[msg_id] += 1
        if self._window_start is None or t_s < self._window_start:
            self.restart(t_s)
            return None
        span = t_s - self._window_start
        if span < RATE_WINDOW_S:
            return None
        self.measured_hz = {k: n / span for k, n in self._counts.items()}
        slow = [k for k, hz in self.measured_hz.items()
                if hz < RATE_TOLERANCE * self.requested_hz[k]]
        self.not_honoured = set(slow)
        self.restart(t_s)
        return slow


class _StopError(Exception):
    """Raised inside the TaskGroup to end the daemon cleanly."""


# ======================================================================== the daemon


class Daemon:
    """The asyncio shell around one :class:`MissionEngine`."""

    def __init__(self, cfg: DaemonConfig, mission: Mission, mission_text: str, *,
                 notifier: Notifier | None = None,
                 monotonic: Callable[[], float] = time.monotonic,
                 perf_counter: Callable[[], float] = time.perf_counter,
                 unix_time: Callable[[], float] = time.time) -> None:
        """``monotonic`` (link silence, the stop's wait, the watchdog), ``perf_counter``
        (setpoint latency) and ``unix_time`` (UTC stamps) are the daemon's only wall clocks,
        injected; every schedule is on vehicle time (:class:`VehicleTimer`)."""
        self.cfg = cfg
        self._monotonic = monotonic
        self._perf_counter = perf_counter
        self._unix_time = unix_time
        self.mission = mission
        self.mission_text = mission_text
        #: the pack flown, when the config names it (``battery.pack_id``), or its smart
        #: battery's serial does (``sn:<serial>``, :meth:`_pack_identity`): its logbook prior
        self.pack: PackInUse | None = None
        #: the last battery record before the flight (a pack named by its serial later is
        #: checked on it at once)
        self._last_battery: BatteryRecord | None = None
        if cfg.pack_id is not None:
            self.pack = PackInUse(cfg.pack_id, cfg.state_dir,
                                  mission.battery.capacity_std_fraction,
                                  mission.battery.cell_count)
            self.pack.next_prior(unix_time())
        self.engine = self._new_engine()
        self.notifier = notifier or Notifier()
        self.quiescence = Quiescence()
        self.clock = VehicleTimer(self.quiescence)  # every time-carrying vehicle message
        # position messages only: guidance wakes on these
        self.nav_clock = VehicleTimer(self.quiescence)
        self.monitor = LinkMonitor(cfg.link_timeout_s)
        #: vehicle time of the boots before this one (see :meth:`vehicle_elapsed_s`)
        self._earlier_boots_s = 0.0
        self.vehicle_system_id: int = cfg.vehicle_system_id
        self.system_id: int = cfg.system_id or cfg.vehicle_system_id
        self.signing = _signing_config(cfg)
        self.codec = self._make_codec(self.system_id)
        self.decoder = Decoder(vehicle_system_id=self.vehicle_system_id)
        self.link: Link | None = None
        self.tlog: TlogWriter | None = None
        self.control: ControlServer | None = None
        self.publisher = self._make_publisher(mission)
        self.commands = CommandTracker(self._send, clock=self.vehicle_elapsed_s)
        #: ArduPlane's streams, GUIDED, handshake; else Paparazzi's profile (shell/paparazzi.py)
        self.ardupilot = cfg.autopilot == "ardupilot"
        ids = {message_id(n): n for n in STREAM_RATES_HZ} if self.ardupilot else {}
        self.rates = RateMonitor({message_id(n): hz for n, hz in STREAM_RATES_HZ.items()}
                                 if self.ardupilot else {}, ids)
        self._rate_requests = 0
        self._pack_info_requests = 0
        self._pack_info_asked_s = -math.inf
        self._pack_info_seen = False
        self._pack_info_refused = False
        self.mode: int | None = None
        self.armed = False
        self.link_up = False
        self._pending_swap: tuple[Mission, str] | None = None
        self._reload = asyncio.Event()
        self._stop = asyncio.Event()
        self._tg: asyncio.TaskGroup | None = None
        self._planner_task: asyncio.Task[Any] | None = None
        self._planner_wait_t_s = math.inf  # the vehicle time the planner waits for
        self._guided = False
        self._stopping = False  # a clean stop under way: no more setpoints
        self._nav_wall_s = 0.0
        self._last_cmd: GuidanceCommand | None = None
        self._sent_speed: float | None = None
        self._sent_alt: float | None = None
        self._sent_course: tuple[float, float] | None = None  # (course, vehicle t)
        self.latency_ms: collections.deque[float] = collections.deque(maxlen=4096)
        self._timesync_due: collections.deque[int] = collections.deque(maxlen=64)
        #: the last STATUSTEXTs of severity WARNING or worse, for ``emplan-mav status``
        self.warnings: collections.deque[dict[str, Any]] = collections.deque(maxlen=8)
        self._timesync_asked = asyncio.Event()
        self.setpoints = 0
        self.reader_errors = 0
        self.restored_from: float | None = None
        #: the checkpoint found at start-up, until :meth:`decide` has judged it
        self._candidate: dict[str, Any] | None = None
        self.decided = True
        #: the flight flying (UTC time of its start), None between flights
        self.flight_id: str | None = None
        self.last_ended: dict[str, Any] | None = None
        self._last_hb: HeartbeatRecord | None = None
        #: the autopilot rebooted: in the air or on the ground, says its next heartbeat
        self._reboot_unjudged = False
        self.measured_power_w: float | None = None
        self.run_log: RunLog | None = None
        #: the parameter handshake (docs/ardupilot.md row: parameter handshake)
        self.params = ParamReader()
        self.autopilot_review: Review | None = None
        self._reviewed_mission: Mission | None = None
        #: why the take-over was refused (cleared when the vehicle leaves GUIDED)
        self.takeover_refused: str | None = None
        self._last_nav: NavRecord | None = None
        self._on_record = self._record_handlers()
        self._on_event = self._event_handlers()
        # what changes is logged once (shell/logchange.py): the QoS in force with the reason
        # of its change, the infeasible spell at its start, change of meaning and end
        self._qos_log = QosChangeLog()
        self._qos_cause: str | None = None  # the reason of the next QoS change
        self._plan_energy: PlanEnergy | None = None  # the last plan's problem's figures
        self._infeasible = Spell(tolerance=INFEASIBLE_RELOG_J, rel_tolerance=0.5)
        #: end_action land_sequence: DO_LAND_START sent, its answer not yet reported
        self._land_start_asked = False
        #: the guidance output of ``autopilot: paparazzi`` (None: ArduPlane's, in this class)
        self.paparazzi = None if self.ardupilot else PaparazziOutput(self)

    # -------------------------------------------------------------- construction helpers

    def _new_engine(self) -> MissionEngine:
        """A fresh engine for the mission, from the pack's prior when the pack is named."""
        return MissionEngine(self.mission, policy=self.cfg.policy,
                             pack_prior=None if self.pack is None else self.pack.prior)

    def _make_codec(self, system_id: int) -> Codec:
        # only what the decoder reads is decoded (the id is in the header)
        return Codec(system_id=system_id, component_id=self.cfg.component_id,
                     accept_systems=[self.vehicle_system_id], signing=self.signing,
                     datagram=True, decode_ids=Decoder.DECODED_IDS,
                     dialect="ardupilotmega" if self.cfg.autopilot == "ardupilot"
                     else "paparazzi")

    def _make_publisher(self, mission: Mission) -> QosPublisher:
        return QosPublisher(mission, self._send_param_set, overrides=self.cfg.sinks,
                            clock=self.vehicle_elapsed_s)

    # -------------------------------------------------------------- sending

    def _send(self, frame: bytes) -> None:
        if self.link is None:
            return
        self.link.send(frame)
        if self.tlog is not None:
            self.tlog.write(frame)

    def _target(self) -> int:
        return self.vehicle_system_id

    def vehicle_elapsed_s(self) -> float:
        """Vehicle time since the first message, across autopilot reboots: the clock of
        every retry (commands, QoS parameters, the smart-battery request), so that they
        fall at the same vehicle times at any SITL speed or machine load. 0 until the
        vehicle has sent a time."""
        return self._earlier_boots_s + (self.clock.t_s or 0.0)

    def _send_param_set(self, component_id: int, param_id: str, value: float) -> None:
        if self.link_up:
            self._send(self.codec.param_set(self._target(), component_id, param_id, value))

    def statustext(self, text: str, severity: int = SEV_INFO) -> None:
        if severity <= SEV_WARNING:  # what the operator should see: in status too
            self.warnings.append({"t_s": self.clock.t_s, "severity": severity, "text": text})
        if self.link is None:
            return
        for frame in self.codec.statustext("emplan: " + text, severity):
            self._send(frame)

    # -------------------------------------------------------------- startup

    def restore_checkpoint(self) -> None:
        """Start-up: read the checkpoint and take up the mission it flew. Whether its flight
        resumes is decided once the vehicle is heard (:meth:`decide`); until then the daemon
        neither commands the vehicle nor writes a checkpoint. Without a checkpoint there is
        nothing to decide: a mission waiting in the state directory is swapped in at once."""
        path = self.cfg.state_dir / CHECKPOINT_NAME
        body = read_checkpoint(path)
        if body is None:
            self.decided = True
            self._pending_at_rest(None)
            return
        digest = body.get("mission_sha256")
        if digest != mission_digest(self.mission_text):
            stored = self._stored_active_mission(digest)
            if stored is None:
                log.warning("checkpoint is for another mission: ignored",
                            extra={"checkpoint_mission": body.get("mission"),
                                   "mission": self.mission.name})
                self.decided = True
                record = self._archive(_flight_id(body), "checkpoint for another mission "
                                       f"({body.get('mission')!r}) than the configured one")
                self._pending_at_rest(record)
                return
            self.mission, self.mission_text = stored
            self.engine = self._new_engine()
            self.publisher.close()
            self.publisher = self._make_publisher(self.mission)
        self._candidate = body
        self.decided = False
        log.info("checkpoint found: resumed only if its flight is still in progress "
                 "(decided when the vehicle is heard)",
                 extra={"mission": self.mission.name, "checkpoint_t_s": body.get("t_s")})

    def decide(self, vehicle_t_s: float, armed: bool, system_status: int,
               wall_s: float) -> Decision:
        """Resume the checkpoint found at start-up, or retire it to the flight history."""
        body = self._candidate
        assert body is not None
        assert not self.decided
        self._candidate = None
        self.decided = True
        eng = body["engine"]
        cp = CheckpointFlight(t_s=_opt_float(body.get("t_s")),
                              wall_unix_s=_opt_float(body.get("wall_unix_s")),
                              active=bool(eng.get("active")), complete=bool(eng.get("complete")))
        decision = resume_decision(cp, vehicle_t_s=vehicle_t_s, armed=armed,
                                   system_status=system_status, wall_s=wall_s)
        if isinstance(decision, Resume):
            self._resume_pack(body)
            try:
                self.engine.restore(eng)
            except (ValueError, KeyError, TypeError, IndexError) as exc:
                log.warning("checkpoint does not fit the mission: ignored",
                            extra={"error": str(exc)})
                self.engine = self._new_engine()
                decision = Retire(f"checkpoint does not fit the mission: {exc}")
        if isinstance(decision, Resume):
            self.restored_from = cp.t_s
            self.flight_id = _flight_id(body)
            log.info("resumed from checkpoint", extra={
                "mission": self.mission.name, "checkpoint_t_s": self.restored_from,
                "stage": self.engine.stage.name, "active": self.engine.active,
                "complete": self.engine.complete, "reason": decision.reason,
                "flight_id": self.flight_id})
            self._restore_pending()
            return decision
        record = None
        if cp.active or cp.complete:
            self._log_retired_pack(body)
            record = self._archive(_flight_id(body), decision.reason)
        log.warning("checkpoint not resumed: a new flight starts from a fresh estimate",
                    extra={"reason": decision.reason, "checkpoint_t_s": cp.t_s,
                           "vehicle_t_s": vehicle_t_s, "armed": armed,
                           "record": None if record is None else str(record)})
        self.last_ended = {"reason": decision.reason,
                           "record": None if record is None else str(record)}
        self._pending_at_rest(record)
        return decision

    def _serial_pack(self, pack_id: str) -> PackInUse:
        """The pack its smart battery's serial names (``sn:<serial>``)."""
        b = self.mission.battery
        return PackInUse(pack_id, self.cfg.state_dir, b.capacity_std_fraction, b.cell_count,
                         by_serial=True)

    def _checkpoint_pack(self, kept: object) -> None:
        """A checkpoint's pack named by its serial (no config names one): in use again."""
        pid = kept.get("id") if isinstance(kept, dict) else None
        if (self.cfg.pack_id is None and self.pack is None and isinstance(pid, str)
                and pid.startswith(SERIAL_PREFIX) and valid_record_id(pid)):
            self.pack = self._serial_pack(pid)
            self.pack.serial_number = pid[len(SERIAL_PREFIX):]

    def _resume_pack(self, body: dict[str, Any]) -> None:
        """A resumed flight keeps the pack prior it started from (and its power-on check)."""
        kept = body.get("pack")
        self._checkpoint_pack(kept)
        if self.pack is None or not isinstance(kept, dict) or kept.get("id") != self.pack.pack_id:
            return
        prior = prior_from_dict(kept.get("prior"))
        if prior is not None:
            self.pack.prior = prior
            self.engine = self._new_engine()
        self.pack.checked = True
        self.pack.rest_voltage_v = _opt_float(kept.get("rest_voltage_v"))
        serial = kept.get("serial_number")
        self.pack.serial_number = serial if isinstance(serial, str) else None

    def _log_retired_pack(self, body: dict[str, Any]) -> None:
        """A flight retired from its checkpoint at start-up: its pack's posterior is the
        checkpoint's battery filter; it goes to the logbook (one cycle: a flight already
        logged at its mission's completion is updated, not counted again), and the next
        flight starts from
        it, its rested voltage checked anew (another boot: maybe another pack). A pack its
        serial named is named again by this boot's report."""
        kept = body.get("pack")
        fid = _flight_id(body)
        self._checkpoint_pack(kept)
        if self.pack is None or not isinstance(kept, dict) or kept.get("id") != self.pack.pack_id:
            return
        if fid is not None:
            prior = prior_from_dict(kept.get("prior"))
            try:
                params = battery_params(self.mission.battery, prior)
                state = BatteryEstimator.from_checkpoint(
                    params, body["engine"]["battery"]).state()
            except (ValueError, KeyError, TypeError, IndexError) as exc:
                log.warning("retired flight's battery state unreadable: not logged",
                            extra={"error": str(exc), "flight_id": fid})
                state = None
            serial = kept.get("serial_number")
            self.pack.serial_number = serial if isinstance(serial, str) else None
            self.pack.log_flight(fid, str(body.get("mission")), state, self._unix_time(),
                                 _opt_float(kept.get("rest_voltage_v")), prior=prior)
        self.pack.serial_number = None
        if self.pack.by_serial:
            self.pack = None
            return
        self.pack.next_prior(self._unix_time())
        self.engine.set_pack_prior(self.pack.prior)

    def _log_pack_flight(self) -> None:
        """The flight's posterior (the battery filter's state now) to the pack logbook."""
        if self.pack is not None and self.flight_id is not None:
            self.pack.log_flight(self.flight_id, self.mission.name, self.engine.battery.state(),
                                 self._unix_time())

    def _restore_pending(self) -> None:
        """The flight resumes: a mission it had waiting for the end of the stage waits on."""
        if self._load_pending(None):
            assert self._pending_swap is not None
            mission = self._pending_swap[0]
            self.engine.request_swap(mission)
            log.info("pending mission restored", extra={"mission": mission.name})

    def _pending_at_rest(self, record: Path | None) -> None:
        """No mission is flying (a fresh start, or a flight just ended): a mission accepted
        for the end of the stage is swapped in now; one that cannot be is refused, with the
        reason in the log and the file kept beside the flight's record."""
        if self._pending_swap is None and not self._load_pending(record):
            return
        assert self._pending_swap is not None
        mission = self._pending_swap[0]
        self.engine.request_swap(mission)
        log.info("pending mission swapped in: the flight it waited for has ended",
                 extra={"mission": mission.name})
        self._events(self.engine.swap_if_idle(self.clock.t_s or 0.0))

    def _load_pending(self, record: Path | None) -> bool:
        """The pending mission file of the state directory, parsed into the pending swap:
        True when there is one. One that no longer parses is
        refused (kept beside ``record``); one that is the running mission is dropped."""
        path = self.cfg.state_dir / PENDING_MISSION_NAME
        if not path.exists():
            return False
        try:
            text = read_mission_text(path)
            mission = parse_uploaded(text, source=str(path), base_dir=self.cfg.mission.parent)
        except MissionError as exc:
            self._refuse_pending(path, str(exc), record)
            return False
        if mission_digest(text) == mission_digest(self.mission_text):
            path.unlink(missing_ok=True)
            return False
        self._pending_swap = (mission, text)
        return True

    def _refuse_pending(self, path: Path, reason: str, record: Path | None) -> None:
        dest = (record if record is not None else self.cfg.state_dir) / "pending-refused.yaml"
        try:
            os.replace(path, dest)
        except OSError as exc:
            log.error("refused pending mission not moved", extra={"error": str(exc)})
            dest = path
        log.warning("pending mission refused", extra={"error": reason, "kept": str(dest)})
        self.last_ended = {**(self.last_ended or {}), "pending_refused": reason}

    # -------------------------------------------------------------- flight lifecycle

    def _archive(self, flight_id: str | None, reason: str) -> Path | None:
        """Move the checkpoint into ``flights/<flight id>/`` (a rename), beside ``end.json``
        (why and when the flight ended, written once: the first end is the end)."""
        src = self.cfg.state_dir / CHECKPOINT_NAME
        flights = self.cfg.state_dir / FLIGHTS_DIR
        name = flight_id or _new_flight_id(flights, self._unix_time())
        dest = flights / name
        try:
            dest.mkdir(parents=True, exist_ok=True)
            end = dest / "end.json"
            if not end.exists():
                atomic_write(end, (json.dumps({
                    "reason": reason, "mission": self.mission.name,
                    "ended_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ",
                                                time.gmtime(self._unix_time())),
                    "vehicle_t_s": self.clock.t_s}, sort_keys=True) + "\n").encode())
            if src.exists():
                os.replace(src, dest / CHECKPOINT_NAME)
                for d in (self.cfg.state_dir, dest):
                    dfd = os.open(d, os.O_RDONLY | os.O_DIRECTORY)
                    try:
                        os.fsync(dfd)
                    finally:
                        os.close(dfd)
        except OSError as exc:
            log.error("flight record not moved to the history", extra={
                "error": str(exc), "record": str(dest)})
            return None
        log.info("flight record moved to the history", extra={"record": str(dest),
                                                               "reason": reason})
        return dest

    def end_flight(self, reason: str, *, reboot: bool = False) -> None:
        """The flight is over (disarmed, autopilot rebooted on the ground): its record goes
        to the history and the engine starts afresh; the next arming starts a new flight."""
        e = self.engine
        if not (e.active or e.complete) or not self.decided:
            return
        self.checkpoint_now()
        self._log_pack_flight()
        record = self._archive(self.flight_id, reason)
        log.warning("flight ended", extra={"reason": reason, "flight_id": self.flight_id,
                                           "record": None if record is None else str(record)})
        self.statustext(f"flight ended: {reason}", SEV_NOTICE)
        self.last_ended = {"reason": reason, "record": None if record is None else str(record)}
        if reboot and self.pack is not None:
            # another boot may be another pack: its serial names it again, or the config
            self.pack.serial_number = None
            if self.pack.by_serial:
                self.pack = None
        if self.pack is not None:
            self.pack.next_prior(self._unix_time())
            # a disarm on the same boot: the pack in the vehicle is the one just flown, not
            # rested at full charge; a reboot may be another pack: its voltage is checked
            self.pack.checked = not reboot
        self.engine = self._new_engine()
        self.flight_id = None
        self.restored_from = None
        self._guided = False
        self._last_cmd = None
        self._pending_at_rest(record)
        self.checkpoint_now()

    def _stored_active_mission(self, digest: object) -> tuple[Mission, str] | None:
        path = self.cfg.state_dir / ACTIVE_MISSION_NAME
        try:
            text = read_mission_text(path)
        except MissionError:
            return None
        if mission_digest(text) != digest:
            return None
        try:
            return parse_uploaded(text, source=str(path), base_dir=self.cfg.mission.parent), text
        except MissionError as exc:
            log.warning("stored active mission invalid: ignored", extra={"error": str(exc)})
            return None

    def checkpoint_body(self) -> dict[str, Any]:
        return {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION,
                "mission": self.mission.name,
                "mission_sha256": mission_digest(self.mission_text),
                "t_s": self.clock.t_s, "wall_unix_s": self._unix_time(),
                "flight_id": self.flight_id, "engine": self.engine.checkpoint(),
                **({} if self.pack is None else {"pack": self.pack.checkpoint()})}

    async def write_checkpoint(self) -> None:
        if not self.decided:  # the checkpoint found at start-up is still to be judged
            return
        try:
            body = self.checkpoint_body()
            await asyncio.to_thread(write_checkpoint, self.cfg.state_dir / CHECKPOINT_NAME,
                                    body)
        except (OSError, ValueError, TypeError) as exc:
            log.error("checkpoint not written", extra={"error": str(exc)})

    def checkpoint_now(self) -> None:
        """Persist at once after a state transition (mission swap, stage change): a crash
        right after it must not resume the state before it. A small file, written rarely."""
        if self.clock.t_s is None or not self.decided:
            return
        try:
            write_checkpoint(self.cfg.state_dir / CHECKPOINT_NAME, self.checkpoint_body())
        except (OSError, ValueError, TypeError) as exc:
            log.error("checkpoint not written", extra={"error": str(exc)})

    # -------------------------------------------------------------- main

    @contextlib.contextmanager
    def _signal_handlers(self) -> Iterator[None]:
        """SIGTERM and SIGINT stop the daemon, SIGHUP reloads its mission, for the whole of
        :meth:`run`: the wait for a serial device, the flight and the shutdown."""
        loop = asyncio.get_running_loop()
        installed: list[signal.Signals] = []
        for sig, fn in ((signal.SIGTERM, self._stop.set), (signal.SIGINT, self._stop.set),
                        (signal.SIGHUP, self._reload.set)):
            with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                loop.add_signal_handler(sig, fn)
                installed.append(sig)
        try:
            yield
        finally:
            for sig in installed:
                loop.remove_signal_handler(sig)

    async def run(self) -> int:
        with self._signal_handlers():
            return await self._run()

    async def _run(self) -> int:
        cfg = self.cfg
        cfg.state_dir.mkdir(parents=True, exist_ok=True)
        self.restore_checkpoint()
        self.link = await self._open_link()
        if self.link is None:
            return 0 if self._stop.is_set() else 1
        if cfg.tlog is not None:
            cfg.tlog.parent.mkdir(parents=True, exist_ok=True)
            self.tlog = TlogWriter(cfg.tlog)
        if cfg.run_log is not None:
            self.run_log = RunLog(cfg.run_log, self.engine)
        self.control = ControlServer(cfg.control_socket, self.on_upload, self.status_dict)
        try:
            self.control.open()
        except OSError as exc:
            log.error("cannot open the control socket", extra={"error": str(exc)})
            self._close()
            return 1
        code = 0
        log.info("daemon started", extra={
            "connection": cfg.connection, "mission": self.mission.name,
            "component_id": cfg.component_id, "guidance": cfg.guidance,
            "signing": self.signing is not None, "control_socket": str(cfg.control_socket)})
        self.notifier.ready(f"link {cfg.connection} open, mission {self.mission.name}; "
                            "waiting for the vehicle")
        try:
            async with asyncio.TaskGroup() as tg:
                self._tg = tg
                tg.create_task(self._reader(), name="reader")
                tg.create_task(self._heartbeat(), name="heartbeat")
                tg.create_task(self._timesync(), name="timesync")
                tg.create_task(self._guidance(), name="guidance")
                tg.create_task(self._planner(), name="planner")
                tg.create_task(self._telemetry(), name="telemetry")
                tg.create_task(self._checkpointer(), name="checkpoint")
                tg.create_task(self._retries(), name="retries")
                tg.create_task(self._watch(), name="watch")
                tg.create_task(self._reloader(), name="reload")
                tg.create_task(self.control.serve(tg), name="control")
                tg.create_task(self._stopper(), name="stop")
        except* _StopError:
            log.info("daemon stopping")
        except* LinkError as eg:
            log.error("link failed", extra={"error": str(eg.exceptions[0])})
            code = 1
        finally:
            self._tg = None
            self.notifier.stopping()
            if self.clock.t_s is not None:
                await self.write_checkpoint()
            self._close()
        return code

    async def _open_link(self) -> Link | None:
        """The link; None when it cannot be opened (logged) or the daemon was stopped.

        A serial device that is not there (a USB adapter or a flight controller still
        booting) is waited for, not a failure: the service says it is ready and waiting,
        its watchdog is fed, "waiting for DEVICE" is logged once and every minute, and
        SIGTERM ends the wait. (A restart loop would exhaust systemd's StartLimitBurst.)
        """
        url = self.cfg.connection
        logged = -math.inf
        waiting = False
        while True:
            # SIGTERM is the daemon's from the start of run: it ends a link that hangs
            # opening (a TCP connect), as the default action would have
            opening = asyncio.ensure_future(open_link(url, confirm_peer=True))
            stopping = asyncio.ensure_future(self._stop.wait())
            try:
                await asyncio.wait({opening, stopping}, return_when=asyncio.FIRST_COMPLETED)
            finally:
                stopping.cancel()
            if not opening.done():
                opening.cancel()
                log.info("stopped while opening the link")
                return None
            try:
                return opening.result()
            except LinkError as exc:
                u = parse_url(url)
                if (u.kind != "serial" or os.path.exists(u.device)
                        or isinstance(exc.__cause__, ImportError)):  # no pyserial
                    log.error("cannot open the link", extra={"error": str(exc)})
                    return None
                if not waiting:
                    waiting = True
                    self.notifier.ready(f"waiting for {u.device}")
                now = self._monotonic()
                if now - logged >= WAITING_LOG_S:
                    logged = now
                    log.warning("waiting for the serial device",
                                extra={"device": u.device, "connection": url})
                self.notifier.watchdog()
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self._stop.wait(), SERIAL_WAIT_S)
                if self._stop.is_set():
                    log.info("stopped while waiting for the serial device")
                    return None

    def _close(self) -> None:
        if self.control is not None:
            self.control.close()
        if self.link is not None:
            self.link.close()
        if self.tlog is not None:
            self.tlog.close()
        if self.run_log is not None:
            self.run_log.close()
        self.publisher.close()
        self.notifier.close()

    def stop(self) -> None:
        self._stop.set()

    async def _stopper(self) -> None:
        await self._stop.wait()
        self._stopping = True
        released = self.release_heading()
        if released or self._land_start_asked:  # their answers are waited for, a while
            deadline = self._monotonic() + RELEASE_WAIT_S
            while ((self.commands.pending(CMD_DO_REPOSITION)
                    or self.commands.pending(CMD_DO_LAND_START))
                   and self._monotonic() < deadline):
                await asyncio.sleep(0.05)
        if released:
            log.info("heading target released: loitering at the guided point",
                     extra={"acknowledged": not self.commands.pending(CMD_DO_REPOSITION)})
        if self._land_start_asked:
            self._land_start_answered(None)
        raise _StopError

    def release_heading(self) -> bool:
        """In course mode, leave the aircraft loitering at the guided point rather than
        holding the last heading: ArduPlane keeps a GUIDED_CHANGE_HEADING target with no
        timeout, and a DO_REPOSITION in GUIDED clears it (docs/ardupilot.md row: clean stop
        in course mode). Roll mode needs nothing: the forced roll times out in 3 s. True when
        the DO_REPOSITION went out."""
        if self.cfg.guidance != "course" or not (self._guided and self.link_up):
            return False
        self.send_guided_point()
        return True

    # -------------------------------------------------------------- reader

    async def _reader(self) -> None:
        assert self.link is not None
        n = 0
        while True:
            data = await self.link.recv()
            wall = self._perf_counter()
            try:
                woke = self.on_datagram(data, wall)
            except Exception:  # a bug must not take the link down
                self.reader_errors += 1
                log.exception("reader error")
                woke = False
            n += 1
            if woke or n % 16 == 0:
                await asyncio.sleep(0)  # let the woken task run now (setpoint latency)

    def on_datagram(self, data: bytes, wall_s: float) -> bool:
        """Process one received chunk; True when a vehicle-time waiter was woken."""
        woke = False
        for msg in self.codec.feed(data):
            if self.tlog is not None:
                self.tlog.write(msg.frame)
            for item in self.decoder.decode(msg):
                try:
                    woke |= self._dispatch(item, wall_s)
                except Exception:
                    self.reader_errors += 1
                    log.exception("error handling a record", extra={"record": type(item)
                                                                     .__name__})
            t = self.decoder.clock.t_s
            if not self.decided and t is not None and self._last_hb is not None:
                hb = self._last_hb  # the vehicle heard: its boot, armed state, in the air
                self.decide(t, hb.armed, hb.system_status, self._unix_time())
            if t is not None and self.decoder.is_autopilot(msg):
                slow = self.rates.count(msg.msg_id, t)
                if slow:
                    self._streams_slow(slow)
                woke |= self.clock.advance(t)
        return woke

    def _dispatch(self, item: object, wall_s: float) -> bool:
        """Hand a decoded record to its handler in :meth:`_record_handlers` (by its type);
        True when it woke a vehicle-time waiter (the planner too, when the record moved
        planning earlier: :meth:`_nudge_planner`). A record of no known type is ignored."""
        handler = self._on_record.get(type(item))
        if handler is None:
            return False
        woke = handler(item, wall_s)
        return self._nudge_planner() or woke

    def _record_handlers(self) -> dict[type, Callable[[Any, float], bool]]:
        """Record type → handler(record, wall_s) -> woke."""
        return {
            NavRecord: self._on_nav, AttitudeRecord: self._on_attitude,
            BatteryRecord: self._on_battery, SmartBatteryRecord: self._on_smart_battery,
            AirDataRecord: self._on_air, WindRecord: self._on_wind,
            HeartbeatRecord: self._on_heartbeat, CommandAck: self._on_command_ack,
            ParamValue: self._on_param_value, MessageInterval: self._on_message_interval,
            StatusText: self._on_status_text, TimesyncRequest: self._on_timesync_request,
            VehicleRebooted: self._on_vehicle_rebooted, ScriptCurrent: self._on_script_current,
            ScriptCount: self._on_script_list, ScriptItemName: self._on_script_list,
        }

    def _on_nav(self, item: NavRecord, wall_s: float) -> bool:
        self._nav_wall_s = wall_s
        self._last_nav = item
        self._events(self.engine.on_nav(item))
        return self.nav_clock.advance(item.t_s)

    def _on_attitude(self, item: AttitudeRecord, _wall_s: float) -> bool:
        self.engine.on_attitude(item)
        return False

    def _on_battery(self, item: BatteryRecord, _wall_s: float) -> bool:
        self.measured_power_w = item.power_w
        self._last_battery = item
        if (self.pack is not None and self.decided and not self.engine.active
                and not self.engine.complete):
            self._pack_power_on(item)
        self._events(self.engine.on_battery(item))
        return False

    def _pack_power_on(self, item: BatteryRecord) -> None:
        """The first battery record before the flight: the pack's rested voltage against its
        logbook; a disagreement is said and widens the prior (the filter starts from it)."""
        assert self.pack is not None
        widened = self.pack.power_on(item)
        if widened is None:
            return
        self.engine.set_pack_prior(widened)
        check = self.pack.check
        assert check is not None
        self.statustext(f"pack {self.pack.pack_id}: {check.reason}; capacity prior widened to "
                        f"{100 * widened.capacity_factor_std:.1f} %", SEV_WARNING)

    def _on_smart_battery(self, item: SmartBatteryRecord, _wall_s: float) -> bool:
        self._pack_info_seen = True
        self._pack_identity(item)  # first: a new prior restarts the filter the report feeds
        self._events(self.engine.on_smart_battery(item))
        return False

    def _pack_identity(self, item: SmartBatteryRecord) -> None:
        """The smart battery's serial, before the flight (the first battery's; blank or
        all NUL is none). With no pack named in the config, it names the pack,
        ``sn:<serial>``: the logbook's prior is taken and the rested voltage checked, as for
        a named pack. A named pack keeps it for its record; one that differs from the
        record's is said and widens the prior, as the rested voltage's check does."""
        serial = serial_text(item.serial_number)
        if (serial is None or item.battery_id != 0 or not self.decided
                or self.engine.active or self.engine.complete):
            return
        if self.cfg.pack_id is None:
            pid = SERIAL_PREFIX + serial
            if self.pack is not None and self.pack.pack_id == pid:
                return
            self.pack = self._serial_pack(pid)
            self.pack.serial_number = serial
            prior = self.pack.next_prior(self._unix_time())
            self.engine.set_pack_prior(prior)
            self.statustext(f"pack {pid}: {prior.source} prior "
                            f"{100 * prior.capacity_factor:.1f} % ± "
                            f"{100 * prior.capacity_factor_std:.1f} %")
            if self._last_battery is not None:
                self._pack_power_on(self._last_battery)
            return
        assert self.pack is not None
        wider = self.pack.on_serial(serial)
        if wider is not None:
            self.engine.set_pack_prior(wider)
            self.statustext(f"pack {self.pack.pack_id}: {self.pack.serial_disagrees}; "
                            f"capacity prior widened to "
                            f"{100 * wider.capacity_factor_std:.1f} %", SEV_WARNING)

    def _on_air(self, item: AirDataRecord, _wall_s: float) -> bool:
        self.engine.on_air(item)
        return False

    def _on_wind(self, item: WindRecord, _wall_s: float) -> bool:
        self.engine.on_wind(item)
        return False

    def _on_heartbeat(self, item: HeartbeatRecord, _wall_s: float) -> bool:
        if (item.system_id == self.vehicle_system_id
                and item.component_id == MAV_COMP_ID_AUTOPILOT1):
            self._vehicle_heartbeat(item)
        return False

    def _on_command_ack(self, item: CommandAck, _wall_s: float) -> bool:
        self.commands.on_ack(item)
        if item.command == CMD_DO_LAND_START and self._land_start_asked \
                and not item.in_progress:
            self._land_start_answered(item.result)
        if (item.command == CMD_REQUEST_MESSAGE and item.refused
                and not self._pack_info_refused):
            # it has no gauge to ask ("not now" and "in progress" are asked again)
            self._pack_info_refused = True
            log.warning("the vehicle has no smart battery report: the plan keeps the "
                        "label's capacity", extra={"result": item.result})
            self.statustext("no smart battery report: planning on the label",
                            SEV_WARNING)
        return False

    def _on_param_value(self, item: ParamValue, _wall_s: float) -> bool:
        if self.paparazzi is not None and self.paparazzi.on_param_value(item):
            return False
        if self._autopilot_param(item):
            return False
        for r in self.publisher.on_param_value(item):
            self._sink_report(r)
        return False

    def _on_script_current(self, item: ScriptCurrent, _wall_s: float) -> bool:
        if self.paparazzi is not None:
            self.paparazzi.on_script_current(item)
        return False

    def _on_script_list(self, item: ScriptCount | ScriptItemName, _wall_s: float) -> bool:
        if self.paparazzi is not None:
            if isinstance(item, ScriptCount):
                self.paparazzi.on_script_count(item)
            else:
                self.paparazzi.on_script_item(item)
        return False

    def _on_message_interval(self, item: MessageInterval, _wall_s: float) -> bool:
        log.debug("message interval", extra={"msg_id": item.msg_id,
                                             "rate_hz": item.rate_hz})
        return False

    def _on_status_text(self, item: StatusText, _wall_s: float) -> bool:
        log.info("vehicle says", extra={"text": item.text, "severity": item.severity,
                                        "component_id": item.component_id})
        return False

    def _on_timesync_request(self, item: TimesyncRequest, _wall_s: float) -> bool:
        self._timesync_due.append(item.ts1_ns)
        self._timesync_asked.set()
        return False

    def _on_vehicle_rebooted(self, item: VehicleRebooted, _wall_s: float) -> bool:
        log.warning("vehicle rebooted", extra={"t_s": item.t_s,
                                               "previous_t_s": item.previous_t_s})
        self._earlier_boots_s += item.previous_t_s
        self.clock.reset(item.t_s)
        self.nav_clock.reset(item.t_s)
        self.rates.restart(item.t_s)
        # a rebooted autopilot is back at its default stream intervals: ask again, with
        # a fresh budget of re-requests for the new boot
        self._rate_requests = 0
        self._pack_info_requests = 0
        self._pack_info_seen = self._pack_info_refused = False
        self._reboot_unjudged = self.decided
        if self.link is not None and self.ardupilot:
            self.request_streams()
        return False

    def _vehicle_heartbeat(self, hb: HeartbeatRecord) -> None:
        assert self.link is not None
        self.link.accept_sender()
        first = self.mode is None
        restored = self.monitor.heartbeat(self._monotonic())
        prev_mode, self.mode = self.mode, hb.custom_mode
        prev_armed, self.armed = self.armed, hb.armed
        self._last_hb = hb
        if self._reboot_unjudged:
            self._reboot_unjudged = False
            if on_ground(hb.armed, hb.system_status):
                self.end_flight("autopilot rebooted on the ground", reboot=True)
            elif self.engine.active:
                log.warning("autopilot rebooted in the air: the flight goes on",
                            extra={"system_status": hb.system_status})
        if prev_armed and not hb.armed and not first:
            self.end_flight("vehicle disarmed")
        if first or restored is not None:
            self.link_up = True
            if self.ardupilot:  # Paparazzi's module sends at its own rates
                self.request_streams()
        if self.ardupilot:
            self._request_pack_info()
        if first and self.ardupilot:
            self.start_param_handshake()
        if first:
            log.info("vehicle heartbeat", extra={"mode": plane_mode_name(hb.custom_mode),
                                                 "armed": hb.armed})
            self.notifier.status(f"vehicle {self.vehicle_system_id} in "
                                 f"{plane_mode_name(hb.custom_mode)}; mission "
                                 f"{self.mission.name}")
        if restored is not None:
            log.warning("link restored", extra={"outage_s": round(restored.outage_s, 2)})
            self.statustext(f"link restored after {restored.outage_s:.1f} s", SEV_NOTICE)
            self.publisher.forget()
            self._publish_qos(self.clock.t_s or 0.0)
            if self._guided:
                self.send_guided_point()
        if prev_mode is not None and prev_mode != hb.custom_mode:
            log.info("vehicle mode", extra={"mode": plane_mode_name(hb.custom_mode),
                                            "previous": plane_mode_name(prev_mode)})
            self._mode_changed(hb.custom_mode)
        if prev_armed != hb.armed and not first:
            log.info("vehicle armed" if hb.armed else "vehicle disarmed")

    def request_streams(self) -> None:
        self._rate_requests += 1
        for name, hz in [*STREAM_RATES_HZ.items(), *((n, 0.0) for n in STREAMS_STOPPED)]:
            mid = message_id(name)
            self.commands.send(CMD_SET_MESSAGE_INTERVAL,
                               functools.partial(self._interval_frame, mid, hz),
                               f"SET_MESSAGE_INTERVAL {name} {hz:g} Hz" if hz > 0 else
                               f"SET_MESSAGE_INTERVAL {name} off", replace=False)
        self.rates.restart(self.clock.t_s)

    def _request_pack_info(self) -> None:
        """Ask for SMART_BATTERY_INFO, when the mission trusts a smart battery, until a
        report comes or the vehicle refuses: at most PACK_INFO_REQUESTS times,
        PACK_INFO_RETRY_S apart."""
        if (self.engine.mission.battery.smart_capacity_std_fraction is None
                or self._pack_info_seen or self._pack_info_refused or not self.link_up
                or self._pack_info_requests >= PACK_INFO_REQUESTS):
            return
        now = self.vehicle_elapsed_s()
        if now - self._pack_info_asked_s < PACK_INFO_RETRY_S:
            return
        self._pack_info_requests += 1
        self._pack_info_asked_s = now
        mid = message_id("SMART_BATTERY_INFO")
        self.commands.send(CMD_REQUEST_MESSAGE, functools.partial(
            self.codec.request_message, self._target(), MAV_COMP_ID_AUTOPILOT1, mid),
            "REQUEST_MESSAGE SMART_BATTERY_INFO")
        if self._pack_info_requests == PACK_INFO_REQUESTS:
            log.warning("no smart battery report yet: last request, the plan keeps the "
                        "label's capacity until one comes",
                        extra={"requests": self._pack_info_requests})

    def _interval_frame(self, msg_id: int, rate_hz: float) -> bytes:
        return self.codec.set_message_interval(self._target(), MAV_COMP_ID_AUTOPILOT1, msg_id,
                                               rate_hz)

    def _streams_slow(self, slow: list[int]) -> None:
        measured = {self.rates.names[k]: round(self.rates.measured_hz[k], 1) for k in slow}
        log.warning("stream rates not honoured", extra={
            "measured_hz": measured,
            "requested_hz": {self.rates.names[k]: self.rates.requested_hz[k] for k in slow},
            "request": self._rate_requests})
        if self._rate_requests < 3 and self.link_up:
            self.request_streams()

    # -------------------------------------------------------------- events and QoS

    def _events(self, events: list[Event]) -> None:
        """Hand each engine event to its handler in :meth:`_event_handlers` (by its type);
        then publish the QoS, which events may have changed."""
        for ev in events:
            handler = self._on_event.get(type(ev))
            if handler is not None:
                handler(ev)
        if events:
            self._publish_qos(events[-1].t_s)
            self._nudge_planner()

    def _nudge_planner(self) -> bool:
        """Wake the planner early when the engine's state has moved planning earlier than
        the time it waits for (a start, a new stage, a swap, the estimator learned); True
        when it was woken. Cheap enough for every message."""
        if self.engine.planning_wake_t_s() < self._planner_wait_t_s:
            self._planner_wait_t_s = math.inf  # one wake is enough: it looks again
            return self.clock.wake(self._planner_task)
        return False

    def _event_handlers(self) -> dict[type, Callable[[Any], None]]:
        """Engine event type → handler(event)."""
        return {
            MissionStarted: self._on_mission_started, StageChanged: self._on_stage_changed,
            MissionComplete: self._on_mission_complete, PlanInfeasible: self._on_plan_infeasible,
            PlanFallback: self._on_plan_fallback, StageCut: self._on_stage_cut,
            MissionSwapped: self._swapped, PackReported: self._on_pack_reported,
            BatteryMonitorStuck: self._on_battery_monitor_stuck,
        }

    def _on_mission_started(self, ev: MissionStarted) -> None:
        if self.flight_id is None:
            self.flight_id = _new_flight_id(self.cfg.state_dir / FLIGHTS_DIR,
                                            self._unix_time())
        log.info("mission started", extra={"mission": ev.mission, "t_s": ev.t_s,
                                           "flight_id": self.flight_id})
        self.statustext(f"mission {ev.mission} started")
        self._qos_cause = "mission start"
        self.notifier.status(f"flying {ev.mission}")

    def _on_stage_changed(self, ev: StageChanged) -> None:
        log.info("stage changed", extra={"previous": ev.previous,
                                         "stage": ev.current, "t_s": ev.t_s})
        self.statustext(f"stage {ev.previous} -> {ev.current}")
        self._qos_cause = f"stage start: {ev.current}"
        self.checkpoint_now()
        if self._guided:
            self.send_guided_point()

    def _on_mission_complete(self, ev: MissionComplete) -> None:
        log.info("mission complete", extra={"mission": ev.mission, "t_s": ev.t_s})
        self.statustext(f"mission {ev.mission} complete")
        if self.run_log is not None:
            self.run_log.write(ev.t_s, self.engine, self.measured_power_w, None,
                               self._confidence_margin_j())
        # the mission's record goes to the history now; a checkpoint of the complete
        # state stays behind, so that a restart on this boot, in the air, does not
        # fly the mission again (the flight ends at the disarm or a reboot)
        self.checkpoint_now()
        self._log_pack_flight()
        self._archive(self.flight_id, "mission complete")
        self.checkpoint_now()
        self._end_action()
        if self.cfg.exit_on_complete:
            self.stop()

    def _on_plan_infeasible(self, ev: PlanInfeasible) -> None:
        self._infeasible_spell(ev.t_s, ev.shortfall_j)

    def _infeasible_spell(self, t_s: float, shortfall_j: float | None) -> None:
        """The planner's "infeasible, minimum-energy plan": logged (and a STATUSTEXT) when it
        starts, when its meaning changes (another stage, or the shortfall moved by more than
        INFEASIBLE_RELOG_J and half of itself from the one last logged), and when it ends
        (the planner's own line for each infeasible plan is DEBUG)."""
        spell = self._infeasible
        stage = self.engine.stage.name if shortfall_j is not None else None
        repeats = spell.repeats
        tr = spell.step(stage, shortfall_j or 0.0)
        if tr is None:
            return
        if tr is Transition.ENDED:
            log.info("plan feasible again", extra={"t_s": t_s, "repeats": repeats})
            return
        assert shortfall_j is not None
        log.warning("plan infeasible: minimum-energy plan", extra={
            "shortfall_j": round(shortfall_j), "stage": stage, "t_s": t_s,
            "transition": tr.value, "repeats": repeats})
        self.statustext(f"plan infeasible: short {shortfall_j / 3600.0:.1f} Wh",
                        SEV_WARNING)

    def _on_plan_fallback(self, ev: PlanFallback) -> None:
        self._qos_cause = f"planner fallback: {ev.reason}"
        log.warning("planner fallback", extra={
            "reason": ev.reason, "consecutive_failures": ev.consecutive_failures})
        if ev.consecutive_failures >= MAX_PLAN_FAILURES:
            self.statustext(f"planner failing ({ev.consecutive_failures}x): "
                            "minimum-energy QoS", SEV_WARNING)

    def _on_stage_cut(self, ev: StageCut) -> None:
        if ev.planned:
            log.info("stage ended by the plan: the energy left is worth more as QoS",
                     extra={"stage": ev.stage, "t_s": ev.t_s})
            self.statustext(f"{ev.stage} ended by plan: energy kept for QoS and reserve")
            self._qos_cause = f"plan: {ev.stage} ended early"
            return
        self._qos_cause = f"reserve guard: {ev.stage} cut short"
        log.warning("stage cut short to keep the reserve", extra={
            "stage": ev.stage, "shortfall_j": round(ev.shortfall_j), "t_s": ev.t_s})
        self.statustext(f"{ev.stage} cut short: reserve kept "
                        f"(short {ev.shortfall_j / 3600.0:.1f} Wh)", SEV_WARNING)

    def _on_pack_reported(self, ev: PackReported) -> None:
        extra = {"capacity_full_mah": ev.capacity_full_mah, "used": ev.used,
                 "capacity_factor": (None if ev.capacity_factor is None
                                     else round(ev.capacity_factor, 4))}
        if ev.used:
            log.info("smart battery capacity used", extra=extra)
            self.statustext(f"pack {ev.capacity_full_mah:.0f} mAh (smart battery)")
        else:
            log.warning("smart battery report not used",
                        extra={**extra, "reason": ev.reason})
            self.statustext(f"smart battery report not used: {ev.reason}",
                            SEV_WARNING)

    def _on_battery_monitor_stuck(self, ev: BatteryMonitorStuck) -> None:
        if ev.stuck:
            log.warning("battery monitor stuck: its samples are dropped",
                        extra={"t_s": ev.t_s, "dropped": ev.dropped})
            self.statustext("battery monitor stuck: planning on the model",
                            SEV_WARNING)
        else:
            log.info("battery monitor reads again",
                     extra={"t_s": ev.t_s, "dropped": ev.dropped})
            self.statustext("battery monitor reads again")

    def _swapped(self, ev: MissionSwapped) -> None:
        pending = self._pending_swap
        if pending is not None and pending[0].name == ev.current:
            self.mission, self.mission_text = pending
            self._pending_swap = None
        else:
            self.mission = self.engine.mission
        self.publisher.close()
        self.publisher = self._make_publisher(self.mission)
        log.info("mission swapped", extra={"previous": ev.previous, "mission": ev.current,
                                           "t_s": ev.t_s})
        self.statustext(f"mission {ev.previous} -> {ev.current}")
        self._qos_cause = f"mission swapped: {ev.current}"
        try:
            atomic_write(self.cfg.state_dir / ACTIVE_MISSION_NAME,
                         self.mission_text.encode("utf-8"))
            if self._pending_swap is None:
                (self.cfg.state_dir / PENDING_MISSION_NAME).unlink(missing_ok=True)
        except OSError as exc:
            log.error("active mission not stored", extra={"error": str(exc)})
        self.checkpoint_now()
        if self._guided:
            self.send_guided_point()

    def _confidence_margin_j(self) -> float | None:
        """The margin the last plan's problem kept against the uncertainty (run log)."""
        return None if self._plan_energy is None else self._plan_energy.confidence_margin_j

    def _publish_qos(self, t_s: float) -> None:
        qos = self.engine.qos_now()
        if self.link_up or self.publisher.udp:
            self.publisher.publish(qos, t_s)
        change = self._qos_log.step(qos, self._qos_cause or "set by the engine")
        self._qos_cause = None
        if change is not None:
            log.info("qos changed", extra={**change.extra(), "t_s": t_s})

    def _sink_report(self, r: SinkReport) -> None:
        if r.outcome == "confirmed":
            log.debug("qos confirmed", extra={"node": r.node, "qos": r.qos, "value": r.value})
            return
        log.warning("qos not confirmed", extra={"node": r.node, "qos": r.qos,
                                                "value": r.value, "outcome": r.outcome,
                                                "attempts": r.attempts, "echoed": r.echoed})
        self.statustext(f"node {r.node} did not confirm {r.qos}={r.value:g} ({r.outcome})",
                        SEV_WARNING)

    # -------------------------------------------------------------- guidance

    def send_guided_point(self) -> None:
        gp = self.engine.guided_point()
        self.commands.send(CMD_DO_REPOSITION, lambda: self.codec.do_reposition(
            self._target(), MAV_COMP_ID_AUTOPILOT1, gp.lat_deg, gp.lon_deg, gp.altitude_m,
            radius_m=gp.radius_m, ccw=not gp.clockwise), "DO_REPOSITION")
        log.info("guided point", extra={"lat_deg": round(gp.lat_deg, 7),
                                        "lon_deg": round(gp.lon_deg, 7),
                                        "altitude_m": gp.altitude_m, "radius_m": gp.radius_m})

    def _end_action(self) -> None:
        """The last stage has ended: the mission's ``end_action`` with the vehicle in GUIDED
        (RTL: MAV_CMD_DO_SET_MODE; loiter: at the last guided point, where course mode sends
        it once more to clear the heading target)."""
        if self.paparazzi is not None:
            self.paparazzi.end_action()
            return
        in_guided = self._guided and self.link_up and self.mode == PLANE_MODE_GUIDED
        if self.mission.end_action == "land_sequence" and in_guided:
            # loitering at the guided point first (course mode): what the aircraft is left
            # doing if the autopilot refuses; then into its own landing sequence, in AUTO
            self.release_heading()
            self._land_start_asked = True
            self.commands.send(CMD_DO_LAND_START, lambda: self.codec.do_land_start(
                self._target(), MAV_COMP_ID_AUTOPILOT1), "DO_LAND_START")
            log.info("mission complete: end_action land_sequence, DO_LAND_START sent")
            return
        if self.mission.end_action == "rtl" and in_guided:
            self.commands.send(CMD_DO_SET_MODE, lambda: self.codec.set_mode(
                self._target(), MAV_COMP_ID_AUTOPILOT1, PLANE_MODE_RTL), "DO_SET_MODE RTL")
            log.info("mission complete: end_action rtl, RTL commanded")
            self.statustext("mission complete: RTL commanded; land it", SEV_NOTICE)
            return
        self.release_heading()  # course mode: loiter, not the last heading
        self.statustext("mission complete: the aircraft stays in GUIDED at the last "
                        "guided point; RTL or land it", SEV_NOTICE)

    def _land_start_answered(self, result: int | None) -> None:
        """The autopilot's answer to DO_LAND_START (None: none came): ACCEPTED, it flies its
        mission's landing sequence in AUTO; a refusal (FAILED: its mission has no
        DO_LAND_START, or AUTO refused) leaves it in GUIDED at the last guided point, and the
        operator is told. docs/ardupilot.md row: DO_LAND_START."""
        self._land_start_asked = False
        if result == 0:
            log.info("landing sequence started: the autopilot flies its mission's landing "
                     "in AUTO", extra={"result": result})
            self.statustext("mission complete: landing sequence started (AUTO)", SEV_NOTICE)
            return
        why = "no answer" if result is None else _MAV_RESULTS.get(result, f"result {result}")
        log.warning("landing sequence refused: the aircraft stays in GUIDED at the last "
                    "guided point", extra={"result": result, "answer": why})
        self.statustext(f"landing sequence refused ({why}): loitering in GUIDED; land it",
                        SEV_WARNING)

    async def _guidance(self) -> None:
        ticker = Ticker(self.nav_clock, 1.0 / GUIDANCE_RATE_HZ)
        step = self.guidance_step if self.paparazzi is None else self.paparazzi.step
        while True:
            t = await ticker.tick()
            step(t)

    def guidance_step(self, t_s: float) -> None:
        if self._stopping:
            return
        # nothing is commanded before the start-up checkpoint is judged, nor after an
        # autopilot reboot until its heartbeat says whether it is in the air
        in_guided = (self.link_up and self.mode == PLANE_MODE_GUIDED and self.decided
                     and not self._reboot_unjudged)
        if not in_guided:
            if self._guided:
                log.info("not commanding the vehicle", extra={
                    "mode": None if self.mode is None else plane_mode_name(self.mode),
                    "link_up": self.link_up})
            self._guided = False
            return
        e = self.engine
        if (not self._guided and not e.active and not e.complete and self.armed
                and not self.takeover_allowed()):
            return
        if not self._guided:
            self._guided = True
            self._sent_speed = self._sent_alt = None
            self._sent_course = None
            if not e.active and not e.complete and self.armed:
                self._events(e.activate(t_s))
            if e.active:
                self.send_guided_point()
        if not e.active or e.complete:
            return
        cmd = e.guidance(t_s)
        if cmd is None:
            return
        cmd = self.autopilot_limited(cmd)
        tgt = self._target()
        if self.cfg.guidance == "roll":
            # stamped with the vehicle time of the position it was computed from (ArduPlane
            # ignores the field): the SITL measures the loop's lag from it
            self._send(self.codec.set_attitude_target_roll(
                tgt, MAV_COMP_ID_AUTOPILOT1, cmd.roll_rad,
                time_boot_ms=round(t_s * 1000.0) & 0xFFFFFFFF))
        else:
            last = self._sent_course
            if (last is None or abs(_wrap_pi(cmd.course_rad - last[0])) > math.radians(1.0)
                    or t_s - last[1] >= 1.0):
                self._send(self.codec.guided_change_heading(
                    tgt, MAV_COMP_ID_AUTOPILOT1, cmd.course_rad,
                    lateral_accel_mps2=cmd.lateral_accel_limit_mps2))
                self._sent_course = (cmd.course_rad, t_s)
        self.setpoints += 1
        self.latency_ms.append((self._perf_counter() - self._nav_wall_s) * 1e3)
        self._last_cmd = cmd
        if self._sent_speed is None or abs(cmd.airspeed_mps - self._sent_speed) > 0.1:
            self._sent_speed = cmd.airspeed_mps
            v, accel = cmd.airspeed_mps, cmd.airspeed_accel_mps2
            self.commands.send(CMD_GUIDED_CHANGE_SPEED, lambda: self.codec.guided_change_speed(
                tgt, MAV_COMP_ID_AUTOPILOT1, v, accel_mps2=accel), f"GUIDED_CHANGE_SPEED {v:.1f}")
        if self._sent_alt is None or abs(cmd.altitude_m - self._sent_alt) > 0.5:
            self._sent_alt = cmd.altitude_m
            a = cmd.altitude_m
            self.commands.send(CMD_GUIDED_CHANGE_ALTITUDE,
                               lambda: self.codec.guided_change_altitude(
                                   tgt, MAV_COMP_ID_AUTOPILOT1, a),
                               f"GUIDED_CHANGE_ALTITUDE {a:.1f}")

    # -------------------------------------------------------------- parameter handshake

    def start_param_handshake(self) -> None:
        """Ask the autopilot for the parameters that bound what the daemon may do
        (PARAM_REQUEST_READ by name, each up to READ_ATTEMPTS times READ_RETRY_S apart on
        vehicle time; docs/ardupilot.md row: parameter handshake)."""
        self.autopilot_review = None
        self._reviewed_mission = None
        for name in self.params.start(self.vehicle_elapsed_s()):
            self._send_param_read(name)
        log.info("reading the autopilot's parameters", extra={"names": list(self.params.names)})

    def _send_param_read(self, name: str) -> None:
        self._send(self.codec.param_request_read(self._target(), MAV_COMP_ID_AUTOPILOT1, name))

    def poll_param_handshake(self) -> None:
        r = self.params
        if r.started_t_s is None or r.done:
            return
        for name in r.poll(self.vehicle_elapsed_s()):
            self._send_param_read(name)
        if r.done:
            self._params_read()

    def _autopilot_param(self, item: ParamValue) -> bool:
        """A PARAM_VALUE of the autopilot's that the handshake asked for: True when taken."""
        if (item.system_id != self.vehicle_system_id
                or item.component_id != MAV_COMP_ID_AUTOPILOT1 or self.params.done):
            return False
        if not self.params.on_value(item.name, item.value):
            return False
        if self.params.done:
            self._params_read()
        return True

    def _params_read(self) -> None:
        r = self.params
        waited = self.vehicle_elapsed_s() - (r.started_t_s or 0.0)
        if not r.answered:
            log.warning("the autopilot did not answer the parameter requests: flying the "
                        "mission's own limits", extra={"attempts": r.attempts,
                                                       "waited_s": round(waited, 1)})
            self.statustext(f"autopilot parameters: no answer in {waited:.0f} s; flying "
                            "the mission's own limits", SEV_WARNING)
        else:
            log.info("autopilot parameters read", extra={
                "values": dict(r.values), "absent": list(r.absent),
                "waited_s": round(waited, 2)})
        self.current_review()

    def current_review(self) -> Review | None:
        """The handshake's findings for the mission flying (again after a swap); each
        mismatch said once per mission, as a STATUSTEXT and a log line. None until the
        handshake is over."""
        if not self.params.done:
            return None
        mission = self.engine.mission
        if self.autopilot_review is not None and self._reviewed_mission is mission:
            return self.autopilot_review
        rv = review(mission, self.params.values, guidance=self.cfg.guidance)
        self.autopilot_review, self._reviewed_mission = rv, mission
        for f in rv.findings:
            log.log(logging.INFO if f.severity is Severity.INFO else logging.WARNING,
                    "autopilot parameter", extra={
                        "param": f.param, "severity": f.severity.value, "text": f.message,
                        "autopilot_value": f.autopilot_value,
                        "mission_value": f.mission_value})
        for f in rv.mismatches:
            self.statustext(f.message, SEV_ERROR if f.severity is Severity.UNSAFE
                            else SEV_WARNING)
        fl = self.engine.limit_bank(rv.bank_limit_deg)
        for note in fl.notes:  # the planner's path sizes the effective bank limit flies
            log.warning("path sizes limited by the bank limit", extra={
                "text": note, "bank_limit_deg": fl.bank_limit_deg,
                "required_radius_m": round(fl.required_radius_m, 1),
                "pinned": list(fl.pinned)})
            self.statustext(f"bank limit: {note}", SEV_WARNING)
        return rv

    def autopilot_limited(self, cmd: GuidanceCommand) -> GuidanceCommand:
        """The roll command (and course mode's lateral acceleration limit) within the
        autopilot's bank limit where it is stricter than the mission's."""
        rv = self.current_review()
        if rv is None or rv.bank_limit_deg >= rv.mission_bank_limit_deg:
            return cmd
        return limit_command(cmd, rv.bank_limit_deg)

    def takeover_allowed(self) -> bool:
        """May the daemon take control now? Not before the handshake is over (at most
        READ_ATTEMPTS × READ_RETRY_S of vehicle time), not when a parameter makes the plan
        unsafe, nor when the vehicle is further than ``takeover_max_distance_m`` from the
        mission's origin. A refusal is said once (status, STATUSTEXT, log) and holds until
        the vehicle leaves GUIDED; the parameters are then read again."""
        if self.takeover_refused is not None:
            return False
        if self.params.started_t_s is None:  # no heartbeat of the autopilot's came first
            self.start_param_handshake()
        self.poll_param_handshake()
        rv = self.current_review()
        if rv is None:
            return False
        reasons = [f.message for f in rv.unsafe]
        far = self._too_far()
        if far is not None:
            reasons.append(far)
        if not reasons:
            return True
        self.takeover_refused = "; ".join(reasons)
        log.error("take-over refused", extra={"reasons": reasons})
        for text in reasons:
            self.statustext(f"take-over refused: {text}", SEV_ERROR)
        return False

    def _too_far(self) -> str | None:
        nav, limit = self._last_nav, self.cfg.takeover_max_distance_m
        if nav is None or limit is None:
            return None
        origin = self.engine.mission.origin
        d = great_circle_m(GeoPoint(nav.lat_deg, nav.lon_deg), origin)
        if d <= limit:
            return None
        return (f"vehicle at {nav.lat_deg:.5f}, {nav.lon_deg:.5f} is {d / 1000.0:.1f} km from "
                f"the mission's origin {origin.lat_deg:.5f}, {origin.lon_deg:.5f} (limit "
                f"{limit / 1000.0:g} km, takeover_max_distance_m)")

    def _mode_changed(self, mode: int) -> None:
        if self.takeover_refused is not None and mode != PLANE_MODE_GUIDED:
            log.info("take-over refusal cleared: the vehicle left GUIDED; reading the "
                     "autopilot's parameters again")
            self.takeover_refused = None
            self.start_param_handshake()

    def autopilot_status(self) -> dict[str, Any]:
        r = self.params
        rv = self.autopilot_review
        return {
            "params": ("not asked" if r.started_t_s is None else "reading" if not r.done
                       else "read" if r.answered else "no answer"),
            "absent": list(r.absent),
            "bank_limit_deg": None if rv is None else rv.bank_limit_deg,
            "findings": [] if rv is None else [
                {"param": f.param, "severity": f.severity.value, "text": f.message}
                for f in rv.mismatches],
            "takeover_refused": self.takeover_refused,
        }

    # -------------------------------------------------------------- planner

    async def _planner(self) -> None:
        """Plan when the engine says planning is due (:meth:`MissionEngine.planning_wake_t_s`):
        wait on the vehicle clock for that time, and be woken early (:meth:`_nudge_planner`)
        when telemetry or a command moves it earlier. One solve at a time: a late solve
        still running holds the next plan back until it ends."""
        assert self._tg is not None
        self._planner_task = asyncio.current_task()
        solving: asyncio.Task[Plan | None] | None = None
        while True:
            t = self.clock.t_s
            late = solving is not None and not solving.done()
            wake = math.inf if late else self.engine.planning_wake_t_s()
            if t is None or t < wake:
                # a late solve wakes the planner when it ends (its done callback), not
                # the engine's state
                self._planner_wait_t_s = -math.inf if late else wake
                try:
                    await self.clock.until(-math.inf if t is None else wake)
                finally:
                    self._planner_wait_t_s = math.inf
                continue
            if self.engine.rule.planning is Planning.IN_LOOP:  # greedy: a step in the loop
                st = self.engine.status(t)
                self._qos_cause = (
                    "greedy step (the baseline: the next step's QoS on a proportional share "
                    f"of the energy left; usable {st.usable_energy_j / 3600.0:.2f} Wh, "
                    f"margin {st.margin_j / 3600.0:.2f} Wh)")
                events = self.engine.greedy_step(t)
                if not events:
                    self._infeasible_spell(t, None)
                self._events(events)
                self._publish_qos(t)
                continue
            try:
                request = self.engine.plan_request(t)
            except Exception:
                log.exception("planning problem could not be built")
                self._events(self.engine.plan_failed(t))
                continue
            due_t_s = (t + self.cfg.planner_deadline_s if self.cfg.planner_deadline_s
                       else request.deadline_t_s)
            solving = self._tg.create_task(self._solve(request.problem), name="solve")
            solving.add_done_callback(lambda _task: self.clock.wake(self._planner_task))
            timeout: asyncio.Future[Any] = self.clock.at(due_t_s)
            try:
                await asyncio.wait({solving, timeout}, return_when=asyncio.FIRST_COMPLETED)
            finally:
                timeout.cancel()
            now = self.clock.t_s or t
            plan = solving.result() if solving.done() else None
            if not solving.done():
                log.warning("planner late", extra={"deadline_s": due_t_s - t, "t_s": now})
            if plan is not None:  # the reason of a QoS change this plan makes
                energy = plan_energy(request.problem)
                self._qos_cause = plan_reason(plan.status.value, energy, self._plan_energy)
                self._plan_energy = energy
            self._events(self.engine.apply_plan(now, request, plan))
            if plan is not None and plan.status is not PlanStatus.INFEASIBLE_MIN_PLAN:
                self._infeasible_spell(now, None)
            self._publish_qos(now)
            if plan is not None:
                log.debug("plan", extra={"status": plan.status.value,
                                        "margin_j": round(plan.margin_j),
                                        "solve_ms": round(plan.solve_time_s * 1e3, 1),
                                        "qos": self.engine.qos_now()})

    async def _solve(self, problem: PlanningProblem) -> Plan | None:
        try:
            return await asyncio.to_thread(self.engine.solve, problem)
        except Exception:
            log.exception("planner failed")
            return None

    # -------------------------------------------------------------- periodic

    async def _telemetry(self) -> None:
        ticker = Ticker(self.clock, 1.0)
        while True:
            t = await ticker.tick()
            if self.run_log is not None:
                try:
                    self.run_log.write(t, self.engine, self.measured_power_w, self._last_cmd,
                                       self._confidence_margin_j())
                except Exception:
                    log.exception("run log failed")
            if not self.link_up or not self.decided:
                continue
            try:
                s = self.engine.status(t)
            except Exception:
                log.exception("status failed")
                continue
            ms = int(t * 1000) & 0xFFFFFFFF
            values = {"E_USE_WH": s.usable_energy_j / 3600.0,
                      "E_END_WH": s.predicted_to_end_j / 3600.0,
                      "MARGIN_WH": s.margin_j / 3600.0}
            for node in self.mission.payload.nodes:
                for q in node.qos:
                    v = s.qos.get(f"{node.name}.{q.name}")
                    if v is not None:
                        values[q.param_id[:10]] = v
            for name, v in values.items():
                if math.isfinite(v):
                    self._send(self.codec.named_value_float(name, v, time_boot_ms=ms))

    async def _retries(self) -> None:
        """Commands and QoS parameters not acknowledged in time are sent again: polled on
        vehicle time, as their clocks are (:meth:`vehicle_elapsed_s`)."""
        ticker = Ticker(self.clock, 0.25)
        while True:
            t = await ticker.tick()
            if self.paparazzi is not None:
                self.paparazzi.poll(t)
            self.commands.poll()
            self.poll_param_handshake()
            for r in self.publisher.poll():
                self._sink_report(r)

    async def _checkpointer(self) -> None:
        ticker = Ticker(self.clock, self.cfg.checkpoint_period_s)
        await ticker.tick()  # not at t0: the first one after a period
        while True:
            await ticker.tick()
            await self.write_checkpoint()

    async def _timesync(self) -> None:
        """Answer the autopilot's TIMESYNC requests, each once every task that the vehicle
        time so far woke has done its work (its setpoint sent, its plan applied): ArduPilot
        takes the answer as a round-trip measurement; a lockstep SITL waits for it before
        it steps on. ``tc1`` is the vehicle time answered for, in ns (never 0: 0 asks)."""
        while True:
            await self._timesync_asked.wait()
            self._timesync_asked.clear()
            await self.quiescence.settled()
            t_ns = max(round((self.clock.t_s or 0.0) * 1e9), 1)
            while self._timesync_due:
                self._send(self.codec.timesync(t_ns, self._timesync_due.popleft()))

    async def _heartbeat(self) -> None:
        """1 Hz of vehicle time; at least once a wall second while the vehicle is silent."""
        while True:
            self._send(self.codec.heartbeat())
            t = self.clock.t_s
            if t is None:
                await asyncio.sleep(1.0)
                continue
            due = self.clock.at(t + 1.0)
            try:
                await asyncio.wait({due}, timeout=1.0)
            finally:
                due.cancel()

    async def _watch(self) -> None:
        interval = 0.25
        wd = self.notifier.watchdog_interval_s
        last_wd = 0.0
        waiting_logged = -math.inf
        while True:
            await asyncio.sleep(interval)
            now = self._monotonic()
            if self.link_up:
                waiting_logged = -math.inf
            elif now - waiting_logged >= WAITING_LOG_S:  # once, then every minute
                waiting_logged = now
                log.info("waiting for the vehicle", extra={
                    "connection": self.cfg.connection,
                    "vehicle_system_id": self.vehicle_system_id})
            lost = self.monitor.poll(now)
            if lost is not None:
                self.link_up = False
                self.commands.clear()
                log.warning("link lost: not commanding the vehicle",
                            extra={"silence_s": round(lost.silence_s, 2)})
                self.statustext("link lost", SEV_WARNING)
                self.notifier.status("link lost: waiting for the vehicle")
            if wd is not None and now - last_wd >= wd / 2.0:
                self.notifier.watchdog()
                last_wd = now

    async def _reloader(self) -> None:
        while True:
            await self._reload.wait()
            self._reload.clear()
            self.notifier.reloading()
            path = self.cfg.mission
            log.info("SIGHUP: reloading the mission file", extra={"path": str(path)})
            try:
                text = await asyncio.to_thread(read_mission_text, path)
            except MissionError as exc:
                log.error("reload rejected: the running mission goes on",
                          extra={"error": str(exc)})
            else:
                ok, detail = await self.on_upload(text, str(path), False)
                if not ok:
                    log.error("reload rejected: the running mission goes on",
                              extra={"error": detail})
            self.notifier.ready()

    # -------------------------------------------------------------- control socket

    async def on_upload(self, text: str, source: str, now: bool) -> tuple[bool, str]:
        base = self.cfg.mission.parent
        try:
            mission = await asyncio.to_thread(parse_uploaded, text, source=source,
                                              base_dir=base)
        except MissionError as exc:
            log.warning("mission rejected", extra={"source": source, "error": str(exc)})
            return False, str(exc)
        if not self.ardupilot:
            try:
                require_section(mission)
            except ValueError as exc:
                log.warning("mission rejected", extra={"source": source, "error": str(exc)})
                return False, str(exc)
        if mission_digest(text) == mission_digest(self.mission_text) and self._pending_swap is None:
            if self.engine.complete:
                return True, (f"{mission.name} is the mission just completed: it flies again "
                              "on the next flight (after a disarm and an arming)")
            return True, f"{mission.name} is already the running mission"
        try:  # before the swap can happen (a small file, as checkpoint_now writes)
            atomic_write(self.cfg.state_dir / PENDING_MISSION_NAME, text.encode("utf-8"))
        except OSError as exc:
            log.error("pending mission not stored", extra={"error": str(exc)})
        self._pending_swap = (mission, text)
        self.engine.request_swap(mission, now=now)
        flying = self.engine.active and not self.engine.complete
        if not self.decided:
            when = ("once the vehicle is heard (the last flight resumes, or the mission is "
                    "swapped in as the next one)")
        elif now:
            when = "now"
        elif not flying:
            when = "at once (mission not flying)"
            self._events(self.engine.swap_if_idle(self.clock.t_s or 0.0))
        else:
            when = "at the end of the stage"
        log.info("mission accepted", extra={"source": source, "mission": mission.name,
                                            "when": when})
        return True, f"{mission.name} will be swapped in {when}"

    def status_dict(self) -> dict[str, Any]:
        t = self.clock.t_s or 0.0
        out: dict[str, Any] = {
            "t_s": t, "mission": self.mission.name, "link_up": self.link_up,
            "vehicle_system_id": self.vehicle_system_id,
            "mode": None if self.mode is None else plane_mode_name(self.mode),
            "armed": self.armed, "guiding": self._guided, "setpoints": self.setpoints,
            "pending_swap": None if self._pending_swap is None else self._pending_swap[0].name,
            "restored_from_t_s": self.restored_from,
            "flight": {"id": self.flight_id, "decided": self.decided,
                       "last_ended": self.last_ended},
            "streams_hz": {self.rates.names[k]: round(v, 2)
                           for k, v in self.rates.measured_hz.items()},
            "codec": asdict(self.codec.stats()), "decoder": asdict(self.decoder.stats()),
            "reader_errors": self.reader_errors,
        }
        if self.latency_ms:
            lat = sorted(self.latency_ms)
            out["setpoint_latency_ms"] = {"p50": lat[len(lat) // 2],
                                          "p99": lat[min(len(lat) - 1, int(0.99 * len(lat)))],
                                          "n": len(lat)}
        out["warnings"] = list(self.warnings)
        out["autopilot"] = self.autopilot_status()
        if self.paparazzi is not None:
            out["paparazzi"] = self.paparazzi.status()
        out["pack"] = None if self.pack is None else self.pack.status()
        try:
            s = self.engine.status(t)
            out["engine"] = asdict(s)
            # before the mission starts nothing is predicted: its margin is not yet known
            out["margin_known"] = s.active or s.complete
        except Exception as exc:
            out["engine_error"] = str(exc)
        return out


def _opt_float(v: object) -> float | None:
    return float(v) if isinstance(v, (int, float)) and math.isfinite(v) else None


def _flight_id(body: dict[str, Any]) -> str | None:
    fid = body.get("flight_id")
    if isinstance(fid, str) and fid and all(c.isalnum() or c in "-_" for c in fid):
        return fid
    return None


def _new_flight_id(flights: Path, unix_s: float) -> str:
    """The UTC time ``unix_s``, made unique among the flights already in the history."""
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(unix_s))
    name, n = stamp, 1
    while (flights / name).exists():
        n += 1
        name = f"{stamp}-{n}"
    return name


def _wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _signing_config(cfg: DaemonConfig) -> SigningConfig | None:
    s = cfg.signing
    if s is None:
        return None
    key = load_key_file(s.key_file) if s.key_file is not None else key_from_passphrase(
        s.passphrase or "")
    return SigningConfig(key=key, link_id=s.link_id, require_signed=s.require_signed)


# ======================================================================== logging


_STD_ATTRS = frozenset(vars(logging.LogRecord("x", 0, "", 0, "", None, None))) | {
    "message", "asctime", "taskName"}
_PRIORITY = {logging.CRITICAL: 2, logging.ERROR: 3, logging.WARNING: 4, logging.INFO: 6,
             logging.DEBUG: 7}


class StructuredFormatter(logging.Formatter):
    """``level logger: message key=value ...``; with journald, a ``<N>`` priority prefix
    (systemd's SyslogLevelPrefix) instead of a timestamp."""

    def __init__(self, journald: bool) -> None:
        super().__init__()
        self.journald = journald

    def format(self, record: logging.LogRecord) -> str:
        fields = " ".join(f"{k}={_fmt(v)}" for k, v in record.__dict__.items()
                          if k not in _STD_ATTRS and not k.startswith("_"))
        text = record.getMessage()
        if fields:
            text = f"{text} {fields}"
        if record.exc_info:
            text += " " + self.formatException(record.exc_info).replace("\n", " | ")
        if self.journald:
            return f"<{_PRIORITY.get(record.levelno, 6)}>{record.name}: {text}"
        stamp = time.strftime("%Y-%m-%dT%H:%M:%S", time.localtime(record.created))
        return f"{stamp} {record.levelname} {record.name}: {text}"


def _fmt(v: object) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, str):
        return json.dumps(v) if (not v or any(c in v for c in ' ="')) else v
    try:
        return json.dumps(v, separators=(",", ":"), default=str)
    except (TypeError, ValueError):
        return repr(v)


def setup_logging(verbose: int) -> None:
    handler = logging.StreamHandler(sys.stdout)
    handler.setFormatter(StructuredFormatter(journald=bool(os.environ.get("JOURNAL_STREAM"))))
    root = logging.getLogger()
    for h in list(root.handlers):
        root.removeHandler(h)
    root.addHandler(handler)
    root.setLevel(logging.DEBUG if verbose >= 2 else logging.INFO)


# ======================================================================== command


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, metavar="FILE", help="daemon config (YAML)")
    add_override_arguments(parser)


def run(args: argparse.Namespace) -> int:
    setup_logging(getattr(args, "verbose", 0))
    try:
        cfg = load_config(args.config) if args.config is not None else None
        cfg = apply_overrides(cfg, args)
        text = read_mission_text(cfg.mission)
        mission = load_mission(cfg.mission)
    except MissionError as exc:  # once, on stderr (the log goes to stdout: not twice)
        sys.stderr.write(f"emplan-mav run: {exc}\n")
        return 2
    try:
        daemon = Daemon(cfg, mission, text)
    except (OSError, ValueError) as exc:  # e.g. the signing key file
        sys.stderr.write(f"emplan-mav run: {exc}\n")
        return 2

    async def main() -> int:
        return await daemon.run()

    return asyncio.run(main())


__all__ = ["CommandTracker", "Daemon", "RateMonitor", "Ticker", "VehicleTimer", "configure",
           "main", "mission_digest", "read_checkpoint", "run", "write_checkpoint"]


def main(argv: list[str] | None = None) -> int:
    """``python -m emplan_mav.shell.daemon`` (same as ``emplan-mav run``)."""
    parser = argparse.ArgumentParser(prog="emplan-mav run")
    parser.add_argument("-v", "--verbose", action="count", default=0)
    configure(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())

"""The daemon's ``autopilot: paparazzi`` profile: the guidance output for an autopilot that
flies its own guiding vector field (issue 28; docs/paparazzi.md).

On a Paparazzi fixed-wing the flight plan's block flies ``gvf_ellipse_wp(WP, a, b, alpha)``
on board. The daemon streams no roll or course, sends no GUIDED command, SET_MODE or
ArduPlane parameter handshake. It:

* knows the flight plan's block from SCRIPT_CURRENT (sent by the module only when the block
  changes), and takes control only while that block is one the mission names
  (``mission.paparazzi.blocks``); outside them it sends nothing to the autopilot (the
  estimators go on);
* on a stage change (and at the take-over) sends SCRIPT_ITEM with the stage's block, once
  the flight plan is not in it already (a SCRIPT_ITEM to the block flown restarts it),
  confirmed by the SCRIPT_CURRENT that names it, retried, then reported (:class:`BlockSwitcher`);
* writes each tunable of the stage's path the plan moves as its autopilot setting
  (PARAM_SET, REAL32, target the vehicle's system id = AC_ID), in steps that keep the
  tunable's ``max_rate_per_s``, each confirmed by the PARAM_VALUE read back with the value
  (within float32 rounding), retried, then reported and never assumed applied
  (:class:`SettingWriter`); the engine's flown tunables are what the autopilot confirmed
  (:meth:`MissionEngine.fly_confirmed_tunables`).

The retries run on the vehicle clock (:meth:`Daemon.vehicle_elapsed_s`), as the QoS sinks'
do (``shell/sinks.py``). Frames are made by the link's codec (``shell/link/codec.py``):
pymavlink stays behind it.
"""

from __future__ import annotations

import logging
import math
import struct
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any, Literal, Protocol

from emplan_mav.core.events import Event, GuidanceCommand
from emplan_mav.core.mission.model import Mission, PaparazziSpec
from emplan_mav.core.mission.parse_paparazzi import GVF_ELLIPSE_NAMES, blocked_by
from emplan_mav.core.records import ParamValue
from emplan_mav.shell.link.codec import Codec
from emplan_mav.shell.link.decode import ScriptCount, ScriptCurrent, ScriptItemName

if TYPE_CHECKING:
    from emplan_mav.core.engine import MissionEngine

log = logging.getLogger("emplan_mav.paparazzi")

#: the module's component id (``MAV_COMP_ID_AUTOPILOT1`` in the newest copy read)
AUTOPILOT_COMPONENT = 1
#: an unanswered PARAM_SET / PARAM_REQUEST_READ / SCRIPT_ITEM is sent again after this
#: long (vehicle time): the module answers within a 10 Hz cycle or two
RETRY_S = 1.0
#: attempts of one write before it is reported unconfirmed
MAX_ATTEMPTS = 3
#: writes of a setting that failed in a row before the daemon stops writing it (reported;
#: tried again when the flight plan next enters the mission's blocks)
MAX_FAILED_WRITES = 2
#: the least vehicle time between two steps of a setting
STEP_MIN_S = 1.0
#: … and one write moves it by at most this many seconds of its rate limit
STEP_MAX_S = 2.0
#: a target this close to the flown value is not written
STEP_EPS = 1e-3
SEV_WARNING, SEV_NOTICE, SEV_INFO = 4, 5, 6


def float32(v: float) -> float:
    """``v`` as the REAL32 the wire carries."""
    return float(struct.unpack("<f", struct.pack("<f", v))[0])


def same_real32(sent: float, echoed: float) -> bool:
    """The value read back is the one written, within float32 rounding (one ulp)."""
    a = float32(sent)
    return abs(a - echoed) <= 2.0 ** -23 * max(abs(a), 1e-30) * 2.0


@dataclass(frozen=True, slots=True)
class WriteReport:
    """The outcome of one write: ``kind`` setting | block; ``outcome`` confirmed |
    unconfirmed (no answer after the attempts) | given_up (the setting is no longer
    written: MAX_FAILED_WRITES writes failed in a row)."""

    kind: str
    name: str
    value: float
    outcome: str
    attempts: int
    t_s: float


@dataclass(slots=True)
class _Pending:
    value: float | None  # None: a PARAM_REQUEST_READ (the value is not known yet)
    attempts: int
    sent_t_s: float

    def due(self, t_s: float) -> Literal["wait", "resend", "expired"]:
        """What this write in flight needs at ``t_s``: nothing yet (within ``RETRY_S`` of
        its last send), sending again (counted here), or giving up (``MAX_ATTEMPTS`` sent)."""
        if t_s - self.sent_t_s < RETRY_S:
            return "wait"
        if self.attempts < MAX_ATTEMPTS:
            self.attempts += 1
            self.sent_t_s = t_s
            return "resend"
        return "expired"


class SettingWriter:
    """One autopilot setting (a tunable's): read it, then write steps towards the target,
    each confirmed by the PARAM_VALUE read back before the next is sent."""

    def __init__(self, tunable: str, setting: str, *,
                 send_set: Callable[[str, float], None],
                 send_read: Callable[[str], None]) -> None:
        self.tunable = tunable
        self.setting = setting
        self._send_set = send_set
        self._send_read = send_read
        #: the setting's value as the autopilot last read it back (None: not yet known)
        self.flown: float | None = None
        self._flown_t_s = -math.inf
        self._pending: _Pending | None = None
        self.failed_in_row = 0
        self.given_up = False
        self.writes = 0
        self.confirmed = 0

    @property
    def pending(self) -> bool:
        return self._pending is not None

    def resume(self) -> None:
        """The flight plan entered the mission's blocks again: a given-up setting is tried
        again; a write in flight is forgotten (no longer sent again)."""
        self.given_up = False
        self.failed_in_row = 0
        self._pending = None

    def on_param_value(self, value: float, t_s: float) -> WriteReport | None:
        """The module's PARAM_VALUE for this setting: its value read back. It is what is
        flown; it confirms the write in flight when it carries that write's value."""
        self.flown, self._flown_t_s = value, t_s
        p = self._pending
        if p is None:
            return None
        if p.value is None:
            self._pending = None
            return None
        if not same_real32(p.value, value):
            return None  # an earlier write's late answer: the one in flight still waits
        self._pending = None
        self.failed_in_row = 0
        self.confirmed += 1
        return WriteReport("setting", self.setting, p.value, "confirmed", p.attempts, t_s)

    def poll(self, t_s: float, target: float | None, max_rate_per_s: float
             ) -> list[WriteReport]:
        """Retry what is due; else, once the value is known, write the next step towards
        ``target`` (None: nothing to write)."""
        if self.given_up:
            return []
        p = self._pending
        if p is not None:
            due = p.due(t_s)
            if due == "resend":
                self._send(p.value)
            if due != "expired":
                return []
            self._pending = None
            out = [WriteReport("setting", self.setting, math.nan if p.value is None
                               else p.value, "unconfirmed", p.attempts, t_s)]
            self.failed_in_row += 1
            if self.failed_in_row >= MAX_FAILED_WRITES:
                self.given_up = True
                out.append(WriteReport("setting", self.setting, out[0].value, "given_up",
                                       p.attempts, t_s))
            return out
        if self.flown is None:
            self._start(None, t_s)
            return []
        if target is None or abs(target - self.flown) <= STEP_EPS:
            return []
        waited = t_s - self._flown_t_s
        if waited < STEP_MIN_S:
            return []
        # the new value takes effect after it is sent, the last one before it was read
        # back: a step of rate × the time since keeps the mean rate, and at most
        # STEP_MAX_S of it, as the on-board GVF flies a written value at once: after a
        # long hold one write would otherwise move the ellipse under the aircraft (220 →
        # 240 m in one write on the seed-3 flight before this bound)
        step = max_rate_per_s * min(waited, STEP_MAX_S)
        nxt = self.flown + max(-step, min(step, target - self.flown))
        self._start(float32(nxt), t_s)
        return []

    def _start(self, value: float | None, t_s: float) -> None:
        self._pending = _Pending(value, 1, t_s)
        if value is not None:
            self.writes += 1
        self._send(value)

    def _send(self, value: float | None) -> None:
        if value is None:
            self._send_read(self.setting)
        else:
            self._send_set(self.setting, value)

    def status(self) -> dict[str, Any]:
        return {"setting": self.setting, "flown": self.flown, "pending": self.pending,
                "writes": self.writes, "confirmed": self.confirmed,
                "given_up": self.given_up}


class BlockSwitcher:
    """The flight plan's block (SCRIPT_CURRENT) and the SCRIPT_ITEM of each stage change."""

    def __init__(self, send_item: Callable[[int], None]) -> None:
        self._send_item = send_item
        #: the flight plan's block as the module last said (None: not said yet)
        self.current: int | None = None
        #: the stage whose block was asked for (it is asked once per stage)
        self.asked_stage: str | None = None
        self._pending: _Pending | None = None
        self.unconfirmed = 0

    def on_script_current(self, seq: int, t_s: float) -> WriteReport | None:
        self.current = seq
        p = self._pending
        if p is None or p.value is None or int(p.value) != seq:
            return None
        self._pending = None
        return WriteReport("block", str(seq), float(seq), "confirmed", p.attempts, t_s)

    def forget(self) -> None:
        """The flight plan left the mission's blocks: a SCRIPT_ITEM in flight is not
        sent again, and the stage is asked for again at the next entry."""
        self._pending = None
        self.asked_stage = None

    def poll(self, t_s: float, stage: str, index: int) -> list[WriteReport]:
        """Ask once per stage for its block (unless the flight plan is in it); retry."""
        p = self._pending
        if p is not None:
            due = p.due(t_s)
            if due == "resend":
                self._send_item(index)
            if due != "expired":
                return []
            self._pending = None
            self.unconfirmed += 1
            return [WriteReport("block", str(index), float(index), "unconfirmed",
                                p.attempts, t_s)]
        if self.asked_stage == stage:
            return []
        self.asked_stage = stage
        if self.current == index:
            return []
        self._pending = _Pending(float(index), 1, t_s)
        self._send_item(index)
        return []

    @property
    def pending(self) -> bool:
        return self._pending is not None


class BlockListReader:
    """The flight plan's block names, read once (SCRIPT_REQUEST_LIST → SCRIPT_COUNT, then
    SCRIPT_REQUEST → SCRIPT_ITEM for each block, then MISSION_ACK to end the module's list
    transaction, which holds SCRIPT_ITEM off while it lasts): for stages whose block the
    mission gives by name only. Each step retried RETRY_S apart, MAX_ATTEMPTS times."""

    def __init__(self, send_list: Callable[[], None], send_request: Callable[[int], None],
                 send_ack: Callable[[], None]) -> None:
        self._send_list = send_list
        self._send_request = send_request
        self._send_ack = send_ack
        self.count: int | None = None
        self.names: dict[int, str] = {}
        self._next = 0
        self._attempts = 0
        self._sent_t_s = -math.inf
        self.done = False
        self.failed = False

    def poll(self, t_s: float) -> bool:
        """Ask (again) what is due; True when it has just failed (no answer)."""
        if self.done or self.failed or t_s - self._sent_t_s < RETRY_S:
            return False
        if self._attempts >= MAX_ATTEMPTS:
            self.failed = True
            if self.count is not None:
                self._send_ack()  # whatever was started is ended
            return True
        self._attempts += 1
        self._sent_t_s = t_s
        if self.count is None:
            self._send_list()
        else:
            self._send_request(self._next)
        return False

    def on_count(self, count: int, t_s: float) -> None:
        if self.done or self.failed or self.count is not None:
            return
        self.count = count
        self._attempts = 0
        self._sent_t_s = -math.inf
        if count == 0:
            self._finish()
        else:
            self.poll(t_s)

    def on_item(self, seq: int, name: str, t_s: float) -> None:
        if self.done or self.failed or self.count is None or seq != self._next:
            return
        self.names[seq] = name
        self._next += 1
        self._attempts = 0
        self._sent_t_s = -math.inf
        if self._next >= self.count:
            self._finish()
        else:
            self.poll(t_s)

    def _finish(self) -> None:
        self.done = True
        self._send_ack()

    def index_of(self, name: str) -> int | None:
        for i, n in self.names.items():
            if n == name:
                return i
        return None


class OutputHost(Protocol):
    """What the profile needs of the daemon (``shell/daemon.py``)."""

    engine: MissionEngine
    codec: Codec
    link_up: bool
    armed: bool
    decided: bool
    vehicle_system_id: int
    _last_cmd: GuidanceCommand | None

    def _send(self, frame: bytes) -> None: ...
    def _events(self, events: list[Event]) -> None: ...
    def _too_far(self) -> str | None: ...
    def statustext(self, text: str, severity: int = ...) -> None: ...
    def vehicle_elapsed_s(self) -> float: ...


def require_section(mission: Mission) -> PaparazziSpec:
    """The mission's ``paparazzi:`` section; ``ValueError`` without one."""
    if mission.paparazzi is None:
        raise ValueError(f"mission {mission.name!r} has no paparazzi: section (the flight "
                         "plan's block of each stage, the centre's waypoint): the "
                         "paparazzi autopilot profile cannot fly it")
    return mission.paparazzi


class PaparazziOutput:
    """The guidance output for ``autopilot: paparazzi`` (see the module docstring)."""

    def __init__(self, host: OutputHost) -> None:
        self.host = host
        self.blocks = BlockSwitcher(self._send_item)
        self.block_list = BlockListReader(self._send_list, self._send_request, self._send_ack)
        #: each stage's block index: the mission's, else found by name in the block list
        self.indices: dict[str, int | None] = {}
        self.writers: dict[str, SettingWriter] = {}
        self._mission: Mission | None = None
        #: the daemon holds control: the flight plan is in one of the mission's blocks
        self.in_control = False
        self.refused: str | None = None
        self.sent_to_autopilot = 0
        self._setup()

    # ------------------------------------------------------------------ setup

    def _setup(self) -> None:
        """The writers of the mission flying (again after a swap)."""
        mission = self.host.engine.mission
        if mission is self._mission:
            return
        spec = require_section(mission)
        old = self.writers
        self.writers = {}
        for tunable, setting in spec.settings.items():
            earlier = (GVF_ELLIPSE_NAMES[:GVF_ELLIPSE_NAMES.index(setting)]
                       if setting in GVF_ELLIPSE_NAMES else ())
            why = blocked_by(setting, earlier)
            if why is not None:  # check refuses it; a mission built otherwise is refused here
                log.error("setting never written", extra={"tunable": tunable,
                                                          "setting": setting, "why": why})
                self.host.statustext(f"{tunable}: {setting} is never written: {why}",
                                     SEV_WARNING)
                continue
            w = old.get(tunable)
            if w is None or w.setting != setting:
                w = SettingWriter(tunable, setting, send_set=self._send_set,
                                  send_read=self._send_read)
            self.writers[tunable] = w
        self._mission = mission
        self._resolve()

    def _resolve(self) -> None:
        """Each stage's block index: the mission's, else its name's in the block list (once
        read); a name the list has at another index than the mission's is said."""
        mission = self.host.engine.mission
        spec = mission.paparazzi
        assert spec is not None
        read = self.block_list.done
        for stage, b in spec.blocks.items():
            found = None if b.name is None or not read else self.block_list.index_of(b.name)
            if b.index is not None:
                self.indices[stage] = b.index
                if read and b.name is not None and found != b.index:
                    self.host.statustext(f"stage {stage}: block {b.name!r} is at "
                                         f"{found} in the flight plan, not {b.index}: "
                                         "flying the mission's index", SEV_WARNING)
            else:
                self.indices[stage] = found
                if read and found is None:
                    self.host.statustext(f"stage {stage}: no block {b.name!r} in the flight "
                                         "plan: the daemon cannot switch to it", SEV_WARNING)

    def _names_needed(self) -> bool:
        spec = self.host.engine.mission.paparazzi
        return spec is not None and any(b.index is None for b in spec.blocks.values())

    def _spec(self) -> PaparazziSpec:
        self._setup()
        spec = self.host.engine.mission.paparazzi
        assert spec is not None
        return spec

    # ------------------------------------------------------------------ sending

    def _target(self) -> int:
        return self.host.vehicle_system_id  # PARAM_SET is taken only for AC_ID

    def _send_set(self, setting: str, value: float) -> None:
        self.sent_to_autopilot += 1
        self.host._send(self.host.codec.param_set(self._target(), AUTOPILOT_COMPONENT,
                                                  setting, value))
        log.debug("setting written", extra={"setting": setting, "value": value})

    def _send_read(self, setting: str) -> None:
        self.sent_to_autopilot += 1
        self.host._send(self.host.codec.param_request_read(self._target(),
                                                           AUTOPILOT_COMPONENT, setting))

    def _send_list(self) -> None:
        self.sent_to_autopilot += 1
        self.host._send(self.host.codec.script_request_list(self._target(),
                                                            AUTOPILOT_COMPONENT))
        log.info("reading the flight plan's blocks")

    def _send_request(self, seq: int) -> None:
        self.sent_to_autopilot += 1
        self.host._send(self.host.codec.script_request(self._target(), AUTOPILOT_COMPONENT,
                                                       seq))

    def _send_ack(self) -> None:
        self.sent_to_autopilot += 1
        self.host._send(self.host.codec.mission_ack(self._target(), AUTOPILOT_COMPONENT))

    def on_script_count(self, item: ScriptCount) -> None:
        self.block_list.on_count(item.count, self.host.vehicle_elapsed_s())
        self._list_progress()

    def on_script_item(self, item: ScriptItemName) -> None:
        self.block_list.on_item(item.seq, item.name, self.host.vehicle_elapsed_s())
        self._list_progress()

    def _list_progress(self) -> None:
        if self.block_list.done:
            log.info("flight plan's blocks read", extra={"blocks": self.block_list.names})
            self._resolve()

    def _send_item(self, index: int) -> None:
        self.sent_to_autopilot += 1
        self.host._send(self.host.codec.script_item(self._target(), AUTOPILOT_COMPONENT,
                                                    index))
        log.info("flight-plan block asked for", extra={"block": index})

    # ------------------------------------------------------------------ received

    def on_param_value(self, item: ParamValue) -> bool:
        """A PARAM_VALUE of the autopilot's for a setting written: True when taken."""
        if (item.system_id != self.host.vehicle_system_id
                or item.component_id != AUTOPILOT_COMPONENT):
            return False
        name = item.name.rstrip("\0")
        taken = False
        for w in self.writers.values():
            if w.setting == name:
                taken = True
                r = w.on_param_value(item.value, self.host.vehicle_elapsed_s())
                # what the autopilot reads back is what it flies: the engine follows it
                self.host.engine.fly_confirmed_tunables({w.tunable: item.value})
                if r is not None:
                    self._report(r)
        return taken

    def on_script_current(self, item: ScriptCurrent) -> None:
        prev = self.blocks.current
        r = self.blocks.on_script_current(item.seq, self.host.vehicle_elapsed_s())
        if prev != item.seq:
            log.info("flight-plan block", extra={"block": item.seq, "previous": prev,
                                                 "mission_block": self._stage_of(item.seq)})
        if r is not None:
            self._report(r)

    def _stage_of(self, index: int | None) -> str | None:
        if index is None:
            return None
        self._spec()
        for stage, i in self.indices.items():
            if i == index:
                return stage
        return None

    # ------------------------------------------------------------------ decisions

    def mission_block(self) -> bool:
        """Is the flight plan in one of the mission's blocks (as the module last said)?"""
        return self._stage_of(self.blocks.current) is not None

    def step(self, t_s: float) -> None:
        """The guidance tick: take or hand back control by the flight plan's block; while
        in control, follow the plan (engine) and write the stage's block and settings."""
        h = self.host
        inside = h.link_up and h.decided and self.mission_block()
        if not inside:
            if self.in_control:
                log.info("flight plan outside the mission's blocks: not writing",
                         extra={"block": self.blocks.current, "link_up": h.link_up})
                self.blocks.forget()
            self.in_control = False
            return
        e = h.engine
        if not self.in_control:
            if not e.active and not e.complete:
                if not h.armed:
                    return
                if self.refused is None:
                    far = h._too_far()
                    if far is not None:
                        self.refused = far
                        log.error("take-over refused", extra={"reasons": [far]})
                        h.statustext(f"take-over refused: {far}", 3)
                if self.refused is not None:
                    return
                h._events(e.activate(t_s))
            self.in_control = True
            for w in self.writers.values():
                w.resume()
            log.info("flight plan in the mission's blocks: writing settings and blocks",
                     extra={"block": self.blocks.current, "stage": e.stage.name})
        if not e.active or e.complete:
            return
        cmd = e.guidance(t_s)  # the plan's targets followed (its roll command is not sent)
        if cmd is not None:  # the run log's cross-track to the mission's path; no command
            h._last_cmd = replace(cmd, roll_rad=math.nan, course_rad=math.nan)
        self._write(t_s)

    def _write(self, t_s: float) -> None:
        e = self.host.engine
        spec = self._spec()
        stage = e.stage
        now = self.host.vehicle_elapsed_s()
        index = self.indices.get(stage.name) if stage.name in spec.blocks else None
        if index is not None:
            for r in self.blocks.poll(now, stage.name, index):
                self._report(r)
        path = e.mission.paths[stage.path]
        # the engine's own slew (in guidance) is undone: flown is what was confirmed
        targets = e.fly_confirmed_tunables(
            {n: w.flown for n, w in self.writers.items() if w.flown is not None})
        if index is None or self.blocks.current != index:
            return  # the settings are the stage's block's: written only inside it
        for t in path.tunables:
            name = f"{path.name}.{t.name}"
            w = self.writers.get(name)
            if w is None:
                continue
            for r in w.poll(now, targets.get(name), t.max_rate_per_s):
                self._report(r)

    def poll(self, t_s: float) -> None:
        """The retries tick (4 Hz of vehicle time, whatever the position's rate): the
        block list read when a stage's block is named only (once the link is up: the one
        thing sent outside the mission's blocks, a read); the writes in flight retried, the
        next steps written, while in control."""
        self._spec()
        if (self.host.link_up and self._names_needed() and not self.block_list.done
                and self.block_list.poll(self.host.vehicle_elapsed_s())):
            log.warning("the flight plan's blocks could not be read",
                        extra={"read": self.block_list.names})
            self.host.statustext("flight plan's block list not read: stages named "
                                 "without an index cannot be flown", SEV_WARNING)
        if self.in_control and self.host.link_up and self.mission_block():
            e = self.host.engine
            if e.active and not e.complete:
                self._write(t_s)

    def end_action(self) -> None:
        """The last stage ended: the flight plan flies on in the last stage's block; the
        daemon writes nothing more (it sends no mode change on Paparazzi)."""
        self.host.statustext("mission complete: the flight plan flies on in its block; "
                             "take it to landing from the GCS", SEV_NOTICE)

    def _report(self, r: WriteReport) -> None:
        if r.outcome == "confirmed":
            log.debug("write confirmed", extra={"kind": r.kind, "item": r.name,
                                                "value": r.value, "attempts": r.attempts})
            return
        log.warning("write not confirmed", extra={
            "kind": r.kind, "item": r.name, "value": r.value, "outcome": r.outcome,
            "attempts": r.attempts, "t_s": r.t_s})
        what = (f"block {r.name}" if r.kind == "block"
                else f"{r.name}={r.value:g}" if math.isfinite(r.value) else f"read {r.name}")
        text = (f"autopilot did not confirm {what} ({r.attempts} attempts): not applied"
                if r.outcome == "unconfirmed" else
                f"autopilot setting {r.name} not written any more: {MAX_FAILED_WRITES} "
                "writes unconfirmed")
        self.host.statustext(text, SEV_WARNING)

    def status(self) -> dict[str, Any]:
        return {"block": self.blocks.current, "mission_block": self.mission_block(),
                "block_indices": dict(self.indices),
                "in_control": self.in_control, "refused": self.refused,
                "block_pending": self.blocks.pending,
                "blocks_unconfirmed": self.blocks.unconfirmed,
                "settings": {n: w.status() for n, w in self.writers.items()},
                "sent_to_autopilot": self.sent_to_autopilot}

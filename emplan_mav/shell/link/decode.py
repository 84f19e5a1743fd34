"""Messages → frozen records (``emplan_mav.core.records``) and link events.

Decoding happens once, here, at the boundary. Every MAVLink sentinel becomes ``None``; a
record whose required field is not finite is dropped and counted. Telemetry is taken only
from the vehicle's autopilot component; HEARTBEATs are decoded from every component.

A total battery voltage of exactly 0 V is also None: autopilots without a voltage sensor
send 0 (ArduPilot's SYS_STATUS), and no flying aircraft has a 0 V battery.

Time: records carry the vehicle clock. Messages with ``time_boot_ms`` (ATTITUDE,
GLOBAL_POSITION_INT, LOCAL_POSITION_NED, SYSTEM_TIME, ...) advance a :class:`VehicleClock`;
messages without one (BATTERY_STATUS, SYS_STATUS, SMART_BATTERY_INFO, VFR_HUD, WIND,
HEARTBEAT) are stamped with the latest vehicle time, and dropped (counted ``no_clock``)
until the first one is seen — except HEARTBEAT, which is stamped 0.0 then, so the vehicle
can be found before it streams anything. Time running backwards by more than
``reboot_threshold_s`` is a vehicle reboot (:class:`VehicleRebooted`); smaller steps back
are reordered datagrams and never move the clock back.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, fields

from emplan_mav.core.records import (
    AirDataRecord,
    AttitudeRecord,
    BatteryRecord,
    HeartbeatRecord,
    LocalPositionRecord,
    NavRecord,
    ParamValue,
    SmartBatteryRecord,
    WindRecord,
)
from emplan_mav.shell.link.codec import Message, message_id

Record = (BatteryRecord | NavRecord | LocalPositionRecord | AttitudeRecord | AirDataRecord
          | WindRecord | HeartbeatRecord | SmartBatteryRecord)

_RECORD_TYPES = frozenset({BatteryRecord, NavRecord, LocalPositionRecord, AttitudeRecord,
                           AirDataRecord, WindRecord, HeartbeatRecord, SmartBatteryRecord})
#: decoded from any component (events), and vehicle telemetry (``Decoder._handlers``)
_EVENT_NAMES = ("HEARTBEAT", "PARAM_VALUE", "STATUSTEXT", "TIMESYNC", "SCRIPT_CURRENT",
                "SCRIPT_COUNT", "SCRIPT_ITEM")
_TELEMETRY_NAMES = ("BATTERY_STATUS", "SYS_STATUS", "SMART_BATTERY_INFO", "GLOBAL_POSITION_INT",
                    "LOCAL_POSITION_NED", "ATTITUDE", "VFR_HUD", "WIND", "COMMAND_ACK",
                    "MESSAGE_INTERVAL", "SYSTEM_TIME")
_U16_MAX = 0xFFFF
_TWO_PI = 2.0 * math.pi


# --------------------------------------------------------------------------- events


@dataclass(frozen=True, slots=True)
class VehicleRebooted:
    """The vehicle clock jumped back: the autopilot restarted (its energy counters too)."""

    t_s: float
    previous_t_s: float


@dataclass(frozen=True, slots=True)
class CommandAck:
    t_s: float
    command: int
    result: int  # MAV_RESULT
    system_id: int
    component_id: int

    @property
    def accepted(self) -> bool:
        return self.result == 0  # MAV_RESULT_ACCEPTED

    @property
    def in_progress(self) -> bool:
        """MAV_RESULT_IN_PROGRESS: the final acknowledgement follows."""
        return self.result == 5

    @property
    def refused(self) -> bool:
        """DENIED, UNSUPPORTED or FAILED: asking again will not help, where
        TEMPORARILY_REJECTED and CANCELLED say "not now" and may."""
        return self.result in (2, 3, 4)


@dataclass(frozen=True, slots=True)
class MessageInterval:
    """The vehicle's answer to SET/GET_MESSAGE_INTERVAL: ``rate_hz`` None = disabled."""

    t_s: float
    msg_id: int
    rate_hz: float | None


@dataclass(frozen=True, slots=True)
class StatusText:
    t_s: float
    severity: int
    text: str
    system_id: int
    component_id: int


@dataclass(frozen=True, slots=True)
class TimesyncRequest:
    """The autopilot's TIMESYNC request (``tc1`` 0): answer with ``ts1_ns`` echoed.

    ArduPilot broadcasts one now and then to measure a companion's round trip; the SITL's
    lockstep sends one after every tick it talked in and waits for the answer.
    """

    t_s: float
    ts1_ns: int


@dataclass(frozen=True, slots=True)
class ScriptCurrent:
    """Paparazzi's SCRIPT_CURRENT: the flight plan's block is now ``seq``. Sent only when
    the block changed (never for block 0 at boot; docs/paparazzi.md row SCRIPT_CURRENT)."""

    t_s: float
    seq: int


@dataclass(frozen=True, slots=True)
class ScriptCount:
    """Paparazzi's SCRIPT_COUNT: the flight plan has ``count`` blocks (the answer to
    SCRIPT_REQUEST_LIST; docs/paparazzi.md row SCRIPT_ITEM)."""

    t_s: float
    count: int


@dataclass(frozen=True, slots=True)
class ScriptItemName:
    """Paparazzi's SCRIPT_ITEM answering SCRIPT_REQUEST: block ``seq`` is ``name``."""

    t_s: float
    seq: int
    name: str


@dataclass(frozen=True, slots=True)
class LinkLost:
    """No vehicle heartbeat for ``silence_s`` (wall clock)."""

    silence_s: float


@dataclass(frozen=True, slots=True)
class LinkRestored:
    outage_s: float


LinkEvent = (VehicleRebooted | CommandAck | ParamValue | MessageInterval | StatusText
             | TimesyncRequest | ScriptCurrent | ScriptCount | ScriptItemName | LinkLost
             | LinkRestored)
Item = Record | LinkEvent


# --------------------------------------------------------------------------- clock


class VehicleClock:
    """Tracks the vehicle's ``time_boot_ms``; reports reboots."""

    def __init__(self, reboot_threshold_s: float = 3.0) -> None:
        self.reboot_threshold_s = reboot_threshold_s
        self._t_s: float | None = None

    @property
    def t_s(self) -> float | None:
        """Latest vehicle time (s), None before any time-carrying message."""
        return self._t_s

    def observe(self, time_boot_ms: int) -> VehicleRebooted | None:
        t = time_boot_ms / 1000.0
        prev = self._t_s
        if prev is None or t >= prev:
            self._t_s = t
            return None
        if prev - t > self.reboot_threshold_s:
            self._t_s = t
            return VehicleRebooted(t_s=t, previous_t_s=prev)
        return None  # reordered: keep the clock where it is


# --------------------------------------------------------------------------- stats


@dataclass(frozen=True, slots=True)
class DecodeStats:
    records: int = 0
    events: int = 0
    ignored: int = 0  # message types not decoded here
    not_autopilot: int = 0
    no_clock: int = 0
    nonfinite: int = 0
    no_position: int = 0
    superseded: int = 0  # SYS_STATUS battery while BATTERY_STATUS is flowing
    reboots: int = 0

    @property
    def dropped(self) -> int:
        return self.not_autopilot + self.no_clock + self.nonfinite + self.no_position


def _fin(*xs: float) -> bool:
    isfinite = math.isfinite
    return all(map(isfinite, xs))


class Decoder:
    """Turns :class:`Message` into records and events.

    ``vehicle_system_id`` None accepts telemetry from any system (let the codec filter).
    ``sys_status_battery``: "fallback" emits the SYS_STATUS battery only when no
    BATTERY_STATUS (id 0) was seen in the last ``fallback_window_s`` of vehicle time.

    :attr:`DECODED_IDS`: the message ids it reads fields of; every other message is only
    counted (``ignored``), so a codec need not decode it (``Codec(decode_ids=...)``).
    """

    DECODED_IDS = frozenset(message_id(n) for n in (*_EVENT_NAMES, *_TELEMETRY_NAMES))

    def __init__(self, *, vehicle_system_id: int | None = None,
                 autopilot_component_id: int = 1, reboot_threshold_s: float = 3.0,
                 sys_status_battery: str = "fallback",
                 fallback_window_s: float = 5.0) -> None:
        if sys_status_battery not in ("fallback", "always", "never"):
            raise ValueError("sys_status_battery must be fallback, always or never")
        self.vehicle_system_id = vehicle_system_id
        self.autopilot_component_id = autopilot_component_id
        self.clock = VehicleClock(reboot_threshold_s)
        self._sys_status_battery = sys_status_battery
        self._fallback_window_s = fallback_window_s
        self._last_battery_status_t: float | None = None
        self._c: dict[str, int] = {f.name: 0 for f in fields(DecodeStats)}
        self._handlers: dict[str, Callable[[Message, float], Item | None]] = {
            "BATTERY_STATUS": self._battery_status,
            "SYS_STATUS": self._sys_status,
            "SMART_BATTERY_INFO": self._smart_battery_info,
            "GLOBAL_POSITION_INT": self._global_position_int,
            "LOCAL_POSITION_NED": self._local_position_ned,
            "ATTITUDE": self._attitude,
            "VFR_HUD": self._vfr_hud,
            "WIND": self._wind,
            "COMMAND_ACK": self._command_ack,
            "MESSAGE_INTERVAL": self._message_interval,
            "SYSTEM_TIME": lambda m, t: None,
        }
        assert tuple(self._handlers) == _TELEMETRY_NAMES
        self._timed: dict[int, bool] = {}  # message id -> has time_boot_ms

    def stats(self) -> DecodeStats:
        return DecodeStats(**self._c)

    def is_autopilot(self, msg: Message) -> bool:
        return (msg.component_id == self.autopilot_component_id
                and (self.vehicle_system_id is None
                     or msg.system_id == self.vehicle_system_id))

    def decode(self, msg: Message) -> list[Item]:
        """Records/events for one message (usually 0 or 1; a reboot event comes first)."""
        out: list[Item] = []
        c = self._c
        name = msg.name
        # messages that are not vehicle telemetry: any component
        if name == "HEARTBEAT":
            out.append(self._heartbeat(msg))
        elif name == "PARAM_VALUE":
            index = int(msg.get("param_index"))
            out.append(ParamValue(self.clock.t_s or 0.0, str(msg.get("param_id")),
                                  float(msg.get("param_value")), msg.system_id,
                                  msg.component_id, int(msg.get("param_type")),
                                  None if index in (-1, 0xFFFF) else index,
                                  int(msg.get("param_count"))))
        elif name == "STATUSTEXT":
            out.append(StatusText(self.clock.t_s or 0.0, int(msg.get("severity")),
                                  str(msg.get("text")), msg.system_id, msg.component_id))
        elif name == "TIMESYNC" and self.is_autopilot(msg) and int(msg.get("tc1")) == 0:
            # no clock needed: the lockstep SITL asks before its first tick
            out.append(TimesyncRequest(self.clock.t_s or 0.0, int(msg.get("ts1"))))
        elif name == "SCRIPT_CURRENT" and self.is_autopilot(msg):
            # no clock needed: sent once per block change, it must not be lost
            out.append(ScriptCurrent(self.clock.t_s or 0.0, int(msg.get("seq"))))
        elif name == "SCRIPT_COUNT" and self.is_autopilot(msg):
            out.append(ScriptCount(self.clock.t_s or 0.0, int(msg.get("count"))))
        elif name == "SCRIPT_ITEM" and self.is_autopilot(msg):
            out.append(ScriptItemName(self.clock.t_s or 0.0, int(msg.get("seq")),
                                      _text(msg.get("name")) or ""))
        elif name not in self._handlers:
            c["ignored"] += 1
            return out
        elif not self.is_autopilot(msg):
            c["not_autopilot"] += 1
            return out
        else:
            t_s: float | None
            timed = self._timed.get(msg.msg_id)
            if timed is None:
                timed = self._timed[msg.msg_id] = msg.has("time_boot_ms")
            if timed:
                boot_ms = int(msg.get("time_boot_ms"))
                event = self.clock.observe(boot_ms)
                if event is not None:
                    c["reboots"] += 1
                    self._last_battery_status_t = None
                    out.append(event)
                t_s = boot_ms / 1000.0
            else:
                t_s = self.clock.t_s
            if t_s is None:
                c["no_clock"] += 1
            else:
                item = self._handlers[name](msg, t_s)
                if item is not None:
                    out.append(item)
        for it in out:
            c["records" if type(it) in _RECORD_TYPES else "events"] += 1
        return out

    # ---------------------------------------------------------------- handlers

    def _heartbeat(self, m: Message) -> HeartbeatRecord:
        return HeartbeatRecord(
            t_s=self.clock.t_s or 0.0, system_id=m.system_id, component_id=m.component_id,
            mav_type=int(m.get("type")), autopilot=int(m.get("autopilot")),
            base_mode=int(m.get("base_mode")), custom_mode=int(m.get("custom_mode")),
            system_status=int(m.get("system_status")))

    def _battery_status(self, m: Message, t_s: float) -> BatteryRecord:
        cells = [int(v) for v in m.get("voltages") if int(v) != _U16_MAX]
        ext = [int(v) for v in m.get("voltages_ext") if int(v) not in (0, _U16_MAX)]
        total_mv = sum(cells) + sum(ext)
        voltage_v = total_mv / 1000.0 if cells and total_mv > 0 else None
        current = int(m.get("current_battery"))
        consumed = int(m.get("current_consumed"))
        energy = int(m.get("energy_consumed"))
        battery_id = int(m.get("id"))
        if battery_id == 0:
            self._last_battery_status_t = t_s
        return BatteryRecord(
            t_s=t_s, voltage_v=voltage_v,
            current_a=None if current == -1 else current / 100.0,
            current_consumed_mah=None if consumed == -1 else float(consumed),
            energy_consumed_j=None if energy == -1 else energy * 100.0,
            remaining_frac=_remaining(int(m.get("battery_remaining"))),
            battery_id=battery_id, source="BATTERY_STATUS")

    def _sys_status(self, m: Message, t_s: float) -> BatteryRecord | None:
        if self._sys_status_battery == "never":
            return None
        last = self._last_battery_status_t
        if (self._sys_status_battery == "fallback" and last is not None
                and 0.0 <= t_s - last <= self._fallback_window_s):
            self._c["superseded"] += 1
            return None
        mv = int(m.get("voltage_battery"))
        current = int(m.get("current_battery"))
        return BatteryRecord(
            t_s=t_s, voltage_v=None if mv in (0, _U16_MAX) else mv / 1000.0,
            current_a=None if current == -1 else current / 100.0,
            remaining_frac=_remaining(int(m.get("battery_remaining"))),
            battery_id=0, source="SYS_STATUS")

    def _smart_battery_info(self, m: Message, t_s: float) -> SmartBatteryRecord:
        def mah(key: str) -> float | None:
            v = int(m.get(key))
            return float(v) if v > 0 else None  # -1: not provided (0 is no capacity either)

        cycles, cells = int(m.get("cycle_count")), int(m.get("cells_in_series"))
        serial = _text(m.get("serial_number"))
        return SmartBatteryRecord(
            t_s=t_s, battery_id=int(m.get("id")), capacity_full_mah=mah("capacity_full"),
            capacity_design_mah=mah("capacity_full_specification"),
            cycle_count=None if cycles == _U16_MAX else cycles,
            cells_in_series=cells if cells > 0 else None, serial_number=serial)

    def _global_position_int(self, m: Message, t_s: float) -> NavRecord | None:
        lat, lon = int(m.get("lat")), int(m.get("lon"))
        if (lat == 0 and lon == 0) or abs(lat) > 900_000_000 or abs(lon) > 1_800_000_000:
            self._c["no_position"] += 1  # ArduPilot sends 0,0 before it has a position
            return None
        hdg = int(m.get("hdg"))
        return NavRecord(
            t_s=t_s, lat_deg=lat * 1e-7, lon_deg=lon * 1e-7,
            alt_amsl_m=int(m.get("alt")) / 1000.0,
            relative_alt_m=int(m.get("relative_alt")) / 1000.0,
            vn_mps=int(m.get("vx")) / 100.0, ve_mps=int(m.get("vy")) / 100.0,
            vd_mps=int(m.get("vz")) / 100.0,
            heading_rad=None if hdg == _U16_MAX else math.radians(hdg / 100.0))

    def _local_position_ned(self, m: Message, t_s: float) -> LocalPositionRecord | None:
        v = [float(m.get(k)) for k in ("x", "y", "z", "vx", "vy", "vz")]
        if not _fin(*v):
            self._c["nonfinite"] += 1
            return None
        return LocalPositionRecord(t_s, *v)

    def _attitude(self, m: Message, t_s: float) -> AttitudeRecord | None:
        v = [float(m.get(k)) for k in ("roll", "pitch", "yaw", "rollspeed", "pitchspeed",
                                        "yawspeed")]
        if not _fin(*v):
            self._c["nonfinite"] += 1
            return None
        return AttitudeRecord(t_s, *v)

    def _vfr_hud(self, m: Message, t_s: float) -> AirDataRecord | None:
        v = [float(m.get(k)) for k in ("airspeed", "groundspeed", "alt", "climb")]
        if not _fin(*v):
            self._c["nonfinite"] += 1
            return None
        return AirDataRecord(t_s, v[0], v[1], v[2], v[3], throttle_pct=float(m.get("throttle")))

    def _wind(self, m: Message, t_s: float) -> WindRecord | None:
        direction, speed = float(m.get("direction")), float(m.get("speed"))
        speed_z = float(m.get("speed_z"))
        if not _fin(direction, speed):
            self._c["nonfinite"] += 1
            return None
        # ArduPlane: direction = degrees(atan2(-wind.y, -wind.x)), where the wind comes FROM
        return WindRecord(t_s, math.radians(direction) % _TWO_PI, speed,
                          speed_z if math.isfinite(speed_z) else 0.0)

    def _command_ack(self, m: Message, t_s: float) -> CommandAck:
        return CommandAck(t_s, int(m.get("command")), int(m.get("result")), m.system_id,
                          m.component_id)

    def _message_interval(self, m: Message, t_s: float) -> MessageInterval:
        us = int(m.get("interval_us"))
        return MessageInterval(t_s, int(m.get("message_id")), None if us <= 0 else 1e6 / us)


def _text(v: object) -> str | None:
    """A MAVLink char[] field: None when empty (first char NUL: not provided)."""
    raw = v.decode("ascii", errors="replace") if isinstance(v, bytes) else str(v)
    text = raw.split("\x00", 1)[0].strip()
    return text or None


def _remaining(pct: int) -> float | None:
    return None if pct == -1 or not 0 <= pct <= 100 else pct / 100.0


class LinkMonitor:
    """Link loss on the wall clock: lost after ``timeout_s`` without a vehicle heartbeat."""

    def __init__(self, timeout_s: float = 2.0) -> None:
        self.timeout_s = timeout_s
        self._last: float | None = None
        self._lost_since: float | None = None

    @property
    def up(self) -> bool:
        return self._last is not None and self._lost_since is None

    def heartbeat(self, wall_s: float) -> LinkRestored | None:
        """Call on each vehicle HEARTBEAT."""
        event = None
        if self._lost_since is not None:
            event = LinkRestored(outage_s=wall_s - self._lost_since)
            self._lost_since = None
        self._last = wall_s
        return event

    def poll(self, wall_s: float) -> LinkLost | None:
        """Call periodically; returns LinkLost once per outage."""
        if self._last is None or self._lost_since is not None:
            return None
        silence = wall_s - self._last
        if silence > self.timeout_s:
            self._lost_since = self._last
            return LinkLost(silence_s=silence)
        return None


__all__ = [
    "CommandAck",
    "DecodeStats",
    "Decoder",
    "Item",
    "LinkEvent",
    "LinkLost",
    "LinkMonitor",
    "LinkRestored",
    "MessageInterval",
    "ParamValue",
    "Record",
    "ScriptCount",
    "ScriptCurrent",
    "ScriptItemName",
    "StatusText",
    "VehicleClock",
    "VehicleRebooted",
]

"""ArduPlane-like MAVLink 2 endpoint (ardupilotmega dialect): the bridge's only pymavlink user.

What it emulates, with ArduPlane's units and sentinels:

* HEARTBEAT (MAV_TYPE_FIXED_WING, MAV_AUTOPILOT_ARDUPILOTMEGA, ArduPlane ``custom_mode``),
  SYS_STATUS, BATTERY_STATUS, GLOBAL_POSITION_INT, LOCAL_POSITION_NED, ATTITUDE, VFR_HUD,
  WIND (ArduPilot dialect: ``direction`` is where the wind comes FROM, degrees), SYSTEM_TIME;
  all on the simulated clock.  BATTERY_STATUS as ``GCS_MAVLINK::send_battery_status`` does for
  a monitor without cell voltages: the pack voltage in ``voltages[0]`` (mV; split over fields
  above 65534 mV), the other fields UINT16_MAX, ``voltages_ext`` 0, temperature INT16_MAX,
  ``current_battery`` cA (-1 unknown), ``current_consumed`` mAh (-1), ``energy_consumed`` hJ
  (Wh·36; -1), ``battery_remaining`` % (-1), ``time_remaining`` 0 (unknown).
* Stream intervals: defaults below; MAV_CMD_SET_MESSAGE_INTERVAL (0 = default, -1 = off),
  MAV_CMD_GET_MESSAGE_INTERVAL, MAV_CMD_REQUEST_MESSAGE; each answered by COMMAND_ACK.
  With a smart battery (``smart_battery``, given only when the scenario's firmware has the
  message, ``autopilot_smart_battery_info``), MAV_CMD_REQUEST_MESSAGE for SMART_BATTERY_INFO
  is answered as ArduPilot's ``send_mavlink_smart_battery_info`` does; without, FAILED, as
  mainline's ``handle_command_request_message`` answers a message its
  ``mavlink_id_to_ap_message_id`` does not map. A smart pack's BATTERY_STATUS is an SMBus
  monitor's either way (the bridge fills it): no energy counter, the consumed charge the
  gauge's full-charge less its remaining capacity.
* Modes: SET_MODE (ACKed as ArduPilot does, with ``command`` = 11, the SET_MODE message id) and
  MAV_CMD_DO_SET_MODE. MAV_CMD_DO_LAND_START: ACCEPTED and AUTO when the scenario declares
  the autopilot's mission has a DO_LAND_START item (``autopilot_mission_land_start``), else
  FAILED, as ``GCS_MAVLINK_Plane`` answers.
* GUIDED: SET_ATTITUDE_TARGET with ArduPlane's type_mask semantics.  ArduPlane inverts the
  mask; the attitude-ignore bit (128) CLEAR forces roll, pitch and yaw from the quaternion;
  with bit 128 SET, a clear body-rate-ignore bit selects that axis alone (bit 1 roll, 2 pitch,
  4 yaw).  **Roll only: type_mask = 0b11000110 = 198** (attitude ignored, roll-rate bit clear,
  pitch/yaw-rate bits set, throttle ignored); clear bit 64 to force the throttle as well.
  Ignored outside GUIDED.  Each forced axis times out after 3 s (``guided_timeout_s``).
* MAV_CMD_DO_REPOSITION (guided point, loiter radius in param3, param4 ≠ 0 → CCW; FAILED
  unless in GUIDED or param2 has MAV_DO_REPOSITION_FLAGS_CHANGE_MODE), MAV_CMD_GUIDED_CHANGE_
  SPEED / _ALTITUDE / _HEADING (FAILED outside GUIDED, DENIED for bad arguments), as
  ``GCS_MAVLINK_Plane`` does.  COMMAND_LONG is converted to COMMAND_INT semantics as
  ArduPilot does (x, y = param5, param6 in degrees; z = param7; relative-altitude frame).
* TIMESYNC as ``GCS_MAVLINK::handle_timesync`` / ``send_timesync`` do: a request (``tc1``
  0) is answered with ``tc1`` our time in ns and ``ts1`` echoed; :meth:`VehicleEndpoint.
  send_timesync` asks (``ts1`` = boot time in ns + system id), and only the answer with
  that ``ts1`` counts (:attr:`VehicleEndpoint.timesync_answered`). ArduPilot only logs the
  round trip; the lockstep (:mod:`emplan_sim.lockstep`) waits for the answer.
* The payload computer answers as its own component(s): one per distinct
  ``QosParam.component_id`` (default ``payload_component_id``), each with HEARTBEAT
  (MAV_TYPE_ONBOARD_CONTROLLER) and PARAM_SET / PARAM_REQUEST_READ / PARAM_REQUEST_LIST →
  PARAM_VALUE (REAL32; index and count within that component).  A refused PARAM_SET (out of
  range) is answered with the value still in force, as a parameter server does.

Signing (``signing_key``, 32 bytes): every frame sent is signed (MAVLink 2, link id the
channel, timestamps from the wall clock as the signing spec asks), and inbound frames that
are not correctly signed are ignored, as ArduPilot does with a key set, with ArduPilot's
exceptions (``accept_unsigned_callback`` in ``GCS_Signing.cpp``): on channel 0
(``channel``; USB on a flight controller) every frame is accepted, signed or not, and
RADIO_STATUS and RADIO are accepted on every channel.

Fault hooks (:mod:`emplan_sim.faults`, used by the bridge): :meth:`VehicleEndpoint.reboot`
(intervals back to their defaults, pending one-shot requests forgotten),
:meth:`VehicleEndpoint.discard_inbound` (a booting autopilot hears nothing),
:meth:`VehicleEndpoint.send_flood` and ``Telemetry.battery_reported`` (BATTERY_STATUS held
back during a sensor dropout).

Transports: :class:`UdpOut` (like MAVProxy ``--out udp:HOST:PORT``: sends to the daemon's
port and receives the replies on its own socket) and :class:`TcpServer`.
"""

from __future__ import annotations

import errno
import logging
import math
import select
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

from pymavlink.dialects.v20 import ardupilotmega as mav

if TYPE_CHECKING:
    from emplan_sim.params import ServedParam

log = logging.getLogger(__name__)

#: what ArduPilot takes unsigned on every channel (``accept_list``, GCS_Signing.cpp): the
#: 3DR/SiK radios' link reports, which radios do not sign
UNSIGNED_ACCEPTED = frozenset({mav.MAVLINK_MSG_ID_RADIO_STATUS, mav.MAVLINK_MSG_ID_RADIO})
SIGNING_EPOCH_UNIX_S = 1420070400  # 2015-01-01T00:00:00Z (MAVLink signing timestamps)
UINT16_MAX = 0xFFFF
INT16_MAX = 0x7FFF
MAX_CELL_MV = 0xFFFE

#: default intervals (ms) of the autopilot's streams
DEFAULT_INTERVALS_MS: dict[int, int] = {
    mav.MAVLINK_MSG_ID_HEARTBEAT: 1000,
    mav.MAVLINK_MSG_ID_SYS_STATUS: 1000,
    mav.MAVLINK_MSG_ID_BATTERY_STATUS: 1000,
    mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 250,
    mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 250,
    mav.MAVLINK_MSG_ID_ATTITUDE: 100,
    mav.MAVLINK_MSG_ID_VFR_HUD: 250,
    mav.MAVLINK_MSG_ID_WIND: 500,
    mav.MAVLINK_MSG_ID_SYSTEM_TIME: 1000,
}

SPEED_TYPE_AIRSPEED = 0


@dataclass(frozen=True, slots=True)
class SmartBatteryInfo:
    """What a smart battery's gauge says of itself (SMART_BATTERY_INFO, on request)."""

    capacity_full_mah: float
    capacity_design_mah: float
    cells_in_series: int
    serial_number: str


@dataclass(frozen=True, slots=True)
class Telemetry:
    """A snapshot of the vehicle in SI units; ``None`` marks an absent sensor value."""

    time_boot_ms: int
    time_unix_usec: int
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    relative_alt_m: float
    north_m: float
    east_m: float
    down_m: float
    vn_mps: float
    ve_mps: float
    vd_mps: float
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    p_radps: float
    q_radps: float
    r_radps: float
    airspeed_mps: float
    throttle_frac: float
    wind_from_rad: float
    wind_speed_mps: float
    wind_down_mps: float
    battery_voltage_v: float | None
    battery_current_a: float | None
    consumed_mah: float | None
    consumed_wh: float | None
    remaining_pct: float | None
    custom_mode: int
    #: False during a battery-sensor dropout fault: BATTERY_STATUS is not sent
    battery_reported: bool = True


class Vehicle(Protocol):
    """What the endpoint needs from the bridge (plain Python values, SI units)."""

    @property
    def custom_mode(self) -> int: ...
    def set_mode(self, custom_mode: int) -> bool: ...
    def force_attitude(self, roll_rad: float | None, pitch_rad: float | None,
                       throttle: float | None) -> None: ...
    def note_setpoint_time(self, time_boot_ms: int) -> None: ...
    def reposition(self, lat_deg: float, lon_deg: float, alt_amsl_m: float | None,
                   radius_m: float | None, ccw: bool) -> None: ...
    def change_airspeed(self, airspeed_mps: float, accel_mps2: float = 0.0) -> bool: ...
    def jump_to_landing_sequence(self) -> bool: ...
    def change_altitude(self, alt_amsl_m: float) -> None: ...
    def change_heading(self, heading_rad: float | None, *, heading_is_yaw: bool = False,
                       accel_param3: float = 0.0) -> None: ...
    @property
    def home_alt_amsl_m(self) -> float: ...


class Payload(Protocol):
    params: Any  # a sequence of objects with .name, .component_id

    def index(self, name: str) -> int | None: ...
    def set_param(self, name: str, value: float) -> bool: ...
    @property
    def qos(self) -> Any: ...


class Transport(Protocol):
    def send(self, data: bytes) -> None: ...
    def recv(self) -> list[bytes]: ...
    def wait(self, timeout_s: float) -> bool: ...
    def close(self) -> None: ...


def _readable(socks: list[socket.socket], timeout_s: float) -> bool:
    """Whether one of ``socks`` has data (or a connection) within ``timeout_s``."""
    try:
        ready, _, _ = select.select(socks, [], [], max(timeout_s, 0.0))
    except (OSError, ValueError):  # a socket closed under us
        return False
    return bool(ready)


class UdpOut:
    """Send to ``(host, port)`` from an own socket; replies arrive on that socket."""

    def __init__(self, host: str, port: int, bind_port: int = 0) -> None:
        self._addr = (host, port)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind(("127.0.0.1" if host in ("127.0.0.1", "localhost") else "", bind_port))
        self._sock.setblocking(False)

    @property
    def local_port(self) -> int:
        return int(self._sock.getsockname()[1])

    def send(self, data: bytes) -> None:
        try:
            self._sock.sendto(data, self._addr)
        except OSError as exc:  # nobody listening (ICMP refused) or buffer full: like UDP
            if exc.errno not in (errno.ECONNREFUSED, errno.EAGAIN, errno.ENOBUFS):
                raise

    def recv(self) -> list[bytes]:
        out: list[bytes] = []
        while True:
            try:
                data = self._sock.recv(65536)
            except (BlockingIOError, ConnectionRefusedError):
                return out
            out.append(data)

    def wait(self, timeout_s: float) -> bool:
        return _readable([self._sock], timeout_s)

    def close(self) -> None:
        self._sock.close()


class TcpServer:
    """Listen on ``port``; every connected client gets the stream and may send commands."""

    def __init__(self, port: int, host: str = "127.0.0.1") -> None:
        self._srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._srv.bind((host, port))
        self._srv.listen(2)
        self._srv.setblocking(False)
        self._clients: list[socket.socket] = []

    @property
    def local_port(self) -> int:
        return int(self._srv.getsockname()[1])

    def _accept(self) -> None:
        while True:
            try:
                c, _ = self._srv.accept()
            except BlockingIOError:
                return
            c.setblocking(False)
            c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._clients.append(c)

    def send(self, data: bytes) -> None:
        self._accept()
        for c in list(self._clients):
            try:
                c.sendall(data)
            except (BlockingIOError, OSError):
                self._drop(c)

    def recv(self) -> list[bytes]:
        self._accept()
        out: list[bytes] = []
        for c in list(self._clients):
            try:
                data = c.recv(65536)
            except BlockingIOError:
                continue
            except OSError:
                self._drop(c)
                continue
            if not data:
                self._drop(c)
            else:
                out.append(data)
        return out

    def wait(self, timeout_s: float) -> bool:
        return _readable([self._srv, *self._clients], timeout_s)

    def _drop(self, c: socket.socket) -> None:
        c.close()
        if c in self._clients:
            self._clients.remove(c)

    def close(self) -> None:
        for c in self._clients:
            c.close()
        self._srv.close()


@dataclass(frozen=True, slots=True)
class _Cmd:
    """COMMAND_LONG/COMMAND_INT in COMMAND_INT terms (x, y in degrees; z in metres)."""

    command: int
    params: tuple[float, float, float, float]
    x: float
    y: float
    z: float
    frame: int


class _Sink:
    """File-like object pymavlink writes packed frames into."""

    def __init__(self) -> None:
        self.buf = bytearray()

    def write(self, data: bytes) -> None:
        self.buf += data


#: the custom modes whose HEARTBEAT carries GUIDED_ENABLED: AUTO, RTL, LOITER, GUIDED, CIRCLE
_GUIDED_FLAG_MODES = (10, 11, 12, 15, 1)


def heartbeat_base_mode(custom_mode: int, *, armed: bool) -> int:
    """HEARTBEAT base_mode as ``GCS_MAVLINK_Plane::base_mode``: CUSTOM_MODE_ENABLED always;
    STABILIZE_ENABLED (set in every mode but INITIALISING, TRAINING aside); GUIDED_ENABLED in
    AUTO, RTL, LOITER, GUIDED and CIRCLE; MANUAL_INPUT_ENABLED (STICK_MIXING's default is on);
    SAFETY_ARMED only when armed; never AUTO_ENABLED. docs/ardupilot.md row: HEARTBEAT
    base_mode."""
    base = (mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav.MAV_MODE_FLAG_STABILIZE_ENABLED
            | mav.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED)
    if custom_mode in _GUIDED_FLAG_MODES:
        base |= mav.MAV_MODE_FLAG_GUIDED_ENABLED
    if armed:
        base |= mav.MAV_MODE_FLAG_SAFETY_ARMED
    return int(base)


def _wrap360(deg: float) -> float:
    return deg % 360.0


class VehicleEndpoint:
    """Encodes telemetry and decodes commands; the bridge calls :meth:`tick` every loop."""

    def __init__(self, transport: Transport | None, vehicle: Vehicle, payload: Payload | None,
                 *, system_id: int = 1, component_id: int = 1, payload_component_id: int = 100,
                 tap: Callable[[bytes], None] | None = None,
                 signing_key: bytes | None = None,
                 smart_battery: SmartBatteryInfo | None = None,
                 autopilot_params: tuple[ServedParam, ...] = (),
                 channel: int = 1) -> None:
        self._transport = transport
        #: the autopilot's MAVLink channel this link is (0: SERIAL0, USB)
        self.channel = channel
        #: the autopilot's parameters (sim/params.py), served from ``component_id``
        self._ap_params = autopilot_params
        self._ap_param_index = {p.name: i for i, p in enumerate(autopilot_params)}
        self._smart = smart_battery
        self._vehicle = vehicle
        self._payload = payload
        self._sink = _Sink()
        self._ap = mav.MAVLink(self._sink, srcSystem=system_id, srcComponent=component_id)
        comps = sorted({int(p.component_id) for p in payload.params
                        if 1 <= int(p.component_id) <= 255}) if payload else []
        if payload is not None and not comps:
            comps = [payload_component_id]
        #: one encoder (own sequence numbers) per payload component
        self._pl = {c: mav.MAVLink(self._sink, srcSystem=system_id, srcComponent=c)
                    for c in comps}
        self._rx = mav.MAVLink(None)
        self._rx.robust_parsing = True
        if signing_key is not None:
            if len(signing_key) != 32:
                raise ValueError("MAVLink signing key must be 32 bytes")
            ts = int((time.time() - SIGNING_EPOCH_UNIX_S) * 100_000)
            for enc in (self._ap, *self._pl.values(), self._rx):
                enc.signing.secret_key = signing_key
                enc.signing.link_id = channel  # ArduPilot: signing.link_id = chan
                enc.signing.timestamp = ts
                enc.signing.sign_outgoing = enc is not self._rx
            self._rx.signing.allow_unsigned_callback = self._accept_unsigned
        self.signing = signing_key is not None
        self.system_id = system_id
        self.component_id = component_id
        self.payload_component_id = payload_component_id
        self._intervals_ms = dict(DEFAULT_INTERVALS_MS)
        self._next_ms: dict[int, int] = dict.fromkeys(self._intervals_ms, 0)
        self._pl_next_hb_ms = 0
        self._once: list[int] = []
        self._tap = tap
        self.received = 0
        self.rejected = 0  # bad data and badly signed or unsigned frames (with a key)
        self._flood_pool: list[bytes] | None = None
        self._flood_i = 0
        #: ``ts1`` of our last TIMESYNC request, and whether it has been answered
        self.timesync_sent_ts1: int | None = None
        self.timesync_answered = False
        #: datagrams sent so far (the lockstep syncs after a tick that sent one)
        self.datagrams_sent = 0

    # ------------------------------------------------------------------ inbound
    def _accept_unsigned(self, _mav: object, msg_id: int) -> bool:
        """An unsigned or wrongly signed frame is taken anyway, as ArduPilot's
        ``accept_unsigned_callback``: on channel 0, and RADIO_STATUS or RADIO on any."""
        return self.channel == 0 or msg_id in UNSIGNED_ACCEPTED

    def feed(self, data: bytes, tel: Telemetry) -> None:
        """Parse bytes from the link and act on each message (also used by tests)."""
        for msg in self._rx.parse_buffer(data) or []:
            if msg.get_type() == "BAD_DATA":
                self.rejected += 1
                continue
            self.received += 1
            try:
                self._handle(msg, tel)
            except Exception:  # a malformed message must not stop the vehicle
                log.exception("mavlink_handle_failed", extra={"msg_type": msg.get_type()})

    def _for_me(self, msg: Any, comp: int) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        return ts in (0, self.system_id) and tc in (0, comp)

    def _ack(self, command: int, result: int) -> None:
        self._ap.send(self._ap.command_ack_encode(command, result))

    def _handle(self, msg: Any, tel: Telemetry) -> None:
        mid = msg.get_msgId()
        if mid == mav.MAVLINK_MSG_ID_SET_MODE:
            if msg.target_system not in (0, self.system_id):
                return
            result = self._set_mode(msg.base_mode, msg.custom_mode)
            self._ack(mav.MAVLINK_MSG_ID_SET_MODE, result)
        elif mid == mav.MAVLINK_MSG_ID_COMMAND_LONG:
            if not self._for_me(msg, self.component_id):
                return
            self._ack(msg.command, self._command(_Cmd(
                msg.command, (msg.param1, msg.param2, msg.param3, msg.param4), msg.param5,
                msg.param6, msg.param7, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT), tel))
        elif mid == mav.MAVLINK_MSG_ID_COMMAND_INT:
            if not self._for_me(msg, self.component_id):
                return
            self._ack(msg.command, self._command(_Cmd(
                msg.command, (msg.param1, msg.param2, msg.param3, msg.param4), msg.x * 1e-7,
                msg.y * 1e-7, msg.z, msg.frame), tel))
        elif mid == mav.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET:
            if self._for_me(msg, self.component_id):
                self._attitude_target(msg)
        elif mid == mav.MAVLINK_MSG_ID_TIMESYNC:
            if msg.tc1 == 0:
                self._ap.send(self._ap.timesync_encode(max(tel.time_boot_ms, 1) * 1_000_000,
                                                      msg.ts1))
            elif msg.ts1 == self.timesync_sent_ts1:
                self.timesync_answered = True
        elif mid in (mav.MAVLINK_MSG_ID_PARAM_REQUEST_READ,
                     mav.MAVLINK_MSG_ID_PARAM_REQUEST_LIST) and self._ap_params \
                and self._for_me(msg, self.component_id):
            self._autopilot_param(msg)
        elif mid in (mav.MAVLINK_MSG_ID_PARAM_SET, mav.MAVLINK_MSG_ID_PARAM_REQUEST_READ,
                     mav.MAVLINK_MSG_ID_PARAM_REQUEST_LIST) and self._payload is not None \
                and getattr(msg, "target_system", 0) in (0, self.system_id) \
                and getattr(msg, "target_component", 0) in self._pl:
            self._payload_param(msg, int(msg.target_component))

    def _set_mode(self, base_mode: int, custom_mode: int) -> int:
        """As ``GCS_MAVLINK::_set_mode_common``: with the custom-mode flag, the custom mode
        (ACCEPTED or FAILED); the safety-switch form (base_mode DECODE_POSITION_SAFETY alone,
        custom 0 or 1) is ACCEPTED (the SITL has no safety switch); anything else DENIED.
        docs/ardupilot.md row: DO_SET_MODE."""
        if int(base_mode) & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            ok = self._vehicle.set_mode(int(custom_mode))
            return int(mav.MAV_RESULT_ACCEPTED if ok else mav.MAV_RESULT_FAILED)
        if int(base_mode) == mav.MAV_MODE_FLAG_DECODE_POSITION_SAFETY \
                and int(custom_mode) in (0, 1):
            return int(mav.MAV_RESULT_ACCEPTED)
        return int(mav.MAV_RESULT_DENIED)

    def _command(self, cmd: _Cmd, tel: Telemetry) -> int:
        command, p, x, y, z, frame = cmd.command, cmd.params, cmd.x, cmd.y, cmd.z, cmd.frame
        acc, fail, deny = (int(mav.MAV_RESULT_ACCEPTED), int(mav.MAV_RESULT_FAILED),
                           int(mav.MAV_RESULT_DENIED))
        guided = self._vehicle.custom_mode == 15
        if command == mav.MAV_CMD_DO_SET_MODE:
            return self._set_mode(int(p[0]), int(p[1]))
        if command == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            # as GCS_MAVLINK::handle_command_set_message_interval / set_message_interval
            # (docs/ardupilot.md row: SET_MESSAGE_INTERVAL)
            if p[2] != 0 or not math.isfinite(p[1]):
                return deny  # param3 (the response target) must be 0
            mid, us = int(p[0]), int(p[1])  # the firmware casts both to integers
            if mid not in DEFAULT_INTERVALS_MS:
                return deny  # no ap_message for it (the SITL streams these only)
            if us == 0:
                self._intervals_ms[mid] = DEFAULT_INTERVALS_MS[mid]
            elif us == -1:
                self._intervals_ms[mid] = -1
            elif us < 0:
                return deny
            else:
                self._intervals_ms[mid] = 1 if us < 1000 else min(us // 1000, 60_000)
            self._next_ms[mid] = tel.time_boot_ms
            return acc
        if command == mav.MAV_CMD_GET_MESSAGE_INTERVAL:
            mid = int(p[0])
            iv = self._intervals_ms.get(mid)
            self._ap.send(self._ap.message_interval_encode(
                mid, 0 if iv is None else (-1 if iv < 0 else iv * 1000)))
            return acc
        if command == mav.MAV_CMD_REQUEST_MESSAGE:
            if int(p[0]) == mav.MAVLINK_MSG_ID_SMART_BATTERY_INFO and self._smart is not None:
                self._once.append(int(p[0]))
                return acc
            if int(p[0]) not in DEFAULT_INTERVALS_MS:
                return fail
            self._once.append(int(p[0]))
            return acc
        if command == mav.MAV_CMD_DO_REPOSITION:
            if not (math.isfinite(x) and math.isfinite(y)) or (x == 0 and y == 0) \
                    or abs(x) > 90 or abs(y) > 180:
                return deny
            if not (int(p[1]) & mav.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE or guided):
                return fail
            alt: float | None = None
            if math.isfinite(z):
                alt = z + (self._vehicle.home_alt_amsl_m
                           if frame in (mav.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                                        mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT) else 0.0)
            radius = p[2] if math.isfinite(p[2]) and p[2] > 0 else None
            ccw = math.isfinite(p[3]) and p[3] != 0
            if not guided:
                self._vehicle.set_mode(15)
            self._vehicle.reposition(x, y, alt, radius, ccw)
            return acc
        if command == mav.MAV_CMD_DO_LAND_START:
            # as GCS_MAVLINK_Plane::handle_command_int_packet: the autopilot's mission has a
            # DO_LAND_START (the scenario says so) and the switch to AUTO went: ACCEPTED,
            # else FAILED, the mode unchanged. docs/ardupilot.md row: DO_LAND_START
            return acc if self._vehicle.jump_to_landing_sequence() else fail
        if command == mav.MAV_CMD_GUIDED_CHANGE_SPEED:
            if not guided:
                return fail
            if int(p[0]) != SPEED_TYPE_AIRSPEED:
                return deny
            # docs/ardupilot.md row: GUIDED_CHANGE_SPEED (param3 the slew rate, m/s²)
            return acc if self._vehicle.change_airspeed(p[1], p[2]) else fail
        if command == mav.MAV_CMD_GUIDED_CHANGE_ALTITUDE:
            if not guided:
                return fail
            if z in (-1.0, 0.0) or not math.isfinite(z):
                return deny
            if frame in (mav.MAV_FRAME_GLOBAL, mav.MAV_FRAME_GLOBAL_INT):
                self._vehicle.change_altitude(z)
            elif frame in (mav.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                           mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
                self._vehicle.change_altitude(z + self._vehicle.home_alt_amsl_m)
            else:
                return deny
            return acc
        if command == mav.MAV_CMD_GUIDED_CHANGE_HEADING:
            if not guided:
                return fail
            if not 0.0 <= p[1] < 360.0:
                return deny
            htype = int(p[0])
            if htype == 2:  # HEADING_TYPE_DEFAULT
                self._vehicle.change_heading(None)
                return acc
            if htype not in (0, 1):
                return deny
            # docs/ardupilot.md rows: GUIDED_CHANGE_HEADING (0 course over ground, 1 heading;
            # param3 the lateral acceleration limit, floored at 0.05 m/s²)
            self._vehicle.change_heading(math.radians(p[1]), heading_is_yaw=htype == 1,
                                         accel_param3=p[2])
            return acc
        return int(mav.MAV_RESULT_UNSUPPORTED)

    def _attitude_target(self, msg: Any) -> None:
        if self._vehicle.custom_mode != 15:
            return
        inv = (~int(msg.type_mask)) & 0xFF
        att = inv & 0b10000111
        w, x, y, z = (float(v) for v in msg.q)
        roll = pitch = thr = None
        if att & 0b10000001 or att == 0b10000000:
            roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
        if att & 0b10000010 or att == 0b10000000:
            pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
        if inv & 0b01000000:
            thr = float(msg.thrust)
        self._vehicle.force_attitude(roll, pitch, thr)
        self._vehicle.note_setpoint_time(int(msg.time_boot_ms))

    def _autopilot_param(self, msg: Any) -> None:
        """As ArduPilot's ``GCS_MAVLINK::handle_param_request_read`` / ``param_io_timer``:
        by index (``param_index`` >= 0) the parameter there, answered with its index; by
        name (``param_index`` -1) the parameter of that name, answered with index -1 (65535
        on the wire, the field is uint16); a name
        or index that does not exist gets no answer. ``handle_param_request_list`` sends
        them all, each with its index. docs/ardupilot.md row: parameters served by the
        SITL."""
        params = self._ap_params
        if msg.get_msgId() == mav.MAVLINK_MSG_ID_PARAM_REQUEST_LIST:
            for k in range(len(params)):
                self._ap_param_value(k, k)
            return
        if msg.param_index >= 0:
            if msg.param_index < len(params):
                self._ap_param_value(int(msg.param_index), int(msg.param_index))
            return
        name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else ""
        k = self._ap_param_index.get(name)
        if k is not None:
            self._ap_param_value(k, 0xFFFF)  # -1 in the firmware's uint16_t field

    def _ap_param_value(self, k: int, index: int) -> None:
        p = self._ap_params[k]
        self._ap.send(self._ap.param_value_encode(p.name.encode(), float(p.value),
                                                  p.param_type, len(self._ap_params), index))

    def _payload_param(self, msg: Any, comp: int) -> None:
        """PARAM_* for one payload component; indices count that component's params only."""
        pl = self._payload
        assert pl is not None
        mine = [i for i, p in enumerate(pl.params) if int(p.component_id) == comp]
        names = [pl.params[i].name for i in mine]
        mid = msg.get_msgId()
        if mid == mav.MAVLINK_MSG_ID_PARAM_REQUEST_LIST:
            for k in range(len(mine)):
                self._param_value(comp, mine, k)
            return
        name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else ""
        if mid == mav.MAVLINK_MSG_ID_PARAM_REQUEST_READ:
            k = names.index(name) if msg.param_index < 0 and name in names \
                else int(msg.param_index)
            if 0 <= k < len(mine):
                self._param_value(comp, mine, k)
            return
        if name not in names:
            return
        pl.set_param(name, float(msg.param_value))
        self._param_value(comp, mine, names.index(name))  # the value in force (kept if refused)

    def _param_value(self, comp: int, mine: list[int], k: int) -> None:
        pl = self._payload
        assert pl is not None
        i = mine[k]
        enc = self._pl[comp]
        enc.send(enc.param_value_encode(pl.params[i].name.encode(), float(pl.qos[i]),
                                        mav.MAV_PARAM_TYPE_REAL32, len(mine), k))

    # ------------------------------------------------------------------ outbound
    def tick(self, tel: Telemetry) -> None:
        """Poll the link, then send every stream that is due at ``tel.time_boot_ms``."""
        if self._transport is not None:
            for data in self._transport.recv():
                self.feed(data, tel)
        now = tel.time_boot_ms
        due = [m for m, t in self._next_ms.items() if now >= t and self._intervals_ms[m] > 0]
        for m in due:
            if m == mav.MAVLINK_MSG_ID_BATTERY_STATUS and not tel.battery_reported:
                continue
            self._send(m, tel)
            nxt = self._next_ms[m] + self._intervals_ms[m]
            self._next_ms[m] = nxt if nxt > now else now + self._intervals_ms[m]
        for m in self._once:
            if m == mav.MAVLINK_MSG_ID_BATTERY_STATUS and not tel.battery_reported:
                continue
            self._send(m, tel)
        self._once.clear()
        if self._pl and now >= self._pl_next_hb_ms:
            for enc in self._pl.values():
                enc.send(enc.heartbeat_encode(
                    mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID, 0, 0,
                    mav.MAV_STATE_ACTIVE))
            self._pl_next_hb_ms = now + 1000
        self.flush()

    def send_timesync(self, tel: Telemetry) -> int:
        """Ask for a TIMESYNC answer now (as ArduPilot's broadcast); returns its ``ts1``."""
        ts1 = tel.time_boot_ms * 1_000_000 + self.system_id
        self.timesync_sent_ts1 = ts1
        self.timesync_answered = False
        self._ap.send(self._ap.timesync_encode(0, ts1))
        self.flush()
        return ts1

    def send_heartbeat(self, tel: Telemetry) -> None:
        """One HEARTBEAT now, outside the stream schedule (the lockstep's handshake)."""
        self._send(mav.MAVLINK_MSG_ID_HEARTBEAT, tel)
        self.flush()

    # ------------------------------------------------------------------ fault hooks
    def reboot(self) -> None:
        """The autopilot restarted: default stream intervals, nothing pending."""
        self._intervals_ms = dict(DEFAULT_INTERVALS_MS)
        self._next_ms = dict.fromkeys(self._intervals_ms, 0)
        self._pl_next_hb_ms = 0
        self._once.clear()

    def discard_inbound(self) -> None:
        if self._transport is not None:
            self._transport.recv()

    def _build_flood_pool(self) -> list[bytes]:
        """Frames a busy or hostile link carries: vehicle messages nobody asked for, other
        systems' traffic, unknown message ids, bad CRCs (fixed content: reproducible)."""
        sink = _Sink()
        own = mav.MAVLink(sink, srcSystem=self.system_id, srcComponent=self.component_id)
        other = mav.MAVLink(sink, srcSystem=42, srcComponent=1)
        if self.signing:
            own.signing.secret_key = self._ap.signing.secret_key
            own.signing.timestamp = self._ap.signing.timestamp
            own.signing.sign_outgoing = True
        pool: list[bytes] = []

        def take(enc: Any, msg: Any) -> bytes:
            sink.buf.clear()
            enc.send(msg)
            return bytes(sink.buf)

        for k in range(50):
            pool.append(take(own, own.raw_imu_encode(k * 1000, k, -k, 1000, 1, 2, 3, 100,
                                                     200, 300)))
            pool.append(take(own, own.scaled_pressure_encode(k, 1013.0, 0.1, 2000)))
            pool.append(take(other, other.heartbeat_encode(
                mav.MAV_TYPE_FIXED_WING, mav.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0,
                mav.MAV_STATE_ACTIVE)))
            pool.append(take(other, other.global_position_int_encode(
                k, 0, 0, 0, 0, 0, 0, 0, 0)))
            bad = bytearray(pool[-1])
            bad[-1] ^= 0xFF  # wrong CRC
            pool.append(bytes(bad))
            unk = bytearray(pool[-4])
            unk[7:10] = (0xFFFE00 + k).to_bytes(3, "little")  # unknown message id
            pool.append(bytes(unk))
        return pool

    def send_flood(self, n: int) -> None:
        """Send ``n`` flood frames, one datagram each (bypassing the link faults)."""
        if self._transport is None or n <= 0:
            return
        if self._flood_pool is None:
            self._flood_pool = self._build_flood_pool()
        pool = self._flood_pool
        send = getattr(self._transport, "send_raw", self._transport.send)
        for _ in range(n):
            send(pool[self._flood_i % len(pool)])
            self._flood_i += 1

    def flush(self) -> None:
        if not self._sink.buf:
            return
        data = bytes(self._sink.buf)
        self._sink.buf.clear()
        if self._tap is not None:
            self._tap(data)
        if self._transport is not None:
            self._transport.send(data)
        self.datagrams_sent += 1

    def _send(self, mid: int, t: Telemetry) -> None:
        ap = self._ap
        if mid == mav.MAVLINK_MSG_ID_HEARTBEAT:
            ap.send(ap.heartbeat_encode(mav.MAV_TYPE_FIXED_WING, mav.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                        heartbeat_base_mode(t.custom_mode, armed=True),
                                        t.custom_mode, mav.MAV_STATE_ACTIVE))
        elif mid == mav.MAVLINK_MSG_ID_SMART_BATTERY_INFO:
            sb = self._smart
            assert sb is not None
            # as AP_BattMonitor_Backend::send_mavlink_smart_battery_info: what the gauge does
            # not know is -1, UINT16_MAX or 0
            ap.send(ap.smart_battery_info_encode(
                0, mav.MAV_BATTERY_FUNCTION_UNKNOWN, mav.MAV_BATTERY_TYPE_UNKNOWN,
                round(sb.capacity_design_mah), round(sb.capacity_full_mah), UINT16_MAX,
                sb.serial_number.encode(), b"emplan-sim_gauge", 0, UINT16_MAX, UINT16_MAX,
                UINT16_MAX, 4200, sb.cells_in_series, 0, 0, b""))
        elif mid == mav.MAVLINK_MSG_ID_SYS_STATUS:
            sensors = (mav.MAV_SYS_STATUS_SENSOR_3D_GYRO | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                       | mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
                       | mav.MAV_SYS_STATUS_SENSOR_DIFFERENTIAL_PRESSURE
                       | mav.MAV_SYS_STATUS_SENSOR_GPS | mav.MAV_SYS_STATUS_SENSOR_BATTERY)
            v = t.battery_voltage_v
            ap.send(ap.sys_status_encode(
                sensors, sensors, sensors, 100,
                UINT16_MAX if v is None else min(round(v * 1000), MAX_CELL_MV),
                -1 if t.battery_current_a is None else _ca(t.battery_current_a),
                -1 if t.remaining_pct is None else int(t.remaining_pct),
                0, 0, 0, 0, 0, 0))
        elif mid == mav.MAVLINK_MSG_ID_BATTERY_STATUS:
            cells = [UINT16_MAX] * 10
            if t.battery_voltage_v is not None:
                mv = t.battery_voltage_v * 1000.0
                for i in range(10):
                    if mv < 0.001:
                        break
                    cells[i] = int(min(mv, MAX_CELL_MV))
                    mv -= MAX_CELL_MV
            ap.send(ap.battery_status_encode(
                0, mav.MAV_BATTERY_FUNCTION_UNKNOWN, mav.MAV_BATTERY_TYPE_UNKNOWN, INT16_MAX,
                cells, -1 if t.battery_current_a is None else _ca(t.battery_current_a),
                -1 if t.consumed_mah is None else int(t.consumed_mah),
                -1 if t.consumed_wh is None else int(t.consumed_wh * 36.0),
                -1 if t.remaining_pct is None else max(-1, min(100, int(t.remaining_pct))),
                0, mav.MAV_BATTERY_CHARGE_STATE_OK, [0, 0, 0, 0], 0, 0))
        elif mid == mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            ap.send(ap.global_position_int_encode(
                t.time_boot_ms, round(t.lat_deg * 1e7), round(t.lon_deg * 1e7),
                round(t.alt_amsl_m * 1000), round(t.relative_alt_m * 1000),
                round(t.vn_mps * 100), round(t.ve_mps * 100),
                round(t.vd_mps * 100),
                round(_wrap360(math.degrees(t.yaw_rad)) * 100) % 36000))
        elif mid == mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            ap.send(ap.local_position_ned_encode(t.time_boot_ms, t.north_m, t.east_m, t.down_m,
                                                 t.vn_mps, t.ve_mps, t.vd_mps))
        elif mid == mav.MAVLINK_MSG_ID_ATTITUDE:
            ap.send(ap.attitude_encode(t.time_boot_ms, t.roll_rad, t.pitch_rad,
                                       math.remainder(t.yaw_rad, 2 * math.pi),
                                       t.p_radps, t.q_radps, t.r_radps))
        elif mid == mav.MAVLINK_MSG_ID_VFR_HUD:
            gs = math.hypot(t.vn_mps, t.ve_mps)
            hdg = int(_wrap360(math.degrees(t.yaw_rad))) % 360
            ap.send(ap.vfr_hud_encode(t.airspeed_mps, gs, hdg,
                                      round(t.throttle_frac * 100), t.alt_amsl_m,
                                      -t.vd_mps))
        elif mid == mav.MAVLINK_MSG_ID_WIND:
            # as ArduPilot: degrees(atan2(-wind.y, -wind.x)) in (-180, 180], speed, wind.z (NED)
            ap.send(ap.wind_encode(math.degrees(math.remainder(t.wind_from_rad, 2 * math.pi)),
                                   t.wind_speed_mps, t.wind_down_mps))
        elif mid == mav.MAVLINK_MSG_ID_SYSTEM_TIME:
            ap.send(ap.system_time_encode(t.time_unix_usec, t.time_boot_ms))


def _ca(current_a: float) -> int:
    return int(max(-INT16_MAX, min(INT16_MAX, current_a * 100.0)))

"""MAVLink 2 codec: the only module in emplan_mav that imports pymavlink.

pymavlink (dialect ``ardupilotmega``, wire protocol 2.0, chosen explicitly so that no
environment variable changes it; ``paparazzi`` for a Paparazzi autopilot, whose module is
built with it: its ids 180-184 are SCRIPT_ITEM .. SCRIPT_CURRENT, where ardupilotmega has
CAMERA_FEEDBACK .. REMOTE_LOG_DATA_BLOCK; docs/paparazzi.md) supplies the message
definitions, payload packing and payload unpacking. Framing, CRC checking, system
filtering and signature verification are done here, because pymavlink's parser gets
three things wrong for an aircraft link:

* after a bad CRC it discards the whole claimed frame, so one corrupted length byte eats
  the valid frames behind it; we resynchronise at the byte after the bad magic byte;
* it records a signed stream's timestamp *before* checking the signature, so a single
  wrongly signed frame with a far-future timestamp makes every later genuine frame look
  like a replay (a denial of service); we record timestamps only after a valid signature;
* it cannot tell a datagram boundary from a stream: a truncated frame at the end of one
  UDP datagram would swallow the start of the next. With ``datagram=True`` an incomplete
  frame at the end of a :meth:`Codec.feed` is dropped and the bytes after its start are
  scanned again, so a corrupted length byte cannot hide the valid frames behind it.

Every byte fed is accounted for: ``bytes_in == bytes_accepted + bytes_dropped +
bytes_pending`` in :class:`CodecStats`, and no exception escapes :meth:`Codec.feed`.

Signing follows the MAVLink 2 signing spec (and MAVProxy): a 32-byte secret key (or
SHA-256 of a passphrase), a 48-bit timestamp in 10 µs units since 2015-01-01 UTC, a
per-(link id, system, component) monotonic timestamp, and a 6-byte truncated SHA-256 of
``key + frame-without-signature``.
"""

from __future__ import annotations

import hashlib
import logging
import math
import operator
import os
import stat
import struct
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Literal

from pymavlink.dialects.v20 import ardupilotmega as _mav
from pymavlink.dialects.v20 import paparazzi as _ppz

log = logging.getLogger(__name__)

MAV_COMP_ID_ONBOARD_COMPUTER = 191
DEFAULT_COMPONENT_ID = MAV_COMP_ID_ONBOARD_COMPUTER

_MAGIC_V1 = 0xFE
_MAGIC_V2 = 0xFD
_HDR_V1 = 6
_HDR_V2 = 10
_SIG_LEN = 13
_IFLAG_SIGNED = 0x01
_SIGNING_EPOCH_UNIX_S = 1420070400  # 2015-01-01T00:00:00Z
_NEW_STREAM_MAX_AGE = 60 * 100_000  # one minute in 10 µs units (MAVLink signing spec)

# ArduPlane's SET_ATTITUDE_TARGET semantics (ArduPlane/GCS_Mavlink.cpp, handleMessage):
# the autopilot inverts type_mask, keeps bits 0b1000_0111 and applies
#   roll  if (inverted & 0b1000_0001) != 0      -> ATTITUDE_IGNORE clear OR ROLL_RATE_IGNORE clear
#   pitch if (inverted & 0b1000_0010) != 0
#   yaw   if (inverted & 0b1000_0100) != 0
#   throttle (thrust*100 %) if THROTTLE_IGNORE (bit 6) is clear.
# So a clear ATTITUDE_IGNORE forces all three Euler angles; the body-rate "ignore" bits are
# reused as per-angle selectors when ATTITUDE_IGNORE is set, and the rate values themselves
# are never used. Roll only = ATTITUDE_IGNORE | THROTTLE_IGNORE | PITCH_RATE_IGNORE |
# YAW_RATE_IGNORE = 0xC6: the roll angle (Euler roll of q) replaces the navigation roll,
# TECS keeps pitch and throttle. Accepted only in GUIDED; ArduPlane drops the forced roll
# 3 s after the last message (the parameter GUIDED_TIMEOUT on master since ArduPilot pull
# request 31032, fixed at 3000 ms before it), so it must be streamed.
ROLL_ONLY_TYPE_MASK = (
    _mav.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
    | _mav.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE
    | _mav.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
    | _mav.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE
)

AltFrame = Literal["relative", "amsl"]
_ALT_FRAMES: dict[str, int] = {
    # The two frames every ArduPlane with GUIDED_CHANGE_ALTITUDE accepts (older firmware
    # refuses the *_INT variants, which newer firmware takes too).
    "relative": _mav.MAV_FRAME_GLOBAL_RELATIVE_ALT,
    "amsl": _mav.MAV_FRAME_GLOBAL,
}


#: the dialects a codec speaks: ArduPilot's, and Paparazzi's (common + SCRIPT_*)
DIALECTS: dict[str, Any] = {"ardupilotmega": _mav, "paparazzi": _ppz}


def message_id(name: str) -> int:
    """MAVLink message id for a message name such as ``"BATTERY_STATUS"`` (ardupilotmega's,
    else paparazzi's: ``"SCRIPT_CURRENT"``)."""
    key = f"MAVLINK_MSG_ID_{name.upper()}"
    value = getattr(_mav, key, None)
    if value is None:
        value = getattr(_ppz, key, None)
    if not isinstance(value, int):
        raise ValueError(f"unknown MAVLink message {name!r}")
    return value


def plane_mode_number(name: str) -> int:
    """ArduPlane custom_mode number for a mode name (``"GUIDED"`` → 15)."""
    for number, entry in _mav.enums["PLANE_MODE"].items():
        if entry.name == f"PLANE_MODE_{name.upper()}":
            return int(number)
    raise ValueError(f"unknown ArduPlane mode {name!r}")


def plane_mode_name(number: int) -> str:
    """Inverse of :func:`plane_mode_number` (``"UNKNOWN(n)"`` for unlisted numbers)."""
    entry = _mav.enums["PLANE_MODE"].get(number)
    if entry is None or not entry.name.startswith("PLANE_MODE_"):
        return f"UNKNOWN({number})"
    return str(entry.name.removeprefix("PLANE_MODE_"))


# --------------------------------------------------------------------------- signing


def key_from_passphrase(passphrase: str) -> bytes:
    """MAVProxy's ``signing setup PASSPHRASE``: the key is SHA-256 of the UTF-8 passphrase."""
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def load_key_file(path: str | os.PathLike[str]) -> bytes:
    """Read a signing key: 32 raw bytes or 64 hex digits. Refuses group/world-readable files."""
    p = Path(path)
    mode = p.stat().st_mode
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise ValueError(f"{p}: signing key must be readable only by its owner (mode {mode:o})")
    data = p.read_bytes()
    if len(data) == 32:
        return data
    text = data.strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    raise ValueError(f"{p}: signing key must be 32 raw bytes or 64 hex digits")


@dataclass(frozen=True, slots=True)
class SigningConfig:
    """MAVLink 2 signing policy.

    ``require_signed``: drop unsigned incoming frames except the message names in
    ``allow_unsigned`` (SiK radios inject unsigned RADIO_STATUS). With it False, signed
    frames are still verified (a bad signature is always dropped) but unsigned ones pass.
    """

    key: bytes = field(repr=False)
    link_id: int = 0
    require_signed: bool = True
    allow_unsigned: frozenset[str] = frozenset({"RADIO_STATUS", "RADIO"})

    def __post_init__(self) -> None:
        if len(self.key) != 32:
            raise ValueError("MAVLink signing key must be 32 bytes")
        if not 0 <= self.link_id <= 255:
            raise ValueError("link_id must be 0..255")

    @classmethod
    def from_passphrase(cls, passphrase: str, **kwargs: Any) -> SigningConfig:
        return cls(key=key_from_passphrase(passphrase), **kwargs)


# --------------------------------------------------------------------------- messages


@dataclass(frozen=True, slots=True)
class Message:
    """A decoded frame. Opaque outside the shell: ``decode.py`` turns it into records.

    A frame whose id the codec was told not to decode (``Codec(decode_ids=...)``) is a
    Message all the same, checked and counted, with its header and frame but no fields:
    :attr:`decoded` is False and :meth:`get` raises.
    """

    name: str
    msg_id: int
    system_id: int
    component_id: int
    seq: int
    signed: bool  # True only when the signature was checked and valid
    frame: bytes = field(repr=False)
    _payload: Any = field(repr=False, compare=False)

    @property
    def decoded(self) -> bool:
        return self._payload is not None

    def get(self, name: str) -> Any:
        """Field value as pymavlink decoded it (ints, floats, str, lists)."""
        if self._payload is None:
            raise ValueError(f"{self.name} was not decoded (not in the codec's decode_ids)")
        return getattr(self._payload, name)

    def has(self, name: str) -> bool:
        return name in _message_class(self.name, self.msg_id).fieldnames

    def fields(self) -> dict[str, Any]:
        return {k: self.get(k) for k in _message_class(self.name, self.msg_id).fieldnames}


def _message_class(name: str, msg_id: int) -> Any:
    """The dialect class of a message by its name and id (the two dialects share ids)."""
    cls = _mav.mavlink_map.get(msg_id)
    if cls is None or cls.msgname != name:
        cls = _ppz.mavlink_map[msg_id]
    return cls


@dataclass(frozen=True, slots=True)
class CodecStats:
    """Counters since the codec was made. Frame counters count frames; ``garbage_bytes``
    counts bytes skipped while hunting for a start-of-frame byte."""

    bytes_in: int = 0
    bytes_accepted: int = 0
    bytes_dropped: int = 0
    bytes_pending: int = 0
    frames_ok: int = 0
    garbage_bytes: int = 0
    bad_crc: int = 0
    bad_flags: int = 0
    truncated: int = 0
    unknown_msgid: int = 0
    decode_error: int = 0
    other_system: int = 0
    unsigned_rejected: int = 0
    unsigned_accepted: int = 0
    bad_signature: int = 0
    replayed: int = 0
    internal_error: int = 0
    frames_sent: int = 0
    bytes_sent: int = 0

    @property
    def frames_dropped(self) -> int:
        return (self.bad_crc + self.bad_flags + self.truncated + self.unknown_msgid
                + self.decode_error + self.other_system + self.unsigned_rejected
                + self.bad_signature + self.replayed + self.internal_error)


class Codec:
    """MAVLink 2 framer/decoder and encoder for one link.

    ``accept_systems``: when given, frames from other system ids are dropped (counted
    ``other_system``). ``datagram``: each :meth:`feed` is a whole UDP datagram.
    ``decode_ids``: when given, only frames with these message ids have their payload
    decoded; the others are framed, CRC- and signature-checked and counted as before, and
    returned undecoded (:attr:`Message.decoded` False), so that what the reader will drop
    costs no payload decoding (the id is in the header).
    ``wall_clock`` (Unix s) feeds the signing timestamp; ``boot_clock`` (monotonic s)
    gives our own ``time_boot_ms`` in the messages that carry one. ``dialect``:
    ``ardupilotmega`` or ``paparazzi`` (:data:`DIALECTS`).
    """

    def __init__(
        self,
        system_id: int = 1,
        component_id: int = DEFAULT_COMPONENT_ID,
        *,
        accept_systems: Iterable[int] | None = None,
        signing: SigningConfig | None = None,
        datagram: bool = False,
        decode_ids: Iterable[int] | None = None,
        wall_clock: Callable[[], float] = time.time,
        boot_clock: Callable[[], float] = time.monotonic,
        dialect: str = "ardupilotmega",
    ) -> None:
        if dialect not in DIALECTS:
            raise ValueError(f"unknown dialect {dialect!r} (expected one of: "
                             f"{', '.join(DIALECTS)})")
        self.dialect = dialect
        self._map: dict[int, Any] = DIALECTS[dialect].mavlink_map
        if not (1 <= system_id <= 255 and 0 <= component_id <= 255):
            raise ValueError("system_id must be 1..255 and component_id 0..255")
        self.system_id = system_id
        self.component_id = component_id
        self.datagram = datagram
        self._accept = None if accept_systems is None else frozenset(accept_systems)
        self._decode_ids = None if decode_ids is None else frozenset(decode_ids)
        self._signing = signing
        self._allow_unsigned_ids = frozenset(
            message_id(n) for n in (signing.allow_unsigned if signing else ()))
        self._wall = wall_clock
        self._boot = boot_clock
        self._boot0 = boot_clock()
        self._tx = DIALECTS[dialect].MAVLink(None, system_id, component_id)
        if signing is not None:
            self._tx.signing.secret_key = signing.key
            self._tx.signing.link_id = signing.link_id
            self._tx.signing.sign_outgoing = True
            self._tx.signing.timestamp = self._now_sig_ts()
        self._stream_ts: dict[tuple[int, int, int], int] = {}
        self._buf = bytearray()
        self._c: dict[str, int] = {f.name: 0 for f in fields(CodecStats)}
        self._statustext_id = 0

    # ---------------------------------------------------------------- receive

    def feed(self, data: bytes) -> list[Message]:
        """Parse a chunk; return the valid messages in order. Never raises."""
        c = self._c
        c["bytes_in"] += len(data)
        out: list[Message] = []
        try:
            self._buf += data
            self._parse(out, self.datagram)
        except Exception:  # a bug here must not take the link down
            log.exception("codec internal error", extra={"pending": len(self._buf)})
            c["internal_error"] += 1
            c["bytes_dropped"] += len(self._buf)
            self._buf.clear()
        if self.datagram and self._buf:
            c["truncated"] += 1
            c["bytes_dropped"] += len(self._buf)
            self._buf.clear()
        return out

    def stats(self) -> CodecStats:
        return CodecStats(**{**self._c, "bytes_pending": len(self._buf)})

    def _drop(self, reason: str, nbytes: int) -> None:
        self._c[reason] += 1
        self._c["bytes_dropped"] += nbytes

    def _parse(self, out: list[Message], final: bool) -> None:
        buf = self._buf
        c = self._c
        i = 0
        n = len(buf)
        while i < n:
            b = buf[i]
            if b not in (_MAGIC_V2, _MAGIC_V1):
                j = _next_magic(buf, i + 1)
                c["garbage_bytes"] += j - i
                c["bytes_dropped"] += j - i
                i = j
                continue
            v2 = b == _MAGIC_V2
            hdr = _HDR_V2 if v2 else _HDR_V1
            if n - i < hdr:
                if not final:
                    break
                self._drop("truncated", 1)  # end of datagram: look inside the remainder
                i += 1
                continue
            plen = buf[i + 1]
            signed = False
            if v2:
                flags = buf[i + 2]
                if flags & ~_IFLAG_SIGNED:
                    self._drop("bad_flags", 1)
                    i += 1
                    continue
                signed = bool(flags & _IFLAG_SIGNED)
                msgid = buf[i + 7] | (buf[i + 8] << 8) | (buf[i + 9] << 16)
                src_sys, src_comp, seq = buf[i + 5], buf[i + 6], buf[i + 4]
            else:
                msgid = buf[i + 5]
                src_sys, src_comp, seq = buf[i + 3], buf[i + 4], buf[i + 2]
            flen = hdr + plen + 2 + (_SIG_LEN if signed else 0)
            if n - i < flen:
                if not final:
                    break
                self._drop("truncated", 1)
                i += 1
                continue
            cls = self._map.get(msgid)
            if cls is None:
                # Its CRC cannot be checked, so its length cannot be trusted either: it may be
                # a false start inside a damaged frame. Resynchronise one byte on.
                self._drop("unknown_msgid", 1)
                i += 1
                continue
            if _crc(buf[i + 1:i + hdr + plen], cls.crc_extra) != (
                    buf[i + hdr + plen] | (buf[i + hdr + plen + 1] << 8)):
                self._drop("bad_crc", 1)  # resynchronise inside the bad frame
                i += 1
                continue
            frame = bytes(buf[i:i + flen])
            i += flen
            if self._accept is not None and src_sys not in self._accept:
                self._drop("other_system", flen)
                continue
            sig_ok = False
            if self._signing is not None:
                if signed:
                    verdict = self._check_signature(frame, src_sys, src_comp)
                    if verdict is not None:
                        self._drop(verdict, flen)
                        continue
                    sig_ok = True
                elif self._signing.require_signed and msgid not in self._allow_unsigned_ids:
                    self._drop("unsigned_rejected", flen)
                    continue
                else:
                    c["unsigned_accepted"] += 1
            payload = None
            if self._decode_ids is None or msgid in self._decode_ids:
                try:
                    payload = _unpack(cls, frame[hdr:hdr + plen])
                except Exception:  # a struct error or a field pymavlink refuses
                    self._drop("decode_error", flen)
                    continue
            c["frames_ok"] += 1
            c["bytes_accepted"] += flen
            out.append(Message(cls.msgname, msgid, src_sys, src_comp, seq, sig_ok, frame,
                               payload))
        del buf[:i]

    def _now_sig_ts(self) -> int:
        return max(0, int((self._wall() - _SIGNING_EPOCH_UNIX_S) * 100_000))

    def _check_signature(self, frame: bytes, src_sys: int, src_comp: int) -> str | None:
        """None when valid; else the drop reason. Timestamps are recorded only when valid."""
        assert self._signing is not None
        digest = hashlib.sha256(self._signing.key + frame[:-6]).digest()[:6]
        if digest != frame[-6:]:
            return "bad_signature"
        link_id = frame[-13]
        ts = int.from_bytes(frame[-12:-6], "little")
        key = (link_id, src_sys, src_comp)
        last = self._stream_ts.get(key)
        if last is not None:
            if ts <= last:
                return "replayed"
        elif ts + _NEW_STREAM_MAX_AGE < max(self._tx.signing.timestamp, self._now_sig_ts()):
            return "replayed"
        self._stream_ts[key] = ts
        self._tx.signing.timestamp = max(self._tx.signing.timestamp, ts)
        return None

    # ---------------------------------------------------------------- send

    def time_boot_ms(self) -> int:
        """Our own time since the codec was made, ms (uint32 wrap)."""
        return int((self._boot() - self._boot0) * 1000.0) & 0xFFFFFFFF

    def encode(self, msg: Any) -> bytes:
        """Pack a pymavlink message object (shell-internal; prefer the helpers)."""
        if self._signing is not None:
            self._tx.signing.timestamp = max(self._tx.signing.timestamp, self._now_sig_ts())
        frame = bytes(msg.pack(self._tx))
        self._tx.seq = (self._tx.seq + 1) % 256
        self._c["frames_sent"] += 1
        self._c["bytes_sent"] += len(frame)
        return frame

    def heartbeat(self, system_status: int = _mav.MAV_STATE_ACTIVE) -> bytes:
        return self.encode(self._tx.heartbeat_encode(
            _mav.MAV_TYPE_ONBOARD_CONTROLLER, _mav.MAV_AUTOPILOT_INVALID, 0, 0, system_status))

    def _command_long(self, ts: int, tc: int, command: int, *params: float) -> bytes:
        p = [*params, *([0.0] * (7 - len(params)))]
        return self.encode(self._tx.command_long_encode(ts, tc, command, 0, *p))

    def _command_int(self, ts: int, tc: int, command: int, frame: int, *, p1: float = 0.0,
                     p2: float = 0.0, p3: float = 0.0, p4: float = 0.0, x: int = 0,
                     y: int = 0, z: float = 0.0) -> bytes:
        return self.encode(self._tx.command_int_encode(
            ts, tc, frame, command, 0, 0, p1, p2, p3, p4, x, y, z))

    def set_message_interval(self, target_system: int, target_component: int,
                             msg_id: int, rate_hz: float) -> bytes:
        """COMMAND_LONG MAV_CMD_SET_MESSAGE_INTERVAL; ``rate_hz`` 0 stops the message."""
        _finite(rate_hz=rate_hz)
        if rate_hz < 0:
            raise ValueError("rate_hz must be >= 0")
        interval_us = -1.0 if rate_hz == 0 else 1e6 / rate_hz
        return self._command_long(target_system, target_component,
                                  _mav.MAV_CMD_SET_MESSAGE_INTERVAL, float(msg_id), interval_us)

    def request_message(self, target_system: int, target_component: int,
                        msg_id: int) -> bytes:
        """COMMAND_LONG MAV_CMD_REQUEST_MESSAGE: send message ``msg_id`` once."""
        return self._command_long(target_system, target_component,
                                  _mav.MAV_CMD_REQUEST_MESSAGE, float(msg_id))

    def set_mode(self, target_system: int, target_component: int, custom_mode: int) -> bytes:
        """COMMAND_LONG MAV_CMD_DO_SET_MODE with MAV_MODE_FLAG_CUSTOM_MODE_ENABLED."""
        return self._command_long(target_system, target_component, _mav.MAV_CMD_DO_SET_MODE,
                                  float(_mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED),
                                  float(custom_mode))

    def do_land_start(self, target_system: int, target_component: int) -> bytes:
        """COMMAND_LONG MAV_CMD_DO_LAND_START, no parameters: ArduPlane jumps its mission to
        the nearest DO_LAND_START item and switches to AUTO (FAILED when it has none)."""
        return self._command_long(target_system, target_component, _mav.MAV_CMD_DO_LAND_START)

    def set_attitude_target_roll(self, target_system: int, target_component: int,
                                 roll_rad: float, *, time_boot_ms: int | None = None) -> bytes:
        """SET_ATTITUDE_TARGET commanding the roll angle only (ArduPlane: see
        ``ROLL_ONLY_TYPE_MASK``). The quaternion is the pure roll rotation."""
        _finite(roll_rad=roll_rad)
        q = [math.cos(roll_rad / 2.0), math.sin(roll_rad / 2.0), 0.0, 0.0]
        t = self.time_boot_ms() if time_boot_ms is None else time_boot_ms
        if self._signing is None and _SAT_WIRE:  # the 25 Hz stream: packed here
            payload: bytes = _SAT.pack(t, *q, 0.0, 0.0, 0.0, 0.0, target_system,
                                       target_component, ROLL_ONLY_TYPE_MASK)
            return self._frame(_mav.MAVLink_set_attitude_target_message, payload)
        return self.encode(self._tx.set_attitude_target_encode(
            t, target_system, target_component, ROLL_ONLY_TYPE_MASK, q, 0.0, 0.0, 0.0, 0.0))

    def _frame(self, cls: Any, payload: bytes) -> bytes:
        """An unsigned MAVLink 2 frame of ``cls`` around its packed payload, byte for byte as
        pymavlink's ``pack`` makes it (trailing zero bytes trimmed, at least one kept; the
        header; CRC with CRC_EXTRA), without building the message object first."""
        n = len(payload)
        while n > 1 and payload[n - 1] == 0:
            n -= 1
        tx = self._tx
        msg_id: int = cls.id
        body = (bytes((_MAGIC_V2, n, 0, 0, tx.seq, tx.srcSystem, tx.srcComponent))
                + msg_id.to_bytes(3, "little") + payload[:n])
        frame = body + _crc(body[1:], cls.crc_extra).to_bytes(2, "little")
        tx.seq = (tx.seq + 1) % 256
        self._c["frames_sent"] += 1
        self._c["bytes_sent"] += len(frame)
        return frame

    def do_reposition(self, target_system: int, target_component: int, lat_deg: float,
                      lon_deg: float, alt_m: float, *, alt_frame: AltFrame = "relative",
                      radius_m: float = 0.0, ccw: bool = False,
                      change_mode: bool = False) -> bytes:
        """COMMAND_INT MAV_CMD_DO_REPOSITION. ArduPlane: param3 > 0 sets the loiter radius,
        param4 non-zero (and not NaN) loiters counter-clockwise; param2 bit 0 switches to
        GUIDED (otherwise accepted only when already in GUIDED)."""
        _finite(lat_deg=lat_deg, lon_deg=lon_deg, alt_m=alt_m, radius_m=radius_m)
        if not (-90.0 <= lat_deg <= 90.0 and -180.0 <= lon_deg <= 180.0):
            raise ValueError("latitude/longitude out of range")
        flags = float(_mav.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE) if change_mode else 0.0
        return self._command_int(
            target_system, target_component, _mav.MAV_CMD_DO_REPOSITION,
            _ALT_FRAMES[alt_frame], p1=-1.0, p2=flags, p3=max(radius_m, 0.0),
            p4=1.0 if ccw else 0.0, x=round(lat_deg * 1e7), y=round(lon_deg * 1e7), z=alt_m)

    def guided_change_speed(self, target_system: int, target_component: int,
                            airspeed_mps: float, *, accel_mps2: float = 0.0) -> bytes:
        """COMMAND_INT MAV_CMD_GUIDED_CHANGE_SPEED (airspeed; accel 0 = as fast as allowed).
        ArduPlane denies speeds outside AIRSPEED_MIN..AIRSPEED_MAX."""
        _finite(airspeed_mps=airspeed_mps, accel_mps2=accel_mps2)
        return self._command_int(target_system, target_component,
                                 _mav.MAV_CMD_GUIDED_CHANGE_SPEED, _mav.MAV_FRAME_GLOBAL,
                                 p1=float(_mav.SPEED_TYPE_AIRSPEED), p2=airspeed_mps,
                                 p3=accel_mps2)

    def guided_change_altitude(self, target_system: int, target_component: int, alt_m: float,
                               *, alt_frame: AltFrame = "relative",
                               climb_rate_mps: float = 0.0) -> bytes:
        """COMMAND_INT MAV_CMD_GUIDED_CHANGE_ALTITUDE (z = altitude, m). param3 is the
        vertical speed towards it (m/s; ArduPlane reads 0 as "as fast as allowed"), not an
        acceleration. ArduPlane denies exactly 0 and -1 m."""
        _finite(alt_m=alt_m, climb_rate_mps=climb_rate_mps)
        return self._command_int(target_system, target_component,
                                 _mav.MAV_CMD_GUIDED_CHANGE_ALTITUDE, _ALT_FRAMES[alt_frame],
                                 p3=climb_rate_mps, z=alt_m)

    def guided_change_heading(self, target_system: int, target_component: int,
                              course_rad: float, *, lateral_accel_mps2: float,
                              course_over_ground: bool = True) -> bytes:
        """COMMAND_INT MAV_CMD_GUIDED_CHANGE_HEADING: param1 the heading type (course over
        ground, or the vehicle's heading), param2 the angle in degrees [0, 360) (ArduPlane
        denies others), param3 the lateral acceleration limit (m/s², > 0). ArduPlane banks at
        most atan(max(param3, 0.05)/g) towards it (and ROLL_LIMIT_DEG): a 0 there is 0.3° of
        bank, so there is no default; send g·tan(φ_max). The target has no timeout on the
        autopilot (docs/ardupilot.md rows: GUIDED_CHANGE_HEADING)."""
        _finite(course_rad=course_rad, lateral_accel_mps2=lateral_accel_mps2)
        if lateral_accel_mps2 <= 0.0:
            raise ValueError(f"lateral_accel_mps2 must be > 0, got {lateral_accel_mps2}")
        deg = math.degrees(course_rad) % 360.0
        if deg >= 360.0:  # -tiny % 360 rounds to 360.0
            deg = 0.0
        kind = (_mav.HEADING_TYPE_COURSE_OVER_GROUND if course_over_ground
                else _mav.HEADING_TYPE_HEADING)
        return self._command_int(target_system, target_component,
                                 _mav.MAV_CMD_GUIDED_CHANGE_HEADING, _mav.MAV_FRAME_GLOBAL,
                                 p1=float(kind), p2=deg, p3=lateral_accel_mps2)

    def param_request_read(self, target_system: int, target_component: int,
                           name: str) -> bytes:
        """PARAM_REQUEST_READ by name (param_index -1). ArduPilot answers with a PARAM_VALUE
        of index -1, or not at all when it has no parameter of that name
        (``GCS_MAVLINK::param_io_timer``; docs/ardupilot.md row: parameter handshake)."""
        raw = name.encode("ascii")
        if not 1 <= len(raw) <= 16:
            raise ValueError("parameter name must be 1..16 ASCII characters")
        return self.encode(self._tx.param_request_read_encode(
            target_system, target_component, raw, -1))

    def param_set(self, target_system: int, target_component: int, name: str,
                  value: float, *, param_type: int = _mav.MAV_PARAM_TYPE_REAL32) -> bytes:
        """PARAM_SET to a component (the payload node); confirm with its PARAM_VALUE."""
        raw = name.encode("ascii")
        if not 1 <= len(raw) <= 16:
            raise ValueError("parameter name must be 1..16 ASCII characters")
        _finite(value=value)
        return self.encode(self._tx.param_set_encode(
            target_system, target_component, raw, float(value), param_type))

    def script_item(self, target_system: int, target_component: int, seq: int,
                    name: str = "") -> bytes:
        """SCRIPT_ITEM: Paparazzi's module goes to flight-plan block ``seq`` when the target
        is its system id and no list transaction is under way; it has no answer of its own
        (its SCRIPT_CURRENT says the block changed; docs/paparazzi.md row SCRIPT_ITEM)."""
        if not 0 <= seq <= 0xFFFF:
            raise ValueError("SCRIPT_ITEM seq must be 0..65535")
        self._paparazzi("SCRIPT_ITEM")
        return self.encode(self._tx.script_item_encode(
            target_system, target_component, seq, name.encode("ascii")[:50]))

    def script_request_list(self, target_system: int, target_component: int) -> bytes:
        """SCRIPT_REQUEST_LIST: Paparazzi's module answers SCRIPT_COUNT and opens a list
        transaction (SCRIPT_ITEM to it is ignored until MISSION_ACK or its timeout)."""
        self._paparazzi("SCRIPT_REQUEST_LIST")
        return self.encode(self._tx.script_request_list_encode(target_system, target_component))

    def script_request(self, target_system: int, target_component: int, seq: int) -> bytes:
        """SCRIPT_REQUEST: the block ``seq``'s name, in a SCRIPT_ITEM (during the list)."""
        self._paparazzi("SCRIPT_REQUEST")
        return self.encode(self._tx.script_request_encode(target_system, target_component,
                                                          seq))

    def mission_ack(self, target_system: int, target_component: int) -> bytes:
        """MISSION_ACK (MAV_MISSION_ACCEPTED): ends Paparazzi's list transaction."""
        return self.encode(self._tx.mission_ack_encode(target_system, target_component,
                                                       _mav.MAV_MISSION_ACCEPTED))

    def _paparazzi(self, what: str) -> None:
        if self.dialect != "paparazzi":
            raise ValueError(f"{what} is Paparazzi's: a codec of dialect paparazzi")

    def statustext(self, text: str, severity: int = _mav.MAV_SEVERITY_INFO) -> list[bytes]:
        """STATUSTEXT; text over 50 bytes is split into chunks (MAVLink 2 ``id``/``chunk_seq``),
        at most 4 chunks."""
        raw = text.encode("utf-8", errors="replace")[:200]
        if len(raw) <= 50:
            return [self.encode(self._tx.statustext_encode(severity, raw, 0, 0))]
        self._statustext_id = self._statustext_id % 65535 + 1
        chunks = [raw[k:k + 50] for k in range(0, len(raw), 50)]
        return [self.encode(self._tx.statustext_encode(severity, ch, self._statustext_id, seq))
                for seq, ch in enumerate(chunks)]

    def timesync(self, tc1_ns: int, ts1_ns: int) -> bytes:
        """TIMESYNC: ``tc1_ns`` 0 asks, a non-zero ``tc1_ns`` answers the request ``ts1_ns``."""
        return self.encode(self._tx.timesync_encode(tc1_ns, ts1_ns))

    def named_value_float(self, name: str, value: float, *,
                          time_boot_ms: int | None = None) -> bytes:
        raw = name.encode("ascii")
        if not 1 <= len(raw) <= 10:
            raise ValueError("NAMED_VALUE_FLOAT name must be 1..10 ASCII characters")
        _finite(value=value)
        t = self.time_boot_ms() if time_boot_ms is None else time_boot_ms
        return self.encode(self._tx.named_value_float_encode(t, raw, float(value)))

    def encode_message(self, name: str, **fields: Any) -> bytes:
        """Encode any dialect message by name with keyword fields (tests, simulators)."""
        fn = getattr(self._tx, f"{name.lower()}_encode", None)
        if fn is None:
            raise ValueError(f"unknown MAVLink message {name!r}")
        return self.encode(fn(**{k: (v.encode() if isinstance(v, str) else v)
                                 for k, v in fields.items()}))


#: SET_ATTITUDE_TARGET's wire layout, as the dialect packs it (time_boot_ms, q[4], the three
#: body rates, thrust, target system and component, type_mask); another layout (a newer
#: dialect's) takes pymavlink's own encoder
_SAT: struct.Struct = _mav.MAVLink_set_attitude_target_message.unpacker
_SAT_WIRE = _SAT.format == "<I4fffffBBB"
_MCRF4XX: Callable[[bytes | bytearray, int], int] | None = getattr(_mav, "mcrf4xx", None)


def _crc(data: bytes | bytearray, crc_extra: int) -> int:
    """MAVLink's CRC-16/MCRF4XX of ``data`` then the message's CRC_EXTRA byte: fastcrc's in
    one call each when pymavlink found it, else pymavlink's own x25crc."""
    if _MCRF4XX is not None:
        return _MCRF4XX(bytes((crc_extra,)), _MCRF4XX(data, 0xFFFF))
    crc = _mav.x25crc(data)
    crc.accumulate(bytes((crc_extra,)))
    return int(crc.crc)


#: message id -> (struct size, the constructor's arguments picked from the unpacked tuple in
#: one call when the message has no arrays and no strings, else None, and the general plan:
#: [(index in the unpacked tuple, array length)] in the order of the constructor's arguments)
_Layout = tuple[int, Callable[[tuple[Any, ...]], tuple[Any, ...]] | None, list[tuple[int, int]]]
#: by class, not id: the two dialects have other messages at the same ids (180-184)
_LAYOUTS: dict[Any, _Layout] = {}


def _layout(cls: Any) -> _Layout:
    lay = _LAYOUTS.get(cls)
    if lay is None:
        lengths = list(cls.lengths)
        plan = [(sum(lengths[:order]), lengths[order]) for order in cls.orders]
        simple = (len(plan) > 1 and all(n == 1 for _, n in plan)
                  and "char" not in cls.fieldtypes)
        lay = _LAYOUTS[cls] = (cls.unpacker.size,
                                  operator.itemgetter(*(i for i, _ in plan)) if simple
                                  else None, plan)
    return lay


def _unpack(cls: Any, payload: bytes) -> Any:
    """The pymavlink message object of ``cls`` for a checked frame's payload, built as
    ``MAVLink.decode`` builds it (the payload zero-extended or cut to the wire size, unpacked
    with the class's struct, fields put back in declaration order, arrays as lists, char
    arrays stripped of NULs, then the class's constructor) without its second CRC, header
    unpacking and buffer copies: the codec has checked those already."""
    size, pick, plan = _layout(cls)
    if len(payload) < size:
        payload += bytes(size - len(payload))
    t = cls.unpacker.unpack_from(payload)
    if pick is not None:
        return cls(*pick(t))
    args: list[Any] = []
    for tip, n in plan:
        v = t[tip]
        if n != 1 and not isinstance(v, bytes):
            v = list(t[tip:tip + n])
        elif isinstance(v, bytes):
            v = v.rstrip(b"\x00")
        args.append(v)
    return cls(*args)


def _finite(**values: float) -> None:
    for k, v in values.items():
        if not math.isfinite(v):
            raise ValueError(f"{k} must be finite, got {v!r}")


def _next_magic(buf: bytearray, start: int) -> int:
    a = buf.find(b"\xfd", start)
    b = buf.find(b"\xfe", start)
    if a < 0:
        return len(buf) if b < 0 else b
    return a if b < 0 else min(a, b)


def frame_length(data: bytes | bytearray, offset: int = 0) -> int | None:
    """Length of the frame starting at ``offset`` from its header, or None if not a start."""
    if len(data) - offset < 3:
        return None
    b = data[offset]
    if b == _MAGIC_V2:
        return _HDR_V2 + data[offset + 1] + 2 + (_SIG_LEN if data[offset + 2] & 1 else 0)
    if b == _MAGIC_V1:
        return _HDR_V1 + data[offset + 1] + 2
    return None


__all__ = [
    "DEFAULT_COMPONENT_ID",
    "MAV_COMP_ID_ONBOARD_COMPUTER",
    "ROLL_ONLY_TYPE_MASK",
    "Codec",
    "CodecStats",
    "Message",
    "SigningConfig",
    "frame_length",
    "key_from_passphrase",
    "load_key_file",
    "message_id",
    "plane_mode_name",
    "plane_mode_number",
]


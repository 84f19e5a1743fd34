"""Codec: encoding helpers (ArduPlane semantics), framing robustness, signing."""

from __future__ import annotations

import hashlib
import math
import os

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from emplan_mav.shell.link.codec import (
    ROLL_ONLY_TYPE_MASK,
    Codec,
    SigningConfig,
    key_from_passphrase,
    load_key_file,
    message_id,
    plane_mode_name,
    plane_mode_number,
)

KEY = key_from_passphrase("correct horse battery staple")
EVIL = key_from_passphrase("not the key")
T0 = 1.7e9  # a wall clock in 2023, Unix s


def one(codec: Codec, frame: bytes):  # type: ignore[no-untyped-def]
    msgs = codec.feed(frame)
    assert len(msgs) == 1, codec.stats()
    return msgs[0]


def attitude(codec: Codec, t_ms: int = 1000) -> bytes:
    return codec.encode_message("ATTITUDE", time_boot_ms=t_ms, roll=0.1, pitch=0.2, yaw=0.3,
                                rollspeed=0.0, pitchspeed=0.0, yawspeed=0.0)


# ------------------------------------------------------------------ encoders


@pytest.fixture
def pair() -> tuple[Codec, Codec]:
    return Codec(7, 191), Codec(1, 1)


def test_heartbeat_identifies_onboard_computer(pair: tuple[Codec, Codec]) -> None:
    tx, rx = pair
    m = one(rx, tx.heartbeat())
    assert (m.name, m.system_id, m.component_id) == ("HEARTBEAT", 7, 191)
    assert m.get("type") == mav.MAV_TYPE_ONBOARD_CONTROLLER
    assert m.get("autopilot") == mav.MAV_AUTOPILOT_INVALID
    assert m.frame[0] == 0xFD  # MAVLink 2


def test_sequence_numbers_wrap(pair: tuple[Codec, Codec]) -> None:
    tx, rx = pair
    seqs = [one(rx, tx.heartbeat()).seq for _ in range(300)]
    assert seqs[:3] == [0, 1, 2]
    assert seqs[256] == 0
    assert tx.stats().frames_sent == 300


@pytest.mark.parametrize(("rate_hz", "interval_us"), [(25.0, 40_000.0), (2.0, 500_000.0),
                                                      (0.0, -1.0)])
def test_set_message_interval(pair: tuple[Codec, Codec], rate_hz: float,
                              interval_us: float) -> None:
    """docs/ardupilot.md row: SET_MESSAGE_INTERVAL (param2 in µs; 0 Hz is -1, stop)."""
    tx, rx = pair
    m = one(rx, tx.set_message_interval(1, 1, message_id("BATTERY_STATUS"), rate_hz))
    assert m.name == "COMMAND_LONG"
    assert m.get("command") == mav.MAV_CMD_SET_MESSAGE_INTERVAL
    assert m.get("param1") == 147
    assert m.get("param2") == pytest.approx(interval_us)
    assert (m.get("target_system"), m.get("target_component")) == (1, 1)


def test_set_mode_guided(pair: tuple[Codec, Codec]) -> None:
    tx, rx = pair
    assert plane_mode_number("guided") == 15
    assert plane_mode_number("AUTO") == 10
    assert plane_mode_name(15) == "GUIDED"
    assert plane_mode_name(99) == "UNKNOWN(99)"
    m = one(rx, tx.set_mode(1, 1, plane_mode_number("GUIDED")))
    assert m.get("command") == mav.MAV_CMD_DO_SET_MODE
    assert m.get("param1") == mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert m.get("param2") == 15


def _arduplane_applies(type_mask: int) -> dict[str, bool]:
    """ArduPlane/GCS_Mavlink.cpp SET_ATTITUDE_TARGET logic, restated for the test."""
    inv = type_mask ^ 0xFF
    att = inv & 0b1000_0111
    return {"roll": bool(att & 0b1000_0001) or att == 0b1000_0000,
            "pitch": bool(att & 0b1000_0010) or att == 0b1000_0000,
            "yaw": bool(att & 0b1000_0100) or att == 0b1000_0000,
            "throttle": bool(inv & 0b0100_0000)}


@pytest.mark.parametrize("roll_rad", [0.0, 0.35, -0.6, 1.2])
def test_set_attitude_target_is_roll_only_for_arduplane(pair: tuple[Codec, Codec],
                                                        roll_rad: float) -> None:
    """docs/ardupilot.md row: SET_ATTITUDE_TARGET's type_mask and quaternion."""
    tx, rx = pair
    m = one(rx, tx.set_attitude_target_roll(1, 1, roll_rad, time_boot_ms=1234))
    assert m.get("type_mask") == ROLL_ONLY_TYPE_MASK == 0xC6
    assert _arduplane_applies(m.get("type_mask")) == {
        "roll": True, "pitch": False, "yaw": False, "throttle": False}
    w, x, y, z = m.get("q")
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    assert roll == pytest.approx(roll_rad, abs=1e-6)
    assert m.get("time_boot_ms") == 1234
    with pytest.raises(ValueError, match="finite"):
        tx.set_attitude_target_roll(1, 1, math.nan)


def test_roll_setpoint_frames_are_pymavlinks_byte_for_byte() -> None:
    """The 25 Hz SET_ATTITUDE_TARGET is packed by the codec itself (no message object): its
    frames are those pymavlink's encoder makes, byte for byte, through a sequence wrap, for
    rolls of either sign and zero, and the counters count them; a payload ending in zero
    bytes (type_mask 0, which the daemon never sends) is trimmed as pymavlink trims it; with
    signing the codec keeps pymavlink's encoder (which signs)."""
    fast, ref = Codec(7, 191), Codec(7, 191)
    for k in range(300):
        roll = (-1.0) ** k * 0.004 * k
        t_ms = 1000 * k + 7
        got = fast.set_attitude_target_roll(1, 1, roll, time_boot_ms=t_ms)
        q = [math.cos(roll / 2.0), math.sin(roll / 2.0), 0.0, 0.0]
        want = ref.encode(ref._tx.set_attitude_target_encode(
            t_ms, 1, 1, ROLL_ONLY_TYPE_MASK, q, 0.0, 0.0, 0.0, 0.0))
        assert got == want, k
    assert fast.stats().frames_sent == ref.stats().frames_sent == 300
    assert fast.stats().bytes_sent == ref.stats().bytes_sent
    cls = mav.MAVLink_set_attitude_target_message
    trimmed = fast._frame(cls, cls.unpacker.pack(5, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                                                 0, 0, 0))
    assert trimmed == ref.encode(ref._tx.set_attitude_target_encode(
        5, 0, 0, 0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0.0))
    assert trimmed[1] < cls.unpacker.size
    signer = Codec(7, 191, signing=SigningConfig(key=KEY), wall_clock=lambda: T0)
    frame = signer.set_attitude_target_roll(1, 1, 0.1, time_boot_ms=5)
    rx = Codec(1, 1, signing=SigningConfig(key=KEY), wall_clock=lambda: T0)
    (m,) = rx.feed(frame)
    assert m.signed
    assert m.get("type_mask") == ROLL_ONLY_TYPE_MASK


def test_do_reposition(pair: tuple[Codec, Codec]) -> None:
    """docs/ardupilot.md row: DO_REPOSITION's radius (param3 > 0, param4 the direction)."""
    tx, rx = pair
    m = one(rx, tx.do_reposition(1, 1, 47.3977419, 8.5455938, 120.0, radius_m=150.0,
                                 ccw=True, change_mode=True))
    assert m.name == "COMMAND_INT"
    assert m.get("command") == mav.MAV_CMD_DO_REPOSITION
    assert m.get("frame") == mav.MAV_FRAME_GLOBAL_RELATIVE_ALT
    assert (m.get("x"), m.get("y")) == (473977419, 85455938)
    assert m.get("z") == pytest.approx(120.0)
    assert m.get("param2") == mav.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE
    assert m.get("param3") == pytest.approx(150.0)
    assert m.get("param4") != 0  # ArduPlane: non-zero → counter-clockwise
    cw = one(rx, tx.do_reposition(1, 1, -35.0, 149.0, 500.0, alt_frame="amsl"))
    assert (cw.get("param4"), cw.get("param2"), cw.get("frame")) == (0, 0, mav.MAV_FRAME_GLOBAL)
    with pytest.raises(ValueError, match="range"):
        tx.do_reposition(1, 1, 91.0, 0.0, 100.0)


def test_guided_change_commands(pair: tuple[Codec, Codec]) -> None:
    """docs/ardupilot.md rows: GUIDED_CHANGE_SPEED, GUIDED_CHANGE_HEADING param2."""
    tx, rx = pair
    s = one(rx, tx.guided_change_speed(1, 1, 18.5, accel_mps2=1.0))
    assert (s.name, s.get("command")) == ("COMMAND_INT", mav.MAV_CMD_GUIDED_CHANGE_SPEED)
    assert (s.get("param1"), s.get("param2"), s.get("param3")) == (
        mav.SPEED_TYPE_AIRSPEED, pytest.approx(18.5), pytest.approx(1.0))
    a = one(rx, tx.guided_change_altitude(1, 1, 150.0))
    assert a.get("command") == mav.MAV_CMD_GUIDED_CHANGE_ALTITUDE
    assert (a.get("frame"), a.get("z")) == (mav.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                                            pytest.approx(150.0))
    h = one(rx, tx.guided_change_heading(1, 1, -math.pi / 2, lateral_accel_mps2=3.0))
    assert h.get("command") == mav.MAV_CMD_GUIDED_CHANGE_HEADING
    assert h.get("param1") == mav.HEADING_TYPE_COURSE_OVER_GROUND
    assert h.get("param2") == pytest.approx(270.0)  # ArduPlane accepts only [0, 360)
    assert h.get("param3") == pytest.approx(3.0)
    h0 = one(rx, tx.guided_change_heading(1, 1, -1e-18, lateral_accel_mps2=3.0))
    assert 0.0 <= h0.get("param2") < 360.0
    hh = one(rx, tx.guided_change_heading(1, 1, 0.5, lateral_accel_mps2=3.0,
                                          course_over_ground=False))
    assert hh.get("param1") == mav.HEADING_TYPE_HEADING


def test_change_heading_needs_a_lateral_acceleration_limit(pair: tuple[Codec, Codec]) -> None:
    """docs/ardupilot.md row: GUIDED_CHANGE_HEADING param3. ArduPlane banks at most
    atan(max(param3, 0.05)/g): a 0 (the codec's old default) is 0.3° of bank, so the limit
    has no default and must be > 0."""
    tx, _ = pair
    with pytest.raises(TypeError):
        tx.guided_change_heading(1, 1, 0.5)  # type: ignore[call-arg]
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="lateral_accel_mps2"):
            tx.guided_change_heading(1, 1, 0.5, lateral_accel_mps2=bad)


def test_param_set_statustext_named_value(pair: tuple[Codec, Codec]) -> None:
    tx, rx = pair
    p = one(rx, tx.param_set(1, 42, "QOS_LEVEL", 2.0))
    assert (p.get("target_component"), p.get("param_id"), p.get("param_value")) == (
        42, "QOS_LEVEL", 2.0)
    with pytest.raises(ValueError, match="16"):
        tx.param_set(1, 42, "X" * 17, 1.0)
    s = one(rx, tx.statustext("emplan: mission start", mav.MAV_SEVERITY_NOTICE)[0])
    assert (s.get("text"), s.get("severity")) == ("emplan: mission start", 5)
    long = "plan infeasible: predicted shortfall " + "1234.5 J " * 12
    chunks = [one(rx, f) for f in tx.statustext(long)]
    assert len(chunks) > 1
    assert {c.get("id") for c in chunks} == {chunks[0].get("id")} != {0}
    assert [c.get("chunk_seq") for c in chunks] == list(range(len(chunks)))
    assert "".join(c.get("text") for c in chunks) == long[:200]
    n = one(rx, tx.named_value_float("E_USABLE", 123456.5, time_boot_ms=99))
    assert (n.get("name"), n.get("value"), n.get("time_boot_ms")) == ("E_USABLE", 123456.5, 99)


# ------------------------------------------------------------------ framing


def test_corrupt_length_byte_does_not_hide_following_frames() -> None:
    tx = Codec(7, 191)
    good = attitude(tx)
    bad = bytearray(tx.heartbeat())
    bad[1] = 200  # corrupt length: pymavlink would discard the 212 bytes it claims
    # datagram: the incomplete claimed frame is dropped at the end, the rest rescanned
    rx = Codec(1, 1, datagram=True)
    assert [m.name for m in rx.feed(b"\x00junk\x01" + bytes(bad) + good)] == ["ATTITUDE"]
    st = rx.stats()
    assert st.garbage_bytes >= 6
    assert st.bytes_in == st.bytes_accepted + st.bytes_dropped
    # stream: the claimed frame waits for its bytes, fails its CRC, and we resynchronise
    rs = Codec(1, 1)
    assert rs.feed(bytes(bad) + good) == []
    later = [attitude(tx, t) for t in range(2000, 2010)]
    names = [m.name for m in rs.feed(b"".join(later))]
    assert names == ["ATTITUDE"] * 11
    st = rs.stats()
    assert st.bad_crc >= 1
    assert st.bytes_in == st.bytes_accepted + st.bytes_dropped + st.bytes_pending


def test_crc_error_counted(pair: tuple[Codec, Codec]) -> None:
    tx, rx = pair
    f = bytearray(attitude(tx))
    f[12] ^= 0x55  # payload byte
    assert rx.feed(bytes(f)) == []
    assert rx.stats().bad_crc == 1
    assert rx.stats().frames_ok == 0


def test_stream_split_anywhere_and_v1(pair: tuple[Codec, Codec]) -> None:
    tx, rx = pair
    v1 = bytes(tx._tx.heartbeat_encode(18, 8, 0, 0, 4).pack(tx._tx, force_mavlink1=True))
    stream = tx.heartbeat() + attitude(tx) + v1 + tx.param_set(1, 2, "A", 1.0)
    names = [m.name for b in stream for m in rx.feed(bytes([b]))]
    assert names == ["HEARTBEAT", "ATTITUDE", "HEARTBEAT", "PARAM_SET"]
    assert rx.stats().bytes_accepted == len(stream)


def test_unknown_msgid_truncated_and_other_system() -> None:
    tx = Codec(9, 1)
    rx = Codec(1, 191, accept_systems={1}, datagram=True)
    assert 60000 not in mav.mavlink_map
    unknown = bytes([0xFD, 2, 0, 0, 0, 1, 1]) + (60000).to_bytes(3, "little") + b"\x01\x02ab"
    assert rx.feed(unknown) == []
    assert rx.stats().unknown_msgid == 1
    assert rx.feed(attitude(tx)) == []
    assert rx.stats().other_system == 1
    own = Codec(1, 1)
    assert rx.feed(attitude(own)[:-3]) == []  # datagram mode: the leftover is dropped
    st = rx.stats()
    assert (st.truncated, st.bytes_pending) == (1, 0)
    assert [m.name for m in rx.feed(attitude(own))] == ["ATTITUDE"]
    assert st.frames_dropped == 3


def _v2_frame(cls: type, payload: bytes, seq: int = 0) -> bytes:
    """A MAVLink 2 frame of ``cls`` around any payload, CRC and all (built by hand, as no
    encoder would: any length, any bytes)."""
    mid = cls.id  # type: ignore[attr-defined]
    head = bytes([0xFD, len(payload), 0, 0, seq, 1, 1]) + mid.to_bytes(3, "little")
    crc = mav.x25crc(head[1:] + payload)
    crc.accumulate(bytes((cls.crc_extra,)))  # type: ignore[attr-defined]
    return head + payload + crc.crc.to_bytes(2, "little")


def _same(a: object, b: object) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(map(_same, a, b))
    return type(a) is type(b) and a == b


def test_payload_decoding_is_pymavlinks() -> None:
    """The codec builds each payload's fields itself (no second CRC, no header unpacking):
    for every message of the dialect, random payloads of every kind of length (trimmed as
    MAVLink 2 trims trailing zeros, exact, longer than the wire size) decode to the fields
    pymavlink's own ``MAVLink.decode`` gives, value for value and type for type."""
    import random

    rng = random.Random(25)
    ref = mav.MAVLink(None)
    rx = Codec(1, 191, datagram=True)
    checked = 0
    for cls in mav.mavlink_map.values():
        size = cls.unpacker.size
        for n in sorted({1, max(size // 2, 1), size, min(size + 7, 255)}):
            payload = bytes(rng.randrange(256) for _ in range(n))
            frame = _v2_frame(cls, payload)
            want = ref.decode(bytearray(frame))
            (got,) = rx.feed(frame)
            assert got.name == want.get_type()
            for k in want.get_fieldnames():
                assert _same(got.get(k), getattr(want, k)), (cls.msgname, n, k)
            checked += 1
    assert checked > 4 * 200  # every message of ardupilotmega, four lengths each
    assert rx.stats().frames_ok == checked


def test_frames_not_in_decode_ids_are_checked_counted_and_not_decoded() -> None:
    """docs/architecture.md "Where the daemon's CPU goes": what the decoder will drop is not
    decoded (the id is in the header), but it is framed, CRC-checked and counted as before,
    and a corrupted one is still dropped as bad_crc."""
    tx = Codec(1, 1)
    rx = Codec(1, 191, datagram=True, decode_ids={message_id("ATTITUDE")})
    bad = bytearray(tx.heartbeat())
    bad[8] ^= 0x01  # a header byte: the CRC covers it
    msgs = rx.feed(tx.heartbeat() + attitude(tx) + bytes(bad))
    assert [(m.name, m.decoded) for m in msgs] == [("HEARTBEAT", False), ("ATTITUDE", True)]
    assert msgs[1].get("pitch") == pytest.approx(0.2)
    with pytest.raises(ValueError, match="not decoded"):
        msgs[0].get("type")
    st = rx.stats()
    assert (st.frames_ok, st.bad_crc) == (2, 1)
    assert st.bytes_in == st.bytes_accepted + st.bytes_dropped


def test_the_decoder_reads_only_what_the_codec_decodes() -> None:
    """The daemon's codec decodes ``Decoder.DECODED_IDS`` only: telemetry outside it (here
    GPS_RAW_INT and RAW_IMU, which ArduPlane streams by default) is counted ``ignored``, and
    every record the decoder makes still comes (the decoder never reads an undecoded one)."""
    from emplan_mav.shell.link.decode import Decoder

    tx = Codec(1, 1)
    rx = Codec(1, 191, datagram=True, decode_ids=Decoder.DECODED_IDS)
    dec = Decoder(vehicle_system_id=1)
    frames = [
        attitude(tx, 1000),
        tx.encode_message("GPS_RAW_INT", time_usec=0, fix_type=3, lat=1, lon=2, alt=3,
                          eph=0, epv=0, vel=0, cog=0, satellites_visible=9),
        tx.encode_message("RAW_IMU", time_usec=0, xacc=0, yacc=0, zacc=0, xgyro=0, ygyro=0,
                          zgyro=0, xmag=0, ymag=0, zmag=0),
        tx.encode_message("WIND", direction=-45.0, speed=4.0, speed_z=0.0),
    ]
    items = [it for f in frames for m in rx.feed(f) for it in dec.decode(m)]
    assert [type(it).__name__ for it in items] == ["AttitudeRecord", "WindRecord"]
    assert dec.stats().ignored == 2
    assert {message_id(n) for n in ("HEARTBEAT", "GLOBAL_POSITION_INT", "BATTERY_STATUS",
                                    "SYS_STATUS", "COMMAND_ACK", "PARAM_VALUE", "TIMESYNC",
                                    "STATUSTEXT")} <= Decoder.DECODED_IDS


# ------------------------------------------------------------------ signing


def signed(sysid: int, key: bytes, wall: float = T0, **kw: object) -> Codec:
    return Codec(sysid, 1, signing=SigningConfig(key=key, **kw),  # type: ignore[arg-type]
                 wall_clock=lambda: wall)


def test_passphrase_is_sha256() -> None:
    assert key_from_passphrase("abc") == hashlib.sha256(b"abc").digest()
    with pytest.raises(ValueError, match="32"):
        SigningConfig(key=b"short")


def test_signed_peer_accepted_attackers_rejected() -> None:
    rx = Codec(255, 191, signing=SigningConfig(key=KEY), wall_clock=lambda: T0)
    vehicle = signed(1, KEY)
    m = one(rx, attitude(vehicle))
    assert m.signed
    unsigned_attacker = Codec(1, 1)
    wrong_key_attacker = signed(1, EVIL)
    assert rx.feed(unsigned_attacker.set_mode(255, 191, 0)) == []
    assert rx.feed(wrong_key_attacker.set_mode(255, 191, 0)) == []
    st = rx.stats()
    assert (st.unsigned_rejected, st.bad_signature, st.frames_ok) == (1, 1, 1)


def test_replay_and_stale_streams_rejected() -> None:
    rx = Codec(255, 191, signing=SigningConfig(key=KEY), wall_clock=lambda: T0)
    vehicle = signed(1, KEY)
    f = attitude(vehicle)
    assert len(rx.feed(f)) == 1
    assert rx.feed(f) == []  # exact replay: same timestamp
    assert rx.stats().replayed == 1
    old = signed(2, KEY, wall=T0 - 120.0)  # new stream two minutes behind our clock
    assert rx.feed(attitude(old)) == []
    assert rx.stats().replayed == 2
    assert len(rx.feed(attitude(signed(3, KEY, wall=T0 - 30.0)))) == 1  # within a minute


def test_wrong_key_future_timestamp_cannot_block_the_vehicle() -> None:
    """pymavlink records a stream timestamp before checking the signature; we do not."""
    rx = Codec(255, 191, signing=SigningConfig(key=KEY), wall_clock=lambda: T0)
    vehicle = signed(1, KEY)
    assert len(rx.feed(attitude(vehicle))) == 1
    attacker = signed(1, EVIL, wall=T0 + 10 * 365 * 86400)
    assert rx.feed(attitude(attacker)) == []
    assert len(rx.feed(attitude(vehicle))) == 1
    assert rx.stats().bad_signature == 1


def test_allow_list_and_permissive_mode() -> None:
    rx = Codec(255, 191, signing=SigningConfig(key=KEY), wall_clock=lambda: T0)
    radio = Codec(51, 68)
    rs = radio.encode_message("RADIO_STATUS", rssi=200, remrssi=190, txbuf=90, noise=40,
                              remnoise=41, rxerrors=0, fixed=0)
    assert one(rx, rs).signed is False
    loose = Codec(255, 191, signing=SigningConfig(key=KEY, require_signed=False),
                  wall_clock=lambda: T0)
    assert len(loose.feed(attitude(Codec(1, 1)))) == 1
    assert loose.feed(attitude(signed(1, EVIL))) == []
    assert (loose.stats().unsigned_accepted, loose.stats().bad_signature) == (1, 1)


def test_signing_interoperates_with_pymavlink() -> None:
    # pymavlink signs → we verify
    pm = mav.MAVLink(None, 1, 1)
    pm.signing.secret_key = KEY
    pm.signing.sign_outgoing = True
    pm.signing.link_id = 3
    pm.signing.timestamp = int((T0 - 1420070400) * 100_000)
    rx = Codec(255, 191, signing=SigningConfig(key=KEY), wall_clock=lambda: T0)
    m = one(rx, bytes(pm.heartbeat_encode(1, 3, 0, 0, 4).pack(pm)))
    assert m.signed
    # we sign → pymavlink verifies
    ours = Codec(255, 191, signing=SigningConfig(key=KEY, link_id=5), wall_clock=lambda: T0)
    check = mav.MAVLink(None)
    check.signing.secret_key = KEY
    check.signing.timestamp = int((T0 - 1420070400) * 100_000)
    got = check.decode(bytearray(ours.heartbeat()))
    assert got.get_signed()
    assert got.get_link_id() == 5
    check_bad = mav.MAVLink(None)
    check_bad.signing.secret_key = EVIL
    with pytest.raises(mav.MAVError):
        check_bad.decode(bytearray(ours.heartbeat()))


def test_outgoing_timestamps_increase_even_with_a_frozen_clock() -> None:
    tx = signed(1, KEY)
    stamps = [int.from_bytes(tx.heartbeat()[-12:-6], "little") for _ in range(5)]
    assert stamps == sorted(set(stamps))
    assert stamps[0] >= int((T0 - 1420070400) * 100_000)


def test_load_key_file(tmp_path: os.PathLike[str]) -> None:
    p = os.path.join(tmp_path, "key")
    with open(p, "w") as f:
        f.write(KEY.hex() + "\n")
    os.chmod(p, 0o644)
    with pytest.raises(ValueError, match="owner"):
        load_key_file(p)
    os.chmod(p, 0o600)
    assert load_key_file(p) == KEY
    with open(p, "wb") as f:
        f.write(b"too short")
    with pytest.raises(ValueError, match="32 raw bytes"):
        load_key_file(p)

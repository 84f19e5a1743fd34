"""Fuzzing the MAVLink reader (issue 9): random and mutated frames never raise, every byte
is accounted for, untouched frames survive, and no attacker frame passes signing."""

from __future__ import annotations

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from emplan_mav.shell.link.codec import Codec, CodecStats, SigningConfig, key_from_passphrase
from emplan_mav.shell.link.decode import Decoder

KEY = key_from_passphrase("fuzz key")
EVIL = key_from_passphrase("evil key")
T0 = 1.7e9
FUZZ = settings(derandomize=True, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow])


def _corpus(codec: Codec) -> list[bytes]:
    u16 = 0xFFFF
    return [
        codec.heartbeat(),
        codec.encode_message("ATTITUDE", time_boot_ms=1234, roll=0.1, pitch=-0.2, yaw=3.0,
                             rollspeed=0.0, pitchspeed=0.0, yawspeed=0.0),
        codec.encode_message("GLOBAL_POSITION_INT", time_boot_ms=1300, lat=473977419,
                             lon=85455938, alt=488000, relative_alt=120000, vx=1500, vy=0,
                             vz=0, hdg=u16),
        codec.encode_message("BATTERY_STATUS", id=0, battery_function=0, type=0,
                             temperature=0, voltages=[4000] * 4 + [u16] * 6,
                             current_battery=1500, current_consumed=10, energy_consumed=3,
                             battery_remaining=90, voltages_ext=[0] * 4),
        codec.encode_message("SYS_STATUS", onboard_control_sensors_present=0,
                             onboard_control_sensors_enabled=0,
                             onboard_control_sensors_health=0, load=0, voltage_battery=12000,
                             current_battery=-1, battery_remaining=-1, drop_rate_comm=0,
                             errors_comm=0, errors_count1=0, errors_count2=0,
                             errors_count3=0, errors_count4=0),
        codec.encode_message("VFR_HUD", airspeed=17.0, groundspeed=18.0, heading=90,
                             throttle=40, alt=120.0, climb=0.1),
        codec.encode_message("WIND", direction=-45.0, speed=4.0, speed_z=0.0),
        codec.set_mode(1, 1, 15),
        codec.param_set(1, 42, "QOS_LEVEL", 1.0),
        *codec.statustext("x" * 120),
    ]


PLAIN = _corpus(Codec(1, 1))
SIGNED = _corpus(Codec(1, 1, signing=SigningConfig(key=KEY), wall_clock=lambda: T0))
ATTACK = (_corpus(Codec(1, 1, signing=SigningConfig(key=EVIL), wall_clock=lambda: T0 + 1e6))
          + _corpus(Codec(1, 1)))


def _balanced(s: CodecStats) -> bool:
    return s.bytes_in == s.bytes_accepted + s.bytes_dropped + s.bytes_pending


@st.composite
def mutated(draw: st.DrawFn, corpus: list[bytes]) -> tuple[bytes, list[int]]:
    """Concatenated corpus frames with bit flips, byte insertions/deletions, truncations;
    returns the stream and the chunk sizes to feed it in."""
    frames = draw(st.lists(st.sampled_from(corpus), min_size=1, max_size=12))
    data = bytearray(b"".join(frames))
    for _ in range(draw(st.integers(0, 6))):
        op = draw(st.sampled_from(["flip", "insert", "delete", "truncate", "magic"]))
        if not data:
            break
        pos = draw(st.integers(0, len(data) - 1))
        if op == "flip":
            data[pos] ^= 1 << draw(st.integers(0, 7))
        elif op == "insert":
            data[pos:pos] = draw(st.binary(min_size=1, max_size=8))
        elif op == "delete":
            del data[pos:pos + draw(st.integers(1, 8))]
        elif op == "truncate":
            del data[pos:]
        else:
            data[pos] = draw(st.sampled_from([0xFD, 0xFE]))
    cuts = draw(st.lists(st.integers(1, 64), max_size=20))
    return bytes(data), cuts


def _feed_in_chunks(codec: Codec, data: bytes, cuts: list[int]) -> list[object]:
    out: list[object] = []
    i = 0
    for c in cuts:
        out += codec.feed(data[i:i + c])
        i += c
    out += codec.feed(data[i:])
    return out


@settings(FUZZ, max_examples=1000)
@given(chunks=st.lists(st.binary(max_size=300), max_size=8))
def test_random_bytes_never_raise(chunks: list[bytes]) -> None:
    for codec in (Codec(1, 191), Codec(1, 191, datagram=True)):
        dec = Decoder()
        n = 0
        for c in chunks:
            msgs = codec.feed(c)
            n += len(msgs)
            for m in msgs:
                dec.decode(m)
        s = codec.stats()
        assert _balanced(s)
        assert s.frames_ok == n
        assert s.internal_error == 0
        if codec.datagram:
            assert s.bytes_pending == 0


@settings(FUZZ, max_examples=1200)
@given(case=mutated(PLAIN))
def test_mutated_stream_never_raises_and_balances(case: tuple[bytes, list[int]]) -> None:
    data, cuts = case
    codec = Codec(1, 191, accept_systems={1, 2})
    dec = Decoder()
    msgs = _feed_in_chunks(codec, data, cuts)
    for m in msgs:
        dec.decode(m)  # type: ignore[arg-type]
    s = codec.stats()
    assert _balanced(s)
    assert s.frames_ok == len(msgs)
    assert s.internal_error == 0
    assert s.bytes_pending < 300  # at most one incomplete frame is ever buffered


@settings(FUZZ, max_examples=1000)
@given(picks=st.lists(st.tuples(st.integers(0, len(PLAIN) - 1), st.booleans(),
                                st.integers(0, 10_000)), min_size=1, max_size=15))
def test_datagrams_untouched_frames_always_survive(
        picks: list[tuple[int, bool, int]]) -> None:
    codec = Codec(1, 191, datagram=True)
    for idx, damage, where in picks:
        frame = bytearray(PLAIN[idx])
        if damage:
            pos = where % len(frame)
            frame[pos] ^= 0xFF if pos else 0x01
        msgs = codec.feed(bytes(frame))
        if not damage:
            assert [m.frame for m in msgs] == [PLAIN[idx]]
        else:
            assert all(m.frame != PLAIN[idx] for m in msgs)
    s = codec.stats()
    assert _balanced(s)
    assert s.bytes_pending == 0


@settings(FUZZ, max_examples=1000)
@given(case=mutated(ATTACK))
def test_no_attacker_frame_passes_signing(case: tuple[bytes, list[int]]) -> None:
    data, cuts = case
    codec = Codec(1, 191, signing=SigningConfig(key=KEY, allow_unsigned=frozenset()),
                  wall_clock=lambda: T0)
    assert _feed_in_chunks(codec, data, cuts) == []
    assert _balanced(codec.stats())


@settings(FUZZ, max_examples=500)
@given(case=mutated(SIGNED))
def test_mutated_signed_frames_only_genuine_pass(case: tuple[bytes, list[int]]) -> None:
    data, cuts = case
    codec = Codec(1, 191, signing=SigningConfig(key=KEY), wall_clock=lambda: T0)
    msgs = _feed_in_chunks(codec, data, cuts)
    genuine = set(SIGNED)
    assert all(m.signed and m.frame in genuine for m in msgs)  # type: ignore[attr-defined]
    assert _balanced(codec.stats())

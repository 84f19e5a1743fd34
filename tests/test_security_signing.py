"""MAVLink 2 signing end to end (issue 9).

In-process: the SITL vehicle with a key signs every frame and ignores commands and
parameter writes that are unsigned or signed with another key.

Processes (slow): the SITL and the daemon share a key; an attacker on the daemon's UDP
port sends unsigned and wrongly signed forgeries (a vehicle HEARTBEAT in MANUAL, a
BATTERY_STATUS claiming an empty pack, PARAM_VALUEs, commands and a mission upload) and
replays recorded genuine frames. The daemon's mode, mission, QoS and energy estimate do
not move, the forgeries are dropped and counted one for one, the attacker gets nothing
back, and every frame the daemon sent verifies with the key. The unsigned baseline (the
same spoof believed) is the last step of test_faults_sitl's link test.

docs/ardupilot.md row: "Signing: what is accepted unsigned".
"""

from __future__ import annotations

import hashlib
import socket
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest
from test_faults_sim import Capture
from test_faults_sitl import Rig, ours

from emplan_mav.bench.daemon import free_udp_port
from emplan_mav.shell.link.codec import Codec, SigningConfig
from emplan_mav.shell.link.tlog import iter_frames
from emplan_sim.bridge import Bridge
from emplan_sim.scenario import load_scenario

KEY = hashlib.sha256(b"emplan-mav test signing key").digest()
EVIL = hashlib.sha256(b"not the key").digest()


def _signed(key: bytes, system_id: int = 255, component_id: int = 190) -> Codec:
    return Codec(system_id=system_id, component_id=component_id,
                 signing=SigningConfig(key=key), datagram=True)


def _set_mode_guided(codec: Codec) -> bytes:
    return codec.set_mode(1, 1, 15)


# ------------------------------------------------------------------ the vehicle (in-process)


def _vehicle() -> tuple[Bridge, Capture]:
    cap = Capture()
    b = Bridge(replace(load_scenario("default"), seed=5), cap, signing_key=KEY)
    cap.bridge = b
    b.run_for(1.0)
    return b, cap


def test_signed_vehicle_signs_everything_it_sends() -> None:
    b, cap = _vehicle()
    b.run_for(3.0)
    reader = Codec(signing=SigningConfig(key=KEY), datagram=True)
    msgs = [m for _, d in cap.sent for m in reader.feed(d)]
    st = reader.stats()
    assert len(msgs) > 50
    assert all(m.signed for m in msgs)
    assert st.frames_dropped == 0
    assert {m.component_id for m in msgs} == {1, 100}  # autopilot and payload


@pytest.mark.parametrize("sender", ["unsigned", "wrong key", "right key"])
def test_signed_vehicle_obeys_only_the_key(sender: str) -> None:
    b, cap = _vehicle()
    codec = {"unsigned": Codec(system_id=255, component_id=190),
             "wrong key": _signed(EVIL), "right key": _signed(KEY)}[sender]
    cap.inbox.append(_set_mode_guided(codec))
    cap.inbox.append(codec.param_set(1, 100, "QOS_RATE", 0.0))
    b.run_for(0.2)
    obeyed = sender == "right key"
    assert (b.nav.mode.name == "GUIDED") is obeyed
    assert (float(b.payload.qos[0]) == 0.0) is obeyed
    assert b.endpoint.rejected == (0 if obeyed else 2)


@pytest.mark.parametrize("channel", [1, 0])
def test_unsigned_frames_on_channel_0_and_radio_status_everywhere(channel: int) -> None:
    """ArduPilot's ``accept_unsigned_callback`` (GCS_Signing.cpp): with a key, channel 0
    (SERIAL0, USB) takes every frame, unsigned or signed with another key; any other
    channel takes only RADIO_STATUS and RADIO unsigned. docs/ardupilot.md row: "Signing:
    what is accepted unsigned"."""
    cap = Capture()
    b = Bridge(replace(load_scenario("default"), seed=5, autopilot_link_channel=channel),
               cap, signing_key=KEY)
    cap.bridge = b
    b.run_for(1.0)
    assert b.endpoint.channel == channel
    unsigned, evil = Codec(system_id=255, component_id=190), _signed(EVIL)
    radio = dict(rssi=200, remrssi=190, txbuf=90, noise=40, remnoise=38, rxerrors=0,
                 fixed=0)
    before = b.endpoint.received
    cap.inbox.append(unsigned.encode_message("RADIO_STATUS", **radio))
    cap.inbox.append(evil.encode_message("RADIO_STATUS", **radio))
    b.run_for(0.2)
    assert b.endpoint.received == before + 2  # on every channel
    assert b.endpoint.rejected == 0
    cap.inbox.append(_set_mode_guided(unsigned))
    cap.inbox.append(evil.param_set(1, 100, "QOS_RATE", 0.0))
    b.run_for(0.2)
    on_usb = channel == 0
    assert (b.nav.mode.name == "GUIDED") is on_usb
    assert (float(b.payload.qos[0]) == 0.0) is on_usb
    assert b.endpoint.rejected == (0 if on_usb else 2)
    # the vehicle signs what it sends on either channel, with the channel as its link id
    reader = Codec(signing=SigningConfig(key=KEY), datagram=True)
    msgs = [m for _, d in cap.sent[-20:] for m in reader.feed(d)]
    assert msgs
    assert all(m.signed for m in msgs)
    assert {m.frame[-13] for m in msgs} == {channel}  # the signature block's link id


# ------------------------------------------------------------------ the daemon (processes)


def _forgeries(rig: Rig) -> dict[str, list[bytes]]:
    unsigned_vehicle = Codec(system_id=1, component_id=1)
    unsigned_payload = Codec(system_id=1, component_id=100)
    gcs = Codec(system_id=255, component_id=190)
    evil = _signed(EVIL, 1, 1)
    u16 = 0xFFFF
    empty_pack: dict[str, Any] = dict(
        id=0, battery_function=0, type=0, temperature=0x7FFF,
        voltages=[12000] + [u16] * 9, current_battery=9000, current_consumed=4900,
        energy_consumed=26000, battery_remaining=1, time_remaining=0, charge_state=0,
        voltages_ext=[0] * 4, mode=0, fault_bitmask=0)
    manual = dict(type=1, autopilot=3, base_mode=1, custom_mode=0, system_status=4)
    unsigned, foreign = [], []
    for _ in range(60):
        unsigned += [
            unsigned_vehicle.encode_message("HEARTBEAT", **manual),
            unsigned_vehicle.encode_message("BATTERY_STATUS", **empty_pack),
            unsigned_payload.encode_message("PARAM_VALUE", param_id="QOS_RATE", param_value=0.0,
                                            param_type=9, param_count=1, param_index=0)]
        foreign += [  # a "ground station" commanding the daemon: not even the vehicle's id
            gcs.encode_message("COMMAND_LONG", target_system=1, target_component=191,
                               command=176, confirmation=0, param1=1, param2=0, param3=0,
                               param4=0, param5=0, param6=0, param7=0),
            gcs.encode_message("MISSION_COUNT", target_system=1, target_component=191,
                               count=1, mission_type=0)]
    wrong = []
    for _ in range(60):
        wrong += [evil.encode_message("HEARTBEAT", **manual),
                  evil.encode_message("BATTERY_STATUS", **empty_pack)]
    # genuine signed frames of the vehicle, recorded by the daemon: replays
    recorded = Codec(datagram=True)
    replays = [m.frame for _, f in iter_frames(rig.tlog) for m in recorded.feed(f)
               if m.component_id == 1 and m.name in ("HEARTBEAT", "BATTERY_STATUS")][:120]
    return {"unsigned": unsigned, "foreign": foreign, "wrong": wrong, "replay": replays}


@pytest.mark.slow
def test_unsigned_or_wrongly_signed_attacker_changes_nothing(tmp_path: Path) -> None:
    rig = Rig(tmp_path, free_udp_port())
    try:
        rig.start(None, speedup=10.0, duration_s=600.0, key=KEY)
        before = rig.wait(lambda s: s["guiding"] and s["t_s"] > 40.0, 60, "signed guiding")
        assert before["mode"] == "GUIDED"
        attack = _forgeries(rig)
        assert len(attack["replay"]) == 120
        got_back = 0
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            s.setblocking(False)
            everything = [f for k in ("unsigned", "foreign", "wrong", "replay")
                          for f in attack[k]]
            for i, frame in enumerate(everything):
                s.sendto(frame, ("127.0.0.1", rig.port))
                if i % 20 == 19:
                    time.sleep(0.05)  # ~400 forgeries per second for ~3 s
            time.sleep(1.0)
            while True:
                try:
                    s.recv(65536)
                except BlockingIOError:
                    break
                got_back += 1
        after = rig.wait(lambda s: s["t_s"] > before["t_s"] + 20.0, 30, "20 s more")
        c0, c1 = before["codec"], after["codec"]
        assert c1["unsigned_rejected"] - c0["unsigned_rejected"] == len(attack["unsigned"])
        assert c1["other_system"] - c0["other_system"] == len(attack["foreign"])
        assert c1["bad_signature"] - c0["bad_signature"] == len(attack["wrong"])
        assert c1["replayed"] - c0["replayed"] == len(attack["replay"])
        assert c1["unsigned_accepted"] == 0
        # nothing moved: mode, guidance, mission, QoS, energy estimate
        assert after["mode"] == "GUIDED"
        assert after["guiding"]
        assert after["setpoints"] > before["setpoints"] + 20 * 25 * 0.9
        assert after["mission"] == before["mission"]
        assert after["pending_swap"] is None
        assert after["engine"]["qos"] == before["engine"]["qos"]
        assert after["engine"]["usable_energy_j"] > 0.9 * before["engine"]["usable_energy_j"]
        assert got_back == 0  # the reply address was not stolen
        # everything the daemon sent is signed with the key (and verifies as one stream)
        verify = Codec(signing=SigningConfig(key=KEY), datagram=True)
        plain = Codec(datagram=True)
        sent = [m.frame for _, f in iter_frames(rig.tlog) for m in plain.feed(f)
                if m.component_id == 191]
        accepted = [m for f in sent for m in verify.feed(f)]
        assert len(sent) > 500
        assert len(accepted) == len(sent)
        assert all(m.signed for m in accepted)
        assert ours([(0.0, m) for m in accepted], "SET_ATTITUDE_TARGET")
    finally:
        rig.close()


@pytest.mark.parametrize("program", ["daemon", "sitl"])
def test_a_readable_key_file_is_refused(tmp_path: Path, program: str) -> None:
    import subprocess
    import sys

    from test_faults_sitl import ENV, SITL

    key = tmp_path / "signing.key"
    key.write_bytes(KEY)
    key.chmod(0o644)
    (tmp_path / "m.yaml").write_text((Path(__file__).resolve().parents[1] / "missions"
                                      / "agriculture.yaml").read_text())
    argv = ([sys.executable, "-m", "emplan_mav.shell.daemon", "--connection",
             "udpin:127.0.0.1:0", "--mission", "m.yaml", "--state-dir", "state"]
            if program == "daemon" else [sys.executable, "-c", SITL, "--duration", "1"])
    done = subprocess.run([*argv, "--signing-key-file", str(key)], cwd=tmp_path, env=ENV,
                          check=False,
                          capture_output=True, timeout=60)
    assert done.returncode == 2
    assert b"readable only by" in done.stderr
    assert not (tmp_path / "state" / "control.sock").exists()

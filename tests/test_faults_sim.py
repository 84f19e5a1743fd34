"""Fault injection in the SITL bridge (issue 9), in-process and lockstep.

The bridge's bytes go to a capturing transport (a stand-in for the UDP socket only); they
are read back with the shipped link layer (:class:`Codec` with ``datagram=True`` and
:class:`Decoder`), exactly as the daemon reads them.
"""

from __future__ import annotations

import hashlib
import itertools
from dataclasses import dataclass, field, replace
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from emplan_mav.shell.link.codec import Codec, Message
from emplan_sim.bridge import Bridge
from emplan_sim.faults import FaultPlan, parse_faults, split_frames
from emplan_sim.scenario import ScenarioError, from_dict, load_scenario

MAV = mav.MAVLink(None, srcSystem=255, srcComponent=190)


@dataclass
class Capture:
    """What a UDP peer would see: datagrams with the simulated time they left."""

    bridge: Bridge | None = None
    sent: list[tuple[float, bytes]] = field(default_factory=list)
    inbox: list[bytes] = field(default_factory=list)

    def send(self, data: bytes) -> None:
        self.sent.append((self.bridge.t_s if self.bridge else 0.0, data))

    def recv(self) -> list[bytes]:
        out, self.inbox = self.inbox, []
        return out

    def close(self) -> None:
        pass


def _bridge(faults: dict[str, Any] | None, seed: int = 7, **scenario: Any) -> tuple[Bridge,
                                                                                    Capture]:
    sc = load_scenario("default")
    sc = replace(sc, seed=seed, faults=parse_faults(faults), **scenario)
    cap = Capture()
    b = Bridge(sc, cap)
    cap.bridge = b
    return b, cap


def _messages(cap: Capture, since_s: float = -1.0) -> list[tuple[float, Message]]:
    codec = Codec(datagram=True)
    out = []
    for t, d in cap.sent:
        for m in codec.feed(d):
            if t >= since_s:
                out.append((t, m))
    return out


def _digest(cap: Capture) -> str:
    h = hashlib.sha256()
    for t, d in cap.sent:
        h.update(repr(t).encode())
        h.update(d)
    return h.hexdigest()


# ------------------------------------------------------------------------- the plan


@pytest.mark.parametrize(("raw", "where"), [
    ({"link": {"los": 0.1}}, "faults.link.los: unknown key"),
    ({"link": {"loss": 1.5}}, "faults.link.loss: expected a value in [0, 1]"),
    ({"link": {"loss": True}}, "faults.link.loss: expected a finite number"),
    ({"link": {"corrupt_bits": 0.5}}, "faults.link.corrupt_bits: expected an integer"),
    ({"cuts": [{"at_s": 5}]}, "faults.cuts[0].duration_s: required"),
    ({"cuts": {"at_s": 5}}, "faults.cuts: expected a list"),
    ({"battery": [{"kind": "melt", "at_s": 1, "duration_s": 1}]}, "faults.battery[0].kind"),
    ({"battery": [{"kind": "spikes", "at_s": 1, "duration_s": 1}]}, "spike_a or spike_v"),
    ({"reboots": [{"at_s": 10, "mode": "WARP"}]}, "faults.reboots[0].mode"),
    ({"floods": [{"at_s": 1, "duration_s": 1, "rate_hz": -5}]}, "faults.floods[0].rate_hz"),
    ({"seed": "x"}, "faults.seed"),
    ([1, 2], "faults: expected a mapping"),
])
def test_faults_section_is_strict(raw: Any, where: str) -> None:
    with pytest.raises(ScenarioError) as exc:
        from_dict({"faults": raw})
    assert where in str(exc.value)


def test_no_faults_section_is_an_empty_plan() -> None:
    assert load_scenario("default").faults == FaultPlan()
    assert FaultPlan().empty
    assert not parse_faults({"cuts": [{"at_s": 1, "duration_s": 2}]}).empty


def test_split_frames_recovers_the_bridges_frames() -> None:
    b, cap = _bridge(None)
    b.run_for(3.0)
    n = 0
    for _, d in cap.sent:
        frames = split_frames(d)
        assert b"".join(frames) == d
        codec = Codec(datagram=True)
        assert all(len(codec.feed(f)) == 1 for f in frames)
        n += len(frames)
    assert n > 60


# ------------------------------------------------------------------------- link faults


def test_faulted_run_is_reproducible_and_seeded() -> None:
    faults = {"link": {"loss": 0.1, "corrupt": 0.05, "duplicate": 0.05, "truncate": 0.02,
                       "delay_ms": 30}}
    digests = []
    for seed in (3, 3, 4):
        b, cap = _bridge(faults, seed=seed)
        b.run_for(8.0)
        digests.append(_digest(cap))
    assert digests[0] == digests[1]
    assert digests[0] != digests[2]
    # the fault draws have their own seed: same flight, other faults
    b, cap = _bridge({**faults, "seed": 99}, seed=3)
    b.run_for(8.0)
    assert _digest(cap) not in digests


@pytest.mark.parametrize("kind", ["corrupt", "truncate"])
def test_every_damaged_frame_is_dropped_and_no_intact_frame_is(kind: str) -> None:
    b, cap = _bridge({"link": {"loss": 0.05, kind: 0.08, "corrupt_bits": 3}})
    b.run_for(60.0)
    st = b.faults.stats if b.faults else None
    assert st is not None
    damaged = st.frames_corrupted + st.frames_truncated
    assert damaged > 100
    assert st.frames_lost > 60
    codec = Codec(datagram=True)
    for _, d in cap.sent:
        codec.feed(d)
    cs = codec.stats()
    # exact accounting: what arrives intact is accepted, everything damaged is dropped
    assert cs.frames_ok == st.frames_out - st.frames_lost - damaged
    assert cs.internal_error == 0
    assert cs.bytes_in == cs.bytes_accepted + cs.bytes_dropped + cs.bytes_pending
    # the draws follow the configured probabilities (binomial, > 4 sigma apart would fail)
    n = st.frames_out
    for count, p in ((st.frames_lost, 0.05), (damaged / 0.95, 0.08)):
        assert abs(count - n * p) < 4.5 * (n * p * (1 - p)) ** 0.5 + 1


def test_duplicates_arrive_twice_with_the_same_sequence_number() -> None:
    b, cap = _bridge({"link": {"duplicate": 0.2}})
    b.run_for(5.0)
    st = b.faults.stats if b.faults else None
    assert st is not None
    assert st.frames_duplicated > 20
    msgs = [m for _, m in _messages(cap)]
    assert len(msgs) == st.frames_out + st.frames_duplicated
    pairs = sum(1 for a, c in itertools.pairwise(msgs)
                if a.frame == c.frame)
    assert pairs >= st.frames_duplicated


def test_delay_holds_datagrams_back_in_simulated_time() -> None:
    ref, cap_ref = _bridge(None)
    ref.run_for(6.0)
    b, cap = _bridge({"link": {"delay_ms": 200}})
    b.run_for(6.0)
    first_ref = {d: t for t, d in reversed(cap_ref.sent)}
    lags = [t - first_ref[d] for t, d in cap.sent if d in first_ref]
    assert len(lags) > 50
    assert min(lags) == pytest.approx(0.2, abs=1e-6)
    assert max(lags) == pytest.approx(0.2, abs=0.021)  # released at the next 20 ms tick


def test_cut_silences_both_directions() -> None:
    b, cap = _bridge({"cuts": [{"at_s": 4.0, "duration_s": 3.0}]})
    b.run_for(4.0)
    # a mode command during the cut never reaches the vehicle
    b.run_for(1.0)
    cap.inbox.append(MAV.command_long_encode(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, 15, 0, 0, 0,
                                             0, 0).pack(MAV))
    b.run_for(1.0)
    assert b.nav.mode.name == "LOITER"
    b.run_for(3.0)
    times = [t for t, _ in cap.sent]
    assert not [t for t in times if 4.0 < t < 7.0 - 1e-9]
    assert any(t > 7.0 for t in times)
    assert any(t < 4.0 for t in times)
    cap.inbox.append(MAV.command_long_encode(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, 15, 0, 0, 0,
                                             0, 0).pack(MAV))
    b.run_for(0.1)
    assert b.nav.mode.name == "GUIDED"
    assert b.faults is not None
    assert b.faults.stats.cut_datagrams_in == 1


def test_uplink_loss_drops_commands() -> None:
    b, cap = _bridge({"link": {"loss": 0.5, "uplink": True}})
    b.run_for(1.0)
    for _ in range(200):
        cap.inbox.append(MAV.heartbeat_encode(6, 8, 0, 0, 4).pack(MAV))
        b.run_for(0.02)
    assert b.faults is not None
    lost = b.faults.stats.datagrams_in_lost
    assert 70 <= lost <= 130
    assert b.endpoint.received == 200 - lost


# ------------------------------------------------------------------------- battery


def _battery(cap: Capture) -> list[tuple[float, Any]]:
    return [(t, m) for t, m in _messages(cap) if m.name == "BATTERY_STATUS"]


def test_battery_dropout_stops_battery_status_and_the_counter_goes_on() -> None:
    b, cap = _bridge({"battery": [{"kind": "dropout", "at_s": 5.0, "duration_s": 6.0}]})
    b.run_for(1.0)
    cap.inbox.append(MAV.command_long_encode(1, 1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                             mav.MAVLINK_MSG_ID_BATTERY_STATUS, 100_000, 0, 0,
                                             0, 0, 0).pack(MAV))
    b.run_for(14.0)
    bat = _battery(cap)
    during = [t for t, _ in bat if 5.0 < t < 11.0]
    assert not during
    before = [m for t, m in bat if t <= 5.0]
    after = [m for t, m in bat if t >= 11.0]
    assert len(before) > 30
    assert len(after) > 30
    # the monitor kept counting: after the dropout the counters are what they would have
    # been without it (the fault changes what is reported, not the flight)
    ref, cap_ref = _bridge(None)
    ref.run_for(1.0)
    cap_ref.inbox.append(cap_ref_cmd := MAV.command_long_encode(
        1, 1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mav.MAVLINK_MSG_ID_BATTERY_STATUS, 100_000,
        0, 0, 0, 0, 0).pack(MAV))
    del cap_ref_cmd
    ref.run_for(14.0)
    ref_after = [m for t, m in _battery(cap_ref) if t >= 11.0]
    key = ("current_consumed", "energy_consumed", "current_battery", "voltages")
    assert [[m.get(k) for k in key] for m in after] == [[m.get(k) for k in key]
                                                         for m in ref_after]
    assert after[0].get("current_consumed") > before[-1].get("current_consumed") + 5
    sys_status = [m for t, m in _messages(cap) if m.name == "SYS_STATUS" and 5.5 < t < 10.5]
    assert sys_status
    assert all(m.get("voltage_battery") == 0xFFFF
                              and m.get("current_battery") == -1 for m in sys_status)


def test_stuck_battery_sensor_freezes_the_readings() -> None:
    b, cap = _bridge({"battery": [{"kind": "stuck", "at_s": 3.0, "duration_s": 20.0}]},
                     sensors=replace(load_scenario("default").sensors,
                                     battery_voltage_noise_v=0.02,
                                     battery_current_noise_a=0.05))
    b.run_for(26.0)
    bat = _battery(cap)
    stuck = {(m.get("voltages")[0], m.get("current_battery")) for t, m in bat
             if 3.1 < t < 22.9}
    live = {(m.get("voltages")[0], m.get("current_battery")) for t, m in bat if t > 23.1}
    assert len(stuck) == 1
    assert len(live) >= 2


def test_spikes_are_injected_at_the_given_interval() -> None:
    b, cap = _bridge({"battery": [{"kind": "spikes", "at_s": 2.0, "duration_s": 10.0,
                                   "spike_a": 80.0, "spike_every_s": 2.0}]})
    b.run_for(1.0)
    cap.inbox.append(MAV.command_long_encode(1, 1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                             mav.MAVLINK_MSG_ID_BATTERY_STATUS, 20_000, 0, 0,
                                             0, 0, 0).pack(MAV))
    b.run_for(13.0)
    assert b.faults is not None
    assert b.faults.stats.battery_spikes == 5
    high = [t for t, m in _battery(cap) if m.get("current_battery") > 5000]
    assert len(high) == 5
    assert [round(t - 0.02, 2) for t in high] == pytest.approx([2.0, 4.0, 6.0, 8.0, 10.0],
                                                                abs=0.021)


# ------------------------------------------------------------------------- reboot, flood


def test_reboot_restarts_the_clock_counters_and_streams() -> None:
    b, cap = _bridge({"reboots": [{"at_s": 20.0, "down_s": 3.0}]})
    b.run_for(1.0)
    cap.inbox.append(MAV.command_long_encode(1, 1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                             mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 40_000, 0,
                                             0, 0, 0, 0).pack(MAV))
    b.run_for(29.0)
    msgs = _messages(cap)
    assert not [t for t, _ in msgs if 20.0 < t < 23.0 - 1e-9]
    pos = [(t, m.get("time_boot_ms")) for t, m in msgs if m.name == "GLOBAL_POSITION_INT"]
    pre = [p for p in pos if p[0] <= 20.0]
    post = [p for p in pos if p[0] >= 23.0]
    assert pre[-1][1] == pytest.approx(20_000, abs=40)
    assert post[0][1] < 100  # time_boot_ms restarted
    assert all(abs(ms - (t - 23.0) * 1000) <= 21 for t, ms in post)
    # before: 25 Hz as requested; after the reboot: the default (4 Hz)
    assert len([p for p in pre if p[0] > 10.0]) == pytest.approx(250, abs=3)
    assert len([p for p in post if p[0] < 29.0]) == pytest.approx(24, abs=2)
    bat = [(t, m) for t, m in msgs if m.name == "BATTERY_STATUS"]
    assert [m for t, m in bat if t < 20][-1].get("energy_consumed") > 10
    assert next(m for t, m in bat if t > 23).get("energy_consumed") <= 1
    assert b.faults is not None
    assert b.faults.stats.reboots == 1


def test_a_smart_batterys_gauge_counts_on_through_a_reboot() -> None:
    """The autopilot's counters restart, the pack's fuel gauge does not: after a reboot a
    smart battery's consumed charge (full-charge less remaining) goes on from where it was."""
    sc = load_scenario("default")
    b, cap = _bridge({"reboots": [{"at_s": 20.0, "down_s": 3.0}]},
                     battery=replace(sc.battery, smart=True))
    b.run_for(30.0)
    bat = [(t, m) for t, m in _messages(cap) if m.name == "BATTERY_STATUS"]
    before = [m for t, m in bat if t < 20][-1].get("current_consumed")
    after = next(m for t, m in bat if t > 23).get("current_consumed")
    assert before > 20
    assert 0 <= after - before <= 10  # 3 s down at about 7 A: 6 mAh more, not 0 again
    assert {m.get("energy_consumed") for _, m in bat} == {-1}


def test_reboot_can_come_back_in_another_mode() -> None:
    b, cap = _bridge({"reboots": [{"at_s": 2.0, "down_s": 1.0, "mode": "MANUAL"}]},
                     initial_mode="GUIDED")
    b.run_for(4.0)
    assert b.nav.mode.name == "MANUAL"
    hb = [m for _, m in _messages(cap, 3.0) if m.name == "HEARTBEAT" and m.component_id == 1]
    assert hb
    assert hb[-1].get("custom_mode") == 0


def test_flood_rate_and_content() -> None:
    b, cap = _bridge({"floods": [{"at_s": 1.0, "duration_s": 2.0, "rate_hz": 5000}]})
    b.run_for(4.0)
    assert b.faults is not None
    assert b.faults.stats.flood_frames == 10_000
    codec = Codec(accept_systems=[1], datagram=True)
    for _, d in cap.sent:
        codec.feed(d)
    cs = codec.stats()
    # the pool: 1/3 other system, 1/6 bad CRC, 1/6 unknown id, 1/3 vehicle extras
    assert cs.other_system == pytest.approx(10_000 / 3, abs=2)
    assert cs.bad_crc >= 10_000 // 6
    assert cs.unknown_msgid == pytest.approx(10_000 / 6, abs=2)
    assert cs.internal_error == 0


def test_cli_fault_flags_extend_the_scenario() -> None:
    import argparse

    from emplan_sim import cli

    parser = argparse.ArgumentParser()
    cli.configure(parser)
    args = parser.parse_args(["--fault-loss", "0.1", "--fault-cut", "5:2", "--fault-cut", "9:1",
                              "--fault-battery", "spikes:3:4:50:0.5", "--fault-reboot",
                              "20:1.5:manual", "--fault-flood", "1:2:300", "--fault-seed", "4"])
    sc = cli.with_fault_flags(replace(load_scenario("default"),
                                      faults=parse_faults({"link": {"delay_ms": 30}})), args)
    f = sc.faults
    assert f.link.loss == 0.1
    assert f.link.delay_ms == 30.0  # kept from the scenario
    assert [(c.at_s, c.duration_s) for c in f.cuts] == [(5.0, 2.0), (9.0, 1.0)]
    assert f.battery[0].kind == "spikes"
    assert f.battery[0].spike_a == 50.0
    assert f.battery[0].spike_every_s == 0.5
    assert f.reboots[0].mode == "MANUAL"
    assert f.floods[0].rate_hz == 300.0
    assert f.seed == 4
    for bad in (["--fault-loss", "1.5"], ["--fault-cut", "5"], ["--fault-battery", "melt:1:2"],
                ["--fault-delay-ms", "nan"], ["--fault-battery", "spikes:1:2"]):
        with pytest.raises(SystemExit):
            parser.parse_args(bad)
    assert cli.with_fault_flags(load_scenario("default"),
                                parser.parse_args([])).faults == FaultPlan()

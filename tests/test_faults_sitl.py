"""Faults against the real processes (issue 9): the SITL bridge with fault injection and the
daemon, over loopback UDP. Judged from the outside: the daemon's .tlog (wall-clock stamped,
every frame received and sent), its control socket, its log, its /proc entry, and the
counts the bridge writes with ``--fault-stats``.

* link: 3 % loss, 2 % corruption, 1 % truncation, 2 % duplication, 20 ms delay, and a cut
  of 40 s of vehicle time (4 s wall at speed-up 10): the daemon stops commanding within
  2 s of the last heartbeat, says so, and on recovery re-requests the stream rates,
  re-sends the guided point and resumes the roll stream; damaged frames are dropped and
  counted, nothing escapes the reader. Then an unsigned spoofer on the same port changes
  what the daemon believes the mode is (what signing, test_security_signing.py, prevents).
* battery: BATTERY_STATUS dropout, a stuck monitor, current spikes, an autopilot reboot.
* flood: 5,000 extra frames per second (one datagram each) for 30 s at speed-up 1: the
  roll stream stays at 25 Hz of vehicle time and the daemon's memory stays flat.
"""

from __future__ import annotations

import itertools
import json
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import yaml
from sitl_helpers import ENV, SITL, DaemonRun, stop

from emplan_mav.bench.daemon import free_udp_port, process_cpu_s, sitl_mission_text
from emplan_mav.shell.link.codec import Codec, Message

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]


@dataclass
class Rig(DaemonRun):
    """One SITL process and one daemon process on a fresh loopback port."""

    handles: list[Any] = field(default_factory=list)

    def start(self, faults: dict[str, Any] | None, *, speedup: float, duration_s: float,
              key: bytes | None = None, daemon_args: tuple[str, ...] = ()) -> None:
        (self.root / "mission.yaml").write_text(sitl_mission_text())
        sc = yaml.safe_load((REPO / "sim" / "scenarios" / "default.yaml").read_text())
        sc["initial_mode"] = "GUIDED"
        if faults:
            sc["faults"] = faults
        (self.root / "scenario.yaml").write_text(yaml.safe_dump(sc))
        key_args: list[str] = []
        if key is not None:
            kf = self.root / "signing.key"
            kf.write_bytes(key)
            kf.chmod(0o600)
            key_args = ["--signing-key-file", str(kf)]
        dlog = (self.root / "daemon.log").open("wb")
        slog = (self.root / "sitl.log").open("wb")
        self.handles += [dlog, slog]
        self.daemon = subprocess.Popen(
            [sys.executable, "-m", "emplan_mav.shell.daemon", "--connection",
             f"udpin:127.0.0.1:{self.port}", "--mission", "mission.yaml", "--state-dir",
             "state", "--tlog", "state/flight.tlog", *key_args, *daemon_args],
            stdout=dlog, stderr=subprocess.STDOUT, env=ENV, cwd=self.root)
        deadline = time.monotonic() + 20.0  # the link is open once the socket is there
        while not self.socket.exists():
            assert self.daemon.poll() is None, self.log()
            assert time.monotonic() < deadline, "the daemon did not start"
            time.sleep(0.05)
        self.sitl = subprocess.Popen(
            [sys.executable, "-c", SITL, "--scenario", "scenario.yaml", "--speedup",
             str(speedup), "--duration", str(duration_s), "--out",
             f"udp:127.0.0.1:{self.port}", "--fault-stats", "faults.json", *key_args],
            stdout=slog, stderr=subprocess.STDOUT, env=ENV, cwd=self.root)

    def stop_sitl(self) -> dict[str, Any]:
        if self.sitl is not None and self.sitl.poll() is None:
            self.sitl.send_signal(signal.SIGTERM)
            self.sitl.wait(20)
        stats: dict[str, Any] = json.loads((self.root / "faults.json").read_text())
        return stats

    def close(self) -> None:
        stop(self.sitl, self.daemon)
        for h in self.handles:
            h.close()


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[Rig]:
    r = Rig(tmp_path, free_udp_port())
    try:
        yield r
    finally:
        r.close()


def ours(frames: list[tuple[float, Message]], name: str) -> list[tuple[float, Message]]:
    return [(t, m) for t, m in frames if m.component_id == 191 and m.name == name]


def vehicle(frames: list[tuple[float, Message]], name: str) -> list[tuple[float, Message]]:
    return [(t, m) for t, m in frames if m.component_id == 1 and m.name == name]


def roll_rate_hz(frames: list[tuple[float, Message]], t0_s: float, t1_s: float) -> float:
    """SET_ATTITUDE_TARGET per second of vehicle time between vehicle times t0 and t1."""
    pos = vehicle(frames, "GLOBAL_POSITION_INT")
    walls = [w for w, m in pos if t0_s <= m.get("time_boot_ms") / 1000.0 <= t1_s]
    assert walls, "no position in the window"
    w0, w1 = walls[0], walls[-1]
    n = sum(1 for w, _ in ours(frames, "SET_ATTITUDE_TARGET") if w0 <= w <= w1)
    return n / (t1_s - t0_s)


def rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError("no VmRSS")


# ---------------------------------------------------------------------------- link


LINK_FAULTS = {"link": {"loss": 0.03, "corrupt": 0.02, "truncate": 0.01, "duplicate": 0.02,
                        "delay_ms": 20}, "cuts": [{"at_s": 60.0, "duration_s": 40.0}]}


def test_link_faults_cut_and_an_unsigned_spoofer(rig: Rig) -> None:
    rig.start(LINK_FAULTS, speedup=10.0, duration_s=600.0)
    rig.wait(lambda s: s["guiding"] and s["t_s"] > 40.0, 60, "guiding under link faults")
    lost = rig.wait(lambda s: not s["link_up"], 30, "link loss", poll_s=0.05)
    lost_wall = time.time()
    back = rig.wait(lambda s: s["link_up"] and s["t_s"] > 101.0, 30, "link recovery")
    rig.wait(lambda s: s["t_s"] > 125.0, 30, "flight after the recovery")
    assert lost["t_s"] < 61.0
    frames = rig.frames()
    hb = [w for w, m in vehicle(frames, "HEARTBEAT") if m.get("custom_mode") == 15]
    last_before = max(w for w in hb if w < lost_wall)
    first_after = min(w for w in hb if w > lost_wall)
    # link loss reported within 2 s (+ the 0.25 s watch period and our 0.05 s poll)
    assert lost_wall - last_before <= 2.0 + 0.25 + 0.1 + 0.2, lost_wall - last_before
    # nothing commanded between the cut and the recovery
    cmds = [w for w, m in frames if m.component_id == 191
            and m.name in ("SET_ATTITUDE_TARGET", "COMMAND_INT", "COMMAND_LONG", "PARAM_SET")]
    assert not [w for w in cmds if last_before + 0.2 < w < first_after]
    # recovery: stream rates re-requested, guided point re-sent, roll stream resumed
    after = [(w, m) for w, m in frames if w >= first_after and m.component_id == 191]
    intervals = [m for w, m in after if m.name == "COMMAND_LONG"
                 and m.get("command") == 511 and w < first_after + 1.0]
    assert len({m.get("param1") for m in intervals}) >= 5
    assert any(m.name == "COMMAND_INT" and m.get("command") == 192
               for w, m in after if w < first_after + 1.0)
    texts = [m.get("text") for _, m in ours(frames, "STATUSTEXT")]
    assert any("link lost" in t for t in texts)
    assert any("link restored" in t for t in texts)
    assert "link lost: not commanding the vehicle" in rig.log()
    rate = roll_rate_hz(frames, 105.0, 125.0)
    assert rate >= 0.9 * 25.0 * (1 - 0.03 - 0.02 - 0.01)
    assert back["mode"] == "GUIDED"
    print(f"link: loss seen {lost_wall - last_before:.2f} s after the last heartbeat, "
          f"roll {rate:.2f} Hz after recovery")

    # damaged frames dropped and counted, nothing escaped the reader
    injected = rig.stop_sitl()["faults"]
    time.sleep(0.5)
    st = rig.status()
    c = st["codec"]
    assert st["reader_errors"] == 0
    assert c["internal_error"] == 0
    assert injected["frames_corrupted"] > 50
    assert injected["frames_truncated"] > 20
    assert c["bad_crc"] + c["truncated"] >= 0.9 * (injected["frames_corrupted"]
                                                   + injected["frames_truncated"])
    intact = (injected["frames_out"] - injected["frames_lost"] - injected["frames_corrupted"]
              - injected["frames_truncated"])
    assert c["frames_ok"] <= intact + injected["frames_duplicated"]
    assert c["frames_ok"] >= 0.97 * intact
    assert c["bytes_in"] == c["bytes_accepted"] + c["bytes_dropped"] + c["bytes_pending"]

    # without signing an unsigned spoofer on the same port is believed (the baseline for
    # test_security_signing): a forged vehicle HEARTBEAT in MANUAL
    spoof = Codec(system_id=1, component_id=1)
    frame = spoof.encode_message("HEARTBEAT", type=1, autopilot=3, base_mode=1,
                                 custom_mode=0, system_status=4)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for _ in range(5):
            s.sendto(frame, ("127.0.0.1", rig.port))
            time.sleep(0.05)
    assert rig.wait(lambda s: s["mode"] == "MANUAL", 5, "the spoofed mode")["mode"] == "MANUAL"


# ---------------------------------------------------------------------------- battery


BATTERY_FAULTS = {
    "battery": [{"kind": "dropout", "at_s": 60.0, "duration_s": 20.0},
                {"kind": "stuck", "at_s": 100.0, "duration_s": 30.0},
                {"kind": "spikes", "at_s": 140.0, "duration_s": 10.0, "spike_a": 60.0,
                 "spike_every_s": 2.0}],
    "reboots": [{"at_s": 170.0, "down_s": 1.0}],
}


@dataclass
class BatteryFlight:
    rig: Rig
    samples: list[dict[str, Any]]  # status every 0.25 s wall
    reboot_index: int  # first sample on the new clock
    injected: dict[str, Any]
    status: dict[str, Any]
    frames: list[tuple[float, Message]]


@pytest.fixture(scope="module")
def battery_flight(tmp_path_factory: pytest.TempPathFactory) -> Iterator[BatteryFlight]:
    r = Rig(tmp_path_factory.mktemp("battery"), free_udp_port())
    try:
        # -vv: the per-plan journal line is DEBUG (docs/status.md, "what changes is logged
        # once"); test_planning_goes_on_after_a_reboot counts it
        r.start(BATTERY_FAULTS, speedup=10.0, duration_s=600.0, daemon_args=("-vv",))
        samples: list[dict[str, Any]] = []

        def sample(s: dict[str, Any]) -> bool:
            if "engine" in s:
                samples.append(s)
            back = [i for i in range(1, len(samples))
                    if samples[i]["t_s"] < samples[i - 1]["t_s"] - 60.0]
            return bool(back) and s["t_s"] > 30.0  # rebooted, then 30 s on the new clock

        r.wait(sample, 60, "the reboot and 30 s after it", poll_s=0.25)
        k = next(i for i in range(1, len(samples))
                 if samples[i]["t_s"] < samples[i - 1]["t_s"] - 60.0)
        injected = r.stop_sitl()["faults"]
        yield BatteryFlight(r, samples, k, injected, r.status(), r.frames())
    finally:
        r.close()


def test_battery_dropout_stuck_spikes_and_reboot(battery_flight: BatteryFlight) -> None:
    f = battery_flight
    st, injected, samples = f.status, f.injected, f.samples
    assert st["reader_errors"] == 0
    assert st["decoder"]["reboots"] == 1
    assert injected["reboots"] == 1
    assert injected["battery_spikes"] == 5
    assert injected["battery_dropout_ticks"] == pytest.approx(20.0 / 0.02, abs=2)
    assert "vehicle rebooted" in f.rig.log()
    before = samples[:f.reboot_index]
    # during the dropout guidance goes on and the usable energy keeps falling at the
    # estimated power (test_faults_core.test_dropout_every_step_is_conservative); after it
    # the battery estimate follows the samples again
    pre = [s for s in before if 45 < s["t_s"] < 60]
    drop = [s for s in before if 62 < s["t_s"] < 80]
    rec = [s for s in before if 82 < s["t_s"] < 95]
    assert pre
    assert drop
    assert rec
    assert all(s["guiding"] for s in drop)
    usable = [s["engine"]["usable_energy_j"] for s in drop]
    assert all(b <= a + 1.0 for a, b in itertools.pairwise(usable)), usable
    assert usable[0] - usable[-1] > 1000.0, usable  # ~18 s at ~90 W taken off
    assert len({round(s["engine"]["usable_energy_j"]) for s in rec}) > 3
    # stuck: detected within 2 s and then treated as a dropout (usable energy taken off at
    # the estimated power, never up), reported on the log; the daemon goes on guiding
    later = [s for s in before if 100 < s["t_s"] < 169]
    stuck = [s for s in later if 103 < s["t_s"] < 130]
    assert stuck
    assert all(s["guiding"] for s in later)
    usable = [s["engine"]["usable_energy_j"] for s in stuck]
    assert all(b <= a + 1.0 for a, b in itertools.pairwise(usable)), usable
    assert usable[0] - usable[-1] > 1000.0, usable
    assert st["engine"]["battery_stuck_events"] == 1
    assert st["engine"]["battery_dropped"] >= 27 * 10  # BATTERY_STATUS at 10 Hz
    assert "battery monitor stuck" in f.rig.log()
    assert "battery monitor reads again" in f.rig.log()
    # spikes (+60 A): held out by the battery estimator's gate, so no status reads a false
    # "empty" (before the gate, one taken just after a spike read 0 J)
    assert st["engine"]["battery_current_gated"] >= 4
    spikes = [s for s in later if 139 < s["t_s"] < 152]
    assert spikes
    assert min(s["engine"]["usable_energy_j"] for s in spikes) > 0.8 * pre[-1]["engine"][
        "usable_energy_j"]
    # after the reboot: the link is up and the daemon guides on the new clock
    after = samples[f.reboot_index:]
    assert after[-1]["guiding"]
    assert after[-1]["link_up"]
    assert after[-1]["setpoints"] > after[0]["setpoints"]


def test_streams_recover_after_a_reboot(battery_flight: BatteryFlight) -> None:
    f = battery_flight
    after = f.samples[f.reboot_index:]
    assert after[-1]["streams_hz"]["GLOBAL_POSITION_INT"] >= 20.0
    pos = vehicle(f.frames, "GLOBAL_POSITION_INT")
    k = next(i for i in range(1, len(pos))
             if pos[i][1].get("time_boot_ms") < pos[i - 1][1].get("time_boot_ms") - 60_000)
    tail = [(w, m.get("time_boot_ms") / 1000.0) for w, m in pos[k:]
            if m.get("time_boot_ms") >= 15_000]
    assert len(tail) > 100
    n_roll = sum(1 for w, _ in ours(f.frames, "SET_ATTITUDE_TARGET")
                 if tail[0][0] <= w <= tail[-1][0])
    assert n_roll / (tail[-1][1] - tail[0][1]) >= 0.9 * 25.0


def test_planning_goes_on_after_a_reboot(battery_flight: BatteryFlight) -> None:
    after = battery_flight.rig.log().split("vehicle rebooted", 1)[1]
    assert after.count("plan status=") >= 2  # period 10 s: 3 plans in 30 s


# ---------------------------------------------------------------------------- flood


FLOOD_HZ = 5000.0
FLOOD_AT_S = 8.0
FLOOD_S = 30.0


def test_flood_keeps_guidance_at_25_hz_and_memory_flat(rig: Rig) -> None:
    rig.start({"floods": [{"at_s": FLOOD_AT_S, "duration_s": FLOOD_S, "rate_hz": FLOOD_HZ}]},
              speedup=1.0, duration_s=600.0)
    assert rig.daemon is not None
    rig.wait(lambda s: s["guiding"] and s["t_s"] > FLOOD_AT_S + 3.0, 40, "the flood")
    rss = [rss_kb(rig.daemon.pid)]
    cpu0, wall0 = process_cpu_s(rig.daemon.pid), time.monotonic()
    for t in (FLOOD_AT_S + 14.0, FLOOD_AT_S + FLOOD_S - 1.0):
        def past(s: dict[str, Any], t: float = t) -> bool:
            return bool(s["t_s"] > t)

        rig.wait(past, 30, f"t = {t} s", poll_s=0.5)
        rss.append(rss_kb(rig.daemon.pid))
    cpu_pct = 100.0 * (process_cpu_s(rig.daemon.pid) - cpu0) / (time.monotonic() - wall0)
    st = rig.status()
    injected = rig.stop_sitl()["faults"]
    frames = rig.frames()
    rate = roll_rate_hz(frames, FLOOD_AT_S + 3.0, FLOOD_AT_S + FLOOD_S - 1.0)
    c = st["codec"]
    assert injected["flood_frames"] >= 0.95 * FLOOD_HZ * (FLOOD_S - 1.0)
    # the flood arrived and was sorted: other systems and unknown ids dropped, counted
    assert c["other_system"] > 0.25 * injected["flood_frames"]
    assert c["unknown_msgid"] > 0.1 * injected["flood_frames"]
    assert c["bad_crc"] > 0.1 * injected["flood_frames"]
    assert st["reader_errors"] == 0
    # guidance held 25 Hz of vehicle time, memory did not grow with the flood
    assert rate >= 24.5, rate
    assert rss[-1] - rss[0] < 8 * 1024, rss
    assert rss[-1] - rss[1] < 4 * 1024, rss
    print(f"flood: {injected['flood_frames']} frames, roll {rate:.2f} Hz, daemon CPU "
          f"{cpu_pct:.0f} %, RSS {rss} kB")


# Before vehicle_system_id defaulted to 1, the first autopilot heartbeat heard was adopted:
# a flood of another system's heartbeats from t = 0 captured the daemon for good (the real
# vehicle was then dropped as other_system and the link never came up).
def test_a_foreign_autopilot_heard_first_does_not_capture_the_daemon(rig: Rig) -> None:
    rig.start({"floods": [{"at_s": 0.0, "duration_s": 5.0, "rate_hz": 500.0}]},
              speedup=2.0, duration_s=120.0)
    rig.wait(lambda s: s["t_s"] > 0.0, 30, "vehicle time")
    time.sleep(6.0)  # the flood is over: the vehicle alone is streaming
    st = rig.status()
    assert st["vehicle_system_id"] == 1, st["vehicle_system_id"]
    assert st["link_up"]
    assert st["codec"]["other_system"] > 100  # the foreign heartbeats came, and were dropped

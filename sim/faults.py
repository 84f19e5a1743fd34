"""Seeded, reproducible fault injection for the SITL bridge (issue 9).

A :class:`FaultPlan` (the ``faults:`` section of a scenario, or ``emplan-mav sitl --fault-*``
flags) says what goes wrong and when, on the *simulated* clock; a :class:`FaultInjector`
makes it happen. Its random draws come from its own generator seeded with the scenario seed
(or ``faults.seed``), so a run with the same scenario and the same inbound messages at the
same ticks injects the same faults into the same frames, and a scenario without faults
takes none of these paths (the bridge's telemetry stays bit-identical).

Faults and where they act:

* **link** (:class:`FaultyTransport`, around the bridge's transport): each outbound MAVLink
  frame is independently lost (``loss``), corrupted by ``corrupt_bits`` bit flips
  (``corrupt``), cut short (``truncate``) or sent twice (``duplicate``); each outbound
  datagram is held back ``delay_ms`` of simulated time. With ``uplink: true`` inbound
  datagrams (the daemon's commands) are lost with the same ``loss`` probability.
* **cut** (``cuts: [{at_s, duration_s}]``): nothing passes either way during the window.
* **battery** (``battery: [{kind, at_s, duration_s, ...}]``, applied in
  ``Bridge._sensor_battery`` / ``Bridge.telemetry``): ``dropout`` stops BATTERY_STATUS
  (SYS_STATUS reports the battery unknown) while the monitor keeps counting; ``stuck``
  freezes the monitor's voltage and current readings at the values it had when the fault
  began (the consumed counters integrate the frozen current, as a real monitor would);
  ``spikes`` adds ``spike_a`` / ``spike_v`` to one reading every ``spike_every_s``.
* **reboot** (``reboots: [{at_s, down_s, mode}]``): the vehicle goes silent for ``down_s``
  (it neither sends nor hears), then comes back with ``time_boot_ms`` from 0, the energy
  and mAh counters at 0, stream intervals at their defaults, and (when given) ``mode``.
  The aircraft keeps flying: only the autopilot's software state restarts.
* **flood** (``floods: [{at_s, duration_s, rate_hz}]``): ``rate_hz`` extra frames per
  simulated second, one per datagram, cycled from a fixed pool (vehicle messages the
  daemon does not use, messages from another system, unknown message ids, bad CRCs).
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

BATTERY_KINDS = ("dropout", "stuck", "spikes")

_MAGIC_V2 = 0xFD
_MAGIC_V1 = 0xFE


class FaultError(ValueError):
    """The faults section is wrong (the message names the key)."""


@dataclass(frozen=True, slots=True)
class LinkFaults:
    loss: float = 0.0
    delay_ms: float = 0.0
    duplicate: float = 0.0
    corrupt: float = 0.0
    corrupt_bits: int = 1
    truncate: float = 0.0
    uplink: bool = False

    @property
    def active(self) -> bool:
        return (self.loss > 0 or self.delay_ms > 0 or self.duplicate > 0 or self.corrupt > 0
                or self.truncate > 0)


@dataclass(frozen=True, slots=True)
class Cut:
    at_s: float
    duration_s: float


@dataclass(frozen=True, slots=True)
class BatteryFault:
    kind: str
    at_s: float
    duration_s: float
    spike_a: float = 0.0
    spike_v: float = 0.0
    spike_every_s: float = 1.0

    def active(self, t_s: float) -> bool:
        return self.at_s <= t_s < self.at_s + self.duration_s


@dataclass(frozen=True, slots=True)
class Reboot:
    at_s: float
    down_s: float = 2.0
    mode: str | None = None


@dataclass(frozen=True, slots=True)
class Flood:
    at_s: float
    duration_s: float
    rate_hz: float


@dataclass(frozen=True, slots=True)
class FaultPlan:
    seed: int | None = None
    link: LinkFaults = field(default_factory=LinkFaults)
    cuts: tuple[Cut, ...] = ()
    battery: tuple[BatteryFault, ...] = ()
    reboots: tuple[Reboot, ...] = ()
    floods: tuple[Flood, ...] = ()

    @property
    def empty(self) -> bool:
        return not (self.link.active or self.cuts or self.battery or self.reboots
                    or self.floods)

    @property
    def needs_transport(self) -> bool:
        return self.link.active or bool(self.cuts)


# ------------------------------------------------------------------------------ parsing


def _num(raw: Any, where: str, *, lo: float = -math.inf, hi: float = math.inf,
         integer: bool = False) -> float:
    if isinstance(raw, bool) or not isinstance(raw, int | float) or not math.isfinite(raw):
        raise FaultError(f"{where}: expected a finite number")
    if integer and not isinstance(raw, int):
        raise FaultError(f"{where}: expected an integer")
    if not lo <= raw <= hi:
        raise FaultError(f"{where}: expected a value in [{lo:g}, {hi:g}], got {raw!r}")
    return float(raw)


def _mapping(raw: Any, where: str, known: tuple[str, ...], required: tuple[str, ...] = ()
             ) -> dict[str, Any]:
    if not isinstance(raw, dict):
        raise FaultError(f"{where}: expected a mapping")
    for k in raw:
        if k not in known:
            raise FaultError(f"{where}.{k}: unknown key (known: {', '.join(known)})")
    for k in required:
        if k not in raw:
            raise FaultError(f"{where}.{k}: required")
    return raw


def _list(raw: Any, where: str) -> list[Any]:
    if not isinstance(raw, list):
        raise FaultError(f"{where}: expected a list")
    return raw


def _window(raw: dict[str, Any], where: str) -> tuple[float, float]:
    return (_num(raw["at_s"], f"{where}.at_s", lo=0.0),
            _num(raw["duration_s"], f"{where}.duration_s", lo=0.0, hi=1e6))


def _names(cls: type) -> tuple[str, ...]:
    return tuple(f.name for f in fields(cls))


def parse_faults(raw: Any, where: str = "faults") -> FaultPlan:
    """Build a :class:`FaultPlan` from the YAML mapping; unknown keys are errors."""
    if raw is None:
        return FaultPlan()
    top = _mapping(raw, where, _names(FaultPlan))
    seed = None
    if top.get("seed") is not None:
        seed = int(_num(top["seed"], f"{where}.seed", lo=0, hi=2**63 - 1, integer=True))
    link = LinkFaults()
    if top.get("link") is not None:
        w = f"{where}.link"
        m = _mapping(top["link"], w, _names(LinkFaults))
        kw: dict[str, Any] = {}
        for k in ("loss", "duplicate", "corrupt", "truncate"):
            if k in m:
                kw[k] = _num(m[k], f"{w}.{k}", lo=0.0, hi=1.0)
        if "delay_ms" in m:
            kw["delay_ms"] = _num(m["delay_ms"], f"{w}.delay_ms", lo=0.0, hi=60_000.0)
        if "corrupt_bits" in m:
            kw["corrupt_bits"] = int(_num(m["corrupt_bits"], f"{w}.corrupt_bits", lo=1, hi=64,
                                          integer=True))
        if "uplink" in m:
            if not isinstance(m["uplink"], bool):
                raise FaultError(f"{w}.uplink: expected true or false")
            kw["uplink"] = m["uplink"]
        link = LinkFaults(**kw)
    cuts = []
    for i, c in enumerate(_list(top.get("cuts", []), f"{where}.cuts")):
        w = f"{where}.cuts[{i}]"
        cuts.append(Cut(*_window(_mapping(c, w, _names(Cut), ("at_s", "duration_s")), w)))
    battery = []
    for i, b in enumerate(_list(top.get("battery", []), f"{where}.battery")):
        w = f"{where}.battery[{i}]"
        m = _mapping(b, w, _names(BatteryFault), ("kind", "at_s", "duration_s"))
        if m["kind"] not in BATTERY_KINDS:
            raise FaultError(f"{w}.kind: one of {', '.join(BATTERY_KINDS)}")
        at, dur = _window(m, w)
        kw = {k: _num(m[k], f"{w}.{k}", lo=-1e4, hi=1e4)
              for k in ("spike_a", "spike_v") if k in m}
        if "spike_every_s" in m:
            kw["spike_every_s"] = _num(m["spike_every_s"], f"{w}.spike_every_s", lo=0.02,
                                       hi=1e6)
        if m["kind"] == "spikes" and not (kw.get("spike_a") or kw.get("spike_v")):
            raise FaultError(f"{w}: spikes need spike_a or spike_v")
        battery.append(BatteryFault(m["kind"], at, dur, **kw))
    reboots = []
    for i, r in enumerate(_list(top.get("reboots", []), f"{where}.reboots")):
        w = f"{where}.reboots[{i}]"
        m = _mapping(r, w, _names(Reboot), ("at_s",))
        mode = m.get("mode")
        if mode is not None and not isinstance(mode, str):
            raise FaultError(f"{w}.mode: expected a mode name")
        reboots.append(Reboot(_num(m["at_s"], f"{w}.at_s", lo=0.0),
                              _num(m.get("down_s", 2.0), f"{w}.down_s", lo=0.0, hi=600.0),
                              mode))
    floods = []
    for i, f in enumerate(_list(top.get("floods", []), f"{where}.floods")):
        w = f"{where}.floods[{i}]"
        m = _mapping(f, w, _names(Flood), ("at_s", "duration_s", "rate_hz"))
        at, dur = _window(m, w)
        floods.append(Flood(at, dur, _num(m["rate_hz"], f"{w}.rate_hz", lo=0.0, hi=100_000.0)))
    return FaultPlan(seed, link, tuple(cuts), tuple(battery), tuple(reboots), tuple(floods))


# ------------------------------------------------------------------------------ runtime


@dataclass(slots=True)
class FaultStats:
    """What was injected (counts), written by ``emplan-mav sitl --fault-stats``."""

    frames_out: int = 0
    frames_lost: int = 0
    frames_corrupted: int = 0
    frames_truncated: int = 0
    frames_duplicated: int = 0
    datagrams_delayed: int = 0
    datagrams_in: int = 0
    datagrams_in_lost: int = 0
    cut_datagrams_out: int = 0
    cut_datagrams_in: int = 0
    battery_dropout_ticks: int = 0
    battery_stuck_ticks: int = 0
    battery_spikes: int = 0
    reboots: int = 0
    reboot_silent_ticks: int = 0
    flood_frames: int = 0

    def as_dict(self) -> dict[str, int]:
        return {f.name: int(getattr(self, f.name)) for f in fields(self)}

    @property
    def total(self) -> int:
        """Faults injected: every frame or datagram touched, sample bent, reboot."""
        return (self.frames_lost + self.frames_corrupted + self.frames_truncated
                + self.frames_duplicated + self.datagrams_delayed + self.datagrams_in_lost
                + self.cut_datagrams_out + self.cut_datagrams_in
                + self.battery_dropout_ticks + self.battery_stuck_ticks
                + self.battery_spikes + self.reboots + self.flood_frames)


def split_frames(data: bytes) -> list[bytes]:
    """Split well-formed MAVLink bytes (our own output) into frames; a tail that is not a
    frame stays one piece."""
    out: list[bytes] = []
    i, n = 0, len(data)
    while i < n:
        b = data[i]
        if b == _MAGIC_V2 and n - i >= 3:
            flen = 12 + data[i + 1] + (13 if data[i + 2] & 1 else 0)
        elif b == _MAGIC_V1 and n - i >= 2:
            flen = 8 + data[i + 1]
        else:
            out.append(data[i:])
            break
        out.append(data[i:i + flen])
        i += flen
    return out


class FaultInjector:
    """Applies a :class:`FaultPlan` on the simulated clock ``clock()`` (seconds)."""

    def __init__(self, plan: FaultPlan, seed: int, clock: Callable[[], float]) -> None:
        self.plan = plan
        self.stats = FaultStats()
        self._clock = clock
        self._rng = np.random.default_rng([int(plan.seed if plan.seed is not None else seed),
                                           0x4641554C])
        self._delayed: deque[tuple[float, bytes]] = deque()
        self._stuck: dict[int, tuple[float, float]] = {}
        self._next_spike_s: dict[int, float] = {}
        self._reboots = sorted(plan.reboots, key=lambda r: r.at_s)
        self._reboot_i = 0
        self.down_until_s: float | None = None
        self._flood_credit = 0.0

    # ---------------------------------------------------------------- link
    def cut(self, t_s: float) -> bool:
        return any(c.at_s <= t_s < c.at_s + c.duration_s for c in self.plan.cuts)

    def outbound(self, data: bytes) -> list[bytes]:
        """Datagrams to put on the wire now (this one, faulted, and any delayed ones due)."""
        t = self._clock()
        lf = self.plan.link
        st = self.stats
        if self.cut(t):
            st.cut_datagrams_out += 1
            return self.release(t)
        if lf.loss > 0 or lf.corrupt > 0 or lf.truncate > 0 or lf.duplicate > 0:
            parts: list[bytes] = []
            rng = self._rng
            for original in split_frames(data):
                fr = original
                st.frames_out += 1
                # one draw per fault kind per frame, always in the same order
                u_loss, u_corrupt, u_trunc, u_dup = rng.random(4)
                if u_loss < lf.loss:
                    st.frames_lost += 1
                    continue
                if u_corrupt < lf.corrupt and len(fr) > 0:
                    buf = bytearray(fr)
                    for _ in range(lf.corrupt_bits):
                        k = int(rng.integers(0, len(buf) * 8))
                        buf[k // 8] ^= 1 << (k % 8)
                    fr = bytes(buf)
                    st.frames_corrupted += 1
                if u_trunc < lf.truncate and len(fr) > 1:
                    fr = fr[:int(rng.integers(1, len(fr)))]
                    st.frames_truncated += 1
                parts.append(fr)
                if u_dup < lf.duplicate:
                    parts.append(fr)
                    st.frames_duplicated += 1
            data = b"".join(parts)
        else:
            st.frames_out += len(split_frames(data))
        if lf.delay_ms > 0:
            if data:
                self._delayed.append((t + lf.delay_ms / 1000.0, data))
                st.datagrams_delayed += 1
            return self.release(t)
        return [*self.release(t), data] if data else self.release(t)

    def release(self, t_s: float) -> list[bytes]:
        out: list[bytes] = []
        while self._delayed and self._delayed[0][0] <= t_s + 1e-9:
            out.append(self._delayed.popleft()[1])
        return out

    def inbound(self, chunks: list[bytes]) -> list[bytes]:
        t = self._clock()
        st = self.stats
        st.datagrams_in += len(chunks)
        if self.cut(t) or self.down(t):
            st.cut_datagrams_in += len(chunks)
            return []
        lf = self.plan.link
        if not (lf.uplink and lf.loss > 0):
            return chunks
        kept = []
        for c in chunks:
            if float(self._rng.random()) < lf.loss:
                st.datagrams_in_lost += 1
            else:
                kept.append(c)
        return kept

    # ---------------------------------------------------------------- battery
    def battery_reading(self, t_s: float, voltage_v: float, current_a: float
                        ) -> tuple[float, float]:
        """The monitor's reading under stuck / spike faults."""
        v, i = voltage_v, current_a
        for k, f in enumerate(self.plan.battery):
            if not f.active(t_s):
                self._stuck.pop(k, None)
                continue
            if f.kind == "stuck":
                v, i = self._stuck.setdefault(k, (v, i))
                self.stats.battery_stuck_ticks += 1
            elif f.kind == "spikes":
                nxt = self._next_spike_s.get(k, f.at_s)
                if t_s >= nxt - 1e-9:
                    v += f.spike_v
                    i += f.spike_a
                    self.stats.battery_spikes += 1
                    self._next_spike_s[k] = nxt + f.spike_every_s
        return v, i

    def battery_reported(self, t_s: float) -> bool:
        """False while a dropout stops the battery telemetry."""
        for f in self.plan.battery:
            if f.kind == "dropout" and f.active(t_s):
                self.stats.battery_dropout_ticks += 1
                return False
        return True

    # ---------------------------------------------------------------- reboot
    def down(self, t_s: float) -> bool:
        return self.down_until_s is not None and t_s < self.down_until_s

    def reboot_step(self, t_s: float) -> tuple[str, Reboot | None]:
        """``("down", r)`` when the vehicle is (or just went) silent, ``("up", r)`` on the tick
        it comes back, else ``("", None)``."""
        if self.down_until_s is not None:
            r = self._reboots[self._reboot_i - 1]
            if t_s < self.down_until_s - 1e-9:
                self.stats.reboot_silent_ticks += 1
                return "down", r
            self.down_until_s = None
            return "up", r
        if self._reboot_i < len(self._reboots) and t_s >= self._reboots[self._reboot_i].at_s:
            r = self._reboots[self._reboot_i]
            self._reboot_i += 1
            self.stats.reboots += 1
            self.down_until_s = t_s + r.down_s
            log.warning("fault: vehicle reboot", extra={"t_s": t_s, "down_s": r.down_s})
            if r.down_s <= 0:
                self.down_until_s = None
                return "up", r
            self.stats.reboot_silent_ticks += 1
            return "down", r
        return "", None

    # ---------------------------------------------------------------- flood
    def flood_count(self, t_s: float, dt_s: float) -> int:
        rate = sum(f.rate_hz for f in self.plan.floods if f.at_s <= t_s < f.at_s + f.duration_s)
        if rate <= 0:
            self._flood_credit = 0.0
            return 0
        self._flood_credit += rate * dt_s
        n = int(self._flood_credit)
        self._flood_credit -= n
        self.stats.flood_frames += n
        return n


class FaultyTransport:
    """Wraps a bridge transport with the plan's link faults (and cuts)."""

    def __init__(self, inner: Any, injector: FaultInjector) -> None:
        self.inner = inner
        self.injector = injector

    def send(self, data: bytes) -> None:
        for d in self.injector.outbound(data):
            self.inner.send(d)

    def send_raw(self, data: bytes) -> None:
        """Bypass the link faults (flood frames), but not a cut."""
        if not self.injector.cut(self.injector._clock()):
            self.inner.send(data)

    def recv(self) -> list[bytes]:
        for d in self.injector.release(self.injector._clock()):
            self.inner.send(d)
        return self.injector.inbound(self.inner.recv())

    def close(self) -> None:
        self.inner.close()

    def __getattr__(self, name: str) -> Any:  # local_port and friends of the inner transport
        return getattr(self.inner, name)


__all__ = ["BATTERY_KINDS", "BatteryFault", "Cut", "FaultError", "FaultInjector", "FaultPlan",
           "FaultStats", "FaultyTransport", "Flood", "LinkFaults", "Reboot", "parse_faults",
           "split_frames"]

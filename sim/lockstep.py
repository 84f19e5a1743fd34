"""Lockstep: simulated time advances only once the companion has answered for it.

After every tick in which the vehicle sent a datagram, :class:`Lockstep` sends a TIMESYNC
request (``tc1`` 0, ``ts1`` the tick's boot time in ns plus the system id, as ArduPilot's
``GCS_MAVLINK::send_timesync`` does) and feeds what arrives to the endpoint until the answer
with that ``ts1`` comes. The daemon answers once every task that vehicle time woke has done
its work (its setpoint sent, its plan applied), so each setpoint and plan reaches the tick
it was computed for, whatever the machine's load: the flight is a function of the seed.
Before the first tick the vehicle says HEARTBEAT and TIMESYNC until a companion answers
(the handshake), so the companion sees the flight from its first message.

Timeouts say "move on": a companion that stays silent ``timeout_s`` of wall time (killed,
restarting, a lossy link) lets the vehicle run free, paced at ``free_speedup`` × real time,
still asking after every tick; the first answer locks the steps again. Each such lapse is
counted (:attr:`Lockstep.timeouts`) and logged, and a flight with one is no longer a
function of its seed alone. A handshake that nobody answers within ``handshake_timeout_s``
fails (:class:`LockstepError`).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

from emplan_sim.mavlink_endpoint import Telemetry, Transport, VehicleEndpoint

log = logging.getLogger(__name__)

#: how often a request nobody has answered is sent again (wall seconds): a lost datagram
#: costs this, not a timeout
RESEND_S = 0.25


class LockstepError(RuntimeError):
    """No companion answered the handshake."""


@dataclass
class LockstepStats:
    syncs: int = 0
    resends: int = 0
    timeouts: int = 0
    free_ticks: int = 0
    wait_s: float = 0.0  # wall time spent waiting for the companion

    def as_dict(self) -> dict[str, float]:
        return {"syncs": self.syncs, "resends": self.resends, "timeouts": self.timeouts,
                "free_ticks": self.free_ticks, "wait_s": round(self.wait_s, 3)}


class Lockstep:
    """The vehicle's side of the lockstep (see the module docstring)."""

    def __init__(self, endpoint: VehicleEndpoint, transport: Transport, *,
                 timeout_s: float = 5.0, handshake_timeout_s: float = 60.0,
                 free_speedup: float = 10.0, max_speedup: float | None = None) -> None:
        if not timeout_s > 0 or not handshake_timeout_s > 0 or not free_speedup > 0:
            raise ValueError("lockstep timeouts and free_speedup must be > 0")
        if max_speedup is not None and not max_speedup > 0:
            raise ValueError("max_speedup must be > 0")
        self.endpoint = endpoint
        self.transport = transport
        self.timeout_s = timeout_s
        self.handshake_timeout_s = handshake_timeout_s
        self.free_speedup = free_speedup
        #: in step, at most this many times real time (None: as fast as the two allow),
        #: as ArduPilot's SITL keeps its speed-up in lockstep
        self.max_speedup = max_speedup
        #: running free: the companion missed an answer and has not answered since
        self.free = False
        #: the handshake is done (it is done once, before the first tick)
        self.connected = False
        self.stats = LockstepStats()
        #: checked while waiting: a stopping run (SIGINT) does not wait for its companion
        self.should_stop: Callable[[], bool] = lambda: False
        self._sent_seen = endpoint.datagrams_sent

    def handshake(self, tel: Telemetry) -> None:
        """Say HEARTBEAT and TIMESYNC until a companion answers (before the first tick;
        a handshake stopped by ``should_stop`` leaves :attr:`connected` False)."""
        ep = self.endpoint
        deadline = time.monotonic() + self.handshake_timeout_s
        while True:
            ep.send_heartbeat(tel)
            ep.send_timesync(tel)
            if self._answer(tel, min(RESEND_S, deadline - time.monotonic())):
                break
            if self.should_stop():
                return
            if time.monotonic() >= deadline:
                raise LockstepError(f"no companion answered TIMESYNC within "
                                    f"{self.handshake_timeout_s:g} s")
        log.info("lockstep_handshake", extra={"t_ms": tel.time_boot_ms})
        self.connected = True
        self._sent_seen = ep.datagrams_sent

    def after_tick(self, tel: Telemetry) -> None:
        """The tick's messages are out: wait for the companion to answer for them."""
        ep = self.endpoint
        if ep.datagrams_sent == self._sent_seen:
            return  # said nothing this tick: nothing to answer for
        if self.free and ep.timesync_answered:  # the answer to a request of a free tick
            self.free = False
            log.info("lockstep_relocked", extra={"t_ms": tel.time_boot_ms})
        ep.send_timesync(tel)
        self.stats.syncs += 1
        if self.free:
            self.stats.free_ticks += 1
        else:
            start = time.monotonic()
            while not self._answer(tel, RESEND_S):
                if self.should_stop():
                    break
                if time.monotonic() - start >= self.timeout_s:
                    self.free = True
                    self.stats.timeouts += 1
                    log.warning("lockstep_timeout", extra={
                        "t_ms": tel.time_boot_ms, "timeout_s": self.timeout_s,
                        "free_speedup": self.free_speedup})
                    break
                self.stats.resends += 1
                ep.send_timesync(tel)
        self._sent_seen = ep.datagrams_sent

    def _answer(self, tel: Telemetry, timeout_s: float) -> bool:
        """Feed inbound data to the endpoint until our request is answered or ``timeout_s``
        (wall) passes; whether it was answered."""
        ep = self.endpoint
        start = time.monotonic()
        try:
            while True:
                for data in self.transport.recv():
                    ep.feed(data, tel)
                if ep.timesync_answered:
                    return True
                left = timeout_s - (time.monotonic() - start)
                if left <= 0:
                    return False
                self.transport.wait(left)
        finally:
            self.stats.wait_s += time.monotonic() - start


__all__ = ["RESEND_S", "Lockstep", "LockstepError", "LockstepStats"]

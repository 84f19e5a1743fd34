"""QoS publishers: tell each payload node the QoS the plan chose.

Two kinds, from the mission's ``payload.nodes[*].publish`` (or the config's ``sinks``
override):

* MAVLink nodes: ``PARAM_SET`` to the node's component id, confirmed by the node's
  ``PARAM_VALUE`` echo. Unconfirmed sets are retried every ``retry_interval_s`` (wall
  clock: a link timeout) up to ``max_attempts`` times; a node that never confirms, or
  confirms a different value, is reported (:class:`SinkReport`).
* UDP JSON nodes: one datagram per change, ``{"node", "qos": {name: value}, "t_s", "seq",
  "mission"}`` carrying all of the node's QoS (so the next datagram repairs a lost one).

Values are published only when the plan changes them; integer QoS are sent as whole
numbers.
"""

from __future__ import annotations

import json
import logging
import math
import socket
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from emplan_mav.core.mission.model import (
    Mission,
    PayloadNodeSpec,
    PublishKind,
    PublishSpec,
    QosParamSpec,
)
from emplan_mav.shell.link.decode import ParamValue

log = logging.getLogger(__name__)

#: (component_id, param_id, value) → send a PARAM_SET frame
SendParamSet = Callable[[int, str, float], None]


@dataclass(frozen=True, slots=True)
class SinkReport:
    """The outcome of one published value that needs attention (or a confirmation)."""

    node: str
    qos: str
    value: float
    outcome: str  # confirmed | unconfirmed | mismatch
    attempts: int
    echoed: float | None = None


def _value(spec: QosParamSpec, value: float) -> float:
    if spec.integer:
        return float(round(value))
    return float(value)


def _same(a: float, b: float) -> bool:
    return abs(a - b) <= 1e-4 * max(1.0, abs(a))


@dataclass(slots=True)
class _Pending:
    value: float
    attempts: int
    last_sent: float


class MavlinkParamSink:
    """PARAM_SET/PARAM_VALUE handshake with one MAVLink payload component."""

    def __init__(self, node: PayloadNodeSpec, component_id: int, send: SendParamSet, *,
                 retry_interval_s: float = 1.0, max_attempts: int = 4,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.node = node
        self.component_id = component_id
        self._send = send
        self._specs = {q.name: q for q in node.qos}
        self._by_param = {q.param_id: q for q in node.qos}
        self._retry_s = retry_interval_s
        self._max_attempts = max_attempts
        self._clock = clock
        self.published: dict[str, float] = {}
        self.confirmed: dict[str, float] = {}
        self._pending: dict[str, _Pending] = {}

    def publish(self, values: dict[str, float]) -> None:
        """``values`` by QoS name (without the node prefix); unchanged values are skipped."""
        now = self._clock()
        for name, raw in values.items():
            spec = self._specs.get(name)
            if spec is None or not math.isfinite(raw):
                continue
            v = _value(spec, raw)
            if name in self.published and _same(self.published[name], v):
                continue
            self.published[name] = v
            self._pending[name] = _Pending(v, 1, now)
            self._send(self.component_id, spec.param_id, v)
            log.info("qos set", extra={"node": self.node.name, "qos": name, "value": v,
                                       "component_id": self.component_id})

    def on_param_value(self, pv: ParamValue) -> SinkReport | None:
        if pv.component_id != self.component_id:
            return None
        spec = self._by_param.get(pv.name.rstrip("\0"))
        if spec is None:
            return None
        p = self._pending.get(spec.name)
        if p is None:
            return None
        del self._pending[spec.name]
        if _same(p.value, pv.value):
            self.confirmed[spec.name] = p.value
            return SinkReport(self.node.name, spec.name, p.value, "confirmed", p.attempts,
                              pv.value)
        return SinkReport(self.node.name, spec.name, p.value, "mismatch", p.attempts, pv.value)

    def poll(self) -> list[SinkReport]:
        """Retry what is due; report what gave up."""
        now = self._clock()
        out: list[SinkReport] = []
        for name, p in list(self._pending.items()):
            if now - p.last_sent < self._retry_s:
                continue
            if p.attempts >= self._max_attempts:
                del self._pending[name]
                out.append(SinkReport(self.node.name, name, p.value, "unconfirmed", p.attempts))
                continue
            p.attempts += 1
            p.last_sent = now
            self._send(self.component_id, self._specs[name].param_id, p.value)
        return out

    @property
    def pending(self) -> int:
        return len(self._pending)

    def forget(self) -> None:
        """Forget what was published (e.g. the node or the link restarted): resend all."""
        self.published.clear()
        self._pending.clear()


class UdpJsonSink:
    """JSON datagrams to a non-MAVLink node."""

    def __init__(self, node: PayloadNodeSpec, host: str, port: int, *,
                 mission_name: str = "") -> None:
        self.node = node
        self.address = (host, port)
        self.mission_name = mission_name
        self._specs = {q.name: q for q in node.qos}
        self.published: dict[str, float] = {}
        self.seq = 0
        self.sent = 0
        self.errors = 0
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self._sock = socket.socket(family, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        self._sock.setblocking(False)

    def publish(self, values: dict[str, float], t_s: float) -> bool:
        changed = False
        current = dict(self.published)
        for name, raw in values.items():
            spec = self._specs.get(name)
            if spec is None or not math.isfinite(raw):
                continue
            v = _value(spec, raw)
            if name not in current or not _same(current[name], v):
                current[name] = v
                changed = True
        if not changed:
            return False
        self.published = current
        self.seq += 1
        body = {"node": self.node.name, "mission": self.mission_name, "t_s": round(t_s, 3),
                "seq": self.seq,
                "qos": {k: (int(v) if self._specs[k].integer else v) for k, v in current.items()}}
        data = json.dumps(body, separators=(",", ":")).encode()
        try:
            self._sock.sendto(data, self.address)
        except OSError as exc:  # no route, buffer full: the next change repairs it
            self.errors += 1
            log.warning("qos datagram not sent", extra={"node": self.node.name,
                                                        "error": str(exc)})
            return False
        self.sent += 1
        log.info("qos sent", extra={"node": self.node.name, "qos": body["qos"],
                                    "address": f"{self.address[0]}:{self.address[1]}"})
        return True

    def forget(self) -> None:
        self.published.clear()

    def close(self) -> None:
        self._sock.close()


class QosPublisher:
    """All of a mission's payload nodes; routes dotted QoS names (``node.qos``)."""

    def __init__(self, mission: Mission, send_param_set: SendParamSet, *,
                 overrides: dict[str, PublishSpec] | None = None,
                 retry_interval_s: float = 1.0, max_attempts: int = 4,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.mavlink: dict[str, MavlinkParamSink] = {}
        self.udp: dict[str, UdpJsonSink] = {}
        overrides = overrides or {}
        for node in mission.payload.nodes:
            spec = overrides.get(node.name, node.publish)
            if spec.kind is PublishKind.MAVLINK_PARAM:
                assert spec.component_id is not None
                self.mavlink[node.name] = MavlinkParamSink(
                    node, spec.component_id, send_param_set,
                    retry_interval_s=retry_interval_s, max_attempts=max_attempts, clock=clock)
            else:
                assert spec.host is not None
                assert spec.port is not None
                self.udp[node.name] = UdpJsonSink(node, spec.host, spec.port,
                                                  mission_name=mission.name)
        unknown = sorted(set(overrides) - {n.name for n in mission.payload.nodes})
        if unknown:
            log.warning("sink override for nodes not in the mission",
                        extra={"nodes": unknown})

    def publish(self, qos: dict[str, float], t_s: float) -> None:
        by_node: dict[str, dict[str, float]] = {}
        for dotted, value in qos.items():
            node, _, name = dotted.partition(".")
            by_node.setdefault(node, {})[name] = value
        for node, values in by_node.items():
            if node in self.mavlink:
                self.mavlink[node].publish(values)
            elif node in self.udp:
                self.udp[node].publish(values, t_s)

    def on_param_value(self, pv: ParamValue) -> list[SinkReport]:
        out = []
        for sink in self.mavlink.values():
            r = sink.on_param_value(pv)
            if r is not None:
                out.append(r)
        return out

    def poll(self) -> list[SinkReport]:
        out: list[SinkReport] = []
        for sink in self.mavlink.values():
            out.extend(sink.poll())
        return out

    def forget(self) -> None:
        for s in self._all():
            s.forget()

    def _all(self) -> Iterable[MavlinkParamSink | UdpJsonSink]:
        yield from self.mavlink.values()
        yield from self.udp.values()

    def close(self) -> None:
        for s in self.udp.values():
            s.close()


__all__ = ["MavlinkParamSink", "QosPublisher", "SinkReport", "UdpJsonSink"]

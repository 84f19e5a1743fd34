"""QoS sinks: UDP JSON datagrams and PARAM_SET confirmed by PARAM_VALUE (with retries)."""

from __future__ import annotations

import asyncio
import json
import socket
from pathlib import Path

import pytest

from emplan_mav.core.mission.model import Mission, PublishKind, PublishSpec
from emplan_mav.shell.link.codec import Codec
from emplan_mav.shell.link.decode import Decoder, ParamValue
from emplan_mav.shell.link.transport import open_link
from emplan_mav.shell.missionfile import load_mission
from emplan_mav.shell.sinks import MavlinkParamSink, QosPublisher, SinkReport

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def mission() -> Mission:
    return load_mission(REPO / "missions" / "agriculture.yaml")


def test_udp_json_publishes_only_changes(mission: Mission) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rx:
        rx.bind(("127.0.0.1", 0))
        rx.settimeout(2.0)
        port = rx.getsockname()[1]
        pub = QosPublisher(mission, lambda c, p, v: None, overrides={
            "detector": PublishSpec(PublishKind.UDP_JSON, host="127.0.0.1", port=port)})
        try:
            pub.publish({"detector.fps": 6.4}, t_s=12.5)
            first = json.loads(rx.recv(2048))
            assert first["node"] == "detector"
            assert first["qos"] == {"fps": 6}  # integer QoS sent as a whole number
            assert first["t_s"] == 12.5
            assert first["mission"] == mission.name
            pub.publish({"detector.fps": 6.0}, t_s=13.0)  # unchanged after rounding: silent
            pub.publish({"detector.fps": 8.0}, t_s=14.0)
            second = json.loads(rx.recv(2048))
            assert second["qos"] == {"fps": 8}
            assert second["seq"] == first["seq"] + 1
            rx.settimeout(0.2)
            with pytest.raises(TimeoutError):
                rx.recv(2048)
        finally:
            pub.close()


async def _param_exchange(mission: Mission, drop_first: int, *, echo_offset: float = 0.0,
                          max_attempts: int = 4) -> tuple[list[SinkReport], int]:
    node_link = await open_link("udpin:127.0.0.1:0")
    port = node_link.local_address[1]  # type: ignore[attr-defined]
    daemon_link = await open_link(f"udpout:127.0.0.1:{port}")
    daemon_codec = Codec(system_id=1, component_id=191, datagram=True)
    node_codec = Codec(system_id=1, component_id=100, datagram=True)
    decoder = Decoder(vehicle_system_id=1)
    received = 0

    def send(component_id: int, param_id: str, value: float) -> None:
        daemon_link.send(daemon_codec.param_set(1, component_id, param_id, value))

    node = mission.payload.nodes[0]
    sink = MavlinkParamSink(node, 100, send, retry_interval_s=0.05, max_attempts=max_attempts)
    reports: list[SinkReport] = []

    async def responder() -> None:
        nonlocal received
        while True:
            data = await node_link.recv()
            for m in node_codec.feed(data):
                if m.name != "PARAM_SET" or m.get("target_component") != 100:
                    continue
                received += 1
                if received <= drop_first:
                    continue  # a lossy radio
                node_link.send(node_codec.encode_message(
                    "PARAM_VALUE", param_id=m.get("param_id"),
                    param_value=float(m.get("param_value")) + echo_offset, param_type=9,
                    param_count=1, param_index=0))

    async def daemon_side() -> None:
        while True:
            data = await daemon_link.recv()
            for m in daemon_codec.feed(data):
                for item in decoder.decode(m):
                    if isinstance(item, ParamValue):
                        r = sink.on_param_value(item)
                        if r is not None:
                            reports.append(r)

    async def poller() -> None:
        while True:
            await asyncio.sleep(0.01)
            reports.extend(sink.poll())

    sink.publish({"fps": 8.0})
    tasks = [asyncio.create_task(c()) for c in (responder, daemon_side, poller)]
    try:
        for _ in range(300):
            await asyncio.sleep(0.01)
            if reports:
                break
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        node_link.close()
        daemon_link.close()
    return reports, received


def test_param_set_confirmed_after_retries(mission: Mission) -> None:
    reports, received = asyncio.run(_param_exchange(mission, drop_first=2))
    assert len(reports) == 1
    r = reports[0]
    assert r.outcome == "confirmed"
    assert r.attempts == 3
    assert received == 3
    assert r.value == 8.0


def test_node_that_never_confirms_is_reported(mission: Mission) -> None:
    reports, received = asyncio.run(_param_exchange(mission, drop_first=100, max_attempts=3))
    assert [r.outcome for r in reports] == ["unconfirmed"]
    assert reports[0].attempts == 3
    assert received == 3


def test_node_that_echoes_another_value_is_reported(mission: Mission) -> None:
    reports, _ = asyncio.run(_param_exchange(mission, drop_first=0, echo_offset=-2.0))
    assert [r.outcome for r in reports] == ["mismatch"]
    assert reports[0].echoed == 6.0


def test_mavlink_sink_sends_only_changes(mission: Mission) -> None:
    sent: list[tuple[int, str, float]] = []
    pub = QosPublisher(mission, lambda c, p, v: sent.append((c, p, v)))
    pub.publish({"detector.fps": 4.0}, 0.0)
    pub.publish({"detector.fps": 4.0}, 1.0)
    pub.publish({"detector.fps": 5.0}, 2.0)
    assert sent == [(100, "DET_FPS", 4.0), (100, "DET_FPS", 5.0)]
    pub.forget()
    pub.publish({"detector.fps": 5.0}, 3.0)
    assert len(sent) == 3

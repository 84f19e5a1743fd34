"""Transports: URL parsing, UDP/TCP loopback round trips, bounded queues, TaskGroup use."""

from __future__ import annotations

import asyncio
import contextlib
import os
import sys
import tty
from collections.abc import Coroutine
from typing import Any, TypeVar

import pytest

from emplan_mav.shell.link.codec import Codec
from emplan_mav.shell.link.transport import (
    Link,
    LinkError,
    LinkUrl,
    TcpLink,
    UdpLink,
    open_link,
    parse_url,
)

TIMEOUT_S = 5.0
T = TypeVar("T")


def run(coro: Coroutine[Any, Any, T]) -> T:
    return asyncio.run(asyncio.wait_for(coro, TIMEOUT_S))


async def _until_lost(link: Link) -> str:
    """Receive until the link reports its loss; the reason it gives."""
    while True:
        try:
            await link.recv()
        except LinkError as exc:
            return str(exc)


@pytest.mark.parametrize(("url", "want"), [
    ("udpin:0.0.0.0:14550", LinkUrl("udpin", host="0.0.0.0", port=14550)),
    ("udpout:127.0.0.1:14551", LinkUrl("udpout", host="127.0.0.1", port=14551)),
    ("tcp:localhost:5760", LinkUrl("tcp", host="localhost", port=5760)),
    ("tcpin:[::1]:5760", LinkUrl("tcpin", host="::1", port=5760)),
    ("serial:/dev/ttyAMA0:921600", LinkUrl("serial", device="/dev/ttyAMA0", baud=921600)),
])
def test_parse_url(url: str, want: LinkUrl) -> None:
    assert parse_url(url) == want


@pytest.mark.parametrize("url", ["udp:1.2.3.4:5", "udpin:14550", "tcp:host:port",
                                 "tcp:host:70000", "serial:/dev/ttyS0:0", "", "udpin::"])
def test_parse_url_rejects(url: str) -> None:
    with pytest.raises(LinkError):
        parse_url(url)


async def _udp_pair() -> tuple[UdpLink, UdpLink]:
    server = await open_link("udpin:127.0.0.1:0")
    assert isinstance(server, UdpLink)
    port = server.local_address[1]
    client = await open_link(f"udpout:127.0.0.1:{port}")
    assert isinstance(client, UdpLink)
    return server, client


def test_udp_round_trip_between_two_links() -> None:
    async def main() -> tuple[list[str], list[str], int]:
        server, client = await _udp_pair()
        vehicle, daemon = Codec(1, 1, datagram=True), Codec(1, 191, datagram=True)
        async with server, client:
            assert server.send(b"x") is False  # no peer heard yet: dropped, counted
            client.send(vehicle.heartbeat())
            client.send(vehicle.encode_message("ATTITUDE", time_boot_ms=5, roll=0.2,
                                               pitch=0.0, yaw=0.0, rollspeed=0.0,
                                               pitchspeed=0.0, yawspeed=0.0))
            at_daemon = [m.name for _ in range(2) for m in daemon.feed(await server.recv())]
            assert server.send(daemon.set_attitude_target_roll(1, 1, 0.3))  # to last peer
            at_vehicle = [m.name for m in vehicle.feed(await client.recv())]
            dropped = server.stats().tx_dropped
        assert server.closed
        return at_daemon, at_vehicle, dropped

    at_daemon, at_vehicle, dropped = run(main())
    assert at_daemon == ["HEARTBEAT", "ATTITUDE"]
    assert at_vehicle == ["SET_ATTITUDE_TARGET"]
    assert dropped == 1


def test_udp_rx_queue_is_bounded_drop_oldest() -> None:
    async def main() -> tuple[list[bytes], int, int]:
        server = await open_link("udpin:127.0.0.1:0", max_rx_chunks=8)
        client = await open_link(f"udpout:127.0.0.1:{server.local_address[1]}")
        async with server, client:
            for k in range(50):
                client.send(b"%03d" % k)
            while server.stats().rx_chunks < 50:
                await asyncio.sleep(0.01)
            got = [await server.recv() for _ in range(8)]
            return got, server.stats().rx_dropped_chunks, server.stats().rx_chunks

    got, dropped, total = run(main())
    assert got == [b"%03d" % k for k in range(42, 50)]
    assert (dropped, total) == (42, 50)


def test_udpin_confirm_peer_keeps_reply_address() -> None:
    async def main() -> tuple[bytes, int]:
        server = await open_link("udpin:127.0.0.1:0", confirm_peer=True)
        port = server.local_address[1]
        vehicle = await open_link(f"udpout:127.0.0.1:{port}")
        attacker = await open_link(f"udpout:127.0.0.1:{port}")
        async with server, vehicle, attacker:
            vehicle.send(b"vehicle")
            await server.recv()
            server.accept_sender()
            attacker.send(b"attacker")
            assert await server.recv() == b"attacker"  # delivered: the codec judges it
            server.send(b"reply")
            reply = await vehicle.recv()
            return reply, server.stats().rx_other_peer

    reply, other = run(main())
    assert reply == b"reply"
    assert other == 1


def test_tcp_round_trip_and_close() -> None:
    async def main() -> tuple[list[str], str]:
        server = await open_link("tcpin:127.0.0.1:0")
        assert isinstance(server, TcpLink)
        client = await open_link(f"tcp:127.0.0.1:{server.local_address[1]}")
        vehicle, daemon = Codec(1, 1), Codec(1, 191)
        stream = b"".join(vehicle.heartbeat() for _ in range(20))
        client.send(stream)
        names: list[str] = []
        while len(names) < 20:
            names += [m.name for m in daemon.feed(await server.recv())]
        server.close()
        reason = await _until_lost(client)
        client.close()
        return names, reason

    names, reason = run(main())
    assert names == ["HEARTBEAT"] * 20
    assert "closed" in reason


def test_link_inside_taskgroup_reader_ends_on_close() -> None:
    async def reader(link: Link, out: list[bytes]) -> None:
        try:
            while True:
                out.append(await link.recv())
        except LinkError:
            return

    async def main() -> list[bytes]:
        server, client = await _udp_pair()
        got: list[bytes] = []
        async with asyncio.TaskGroup() as tg:
            tg.create_task(reader(server, got))
            client.send(b"one")
            while not got:
                await asyncio.sleep(0.005)
            server.close()
            client.close()
        return got

    assert run(main()) == [b"one"]


def test_connect_refused_is_a_link_error() -> None:
    async def main() -> None:
        probe = await open_link("tcpin:127.0.0.1:0")
        port = probe.local_address[1]
        probe.close()
        await asyncio.sleep(0.01)
        await open_link(f"tcp:127.0.0.1:{port}")

    with pytest.raises(LinkError):
        run(main())


def test_serial_without_pyserial_is_explained(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "serial", None)  # `import serial` raises ImportError

    async def main() -> None:
        await open_link("serial:/dev/ttyUSB0:57600")

    with pytest.raises(LinkError, match="pyserial"):
        run(main())


def test_serial_round_trip_over_a_pseudo_terminal_then_unplug() -> None:
    """The link a companion board has to its autopilot (a UART), through pyserial on a
    pseudo-terminal: MAVLink both ways, then the far end goes away and the link says so."""
    pytest.importorskip("serial")

    async def main() -> tuple[list[str], list[str], str]:
        master, slave = os.openpty()
        tty.setraw(master)
        os.set_blocking(master, False)
        link = await open_link(f"serial:{os.ttyname(slave)}:57600")
        os.close(slave)  # pyserial holds its own descriptor
        vehicle, daemon = Codec(1, 1), Codec(1, 191)
        os.write(master, b"".join(vehicle.heartbeat() for _ in range(10)))
        at_daemon: list[str] = []
        while len(at_daemon) < 10:
            at_daemon += [m.name for m in daemon.feed(await link.recv())]
        assert link.send(daemon.set_attitude_target_roll(1, 1, 0.3))
        at_vehicle: list[str] = []
        while not at_vehicle:
            await asyncio.sleep(0.01)
            with contextlib.suppress(BlockingIOError):
                at_vehicle += [m.name for m in vehicle.feed(os.read(master, 4096))]
        os.close(master)  # unplugged
        reason = await _until_lost(link)
        link.close()
        return at_daemon, at_vehicle, reason

    at_daemon, at_vehicle, reason = run(main())
    assert at_daemon == ["HEARTBEAT"] * 10
    assert at_vehicle == ["SET_ATTITUDE_TARGET"]
    assert "serial read failed" in reason

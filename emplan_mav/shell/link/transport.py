"""asyncio byte transports for MAVLink, chosen by a connection URL.

``udpin:HOST:PORT``   listen; replies go to the last peer heard (or, with
                      ``confirm_peer=True``, only to a peer the owner accepted with
                      :meth:`Link.accept_sender`, so an unsigned attacker on the port
                      cannot steal the reply address)
``udpout:HOST:PORT``  send to HOST:PORT, receive its replies
``tcp:HOST:PORT``     TCP client
``tcpin:HOST:PORT``   TCP server; one client at a time (a new client replaces the old)
``serial:DEV:BAUD``   serial port (needs pyserial, imported only here and only then)

A :class:`Link` never blocks its owner and never grows without bound: received chunks go
to a bounded queue (the oldest is dropped and counted when full); :meth:`Link.send`
drops and counts when the kernel/transport buffer is full. No task is created: all work
happens in protocol callbacks and in the owner's ``await link.recv()``, so a Link can live
inside an ``asyncio.TaskGroup`` and is cleaned up by :meth:`Link.close`.
"""

from __future__ import annotations

import abc
import asyncio
import collections
import contextlib
import importlib
import logging
from dataclasses import dataclass, fields
from types import TracebackType
from typing import Any

log = logging.getLogger(__name__)

Address = tuple[Any, ...]


class LinkError(Exception):
    """The link is unusable: closed, refused, bad URL, missing driver."""


@dataclass(frozen=True, slots=True)
class LinkStats:
    rx_chunks: int = 0
    rx_bytes: int = 0
    rx_dropped_chunks: int = 0
    rx_dropped_bytes: int = 0
    rx_other_peer: int = 0  # udpin + confirm_peer: datagrams not from the accepted peer
    tx_chunks: int = 0
    tx_bytes: int = 0
    tx_dropped: int = 0
    errors: int = 0


@dataclass(frozen=True, slots=True)
class LinkUrl:
    kind: str  # udpin | udpout | tcp | tcpin | serial
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 0


_KINDS = ("udpin", "udpout", "tcp", "tcpin", "serial")


def parse_url(url: str) -> LinkUrl:
    """Parse a connection URL; raises LinkError with the reason."""
    kind, sep, rest = url.partition(":")
    if not sep or kind not in _KINDS:
        raise LinkError(f"{url!r}: expected one of {', '.join(k + ':' for k in _KINDS)}")
    head, sep, tail = rest.rpartition(":")
    if not sep or not head or not tail.isdigit():
        what = "DEVICE:BAUD" if kind == "serial" else "HOST:PORT"
        raise LinkError(f"{url!r}: expected {kind}:{what}")
    number = int(tail)
    if kind == "serial":
        if number <= 0:
            raise LinkError(f"{url!r}: baud rate must be positive")
        return LinkUrl(kind, device=head, baud=number)
    if number > 65535:
        raise LinkError(f"{url!r}: port out of range")
    host = head[1:-1] if head.startswith("[") and head.endswith("]") else head
    return LinkUrl(kind, host=host, port=number)


class Link(abc.ABC):
    """A bidirectional byte link. Use :func:`open_link` to make one."""

    def __init__(self, url: str, *, datagram: bool, max_rx_chunks: int, max_rx_bytes: int,
                 max_tx_buffer_bytes: int) -> None:
        self.url = url
        self.datagram = datagram  # each recv() is one whole datagram
        self._rx: collections.deque[tuple[bytes, Address | None]] = collections.deque()
        self._rx_bytes = 0
        self._max_rx_chunks = max_rx_chunks
        self._max_rx_bytes = max_rx_bytes
        self._max_tx = max_tx_buffer_bytes
        self._wake = asyncio.Event()
        self._closed: str | None = None
        self._c: dict[str, int] = {f.name: 0 for f in fields(LinkStats)}
        self.last_sender: Address | None = None

    # ---------------------------------------------------------------- owner API

    async def recv(self) -> bytes:
        """Next received chunk (a datagram, or a piece of a stream). Raises LinkError once
        the link is closed and the queue is empty."""
        while not self._rx:
            if self._closed is not None:
                raise LinkError(f"{self.url}: {self._closed}")
            self._wake.clear()
            await self._wake.wait()
        data, sender = self._rx.popleft()
        self._rx_bytes -= len(data)
        self.last_sender = sender
        return data

    def send(self, data: bytes) -> bool:
        """Queue bytes for sending without blocking. False (and counted) when dropped."""
        if self._closed is not None:
            self._c["tx_dropped"] += 1
            return False
        try:
            ok = self._write(data)
        except (OSError, RuntimeError) as exc:
            self._c["errors"] += 1
            log.warning("link send failed", extra={"url": self.url, "error": str(exc)})
            ok = False
        if ok:
            self._c["tx_chunks"] += 1
            self._c["tx_bytes"] += len(data)
        else:
            self._c["tx_dropped"] += 1
        return ok

    def accept_sender(self) -> None:  # noqa: B027 - a no-op except for udpin links
        """Make the sender of the last chunk returned by recv() the reply peer (udpin)."""

    def close(self) -> None:
        if self._closed is None:
            self._closed = "closed"
        self._close_transport()
        self._wake.set()

    @property
    def closed(self) -> bool:
        return self._closed is not None

    @property
    def local_address(self) -> Address:
        """The bound (host, port) of a socket link; () for serial."""
        return ()

    def stats(self) -> LinkStats:
        return LinkStats(**self._c)

    async def __aenter__(self) -> Link:
        return self

    async def __aexit__(self, et: type[BaseException] | None, ev: BaseException | None,
                        tb: TracebackType | None) -> None:
        self.close()

    # ---------------------------------------------------------------- for subclasses

    def _push(self, data: bytes, sender: Address | None = None) -> None:
        if not data or self._closed is not None:
            return
        self._c["rx_chunks"] += 1
        self._c["rx_bytes"] += len(data)
        self._rx.append((data, sender))
        self._rx_bytes += len(data)
        while len(self._rx) > self._max_rx_chunks or (
                self._rx_bytes > self._max_rx_bytes and len(self._rx) > 1):
            old, _ = self._rx.popleft()
            self._rx_bytes -= len(old)
            self._c["rx_dropped_chunks"] += 1
            self._c["rx_dropped_bytes"] += len(old)
        self._wake.set()

    def _lost(self, reason: str) -> None:
        if self._closed is None:
            self._closed = reason
            log.warning("link lost", extra={"url": self.url, "reason": reason})
        self._wake.set()

    def _error(self, exc: BaseException) -> None:
        self._c["errors"] += 1
        log.debug("link error", extra={"url": self.url, "error": str(exc)})

    @abc.abstractmethod
    def _write(self, data: bytes) -> bool:
        """Hand ``data`` to the transport; False when it had to be dropped."""

    @abc.abstractmethod
    def _close_transport(self) -> None:
        """Close the underlying transport."""


# ------------------------------------------------------------------------ UDP


class _UdpProtocol(asyncio.DatagramProtocol):
    def __init__(self, link: UdpLink) -> None:
        self.link = link

    def datagram_received(self, data: bytes, addr: Address) -> None:
        self.link._on_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:  # e.g. ICMP port unreachable
        self.link._error(exc)

    def connection_lost(self, exc: Exception | None) -> None:
        self.link._lost("socket closed" if exc is None else str(exc))


class UdpLink(Link):
    def __init__(self, url: str, *, listen: bool, confirm_peer: bool, **kw: Any) -> None:
        super().__init__(url, datagram=True, **kw)
        self.listen = listen
        self.confirm_peer = confirm_peer
        self.peer: Address | None = None
        self.transport: asyncio.DatagramTransport | None = None

    @property
    def local_address(self) -> Address:
        assert self.transport is not None
        return tuple(self.transport.get_extra_info("sockname"))

    def _on_datagram(self, data: bytes, addr: Address) -> None:
        if self.listen:
            if self.peer is None or not self.confirm_peer:
                self.peer = addr
            elif addr != self.peer:
                self._c["rx_other_peer"] += 1  # delivered all the same: the codec judges it
        self._push(data, addr)

    def accept_sender(self) -> None:
        if self.listen and self.last_sender is not None:
            self.peer = self.last_sender

    def _write(self, data: bytes) -> bool:
        t = self.transport
        if t is None or t.is_closing():
            return False
        pending = getattr(t, "get_write_buffer_size", lambda: 0)()
        if pending + len(data) > self._max_tx:
            return False
        if self.listen:
            if self.peer is None:
                return False
            t.sendto(data, self.peer)
        else:
            t.sendto(data)
        return True

    def _close_transport(self) -> None:
        if self.transport is not None:
            self.transport.close()


# ------------------------------------------------------------------------ TCP


class _StreamProtocol(asyncio.Protocol):
    def __init__(self, link: TcpLink) -> None:
        self.link = link
        self.transport: asyncio.Transport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self.transport = transport
        self.link._on_connect(self)

    def data_received(self, data: bytes) -> None:
        if self.link.active is self:
            self.link._push(data, None)

    def connection_lost(self, exc: Exception | None) -> None:
        self.link._on_disconnect(self, exc)


class TcpLink(Link):
    def __init__(self, url: str, *, server: bool, **kw: Any) -> None:
        super().__init__(url, datagram=False, **kw)
        self.server_mode = server
        self.active: _StreamProtocol | None = None
        self.server: asyncio.Server | None = None

    @property
    def local_address(self) -> Address:
        if self.server is not None:
            return tuple(self.server.sockets[0].getsockname())
        assert self.active is not None
        assert self.active.transport is not None
        return tuple(self.active.transport.get_extra_info("sockname"))

    def _on_connect(self, proto: _StreamProtocol) -> None:
        old = self.active
        self.active = proto
        if old is not None and old.transport is not None:
            log.info("tcpin: new client replaces the previous one", extra={"url": self.url})
            old.transport.close()

    def _on_disconnect(self, proto: _StreamProtocol, exc: Exception | None) -> None:
        if proto is not self.active:
            return
        self.active = None
        if not self.server_mode:
            self._lost("connection closed" if exc is None else str(exc))

    def _write(self, data: bytes) -> bool:
        p = self.active
        if p is None or p.transport is None or p.transport.is_closing():
            return False
        if p.transport.get_write_buffer_size() + len(data) > self._max_tx:
            return False
        p.transport.write(data)
        return True

    def _close_transport(self) -> None:
        if self.server is not None:
            self.server.close()
        if self.active is not None and self.active.transport is not None:
            self.active.transport.close()


# ------------------------------------------------------------------------ serial


class SerialLink(Link):
    """Serial port through pyserial, read with ``loop.add_reader`` (POSIX)."""

    def __init__(self, url: str, port: Any, **kw: Any) -> None:
        super().__init__(url, datagram=False, **kw)
        self.port = port
        self._loop = asyncio.get_running_loop()
        self._loop.add_reader(port.fileno(), self._readable)

    def _readable(self) -> None:
        try:
            data = self.port.read(4096)
        except Exception as exc:  # serial.SerialException, OSError: device unplugged
            self._loop.remove_reader(self.port.fileno())
            self._lost(f"serial read failed: {exc}")
            return
        self._push(bytes(data), None)

    def _write(self, data: bytes) -> bool:
        if self.port.out_waiting + len(data) > self._max_tx:
            return False
        try:
            return int(self.port.write(data)) == len(data)
        except Exception as exc:  # SerialTimeoutException with write_timeout=0
            self._error(exc)
            return False

    def _close_transport(self) -> None:
        with contextlib.suppress(ValueError, OSError):
            self._loop.remove_reader(self.port.fileno())
        self.port.close()


def _import_serial() -> Any:
    try:
        return importlib.import_module("serial")
    except ImportError as exc:
        raise LinkError("serial links need pyserial: pip install pyserial") from exc


# ------------------------------------------------------------------------ factory


async def open_link(url: str, *, confirm_peer: bool = False, max_rx_chunks: int = 2048,
                    max_rx_bytes: int = 1 << 20, max_tx_buffer_bytes: int = 1 << 16) -> Link:
    """Open a link from a connection URL (see the module docstring)."""
    u = parse_url(url)
    kw: dict[str, Any] = {"max_rx_chunks": max_rx_chunks, "max_rx_bytes": max_rx_bytes,
                          "max_tx_buffer_bytes": max_tx_buffer_bytes}
    loop = asyncio.get_running_loop()
    try:
        if u.kind in ("udpin", "udpout"):
            udp = UdpLink(url, listen=u.kind == "udpin", confirm_peer=confirm_peer, **kw)
            addr = (u.host, u.port)
            if udp.listen:
                udp.transport, _ = await loop.create_datagram_endpoint(
                    lambda: _UdpProtocol(udp), local_addr=addr)
            else:
                udp.transport, _ = await loop.create_datagram_endpoint(
                    lambda: _UdpProtocol(udp), remote_addr=addr)
            return udp
        if u.kind == "tcp":
            tcp = TcpLink(url, server=False, **kw)
            await loop.create_connection(lambda: _StreamProtocol(tcp), u.host, u.port)
            return tcp
        if u.kind == "tcpin":
            srv = TcpLink(url, server=True, **kw)
            srv.server = await loop.create_server(lambda: _StreamProtocol(srv), u.host, u.port)
            return srv
        serial = _import_serial()
        port = serial.Serial(u.device, u.baud, timeout=0, write_timeout=0)
        return SerialLink(url, port, **kw)
    except OSError as exc:
        raise LinkError(f"{url}: {exc}") from exc


__all__ = ["Link", "LinkError", "LinkStats", "LinkUrl", "open_link", "parse_url"]

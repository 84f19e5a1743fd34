"""The daemon's control socket, and the ``emplan-mav upload`` client.

A Unix stream socket, mode 0660, owned by the service user. Every connection's peer
credentials (``SO_PEERCRED``, and ``SO_PEERGROUPS`` for its supplementary groups) are
checked: only the owner uid, a member of the owner gid (primary or supplementary: an operator
added with ``usermod -aG emplan``), or root may talk. The protocol is one JSON header line,
an optional body, one JSON answer line:

    → {"cmd": "status"}\\n
    ← {"ok": true, "status": {...}}\\n

    → {"cmd": "upload", "name": "survey.yaml", "size": 1234, "now": false}\\n<1234 bytes>
    ← {"ok": true, "result": "accepted", "mission": "...", "detail": "..."}\\n
    ← {"ok": false, "result": "rejected", "error": "survey.yaml:12:3: battery.x: ..."}\\n

Uploads are limited to ``max_upload_bytes`` (announced size checked before reading) and
the header to 4 KiB; a client that stalls is dropped after ``io_timeout_s``. Connection
handlers are tasks of the daemon's TaskGroup (no fire-and-forget) and never raise into it.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import os
import socket
import stat
import struct
import sys
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from emplan_mav.core.mission import MissionError
from emplan_mav.core.mission.parse import MAX_MISSION_BYTES

log = logging.getLogger(__name__)

MAX_HEADER_BYTES = 4096
SOCKET_MODE = 0o660
DEFAULT_SOCKET = Path("/run/emplan-mav/control.sock")

#: (mission text, source name, now) → (accepted, detail or error)
UploadHandler = Callable[[str, str, bool], Awaitable[tuple[bool, str]]]
StatusHandler = Callable[[], dict[str, Any]]


#: Linux's SO_PEERGROUPS (since 4.13; not in Python's socket module): the peer's
#: supplementary groups at connect() time, as an array of gid_t
SO_PEERGROUPS = getattr(socket, "SO_PEERGROUPS", 59)
_MAX_GROUPS = 65536


@dataclass(frozen=True, slots=True)
class PeerCred:
    pid: int
    uid: int
    gid: int
    #: supplementary groups (empty when the kernel cannot tell)
    groups: tuple[int, ...] = ()


def peer_groups(sock: socket.socket) -> tuple[int, ...]:
    """The peer's supplementary groups (``SO_PEERGROUPS``); () where unsupported."""
    size = 64 * 4
    while size <= _MAX_GROUPS * 4:
        try:
            raw = sock.getsockopt(socket.SOL_SOCKET, SO_PEERGROUPS, size)
        except OSError as exc:
            if exc.errno == 34:  # ERANGE: the buffer is too small for the list
                size *= 4
                continue
            return ()
        n = len(raw) // 4
        return tuple(struct.unpack(f"{n}I", raw[:4 * n]))
    return ()


def peer_credentials(sock: socket.socket) -> PeerCred:
    raw = sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
    pid, uid, gid = struct.unpack("3i", raw)
    return PeerCred(pid, uid, gid, peer_groups(sock))


def peer_allowed(peer: PeerCred, owner_uid: int, owner_gid: int) -> bool:
    """Root, the owner user, or a member of the owner group, primary or supplementary."""
    return (peer.uid in (0, owner_uid) or peer.gid == owner_gid
            or owner_gid in peer.groups)


class ProtocolError(Exception):
    pass


async def _read_line(loop: asyncio.AbstractEventLoop, sock: socket.socket,
                     buf: bytearray) -> bytes:
    while b"\n" not in buf:
        if len(buf) > MAX_HEADER_BYTES:
            raise ProtocolError(f"header longer than {MAX_HEADER_BYTES} bytes")
        chunk = await loop.sock_recv(sock, 4096)
        if not chunk:
            raise ProtocolError("connection closed before the header ended")
        buf += chunk
    line, _, rest = bytes(buf).partition(b"\n")
    if len(line) > MAX_HEADER_BYTES:
        raise ProtocolError(f"header longer than {MAX_HEADER_BYTES} bytes")
    buf[:] = rest
    return line


async def _read_exactly(loop: asyncio.AbstractEventLoop, sock: socket.socket,
                        buf: bytearray, size: int) -> bytes:
    while len(buf) < size:
        chunk = await loop.sock_recv(sock, min(65536, size - len(buf)))
        if not chunk:
            raise ProtocolError(f"connection closed after {len(buf)} of {size} bytes")
        buf += chunk
    if len(buf) > size:
        raise ProtocolError("more data than the announced size")
    return bytes(buf)


class ControlServer:
    """The daemon side. ``open()`` binds; ``serve(tg)`` accepts until cancelled."""

    def __init__(self, path: Path, on_upload: UploadHandler, on_status: StatusHandler, *,
                 max_upload_bytes: int = MAX_MISSION_BYTES, max_clients: int = 4,
                 io_timeout_s: float = 10.0, owner_uid: int | None = None,
                 owner_gid: int | None = None) -> None:
        self.path = Path(path)
        self._on_upload = on_upload
        self._on_status = on_status
        self.max_upload_bytes = max_upload_bytes
        self.max_clients = max_clients
        self.io_timeout_s = io_timeout_s
        self.owner_uid = os.getuid() if owner_uid is None else owner_uid
        self.owner_gid = os.getgid() if owner_gid is None else owner_gid
        self._sock: socket.socket | None = None
        self._clients = 0
        self.rejected_peers = 0
        self.requests = 0

    def open(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.exists() or self.path.is_symlink():
            st = self.path.lstat()
            if not stat.S_ISSOCK(st.st_mode):
                raise OSError(f"{self.path} exists and is not a socket")
            probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            try:
                probe.connect(str(self.path))
            except OSError:
                self.path.unlink()  # stale socket from a crashed daemon
            else:
                raise OSError(f"{self.path}: another daemon is listening")
            finally:
                probe.close()
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
        old = os.umask(0o117)  # the socket is never, even briefly, wider than 0660
        try:
            sock.bind(str(self.path))
        finally:
            os.umask(old)
        os.chmod(self.path, SOCKET_MODE)
        sock.listen(8)
        sock.setblocking(False)
        self._sock = sock
        log.info("control socket listening", extra={"path": str(self.path)})

    async def serve(self, tg: asyncio.TaskGroup) -> None:
        assert self._sock is not None, "open() first"
        loop = asyncio.get_running_loop()
        while True:
            conn, _ = await loop.sock_accept(self._sock)
            conn.setblocking(False)
            if self._clients >= self.max_clients:
                with contextlib.suppress(OSError):
                    conn.send(_answer(False, error="busy: too many control clients"))
                conn.close()
                continue
            self._clients += 1
            tg.create_task(self._handle(conn), name="control-client")

    async def _handle(self, conn: socket.socket) -> None:
        loop = asyncio.get_running_loop()
        try:
            peer = peer_credentials(conn)
            if not peer_allowed(peer, self.owner_uid, self.owner_gid):
                self.rejected_peers += 1
                log.warning("control connection refused", extra={
                    "peer_uid": peer.uid, "peer_gid": peer.gid, "peer_pid": peer.pid,
                    "peer_groups": list(peer.groups)})
                await loop.sock_sendall(conn, _answer(False, error="permission denied"))
                return
            try:
                reply = await asyncio.wait_for(self._request(loop, conn),
                                               timeout=self.io_timeout_s)
            except TimeoutError:
                reply = _answer(False, error="timed out waiting for the request")
            except ProtocolError as exc:
                reply = _answer(False, error=f"bad request: {exc}")
            await asyncio.wait_for(loop.sock_sendall(conn, reply), timeout=self.io_timeout_s)
        except (OSError, TimeoutError) as exc:
            log.info("control client dropped", extra={"error": str(exc) or type(exc).__name__})
        except Exception:
            log.exception("control request failed")
        finally:
            self._clients -= 1
            conn.close()

    async def _request(self, loop: asyncio.AbstractEventLoop, conn: socket.socket) -> bytes:
        buf = bytearray()
        line = await _read_line(loop, conn, buf)
        try:
            header = json.loads(line)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ProtocolError(f"header is not JSON ({exc})") from None
        if not isinstance(header, dict):
            raise ProtocolError("header must be a JSON object")
        self.requests += 1
        cmd = header.get("cmd")
        if cmd == "status":
            return _answer(True, status=self._on_status())
        if cmd != "upload":
            raise ProtocolError(f"unknown command {cmd!r} (expected status or upload)")
        size = header.get("size")
        if not isinstance(size, int) or isinstance(size, bool) or size < 0:
            raise ProtocolError("upload needs a non-negative integer 'size'")
        if size > self.max_upload_bytes:
            log.warning("upload rejected: too large", extra={"size": size})
            return _answer(False, result="rejected",
                           error=f"upload of {size} bytes exceeds the limit of "
                                 f"{self.max_upload_bytes} bytes")
        name = header.get("name", "upload")
        name = Path(str(name)).name or "upload"
        now = header.get("now", False) is True
        body = await _read_exactly(loop, conn, buf, size)
        try:
            text = body.decode("utf-8")
        except UnicodeDecodeError as exc:
            return _answer(False, result="rejected",
                           error=f"{name}: not UTF-8 text (byte {exc.start})")
        accepted, detail = await self._on_upload(text, f"upload:{name}", now)
        if accepted:
            return _answer(True, result="accepted", detail=detail)
        return _answer(False, result="rejected", error=detail)

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
            with contextlib.suppress(FileNotFoundError):
                self.path.unlink()


def _answer(ok: bool, **fields: Any) -> bytes:
    return (json.dumps({"ok": ok, **fields}, separators=(",", ":"), default=str) + "\n").encode()


# ------------------------------------------------------------------------ client


def request(path: Path, header: dict[str, Any], body: bytes = b"", *,
            timeout_s: float = 30.0) -> dict[str, Any]:
    """Blocking client: send a request, return the decoded answer."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout_s)
        s.connect(str(path))
        try:
            s.sendall(json.dumps(header).encode() + b"\n" + body)
            s.shutdown(socket.SHUT_WR)
        except (BrokenPipeError, ConnectionResetError):
            pass  # the daemon answered early (e.g. an oversize upload) and closed

        data = bytearray()
        while b"\n" not in data:
            chunk = s.recv(65536)
            if not chunk:
                break
            data += chunk
    line = bytes(data).partition(b"\n")[0]
    if not line:
        raise ProtocolError("no answer from the daemon")
    answer = json.loads(line)
    if not isinstance(answer, dict):
        raise ProtocolError("answer is not a JSON object")
    return answer


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("mission", type=Path, metavar="MISSION.yaml")
    parser.add_argument("--socket", type=Path, default=DEFAULT_SOCKET, metavar="PATH",
                        help=f"the daemon's control socket (default {DEFAULT_SOCKET})")
    parser.add_argument("--now", action="store_true",
                        help="swap at once, even mid-stage (default: at the next stage end)")
    parser.add_argument("--json", action="store_true",
                        help="print the answer as one JSON object on stdout, also when the "
                             "mission is invalid here (result: invalid, exit 2) or the daemon "
                             "cannot be reached (result: unreachable, exit 1)")


def run(args: argparse.Namespace) -> int:
    from emplan_mav.shell.missionfile import inline_tables, load_mission, read_mission_text

    path: Path = args.mission
    try:
        mission = load_mission(path)
        # a CSV table goes with the mission, inline: the daemon reads none of our files
        text = inline_tables(read_mission_text(path), mission)
    except MissionError as exc:
        if args.json:  # the same shape as the daemon's refusal, without asking it
            sys.stdout.write(json.dumps({"ok": False, "result": "invalid", "error": str(exc)})
                             + "\n")
        else:
            sys.stderr.write(f"emplan-mav upload: invalid mission: {exc}\n")
        return 2
    body = text.encode("utf-8")
    header = {"cmd": "upload", "name": path.name, "size": len(body), "now": bool(args.now)}
    try:
        answer = request(args.socket, header, body)
    except (OSError, ProtocolError, json.JSONDecodeError) as exc:
        if args.json:
            sys.stdout.write(json.dumps({"ok": False, "result": "unreachable",
                                         "error": f"{args.socket}: {exc}"}) + "\n")
        else:
            sys.stderr.write(f"emplan-mav upload: {args.socket}: {exc}\n")
        return 1
    if args.json:
        sys.stdout.write(json.dumps(answer) + "\n")
    elif answer.get("ok"):
        sys.stdout.write(f"accepted: {mission.name} ({answer.get('detail', '')})\n")
    else:
        sys.stdout.write(f"rejected: {answer.get('error', 'unknown reason')}\n")
    return 0 if answer.get("ok") else 3


__all__ = ["ControlServer", "PeerCred", "ProtocolError", "configure", "peer_allowed",
           "peer_credentials", "request", "run"]

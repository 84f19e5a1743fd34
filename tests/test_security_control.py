"""The control socket against hostile local clients (issue 9), in-process with real sockets.

Complements tests/test_daemon_control.py (mode 0660, SO_PEERCRED refusal of a stranger,
oversize uploads): the file mode itself stops a stranger at connect(); a member of the
owner group is let in; over-long headers, stalled and surplus clients are refused; YAML
cannot run code; and the cost of parsing a small hostile upload is bounded.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from control_helpers import daemon_in, serve_during, status_as

from emplan_mav.shell.control import ControlServer, request

REPO = Path(__file__).resolve().parents[1]
MISSION = REPO / "missions" / "agriculture.yaml"
ROOT = os.getuid() == 0


@pytest.fixture
def open_dir() -> Iterator[Path]:
    """A directory every user may traverse (pytest's tmp_path is 0700)."""
    d = Path(tempfile.mkdtemp(prefix="emplan-sec-"))
    d.chmod(0o755)
    yield d
    shutil.rmtree(d, ignore_errors=True)


@pytest.mark.skipif(not ROOT, reason="needs root to act as other users")
def test_file_mode_stops_a_stranger_and_admits_the_group(open_dir: Path) -> None:
    d = daemon_in(open_dir)
    server = ControlServer(open_dir / "c.sock", d.on_upload, d.status_dict)

    async def body() -> None:
        assert (server.path.stat().st_mode & 0o777) == 0o660
        stranger = await asyncio.to_thread(status_as, server.path, 65534, 65534)
        assert stranger == {"child_error": "PermissionError", "errno": 13}
        member = await asyncio.to_thread(status_as, server.path, 65534, os.getgid())
        assert member.get("ok") is True, member
        assert member["status"]["mission"] == "agriculture-survey"
        assert server.rejected_peers == 0  # the stranger never got as far as the daemon

    serve_during(server, body)


def _raw(path: Path, data: bytes, *, shut: bool = True, timeout_s: float = 10) -> bytes:
    with socket.socket(socket.AF_UNIX) as s:
        s.settimeout(timeout_s)
        s.connect(str(path))
        with contextlib.suppress(BrokenPipeError, ConnectionResetError):
            s.sendall(data)
            if shut:
                s.shutdown(socket.SHUT_WR)
        out = b""
        while b"\n" not in out:
            chunk = s.recv(65536)
            if not chunk:
                break
            out += chunk
    return out


def test_overlong_header_garbage_and_unknown_commands_are_refused(tmp_path: Path) -> None:
    d = daemon_in(tmp_path)
    server = ControlServer(tmp_path / "c.sock", d.on_upload, d.status_dict)

    async def body() -> None:
        for data, expect in ((b"{" + b" " * 10_000, "header longer than 4096"),
                             (b"\x00\xff\xfe garbage\n", "not JSON"),
                             (b"[1, 2]\n", "must be a JSON object"),
                             (b'{"cmd": "shell", "args": ["rm"]}\n', "unknown command"),
                             (b'{"cmd": "upload", "size": -5}\n', "non-negative integer"),
                             (b'{"cmd": "upload", "size": true}\n', "non-negative integer")):
            answer = json.loads(await asyncio.to_thread(_raw, server.path, data))
            assert answer["ok"] is False
            assert expect in answer["error"], (data[:30], answer)
        assert d._pending_swap is None

    serve_during(server, body)


def test_stalled_and_surplus_clients_are_dropped(tmp_path: Path) -> None:
    d = daemon_in(tmp_path)
    server = ControlServer(tmp_path / "c.sock", d.on_upload, d.status_dict,
                           io_timeout_s=0.5, max_clients=2)

    async def body() -> None:
        stalled = [socket.socket(socket.AF_UNIX) for _ in range(2)]
        try:
            for s in stalled:
                s.connect(str(server.path))
                s.sendall(b'{"cmd": "upload", "size": 100}\n' + b"x" * 10)  # then nothing
            await asyncio.sleep(0.1)
            busy = json.loads(await asyncio.to_thread(_raw, server.path,
                                                      b'{"cmd": "status"}\n'))
            assert busy == {"ok": False, "error": "busy: too many control clients"}
            t0 = time.monotonic()
            answers = [json.loads(await asyncio.to_thread(s.recv, 65536)) for s in stalled]
            assert all("timed out" in a["error"] for a in answers), answers
            assert time.monotonic() - t0 < 2.0
            ok = await asyncio.to_thread(request, server.path, {"cmd": "status"})
            assert ok["ok"] is True  # the slots were freed
        finally:
            for s in stalled:
                s.close()

    serve_during(server, body)


def test_yaml_cannot_run_code(tmp_path: Path) -> None:
    d = daemon_in(tmp_path)
    server = ControlServer(tmp_path / "c.sock", d.on_upload, d.status_dict)
    marker = tmp_path / "pwned"
    payloads = [
        f"!!python/object/apply:os.system ['touch {marker}']\n",
        MISSION.read_text().replace("name: agriculture-survey",
                                    f"name: !!python/object/apply:os.system "
                                    f"['touch {marker}']"),
        f"schema: 1\nname: !!python/name:os.system\nx: !!python/object/new:subprocess.Popen "
        f"[['touch', '{marker}']]\n",
    ]

    async def body() -> None:
        for text in payloads:
            body_b = text.encode()
            answer = await asyncio.to_thread(
                request, server.path, {"cmd": "upload", "name": "evil.yaml",
                                       "size": len(body_b)}, body_b)
            assert answer["ok"] is False
            assert "YAML tag" in answer["error"], answer
        assert not marker.exists()
        assert d._pending_swap is None
        assert d.mission.name == "agriculture-survey"

    serve_during(server, body)


def _alias_bomb(depth: int) -> str:
    lines = ['a0: &a0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    lines += [f"a{d}: &a{d} [" + ", ".join([f"*a{d - 1}"] * 9) + "]" for d in range(1, depth)]
    return "\n".join(lines) + "\nschema: 1\n"


_PARSE = ("import sys\nfrom emplan_mav.core.mission import MissionError, parse_mission\n"
          "try:\n    parse_mission(sys.stdin.read())\nexcept MissionError:\n    pass\n")


def test_alias_bomb_upload_is_rejected_quickly() -> None:
    text = _alias_bomb(9)
    assert len(text) < 600
    env = {**os.environ, "PYTHONPATH": f"{REPO}:{REPO / '.devpath'}"}
    try:
        subprocess.run([sys.executable, "-c", _PARSE], input=text.encode(), env=env,
                       timeout=3.0, check=True)
    except subprocess.TimeoutExpired:
        pytest.fail("parsing a 514-byte alias bomb took more than 3 s")

"""The control socket: mode 0660, peer credentials, size limit, uploads validated."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import shutil
import stat
import tempfile
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import pytest

from emplan_mav.shell import control
from emplan_mav.shell.config import DaemonConfig
from emplan_mav.shell.control import ControlServer, PeerCred, peer_allowed, request
from emplan_mav.shell.daemon import Daemon
from emplan_mav.shell.missionfile import load_mission, read_mission_text

REPO = Path(__file__).resolve().parents[1]
MISSION = REPO / "missions" / "agriculture.yaml"


def _daemon(tmp_path: Path) -> Daemon:
    cfg = DaemonConfig(connection="udpin:127.0.0.1:0", mission=MISSION, state_dir=tmp_path,
                       control_socket=tmp_path / "c.sock")
    return Daemon(cfg, load_mission(MISSION), read_mission_text(MISSION))


def _with_server(server: ControlServer,
                 body: Callable[[], Awaitable[None]]) -> None:
    async def main() -> None:
        server.open()
        try:
            async with asyncio.TaskGroup() as tg:
                serving = tg.create_task(server.serve(tg))
                try:
                    await body()
                finally:
                    serving.cancel()
        finally:
            server.close()

    asyncio.run(main())


def _upload(path: Path, text: str, now: bool = False, size: int | None = None
            ) -> dict[str, Any]:
    body = text.encode()
    header = {"cmd": "upload", "name": "m.yaml", "size": len(body) if size is None else size,
              "now": now}
    return request(path, header, body, timeout_s=10)


def test_socket_mode_and_status(tmp_path: Path) -> None:
    d = _daemon(tmp_path)
    server = ControlServer(tmp_path / "c.sock", d.on_upload, d.status_dict)

    async def body() -> None:
        mode = stat.S_IMODE(os.stat(server.path).st_mode)
        assert mode == 0o660
        answer = await asyncio.to_thread(request, server.path, {"cmd": "status"})
        assert answer["ok"]
        assert answer["status"]["mission"] == "agriculture-survey"
        bad = await asyncio.to_thread(request, server.path, {"cmd": "reboot"})
        assert not bad["ok"]
        assert "unknown command" in bad["error"]

    _with_server(server, body)
    assert not server.path.exists()  # removed on close


def test_invalid_upload_rejected_old_mission_stays(tmp_path: Path) -> None:
    d = _daemon(tmp_path)
    server = ControlServer(tmp_path / "c.sock", d.on_upload, d.status_dict)
    good = MISSION.read_text()
    broken = good.replace("cutoff_v: 13.2", "cutof_v: 13.2")

    async def body() -> None:
        a = await asyncio.to_thread(_upload, server.path, broken)
        assert not a["ok"]
        assert a["result"] == "rejected"
        assert "cutof_v" in a["error"]
        assert "did you mean" in a["error"]
        assert ":" in a["error"].split(" ")[0]  # file:line:col
        assert d.engine.mission.name == "agriculture-survey"
        assert d._pending_swap is None
        renamed = good.replace("name: agriculture-survey", "name: agriculture-2")
        b = await asyncio.to_thread(_upload, server.path, renamed)
        assert b["ok"], b
        assert b["result"] == "accepted"
        assert d._pending_swap is not None
        assert d._pending_swap[0].name == "agriculture-2"
        assert d.engine.mission.name == "agriculture-survey"  # swapped at a safe point

    _with_server(server, body)


def test_oversize_upload_rejected_before_reading(tmp_path: Path) -> None:
    d = _daemon(tmp_path)
    server = ControlServer(tmp_path / "c.sock", d.on_upload, d.status_dict,
                           max_upload_bytes=10_000)
    text = MISSION.read_text() + "#" * 20_000 + "\n"

    async def body() -> None:
        a = await asyncio.to_thread(_upload, server.path, text)
        assert not a["ok"]
        assert "exceeds the limit" in a["error"]
        lying = await asyncio.to_thread(_upload, server.path, text, False, 100)
        assert not lying["ok"]  # more bytes than announced
        assert d._pending_swap is None

    _with_server(server, body)


def test_peer_allowed_rule() -> None:
    assert peer_allowed(PeerCred(1, 0, 0), 1000, 1000)  # root
    assert peer_allowed(PeerCred(1, 1000, 5), 1000, 1000)  # owner
    assert peer_allowed(PeerCred(1, 2000, 1000), 1000, 1000)  # owner group
    assert not peer_allowed(PeerCred(1, 2000, 2000), 1000, 1000)


def _status_as_nobody(path: Path) -> dict[str, Any]:
    """Fork, drop to uid/gid 65534 (nobody), ask for status; the answer comes by a pipe."""
    import socket

    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # child: no Python-level cleanup, just syscalls
        try:
            os.setgroups([])
            os.setgid(65534)
            os.setuid(65534)
            s = socket.socket(socket.AF_UNIX)
            s.settimeout(10)
            s.connect(str(path))
            with contextlib.suppress(BrokenPipeError):  # refused at accept: answer waits
                s.sendall(b'{"cmd": "status"}\n')
            os.write(w, s.recv(65536))
        except BaseException as exc:
            os.write(w, json.dumps({"child_error": repr(exc)}).encode())
        finally:
            os._exit(0)
    os.close(w)
    with os.fdopen(r, "rb") as f:
        data = f.read()
    os.waitpid(pid, 0)
    result: dict[str, Any] = json.loads(data)
    return result


def test_peer_credentials_checked(tmp_path: Path) -> None:
    d = _daemon(tmp_path)
    if os.getuid() == 0:
        # root may always talk: check a real unprivileged peer (nobody), with the file mode
        # opened up so that only SO_PEERCRED stands in the way
        open_dir = Path(tempfile.mkdtemp(prefix="emplan-ctl-"))
        open_dir.chmod(0o755)
        server = ControlServer(open_dir / "c.sock", d.on_upload, d.status_dict)
    else:  # pretend the socket belongs to someone else: we are then a stranger
        server = ControlServer(tmp_path / "c.sock", d.on_upload, d.status_dict,
                               owner_uid=os.getuid() + 1, owner_gid=os.getgid() + 1)

    async def body() -> None:
        if os.getuid() == 0:
            os.chmod(server.path, 0o666)
            answer = await asyncio.to_thread(_status_as_nobody, server.path)
        else:
            answer = await asyncio.to_thread(request, server.path, {"cmd": "status"})
        assert answer == {"ok": False, "error": "permission denied"}
        assert server.rejected_peers == 1

    try:
        _with_server(server, body)
    finally:
        if os.getuid() == 0:
            shutil.rmtree(server.path.parent, ignore_errors=True)


def _client(argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    control.configure(parser)
    return control.run(parser.parse_args(argv))


def test_upload_client_exit_codes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text(MISSION.read_text().replace("schema: 1", "schema: 7"))
    assert _client([str(bad), "--socket", str(tmp_path / "none.sock")]) == 2
    assert "unsupported schema" in capsys.readouterr().err
    # valid, but no daemon listening
    assert _client([str(MISSION), "--socket", str(tmp_path / "none.sock")]) == 1
    assert "none.sock" in capsys.readouterr().err


def test_upload_client_against_a_server(tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    d = _daemon(tmp_path)
    server = ControlServer(tmp_path / "c.sock", d.on_upload, d.status_dict)
    other = tmp_path / "m2.yaml"
    other.write_text(MISSION.read_text().replace("name: agriculture-survey", "name: other"))

    async def body() -> None:
        code = await asyncio.to_thread(_client, [str(other), "--socket", str(server.path),
                                                 "--now"])
        assert code == 0

    _with_server(server, body)
    assert "accepted: other" in capsys.readouterr().out
    assert d._pending_swap is not None


@pytest.mark.parametrize("existing", ["file", "stale"])
def test_open_refuses_a_non_socket_and_replaces_a_stale_one(tmp_path: Path,
                                                           existing: str) -> None:
    import socket

    path = tmp_path / "c.sock"
    if existing == "file":
        path.write_text("x")
    else:
        s = socket.socket(socket.AF_UNIX)
        s.bind(str(path))
        s.close()  # bound, never listening: what a crashed daemon leaves
    d = _daemon(tmp_path)
    server = ControlServer(path, d.on_upload, d.status_dict)
    if existing == "file":
        with pytest.raises(OSError, match="not a socket"):
            server.open()
    else:
        server.open()
        server.close()

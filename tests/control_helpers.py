"""Helpers shared by the control-socket tests (test_daemon_control, test_security_control)."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import socket
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

from emplan_mav.shell.config import DaemonConfig
from emplan_mav.shell.control import ControlServer
from emplan_mav.shell.daemon import Daemon
from emplan_mav.shell.missionfile import load_mission, read_mission_text

REPO = Path(__file__).resolve().parents[1]
MISSION = REPO / "missions" / "agriculture.yaml"


def daemon_in(state: Path) -> Daemon:
    """A daemon on the agriculture mission with its state (and socket path) in ``state``."""
    cfg = DaemonConfig(connection="udpin:127.0.0.1:0", mission=MISSION, state_dir=state,
                       control_socket=state / "c.sock")
    return Daemon(cfg, load_mission(MISSION), read_mission_text(MISSION))


def serve_during(server: ControlServer, body: Callable[[], Awaitable[None]]) -> None:
    """Open ``server``, serve it in a task group while ``body`` runs, then close it."""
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


def status_as(path: Path, uid: int, gid: int, groups: tuple[int, ...] = ()
              ) -> dict[str, Any]:
    """Fork, become uid/gid (with supplementary ``groups``), ask for status; the outcome
    comes back through a pipe."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # child: plain syscalls, then _exit
        try:
            os.setgroups(list(groups))
            os.setgid(gid)
            os.setuid(uid)
            s = socket.socket(socket.AF_UNIX)
            s.settimeout(10)
            s.connect(str(path))
            with contextlib.suppress(BrokenPipeError):  # refused at accept: answer waits
                s.sendall(b'{"cmd": "status"}\n')
            s.shutdown(socket.SHUT_WR)
            os.write(w, s.recv(1 << 20).partition(b"\n")[0])
        except BaseException as exc:
            os.write(w, json.dumps({"child_error": type(exc).__name__,
                                    "errno": getattr(exc, "errno", None)}).encode())
        finally:
            os._exit(0)
    os.close(w)
    with os.fdopen(r, "rb") as f:
        data = f.read()
    os.waitpid(pid, 0)
    out: dict[str, Any] = json.loads(data)
    return out

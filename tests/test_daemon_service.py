"""systemd notify over a real AF_UNIX datagram socket."""

from __future__ import annotations

import os
import socket
from pathlib import Path

from emplan_mav.shell.service import Notifier


def _recv(sock: socket.socket) -> dict[str, str]:
    data = sock.recv(4096).decode()
    return dict(line.split("=", 1) for line in data.split("\n"))


def test_notify_sends_ready_status_watchdog(tmp_path: Path) -> None:
    path = tmp_path / "notify.sock"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as server:
        server.bind(str(path))
        server.settimeout(2.0)
        n = Notifier({"NOTIFY_SOCKET": str(path), "WATCHDOG_USEC": "4000000",
                      "WATCHDOG_PID": str(os.getpid())})
        assert n.enabled
        assert n.watchdog_interval_s == 4.0
        assert n.ready("link up\nmission x")
        assert _recv(server) == {"READY": "1", "STATUS": "link up mission x"}
        assert n.watchdog()
        assert _recv(server) == {"WATCHDOG": "1"}
        assert n.status("flying")
        assert _recv(server) == {"STATUS": "flying"}
        n.close()


def test_abstract_socket() -> None:
    name = f"emplan-test-{os.getpid()}"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as server:
        server.bind("\0" + name)
        server.settimeout(2.0)
        n = Notifier({"NOTIFY_SOCKET": "@" + name})
        assert n.stopping()
        assert _recv(server) == {"STOPPING": "1"}
        n.close()


def test_unset_is_a_noop_and_foreign_watchdog_pid_ignored(tmp_path: Path) -> None:
    n = Notifier({})
    assert not n.enabled
    assert not n.ready()
    assert n.watchdog_interval_s is None
    other = Notifier({"NOTIFY_SOCKET": str(tmp_path / "x"), "WATCHDOG_USEC": "1000",
                      "WATCHDOG_PID": str(os.getpid() + 1)})
    assert other.watchdog_interval_s is None
    assert not other.ready()  # nobody listens: reported, not raised
    assert other.failed == 1

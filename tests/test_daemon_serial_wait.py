"""A serial device that is not there at boot (a USB adapter, a flight controller still
starting) is waited for, with the service ready and its watchdog fed, not a crash loop that
exhausts systemd's StartLimitBurst (#31). The device here is a pseudo-terminal that appears
under the configured path a while after the daemon started."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
MISSION = REPO / "missions" / "agriculture.yaml"


def _start(tmp_path: Path, device: Path) -> tuple[subprocess.Popen[str], socket.socket]:
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(str(tmp_path / "notify.sock"))
    notify.settimeout(30)
    env = dict(os.environ, NOTIFY_SOCKET=str(tmp_path / "notify.sock"), WATCHDOG_USEC="2000000",
               PYTHONUNBUFFERED="1")
    daemon = subprocess.Popen(
        [sys.executable, "-m", "emplan_mav", "run", "--connection",
         f"serial:{device}:115200", "--mission", str(MISSION), "--state-dir",
         str(tmp_path / "state"), "--socket", str(tmp_path / "c.sock")],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    return daemon, notify


def _notes(notify: socket.socket, until: str, timeout_s: float = 30.0) -> list[str]:
    seen: list[str] = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        seen.append(notify.recv(4096).decode())
        if until in seen[-1]:
            return seen
    pytest.fail(f"no {until!r} in {seen}")


def test_a_missing_serial_device_is_waited_for_until_it_appears(tmp_path: Path) -> None:
    pytest.importorskip("serial")
    device = tmp_path / "ttyFC0"
    daemon, notify = _start(tmp_path, device)
    master = slave = -1
    try:
        seen = _notes(notify, "WATCHDOG=1")
        assert any("READY=1" in n and f"waiting for {device}" in n for n in seen), seen
        assert daemon.poll() is None  # waiting, not failed
        master, slave = os.openpty()
        device.symlink_to(os.ttyname(slave))
        seen = _notes(notify, "waiting for the vehicle")  # the link is open
        assert daemon.poll() is None
    finally:
        daemon.send_signal(signal.SIGTERM)
        out, _ = daemon.communicate(timeout=30)
        notify.close()
        for fd in (master, slave):
            if fd >= 0:
                os.close(fd)
    assert daemon.returncode == 0, out
    assert "waiting for the serial device" in out
    assert "daemon started" in out


def test_sigterm_ends_the_wait_for_a_serial_device(tmp_path: Path) -> None:
    pytest.importorskip("serial")
    daemon, notify = _start(tmp_path, tmp_path / "ttyNONE")
    try:
        _notes(notify, "READY=1")
        daemon.send_signal(signal.SIGTERM)
        out, _ = daemon.communicate(timeout=20)
    finally:
        notify.close()
    assert daemon.returncode == 0, out
    assert "stopped while waiting for the serial device" in out
    assert "daemon started" not in out

"""The board's install (docs/install-pi.md): a fresh venv with the project and its `serial`
extra from the lock, no JSBSim, and the unit's ExecStart line started as written.

The unit runs ``/opt/emplan-mav/bin/emplan-mav run --config /etc/emplan-mav/config.yaml``;
here the venv and the config live in a temporary folder, and the two paths of the line are
rewritten to them, nothing else. systemd's readiness protocol is played by a datagram socket
in NOTIFY_SOCKET, as systemd does for a ``Type=notify`` unit.
"""

from __future__ import annotations

import os
import shlex
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from emplan_mav.shell.control import request

REPO = Path(__file__).resolve().parents[1]
UNIT = REPO / "systemd" / "emplan-mav.service"


def _exec_start() -> list[str]:
    [line] = [ln for ln in UNIT.read_text().splitlines() if ln.startswith("ExecStart=")]
    return shlex.split(line.partition("=")[2])


@pytest.fixture(scope="module")
def board_venv(tmp_path_factory: pytest.TempPathFactory) -> Path:
    venv = tmp_path_factory.mktemp("opt") / "emplan-mav"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    r = subprocess.run([str(venv / "bin" / "pip"), "install", "--quiet", "-c",
                        str(REPO / "constraints.txt"), f"{REPO}[serial]"],
                       capture_output=True, text=True, timeout=900, check=False)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    return venv


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_the_boards_install_has_no_simulator_and_the_unit_starts(board_venv: Path,
                                                                tmp_path: Path) -> None:
    py = board_venv / "bin" / "python"
    cli = board_venv / "bin" / "emplan-mav"
    # the board's set: the daemon's dependencies and pyserial, not JSBSim
    assert subprocess.run([str(py), "-c", "import serial, numpy, scipy, clarabel"],
                          check=False).returncode == 0
    assert subprocess.run([str(py), "-c", "import jsbsim"], capture_output=True,
                          check=False).returncode != 0
    r = subprocess.run([str(cli), "check", str(REPO / "missions" / "agriculture.yaml")],
                       capture_output=True, text=True, timeout=120, check=False)
    assert r.returncode == 0, r.stdout + r.stderr
    r = subprocess.run([str(cli), "sitl"], capture_output=True, text=True, timeout=120,
                       check=False)
    assert r.returncode == 2
    assert "'.[sim]'" in r.stderr

    # the config of docs/install-pi.md step 2, its paths in the temporary folder
    state = tmp_path / "state"
    config = tmp_path / "config.yaml"
    text = (REPO / "systemd" / "emplan-mav.yaml").read_text()
    for old, new in (("/etc/emplan-mav/mission.yaml",
                      str(REPO / "missions" / "agriculture.yaml")),
                     ("/run/emplan-mav/control.sock", str(tmp_path / "control.sock")),
                     ("/var/lib/emplan-mav/flight.tlog", str(state / "flight.tlog")),
                     ("/var/lib/emplan-mav", str(state))):
        assert old in text, old
        text = text.replace(old, new)
    config.write_text(text)
    argv = _exec_start()
    assert argv[0] == "/opt/emplan-mav/bin/emplan-mav"
    assert argv[argv.index("--config") + 1] == "/etc/emplan-mav/config.yaml"
    argv[0] = str(cli)
    argv[argv.index("--config") + 1] = str(config)

    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(str(tmp_path / "notify.sock"))
    notify.settimeout(60)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH",)}
    env["NOTIFY_SOCKET"] = str(tmp_path / "notify.sock")
    daemon = subprocess.Popen(argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                              text=True)
    try:
        messages = []
        while not any("READY=1" in m for m in messages):
            messages.append(notify.recv(4096).decode())
        assert any("waiting for the vehicle" in m for m in messages), messages
        status = request(tmp_path / "control.sock", {"cmd": "status"}, timeout_s=10)
        assert status["ok"] is True, status
    finally:
        daemon.send_signal(signal.SIGTERM)
        out, _ = daemon.communicate(timeout=30)
        notify.close()
    assert daemon.returncode == 0, out[-3000:]
    assert "daemon started" in out

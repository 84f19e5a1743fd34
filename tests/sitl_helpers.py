"""The pieces shared by the tests that run the SITL and the daemon as real processes
(test_daemon_sitl, test_faults_sitl): the child environment, the SITL entry point, and a
base for a run that talks to the daemon over its control socket and reads its tlog."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from emplan_mav.shell.control import request
from emplan_mav.shell.link.codec import Codec, Message
from emplan_mav.shell.link.tlog import iter_frames

REPO = Path(__file__).resolve().parents[1]
#: the environment of the child processes: the checkout and its emplan_sim link first
ENV = {**os.environ, "PYTHONPATH": f"{REPO}:{REPO / '.devpath'}"}
#: ``python -c SITL ARGS...`` runs ``emplan-mav sitl`` from the checkout
SITL = ("import argparse, sys\nfrom emplan_sim import cli\np = argparse.ArgumentParser()\n"
        "cli.configure(p)\nsys.exit(cli.run(p.parse_args(sys.argv[1:])))\n")


def stop(*procs: subprocess.Popen[bytes] | None) -> None:
    """SIGTERM each process still running, SIGKILL it after 10 s."""
    for p in procs:
        if p is not None and p.poll() is None:
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


@dataclass
class DaemonRun:
    """A daemon (state in ``root/state``) and the SITL it flies, seen from the outside."""

    root: Path
    port: int
    sitl: subprocess.Popen[bytes] | None = None
    daemon: subprocess.Popen[bytes] | None = None

    @property
    def socket(self) -> Path:
        return self.root / "state" / "control.sock"

    @property
    def tlog(self) -> Path:
        return self.root / "state" / "flight.tlog"

    def log(self) -> str:
        return (self.root / "daemon.log").read_text(errors="replace")

    def check_alive(self) -> None:
        assert self.daemon is not None
        assert self.daemon.poll() is None, self.log()

    def status(self) -> dict[str, Any]:
        answer = request(self.socket, {"cmd": "status"}, timeout_s=10)
        assert answer["ok"], answer
        st: dict[str, Any] = answer["status"]
        return st

    def wait(self, pred: Callable[[dict[str, Any]], bool], timeout_s: float, what: str,
             poll_s: float = 0.2) -> dict[str, Any]:
        """The first status that satisfies ``pred``; fail after ``timeout_s`` wall seconds."""
        deadline = time.monotonic() + timeout_s
        last: dict[str, Any] = {}
        while time.monotonic() < deadline:
            self.check_alive()
            try:
                last = self.status()
            except (OSError, ValueError):
                time.sleep(poll_s)
                continue
            if pred(last):
                return last
            time.sleep(poll_s)
        pytest.fail(f"timed out waiting for {what}; last status: {last}\n{self.log()}")

    def frames(self) -> list[tuple[float, Message]]:
        """(wall time, message) of every frame in the daemon's tlog, sent or received."""
        out: list[tuple[float, Message]] = []
        codec = Codec(datagram=True)  # each tlog entry is one whole frame
        for t, frame in iter_frames(self.tlog):
            out.extend((t, m) for m in codec.feed(frame))
        return out

    def messages(self) -> list[Message]:
        return [m for _, m in self.frames()]

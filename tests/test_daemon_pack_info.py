"""The daemon asking a smart battery for its capacity: a refusal ends the asking, a
"not now" does not, and a reboot starts it afresh (no sockets: the link is not open, so
frames go nowhere; the flight over MAVLink is in test_sim_end_to_end).

docs/ardupilot.md row: "SMART_BATTERY_INFO on request" (mainline's FAILED)."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from mission_helpers import trusting_a_smart_battery

from emplan_mav.shell.config import DaemonConfig
from emplan_mav.shell.daemon import CMD_REQUEST_MESSAGE, PACK_INFO_REQUESTS, Daemon
from emplan_mav.shell.link.decode import CommandAck, VehicleRebooted
from emplan_mav.shell.missionfile import load_mission, read_mission_text

NO_GAUGE = "the vehicle has no smart battery report"


def _daemon(tmp_path: Path) -> Daemon:
    path = trusting_a_smart_battery(tmp_path / "smart.yaml")
    cfg = DaemonConfig(connection="udpin:127.0.0.1:0", mission=path, state_dir=tmp_path,
                       control_socket=tmp_path / "c.sock")
    d = Daemon(cfg, load_mission(path), read_mission_text(path))
    d.link_up = True
    return d


def _ask_again(d: Daemon) -> None:
    d._pack_info_asked_s = -math.inf  # the retry interval has passed
    d._request_pack_info()


@pytest.mark.parametrize(("result", "asks_again"), [
    (1, True),   # TEMPORARILY_REJECTED
    (5, True),   # IN_PROGRESS
    (6, True),   # CANCELLED
    (2, False),  # DENIED
    (3, False),  # UNSUPPORTED
    (4, False),  # FAILED
])
def test_only_a_refusal_ends_the_asking(tmp_path: Path, caplog: pytest.LogCaptureFixture,
                                        result: int, asks_again: bool) -> None:
    d = _daemon(tmp_path)
    d._request_pack_info()
    assert d._pack_info_requests == 1
    with caplog.at_level("WARNING"):
        d._dispatch(CommandAck(1.0, CMD_REQUEST_MESSAGE, result, 1, 1), 0.0)
    _ask_again(d)
    assert d._pack_info_requests == (2 if asks_again else 1)
    assert (NO_GAUGE in caplog.text) is not asks_again


def test_the_asking_stops_after_its_budget_and_a_reboot_renews_it(tmp_path: Path) -> None:
    d = _daemon(tmp_path)
    for _ in range(PACK_INFO_REQUESTS + 2):
        _ask_again(d)
    assert d._pack_info_requests == PACK_INFO_REQUESTS
    d._dispatch(CommandAck(1.0, CMD_REQUEST_MESSAGE, 4, 1, 1), 0.0)  # refused
    d._dispatch(VehicleRebooted(0.5, 300.0), 0.0)
    _ask_again(d)
    assert d._pack_info_requests == 1

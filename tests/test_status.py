"""``emplan-mav status``: the one-screen summary (docs/status.md), before take-off and
against a running daemon's control socket. The flight itself is in test_daemon_sitl."""

from __future__ import annotations

import argparse
import asyncio
import json
from pathlib import Path

import pytest
from control_helpers import daemon_in, serve_during

from emplan_mav.shell import status
from emplan_mav.shell.control import ControlServer
from emplan_mav.shell.daemon import SEV_WARNING


def test_before_take_off_the_margin_is_unknown_not_healthy(tmp_path: Path) -> None:
    """Nothing is predicted before the mission starts: status said margin 61 Wh with 0 Wh
    to the end; it says unknown."""
    d = daemon_in(tmp_path)
    st = d.status_dict()
    assert st["margin_known"] is False
    text = status.render(st)
    assert "margin unknown" in text
    assert "not started" in text
    assert "link DOWN (not commanding)" in text
    assert "warnings  none" in text


def test_warnings_and_the_cli_against_a_control_socket(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    d = daemon_in(tmp_path)
    d.statustext("plan infeasible: cutting the survey", SEV_WARNING)
    d.statustext("stage survey -> landing")  # INFO: not a warning
    server = ControlServer(tmp_path / "c.sock", d.on_upload, d.status_dict)
    args = argparse.Namespace(socket=server.path, json=False, watch=None)
    as_json = argparse.Namespace(socket=server.path, json=True, watch=None)
    codes: list[int] = []

    async def body() -> None:
        codes.append(await asyncio.to_thread(status.run, args))
        codes.append(await asyncio.to_thread(status.run, as_json))

    serve_during(server, body)
    assert codes == [0, 0]
    out = capsys.readouterr().out
    text, raw = out.rsplit("\n", 2)[0], out.strip().splitlines()[-1]
    assert "mission   agriculture-survey" in text
    assert "plan infeasible: cutting the survey" in text
    assert "stage survey -> landing" not in text
    assert json.loads(raw)["warnings"][0]["text"] == "plan infeasible: cutting the survey"


def test_no_daemon_is_an_error_naming_the_socket(tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    args = argparse.Namespace(socket=tmp_path / "none.sock", json=False, watch=None)
    assert status.run(args) == 1
    assert "none.sock" in capsys.readouterr().err

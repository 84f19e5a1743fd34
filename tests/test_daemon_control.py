"""The control socket: mode 0660, peer credentials, size limit, uploads validated."""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import shutil
import stat
import tempfile
from pathlib import Path
from typing import Any

import pytest
from control_helpers import daemon_in, serve_during, status_as

from emplan_mav.shell import control
from emplan_mav.shell.control import ControlServer, PeerCred, peer_allowed, request
from emplan_mav.shell.missionfile import inline_tables, load_mission

REPO = Path(__file__).resolve().parents[1]
MISSION = REPO / "missions" / "agriculture.yaml"


def _upload(path: Path, text: str, now: bool = False, size: int | None = None
            ) -> dict[str, Any]:
    body = text.encode()
    header = {"cmd": "upload", "name": "m.yaml", "size": len(body) if size is None else size,
              "now": now}
    return request(path, header, body, timeout_s=10)


def test_socket_mode_and_status(tmp_path: Path) -> None:
    d = daemon_in(tmp_path)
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

    serve_during(server, body)
    assert not server.path.exists()  # removed on close


def test_invalid_upload_rejected_old_mission_stays(tmp_path: Path) -> None:
    d = daemon_in(tmp_path)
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
        # no mission is flying: swapped in at once, as the answer says (issue 31)
        assert "at once" in b["detail"]
        assert d._pending_swap is None
        assert d.engine.mission.name == "agriculture-2"
        assert d.status_dict()["mission"] == "agriculture-2"

    serve_during(server, body)


def test_oversize_upload_rejected_before_reading(tmp_path: Path) -> None:
    d = daemon_in(tmp_path)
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

    serve_during(server, body)


def test_peer_allowed_rule() -> None:
    assert peer_allowed(PeerCred(1, 0, 0), 1000, 1000)  # root
    assert peer_allowed(PeerCred(1, 1000, 5), 1000, 1000)  # owner
    assert peer_allowed(PeerCred(1, 2000, 1000), 1000, 1000)  # owner group
    assert not peer_allowed(PeerCred(1, 2000, 2000), 1000, 1000)
    # an operator added to the group (usermod -aG): a supplementary group
    assert peer_allowed(PeerCred(1, 2000, 2000, (27, 1000)), 1000, 1000)
    assert not peer_allowed(PeerCred(1, 2000, 2000, (27, 999)), 1000, 1000)


@pytest.mark.skipif(os.getuid() != 0, reason="needs root to become another user")
def test_a_member_of_the_owner_group_by_usermod_aG_may_talk(tmp_path: Path) -> None:
    """A real unprivileged peer (nobody) whose primary group is its own: with the owner
    group among its supplementary groups (SO_PEERGROUPS) it is answered, without it it is
    refused. The file mode is opened up so that only the peer check stands in the way."""
    d = daemon_in(tmp_path)
    open_dir = Path(tempfile.mkdtemp(prefix="emplan-ctl-"))
    open_dir.chmod(0o755)
    owner_gid = 4242
    server = ControlServer(open_dir / "c.sock", d.on_upload, d.status_dict,
                           owner_uid=4000, owner_gid=owner_gid)

    async def body() -> None:
        os.chmod(server.path, 0o666)
        member = await asyncio.to_thread(status_as, server.path, 65534, 65534,
                                         (100, owner_gid))
        assert member["ok"], member
        assert member["status"]["mission"] == "agriculture-survey"
        stranger = await asyncio.to_thread(status_as, server.path, 65534, 65534, (100,))
        assert stranger == {"ok": False, "error": "permission denied"}
        assert server.rejected_peers == 1

    try:
        serve_during(server, body)
    finally:
        shutil.rmtree(open_dir, ignore_errors=True)


def test_peer_credentials_checked(tmp_path: Path) -> None:
    d = daemon_in(tmp_path)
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
            answer = await asyncio.to_thread(status_as, server.path, 65534, 65534)
        else:
            answer = await asyncio.to_thread(request, server.path, {"cmd": "status"})
        assert answer == {"ok": False, "error": "permission denied"}
        assert server.rejected_peers == 1

    try:
        serve_during(server, body)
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
    # --json: one JSON object on stdout whatever happened (issue 31)
    assert _client([str(bad), "--json", "--socket", str(tmp_path / "none.sock")]) == 2
    out = capsys.readouterr()
    assert json.loads(out.out) == {
        "ok": False, "result": "invalid",
        "error": f"{bad}:4:9: schema: unsupported schema 7 (this build reads schema 1)"}
    assert out.err == ""
    assert _client([str(MISSION), "--json", "--socket", str(tmp_path / "none.sock")]) == 1
    doc = json.loads(capsys.readouterr().out)
    assert (doc["ok"], doc["result"]) == (False, "unreachable")
    assert "none.sock" in doc["error"]


def test_upload_client_against_a_server(tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    d = daemon_in(tmp_path)
    server = ControlServer(tmp_path / "c.sock", d.on_upload, d.status_dict)
    other = tmp_path / "m2.yaml"
    other.write_text(MISSION.read_text().replace("name: agriculture-survey", "name: other"))

    async def body() -> None:
        code = await asyncio.to_thread(_client, [str(other), "--socket", str(server.path),
                                                 "--now"])
        assert code == 0

    serve_during(server, body)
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
    d = daemon_in(tmp_path)
    server = ControlServer(path, d.on_upload, d.status_dict)
    if existing == "file":
        with pytest.raises(OSError, match="not a socket"):
            server.open()
    else:
        server.open()
        server.close()


CSV_TABLE = "    powprofiler_csv: tables/cam.csv\n"
INLINE_TABLE = "    axes: [[2, 4, 6, 8, 10]]\n    power_w: [4.80, 5.90, 7.10, 8.40, 9.80]\n"


def _csv_mission(where: Path) -> Path:
    """agriculture.yaml renamed 'csv-table', its power table in ``where/tables/cam.csv``."""
    (where / "tables").mkdir(parents=True)
    (where / "tables" / "cam.csv").write_text("2,4.8\n4,5.9\n6,7.1\n8,8.4\n10,9.8\n")
    text = MISSION.read_text()
    assert INLINE_TABLE in text
    path = where / "m.yaml"
    path.write_text(text.replace(INLINE_TABLE, CSV_TABLE).replace(
        "name: agriculture-survey", "name: csv-table"))
    return path


def test_upload_sends_a_csv_power_table_inline(tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    """The daemon's mission is in missions/, which has no tables/cam.csv: the table goes
    inline in the uploaded text, which the daemon keeps and parses without our files."""
    d = daemon_in(tmp_path / "state")
    server = ControlServer(tmp_path / "c.sock", d.on_upload, d.status_dict)
    path = _csv_mission(tmp_path / "ops")

    async def body() -> None:
        raw = await asyncio.to_thread(_upload, server.path, path.read_text())
        assert not raw["ok"]
        # the error says where the daemon looked (beside its configured mission)
        assert raw["error"].endswith(
            "payload.power_table.powprofiler_csv: cannot read 'tables/cam.csv' (looked for "
            f"{(REPO / 'missions' / 'tables' / 'cam.csv')}): No such file or directory"), raw
        code = await asyncio.to_thread(_client, [str(path), "--socket", str(server.path)])
        assert code == 0

    serve_during(server, body)
    assert "accepted: csv-table" in capsys.readouterr().out
    assert d.engine.mission.name == "csv-table"
    assert d.engine.mission.payload.power_table == load_mission(path).payload.power_table
    assert "powprofiler_csv:" not in d.mission_text
    assert "# inlined from tables/cam.csv by emplan-mav upload" in d.mission_text


def test_a_flow_style_csv_table_is_inlined_in_flow_style(tmp_path: Path) -> None:
    path = _csv_mission(tmp_path)
    text = path.read_text()
    block = "  power_table:\n    parameters: [detector.fps]\n" + CSV_TABLE
    assert block in text
    path.write_text(text.replace(block, "  power_table: {parameters: [detector.fps], "
                                        "powprofiler_csv: tables/cam.csv}\n"))
    out = inline_tables(path.read_text(), load_mission(path))
    assert ("  power_table: {parameters: [detector.fps], axes: [[2.0, 4.0, 6.0, 8.0, 10.0]], "
            "power_w: [4.8, 5.9, 7.1, 8.4, 9.8]}\n") in out
    assert inline_tables(MISSION.read_text(), load_mission(MISSION)) == MISSION.read_text()

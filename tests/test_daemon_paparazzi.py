"""The daemon's ``autopilot: paparazzi`` profile against the Paparazzi module's models
(``sim/paparazzi_params``, ``sim/paparazzi_blocks``) behind real MAVLink bytes in
Paparazzi's dialect over loopback UDP (``tests/ppz_peer.py``).

docs/paparazzi.md rows: "PARAM_SET" (confirmed by the value read back, else silence),
"The lookup" (alpha never written), "SCRIPT_ITEM" and "SCRIPT_CURRENT" (a stage change
confirmed through SCRIPT_CURRENT), "Not on a fixed-wing" (nothing of GUIDED, SET_MODE or
COMMAND_LONG), "HEARTBEAT", "SYS_STATUS and BATTERY_STATUS".
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
from collections.abc import Callable
from pathlib import Path

import pytest
from ppz_peer import AC_ID, PaparazziPeer

from emplan_mav.core.records import BatteryRecord
from emplan_mav.shell.config import DaemonConfig
from emplan_mav.shell.daemon import Daemon
from emplan_mav.shell.link.codec import Codec
from emplan_mav.shell.link.decode import Decoder, ScriptCurrent
from emplan_mav.shell.link.transport import open_link
from emplan_mav.shell.missionfile import load_mission
from emplan_mav.shell.paparazzi import MAX_ATTEMPTS, MAX_FAILED_WRITES, RETRY_S

REPO = Path(__file__).resolve().parents[1]
MISSION = REPO / "missions" / "agriculture-paparazzi.yaml"
SURVEY, LAND, STANDBY = 3, 4, 2
#: what the module would act on, or ArduPlane's guidance: never sent outside the blocks
#: (PARAM_SET to the payload's component is the QoS sink's, and not to the autopilot's)
COMMANDS = {"COMMAND_LONG", "COMMAND_INT", "SET_MODE", "SET_ATTITUDE_TARGET",
            "SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT",
            "PARAM_REQUEST_READ", "PARAM_REQUEST_LIST", "SCRIPT_ITEM", "MISSION_COUNT",
            "MISSION_ITEM", "MISSION_ITEM_INT", "RC_CHANNELS_OVERRIDE",
            "REQUEST_DATA_STREAM"}


def _mission(tmp: Path, survey_s: float = 600.0, source: Path = MISSION) -> Path:
    text = source.read_text().replace("end: {duration_s: 600}",
                                       f"end: {{duration_s: {survey_s:g}}}")
    path = tmp / "m.yaml"
    path.write_text(text)
    return path


def _peer() -> PaparazziPeer:
    m = load_mission(MISSION)
    o = m.origin
    # on the survey ellipse's north end (a = 220 m along 30°): near the origin
    return PaparazziPeer(lat_deg=o.lat_deg + 0.0018, lon_deg=o.lon_deg + 0.0015,
                         alt_amsl_m=o.alt_amsl_m + 80.0)


def _fly(tmp: Path, peer: PaparazziPeer, max_s: float, *, survey_s: float = 600.0,
         at: dict[float, Callable[[PaparazziPeer], None]] | None = None,
         until: Callable[[PaparazziPeer], bool] = lambda p: False,
         edit: Callable[[Daemon], None] | None = None, source: Path = MISSION) -> Daemon:
    path = _mission(tmp, survey_s, source)
    state = tmp / "state"
    state.mkdir(exist_ok=True)
    cfg = DaemonConfig(connection="udpin:127.0.0.1:0", mission=path, state_dir=state,
                       control_socket=state / "c.sock", vehicle_system_id=AC_ID,
                       autopilot="paparazzi")
    d = Daemon(cfg, load_mission(path), path.read_text())
    if edit is not None:
        edit(d)

    async def body() -> None:
        d.restore_checkpoint()
        d.link = await open_link(cfg.connection, confirm_peer=True)
        port = d.link.local_address[1]  # type: ignore[attr-defined]
        tasks = [asyncio.create_task(c()) for c in (d._reader, d._guidance, d._retries)]
        try:
            await peer.run(port, until, max_s, at)
        finally:
            for t in tasks:
                t.cancel()
            for t in tasks:
                with contextlib.suppress(asyncio.CancelledError):
                    await t
            d.link.close()

    asyncio.run(body())
    return d


def _goto(block: int) -> Callable[[PaparazziPeer], None]:
    """The operator's deroute from the GCS (the flight plan's own nav_goto_block)."""
    return lambda p: p.blocks.goto_block(p.t_s, block)


def _sets(peer: PaparazziPeer, setting: str) -> list[tuple[float, float]]:
    return [(r.t_s, float(r.msg.get("param_value"))) for r in peer.received
            if r.msg.name == "PARAM_SET" and r.msg.get("param_id") == setting]


def _texts(d: Daemon) -> list[str]:
    return [w["text"] for w in d.warnings]


def test_nothing_is_sent_outside_the_missions_blocks(tmp_path: Path) -> None:
    """docs/paparazzi.md rows SCRIPT_CURRENT, Not on a fixed-wing: in standby (block 2)
    the daemon sends the autopilot nothing; derouted into the survey block it reads and
    writes the ellipse's settings; derouted out again, nothing more."""
    peer = _peer()
    d = _fly(tmp_path, peer, 40.0, at={10.0: _goto(SURVEY), 25.0: _goto(STANDBY)})
    t_in, t_out = 10.0, 25.0
    grace = 0.5  # a write in flight when the block changed (vehicle s: 5 cycles)
    inside = [r for r in peer.received if t_in <= r.t_s < t_out]
    outside = [r for r in peer.received if r.t_s < t_in or r.t_s >= t_out + grace]
    assert outside, "the daemon was heard outside the blocks (its own heartbeat)"
    for r in outside:
        assert r.msg.name not in COMMANDS, (r.t_s, r.msg.name)
        if r.msg.name == "PARAM_SET":
            assert r.msg.get("target_component") != 1, (r.t_s, r.msg.fields())
    names = [r.msg.name for r in inside]
    assert "PARAM_REQUEST_READ" in names  # the settings' values read first
    assert _sets(peer, "gvf_ell_par_a"), "the survey's a written inside its block"
    assert not {"COMMAND_LONG", "COMMAND_INT", "SET_MODE", "SET_ATTITUDE_TARGET"} & set(names)
    a_at_exit = [v for t, name, v in peer.applied if name == "gvf_ell_par_a" and t < t_out]
    assert peer.value("gvf_ell_par_a") == a_at_exit[-1]  # nothing written since
    assert d.engine.active
    assert d.paparazzi is not None
    assert not d.paparazzi.in_control
    assert d.setpoints == 0


def test_steps_keep_the_rate_limit_and_the_engine_flies_what_was_confirmed(
        tmp_path: Path) -> None:
    """docs/paparazzi.md row PARAM_SET: a from 215 m to the mission's 220 m at its
    max_rate_per_s (1 m/s), each step confirmed by the value read back; a write lost on
    the way up is sent again and then confirmed."""
    lost: list[float] = []

    def drop(name: str, value: float) -> bool:
        if name == "gvf_ell_par_a" and not lost:
            lost.append(value)
            return True
        return False

    peer = _peer()
    peer.drop_param_set = drop
    d = _fly(tmp_path, peer, 30.0, at={1.0: _goto(SURVEY)})
    applied = [(t, v) for t, name, v in peer.applied if name == "gvf_ell_par_a"]
    assert len(applied) >= 4
    assert applied[-1][1] == 220.0
    t_read = next(r.t_s for r in peer.received if r.msg.name == "PARAM_REQUEST_READ")
    prev_t, prev_v = t_read, 215.0
    for t, v in applied:
        assert abs(v - prev_v) <= 1.0 * (t - prev_t) + 1e-4, (t, v, prev_t, prev_v)
        prev_t, prev_v = t, v
    sent = _sets(peer, "gvf_ell_par_a")
    assert sent[0][1] == lost[0]
    assert sent[1][1] == lost[0]
    assert sent[1][0] - sent[0][0] >= RETRY_S - 0.11
    assert d.engine.status(peer.t_s).tee["survey.a_m"] == 220.0
    assert d.engine.status(peer.t_s).tee["survey.b_m"] == peer.value("gvf_ell_par_b")
    assert not [t for t in _texts(d) if "autopilot did not confirm" in t]


def test_a_param_set_not_confirmed_is_retried_reported_never_assumed_applied(
        tmp_path: Path) -> None:
    """docs/paparazzi.md row PARAM_SET (anything refused or lost: silence): every PARAM_SET
    of b lost, each write is sent MAX_ATTEMPTS times, reported, and after
    MAX_FAILED_WRITES writes b is not written any more; the engine flies the b last read
    back (150 m), not the steps it asked for."""
    peer = _peer()
    peer.params._store["gvf_ellipse_par.b"] = 150.0
    peer.drop_param_set = lambda name, value: name == "gvf_ell_par_b"
    d = _fly(tmp_path, peer, 25.0, at={1.0: _goto(SURVEY)})
    sent = _sets(peer, "gvf_ell_par_b")
    assert len(sent) == MAX_ATTEMPTS * MAX_FAILED_WRITES
    for k in range(1, MAX_ATTEMPTS):
        assert sent[k][1] == sent[0][1]  # the same value, again
        assert sent[k][0] - sent[k - 1][0] >= RETRY_S - 0.11
    assert sent[0][1] > 150.0
    texts = _texts(d)
    assert sum("did not confirm gvf_ell_par_b" in t for t in texts) == MAX_FAILED_WRITES
    assert any("gvf_ell_par_b not written any more" in t for t in texts)
    assert d.engine.status(peer.t_s).tee["survey.b_m"] == 150.0
    assert peer.value("gvf_ell_par_b") == 150.0
    assert d.paparazzi is not None
    assert d.paparazzi.status()["settings"]["survey.b_m"]["given_up"]
    assert d.engine.status(peer.t_s).tee["survey.a_m"] == peer.value("gvf_ell_par_a")


def test_a_stage_change_is_confirmed_through_script_current(tmp_path: Path) -> None:
    """docs/paparazzi.md rows SCRIPT_ITEM, SCRIPT_CURRENT: the survey ends, the daemon
    sends one SCRIPT_ITEM for the landing's block (4) to AC_ID, the module goes there and
    says so in SCRIPT_CURRENT, and the daemon takes that as the confirmation."""
    peer = _peer()
    d = _fly(tmp_path, peer, 30.0, survey_s=12.0, at={1.0: _goto(SURVEY)})
    items = [r for r in peer.received if r.msg.name == "SCRIPT_ITEM"]
    assert [(int(r.msg.get("seq")), int(r.msg.get("target_system"))) for r in items] == [
        (LAND, AC_ID)]
    assert items[0].t_s >= 13.0
    assert peer.blocks.nav_block == LAND
    assert d.engine.stage.name == "landing"
    assert d.paparazzi is not None
    assert d.paparazzi.blocks.current == LAND
    assert not d.paparazzi.blocks.pending
    assert not [t for t in _texts(d) if "block" in t]


def test_a_stage_change_not_confirmed_is_retried_then_reported(tmp_path: Path) -> None:
    """docs/paparazzi.md row SCRIPT_ITEM: during a block-list transaction (a GCS reading
    the list) the module ignores SCRIPT_ITEM; the daemon sends it MAX_ATTEMPTS times,
    reports it, and does not take the block as changed."""
    def gcs_reads_the_list(p: PaparazziPeer) -> None:
        assert p.blocks.script_request_list(p.t_s, 255, 190, AC_ID) is not None

    peer = _peer()
    d = _fly(tmp_path, peer, 25.0, survey_s=12.0,
             at={1.0: _goto(SURVEY), 12.5: gcs_reads_the_list})
    items = [r for r in peer.received if r.msg.name == "SCRIPT_ITEM"]
    assert len(items) == MAX_ATTEMPTS
    assert {int(r.msg.get("seq")) for r in items} == {LAND}
    assert peer.blocks.nav_block == SURVEY
    assert d.paparazzi is not None
    assert d.paparazzi.blocks.current == SURVEY
    assert any("did not confirm block 4" in t for t in _texts(d))


def test_alpha_is_never_written_even_if_a_mission_maps_it(tmp_path: Path) -> None:
    """docs/paparazzi.md row The lookup: check refuses alpha (tests/test_paparazzi_mission);
    a mission built around the parser with b mapped to gvf_ell_par_alp is refused by the
    profile too: not one frame names it (the module would drop it unanswered)."""
    def alpha(d: Daemon) -> None:
        m = d.engine.mission
        assert m.paparazzi is not None
        pz = dataclasses.replace(m.paparazzi, settings={
            **m.paparazzi.settings, "survey.b_m": "gvf_ell_par_alp"})
        d.engine.mission = dataclasses.replace(m, paparazzi=pz)
        assert d.paparazzi is not None
        d.paparazzi._mission = None  # set up again for the edited mission

    peer = _peer()
    d = _fly(tmp_path, peer, 12.0, at={1.0: _goto(SURVEY)}, edit=alpha)
    named = [r for r in peer.received if r.msg.name.startswith("PARAM")
             and r.msg.get("param_id") == "gvf_ell_par_alp"]
    assert named == []
    assert _sets(peer, "gvf_ell_par_a"), "a is written all the same"
    assert any("gvf_ell_par_alp" in t and "never written" in t for t in _texts(d))


def test_paparazzis_battery_messages_decode_as_one_pack() -> None:
    """docs/paparazzi.md row SYS_STATUS and BATTERY_STATUS: voltages[0] is the pack, the
    other nine cells 0; SYS_STATUS's battery is held back while BATTERY_STATUS comes every
    2.1 s (within the 5 s fallback window), and taken when it stops."""
    tx = Codec(system_id=AC_ID, component_id=1, dialect="paparazzi")
    rx = Codec(system_id=AC_ID, component_id=191, dialect="paparazzi")
    dec = Decoder(vehicle_system_id=AC_ID)
    out: list[object] = []

    def feed(name: str, **f: object) -> None:
        for m in rx.feed(tx.encode_message(name, **f)):
            out.extend(dec.decode(m))

    def sys_status() -> None:
        feed("SYS_STATUS", onboard_control_sensors_present=0,
             onboard_control_sensors_enabled=0, onboard_control_sensors_health=0,
             load=0xFFFF, voltage_battery=15600, current_battery=1200, battery_remaining=-1,
             drop_rate_comm=0, errors_comm=0, errors_count1=0, errors_count2=0,
             errors_count3=0, errors_count4=0)

    for k in range(0, 120):  # 12 s at 10 Hz
        t_ms = k * 100
        if k % 10 == 0:
            feed("ATTITUDE", time_boot_ms=t_ms, roll=0.0, pitch=0.0, yaw=0.0, rollspeed=0.0,
                 pitchspeed=0.0, yawspeed=0.0)
        if k % 5 == 0:
            sys_status()
        if k % 21 == 0 and k < 50:
            feed("BATTERY_STATUS", id=0, battery_function=0, type=0, temperature=0x7FFF,
                 voltages=[15600] + [0] * 9, current_battery=1200, current_consumed=10,
                 energy_consumed=56, battery_remaining=-1, time_remaining=0,
                 charge_state=0, voltages_ext=[0, 0, 0, 0], mode=0, fault_bitmask=0)
    feed("SCRIPT_CURRENT", seq=3)
    recs = [r for r in out if isinstance(r, BatteryRecord)]
    status = [r for r in recs if r.source == "BATTERY_STATUS"]
    assert len(status) == 3
    assert all(r.voltage_v == 15.6 and r.current_a == 12.0 for r in status)
    assert status[0].energy_consumed_j == 5600.0
    assert status[0].remaining_frac is None
    fallback = [r for r in recs if r.source == "SYS_STATUS"]
    # before the first BATTERY_STATUS (t 0, in the same cycle), and 5 s after the last (4.2)
    assert [r.t_s for r in fallback if r.t_s <= 4.2 + 5.0] == [0.0]
    assert [r.t_s for r in fallback if r.t_s > 4.2 + 5.0], "taken once BATTERY_STATUS stops"
    assert dec.stats().superseded > 0
    assert isinstance(out[-1], ScriptCurrent)
    assert out[-1].seq == 3


def test_the_two_dialects_share_ids_not_messages() -> None:
    """docs/paparazzi.md row Dialect: id 184 is ardupilotmega's REMOTE_LOG_DATA_BLOCK and
    paparazzi's SCRIPT_CURRENT; one process decodes both (the codec's layouts are the
    class's, not the id's), and an ardupilotmega codec drops SCRIPT_CURRENT (its CRC)."""
    apm_tx, apm_rx = Codec(1, 1), Codec(1, 191)
    ppz_tx, ppz_rx = Codec(AC_ID, 1, dialect="paparazzi"), Codec(AC_ID, 191, dialect="paparazzi")
    (m,) = apm_rx.feed(apm_tx.encode_message("REMOTE_LOG_DATA_BLOCK", target_system=1,
                                             target_component=1, seqno=5, data=[1] * 200))
    assert m.name == "REMOTE_LOG_DATA_BLOCK"
    assert m.get("seqno") == 5
    (m,) = ppz_rx.feed(ppz_tx.encode_message("SCRIPT_CURRENT", seq=3))
    assert m.name == "SCRIPT_CURRENT"
    assert m.get("seq") == 3
    assert m.has("seq")
    (m,) = ppz_rx.feed(ppz_tx.script_item(AC_ID, 1, 4))
    assert (m.name, m.get("seq"), m.get("target_system")) == ("SCRIPT_ITEM", 4, AC_ID)
    assert apm_rx.feed(ppz_tx.encode_message("SCRIPT_CURRENT", seq=3)) == []
    assert apm_rx.stats().bad_crc > 0
    with pytest.raises(ValueError, match="Paparazzi"):
        apm_tx.script_item(AC_ID, 1, 3)


def test_blocks_named_only_are_found_in_the_flight_plans_block_list(tmp_path: Path) -> None:
    """docs/paparazzi.md row SCRIPT_ITEM (SCRIPT_REQUEST_LIST, SCRIPT_REQUEST, MISSION_ACK):
    a mission naming its blocks without their index has them read from the flight plan's
    block list once the link is up; the transaction is ended (else it would hold the
    daemon's own SCRIPT_ITEM off), and the stage change goes to the block found."""
    text = MISSION.read_text().replace("{name: survey, index: 3}", "{name: survey}").replace(
        "{name: land, index: 4}", "{name: land}")
    (tmp_path / "named.yaml").write_text(text)
    peer = _peer()
    d = _fly(tmp_path, peer, 30.0, survey_s=12.0, at={5.0: _goto(SURVEY)},
             source=tmp_path / "named.yaml")
    names = [r.msg.name for r in peer.received]
    assert names.count("SCRIPT_REQUEST_LIST") == 1
    requested = [int(r.msg.get("seq")) for r in peer.received if r.msg.name == "SCRIPT_REQUEST"]
    assert requested == list(range(5))
    acks = [r for r in peer.received if r.msg.name == "MISSION_ACK"]
    assert len(acks) == 1
    assert acks[0].t_s < 5.0
    assert d.paparazzi is not None
    assert d.paparazzi.indices == {"survey": SURVEY, "landing": LAND}
    items = [int(r.msg.get("seq")) for r in peer.received if r.msg.name == "SCRIPT_ITEM"]
    assert items == [LAND]
    assert peer.blocks.nav_block == LAND
    assert _sets(peer, "gvf_ell_par_a")

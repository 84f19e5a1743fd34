"""The pure model of Paparazzi's SCRIPT_* handling (sim/paparazzi_blocks.py).

Each test cites the docs/paparazzi.md row it checks.
"""

from __future__ import annotations

from emplan_sim.paparazzi_blocks import (
    BlockManager,
    MissionState,
    ScriptCount,
    ScriptCurrent,
    ScriptItem,
)

AC_ID = 7
GCS = (255, 190)
BLOCKS = ("Wait GPS", "Geo init", "Holding point", "Takeoff", "Standby", "survey",
          "transit")
TIMEOUT_S = 5.0


def manager(nav_block: int = 0) -> BlockManager:
    return BlockManager(BLOCKS, AC_ID, TIMEOUT_S, nav_block)


def test_script_item_changes_block_and_script_current_follows_once() -> None:
    """docs/paparazzi.md rows: SCRIPT_ITEM (no answer of its own) and SCRIPT_CURRENT
    (sent by the periodic only when the block changed)."""
    m = manager(nav_block=4)
    assert m.periodic(0.0) == ScriptCurrent(4)  # 4 differs from the zeroed last block
    assert m.periodic(0.1) is None
    m.script_item(1.0, AC_ID, 5)
    assert (m.nav_block, m.last_block, m.nav_stage, m.block_start_t_s) == (5, 4, 0, 1.0)
    assert m.periodic(1.1) == ScriptCurrent(5)
    assert m.periodic(1.2) is None
    m.goto_block(2.0, 6)  # the flight plan's own deroute is reported the same way
    assert m.periodic(2.1) == ScriptCurrent(6)


def test_block_zero_at_boot_is_never_reported() -> None:
    """docs/paparazzi.md row: SCRIPT_CURRENT (the module's last block starts at 0)."""
    m = manager(nav_block=0)
    assert [m.periodic(0.1 * k) for k in range(5)] == [None] * 5


def test_script_item_to_the_block_flown_restarts_it_silently() -> None:
    """docs/paparazzi.md rows: SCRIPT_ITEM (nav_goto_block restarts the block) and
    SCRIPT_CURRENT (nothing sent for the same block)."""
    m = manager(nav_block=5)
    m.periodic(0.0)
    m.nav_stage = 2
    m.script_item(3.0, AC_ID, 5)
    assert (m.nav_block, m.nav_stage, m.block_start_t_s, m.last_block) == (5, 0, 3.0, 0)
    assert m.periodic(3.1) is None


def test_script_item_for_another_system_is_ignored() -> None:
    """docs/paparazzi.md row: SCRIPT_ITEM (target system is the module's sysid)."""
    m = manager(nav_block=4)
    m.periodic(0.0)
    m.script_item(1.0, AC_ID + 1, 5)
    m.script_item(1.0, 0, 5)
    assert m.nav_block == 4
    assert m.periodic(1.1) is None


def test_script_item_index_is_uint8_and_clamped_to_the_last_block() -> None:
    """docs/paparazzi.md row: SCRIPT_ITEM ((uint8_t) seq; nav_init_block's clamp)."""
    m = manager(nav_block=4)
    m.script_item(1.0, AC_ID, 256 + 2)
    assert m.nav_block == 2
    m.script_item(2.0, AC_ID, 40)
    assert m.nav_block == len(BLOCKS) - 1


def test_script_item_is_ignored_during_a_list_transaction() -> None:
    """docs/paparazzi.md row: SCRIPT_ITEM (only while idle; MISSION_ACK or the timeout
    ends the transaction)."""
    m = manager(nav_block=4)
    assert m.script_request_list(1.0, *GCS, AC_ID) == ScriptCount(*GCS, len(BLOCKS))
    assert m.state is MissionState.SEND_LIST
    m.script_item(1.5, AC_ID, 5)
    assert m.nav_block == 4
    m.mission_ack()
    m.script_item(2.0, AC_ID, 5)
    assert m.nav_block == 5
    # the timeout ends it too, at the first periodic past it
    m.script_request_list(3.0, *GCS, AC_ID)
    assert m.script_request(3.1, AC_ID, 0) is not None  # the timer restarts at 3.1
    m.periodic(3.1 + TIMEOUT_S - 0.05)
    m.script_item(8.0, AC_ID, 6)
    assert m.nav_block == 5
    m.periodic(3.1 + TIMEOUT_S)
    assert m.state.name == "IDLE"
    m.script_item(8.2, AC_ID, 6)
    assert m.nav_block == 6


def test_block_list_transaction() -> None:
    """docs/paparazzi.md row: SCRIPT_ITEM (SCRIPT_REQUEST_LIST → SCRIPT_COUNT; SCRIPT_REQUEST
    → SCRIPT_ITEM: first 0, then the same or the next one)."""
    m = BlockManager((*BLOCKS, "x" * 60), AC_ID, TIMEOUT_S)
    assert m.script_request_list(0.0, *GCS, AC_ID + 1) is None
    assert m.script_request_list(0.0, *GCS, AC_ID) == ScriptCount(*GCS, 8)
    assert m.script_request_list(0.1, 1, 1, AC_ID) is None  # not idle any more
    assert m.script_request(0.1, AC_ID, 1) is None  # 0 first
    assert m.script_request(0.2, AC_ID, 0) == ScriptItem(*GCS, 0, "Wait GPS")
    assert m.script_request(0.3, AC_ID, 0) == ScriptItem(*GCS, 0, "Wait GPS")  # again
    assert m.script_request(0.4, AC_ID, 2) is None  # not the next
    got = [m.script_request(0.5, AC_ID, k) for k in range(1, 8)]
    assert [g.name for g in got if g is not None] == [*BLOCKS[1:], "x" * 49]
    assert m.script_request(0.6, AC_ID, 8) is None  # past the last: nothing sent
    assert m.state is MissionState.SEND_ITEM

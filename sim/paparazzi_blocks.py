"""Paparazzi's flight-plan blocks over MAVLink (SCRIPT_*): a pure model.

docs/paparazzi.md, rows "SCRIPT_ITEM" and "SCRIPT_CURRENT". Written from reading
``sw/airborne/modules/datalink/missionlib/blocks.c`` (``mavlink_block_message_handler``),
``missionlib/mission_manager.c`` (``mavlink_mission_periodic``, the MISSION_ACK case) and
``modules/nav/common_flight_plan.c`` (``nav_goto_block``, ``nav_init_block``); no code of
theirs.

* SCRIPT_ITEM to this system while no list transaction is in progress goes to block
  ``(uint8_t) seq``, clamped to the last block; it has no answer of its own.
* SCRIPT_CURRENT is sent by the 10 Hz periodic only when the block has changed since the
  last cycle, so a SCRIPT_ITEM to the block already flown restarts it and says nothing.
* SCRIPT_REQUEST_LIST / SCRIPT_REQUEST read the block names in a list transaction, which
  a MISSION_ACK or the timeout ends; SCRIPT_ITEM is ignored during it.

Time is explicit (``t_s``): the module's timer is the caller's clock.
"""

from __future__ import annotations

import enum
from collections.abc import Sequence
from dataclasses import dataclass

BLOCK_NAME_MAX = 49
"""``mavlink_send_block`` copies at most 49 characters of the name."""


class MissionState(enum.Enum):
    """``mission_mgr.state`` (the waypoint write states are the rotorcraft's)."""

    IDLE = enum.auto()
    SEND_LIST = enum.auto()
    SEND_ITEM = enum.auto()


@dataclass(frozen=True, slots=True)
class ScriptCount:
    target_system: int
    target_component: int
    count: int


@dataclass(frozen=True, slots=True)
class ScriptItem:
    """The SCRIPT_ITEM the module sends when a block is requested."""

    target_system: int
    target_component: int
    seq: int
    name: str


@dataclass(frozen=True, slots=True)
class ScriptCurrent:
    seq: int


class BlockManager:
    """The flight plan's current block and the module's block-list transaction."""

    def __init__(self, blocks: Sequence[str], sysid: int, timeout_s: float,
                 nav_block: int = 0) -> None:
        if not blocks:
            raise ValueError("a flight plan has at least one block")
        self.blocks: tuple[str, ...] = tuple(blocks)
        self.sysid = sysid
        self.timeout_s = timeout_s  # MAVLINK_TIMEOUT: not read (docs/paparazzi.md)
        self.nav_block = nav_block
        self.nav_stage = 0
        self.last_block = 0
        self.block_start_t_s = 0.0
        self.state = MissionState.IDLE
        self.seq = 0
        self._current_block = 0  # mission_mgr is zero-initialised: block 0 is not sent
        self._rem_sysid = 0
        self._rem_compid = 0
        self._deadline_s: float | None = None

    @property
    def count(self) -> int:
        """NB_BLOCK."""
        return len(self.blocks)

    def goto_block(self, t_s: float, block: int) -> None:
        """``nav_goto_block``: the flight plan's own deroute, or a SCRIPT_ITEM's."""
        b = block & 0xFF
        if b != self.nav_block:
            self.last_block = self.nav_block
        self.nav_block = min(b, self.count - 1)  # nav_init_block's clamp
        self.nav_stage = 0
        self.block_start_t_s = t_s

    def script_item(self, t_s: float, target_system: int, seq: int) -> None:
        """SCRIPT_ITEM received: no answer; the block changes, or nothing happens."""
        if target_system == self.sysid and self.state is MissionState.IDLE:
            self.goto_block(t_s, seq)

    def _set_timer(self, t_s: float) -> None:
        self._deadline_s = t_s + self.timeout_s

    def script_request_list(self, t_s: float, src_sysid: int, src_compid: int,
                            target_system: int) -> ScriptCount | None:
        """SCRIPT_REQUEST_LIST: SCRIPT_COUNT to the asker when idle, else nothing."""
        if target_system != self.sysid or self.state is not MissionState.IDLE:
            return None
        self.state = MissionState.SEND_LIST
        self.seq = 0
        self._rem_sysid, self._rem_compid = src_sysid, src_compid
        self._set_timer(t_s)
        return ScriptCount(self._rem_sysid, self._rem_compid, self.count)

    def script_request(self, t_s: float, target_system: int, seq: int) -> ScriptItem | None:
        """SCRIPT_REQUEST: the first block after the count, or the same or next one."""
        if target_system != self.sysid:
            return None
        first = self.state is MissionState.SEND_LIST and seq == 0
        again_or_next = (self.state is MissionState.SEND_ITEM
                         and seq in (self.seq, self.seq + 1))
        if not (first or again_or_next):
            return None
        self.state = MissionState.SEND_ITEM
        self.seq = seq
        self._set_timer(t_s)
        if seq >= self.count:
            return None  # "Block index out of bounds": nothing sent
        return ScriptItem(self._rem_sysid, self._rem_compid, seq,
                          self.blocks[seq][:BLOCK_NAME_MAX])

    def mission_ack(self) -> None:
        """MISSION_ACK (any sender, any target): the transaction ends."""
        self._deadline_s = None
        self.state = MissionState.IDLE

    def periodic(self, t_s: float) -> ScriptCurrent | None:
        """``mavlink_mission_periodic`` (10 Hz): SCRIPT_CURRENT when the block changed."""
        sent = None
        if self._current_block != self.nav_block:
            self._current_block = self.nav_block
            sent = ScriptCurrent(self.nav_block)
        if self._deadline_s is not None and t_s >= self._deadline_s:
            self._deadline_s = None
            self.state = MissionState.IDLE
            self.seq = 0
        return sent

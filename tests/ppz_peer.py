"""A Paparazzi MAVLink module over loopback UDP, for the daemon's ``autopilot: paparazzi``
tests: the firmware models we ship (``sim/paparazzi_params.ParamTable``,
``sim/paparazzi_blocks.BlockManager``) behind real MAVLink bytes in Paparazzi's dialect.

It speaks as docs/paparazzi.md says the module does, on its own 10 Hz cycle of vehicle time
(each cycle ``wall_per_cycle_s`` of wall time): HEARTBEAT every 2 cycles
(MAV_TYPE_FIXED_WING, MAV_AUTOPILOT_PPZ, custom_mode 0), SYS_STATUS and GLOBAL_POSITION_INT
every 5, ATTITUDE every 10, BATTERY_STATUS every 21 (one cell: the pack's voltage in
voltages[0], the other nine 0), SCRIPT_CURRENT when the block changed. It takes
PARAM_SET / PARAM_REQUEST_READ (the models' answers, or silence), SCRIPT_ITEM, and the block
list's SCRIPT_REQUEST_LIST / SCRIPT_REQUEST / MISSION_ACK. The
aircraft does not move (the daemon flies nothing itself on Paparazzi); what the daemon
sends is recorded with the vehicle time and the block it came in.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from emplan_mav.shell.link.codec import Codec, Message
from emplan_mav.shell.link.transport import Link, open_link
from emplan_sim.paparazzi_blocks import BlockManager
from emplan_sim.paparazzi_params import GVF_ELLIPSE_DEFAULTS, GVF_MODULE_SETTINGS, ParamTable

AC_ID = 7
MAV_TYPE_FIXED_WING = 1
MAV_AUTOPILOT_PPZ = 9
BLOCKS = ("wait", "takeoff", "standby", "survey", "land")  # survey 3, land 4: the mission's


@dataclass
class Received:
    t_s: float
    block: int
    msg: Message


@dataclass
class PaparazziPeer:
    """The module's side: its settings, its flight plan, what it received."""

    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    wall_per_cycle_s: float = 0.01
    params: ParamTable = field(default_factory=lambda: ParamTable(
        GVF_MODULE_SETTINGS, AC_ID, {**GVF_ELLIPSE_DEFAULTS, "gvf_ellipse_par.a": 215.0,
                                     "gvf_ellipse_par.b": 160.0}))
    blocks: BlockManager = field(default_factory=lambda: BlockManager(
        BLOCKS, AC_ID, timeout_s=30.0, nav_block=2))
    #: a PARAM_SET this says True of is lost on the way up (never reaches the module)
    drop_param_set: Callable[[str, float], bool] = lambda name, value: False
    received: list[Received] = field(default_factory=list)
    #: (t_s, setting name, value) of each PARAM_SET the module applied
    applied: list[tuple[float, str, float]] = field(default_factory=list)
    t_s: float = 0.0
    cycle: int = 0
    link: Link | None = None

    def __post_init__(self) -> None:
        self.codec = Codec(system_id=AC_ID, component_id=1, datagram=True, dialect="paparazzi")

    # ---------------------------------------------------------------- module side

    def _send(self, message: str, **fields: Any) -> None:
        assert self.link is not None
        self.link.send(self.codec.encode_message(message, **fields))

    def _ca(self) -> int:
        """The current (cA): a live monitor's, that moves (12.0 A to 12.6 A)."""
        return 1200 + 10 * (self.cycle % 7)

    def _ms(self) -> int:
        return round(self.t_s * 1000.0)

    def periodic(self) -> None:
        """One 10 Hz cycle of ``mavlink_periodic`` (the hard-coded rates)."""
        k = self.cycle
        if k % 2 == 0:
            self._send("HEARTBEAT", type=MAV_TYPE_FIXED_WING, autopilot=MAV_AUTOPILOT_PPZ,
                       base_mode=4 | 128, custom_mode=0, system_status=4, mavlink_version=3)
        if k % 5 == 0:
            self._send("SYS_STATUS", onboard_control_sensors_present=0,
                       onboard_control_sensors_enabled=0, onboard_control_sensors_health=0,
                       load=0xFFFF, voltage_battery=15600, current_battery=self._ca(),
                       battery_remaining=-1, drop_rate_comm=0, errors_comm=0,
                       errors_count1=0, errors_count2=0, errors_count3=0, errors_count4=0)
            self._send("GLOBAL_POSITION_INT", time_boot_ms=self._ms(),
                       lat=round(self.lat_deg * 1e7), lon=round(self.lon_deg * 1e7),
                       alt=round(self.alt_amsl_m * 1000), relative_alt=80_000,
                       vx=1600, vy=0, vz=0, hdg=0)
        if k % 10 == 0:
            self._send("ATTITUDE", time_boot_ms=self._ms(), roll=0.0, pitch=0.0, yaw=0.0,
                       rollspeed=0.0, pitchspeed=0.0, yawspeed=0.0)
        if k % 21 == 0:
            self._send("BATTERY_STATUS", id=0, battery_function=0, type=0,
                       temperature=0x7FFF, voltages=[15600] + [0] * 9,
                       current_battery=self._ca(),
                       current_consumed=round(12.0 * self.t_s / 3.6),
                       energy_consumed=round(15.6 * 12.0 * self.t_s / 100.0),
                       battery_remaining=-1, time_remaining=0, charge_state=0,
                       voltages_ext=[0, 0, 0, 0], mode=0, fault_bitmask=0)
        sc = self.blocks.periodic(self.t_s)
        if sc is not None:
            self._send("SCRIPT_CURRENT", seq=sc.seq)

    def handle(self, m: Message) -> None:
        """``mavlink_common_message_handler`` and the block handler, on one message."""
        self.received.append(Received(self.t_s, self.blocks.nav_block, m))
        name = m.name
        if name == "PARAM_SET":
            pid = m.get("param_id")
            value = float(m.get("param_value"))
            if self.drop_param_set(pid, value):
                return
            pv = self.params.param_set(int(m.get("target_system")), pid, value,
                                       int(m.get("param_type")))
            if pv is not None:
                self.applied.append((self.t_s, pv.param_id, pv.param_value))
                self._param_value(pv)
        elif name == "PARAM_REQUEST_READ":
            pv = self.params.request_read(m.get("param_id"), int(m.get("param_index")))
            if pv is not None:
                self._param_value(pv)
        elif name == "SCRIPT_ITEM":
            self.blocks.script_item(self.t_s, int(m.get("target_system")), int(m.get("seq")))
        elif name == "SCRIPT_REQUEST_LIST":
            sc = self.blocks.script_request_list(self.t_s, m.system_id, m.component_id,
                                                 int(m.get("target_system")))
            if sc is not None:
                self._send("SCRIPT_COUNT", target_system=sc.target_system,
                           target_component=sc.target_component, count=sc.count)
        elif name == "SCRIPT_REQUEST":
            si = self.blocks.script_request(self.t_s, int(m.get("target_system")),
                                            int(m.get("seq")))
            if si is not None:
                assert self.link is not None  # SCRIPT_ITEM's field "name": not by keyword
                self.link.send(self.codec.script_item(si.target_system, si.target_component,
                                                      si.seq, si.name))
        elif name == "MISSION_ACK":
            self.blocks.mission_ack()

    def _param_value(self, pv: Any) -> None:
        self._send("PARAM_VALUE", param_id=pv.param_id, param_value=pv.param_value,
                   param_type=pv.param_type, param_count=pv.param_count,
                   param_index=pv.param_index)

    def value(self, setting: str) -> float:
        return self.params.value(self.params.lookup(setting))

    # ---------------------------------------------------------------- the loop

    async def run(self, daemon_port: int, until: Callable[[PaparazziPeer], bool],
                  max_s: float, at: dict[float, Callable[[PaparazziPeer], None]] | None = None
                  ) -> None:
        """Cycle until ``until(self)`` or ``max_s`` of vehicle time; ``at``: actions at
        vehicle times (an operator's deroute, a list transaction)."""
        self.link = await open_link(f"udpout:127.0.0.1:{daemon_port}")
        actions = sorted((at or {}).items())
        reader = asyncio.create_task(self._reader())
        try:
            while self.t_s < max_s and not until(self):
                while actions and actions[0][0] <= self.t_s:
                    actions.pop(0)[1](self)
                self.periodic()
                await asyncio.sleep(self.wall_per_cycle_s)
                self.cycle += 1
                self.t_s = self.cycle / 10.0
        finally:
            reader.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await reader
            self.link.close()

    async def _reader(self) -> None:
        assert self.link is not None
        while True:
            data = await self.link.recv()
            for m in self.codec.feed(data):
                self.handle(m)

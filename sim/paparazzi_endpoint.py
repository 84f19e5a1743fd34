"""A Paparazzi fixed-wing's ``mavlink`` module, as the SITL speaks it (paparazzi dialect).

docs/paparazzi.md, the conformance table. Written from reading
``sw/airborne/modules/datalink/mavlink.c`` (``mavlink_periodic``, the ``mavlink_send_*``
functions, ``mavlink_common_message_handler``) and ``missionlib/`` (``blocks.c``,
``mission_manager.c``); no code of theirs. It reuses the ArduPlane endpoint's transport,
framing, payload components, fault hooks and lockstep hook (:class:`VehicleEndpoint`) and
replaces what the module does differently:

* **Streams**: a 10 Hz ``mavlink_periodic`` on the simulated boot clock, each message
  ``RunOnceEvery(n)`` (first sent at the n-th cycle): HEARTBEAT 2, SYS_STATUS 5,
  SYSTEM_TIME 20, ATTITUDE 10, ATTITUDE_QUATERNION 5, LOCAL_POSITION_NED 4,
  GLOBAL_POSITION_INT 5, GPS_RAW_INT 6, RC_CHANNELS 5, BATTERY_STATUS 21,
  AUTOPILOT_VERSION 32, GPS_GLOBAL_ORIGIN 33, GPS_STATUS 10, VFR_HUD 10 (no telemetry
  Mavlink process); then one PARAM_VALUE of a PARAM_REQUEST_LIST every second cycle, then
  SCRIPT_CURRENT when the block changed. No SET_MESSAGE_INTERVAL.
* **HEARTBEAT**: MAV_TYPE_FIXED_WING, MAV_AUTOPILOT_PPZ, AUTO2 (AUTO_ENABLED) and armed
  (SAFETY_ARMED: attitude valid, throttle not killed), custom_mode 0, ACTIVE.
* **Parameters** through :class:`~emplan_sim.paparazzi_params.ParamTable` (PARAM_SET for
  AC_ID and REAL32 only, the prefix-stopping lookup, silence otherwise), **blocks** through
  :class:`~emplan_sim.paparazzi_blocks.BlockManager` (SCRIPT_ITEM, SCRIPT_REQUEST_LIST,
  SCRIPT_REQUEST, MISSION_ACK).
* **Ignored, unanswered, counted** in :attr:`PaparazziEndpoint.ignored`: everything else,
  among them COMMAND_LONG / COMMAND_INT, SET_MODE, SET_ATTITUDE_TARGET,
  SET_POSITION_TARGET_*, MISSION_* writes (rotorcraft-only or ``#ifndef AP`` in the firmware)
  and a companion's TIMESYNC request (the module has no TIMESYNC).
* **The lockstep is the harness's, not Paparazzi's**: the TIMESYNC requests the SITL sends
  in lockstep and the answers it waits for (:mod:`emplan_sim.lockstep`) are kept as in the
  ArduPlane profile.

Messages addressed to a payload component (its PARAM_*) go to the payload computer only:
it shares the SITL's socket, but in the air it is not on the autopilot's UART.
"""

from __future__ import annotations

import math
from collections import Counter
from typing import Any

from pymavlink.dialects.v20 import paparazzi as ppz

from emplan_sim.mavlink_endpoint import (
    INT16_MAX,
    UINT16_MAX,
    Payload,
    Telemetry,
    Transport,
    Vehicle,
    VehicleEndpoint,
)
from emplan_sim.paparazzi_blocks import BlockManager
from emplan_sim.paparazzi_params import ParamTable, ParamValue

PERIODIC_MS = 100
"""``mavlink.xml``: ``mavlink_periodic`` at ``freq="10"``."""
#: ``mavlink_periodic``'s hard-coded ``RunOnceEvery`` prescalers, in its order
PRESCALERS: tuple[tuple[int, int], ...] = (
    (ppz.MAVLINK_MSG_ID_HEARTBEAT, 2),
    (ppz.MAVLINK_MSG_ID_SYS_STATUS, 5),
    (ppz.MAVLINK_MSG_ID_SYSTEM_TIME, 20),
    (ppz.MAVLINK_MSG_ID_ATTITUDE, 10),
    (ppz.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, 5),
    (ppz.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 4),
    (ppz.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 5),
    (ppz.MAVLINK_MSG_ID_GPS_RAW_INT, 6),
    (ppz.MAVLINK_MSG_ID_RC_CHANNELS, 5),
    (ppz.MAVLINK_MSG_ID_BATTERY_STATUS, 21),
    (ppz.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 32),
    (ppz.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, 33),
    (ppz.MAVLINK_MSG_ID_GPS_STATUS, 10),
    (ppz.MAVLINK_MSG_ID_VFR_HUD, 10),
)
PARAMS_PRESCALER = 2
"""``RunOnceEvery(2, mavlink_send_params(...))``: a listed parameter every 0.2 s."""
MAV_COMP_ID_AUTOPILOT1 = 1
#: ``UAV_SENSORS`` of ``mavlink_send_sys_status``: present, enabled and healthy
UAV_SENSORS = (ppz.MAV_SYS_STATUS_SENSOR_3D_GYRO | ppz.MAV_SYS_STATUS_SENSOR_3D_ACCEL
               | ppz.MAV_SYS_STATUS_SENSOR_3D_MAG | ppz.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE)
#: AUTO2 with the attitude valid and the throttle not killed
HEARTBEAT_BASE_MODE = ppz.MAV_MODE_FLAG_AUTO_ENABLED | ppz.MAV_MODE_FLAG_SAFETY_ARMED
MAX_PPRZ = 9600
#: what the SITL's GPS reports of itself (GPS_RAW_INT, GPS_STATUS): a steady 3D fix
GPS_FIX_3D = 3
GPS_NUM_SV = 10
GPS_PDOP = 150
GPS_HACC_MM = 1500
GPS_VACC_MM = 2500
GPS_SACC_MMPS = 300
#: ``mavlink_mission_periodic``'s transaction timeout: ``MAVLINK_TIMEOUT`` is not read
#: (docs/paparazzi.md); 15 s is a stand-in
MISSION_TIMEOUT_S = 15.0


def _quaternion(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


def _i16(x: float) -> int:
    return int(max(-INT16_MAX - 1, min(INT16_MAX, x)))


def _u16(x: float) -> int:
    return int(max(0, min(UINT16_MAX, x)))


class PaparazziEndpoint(VehicleEndpoint):
    """The module's messages on the simulated clock; the bridge calls :meth:`tick`."""

    def __init__(self, transport: Transport | None, vehicle: Vehicle, payload: Payload | None,
                 *, settings: ParamTable, blocks: BlockManager,
                 origin_lat_deg: float, origin_lon_deg: float, origin_hmsl_m: float,
                 system_id: int = 1, payload_component_id: int = 100,
                 tap: Any = None) -> None:
        super().__init__(transport, vehicle, payload, system_id=system_id,
                         component_id=MAV_COMP_ID_AUTOPILOT1,
                         payload_component_id=payload_component_id, tap=tap)
        # the paparazzi dialect (SCRIPT_*), as the module's mavlink/paparazzi headers
        self._ap = ppz.MAVLink(self._sink, srcSystem=system_id,
                               srcComponent=MAV_COMP_ID_AUTOPILOT1)
        self._rx = ppz.MAVLink(None)
        self._rx.robust_parsing = True
        self._intervals_ms = {}  # no ArduPilot stream schedule
        self._next_ms = {}
        self.settings = settings
        self.blocks = blocks
        self._origin = (origin_lat_deg, origin_lon_deg, origin_hmsl_m)
        #: what the module did not handle, by message type (nothing was answered)
        self.ignored: Counter[str] = Counter()
        self.cycles = 0
        self._counters = [0] * len(PRESCALERS)
        self._params_counter = 0
        self._params_idx = settings.count  # mavlink_params_idx = NB_SETTING: none to send
        self._next_cycle_ms = 0
        #: ``electrical`` keeps its last reading through a sensor dropout
        self._vsupply_v = 0.0
        self._current_a = 0.0

    # ------------------------------------------------------------------ inbound
    def _handle(self, msg: Any, tel: Telemetry) -> None:
        mid = msg.get_msgId()
        t_s = tel.time_boot_ms / 1000.0
        tc = getattr(msg, "target_component", None)
        if mid in (ppz.MAVLINK_MSG_ID_PARAM_SET, ppz.MAVLINK_MSG_ID_PARAM_REQUEST_READ,
                   ppz.MAVLINK_MSG_ID_PARAM_REQUEST_LIST) and tc in self._pl:
            if self._payload is not None and msg.target_system in (0, self.system_id):
                self._payload_param(msg, int(tc))
            return
        if mid == ppz.MAVLINK_MSG_ID_HEARTBEAT:
            return  # case HEARTBEAT: break
        if mid == ppz.MAVLINK_MSG_ID_PARAM_SET:
            self._param_answer(self.settings.param_set(
                int(msg.target_system), msg.param_id, float(msg.param_value),
                int(msg.param_type)))
        elif mid == ppz.MAVLINK_MSG_ID_PARAM_REQUEST_READ:
            self._param_answer(self.settings.request_read(msg.param_id,
                                                          int(msg.param_index)))
        elif mid == ppz.MAVLINK_MSG_ID_PARAM_REQUEST_LIST:
            self._params_idx = 0
        elif mid == ppz.MAVLINK_MSG_ID_REQUEST_DATA_STREAM:
            self._ap.send(self._ap.data_stream_encode(int(msg.req_stream_id), 0, 0))
        elif mid == ppz.MAVLINK_MSG_ID_SCRIPT_ITEM:
            self.blocks.script_item(t_s, int(msg.target_system), int(msg.seq))
        elif mid == ppz.MAVLINK_MSG_ID_SCRIPT_REQUEST_LIST:
            count = self.blocks.script_request_list(t_s, msg.get_srcSystem(),
                                                    msg.get_srcComponent(),
                                                    int(msg.target_system))
            if count is not None:
                self._ap.send(self._ap.script_count_encode(
                    count.target_system, count.target_component, count.count))
        elif mid == ppz.MAVLINK_MSG_ID_SCRIPT_REQUEST:
            item = self.blocks.script_request(t_s, int(msg.target_system), int(msg.seq))
            if item is not None:
                self._ap.send(self._ap.script_item_encode(
                    item.target_system, item.target_component, item.seq,
                    item.name.encode("latin-1")))
        elif mid == ppz.MAVLINK_MSG_ID_MISSION_ACK:
            self.blocks.mission_ack()
        elif mid == ppz.MAVLINK_MSG_ID_TIMESYNC and msg.tc1 != 0 \
                and msg.ts1 == self.timesync_sent_ts1:
            self.timesync_answered = True  # the harness's lockstep, not Paparazzi's
        else:
            self.ignored[msg.get_type()] += 1

    def _param_answer(self, pv: ParamValue | None) -> None:
        if pv is None:
            return  # the module says nothing
        self._ap.send(self._ap.param_value_encode(
            pv.param_id.encode("latin-1"), pv.param_value, pv.param_type, pv.param_count,
            pv.param_index))

    # ------------------------------------------------------------------ outbound
    def tick(self, tel: Telemetry) -> None:
        """Poll the link, then run ``mavlink_periodic`` when its 10 Hz cycle is due."""
        if self._transport is not None:
            for data in self._transport.recv():
                self.feed(data, tel)
        now = tel.time_boot_ms
        if now >= self._next_cycle_ms:
            self._cycle(tel)
            nxt = self._next_cycle_ms + PERIODIC_MS
            self._next_cycle_ms = nxt if nxt > now else now + PERIODIC_MS
        if self._pl and now >= self._pl_next_hb_ms:
            for enc in self._pl.values():
                enc.send(enc.heartbeat_encode(
                    ppz.MAV_TYPE_ONBOARD_CONTROLLER, ppz.MAV_AUTOPILOT_INVALID, 0, 0,
                    ppz.MAV_STATE_ACTIVE))
            self._pl_next_hb_ms = now + 1000
        self.flush()

    def _cycle(self, tel: Telemetry) -> None:
        """One ``mavlink_periodic``: the streams, a listed parameter, SCRIPT_CURRENT."""
        self.cycles += 1
        if tel.battery_voltage_v is not None:
            self._vsupply_v = tel.battery_voltage_v
        if tel.battery_current_a is not None:
            self._current_a = tel.battery_current_a
        for k, (mid, every) in enumerate(PRESCALERS):
            self._counters[k] += 1
            if self._counters[k] >= every:
                self._counters[k] = 0
                if mid == ppz.MAVLINK_MSG_ID_BATTERY_STATUS and not tel.battery_reported:
                    continue  # a battery-sensor dropout fault holds it back
                self._send(mid, tel)
        self._params_counter += 1
        if self._params_counter >= PARAMS_PRESCALER:
            self._params_counter = 0
            if self._params_idx < self.settings.count:
                self._param_answer(self.settings.request_read("", self._params_idx))
                self._params_idx += 1
        current = self.blocks.periodic(tel.time_boot_ms / 1000.0)
        if current is not None:
            self._ap.send(self._ap.script_current_encode(current.seq))

    def reboot(self) -> None:
        """The autopilot restarted: the module's counters from zero, no list pending. The
        flight plan's block and the settings' values are kept (not modelled)."""
        self._counters = [0] * len(PRESCALERS)
        self._params_counter = 0
        self._params_idx = self.settings.count
        self._next_cycle_ms = 0
        self._pl_next_hb_ms = 0

    def _send(self, mid: int, t: Telemetry) -> None:
        ap = self._ap
        boot_us = t.time_boot_ms * 1000
        if mid == ppz.MAVLINK_MSG_ID_HEARTBEAT:
            ap.send(ap.heartbeat_encode(ppz.MAV_TYPE_FIXED_WING, ppz.MAV_AUTOPILOT_PPZ,
                                        HEARTBEAT_BASE_MODE, 0, ppz.MAV_STATE_ACTIVE))
        elif mid == ppz.MAVLINK_MSG_ID_SYS_STATUS:
            ap.send(ap.sys_status_encode(
                UAV_SENSORS, UAV_SENSORS, UAV_SENSORS, UINT16_MAX,  # load -1 in a uint16
                _u16(self._vsupply_v * 1000.0), _i16(self._current_a * 100.0), -1,
                0, 0, 0, 0, 0, 0))
        elif mid == ppz.MAVLINK_MSG_ID_SYSTEM_TIME:
            ap.send(ap.system_time_encode(0, t.time_boot_ms))
        elif mid == ppz.MAVLINK_MSG_ID_ATTITUDE:
            ap.send(ap.attitude_encode(t.time_boot_ms, t.roll_rad, t.pitch_rad,
                                       math.remainder(t.yaw_rad, 2 * math.pi),
                                       t.p_radps, t.q_radps, t.r_radps))
        elif mid == ppz.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            q = _quaternion(t.roll_rad, t.pitch_rad, t.yaw_rad)
            ap.send(ap.attitude_quaternion_encode(t.time_boot_ms, *q, t.p_radps, t.q_radps,
                                                  t.r_radps))
        elif mid == ppz.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            ap.send(ap.local_position_ned_encode(t.time_boot_ms, t.north_m, t.east_m,
                                                 t.down_m, t.vn_mps, t.ve_mps, t.vd_mps))
        elif mid == ppz.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            hdg = math.degrees(math.remainder(t.yaw_rad, 2 * math.pi))
            hdg = hdg + 360.0 if hdg < 0 else hdg
            ap.send(ap.global_position_int_encode(
                t.time_boot_ms, round(t.lat_deg * 1e7), round(t.lon_deg * 1e7),
                round(t.alt_amsl_m * 1000), round(t.relative_alt_m * 1000),
                int(t.vn_mps * 100), int(t.ve_mps * 100), int(t.vd_mps * 100),
                _u16(int(hdg * 100))))
        elif mid == ppz.MAVLINK_MSG_ID_GPS_RAW_INT:
            cog = int(math.degrees(math.atan2(t.ve_mps, t.vn_mps)) * 100)
            cog = cog + 36000 if cog < 0 else cog
            ap.send(ap.gps_raw_int_encode(
                boot_us, GPS_FIX_3D, round(t.lat_deg * 1e7), round(t.lon_deg * 1e7),
                round(t.alt_amsl_m * 1000), GPS_PDOP, UINT16_MAX,
                _u16(math.hypot(t.vn_mps, t.ve_mps) * 100), cog, GPS_NUM_SV,
                round(t.alt_amsl_m * 1000), GPS_HACC_MM, GPS_VACC_MM, GPS_SACC_MMPS, 0, 0))
        elif mid == ppz.MAVLINK_MSG_ID_RC_CHANNELS:
            ap.send(ap.rc_channels_encode(t.time_boot_ms, 0, *([UINT16_MAX] * 18), 255))
        elif mid == ppz.MAVLINK_MSG_ID_BATTERY_STATUS:
            cells = [_u16(self._vsupply_v * 1000.0)] + [0] * 9
            ap.send(ap.battery_status_encode(
                0, 0, 0, INT16_MAX, cells, _i16(self._current_a * 100.0),
                int(t.consumed_mah or 0.0), int((t.consumed_wh or 0.0) * 36.0), -1, 0,
                ppz.MAV_BATTERY_CHARGE_STATE_UNDEFINED, [0, 0, 0, 0],
                ppz.MAV_BATTERY_MODE_UNKNOWN, 0))
        elif mid == ppz.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            ap.send(ap.autopilot_version_encode(0, 0, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                                                0, 0, 0))
        elif mid == ppz.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN:
            lat, lon, hmsl = self._origin
            ap.send(ap.gps_global_origin_encode(round(lat * 1e7), round(lon * 1e7),
                                                round(hmsl * 1000), boot_us))
        elif mid == ppz.MAVLINK_MSG_ID_GPS_STATUS:
            n = min(GPS_NUM_SV, 20)
            prn = [i + 1 for i in range(n)] + [0] * (20 - n)
            used = [1] * n + [0] * (20 - n)
            ap.send(ap.gps_status_encode(GPS_NUM_SV, prn, used, [45] * n + [0] * (20 - n),
                                         [0] * 20, [0] * 20))
        elif mid == ppz.MAVLINK_MSG_ID_VFR_HUD:
            # heading: (int16) degrees of psi, not wrapped to 0..360; throttle in percent
            # of MAX_PPRZ; climb: the NED speed's z, positive DOWN, as the module sends it
            heading = int(math.degrees(math.remainder(t.yaw_rad, 2 * math.pi)))
            throttle = int(t.throttle_frac * MAX_PPRZ) // (MAX_PPRZ // 100)
            ap.send(ap.vfr_hud_encode(max(0.0, t.airspeed_mps),
                                      math.hypot(t.vn_mps, t.ve_mps), heading, throttle,
                                      t.alt_amsl_m, t.vd_mps))

"""The lockstep loop: JSBSim at 200 Hz, the inner loop at 50 Hz, MAVLink at stream rates.

Everything runs on the simulated clock: ``time_boot_ms`` and SYSTEM_TIME follow ``t_s``; a
run with the same scenario (seed) and the same inbound messages at the same ticks produces
the same telemetry bytes.  :meth:`Bridge.run` paces the loop against the wall clock
(``speedup`` 1 = real time, 0 = as fast as possible), or, after :meth:`Bridge.use_lockstep`,
steps only once the companion has answered for the ticks so far (:mod:`emplan_sim.lockstep`).

Electrical power of the propulsion is computed from the shaft with the three-constant motor
model of the engine file (``I = τ/K_t + I0``, ``V = ω/K_v + I·R``, ``P = V·I / η_esc``);
JSBSim's own ``current-amperes`` uses a different torque constant, so it is not used.  The
motor sees ``throttle · V_batt`` (the throttle is scaled by the battery's terminal voltage).

Fault injection (:mod:`emplan_sim.faults`: packet loss, delay, duplication, corruption,
link cuts, battery-sensor dropout, stuck values and spikes, vehicle reboot, message floods)
comes from the scenario's ``faults:`` section. Link faults wrap the transport
(:class:`~emplan_sim.faults.FaultyTransport`); battery faults act in
:meth:`Bridge._sensor_battery` and :meth:`Bridge.telemetry`; reboots and floods in
:meth:`Bridge.step`. Without faults none of this runs and the bytes are unchanged.
"""

from __future__ import annotations

import logging
import math
import time
import xml.etree.ElementTree as ET
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from emplan_sim import autopilot as ap
from emplan_sim import battery as bat
from emplan_sim.faults import FaultInjector, FaultyTransport
from emplan_sim.fdm import AIRCRAFT_ROOT, EARTH_RADIUS_M, FdmState, InitialCondition, JsbsimFdm
from emplan_sim.lockstep import Lockstep
from emplan_sim.mavlink_endpoint import SmartBatteryInfo, Telemetry, Transport, VehicleEndpoint
from emplan_sim.params import autopilot_params, battery_low_volt
from emplan_sim.payload import PayloadComputer, PowerTable, QosParam, linear_power
from emplan_sim.scenario import Scenario
from emplan_sim.wind import GustField

log = logging.getLogger(__name__)

FDM_RATE_HZ = 200
#: averaging time of the power the truth log's ``usable_wh`` assumes the load keeps drawing
MEAN_POWER_TC_S = 60.0
TICK_S = 0.02
SUBSTEPS = round(TICK_S * FDM_RATE_HZ)
MEAN_POWER_DECAY = math.exp(-TICK_S / MEAN_POWER_TC_S)  # per tick


@dataclass(frozen=True, slots=True)
class MotorConstants:
    kv_rpm_per_v: float
    resistance_ohm: float
    no_load_current_a: float
    max_volts_v: float


def motor_constants(model: str = "emx8", root_dir: Path = AIRCRAFT_ROOT) -> MotorConstants:
    """Read Kv, R and I0 from the aircraft's engine file (one source for JSBSim and us)."""
    engine_dir = root_dir / "aircraft" / model / "engine"
    aircraft = ET.parse(root_dir / "aircraft" / model / f"{model}.xml").getroot()
    eng = aircraft.find("propulsion/engine")
    if eng is None:
        raise ValueError(f"{model}: no engine")
    el = ET.parse(engine_dir / f"{eng.get('file')}.xml").getroot()

    def num(tag: str) -> float:
        t = el.findtext(tag)
        if t is None:
            raise ValueError(f"engine file lacks <{tag}>")
        return float(t)
    return MotorConstants(num("velocityconstant"), num("coilresistance"),
                          num("noloadcurrent"), num("maxvolts"))


#: a setpoint stamped further back than this was not stamped on this vehicle's clock
SETPOINT_AGE_PLAUSIBLE_S = 60.0


def motor_power_w(rpm: float, torque_nm: float, m: MotorConstants, esc_eff: float) -> float:
    """Battery-side electrical power of the propulsion (three-constant motor + ESC)."""
    if rpm <= 1.0 and torque_nm <= 1e-6:
        return 0.0
    kt = 60.0 / (2.0 * math.pi * m.kv_rpm_per_v)  # N·m/A (= V·s/rad)
    i = torque_nm / kt + m.no_load_current_a
    v = rpm * 2.0 * math.pi / 60.0 * kt + i * m.resistance_ohm
    return v * i / esc_eff


def default_power_table(sc: Scenario) -> PowerTable:
    return linear_power(sc.payload.idle_power_w,
                        tuple(q.power_w_per_unit for q in sc.payload.qos))


class Bridge:
    """The simulated vehicle: aircraft, autopilot, battery, wind, payload and MAVLink."""

    def __init__(self, scenario: Scenario, transport: Transport | None = None, *,
                 power_table: PowerTable | None = None,
                 qos_params: tuple[QosParam, ...] | None = None,
                 tap: Callable[[bytes], None] | None = None,
                 model: str = "emx8", signing_key: bytes | None = None,
                 cutoff_v: float | None = None) -> None:
        self.scenario = sc = scenario
        #: loaded pack voltage at which the energy counts as used up, for the truth log's
        #: ``usable_wh`` (the mission's ``cutoff_v``; 3.3 V per cell without a mission)
        self.cutoff_v = 3.3 * sc.battery.cells if cutoff_v is None else cutoff_v
        v = sc.vehicle
        self.params = ap.AutopilotParams(
            airspeed_cruise_mps=v.airspeed_cruise_mps, airspeed_min_mps=v.airspeed_min_mps,
            airspeed_max_mps=v.airspeed_max_mps, bank_limit_rad=math.radians(v.ROLL_LIMIT_DEG),
            stall_prevention=bool(v.STALL_PREVENTION),
            loiter_radius_m=v.loiter_radius_m)
        self.motor = motor_constants(model)
        self.fdm = JsbsimFdm(model, dt_s=1.0 / FDM_RATE_HZ, seed=sc.seed)
        st = sc.start
        self.fdm.initialise(InitialCondition(
            st.lat_deg, st.lon_deg, st.ground_amsl_m + st.alt_agl_m, st.ground_amsl_m,
            st.airspeed_mps, math.radians(st.heading_deg), 0.048,
            throttle_norm=self.params.throttle_trim))
        self.gusts = GustField(sc.wind, sc.seed)
        self.fdm.set_turbulence(sc.wind.turbulence, sc.wind.turbulence_windspeed_20ft_mps,
                                sc.wind.turbulence_severity)
        self._set_wind(0.0)  # after run_ic(), which zeroes the wind
        self.battery = bat.initial_state(sc.battery, sc.battery_soc0)
        if qos_params is None:
            qos_params = tuple(QosParam(q.name, q.default, q.minimum, q.maximum,
                                        sc.payload.component_id) for q in sc.payload.qos)
        self.payload = PayloadComputer(
            qos_params,
            power_table if power_table is not None else default_power_table(sc),
            noise_std_w=sc.payload.power_noise_std_w, noise_tc_s=sc.payload.power_noise_tc_s,
            seed=sc.seed)
        self._rng = np.random.default_rng([int(sc.seed), 0x53454E53])
        self.state: FdmState = self.fdm.state()
        self.inner = ap.InnerState()
        nav = self._nav_input()
        self.nav = ap.NavState(mode=ap.PlaneMode.LOITER, home_ne_m=(0.0, 0.0),
                               home_alt_m=nav.alt_m, guided_ne_m=(nav.north_m, nav.east_m),
                               guided_alt_m=nav.alt_m, loiter_radius_m=v.loiter_radius_m,
                               airspeed_target_mps=v.airspeed_cruise_mps)
        self.nav = replace(self.nav, mode=sc.mode)
        self.controls = ap.Controls(0.0, 0.0, self.params.throttle_trim, 0.0, 0.0)
        self.t_s = 0.0
        self.tick_count = 0
        self.motor_power_w = 0.0
        self.payload_power_w = 0.0
        self.total_power_w = 0.0
        self.mean_power_w = 0.0  # exponential mean over ``MEAN_POWER_TC_S``
        self._power_acc = 0.0
        self._power_weight = 0.0
        # what the battery monitor reports (integrated from its own noisy readings)
        self.sensed_voltage_v = self.battery.voltage_v
        self.sensed_current_a = 0.0
        self.sensed_mah = 0.0
        self.sensed_wh = 0.0
        #: a smart battery's gauge counts in the pack: an autopilot reboot does not reset it
        self.gauge_mah = 0.0
        self.failsafe = False
        self._low_since_s: float | None = None
        #: simulated time of the last (re)boot: ``time_boot_ms`` counts from here
        self._boot_t_s = 0.0
        #: how old, on this clock, the state was that the last attitude setpoint was computed
        #: from (its ``time_boot_ms``, when the sender stamps it with the vehicle's clock):
        #: the whole loop's lag, link, queues and the sender's own processing
        self.setpoint_age_s = math.nan
        self.faults: FaultInjector | None = None
        if not sc.faults.empty:
            self.faults = FaultInjector(sc.faults, sc.seed, lambda: self.t_s)
            if transport is not None and (sc.faults.needs_transport or sc.faults.reboots):
                transport = FaultyTransport(transport, self.faults)
        b = sc.battery
        smart = SmartBatteryInfo(b.gauge_capacity_full_mah, b.capacity_ah * 1000.0, b.cells,
                                 f"SITL{sc.seed}") if b.smart else None
        if not sc.autopilot_smart_battery_info:
            # mainline: no ap_message for SMART_BATTERY_INFO, the request is FAILED
            smart = None
        self.endpoint = VehicleEndpoint(transport, self, self.payload,
                                        payload_component_id=sc.payload.component_id, tap=tap,
                                        signing_key=signing_key, smart_battery=smart,
                                        channel=sc.autopilot_link_channel,
                                        autopilot_params=autopilot_params(sc))
        #: in step with the companion (:meth:`use_lockstep`); None: paced by the wall clock
        self.lockstep: Lockstep | None = None
        self._transport = transport

    def use_lockstep(self, *, timeout_s: float = 5.0, handshake_timeout_s: float = 60.0,
                     free_speedup: float = 10.0, max_speedup: float | None = None) -> Lockstep:
        """Step in lockstep with the companion from now on (:mod:`emplan_sim.lockstep`)."""
        if self._transport is None:
            raise ValueError("lockstep needs a transport")
        self.lockstep = Lockstep(self.endpoint, self._transport, timeout_s=timeout_s,
                                 handshake_timeout_s=handshake_timeout_s,
                                 free_speedup=free_speedup, max_speedup=max_speedup)
        return self.lockstep

    # ---------------------------------------------------------------- Vehicle protocol
    @property
    def custom_mode(self) -> int:
        return int(self.nav.mode)

    @property
    def home_alt_amsl_m(self) -> float:
        return float(self.scenario.start.ground_amsl_m)

    def set_mode(self, custom_mode: int) -> bool:
        try:
            mode = ap.PlaneMode(custom_mode)
        except ValueError:
            return False
        self.nav = ap.enter_mode(self.nav, mode, self._nav_input())
        if mode == ap.PlaneMode.GUIDED:
            self.nav = replace(self.nav, loiter_radius_m=self.scenario.vehicle.loiter_radius_m)
        log.info("mode", extra={"mode": mode.name, "t_s": self.t_s})
        return True

    def force_attitude(self, roll_rad: float | None, pitch_rad: float | None,
                       throttle: float | None) -> None:
        n = self.nav
        if roll_rad is not None:
            n = replace(n, forced_roll_rad=roll_rad, forced_roll_t_s=self.t_s)
        if pitch_rad is not None:
            n = replace(n, forced_pitch_rad=pitch_rad, forced_pitch_t_s=self.t_s)
        if throttle is not None:
            n = replace(n, forced_throttle=throttle, forced_throttle_t_s=self.t_s)
        self.nav = n

    def note_setpoint_time(self, time_boot_ms: int) -> None:
        """An attitude setpoint arrived stamped ``time_boot_ms``. A stamp on another clock
        (ahead of this one, or more than a minute behind) says nothing and is ignored."""
        age_s = ((self._boot_ms() - time_boot_ms) & 0xFFFFFFFF) / 1000.0
        if age_s <= SETPOINT_AGE_PLAUSIBLE_S:
            self.setpoint_age_s = age_s

    def _boot_ms(self) -> int:
        t_ms = round(self.t_s * 1000.0)
        return t_ms if self._boot_t_s == 0.0 else round((self.t_s - self._boot_t_s) * 1000.0)

    def reposition(self, lat_deg: float, lon_deg: float, alt_amsl_m: float | None,
                   radius_m: float | None, ccw: bool) -> None:
        st = self.scenario.start
        north = math.radians(lat_deg - st.lat_deg) * EARTH_RADIUS_M
        east = math.radians(lon_deg - st.lon_deg) * EARTH_RADIUS_M * math.cos(
            math.radians(st.lat_deg))
        alt = self.nav.guided_alt_m if alt_amsl_m is None else alt_amsl_m - st.ground_amsl_m
        self.nav = replace(self.nav, guided_ne_m=(north, east), guided_alt_m=alt,
                           loiter_radius_m=radius_m or self.nav.loiter_radius_m,
                           loiter_clockwise=not ccw, heading_target_rad=None)

    def jump_to_landing_sequence(self) -> bool:
        """MAV_CMD_DO_LAND_START: ArduPlane jumps its mission to the nearest DO_LAND_START
        and switches to AUTO; without one it answers FAILED. The SITL holds no mission: the
        scenario declares whether the autopilot's has one (``autopilot_mission_land_start``),
        and AUTO then flies as it does (a loiter at home). docs/ardupilot.md row:
        DO_LAND_START."""
        if not self.scenario.autopilot_mission_land_start:
            log.info("landing sequence refused: no DO_LAND_START in the mission",
                     extra={"t_s": self.t_s})
            return False
        log.info("landing sequence start", extra={"t_s": self.t_s})
        return self.set_mode(int(ap.PlaneMode.AUTO))

    def change_airspeed(self, airspeed_mps: float, accel_mps2: float = 0.0) -> bool:
        """GUIDED_CHANGE_SPEED accepted in GUIDED: False (FAILED) outside AIRSPEED_MIN..MAX;
        the target is slewed to at ``accel_mps2`` (param3; 0 a step) and cleared by a mode
        change (docs/ardupilot.md row: GUIDED_CHANGE_SPEED)."""
        nav = ap.change_airspeed(self.t_s, self.nav, airspeed_mps, accel_mps2, self.params)
        if nav is None:
            return False
        self.nav = nav
        return True

    def change_altitude(self, alt_amsl_m: float) -> None:
        """GUIDED_CHANGE_ALTITUDE accepted: the target sticks until the next mode change and
        overrides the altitude of a later DO_REPOSITION, as ArduPlane's."""
        self.nav = replace(self.nav, alt_target_m=alt_amsl_m - self.scenario.start.ground_amsl_m)

    def change_heading(self, heading_rad: float | None, *, heading_is_yaw: bool = False,
                       accel_param3: float = 0.0) -> None:
        """GUIDED_CHANGE_HEADING accepted: a target (None clears it, HEADING_TYPE_DEFAULT);
        ``accel_param3`` as sent, floored as ArduPlane floors it."""
        if heading_rad is None:
            self.nav = replace(self.nav, heading_target_rad=None)
            return
        self.nav = replace(self.nav, heading_target_rad=heading_rad,
                           heading_is_yaw=heading_is_yaw,
                           heading_accel_limit_mps2=ap.heading_accel_limit(accel_param3))

    def nav_target_source(self) -> str:
        """Where the roll demand comes from now: ``forced``, ``heading`` or ``loiter``."""
        n = self.nav
        if n.mode == ap.PlaneMode.GUIDED:
            if self.t_s - n.forced_roll_t_s < self.params.guided_timeout_s:
                return "forced"
            if n.heading_target_rad is not None:
                return "heading"
        if n.mode in (ap.PlaneMode.MANUAL, ap.PlaneMode.FBWA, ap.PlaneMode.CIRCLE):
            return "level" if n.mode != ap.PlaneMode.CIRCLE else "circle"
        return "loiter"

    # ---------------------------------------------------------------- the loop
    def nav_target(self) -> ap.InnerTarget:
        """The inner loop's targets this tick: ArduPlane's modes (``autopilot.nav_step``);
        the Paparazzi profile (:mod:`emplan_sim.paparazzi_bridge`) flies its flight plan."""
        return ap.nav_step(self.t_s, self.nav, self._nav_input(), self.params)

    def _set_wind(self, t_s: float) -> None:
        self.fdm.set_wind_ned(*self.gusts.wind_ned(t_s))

    def _nav_input(self) -> ap.NavInput:
        s = self.state
        return ap.NavInput(s.north_m, s.east_m, s.alt_agl_m, s.vn_mps, s.ve_mps, s.yaw_rad)

    def _sensor_battery(self) -> None:
        """Battery monitor readings: noise, then the stuck / spike faults of the scenario."""
        sn = self.scenario.sensors
        v, i = self.battery.voltage_v, self.battery.current_a
        i *= 1.0 + sn.battery_current_scale_error
        if sn.battery_voltage_noise_v > 0:
            v += sn.battery_voltage_noise_v * float(self._rng.standard_normal())
        if sn.battery_current_noise_a > 0:
            i += sn.battery_current_noise_a * float(self._rng.standard_normal())
        if self.faults is not None:
            v, i = self.faults.battery_reading(self.t_s, v, i)
        self.sensed_voltage_v, self.sensed_current_a = v, i
        self.sensed_mah += i * TICK_S / 3.6
        self.gauge_mah += i * TICK_S / 3.6
        self.sensed_wh += v * i * TICK_S / 3600.0

    def telemetry(self) -> Telemetry:
        s = self.state
        sc = self.scenario
        wn, we, wd = s.wind_n_mps, s.wind_e_mps, s.wind_d_mps
        cap_mah = sc.battery.capacity_ah * 1000.0
        t_ms = round(self.t_s * 1000.0)
        boot_ms = self._boot_ms()
        reported = self.faults is None or self.faults.battery_reported(self.t_s)
        consumed_mah: float | None = self.sensed_mah
        consumed_wh: float | None = self.sensed_wh
        remaining_pct = max(0.0, 100.0 * (1.0 - self.sensed_mah / cap_mah))
        if sc.battery.smart:
            # as ArduPilot's SMBus monitor: no energy counter (-1), the consumed charge is
            # the gauge's full-charge capacity less its remaining capacity (whole mAh), and
            # the percentage is of the gauge's capacity
            full_mah = sc.battery.gauge_capacity_full_mah
            left_mah = max(0, int(full_mah * sc.battery_soc0 - self.gauge_mah))
            consumed_mah, consumed_wh = max(0.0, full_mah - left_mah), None
            remaining_pct = 100.0 * left_mah / full_mah
        return Telemetry(
            time_boot_ms=boot_ms,
            time_unix_usec=round(sc.start_unix_s * 1e6) + t_ms * 1000,
            lat_deg=s.lat_deg, lon_deg=s.lon_deg, alt_amsl_m=s.alt_amsl_m,
            relative_alt_m=s.alt_agl_m, north_m=s.north_m, east_m=s.east_m, down_m=s.down_m,
            vn_mps=s.vn_mps, ve_mps=s.ve_mps, vd_mps=s.vd_mps, roll_rad=s.roll_rad,
            pitch_rad=s.pitch_rad, yaw_rad=s.yaw_rad, p_radps=s.p_radps, q_radps=s.q_radps,
            r_radps=s.r_radps, airspeed_mps=s.airspeed_mps,
            throttle_frac=self.controls.throttle,
            wind_from_rad=math.atan2(-we, -wn), wind_speed_mps=math.hypot(wn, we),
            wind_down_mps=wd, battery_voltage_v=self.sensed_voltage_v if reported else None,
            battery_current_a=self.sensed_current_a if reported else None,
            consumed_mah=consumed_mah if reported else None,
            consumed_wh=consumed_wh if reported else None,
            remaining_pct=remaining_pct if reported else None,
            custom_mode=int(self.nav.mode), battery_reported=reported)

    def step(self) -> None:
        """One 20 ms tick: link in, navigation, inner loop, FDM, battery, link out."""
        if self.faults is None:
            tel: Telemetry | None = self.telemetry()
            self.endpoint.tick(tel)
        else:
            tel = self._faulty_link_tick()
        if self.lockstep is not None and tel is not None:
            self.lockstep.after_tick(tel)
        s = self.state
        self.nav = ap.airspeed_target_step(self.t_s, self.nav, self.params)
        target = self.nav_target()
        meas = ap.Measurement(s.roll_rad, s.pitch_rad, s.p_radps, s.q_radps, s.airspeed_mps,
                              s.alt_agl_m, -s.vd_mps)
        self.inner, self.controls = ap.inner_step(TICK_S, self.inner, meas, target,
                                                  self.params)
        vmax = self.motor.max_volts_v
        thr = self.controls.throttle * max(self.battery.voltage_v, 0.0) / vmax
        self.fdm.set_controls(self.controls.elevator_rad, self.controls.aileron_rad,
                              min(thr, 1.0))
        self._set_wind(self.t_s)
        self.fdm.step(SUBSTEPS)
        self.state = self.fdm.state()
        self.motor_power_w = motor_power_w(self.state.prop_rpm, self.state.prop_torque_nm,
                                           self.motor, self.scenario.vehicle.esc_efficiency)
        self.payload_power_w = self.payload.power_w(TICK_S)
        self.total_power_w = (self.motor_power_w + self.payload_power_w
                              + self.scenario.vehicle.avionics_power_w)
        self.battery = bat.step(self.t_s, TICK_S, self.battery, self.total_power_w,
                                self.scenario.battery)
        # exponential mean with its start-up bias removed (the mean of what there is)
        self._power_acc = (MEAN_POWER_DECAY * self._power_acc
                           + (1.0 - MEAN_POWER_DECAY) * self.total_power_w)
        self._power_weight = MEAN_POWER_DECAY * self._power_weight + (1.0 - MEAN_POWER_DECAY)
        self.mean_power_w = self._power_acc / self._power_weight
        self.tick_count += 1
        self.t_s = self.tick_count * TICK_S
        self._sensor_battery()
        self._battery_failsafe()

    def _faulty_link_tick(self) -> Telemetry | None:
        """The endpoint's tick under reboot and flood faults; the telemetry it was given
        (None while the autopilot is booting)."""
        f = self.faults
        assert f is not None
        phase, reboot = f.reboot_step(self.t_s)
        if phase == "down":
            self.endpoint.discard_inbound()  # a booting autopilot hears nothing
            return None
        if phase == "up":
            assert reboot is not None
            self._boot_t_s = self.t_s
            self.sensed_mah = 0.0
            self.sensed_wh = 0.0
            self.endpoint.reboot()
            if reboot.mode is not None:
                self.set_mode(int(ap.PlaneMode[reboot.mode]))
            log.warning("vehicle rebooted", extra={"t_s": self.t_s})
        n = f.flood_count(self.t_s, TICK_S)
        if n:
            self.endpoint.send_flood(n)
        tel = self.telemetry()
        self.endpoint.tick(tel)
        return tel

    def _battery_failsafe(self) -> None:
        """Below BATT_LOW_VOLT for the timer → RTL, once (BATT_FS_LOW_ACT 1, RTL; 0: no
        action; sim/params.py)."""
        v = self.scenario.vehicle
        low_v = battery_low_volt(self.scenario)
        if self.failsafe or low_v <= 0 or v.BATT_FS_LOW_ACT == 0:
            return
        if self.sensed_voltage_v < low_v:
            if self._low_since_s is None:
                self._low_since_s = self.t_s
            elif self.t_s - self._low_since_s >= v.battery_low_timer_s:
                self.failsafe = True
                self.set_mode(int(ap.PlaneMode.RTL))
                log.warning("battery_failsafe", extra={"t_s": self.t_s,
                                                       "voltage_v": self.sensed_voltage_v})
        else:
            self._low_since_s = None

    @property
    def crashed(self) -> bool:
        return self.state.alt_agl_m < 0.5

    TRUTH_FIELDS = ("t_s", "mode", "lat_deg", "lon_deg", "alt_m", "rel_alt_m", "north_m",
                    "east_m", "airspeed_mps", "groundspeed_mps", "roll_deg", "power_w",
                    "motor_w", "payload_w", "flight_w", "airspeed_target_mps", "voltage_v",
                    "current_a", "energy_j", "soc", "remaining_wh", "usable_wh", "wind_n_mps",
                    "wind_e_mps", "failsafe", "setpoint_age_s")

    def truth_row(self) -> dict[str, float | str]:
        """Ground truth for logs: true power and energy, not what the sensors report.

        ``flight_w`` is the flight's own electrical power (propulsion through the ESC, plus
        the avionics): the battery's power less the payload's, what the daemon's airspeed
        curve learns as a function of ``airspeed_mps`` (the FDM's true airspeed);
        ``airspeed_target_mps`` the target TECS flies (row: GUIDED_CHANGE_SPEED).

        ``remaining_wh`` is the open-circuit energy left in the pack (Q·∫OCV dSoC);
        ``usable_wh`` what it can still deliver at the recent mean power before the loaded
        voltage reaches ``cutoff_v`` (the quantity the reserve is about).
        """
        s, b = self.state, self.battery
        row: dict[str, float | str] = {
            "t_s": round(self.t_s, 3), "mode": self.nav.mode.name, "lat_deg": s.lat_deg,
            "lon_deg": s.lon_deg, "alt_m": s.alt_amsl_m, "rel_alt_m": s.alt_agl_m,
            "north_m": s.north_m, "east_m": s.east_m, "airspeed_mps": s.airspeed_mps,
            "groundspeed_mps": math.hypot(s.vn_mps, s.ve_mps),
            "roll_deg": math.degrees(s.roll_rad), "power_w": self.total_power_w,
            "motor_w": self.motor_power_w, "payload_w": self.payload_power_w,
            "flight_w": self.motor_power_w + self.scenario.vehicle.avionics_power_w,
            "airspeed_target_mps": self.nav.airspeed_target_mps,
            "voltage_v": b.voltage_v, "current_a": b.current_a, "energy_j": b.energy_used_j,
            "soc": b.soc,
            "remaining_wh": bat.open_circuit_energy_j(self.scenario.battery, b.soc) / 3600.0,
            "usable_wh": bat.deliverable_energy_j(self.scenario.battery, b, self.mean_power_w,
                                                  self.cutoff_v) / 3600.0,
            "wind_n_mps": s.wind_n_mps, "wind_e_mps": s.wind_e_mps,
            "failsafe": int(self.failsafe), "setpoint_age_s": self.setpoint_age_s}
        for p, v in zip(self.payload.params, self.payload.qos, strict=True):
            row[f"qos_{p.name}"] = float(v)
        return row

    def run_for(self, duration_s: float) -> None:
        """Advance ``duration_s`` of simulated time as fast as possible."""
        end = self.tick_count + round(duration_s / TICK_S)
        while self.tick_count < end:
            self.step()

    def run(self, duration_s: float | None, speedup: float,
            should_stop: Callable[[], bool] = lambda: False,
            every_s: tuple[float, Callable[[Bridge], None]] | None = None) -> None:
        """Run paced to the wall clock (``speedup`` × real time; 0 = as fast as possible),
        or, with :attr:`lockstep`, in step with the companion (paced at the lockstep's
        ``free_speedup`` only while it runs free).

        ``every_s = (period, fn)`` calls ``fn(self)`` every ``period`` simulated seconds
        (a truth logger, say), on ticks that are multiples of the period since boot.
        """
        end = None if duration_s is None else self.tick_count + round(duration_s / TICK_S)
        lockstep = self.lockstep
        if lockstep is not None:
            lockstep.should_stop = should_stop
            if not lockstep.connected:
                lockstep.handshake(self.telemetry())
        #: (simulated, wall) time from which the loop is paced; None while in lockstep
        paced_from = None if lockstep is not None else (self.t_s, time.monotonic())
        every_ticks = 0 if every_s is None else max(round(every_s[0] / TICK_S), 1)
        while (end is None or self.tick_count < end) and not should_stop():
            if every_s is not None and self.tick_count % every_ticks == 0:
                every_s[1](self)
            self.step()
            rate = speedup if lockstep is None else (
                lockstep.free_speedup if lockstep.free else lockstep.max_speedup or 0.0)
            if rate <= 0:
                paced_from = None
                continue
            if paced_from is None:
                paced_from = (self.t_s, time.monotonic())
            ahead = (self.t_s - paced_from[0]) / rate - (time.monotonic() - paced_from[1])
            if ahead > 0:
                time.sleep(ahead)

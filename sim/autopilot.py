"""Inner and outer loops of the simulated autopilot (pure Python, no I/O, explicit time).

Inner loop (:func:`inner_step`, 50 Hz): roll hold (PI + rate damping on the virtual aileron),
pitch hold (PI + rate damping on the virtual elevator) and a TECS-like total-energy loop
(Lambregts): the throttle closes the total specific energy rate ``γ + V̇/g`` and the pitch the
energy distribution ``γ − V̇/g``; bank limit, pitch limits and stall protection (the minimum
airspeed rises with ``sqrt(load factor)`` and below it the pitch loop gives up height for speed).

Outer loop (:class:`Navigator`): the ArduPlane-like modes the daemon depends on: LOITER / RTL /
AUTO / CIRCLE circle a point with a circular guiding vector field; GUIDED loiters at the guided
point unless an external roll (SET_ATTITUDE_TARGET) is fresher than ``guided_timeout_s``, which
is how ArduPlane's ``guided_state.last_forced_rpy_ms`` behaves; without one, a heading target
(GUIDED_CHANGE_HEADING) is flown as ArduPlane's ``ModeGuided::update`` flies it: roll
``GUIDED_P``·(heading error), clamped at atan(accel limit/g) and the bank limit, with no
timeout (docs/ardupilot.md rows: GUIDED_CHANGE_HEADING). A GUIDED_CHANGE_SPEED target is
slewed to at param3 m/s² as ``Plane::calc_airspeed_errors`` does, and cleared by a mode
change (row: GUIDED_CHANGE_SPEED).  Sign conventions: positive
elevator is trailing edge down (nose down), positive aileron rolls right.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from enum import IntEnum

from emplan_mav.core.maths import G_MPS2


class PlaneMode(IntEnum):
    """ArduPlane ``custom_mode`` numbers (the subset the bridge flies)."""

    MANUAL = 0
    CIRCLE = 1
    FBWA = 5
    AUTO = 10
    RTL = 11
    LOITER = 12
    GUIDED = 15


@dataclass(frozen=True, slots=True)
class AutopilotParams:
    roll_kp: float = 0.9
    roll_ki: float = 0.15
    roll_kd_s: float = 0.12
    pitch_kp: float = 1.2
    pitch_ki: float = 0.8
    pitch_kd_s: float = 0.10
    elevator_limit_rad: float = 0.40
    aileron_limit_rad: float = 0.40
    #: ArduPlane's ``roll_limit_cd`` (parameter ROLL_LIMIT_DEG, default 45°): every roll demand
    #: is clamped to it
    bank_limit_rad: float = math.radians(45.0)
    #: ArduPlane's STALL_PREVENTION (default 1): the roll is also limited by the load factor
    #: the smoothed airspeed allows over AIRSPEED_MIN (:func:`stall_roll_limit`)
    stall_prevention: bool = True
    pitch_max_rad: float = math.radians(20.0)
    pitch_min_rad: float = math.radians(-20.0)
    throttle_trim: float = 0.45
    throttle_kp: float = 1.5
    throttle_ki: float = 0.4
    tecs_pitch_kp: float = 1.0
    tecs_pitch_ki: float = 0.3
    height_gain_per_s: float = 0.25
    speed_gain_per_s: float = 0.3
    climb_max_mps: float = 3.0
    sink_max_mps: float = 3.0
    airspeed_cruise_mps: float = 16.0
    airspeed_min_mps: float = 12.0
    airspeed_max_mps: float = 25.0
    stall_airspeed_mps: float = 10.0
    speed_filter_tc_s: float = 0.5
    course_gain_per_s: float = 0.35
    loiter_radius_m: float = 60.0
    loiter_field_length_m: float = 25.0
    #: ArduPlane's GUIDED_TIMEOUT (s, default 3): the forced roll, pitch and throttle are
    #: flown this long after the last SET_ATTITUDE_TARGET; a fixed 3000 ms in firmware before
    #: ArduPilot pull request 31032 made it a parameter (docs/ardupilot.md row: GUIDED_TIMEOUT)
    guided_timeout_s: float = 3.0
    #: ArduPlane's guided heading PID (``g2.guidedHeading``, parameters GUIDED_*): P of 5000
    #: centidegrees of roll per radian of heading error, I = D = FF = 0 by default
    guided_p_cd_per_rad: float = 5000.0


@dataclass(frozen=True, slots=True)
class Measurement:
    roll_rad: float
    pitch_rad: float
    p_radps: float
    q_radps: float
    airspeed_mps: float
    alt_m: float
    climb_mps: float


@dataclass(frozen=True, slots=True)
class InnerTarget:
    roll_rad: float
    alt_m: float
    airspeed_mps: float
    pitch_rad: float | None = None
    throttle: float | None = None


@dataclass(frozen=True, slots=True)
class InnerState:
    roll_i: float = 0.0
    pitch_i: float = 0.0
    throttle_i: float = 0.0
    tecs_pitch_i: float = 0.0
    airspeed_filt_mps: float = 0.0
    accel_filt_mps2: float = 0.0
    #: ArduPlane's ``smoothed_airspeed`` (0.8 old + 0.2 new each 0.1 s), for the roll limit
    airspeed_smoothed_mps: float = 0.0
    initialised: bool = False


@dataclass(frozen=True, slots=True)
class Controls:
    elevator_rad: float
    aileron_rad: float
    throttle: float
    pitch_target_rad: float
    roll_target_rad: float


def _clip(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


def wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


#: ArduPlane's floor on the load-factor roll limit, and the limit at or below AIRSPEED_MIN
STALL_ROLL_FLOOR_RAD = math.radians(25.0)
#: ``smoothed_airspeed = 0.8·smoothed + 0.2·estimate``, applied here every 0.1 s
AIRSPEED_SMOOTHING_KEEP = 0.8
AIRSPEED_SMOOTHING_PERIOD_S = 0.1


def stall_roll_limit(airspeed_smoothed_mps: float, params: AutopilotParams) -> float:
    """The bank ArduPlane allows (radians, positive), as ``Plane::update_load_factor``:
    ROLL_LIMIT_DEG; with STALL_PREVENTION also at most acos((AIRSPEED_MIN/V)²) but never
    below 25°, and 25° when V ≤ AIRSPEED_MIN (V the smoothed airspeed, AIRSPEED_MIN at
    least 1 m/s). docs/ardupilot.md row: the forced roll's limits."""
    limit = params.bank_limit_rad
    if not params.stall_prevention:
        return limit
    max_load_factor = airspeed_smoothed_mps / max(params.airspeed_min_mps, 1.0)
    if max_load_factor <= 1.0:
        return min(limit, STALL_ROLL_FLOOR_RAD)
    return min(limit, max(math.acos(1.0 / (max_load_factor * max_load_factor)),
                          STALL_ROLL_FLOOR_RAD))


def inner_step(dt_s: float, x: InnerState, meas: Measurement, target: InnerTarget,
               params: AutopilotParams) -> tuple[InnerState, Controls]:
    """One inner-loop step; returns the new state and the control surface/throttle demands."""
    p = params
    v = max(meas.airspeed_mps, 1.0)
    if not x.initialised:
        x = replace(x, airspeed_filt_mps=v, airspeed_smoothed_mps=v, initialised=True,
                    throttle_i=0.0, tecs_pitch_i=meas.pitch_rad)
    # airspeed rate, first-order filtered derivative
    a = dt_s / (p.speed_filter_tc_s + dt_s)
    v_f = x.airspeed_filt_mps + a * (v - x.airspeed_filt_mps)
    accel = x.accel_filt_mps2 + a * ((v_f - x.airspeed_filt_mps) / dt_s - x.accel_filt_mps2)

    keep = AIRSPEED_SMOOTHING_KEEP ** (dt_s / AIRSPEED_SMOOTHING_PERIOD_S)
    v_s = keep * x.airspeed_smoothed_mps + (1.0 - keep) * meas.airspeed_mps

    # --- roll ---  (ROLL_LIMIT_DEG and, with STALL_PREVENTION, the load-factor limit)
    roll_limit = stall_roll_limit(v_s, p)
    roll_t = _clip(target.roll_rad, -roll_limit, roll_limit)
    # stall protection: the minimum airspeed grows with sqrt(load factor) in a turn
    n_load = 1.0 / max(math.cos(roll_t), 0.3)
    v_min = max(p.airspeed_min_mps, p.stall_airspeed_mps * 1.25 * math.sqrt(n_load))
    v_dem = _clip(target.airspeed_mps, v_min, p.airspeed_max_mps)
    e_roll = roll_t - meas.roll_rad
    roll_i = _clip(x.roll_i + p.roll_ki * e_roll * dt_s, -0.1, 0.1)
    aileron = _clip(p.roll_kp * e_roll + roll_i - p.roll_kd_s * meas.p_radps,
                    -p.aileron_limit_rad, p.aileron_limit_rad)

    # --- TECS-like energy split ---
    climb_dem = _clip(p.height_gain_per_s * (target.alt_m - meas.alt_m),
                      -p.sink_max_mps, p.climb_max_mps)
    accel_dem = _clip(p.speed_gain_per_s * (v_dem - v_f), -2.0, 2.0)
    gamma_dem, gamma = climb_dem / v, meas.climb_mps / v
    e_total = (gamma_dem + accel_dem / G_MPS2) - (gamma + accel / G_MPS2)
    e_bal = (gamma_dem - accel_dem / G_MPS2) - (gamma - accel / G_MPS2)
    if v_f < v_min:  # stall protection: speed first, height second
        e_bal = -(accel_dem / G_MPS2 - accel / G_MPS2) - 0.5 * (v_min - v_f) / v
    thr_i = _clip(x.throttle_i + p.throttle_ki * e_total * dt_s, -0.4, 0.5)
    # induced drag rises with n^2 in a turn: feed it forward
    thr_ff = p.throttle_trim * (1.0 + 0.35 * (n_load * n_load - 1.0))
    throttle = _clip(thr_ff + p.throttle_kp * e_total + thr_i, 0.0, 1.0)
    if target.throttle is not None:
        throttle = _clip(target.throttle, 0.0, 1.0)
    if throttle in (0.0, 1.0):  # anti-windup
        thr_i = x.throttle_i
    tp_i = _clip(x.tecs_pitch_i + p.tecs_pitch_ki * e_bal * dt_s,
                 p.pitch_min_rad, p.pitch_max_rad)
    pitch_t = _clip(tp_i + p.tecs_pitch_kp * e_bal, p.pitch_min_rad, p.pitch_max_rad)
    if target.pitch_rad is not None:
        pitch_t = _clip(target.pitch_rad, p.pitch_min_rad, p.pitch_max_rad)

    # --- pitch ---  (nose-up error needs negative elevator)
    e_pitch = pitch_t - meas.pitch_rad
    pitch_i = _clip(x.pitch_i + p.pitch_ki * e_pitch * dt_s, -0.2, 0.2)
    # coordinated-turn pitch rate feed-forward: q = g/V tan(phi) sin(phi)
    q_turn = G_MPS2 / v * math.tan(meas.roll_rad) * math.sin(meas.roll_rad)
    elevator = _clip(-(p.pitch_kp * e_pitch + pitch_i) + p.pitch_kd_s * (meas.q_radps - q_turn),
                     -p.elevator_limit_rad, p.elevator_limit_rad)
    x_new = InnerState(roll_i=roll_i, pitch_i=pitch_i, throttle_i=thr_i, tecs_pitch_i=tp_i,
                       airspeed_filt_mps=v_f, accel_filt_mps2=accel,
                       airspeed_smoothed_mps=v_s, initialised=True)
    return x_new, Controls(elevator, aileron, throttle, pitch_t, roll_t)


# --------------------------------------------------------------------------------- outer loop
@dataclass(frozen=True, slots=True)
class NavInput:
    """Navigation measurement: local NED position (m) and ground velocity."""

    north_m: float
    east_m: float
    alt_m: float
    vn_mps: float
    ve_mps: float
    yaw_rad: float = 0.0


#: ArduPlane's floor on GUIDED_CHANGE_HEADING's param3 (``MAX(packet.param3, 0.05f)``)
HEADING_ACCEL_FLOOR_MPS2 = 0.05


def heading_accel_limit(param3: float) -> float:
    """The lateral acceleration limit ArduPlane keeps from param3: at least 0.05 m/s² (a NaN
    fails the comparison and gives the floor, as ``MAX`` does)."""
    return param3 if param3 > HEADING_ACCEL_FLOOR_MPS2 else HEADING_ACCEL_FLOOR_MPS2


def heading_roll(nav: NavInput, target_rad: float, heading_is_yaw: bool,
                 accel_limit_mps2: float, params: AutopilotParams) -> float:
    """Roll demand towards a GUIDED_CHANGE_HEADING target, as ``ModeGuided::update``: the
    error to the course over ground (type 0) or to the yaw (type 1), times GUIDED_P, clamped
    at ±min(atan(accel_limit/g), bank limit). The PID's 5 Hz error filter is not modelled."""
    chi = nav.yaw_rad if heading_is_yaw else math.atan2(nav.ve_mps, nav.vn_mps)
    err = wrap_pi(target_rad - chi)
    desired = math.radians(params.guided_p_cd_per_rad / 100.0 * err)
    limit = min(math.atan(accel_limit_mps2 / G_MPS2), params.bank_limit_rad)
    return _clip(desired, -limit, limit)


def loiter_roll(nav: NavInput, centre_ne_m: tuple[float, float], radius_m: float,
                clockwise: bool, params: AutopilotParams) -> float:
    """Roll demand that converges to a circle (a circular guiding vector field).

    The desired course is ``cos(w)·λτ − sin(w)·n̂`` with ``w = atan(e/L)``, ``e`` the signed
    distance outside the circle, ``n̂`` the outward normal and ``τ`` the clockwise tangent; the
    roll is ``atan((V k_χ Δχ + λ V²/R cos w) / g)`` (course error plus centripetal feed-forward).
    """
    rn, re = nav.north_m - centre_ne_m[0], nav.east_m - centre_ne_m[1]
    d = math.hypot(rn, re)
    if d < 1e-3:
        rn, re, d = 1.0, 0.0, 1.0
    nn, ne = rn / d, re / d
    lam = 1.0 if clockwise else -1.0
    tn, te = -ne * lam, nn * lam
    w = math.atan((d - radius_m) / params.loiter_field_length_m)
    dn, de = math.cos(w) * tn - math.sin(w) * nn, math.cos(w) * te - math.sin(w) * ne
    vg = max(math.hypot(nav.vn_mps, nav.ve_mps), 3.0)
    chi = math.atan2(nav.ve_mps, nav.vn_mps)
    err = wrap_pi(math.atan2(de, dn) - chi)
    lat_acc = vg * params.course_gain_per_s * err * 3.0 + lam * vg * vg / radius_m * math.cos(w)
    return _clip(math.atan(lat_acc / G_MPS2), -params.bank_limit_rad, params.bank_limit_rad)


@dataclass(frozen=True, slots=True)
class NavState:
    mode: PlaneMode
    home_ne_m: tuple[float, float]
    home_alt_m: float
    guided_ne_m: tuple[float, float]
    guided_alt_m: float
    loiter_radius_m: float
    loiter_clockwise: bool = True
    airspeed_target_mps: float = 16.0
    forced_roll_rad: float = 0.0
    forced_roll_t_s: float = -1e9
    forced_pitch_rad: float = 0.0
    forced_pitch_t_s: float = -1e9
    forced_throttle: float = 0.0
    forced_throttle_t_s: float = -1e9
    heading_target_rad: float | None = None
    heading_is_yaw: bool = False  # HEADING_TYPE_HEADING (1); else course over ground (0)
    heading_accel_limit_mps2: float = HEADING_ACCEL_FLOOR_MPS2
    #: GUIDED_CHANGE_ALTITUDE's target (ArduPlane's ``guided_state.target_location`` altitude):
    #: once set, GUIDED flies it instead of the guided point's altitude (a later DO_REPOSITION's
    #: included) until a mode change clears it (docs/ardupilot.md row: GUIDED_CHANGE_ALTITUDE)
    alt_target_m: float | None = None
    #: GUIDED_CHANGE_SPEED's target (ArduPlane's ``guided_state.target_airspeed_cm``; None is
    #: its -1, "not set"), the signed slew rate towards it (m/s², negative when it is below
    #: the current target) and the time the slew last moved ``airspeed_target_mps``
    #: (docs/ardupilot.md row: GUIDED_CHANGE_SPEED)
    airspeed_guided_mps: float | None = None
    airspeed_accel_mps2: float = 0.0
    airspeed_slew_t_s: float = 0.0


#: ArduPlane's "as fast as allowed" for GUIDED_CHANGE_SPEED's param3 of 0 (m/s²)
AIRSPEED_ACCEL_MAX_MPS2 = 1000.0


def change_airspeed(t_s: float, x: NavState, airspeed_mps: float, accel_param3: float,
                    params: AutopilotParams) -> NavState | None:
    """GUIDED_CHANGE_SPEED as ``ModeGuided::handle_change_airspeed``: None (FAILED) outside
    [AIRSPEED_MIN, AIRSPEED_MAX]; the same target again changes nothing; else the new
    target, the slew rate |param3| (0: 1000 m/s², a step) signed towards it from the current
    target, and the slew's clock restarted."""
    if airspeed_mps > params.airspeed_max_mps or airspeed_mps < params.airspeed_min_mps:
        return None
    if x.airspeed_guided_mps is not None and airspeed_mps == x.airspeed_guided_mps:
        return x
    accel = AIRSPEED_ACCEL_MAX_MPS2 if accel_param3 == 0 else abs(accel_param3)
    if airspeed_mps < x.airspeed_target_mps:
        accel = -accel
    return replace(x, airspeed_guided_mps=airspeed_mps, airspeed_accel_mps2=accel,
                   airspeed_slew_t_s=t_s)


def airspeed_target_step(t_s: float, x: NavState, params: AutopilotParams) -> NavState:
    """The airspeed target TECS flies, as ``Plane::calc_airspeed_errors``: in GUIDED with a
    GUIDED_CHANGE_SPEED target, the current target moved by (signed rate)·(time since the
    last move), not past the guided target, within [AIRSPEED_MIN, AIRSPEED_MAX]; otherwise
    AIRSPEED_CRUISE (at most AIRSPEED_MAX)."""
    if x.mode == PlaneMode.GUIDED and x.airspeed_guided_mps is not None:
        v = x.airspeed_target_mps + (t_s - x.airspeed_slew_t_s) * x.airspeed_accel_mps2
        v = min(x.airspeed_guided_mps, v) if x.airspeed_accel_mps2 > 0 else max(
            x.airspeed_guided_mps, v)
        v = _clip(v, params.airspeed_min_mps, params.airspeed_max_mps)
        return replace(x, airspeed_target_mps=v, airspeed_slew_t_s=t_s)
    v = min(params.airspeed_cruise_mps, params.airspeed_max_mps)
    return x if v == x.airspeed_target_mps else replace(x, airspeed_target_mps=v)


def nav_step(t_s: float, x: NavState, nav: NavInput, params: AutopilotParams) -> InnerTarget:
    """Inner-loop targets for the current mode (no state change: all state is in ``x``)."""
    tmo = params.guided_timeout_s
    if x.mode == PlaneMode.GUIDED:
        pitch = x.forced_pitch_rad if t_s - x.forced_pitch_t_s < tmo else None
        thr = x.forced_throttle if t_s - x.forced_throttle_t_s < tmo else None
        if t_s - x.forced_roll_t_s < tmo:
            roll = x.forced_roll_rad
        elif x.heading_target_rad is not None:  # no timeout: held until cleared
            roll = heading_roll(nav, x.heading_target_rad, x.heading_is_yaw,
                                x.heading_accel_limit_mps2, params)
        else:
            roll = loiter_roll(nav, x.guided_ne_m, x.loiter_radius_m, x.loiter_clockwise,
                               params)
        alt = x.guided_alt_m if x.alt_target_m is None else x.alt_target_m
        return InnerTarget(roll, alt, x.airspeed_target_mps, pitch, thr)
    if x.mode in (PlaneMode.MANUAL, PlaneMode.FBWA):
        return InnerTarget(0.0, x.guided_alt_m, x.airspeed_target_mps)
    if x.mode == PlaneMode.CIRCLE:
        # ArduPlane CIRCLE: a gentle constant-bank circle
        return InnerTarget(math.radians(15.0), x.guided_alt_m, x.airspeed_target_mps)
    if x.mode == PlaneMode.LOITER:
        roll = loiter_roll(nav, x.guided_ne_m, x.loiter_radius_m, x.loiter_clockwise, params)
        return InnerTarget(roll, x.guided_alt_m, x.airspeed_target_mps)
    # RTL and AUTO (no mission items are supported): loiter at home
    roll = loiter_roll(nav, x.home_ne_m, x.loiter_radius_m, True, params)
    return InnerTarget(roll, x.home_alt_m, x.airspeed_target_mps)


def enter_mode(x: NavState, mode: PlaneMode, nav: NavInput) -> NavState:
    """Mode entry as ArduPlane: GUIDED/LOITER/CIRCLE/FBWA start at the current location."""
    if mode == x.mode:
        return x
    if mode in (PlaneMode.GUIDED, PlaneMode.LOITER, PlaneMode.CIRCLE, PlaneMode.FBWA,
                PlaneMode.MANUAL):
        return replace(x, mode=mode, guided_ne_m=(nav.north_m, nav.east_m),
                       guided_alt_m=nav.alt_m, forced_roll_t_s=-1e9, forced_pitch_t_s=-1e9,
                       forced_throttle_t_s=-1e9, heading_target_rad=None, alt_target_m=None,
                       airspeed_guided_mps=None)
    return replace(x, mode=mode, heading_target_rad=None, alt_target_m=None,
                   airspeed_guided_mps=None)

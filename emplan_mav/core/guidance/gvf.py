"""Guiding vector field (GVF) guidance: roll and course setpoints towards the active TEE.

Implements draft eqs. 3–5 (de Marina, Kapitanyuk, Bronz, Hattenberger, Cao, "Guidance
algorithm for smooth trajectory tracking of a fixed wing UAV flying in wind flows",
ICRA 2017) in the mission's local NED horizontal plane, ``p = [north_m, east_m]``:

* eq. 3, desired velocity:  ``ṗ_d = s·E∇Φ − k_e Φ ∇Φ``,  ``E = [[0, 1], [−1, 0]]``;
* eq. 4, desired course rate along the *actual* ground velocity ``ṗ``:
  ``p̈_d = (s·E − k_e Φ I) H ṗ − k_e (∇Φᵀṗ) ∇Φ`` and ``χ̇_d = ṗ_dᵀ E p̈_d / ‖ṗ_d‖²``;
* eq. 5, guidance action (heading rate):
  ``u = ‖ṗ‖ / (s_a cos γ) · (χ̇_d + k_d ε)``, ``ε = p̂ᵀ E p̂_d = sin(χ_d − χ)``,
  with the airspeed ``s_a`` and the crab angle ``γ`` between ground track and heading;
* roll for a coordinated turn: ``tan φ_r = s_a·u / (g cos θ) = ‖ṗ‖ ω / (g cos γ cos θ)``,
  ``ω = χ̇_d + k_d ε``, saturated at the bank limit.

In (north, east) coordinates ``aᵀEb = a_n b_e − a_e b_n`` is the rate of the bearing
(clockwise from north, i.e. a right turn) so course, course rate and roll all come out with
the aviation sign (positive = turn right) without the ENU sign flips of Paparazzi's
``gvf.c`` (which computes ω counter-clockwise-positive in ENU and sets roll = −atan(…)).

Deviations from the draft (see docs/_algo_guidance.md):

* eq. 4 as printed, ``−(E ṗ_d/‖ṗ_d‖²)ᵀ(E p̂_d p̂_dᵀ E p̈_d)``, reduces to
  ``−p̂_dᵀ E p̈_d / ‖ṗ_d‖``, the *opposite* sign of the rate of the direction of ``ṗ_d``
  (and of Kapitanyuk et al./Paparazzi's ``omega_d``); we implement the rate itself,
  ``+ṗ_dᵀ E p̈_d / ‖ṗ_d‖²``, and test it against a finite difference of ``atan2(ṗ_d)``.
* ``ε`` is replaced by ``±1`` when the aircraft flies more than 90° away from ``ṗ_d``
  (``cos(χ_d − χ) < 0``): a full-rate turn instead of the vanishing ``sin`` near 180°.
  It equals the draft's term whenever the heading error is below 90°.
* ``cos γ`` is measured from the yaw (or a wind estimate) when given, else taken as 1
  (which is Paparazzi's low-level law ``tan φ = ω ‖ṗ‖ / (g cos θ)``).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from emplan_mav.core.guidance.paths import Tee
from emplan_mav.core.maths import G_MPS2

MIN_GROUNDSPEED_MPS = 1.0
"""Below this the ground track is undefined; the heading stands in for it (if known)."""
MIN_COS_CRAB = 0.2
MIN_COS_PITCH = 0.5


class GuidanceStatus(enum.Enum):
    """What the setpoint can be trusted for (one value, highest priority first)."""

    WIND_TOO_STRONG = "wind_too_strong"
    """Estimated wind ≥ airspeed: some courses cannot be held; the law still steers."""
    LOW_GROUNDSPEED = "low_groundspeed"
    """Ground speed below ``MIN_GROUNDSPEED_MPS``: course feedback uses the heading."""
    SINGULAR_FIELD = "singular_field"
    """The field vanishes here (‖ṗ_d‖ ≈ 0): roll 0, course held."""
    SATURATED = "saturated"
    """The roll command was clipped at the bank limit."""
    OK = "ok"


_OK = GuidanceStatus.OK
_SATURATED = GuidanceStatus.SATURATED
_LOW_GROUNDSPEED = GuidanceStatus.LOW_GROUNDSPEED


@dataclass(frozen=True, slots=True)
class GuidanceGains:
    """``k_e`` [1/m]: approach angle ``atan(k_e·d)`` at ``d`` metres (φ is metre-scaled);
    the cross-track error decays at about ``k_e·V_g`` [1/s] once on the field.
    ``k_d`` [1/s]: rate at which the course converges to the field's direction."""

    k_e: float
    k_d: float

    def __post_init__(self) -> None:
        if not (self.k_e > 0.0 and math.isfinite(self.k_e)):
            raise ValueError(f"k_e must be > 0, got {self.k_e}")
        if not (self.k_d >= 0.0 and math.isfinite(self.k_d)):
            raise ValueError(f"k_d must be >= 0, got {self.k_d}")


@dataclass(frozen=True, slots=True)
class Setpoint:
    """One guidance output, valid at ``t_s`` (vehicle clock, the time of the inputs).

    ``roll_rad`` positive right wing down (turn right); ``course_rad`` the bearing of
    ``ṗ_d`` (clockwise from north, in (−π, π]); ``course_rate_radps`` the field's course rate
    ``χ̇_d`` along the actual motion (eq. 4, the curvature feed-forward of the course
    setpoint); ``phi`` the TEE value Φ at the position (≈ signed metres from the path).
    """

    t_s: float
    roll_rad: float
    course_rad: float
    course_rate_radps: float
    phi: float
    status: GuidanceStatus


def guidance_step(  # noqa: PLR0917 - the positional order is the issue's API
        t_s: float, pos_ne_m: np.ndarray, vel_ne_mps: np.ndarray, pitch_rad: float,
        path: Tee, params: np.ndarray, gains: GuidanceGains, airspeed_mps: float,
        bank_limit_rad: float, *, yaw_rad: float | None = None,
        wind_ne_mps: np.ndarray | None = None) -> Setpoint:
    """One step of the GVF law (eqs. 3–5) for ``path`` with tunable ``params``.

    ``pos_ne_m``/``vel_ne_mps``: local NED horizontal position and *ground* velocity.
    ``yaw_rad`` (heading, optional) gives the crab angle ``γ`` in eq. 5 and, with the
    airspeed, a wind estimate ``ṗ − s_a Ψ(ψ)``; ``wind_ne_mps`` (optional, air-mass
    velocity, where it blows to) overrides that estimate and gives ``γ`` when the yaw is
    absent. Without either, ``cos γ = 1`` and the wind check cannot be made.
    Pure: no hidden state, the same inputs give the same setpoint.
    """
    n, e = float(pos_ne_m[0]), float(pos_ne_m[1])
    vn, ve = float(vel_ne_mps[0]), float(vel_ne_mps[1])
    if not math.isfinite(n + e + vn + ve + pitch_rad + airspeed_mps + bank_limit_rad
                         + (0.0 if yaw_rad is None else yaw_rad)):
        raise ValueError("guidance_step: non-finite position, velocity, attitude, airspeed "
                         "or bank limit")
    if not (airspeed_mps > 0.0 and bank_limit_rad > 0.0):
        raise ValueError(f"airspeed_mps and bank_limit_rad must be > 0, got {airspeed_mps}, "
                         f"{bank_limit_rad}")
    phi, gn, ge, hnn, hne, hee = path.field_eval(n, e, params)
    s = path.tangent_sign
    ke = gains.k_e
    kd = gains.k_d

    # eq. 3: ṗ_d = s E∇Φ − k_e Φ ∇Φ, with E∇Φ = (∂e, −∂n)
    kphi = ke * phi
    pdn = s * ge - kphi * gn
    pde = -s * gn - kphi * ge
    npd2 = pdn * pdn + pde * pde

    vg = math.hypot(vn, ve)
    status = _OK

    # wind strength and crab angle
    wind_speed: float | None = None
    cos_crab = 1.0
    wn = we = 0.0
    if wind_ne_mps is not None:
        wn = float(wind_ne_mps[0])
        we = float(wind_ne_mps[1])
        wind_speed = math.hypot(wn, we)
        if not math.isfinite(wind_speed):
            raise ValueError("guidance_step: non-finite wind_ne_mps")
    if yaw_rad is not None:
        cy = math.cos(yaw_rad)
        sy = math.sin(yaw_rad)
        if wind_speed is None:
            wind_speed = math.hypot(vn - airspeed_mps * cy, ve - airspeed_mps * sy)
        if vg >= MIN_GROUNDSPEED_MPS:
            cos_crab = (vn * cy + ve * sy) / vg
    elif wind_ne_mps is not None and vg >= MIN_GROUNDSPEED_MPS:
        an = vn - wn
        ae = ve - we
        na = math.hypot(an, ae)
        if na > 0.0:
            cos_crab = (vn * an + ve * ae) / (vg * na)

    too_windy = wind_speed is not None and wind_speed >= airspeed_mps
    if npd2 < 1e-18:
        course = math.atan2(ve, vn) if vg > 0.0 else (yaw_rad or 0.0)
        return Setpoint(t_s, 0.0, course, 0.0, phi,
                        GuidanceStatus.WIND_TOO_STRONG if too_windy
                        else GuidanceStatus.SINGULAR_FIELD)

    npd = math.sqrt(npd2)
    mdn = pdn / npd
    mde = pde / npd
    course_d = math.atan2(pde, pdn)

    # eq. 4: p̈_d = (sE − k_e Φ I) H ṗ − k_e (∇Φᵀṗ) ∇Φ ;  χ̇_d = ṗ_dᵀ E p̈_d / ‖ṗ_d‖²
    hvn = hnn * vn + hne * ve
    hve = hne * vn + hee * ve
    kgv = ke * (gn * vn + ge * ve)
    accn = s * hve - kphi * hvn - kgv * gn
    acce = -s * hvn - kphi * hve - kgv * ge
    chi_d_dot = (pdn * acce - pde * accn) / npd2

    # course error term of eq. 5: ε = p̂ᵀ E p̂_d = sin(χ_d − χ)
    if vg >= MIN_GROUNDSPEED_MPS:
        mn = vn / vg
        me = ve / vg
    elif yaw_rad is not None:
        mn = math.cos(yaw_rad)
        me = math.sin(yaw_rad)
        status = _LOW_GROUNDSPEED
    else:
        mn, me = mdn, mde
        status = _LOW_GROUNDSPEED
    sin_err = mn * mde - me * mdn
    cos_err = mn * mdn + me * mde
    # beyond 90° off the field's direction: turn at the full k_d rate, the short way
    eps = sin_err if cos_err >= 0.0 else (1.0 if sin_err >= 0.0 else -1.0)
    omega = chi_d_dot + kd * eps

    # eq. 5 (heading rate) and the coordinated-turn roll
    cos_crab = max(cos_crab, MIN_COS_CRAB)
    vg_used = max(vg, MIN_GROUNDSPEED_MPS)
    u_heading = vg_used * omega / (airspeed_mps * cos_crab)
    cos_pitch = max(math.cos(pitch_rad), MIN_COS_PITCH)
    roll = math.atan(airspeed_mps * u_heading / (G_MPS2 * cos_pitch))
    if roll > bank_limit_rad:
        roll = bank_limit_rad
        if status is _OK:
            status = _SATURATED
    elif roll < -bank_limit_rad:
        roll = -bank_limit_rad
        if status is _OK:
            status = _SATURATED
    if too_windy:
        status = GuidanceStatus.WIND_TOO_STRONG
    return Setpoint(t_s, roll, course_d, chi_d_dot, phi, status)


def slew_params(t_s: float, last_t_s: float, current: np.ndarray, target: np.ndarray,
                max_rate_per_s: float | np.ndarray) -> np.ndarray:
    """Rate-limit planner-commanded TEE parameters: move ``current`` towards ``target``
    by at most ``max_rate_per_s·(t_s − last_t_s)`` per component.

    Pure; call it every guidance step with the previous step's time and output. A clock
    that went backwards (``t_s < last_t_s``) moves nothing. Choose the rate with
    :func:`resize_rate_limit_mps` so the roll command stays followable.
    """
    cur = np.asarray(current, dtype=np.float64)
    tgt = np.asarray(target, dtype=np.float64)
    if cur.shape != tgt.shape:
        raise ValueError(f"shape mismatch: current {cur.shape} vs target {tgt.shape}")
    if not np.all(np.isfinite(tgt)):
        raise ValueError("slew_params: non-finite target")
    rate = np.asarray(max_rate_per_s, dtype=np.float64)
    if np.any(rate < 0.0):
        raise ValueError("max_rate_per_s must be >= 0")
    dt = max(0.0, t_s - last_t_s)
    step = rate * dt
    out: np.ndarray = cur + np.clip(tgt - cur, -step, step)
    return out


def resize_rate_limit_mps(gains: GuidanceGains, groundspeed_max_mps: float,
                          roll_rate_budget_radps: float, *, grad_max: float = 1.0,
                          cos_crab_min: float = 1.0) -> float:
    """Largest resize rate (metres of curve displacement per second, i.e. of ``a_m``,
    ``b_m`` or ``radius_m``) that keeps the resize's share of the roll-command rate under
    ``roll_rate_budget_radps``.

    Near the path a curve moving at ``ṙ`` changes Φ at up to ``grad_max·ṙ``
    (``grad_max = √(a/b)`` for an ellipse with a ≥ b, 1 for a circle), which turns the
    course setpoint at up to ``k_e·grad_max·ṙ``; through ``k_d`` and the coordinated turn
    this moves the roll command at up to ``V_g·k_d·k_e·grad_max·ṙ / (g·cos γ)``. Hence
    ``ṙ ≤ budget·g·cos γ_min / (V_g,max·k_d·k_e·grad_max)``. Take the budget well below the
    airframe's roll-rate capability (e.g. a fifth of ``bank_limit / roll_time_constant``),
    since the loop's own corrections add to it.
    """
    if groundspeed_max_mps <= 0.0 or roll_rate_budget_radps <= 0.0:
        raise ValueError("groundspeed_max_mps and roll_rate_budget_radps must be > 0")
    denom = groundspeed_max_mps * max(gains.k_d, 1e-9) * gains.k_e * max(grad_max, 1e-9)
    return roll_rate_budget_radps * G_MPS2 * min(max(cos_crab_min, MIN_COS_CRAB), 1.0) / denom

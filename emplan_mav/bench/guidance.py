"""``emplan-mav bench guidance``: the cost of one GVF guidance step (25 Hz on the vehicle).

Cases:

* ``step`` (µs): :func:`emplan_mav.core.guidance.gvf.guidance_step` on an ellipse, with the
  yaw given (crab-angle path), plain-float implementation.
* ``step_numpy`` (µs): the same law written the textbook way with 2-vectors and 2×2
  matrices (``E``, ``H``) in numpy, :func:`reference_step_numpy`; it is the baseline of
  ``step`` (``ratio_to_baseline = step_numpy p50 / step p50``) and, being an independent
  transcription of eqs. 3–5, the tests check that both give the same roll.
* ``distance`` (µs): exact point-to-ellipse distance (cross-track error reporting).
* ``to_ned`` (µs): one lat/lon/alt → local NED conversion.
"""

from __future__ import annotations

import math

import numpy as np

from emplan_mav.bench import Case, case_from_samples, time_calls
from emplan_mav.core.guidance.frames import LocalFrame
from emplan_mav.core.guidance.gvf import GuidanceGains, guidance_step
from emplan_mav.core.guidance.paths import Ellipse, Tee
from emplan_mav.core.maths import G_MPS2

_E = np.array([[0.0, 1.0], [-1.0, 0.0]])


def reference_step_numpy(pos_ne_m: np.ndarray, vel_ne_mps: np.ndarray, *, pitch_rad: float,
                         path: Tee, params: np.ndarray, gains: GuidanceGains,
                         airspeed_mps: float, bank_limit_rad: float,
                         yaw_rad: float) -> tuple[float, float, float]:
    """Eqs. 3–5 in matrix form: returns (roll_rad, course_rad, course_rate_radps)."""
    s = float(path.tangent_sign)
    phi = path.phi(pos_ne_m, params)
    g = path.grad(pos_ne_m, params)
    H = path.hess(pos_ne_m, params)
    v = np.asarray(vel_ne_mps, dtype=np.float64)
    pd = s * _E @ g - gains.k_e * phi * g
    pdd = (s * _E - gains.k_e * phi * np.eye(2)) @ H @ v - gains.k_e * float(g @ v) * g
    chi_d_dot = float(pd @ _E @ pdd) / float(pd @ pd)
    vg = float(np.linalg.norm(v))
    m = v / vg
    md = pd / np.linalg.norm(pd)
    eps = float(m @ _E @ md)
    if float(m @ md) < 0.0:
        eps = 1.0 if eps >= 0.0 else -1.0
    cos_crab = max(float(m @ np.array([math.cos(yaw_rad), math.sin(yaw_rad)])), 0.2)
    u = vg / (airspeed_mps * cos_crab) * (chi_d_dot + gains.k_d * eps)
    roll = float(np.clip(np.arctan(airspeed_mps * u / (G_MPS2 * max(math.cos(pitch_rad), 0.5))),
                         -bank_limit_rad, bank_limit_rad))
    return roll, math.atan2(float(pd[1]), float(pd[0])), chi_d_dot


def run(quick: bool) -> list[Case]:
    repeats = 2_000 if quick else 20_000
    el = Ellipse(120.0, -80.0, 300.0, 180.0, math.radians(30.0), "cw")
    params = el.nominal_params()
    gains = GuidanceGains(k_e=0.03, k_d=1.5)
    pos = np.array([380.0, 60.0])
    vel = np.array([-6.0, 17.0])
    bank = math.radians(40.0)

    def step() -> object:
        return guidance_step(12.0, pos, vel, 0.05, el, params, gains, 16.0, bank,
                             yaw_rad=1.8)

    def step_numpy() -> object:
        return reference_step_numpy(pos, vel, pitch_rad=0.05, path=el, params=params,
                                    gains=gains, airspeed_mps=16.0, bank_limit_rad=bank,
                                    yaw_rad=1.8)

    base = case_from_samples("step_numpy", "us", time_calls(step_numpy, repeats),
                             note="same law, numpy 2-vectors and 2x2 matrices")
    fast = case_from_samples("step", "us", time_calls(step, repeats), baseline=base,
                             note="guidance_step on a 300x180 m ellipse, yaw given; "
                                  "target < 20 us")
    dist = case_from_samples("distance", "us",
                             time_calls(lambda: el.distance_m(pos, params), repeats // 4),
                             note="exact point-to-ellipse distance (bisection)")
    frame = LocalFrame(43.6, 1.45, 150.0)
    ned = case_from_samples("to_ned", "us",
                            time_calls(lambda: frame.to_ned(43.601, 1.452, 180.0), repeats),
                            note="WGS84 lat/lon/alt -> local NED")
    return [fast, base, dist, ned]

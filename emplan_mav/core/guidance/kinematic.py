"""Kinematic non-holonomic aircraft (draft eq. 1) with first-order roll dynamics.

State ``x = [north_m, east_m, yaw_rad, roll_rad]``, input ``u = [roll_cmd_rad]``:

    ṅ = s_a cos ψ + d_n,   ė = s_a sin ψ + d_e      (eq. 1, constant airspeed s_a, wind d)
    ψ̇ = g tan φ / s_a                                (coordinated level turn)
    φ̇ = (clip(φ_cmd, ±φ_max) − φ) / τ, |φ̇| ≤ p_max    (roll loop as a first-order lag)

Used by the guidance tests and closed-loop checks; not by the daemon.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from emplan_mav.core.maths import G_MPS2


@dataclass(frozen=True, slots=True)
class KinematicParams:
    airspeed_mps: float
    wind_n_mps: float = 0.0
    wind_e_mps: float = 0.0
    roll_tau_s: float = 0.3
    roll_max_rad: float = math.radians(60.0)
    roll_rate_max_radps: float = math.radians(90.0)

    def __post_init__(self) -> None:
        if not self.airspeed_mps > 0.0:
            raise ValueError(f"airspeed_mps must be > 0, got {self.airspeed_mps}")
        if not self.roll_tau_s > 0.0:
            raise ValueError(f"roll_tau_s must be > 0, got {self.roll_tau_s}")


@dataclass(frozen=True, slots=True)
class SimResult:
    t_s: np.ndarray       # (N+1,)
    x: np.ndarray         # (N+1, 4)
    u: np.ndarray         # (N, 1): the input held over [t_k, t_k+1)


def f(t: float, x: np.ndarray, u: np.ndarray, params: KinematicParams) -> np.ndarray:
    """ẋ of the model above (``t`` unused: time-invariant)."""
    s = params.airspeed_mps
    psi = float(x[2])
    roll = float(x[3])
    cmd = min(max(float(u[0]), -params.roll_max_rad), params.roll_max_rad)
    roll_rate = (cmd - roll) / params.roll_tau_s
    roll_rate = min(max(roll_rate, -params.roll_rate_max_radps), params.roll_rate_max_radps)
    return np.array([s * math.cos(psi) + params.wind_n_mps,
                     s * math.sin(psi) + params.wind_e_mps,
                     G_MPS2 * math.tan(roll) / s,
                     roll_rate])


def ground_velocity(x: np.ndarray, params: KinematicParams) -> np.ndarray:
    """The ground velocity [v_n, v_e] of state ``x`` (what a GNSS would report)."""
    s = params.airspeed_mps
    psi = float(x[2])
    return np.array([s * math.cos(psi) + params.wind_n_mps,
                     s * math.sin(psi) + params.wind_e_mps])


def _f_floats(psi: float, roll: float, cmd: float,
              params: KinematicParams) -> tuple[float, float, float, float]:
    s = params.airspeed_mps
    rate = (cmd - roll) / params.roll_tau_s
    rate = min(max(rate, -params.roll_rate_max_radps), params.roll_rate_max_radps)
    return (s * math.cos(psi) + params.wind_n_mps, s * math.sin(psi) + params.wind_e_mps,
            G_MPS2 * math.tan(roll) / s, rate)


def _rk4_kinematic(x: np.ndarray, cmd: float, dt: float, params: KinematicParams) -> np.ndarray:
    """The same RK4 step as :func:`rk4_step` on :func:`f`, in plain floats (fast path)."""
    n, e, psi, roll = float(x[0]), float(x[1]), float(x[2]), float(x[3])
    cmd = min(max(cmd, -params.roll_max_rad), params.roll_max_rad)
    h2 = 0.5 * dt
    a = _f_floats(psi, roll, cmd, params)
    b = _f_floats(psi + h2 * a[2], roll + h2 * a[3], cmd, params)
    c = _f_floats(psi + h2 * b[2], roll + h2 * b[3], cmd, params)
    d = _f_floats(psi + dt * c[2], roll + dt * c[3], cmd, params)
    w = dt / 6.0
    return np.array([n + w * (a[0] + 2.0 * b[0] + 2.0 * c[0] + d[0]),
                     e + w * (a[1] + 2.0 * b[1] + 2.0 * c[1] + d[1]),
                     psi + w * (a[2] + 2.0 * b[2] + 2.0 * c[2] + d[2]),
                     roll + w * (a[3] + 2.0 * b[3] + 2.0 * c[3] + d[3])])


def rk4_step(fun: Callable[[float, np.ndarray, np.ndarray, KinematicParams], np.ndarray],
             t: float, x: np.ndarray, u: np.ndarray, params: KinematicParams, *,
             dt: float) -> np.ndarray:
    k1 = fun(t, x, u, params)
    k2 = fun(t + 0.5 * dt, x + 0.5 * dt * k1, u, params)
    k3 = fun(t + 0.5 * dt, x + 0.5 * dt * k2, u, params)
    k4 = fun(t + dt, x + dt * k3, u, params)
    out: np.ndarray = x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return out


def simulate(controller: Callable[[float, np.ndarray], np.ndarray], x0: np.ndarray, *,
             t0_s: float, dt_s: float, n_steps: int, params: KinematicParams,
             substeps: int = 1,
             fun: Callable[[float, np.ndarray, np.ndarray, KinematicParams],
                           np.ndarray] = f) -> SimResult:
    """Fixed-step RK4 closed loop: ``u_k = controller(t_k, x_k)`` is held (zero-order hold)
    over ``[t_k, t_k + dt_s)``, integrated with ``substeps`` RK4 steps."""
    if n_steps < 0 or substeps < 1 or not dt_s > 0.0:
        raise ValueError("need n_steps >= 0, substeps >= 1, dt_s > 0")
    xs = np.empty((n_steps + 1, np.asarray(x0).size))
    us = np.empty((n_steps, 1))
    ts = t0_s + dt_s * np.arange(n_steps + 1)
    x = np.asarray(x0, dtype=np.float64).copy()
    xs[0] = x
    h = dt_s / substeps
    for k in range(n_steps):
        t = float(ts[k])
        u = np.asarray(controller(t, x), dtype=np.float64).reshape(-1)
        us[k] = u[:1]
        for j in range(substeps):
            if fun is f:
                x = _rk4_kinematic(x, float(u[0]), h, params)
            else:
                x = rk4_step(fun, t + j * h, x, u, params, dt=h)
        x[2] = math.remainder(float(x[2]), 2.0 * math.pi)
        xs[k + 1] = x
    return SimResult(ts, xs, us)

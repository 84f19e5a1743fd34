"""Wind for the bridge: steady wind, discrete (1 − cos) gusts and JSBSim turbulence settings.

Steady wind and gusts are computed here and written to JSBSim's ``atmosphere/wind-*``
properties each inner-loop tick; continuous turbulence is JSBSim's own (MIL-F-8785C), seeded
through ``simulation/randomseed`` by :mod:`emplan_sim.fdm`.  The gust process is a seeded
Poisson process: a run with the same seed has the same gusts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True)
class WindParams:
    speed_mps: float = 0.0
    direction_from_deg: float = 0.0
    gust_peak_mps: float = 0.0
    gust_mean_interval_s: float = 30.0
    gust_duration_s: float = 4.0
    turbulence: str = "none"
    turbulence_windspeed_20ft_mps: float = 0.0
    turbulence_severity: int = 0


def steady_ned(params: WindParams) -> tuple[float, float]:
    """Air-mass velocity (north, east) for a wind blowing FROM ``direction_from_deg``."""
    d = math.radians(params.direction_from_deg)
    return -params.speed_mps * math.cos(d), -params.speed_mps * math.sin(d)


class GustField:
    """Steady wind plus a seeded sequence of 1 − cos gusts along the mean wind direction."""

    def __init__(self, params: WindParams, seed: int) -> None:
        self._p = params
        self._rng = np.random.default_rng([int(seed), 0x57494E44])
        self._steady = steady_ned(params)
        self._start_s = -1.0
        self._amp_mps = 0.0
        self._dir_rad = 0.0
        self._next_s = self._draw_wait()

    def _draw_wait(self) -> float:
        if self._p.gust_peak_mps <= 0.0:
            return math.inf
        return float(self._rng.exponential(self._p.gust_mean_interval_s))

    def wind_ned(self, t_s: float) -> tuple[float, float, float]:
        """Wind (north, east, down) in m/s at time ``t_s``; call with non-decreasing times."""
        p = self._p
        if t_s >= self._next_s:
            self._start_s = self._next_s
            self._amp_mps = float(self._rng.uniform(0.3, 1.0)) * p.gust_peak_mps
            self._dir_rad = math.radians(p.direction_from_deg) + float(
                self._rng.normal(0.0, 0.3))
            self._next_s = self._start_s + p.gust_duration_s + self._draw_wait()
        n, e = self._steady
        tau = t_s - self._start_s
        if 0.0 <= tau <= p.gust_duration_s:
            g = 0.5 * self._amp_mps * (1.0 - math.cos(2.0 * math.pi * tau / p.gust_duration_s))
            n -= g * math.cos(self._dir_rad)
            e -= g * math.sin(self._dir_rad)
        return n, e, 0.0

"""The payload computer: QoS parameters in, electrical power g(QoS) + noise out (pure).

Its MAVLink face (a second component answering PARAM_SET / PARAM_REQUEST_* with PARAM_VALUE)
lives in :mod:`emplan_sim.mavlink_endpoint`; this module holds the parameters and the power.
The noise is an Ornstein–Uhlenbeck process (exact discretisation) from a seeded generator.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

PowerTable = Callable[[np.ndarray], float]


@dataclass(frozen=True, slots=True)
class QosParam:
    """One QoS knob: ``name`` is its MAVLink param_id on component ``component_id``."""

    name: str
    default: float
    minimum: float
    maximum: float
    component_id: int = 100
    integer: bool = False


def constant_power(power_w: float) -> PowerTable:
    def table(qos: np.ndarray) -> float:
        del qos
        return power_w
    return table


def linear_power(idle_w: float, per_unit_w: tuple[float, ...]) -> PowerTable:
    """``g(q) = idle + Σ w_i q_i``: a simple table for scenarios without a mission."""
    w = np.asarray(per_unit_w, dtype=np.float64)

    def table(qos: np.ndarray) -> float:
        return float(idle_w + w @ qos)
    return table


class PayloadComputer:
    def __init__(self, params: tuple[QosParam, ...], power_table: PowerTable, *,
                 noise_std_w: float = 0.0, noise_tc_s: float = 5.0, seed: int = 0) -> None:
        for p in params:
            if len(p.name.encode()) > 16:
                raise ValueError(f"QoS parameter name {p.name!r} is longer than 16 bytes")
            if not p.minimum <= p.default <= p.maximum:
                raise ValueError(f"QoS parameter {p.name!r}: default outside [min, max]")
        self.params = params
        self._index = {p.name: i for i, p in enumerate(params)}
        if len(self._index) != len(params):
            raise ValueError("QoS parameter names must be unique")
        self._qos = np.array([p.default for p in params], dtype=np.float64)
        self._table = power_table
        self._std = noise_std_w
        self._tc = noise_tc_s
        self._noise = 0.0
        self._rng = np.random.default_rng([int(seed), 0x5041594C])
        self._g_w: float | None = None  # g(qos), looked up again when the QoS changes

    @property
    def qos(self) -> np.ndarray:
        return self._qos.copy()

    def index(self, name: str) -> int | None:
        return self._index.get(name)

    def set_param(self, name: str, value: float) -> bool:
        """Accept a QoS value inside its bounds; refuse (False, unchanged) otherwise."""
        i = self._index.get(name)
        if i is None or not math.isfinite(value):
            return False
        p = self.params[i]
        if not p.minimum <= value <= p.maximum:
            return False
        self._qos[i] = float(round(value)) if p.integer else value
        self._g_w = None
        return True

    def power_w(self, dt_s: float) -> float:
        """Electrical power over the next ``dt_s``: g(qos) plus OU noise (never negative)."""
        if self._std > 0.0:
            a = math.exp(-dt_s / self._tc)
            self._noise = a * self._noise + self._std * math.sqrt(1.0 - a * a) * float(
                self._rng.standard_normal())
        if self._g_w is None:
            self._g_w = float(self._table(self._qos))
        return max(self._g_w + self._noise, 0.0)

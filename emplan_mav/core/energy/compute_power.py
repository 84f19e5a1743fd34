"""Payload (computation) power g(QoS) from an N-D powprofiler-style table.

The table holds average electrical power (W) measured at every point of a rectilinear
grid of QoS settings; between grid points g is multilinear (scipy
``RegularGridInterpolator``, method ``linear``). Outside the grid there is no
extrapolation: ``QosOutOfRangeError`` names the parameter and its range.

Text formats accepted by :func:`from_powprofiler_csv` (pure: it takes text, not a path):

* powprofiler 2-layer model: a header line of numeric *flag codes*, one per column
  (several codes may be joined by ``+``): ``200 + i`` is configuration argument i,
  100 / 101 / 102 are power in W (total / CPU / GPU), 130–132 energy, 160–162 state of
  charge. Power is column 100 when present, otherwise the sum of 101 and 102. Columns may
  be separated by tabs, commas or spaces.
* headerless rows ``qos_1, …, qos_k, power_w`` (e.g. ``computational_energy.csv``:
  ``qos1, qos2, W``).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import RegularGridInterpolator

__all__ = ["ComputePowerTable", "PowerTableFormatError", "QosOutOfRangeError",
           "from_powprofiler_csv"]

_POWER_TOTAL = 100
_POWER_PARTS = (101, 102)
_DIM_BASE = 200
_DIM_END = 300


class QosOutOfRangeError(ValueError):
    """A QoS value lies outside the table's grid (no extrapolation)."""

    def __init__(self, name: str, value: float, lo: float, hi: float) -> None:
        super().__init__(f"QoS parameter {name!r} = {value:g} is outside the table range "
                         f"[{lo:g}, {hi:g}]")
        self.name = name
        self.value = value
        self.lo = lo
        self.hi = hi


class PowerTableFormatError(ValueError):
    """The text is not a readable power table."""


@dataclass(frozen=True, slots=True, eq=False)
class ComputePowerTable:
    """g(QoS) on a rectilinear grid; ``values_w`` has shape ``tuple(len(a) for a in axes)``."""

    axis_names: tuple[str, ...]
    axes: tuple[np.ndarray, ...]
    values_w: np.ndarray
    _interp: RegularGridInterpolator = field(init=False, repr=False)
    _live: tuple[int, ...] = field(init=False, repr=False, default=())

    def __post_init__(self) -> None:
        axes = tuple(np.array(a, dtype=np.float64).reshape(-1) for a in self.axes)
        values = np.array(self.values_w, dtype=np.float64)
        if len(self.axis_names) != len(axes) or not axes:
            raise ValueError("need one name per axis and at least one axis")
        if values.shape != tuple(a.size for a in axes):
            raise ValueError(f"values_w shape {values.shape} does not match axes "
                             f"{tuple(a.size for a in axes)}")
        for name, a in zip(self.axis_names, axes, strict=True):
            if a.size < 1 or not np.all(np.isfinite(a)) or np.any(np.diff(a) <= 0):
                raise ValueError(f"axis {name!r} must be finite and strictly increasing")
        if not np.all(np.isfinite(values)):
            raise ValueError("values_w must be finite")
        for a in axes:
            a.setflags(write=False)
        values.setflags(write=False)
        object.__setattr__(self, "axes", axes)
        object.__setattr__(self, "values_w", values)
        object.__setattr__(self, "axis_names", tuple(self.axis_names))
        # Degenerate (single-point) axes: RegularGridInterpolator needs ≥ 2 points, so
        # interpolate over the non-degenerate axes only.
        live = [i for i, a in enumerate(axes) if a.size > 1]
        if live:
            sub = values.reshape(tuple(axes[i].size for i in live))
            interp = RegularGridInterpolator(tuple(axes[i] for i in live), sub,
                                             method="linear", bounds_error=False,
                                             fill_value=None)
        else:
            interp = RegularGridInterpolator((np.array([0.0, 1.0]),),
                                             np.repeat(values.reshape(1), 2),
                                             method="linear")
        object.__setattr__(self, "_interp", interp)
        object.__setattr__(self, "_live", tuple(live))

    @property
    def ndim(self) -> int:
        return len(self.axes)

    def bounds(self) -> tuple[tuple[float, float], ...]:
        """(lo, hi) of each axis."""
        return tuple((float(a[0]), float(a[-1])) for a in self.axes)

    def check(self, qos: np.ndarray) -> np.ndarray:
        """Validate a QoS vector (length, finite, inside the grid); return it as float64."""
        x = np.asarray(qos, dtype=np.float64).reshape(-1)
        if x.size != self.ndim:
            raise ValueError(f"expected {self.ndim} QoS values {self.axis_names}, got {x.size}")
        for name, v, a in zip(self.axis_names, x, self.axes, strict=True):
            lo, hi = float(a[0]), float(a[-1])
            # a tiny tolerance so that values computed as lo + k·step hit the bounds
            tol = 1e-9 * max(1.0, abs(lo), abs(hi))
            if not math.isfinite(v) or v < lo - tol or v > hi + tol:
                raise QosOutOfRangeError(name, float(v), lo, hi)
        return x

    def power_w(self, qos: np.ndarray) -> float:
        """Multilinear g(qos) in W; ``QosOutOfRangeError`` outside the grid."""
        x = self.check(qos)
        if not self._live:
            return float(self.values_w.reshape(-1)[0])
        pt = np.array([[min(max(x[i], self.axes[i][0]), self.axes[i][-1]) for i in self._live]])
        return float(self._interp(pt)[0])


class PowerLookup:
    """g(QoS) of one table, remembering the last QoS looked up: the engine asks at every
    battery sample, and the QoS changes only with the plan."""

    def __init__(self, table: ComputePowerTable) -> None:
        self.table = table
        self._last: tuple[bytes, float] | None = None

    def power_w(self, qos: np.ndarray) -> float:
        key = qos.tobytes()
        if self._last is None or self._last[0] != key:
            self._last = (key, self.table.power_w(qos))
        return self._last[1]


def _split(line: str) -> list[str]:
    return [tok for tok in re.split(r"[,\t; ]+", line.strip()) if tok]


def _is_header(tokens: list[str]) -> bool:
    try:
        codes = [int(part) for tok in tokens for part in tok.split("+")]
    except ValueError:
        return False
    if any("." in tok or "e" in tok.lower() for tok in tokens):
        return False
    has_dim = any(_DIM_BASE <= c < _DIM_END for c in codes)
    has_power = any(c == _POWER_TOTAL or c in _POWER_PARTS for c in codes)
    return has_dim and has_power


def from_powprofiler_csv(text: str, axis_names: tuple[str, ...] | None = None
                         ) -> ComputePowerTable:
    """Parse a powprofiler model (or headerless ``qos…, W`` rows) into a table.

    Every grid point must appear exactly once (a full rectilinear grid).
    """
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise PowerTableFormatError("empty power table")
    first = _split(lines[0])
    if _is_header(first):
        col_codes = [[int(p) for p in tok.split("+")] for tok in first]
        dims: dict[int, int] = {}
        power_cols: list[int] = []
        part_cols: list[int] = []
        for j, codes in enumerate(col_codes):
            for c in codes:
                if _DIM_BASE <= c < _DIM_END:
                    dims[c - _DIM_BASE] = j
                elif c == _POWER_TOTAL:
                    power_cols.append(j)
                elif c in _POWER_PARTS:
                    part_cols.append(j)
        if sorted(dims) != list(range(len(dims))):
            raise PowerTableFormatError(f"configuration columns must be 200..{199 + len(dims)}")
        qos_cols = [dims[i] for i in range(len(dims))]
        use_cols = power_cols[:1] if power_cols else part_cols
        body = lines[1:]
        width = len(first)
    else:
        width = len(first)
        if width < 2:
            raise PowerTableFormatError("need at least one QoS column and one power column")
        qos_cols = list(range(width - 1))
        use_cols = [width - 1]
        body = lines
    rows: list[list[float]] = []
    for n, ln in enumerate(body, start=2 if body is not lines else 1):
        toks = _split(ln)
        if len(toks) != width:
            raise PowerTableFormatError(f"line {n}: expected {width} columns, got {len(toks)}")
        try:
            rows.append([float(t) for t in toks])
        except ValueError as exc:
            raise PowerTableFormatError(f"line {n}: {exc}") from None
    if not rows:
        raise PowerTableFormatError("power table has no data rows")
    data = np.array(rows)
    q = data[:, qos_cols]
    w = data[:, use_cols].sum(axis=1)
    names = axis_names or tuple(f"qos{i + 1}" for i in range(len(qos_cols)))
    if len(names) != len(qos_cols):
        raise PowerTableFormatError(f"{len(qos_cols)} QoS columns but {len(names)} names")
    axes = tuple(np.unique(q[:, i]) for i in range(q.shape[1]))
    shape = tuple(a.size for a in axes)
    if int(np.prod(shape)) != len(rows):
        raise PowerTableFormatError(f"{len(rows)} rows do not form a full grid {shape}")
    values = np.full(shape, np.nan)
    idx = tuple(np.searchsorted(axes[i], q[:, i]) for i in range(q.shape[1]))
    values[idx] = w
    if np.isnan(values).any():
        raise PowerTableFormatError("duplicate grid points (grid is incomplete)")
    return ComputePowerTable(axis_names=tuple(names), axes=axes, values_w=values)

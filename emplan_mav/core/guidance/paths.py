"""Trajectory-explicit equations (TEEs): the paths the guiding vector field tracks.

Every path lives in the horizontal plane of the mission's local NED frame
(:class:`emplan_mav.core.guidance.frames.LocalFrame`): a point is ``p = [north_m, east_m]``.
Altitude is not part of a TEE; the caller commands it separately.

A TEE is an implicit function ``φ(p; params)`` whose zero level set is the path (draft
eq. 2 with the level offset folded in: ``Φ = φ − c`` with ``c = 0``). The *tunable*
parameters that the planner changes (``param_names``) are an input array, never a rebuilt
object, so a resize is just a different ``params`` argument; the rest of the geometry
(centre, rotation, direction) is fixed in the frozen dataclass.

Normalisation of φ (why ``k_e`` means the same for small and large paths)
-------------------------------------------------------------------------
Paparazzi's GVF uses ``φ = x²/a² + y²/b² − 1`` for the ellipse, so ``|∇φ| ≈ 2/a`` near
the curve and the convergence gain ``k_e`` has to be re-tuned with the size (and its units
change). Here every TEE is scaled to *metres*:

* line:    ``φ = (p − p₀)·n̂``, the signed distance (exact, ``|∇φ| = 1``);
* circle:  ``φ = |p − c| − R``, the signed distance (exact, ``|∇φ| = 1``);
* ellipse: ``φ = √(ab)·(ρ − 1)`` with the elliptic radius ``ρ = √(x²/a² + y²/b²)`` in the
  ellipse's own axes. On the curve ``|∇φ|`` ranges over ``[√(b/a), √(a/b)]`` (geometric
  mean 1; a circle gives the exact distance) and far away φ grows *linearly* with the
  distance, like the distance itself.

So ``k_e`` is in 1/m everywhere: the field's approach angle is ``atan(k_e·d)`` at a distance
``d`` from the path, whatever the path's size. The sign convention is also common: φ > 0
outside a closed curve, and to the right of the direction of travel for a line.

Direction of travel and the matrix E
------------------------------------
The field's tangent is ``s·E∇φ`` with ``E = [[0, 1], [-1, 0]]`` (draft eq. 3). In NED
coordinates (north, east), with φ increasing outwards, ``E∇φ`` runs *counter-clockwise* as
seen from above on a north-up map, so ``tangent_sign`` is ``s = +1`` for ``"ccw"`` and
``s = −1`` for ``"cw"``. (Paparazzi works in ENU, where the same E gives clockwise travel:
its ``s = +1`` is our ``"cw"``.)

The ellipse rotation ``rotation_rad`` is the direction of the ``a`` semi-axis measured from
north towards east (a compass bearing). Paparazzi's ``alpha`` (ENU) rotates its ``a`` axis
clockwise from east, so ``rotation_rad = alpha + π/2`` (mod π).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import ClassVar, Literal

import numpy as np
from scipy.special import ellipe

Direction = Literal["cw", "ccw"]
FieldEval = tuple[float, float, float, float, float, float]
"""``(φ, ∂φ/∂n, ∂φ/∂e, ∂²φ/∂n², ∂²φ/∂n∂e, ∂²φ/∂e²)`` as plain floats."""

_LAP_SAMPLES = 512  # trapezoid on a periodic integrand: spectrally accurate
_TINY = 1e-12


def _sign_of(direction: str) -> int:
    if direction == "ccw":
        return 1
    if direction == "cw":
        return -1
    raise ValueError(f"direction must be 'cw' or 'ccw', got {direction!r}")


def ground_speed_along(tn: np.ndarray, te: np.ndarray, airspeed_mps: float,
                        wind_ne_mps: np.ndarray) -> np.ndarray:
    """Ground speed along unit tangents (tn, te) at constant airspeed in constant wind.

    Solves ``|V_g t̂ − d| = s`` for ``V_g > 0`` (the aircraft crabs into the wind):
    ``V_g = t̂·d + √(s² − |d|² + (t̂·d)²)``. Valid for ``|d| < s``.
    """
    wn, we = float(wind_ne_mps[0]), float(wind_ne_mps[1])
    td = tn * wn + te * we
    ground_speed_mps: np.ndarray = td + np.sqrt(airspeed_mps**2 - (wn * wn + we * we) + td * td)
    return ground_speed_mps


def _leg_times_s(pts: np.ndarray, airspeed_mps: float, wind_ne_mps: np.ndarray
                 ) -> np.ndarray:
    """The time from each point of a closed polygon to the next, flown straight."""
    d = np.roll(pts, -1, axis=0) - pts
    length = np.hypot(d[:, 0], d[:, 1])
    safe = np.where(length > 0.0, length, 1.0)
    vg = ground_speed_along(d[:, 0] / safe, d[:, 1] / safe, airspeed_mps, wind_ne_mps)
    times_s: np.ndarray = length / vg
    return times_s


def _check_flyable(airspeed_mps: float, wind_ne_mps: np.ndarray) -> bool:
    if not airspeed_mps > 0.0:
        raise ValueError(f"airspeed_mps must be > 0, got {airspeed_mps}")
    return math.hypot(float(wind_ne_mps[0]), float(wind_ne_mps[1])) < airspeed_mps


class Tee(ABC):
    """Common interface of a TEE. Subclasses are frozen dataclasses.

    ``params`` is always a 1-D float64 array ordered as :attr:`param_names`.
    """

    __slots__ = ()
    param_names: ClassVar[tuple[str, ...]]

    @property
    @abstractmethod
    def tangent_sign(self) -> int:
        """``s`` in ``ṗ_d = s·E∇φ − k_e φ ∇φ``: +1 counter-clockwise, −1 clockwise."""

    @abstractmethod
    def nominal_params(self) -> np.ndarray:
        """The tunable parameters as configured (ordered as ``param_names``)."""

    @abstractmethod
    def field_eval(self, north_m: float, east_m: float, params: np.ndarray) -> FieldEval:
        """φ, its gradient and Hessian at one point, as floats (the guidance fast path)."""

    @abstractmethod
    def length_m(self, params: np.ndarray) -> float:
        """Length of one lap of the path (``inf`` for an unbounded line)."""

    @abstractmethod
    def lap_period_s(self, params: np.ndarray, airspeed_mps: float,
                     wind_ne_mps: np.ndarray) -> float:
        """Time for one lap at constant airspeed in constant wind (``inf`` if impossible)."""

    @abstractmethod
    def distance_m(self, p: np.ndarray, params: np.ndarray) -> float:
        """Signed Euclidean distance from ``p`` to the curve (same sign as φ)."""

    def phi(self, p: np.ndarray, params: np.ndarray) -> float:
        """φ(p): zero on the path, metres-scaled (see the module docstring)."""
        return self.field_eval(float(p[0]), float(p[1]), params)[0]

    def grad(self, p: np.ndarray, params: np.ndarray) -> np.ndarray:
        """∇φ(p) as a (2,) array [∂/∂north, ∂/∂east]."""
        ev = self.field_eval(float(p[0]), float(p[1]), params)
        return np.array([ev[1], ev[2]])

    def hess(self, p: np.ndarray, params: np.ndarray) -> np.ndarray:
        """Hessian of φ at p as a symmetric (2, 2) array."""
        ev = self.field_eval(float(p[0]), float(p[1]), params)
        return np.array([[ev[3], ev[4]], [ev[4], ev[5]]])

    def lap_points(self, params: np.ndarray, airspeed_mps: float, wind_ne_mps: np.ndarray,
                   n: int = 64) -> tuple[np.ndarray, np.ndarray] | None:
        """``n`` points of one lap in the order of travel (N×2, north and east) and the
        time flown from each to the next at constant airspeed in the wind (s); None for
        an open path, or when ``|wind| ≥ airspeed``."""
        return None


@dataclass(frozen=True, slots=True)
class Ellipse(Tee):
    """Ellipse centred at (``centre_n_m``, ``centre_e_m``) with semi-axes ``a_m`` along the
    bearing ``rotation_rad`` and ``b_m`` across it, flown in ``direction``.

    Tunable parameters: ``("a_m", "b_m")``. φ = √(ab)·(ρ − 1), ρ the elliptic radius.
    """

    centre_n_m: float
    centre_e_m: float
    a_m: float
    b_m: float
    rotation_rad: float = 0.0
    direction: Direction = "cw"
    _cos: float = field(init=False, repr=False, compare=False)
    _sin: float = field(init=False, repr=False, compare=False)
    _s: int = field(init=False, repr=False, compare=False)

    param_names: ClassVar[tuple[str, ...]] = ("a_m", "b_m")

    def __post_init__(self) -> None:
        if not (self.a_m > 0.0 and self.b_m > 0.0):
            raise ValueError(f"semi-axes must be > 0, got a={self.a_m}, b={self.b_m}")
        object.__setattr__(self, "_cos", math.cos(self.rotation_rad))
        object.__setattr__(self, "_sin", math.sin(self.rotation_rad))
        object.__setattr__(self, "_s", _sign_of(self.direction))

    @property
    def tangent_sign(self) -> int:
        return self._s

    def nominal_params(self) -> np.ndarray:
        return np.array([self.a_m, self.b_m], dtype=np.float64)

    def _ab(self, params: np.ndarray) -> tuple[float, float]:
        a, b = float(params[0]), float(params[1])
        if not (a > 0.0 and b > 0.0):
            raise ValueError(f"semi-axes must be > 0, got a={a}, b={b}")
        return a, b

    def to_local(self, north_m: float, east_m: float) -> tuple[float, float]:
        """Coordinates along the ``a`` axis (x) and 90° clockwise from it (y)."""
        dn = north_m - self.centre_n_m
        de = east_m - self.centre_e_m
        return self._cos * dn + self._sin * de, -self._sin * dn + self._cos * de

    def field_eval(self, north_m: float, east_m: float, params: np.ndarray) -> FieldEval:
        a, b = params.tolist()
        if not (a > 0.0 and b > 0.0):
            raise ValueError(f"semi-axes must be > 0, got a={a}, b={b}")
        c = self._cos
        s = self._sin
        dn = north_m - self.centre_n_m
        de = east_m - self.centre_e_m
        x = c * dn + s * de
        y = c * de - s * dn
        ia2 = 1.0 / (a * a)
        ib2 = 1.0 / (b * b)
        qx = x * ia2
        qy = y * ib2
        rho2 = x * qx + y * qy
        scale = math.sqrt(a * b)
        rho = math.sqrt(rho2)
        phi = scale * (rho - 1.0)
        if rho2 < 1e-24:
            # At the centre the gradient direction is undefined: pick the a axis.
            qx = _TINY / a
            qy = 0.0
            rho2 = _TINY * _TINY
            rho = _TINY
        # local gradient k·(qx, qy) and Hessian k·diag(1/a², 1/b²) − k3·q qᵀ
        k = scale / rho
        k3 = k / rho2
        gx = k * qx
        gy = k * qy
        h11 = k * ia2 - k3 * qx * qx
        h12 = -k3 * qx * qy
        h22 = k * ib2 - k3 * qy * qy
        # back to (north, east): ∇_d = Rᵀ∇_q, H_d = Rᵀ H_q R with R = [[c, s], [-s, c]]
        cc = c * c
        ss = s * s
        cs = c * s
        t = 2.0 * cs * h12
        return (phi, c * gx - s * gy, s * gx + c * gy, cc * h11 - t + ss * h22,
                cs * (h11 - h22) + (cc - ss) * h12, ss * h11 + t + cc * h22)

    def length_m(self, params: np.ndarray) -> float:
        """Exact perimeter ``4·a·E(m)``, ``m = 1 − (b/a)²`` (a ≥ b), complete elliptic
        integral of the second kind (``scipy.special.ellipe``)."""
        a, b = self._ab(params)
        hi, lo = max(a, b), min(a, b)
        return float(4.0 * hi * ellipe(1.0 - (lo / hi) ** 2))

    def _samples(self, params: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Unit tangents (direction of travel) and ds/dθ at uniform parametric angles."""
        a, b = self._ab(params)
        th = np.linspace(0.0, 2.0 * math.pi, _LAP_SAMPLES, endpoint=False)
        # local tangent for increasing θ (clockwise seen from above)
        tx = -a * np.sin(th)
        ty = b * np.cos(th)
        tn = self._cos * tx - self._sin * ty
        te = self._sin * tx + self._cos * ty
        ds = np.hypot(tn, te)
        sgn = -float(self._s)  # θ increasing is cw = s = −1
        return sgn * tn / ds, sgn * te / ds, ds

    def lap_period_s(self, params: np.ndarray, airspeed_mps: float,
                     wind_ne_mps: np.ndarray) -> float:
        """∮ ds / V_g(s) with V_g the ground speed along the tangent while crabbing at
        constant airspeed in constant wind. ``inf`` when ``|wind| ≥ airspeed``."""
        if not _check_flyable(airspeed_mps, wind_ne_mps):
            return math.inf
        tn, te, ds = self._samples(params)
        vg = ground_speed_along(tn, te, airspeed_mps, wind_ne_mps)
        return float(np.sum(ds / vg) * (2.0 * math.pi / _LAP_SAMPLES))

    def lap_points(self, params: np.ndarray, airspeed_mps: float, wind_ne_mps: np.ndarray,
                   n: int = 64) -> tuple[np.ndarray, np.ndarray] | None:
        if not _check_flyable(airspeed_mps, wind_ne_mps):
            return None
        a, b = self._ab(params)
        th = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
        if self._s > 0:  # counter-clockwise: θ decreasing
            th = -th
        x, y = a * np.cos(th), b * np.sin(th)
        pts = np.stack([self.centre_n_m + self._cos * x - self._sin * y,
                        self.centre_e_m + self._sin * x + self._cos * y], axis=1)
        return pts, _leg_times_s(pts, airspeed_mps, wind_ne_mps)

    def distance_m(self, p: np.ndarray, params: np.ndarray) -> float:
        """Signed Euclidean distance to the ellipse (positive outside), to ~1e-9 relative.

        Closest point by the Lagrange condition ``x_i = a_i² y_i / (t + a_i²)``, the root
        found by bisection on the scaled secular equation (robust, no initial guess).
        """
        a, b = self._ab(params)
        x, y = self.to_local(float(p[0]), float(p[1]))
        return _ellipse_signed_distance(abs(x), abs(y), a, b)


def _ellipse_signed_distance(y0: float, y1: float, a: float, b: float) -> float:
    """Signed distance from (y0, y1) ≥ 0 to x²/a² + y²/b² = 1."""
    if a < b:
        y0, y1, a, b = y1, y0, b, a
    if a - b <= 1e-12 * a:
        return math.hypot(y0, y1) - a
    # a coordinate within 1e-12 of the size is an axis (changes the distance by < 1e-12·a
    # and keeps the bisection below within ~100 halvings of full precision)
    if y1 < 1e-12 * b:
        y1 = 0.0
    if y0 < 1e-12 * a:
        y0 = 0.0
    z0 = y0 / a
    z1 = y1 / b
    g = z0 * z0 + z1 * z1 - 1.0
    sign = 1.0 if g >= 0.0 else -1.0
    if y1 > 0.0:
        if y0 > 0.0:
            if g == 0.0:
                return 0.0
            # Bisection on σ = 1 + t/b² > 0 (full relative precision near the centre):
            # G(σ) = (r0·z0 / (σ + r0 − 1))² + (z1/σ)² − 1, decreasing, root in [z1, σ_hi].
            r0 = (a / b) ** 2
            r0m1 = (a - b) * (a + b) / (b * b)
            n0 = r0 * z0
            lo = z1
            hi = math.hypot(n0, z1) if g > 0.0 else 1.0
            sig = 0.5 * (lo + hi)
            for _ in range(400):
                sig = 0.5 * (lo + hi)
                if sig in (lo, hi):
                    break
                ra = n0 / (sig + r0m1)
                rb = z1 / sig
                gs = ra * ra + rb * rb - 1.0
                if gs > 0.0:
                    lo = sig
                elif gs < 0.0:
                    hi = sig
                else:
                    break
            x0 = r0 * y0 / (sig + r0m1)
            x1 = y1 / sig
            return sign * math.hypot(x0 - y0, x1 - y1)
        return sign * abs(y1 - b)
    # on the major axis
    num = a * y0
    den = a * a - b * b
    if num < den:
        x0 = a * num / den
        x1 = b * math.sqrt(max(0.0, 1.0 - (x0 / a) ** 2))
        return sign * math.hypot(x0 - y0, x1)
    return sign * abs(y0 - a)


@dataclass(frozen=True, slots=True)
class Circle(Tee):
    """Circle of radius ``radius_m`` about (``centre_n_m``, ``centre_e_m``).

    Tunable parameters: ``("radius_m",)``. φ = |p − c| − R (exact signed distance).
    """

    centre_n_m: float
    centre_e_m: float
    radius_m: float
    direction: Direction = "cw"
    _s: int = field(init=False, repr=False, compare=False)

    param_names: ClassVar[tuple[str, ...]] = ("radius_m",)

    def __post_init__(self) -> None:
        if not self.radius_m > 0.0:
            raise ValueError(f"radius_m must be > 0, got {self.radius_m}")
        object.__setattr__(self, "_s", _sign_of(self.direction))

    @property
    def tangent_sign(self) -> int:
        return self._s

    def nominal_params(self) -> np.ndarray:
        return np.array([self.radius_m], dtype=np.float64)

    def _r(self, params: np.ndarray) -> float:
        r = float(params[0])
        if not r > 0.0:
            raise ValueError(f"radius_m must be > 0, got {r}")
        return r

    def field_eval(self, north_m: float, east_m: float, params: np.ndarray) -> FieldEval:
        radius = self._r(params)
        dn = north_m - self.centre_n_m
        de = east_m - self.centre_e_m
        r2 = dn * dn + de * de
        if r2 < (_TINY * radius) ** 2:
            dn, de, r2 = _TINY * radius, 0.0, (_TINY * radius) ** 2
        r = math.sqrt(r2)
        un, ue = dn / r, de / r
        ir = 1.0 / r
        return (r - radius, un, ue, (1.0 - un * un) * ir, -un * ue * ir,
                (1.0 - ue * ue) * ir)

    def length_m(self, params: np.ndarray) -> float:
        return 2.0 * math.pi * self._r(params)

    def lap_period_s(self, params: np.ndarray, airspeed_mps: float,
                     wind_ne_mps: np.ndarray) -> float:
        """As :meth:`Ellipse.lap_period_s` (``inf`` when ``|wind| ≥ airspeed``)."""
        if not _check_flyable(airspeed_mps, wind_ne_mps):
            return math.inf
        radius = self._r(params)
        th = np.linspace(0.0, 2.0 * math.pi, _LAP_SAMPLES, endpoint=False)
        sgn = -float(self._s)
        vg = ground_speed_along(-sgn * np.sin(th), sgn * np.cos(th), airspeed_mps,
                                 wind_ne_mps)
        return float(np.sum(radius / vg) * (2.0 * math.pi / _LAP_SAMPLES))

    def lap_points(self, params: np.ndarray, airspeed_mps: float, wind_ne_mps: np.ndarray,
                   n: int = 64) -> tuple[np.ndarray, np.ndarray] | None:
        if not _check_flyable(airspeed_mps, wind_ne_mps):
            return None
        radius = self._r(params)
        th = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False) * -float(self._s)  # cw: θ up
        pts = np.stack([self.centre_n_m + radius * np.cos(th),
                        self.centre_e_m + radius * np.sin(th)], axis=1)
        return pts, _leg_times_s(pts, airspeed_mps, wind_ne_mps)

    def distance_m(self, p: np.ndarray, params: np.ndarray) -> float:
        return math.hypot(float(p[0]) - self.centre_n_m,
                          float(p[1]) - self.centre_e_m) - self._r(params)


@dataclass(frozen=True, slots=True)
class Line(Tee):
    """Straight line through (``point_n_m``, ``point_e_m``) flown along the bearing
    ``course_rad`` (from north towards east).

    No tunable parameters (``params`` is an empty array). φ = (p − p₀)·n̂ with
    ``n̂ = [−sin χ, cos χ]``: the signed distance, positive to the right of the direction
    of travel, and ``E n̂`` is the direction of travel, so ``tangent_sign`` is +1.

    ``segment_length_m`` optionally describes a finite leg starting at the point: it only
    affects :meth:`length_m` and :meth:`lap_period_s` (one pass over the leg); the field is
    the infinite line. Without it, both return ``inf``.
    """

    point_n_m: float
    point_e_m: float
    course_rad: float
    segment_length_m: float | None = None
    _nn: float = field(init=False, repr=False, compare=False)
    _ne: float = field(init=False, repr=False, compare=False)

    param_names: ClassVar[tuple[str, ...]] = ()

    def __post_init__(self) -> None:
        if self.segment_length_m is not None and not self.segment_length_m > 0.0:
            raise ValueError(f"segment_length_m must be > 0, got {self.segment_length_m}")
        object.__setattr__(self, "_nn", -math.sin(self.course_rad))
        object.__setattr__(self, "_ne", math.cos(self.course_rad))

    @property
    def tangent_sign(self) -> int:
        return 1

    def nominal_params(self) -> np.ndarray:
        return np.zeros(0, dtype=np.float64)

    def field_eval(self, north_m: float, east_m: float, params: np.ndarray) -> FieldEval:
        phi = (north_m - self.point_n_m) * self._nn + (east_m - self.point_e_m) * self._ne
        return phi, self._nn, self._ne, 0.0, 0.0, 0.0

    def length_m(self, params: np.ndarray) -> float:
        return math.inf if self.segment_length_m is None else float(self.segment_length_m)

    def lap_period_s(self, params: np.ndarray, airspeed_mps: float,
                     wind_ne_mps: np.ndarray) -> float:
        """One pass over the segment at the ground speed along the course; ``inf`` for an
        unbounded line or when ``|wind| ≥ airspeed``."""
        if self.segment_length_m is None or not _check_flyable(airspeed_mps, wind_ne_mps):
            return math.inf
        vg = ground_speed_along(np.array([self._ne]), np.array([-self._nn]),
                                 airspeed_mps, wind_ne_mps)
        return float(self.segment_length_m / vg[0])

    def distance_m(self, p: np.ndarray, params: np.ndarray) -> float:
        return self.field_eval(float(p[0]), float(p[1]), params)[0]

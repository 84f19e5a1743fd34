"""Paparazzi's on-board navigation as the SITL flies it: a flight plan and its GVF ellipse.

docs/paparazzi.md rows "The navigation loop", "The GVF law and its gains" and "The flight
plan". Written from reading ``sw/airborne/modules/guidance/gvf/gvf.c`` (``gvf_init``,
``gvf_control_2D``, ``gvf_ellipse_XY``, ``gvf_ellipse_wp``),
``trajectories/gvf_ellipse.c`` (``gvf_ellipse_info``, the defaults) and
``firmwares/fixedwing/autopilot_static.h`` (``NAVIGATION_FREQUENCY``); no code of theirs.

* The flight plan is a list of blocks by name, each a ``circle`` around a waypoint (the
  standby) or a ``gvf_ellipse`` call, ``gvf_ellipse_wp(WP, gvf_ellipse_par.a,
  gvf_ellipse_par.b, gvf_ellipse_par.alpha)``: the waypoint is the centre, and the settings
  are read again at every navigation cycle, so a PARAM_SET is flown at the next one.
* The navigation runs at ``NAVIGATION_FREQUENCY`` (4 Hz by default on a fixed-wing); its
  roll setpoint is held in between and flown by the SITL's inner loops (sim/autopilot.py,
  ArduPlane-like: Paparazzi's own attitude and throttle loops are not modelled).
* The ellipse field is Paparazzi's own, ``Φ = (x_el/a)² + (y_el/b)² − 1`` in ENU with its
  ``alpha`` rotation (radians), flown by the core's GVF law
  (:func:`emplan_mav.core.guidance.gvf.guidance_step`) with the gains Paparazzi passes:
  ``k_e = gvf_ellipse_par.ke``, the course gain ``k_n = gvf_ellipse_par.kn`` (both 1 by
  default) and the direction ``s = (int) gvf_control.s`` (1 by default: clockwise seen from
  above). a or b under 1 m flies the 60 m circle of ``gvf_ellipse_XY``'s SAFE MODE.
* A ``gvf_line`` block is ``gvf_line_wp1_wp2(WP1, WP2)`` (``gvf.c``, read at
  ``3d79153821e811a68ea62db08a13105173748bd3``; ``trajectories/gvf_line.c``'s
  ``gvf_line_info`` at ``d146f615250de037b3a8cc79ad8df424fea53254``): the infinite line
  through WP1 on the heading ``atan2f(x2 − x1, y2 − y1)``, ``Φ = −(x − x1) cos h + (y − y1)
  sin h``, flown with ``k_e = 1e-2 · gvf_line_par.ke`` and ``k_n = gvf_line_par.kn`` (1, 1 by
  default); ``gvf_line_XY_heading`` first sets ``gvf_control.s = 1`` (``gvf_set_direction``),
  which stays set for the blocks after it.
* The plan's ``settings`` are the airframe's initial values of settings (its ``<define>``
  of ``GVF_ELLIPSE_A``, ``_B``, ``_ALPHA``…, the ``#ifndef`` defaults otherwise), and its
  ``deroutes`` the operator's block changes from the GCS at given times (the harness's, not
  the firmware's: docs/paparazzi.md row "The operator's deroute").

Pure: no I/O, explicit time; the bridge calls :meth:`GvfNavigator.step`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import yaml

from emplan_mav.core.guidance.gvf import GuidanceGains, guidance_step
from emplan_mav.core.guidance.paths import FieldEval, Tee
from emplan_sim import autopilot as ap
from emplan_sim.paparazzi_params import ParamTable

NAVIGATION_FREQUENCY_HZ = 4.0
"""``autopilot_static.h``: a fixed-wing's default ``NAVIGATION_FREQUENCY``."""
SAFE_MODE_AXIS_M = 60.0
"""``gvf_ellipse_XY``: a or b below 1 m flies a circle of this radius."""
#: the GVF settings the navigation reads (gvf_module.xml's variables)
VAR_S = "gvf_control.s"
VAR_KE = "gvf_ellipse_par.ke"
VAR_KN = "gvf_ellipse_par.kn"
VAR_A = "gvf_ellipse_par.a"
VAR_B = "gvf_ellipse_par.b"
VAR_ALPHA = "gvf_ellipse_par.alpha"
GVF_CONTROL_DEFAULTS: Mapping[str, float] = {VAR_S: 1.0}
"""``gvf_init``: ``gvf_control.s = 1`` (and ``ke = kn = 1``, which the ellipse overwrites)."""
VAR_LINE_KE = "gvf_line_par.ke"
VAR_LINE_KN = "gvf_line_par.kn"
GVF_LINE_DEFAULTS: Mapping[str, float] = {VAR_LINE_KE: 1.0, VAR_LINE_KN: 1.0}
"""``gvf_line.c``: ``GVF_LINE_KE``, ``GVF_LINE_KN`` default to 1."""
LINE_KE_SCALE = 1e-2
"""``gvf_line``: ``gvf_control_2D(1e-2 * gvf_line_par.ke, gvf_line_par.kn, …)``."""
_KE_FLOOR = 1e-9  # the core's gains want k_e > 0; Paparazzi takes 0 (a pure tangent field)

BlockKind = Literal["circle", "gvf_ellipse", "gvf_line"]
_KINDS: tuple[BlockKind, ...] = ("circle", "gvf_ellipse", "gvf_line")


@dataclass(frozen=True, slots=True)
class Waypoint:
    """A flight-plan waypoint: ``x_m`` east, ``y_m`` north of the SITL's start (ENU, as a
    Paparazzi flight plan writes them)."""

    name: str
    x_m: float
    y_m: float


@dataclass(frozen=True, slots=True)
class Block:
    """One block: ``circle`` (the standby: the SITL's loiter law around ``wp``, clockwise,
    ``radius_m``), ``gvf_ellipse`` (``gvf_ellipse_wp(wp, a, b, alpha)`` from the
    settings) or ``gvf_line`` (``gvf_line_wp1_wp2(wp, wp2)``)."""

    name: str
    kind: BlockKind
    wp: str
    radius_m: float = 80.0
    wp2: str | None = None


@dataclass(frozen=True, slots=True)
class Deroute:
    """The operator's deroute from the GCS: the flight plan goes to ``block`` at ``at_s``
    (a scripted harness action, not the firmware's)."""

    at_s: float
    block: str


@dataclass(frozen=True, slots=True)
class FlightPlan:
    waypoints: tuple[Waypoint, ...]
    blocks: tuple[Block, ...]
    #: the airframe's initial values of settings, by variable (``gvf_ellipse_par.a``…)
    settings: Mapping[str, float] = field(default_factory=dict)
    deroutes: tuple[Deroute, ...] = ()

    def __post_init__(self) -> None:
        if not self.blocks:
            raise ValueError("a flight plan has at least one block")
        names = {w.name for w in self.waypoints}
        for b in self.blocks:
            if b.wp not in names:
                raise ValueError(f"block {b.name!r}: no waypoint {b.wp!r}")
            if b.kind not in _KINDS:
                raise ValueError(f"block {b.name!r}: kind must be one of {', '.join(_KINDS)}")
            if b.kind == "circle" and not b.radius_m > 0:
                raise ValueError(f"block {b.name!r}: radius_m must be > 0")
            if b.kind == "gvf_line":
                if b.wp2 not in names:
                    raise ValueError(f"block {b.name!r}: no waypoint {b.wp2!r}")
                w1, w2 = self.waypoint(b.wp), self.waypoint(b.wp2)
                if (w1.x_m, w1.y_m) == (w2.x_m, w2.y_m):
                    raise ValueError(f"block {b.name!r}: the line's two waypoints coincide")
        block_names = {b.name for b in self.blocks}
        for d in self.deroutes:
            if d.block not in block_names or not d.at_s >= 0:
                raise ValueError(f"deroute {d}: a block of the plan, at_s >= 0")
        for var, v in self.settings.items():
            if not math.isfinite(v):
                raise ValueError(f"setting {var!r}: not a finite number")

    @property
    def block_names(self) -> tuple[str, ...]:
        return tuple(b.name for b in self.blocks)

    def waypoint(self, name: str) -> Waypoint:
        return next(w for w in self.waypoints if w.name == name)

    def block_index(self, name: str) -> int:
        return self.block_names.index(name)


DEFAULT_FLIGHT_PLAN = FlightPlan(
    waypoints=(Waypoint("STDBY", 0.0, 0.0), Waypoint("SURVEY", 0.0, 300.0)),
    blocks=(Block("standby", "circle", "STDBY", 80.0),
            Block("survey", "gvf_ellipse", "SURVEY")))
"""Block 0 ``standby`` (a circle of 80 m around the start), block 1 ``survey`` (the GVF
ellipse around SURVEY, 300 m north of the start)."""


def load_flight_plan(path: str | Path) -> FlightPlan:
    """A flight plan from YAML::

        waypoints: {STDBY: {x_m: 0, y_m: 0}, SURVEY: {x_m: 0, y_m: 300}, ...}
        settings: {gvf_ellipse_par.alpha: -1.0472}    # optional: initial values
        blocks:
          - {name: standby, circle: STDBY, radius_m: 80}
          - {name: survey, gvf_ellipse: SURVEY}
          - {name: land, gvf_line: [LAND1, LAND2]}
        deroutes: [{at_s: 20, block: survey}]          # optional: the operator's
    """
    raw: Any = yaml.safe_load(Path(path).read_text(encoding="utf-8"))
    keys = {"waypoints", "blocks", "settings", "deroutes"}
    if not isinstance(raw, dict) or set(raw) - keys:
        raise ValueError(f"{path}: a flight plan has the keys {', '.join(sorted(keys))} only")
    wps = tuple(Waypoint(str(n), float(v["x_m"]), float(v["y_m"]))
                for n, v in dict(raw.get("waypoints") or {}).items())
    blocks = []
    for b in raw.get("blocks") or ():
        kinds = [k for k in _KINDS if k in b]
        if len(kinds) != 1 or "name" not in b:
            raise ValueError(f"{path}: each block has a name and one of {', '.join(_KINDS)}")
        kind: BlockKind = kinds[0]
        if kind == "gvf_line":
            pair = b[kind]
            if not isinstance(pair, list) or len(pair) != 2:
                raise ValueError(f"{path}: block {b['name']!r}: gvf_line: [WP1, WP2]")
            blocks.append(Block(str(b["name"]), kind, str(pair[0]), wp2=str(pair[1])))
            continue
        blocks.append(Block(str(b["name"]), kind, str(b[kind]),
                            float(b.get("radius_m", 80.0))))
    settings = {str(k): float(v) for k, v in dict(raw.get("settings") or {}).items()}
    deroutes = tuple(Deroute(float(d["at_s"]), str(d["block"]))
                     for d in raw.get("deroutes") or ())
    return FlightPlan(wps, tuple(blocks), settings, deroutes)


class _SteeringField(Tee):
    """A field the SITL's navigation steers by: the core's GVF law needs its value,
    gradient and Hessian only; nothing measures or times it (the daemon's own TEEs do)."""

    __slots__ = ()

    def length_m(self, params: np.ndarray) -> float:
        raise NotImplementedError("the SITL's field only steers")

    def lap_period_s(self, params: np.ndarray, airspeed_mps: float,
                     wind_ne_mps: np.ndarray) -> float:
        raise NotImplementedError("the SITL's field only steers")

    def distance_m(self, p: np.ndarray, params: np.ndarray) -> float:
        raise NotImplementedError("the SITL's field only steers")


@dataclass(frozen=True, slots=True)
class PprzEllipseField(_SteeringField):
    """Paparazzi's ellipse TEE (``gvf_ellipse_info``), in the core's (north, east) terms.

    ``params`` = (a, b, alpha). In ENU (x east, y north) around the centre:
    ``x_el = x cos α − y sin α``, ``y_el = x sin α + y cos α``,
    ``Φ = (x_el/a)² + (y_el/b)² − 1`` (not metre-scaled: ``k_e`` means what it means on
    board). Paparazzi's ``s`` turns ENU's E the other way from the core's NED one, so the
    core's tangent sign is ``−s``.
    """

    centre_x_m: float
    centre_y_m: float
    s: int

    @property
    def tangent_sign(self) -> int:
        return -self.s

    def nominal_params(self) -> np.ndarray:
        return np.array([80.0, 80.0, 0.0])

    def field_eval(self, north_m: float, east_m: float, params: np.ndarray) -> FieldEval:
        a, b, alpha = (float(v) for v in params)
        ca, sa = math.cos(alpha), math.sin(alpha)
        x, y = east_m - self.centre_x_m, north_m - self.centre_y_m
        xel = x * ca - y * sa
        yel = x * sa + y * ca
        ia2, ib2 = 1.0 / (a * a), 1.0 / (b * b)
        phi = xel * xel * ia2 + yel * yel * ib2 - 1.0
        nx = 2.0 * xel * ia2 * ca + 2.0 * yel * ib2 * sa  # ∂Φ/∂x (east)
        ny = 2.0 * yel * ib2 * ca - 2.0 * xel * ia2 * sa  # ∂Φ/∂y (north)
        h11 = 2.0 * (ca * ca * ia2 + sa * sa * ib2)  # ∂²/∂x²
        h12 = 2.0 * sa * ca * (ib2 - ia2)
        h22 = 2.0 * (sa * sa * ia2 + ca * ca * ib2)  # ∂²/∂y²
        return phi, ny, nx, h22, h12, h11


@dataclass(frozen=True, slots=True)
class PprzLineField(_SteeringField):
    """Paparazzi's line TEE (``gvf_line_info``), in the core's (north, east) terms.

    No params. Through (``x1_m`` east, ``y1_m`` north) on the heading ``heading_rad``
    (from north towards east, ``atan2f(zx, zy)``): ``Φ = −(x − x1) cos h + (y − y1) sin h``,
    ``∇Φ = (−cos h, sin h)`` (east, north), no Hessian. As for the ellipse the core's
    tangent sign is ``−s``; ``s`` = 1 (``gvf_line_XY_heading`` sets it) flies along h.
    """

    x1_m: float
    y1_m: float
    heading_rad: float
    s: int

    @property
    def tangent_sign(self) -> int:
        return -self.s

    def nominal_params(self) -> np.ndarray:
        return np.zeros(0, dtype=np.float64)

    def field_eval(self, north_m: float, east_m: float, params: np.ndarray) -> FieldEval:
        ch, sh = math.cos(self.heading_rad), math.sin(self.heading_rad)
        phi = -(east_m - self.x1_m) * ch + (north_m - self.y1_m) * sh
        return phi, sh, -ch, 0.0, 0.0, 0.0


@dataclass(frozen=True, slots=True)
class EllipseCall:
    """What one ``gvf_ellipse_wp`` call flew with (after SAFE MODE)."""

    centre_x_m: float
    centre_y_m: float
    a_m: float
    b_m: float
    alpha_rad: float
    ke: float
    kn: float
    s: int
    phi: float


class GvfNavigator:
    """The flight plan's navigation at ``NAVIGATION_FREQUENCY``: a roll setpoint per cycle."""

    def __init__(self, plan: FlightPlan, settings: ParamTable, params: ap.AutopilotParams,
                 frequency_hz: float = NAVIGATION_FREQUENCY_HZ) -> None:
        self.plan = plan
        self.settings = settings
        self.params = params
        self.period_s = 1.0 / frequency_hz
        self.next_t_s = 0.0
        self.roll_rad = 0.0
        self.cycles = 0
        #: the last ellipse call's arguments (None while no ellipse block has run)
        self.last_call: EllipseCall | None = None
        #: the last line call's Φ (metres to the left of the line; None: none has run)
        self.last_line_phi: float | None = None

    def _setting(self, var: str, default: float) -> float:
        try:
            return self.settings.value(self.settings.variables.index(var))
        except ValueError:  # the airframe lacks that setting: the C default stands
            return default

    def due(self, t_s: float) -> bool:
        return t_s + 1e-9 >= self.next_t_s

    def step(self, t_s: float, block: int, nav: ap.NavInput, pitch_rad: float,
             airspeed_mps: float) -> float:
        """One navigation cycle in ``block``: the new roll setpoint (also kept)."""
        self.next_t_s += self.period_s
        if self.next_t_s <= t_s:
            self.next_t_s = t_s + self.period_s
        self.cycles += 1
        b = self.plan.blocks[block]
        wp = self.plan.waypoint(b.wp)
        if b.kind == "circle":
            self.roll_rad = ap.loiter_roll(nav, (wp.y_m, wp.x_m), b.radius_m, True,
                                           self.params)
            return self.roll_rad
        if b.kind == "gvf_line":
            assert b.wp2 is not None
            w2 = self.plan.waypoint(b.wp2)
            self.settings.assign(VAR_S, 1.0)  # gvf_line_XY_heading: gvf_set_direction(1)
            heading = math.atan2(w2.x_m - wp.x_m, w2.y_m - wp.y_m)
            line = PprzLineField(wp.x_m, wp.y_m, heading, 1)
            lke = LINE_KE_SCALE * self._setting(VAR_LINE_KE, 1.0)
            lkn = self._setting(VAR_LINE_KN, 1.0)
            sp = guidance_step(
                t_s, np.array([nav.north_m, nav.east_m]), np.array([nav.vn_mps, nav.ve_mps]),
                pitch_rad, line, np.zeros(0),
                GuidanceGains(k_e=max(lke, _KE_FLOOR), k_d=max(lkn, 0.0)),
                max(airspeed_mps, 1.0), self.params.bank_limit_rad)
            self.last_line_phi = sp.phi
            self.roll_rad = sp.roll_rad
            return self.roll_rad
        a = self._setting(VAR_A, 80.0)
        bb = self._setting(VAR_B, 80.0)
        alpha = self._setting(VAR_ALPHA, 0.0)
        if a < 1.0 or bb < 1.0:  # SAFE MODE
            a = bb = SAFE_MODE_AXIS_M
        ke = self._setting(VAR_KE, 1.0)
        kn = self._setting(VAR_KN, 1.0)
        s = int(self._setting(VAR_S, 1.0))  # int s = gvf_control.s
        field = PprzEllipseField(wp.x_m, wp.y_m, s)
        sp = guidance_step(
            t_s, np.array([nav.north_m, nav.east_m]), np.array([nav.vn_mps, nav.ve_mps]),
            pitch_rad, field, np.array([a, bb, alpha]),
            GuidanceGains(k_e=max(ke, _KE_FLOOR), k_d=max(kn, 0.0)),
            max(airspeed_mps, 1.0), self.params.bank_limit_rad)
        self.last_call = EllipseCall(wp.x_m, wp.y_m, a, bb, alpha, ke, kn, s, sp.phi)
        self.roll_rad = sp.roll_rad
        return self.roll_rad

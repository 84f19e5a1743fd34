"""Whether a mission's figures make physical sense beyond each field's own bounds: the
pack's energy per kilogram of vehicle and its endurance (a unit slip named as such), and
a reach point the flown path comes near. Called by the parser (``parse.py``) with the node
an error is reported at.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from emplan_mav.core.mission.model import LINE_PASS_WIDTH_M, Mission, PathKind, PathSpec, StageEnd
from emplan_mav.core.strict_yaml import Node

#: Bounds on the pack's energy per kilogram of the whole vehicle (``vehicle.mass_kg``). A
#: pack holds at most what its cells do: LiPo packs 100-200 Wh/kg, Li-ion (18650/21700)
#: packs up to about 250, silicon-anode cells about 450 Wh/kg; and the pack weighs less
#: than the vehicle: beyond 500 Wh/kg of vehicle mass no battery can be. At the other end
#: a flight pack is rarely under 10 % of an electric aircraft's mass (20-40 % is usual) at
#: 100 Wh/kg or more, about 10 Wh/kg of vehicle; below 2 Wh/kg it is no flight pack.
SPECIFIC_ENERGY_WH_PER_KG = (2.0, 500.0)
#: Bounds on the endurance at minimum QoS by the flight power guess: under a minute is no
#: flight; over 24 h is beyond a battery-electric aircraft (at 300 Wh/kg, half the mass in
#: pack, L/D 15 and 50 % efficiency a 15 m/s aircraft flies about 8 h).
ENDURANCE_S = (60.0, 24 * 3600.0)
#: the typical figures a slip is matched against: about 30 Wh/kg of vehicle, 1 h
_TYPICAL_WH_PER_KG = 30.0
_TYPICAL_ENDURANCE_S = 3600.0


def _fig(x: float) -> str:
    """A figure to three significant digits, without an exponent."""
    return f"{x:.0f}" if abs(x) >= 100 else f"{x:.3g}" if abs(x) >= 0.01 else f"{x:.1e}"


def _duration(t_s: float) -> str:
    return (f"{t_s:.0f} s" if t_s < 120 else f"{t_s / 60:.1f} min" if t_s < 7200
            else f"{t_s / 3600:.1f} h")


def _capacity_slip(key: str, value: float, nominal_v: float,
                   plausible: Callable[[float], float | None]) -> str:
    """': is X the ... figure? ...' naming the likeliest unit slip of ``key: value``.

    ``plausible(wh)`` is None for an implausible capacity, else how far (in log) it is from
    a typical one; the closest reading of the figure in another unit wins."""
    readings = ([("mAh", "capacity_mah", value), ("Ah", "capacity_mah", value * 1000.0)]
                if key == "capacity_wh" else
                [("Ah", "capacity_mah", value * 1000.0), ("Wh", "capacity_wh", value)])
    scored = []
    for unit, k, v in readings:
        wh = v / 1000.0 * nominal_v if k == "capacity_mah" else v
        d = plausible(wh)
        if d is not None:
            scored.append((d, unit, k, v, wh))
    if not scored:
        return ": check the figure and its unit"
    _, unit, k, v, wh = min(scored)
    return (f": is {value:g} the {unit} figure? {k}: {v:g} is {_fig(wh)} Wh"
            + (f" at {nominal_v:g} V" if k == "capacity_mah" else ""))


def check_specific_energy(n: Node, key: str, value: float, wh: float, *, nominal_v: float,
                           mass_kg: float | None) -> None:
    if mass_kg is None:
        return
    lo, hi = SPECIFIC_ENERGY_WH_PER_KG
    se = wh / mass_kg
    if lo <= se <= hi:
        return

    def plausible(wh: float) -> float | None:
        x = wh / mass_kg
        return abs(math.log(x / _TYPICAL_WH_PER_KG)) if lo <= x <= hi else None

    given = (f"{value:g} Wh is" if key == "capacity_wh"
             else f"{value:g} mAh at {nominal_v:g} V is {_fig(wh)} Wh,")
    n.fail(f"{given} {_fig(se)} Wh per kg of the vehicle's {mass_kg:g} kg, "
           f"{'more' if se > hi else 'less'} than any flight pack (bounds {lo:g} to {hi:g} "
           f"Wh/kg, missions/README.md){_capacity_slip(key, value, nominal_v, plausible)}")


def check_reachable(n: Node, end: StageEnd, path: PathSpec) -> None:
    """Refuse a reach point that the flown path never comes near: the stage would never end.

    The engine ends a reach when the aircraft is within ``radius_m`` of the point or, on a
    line, when it passes the point within ``LINE_PASS_WIDTH_M`` across the line (the line
    is flown on past its length). A circle or an ellipse is taken at every size its
    tunables allow; the ellipse is sampled, and refused only beyond the sampling's error."""
    assert end.point is not None
    pn, pe = end.point.north_m, end.point.east_m
    dn, de = pn - path.centre.north_m, pe - path.centre.east_m
    c, s = math.cos(math.radians(path.rotation_deg)), math.sin(math.radians(path.rotation_deg))
    if path.kind is PathKind.LINE:
        across = abs(-dn * s + de * c)
        if across > max(LINE_PASS_WIDTH_M, end.radius_m):
            n.fail(f"the reach point is {across:.0f} m off the line {path.name!r}, but a "
                   f"line stage ends only within {LINE_PASS_WIDTH_M:g} m of its line "
                   f"(LINE_PASS_WIDTH_M) or within radius_m = {end.radius_m:g} m of the "
                   "point: this stage would never end")
        return

    def size(name: str, nominal: float) -> tuple[float, float]:
        for t in path.tunables:
            if t.name == name:
                return t.min, t.max
        return nominal, nominal

    if path.kind is PathKind.CIRCLE:
        lo, hi = size("radius_m", path.radius_m)
        d = math.hypot(dn, de)
        gap, tol = max(lo - d, d - hi, 0.0), 0.0
        shape = (f"the circle {path.name!r} (radius {lo:g} m)" if lo == hi else
                 f"the circle {path.name!r} at any radius from {lo:g} to {hi:g} m")
    else:
        (a_lo, a_hi), (b_lo, b_hi) = size("a_m", path.a_m), size("b_m", path.b_m)
        th = np.linspace(0.0, 2.0 * math.pi, 721)[:, None, None]
        a = np.linspace(a_lo, a_hi, 9)[None, :, None]
        b = np.linspace(b_lo, b_hi, 9)[None, None, :]
        x, y = a * np.cos(th), b * np.sin(th)
        gap = float(np.min(np.hypot(c * x - s * y - dn, s * x + c * y - de)))
        # a sampled curve is at most half a step further than the true one
        tol = 0.5 * (2.0 * math.pi * max(a_hi, b_hi) / 720 + (a_hi - a_lo) / 8
                     + (b_hi - b_lo) / 8)
        shape = (f"the ellipse {path.name!r}" + ("" if (a_lo, b_lo) == (a_hi, b_hi)
                                                 else " at any of its tunable sizes"))
    if gap - tol > end.radius_m:
        n.fail(f"the reach point is {gap:.0f} m from {shape}, but the stage ends only within "
               f"radius_m = {end.radius_m:g} m of the point: this stage would never end")


def check_endurance(n: Node, mission: Mission) -> None:
    """Refuse an endurance at minimum QoS outside :data:`ENDURANCE_S` (a unit slip)."""
    from emplan_mav.core.mission.derived import summarize

    s = summarize(mission)
    power_w = s.flight_power_w + s.compute_power_min_w
    if not math.isfinite(power_w) or power_w <= 0:
        return  # no flight power guess: nothing to judge by
    lo, hi = ENDURANCE_S
    if lo <= s.endurance_min_qos_s <= hi:
        return
    b = mission.battery
    key = "capacity_wh" if n.has("capacity_wh") else "capacity_mah"
    value = b.capacity_wh if key == "capacity_wh" else b.capacity_mah
    usable = s.usable_energy_wh / b.capacity_wh

    def plausible(wh: float) -> float | None:
        t = wh * usable * 3600.0 / power_w
        return abs(math.log(t / _TYPICAL_ENDURANCE_S)) if lo <= t <= hi else None

    n.req(key).fail(
        f"the pack lasts {_duration(s.endurance_min_qos_s)} at minimum QoS "
        f"({_fig(s.usable_energy_wh)} Wh above the reserve at {power_w:.1f} W, the flight "
        f"power guess and the least compute power), outside {lo / 60:g} min to "
        f"{hi / 3600:g} h (missions/README.md)"
        f"{_capacity_slip(key, value, b.nominal_voltage_v, plausible)}")

"""The tunables' box the bank limit leaves flyable: the planner may pick only path sizes
whose tightest turn the effective bank limit flies at cruise airspeed in ``check``'s wind
margin (ground speed :data:`~emplan_mav.core.mission.derived.TURN_CHECK_GROUNDSPEED_FACTOR`
× airspeed).

An ellipse's tightest radius of curvature is b²/a (a ≥ b) or a²/b (b ≥ a); over a box of
sizes the tightest is ``min(b_lo²/a_hi, a_lo²/b_hi)``
(:func:`~emplan_mav.core.mission.derived.tightest_radius_m`). The box is tightened before
the problem is assembled, so the planner's problem stays a box (convex): the bounds that
set the tightest turn (b_lo with a_hi, and a_lo with b_hi) are moved towards the mission's
nominal size by one common fraction, the least that makes the box's tightest radius the
required one. A circle's radius_m gets the required radius as its lower bound. Every
sub-box of a flyable box is flyable, so a stage's own bounds are intersected with it
(:meth:`~emplan_mav.core.mission.model.Mission.bound`). When the nominal size itself is not
flyable, no box around it is: the tunables are pinned at the nominal (the mission's path is
flown as written) and the finding says so. docs/algorithm.md, "Flyable path sizes".
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from emplan_mav.core.maths import G_MPS2
from emplan_mav.core.mission.derived import TURN_CHECK_GROUNDSPEED_FACTOR
from emplan_mav.core.mission.model import Bound, Mission, PathKind, PathSpec

#: bisection steps on the common fraction (2⁻⁶⁰ of the box: exact to float precision)
_BISECTIONS = 60


@dataclass(frozen=True, slots=True)
class Flyable:
    """The tunables' flyable box at ``bank_limit_deg`` and what was changed."""

    bank_limit_deg: float
    #: the tightest radius a path may have (m)
    required_radius_m: float
    #: the flyable bound of every tunable that was tightened, by dotted name
    limits: dict[str, Bound]
    #: one sentence per path whose box was tightened or pinned
    notes: tuple[str, ...]
    #: the paths whose nominal size is not flyable (their tunables pinned at nominal)
    pinned: tuple[str, ...]


def required_radius_m(mission: Mission, bank_limit_deg: float) -> float:
    """The tightest turn ``bank_limit_deg`` flies at the mission's cruise airspeed with
    ground speed TURN_CHECK_GROUNDSPEED_FACTOR × airspeed."""
    v = TURN_CHECK_GROUNDSPEED_FACTOR * mission.vehicle.airspeed_mps
    tan = math.tan(math.radians(min(max(bank_limit_deg, 0.0), 89.9)))
    return math.inf if tan <= 0.0 else v * v / (G_MPS2 * tan)


def _sizes(path: PathSpec, name: str, nominal: float) -> tuple[float, float, float, bool]:
    """(lo, nominal, hi, tunable) of a size of ``path``."""
    for t in path.tunables:
        if t.name == name:
            return t.min, t.nominal, t.max, True
    return nominal, nominal, nominal, False


def _fits(s: float, short0: float, short_lo: float, long0: float, long_hi: float, *,
          r: float) -> bool:
    """The box's tightest turn on one side, its short semi-axis's lower bound and its long
    one's upper bound moved from the nominal towards their ends by ``s``, is at least
    ``r``: short²/long ≥ r."""
    return (short0 - s * (short0 - short_lo)) ** 2 >= r * (long0 + s * (long_hi - long0))


def _largest_fraction(short0: float, short_lo: float, long0: float, long_hi: float,
                      r: float) -> float:
    """The largest s in [0, 1] that :func:`_fits` (true at 0, monotone in s)."""
    if _fits(1.0, short0, short_lo, long0, long_hi, r=r):
        return 1.0
    lo, hi = 0.0, 1.0
    for _ in range(_BISECTIONS):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if _fits(mid, short0, short_lo, long0, long_hi, r=r) else (lo, mid)
    return lo


def flyable_tunables(mission: Mission, bank_limit_deg: float) -> Flyable:
    """The box of every path's tunables that ``bank_limit_deg`` flies (see the module)."""
    r = required_radius_m(mission, bank_limit_deg)
    limits: dict[str, Bound] = {}
    notes: list[str] = []
    pinned: list[str] = []
    for path in mission.paths.values():
        if path.kind is PathKind.LINE or not path.tunables:
            continue
        if path.kind is PathKind.CIRCLE:
            lo, r0, hi, tunable = _sizes(path, "radius_m", path.radius_m)
            if not tunable or lo >= r:
                continue
            name = f"{path.name}.radius_m"
            if r0 < r:
                limits[name] = Bound(r0, r0)
                pinned.append(path.name)
                notes.append(f"{path.name}: its nominal radius {r0:g} m is tighter than "
                             f"the {r:.0f} m the bank limit {bank_limit_deg:.1f}° flies: "
                             "flown at its nominal radius")
            else:
                limits[name] = Bound(r, hi)
                notes.append(f"{path.name}: radius_m at least {r:.1f} m (was {lo:g} m) for "
                             f"the bank limit {bank_limit_deg:.1f}°")
            continue
        a_lo, a0, a_hi, a_t = _sizes(path, "a_m", path.a_m)
        b_lo, b0, b_hi, b_t = _sizes(path, "b_m", path.b_m)
        if min(b_lo**2 / a_hi, a_lo**2 / b_hi) >= r:
            continue
        if min(b0**2 / a0, a0**2 / b0) < r:
            for nm, x0, t in (("a_m", a0, a_t), ("b_m", b0, b_t)):
                if t:
                    limits[f"{path.name}.{nm}"] = Bound(x0, x0)
            pinned.append(path.name)
            notes.append(f"{path.name}: its nominal ellipse ({a0:g} × {b0:g} m, tightest "
                         f"radius {min(b0**2 / a0, a0**2 / b0):.0f} m) needs more than the "
                         f"bank limit {bank_limit_deg:.1f}° (a {r:.0f} m turn at "
                         f"{TURN_CHECK_GROUNDSPEED_FACTOR:g} × airspeed): no box around it "
                         "is flyable, the mission's nominal path is flown")
            continue
        # s1 moves b_lo and a_hi (b the short axis), s2 a_lo and b_hi (a the short axis)
        s1 = _largest_fraction(b0, b_lo, a0, a_hi, r)
        s2 = _largest_fraction(a0, a_lo, b0, b_hi, r)
        new = {"a_m": (a0 - s2 * (a0 - a_lo), a0 + s1 * (a_hi - a0)),
               "b_m": (b0 - s1 * (b0 - b_lo), b0 + s2 * (b_hi - b0))}
        was = {"a_m": (a_lo, a_hi), "b_m": (b_lo, b_hi)}
        changed = []
        for nm, t in (("a_m", a_t), ("b_m", b_t)):
            lo_, hi_ = new[nm]
            if t and (lo_, hi_) != was[nm]:
                limits[f"{path.name}.{nm}"] = Bound(lo_, hi_)
                changed.append(f"{nm} {lo_:.1f}-{hi_:.1f} m (was {was[nm][0]:g}-"
                               f"{was[nm][1]:g})")
        notes.append(f"{path.name}: {', '.join(changed)}, so that its tightest turn is at "
                     f"least {r:.1f} m, what the bank limit {bank_limit_deg:.1f}° flies at "
                     f"{TURN_CHECK_GROUNDSPEED_FACTOR:g} × airspeed")
    return Flyable(bank_limit_deg, r, limits, tuple(notes), tuple(pinned))


def limited(mission: Mission, flyable: Flyable) -> Mission:
    """``mission`` whose :meth:`~Mission.bound` keeps every tunable within ``flyable``
    (the same stages, paths and everything else: only the planner's bounds change)."""
    return dataclasses.replace(mission, flyable=dict(flyable.limits))

"""The path sizes the effective bank limit flies (core/mission/flyable.py): the box of the
tunables the planner may choose from, tightened before the problem is assembled.

docs/ardupilot.md row: "Stricter bank limit applied" (the effective bank limit is the
stricter of the mission's and the autopilot's ROLL_LIMIT_DEG / STALL_PREVENTION limit,
row "The forced roll's limits").
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from mission_helpers import REPO
from test_engine_closed_loop import _engine_at

from emplan_mav.core.maths import G_MPS2
from emplan_mav.core.mission import Mission, parse_mission
from emplan_mav.core.mission.derived import TURN_CHECK_GROUNDSPEED_FACTOR
from emplan_mav.core.mission.flyable import flyable_tunables, limited, required_radius_m
from emplan_mav.core.mission.model import Bound


def _short(*, narrow: bool = True) -> Mission:
    """agriculture-short; ``narrow``: its objective values a narrow ellipse (survey.b_m's
    weight -0.3), so that the planner goes for b_m 140 with a_m 240, the box's tightest
    turn (b²/a = 81.7 m: 35.7° at 24 m/s, 1.5 × its 16 m/s)."""
    text = (REPO / "missions" / "agriculture-short.yaml").read_text()
    if narrow:
        old = "weights: {detector.fps: 1.0, survey.a_m: 0.3, survey.b_m: 0.3}"
        assert old in text
        text = text.replace(old, "weights: {detector.fps: 1.0, survey.a_m: 0.3, "
                            "survey.b_m: -0.3}")
    return parse_mission(text, source="test")


def _tightest(a: float, b: float) -> float:
    return min(b * b / a, a * a / b)


def test_the_required_radius_is_the_bank_limits_turn_at_check_s_wind_margin() -> None:
    m = _short()
    v = TURN_CHECK_GROUNDSPEED_FACTOR * m.vehicle.airspeed_mps
    assert required_radius_m(m, 30.0) == pytest.approx(v * v / (G_MPS2 * math.tan(
        math.radians(30.0))))
    assert required_radius_m(m, 30.0) == pytest.approx(101.73, abs=0.01)


def test_the_missions_own_bank_limit_leaves_its_box_as_it_is() -> None:
    """45°: a 58.7 m turn, the box's tightest is 81.7 m; nothing is tightened (every
    bundled mission's box flies its own bank limit: the planner's problem is unchanged)."""
    m = _short(narrow=False)
    fl = flyable_tunables(m, m.vehicle.bank_limit_deg)
    assert fl.limits == {}
    assert fl.notes == ()
    assert fl.pinned == ()
    assert limited(m, fl).bound(m.stages[0], "survey.b_m") == Bound(140.0, 170.0)


def test_a_stricter_bank_limit_tightens_the_box_to_the_required_radius() -> None:
    """30° needs 101.7 m: b_lo rises and a_hi falls towards the nominal 220 × 160 by one
    fraction, to a box whose tightest turn is exactly that; the other bounds stay."""
    m = _short()
    fl = flyable_tunables(m, 30.0)
    a, b = fl.limits["survey.a_m"], fl.limits["survey.b_m"]
    assert a.min == 180.0
    assert b.max == 170.0
    assert b.min ** 2 / a.max == pytest.approx(fl.required_radius_m, rel=1e-9)
    assert 140.0 < b.min < 160.0 < 220.0 < a.max < 240.0
    # one fraction for both: (160 - b_lo) / 20 == (a_hi - 220) / 20
    assert (160.0 - b.min) / 20.0 == pytest.approx((a.max - 220.0) / 20.0)
    assert fl.pinned == ()
    assert "b_m 152.2-170.0 m (was 140-170)" in fl.notes[0]


def test_no_flyable_box_around_the_nominal_pins_the_nominal_path() -> None:
    """20° needs 161 m; the nominal ellipse's tightest turn is 116 m: the tunables are
    pinned at the nominal, and the note says so."""
    m = _short()
    fl = flyable_tunables(m, 20.0)
    assert fl.pinned == ("survey",)
    assert fl.limits == {"survey.a_m": Bound(220.0, 220.0), "survey.b_m": Bound(160.0, 160.0)}
    assert "no box around it is flyable" in fl.notes[0]


def test_a_stage_bound_is_kept_within_the_flyable_box() -> None:
    """A stage's own bounds are intersected with the flyable box; one that misses it
    entirely gets the box's nearest end."""
    m = _short()
    lm = limited(m, flyable_tunables(m, 30.0))
    st = m.stages[0]
    a = lm.flyable["survey.a_m"]
    wide = type(st)(st.name, st.path, st.end, {"survey.a_m": Bound(200.0, 240.0)})
    assert lm.bound(wide, "survey.a_m") == Bound(200.0, a.max)
    below = type(st)(st.name, st.path, st.end, {"survey.b_m": Bound(140.0, 145.0)})
    assert lm.bound(below, "survey.b_m") == Bound(lm.flyable["survey.b_m"].min,
                                                  lm.flyable["survey.b_m"].min)


def _planned_sizes(m: Mission, bank_limit_deg: float | None) -> np.ndarray:
    """(a_m, b_m) of every survey step of the first plan, the engine's bank limit given."""
    e = _engine_at(m, 80.0)
    if bank_limit_deg is not None:
        e.limit_bank(bank_limit_deg)
    request = e.plan_request(0.0)
    plan = e.solve(request.problem)
    assert request.tee_names == ("survey.a_m", "survey.b_m")
    steps = [k for k, st in enumerate(request.stage_of) if st.name == "survey"]
    return plan.tee[steps]


def test_the_planner_picks_no_ellipse_the_autopilots_bank_limit_cannot_fly() -> None:
    """The engine told the autopilot's 30° (the daemon does, from the parameter handshake):
    every survey step's ellipse turns no tighter than 101.7 m. Without it (the code before
    this test) the same objective planned b_m 140 with a_m 240, an 81.7 m turn, 35.7° at
    24 m/s."""
    m = _short()
    r = required_radius_m(m, 30.0)
    unlimited = _planned_sizes(m, None)
    assert min(_tightest(a, b) for a, b in unlimited) == pytest.approx(140.0**2 / 240.0,
                                                                       rel=1e-3)
    sizes = _planned_sizes(m, 30.0)
    tight = [_tightest(a, b) for a, b in sizes]
    assert min(tight) >= r * (1.0 - 1e-6), (min(tight), r)
    # the planner still goes for the narrowest ellipse it may fly
    assert min(tight) == pytest.approx(r, rel=1e-3)


def test_a_pinned_path_is_planned_at_its_nominal() -> None:
    sizes = _planned_sizes(_short(), 20.0)
    assert np.allclose(sizes, [220.0, 160.0])


def test_a_circles_lower_radius_becomes_the_required_radius() -> None:
    """A circle's tightest turn is its radius: radius_m's lower bound rises to what the
    bank limit flies (101.7 m at 30°), or the radius is pinned at a nominal under it."""
    import dataclasses

    from emplan_mav.core.mission.model import PathKind, TunableSpec

    m = _short()
    survey = m.paths["survey"]

    def with_circle(nominal: float) -> Mission:
        circle = dataclasses.replace(
            survey, kind=PathKind.CIRCLE, radius_m=nominal, a_m=0.0, b_m=0.0,
            tunables=(TunableSpec("radius_m", nominal, 80.0, 200.0, 1.0, -0.01),))
        return dataclasses.replace(m, paths={**m.paths, "survey": circle})

    fl = flyable_tunables(with_circle(150.0), 30.0)
    assert fl.limits["survey.radius_m"] == Bound(pytest.approx(101.733, abs=1e-3), 200.0)
    assert fl.pinned == ()
    pinned = flyable_tunables(with_circle(90.0), 30.0)
    assert pinned.limits["survey.radius_m"] == Bound(90.0, 90.0)
    assert pinned.pinned == ("survey",)
    assert flyable_tunables(with_circle(150.0), 45.0).limits == {}  # 80 m flies 45°

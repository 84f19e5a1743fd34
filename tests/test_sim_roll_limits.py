"""The SITL's roll limits as ArduPlane's (pure units of ``emplan_sim.autopilot``).

docs/ardupilot.md row: the forced roll's limits (ROLL_LIMIT_DEG, STALL_PREVENTION).
The flight through MAVLink is in ``test_sim_bridge::test_forced_roll_is_limited_like_arduplane``.
"""

from __future__ import annotations

import math
from dataclasses import replace

import pytest

from emplan_sim import autopilot as ap


def _roll_target_deg(airspeed_mps: float, roll_deg: float, **params: object) -> float:
    """The roll the inner loop flies for a demand of ``roll_deg`` after 5 s at a steady
    airspeed (the smoothed airspeed has converged)."""
    p = replace(ap.AutopilotParams(), **params)  # type: ignore[arg-type]
    meas = ap.Measurement(0.0, 0.05, 0.0, 0.0, airspeed_mps, 100.0, 0.0)
    target = ap.InnerTarget(math.radians(roll_deg), 100.0, 16.0)
    x = ap.InnerState()
    for _ in range(250):
        x, c = ap.inner_step(0.02, x, meas, target, p)
    return math.degrees(c.roll_target_rad)


def test_a_forced_roll_is_clamped_to_roll_limit_deg_at_cruise() -> None:
    """docs/ardupilot.md row: the forced roll's limits. At cruise (16 m/s over an AIRSPEED_MIN
    of 12: acos((12/16)²) = 55.8°) only ROLL_LIMIT_DEG binds: 45° asked, 30° flown."""
    assert _roll_target_deg(16.0, 45.0, bank_limit_rad=math.radians(30.0)) == pytest.approx(30.0)
    assert _roll_target_deg(16.0, -45.0, bank_limit_rad=math.radians(30.0)) \
        == pytest.approx(-30.0)
    assert _roll_target_deg(16.0, 45.0) == pytest.approx(45.0)  # the default ROLL_LIMIT_DEG
    assert _roll_target_deg(16.0, 20.0, bank_limit_rad=math.radians(30.0)) \
        == pytest.approx(20.0)


@pytest.mark.parametrize(("airspeed_mps", "expected_deg"), [
    (13.0, math.degrees(math.acos((12.0 / 13.0) ** 2))),  # 31.56°: the load-factor limit
    (14.0, 42.72),  # acos((12/14)²), written out
    (12.5, 25.0),   # acos((12/12.5)²) = 22.9° is under the 25° floor
    (12.0, 25.0),   # at AIRSPEED_MIN: 25°
    (10.0, 25.0),   # below it: 25°
])
def test_near_airspeed_min_stall_prevention_limits_the_bank_by_the_load_factor(
        airspeed_mps: float, expected_deg: float) -> None:
    """docs/ardupilot.md row: the forced roll's limits. STALL_PREVENTION on (the default):
    at most acos((AIRSPEED_MIN/V)²), never under 25°, 25° at or below AIRSPEED_MIN; and never
    above ROLL_LIMIT_DEG."""
    got = _roll_target_deg(airspeed_mps, 45.0, airspeed_min_mps=12.0)
    assert got == pytest.approx(expected_deg, abs=0.01)
    assert _roll_target_deg(airspeed_mps, -45.0, airspeed_min_mps=12.0) \
        == pytest.approx(-expected_deg, abs=0.01)
    # ROLL_LIMIT_DEG under the load-factor limit still wins
    assert _roll_target_deg(airspeed_mps, 45.0, airspeed_min_mps=12.0,
                            bank_limit_rad=math.radians(20.0)) == pytest.approx(20.0)


@pytest.mark.parametrize("airspeed_mps", [10.0, 12.0, 13.0, 16.0])
def test_without_stall_prevention_only_roll_limit_deg_applies(airspeed_mps: float) -> None:
    """docs/ardupilot.md row: the forced roll's limits. STALL_PREVENTION 0: ROLL_LIMIT_DEG
    only, whatever the airspeed."""
    assert _roll_target_deg(airspeed_mps, 45.0, stall_prevention=False) == pytest.approx(45.0)
    assert _roll_target_deg(airspeed_mps, 60.0, stall_prevention=False,
                            bank_limit_rad=math.radians(30.0)) == pytest.approx(30.0)


def test_the_limit_follows_the_smoothed_airspeed_not_the_sample() -> None:
    """docs/ardupilot.md row: the forced roll's limits. ArduPlane limits by its
    ``smoothed_airspeed`` (0.8 old + 0.2 new each 0.1 s): one step from 16 m/s to 12 m/s
    leaves the limit above 25° for a while: after 0.1 s the smoothed speed is 15.2 m/s
    (acos((12/15.2)²) = 51.4°, so ROLL_LIMIT_DEG's 45° binds), after 0.5 s 12 + 4·0.8⁵ =
    13.31 m/s (35.6°)."""
    p = ap.AutopilotParams()
    target = ap.InnerTarget(math.radians(45.0), 100.0, 16.0)
    x = ap.InnerState()
    fast = ap.Measurement(0.0, 0.05, 0.0, 0.0, 16.0, 100.0, 0.0)
    slow = replace(fast, airspeed_mps=12.0)
    x, _ = ap.inner_step(0.02, x, fast, target, p)
    for _ in range(5):  # 0.1 s at 12 m/s
        x, c = ap.inner_step(0.02, x, slow, target, p)
    assert x.airspeed_smoothed_mps == pytest.approx(15.2)
    assert math.degrees(c.roll_target_rad) == pytest.approx(45.0)
    for _ in range(20):  # 0.5 s in all
        x, c = ap.inner_step(0.02, x, slow, target, p)
    v_s = 12.0 + 4.0 * 0.8**5
    assert x.airspeed_smoothed_mps == pytest.approx(v_s)
    assert math.degrees(c.roll_target_rad) == pytest.approx(
        math.degrees(math.acos((12.0 / v_s) ** 2)), abs=0.01)
    assert math.degrees(c.roll_target_rad) == pytest.approx(35.6, abs=0.05)
    for _ in range(250):
        x, c = ap.inner_step(0.02, x, slow, target, p)
    assert math.degrees(c.roll_target_rad) == pytest.approx(25.0)

"""How long a reach takes (``horizon.reach_time_s``) and from where it starts
(``horizon.remaining_stage_times_s``), against analytic cases.

The landing of these missions is a reach along a line: the vehicle flies across to the
line, then along it, each leg at its ground speed in the wind. After a survey flown on a
closed path, the reach starts wherever the survey ends: its mean is over one lap of the
path, and a cut inside the recourse window starts it from the worst point flown meanwhile.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from emplan_mav.core.assembly import build_tee
from emplan_mav.core.horizon import reach_time_s, remaining_stage_times_s
from emplan_mav.core.mission.parse import parse_mission

V = 16.0
LINE_N = 250.0  # the approach line: north 250 m, from east -350 m, course 90°, 700 m
END_E = 350.0
R_END = 30.0
CIRCLE_R = 100.0
CIRCLE_N = -50.0  # the survey circle's centre: 300 m south of the line, at east 0


def _mission() -> str:
    return f"""
schema: 1
name: reach-test
origin: {{lat_deg: 55.4720, lon_deg: 10.3250, alt_amsl_m: 20.0}}
vehicle: {{airspeed_mps: {V}, mass_kg: 2.5, bank_limit_deg: 45.0, altitude_min_m: 30.0,
          altitude_max_m: 120.0,
          guidance: {{k_e: 0.03, k_d: 1.0}}}}
battery: {{capacity_mah: 1600, nominal_voltage_v: 14.8, cell_count: 4, cutoff_v: 13.2,
          reserve_fraction: 0.20}}
energy_model:
  fourier_order: 3
  initial: learn
  noise: {{measurement_std_w: 1.0, bias_walk_w_per_sqrt_s: 0.22,
          harmonic_walk_w_per_sqrt_s: 0.045, gate_sigma: 5.0}}
payload:
  nodes:
    - name: detector
      publish: {{mavlink: {{component_id: 100}}}}
      qos:
        - {{name: fps, param_id: DET_FPS, unit: Hz, integer: true, min: 2, max: 10, step: 1}}
  power_table:
    parameters: [detector.fps]
    axes: [[2, 10]]
    power_w: [4.8, 9.8]
paths:
  survey:
    type: circle
    centre: {{north_m: {CIRCLE_N}, east_m: 0.0}}
    radius_m: {CIRCLE_R}
    direction: cw
    altitude_m: 80.0
  approach:
    type: line
    start: {{north_m: {LINE_N}, east_m: -350.0}}
    course_deg: 90.0
    length_m: 700.0
    altitude_m: 40.0
stages:
  - name: survey
    path: survey
    end: {{duration_s: 600}}
  - name: landing
    path: approach
    end: {{reach: {{point: {{north_m: {LINE_N}, east_m: {END_E}}}, radius_m: {R_END}}}}}
objective: {{mode: finish_mission, weights: {{detector.fps: 1.0}}}}
planner: {{period_s: 10, horizon_step_s: 30, confidence: 0.99, time_limit_s: 0.5,
          change_penalty: 0.01}}
"""


M = parse_mission(_mission(), source="test")
LANDING = M.stages[1]
LINE = M.paths["approach"]


def _reach(start: tuple[float, float], wind: tuple[float, float]) -> float:
    return reach_time_s(LANDING, LINE, start, V, np.array(wind))


def test_on_the_line_a_reach_is_its_length_at_the_ground_speed_along_it() -> None:
    start = (LINE_N, -350.0)
    length = 700.0 - R_END
    assert _reach(start, (0.0, 0.0)) == pytest.approx(length / V)
    assert _reach(start, (0.0, 4.0)) == pytest.approx(length / (V + 4.0))  # tailwind
    assert _reach(start, (0.0, -4.0)) == pytest.approx(length / (V - 4.0))  # headwind
    # a crosswind: the vehicle crabs, √(V² − w²) along
    assert _reach(start, (5.0, 0.0)) == pytest.approx(length / math.sqrt(V * V - 25.0))


def test_off_the_line_the_vehicle_flies_across_then_along() -> None:
    start = (LINE_N - 200.0, 0.0)  # 200 m south of the line, half-way along
    along = END_E - R_END
    assert _reach(start, (0.0, 0.0)) == pytest.approx((200.0 + along) / V)
    # a wind from the south helps the leg across (north) and crabs the leg along
    w = 4.0
    assert _reach(start, (w, 0.0)) == pytest.approx(
        200.0 / (V + w) + along / math.sqrt(V * V - w * w))
    # beyond the end point along the line, only the leg across is left
    assert _reach((LINE_N + 50.0, 400.0), (0.0, 0.0)) == pytest.approx(50.0 / V)


def test_a_ground_speed_never_falls_below_three_tenths_of_the_airspeed() -> None:
    start = (LINE_N, -350.0)
    assert _reach(start, (0.0, -15.0)) == pytest.approx((700.0 - R_END) / (0.3 * V))


def _times(pos: tuple[float, float], cut_within_s: float | None = None) -> float:
    tees = {name: build_tee(p) for name, p in M.paths.items()}
    out = remaining_stage_times_s(M, tees, stage_index=0, elapsed_s=0.0, pos_ne_m=pos,
                                  tee_now={}, wind_ne_mps=np.zeros(2),
                                  cut_within_s=cut_within_s)
    assert [st.name for st, _ in out] == ["survey", "landing"]
    return out[1][1]


def test_after_a_closed_path_the_reach_is_the_mean_over_one_lap() -> None:
    """In calm air, from the circle's point at angle θ: across D − R·cos θ, along
    (350 − 30) − R·sin θ; both stay positive, so the lap mean is (D + 320)/V."""
    d = LINE_N - CIRCLE_N
    expected = (d + END_E - R_END) / V
    assert _times((CIRCLE_N - CIRCLE_R, 0.0)) == pytest.approx(expected, rel=1e-9)
    # wherever the vehicle is now: the survey may end anywhere on the lap
    assert _times((CIRCLE_N, CIRCLE_R)) == pytest.approx(expected, rel=1e-9)


def test_a_cut_inside_the_window_is_timed_from_the_worst_point_flown_meanwhile() -> None:
    """From the circle's point at angle θ (clockwise from north) the landing takes
    (D + 320 − R·(cos θ + sin θ))/V: longest at the south-west point, √2·R beyond the
    centre's time. Clockwise from the south point the vehicle heads west, towards it; from
    the north point it heads east, away from it."""
    d = LINE_N - CIRCLE_N
    base = d + END_E - R_END
    eighth_s = 2.0 * math.pi * CIRCLE_R / V / 8.0
    south, north = (CIRCLE_N - CIRCLE_R, 0.0), (CIRCLE_N + CIRCLE_R, 0.0)
    assert _times(south, cut_within_s=0.0) == pytest.approx((base + CIRCLE_R) / V)
    worst = (base + math.sqrt(2.0) * CIRCLE_R) / V
    assert _times(south, cut_within_s=eighth_s * 1.01) == pytest.approx(worst, rel=1e-9)
    # from the north point, the window ahead only shortens the landing: now is the worst
    assert _times(north, cut_within_s=eighth_s) == pytest.approx((base - CIRCLE_R) / V)
    # a window of a whole lap covers the south-west point from anywhere
    assert _times(north, cut_within_s=8.0 * eighth_s) == pytest.approx(worst, rel=1e-9)

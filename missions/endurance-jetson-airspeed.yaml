# endurance-jetson.yaml with airspeed as a tunable and the identification manoeuvre
# (issue 26): once the energy estimator has learnt (120 s), the loiter flies 14, 16 and
# 19 m/s for 120 s each; with the curve learnt the planner chooses the airspeed within
# 14-20 m/s (docs/algorithm.md §3 "Airspeed as a decision"). Flown against `static`
# (10 FPS, nominal ellipse, the cruise after the same manoeuvre):
#   emplan-mav sim missions/endurance-jetson-airspeed.yaml --baselines static
schema: 1
name: endurance-jetson-airspeed
origin: {lat_deg: 55.4720, lon_deg: 10.3250, alt_amsl_m: 20.0}

vehicle:
  airspeed_mps: 16.0
  airspeed_min_mps: 13.0
  airspeed_max_mps: 22.0
  airspeed: {min: 14.0, max: 20.0, max_rate_mps_per_s: 0.5}
  mass_kg: 2.5
  bank_limit_deg: 45.0
  altitude_min_m: 30.0
  altitude_max_m: 120.0
  guidance: {k_e: 0.03, k_d: 1.0}

battery:
  capacity_mah: 1600
  nominal_voltage_v: 14.8
  cell_count: 4
  cutoff_v: 13.2
  reserve_fraction: 0.20
  equivalent_circuit:
    r_internal_ohm: 0.045
    rc_pairs: [{r_ohm: 0.015, c_f: 2000.0}]

energy_model:
  fourier_order: 3
  initial: learn
  learn_window_s: 120
  noise:
    measurement_std_w: 1.0
    bias_walk_w_per_sqrt_s: 0.22
    harmonic_walk_w_per_sqrt_s: 0.045
    gate_sigma: 5.0

payload:
  nodes:
    - name: detector
      publish: {mavlink: {component_id: 100}}
      qos:
        - {name: fps, param_id: DET_FPS, unit: Hz, integer: true, min: 2, max: 10, step: 1}
  power_table:
    parameters: [detector.fps]
    axes: [[2, 4, 6, 8, 10]]
    power_w: [4.80, 5.90, 7.10, 8.40, 9.80]

paths:
  survey:
    type: ellipse
    centre: {north_m: 0.0, east_m: 0.0}
    a_m: 220.0
    b_m: 160.0
    rotation_deg: 30.0
    direction: cw
    altitude_m: 80.0
    tunable:
      a_m: {min: 180.0, max: 240.0, max_rate_per_s: 1.0, energy_w_per_unit: -0.01}
      b_m: {min: 140.0, max: 170.0, max_rate_per_s: 1.0, energy_w_per_unit: -0.02}
  approach:
    type: line
    start: {north_m: 250.0, east_m: -350.0}
    course_deg: 90.0
    length_m: 700.0
    altitude_m: 40.0

stages:
  - name: loiter
    path: survey
    end: {duration_s: 3600}
    identify_airspeed: {speeds_mps: [14.0, 16.0, 19.0], dwell_s: 120, settle_s: 20}
  - name: landing
    path: approach
    end: {reach: {point: {north_m: 250.0, east_m: 350.0}, radius_m: 30.0}}
    bounds:
      detector.fps: [2, 4]

objective:
  mode: max_endurance
  weights: {detector.fps: 1.0, survey.a_m: 0.3, survey.b_m: 0.3}

planner:
  period_s: 10
  horizon_step_s: 30
  confidence: 0.95
  time_limit_s: 0.5
  change_penalty: 0.01

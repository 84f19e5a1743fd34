# expect-field: battery.smart_battery.capacity_std_fraction
# expect-message: <= 0.2
# The draft paper's scenario: an ellipse survey over a field by a ~2.5 kg electric
# fixed-wing at 16 m/s, carrying a CNN detector whose frame rate costs watts, then a
# landing approach. See missions/README.md for the schema.
schema: 1
name: agriculture-survey
origin: {lat_deg: 55.4720, lon_deg: 10.3250, alt_amsl_m: 20.0}

vehicle:
  airspeed_mps: 16.0
  airspeed_min_mps: 13.0
  airspeed_max_mps: 22.0
  mass_kg: 2.5
  bank_limit_deg: 35.0
  altitude_min_m: 30.0
  altitude_max_m: 120.0
  guidance: {k_e: 0.05, k_d: 1.5}

battery:
  capacity_mah: 5000
  nominal_voltage_v: 14.8
  cell_count: 4
  cutoff_v: 13.2
  reserve_fraction: 0.2
  smart_battery: {capacity_std_fraction: 0.5}  #<-- ERROR (a gauge no better than a guess)
  equivalent_circuit:
    r_internal_ohm: 0.045
    rc_pairs: [{r_ohm: 0.015, c_f: 2000.0}]

energy_model:
  fourier_order: 3
  initial: learn
  learn_window_s: 120
  noise:
    measurement_std_w: 4.0
    bias_walk_w_per_sqrt_s: 0.3
    harmonic_walk_w_per_sqrt_s: 0.05
    gate_sigma: 5.0

payload:
  nodes:
    - name: detector
      publish: {mavlink: {component_id: 100}}
      qos:
        - {name: fps, param_id: DET_FPS, unit: Hz, integer: true, min: 2, max: 10, step: 1}
  # Jetson-class board running the detector: about 4.8 W at 2 FPS to 9.8 W at 10 FPS.
  power_table:
    parameters: [detector.fps]
    axes: [[2, 4, 6, 8, 10]]
    power_w: [4.80, 5.90, 7.10, 8.40, 9.80]

paths:
  survey:
    type: ellipse
    centre: {north_m: 0.0, east_m: 0.0}
    a_m: 220.0
    b_m: 140.0
    rotation_deg: 30.0
    direction: cw
    altitude_m: 80.0
    tunable:
      # a bigger ellipse covers more of the field; shallower turns cost slightly less
      a_m: {min: 160.0, max: 220.0, max_rate_per_s: 1.0, energy_w_per_unit: -0.01}
      b_m: {min: 110.0, max: 140.0, max_rate_per_s: 1.0, energy_w_per_unit: -0.02}
  approach:
    type: line
    start: {north_m: 250.0, east_m: -350.0}
    course_deg: 90.0
    length_m: 700.0
    altitude_m: 40.0

stages:
  - name: survey
    path: survey
    end: {duration_s: 1800}
  - name: landing
    path: approach
    end: {reach: {point: {north_m: 250.0, east_m: 350.0}, radius_m: 30.0}}
    bounds:
      detector.fps: [2, 4]

objective:
  mode: finish_mission
  weights: {detector.fps: 1.0, survey.a_m: 0.3, survey.b_m: 0.3}

planner:
  period_s: 10
  horizon_step_s: 30
  confidence: 0.95
  time_limit_s: 0.5
  change_penalty: 0.01

# agriculture-short.yaml's mission for a Paparazzi fixed-wing (daemon config `autopilot:
# paparazzi`): the same content, with the `paparazzi:` section that says which flight-plan
# block each stage flies, which autopilot setting each tunable is written to, and which
# flight-plan waypoint is the survey ellipse's centre (docs/paparazzi.md, "What a Paparazzi
# user adds"). The flight plan's survey block flies
#   gvf_ellipse_wp(WP_SURVEY, gvf_ellipse_par.a, gvf_ellipse_par.b, gvf_ellipse_par.alpha)
# with WP_SURVEY at the origin and alpha -1.0472 rad, set by the flight plan (MAVLink can
# write neither): the path's rotation_deg 30 puts a along the bearing 30°, Paparazzi's
# gvf_ellipse_info puts it along the bearing 90° + alpha, so alpha = 30° - 90° (not +30°:
# docs/paparazzi.md row "The ellipse's rotation"; sim/flight_plans/agriculture-paparazzi.yaml).
schema: 1
name: agriculture-paparazzi
origin: {lat_deg: 55.4720, lon_deg: 10.3250, alt_amsl_m: 20.0}

vehicle:
  airspeed_mps: 16.0
  airspeed_min_mps: 13.0
  airspeed_max_mps: 22.0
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
  # the campaign's packs lie anywhere within ±10 % of the label, and the OCV table is the
  # generic one (tests/test_energy_battery.py, docs/algorithm.md §1 "Battery"); the voltage
  # hardly tells the capacity in one flight, so a 90 % pack reads 1.2-2.2 σ optimistic
  capacity_std_fraction: 0.08
  equivalent_circuit:
    r_internal_ohm: 0.045
    rc_pairs: [{r_ohm: 0.015, c_f: 2000.0}]

energy_model:
  fourier_order: 3
  initial: learn
  learn_window_s: 120
  noise:  # the estimator's defaults, checked on a real flight (docs/algorithm.md §1)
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
    b_m: 160.0
    rotation_deg: 30.0
    direction: cw
    altitude_m: 80.0
    tunable:
      # a bigger ellipse covers more of the field; shallower turns cost slightly less.
      # Bounds keep the tightest turn (b²/a ≥ 82 m) flyable within the bank limit at
      # 16 m/s in 8 m/s of wind.
      a_m: {min: 180.0, max: 240.0, max_rate_per_s: 1.0, energy_w_per_unit: -0.01}
      b_m: {min: 140.0, max: 170.0, max_rate_per_s: 1.0, energy_w_per_unit: -0.02}
  approach:
    type: line
    start: {north_m: 250.0, east_m: -350.0}
    course_deg: 90.0
    length_m: 700.0
    altitude_m: 40.0

stages:
  - name: survey
    path: survey
    end: {duration_s: 600}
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
  # the reserve must hold in every flight of a campaign of a hundred: at 0.95 the 90 %
  # packs touched it in 2 of 32 flights, by up to 0.3 Wh (docs/campaigns.md)
  confidence: 0.99
  time_limit_s: 0.5
  change_penalty: 0.01

paparazzi:
  blocks:
    survey: {name: survey, index: 3}
    landing: {name: land, index: 4}
  settings:  # the defaults, written out
    survey.a_m: gvf_ell_par_a
    survey.b_m: gvf_ell_par_b
  centres:
    survey: SURVEY

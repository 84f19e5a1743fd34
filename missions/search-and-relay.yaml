# Two payload nodes: a detector whose frame rate and input resolution both cost watts,
# and a video relay whose bitrate is set over UDP JSON. A circle survey, then an
# endurance-first loiter. Compute power is a larger share of the total than in
# agriculture.yaml (an AGX-class board).
# The search is sized at the edge of the pack: `emplan-mav check` warns that the least-energy
# plan does not fit beside the capacity margin kept at 95 %, and in the default scenario the
# planner ends the search 1–2 minutes early and lands with the reserve plus that margin
# (about 5 Wh): an example of a stage cut to keep the reserve.
schema: 1
name: search-and-relay
origin: {lat_deg: 55.4720, lon_deg: 10.3250, alt_amsl_m: 20.0}

vehicle:
  airspeed_mps: 16.0
  mass_kg: 3.0
  bank_limit_deg: 40.0
  altitude_min_m: 40.0
  altitude_max_m: 150.0
  guidance: {k_e: 0.03, k_d: 1.0}

battery:
  capacity_wh: 88.8
  cell_count: 4
  cutoff_v: 13.6
  reserve_wh: 12.0

energy_model:
  fourier_order: 2
  initial:
    bias_w: 95.0
    harmonics_w: [[3.0, 0.0], [1.0, 0.0]]
  noise:  # the estimator's defaults, checked on a real flight (docs/algorithm.md §1)
    measurement_std_w: 1.0
    bias_walk_w_per_sqrt_s: 0.22
    harmonic_walk_w_per_sqrt_s: 0.045

payload:
  nodes:
    - name: detector
      publish: {mavlink: {component_id: 100}}
      qos:
        - {name: fps, param_id: DET_FPS, unit: Hz, integer: true, min: 1, max: 15, step: 1}
        - {name: res, param_id: DET_RES, unit: px, integer: true, min: 320, max: 960, step: 320}
    - name: relay
      publish: {udp_json: {host: 127.0.0.1, port: 14660}}
      qos:
        - {name: kbps, param_id: RELAY_KBPS, unit: kbit/s, integer: false, min: 500, max: 4000}
  power_table:
    parameters: [detector.fps, detector.res, relay.kbps]
    axes: [[1, 5, 10, 15], [320, 640, 960], [500, 4000]]
    power_w:
      - [[6.0, 7.5], [6.5, 8.0], [7.0, 8.5]]
      - [[9.0, 10.5], [11.0, 12.5], [13.0, 14.5]]
      - [[12.5, 14.0], [16.0, 17.5], [19.5, 21.0]]
      - [[16.0, 17.5], [21.0, 22.5], [26.0, 27.5]]

paths:
  search:
    type: circle
    centre: {lat_deg: 55.4740, lon_deg: 10.3300}
    radius_m: 180.0
    direction: ccw
    altitude_m: 100.0
    tunable:
      radius_m: {min: 120.0, max: 250.0, max_rate_per_s: 1.5}
      altitude_m: {min: 80.0, max: 140.0, max_rate_per_s: 1.0, energy_w_per_unit: 0.0}
  home:
    type: circle
    centre: {north_m: 0.0, east_m: 0.0}
    radius_m: 100.0
    direction: cw
    altitude_m: 60.0

stages:
  - name: search
    path: search
    end: {duration_s: 2400}
    bounds:
      detector.fps: [5, 15]
  - name: hold
    path: home
    end: {laps: 3}

objective:
  mode: finish_mission
  weights: {detector.fps: 1.0, detector.res: 0.5, relay.kbps: 0.2, search.radius_m: 0.2, search.altitude_m: 0.1}

planner:
  period_s: 10
  horizon_step_s: 30
  confidence: 0.95
  time_limit_s: 0.5

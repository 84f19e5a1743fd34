# The autopilot banks less than the mission allows: ROLL_LIMIT_DEG 30 with STALL_PREVENTION 1
# (the load-factor limit at 16 m/s with AIRSPEED_MIN 12 is 55.8°, so 30° is the effective
# limit), in campaign-w5-cap100's 5 m/s wind. The planner must pick no ellipse whose tightest
# turn needs more than 30° at 1.5 × airspeed (tests/test_daemon_params_sitl.py).
seed: 1
initial_mode: LOITER
start_unix_s: 1780000000.0
start:
  lat_deg: 55.47
  lon_deg: 10.33
  ground_amsl_m: 20.0
  alt_agl_m: 100.0
  heading_deg: 0.0
  airspeed_mps: 16.0
wind:
  speed_mps: 5.0
  direction_from_deg: 200.0
  gust_peak_mps: 1.5
  gust_mean_interval_s: 40.0
  gust_duration_s: 4.0
  turbulence: milspec
  turbulence_windspeed_20ft_mps: 5.0
  turbulence_severity: 1
battery:
  cells: 4
  capacity_ah: 5.0
  capacity_factor: 1.0
  r0_ohm: 0.04
  r1_ohm: 0.015
  tau1_s: 30.0
  r2_ohm: 0.01
  tau2_s: 400.0
  resistance_factor: 1.0
battery_soc0: 1.0
payload:
  component_id: 100
  idle_power_w: 5.0
  power_noise_std_w: 0.3
  power_noise_tc_s: 5.0
  qos:
  - name: QOS_RATE
    default: 1.0
    minimum: 0.0
    maximum: 4.0
    power_w_per_unit: 2.0
sensors:
  battery_voltage_noise_v: 0.01
  battery_current_noise_a: 0.05
vehicle:
  avionics_power_w: 2.5
  esc_efficiency: 0.95
  loiter_radius_m: 60.0
  airspeed_cruise_mps: 16.0
  airspeed_min_mps: 12.0
  airspeed_max_mps: 25.0
  ROLL_LIMIT_DEG: 30.0        # ArduPlane ROLL_LIMIT_DEG: stricter than the missions' 45°
  STALL_PREVENTION: 1         # ArduPlane STALL_PREVENTION: the load-factor roll limit
  battery_low_cell_v: 3.4
  battery_low_timer_s: 10.0
name: roll-limit-30

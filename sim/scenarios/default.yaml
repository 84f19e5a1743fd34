# Default SITL scenario: every key with its default (unknown keys are errors).
seed: 1
initial_mode: LOITER          # MANUAL CIRCLE FBWA AUTO RTL LOITER GUIDED (ArduPlane numbering)
start_unix_s: 1780000000.0    # SYSTEM_TIME.time_unix_usec at time_boot_ms = 0
start:                        # a field near Odense, Denmark
  lat_deg: 55.4700
  lon_deg: 10.3300
  ground_amsl_m: 20.0
  alt_agl_m: 100.0
  heading_deg: 0.0
  airspeed_mps: 16.0
wind:
  speed_mps: 3.0
  direction_from_deg: 270.0   # where the wind comes FROM
  gust_peak_mps: 1.5
  gust_mean_interval_s: 40.0
  gust_duration_s: 4.0
  turbulence: milspec         # none | milspec | tustin (JSBSim, seeded)
  turbulence_windspeed_20ft_mps: 3.0
  turbulence_severity: 1
battery:                      # 4S 5000 mAh LiPo, Thevenin model with two RC pairs
  cells: 4
  capacity_ah: 5.0
  capacity_factor: 1.0        # health: fraction of nominal capacity
  r0_ohm: 0.040
  r1_ohm: 0.015
  tau1_s: 30.0
  r2_ohm: 0.010
  tau2_s: 400.0
  resistance_factor: 1.0      # health: multiplies r0, r1, r2
battery_soc0: 1.0
payload:
  component_id: 100
  idle_power_w: 5.0
  power_noise_std_w: 0.3
  power_noise_tc_s: 5.0
  qos:
    - {name: QOS_RATE, default: 1.0, minimum: 0.0, maximum: 4.0, power_w_per_unit: 2.0}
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
  ROLL_LIMIT_DEG: 45.0        # ArduPlane ROLL_LIMIT_DEG
  STALL_PREVENTION: 1         # ArduPlane STALL_PREVENTION: the load-factor roll limit
  battery_low_cell_v: 3.4     # battery failsafe: loaded volts per cell (0 = off) ...
  battery_low_timer_s: 10.0   # ... held this long (BATT_LOW_TIMER), then BATT_FS_LOW_ACT
  BATT_LOW_VOLT: null         # pack volts; null: battery_low_cell_v a cell
  BATT_FS_LOW_ACT: 1          # 1 RTL (what the SITL flies for any action but 0), 0 none
  # served to the companion with ArduPlane's defaults (sim/params.py), not acted on:
  BATT_LOW_MAH: 0.0
  BATT_CRT_VOLT: 0.0
  BATT_FS_CRT_ACT: 0
  FS_LONG_ACTN: 0
  FS_GCS_ENABL: 0

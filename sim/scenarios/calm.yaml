# No wind, no turbulence, no sensor or payload noise: for plausibility checks.
seed: 1
wind:
  speed_mps: 0.0
  gust_peak_mps: 0.0
  turbulence: none
payload:
  idle_power_w: 5.0
  power_noise_std_w: 0.0
sensors:
  battery_voltage_noise_v: 0.0
  battery_current_noise_a: 0.0

# A windy day: 8 m/s from the south-west, strong gusts, moderate turbulence.
seed: 7
wind:
  speed_mps: 8.0
  direction_from_deg: 225.0
  gust_peak_mps: 4.0
  gust_mean_interval_s: 20.0
  gust_duration_s: 3.0
  turbulence: milspec
  turbulence_windspeed_20ft_mps: 8.0
  turbulence_severity: 3
payload:
  idle_power_w: 5.0
  power_noise_std_w: 0.5
  qos:
    - {name: QOS_RATE, default: 1.0, minimum: 0.0, maximum: 4.0, power_w_per_unit: 2.0}
sensors:
  battery_voltage_noise_v: 0.01
  battery_current_noise_a: 0.05

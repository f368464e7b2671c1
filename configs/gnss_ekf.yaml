# GPS(+BeiDou) extended Kalman filter (the paper's "Kalman filter GPS" comparison).
method: ekf
gnss:
  systems: [G, C, E, R]
  elevation_mask_deg: 15.0
  weighting: elevation_cn0
  sigma0_m: 3.0
  use_doppler: true
  doppler_sigma_mps: 0.5
ekf:
  accel_psd_m2s3: 1.0      # white acceleration PSD per ECEF axis [m^2/s^3]
  clock_bias_psd_m2s: 1.0  # [m^2/s]
  clock_drift_psd_m2s3: 0.1
  innovation_gate_sigma: 0.0

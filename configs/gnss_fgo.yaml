# GNSS factor graph (the main preset): pseudorange + Doppler with Cauchy kernels, constant
# velocity and a linear clock model in iSAM2 every epoch; a full LM re-solve of the whole graph
# every 100 epochs in a background worker, merged back; and a final re-solve by graduated
# non-convexity with a truncated-least-squares loss (GNC-TLS), which rejects NLOS outliers that
# a Cauchy kernel only down-weights. Robust losses matter most in urban canyons.
method: fgo
gnss:
  systems: [G, C, E, R]
  elevation_mask_deg: 15.0
  weighting: elevation_cn0   # sigma^2 = sigma0^2 (1 + 1/sin^2 el)/2 * 10^((45 - C/N0)/10)
  sigma0_m: 3.0              # [m]
  use_doppler: true
  doppler_sigma_mps: 0.5     # [m/s]
fgo:
  accel_psd_m2s3: 1.0        # white acceleration PSD per ECEF axis [m^2/s^3]
  clock_bias_psd_m2s: 1.0    # random walk of c*bias beyond the drift [m^2/s]
  clock_drift_psd_m2s3: 0.1  # random walk of the drift [m^2/s^3]
  pseudorange_kernel: {kind: cauchy, k: 2.0}   # k in sigmas
  doppler_kernel: {kind: cauchy, k: 2.0}
  batch:
    every_n_epochs: 100
    solver: lm
    final_solver: gnc
    gnc_loss: tls
    gnc_inlier_probability: 0.99
    final: true
  window:                    # GNC-TLS over the last 10 epochs before each epoch is published: the
    enabled: true            # factors it rejects leave iSAM2, so the online estimate is robust
    length_epochs: 10        # at every epoch, not only at the final solve
    gnc_step: 3.0
  online_sigma:              # online sigma x sqrt(variance factor) per ENU axis: how far the next
    scale_by_variance_factor: true   # 20 (and 5) epochs revise each online position vs its covariance
    revision_lag_epochs: 20
    revision_window_epochs: 60
  output: smoothed

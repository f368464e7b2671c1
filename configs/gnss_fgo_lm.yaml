# As gnss_fgo, but the final re-solve is Levenberg-Marquardt on the Cauchy graph (no GNC):
# faster, less robust to NLOS. Its final LM and the converged iSAM2 solve the same problem,
# so metrics.json's stats show how closely the two agree.
method: fgo
gnss:
  systems: [G, C, E, R]
  elevation_mask_deg: 15.0
  weighting: elevation_cn0
  sigma0_m: 3.0
  use_doppler: true
  doppler_sigma_mps: 0.5
fgo:
  accel_psd_m2s3: 1.0
  clock_bias_psd_m2s: 1.0
  clock_drift_psd_m2s3: 0.1
  pseudorange_kernel: {kind: cauchy, k: 2.0}
  doppler_kernel: {kind: cauchy, k: 2.0}
  batch:
    every_n_epochs: 100
    solver: lm
    final_solver: lm
    final: true
  online_sigma:              # online sigma x sqrt(variance factor) per ENU axis: how far the next
    scale_by_variance_factor: true   # 20 (and 5) epochs revise each online position vs its covariance
    revision_lag_epochs: 20
    revision_window_epochs: 60
  output: smoothed

# gnss_fgo plus the 3D building map: satellites whose line of sight passes through a building
# (at the estimate and within its 1-sigma) are excluded; grazing ones are de-weighted; LOS
# pseudoranges near many buildings are de-weighted for multipath. Where the map has no
# building within coverage_radius_m, satellites are left to the robust kernels. The map
# classifies far better from the smoothed trajectory (about 3 m) than from the online estimate
# (about 8 m), so the smoothed output comes from a second pass that looks from the first
# pass's smoothed trajectory; the online (causal) metrics are those of the first pass.
method: fgo
gnss:
  systems: [G, C, E, R]
  elevation_mask_deg: 15.0
  weighting: elevation_cn0
  sigma0_m: 3.0
  use_doppler: true
  doppler_sigma_mps: 0.5
nlos:
  enabled: true
  buildings: null            # the dataset's own building model (buildings/*.kml)
  height_offset_m: null       # the dataset's datum relation (TST: HK MSL -> WGS84, the cited EGM2008 geoid undulation)
  coverage_radius_m: 60.0
  policy: exclude
  nlos_sigma_scale: 5.0
  sample_sigma: 1.0
  multipath_gain: 1.0
  min_satellites: 5
  smoothed_passes: 1         # offline: replay once more with the map looking from the smoothed trajectory
fgo:
  accel_psd_m2s3: 1.0
  clock_bias_psd_m2s: 1.0
  clock_drift_psd_m2s3: 0.1
  pseudorange_kernel: {kind: cauchy, k: 2.0}
  doppler_kernel: {kind: cauchy, k: 2.0}
  batch:
    every_n_epochs: 100
    solver: lm
    final_solver: gnc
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

# lidar_gnss plus the 3D building map's NLOS handling (as gnss_fgo_nlos): LiDAR odometry
# between the GNSS epochs and through GNSS gaps, and satellites whose line of sight passes
# through a building excluded. Not yet the paper's full fusion: no wall matching, particle map
# matching or loop closure.
method: fgo
gnss:
  systems: [G, C, E, R]
  elevation_mask_deg: 15.0
  weighting: elevation_cn0
  sigma0_m: 3.0
  use_doppler: true
  doppler_sigma_mps: 0.5
lidar:
  enabled: true
  odometry: auto             # precomputed poses if the dataset has them, else KISS-ICP on its scans
  compass: auto              # the dataset's compass, else the odometry yaw aligned online to GNSS (TST); never the truth
  heading_state: true       # the aligned yaw (or the compass bias) learnt online: its error a state of the graph
  compass_noise_deg: 1.0
  compass_bias_walk_deg_per_sqrt_s: 0.05
  compass_bias_learn: true   # the compass's bias learnt from open-sky GNSS Doppler (lidar/compass_bias.py)
  mount_yaw_deg: null        # the dataset's (simulator 0), else the calibration pass (TST: from the odometry)
  sigma_m: 0.05              # per-step floor [m]
  sigma_fraction: 0.02       # + 2% of the step's path (about 1 deg of heading)
  vertical_sigma_m: 0.2       # precomputed odometry; KISS-ICP steps use lidar.icp.vertical_sigma_m (3 m)
nlos:
  enabled: true
  buildings: null            # the dataset's own building model
  height_offset_m: null       # the dataset's datum relation (TST: HK MSL -> WGS84, the cited EGM2008 geoid undulation)
  coverage_radius_m: 60.0
  policy: exclude
  nlos_sigma_scale: 5.0
  sample_sigma: 1.0
  multipath_gain: 1.0
  min_satellites: 5
  smoothed_passes: 1
fgo:
  accel_psd_m2s3: 1.0
  clock_bias_psd_m2s: 1.0
  clock_drift_psd_m2s3: 0.1
  pseudorange_kernel: {kind: cauchy, k: 2.0}
  doppler_kernel: {kind: cauchy, k: 2.0}
  odometry_kernel: {kind: none}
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

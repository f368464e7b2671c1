# The paper's full fusion: LiDAR odometry between the
# GNSS epochs and through GNSS gaps, satellites whose line of sight passes through a building
# excluded, and walls fitted in the scans matched by particles against the building map (eq. 14):
# a position factor per accepted match, and loop closures verified by ICP between keyframes of
# states that come back near each other. Needs the dataset's own raw scans (the simulator's) and
# a building map: on the TST drive, which has no raw scans, it refuses (exit 2).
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
  compass_noise_deg: 1.0
  compass_bias_walk_deg_per_sqrt_s: 0.05
  compass_bias_learn: true   # the compass's bias learnt from open-sky GNSS Doppler (lidar/compass_bias.py)
  mount_yaw_deg: null        # the dataset's (simulator 0), else the calibration pass (TST: from the odometry)
  sigma_m: 0.05              # per-step floor [m]
  sigma_fraction: 0.02       # + 2% of the step's path (about 1 deg of heading)
  vertical_sigma_m: 0.2       # precomputed odometry; KISS-ICP steps use lidar.icp.vertical_sigma_m (3 m)
  loop_closure:
    enabled: true
    search_radius_m: 15.0    # a state this close (2D) to one at least min_time_gap_s older
    min_time_gap_s: 60.0
    min_fitness: 0.5         # ICP: share of points with a correspondence
    max_rmse_m: 0.3          # ICP: RMS point-to-plane distance of the correspondences
    max_correction_m: 5.0    # the ICP may move the estimates' offset this far
    sigma_m: 0.2             # horizontal; vertical 5 m unless the ICP matched horizontal surfaces too
  map_matching:
    enabled: true
    gate_chi2: 18.4          # drop a match this far (chi2, 2 dof) from the estimate
    update_map: false        # true: walls the map lacks (1.5 m from every mapped wall), seen 5 times, are added
    new_wall_min_views: 5
    walls: {threshold_m: 0.3, max_walls: 10, samples_per_wall: 15}
    matching: {particles: 400, fine_particles: 120, seeds: 5, range_sigma_m: 0.5, min_inlier_fraction: 0.6,
               sigma_floor_m: 0.5}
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
  map_match_kernel: {kind: cauchy, k: 3.0}
  loop_closure_kernel: {kind: cauchy, k: 3.0}
  map_error:                 # the map's footprint error as a state M(k) (factors/map_error.py): open-sky
    enabled: true            # GNSS teaches it, canyon matches take what it taught; off = eq. 16's
    sigma_h_m: 0.5           # independent positions, which pull the open-sky track onto the map
    sigma_v_m: 0.1
    length_m: 30.0
  batch:
    every_n_epochs: 100
    solver: lm
    final_solver: lm           # LM with the Cauchy kernels, not GNC-TLS: on the default city's seeds 0-8
                               # (simulator v5) as good or better on every seed (seed 0 3D 1.00 vs 1.45 m)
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

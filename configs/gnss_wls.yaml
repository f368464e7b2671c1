# Per-epoch weighted least squares single point positioning (baseline).
method: wls
gnss:
  systems: [G, C, E, R]
  elevation_mask_deg: 15.0
  weighting: elevation_cn0
  sigma0_m: 3.0          # zenith sigma at C/N0 >= cn0_ref [m]
  use_doppler: false

# GNSS factor graph as gnss_fgo, but the full re-solve uses graduated non-convexity with a
# truncated-least-squares loss (GNC-TLS) over the pseudorange and Doppler factors. iSAM2 keeps
# Cauchy kernels online; the re-solve replaces them by GNC's own loss and rejects outliers.
# Slower (the final GNC solve dominates: ~25 s for 500 epochs here) and more accurate in canyons.
method: fgo
gnss:
  systems: [G, C, E, R]
  elevation_mask_deg: 15.0
  weighting: elevation_cn0
  sigma0_m: 3.0
  use_doppler: true
  doppler_sigma_mps: 0.5
fgo:
  pseudorange_kernel: {kind: cauchy, k: 2.0}
  doppler_kernel: {kind: cauchy, k: 2.0}
  batch:
    every_n_epochs: 0          # GNC only in the final re-solve
    solver: gnc
    gnc_loss: tls
    gnc_inlier_probability: 0.99
    final: true
  output: smoothed

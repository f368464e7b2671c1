# The first seed table: the procedural city, seeds 0-4, 120 s flights (with LiDAR), the GNSS
# factor graph against the full fusion.
#   urbannav batch scripts/sweeps/seeds_procedural.yaml --out results/seeds_procedural
datasets:
  - simulate: {city: procedural, seeds: [0, 1, 2, 3, 4], duration_s: 120}
configs: [gnss_fgo, full]

# The sigma calibration check: the default scenario's city and flight, seeds 0-29. A run's Up
# error is mostly one level, so each run is about one draw of it; the pooled error / sigma rms
# in summary.md needs many runs to tell an honest sigma (rms 1) from a wrong one: with 30 runs a
# 95 % range of about 0.75-1.25 (10 runs: 0.57-1.43).
#   urbannav batch scripts/sweeps/seeds_default_city_30.yaml --out results/seeds_default_city_30 --workers 2
datasets:
  - simulate: {city: procedural, seeds: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23, 24, 25, 26, 27, 28, 29]}
configs: [gnss_fgo, full]

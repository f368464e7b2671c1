# The default scenario's city and flight (403 s: park, canyon, covered alley, deck), seeds 0-9:
# the GNSS factor graph against the full fusion, median and worst over seeds.
#   urbannav batch scripts/sweeps/seeds_default_city.yaml --out results/seeds_default_city
datasets:
  - simulate: {city: procedural, seeds: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]}
configs: [gnss_fgo, full]

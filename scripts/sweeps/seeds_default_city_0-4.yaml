# The default scenario's city and flight (403 s: park, canyon, covered alley, deck), seeds 0-4:
# the README's seed table (the GNSS factor graph against the full fusion), in about 20 minutes
# on 2 cores; seeds_default_city.yaml runs all ten.
#   urbannav batch scripts/sweeps/seeds_default_city_0-4.yaml --out results/seeds_0-4 --workers 2
datasets:
  - simulate: {city: procedural, seeds: [0, 1, 2, 3, 4]}
configs: [gnss_fgo, full]

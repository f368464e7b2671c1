# The held-out real city of issue 12: the PLATEAU Shibuya model, a drone 30 m above its longest
# free street, there and back (172 s at 5 m/s, slow turns), sensors simulated against a world
# that differs from the map (the simulator's default map_error), seeds 0-2; GNSS alone against
# the full fusion. Make the path first (it is written beside this file):
#   python scripts/shibuya_street_path.py --out scripts/sweeps/shibuya_street.csv
#   urbannav batch scripts/sweeps/shibuya_street.yaml --out results/shibuya --workers 2
datasets:
  - simulate:
      city: ../../../shared/data/plateau_shibuya/shibuya_buildings.gpkg
      path: shibuya_street.csv
      seeds: [0, 1, 2]
      ground_height_m: 5.0
configs: [gnss_fgo, full]

#!/usr/bin/env python3
"""Time the generation of the default simulated scenario on this machine (goal: <= 60 s on 2 cores),
with the perfect map (map_error none) and the realistic world (the default) in the same run.

Prints the wall time per stage, the ratio of the whole generation to the flight's duration
(real-time factor) and, as the baseline measured in the same run, the time Open3D needs just to
cast the same number of LiDAR rays against the same mesh: the simulator's LiDAR stage divided by
that is its overhead (noise, quantisation, compression, files). Last line: the realistic world's
total time over the perfect map's (the cost of the world and its clutter).

    python scripts/bench_simulator.py [--out DIR] [--repeat N]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--out", type=Path, default=None, help="output folder (default: a temporary one)"
    )
    ap.add_argument("--repeat", type=int, default=1)
    args = ap.parse_args()

    import open3d as o3d

    from urbannav_gtsam.maps import BuildingMap
    from urbannav_gtsam.sim import SimConfig, simulate
    from urbannav_gtsam.sim.lidar import Vlp16Model

    totals: dict[str, list[float]] = {"none": [], "realistic": []}
    for k, mode in [(k, m) for k in range(args.repeat) for m in ("none", "realistic")]:
        with tempfile.TemporaryDirectory() as tmp:
            out = args.out or Path(tmp) / "default"
            s = simulate(out, SimConfig(map_error=mode))
            totals[mode].append(s.runtime_s)
            bmap = BuildingMap.from_file(
                out / "buildings" / "city.geojson",
                np.array(s_origin(out)),
                ground_height_m=SimConfig().ground_height_m,
                crop_radius_m=None,
                use_cache=False,
            )
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(
                o3d.core.Tensor(bmap.vertices.astype(np.float32)),
                o3d.core.Tensor(bmap.triangles.astype(np.uint32)),
            )
            d = Vlp16Model().directions.reshape(-1, 3).astype(np.float32)
            rays = np.concatenate(
                [np.tile([0.0, 0.0, 30.0], (len(d), 1)).astype(np.float32), d], axis=1
            )
            batch = np.tile(rays, (8, 1))
            t0 = time.perf_counter()
            n_batches = int(np.ceil(s.scans / 8))
            for _ in range(n_batches):
                scene.cast_rays(o3d.core.Tensor(batch))
            cast_s = time.perf_counter() - t0
        print(
            f"run {k + 1}, map_error {mode}: {s.duration_s:.0f} s flight, {s.epochs} GNSS epochs, {s.scans} scans "
            f"({s.mean_points_per_scan:.0f} points per scan on average)"
        )
        for stage, sec in s.timings_s.items():
            print(f"  {stage:<20} {sec:6.2f} s")
        print(
            f"  {'total':<20} {s.runtime_s:6.2f} s   (goal <= 60 s; {s.runtime_s / s.duration_s:.3f} x the flight time)"
        )
        print(
            f"  baseline: Open3D casting the same {s.scans * len(d) / 1e6:.0f} M rays alone: {cast_s:.2f} s; "
            f"LiDAR stage / baseline = {s.timings_s['lidar'] / cast_s:.2f}"
        )
    base, real = min(totals["none"]), min(totals["realistic"])
    print(
        f"world != map (realistic) / perfect map (none), best of {args.repeat}: "
        f"{real:.2f} s / {base:.2f} s = {real / base:.2f}"
    )


def s_origin(out: Path) -> list[float]:
    import json

    return json.loads((out / "scenario.json").read_text())["origin_ecef_m"]


if __name__ == "__main__":
    main()

#!/usr/bin/env python3
"""Time per scan of each LiDAR module on the default simulated scenario's city scans (2 cores).

Modules: reading a scan (range image -> points), KISS-ICP registration, the degeneracy check
(voxel normals and sum n n^T), the keyframe (turn to ENU axes, 0.5 m voxels), wall and floor
fitting (plumb-plane MSAC) with the sampling of Z_s, particle map matching (eq. 14, started 3 m
off the truth) and a loop-closure attempt of the keyframe against the previous one (its cloud
cached, as in the replay). The replay runs keyframes, walls and matching once per second and
KISS-ICP at 2 Hz, and loop closure only at candidates; "all but loop" is every per-scan module
on every scan, the worst case. Baseline, measured in the same run: one Open3D voxel downsample
of the same scan (the cheapest operation any point-cloud pipeline does). Goal of issue 5: all
modules together <= 100 ms per 30k-point scan (real time at 10 Hz).

    python scripts/bench_lidar.py [--scans 200] [--dir SCENARIO]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--scans", type=int, default=200, help="consecutive scans timed (from the canyon)"
    )
    ap.add_argument(
        "--dir",
        type=Path,
        default=None,
        help="a simulated scenario (default: the cached default one)",
    )
    args = ap.parse_args()

    import open3d as o3d

    from urbannav_gtsam.datasets import open_dataset
    from urbannav_gtsam.datasets.truth import truth_at
    from urbannav_gtsam.lidar.compass import CompassFile
    from urbannav_gtsam.lidar.icp_odometry import IcpConfig, _information, _new_icp
    from urbannav_gtsam.lidar.keyframes import Keyframe, KeyframeIndex, voxel_downsample
    from urbannav_gtsam.lidar.loop_closure import LoopCloser, LoopClosureConfig
    from urbannav_gtsam.lidar.map_matching import ParticleMapMatcher
    from urbannav_gtsam.lidar.scan_format import SimScanReader, ranges_to_points
    from urbannav_gtsam.lidar.walls import fit_planes, sample_floor_points, sample_wall_points
    from urbannav_gtsam.maps import BuildingMap
    from urbannav_gtsam.records import GpsTime
    from urbannav_gtsam.sim import ensure_default_scenario

    folder = args.dir or ensure_default_scenario()[0]
    ds = open_dataset(folder)
    bmap = BuildingMap.from_file(
        ds.buildings, ds.origin_ecef_m, ground_height_m=ds.building_ground_height_m
    )
    compass = CompassFile(ds.compass)
    reader = SimScanReader(folder / "lidar")
    times = reader.times
    first = 600  # t = 60 s: the canyon
    cfg = IcpConfig()
    icp = _new_icp(cfg)
    matcher = ParticleMapMatcher(bmap)
    rng = np.random.default_rng(0)
    names = (
        "read scan",
        "KISS-ICP",
        "degeneracy check",
        "keyframe",
        "walls + floors",
        "map matching",
        "loop-closure ICP",
    )
    t_mod: dict[str, list[float]] = {n: [] for n in names}
    t_base, n_pts, prev = [], [], None
    kfs = KeyframeIndex([])
    closer = LoopCloser(
        kfs, LoopClosureConfig(enabled=True, min_time_gap_s=0.05, attempt_every_s=0.0)
    )
    truth_hist: list[np.ndarray] = []
    for i in range(first, first + args.scans):
        t = GpsTime(*times[i])
        c0 = time.perf_counter()
        pts = ranges_to_points(reader.ranges(i), reader.model).astype(np.float64)
        c1 = time.perf_counter()
        icp.register_frame(pts, np.zeros(len(pts)))
        c2 = time.perf_counter()
        _information(pts, cfg.normals_voxel_m)
        c3 = time.perf_counter()
        yaw = compass.heading_enu(t)
        rz = np.array(
            [[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]]
        )
        kf = Keyframe(t, voxel_downsample(pts @ rz.T, 0.5).astype(np.float32))
        c4 = time.perf_counter()
        walls, floors = fit_planes(np.asarray(kf.points, float), rng=rng)
        zs, fl = sample_wall_points(walls, 15, rng), sample_floor_points(floors, 15, rng)
        c5 = time.perf_counter()
        truth = bmap.frame.to_enu(truth_at(ds.truth, [t])[0])
        matcher.match(zs, truth + [2.1, -2.1, 0.5], np.diag([9.0, 9.0, 4.0]), len(walls), fl)
        c6 = time.perf_counter()
        if (
            prev is not None
        ):  # one attempt against the previous keyframe (its cloud cached, as in the replay)
            kfs.keyframes.append(kf)
            kfs._t = np.append(kfs._t, t.total_seconds)
            closer.close(len(kfs) - 1, t, truth, lambda ks: np.array([truth_hist[j] for j in ks]))
        c7 = time.perf_counter()
        c7 = time.perf_counter()
        o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)).voxel_down_sample(0.5)
        c8 = time.perf_counter()
        for n, dt in zip(
            names, (c1 - c0, c2 - c1, c3 - c2, c4 - c3, c5 - c4, c6 - c5, c7 - c6), strict=True
        ):
            t_mod[n].append(dt)
        t_base.append(c8 - c7)
        n_pts.append(len(pts))
        if prev is None:
            kfs.keyframes.append(kf)
            kfs._t = np.append(kfs._t, t.total_seconds)
            closer.close(0, t, truth, None)
        truth_hist.append(truth)
        prev = kf
    base = float(np.median(t_base))
    rows = [(n, t_mod[n]) for n in names]
    per_scan = [n for n in names if n != "loop-closure ICP"]
    total = np.sum(
        [np.array(t_mod[n]) for n in per_scan], axis=0
    )  # loop closure runs per candidate only
    print(
        f"{args.scans} canyon scans of the default scenario, {np.mean(n_pts):.0f} points each on average"
    )
    print(f"{'module':<18}{'median ms':>10}{'p95 ms':>9}{'x baseline':>12}")
    for name, t in [*rows, ("all but loop", total)]:
        t = np.asarray(t)
        print(
            f"{name:<18}{1e3 * np.median(t):10.1f}{1e3 * np.percentile(t, 95):9.1f}{np.median(t) / base:12.1f}"
        )
    print(
        f"{'baseline: voxel':<18}{1e3 * base:10.1f}   (Open3D voxel_down_sample 0.5 m of the same scan)"
    )
    lc = np.median(t_mod["loop-closure ICP"][1:])
    print(
        f"every per-scan module on every scan at 10 Hz needs <= 100 ms: "
        f"{'met' if np.median(total) <= 0.1 else 'not met'} ({1e3 * np.median(total):.0f} ms); a loop-closure "
        f"attempt adds {1e3 * lc:.0f} ms at a candidate"
    )
    sched = (
        10 * np.median(t_mod["read scan"])
        + 2 * (np.median(t_mod["KISS-ICP"]) + np.median(t_mod["degeneracy check"]))
        + np.median(t_mod["keyframe"])
        + np.median(t_mod["walls + floors"])
        + np.median(t_mod["map matching"])
    )
    print(
        f"as the replay schedules them (10 reads, KISS-ICP at 2 Hz, keyframe, walls and matching at 1 Hz): "
        f"{1e3 * sched:.0f} ms per second of flight ({100 * sched:.0f} % of real time)"
    )


if __name__ == "__main__":
    main()

#!/usr/bin/env python3
"""Benchmark ``BuildingMap``; prints ratios against baselines run in the same process.

1. NLOS prediction on the real TST map (UrbanNav 2019-04-28, GNSS_RUMS KML): 10 satellites x 1000
   receiver positions along the ground-truth path, one ``los_blocked`` call (goal <= 3 ms on
   2 cores; median of 20 runs). Baselines on the same rays: a vectorised pure-shapely 2.5D check
   (2D ray segment vs footprints, blocked when the ray height at entry is below the roof), and
   the same rays cast one by one through Open3D. The agreement with the shapely check is printed.
2. Map load time of the PLATEAU Shibuya GPKG (802 buildings, origin at the footprints' centroid),
   cold (read + build + write cache) and from the npz cache.

Skips a part with a message when its data or ``urbannav_gtsam.maps.readers`` is missing.
Usage: python scripts/bench_building_map.py [--runs 20] [--receivers 1000] [--sats 10]
"""

from __future__ import annotations

import argparse
import logging
import os
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import shapely

from urbannav_gtsam.geodesy import lla_to_ecef
from urbannav_gtsam.maps import BuildingMap

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
TST = DATA / "urbannav_hk_tst_20190428"
SHIBUYA = DATA / "plateau_shibuya" / "shibuya_buildings.gpkg"


def _median_ms(fn: Callable[[], object], runs: int) -> float:
    fn()  # warm-up (builds the scene)
    ts = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(ts))


def shapely_los_blocked(
    m: BuildingMap, rx: np.ndarray, dirs: np.ndarray, max_range_m: float
) -> np.ndarray:
    """Pure-shapely 2.5D baseline: (M, N) blocked flags for prismatic buildings."""
    mm, n = len(rx), len(dirs)
    horiz = np.hypot(dirs[:, 0], dirs[:, 1])
    tan_el = dirs[:, 2] / np.maximum(horiz, 1e-12)
    top = float(m.top_z.max())
    # horizontal reach: until the ray leaves range or climbs above the highest roof
    reach = np.minimum(
        max_range_m * horiz[None, :],
        np.where(tan_el[None, :] > 0, (top - rx[:, 2:3]) / np.maximum(tan_el, 1e-12), max_range_m),
    )
    reach = np.maximum(reach, 1e-3)
    u = dirs[:, :2] / np.maximum(horiz, 1e-12)[:, None]
    start = np.broadcast_to(rx[:, None, :2], (mm, n, 2))
    end = start + reach[..., None] * u[None]
    lines = shapely.linestrings(np.stack([start, end], axis=2).reshape(-1, 2, 2))
    ray_i, fp_j = m._tree.query(lines, predicate="intersects")
    fps = np.asarray(m.footprints_enu, dtype=object)
    inter = shapely.intersection(lines[ray_i], fps[fp_j])
    starts = shapely.points(start.reshape(-1, 2)[ray_i])
    dist = shapely.distance(starts, inter)
    z = rx[ray_i // n, 2] + dist * tan_el[ray_i % n]
    hit = (z <= m.top_z[fp_j]) & (z >= m.base_z[fp_j])
    out = np.zeros(mm * n, bool)
    out[ray_i[hit]] = True
    return out.reshape(mm, n)


def bench_tst(runs: int, n_rx: int, n_sat: int) -> None:
    kml = TST / "buildings" / "tst_buildings.kml"
    truth = TST / "groundtruth" / "span_cpt_llh.csv"
    if not kml.is_file() or not truth.is_file():
        print(f"[skip] TST data missing under {TST}")
        return
    llh = np.loadtxt(truth, delimiter=",")[:, 2:5]
    origin = lla_to_ecef(np.radians(llh[0, 0]), np.radians(llh[0, 1]), llh[0, 2])
    with tempfile.TemporaryDirectory() as cache:
        t0 = time.perf_counter()
        m = BuildingMap.from_file(kml, origin, cache_dir=Path(cache))
        t_load = time.perf_counter() - t0
    print(f"TST map: {m} (load {1e3 * t_load:.1f} ms)")
    rng = np.random.default_rng(1)
    path = m.to_enu(lla_to_ecef(np.radians(llh[:, 0]), np.radians(llh[:, 1]), llh[:, 2]))
    idx = rng.integers(0, len(path), n_rx)
    rx = path[idx] + np.column_stack([rng.normal(0, 2.0, (n_rx, 2)), np.zeros(n_rx)])
    el = np.radians(rng.uniform(10, 80, n_sat))
    az = rng.uniform(0, 2 * np.pi, n_sat)
    dirs = np.column_stack([np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)])
    max_range = 2000.0

    t_o3d = _median_ms(lambda: m.los_blocked(rx, dirs, max_range), runs)
    blocked = m.los_blocked(rx, dirs, max_range)
    n_base = max(3, runs // 4)
    t_shp = _median_ms(lambda: shapely_los_blocked(m, rx, dirs, max_range), n_base)
    ref = shapely_los_blocked(m, rx, dirs, max_range)
    sub = min(n_rx, 100)  # one-by-one casts on a subset, scaled to all rays
    t0 = time.perf_counter()
    for i in range(sub):
        for j in range(n_sat):
            m.los_blocked(rx[i], dirs[j], max_range)
    t_one = 1e3 * (time.perf_counter() - t0) * n_rx / sub
    inside = m.inside(rx)
    agree = float(np.mean(blocked == ref))
    print(
        f"los_blocked {n_sat} sats x {n_rx} rx = {blocked.size} rays, {os.cpu_count()} cores: "
        f"median {t_o3d:.2f} ms over {runs} runs (goal <= 3 ms: {'OK' if t_o3d <= 3 else 'MISSED'})"
    )
    print(f"  NLOS fraction {blocked.mean():.3f}; receivers inside a footprint {inside.mean():.3f}")
    print(
        f"  baseline shapely 2.5D (vectorised): {t_shp:.1f} ms  -> ratio o3d/shapely "
        f"{t_o3d / t_shp:.4f} (x{t_shp / t_o3d:.0f} faster); agreement {100 * agree:.2f} %"
    )
    print(
        f"  baseline one ray per call (from {sub * n_sat} calls): {t_one:.1f} ms -> ratio "
        f"{t_o3d / t_one:.5f} (x{t_one / t_o3d:.0f} faster)"
    )


def bench_shibuya() -> None:
    if not SHIBUYA.is_file():
        print(f"[skip] Shibuya GPKG missing at {SHIBUYA}")
        return
    from urbannav_gtsam.maps import read_buildings

    class _Count(logging.Handler):
        def __init__(self) -> None:
            super().__init__()
            self.records: list[logging.LogRecord] = []

        def emit(self, record: logging.LogRecord) -> None:
            self.records.append(record)

    log = logging.getLogger("urbannav_gtsam.maps")
    counter = _Count()
    log.addHandler(counter)
    log.propagate = False  # reader warnings are counted, not printed
    b = read_buildings(SHIBUYA)
    if counter.records:
        print(
            f"  (reader skipped {len(counter.records)} features, e.g. "
            f"{counter.records[0].getMessage()})"
        )
    c = shapely.union_all([x.footprint_lonlat for x in b]).centroid
    # ellipsoidal ground ~ 70 m (about 33 m MSL + 37 m geoid); only used for relative heights here
    origin = lla_to_ecef(np.radians(c.y), np.radians(c.x), 70.0)
    with tempfile.TemporaryDirectory() as cache:
        t0 = time.perf_counter()
        cold = BuildingMap.from_file(SHIBUYA, origin, cache_dir=Path(cache))
        t_cold = time.perf_counter() - t0
        warm_ts = []
        for _ in range(5):
            t0 = time.perf_counter()
            warm = BuildingMap.from_file(SHIBUYA, origin, cache_dir=Path(cache))
            warm_ts.append(time.perf_counter() - t0)
        t_warm = float(np.median(warm_ts))
        assert warm.loaded_from_cache and np.array_equal(warm.vertices, cold.vertices)
        t0 = time.perf_counter()
        _ = warm.scene
        t_scene = time.perf_counter() - t0
    print(
        f"Shibuya map: {cold}, {len(b)} read; load cold {1e3 * t_cold:.0f} ms, cached "
        f"{1e3 * t_warm:.0f} ms (ratio {t_warm / t_cold:.3f}); Embree scene build {1e3 * t_scene:.1f} ms"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--receivers", type=int, default=1000)
    ap.add_argument("--sats", type=int, default=10)
    a = ap.parse_args()
    try:
        import urbannav_gtsam.maps.readers  # noqa: F401
    except ImportError as exc:
        print(f"[skip] urbannav_gtsam.maps.readers unavailable ({exc}): no real-data benchmarks")
        return
    bench_tst(a.runs, a.receivers, a.sats)
    bench_shibuya()


if __name__ == "__main__":
    main()

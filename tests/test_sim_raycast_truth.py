"""SIMULATED ray-cast scans (sim.raycast_truth): a synthetic box city, and the real TST drive.

Synthetic city: origin lat 22.30 deg, lon 114.18 deg, h 10 m; one box building E in [10, 30],
N in [-10, 10] (ENU metres), 20 m tall above the origin's height. Sensors 1.9 m above ground
(z = 1.9 m), so the default per-scan ground plane is z = 0.
"""

from __future__ import annotations

import json
import math
import types
from pathlib import Path

import numpy as np
import pytest
from shapely.geometry import Polygon

from urbannav_gtsam.geodesy import LocalFrame, ecef_to_lla, lla_to_ecef
from urbannav_gtsam.lidar.scan_files import open_scan_source
from urbannav_gtsam.lidar.scan_format import SimScanReader, Vlp16Model
from urbannav_gtsam.maps import Building, BuildingMap
from urbannav_gtsam.records import GpsTime, Truth
from urbannav_gtsam.sim import raycast_truth as rc
from urbannav_gtsam.sim.raycast_truth import (
    raycast_scans,
    raycast_truth_scans,
    read_poses,
)

ORIGIN = lla_to_ecef(np.radians(22.30), np.radians(114.18), 10.0)
FRAME = LocalFrame(ORIGIN)
BOX = (10.0, 30.0, -10.0, 10.0, 20.0)  # E0, E1, N0, N1, roof height [m]
MODEL = Vlp16Model(range_noise_m=0.01)  # 0.1 m tolerance = 10 sigma
TST = "urbannav_hk_tst_20190428"


def rect_lonlat(e0: float, e1: float, n0: float, n1: float) -> Polygon:
    enu = np.array([[e0, n0, 0.0], [e1, n0, 0.0], [e1, n1, 0.0], [e0, n1, 0.0]])
    lla = ecef_to_lla(FRAME.to_ecef(enu))
    return Polygon(np.column_stack([np.degrees(lla[:, 1]), np.degrees(lla[:, 0])]))


@pytest.fixture(scope="module")
def box_map() -> BuildingMap:
    e0, e1, n0, n1, top = BOX
    return BuildingMap([Building(rect_lonlat(e0, e1, n0, n1), top, True, name="box")], ORIGIN)


def to_enu(points: np.ndarray, pos: np.ndarray, yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return points.astype(float) @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]).T + pos


def box_distance(q: np.ndarray, top_z: float) -> np.ndarray:
    """Distance [m] of ENU points to the box's surface (4 walls + roof; the walls go far below ground)."""
    e0, e1, n0, n1, _ = BOX
    lo, hi = np.array([e0, n0, -100.0]), np.array([e1, n1, top_z])
    outside = np.linalg.norm(np.maximum(np.maximum(lo - q, q - hi), 0.0), axis=1)
    inside = np.min(np.concatenate([q - lo, hi - q], axis=1), axis=1)
    return np.where(outside > 0.0, outside, np.maximum(inside, 0.0))


POSES = np.array([[0.0, 0.0, 1.9], [20.0, -30.0, 1.9], [45.0, 25.0, 1.9]])
YAWS = np.radians([0.0, 90.0, -135.0])
TIMES = [GpsTime(2051, 46701.0), GpsTime(2051, 46701.1), GpsTime(2051, 46701.2)]


def test_box_scans_lie_on_walls(box_map: BuildingMap, tmp_path: Path) -> None:
    out = raycast_scans(box_map, TIMES, POSES, YAWS, tmp_path / "scans", model=MODEL, seed=1)
    reader = SimScanReader(out)
    assert isinstance(open_scan_source(out), SimScanReader)
    assert reader.times == [(t.week, t.tow) for t in TIMES] and reader.model == MODEL
    meta = json.loads((out / "sensor.json").read_text())
    assert meta["simulated"] is True and meta["description"].startswith("SIMULATED")
    assert "NOT recorded" in meta["provenance"]["note"] and "ray-cast" in meta["provenance"]["note"]
    w, t, p, y, g = read_poses(out)
    assert np.array_equal(w, [2051] * 3) and np.allclose(t, [x.tow for x in TIMES])
    assert (
        np.allclose(p, POSES, atol=1e-4) and np.allclose(y, YAWS) and np.allclose(g, 0.0, atol=1e-4)
    )
    top_z = float(box_map.top_z[0])
    for i, scan in enumerate(reader):
        q = to_enu(scan.points, POSES[i], YAWS[i])
        ground = np.abs(q[:, 2]) < 0.1
        on_box = box_distance(q, top_z) < 0.1
        assert len(q) > 1000 and ground.sum() > 1000
        assert np.all(ground | on_box), (
            f"scan {i}: {np.sum(~(ground | on_box))} points off the box and ground"
        )
        assert (on_box & ~ground).sum() > 500  # every pose sees the box
    # straight ahead (azimuth column 0, beam nearest 0 deg elevation) at yaw 90 deg: the box's south
    # wall (N = -10), 20 m north of the sensor at (20, -30)
    r = reader.ranges(1)
    b = int(np.argmin(np.abs(MODEL.elevations_rad)))
    assert r[b, 0] > 0
    ahead = to_enu(MODEL.directions[b, 0][None] * r[b, 0], POSES[1], YAWS[1])[0]
    assert ahead[1] == pytest.approx(-10.0, abs=0.1) and ahead[1] > POSES[1, 1] + 19.0
    assert ahead[0] == pytest.approx(POSES[1, 0], abs=0.5)


def test_ground_option_and_determinism(box_map: BuildingMap, tmp_path: Path) -> None:
    a = raycast_scans(box_map, TIMES, POSES, YAWS, tmp_path / "a", model=MODEL, seed=3)
    b = raycast_scans(
        box_map,
        ([2051] * 3, [x.tow for x in TIMES]),
        POSES,
        YAWS,
        tmp_path / "b",
        model=MODEL,
        seed=3,
    )
    for f in sorted(p.name for p in a.iterdir()):
        assert (a / f).read_bytes() == (b / f).read_bytes(), f
    # one plane far below: no ground returns, so every point is on the box (walls extend underground)
    far = raycast_scans(
        box_map, TIMES, POSES, YAWS, tmp_path / "far", model=MODEL, ground_z_m=-500.0
    )
    for i, scan in enumerate(SimScanReader(far)):
        assert np.all(
            box_distance(to_enu(scan.points, POSES[i], YAWS[i]), float(box_map.top_z[0])) < 0.1
        )
    with pytest.raises(ValueError):
        raycast_scans(box_map, TIMES, POSES[:2], YAWS, tmp_path / "bad")


def _fake_dataset(tmp_path: Path, box_map: BuildingMap) -> types.SimpleNamespace:
    """An UrbanNav-like dataset: 6 s of truth driving north at x = 20 towards the box, body x at
    local yaw 48 deg (+42 deg local->ENU = 90 deg), LiDAR mount yaw +1 deg."""
    folder = tmp_path / "fake_drive"
    (folder / "groundtruth").mkdir(parents=True)
    t0 = GpsTime(2051, 1000.0)
    unix0 = (
        t0.total_seconds + 315964800.0 - 18.0 + 2.75
    )  # inverse of SimulatedCompass' time conversion
    qz, qw = math.sin(math.radians(48.0) / 2), math.cos(math.radians(48.0) / 2)
    rows = [
        f"{unix0 + k:.3f} 0 {k} 0 0 0 {qz:.9f} {qw:.9f}" for k in range(-1, 8)
    ]  # from 1 s before
    (folder / "groundtruth" / "span_cpt_local_tum.txt").write_text("\n".join(rows) + "\n")
    times = [t0.add(float(k)) for k in range(7)]
    enu = np.column_stack([np.full(7, 20.0), -40.0 + np.arange(7.0), np.full(7, 1.9)])
    truth = Truth(times, box_map.frame.to_ecef(enu), source="fake")
    return types.SimpleNamespace(
        name="fake_drive", path=folder, truth=truth, buildings=None, lidar_mount_yaw_deg=1.0
    )


def test_truth_scans_cache_and_mount_yaw(box_map: BuildingMap, tmp_path: Path, monkeypatch) -> None:
    ds = _fake_dataset(tmp_path, box_map)
    cache = tmp_path / "cache"
    out = raycast_truth_scans(ds, box_map, cache, rate_hz=2.0, seed=0)
    assert out.parent == cache and len(SimScanReader(out)) == 13  # 6 s at 2 Hz
    _, t, p, y, _ = read_poses(out)
    assert np.allclose(t - 1000.0, np.arange(13) * 0.5, atol=1e-6)
    assert np.allclose(np.degrees(y), 91.0, atol=1e-6)  # truth heading 90 deg + mount 1 deg
    assert np.allclose(p[:, 1], -40.0 + np.arange(13) * 0.5, atol=1e-3)
    meta = json.loads((out / "sensor.json").read_text())
    assert meta["provenance"]["n_scans_expected"] == 13 and meta["simulated"] is True
    stamp = (out / "sensor.json").stat().st_mtime_ns
    assert raycast_truth_scans(ds, box_map, cache, rate_hz=2.0, seed=0) == out
    assert (out / "sensor.json").stat().st_mtime_ns == stamp  # reused, not rewritten
    assert raycast_truth_scans(ds, box_map, cache, rate_hz=2.0, seed=0, max_duration_s=2.0) != out
    # a damaged cache is regenerated
    (out / "scans_00000.npz").unlink()
    assert raycast_truth_scans(ds, box_map, cache, rate_hz=2.0, seed=0) == out
    assert len(SimScanReader(out)) == 13
    # a crash while writing leaves no folder behind (not even the temporary one)
    before = sorted(p.name for p in cache.iterdir())

    def boom(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(rc.ScanWriter, "add", boom)
    with pytest.raises(RuntimeError, match="disk full"):
        raycast_truth_scans(ds, box_map, cache, rate_hz=2.0, seed=5)
    assert sorted(p.name for p in cache.iterdir()) == before


# ---------------------------------------------------------------------- the real TST drive
@pytest.fixture(scope="module")
def tst():
    root = Path(__file__).resolve().parents[1].parent / "shared" / "data"
    if not (root / TST).is_dir():
        pytest.skip(f"real UrbanNav TST data not found at {root / TST} (shared data folder absent)")
    from urbannav_gtsam.datasets import open_dataset
    from urbannav_gtsam.gnss.nlos import NlosConfig

    ds = open_dataset(root / TST)
    # as pipeline.make_nlos_stage builds it (TST heights: HK MSL, -3 m to the ellipsoid)
    bmap = BuildingMap.from_file(
        ds.buildings,
        ds.origin_ecef_m,
        height_offset_m=-3.0,
        ground_height_m=ds.building_ground_height_m,
        crop_radius_m=NlosConfig().crop_radius_m,
    )
    return ds, bmap


def test_tst_first_30_s(tst, tmp_path: Path) -> None:
    ds, bmap = tst
    out = raycast_truth_scans(ds, bmap, tmp_path, rate_hz=10.0, max_duration_s=30.0)
    reader = SimScanReader(out)
    assert len(reader) == 301
    w, t, p, y, g = read_poses(out)
    assert w[0] == ds.truth.times[0].week and t[0] == pytest.approx(ds.truth.times[0].tow)
    assert np.allclose(np.diff(t), 0.1, atol=1e-6)
    assert np.allclose(p[0], bmap.frame.to_enu(ds.truth.pos_ecef_m[0]), atol=1e-3)
    assert np.allclose(g, p[:, 2] - rc.DEFAULT_MOUNT_HEIGHT_M, atol=1e-3)
    import open3d as o3d

    n_points, n_building, worst = [], [], 0.0
    for i, scan in enumerate(reader):
        q = to_enu(scan.points, p[i], y[i])
        building = np.abs(q[:, 2] - g[i]) > 0.15  # the rest is the ground plane
        n_points.append(len(q))
        n_building.append(int(building.sum()))
        d = bmap.scene.compute_distance(o3d.core.Tensor(q[building].astype(np.float32))).numpy()
        worst = max(worst, float(d.max()) if d.size else 0.0)
    n_points, n_building = np.array(n_points), np.array(n_building)
    print(
        f"TST first 30 s: points/scan median {np.median(n_points):.0f} (buildings "
        f"{np.median(n_building):.0f}), worst distance to the mesh {worst:.3f} m"
    )
    assert (
        np.mean(n_points > 1000) > 0.9 and np.mean(n_building > 1000) > 0.9
    )  # a dense urban canyon
    assert worst < 0.2

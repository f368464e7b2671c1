"""Outputs of the LiDAR and map side: the point-cloud map as LAS (laspy) and the updated building
map as GeoJSON (``maps.export``), both read back.

Test city: origin lat 22.30 deg, lon 114.18 deg, h 10 m (ENU metres around it); four blocks on
the ground (one with a courtyard), a raised deck (underside 8 m, roof 12 m above ground) and one
wall added as if found by LiDAR.
"""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import laspy
import numpy as np
import pytest
from shapely.geometry import Polygon

from urbannav_gtsam.geodesy import LocalFrame, ecef_to_lla, lla_to_ecef
from urbannav_gtsam.lidar.pointcloud_map import LAS_FRAME_VLR_USER_ID, write_las
from urbannav_gtsam.maps import Building, BuildingMap
from urbannav_gtsam.maps.export import write_building_map_geojson

LAT0, LON0, H0 = 22.30, 114.18, 10.0
ORIGIN = lla_to_ecef(np.radians(LAT0), np.radians(LON0), H0)
FRAME = LocalFrame(ORIGIN)


def _las_xyz(path: Path) -> np.ndarray:
    las = laspy.read(path)
    return np.column_stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)])


# --------------------------------------------------------------------------- LAS


def test_write_las_random_points_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(7)
    pts = rng.uniform([-400.0, -300.0, -5.0], [350.0, 500.0, 120.0], (4000, 3))
    out = write_las(tmp_path / "map.las", pts, ORIGIN)
    assert out == tmp_path / "map.las" and not list(tmp_path.glob(".*.tmp"))
    las = laspy.read(out)
    h = las.header
    assert str(h.version) == "1.4" and h.point_format.id in (6, 7)
    assert h.point_count == len(pts)
    np.testing.assert_allclose(h.scales, 0.001)
    assert np.all(h.offsets <= pts.min(axis=0)) and np.all(pts.min(axis=0) - h.offsets < 0.001)
    np.testing.assert_allclose(_las_xyz(out), pts, atol=1e-3, rtol=0)
    # the frame: stated in the system identifier, origin in the VLR
    assert "ENU" in h.system_identifier
    vlr = next(v for v in h.vlrs if v.user_id == LAS_FRAME_VLR_USER_ID)
    doc = json.loads(vlr.record_data.decode("utf-8"))
    assert doc["frame"] == "ENU" and doc["units"] == "m"
    np.testing.assert_allclose(doc["origin_ecef_m"], ORIGIN, atol=1e-3)
    assert abs(doc["origin_lat_deg"] - LAT0) < 1e-8 and abs(doc["origin_lon_deg"] - LON0) < 1e-8
    assert abs(doc["origin_h_m"] - H0) < 1e-3


def test_write_las_empty_and_float32(tmp_path: Path) -> None:
    out = write_las(tmp_path / "empty.las", np.zeros((0, 3), np.float32))
    las = laspy.read(out)
    assert las.header.point_count == 0 and len(las.x) == 0
    assert not any(v.user_id == LAS_FRAME_VLR_USER_ID for v in las.header.vlrs)  # no origin given
    # the map builder's float32 points
    pts = np.random.default_rng(1).normal(0.0, 50.0, (500, 3)).astype(np.float32)
    np.testing.assert_allclose(
        _las_xyz(write_las(tmp_path / "f32.las", pts)), pts, atol=1e-3, rtol=0
    )


def test_write_las_drops_nan_points(tmp_path: Path) -> None:
    pts = np.random.default_rng(2).uniform(-20.0, 20.0, (1000, 3))
    bad = np.zeros(len(pts), bool)
    bad[[0, 5, 17, 999]] = True
    pts[0, 0] = np.nan
    pts[5, 2] = np.nan
    pts[17] = np.nan
    pts[999, 1] = np.inf
    las = laspy.read(write_las(tmp_path / "nan.las", pts, ORIGIN))
    assert las.header.point_count == len(pts) - bad.sum()
    np.testing.assert_allclose(_las_xyz(tmp_path / "nan.las"), pts[~bad], atol=1e-3, rtol=0)
    # all NaN: a valid empty file
    assert (
        laspy.read(write_las(tmp_path / "all_nan.las", np.full((3, 3), np.nan))).header.point_count
        == 0
    )


def test_write_pointcloud_map_writes_ply_and_las(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import urbannav_gtsam.lidar.pointcloud_map as pcm
    from urbannav_gtsam import pipeline
    from urbannav_gtsam.results import write_pointcloud_map

    pts = np.random.default_rng(3).uniform(-30.0, 30.0, (300, 3)).astype(np.float32)
    pts[10] = np.nan
    monkeypatch.setattr(pcm, "build_map", lambda *a, **k: pts)
    monkeypatch.setattr(pipeline, "open_scan_source", lambda p: [])
    result = SimpleNamespace(lidar=SimpleNamespace(compass=None, mount_yaw_rad=0.0), estimates=[])
    ply = write_pointcloud_map(tmp_path / "pointcloud_map.ply", result, tmp_path / "scans", ORIGIN)
    assert ply == tmp_path / "pointcloud_map.ply"
    n_ply = int(ply.read_bytes().split(b"element vertex ")[1].split(b"\n")[0])
    las = laspy.read(tmp_path / "pointcloud_map.las")
    assert n_ply == las.header.point_count == len(pts) - 1
    keep = np.all(np.isfinite(pts), axis=1)
    np.testing.assert_allclose(
        _las_xyz(tmp_path / "pointcloud_map.las"), pts[keep], atol=1e-3, rtol=0
    )


# --------------------------------------------------------------------------- building map GeoJSON


def rect_lonlat(e0: float, e1: float, n0: float, n1: float, holes=()) -> Polygon:
    """ENU rectangle (ground level) -> lon/lat [deg] polygon, with optional rectangular holes."""

    def ring(a0, a1, b0, b1):
        enu = np.array([[a0, b0, 0.0], [a1, b0, 0.0], [a1, b1, 0.0], [a0, b1, 0.0]])
        lla = ecef_to_lla(FRAME.to_ecef(enu))
        return np.column_stack([np.degrees(lla[:, 1]), np.degrees(lla[:, 0])])

    return Polygon(ring(e0, e1, n0, n1), [ring(*h) for h in holes])


def small_city() -> list[Building]:
    return [
        Building(rect_lonlat(-60, -20, -50, 50), 25.0, True, name="west"),
        Building(rect_lonlat(20, 60, -50, -5), 40.5, True, name="east_south"),
        Building(
            rect_lonlat(20, 60, 5, 50, holes=[(30, 50, 15, 40)]), 18.0, True, name="east_court"
        ),
        Building(rect_lonlat(-60, 60, 80, 120), 62.0, True, name="north"),
        Building(rect_lonlat(-20, 20, 55, 70), 12.0, True, base_m=8.0, name="deck"),
    ]


def test_building_map_geojson_round_trip(tmp_path: Path) -> None:
    bmap = BuildingMap(small_city(), ORIGIN)
    n = len(bmap)
    assert n == 5 and bmap.n_footprint_walls == len(bmap.walls)
    k = bmap.add_wall(np.array([0.0, -40.0]), np.array([0.0, 40.0]), -0.5, 15.0)
    assert (
        k == bmap.n_footprint_walls and len(bmap.walls) == k + 1
    )  # the count is not moved by add_wall
    path = write_building_map_geojson(bmap, tmp_path / "buildings_updated.geojson")
    assert path == tmp_path / "buildings_updated.geojson" and not list(tmp_path.glob(".*.tmp"))

    # valid JSON, lon/lat in plausible ranges (around the origin), sources as documented
    doc = json.loads(path.read_text())
    assert doc["type"] == "FeatureCollection" and len(doc["features"]) == n + 1
    ll = np.array([c for f in doc["features"] for r in f["geometry"]["coordinates"] for c in r])
    assert np.all(np.abs(ll[:, 0] - LON0) < 0.01) and np.all(np.abs(ll[:, 1] - LAT0) < 0.01)
    assert np.all(np.abs(ll[:, 0]) <= 180.0) and np.all(np.abs(ll[:, 1]) <= 90.0)
    sources = [f["properties"]["source"] for f in doc["features"]]
    assert sources == ["map"] * n + ["lidar"]
    props = {f["properties"]["name"]: f["properties"] for f in doc["features"]}
    assert (
        props["west"]["height"] == pytest.approx(25.0, abs=0.01)
        and "min_height" not in props["west"]
    )
    assert props["deck"]["min_height"] == pytest.approx(8.0, abs=0.01)
    assert props["lidar_wall_0"]["wall_index"] == k
    assert (
        len(
            next(f for f in doc["features"] if f["properties"]["name"] == "east_court")["geometry"][
                "coordinates"
            ]
        )
        == 2
    )  # the courtyard stays a hole

    back = BuildingMap.from_file(path, ORIGIN, use_cache=False)
    # the added wall comes back as a thin building of its own (the reader knows only buildings),
    # so the read-back map has one footprint more than the original
    assert len(back) == n + 1
    assert list(back.names[:n]) == list(bmap.names) and back.names[n] == "lidar_wall_0"
    np.testing.assert_allclose(back.top_z[:n], bmap.top_z, atol=0.05)
    np.testing.assert_allclose(back.base_z[:n], bmap.base_z, atol=0.05)
    for a, b in zip(back.footprints_enu[:n], bmap.footprints_enu):
        assert abs(a.area - b.area) <= 0.01 * b.area
        assert a.symmetric_difference(b).area < 0.01 * b.area
    wall = back.footprints_enu[n]
    assert wall.area == pytest.approx(0.3 * 80.0, rel=0.01)
    assert abs(wall.centroid.x) < 0.01 and abs(wall.centroid.y) < 0.01
    assert back.top_z[n] == pytest.approx(15.0, abs=0.05)
    # its bottom (0.5 m below ground) is not a raised base: it reads back extruded from the default base
    assert back.base_z[n] == pytest.approx(bmap.base_z[0], abs=0.05)
    # a read-back map has no added walls until LiDAR adds some
    assert back.n_footprint_walls == len(back.walls)


def test_building_map_geojson_from_simulated_city(tmp_path: Path) -> None:
    """The simulator's own city (relative heights, a deck) survives a map -> GeoJSON -> map trip."""
    from urbannav_gtsam.sim.city import procedural_city, write_city

    boxes = [
        b
        for b in procedural_city(0)
        if b.name in ("canyon_south_0", "canyon_north_1", "deck", "east_0")
    ]
    src = write_city(tmp_path / "city.geojson", boxes, (LAT0, LON0, H0))
    bmap = BuildingMap.from_file(src, ORIGIN, use_cache=False)
    out = write_building_map_geojson(bmap, tmp_path / "out.geojson")
    assert [f["properties"]["source"] for f in json.loads(out.read_text())["features"]] == [
        "map"
    ] * len(bmap)
    back = BuildingMap.from_file(out, ORIGIN, use_cache=False)
    assert len(back) == len(bmap) == 4
    np.testing.assert_allclose(back.top_z, bmap.top_z, atol=0.05)
    np.testing.assert_allclose(back.base_z, bmap.base_z, atol=0.05)
    np.testing.assert_allclose(
        [p.area for p in back.footprints_enu], [p.area for p in bmap.footprints_enu], rtol=0.01
    )


def test_write_outputs_writes_las_and_buildings(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import urbannav_gtsam.lidar.pointcloud_map as pcm
    from urbannav_gtsam import pipeline
    from urbannav_gtsam.config import load_config
    from urbannav_gtsam.datasets.synthetic import SyntheticDataset
    from urbannav_gtsam.pipeline import ReplayResult
    from urbannav_gtsam.records import Estimate, GpsTime
    from urbannav_gtsam.results import write_outputs

    est = [
        Estimate(
            GpsTime(2051, 46701.0 + t),
            FRAME.to_ecef(np.array([t, 0.0, 1.0])),
            np.zeros(3),
            np.ones(3),
        )
        for t in range(3)
    ]
    ds = SyntheticDataset(n_epochs=3)
    ds.truth = None
    ds.origin_ecef_m = ORIGIN
    ds.lidar_scans = tmp_path / "scans"
    monkeypatch.setattr(pcm, "build_map", lambda *a, **k: np.zeros((0, 3), np.float32))
    monkeypatch.setattr(pipeline, "open_scan_source", lambda p: [])
    bmap = BuildingMap(small_city(), ORIGIN)
    bmap.add_wall(np.array([0.0, -40.0]), np.array([0.0, 40.0]), 0.0, 15.0)
    res = ReplayResult(
        est, est, lidar=SimpleNamespace(compass=None, mount_yaw_rad=0.0), building_map=bmap
    )
    write_outputs(res, ds, load_config("gnss_wls"), tmp_path / "run")
    out = tmp_path / "run"
    assert (
        laspy.read(out / "pointcloud_map.las").header.point_count == 0
    )  # empty map: a valid empty LAS
    feats = json.loads((out / "buildings_updated.geojson").read_text())["features"]
    assert [f["properties"]["source"] for f in feats].count("lidar") == 1
    # without a building map there is no such file
    write_outputs(ReplayResult(est, est), ds, load_config("gnss_wls"), tmp_path / "run2")
    assert not (tmp_path / "run2" / "buildings_updated.geojson").exists()

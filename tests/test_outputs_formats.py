"""Standard trajectory formats (TUM, KITTI, KML, GeoJSON) and the run.json provenance file."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from urbannav_gtsam.datasets.truth import gps_to_unix_s
from urbannav_gtsam.geodesy import LocalFrame, ecef_to_lla, lla_to_ecef
from urbannav_gtsam.outputs import (
    KML_NS,
    file_checksum,
    write_run_json,
    write_trajectory_geojson,
    write_trajectory_kitti,
    write_trajectory_kml,
    write_trajectory_tum,
)
from urbannav_gtsam.records import Estimate, GpsTime, Truth

ORIGIN = lla_to_ecef(np.radians(22.30), np.radians(114.18), 10.0)


@pytest.fixture()
def track():
    """20 estimates on a curve in ENU around ORIGIN, with one NaN sigma; returns (estimates, enu)."""
    frame = LocalFrame(ORIGIN)
    t = np.arange(20.0)
    enu = np.column_stack([30.0 * np.sin(0.1 * t), 12.5 * t - 40.0, 0.3 * t + 1.234])
    ecef = frame.to_ecef(enu)
    est = []
    for k in range(len(t)):
        sig = np.array([1.0, 1.5, 3.0]) if k != 3 else np.full(3, np.nan)
        est.append(Estimate(GpsTime(2051, 46701.0 + t[k] + 0.004), ecef[k], np.zeros(3), sig))
    return est, enu


def _read_tum(path: Path) -> tuple[np.ndarray, np.ndarray]:
    try:
        from evo.tools import file_interface  # type: ignore[import-not-found]
    except ImportError:
        rows = np.loadtxt(path, ndmin=2)
        assert rows.shape[1] == 8
        np.testing.assert_array_equal(rows[:, 4:], np.tile([0, 0, 0, 1], (len(rows), 1)))
        return rows[:, 0], rows[:, 1:4]
    traj = file_interface.read_tum_trajectory_file(str(path))
    return traj.timestamps, traj.positions_xyz


def _read_kitti(path: Path) -> np.ndarray:
    try:
        from evo.tools import file_interface  # type: ignore[import-not-found]
    except ImportError:
        rows = np.loadtxt(path, ndmin=2)
        assert rows.shape[1] == 12
        poses = rows.reshape(-1, 3, 4)
        np.testing.assert_array_equal(poses[:, :, :3], np.tile(np.eye(3), (len(rows), 1, 1)))
        return poses[:, :, 3]
    return file_interface.read_kitti_poses_file(str(path)).positions_xyz


def test_tum_and_kitti_read_back_within_a_millimetre(tmp_path, track):
    est, enu = track
    tum = write_trajectory_tum(tmp_path / "t_tum.txt", est, ORIGIN)
    kitti = write_trajectory_kitti(tmp_path / "t_kitti.txt", est, ORIGIN)
    stamps, xyz = _read_tum(tum)
    np.testing.assert_allclose(xyz, enu, atol=1e-3)
    np.testing.assert_allclose(stamps, [gps_to_unix_s(e.time) for e in est], atol=1e-6, rtol=0)
    np.testing.assert_allclose(_read_kitti(kitti), enu, atol=1e-3)


def test_kitti_skips_non_finite_positions(tmp_path, track):
    est, enu = track
    est[5] = Estimate(est[5].time, np.full(3, np.nan), np.zeros(3))
    xyz = _read_kitti(write_trajectory_kitti(tmp_path / "k.txt", est, ORIGIN))
    np.testing.assert_allclose(xyz, np.delete(enu, 5, axis=0), atol=1e-3)


def test_kml_parses_back_with_matching_coordinates(tmp_path, track):
    from defusedxml import ElementTree

    est, _ = track
    path = write_trajectory_kml(tmp_path / "t.kml", est, name="synthetic <run> & co")
    root = ElementTree.parse(path).getroot()
    ns = {"k": KML_NS}
    assert root.tag == f"{{{KML_NS}}}kml"
    pm = root.findall(".//k:Placemark", ns)
    assert len(pm) == 1
    assert pm[0].find("k:name", ns).text == "synthetic <run> & co"
    line = pm[0].find("k:LineString", ns)
    assert line.find("k:altitudeMode", ns).text == "absolute"
    coords = np.array(
        [[float(v) for v in c.split(",")] for c in line.find("k:coordinates", ns).text.split()]
    )
    lla = ecef_to_lla(np.array([e.pos_ecef_m for e in est]))
    np.testing.assert_allclose(coords[:, 0], np.degrees(lla[:, 1]), atol=1e-8)
    np.testing.assert_allclose(coords[:, 1], np.degrees(lla[:, 0]), atol=1e-8)
    np.testing.assert_allclose(coords[:, 2], lla[:, 2], atol=1e-3)


def test_geojson_feature_collection_with_linestring_and_points(tmp_path, track):
    est, _ = track
    doc = json.loads(write_trajectory_geojson(tmp_path / "t.geojson", est).read_text())
    assert doc["type"] == "FeatureCollection"
    lines = [f for f in doc["features"] if f["geometry"]["type"] == "LineString"]
    points = [f for f in doc["features"] if f["geometry"]["type"] == "Point"]
    assert len(lines) == 1 and len(points) == len(est)
    coords = np.array(lines[0]["geometry"]["coordinates"])
    lla = ecef_to_lla(np.array([e.pos_ecef_m for e in est]))
    np.testing.assert_allclose(coords[:, :2], np.degrees(lla[:, [1, 0]]), atol=1e-8)  # [lon, lat]
    np.testing.assert_allclose(coords[:, 2], lla[:, 2], atol=1e-3)
    assert points[0]["properties"]["tow_s"] == pytest.approx(46701.004)
    assert points[0]["properties"]["sigma_n_m"] == pytest.approx(1.5)
    assert points[3]["properties"]["sigma_e_m"] is None  # NaN -> null (valid JSON)
    assert "crs" not in doc  # RFC 7946: WGS84 only


class _FakeDataset:
    def __init__(self, tmp: Path) -> None:
        (tmp / "data").mkdir()
        self.obs_paths = [tmp / "data" / "a.obs"]
        self.nav_paths = [tmp / "data" / "a.nav"]
        self.obs_paths[0].write_bytes(b"obs" * 1000)
        self.nav_paths[0].write_bytes(b"nav")
        truth_file = tmp / "data" / "truth.csv"
        truth_file.write_text("2051,1,22.3,114.18,10\n")
        self.path = tmp / "data"
        self.name = "fake"
        self.buildings = None
        self.origin_ecef_m = ORIGIN
        times = [GpsTime(2051, 1.0 + k) for k in range(5)]
        self.truth = Truth(
            times, np.tile(ORIGIN, (5, 1)), np.array(["a", "a", "b", "b", "a"]), str(truth_file)
        )

    def __len__(self) -> int:
        return 7


def test_run_json_records_config_checksums_versions(tmp_path):
    ds = _FakeDataset(tmp_path)
    doc = write_run_json(
        tmp_path / "run" / "run.json",
        config={"name": "x", "method": "wls"},
        dataset=ds,
        argv=["urbannav", "replay"],
        extra={"runtime_s": float("nan")},
    )
    back = json.loads((tmp_path / "run" / "run.json").read_text())
    assert back == doc
    assert back["config"] == {"name": "x", "method": "wls"}
    assert back["dataset"]["name"] == "fake" and back["dataset"]["path"] == str(ds.path.resolve())
    files = back["dataset"]["files"]
    for p in (*ds.obs_paths, *ds.nav_paths, Path(ds.truth.source)):
        assert files[str(p.resolve())]["sha256"] == hashlib.sha256(p.read_bytes()).hexdigest()
    assert back["dataset"]["truth"]["regions"] == [
        [2051, 1.0, 2.0, "a"],
        [2051, 3.0, 4.0, "b"],
        [2051, 5.0, 5.0, "a"],
    ]
    assert set(back["packages"]) == {"urbannav-gtsam", "gtsam", "numpy", "pyrtklib", "open3d"}
    assert back["packages"]["numpy"] == np.__version__
    assert back["python"].count(".") == 2
    assert back["command"] == ["urbannav", "replay"]
    assert back["start_time_utc"].endswith("+00:00")
    assert back["run"]["runtime_s"] is None


def test_file_checksum_skips_large_files(tmp_path):
    p = tmp_path / "big.bin"
    p.write_bytes(b"\0" * 2048)
    big = file_checksum(p, max_bytes=1024)
    assert big["bytes"] == 2048 and big["sha256"] is None and "not hashed" in big["note"]
    assert file_checksum(p)["sha256"] == hashlib.sha256(p.read_bytes()).hexdigest()


def test_write_outputs_without_truth_writes_all_formats(tmp_path, track):
    from urbannav_gtsam.config import load_config
    from urbannav_gtsam.datasets.synthetic import SyntheticDataset
    from urbannav_gtsam.pipeline import ReplayResult
    from urbannav_gtsam.results import write_outputs

    est, enu = track
    ds = SyntheticDataset(n_epochs=3)
    ds.truth = None
    ds.origin_ecef_m = ORIGIN
    cfg = load_config("gnss_wls")
    assert write_outputs(ReplayResult(est, est, runtime_s=0.5), ds, cfg, tmp_path / "run") is None
    out = tmp_path / "run"
    for name in (
        "trajectory.csv",
        "trajectory_tum.txt",
        "trajectory_kitti.txt",
        "trajectory.kml",
        "trajectory.geojson",
        "run.json",
    ):
        assert (out / name).is_file(), name
    assert not (out / "metrics.json").exists()
    run = json.loads((out / "run.json").read_text())
    assert run["config"] == cfg.model_dump(mode="json")
    assert run["run"]["epochs"] == len(est) and run["run"]["runtime_s"] == 0.5
    assert run["dataset"]["synthetic"]["n_epochs"] == 3
    np.testing.assert_allclose(_read_kitti(out / "trajectory_kitti.txt"), enu, atol=1e-3)

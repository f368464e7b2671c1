"""Simulated VLP-16: ray-cast geometry, yaw convention, noise, batching, storage and its reader.

Scene: ground at z = 0 and one 20 m x 20 m x 30 m box (x in [10, 30], y in [-10, 10]) in local
ENU metres; the sensor is at (0, 0, 5), so the box's near wall is the plane x = 10 m.
"""

from __future__ import annotations

import json
import math
import zipfile
from pathlib import Path

import numpy as np
import pytest

from urbannav_gtsam.sim.lidar import (
    LidarScan,
    LidarSimulator,
    ScanFileError,
    SimScanReader,
    Vlp16Model,
    ranges_to_points,
    write_scans,
)

SENSOR = np.array([0.0, 0.0, 5.0])
MODEL = Vlp16Model()
TOL = 4.0 * MODEL.range_noise_m  # 4 sigma [m]


def box_mesh(
    x0: float, x1: float, y0: float, y1: float, z0: float, z1: float
) -> tuple[np.ndarray, np.ndarray]:
    """(8,3) vertices and (12,3) triangles of an axis-aligned box [m]."""
    v = np.array([[x, y, z] for z in (z0, z1) for y in (y0, y1) for x in (x0, x1)], float)
    quads = [(0, 1, 3, 2), (4, 5, 7, 6), (0, 1, 5, 4), (2, 3, 7, 6), (0, 2, 6, 4), (1, 3, 7, 5)]
    return v, np.array([tri for a, b, c, d in quads for tri in ((a, b, c), (a, c, d))])


def make_sim(model: Vlp16Model = MODEL) -> LidarSimulator:
    v, t = box_mesh(10.0, 30.0, -10.0, 10.0, 0.0, 30.0)
    return LidarSimulator(v, t, ground_z_m=0.0, model=model)


@pytest.fixture(scope="module")
def sim() -> LidarSimulator:
    return make_sim()


def rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def az_index(deg: float) -> int:
    return round((deg % 360.0) / MODEL.azimuth_step_deg)


def test_model_geometry_and_dict() -> None:
    assert MODEL.n_az == 1800
    assert MODEL.elevations_rad.shape == (16,) and MODEL.azimuths_rad.shape == (1800,)
    d = MODEL.directions
    assert d.shape == (16, 1800, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, atol=1e-12)
    np.testing.assert_allclose(
        d[0, az_index(90.0)],
        [0.0, math.cos(math.radians(-15)), math.sin(math.radians(-15))],
        atol=1e-12,
    )  # azimuth 90 deg = sensor +y (left), beam 0 lowest
    assert Vlp16Model.from_dict(json.loads(json.dumps(MODEL.to_dict()))) == MODEL
    with pytest.raises((TypeError, ValueError)):
        Vlp16Model.from_dict({**MODEL.to_dict(), "n_beams": "16"})
    with pytest.raises(ValueError):
        Vlp16Model(min_range_m=200.0)


def test_wall_range_points_and_yaw_convention(sim: LidarSimulator) -> None:
    rng = np.random.default_rng(1)
    elev = MODEL.elevations_rad
    for yaw_deg in (0.0, 90.0, -30.0):
        yaw = math.radians(yaw_deg)
        r = sim.scan(SENSOR, yaw, rng)
        assert r.shape == (16, 1800) and r.dtype == np.float32
        # The beam column pointing due East (sensor azimuth -yaw) hits the wall x = 10 m on every beam.
        np.testing.assert_allclose(r[:, az_index(-yaw_deg)], 10.0 / np.cos(elev), atol=TOL)
        # Every return of the columns within +-40 deg of East lies on the wall plane after Rz(yaw).
        near = np.zeros_like(r, bool)
        near[
            :, [az_index(-yaw_deg + a) for a in np.arange(-40.0, 40.01, MODEL.azimuth_step_deg)]
        ] = True
        wall = np.where(near, r, 0.0)
        assert (wall[near] > 0).all()
        p_enu = ranges_to_points(wall, MODEL) @ rot_z(yaw).T + SENSOR
        np.testing.assert_allclose(p_enu[:, 0], 10.0, atol=1.5 * TOL)  # 6 sigma over ~6400 points
        assert np.abs(p_enu[:, 1]).max() < 10.0 and (p_enu[:, 2] > 0.0).all()
        # Range residuals against the exact wall distance are unbiased with sigma = range_noise_m.
        dir_x = (MODEL.directions @ rot_z(yaw).T)[..., 0][near]
        residual = wall[near] - 10.0 / dir_x
        assert abs(residual.mean()) < 0.003 and 0.9 < residual.std() / MODEL.range_noise_m < 1.1
    # yaw = +90 deg: sensor x points North, so the wall (East) is on the sensor's right (-y).
    r = sim.scan(SENSOR, math.pi / 2, rng)
    pts = ranges_to_points(r, MODEL)
    assert pts.dtype == np.float32 and pts.shape == (int((r > 0).sum()), 3)
    box = pts[pts[:, 2] > -4.5]  # not ground (ground is at sensor z = -5 m)
    assert (box[:, 1] < -10.0 + 1.5 * TOL).all()  # the box spans sensor y in [-30, -10]
    assert (np.abs(box[:, 1] + 10.0) < 1.5 * TOL).sum() > 6000  # the near wall at y = -10 m
    assert (r[8:, az_index(0.0)] == 0).all()  # upward beams looking North see sky


def test_ground_returns(sim: LidarSimulator) -> None:
    r = sim.scan(SENSOR, 0.0, np.random.default_rng(2))[:, az_index(180.0)]  # looking West
    for b, e in enumerate(MODEL.elevations_rad):
        expected = 5.0 / math.sin(abs(e)) if e < 0 else math.inf
        if expected < MODEL.max_range_m - TOL:
            assert r[b] == pytest.approx(expected, abs=TOL), b
        elif expected > MODEL.max_range_m + TOL:
            assert r[b] == 0.0, b
    assert (
        r[:8] > 0
    ).sum() == 7  # -15..-3 deg reach the ground within 100 m; -1 deg (286 m) does not


def test_range_limits() -> None:
    rng = np.random.default_rng(3)
    full = make_sim().scan(SENSOR, 0.0, rng)
    assert full.max() <= MODEL.max_range_m and full[full > 0].min() >= MODEL.min_range_m
    short = make_sim(Vlp16Model(max_range_m=20.0)).scan(SENSOR, 0.0, rng)
    assert short.max() <= 20.0
    west = short[:, az_index(180.0)]
    assert west[0] == pytest.approx(5.0 / math.sin(math.radians(15.0)), abs=TOL)  # 19.3 m kept
    assert (west[1:] == 0).all()  # 22.2 m and beyond dropped
    assert (short[:, 0] > 0).all()  # the wall at ~10 m is kept
    far = make_sim(Vlp16Model(min_range_m=12.0)).scan(SENSOR, 0.0, rng)
    assert (far[:, 0] == 0).all() and far[0, az_index(180.0)] > 0  # wall dropped, ground kept


def test_ground_only_scene_and_input_checks() -> None:
    ground = LidarSimulator(np.zeros((0, 3)), np.zeros((0, 3), int), ground_z_m=-2.0)
    r = ground.scan(np.zeros(3), 0.3, np.random.default_rng(8))
    assert (r[8:] == 0).all() and r[0] == pytest.approx(2.0 / math.sin(math.radians(15.0)), abs=TOL)
    v, t = box_mesh(10.0, 30.0, -10.0, 10.0, 0.0, 30.0)
    with pytest.raises(ValueError, match="triangles"):
        LidarSimulator(v, t + 1, ground_z_m=0.0)
    with pytest.raises(ValueError, match="ECEF"):
        LidarSimulator(v + 6.4e6, t, ground_z_m=0.0)


def test_batch_equals_single_scans_and_is_deterministic(sim: LidarSimulator) -> None:
    pos = np.array([[0.0, 0.0, 5.0], [-3.0, 2.0, 8.0], [1.0, -4.0, 3.0]])
    yaws = np.array([0.0, 1.0, -2.5])
    batch_sim = make_sim()
    batch_sim.MAX_RAYS_PER_CAST = 2 * 16 * 1800  # force two cast_rays batches for three scans
    batch = batch_sim.scans(pos, yaws, np.random.default_rng(4))
    rng = np.random.default_rng(4)
    single = np.stack([sim.scan(p, y, rng) for p, y in zip(pos, yaws, strict=True)])
    assert batch.shape == (3, 16, 1800) and batch.dtype == np.float32
    np.testing.assert_array_equal(batch, single)
    np.testing.assert_array_equal(sim.scans(pos, yaws, np.random.default_rng(4)), batch)
    assert not np.array_equal(sim.scans(pos, yaws, np.random.default_rng(5)), batch)
    with pytest.raises(ValueError, match="ECEF"):
        sim.scan(np.array([-2.4e6, 5.4e6, 2.4e6]), 0.0, rng)


def scan_set(sim: LidarSimulator, n: int = 5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """n scans across a GPS week rollover: (weeks, tows [s], ranges [m])."""
    weeks = np.array([2000, 2000, 2001, 2001, 2001][:n])
    tows = np.array([604799.8, 604799.9, 0.0, 0.1, 0.2][:n])
    pos = SENSOR + np.arange(n)[:, None] * np.array([0.5, 0.2, 0.0])
    return weeks, tows, sim.scans(pos, np.linspace(0.0, 1.0, n), np.random.default_rng(6))


def test_storage_round_trip_and_reproducible_bytes(sim: LidarSimulator, tmp_path: Path) -> None:
    weeks, tows, ranges = scan_set(sim)
    files = write_scans(tmp_path / "a", weeks, tows, ranges, MODEL, scans_per_file=2)
    assert [f.name for f in files] == [
        "scans_00000.npz",
        "scans_00001.npz",
        "scans_00002.npz",
        "sensor.json",
    ]
    reader = SimScanReader(tmp_path / "a")
    assert len(reader) == 5 and reader.model == MODEL
    assert reader.times == list(zip(weeks.tolist(), tows.tolist(), strict=True))
    for i in range(5):
        got = reader.ranges(i)
        assert got.dtype == np.float32 and got.shape == (16, 1800)
        np.testing.assert_array_equal(got == 0, ranges[i] == 0)
        assert np.abs(got - ranges[i]).max() <= 0.001 + 1e-5
    np.testing.assert_array_equal(reader.ranges(-1), reader.ranges(4))
    with pytest.raises(IndexError):
        reader.ranges(5)
    scans = list(reader)
    assert all(isinstance(s, LidarScan) for s in scans)
    assert [(s.week, s.tow) for s in scans] == reader.times
    np.testing.assert_array_equal(scans[3].points, ranges_to_points(reader.ranges(3), MODEL))
    with np.load(files[0], allow_pickle=False) as z:  # plain .npz, fixed zip timestamps
        assert (
            z["week"].dtype == np.int32
            and z["tow"].dtype == np.float64
            and z["ranges_2mm"].dtype == np.uint16
        )
    with zipfile.ZipFile(files[0]) as zf:
        assert {i.date_time for i in zf.infolist()} == {(1980, 1, 1, 0, 0, 0)}
    meta = json.loads((tmp_path / "a" / "sensor.json").read_text())
    assert meta["files"] == [f.name for f in files[:3]] and meta["model"] == MODEL.to_dict()
    # Identical inputs give identical bytes (other folder, and rewriting in place).
    before = {f.name: f.read_bytes() for f in files}
    write_scans(tmp_path / "b", weeks, tows, ranges, MODEL, scans_per_file=2)
    write_scans(tmp_path / "a", weeks, tows, ranges, MODEL, scans_per_file=2)
    for name, data in before.items():
        assert (tmp_path / "b" / name).read_bytes() == data
        assert (tmp_path / "a" / name).read_bytes() == data
    assert sorted(p.name for p in (tmp_path / "a").iterdir()) == sorted(
        before
    )  # no temp files left


def test_write_scans_rejects_bad_inputs(sim: LidarSimulator, tmp_path: Path) -> None:
    weeks, tows, ranges = scan_set(sim, 3)
    bad_range = ranges.copy()
    bad_range[1, 0, 0] = np.nan
    with pytest.raises(ValueError, match="ranges"):
        write_scans(tmp_path, weeks, tows, bad_range, MODEL)
    with pytest.raises(ValueError, match="ranges"):
        write_scans(tmp_path, weeks, tows, ranges + 200.0, MODEL)  # beyond 131.07 m
    with pytest.raises(ValueError, match="scan 2"):
        write_scans(tmp_path, weeks[[0, 1, 1]], tows[[0, 1, 1]], ranges, MODEL)  # repeated time
    with pytest.raises(ValueError, match="shape"):
        write_scans(tmp_path, weeks, tows, ranges[:, :8], MODEL)


@pytest.fixture()
def good_folder(sim: LidarSimulator, tmp_path: Path) -> Path:
    weeks, tows, ranges = scan_set(sim)
    write_scans(tmp_path / "scans", weeks, tows, ranges, MODEL, scans_per_file=2)
    return tmp_path / "scans"


def read_all(folder: Path) -> None:
    reader = SimScanReader(folder)
    for _ in reader:
        pass


def save_chunk(path: Path, week: np.ndarray, tow: np.ndarray, ranges_2mm: np.ndarray) -> None:
    np.savez_compressed(path, week=week, tow=tow, ranges_2mm=ranges_2mm)


def test_missing_and_malformed_sensor_json(good_folder: Path, tmp_path: Path) -> None:
    with pytest.raises(ScanFileError, match="sensor.json"):
        SimScanReader(tmp_path / "empty")
    meta_path = good_folder / "sensor.json"
    meta = json.loads(meta_path.read_text())
    for text in (
        "{not json",
        "[1, 2]",
        json.dumps({k: v for k, v in meta.items() if k != "files"}),
        json.dumps({**meta, "model": {**meta["model"], "n_beams": -1}}),
        json.dumps({**meta, "files": ["../escape.npz"]}),
        json.dumps({**meta, "n_scans": 4}),
    ):
        meta_path.write_text(text)
        with pytest.raises(ScanFileError, match="sensor.json"):
            SimScanReader(good_folder)


def test_corrupt_chunks(good_folder: Path) -> None:
    chunk = good_folder / "scans_00001.npz"
    data = chunk.read_bytes()
    with np.load(chunk) as z:
        week, tow, r2 = z["week"], z["tow"], z["ranges_2mm"]
    cases = {
        "truncated": lambda: chunk.write_bytes(data[: len(data) // 2]),
        "truncated_tail": lambda: chunk.write_bytes(data[:-10]),
        "garbage": lambda: chunk.write_bytes(b"PK\x03\x04" + bytes(100)),
        "deleted": chunk.unlink,
        "missing_array": lambda: np.savez_compressed(chunk, week=week, tow=tow),
        "wrong_dtype": lambda: save_chunk(chunk, week, tow, r2.astype(np.float32)),
        "wrong_shape": lambda: save_chunk(chunk, week, tow, r2[:, :8]),
        "week_int64": lambda: save_chunk(chunk, week.astype(np.int64), tow, r2),
        "nan_tow": lambda: save_chunk(chunk, week, np.array([tow[0], np.nan]), r2),
        "decreasing_tow": lambda: save_chunk(chunk, week, tow[::-1].copy(), r2),
        "before_previous_chunk": lambda: save_chunk(chunk, week - 1, tow, r2),
        "flipped_data_byte": lambda: chunk.write_bytes(
            data[:400] + bytes([data[400] ^ 0xFF]) + data[401:]
        ),
    }
    for name, corrupt in cases.items():
        corrupt()
        with pytest.raises(ScanFileError, match="scans_00001.npz") as info:
            read_all(good_folder)
        if name in ("nan_tow", "decreasing_tow"):
            assert "scan 1 (overall 3)" in str(info.value), name
        if name == "before_previous_chunk":
            assert "scan 0 (overall 2)" in str(info.value), name
        chunk.write_bytes(data)
    read_all(good_folder)  # restored: fine again

"""LiDAR odometry reader and simulated compass, on the real UrbanNav TST files where present."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from urbannav_gtsam.geodesy import LocalFrame, lla_to_ecef
from urbannav_gtsam.lidar import (
    OdometryFileError,
    PrecomputedOdometry,
    SimulatedCompass,
    odometry_delta_enu,
)
from urbannav_gtsam.records import GpsTime

TST = "urbannav_hk_tst_20190428"


@pytest.fixture(scope="module")
def tst(shared_data: Path) -> Path:
    folder = shared_data / TST
    if not (folder / "lidar_odometry" / "simple_10hz_kitti.txt").is_file():
        pytest.skip(f"{folder} has no LiDAR odometry")
    return folder


@pytest.fixture(scope="module")
def odom(tst: Path) -> PrecomputedOdometry:
    return PrecomputedOdometry.from_urbannav(tst, time_offset_s=-2.75)  # scored against the truth


def test_real_10hz_file(odom: PrecomputedOdometry) -> None:
    assert len(odom) == 4871
    assert np.all(np.diff(odom.t_s) > 0.0)
    assert 480.0 < odom.t_s[-1] - odom.t_s[0] < 495.0
    # first scan: unix 1556456283.83376 -> TOW = unix - 1556409600 + 18 - 2.75
    assert odom.ref.week == 2051
    assert odom.ref.tow == pytest.approx(1556456283.83376 - 1556409600 + 18 - 2.75, abs=1e-5)
    times = odom.times()
    for row in (0, 1, 10, 2345, 4870):
        pos, yaw = odom.pose_at(times[row])
        np.testing.assert_allclose(pos, odom.positions_m[row], atol=1e-9)
        assert yaw == pytest.approx(odom.yaw_rad[row], abs=1e-12)
    pos, yaw = odom.pose_at(odom.ref.add(-1.0))
    assert np.all(np.isnan(pos)) and math.isnan(yaw)


def test_delta_start_plausible(odom: PrecomputedOdometry) -> None:
    t0 = odom.ref.add(5.0)
    t1 = t0.add(1.0)
    assert odom.covers(t0, t1)
    dp, dyaw, length = odom.delta(t0, t1)
    assert np.linalg.norm(dp) < 20.0 and abs(dyaw) < 1.0
    assert np.linalg.norm(dp) <= length + 1e-9 and length < 20.0


@pytest.mark.parametrize(
    "bad_line",
    ["1 0 0 0 0 1 0 0 0 0 1", "1 0 0 0 0 1 0 0 0 0 1 x", "1 0 0 0 0 1 0 0 0 0 1 nan"],
)
def test_malformed_kitti(tmp_path: Path, bad_line: str) -> None:
    path = tmp_path / "poses.txt"
    path.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n" + bad_line + "\n")
    with pytest.raises(OdometryFileError, match=r"poses\.txt:2"):
        PrecomputedOdometry.from_kitti(path, [GpsTime(2051, 0.0), GpsTime(2051, 0.1)])


def test_non_increasing_tum_times(tmp_path: Path) -> None:
    path = tmp_path / "poses_tum.txt"
    path.write_text("100.0 0 0 0 0 0 0 1\n101.0 1 0 0 0 0 0 1\n101.0 2 0 0 0 0 0 1\n")
    with pytest.raises(OdometryFileError, match=r"poses_tum\.txt:3"):
        PrecomputedOdometry.from_tum(path)
    ok = tmp_path / "ok_tum.txt"
    ok.write_text("100.0 0 0 0 0 0 0 1\n101.0 1 0 0 0 0 0.7071068 0.7071068\n")
    od = PrecomputedOdometry.from_tum(ok)
    assert od.yaw_rad[1] == pytest.approx(math.pi / 2)
    kitti = tmp_path / "k.txt"
    kitti.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n" * 2)
    with pytest.raises(OdometryFileError, match=r"k\.txt:2"):
        PrecomputedOdometry.from_kitti(kitti, [GpsTime(2051, 1.0), GpsTime(2051, 1.0)])


def _median_delta_error(odom: PrecomputedOdometry, tst: Path, mount_deg: float) -> float:
    """Median horizontal error [m] of the odometry 1 s deltas rotated to ENU vs the LLH truth."""
    compass = SimulatedCompass.from_urbannav_truth(tst, noise_deg=0.0, bias_walk_deg_per_sqrt_s=0.0)
    llh = np.loadtxt(tst / "groundtruth" / "span_cpt_llh.csv", delimiter=",")
    ecef = lla_to_ecef(np.radians(llh[:, 2]), np.radians(llh[:, 3]), llh[:, 4])
    enu = LocalFrame(ecef[0]).to_enu(ecef)
    errors = []
    for k in range(len(llh) - 1):
        t0, t1 = GpsTime(int(llh[k, 0]), llh[k, 1]), GpsTime(int(llh[k + 1, 0]), llh[k + 1, 1])
        if not odom.covers(t0, t1):
            continue
        d_enu, _ = odometry_delta_enu(odom, compass, t0, t1, math.radians(mount_deg))
        errors.append(np.linalg.norm(d_enu[:2] - (enu[k + 1, :2] - enu[k, :2])))
    assert len(errors) > 400
    return float(np.median(errors))


def test_deltas_match_truth_in_enu(odom: PrecomputedOdometry, tst: Path) -> None:
    medians = {m: _median_delta_error(odom, tst, m) for m in (-1.0, 0.0, 1.0)}
    print("median horizontal 1 s delta error by mount yaw [deg -> m]:", medians)
    assert medians[1.0] < 0.3
    assert medians[1.0] < medians[0.0] < medians[-1.0]  # the LiDAR x axis is ~1 deg CCW of heading


def test_compass_determinism_and_noise(tst: Path) -> None:
    a = SimulatedCompass.from_urbannav_truth(tst, noise_deg=1.0, seed=3)
    b = SimulatedCompass.from_urbannav_truth(tst, noise_deg=1.0, seed=3)
    clean = SimulatedCompass.from_urbannav_truth(tst, noise_deg=0.0, bias_walk_deg_per_sqrt_s=0.0)
    assert a.simulated and "SIMULATED" in a.description
    assert a.sigma_rad == pytest.approx(math.radians(1.0))
    times = [a.ref.add(float(s)) for s in a.t_s]
    va = np.array([a.heading_enu(t) for t in times])
    assert np.array_equal(va, [b.heading_enu(t) for t in times])
    assert np.array_equal(va, [a.heading_enu(t) for t in times])
    t_mid = a.ref.add(100.37)
    assert a.heading_enu(t_mid) == a.heading_enu(t_mid)
    err = np.angle(np.exp(1j * (va - np.array([clean.heading_enu(t) for t in times]))))
    white = err - a.bias_rad  # remove the (known) slow bias
    assert np.degrees(np.std(white)) == pytest.approx(1.0, rel=0.15)
    assert abs(np.degrees(a.bias_rad[-1])) < 5.0  # 0.05 deg/sqrt(s) over ~490 s: ~1.1 deg 1-sigma
    h_north = a.heading_north_rad(times[0])
    assert 0.0 <= h_north < 2 * math.pi
    assert h_north == pytest.approx((math.pi / 2 - va[0]) % (2 * math.pi))
    # TST starts heading about 42 deg from East
    assert math.degrees(clean.heading_enu(times[0])) == pytest.approx(42.0, abs=1e-6)
    assert math.isnan(a.heading_enu(a.ref.add(-10.0)))


def test_lidar_enabled_without_odometry_is_a_clear_error():
    import pytest as _pytest

    from urbannav_gtsam.config import load_config
    from urbannav_gtsam.datasets.base import DatasetError
    from urbannav_gtsam.datasets.synthetic import SyntheticDataset
    from urbannav_gtsam.pipeline import Replay

    with _pytest.raises(DatasetError, match="lidar_odometry"):
        Replay(SyntheticDataset(n_epochs=5), load_config("lidar_gnss"))

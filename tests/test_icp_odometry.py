"""KISS-ICP odometry on simulated scans, the compass file, levelled steps, and the replay carrying
on through a GNSS gap with odometry-only epochs."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from urbannav_gtsam.lidar.compass import CompassFile
from urbannav_gtsam.lidar.icp_odometry import (
    IcpConfig,
    SegmentedOdometry,
    kiss_icp_odometry,
)
from urbannav_gtsam.lidar.odometry import (
    OdometryFileError,
    PrecomputedOdometry,
    odometry_delta_enu,
    rot_z,
)
from urbannav_gtsam.lidar.scan_format import SimScanReader
from urbannav_gtsam.records import GpsTime
from urbannav_gtsam.sim.path import designed_path


@dataclass
class _Scan:
    week: int
    tow: float
    points: np.ndarray


def _canyon_scans(default_scenario: Path, t0_s: float, t1_s: float) -> list:
    reader = SimScanReader(default_scenario / "lidar")
    start = reader.times[0][1]
    return [s for s in reader if t0_s <= s.tow - start <= t1_s]


def test_kiss_icp_steps_in_the_canyon(default_scenario):
    """On the simulated canyon (45-90 m towers with recessed facades) KISS-ICP's 1 s steps,
    levelled and compared in the sensor frame, are accurate to decimetres."""
    scans = _canyon_scans(default_scenario, 60.0, 100.0)
    segments, report = kiss_icp_odometry(scans, IcpConfig())
    assert report.segments == 1 and report.used >= 70
    seg = segments[0]
    fp = designed_path(10.0)
    start = SimScanReader(default_scenario / "lidar").times[0][1]
    ts = np.array([seg.ref.tow - start + s for s in seg.t_s])
    pos, _, yaw = fp.at(ts)
    err = []
    for k in range(0, len(ts) - 2, 2):
        r = seg.rotations[k]
        lev = (
            rot_z(math.atan2(r[1, 0], r[0, 0]))
            @ r.T
            @ (seg.positions_m[k + 2] - seg.positions_m[k])
        )
        true = rot_z(-yaw[k]) @ (pos[k + 2] - pos[k])
        lev_body = rot_z(-math.atan2(r[1, 0], r[0, 0])) @ lev
        err.append(np.linalg.norm((lev_body - true)[:2]))
    assert np.median(err) < 0.1 and np.percentile(err, 95) < 0.3


def test_bad_scans_are_skipped_and_gaps_split_segments():
    """Empty and all-NaN scans are skipped with a count; NaN points are dropped; a 10 s scan gap
    starts a new segment, and the odometry answers only within a segment."""
    rng = np.random.default_rng(0)
    # a static box room with structure: the sensor moves 0.5 m per scan along x
    room = np.concatenate(
        [
            np.column_stack(
                [rng.uniform(-30, 30, 3000), np.full(3000, 8.0), rng.uniform(-2, 8, 3000)]
            ),
            np.column_stack(
                [rng.uniform(-30, 30, 3000), np.full(3000, -8.0), rng.uniform(-2, 8, 3000)]
            ),
            np.column_stack(
                [np.full(2000, 30.0), rng.uniform(-8, 8, 2000), rng.uniform(-2, 8, 2000)]
            ),
            np.column_stack(
                [rng.uniform(-30, 30, 3000), rng.uniform(-8, 8, 3000), np.full(3000, -2.0)]
            ),
        ]
    )
    scans = []
    for k in range(40):
        tow = 1000.0 + 0.5 * k + (10.0 if k >= 20 else 0.0)
        pts = room - np.array([0.1 * k, 0.0, 0.0])
        if k == 5:
            pts = np.zeros((0, 3))
        if k == 6:
            pts = np.full((5000, 3), np.nan)
        if k == 7:
            pts = pts.copy()
            pts[:50] = np.nan
        scans.append(_Scan(2400, tow, pts))
    segments, report = kiss_icp_odometry(
        scans, IcpConfig(scan_interval_s=0.0, min_points=500, max_gap_s=1.5)
    )
    assert report.skipped["too few points"] == 2
    assert report.skipped["non-finite points dropped"] == 2  # the all-NaN and the partly-NaN scan
    assert report.segments == 2 and report.skipped["gap: new segment"] == 1
    odo = SegmentedOdometry(segments, report)
    a, b = GpsTime(2400, 1001.0), GpsTime(2400, 1008.0)
    assert odo.covers(a, b)
    dp, _, _ = odo.delta(a, b)
    assert np.linalg.norm(dp - np.array([1.4, 0.0, 0.0])) < 0.2
    assert not odo.covers(GpsTime(2400, 1008.0), GpsTime(2400, 1021.0))  # across the gap
    with pytest.raises(ValueError):
        SegmentedOdometry([])


def test_levelled_step_removes_the_odometry_frames_tilt():
    """A world frame tilted by 10 deg of pitch tips a 5 m forward step by 0.87 m; levelling it by the
    sensor rotation at t0 gives the horizontal step back."""
    pitch = math.radians(10.0)
    ry = np.array(
        [[math.cos(pitch), 0, math.sin(pitch)], [0, 1, 0], [-math.sin(pitch), 0, math.cos(pitch)]]
    )
    rots = np.stack([ry, ry])
    pos = np.stack([np.zeros(3), ry @ np.array([5.0, 0.0, 0.0])])
    odom = PrecomputedOdometry(GpsTime(2400, 0.0), np.array([0.0, 1.0]), pos, rots, source="tilted")

    class North:
        def heading_enu(self, t):
            return math.pi / 2.0

    t0, t1 = GpsTime(2400, 0.0), GpsTime(2400, 1.0)
    world, _ = odometry_delta_enu(odom, North(), t0, t1, mount_yaw_rad=0.0)
    level, _ = odometry_delta_enu(odom, North(), t0, t1, mount_yaw_rad=0.0, level=True)
    assert abs(world[2]) > 0.8
    assert np.allclose(level, [0.0, 5.0, 0.0], atol=1e-9)


def test_compass_file(tmp_path):
    f = tmp_path / "heading.csv"
    f.write_text("# SIMULATED compass\n2400,100.0,350.0,1.0\n2400,101.0,10.0,1.0\n")
    c = CompassFile(f)
    assert c.simulated
    # heading 0 deg (north) halfway, through the 350 -> 10 wrap: ENU yaw +90 deg
    assert c.heading_enu(GpsTime(2400, 100.5)) == pytest.approx(math.pi / 2.0)
    assert math.isnan(c.heading_enu(GpsTime(2400, 102.0)))
    bad = tmp_path / "bad.csv"
    bad.write_text("2400,100.0,350.0,1.0\n2400,99.0,10.0,1.0\n")
    with pytest.raises(OdometryFileError, match="bad.csv:2"):
        CompassFile(bad)


def test_ply_round_trip(tmp_path):
    """The point-cloud map's PLY is read back by Open3D unchanged."""
    import open3d as o3d

    from urbannav_gtsam.lidar.pointcloud_map import write_ply

    pts = np.random.default_rng(0).uniform(-50, 50, (1000, 3)).astype(np.float32)
    path = write_ply(tmp_path / "map.ply", pts)
    back = np.asarray(o3d.io.read_point_cloud(str(path)).points)
    np.testing.assert_allclose(back, pts, atol=1e-5)

"""GnssAlignedHeading: the odometry yaw aligned to ENU from GNSS fixes, a compass-free heading (issue 5).

Synthetic: a vehicle drives a rounded square at 5 m/s in ENU; its odometry world frame is the ENU
frame turned by a known yaw and shifted; fixes are the truth plus 1.5 m noise at 1 Hz. Real: the
UrbanNav TST precomputed odometry with fixes = truth + 2 m noise, against the truth heading.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from urbannav_gtsam.lidar.compass import SampledHeading
from urbannav_gtsam.lidar.heading_alignment import GnssAlignedHeading
from urbannav_gtsam.lidar.icp_odometry import SegmentedOdometry
from urbannav_gtsam.lidar.odometry import (
    PrecomputedOdometry,
    odometry_delta_enu,
    rot_z,
    wrap_pi,
)
from urbannav_gtsam.records import GpsTime

REF = GpsTime(2051, 100000.0)
MOUNT = math.radians(1.5)  # LiDAR x axis 1.5 deg CCW of the vehicle heading


def _square_drive(
    duration_s: float,
    speed_mps: float = 5.0,
    side_s: float = 16.0,
    turn_s: float = 4.0,
    still_s: float = 0.0,
    rate_hz: float = 10.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Times [s], ENU positions (N,3) [m], vehicle headings [rad] of a rounded square, CCW, starting
    heading 20 deg, after ``still_s`` standing still."""
    t = np.arange(0.0, duration_s + 1e-9, 1.0 / rate_hz)
    period = side_s + turn_s
    moving = np.clip(t - still_s, 0.0, None)
    phase = np.mod(moving, period)
    rate = np.where(phase >= side_s, (math.pi / 2.0) / turn_s, 0.0) * (t >= still_s)
    yaw = math.radians(20.0) + np.concatenate(
        [[0.0], np.cumsum(0.5 * (rate[1:] + rate[:-1]) * np.diff(t))]
    )
    v = speed_mps * (t >= still_s)
    vel = np.column_stack([v * np.cos(yaw), v * np.sin(yaw), np.zeros_like(t)])
    pos = np.vstack(
        [[0.0, 0.0, 0.0], np.cumsum(0.5 * (vel[1:] + vel[:-1]) * np.diff(t)[:, None], axis=0)]
    )
    return t, pos + [120.0, -40.0, 3.0], yaw


def _odometry(
    t: np.ndarray,
    pos: np.ndarray,
    yaw: np.ndarray,
    offset_deg: float,
    shift_m=(500.0, 200.0, 10.0),
    tilt_deg: float = 0.0,
    t_shift_s: float = 0.0,
) -> PrecomputedOdometry:
    """The drive seen by a LiDAR odometry whose world frame is ENU turned by -``offset_deg`` (ENU =
    Rz(offset) @ world + shift) and, with ``tilt_deg``, tipped about its x axis."""
    th = math.radians(offset_deg)
    c, s = math.cos(math.radians(tilt_deg)), math.sin(math.radians(tilt_deg))
    tilt = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    world = (rot_z(-th) @ (pos - np.asarray(shift_m)).T).T @ tilt.T
    rots = np.array([tilt @ rot_z(y + MOUNT - th) for y in yaw])
    return PrecomputedOdometry(REF.add(t_shift_s), t - t[0], world, rots, source="synthetic")


def _fixes(t: np.ndarray, pos: np.ndarray, seed: int, sigma_m: float = 1.5, t_shift_s: float = 0.0):
    """1 Hz fixes (time, ENU [m]) = truth + N(0, sigma^2) on each axis."""
    rng = np.random.default_rng(seed)
    k = np.flatnonzero(np.isclose(np.mod(t + 1e-6, 1.0), 1e-6, atol=1e-4))
    return [(REF.add(t_shift_s + float(t[i])), pos[i] + rng.normal(0.0, sigma_m, 3)) for i in k]


class _TruthHeading(SampledHeading):
    """A perfect compass: the vehicle heading of the synthetic drive."""

    def __init__(self, t: np.ndarray, yaw: np.ndarray, t_shift_s: float = 0.0) -> None:
        self.ref, self.t_s, self.samples_rad = REF.add(t_shift_s), t - t[0], yaw


def _deg(a: float) -> float:
    return math.degrees(wrap_pi(a))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_synthetic_square_learns_the_offset(seed: int) -> None:
    t, pos, yaw = _square_drive(120.0)
    odom = _odometry(t, pos, yaw, 37.0)
    truth = _TruthHeading(t, yaw)
    h = GnssAlignedHeading(odom, mount_yaw_rad=MOUNT)
    assert h.simulated is False and "GNSS" in h.description
    errs = []
    for tf, p in _fixes(t, pos, seed):
        h.add_fix(tf, p, 1.5)
        s = tf - REF
        if s <= 2.0:  # 10 m driven, 3 fixes: nothing known yet
            assert not h.covers(tf) and math.isnan(h.heading_enu(tf))
        if s >= 30.0:
            assert h.covers(tf)
            errs.append(abs(_deg(h.heading_enu(tf) - truth.heading_enu(tf))))
            assert abs(h.offset_deg(tf) - 37.0) < 1.0
    print(
        f"seed {seed}: heading error after 30 s median {np.median(errs):.3f} max {max(errs):.3f} deg; "
        f"offset {h.offset_deg(REF.add(100.0)):.3f} +- {h.offset_sigma_deg(REF.add(100.0)):.3f} deg"
    )
    assert max(errs) < 1.0
    # between fixes and between poses too: the heading follows the odometry's yaw
    for s in np.arange(30.0, 119.0, 0.37):
        tq = REF.add(float(s))
        assert abs(_deg(h.heading_enu(tq) - truth.heading_enu(tq))) < 1.0
    # a drop-in for the compass in eq. 10: 5 s steps within 2 % of the truth displacement
    for s in np.arange(30.0, 114.0, 1.0):
        t0, t1 = REF.add(float(s)), REF.add(float(s) + 5.0)
        d_enu, yaw_off = odometry_delta_enu(odom, h, t0, t1, mount_yaw_rad=MOUNT)
        true_d = np.array(
            [np.interp(s + 5.0, t, pos[:, k]) - np.interp(s, t, pos[:, k]) for k in range(3)]
        )
        assert np.linalg.norm(d_enu - true_d) <= 0.02 * np.linalg.norm(true_d)
        assert abs(math.degrees(yaw_off) - 37.0) < 1.0
    h.reset()
    assert not h.covers(REF.add(60.0)) and math.isnan(h.offset_deg(REF.add(60.0)))


def test_no_alignment_while_standing_still() -> None:
    t, pos, yaw = _square_drive(100.0, still_s=60.0)
    odom = _odometry(t, pos, yaw, -75.0)
    h = GnssAlignedHeading(odom, mount_yaw_rad=MOUNT)
    for tf, p in _fixes(t, pos, 4):
        h.add_fix(tf, p, 1.5)
        if tf - REF <= 62.0:
            assert not h.covers(tf), tf - REF
    tend = REF.add(100.0)
    assert h.covers(tend) and abs(h.offset_deg(tend) + 75.0) < 1.0


def test_two_segments_have_their_own_offsets() -> None:
    t, pos, yaw = _square_drive(200.0)
    a, b = t <= 100.0, t >= 103.0
    seg1 = _odometry(t[a], pos[a], yaw[a], 37.0)
    seg2 = _odometry(
        t[b], pos[b], yaw[b], -120.0, shift_m=(-30.0, 80.0, 0.0), t_shift_s=float(t[b][0])
    )
    odom = SegmentedOdometry([seg1, seg2])
    truth = _TruthHeading(t, yaw)
    h = GnssAlignedHeading(odom, mount_yaw_rad=MOUNT)
    t_in1, t_in2 = REF.add(90.0), REF.add(150.0)
    at_switch = None
    for tf, p in _fixes(t, pos, 7):
        taken = h.add_fix(tf, p, 1.5)
        s = tf - REF
        assert taken == (s <= 100.0 or s >= 103.0)  # no odometry in the gap: fix ignored
        if s == 104.0:  # segment 2 has just started: segment 1 is known, segment 2 not yet
            assert h.covers(t_in1) and not h.covers(REF.add(104.0))
            at_switch = h.offset_deg(t_in1)
    assert h.fixes_ignored == 2
    assert abs(h.offset_deg(t_in1) - 37.0) < 1.0 and h.offset_deg(t_in1) == at_switch
    assert abs(h.offset_deg(t_in2) + 120.0) < 1.0
    assert not h.covers(REF.add(101.5)) and math.isnan(h.heading_enu(REF.add(101.5)))
    for s in (50.0, 90.0, 140.0, 190.0):
        tq = REF.add(s)
        assert abs(_deg(h.heading_enu(tq) - truth.heading_enu(tq))) < 1.0
    rep = h.report()
    assert rep["segment 1 windows"] >= 2 and rep["segment 2 windows"] >= 2


@pytest.mark.parametrize("jump_at_s", [12.0, 47.0, 80.0])
def test_an_outlier_fix_does_not_move_the_offset(jump_at_s: float) -> None:
    """One fix 30 m off (in the first window, still filling; in later ones): the offset stays
    within 0.5 deg of the one learned without that epoch's fix at all (and of the clean run once
    confident)."""
    t, pos, yaw = _square_drive(120.0)
    odom = _odometry(t, pos, yaw, 37.0)
    fixes = _fixes(t, pos, 3)
    runs = {k: GnssAlignedHeading(odom, mount_yaw_rad=MOUNT) for k in ("clean", "without", "dirty")}
    worst, worst_clean = 0.0, 0.0
    for tf, p in fixes:
        at_jump = abs(tf - REF - jump_at_s) < 1e-6
        runs["clean"].add_fix(tf, p, 1.5)
        if not at_jump:
            runs["without"].add_fix(tf, p, 1.5)
        runs["dirty"].add_fix(
            tf, p + (np.array([21.0, -21.0, 5.0]) if at_jump else 0.0), 1.5
        )  # 30 m horizontally
        if tf - REF >= jump_at_s and runs["without"].covers(tf):
            assert runs["dirty"].covers(tf)
            worst = max(worst, abs(runs["dirty"].offset_deg(tf) - runs["without"].offset_deg(tf)))
            if runs["clean"].offset_sigma_deg(tf) < 1.0:
                worst_clean = max(
                    worst_clean, abs(runs["dirty"].offset_deg(tf) - runs["clean"].offset_deg(tf))
                )
    print(
        f"30 m jump at {jump_at_s} s: offset moved by at most {worst:.4f} deg from the run without that fix, "
        f"{worst_clean:.4f} deg from the clean run"
    )
    assert worst <= 0.5 and worst_clean <= 0.5
    assert sum(v for k, v in runs["dirty"].report().items() if k.endswith("outlier fixes")) >= (
        jump_at_s < 90.0
    )


def test_several_outliers_and_a_pessimistic_sigma() -> None:
    """Five wild fixes (15..40 m) and fixes whose stated sigma is 3x too small (0.5 m for 1.5 m noise): still within 1 deg."""
    t, pos, yaw = _square_drive(120.0)
    odom = _odometry(t, pos, yaw, -150.0)
    truth = _TruthHeading(t, yaw)
    h = GnssAlignedHeading(odom, mount_yaw_rad=MOUNT)
    rng = np.random.default_rng(11)
    bad = {9.0: 15.0, 33.0: 40.0, 34.0: 25.0, 70.0: 20.0, 101.0: 35.0}
    for tf, p in _fixes(t, pos, 12):
        s = tf - REF
        az = rng.uniform(0.0, 2.0 * math.pi)
        jump = bad.get(s, 0.0) * np.array([math.cos(az), math.sin(az), 0.0])
        h.add_fix(tf, p + jump, 0.5)
        if s >= 30.0:
            assert h.covers(tf)
            assert abs(_deg(h.heading_enu(tf) - truth.heading_enu(tf))) < 1.0


def test_level_mode_with_a_tilted_odometry_frame() -> None:
    t, pos, yaw = _square_drive(120.0)
    odom = _odometry(t, pos, yaw, 37.0, tilt_deg=6.0)
    truth = _TruthHeading(t, yaw)
    h = GnssAlignedHeading(odom, mount_yaw_rad=MOUNT, level=True)
    for tf, p in _fixes(t, pos, 5):
        h.add_fix(tf, p, 1.5)
    for s in np.arange(40.0, 114.0, 3.0):
        t0, t1 = REF.add(float(s)), REF.add(float(s) + 5.0)
        assert abs(_deg(h.heading_enu(t0) - truth.heading_enu(t0))) < 1.0
        d_enu, _ = odometry_delta_enu(odom, h, t0, t1, mount_yaw_rad=MOUNT, level=True)
        true_d = np.array(
            [np.interp(s + 5.0, t, pos[:, k]) - np.interp(s, t, pos[:, k]) for k in range(3)]
        )
        assert np.linalg.norm(d_enu[:2] - true_d[:2]) <= 0.02 * np.linalg.norm(true_d)


def test_bad_inputs_are_ignored() -> None:
    t, pos, yaw = _square_drive(40.0)
    h = GnssAlignedHeading(_odometry(t, pos, yaw, 10.0))
    assert h.add_fix(REF.add(5.0), pos[50], 1.5)
    assert not h.add_fix(REF.add(5.0), pos[50], 1.5)  # not after the last fix
    assert not h.add_fix(REF.add(6.0), np.array([np.nan, 0.0, 0.0]), 1.5)
    assert not h.add_fix(REF.add(6.0), pos[60], float("nan"))
    assert not h.add_fix(REF.add(-3.0), pos[0], 1.5)  # before the odometry
    assert h.fixes_used == 1 and h.fixes_ignored == 4
    with pytest.raises(ValueError):
        GnssAlignedHeading(h.odometry, min_fixes=2)


TST = "urbannav_hk_tst_20190428"


def test_tst_real_odometry_aligned_to_noisy_truth_fixes(shared_data: Path) -> None:
    """Real TST odometry, fixes = SPAN truth + 2 m noise at 1 Hz: the aligned heading against the
    (noiseless) truth heading."""
    folder = shared_data / TST
    if not (folder / "lidar_odometry" / "simple_10hz_kitti.txt").is_file():
        pytest.skip(
            f"{folder} (UrbanNav TST with lidar_odometry/) not found: real-data check skipped"
        )
    from urbannav_gtsam.datasets import open_dataset
    from urbannav_gtsam.geodesy import LocalFrame
    from urbannav_gtsam.lidar.compass import SimulatedCompass

    ds = open_dataset(folder)
    odom = PrecomputedOdometry.from_urbannav(folder, time_offset_s=-2.75)
    compass = SimulatedCompass.from_urbannav_truth(
        folder, time_offset_s=-2.75, noise_deg=0.0, bias_walk_deg_per_sqrt_s=0.0
    )
    enu = LocalFrame(ds.truth.pos_ecef_m[0]).to_enu(ds.truth.pos_ecef_m)
    from urbannav_gtsam.lidar.compass import ORACLE_TST_MOUNT_YAW_DEG

    # scored against the truth heading: the mount yaw is the one fitted against that truth
    h = GnssAlignedHeading(odom, mount_yaw_rad=math.radians(ORACLE_TST_MOUNT_YAW_DEG))
    rng = np.random.default_rng(0)
    diffs, first = [], None
    for tf, p in zip(ds.truth.times, enu):
        h.add_fix(tf, p + rng.normal(0.0, 2.0, 3), 2.0)
        if h.covers(tf) and compass.covers(tf):
            first = first if first is not None else tf - ds.truth.times[0]
            diffs.append(abs(_deg(h.heading_enu(tf) - compass.heading_enu(tf))))
    d = np.asarray(diffs)
    print(
        f"TST: aligned from {first:.0f} s (the car stands still for the first 24 s), {len(d)} of "
        f"{len(enu)} epochs; |heading - truth| median {np.median(d):.2f} p90 {np.percentile(d, 90):.2f} "
        f"max {d.max():.2f} deg; {h.report()}"
    )
    assert first is not None and first < 60.0
    assert len(d) > 0.85 * len(enu)
    assert np.median(d) < 2.0


def test_tst_replay_without_a_compass(shared_data: Path, tmp_path: Path) -> None:
    """The real TST drive with the shipped lidar_gnss (compass auto: the drive has none, so the
    odometry yaw aligned online to GNSS fixes and Doppler; time offset from the calibration
    pass): no truth in the loop, every epoch, and well below GNSS alone (gnss_fgo 3.43 m).
    Measured 1.97 m 2D RMSE (the truth-fed oracle heading: 1.95 m). The full fusion refuses:
    TST has no raw scans."""
    folder = shared_data / TST
    if not (folder / "lidar_odometry" / "simple_10hz_kitti.txt").is_file():
        pytest.skip(
            f"{folder} (UrbanNav TST with lidar_odometry/) not found: real-data check skipped"
        )
    from urbannav_gtsam.config import load_config
    from urbannav_gtsam.datasets import DatasetError, open_dataset
    from urbannav_gtsam.pipeline import Replay
    from urbannav_gtsam.results import write_outputs

    ds = open_dataset(folder)
    cfg = load_config("lidar_gnss")
    replay = Replay(ds, cfg)
    assert replay.lidar.compass.covers(ds.gnss_epochs[0].time) is False  # nothing learned yet
    result = replay.run()
    assert result.stats["heading_passes"] == 2
    metrics = write_outputs(result, ds, cfg, tmp_path)
    assert metrics["truth_in_loop"] is False
    assert metrics["inputs"]["heading"]["kind"] == "estimated_online"
    assert metrics["availability"] == pytest.approx(1.0) and metrics["rmse_2d_m"] < 2.5
    # the online track with the heading a state of the graph (lidar.heading_state): measured
    # 2.78 m, 3.54 m with each step's heading taken as given (issue 14's bar: 3.0 m)
    assert metrics["online"]["rmse_2d_m"] < 3.0
    assert result.stats["heading_state_online"]["epochs"] > 400
    with pytest.raises(DatasetError, match="urbannav simulate --platform car --path"):
        Replay(ds, load_config("full"))


def test_streamed_epoch_waits_for_the_odometry_the_doppler_alignment_reads() -> None:
    """add_velocity(t) reads the odometry over t -/+ 0.5 s: with a streamed odometry the epoch at
    t is settled only once the poses reach t + 0.5 s (else every Doppler measurement is ignored:
    TST lidar_gnss 2.34 m instead of 1.97 m); without the Doppler feed, at t."""
    from urbannav_gtsam.config import load_config
    from urbannav_gtsam.lidar.constraints import LidarConstraints
    from urbannav_gtsam.lidar.streaming import StreamedPoses
    from urbannav_gtsam.pipeline import LidarInputs
    from urbannav_gtsam.records import GpsTime, LidarPose

    cfg = load_config("lidar_gnss")
    t0 = GpsTime(2050, 1000.0)
    for use_doppler, ahead in ((True, 0.5), (False, 0.0)):
        odom = StreamedPoses()
        heading = GnssAlignedHeading(odom, use_doppler=use_doppler)
        assert heading.odometry_lookahead_s == ahead
        li = LidarInputs(odom, heading, 0.0, False, 0.1, "precomputed")
        lc = LidarConstraints(cfg, li, None, None, None, None, None, None)
        t = t0.add(5.0)
        for k in range(51):  # 10 Hz poses up to t exactly
            odom.add_pose(LidarPose(t0.add(0.1 * k), np.array([0.1 * k, 0.0, 0.0]), np.eye(3)))
        assert lc.settled(t, t) is (ahead == 0.0)
        for k in range(51, 57):  # ... and on to t + 0.6 s
            odom.add_pose(LidarPose(t0.add(0.1 * k), np.array([0.1 * k, 0.0, 0.0]), np.eye(3)))
        assert lc.settled(t, t.add(0.6))

"""GnssCalibratedCompass: a compass whose slow bias is learnt from the GNSS Doppler direction of
travel against the odometry's step turned by it (lidar/compass_bias.py).

Synthetic: the rounded-square drive of test_heading_alignment at 5 m/s; a compass that reads the
truth heading + a bias (constant or walking) + 1 deg white noise at 10 Hz; Doppler velocities at
1 Hz = truth + 0.1 m/s noise, a few of them wild (NLOS).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_heading_alignment import MOUNT, REF, _odometry, _square_drive

from urbannav_gtsam.lidar.compass import SampledHeading
from urbannav_gtsam.lidar.compass_bias import GnssCalibratedCompass
from urbannav_gtsam.lidar.odometry import odometry_delta_enu, wrap_pi


class _Compass(SampledHeading):
    """Truth heading + ``bias_deg(t)`` + white noise, sampled at the drive's 10 Hz."""

    sigma_rad = math.radians(1.0)

    def __init__(self, t, yaw, bias_deg, seed: int = 0, noise_deg: float = 1.0) -> None:
        rng = np.random.default_rng(seed)
        self.ref, self.t_s = REF, t - t[0]
        self.samples_rad = yaw + np.radians(bias_deg(t) + rng.normal(0.0, noise_deg, len(t)))


def _velocities(t, pos, seed: int, sigma_mps: float = 0.1, wild_every: int = 0):
    """1 Hz Doppler velocities (time, ENU [m/s]) from the drive, with noise; every
    ``wild_every``-th one turned 40 deg (an NLOS range rate)."""
    rng = np.random.default_rng(seed + 100)
    vel = np.gradient(pos, t, axis=0)
    out = []
    for n, s in enumerate(np.arange(1.0, t[-1] - 1.0, 1.0)):
        i = round(s * 10)
        v = vel[i] + rng.normal(0.0, sigma_mps, 3)
        if wild_every and n % wild_every == 0:
            c, si = math.cos(0.7), math.sin(0.7)
            v = np.array([c * v[0] - si * v[1], si * v[0] + c * v[1], v[2]])
        out.append((REF.add(float(s)), v))
    return out


def _learn(h: GnssCalibratedCompass, vels, sigma_mps: float = 0.1) -> list[tuple[float, float]]:
    """Feed the velocities; (time [s], bias [deg]) after each."""
    out = []
    for tv, v in vels:
        h.add_velocity(tv, v, sigma_mps)
        out.append((tv - REF, h.bias_deg))
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_constant_bias_is_learnt_and_taken_out(seed: int) -> None:
    t, pos, yaw = _square_drive(200.0)
    odom = _odometry(t, pos, yaw, 37.0)
    compass = _Compass(t, yaw, lambda s: np.full_like(s, 2.5), seed)
    h = GnssCalibratedCompass(compass, odom, mount_yaw_rad=MOUNT)
    assert h.bias_deg == 0.0 and h.odometry_lookahead_s == 0.5
    late = []  # (error, sigma) [deg] after 60 s
    for tv, v in _velocities(t, pos, seed, wild_every=7):  # every 7th one 40 deg off
        h.add_velocity(tv, v, 0.1)
        if tv - REF >= 60.0:
            late.append((h.bias_deg - 2.5, h.bias_sigma_deg))
    err = np.array([e for e, _ in late])
    print(f"seed {seed}: bias error after 60 s {err.min():+.2f}..{err.max():+.2f} deg")
    assert np.sqrt(np.mean(err**2)) < 0.6 and h.windows >= 15  # against 2.5 unlearnt
    assert all(abs(e) < 3.0 * s for e, s in late)  # its sigma covers it (0.3 deg)
    # the heading given out is the compass's less the bias: the white noise stays, the bias goes
    errs = [
        math.degrees(wrap_pi(h.heading_enu(REF.add(float(s))) - np.interp(s, t, yaw)))
        for s in np.arange(100.0, 190.0, 0.3)
    ]
    assert abs(np.mean(errs)) < 0.7 and 0.5 < np.std(errs) < 1.5
    # eq. 10 with it: the 5 s steps turn by the compass's noise alone, no longer by its bias
    turns = {"learnt": [], "raw": []}
    for s in np.arange(100.0, 190.0, 5.0):
        t0, t1 = REF.add(float(s)), REF.add(float(s) + 5.0)
        true_d = np.array(
            [np.interp(s + 5.0, t, pos[:, k]) - np.interp(s, t, pos[:, k]) for k in range(2)]
        )
        for name, heading in (("learnt", h), ("raw", compass)):
            d_enu, _ = odometry_delta_enu(odom, heading, t0, t1, mount_yaw_rad=MOUNT)
            turn = math.atan2(d_enu[1], d_enu[0]) - math.atan2(true_d[1], true_d[0])
            turns[name].append(math.degrees(wrap_pi(turn)))
    assert abs(np.mean(turns["learnt"])) < 0.7 and abs(np.mean(turns["raw"]) - 2.5) < 0.5
    # for a heading held as a state (lidar.heading_state): the offset added to the compass
    # (minus the bias) and its sigma, one chain for the flight; none where there is no reading
    chain, offset, sigma = h.offset_at(REF.add(150.0))
    assert chain == 0 and offset == pytest.approx(-h.bias_rad)
    assert sigma == pytest.approx(math.radians(h.bias_sigma_deg))
    assert h.offset_at(REF.add(5000.0)) is None


def test_a_walking_bias_is_followed_and_smoothed_back_to_the_start() -> None:
    t, pos, yaw = _square_drive(300.0)
    odom = _odometry(t, pos, yaw, -20.0)
    compass = _Compass(t, yaw, lambda s: -1.0 - 2.0 * s / 300.0)  # -1 -> -3 deg
    h = GnssCalibratedCompass(compass, odom, mount_yaw_rad=MOUNT)
    track = _learn(h, _velocities(t, pos, 3))
    errs = [abs(b - (-1.0 - 2.0 * s / 300.0)) for s, b in track if s >= 60.0]
    print(f"walking bias: error after 60 s median {np.median(errs):.2f} max {max(errs):.2f} deg")
    assert np.median(errs) < 0.3 and max(errs) < 0.7
    smoothed = h.smoothed()
    assert smoothed is not None and "whole recording" in smoothed.description
    for s in (5.0, 50.0, 150.0, 280.0):  # before the first window closed too
        assert abs(math.degrees(smoothed.bias_rad(REF.add(s))) - (-1.0 - 2.0 * s / 300.0)) < 0.35
    # the keyframes' view answers in any time order with the same correction
    view = smoothed.unmonitored
    for s in (250.0, 20.0, 120.0):
        tq = REF.add(s)
        assert view.covers(tq)
        assert abs(view.heading_enu(tq) - smoothed.heading_enu(tq)) < 1e-12


def test_standing_still_and_bad_inputs_teach_nothing() -> None:
    t, pos, yaw = _square_drive(100.0, still_s=60.0)
    odom = _odometry(t, pos, yaw, 10.0)
    compass = _Compass(t, yaw, lambda s: np.full_like(s, 2.0))
    h = GnssCalibratedCompass(compass, odom, mount_yaw_rad=MOUNT)
    for s in range(1, 59):  # still: no direction of travel
        assert not h.add_velocity(REF.add(float(s)), np.array([0.1, 0.0, 0.0]), 0.1)
    assert not h.add_velocity(REF.add(70.0), np.array([np.nan, 5.0, 0.0]), 0.1)
    assert not h.add_velocity(REF.add(70.0), np.array([5.0, 0.0, 0.0]), float("nan"))
    assert not h.add_velocity(REF.add(500.0), np.array([5.0, 0.0, 0.0]), 0.1)  # no odometry
    assert not h.add_velocity(REF.add(70.0), np.array([15.0, 0.0, 0.0]), 0.1)  # speeds disagree
    assert h.bias_deg == 0.0 and h.smoothed() is None and h.velocities_used == 0
    # canyon fixes teach nothing (the navigator asks before it fits the Doppler)
    assert h.wants_velocity(14, 1.2)
    assert not h.wants_velocity(8, 1.2) and not h.wants_velocity(14, 4.0)
    # no bias learnt yet: the heading is the compass's
    tq = REF.add(70.0)
    assert h.heading_enu(tq) == pytest.approx(wrap_pi(compass.heading_enu(tq)))


def test_a_lasting_change_restarts_the_filter() -> None:
    """A compass whose bias jumps by 8 deg (re-mounted, a new magnetic environment): the confident
    filter drops the first windows that disagree and, three in a row, starts again there."""
    t, pos, yaw = _square_drive(300.0)
    odom = _odometry(t, pos, yaw, 0.0)
    compass = _Compass(t, yaw, lambda s: np.where(s < 150.0, 1.0, 9.0))
    h = GnssCalibratedCompass(compass, odom, mount_yaw_rad=MOUNT)
    track = _learn(h, _velocities(t, pos, 4))
    assert h.rejected_windows >= 3
    assert abs(track[-1][1] - 9.0) < 0.5
    h.reset()
    assert h.bias_deg == 0.0 and h.windows == 0


def test_the_pipeline_learns_the_bias_of_a_dataset_compass_unless_told_not_to() -> None:
    from urbannav_gtsam.config import load_config
    from urbannav_gtsam.lidar.compass import HeadingMonitor
    from urbannav_gtsam.pipeline import make_lidar_odometry
    from urbannav_gtsam.provenance import _heading_entry

    class _Ctx:  # a dataset with raw scans and a compass file, nothing read
        name, lidar_odometry, lidar_scans, compass = "ctx", None, "scans", "compass.csv"
        lidar_mount_yaw_deg, lidar_calibration = 0.0, None

    cfg = load_config("lidar_gnss")
    cfg = cfg.model_copy(
        update={
            "lidar": cfg.lidar.model_copy(update={"odometry": "kiss_icp", "mount_yaw_deg": 0.0})
        }
    )
    li = make_lidar_odometry(cfg, _Ctx())
    assert isinstance(li.compass, GnssCalibratedCompass)
    assert isinstance(li.compass.compass, HeadingMonitor)
    entry = _heading_entry(li.compass, _Ctx())
    assert "bias learnt online" in str(entry)
    # the smoothed-heading pass's compass (the last pass's provenance) says so too
    t, pos, yaw = _square_drive(120.0)
    odom = _odometry(t, pos, yaw, 0.0)
    learnt = GnssCalibratedCompass(
        HeadingMonitor(_Compass(t, yaw, lambda s: np.full_like(s, 2.0)), odom), odom, MOUNT
    )
    _learn(learnt, _velocities(t, pos, 5))
    assert "bias learnt online" in str(_heading_entry(learnt.smoothed(), _Ctx()))
    off = cfg.model_copy(
        update={"lidar": cfg.lidar.model_copy(update={"compass_bias_learn": False})}
    )
    li = make_lidar_odometry(off, _Ctx())
    assert isinstance(li.compass, HeadingMonitor)
    assert "bias learnt" not in str(_heading_entry(li.compass, _Ctx()))

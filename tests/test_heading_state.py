"""The heading as a state of the graph (``lidar.heading_state``, ``factors.odometry``): odometry
steps turned with a heading that is off by a constant angle, and the ranges correcting it."""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest
from gnss_helpers import start_from_first_fix
from pydantic import ValidationError

import factors as F
from urbannav_gtsam.config import RunConfig
from urbannav_gtsam.datasets.synthetic import make_open_sky_scenario
from urbannav_gtsam.estimator import FactorGraphEstimator, FgoConfig
from urbannav_gtsam.geodesy import ecef_to_lla, enu_rotation
from urbannav_gtsam.gnss.config import GnssConfig
from urbannav_gtsam.gnss.frontend import GnssFrontEnd
from urbannav_gtsam.lidar.odometry import rot_z
from urbannav_gtsam.records import StepHeading

HEADING_ERROR_DEG = 2.5
N = 150


def test_step_with_heading_is_the_step_turned() -> None:
    """At the step turned by y the factor's error is second order in y; at y = 0 it is the
    whole turn's (the lever is the step turned 90 degrees about Up)."""
    up = np.array([0.3, -0.2, 0.9])
    up /= np.linalg.norm(up)
    d = np.cross(up, [1.0, 0.0, 0.0])
    d *= 8.0 / np.linalg.norm(d)  # a horizontal step of 8 m
    lever = F.heading_lever(d, up)
    assert abs(lever @ up) < 1e-12 and abs(lever @ d) < 1e-9
    assert np.linalg.norm(lever) == pytest.approx(8.0)
    y = math.radians(2.0)
    turned = d * math.cos(y) + lever * math.sin(y)  # Rodrigues for a step normal to up
    f = F.step_with_heading(F.X(0), F.X(1), F.Y(0), d, np.eye(3) * 0.1**2, lever)
    v = gtsam.Values()
    v.insert(F.X(0), np.array([1.0, 2.0, 3.0]))
    v.insert(F.X(1), np.array([1.0, 2.0, 3.0]) + turned)
    v.insert(F.Y(0), y)
    small = f.error(v)
    v.update(F.Y(0), 0.0)
    assert small < 1e-3 * f.error(v)


def _run(scen, heading_state: bool) -> tuple[FactorGraphEstimator, np.ndarray]:
    """The scenario's epochs with odometry steps: the true steps turned by HEADING_ERROR_DEG
    (a heading aligned that far off); the bounded iSAM2 cuts through the heading chain. The
    online horizontal errors [m]."""
    cfg = FgoConfig()
    cfg.batch.executor = "inline"
    cfg.batch.every_n_epochs = 30
    cfg.batch.merge_lag_epochs = 5
    cfg.isam2.keep_epochs = 25
    fe = GnssFrontEnd(GnssConfig(iono="none", tropo="none"), None)
    est = FactorGraphEstimator(cfg)
    lat, lon, _ = ecef_to_lla(scen.origin_ecef_m)
    r = enu_rotation(float(lat), float(lon))
    turn = r.T @ rot_z(math.radians(HEADING_ERROR_DEG)) @ r
    truth = scen.truth.pos_ecef_m
    errs = []
    for k, ep in enumerate(scen.epochs):
        if k == 0:
            start_from_first_fix(est, ep, fe)
            continue
        step = turn @ (truth[k] - truth[k - 1])
        sig = math.hypot(0.05, 0.02 * np.linalg.norm(step))
        heading = StepHeading(0, F.heading_lever(step, r[2]), math.radians(3.0), math.radians(0.1))
        last = est.estimate()
        prs = fe.measurements(ep, last.pos_ecef_m + step)
        online = est.add_epoch(
            prs,
            odometry=(step, np.eye(3) * sig**2),
            odometry_heading=heading if heading_state else None,
        )
        errs.append(np.linalg.norm((r @ (online.pos_ecef_m - truth[k]))[:2]))
    return est, np.asarray(errs)


def test_heading_state_learns_a_heading_error() -> None:
    """The ranges find the heading's error (within 0.5 degree after the run) and the online
    track follows the truth better than with the steps taken as given."""
    scen = make_open_sky_scenario(n_epochs=N, seed=0, pr_sigma_m=2.0)
    held, err_held = _run(scen, heading_state=True)
    given, err_given = _run(scen, heading_state=False)
    assert held.isam2_cuts > 0  # the chain crossed a cut of the bounded iSAM2
    y = held.heading_corrections_deg()
    assert y.size == N  # from the first step's epoch on
    assert abs(y[-1] + HEADING_ERROR_DEG) < 0.5, y[-1]
    assert given.heading_corrections_deg().size == 0
    # the error model reads the odometry rows from the steps, not from the chain's factors
    odo = [i for i, st in held._streams.items() if st.kind == "odometry"]
    assert len(odo) == N - 1
    for i in odo:
        k = held._streams[i].epoch
        assert set(held.graph.at(i).keys()) == {F.X(k - 1), F.X(k), F.Y(k - 1)}
    late = slice(N // 2, None)  # once the correction is learnt
    rms_held = float(np.sqrt(np.mean(err_held[late] ** 2)))
    rms_given = float(np.sqrt(np.mean(err_given[late] ** 2)))
    assert rms_held < 0.7 * rms_given, (rms_held, rms_given)


def test_heading_state_refuses_a_robust_odometry_kernel() -> None:
    """The heading state's step is linear and takes no kernel: the config says so."""
    with pytest.raises(ValidationError, match="heading_state"):
        RunConfig(lidar={"heading_state": True}, fgo={"odometry_kernel": {"kind": "cauchy"}})
    RunConfig(lidar={"heading_state": True})  # with no kernel it is fine


class _Aligned:
    """A heading learnt online: its current offset [rad] and sigma, one segment."""

    follows_odometry_yaw = True

    def __init__(self) -> None:
        self.now = (0, 0.02, 0.01)

    def offset_at(self, t):
        return self.now


def _constraints(kind: str, compass, heading_state: bool = True):
    from types import SimpleNamespace

    from urbannav_gtsam.lidar.constraints import LidarConstraints

    lc = LidarConstraints.__new__(LidarConstraints)  # only what _held_heading reads
    lc.cfg = RunConfig(lidar={"heading_state": heading_state})
    lc.lidar = SimpleNamespace(kind=kind, compass=compass)
    lc._first_offset = {}
    return lc


def test_steps_are_turned_back_to_the_first_offset() -> None:
    """Each step is turned with the offset its chain started from: the alignment's later
    learning is the graph's to make (it sees the same GNSS), so it is turned back out."""
    compass = _Aligned()
    lc = _constraints("precomputed", compass)
    assert lc._held_heading(None) == (0.0, (0, 0.01))
    compass.now = (0, 0.05, 0.004)  # the alignment learnt 0.03 rad more
    turn, (chain, sigma) = lc._held_heading(None)
    assert turn == pytest.approx(-0.03) and (chain, sigma) == (0, 0.01)
    compass.now = (1, 0.5, 0.02)  # a new odometry segment: a new chain from its own offset
    assert lc._held_heading(None) == (0.0, (1, 0.02))


def test_no_state_for_kiss_icp_yaw_or_when_off() -> None:
    """KISS-ICP's own yaw aligned to GNSS is not held (its yaw error jumps at turns), nor any
    heading with lidar.heading_state off; a compass bias over KISS-ICP is."""
    assert _constraints("kiss_icp", _Aligned())._held_heading(None) == (0.0, None)
    assert _constraints("precomputed", _Aligned(), False)._held_heading(None) == (0.0, None)
    compass = _Aligned()
    compass.follows_odometry_yaw = False  # a compass's bias: each step turned by the compass
    assert _constraints("kiss_icp", compass)._held_heading(None)[1] == (0, 0.01)


def test_the_first_pass_heading_state_reaches_the_last_pass_metrics() -> None:
    """A heading pass and then map passes: metrics.json reports the first (online) pass's
    heading state, which only that pass holds."""
    from types import SimpleNamespace

    from urbannav_gtsam.pipeline import _keep_online_outputs

    def result(stats, estimators=()):
        return SimpleNamespace(
            stats=stats,
            estimators=list(estimators),
            lagged=None,
            refused_online=[],
            epoch_times_s=[],
            epoch_waits_s=[],
        )

    scen = make_open_sky_scenario(n_epochs=20, seed=0, pr_sigma_m=2.0)
    est, _ = _run(scen, heading_state=True)
    first, heading_pass, map_pass = result({}, [est]), result({}), result({})
    _keep_online_outputs(heading_pass, first)
    _keep_online_outputs(map_pass, heading_pass)
    assert map_pass.stats["heading_state_online"]["epochs"] == 20

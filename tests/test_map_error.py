"""The building map's error as a state (``factors.map_error``, ``FgoConfig.map_error``).

A map whose footprints are off by the same amount for every match past a building pulls the
track onto the map when each match is taken as an independent position; with the map
correction M(k) estimated, GNSS under open sky learns the map's offset instead.
"""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

import factors as F
from urbannav_gtsam.datasets.synthetic import make_open_sky_scenario
from urbannav_gtsam.estimator import FactorGraphEstimator, FgoConfig
from urbannav_gtsam.geodesy import LocalFrame
from urbannav_gtsam.gnss.config import GnssConfig
from urbannav_gtsam.gnss.frontend import GnssFrontEnd
from urbannav_gtsam.gnss.wls import first_fix
from urbannav_gtsam.pipeline import _clock_without_tag


def test_map_position_measures_position_minus_correction() -> None:
    v = gtsam.Values()
    v.insert(F.M(3), np.array([0.5, -0.2, 0.1]))
    v.insert(F.X(3), np.array([10.5, 4.8, 2.1]))
    f = F.map_position(F.M(3), F.X(3), np.array([10.0, 5.0, 2.0]), np.eye(3))
    assert f.error(v) == pytest.approx(0.0, abs=1e-12)
    assert F.is_point3(F.M(3)) and F.describe(F.M(3)) == "map correction 3"


def test_gauss_markov_chain_keeps_the_stationary_variance() -> None:
    """A prior and a chain of steps: every key's marginal is the map's variance (information
    does not pile up with the number of keys; the floor of a step of no distance adds 1e-6 of
    it per step), and keys L apart correlate by exp(-1)."""
    cov = np.diag([0.25, 0.25, 0.04])
    g = gtsam.NonlinearFactorGraph()
    v = gtsam.Values()
    g.add(F.map_correction_prior(F.M(0), cov))
    v.insert(F.M(0), np.zeros(3))
    for k in range(1, 200):
        g.add(F.map_correction_step(F.M(k - 1), F.M(k), 0.5 if k < 100 else 0.0, 30.0, cov))
        v.insert(F.M(k), np.zeros(3))
    marg = gtsam.Marginals(g, v)
    for k in (0, 60, 199):
        np.testing.assert_allclose(marg.marginalCovariance(F.M(k)), cov, rtol=1e-3, atol=1e-9)
    joint = marg.jointMarginalCovariance(gtsam.KeyVector([F.M(0), F.M(60)])).fullMatrix()
    assert joint[0, 3] / 0.25 == pytest.approx(np.exp(-1.0), rel=1e-6)


def _run(map_error: bool, offset_enu_m: np.ndarray, teaches=lambda k: True, **map_error_cfg):
    """60 open-sky epochs at 5 m/s with a map match each epoch, the map off by ``offset_enu_m``;
    ``teaches(k)``: whether epoch k's GNSS may teach the map correction."""
    sc = make_open_sky_scenario(n_epochs=60, seed=3)
    fe = GnssFrontEnd(GnssConfig(iono="none", tropo="none"), None)
    frame = LocalFrame(sc.origin_ecef_m)
    cfg = FgoConfig(batch={"every_n_epochs": 0}, map_error={"enabled": map_error, **map_error_cfg})
    est = FactorGraphEstimator(cfg)
    rng = np.random.default_rng(1)
    r = frame.rotation  # ECEF -> ENU
    match_cov = r.T @ np.diag([0.3**2, 0.3**2, 1.0]) @ r
    for k, ep in enumerate(sc.epochs):
        truth_enu = frame.to_enu(sc.truth.pos_ecef_m[k])
        z = frame.to_ecef(truth_enu + offset_enu_m + rng.normal(0.0, [0.1, 0.1, 0.3]))
        if k == 0:
            fix = first_fix(ep, fe)
            prs = fe.measurements(ep, fix.pos_ecef_m)
            clocks = _clock_without_tag(fix.clock_bias_m, prs.clock_tag_offset_s)
            est.add_epoch(
                prs,
                fix.pos_ecef_m,
                clocks,
                np.asarray(fix.covariance),
                position=(z, match_cov),
                map_teaches=teaches(k),
            )
            continue
        last = est.estimate()
        prs = fe.measurements(ep, last.pos_ecef_m + last.vel_ecef_mps * (ep.time - last.time))
        est.add_epoch(prs, position=(z, match_cov), map_teaches=teaches(k))
    est.finish()
    smoothed = est.smoothed_trajectory()
    err = frame.to_enu(np.array([e.pos_ecef_m for e in smoothed])) - frame.to_enu(
        sc.truth.pos_ecef_m[: len(smoothed)]
    )
    return est, err, frame


def _rms_2d(err: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(err[:, :2] ** 2, axis=1))))


def test_an_offset_map_is_learnt_not_followed() -> None:
    """A map off by 1.1 m for the whole flight: taken as independent positions, the matches put
    the track on the map; stated as a map of unknown datum (2 m, correlated over 1 km), GNSS
    learns the offset and the track leaves the map; at the default (0.5 m over 30 m, a city
    model's footprints) the estimator's 3 m pseudorange sigma learns a part of it."""
    offset = np.array([0.9, -0.6, 0.0])  # the map's footprints, east/north [m]
    _, err_off, _ = _run(False, offset)
    _, err_default, _ = _run(True, offset)
    est, err_datum, frame = _run(True, offset, sigma_h_m=2.0, length_m=1000.0)
    assert _rms_2d(err_off) > 0.9  # independent matches: the track sits on the map
    assert _rms_2d(err_default) < _rms_2d(err_off) - 0.2
    assert _rms_2d(err_datum) < 0.3
    corr = est.map_corrections()
    assert len(corr) == 60 and est.map_matches == 60
    # M = true - map = -offset, learnt from GNSS along the path
    learnt = np.array([frame.rotation @ c for c in corr.values()])
    assert np.median(np.linalg.norm(learnt[:, :2] + offset[:2], axis=1)) < 0.3


def test_map_error_off_is_the_independent_position_prior() -> None:
    est, _, _ = _run(False, np.zeros(3))
    assert est.map_corrections() == {}
    kinds = {type(est.graph.at(i)).__name__ for i in range(est.graph.size())}
    assert "PriorFactorPoint3" in kinds and "BetweenFactorPoint3" not in kinds


def test_a_canyon_match_takes_the_correction_open_sky_taught() -> None:
    """Matches at epochs whose GNSS may not teach the map (a street canyon's reflections) are
    position priors at the match moved by the correction learnt before, decayed over the
    distance since: with a datum-like map error the whole second half stays off the map."""
    offset = np.array([0.9, -0.6, 0.0])
    est, err, _ = _run(True, offset, lambda k: k < 30, sigma_h_m=2.0, length_m=1000.0)
    assert est.map_matches == 60 and est.map_matches_corrected == 30
    assert len(est.map_corrections()) == 30
    assert _rms_2d(err[30:]) < 0.4  # the map alone would put it 1.1 m off
    stats = est.map_correction_stats()
    assert stats["epochs"] == 30 and stats["corrected_matches"] == 30
    assert abs(stats["horizontal_median_m"] - 1.08) < 0.3
    # nothing learnt yet: the match is taken as it is
    est, err, _ = _run(True, offset, lambda k: False)
    assert est.map_corrections() == {} and est.map_matches_corrected == 0
    assert _rms_2d(err) > 0.9


def test_open_sky_is_the_odometry_gates_clean_fix() -> None:
    """An epoch teaches the map when its own single-point fix is clean by the odometry gate's
    test (>= 12 satellites, residual RMS <= 3 m); a canyon fix, or none, does not."""
    from urbannav_gtsam.config import load_config
    from urbannav_gtsam.fix_monitor import CleanFix
    from urbannav_gtsam.lidar.constraints import LidarConstraints
    from urbannav_gtsam.records import GpsTime

    t = GpsTime(2400, 1000.0)
    lc = LidarConstraints.__new__(LidarConstraints)  # only what open_sky reads
    lc.cfg = load_config("full")

    class Fixes:
        last = None

    lc.fixes = Fixes()
    assert not lc.open_sky(t)
    for n, rms, when, expected in (
        (14, 1.0, t, True),
        (9, 1.0, t, False),
        (14, 4.5, t, False),
        (14, 1.0, t.add(-1.0), False),  # the previous epoch's fix
    ):
        Fixes.last = CleanFix(when, np.zeros(3), n, rms, np.eye(3))
        assert lc.open_sky(t) is expected

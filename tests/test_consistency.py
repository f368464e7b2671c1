"""The per-epoch pseudorange consistency check (RAIM/FDE) and the online sigma scale (seconds)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from gnss_helpers import run_estimator

from urbannav_gtsam.datasets.synthetic import make_open_sky_scenario
from urbannav_gtsam.estimator import FgoConfig
from urbannav_gtsam.estimator.config import ConsistencyConfig, OnlineSigmaConfig
from urbannav_gtsam.gnss.consistency import (
    SPEED_OF_LIGHT,
    RevisionTracker,
    VarianceFactorTracker,
    check_pseudoranges,
    chi2_quantile,
)

RX = np.array([-2418000.0, 5386000.0, 2405000.0])  # Hong Kong, ECEF [m]


def _geometry(n=10, seed=0):
    """Satellites 20 000 km up around RX, all above the local horizon; two systems."""
    rng = np.random.default_rng(seed)
    up = RX / np.linalg.norm(RX)
    dirs = rng.normal(size=(n, 3))
    dirs -= np.outer(dirs @ up, up) * 0.7  # tilt toward the horizon, stay above it
    dirs += up * 1.2
    dirs /= np.linalg.norm(dirs, axis=1)[:, None]
    sat = RX + dirs * 2.0e7
    system = np.array(["G"] * (n // 2) + ["C"] * (n - n // 2))
    return sat, system


def _ranges(sat, rx, clock_m, system, sigma, rng):
    geo = np.linalg.norm(sat - rx, axis=1)
    sagnac = 7.2921151467e-5 * (sat[:, 0] * rx[1] - sat[:, 1] * rx[0]) / SPEED_OF_LIGHT
    b = np.array([clock_m[s] for s in system])
    return geo + sagnac + b + rng.normal(size=len(sat)) * sigma


def test_chi2_quantile_close_to_tables():
    for dof, p, exact in ((1, 0.999, 10.828), (5, 0.999, 20.515), (10, 0.99, 23.209)):
        assert chi2_quantile(p, dof) == pytest.approx(exact, rel=0.05)
    assert chi2_quantile(0.99, 0) == np.inf


def test_clean_epoch_passes_and_an_nlos_range_is_excluded():
    rng = np.random.default_rng(1)
    sat, system = _geometry(12)
    sigma = np.full(12, 3.0)
    rho = _ranges(sat, RX, {"G": 1234.0, "C": -567.0}, system, sigma, rng)
    clock = np.zeros(12)
    pred = RX + np.array([1.0, -1.0, 0.5])  # a prediction a metre or so off
    cov = np.eye(3) * 4.0
    res = check_pseudoranges(rho, sat, clock, sigma, system, pred, cov)
    assert res.n_excluded == 0
    assert res.dof == 12 - 2
    assert res.test_statistic < res.threshold
    assert np.linalg.norm(pred + res.dx_m - RX) < 3.0
    bad = rho.copy()
    bad[3] += 60.0  # an NLOS reflection: 60 m of extra path
    res = check_pseudoranges(bad, sat, clock, sigma, system, pred, cov)
    assert res.excluded.tolist() == [i == 3 for i in range(12)]
    assert res.variance_factor < 3.0
    snap = check_pseudoranges(bad, sat, clock, sigma, system, pred, None)  # snapshot RAIM
    assert snap.excluded[3] and snap.n_excluded == 1


def test_exclusion_stops_at_the_redundancy_and_count_limits():
    rng = np.random.default_rng(2)
    sat, system = _geometry(6)
    sigma = np.full(6, 3.0)
    rho = _ranges(sat, RX, {"G": 0.0, "C": 0.0}, system, sigma, rng)
    rho[[0, 4]] += [80.0, -70.0]
    cov = np.eye(3)  # with the prediction: dof = 6 ranges - 2 clocks = 4
    z = np.zeros(6)
    both = check_pseudoranges(rho, sat, z, sigma, system, RX, cov)
    assert both.excluded.tolist() == [True, False, False, False, True, False]
    res = check_pseudoranges(rho, sat, z, sigma, system, RX, cov, max_exclusions=1)
    assert res.n_excluded == 1
    res = check_pseudoranges(rho, sat, z, sigma, system, RX, cov, min_redundancy=3)
    assert res.n_excluded == 1 and res.dof == 3
    snap = check_pseudoranges(rho, sat, z, sigma, system, RX, None)  # dof 1: nothing to spare
    assert snap.n_excluded == 0 and snap.dof == 1
    empty = check_pseudoranges(
        np.zeros(0), np.zeros((0, 3)), np.zeros(0), np.zeros(0), np.zeros(0, str), RX, None
    )
    assert empty.n_excluded == 0 and np.isnan(empty.variance_factor)


def test_variance_factor_tracker_pools_and_clips():
    vf = VarianceFactorTracker(window=3, min_scale=1.0, max_scale=5.0)
    assert vf.scale() == 1.0 and np.isnan(vf.variance_factor)
    for t, dof in ((40.0, 10), (40.0, 10), (40.0, 10)):
        vf.add(t, dof)
    assert vf.variance_factor == pytest.approx(4.0)
    assert vf.scale() == pytest.approx(2.0)
    vf.add(10_000.0, 1)  # the oldest leaves the window
    assert vf.scale() == 5.0
    vf.add(np.nan, 3)  # ignored
    vf.add(1.0, 0)  # no redundancy: ignored
    assert len(vf._t) == 3


def test_revision_tracker_per_axis():
    rng = np.random.default_rng(3)
    rt = RevisionTracker(window=4000)
    var_on, var_now = np.array([4.0, 4.0, 16.0]), np.array([1.0, 1.0, 4.0])
    for _ in range(4000):  # revisions as the model predicts on E and N, 3x larger on U
        d = rng.normal(size=3) * np.sqrt(var_on - var_now) * np.array([1.0, 1.0, 3.0])
        rt.add(d, var_on, var_now)
    vf = rt.variance_factors
    assert vf[:2] == pytest.approx([1.0, 1.0], rel=0.1)
    assert vf[2] == pytest.approx(9.0, rel=0.1)
    rt.add(np.array([np.nan, 0, 0]), var_on, var_now)  # ignored
    assert len(rt._num) == 4000


# ---------------------------------------------------------------------- in the estimator
N = 40
BAD_EPOCHS = range(15, 25)


@pytest.fixture(scope="module")
def open_sky():
    scen = make_open_sky_scenario(n_epochs=N, seed=0)
    bad = "G14"  # high, always above the elevation mask (sat_id[2], G11, is below it)
    assert all(bad in scen.epochs[k].sat_id for k in BAD_EPOCHS)
    epochs = []
    for k, ep in enumerate(scen.epochs):
        if k in BAD_EPOCHS:
            ep = dataclasses.replace(ep, pseudorange_m=ep.pseudorange_m + 60.0 * (ep.sat_id == bad))
        epochs.append(ep)
    return scen, epochs, bad


def _sigmas_known(est) -> None:
    assert np.all(np.isfinite(est.online_sigma_enu()))  # the online sigma, for front-ends
    assert np.all(np.isfinite(est.model_sigma_enu()))


def _run(cfg, epochs):
    return run_estimator(cfg, epochs, before_epoch=_sigmas_known)


def _cfg(**kw) -> FgoConfig:
    cfg = FgoConfig()
    return cfg.model_copy(
        update={"batch": cfg.batch.model_copy(update={"executor": "inline"}), **kw}
    )


def test_estimator_excludes_the_outlier_and_restores_it_for_the_final_solve(open_sky):
    _, epochs, bad = open_sky
    est = _run(_cfg(consistency=ConsistencyConfig(enabled=True)), epochs)
    flagged = [
        k for k, ep in enumerate(est._epochs) if ep.excluded is not None and ep.excluded.any()
    ]
    assert set(flagged) >= set(BAD_EPOCHS[1:])  # the first may slip under the prediction's sigma
    assert set(flagged) <= set(BAD_EPOCHS)
    for k in BAD_EPOCHS[1:]:
        ep = est._epochs[k]
        assert ep.sat_id[ep.excluded].tolist() == [bad]
    held = dict(est._held)
    assert held
    sig_in_graph = {i: est.graph.at(i).noiseModel().noise().sigmas()[0] for i in held}
    est.finish()
    assert not est._held
    for i, f in held.items():  # back at its own sigma, a tenth of the down-weighted one
        restored = est.graph.at(i).noiseModel().noise().sigmas()[0]
        assert restored == pytest.approx(f.noiseModel().noise().sigmas()[0])
        assert sig_in_graph[i] == pytest.approx(10.0 * restored)


def test_online_sigma_scale_stays_near_one_on_consistent_data(open_sky):
    scen = open_sky[0]
    cfg = _cfg(
        consistency=ConsistencyConfig(enabled=True),
        online_sigma=OnlineSigmaConfig(scale_by_variance_factor=True, revision_lag_epochs=5),
    )
    est = _run(cfg, scen.epochs)
    assert np.all(est.sigma_scale() >= 1.0) and np.all(est.sigma_scale() < 2.0)
    plain = _run(_cfg(), scen.epochs)
    assert np.all(plain.sigma_scale() == 1.0)
    on = est.online_trajectory()[-1].sigma_enu_m
    base = plain.online_trajectory()[-1].sigma_enu_m
    assert np.all(on >= base * 0.99)
    assert np.all(on <= base * 2.0)


def test_a_collapsed_final_gnc_solve_is_redone_by_lm(open_sky, caplog):
    """GNC-TLS may reject every range over a stretch (at a lower cost than keeping them): an
    epoch of >= 8 ranges left with < 4 inliers counts as collapsed, and more than
    ``gnc_max_collapsed_epochs`` of them send the final solve to LM."""
    scen = open_sky[0]
    base = _cfg()
    cfg = base.model_copy(update={"batch": base.batch.model_copy(update={"final_solver": "gnc"})})
    est = _run(cfg, scen.epochs)
    n_pr = est.graph.size()
    assert est.collapsed_epochs(np.ones(n_pr)) == []
    everyone_out = est.collapsed_epochs(np.zeros(n_pr))
    assert everyone_out == [ep.k for ep in est._epochs if len(ep.pr_factor_idx) >= 8]
    assert len(everyone_out) > cfg.batch.gnc_max_collapsed_epochs
    est.finish()  # the open sky: GNC keeps its ranges, no fallback
    assert est.gnc_fallbacks == 0 and est.batch_results[-1].weights is not None

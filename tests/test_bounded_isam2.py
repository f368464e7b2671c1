"""The bounded iSAM2 (``fgo.isam2.keep_epochs``): a merged periodic re-solve cuts iSAM2 to its
newest epochs, anchored by the re-solve's joint marginal of the epoch before them."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from pydantic import ValidationError

import factors as F
from urbannav_gtsam.config import load_config
from urbannav_gtsam.datasets.synthetic import SyntheticDataset, make_open_sky_scenario
from urbannav_gtsam.estimator import FactorGraphEstimator, FgoConfig
from urbannav_gtsam.estimator.executor import BatchJob, solve
from urbannav_gtsam.estimator.process import ProcessExecutor
from urbannav_gtsam.gnss.config import GnssConfig
from urbannav_gtsam.gnss.frontend import GnssFrontEnd
from urbannav_gtsam.gnss.wls import first_fix
from urbannav_gtsam.pipeline import Replay, _clock_without_tag
from urbannav_gtsam.results import run_stats

N = 150
EVERY, LAG, KEEP = 30, 5, 25


@pytest.fixture(scope="module")
def scenario():
    return make_open_sky_scenario(n_epochs=N, seed=0)


@pytest.fixture(scope="module")
def frontend():
    return GnssFrontEnd(GnssConfig(iono="none", tropo="none"), None)


def _cfg(keep: int | None) -> FgoConfig:
    cfg = FgoConfig()
    cfg.batch.executor = "inline"
    cfg.batch.every_n_epochs = EVERY
    cfg.batch.merge_lag_epochs = LAG
    cfg.isam2.keep_epochs = keep
    return cfg


def _step(est: FactorGraphEstimator, ep, frontend, loops=None):
    """One epoch as the pipeline feeds it (the first from a first fix); its online estimate."""
    if est.num_epochs == 0:
        fix = first_fix(ep, frontend)
        prs = frontend.measurements(ep, fix.pos_ecef_m)
        clocks = _clock_without_tag(fix.clock_bias_m, prs.clock_tag_offset_s)
        return est.add_epoch(prs, fix.pos_ecef_m, clocks, np.asarray(fix.covariance))
    last = est.estimate()
    prs = frontend.measurements(ep, last.pos_ecef_m + last.vel_ecef_mps * (ep.time - last.time))
    return est.add_epoch(prs, loops=loops)


def _isam2_epochs(est: FactorGraphEstimator) -> int:
    n = sum(est._isam.valueExists(F.X(k)) for k in range(est.num_epochs))
    assert n == est.isam2_epochs
    return n


def test_marginal_prior_reproduces_the_covariance() -> None:
    """Positions in metres beside a clock bias in seconds: the prior's marginal is the
    covariance it was given, its error 0 at the mean and 1/2 dx' P^-1 dx off it."""
    keys = [F.X(1), F.B("G", 1), F.V(1), F.D(1)]
    mean = gtsam.Values()
    mean.insert(F.X(1), np.array([1.0, 2.0, 3.0]))
    mean.insert(F.B("G", 1), 1e-4)
    mean.insert(F.V(1), np.zeros(3))
    mean.insert(F.D(1), 0.5)
    a = np.random.default_rng(0).normal(size=(8, 8))
    s = np.diag([1, 1, 1, 1e-8, 1, 1, 1, 1.0])
    cov = s @ (a @ a.T + np.eye(8)) @ s
    f = F.marginal_prior(keys, mean, cov)
    g = gtsam.NonlinearFactorGraph()
    g.add(f)
    got = gtsam.Marginals(g, mean).jointMarginalCovariance(gtsam.KeyVector(keys)).fullMatrix()
    scale = np.sqrt(np.outer(np.diag(cov), np.diag(cov)))
    assert np.max(np.abs(got - cov) / scale) < 1e-9
    assert f.error(mean) == pytest.approx(0.0, abs=1e-12)
    off = gtsam.Values(mean)
    off.update(F.X(1), np.array([2.0, 2.0, 3.0]))
    assert f.error(off) == pytest.approx(0.5 * np.linalg.inv(cov)[0, 0], rel=1e-9)
    with pytest.raises(ValueError, match="rows"):
        F.marginal_prior(keys, mean, cov[:7, :7])


def test_the_cut_marginal_is_that_of_the_factors_before_it() -> None:
    """``BatchJob.marginal_cut``: the marginal of the keys the later factors share, from the
    earlier factors only (else the kept factors would count twice); the same from the worker
    process as from an inline solve."""
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    graph.add(F.prior_point3(F.X(0), np.zeros(3), np.eye(3)))
    values.insert(F.X(0), np.zeros(3))
    for i in range(1, 6):
        graph.add(F.between_point3(F.X(i - 1), F.X(i), np.array([1.0, 0, 0]), np.eye(3)))
        values.insert(F.X(i), np.array([float(i), 0, 0]))
    job = BatchJob(graph, values, 5, marginal_cut=4, marginal_keys=[F.X(3)])  # X0..X3
    local = solve(job)
    assert np.allclose(local.marginal, 4.0 * np.eye(3))  # a prior of 1 m^2 and three steps
    ex = ProcessExecutor()
    try:
        ex.sync(graph, values, [])
        remote = ex.submit(job).result(timeout=60)
    finally:
        ex.shutdown()
    assert np.allclose(remote.marginal, local.marginal)
    assert solve(BatchJob(graph, values, 5)).marginal is None  # not asked


def test_isam2_stays_bounded_and_agrees_with_the_whole_graph(scenario, frontend) -> None:
    """With a cut at each merge iSAM2 holds at most keep + every_n + merge lag epochs; the
    online estimate stays that of iSAM2 over the whole graph (same factors, the older ones
    fixed in their marginal) and the final solve is the same."""
    runs = {}
    for keep in (None, KEEP):
        est = FactorGraphEstimator(_cfg(keep))
        sizes, online = [], []
        for ep in scenario.epochs:
            online.append(_step(est, ep, frontend))
            sizes.append(_isam2_epochs(est))
        est.finish()
        sizes.append(_isam2_epochs(est))  # after the final merge
        runs[keep] = (est, np.array([e.pos_ecef_m for e in online]), sizes)
    bounded, unbounded = runs[KEEP], runs[None]
    assert bounded[0]._cut is None  # the final re-solve covers every epoch: iSAM2 whole again
    assert max(bounded[2][:-1]) <= bounded[0].isam2_epochs_max <= KEEP + EVERY + LAG + 1
    assert bounded[0].isam2_cuts == 4  # the merges at epochs 34, 64, 94 and 124
    assert bounded[2][-1] == N == unbounded[2][-2]
    assert not bounded[0].recoveries
    d_online = np.linalg.norm(bounded[1] - unbounded[1], axis=1)
    assert d_online.max() < 0.05, d_online.max()
    a = bounded[0].smoothed_trajectory(with_sigma=False)
    b = unbounded[0].smoothed_trajectory(with_sigma=False)
    d_final = [np.linalg.norm(x.pos_ecef_m - y.pos_ecef_m) for x, y in zip(a, b, strict=True)]
    assert max(d_final) < 1e-3


def test_a_loop_closure_past_the_cut_waits_for_the_next_one(scenario, frontend) -> None:
    """A loop closure to an epoch iSAM2 no longer holds enters the graph at once (the re-solves
    see it) and iSAM2 at the next merge, whose cut keeps the older position it reaches."""
    est = FactorGraphEstimator(_cfg(KEEP))
    for ep in scenario.epochs[:100]:
        _step(est, ep, frontend)
    assert est._cut is not None and est._cut.epoch > 5
    truth = scenario.truth.pos_ecef_m
    _step(est, scenario.epochs[100], frontend, [(5, truth[100] - truth[5], 0.01 * np.eye(3))])
    idx = est._loop_idx[-1]
    assert est.deferred_loop_closures == 1 and est._slot[idx] == -1
    for ep in scenario.epochs[101:130]:  # the re-solve submitted at epoch 119 merges at 124
        _step(est, ep, frontend)
    assert F.X(5) in est._cut.keys and est._slot[idx] >= 0
    assert est._isam.valueExists(F.X(5)) and not est._isam.valueExists(F.X(6))
    assert not est.recoveries


def test_keep_must_cover_what_is_read_from_isam2() -> None:
    cfg = FgoConfig().model_dump()
    cfg["window"] = {"enabled": True, "length_epochs": 10}
    cfg["isam2"] = {"keep_epochs": 10}
    with pytest.raises(ValidationError, match="keep_epochs"):
        FgoConfig.model_validate(cfg)
    cfg["isam2"] = {"keep_epochs": None}
    FgoConfig.model_validate(cfg)


def test_a_replay_reports_the_cuts() -> None:
    """``metrics.json``'s ``stats.bounded_isam2``: how often iSAM2 was cut, its largest size."""
    cfg = load_config("gnss_fgo")
    cfg.fgo.batch.every_n_epochs = EVERY
    cfg.fgo.batch.merge_lag_epochs = LAG
    cfg.fgo.isam2.keep_epochs = KEEP
    ds = SyntheticDataset(scenario=make_open_sky_scenario(n_epochs=100, seed=1))
    stats = run_stats(Replay(ds, cfg).run())["bounded_isam2"]
    assert stats["keep_epochs"] == KEEP and stats["cuts"] == 3  # merged at 34, 64 and 94
    assert stats["largest_epochs"] <= KEEP + EVERY + LAG + 1
    assert stats["deferred_loop_closures"] == 0


def test_the_worker_process_cuts_as_the_inline_solve_does() -> None:
    """The marginal crosses the process boundary intact: the same cuts and trajectory. After a
    cut a job sends the worker only iSAM2's values (it keeps the rest from its last solution)."""
    runs = {}
    for executor in ("inline", "process"):
        cfg = load_config("gnss_fgo")
        cfg.fgo.batch.every_n_epochs = EVERY
        cfg.fgo.batch.merge_lag_epochs = LAG
        cfg.fgo.isam2.keep_epochs = KEEP
        cfg.fgo.batch.executor = executor
        ds = SyntheticDataset(scenario=make_open_sky_scenario(n_epochs=100, seed=1))
        runs[executor] = Replay(ds, cfg).run()
    a, b = runs["inline"], runs["process"]
    ex = b.estimators[0]._executor
    assert ex.solved_in_worker >= 3 and ex.solved_locally == 0
    # 5 keys per epoch; the final job after the cut at epoch 64: epochs 64-99 only, not all 100
    assert ex.values_sent[-1] == 5 * 36 < b.estimators[0]._values.size() == 5 * 100
    assert run_stats(a)["bounded_isam2"] == run_stats(b)["bounded_isam2"]
    for x, y in zip(a.online, b.online, strict=True):
        assert np.linalg.norm(x.pos_ecef_m - y.pos_ecef_m) < 1e-6

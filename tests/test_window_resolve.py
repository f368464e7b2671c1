"""The window re-solve (``estimator.window``): GNC over the latest epochs before each epoch is
published; what it rejects leaves iSAM2, what it accepts comes back."""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
import pytest
from gnss_helpers import run_estimator

import factors as F
from urbannav_gtsam.datasets.synthetic import make_open_sky_scenario
from urbannav_gtsam.estimator import FactorGraphEstimator, FgoConfig
from urbannav_gtsam.estimator.config import WindowSolveConfig
from urbannav_gtsam.estimator.executor import BatchResult
from urbannav_gtsam.estimator.window import WindowVerdict, collapsed, verdict, window_job

N = 40
BAD_EPOCHS = range(15, 25)
BAD_SAT = "G14"  # high, above the elevation mask at every epoch
BIAS_M = 12.0  # a few sigma: the Cauchy kernel only down-weights it


@pytest.fixture(scope="module")
def biased():
    """Open sky, one satellite 12 m long (NLOS-like) over epochs 15-24."""
    scen = make_open_sky_scenario(n_epochs=N, seed=0)
    epochs = []
    for k, ep in enumerate(scen.epochs):
        if k in BAD_EPOCHS:
            bias = BIAS_M * (ep.sat_id == BAD_SAT)
            ep = dataclasses.replace(ep, pseudorange_m=ep.pseudorange_m + bias)
        epochs.append(ep)
    return scen, epochs


def _cfg(window: WindowSolveConfig | None = None) -> FgoConfig:
    cfg = FgoConfig()
    return cfg.model_copy(
        update={
            "batch": cfg.batch.model_copy(update={"executor": "inline", "every_n_epochs": 0}),
            "window": window or WindowSolveConfig(),
        }
    )


def _run(cfg: FgoConfig, epochs) -> FactorGraphEstimator:
    return run_estimator(cfg, epochs)


def _online_error_m(est: FactorGraphEstimator, scen) -> np.ndarray:
    """3D error [m] of each epoch's online position."""
    online = np.array([e.pos_ecef_m for e in est.online_trajectory()])
    return np.linalg.norm(online - np.asarray(scen.truth.pos_ecef_m), axis=1)


def test_the_window_rejects_the_biased_range_before_the_epoch_is_published(biased):
    scen, epochs = biased
    est = _run(_cfg(WindowSolveConfig(enabled=True, length_epochs=8)), epochs)
    plain = _run(_cfg(), epochs)
    ws = est.window_stats
    assert ws["solves"] + ws["skipped"] == N - 1 and ws["collapsed"] == 0
    assert ws["skipped"] > 0  # open sky before the bias: nothing for GNC to reject
    for k in BAD_EPOCHS:
        ep = est._epochs[k]
        bad = int(np.flatnonzero(ep.sat_id == BAD_SAT)[0])
        i = ep.pr_factor_idx[bad]
        assert i in est._rejected and est._slot[i] == -1  # out of iSAM2
        assert ep.weights[bad] < 0.5
        assert np.all(np.delete(ep.weights, bad) >= 0.5)  # the others kept
    # nothing else is rejected for good
    assert est._rejected == {
        est._epochs[k].pr_factor_idx[int(np.flatnonzero(est._epochs[k].sat_id == BAD_SAT)[0])]
        for k in BAD_EPOCHS
    }
    err, err_plain = _online_error_m(est, scen), _online_error_m(plain, scen)
    bad_k = list(BAD_EPOCHS)
    assert np.max(err[bad_k]) < 0.5 * np.max(err_plain[bad_k])
    assert np.max(err[bad_k]) < 3.0


def test_a_lagged_window_is_reproducible_and_rejects_the_same_range(biased):
    _, epochs = biased
    cfg = _cfg(WindowSolveConfig(enabled=True, length_epochs=8, merge_lag_epochs=2))
    a, b = _run(cfg, epochs), _run(cfg, epochs)
    pa = np.array([e.pos_ecef_m for e in a.online_trajectory()])
    pb = np.array([e.pos_ecef_m for e in b.online_trajectory()])
    assert np.array_equal(pa, pb)  # merged at a fixed lag, not when the thread is done
    assert a.window_stats["solves"] > 0
    assert len(a._rejected) >= len(BAD_EPOCHS) - 2  # the last solves may be merged at finish


def test_a_rejected_factor_comes_back_when_a_window_accepts_it(biased):
    _, epochs = biased
    est = _run(_cfg(), epochs[:12])
    i = est._epochs[10].pr_factor_idx[0]
    slot = est._slot[i]
    assert slot >= 0
    est._apply_window(WindowVerdict(rejected={i}, accepted=set(), weights={i: 0.0}))
    assert est._slot[i] == -1 and i in est._rejected
    assert est._isam.getFactorsUnsafe().at(slot) is None
    est._apply_window(WindowVerdict(rejected=set(), accepted={i}, weights={i: 1.0}))
    assert i not in est._rejected and est._slot[i] >= 0
    back = est._isam.getFactorsUnsafe().at(est._slot[i])
    assert back is not None and back.keys() == est.graph.at(i).keys()


def test_window_job_leaves_out_factors_that_reach_older_keys_and_maps_weights_back():
    x0, x1, x2 = F.X(0), F.X(1), F.X(2)
    cov = np.eye(3)
    factors = [
        (5, F.prior_point3(x1, np.zeros(3), cov), False),
        (6, F.between_point3(x1, x2, np.ones(3), cov), False),
        (7, F.between_point3(x0, x2, np.ones(3), cov), True),  # a loop to an older epoch
        (8, F.prior_point3(x2, np.ones(3), cov), True),
    ]
    value_of = {x1: np.zeros(3), x2: np.ones(3)}.__getitem__
    wj = window_job(factors, {x1, x2}, value_of, [(x1, np.zeros(3), cov)], 2, 1, 0.99, 10)
    assert wj.graph_index.tolist() == [5, 6, 8, -1]
    assert wj.robust.tolist() == [False, False, True, False]
    assert wj.job.robust_factor_indices == [2]
    assert wj.job.initial.size() == 2
    res = BatchResult(wj.job.initial, 2, 0.0, 0.0, 0.0, 0, weights=np.array([1, 1, 0.1, 1.0]))
    v = verdict(wj, res)
    assert v.rejected == {8} and v.accepted == set() and v.weights == {8: pytest.approx(0.1)}
    with pytest.raises(ValueError, match="GNC"):
        verdict(wj, dataclasses.replace(res, weights=None))


def test_collapsed_finds_epochs_left_without_a_fix():
    v = WindowVerdict(rejected={1, 2, 3}, accepted={4}, weights={1: 0, 2: 0, 3: 0, 4: 1})
    # 4 judged, 1 inlier: collapsed with min_inliers 2 (needs >= 4 judged, < 2 inliers)
    assert collapsed([[1, 2, 3, 4], [4]], v, 2) == [0]
    assert collapsed([[1, 2, 3, 4]], v, 3) == []  # fewer than 2 * 3 judged


def test_window_config_validates():
    with pytest.raises(ValueError):
        WindowSolveConfig(length_epochs=1)
    with pytest.raises(ValueError):
        WindowSolveConfig(gnc_step=1.0)
    assert FgoConfig(window=WindowSolveConfig(enabled=True)).use_linear_motion
    assert isinstance(F.X(0), int) and gtsam.Symbol(F.X(3)).index() == 3

"""Synthetic GNSS epochs through the factor-graph estimator, shared by the tests (not a test
module)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from urbannav_gtsam.estimator import FactorGraphEstimator, FgoConfig
from urbannav_gtsam.gnss.config import GnssConfig
from urbannav_gtsam.gnss.frontend import GnssFrontEnd
from urbannav_gtsam.gnss.wls import first_fix
from urbannav_gtsam.pipeline import _clock_without_tag


def run_estimator(
    cfg: FgoConfig,
    epochs,
    before_epoch: Callable[[FactorGraphEstimator], None] | None = None,
) -> FactorGraphEstimator:
    """Add ``epochs`` (atmosphere-free ``GnssEpoch``s) to a new estimator: the first from its
    single-point fix, each later one linearised at the constant-velocity prediction.
    ``before_epoch(est)`` runs before each epoch after the first (checks on the running state)."""
    fe = GnssFrontEnd(GnssConfig(iono="none", tropo="none"), None)
    est = FactorGraphEstimator(cfg)
    for k, ep in enumerate(epochs):
        if k == 0:
            start_from_first_fix(est, ep, fe)
            continue
        if before_epoch is not None:
            before_epoch(est)
        last = est.estimate()
        prs = fe.measurements(ep, last.pos_ecef_m + last.vel_ecef_mps * (ep.time - last.time))
        est.add_epoch(prs)
    return est


def start_from_first_fix(est: FactorGraphEstimator, ep, fe: GnssFrontEnd) -> None:
    """The estimator's first epoch, from the epoch's single-point fix (as the pipeline does)."""
    fix = first_fix(ep, fe)
    prs = fe.measurements(ep, fix.pos_ecef_m)
    clocks = _clock_without_tag(fix.clock_bias_m, prs.clock_tag_offset_s)
    est.add_epoch(prs, fix.pos_ecef_m, clocks, np.asarray(fix.covariance))


def open_sky_with_satellite_biases(bias_seed: int, bias_sigma_m: float = 3.0):
    """120 open-sky epochs (``make_open_sky_scenario``, seed 2, 0.5 m noise) with a constant
    pseudorange error per satellite, drawn with ``bias_sigma_m`` [m] from ``bias_seed``: the
    scenario (its truth) and the biased epochs."""
    import dataclasses

    from urbannav_gtsam.datasets.synthetic import make_open_sky_scenario

    scen = make_open_sky_scenario(n_epochs=120, seed=2, pr_sigma_m=0.5)
    rng = np.random.default_rng(bias_seed)
    ids = sorted({s for ep in scen.epochs for s in ep.sat_id})
    bias = dict(zip(ids, rng.normal(size=len(ids)) * bias_sigma_m))
    epochs = [
        dataclasses.replace(
            ep, pseudorange_m=ep.pseudorange_m + np.array([bias[s] for s in ep.sat_id])
        )
        for ep in scen.epochs
    ]
    return scen, epochs

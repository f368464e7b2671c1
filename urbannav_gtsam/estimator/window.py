"""The window re-solve: GNC-TLS over the latest epochs of the graph, and its verdict.

A causal estimate cannot wait for the final solve to reject an NLOS pseudorange: iSAM2's
Cauchy kernels only down-weight it, and a few biased ranges drag the current position for
as long as they last. ``window_job`` cuts the factors of the last epochs out of the graph
and anchors them with a prior from iSAM2's marginals at the epoch before the window;
``verdict`` turns the solve's GNC weights back into graph factor indices to reject and to
accept. The estimator applies it to iSAM2 by removing and re-adding factors (``fgo``), so
the cost stays bounded by the window, not the flight.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass

import gtsam
import numpy as np

import factors as F

from .executor import BatchJob, BatchResult


@dataclass
class WindowJob:
    """A window re-solve request and how its factors map back to the graph."""

    job: BatchJob
    first_epoch: int  # oldest epoch whose factors are in the window
    graph_index: np.ndarray  # per job factor: its index in the estimator's graph (-1: anchor prior)
    robust: np.ndarray  # per job factor: GNC may reject it


@dataclass
class WindowVerdict:
    """Graph factor indices the window's GNC rejected and accepted (robust factors only)."""

    rejected: set[int]
    accepted: set[int]
    weights: dict[int, float]  # graph index -> GNC weight [0, 1]


def window_job(
    factors: Iterable[tuple[int, gtsam.NonlinearFactor, bool]],
    keys: set[int],
    value_of: Callable[[int], float | np.ndarray],
    anchor: Iterable[tuple[int, float | np.ndarray, np.ndarray]],
    last_epoch: int,
    first_epoch: int,
    inlier_probability: float,
    max_iterations: int,
    gnc_step: float = 1.4,
) -> WindowJob:
    """The GNC job over ``factors`` (graph index, factor, robust) whose keys all lie in ``keys``.

    A robust factor is given as GNC should judge it: without its M-estimator (GNC brings its
    own loss) and at its own sigma. Factors that reach other keys (a loop closure to an
    older epoch) are left out. ``value_of(key)``: the initial value of a key (ECEF position
    [m] / velocity [m/s] as a 3-vector, clock bias [s], drift [m/s], barometer bias [m]);
    ``anchor``: (key, value, covariance) priors on the keys of the epoch before the window
    (what the older epochs know of them).
    """
    g = gtsam.NonlinearFactorGraph()
    index: list[int] = []
    rob: list[bool] = []
    for i, f, is_robust in factors:
        if not all(k in keys for k in f.keys()):  # noqa: SIM118 (a gtsam factor)
            continue
        g.add(f)
        index.append(i)
        rob.append(is_robust)
    for key, value, cov in anchor:
        if np.ndim(value) == 0:
            g.add(F.prior_scalar(key, float(value), float(np.sqrt(np.asarray(cov).ravel()[0]))))
        else:
            g.add(F.prior_point3(key, np.asarray(value, float), np.asarray(cov, float)))
        index.append(-1)
        rob.append(False)
    values = gtsam.Values()
    for key in keys:
        v = value_of(key)
        if np.ndim(v) == 0:
            values.insert(key, float(v))
        else:
            values.insert(key, np.asarray(v, float))
    robust_idx = [j for j, r in enumerate(rob) if r]
    job = BatchJob(
        graph=g,
        initial=values,
        last_epoch=last_epoch,
        solver="gnc",
        gnc_inlier_probability=inlier_probability,
        max_iterations=max_iterations,
        robust_factor_indices=robust_idx,
        gnc_step=gnc_step,
    )
    return WindowJob(job, first_epoch, np.asarray(index, int), np.asarray(rob, bool))


def verdict(wj: WindowJob, result: BatchResult) -> WindowVerdict:
    """The GNC weights of ``result`` (a solve of ``wj.job``) as graph indices: weight < 0.5
    rejected, else accepted."""
    if result.weights is None:
        raise ValueError("a window re-solve must be a GNC solve (no weights in its result)")
    w = np.asarray(result.weights, float)
    rejected, accepted, weights = set(), set(), {}
    for j in np.flatnonzero(wj.robust):
        gi = int(wj.graph_index[j])
        weights[gi] = float(w[j])
        (rejected if w[j] < 0.5 else accepted).add(gi)
    return WindowVerdict(rejected, accepted, weights)


def collapsed(epochs_pr_idx: Iterable[list[int]], v: WindowVerdict, min_inliers: int) -> list[int]:
    """Positions (in ``epochs_pr_idx``) of the window epochs with at least ``2 * min_inliers``
    judged pseudoranges of which GNC kept fewer than ``min_inliers``: a window that traded a
    whole epoch's ranges for a bent track (see ``FactorGraphEstimator.collapsed_epochs``)."""
    out = []
    for pos, idx in enumerate(epochs_pr_idx):
        judged = [i for i in idx if i in v.weights]
        if (
            len(judged) >= 2 * min_inliers
            and sum(v.weights[i] >= 0.5 for i in judged) < min_inliers
        ):
            out.append(pos)
    return out

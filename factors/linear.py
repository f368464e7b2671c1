"""Linear factors on vector-space keys (Point3, double) in a ``LinearContainerFactor``.

A linear model (constant velocity, the clock, the map error's Gauss-Markov step) is exact as a
whitened ``JacobianFactor``; the container makes it a nonlinear factor that GTSAM can clone
(``GncLMOptimizer`` clones every factor) and serialise.
"""

from __future__ import annotations

import gtsam
import numpy as np

from .keys import is_point3


def zero_mean_linear(
    keys: list[int],
    blocks: list[np.ndarray],
    cov: np.ndarray,
    dims: list[int],
    linearization: gtsam.Values | None,
) -> gtsam.LinearContainerFactor:
    """The zero-mean linear factor sum_i A_i x_i ~ N(0, cov) on vector-space keys.

    The container evaluates W A (x - x0) - r at its linearisation point x0; with r = -W A x0
    that is exactly W A x, whatever x0 is. x0 is taken from ``linearization`` when given
    (inserting scalars into a fresh ``Values`` costs ~30 us each through pybind), else zero.
    Up to three keys it is a whitened ``JacobianFactor``; with more (GTSAM's Python API has
    no n-ary Jacobian constructor) the same information is summed into a ``HessianFactor``.
    """
    return linear_measurement(keys, blocks, np.zeros(cov.shape[0]), cov, dims, linearization)


def linear_measurement(
    keys: list[int],
    blocks: list[np.ndarray],
    z: np.ndarray,
    cov: np.ndarray,
    dims: list[int],
    linearization: gtsam.Values | None,
) -> gtsam.LinearContainerFactor:
    """The linear measurement sum_i A_i x_i = z + N(0, cov) on vector-space keys, exact at any
    linearisation point (``zero_mean_linear`` with a mean ``z``): the container's error
    W A (x - x0) - r with r = W z - W A x0 is W (A x - z)."""
    w = np.linalg.inv(np.linalg.cholesky(cov))  # w @ cov @ w.T = I
    wa = [w @ a for a in blocks]
    rhs = w @ np.asarray(z, float)
    if linearization is None:
        lin = gtsam.Values()
        for k, d in zip(keys, dims):
            lin.insert(k, 0.0 if d == 1 else np.zeros(d))
    else:
        lin = linearization
        x0 = [
            np.atleast_1d(lin.atDouble(k) if d == 1 else lin.atPoint3(k))
            for k, d in zip(keys, dims)
        ]
        rhs = rhs - sum(a @ x for a, x in zip(wa, x0))
    return _container(keys, wa, rhs, lin)


def marginal_prior(
    keys: list[int], mean: gtsam.Values, cov: np.ndarray
) -> gtsam.LinearContainerFactor:
    """A joint Gaussian prior x ~ N(mean, cov) on vector-space keys (Point3 or double).

    ``cov``: the joint covariance over ``keys`` stacked in order (3 rows per Point3, 1 per
    double; the keys' own units: m, m/s, s), e.g. a marginal of the keys where older epochs were
    cut off (``FactorGraphEstimator``'s bounded iSAM2). The error is W (x - mean) with
    W cov W' = I, exact for vector spaces; ``mean`` is the linearisation point. The covariance
    is scaled to unit diagonal before its Cholesky factor is taken, so clock biases in seconds
    beside positions in metres lose no precision.
    """
    cov = np.asarray(cov, float)
    dims = [3 if is_point3(k) else 1 for k in keys]
    if cov.shape != (sum(dims), sum(dims)):
        raise ValueError(f"covariance is {cov.shape}, the keys need {sum(dims)} rows")
    s = 1.0 / np.sqrt(np.diag(cov))
    w = np.linalg.inv(np.linalg.cholesky(s[:, None] * cov * s[None, :])) * s[None, :]
    wa, col = [], 0
    for d in dims:
        wa.append(w[:, col : col + d])
        col += d
    lin = gtsam.Values()
    for k, d in zip(keys, dims):
        lin.insert(k, mean.atPoint3(k) if d == 3 else mean.atDouble(k))
    return _container(keys, wa, np.zeros(cov.shape[0]), lin)


def _container(
    keys: list[int], wa: list[np.ndarray], rhs: np.ndarray, lin: gtsam.Values
) -> gtsam.LinearContainerFactor:
    """The linear factor ||sum_i wa_i dx_i - rhs||^2 (whitened) at linearisation point ``lin``,
    in a ``LinearContainerFactor``: a ``JacobianFactor`` up to three keys, else the same
    information summed into a ``HessianFactor`` (GTSAM's Python API has no n-ary Jacobian)."""
    unit = gtsam.noiseModel.Unit.Create(rhs.shape[0])
    if len(keys) == 1:
        gf = gtsam.JacobianFactor(keys[0], wa[0], rhs, unit)
    elif len(keys) == 2:
        gf = gtsam.JacobianFactor(keys[0], wa[0], keys[1], wa[1], rhs, unit)
    elif len(keys) == 3:
        gf = gtsam.JacobianFactor(keys[0], wa[0], keys[1], wa[1], keys[2], wa[2], rhs, unit)
    else:
        pieces = gtsam.GaussianFactorGraph()
        for i, (ki, ai) in enumerate(zip(keys, wa)):
            f = float(rhs @ rhs) if i == 0 else 0.0
            pieces.add(gtsam.HessianFactor(ki, ai.T @ ai, ai.T @ rhs, f))
            for kj, aj in zip(keys[i + 1 :], wa[i + 1 :]):
                zi, zj = np.zeros((ai.shape[1],) * 2), np.zeros((aj.shape[1],) * 2)
                pieces.add(
                    gtsam.HessianFactor(
                        ki, kj, zi, ai.T @ aj, np.zeros(ai.shape[1]), zj, np.zeros(aj.shape[1]), 0.0
                    )
                )
        gf = gtsam.HessianFactor(pieces)
    return gtsam.LinearContainerFactor(gf, lin)

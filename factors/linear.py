"""Linear factors on vector-space keys (Point3, double) in a ``LinearContainerFactor``.

A linear model (constant velocity, the clock, the map error's Gauss-Markov step) is exact as a
whitened ``JacobianFactor``; the container makes it a nonlinear factor that GTSAM can clone
(``GncLMOptimizer`` clones every factor) and serialise.
"""

from __future__ import annotations

import gtsam
import numpy as np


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
    w = np.linalg.inv(np.linalg.cholesky(cov))  # w @ cov @ w.T = I
    wa = [w @ a for a in blocks]
    if linearization is None:
        lin = gtsam.Values()
        for k, d in zip(keys, dims):
            lin.insert(k, 0.0 if d == 1 else np.zeros(d))
        rhs = np.zeros(cov.shape[0])
    else:
        lin = linearization
        x0 = [
            np.atleast_1d(lin.atDouble(k) if d == 1 else lin.atPoint3(k))
            for k, d in zip(keys, dims)
        ]
        rhs = -sum(a @ x for a, x in zip(wa, x0))
    unit = gtsam.noiseModel.Unit.Create(cov.shape[0])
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

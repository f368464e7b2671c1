"""Priors and position-type factors: state priors, map-match positions, odometry, loop closures."""

from __future__ import annotations

import gtsam
import numpy as np

from .robust import RobustKind, robust


def prior_point3(key: int, value: np.ndarray, cov: np.ndarray) -> gtsam.PriorFactorPoint3:
    """Prior on a Point3 key (ECEF position [m] or velocity [m/s]) with a 3x3 covariance."""
    return gtsam.PriorFactorPoint3(
        key, np.asarray(value, float), gtsam.noiseModel.Gaussian.Covariance(np.asarray(cov, float))
    )


def prior_scalar(key: int, value: float, sigma: float) -> gtsam.PriorFactorDouble:
    """Prior on a scalar key (clock bias [s] or clock drift [m/s]) with its 1-sigma."""
    return gtsam.PriorFactorDouble(
        key, float(value), gtsam.noiseModel.Isotropic.Sigma(1, float(sigma))
    )


def scalar_walk(key0: int, key1: int, sigma: float) -> gtsam.BetweenFactorDouble:
    """``x1 - x0 ~ N(0, sigma^2)`` on two scalar keys: a random walk over one step (in the keys'
    own unit)."""
    return gtsam.BetweenFactorDouble(
        key0, key1, 0.0, gtsam.noiseModel.Isotropic.Sigma(1, float(sigma))
    )


def position(
    key: int, value: np.ndarray, cov: np.ndarray, kernel: RobustKind = "none", kernel_k: float = 3.0
) -> gtsam.PriorFactorPoint3:
    """A measured ECEF position [m] of X(k) with a 3x3 covariance [m^2] (LiDAR map matching,
    the paper's eq. 16), optionally under a robust kernel (a wrong match is an outlier)."""
    noise = robust(kernel, gtsam.noiseModel.Gaussian.Covariance(np.asarray(cov, float)), kernel_k)
    return gtsam.PriorFactorPoint3(key, np.asarray(value, float), noise)


def between_point3(
    k0: int,
    k1: int,
    delta: np.ndarray,
    cov: np.ndarray,
    kernel: RobustKind = "none",
    kernel_k: float = 1.345,
) -> gtsam.BetweenFactorPoint3:
    """x1 - x0 = delta (ECEF [m]): odometry rotated to ECEF, or a loop closure."""
    noise = robust(kernel, gtsam.noiseModel.Gaussian.Covariance(np.asarray(cov, float)), kernel_k)
    return gtsam.BetweenFactorPoint3(k0, k1, np.asarray(delta, float), noise)

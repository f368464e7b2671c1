"""The building map's error as a state: map-matched positions and the map correction's model.

A building map's footprints are off by their survey error (0.5-1 m per building in a city
model), and every map match against the same buildings shares that error. Taken as independent
position measurements (the paper's eq. 16), N matches past one facade average the map's error
down by sqrt(N) that is not there, and pull the track onto the map. Here the match measures the
position minus the map correction ``M(k)`` (true ECEF position minus the map's), and the
correction is a first-order Gauss-Markov process along the path (correlation length ``L``,
variance ``cov``): it is known only to the map's accuracy a priori, GNSS can learn it where the
sky is open, and it carries that knowledge past the building.
"""

from __future__ import annotations

import math

import gtsam
import numpy as np

from .linear import zero_mean_linear
from .priors import between_point3, prior_point3
from .robust import RobustKind


def map_position(
    correction_key: int,
    position_key: int,
    value: np.ndarray,
    cov: np.ndarray,
    kernel: RobustKind = "none",
    kernel_k: float = 3.0,
) -> gtsam.BetweenFactorPoint3:
    """A map-matched ECEF position [m] with its 3x3 covariance [m^2]: X(k) - M(k) = value, where
    M(k) is the map correction (true minus map position, ECEF [m]); a ``BetweenFactorPoint3``."""
    return between_point3(correction_key, position_key, value, cov, kernel, kernel_k)


def map_correction_prior(key: int, cov: np.ndarray) -> gtsam.PriorFactorPoint3:
    """The map's a-priori accuracy: M = 0 with the 3x3 ECEF covariance ``cov`` [m^2]."""
    return prior_point3(key, np.zeros(3), cov)


def map_correction_step(
    key0: int,
    key1: int,
    distance_m: float,
    length_m: float,
    cov: np.ndarray,
    linearization: gtsam.Values | None = None,
) -> gtsam.LinearContainerFactor:
    """Gauss-Markov step of the map correction over ``distance_m`` [m] of path (horizontal):
    M1 - a M0 ~ N(0, (1 - a^2) cov) with a = exp(-distance / length_m); ``cov`` [m^2, ECEF] is
    the process's stationary covariance. Exact and linear (``zero_mean_linear``); a step of no
    distance keeps a floor of 1e-6 of the variance, so the factor stays well conditioned."""
    a = math.exp(-max(float(distance_m), 0.0) / float(length_m))
    share = max(1.0 - a * a, 1e-6)
    eye = np.eye(3)
    return zero_mean_linear(
        [key0, key1], [-a * eye, eye], share * np.asarray(cov, float), [3, 3], linearization
    )

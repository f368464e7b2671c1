"""An odometry step whose heading is a state: X(k1) - X(k0) = d + Y(k0) * lever.

A LiDAR odometry step is turned to ENU with a heading (the paper's eq. 10). Where that heading
is itself an estimate learnt online (the odometry's yaw aligned to GNSS, a compass's learnt
bias), its error is one angle shared by every step until that estimate improves, so the steps'
errors add up along the path: a 1 degree error over 500 m of driving is 9 m across it. Taken as
white noise per step, that error leaves the graph believing the odometry; as a state ``Y`` (a
random walk, ``priors.scalar_walk``, the barometer bias's model too), the ranges correct the
heading where the path's shape shows it.

The step turned by a small angle ``y`` about Up is ``d + y * (up x d) + O(y^2 |d|)``; for the
few degrees an aligned heading is off (``y`` < 0.05 rad) the remainder is below 1.3 mm per
metre of step, far under the step's own sigma, so the factor is linear in (X(k0), X(k1), Y(k0))
and exact as a whitened ``JacobianFactor`` in a ``LinearContainerFactor`` (clonable for GNC,
serialisable for the worker process). Units: ECEF metres, radians.
"""

from __future__ import annotations

import gtsam
import numpy as np

from .linear import linear_measurement
from .priors import scalar_walk


def heading_lever(step_ecef_m: np.ndarray, up_ecef: np.ndarray) -> np.ndarray:
    """d(step)/d(heading) [m/rad, ECEF]: the step turned 90 degrees CCW about ``up_ecef`` (a unit
    vector), horizontal part only (``up x step``)."""
    up = np.asarray(up_ecef, float)
    return np.cross(up / np.linalg.norm(up), np.asarray(step_ecef_m, float))


def step_with_heading(
    key0: int,
    key1: int,
    heading_key: int,
    step_ecef_m: np.ndarray,
    cov_ecef_m2: np.ndarray,
    lever_ecef_m: np.ndarray,
    linearization: gtsam.Values | None = None,
) -> gtsam.LinearContainerFactor:
    """The odometry step X(key1) - X(key0) = step + Y(heading_key) * lever, N(0, cov).

    ``step_ecef_m`` [m] and ``cov_ecef_m2`` [m^2]: the step turned with the heading as given
    and its covariance; ``lever_ecef_m`` [m/rad]: ``heading_lever`` of the step. The heading
    key holds the correction [rad, CCW about Up]. ``linearization`` (values of the three keys)
    only anchors the container; any point gives the same factor."""
    eye = np.eye(3)
    lever = np.asarray(lever_ecef_m, float).reshape(3, 1)
    return linear_measurement(
        [key0, key1, heading_key],
        [-eye, eye, -lever],
        np.asarray(step_ecef_m, float),
        np.asarray(cov_ecef_m2, float),
        [3, 3, 1],
        linearization,
    )


def heading_walk(key0: int, key1: int, sigma_rad: float) -> gtsam.BetweenFactorDouble:
    """``y1 - y0 ~ N(0, sigma_rad^2)`` [rad]: the heading correction's random walk over one step."""
    return scalar_walk(key0, key1, sigma_rad)

"""GTSAM factor builders for urbannav-gtsam: native factors only, gtsam + numpy only.

Every builder takes plain arrays (ECEF metres, seconds, m/s) and returns a native GTSAM factor;
nothing here knows of datasets, configs or the CLI.
"""

from .gnss import doppler, pseudorange
from .keys import B, D, V, X, describe
from .motion import clock, constant_velocity, wnoa_covariance
from .priors import between_point3, position, prior_point3, prior_scalar
from .robust import m_estimator, robust, robust_weight

__all__ = [
    "B",
    "D",
    "V",
    "X",
    "between_point3",
    "clock",
    "constant_velocity",
    "describe",
    "doppler",
    "m_estimator",
    "position",
    "prior_point3",
    "prior_scalar",
    "pseudorange",
    "robust",
    "robust_weight",
    "wnoa_covariance",
]

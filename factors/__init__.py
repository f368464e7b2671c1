"""GTSAM factor builders for urbannav-gtsam: native factors only, gtsam + numpy only.

Every builder takes plain arrays (ECEF metres, seconds, m/s) and returns a native GTSAM factor;
nothing here knows of datasets, configs or the CLI.
"""

from .gnss import doppler, pseudorange
from .keys import B, D, V, X, describe
from .motion import clock, constant_velocity, wnoa_covariance
from .priors import between_point3, prior_point3, prior_scalar
from .robust import m_estimator, robust, robust_weight

__all__ = [
    "B", "D", "V", "X", "describe", "pseudorange", "doppler", "constant_velocity", "clock",
    "wnoa_covariance", "prior_point3", "prior_scalar", "between_point3", "robust", "robust_weight", "m_estimator",
]

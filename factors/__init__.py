"""GTSAM factor builders for urbannav-gtsam: native factors only, gtsam + numpy only.

Every builder takes plain arrays (ECEF metres, seconds, m/s) and returns a native GTSAM factor;
nothing here knows of datasets, configs or the CLI.
"""

from .gnss import doppler, pseudorange
from .keys import B, D, H, M, V, X, Y, describe, is_point3
from .linear import marginal_prior
from .map_error import map_correction_prior, map_correction_step, map_position
from .motion import clock, constant_velocity, wnoa_covariance
from .odometry import heading_lever, heading_walk, step_with_heading
from .priors import between_point3, position, prior_point3, prior_scalar
from .robust import m_estimator, robust, robust_weight
from .vertical import (
    barometer_bias_walk,
    barometer_height,
    up_noise,
    vertical_velocity,
    vertical_velocity_change,
)

__all__ = [
    "B",
    "D",
    "H",
    "M",
    "V",
    "X",
    "Y",
    "barometer_bias_walk",
    "barometer_height",
    "between_point3",
    "clock",
    "constant_velocity",
    "describe",
    "doppler",
    "heading_lever",
    "heading_walk",
    "is_point3",
    "m_estimator",
    "map_correction_prior",
    "map_correction_step",
    "map_position",
    "marginal_prior",
    "position",
    "prior_point3",
    "prior_scalar",
    "pseudorange",
    "robust",
    "robust_weight",
    "step_with_heading",
    "up_noise",
    "vertical_velocity",
    "vertical_velocity_change",
    "wnoa_covariance",
]

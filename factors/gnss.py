"""Native GNSS factors: pseudorange and Doppler, built from plain arrays.

Conventions (those of ``gtsam.PseudorangeFactor`` / ``gtsam.DopplerFactor``):
pseudorange [m] = |sat - rx| + Sagnac + c * (dt_rx - dt_sat); the Sagnac term is inside the
factor, so never add it to the measurement. Receiver clock keys hold seconds. The measurement
passed here must already have iono, tropo and group delay removed.
"""

from __future__ import annotations

import gtsam
import numpy as np

from .robust import RobustKind, robust


def pseudorange(
    x_key: int,
    b_key: int,
    pseudorange_m: float,
    sat_pos_ecef_m: np.ndarray,
    sat_clock_s: float,
    sigma_m: float,
    kernel: RobustKind = "none",
    kernel_k: float = 1.345,
) -> gtsam.PseudorangeFactor:
    """One pseudorange factor on ECEF position ``x_key`` [m] and clock bias ``b_key`` [s]."""
    noise = robust(kernel, gtsam.noiseModel.Isotropic.Sigma(1, float(sigma_m)), kernel_k)
    return gtsam.PseudorangeFactor(
        x_key,
        b_key,
        float(pseudorange_m),
        np.asarray(sat_pos_ecef_m, float),
        float(sat_clock_s),
        noise,
    )


def doppler(
    v_key: int,
    b_prev_key: int,
    b_key: int,
    doppler_hz: float,
    wavelength_m: float,
    sat_pos_ecef_m: np.ndarray,
    sat_vel_ecef_mps: np.ndarray,
    rx_pos_ecef_m: np.ndarray,
    dt_s: float,
    sat_clock_drift_sps: float,
    sigma_mps: float,
    kernel: RobustKind = "none",
    kernel_k: float = 1.345,
) -> gtsam.DopplerFactor:
    """One Doppler factor on velocity ``v_key`` [m/s] and the clock biases [s] at k-1 and k.

    The receiver clock drift is the bias change over ``dt_s``; the line of sight is taken at
    ``rx_pos_ecef_m`` (the current estimate), which is fixed inside the factor. Range rate is
    -wavelength * Doppler [m/s].
    """
    noise = robust(kernel, gtsam.noiseModel.Isotropic.Sigma(1, float(sigma_mps)), kernel_k)
    return gtsam.DopplerFactor(
        v_key,
        b_prev_key,
        b_key,
        float(doppler_hz),
        float(wavelength_m),
        np.asarray(sat_pos_ecef_m, float),
        np.asarray(sat_vel_ecef_mps, float),
        np.asarray(rx_pos_ecef_m, float),
        float(dt_s),
        float(sat_clock_drift_sps),
        noise,
    )

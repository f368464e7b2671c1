"""Pseudorange 1-sigma model (the paper's eq. 39 diagonal weight is 1/sigma^2).

Model (``cfg`` is a :class:`~urbannav_gtsam.gnss.config.GnssConfig`)::

    sigma^2 = sigma0^2 * f_el(el) * f_cn0(cn0)                                   [m^2]
    f_el(el)   = (1 + 1/sin^2(el)) / 2     -> 1 at zenith, 2.0 at 45 deg, 4.4 at 20 deg
    f_cn0(cn0) = 10^((cn0_ref - cn0) / cn0_scale)  if cn0 < cn0_ref, else 1

This is RTKLIB's ``a^2 + b^2/sin^2(el)`` form with a = b = sigma0/sqrt(2), times a
C/N0-dependent variance inflation (x10 per ``cn0_scale_db`` dB below ``cn0_ref_dbhz``).
``weighting`` selects which factors apply: "constant" (none), "elevation" (f_el), "cn0" (f_cn0),
"elevation_cn0" (both). Elevations are floored at 5 deg inside f_el so the sigma stays finite;
a NaN C/N0 means "unknown" and gives no C/N0 inflation; a NaN elevation gives a NaN sigma when
the elevation factor is used.
"""

from __future__ import annotations

import numpy as np

from urbannav_gtsam.gnss.config import GnssConfig

#: Elevation floor [rad] inside the elevation factor.
MIN_ELEVATION_RAD = np.deg2rad(5.0)


def elevation_factor(elevation_rad: np.ndarray) -> np.ndarray:
    """Variance factor (1 + 1/sin^2(el))/2 [-] for elevations [rad] (floored at 5 deg)."""
    el = np.asarray(elevation_rad, float)
    s = np.sin(np.maximum(el, MIN_ELEVATION_RAD))
    out = 0.5 * (1.0 + 1.0 / (s * s))
    return np.where(np.isnan(el), np.nan, out)


def cn0_factor(cn0_dbhz: np.ndarray, cn0_ref_dbhz: float, cn0_scale_db: float) -> np.ndarray:
    """Variance factor 10^((ref - cn0)/scale) below ``cn0_ref_dbhz`` [dB-Hz], else 1; NaN -> 1."""
    cn0 = np.asarray(cn0_dbhz, float)
    deficit = np.where(np.isnan(cn0), 0.0, np.maximum(cn0_ref_dbhz - cn0, 0.0))
    return np.power(10.0, deficit / cn0_scale_db)


def pseudorange_sigma(
    elevation_rad: np.ndarray, cn0_dbhz: np.ndarray, cfg: GnssConfig
) -> np.ndarray:
    """Per-satellite pseudorange 1-sigma [m] from elevation [rad] and C/N0 [dB-Hz].

    Vectorised over equal-length (or broadcastable) arrays; see the module docstring for the model.
    """
    el = np.asarray(elevation_rad, float)
    cn0 = np.asarray(cn0_dbhz, float)
    el, cn0 = np.broadcast_arrays(el, cn0)
    var = np.full(el.shape, cfg.sigma0_m**2)
    if cfg.weighting in ("elevation", "elevation_cn0"):
        var = var * elevation_factor(el)
    if cfg.weighting in ("cn0", "elevation_cn0"):
        var = var * cn0_factor(cn0, cfg.cn0_ref_dbhz, cfg.cn0_scale_db)
    return np.sqrt(var)

"""Vertical factors: a road vehicle's vertical velocity and a barometer's height (native only).

All take the local up direction ``up_ecef`` (unit (3,), ECEF) from the caller: the vertical
velocity is ``up . V`` [m/s] of the ECEF velocity V, the height along local up of a position X
is ``h_ref + up . (X - ref_ecef)`` [m] about a reference point near X (the epoch's predicted
position; the curvature left out is (horizontal offset)^2 / 2R: 1e-5 m at 10 m).

* :func:`vertical_velocity`: ``up . V(k) ~ N(0, sigma^2)``, a ``PriorFactorPoint3`` whose
  Gaussian information is ``1/sigma^2`` along up and ``1/horizontal_sigma^2`` across it;
* :func:`vertical_velocity_change`: ``up . (V(k1) - V(k0)) ~ N(0, sigma^2)``, the same as a
  ``BetweenFactorPoint3`` (slow grade changes);
* :func:`barometer_height`: ``h(X(k)) + b(k) = reading`` [m] with ``b`` the barometer bias [m]
  (reading minus height), a ``JacobianFactor`` in a ``LinearContainerFactor`` (exact: the model
  is linear on vector-space keys; clonable, so GNC can take it);
* :func:`barometer_bias_walk`: ``b(k1) - b(k0) ~ N(0, sigma^2)``, a ``BetweenFactorDouble``.
"""

from __future__ import annotations

import gtsam
import numpy as np

from .priors import scalar_walk


def _up_information(up_ecef: np.ndarray, sigma: float, horizontal_sigma: float) -> np.ndarray:
    u = np.asarray(up_ecef, float).reshape(3)
    u = u / np.linalg.norm(u)
    p = np.outer(u, u)
    return p / sigma**2 + (np.eye(3) - p) / horizontal_sigma**2


def up_noise(up_ecef: np.ndarray, sigma: float, horizontal_sigma: float = 1e3):
    """A 3-D Gaussian noise model with ``sigma`` along ``up_ecef`` and ``horizontal_sigma``
    (large: negligible information) across it."""
    return gtsam.noiseModel.Gaussian.Information(_up_information(up_ecef, sigma, horizontal_sigma))


def vertical_velocity(
    v_key: int, up_ecef: np.ndarray, sigma_mps: float, horizontal_sigma_mps: float = 1e3
) -> gtsam.PriorFactorPoint3:
    """The vertical velocity of ``v_key`` (ECEF velocity [m/s]) about zero, 1-sigma ``sigma_mps``."""
    return gtsam.PriorFactorPoint3(
        v_key, np.zeros(3), up_noise(up_ecef, sigma_mps, horizontal_sigma_mps)
    )


def vertical_velocity_change(
    v_key0: int,
    v_key1: int,
    up_ecef: np.ndarray,
    sigma_mps: float,
    horizontal_sigma_mps: float = 1e3,
) -> gtsam.BetweenFactorPoint3:
    """The change of the vertical velocity from ``v_key0`` to ``v_key1`` about zero, 1-sigma
    ``sigma_mps`` (for a random walk: its PSD times dt, square-rooted)."""
    return gtsam.BetweenFactorPoint3(
        v_key0, v_key1, np.zeros(3), up_noise(up_ecef, sigma_mps, horizontal_sigma_mps)
    )


def barometer_height(
    x_key: int,
    bias_key: int,
    up_ecef: np.ndarray,
    ref_ecef_m: np.ndarray,
    ref_height_m: float,
    reading_m: float,
    sigma_m: float,
    linearization: gtsam.Values | None = None,
) -> gtsam.LinearContainerFactor:
    """``h_ref + up . (X - ref) + b - reading ~ N(0, sigma_m^2)`` [m]: the barometer's pressure
    altitude ``reading_m`` is the height of X (ellipsoidal, along local up about ``ref_ecef_m`` of
    height ``ref_height_m``) plus the bias ``b`` of ``bias_key``. ``linearization``: current
    values of both keys (anchors the container; any point is exact, the model is linear)."""
    u = np.asarray(up_ecef, float).reshape(3)
    u = u / np.linalg.norm(u)
    ref = np.asarray(ref_ecef_m, float).reshape(3)
    c = float(reading_m) - float(ref_height_m) + float(u @ ref)  # u.X + b = c
    a_x = (u / sigma_m).reshape(1, 3)
    a_b = np.array([[1.0 / sigma_m]])
    if linearization is None:
        lin = gtsam.Values()
        lin.insert(x_key, ref)
        lin.insert(bias_key, c - float(u @ ref))
    else:
        lin = linearization
    x0, b0 = np.asarray(lin.atPoint3(x_key)), float(lin.atDouble(bias_key))
    rhs = np.array([(c - float(u @ x0) - b0) / sigma_m])  # A (x - x0) - rhs = (u.x + b - c)/sigma
    gf = gtsam.JacobianFactor(x_key, a_x, bias_key, a_b, rhs, gtsam.noiseModel.Unit.Create(1))
    return gtsam.LinearContainerFactor(gf, lin)


def barometer_bias_walk(
    bias_key0: int, bias_key1: int, sigma_m: float
) -> gtsam.BetweenFactorDouble:
    """``b1 - b0 ~ N(0, sigma_m^2)`` [m]: the barometer bias's random walk over one step."""
    return scalar_walk(bias_key0, bias_key1, sigma_m)

"""Process models: constant velocity for position/velocity, and the linear receiver clock model.

Both are linear, so besides the native ``WnoaMotionFactorPoint3`` they can be built as a
``JacobianFactor`` inside a ``LinearContainerFactor`` (needed under ``GncLMOptimizer``, which
clones every factor: the WNOA factor has no ``clone()``).
"""

from __future__ import annotations

import gtsam
import numpy as np

from .keys import D, V, X
from .linear import zero_mean_linear as _linear

SPEED_OF_LIGHT = 299792458.0


def wnoa_covariance(dt_s: float, accel_psd: np.ndarray) -> np.ndarray:
    """6x6 covariance of [position; velocity] of white-noise-on-acceleration over ``dt_s``.

    ``accel_psd`` is the per-axis acceleration power spectral density [m^2/s^3] (ECEF axes).
    """
    q = np.diag(np.asarray(accel_psd, float))
    return np.block([[q * dt_s**3 / 3.0, q * dt_s**2 / 2.0], [q * dt_s**2 / 2.0, q * dt_s]])


def constant_velocity(
    k0: int,
    k1: int,
    t0_s: float,
    t1_s: float,
    accel_psd: np.ndarray,
    linear: bool = False,
    linearization: gtsam.Values | None = None,
) -> gtsam.NonlinearFactor:
    """Constant-velocity factor between epochs k0 and k1 (times in seconds, any common origin).

    ``linear=False``: native ``WnoaMotionFactorPoint3``. ``linear=True``: the same model as a
    whitened linear factor in a ``LinearContainerFactor`` (clonable; exact, the model is linear).
    ``linearization`` (optional) holds current values of the four keys: the container is then
    anchored there, which is cheaper to build than a fresh zero point.
    """
    psd = np.asarray(accel_psd, float).reshape(3)
    if not linear:
        return gtsam.WnoaMotionFactorPoint3(
            gtsam.StateData(X(k0), V(k0), float(t0_s)),
            gtsam.StateData(X(k1), V(k1), float(t1_s)),
            psd,
        )
    dt = float(t1_s - t0_s)
    eye = np.eye(3)
    # residual = [x1 - x0 - dt v0 ; v1 - v0]
    a_x0 = np.vstack([-eye, np.zeros((3, 3))])
    a_v0 = np.vstack([-dt * eye, -eye])
    a_x1 = np.vstack([eye, np.zeros((3, 3))])
    a_v1 = np.vstack([np.zeros((3, 3)), eye])
    return _linear(
        [X(k0), V(k0), X(k1), V(k1)],
        [a_x0, a_v0, a_x1, a_v1],
        wnoa_covariance(dt, psd),
        [3, 3, 3, 3],
        linearization,
    )


def clock(
    b_keys: list[tuple[int, int]],
    k0: int,
    k1: int,
    dt_s: float,
    bias_psd_m2: float,
    drift_psd_m2: float,
    linearization: gtsam.Values | None = None,
) -> list[gtsam.LinearContainerFactor]:
    """Linear receiver-clock model between epochs k0 and k1, one factor per row.

    Per system bias b [s] and the shared drift d [m/s] (one oscillator):
      c*(b1 - b0) - dt*d0 ~ N(0, bias_psd*dt)  [m]   for each (b0_key, b1_key) in ``b_keys``
      d1 - d0 ~ N(0, drift_psd*dt)              [m/s]
    The receiver's clock-tag jumps are removed before (folded into the satellite clock term of
    the pseudorange factors), so the bias here is smooth. ``linearization`` as in
    :func:`constant_velocity`.
    """
    out = []
    sb = np.sqrt(bias_psd_m2 * dt_s)
    for kb0, kb1 in b_keys:
        out.append(
            _linear(
                [kb0, kb1, D(k0)],
                [np.array([[-SPEED_OF_LIGHT]]), np.array([[SPEED_OF_LIGHT]]), np.array([[-dt_s]])],
                np.array([[sb**2]]),
                [1, 1, 1],
                linearization,
            )
        )
    out.append(
        _linear(
            [D(k0), D(k1)],
            [np.array([[-1.0]]), np.array([[1.0]])],
            np.array([[drift_psd_m2 * dt_s]]),
            [1, 1],
            linearization,
        )
    )
    return out

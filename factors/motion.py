"""Process models: constant velocity for position/velocity, and the linear receiver clock model.

Both are linear, so besides the native ``WnoaMotionFactorPoint3`` they can be built as a
``JacobianFactor`` inside a ``LinearContainerFactor`` (needed under ``GncLMOptimizer``, which
clones every factor: the WNOA factor has no ``clone()``).
"""

from __future__ import annotations

import gtsam
import numpy as np

from .keys import D, V, X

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


def _linear(
    keys: list[int],
    blocks: list[np.ndarray],
    cov: np.ndarray,
    dims: list[int],
    linearization: gtsam.Values | None,
) -> gtsam.LinearContainerFactor:
    """The zero-mean linear factor sum_i A_i x_i ~ N(0, cov) on vector-space keys.

    The container evaluates W A (x - x0) - r at its linearisation point x0; with r = -W A x0
    that is exactly W A x, whatever x0 is. x0 is taken from ``linearization`` when given
    (inserting scalars into a fresh ``Values`` costs ~30 us each through pybind), else zero.
    Up to three keys it is a whitened ``JacobianFactor``; with more (GTSAM's Python API has
    no n-ary Jacobian constructor) the same information is summed into a ``HessianFactor``.
    """
    w = np.linalg.inv(np.linalg.cholesky(cov))  # w @ cov @ w.T = I
    wa = [w @ a for a in blocks]
    if linearization is None:
        lin = gtsam.Values()
        for k, d in zip(keys, dims):
            lin.insert(k, 0.0 if d == 1 else np.zeros(d))
        rhs = np.zeros(cov.shape[0])
    else:
        lin = linearization
        x0 = [
            np.atleast_1d(lin.atDouble(k) if d == 1 else lin.atPoint3(k))
            for k, d in zip(keys, dims)
        ]
        rhs = -sum(a @ x for a, x in zip(wa, x0))
    unit = gtsam.noiseModel.Unit.Create(cov.shape[0])
    if len(keys) == 1:
        gf = gtsam.JacobianFactor(keys[0], wa[0], rhs, unit)
    elif len(keys) == 2:
        gf = gtsam.JacobianFactor(keys[0], wa[0], keys[1], wa[1], rhs, unit)
    elif len(keys) == 3:
        gf = gtsam.JacobianFactor(keys[0], wa[0], keys[1], wa[1], keys[2], wa[2], rhs, unit)
    else:
        pieces = gtsam.GaussianFactorGraph()
        for i, (ki, ai) in enumerate(zip(keys, wa)):
            f = float(rhs @ rhs) if i == 0 else 0.0
            pieces.add(gtsam.HessianFactor(ki, ai.T @ ai, ai.T @ rhs, f))
            for kj, aj in zip(keys[i + 1 :], wa[i + 1 :]):
                zi, zj = np.zeros((ai.shape[1],) * 2), np.zeros((aj.shape[1],) * 2)
                pieces.add(
                    gtsam.HessianFactor(
                        ki, kj, zi, ai.T @ aj, np.zeros(ai.shape[1]), zj, np.zeros(aj.shape[1]), 0.0
                    )
                )
        gf = gtsam.HessianFactor(pieces)
    return gtsam.LinearContainerFactor(gf, lin)

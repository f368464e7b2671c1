"""Per-epoch integrity outputs: status, reason and the horizontal / vertical protection levels.

Status (``Estimate.status``) and reason (``Estimate.reason``, snake_case, empty when fine):

* ``fix``: the epoch's pseudoranges (at least 4) went into the estimate;
* ``coast``: no usable GNSS at the epoch, the state comes from odometry or the motion model:
  reasons ``no_gnss_odometry`` (a GNSS gap bridged by LiDAR odometry), ``no_gnss_motion_model``
  (bridged by the motion model alone, or no satellite left after the front-end) and
  ``few_satellites`` (1-3 pseudoranges: the motion model carries the rest of the state);
* ``failed``: the integrity gate refused the estimate (:mod:`urbannav_gtsam.integrity`); the
  reason is the gate's fault as a key (:data:`GATE_REASONS`). A failed estimate is not published
  (not scored, not in the TUM/KITTI/KML files); the CSV trajectories list it with its status.

Protection levels at an integrity risk ``P`` per epoch (``outputs.integrity_risk_per_epoch``),
from the estimate's position covariance, assuming the error is zero-mean Gaussian with that
covariance (the covariance is honest: no bias, no heavier tails; an NLOS bias the estimator did
not see is not covered)::

    VPL = K_V * sigma_U,      K_V = Phi^-1(1 - P / 2)       (two-sided normal: P=1e-7 -> 5.33)
    HPL = K_H * d_major,      K_H = sqrt(-2 ln P)           (P=1e-7 -> 5.68)
    d_major = sqrt((s_E^2 + s_N^2) / 2 + sqrt(((s_E^2 - s_N^2) / 2)^2 + s_EN^2))

``d_major`` is the 1-sigma semi-major axis of the horizontal error ellipse (with the E/N cross
term ``s_EN`` when the estimator gave the ENU covariance, ``Estimate.cov_enu_m2``; without it
the cross term is taken as 0 and ``d_major`` = max(s_E, s_N), which can understate the major
axis of a tilted ellipse by up to sqrt(2)). ``K_H`` bounds the radial error: a 2D Gaussian with
both axes at most ``d_major`` exceeds ``K d_major`` with probability at most exp(-K^2 / 2)
(the circular, Rayleigh case), so P(|e_H| > HPL) <= P. An epoch is *misleading* when its 2D
error exceeds HPL or its vertical error exceeds VPL (``metrics.misleading_stats``).
"""

from __future__ import annotations

import math
from statistics import NormalDist

import numpy as np

from .integrity import HEIGHT, RESIDUALS, SOLVER, SPEED_H, SPEED_V
from .records import Estimate

FIX, COAST, FAILED = "fix", "coast", "failed"
STATUSES = (FIX, COAST, FAILED)

#: The integrity gate's fault names -> the ``reason`` key of a failed epoch.
GATE_REASONS = {
    HEIGHT: "height_out_of_bounds",
    SPEED_H: "horizontal_speed_limit",
    SPEED_V: "vertical_speed_limit",
    RESIDUALS: "residuals_inconsistent",
    SOLVER: "solver_failed",
}
NO_GNSS_ODOMETRY, NO_GNSS_MOTION_MODEL, FEW_SATELLITES = (
    "no_gnss_odometry",
    "no_gnss_motion_model",
    "few_satellites",
)


def k_factors(risk_per_epoch: float) -> tuple[float, float]:
    """(K_H, K_V) for an integrity risk per epoch in (0, 1) (formulas in the module docstring)."""
    p = float(risk_per_epoch)
    if not 0.0 < p < 1.0:
        raise ValueError(f"integrity risk {p!r} not in (0, 1)")
    return math.sqrt(-2.0 * math.log(p)), NormalDist().inv_cdf(1.0 - p / 2.0)


def horizontal_major_sigma_m(est: Estimate) -> float:
    """1-sigma semi-major axis [m] of the horizontal error ellipse of ``est`` (NaN if unknown)."""
    cov = est.cov_enu_m2
    if cov is not None:
        c = np.asarray(cov, float).reshape(3, 3)
        ee, nn, en = c[0, 0], c[1, 1], c[0, 1]
    else:
        s = np.asarray(est.sigma_enu_m, float).reshape(3)
        ee, nn, en = s[0] ** 2, s[1] ** 2, 0.0
    if not (np.isfinite(ee) and np.isfinite(nn) and np.isfinite(en)):
        return float("nan")
    half = 0.5 * (ee + nn)
    return float(math.sqrt(max(half + math.sqrt((0.5 * (ee - nn)) ** 2 + en**2), 0.0)))


def protection_levels(est: Estimate, k: tuple[float, float]) -> tuple[float, float]:
    """(HPL, VPL) [m] of ``est`` with the K factors ``k`` = (K_H, K_V); NaN without a sigma."""
    if est.cov_enu_m2 is not None:
        su = math.sqrt(max(float(np.asarray(est.cov_enu_m2, float).reshape(3, 3)[2, 2]), 0.0))
    else:
        su = float(np.asarray(est.sigma_enu_m, float).reshape(3)[2])
    return k[0] * horizontal_major_sigma_m(est), k[1] * su


def label(est: Estimate, k: tuple[float, float], *, coast_reason: str | None = None) -> Estimate:
    """Set ``est``'s status, reason and protection levels (in place; returns it): ``coast`` with
    ``coast_reason`` when given, else by its satellite count (0: ``no_gnss_motion_model``, 1-3:
    ``few_satellites``), else ``fix``."""
    if coast_reason is not None:
        est.status, est.reason = COAST, coast_reason
    elif est.n_sats <= 0:
        est.status, est.reason = COAST, NO_GNSS_MOTION_MODEL
    elif est.n_sats < 4:
        est.status, est.reason = COAST, FEW_SATELLITES
    else:
        est.status, est.reason = FIX, ""
    est.hpl_m, est.vpl_m = protection_levels(est, k)
    return est


def refused(est: Estimate, fault: str, k: tuple[float, float]) -> Estimate:
    """A copy of ``est`` marked ``failed`` with the gate's ``fault`` as its reason key."""
    from dataclasses import replace

    out = replace(est)
    out.status = FAILED
    out.reason = GATE_REASONS.get(fault, "integrity_failed")
    out.hpl_m, out.vpl_m = protection_levels(out, k)
    return out

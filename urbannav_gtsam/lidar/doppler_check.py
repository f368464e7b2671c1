"""An odometry step's covariance made consistent with the GNSS Doppler velocity (covariance matching).

KISS-ICP reports each step with a sigma of centimetres, but along a self-similar corridor (a
covered alley, a canyon of plain facades) it can under- or over-read the motion by half, for
tens of seconds, while its information matrix still looks sound. A step that the graph trusts
ten times more than the Doppler then drags the estimate along with it (on the default scenario:
a slide of 80 m at 2 m/s with 8-12 satellites in view).

The Doppler velocity is an independent measurement of the same motion. Over a step of ``dt``
seconds, the odometry's mean velocity minus the Doppler velocity is an innovation whose
covariance both sensors claim: ``S = C_odo / dt^2 + C_dop``. Where the innovation is larger than
3 sigma of ``S`` along its own direction, the odometry's variance along that direction grows by
the excess (innovation-based covariance matching, as in adaptive Kalman filtering). Nothing is
dropped and nothing flips at a threshold: the covariance is a continuous function of the
measurements, and the graph still weighs both sensors. Where there is no Doppler (a GNSS gap),
the step keeps its nominal covariance once the memory of the last disagreement has faded.

ICP's errors persist with the scene (the corridor goes on after the sky closes), so the
unexplained variance rate is remembered and fades with a time constant (``memory_s``): a step
just after a disagreement, checked against a thinner Doppler fix or none, is still widened.

The Doppler fix's own covariance is scaled by its a-posteriori variance of unit weight when its
residuals are larger than their sigmas claim (an NLOS Doppler tail), so one bad satellite makes
the Doppler side weaker rather than the odometry.

Frames: local ENU [m], [m/s]; only the horizontal is compared (the vertical has its own sigma).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class DopplerVelocity:
    """A Doppler velocity fix in local ENU: ``vel_enu_mps`` (3,) [m/s], ``cov_enu`` (3,3) [m^2/s^2]."""

    vel_enu_mps: np.ndarray
    cov_enu: np.ndarray


def doppler_velocity_enu(
    vel_ecef_mps: np.ndarray,
    cov_ecef: np.ndarray,
    residuals_mps: np.ndarray,
    sigmas_mps: np.ndarray,
    rotation_ecef_to_enu: np.ndarray,
) -> DopplerVelocity | None:
    """A WLS Doppler velocity (ECEF) in ENU, its covariance scaled up by the a-posteriori variance
    of unit weight when the residuals exceed their sigmas (with 4 range rates there is no
    redundancy and the covariance is taken as it is); None with fewer than 4."""
    res = np.asarray(residuals_mps, float)
    sig = np.asarray(sigmas_mps, float)
    dof = len(res) - 4
    if dof < 0 or len(sig) != len(res):
        return None
    variance_factor = max(1.0, float(np.sum((res / sig) ** 2)) / dof) if dof > 0 else 1.0
    r = np.asarray(rotation_ecef_to_enu, float)
    return DopplerVelocity(
        r @ np.asarray(vel_ecef_mps, float),
        variance_factor * (r @ np.asarray(cov_ecef, float) @ r.T),
    )


def doppler_velocity_at(
    prs, rx_ecef_m: np.ndarray, cauchy_k: float | None = None, min_satellites: int = 4
) -> DopplerVelocity | None:
    """The epoch's WLS Doppler velocity (``gnss.wls.wls_velocity`` on a ``PseudorangeSet``, with a
    Cauchy kernel of ``cauchy_k`` when given) at ``rx_ecef_m`` (ECEF [m]), in the ENU frame there,
    as :func:`doppler_velocity_enu` scales it; None with fewer than ``min_satellites`` range rates."""
    from urbannav_gtsam.geodesy import ecef_to_lla, enu_rotation
    from urbannav_gtsam.gnss.wls import wls_velocity

    fix = wls_velocity(prs, rx_ecef_m, cauchy_k=cauchy_k)
    if fix is None or fix.n_sats < min_satellites:
        return None
    lat, lon, _ = ecef_to_lla(np.asarray(rx_ecef_m, float))
    return doppler_velocity_enu(
        fix.vel_ecef_mps,
        fix.covariance,
        fix.residuals_mps,
        fix.sigmas_mps,
        enu_rotation(float(lat), float(lon)),
    )


def match_to_doppler(
    delta_enu_m: np.ndarray,
    cov_enu_m2: np.ndarray,
    dt_s: float,
    doppler: DopplerVelocity,
    sigmas: float = 3.0,
) -> tuple[np.ndarray, float]:
    """The step's ENU covariance [m^2], inflated along the horizontal innovation against the Doppler
    velocity by the part of the innovation that ``sigmas`` times its claimed sigma does not
    explain; and that extra sigma [m] (0 when the two agree within that band).

    ``delta_enu_m``: the step's translation [m] over ``dt_s`` [s]; ``cov_enu_m2``: its covariance.
    ``sigmas``: the band [sigmas] both sensors' claims may be off by before the odometry pays
    (3: an ordinary NLOS tail in the Doppler does not widen a good step).
    """
    cov = np.asarray(cov_enu_m2, float)
    if dt_s <= 0 or not np.all(np.isfinite(delta_enu_m)):
        return cov, 0.0
    innovation = np.asarray(delta_enu_m, float)[:2] / dt_s - doppler.vel_enu_mps[:2]  # [m/s]
    length = float(np.linalg.norm(innovation))
    if length == 0.0 or not np.isfinite(length):
        return cov, 0.0
    u = innovation / length
    claimed = float(u @ (cov[:2, :2] / dt_s**2 + doppler.cov_enu[:2, :2]) @ u)  # [m^2/s^2] along u
    excess = length**2 - sigmas**2 * claimed
    if excess <= 0.0:
        return cov, 0.0
    extra_m2 = excess * dt_s**2
    u3 = np.array([u[0], u[1], 0.0])
    return cov + extra_m2 * np.outer(u3, u3), float(np.sqrt(extra_m2))


class DopplerConsistency:
    """Covariance matching of successive odometry steps against the Doppler velocity, with memory.

    The unexplained variance rate [m^2/s^2] of the last disagreement, and its direction (ENU),
    fade as ``exp(-elapsed / memory_s)``; each step is widened along its own innovation by its own
    excess, and along the remembered direction by whatever of the faded rate that does not already
    cover. ``reset()`` forgets (a new pass, a new estimator)."""

    def __init__(self, memory_s: float, sigmas: float = 3.0) -> None:
        self.memory_s = float(memory_s)
        self.sigmas = float(sigmas)
        self.reset()

    def reset(self) -> None:
        self._rate_m2s2 = 0.0
        self._direction = np.zeros(3)
        self._t_s: float | None = None
        self.widened_steps = 0
        self.extra_sigma_m: list[float] = []

    def widen(
        self,
        t1_s: float,
        delta_enu_m: np.ndarray,
        cov_enu_m2: np.ndarray,
        dt_s: float,
        doppler: DopplerVelocity | None,
    ) -> np.ndarray:
        """The step's ENU covariance [m^2], widened (see module). ``t1_s``: the step's end [s], any
        monotonic time base; ``dt_s``: its length [s]."""
        cov = np.asarray(cov_enu_m2, float)
        faded = 0.0
        if self._t_s is not None and self.memory_s > 0:
            faded = self._rate_m2s2 * float(np.exp(-max(t1_s - self._t_s, 0.0) / self.memory_s))
        own, own_m = cov, 0.0
        if doppler is not None:
            own, own_m = match_to_doppler(delta_enu_m, cov, dt_s, doppler, self.sigmas)
        # the step's own disagreement always widens it along its own direction; the remembered
        # one adds along its direction whatever the step's own widening does not already give
        # there (a step that disagrees less, or in another direction, than the last one must not
        # be left with its nominal centimetres across its own disagreement)
        out, extra_m = own, own_m
        if faded > 0.0 and dt_s > 0:
            d = self._direction
            remainder = faded * dt_s**2 - float(d @ (own - cov) @ d)
            if remainder > 0.0:
                out = own + remainder * np.outer(d, d)
                extra_m = max(own_m, float(np.sqrt(faded) * dt_s))
        own_rate = own_m**2 / dt_s**2 if dt_s > 0 else 0.0
        if own_rate >= faded and own_m > 0.0:  # a fresh disagreement at least as large: remember it
            _, axes = np.linalg.eigh(own - cov)  # rank one: extra^2 u u^T
            self._rate_m2s2, self._direction, self._t_s = own_rate, axes[:, -1], t1_s
        if extra_m > 0.0:
            self.widened_steps += 1
            self.extra_sigma_m.append(extra_m)
        return out

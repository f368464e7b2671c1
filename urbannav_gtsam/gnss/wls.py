"""Per-epoch weighted least squares (WLS) single point positioning: baseline and first fix.

Measurement model (identical to the GTSAM pseudorange factor)::

    rho_i = |s_i - r| + OMEGA_E * (s_x * r_y - s_y * r_x) / c + b_sys(i) - c * dt_sat_i

with s_i the satellite ECEF position at transmit time [m], r the receiver ECEF position [m],
b_sys the receiver clock bias of satellite i's system [m] (one per system; the estimator divides
by c to get seconds), dt_sat the broadcast satellite clock [s], and rho_i the pseudorange with
iono, tropo and group delay already removed (``PseudorangeSet.pseudorange_m``).

Unknowns are 3 + (number of systems). A system with a single satellite is dropped from the
epoch: its clock absorbs that satellite's whole residual, so it adds no position information.
Weights are 1/sigma_i^2 (``PseudorangeSet.sigma_m``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from urbannav_gtsam.gnss.frontend import GnssFrontEnd
from urbannav_gtsam.records import (
    SPEED_OF_LIGHT,
    SYSTEMS,
    GnssEpoch,
    GpsTime,
    PseudorangeSet,
)

#: Earth rotation rate [rad/s] (WGS84), as in the pseudorange factor.
OMEGA_E = 7.2921151467e-5


@dataclass
class WlsSolution:
    """One epoch's WLS fix.

    pos_ecef_m (3,) [m]; clock_bias_m: system letter -> receiver clock bias [m] (c * dt_rx);
    covariance (3,3) ECEF position covariance [m^2] (from the weights, not scaled by the
    residuals); residuals_m: measured minus modelled pseudorange [m] per used satellite;
    sat_id: the used satellites (same order); n_sats; converged (|dx| < 1e-4 m reached).
    """

    time: GpsTime
    pos_ecef_m: np.ndarray
    clock_bias_m: dict[str, float]
    covariance: np.ndarray
    residuals_m: np.ndarray
    n_sats: int
    converged: bool
    sat_id: np.ndarray = field(default_factory=lambda: np.array([], dtype=str))
    n_iter: int = 0


@dataclass
class WlsVelocity:
    """Doppler velocity fix: vel_ecef_mps (3,) [m/s], clock_drift_mps [m/s] (c * d(dt_rx)/dt),
    covariance (3,3) [m^2/s^2], residuals_mps [m/s] per used satellite, n_sats, and sigmas_mps
    [m/s] per used satellite as weighted in the fit (the range-rate sigma over the square root of
    its robust weight; the plain sigma without a kernel)."""

    vel_ecef_mps: np.ndarray
    clock_drift_mps: float
    covariance: np.ndarray
    residuals_mps: np.ndarray
    n_sats: int
    sigmas_mps: np.ndarray | None = None


def predicted_pseudorange_m(
    rx_ecef_m: np.ndarray, sat_ecef_m: np.ndarray, clock_bias_m: np.ndarray, sat_clock_s: np.ndarray
) -> np.ndarray:
    """Model pseudorange [m]: |s - r| + Sagnac + b_rx [m] - c*dt_sat [s] (see module docstring)."""
    r = np.asarray(rx_ecef_m, float).reshape(3)
    s = np.asarray(sat_ecef_m, float).reshape(-1, 3)
    rng = np.linalg.norm(s - r, axis=1)
    sagnac = OMEGA_E * (s[:, 0] * r[1] - s[:, 1] * r[0]) / SPEED_OF_LIGHT
    return (
        rng
        + sagnac
        + np.asarray(clock_bias_m, float)
        - SPEED_OF_LIGHT * np.asarray(sat_clock_s, float)
    )


def _usable(prs: PseudorangeSet) -> np.ndarray:
    """Mask of satellites whose system has at least 2 satellites (and finite inputs)."""
    ok = np.isfinite(prs.pseudorange_m) & np.all(np.isfinite(prs.sat_pos_ecef_m), axis=1)
    ok &= np.isfinite(prs.sigma_m) & (prs.sigma_m > 0)
    for s in set(prs.system.tolist()):
        in_sys = ok & (prs.system == s)
        if in_sys.sum() < 2:
            ok &= prs.system != s
    return ok


def solve_wls(
    prs: PseudorangeSet, x0: np.ndarray | None = None, max_iter: int = 10
) -> WlsSolution | None:
    """Gauss-Newton WLS position [m ECEF] + per-system clock bias [m] from one epoch.

    ``x0``: initial ECEF position [m] (default: Earth centre). Returns None if fewer usable
    satellites than unknowns (3 + number of systems with >= 2 satellites) or a singular geometry.
    """
    ok = _usable(prs)
    systems = [s for s in SYSTEMS if np.any(ok & (prs.system == s))]
    nx = 3 + len(systems)
    if ok.sum() < nx or not systems:
        return None
    rho = prs.pseudorange_m[ok]
    sat = prs.sat_pos_ecef_m[ok]
    dts = prs.sat_clock_s[ok]
    w = 1.0 / prs.sigma_m[ok] ** 2
    sys_idx = np.array([systems.index(s) for s in prs.system[ok]])
    x = np.zeros(nx)
    if x0 is not None:
        x[:3] = np.asarray(x0, float).reshape(3)
    converged = False
    cov = np.full((nx, nx), np.nan)
    it = 0
    for it in range(1, max_iter + 1):  # noqa: B007 (reported after the loop)
        pred = predicted_pseudorange_m(x[:3], sat, x[3 + sys_idx], dts)
        v = rho - pred
        los = sat - x[:3]
        e = los / np.linalg.norm(los, axis=1)[:, None]
        H = np.zeros((len(rho), nx))
        H[:, :3] = -e
        H[:, 0] += -OMEGA_E * sat[:, 1] / SPEED_OF_LIGHT
        H[:, 1] += OMEGA_E * sat[:, 0] / SPEED_OF_LIGHT
        H[np.arange(len(rho)), 3 + sys_idx] = 1.0
        N = H.T @ (w[:, None] * H)
        try:
            cov = np.linalg.inv(N)
        except np.linalg.LinAlgError:
            return None
        if not np.all(np.isfinite(cov)):
            return None
        dx = cov @ (H.T @ (w * v))
        x += dx
        if np.linalg.norm(dx) < 1e-4:
            converged = True
            break
    pred = predicted_pseudorange_m(x[:3], sat, x[3 + sys_idx], dts)
    return WlsSolution(
        time=prs.time,
        pos_ecef_m=x[:3].copy(),
        clock_bias_m={s: float(x[3 + k]) for k, s in enumerate(systems)},
        covariance=cov[:3, :3].copy(),
        residuals_m=rho - pred,
        n_sats=int(ok.sum()),
        converged=converged,
        sat_id=prs.sat_id[ok],
        n_iter=it,
    )


def first_fix(
    epoch: GnssEpoch,
    frontend: GnssFrontEnd,
    x0: np.ndarray | None = None,
    max_passes: int = 5,
    tol_m: float = 1e-3,
) -> WlsSolution | None:
    """WLS fix without a prior: solve, recompute corrections and masks at the solution, repeat.

    Pass 1 runs at ``x0`` (default the Earth centre, where the elevation mask passes every
    satellite and iono/tropo are zero, as in RTKLIB's first iteration); each later pass
    rebuilds the :class:`PseudorangeSet` at the previous solution, until the position changes by
    less than ``tol_m`` [m] or ``max_passes`` is reached. None if any pass has too few satellites.
    """
    pos = np.zeros(3) if x0 is None else np.asarray(x0, float).reshape(3)
    sol: WlsSolution | None = None
    for _ in range(max_passes):
        prs = frontend.measurements(epoch, pos)
        if prs is None:
            return None
        new = solve_wls(prs, x0=pos if np.linalg.norm(pos) > 0 else None)
        if new is None:
            return None
        step = np.linalg.norm(new.pos_ecef_m - pos)
        sol, pos = new, new.pos_ecef_m
        if step < tol_m:
            break
    return sol


def wls_velocity(
    prs: PseudorangeSet, rx_ecef_m: np.ndarray, cauchy_k: float | None = None, iterations: int = 8
) -> WlsVelocity | None:
    """Receiver velocity [m/s ECEF] and clock drift [m/s] from Doppler at a known position [m].

    Range rate = -lambda * D [m/s] = e.(v_sat - v_rx) + Sagnac rate + drift_rx - c*drift_sat,
    with e the unit vector receiver -> satellite (RTKLIB ``estvel`` model). One clock drift for
    all systems (same oscillator). Satellites with NaN Doppler are skipped; None if < 4 remain.
    With ``cauchy_k`` [sigmas], iteratively reweighted by the Cauchy kernel (an NLOS range rate
    is down-weighted, as the graph's Doppler factors are); the covariance is that of the final
    weights.
    """
    ok = np.isfinite(prs.doppler_hz) & np.isfinite(prs.doppler_sigma_mps)
    if ok.sum() < 4:
        return None
    r = np.asarray(rx_ecef_m, float).reshape(3)
    s, vs = prs.sat_pos_ecef_m[ok], prs.sat_vel_ecef_mps[ok]
    los = s - r
    e = los / np.linalg.norm(los, axis=1)[:, None]
    meas = -prs.wavelength_m[ok] * prs.doppler_hz[ok]
    sag_rate = OMEGA_E / SPEED_OF_LIGHT * (vs[:, 0] * r[1] - vs[:, 1] * r[0])
    base = np.sum(e * vs, axis=1) + sag_rate - SPEED_OF_LIGHT * prs.sat_clock_drift_sps[ok]
    H = np.zeros((int(ok.sum()), 4))
    H[:, :3] = -e
    H[:, 0] += -OMEGA_E / SPEED_OF_LIGHT * s[:, 1]
    H[:, 1] += OMEGA_E / SPEED_OF_LIGHT * s[:, 0]
    H[:, 3] = 1.0
    sigma = prs.doppler_sigma_mps[ok]
    robust = np.ones(len(sigma))
    for _ in range(max(1, iterations) if cauchy_k is not None else 1):
        w = robust / sigma**2
        N = H.T @ (w[:, None] * H)
        try:
            cov = np.linalg.inv(N)
        except np.linalg.LinAlgError:
            return None
        x = cov @ (H.T @ (w * (meas - base)))
        if cauchy_k is not None:
            robust = 1.0 / (1.0 + ((meas - base - H @ x) / (cauchy_k * sigma)) ** 2)
    return WlsVelocity(
        vel_ecef_mps=x[:3],
        clock_drift_mps=float(x[3]),
        covariance=cov[:3, :3],
        residuals_mps=meas - base - H @ x,
        n_sats=int(ok.sum()),
        sigmas_mps=sigma / np.sqrt(w * sigma**2),
    )

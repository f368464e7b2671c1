"""Per-epoch consistency check of the pseudoranges before they enter the graph (RAIM/FDE).

At each epoch the estimator has a prediction of the receiver position (constant velocity or
LiDAR odometry from the previous state) with its 3x3 ECEF covariance [m^2]. The check solves one
weighted least-squares step for a position correction ``dx`` [m] and one free clock offset per
GNSS system [m] from the pseudorange residuals at the prediction, with the prediction as a prior
on ``dx``::

    r_i  = rho_i - |s_i - x| - sagnac_i + c * dt_sat_i            (clock folded into the offsets)
    r_i  = -u_i . dx + b_sys(i) + e_i,      e_i ~ N(0, sigma_i^2)
    0    = dx + e_p,                         e_p ~ N(0, P_pred)

Test statistic: ``T = sum (v_i / sigma_i)^2 + dx' P_pred^-1 dx`` with ``n - n_sys`` degrees of
freedom (the prior rows add 3 observations and 3 unknowns). While ``T`` exceeds the chi-square
quantile at ``1 - false_alarm_probability`` the pseudorange with the largest standardised
residual (``v_i / sqrt(S_ii)``, ``S`` the residual covariance) is excluded and the step solved
again (fault detection and exclusion, one at a time), as long as ``max_exclusions`` and
``min_redundancy`` allow. What is excluded here is a pseudorange that disagrees with the
prediction *and* the other satellites: an NLOS outlier, not the receiver's own motion.

The a-posteriori variance factor ``T / dof`` of what is kept says how well the sigma model
describes the epoch; :class:`VarianceFactorTracker` turns it into an online sigma scale.

numpy only; knows nothing of GTSAM or datasets (the constants are the package's own).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from statistics import NormalDist

import numpy as np

from ..records import SPEED_OF_LIGHT
from .wls import OMEGA_E


def chi2_quantile(p: float, dof: int) -> float:
    """Quantile of the chi-square distribution at probability ``p`` with ``dof`` degrees of
    freedom (Wilson-Hilferty; within 1 % of the exact value for dof >= 2 at p <= 0.9999)."""
    if dof <= 0:
        return math.inf
    z = NormalDist().inv_cdf(p)
    a = 2.0 / (9.0 * dof)
    return float(dof * max(1.0 - a + z * math.sqrt(a), 0.0) ** 3)


@dataclass
class ConsistencyResult:
    """Outcome of :func:`check_pseudoranges` for one epoch.

    ``excluded``: per pseudorange, True if the check excluded it. ``test_statistic`` and ``dof``
    after the exclusions (``dof`` 0: no redundancy, nothing tested); ``threshold`` the chi-square
    quantile of that ``dof``; ``variance_factor`` = test statistic / dof (NaN without dof);
    ``dx_m``: the position correction [m, ECEF] the check found with what it kept.
    """

    excluded: np.ndarray
    test_statistic: float
    dof: int
    threshold: float
    variance_factor: float
    dx_m: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @property
    def n_excluded(self) -> int:
        return int(np.count_nonzero(self.excluded))


def prefit_residuals_m(
    pseudorange_m: np.ndarray,
    sat_pos_ecef_m: np.ndarray,
    sat_clock_s: np.ndarray,
    rx_ecef_m: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Pseudorange minus geometric range (with Sagnac) plus c * satellite clock [m], and the unit
    line-of-sight vectors receiver -> satellite (N, 3), at the ECEF position ``rx_ecef_m`` [m].
    ``sat_clock_s`` is the satellite clock term of the factor (the receiver's time-tag offset
    already subtracted)."""
    sat = np.asarray(sat_pos_ecef_m, float).reshape(-1, 3)
    x = np.asarray(rx_ecef_m, float).reshape(3)
    los = sat - x
    geo = np.linalg.norm(los, axis=1)
    sagnac = OMEGA_E * (sat[:, 0] * x[1] - sat[:, 1] * x[0]) / SPEED_OF_LIGHT
    resid = (
        np.asarray(pseudorange_m, float)
        - geo
        - sagnac
        + SPEED_OF_LIGHT * np.asarray(sat_clock_s, float)
    )
    return resid, los / geo[:, None]


def _solve(
    resid: np.ndarray,
    u: np.ndarray,
    sigma: np.ndarray,
    sys_idx: np.ndarray,
    n_sys: int,
    prior_info: np.ndarray,
    keep: np.ndarray,
) -> tuple[float, int, np.ndarray, np.ndarray, np.ndarray]:
    """One WLS step on the kept rows: (T, dof, dx, residuals v of every row, standardised |w| of
    the kept rows, 0 elsewhere)."""
    n = resid.shape[0]
    h = np.zeros((n, 3 + n_sys))
    h[:, :3] = -u
    h[np.arange(n), 3 + sys_idx] = 1.0
    wts = np.where(keep, 1.0 / sigma**2, 0.0)
    # Systems without a kept pseudorange have no offset to estimate: pin them (tiny prior).
    seen = np.zeros(n_sys, bool)
    seen[np.unique(sys_idx[keep])] = True
    normal = h.T @ (h * wts[:, None])
    normal[:3, :3] += prior_info
    normal[3 + np.flatnonzero(~seen), 3 + np.flatnonzero(~seen)] += 1.0
    rhs = h.T @ (wts * resid)
    try:
        cov = np.linalg.inv(normal)
    except np.linalg.LinAlgError:
        cov = np.linalg.pinv(normal)
    sol = cov @ rhs
    v = resid - h @ sol
    dx = sol[:3]
    t_stat = float(np.sum(wts * v**2) + dx @ prior_info @ dx)
    dof = int(np.count_nonzero(keep)) - int(np.count_nonzero(seen))
    if not np.any(prior_info):
        dof -= 3
    # Residual variance of each kept row: sigma^2 - h cov h' (clipped away from zero).
    hv = np.einsum("ij,jk,ik->i", h, cov, h)
    s_ii = np.clip(sigma**2 - hv, 1e-3 * sigma**2, None)
    w = np.where(keep, np.abs(v) / np.sqrt(s_ii), 0.0)
    return t_stat, dof, dx, v, w


def check_pseudoranges(
    pseudorange_m: np.ndarray,
    sat_pos_ecef_m: np.ndarray,
    sat_clock_s: np.ndarray,
    sigma_m: np.ndarray,
    system: np.ndarray,
    rx_pred_ecef_m: np.ndarray,
    pos_cov_pred_m2: np.ndarray | None,
    false_alarm_probability: float = 1e-3,
    max_exclusions: int = 4,
    min_redundancy: int = 2,
    min_standardized_residual: float = 3.0,
) -> ConsistencyResult:
    """RAIM/FDE of one epoch's pseudoranges at the predicted position (see the module docstring).

    Arrays are per pseudorange: ``pseudorange_m`` [m] (corrected), ``sat_pos_ecef_m`` (N, 3) [m],
    ``sat_clock_s`` [s] (time-tag offset subtracted), ``sigma_m`` [m], ``system`` (letters).
    ``rx_pred_ecef_m`` [m]: the predicted receiver position; ``pos_cov_pred_m2``: its 3x3 ECEF
    covariance [m^2] (None or non-finite: no prior, a plain snapshot RAIM).
    A pseudorange is only excluded while the redundancy left after excluding it is at least
    ``min_redundancy`` and its standardised residual exceeds ``min_standardized_residual``.
    """
    rho = np.asarray(pseudorange_m, float)
    n = rho.shape[0]
    sigma = np.asarray(sigma_m, float).reshape(n)
    excluded = np.zeros(n, bool)
    if n == 0:
        return ConsistencyResult(excluded, 0.0, 0, math.inf, math.nan)
    resid, u = prefit_residuals_m(rho, sat_pos_ecef_m, sat_clock_s, rx_pred_ecef_m)
    systems = np.asarray(system).astype(str)
    names = sorted(set(systems.tolist()))
    sys_idx = np.array([names.index(s) for s in systems], int)
    # Clock offsets are free: start them at the median residual of their system (keeps the
    # single linear step well conditioned when a clock prediction is kilometres off).
    for j in range(len(names)):
        m = sys_idx == j
        resid[m] -= np.median(resid[m])
    prior_info = np.zeros((3, 3))
    if pos_cov_pred_m2 is not None:
        p = np.asarray(pos_cov_pred_m2, float).reshape(3, 3)
        if np.all(np.isfinite(p)):
            try:
                prior_info = np.linalg.inv(p + np.eye(3) * 1e-6)
            except np.linalg.LinAlgError:
                prior_info = np.zeros((3, 3))
    keep = np.isfinite(resid) & np.isfinite(sigma) & (sigma > 0)
    excluded |= ~keep
    t_stat, dof, dx, _, w = _solve(resid, u, sigma, sys_idx, len(names), prior_info, keep)
    n_out = 0
    while dof > 0 and t_stat > chi2_quantile(1.0 - false_alarm_probability, dof):
        if n_out >= max_exclusions:
            break
        worst = int(np.argmax(w))
        if w[worst] < min_standardized_residual:
            break
        trial = keep.copy()
        trial[worst] = False
        t2, dof2, dx2, _, w2 = _solve(resid, u, sigma, sys_idx, len(names), prior_info, trial)
        if dof2 < min_redundancy:
            break
        keep, t_stat, dof, dx, w = trial, t2, dof2, dx2, w2
        excluded[worst] = True
        n_out += 1
    vf = t_stat / dof if dof > 0 else math.nan
    return ConsistencyResult(
        excluded, t_stat, dof, chi2_quantile(1.0 - false_alarm_probability, dof), vf, dx
    )


class VarianceFactorTracker:
    """A running a-posteriori variance factor over the last ``window`` epochs: sum of the test
    statistics over sum of the degrees of freedom (pooled, so one epoch with little redundancy
    does not swing it). ``scale()`` is its square root, floored at ``min_scale`` and capped at
    ``max_scale``: the factor by which the graph's sigmas understate the errors."""

    def __init__(self, window: int = 30, min_scale: float = 1.0, max_scale: float = 10.0) -> None:
        self.window = int(window)
        self.min_scale = float(min_scale)
        self.max_scale = float(max_scale)
        self._t: list[float] = []
        self._dof: list[int] = []

    def add(self, test_statistic: float, dof: int) -> None:
        if dof <= 0 or not math.isfinite(test_statistic):
            return
        self._t.append(float(test_statistic))
        self._dof.append(int(dof))
        if len(self._t) > self.window:
            del self._t[0], self._dof[0]

    @property
    def variance_factor(self) -> float:
        """Pooled T / dof over the window (NaN before any epoch with redundancy)."""
        d = sum(self._dof)
        return sum(self._t) / d if d > 0 else math.nan

    def scale(self) -> float:
        vf = self.variance_factor
        if not math.isfinite(vf):
            return self.min_scale
        return float(min(max(math.sqrt(vf), self.min_scale), self.max_scale))


class RevisionTracker:
    """Variance factors per axis from how far later data moves an epoch's online position.

    ``L`` epochs after epoch j was published, the smoother's estimate of j has seen L more
    epochs. For a consistent Gaussian model the revision ``d = x_online(j) - x_now(j)`` has
    covariance ``P_online(j) - P_now(j)``; errors correlated in time (NLOS and multipath persist
    for seconds, the graph takes each epoch as independent) make the revisions larger than that.
    ``variance_factors`` pools ``d_a^2 / (var_online_a - var_now_a)`` per axis a (E, N, U) over
    the last ``window`` epochs (revisions [m], variances [m^2]); their square roots scale the
    online sigmas. The revision sees only what the next L epochs reveal, so it is a lower bound
    of the true inflation.
    """

    def __init__(self, window: int = 60) -> None:
        self.window = int(window)
        self._num: list[np.ndarray] = []
        self._den: list[np.ndarray] = []

    def add(
        self, revision_m: np.ndarray, var_online_m2: np.ndarray, var_now_m2: np.ndarray
    ) -> None:
        """One epoch: the revision per axis [m] and its variances then and now per axis [m^2]."""
        d = np.asarray(revision_m, float).reshape(3)
        v_on = np.asarray(var_online_m2, float).reshape(3)
        # A floor: where the L later epochs hardly refine the epoch, a tiny expected revision
        # would turn centimetres into a large factor.
        den = np.maximum(v_on - np.asarray(var_now_m2, float).reshape(3), 0.05 * v_on)
        den = np.maximum(den, 1e-6)
        if not (np.all(np.isfinite(d)) and np.all(np.isfinite(den))):
            return
        self._num.append(d * d)
        self._den.append(den)
        if len(self._num) > self.window:
            del self._num[0], self._den[0]

    @property
    def variance_factors(self) -> np.ndarray:
        """Per axis: pooled revision^2 / expected revision variance (NaN before any epoch)."""
        if not self._num:
            return np.full(3, np.nan)
        return np.sum(self._num, axis=0) / np.sum(self._den, axis=0)


class SatelliteBiasTracker:
    """How large each satellite's lasting pseudorange error is, from its mean residual.

    Orbit and clock errors, the ionosphere the broadcast model leaves and long multipath stay
    with a satellite for minutes to hours. The graph takes every epoch's pseudoranges as
    independent, so its covariance averages them down over the epochs while the position error
    they cause stays: the online height of a GNSS-only run sat 3.8 m low for 200 s of open sky
    on simulator seed 6 with a 1 m sigma. Such an error c shows in the residuals as a mean per
    satellite: the online solution absorbs the part H c (H the epoch's hat matrix) and leaves
    (I - H) c. Per satellite and per time scale in ``scales_epochs``, an exponentially
    weighted mean m of the whitened residuals over about that many epochs, less its white part
    (the weighted variance over the effective count), estimates ((I - H) c)^2 for the errors
    that last that long: ``add`` returns it (it may be negative; a sum over satellites is
    unbiased). Whitened residuals are clipped at ``clip`` so that an outlier not yet rejected
    does not dominate.
    """

    def __init__(
        self,
        scales_epochs: tuple[float, ...] = (30.0, 120.0, 480.0),
        min_effective: float = 10.0,
        clip: float = 4.0,
    ) -> None:
        self.scales = np.asarray(scales_epochs, float)
        self.decay = 1.0 - 1.0 / self.scales
        self.min_effective = float(min_effective)
        self.clip = float(clip)
        # satellite -> per scale [sum w, sum w^2, sum w r, sum w r^2], shape (scales, 4)
        self._sums: dict[str, np.ndarray] = {}

    def add(self, sat_ids, whitened: np.ndarray, used: np.ndarray) -> np.ndarray:
        """One epoch: its satellites, the whitened residuals [-] of their pseudoranges at the
        online estimate and which of them the solution used. Returns (n, scales): per satellite
        and time scale the squared lasting residual [-] (whitened), NaN where the satellite
        has fewer than ``min_effective`` epochs at that scale or was not used."""
        r = np.clip(np.asarray(whitened, float), -self.clip, self.clip)
        ids = [str(sid) for sid in sat_ids]
        ok = np.asarray(used, bool)
        add = ok & np.isfinite(r)
        empty = np.zeros((len(self.scales), 4))
        sums = np.array([self._sums.get(sid, empty) for sid in ids]).reshape(
            len(ids), len(self.scales), 4
        )
        sums *= self.decay[None, :, None]
        one = add.astype(float)
        ra = np.where(add, r, 0.0)
        sums += np.column_stack([one, one, ra, ra * ra])[:, None, :]
        seen = set(ids)
        for sid, row in zip(ids, sums, strict=True):
            self._sums[sid] = row
        w, w2, sr, sr2 = np.moveaxis(sums, 2, 0)  # each (n, scales)
        with np.errstate(invalid="ignore", divide="ignore"):
            n_eff = w * w / w2
            m = sr / w
            lasting = m * m - np.maximum(sr2 / w - m * m, 0.0) / n_eff
            good = (w > 0) & (n_eff >= self.min_effective) & ok[:, None]
        out = np.where(good, lasting, np.nan)
        for sid in [s for s in self._sums if s not in seen]:
            del self._sums[sid]  # set or lost: a satellite that comes back starts again
        return out


def lasting_error_terms(
    sat_pos_ecef_m: np.ndarray,
    rx_ecef_m: np.ndarray,
    sigma_m: np.ndarray,
    weight: np.ndarray,
    systems,
    lasting_whitened2: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """How one epoch's lasting pseudorange errors reach its position.

    The epoch's weighted least squares (1-sigma ``sigma_m`` [m], robust ``weight`` [0, 1],
    one clock per system) maps a range error c [m] to the position by S = (G'WG)^-1 G'W. Each
    satellite's c^2 per time scale is its ``lasting_whitened2`` (n, scales)
    (``SatelliteBiasTracker.add``: the squared lasting residual, whitened) over 1 - h_ii, the
    share the solution leaves in the residual (at least 0.5: a range of high leverage leaves
    little of its error in its residual, and that little, noisy and clipped at zero, would be
    amplified into a bias upward; TST's online Up sigma came out 0.89 within 1 sigma with a
    floor of 0.2, 0.84 with 0.5), times sigma^2; those without one take the weighted mean of
    the others. Returns (S's position rows (3, n) [m/m, ECEF], c^2 (n, scales)
    [m^2], the single-epoch position covariance (3, 3) [m^2, ECEF]), or None if the ranges do
    not fix the position or none has a lasting value.
    S diag(c^2) S' is the position covariance they cause (a sandwich: an outlier the weights
    ignore adds little).
    """
    los = np.asarray(sat_pos_ecef_m, float) - np.asarray(rx_ecef_m, float)
    u = los / np.linalg.norm(los, axis=1)[:, None]
    names = sorted({str(s) for s in systems})
    g = np.zeros((len(u), 3 + len(names)))
    g[:, :3] = -u
    for i, s in enumerate(systems):
        g[i, 3 + names.index(str(s))] = 1.0
    sig = np.asarray(sigma_m, float)
    w = np.asarray(weight, float) / sig**2
    info = g.T @ (w[:, None] * g)
    if np.count_nonzero(w > 0) < g.shape[1] or np.linalg.cond(info) > 1e12:
        return None
    inv = np.linalg.inv(info)
    sens = inv @ (g * w[:, None]).T  # (p, n): parameters per metre of range
    h = np.einsum("ij,ji->i", g, sens)  # the hat matrix diagonal
    c2 = np.asarray(lasting_whitened2, float).reshape(len(u), -1)
    c2 = c2 / np.maximum(1.0 - h, 0.5)[:, None]
    known = np.isfinite(c2) & (w > 0)[:, None]
    if not known.any(axis=0).all():
        return None
    fill = np.sum(np.where(known, c2, 0.0) * w[:, None], axis=0) / np.sum(
        known * w[:, None], axis=0
    )
    c2 = np.where(np.isfinite(c2), c2, fill[None, :]) * (sig**2)[:, None]
    return sens[:3], c2, inv[:3, :3]


class LastingErrorAverager:
    """The position covariance of lasting range errors when the estimate spans many epochs.

    The online position averages the epochs before it: over about N = (single-epoch variance /
    the graph's variance) epochs per axis. A satellite's lasting error c_i reaches it through
    each epoch's sensitivity S_i (zero where the satellite was not used), so the part it puts
    on the position is about the mean of S_i |c_i| over those N epochs: a satellite seen for a
    moment counts little, one seen throughout fully, and one whose error was large only while
    the solution ignored it (an NLOS stretch) little. Only the part of c_i that lasts about N
    epochs stays (errors that change faster average out): of the tracker's time scales
    (``scales_epochs``), the longest not above N. Per satellite an exponentially weighted mean
    of S_i |c_i| (ENU, per axis over that axis's N, per scale; over the epochs so far while
    there are fewer than N); the covariance of axes a, b is
    the sum over satellites of the products of those means at the scale of the longer of their
    N, clipped to be positive semi-definite. With an unchanging sky and errors constant over N
    epochs it is S diag(c^2) S'.
    """

    def __init__(self, scales_epochs: tuple[float, ...], max_epochs: float = 600.0) -> None:
        self.scales = np.asarray(scales_epochs, float)
        self.max_epochs = float(max_epochs)
        self._mean: dict[str, np.ndarray] = {}  # satellite -> mean S |c|, (3, scales) ENU [m]
        self._norm = np.zeros(3)  # the weight of the epochs so far in those means, per axis

    def add(
        self, sat_ids, sens_enu: np.ndarray, c2_m2: np.ndarray, epochs_enu: np.ndarray
    ) -> np.ndarray:
        """One epoch: its satellites, their sensitivities (3, n) [m/m, ENU] and c^2 (n, scales)
        [m^2] (``lasting_error_terms``), and how many epochs the estimate averages per axis
        (3,). Returns the 3x3 ENU covariance [m^2]."""
        n_eff = np.clip(np.nan_to_num(np.asarray(epochs_enu, float), nan=1.0), 1.0, self.max_epochs)
        keep = (1.0 - 1.0 / n_eff)[:, None]
        now = [str(sid) for sid in sat_ids]
        size = np.sqrt(np.maximum(np.asarray(c2_m2, float), 0.0))  # |c| (n, scales) [m]
        fresh = np.asarray(sens_enu, float).T[:, :, None] * size[:, None, :]  # (n, 3, scales)
        for sid in set(self._mean) - set(now):
            self._mean[sid] *= keep
            if np.all(np.abs(self._mean[sid]) < 1e-4):
                del self._mean[sid]
        for sid, f in zip(now, fresh, strict=True):
            self._mean[sid] = keep * self._mean.get(sid, 0.0) + (1.0 - keep) * f
        self._norm = keep[:, 0] * self._norm + (1.0 - keep[:, 0])
        # per pair of axes, the scale of the longer span
        idx = np.maximum(np.searchsorted(self.scales, n_eff, side="right") - 1, 0)
        pair = np.maximum.outer(idx, idx)
        # over the epochs so far: early in a flight the estimate has averaged only those
        t = np.array(list(self._mean.values())).reshape(-1, 3, len(self.scales))
        t = t / self._norm[None, :, None]
        rows = np.arange(3)
        cov = np.einsum("kab,kab->ab", t[:, rows[:, None], pair], t[:, rows[None, :], pair])
        val, vec = np.linalg.eigh(0.5 * (cov + cov.T))
        return (vec * np.maximum(val, 0.0)) @ vec.T

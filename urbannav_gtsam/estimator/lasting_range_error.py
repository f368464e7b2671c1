"""What lasting pseudorange errors do to the smoothed trajectory.

Orbit and clock errors, the ionosphere the broadcast model leaves and long multipath stay with a
satellite for minutes to hours. A satellite's lasting error c shows in its residuals as a mean,
but only in part: at each epoch the position and the clock absorb ``H c`` (``H`` that epoch's
own hat matrix, position and clock free) and leave ``(I - H) c``. The smoother's error model
(``correlated_covariance``) reads the residuals' variance over the *smoother's* redundancy, in
which each range has little leverage because the position averages many epochs; so it takes
the absorbed share of a lasting error as averaged away, while it stays in the position (TST
``gnss_fgo_nlos``: a 6 m low height with a 2.4 m sigma).

Here, per satellite and time scale, a two-sided exponentially weighted mean m of its whitened
residuals (the robust weights in, clipped at 4 sigma), less its white part, estimates the share
the residuals show, ``(1 - h_ii) c^2`` (``h_ii`` from the epoch's own least squares, position
and clocks free). Over ``1 - h_ii`` (``h_ii`` capped at 0.5: a range of high leverage leaves a
small, noisy remainder) it gives the lasting error of each range row [m], signed as the mean.
The smoother maps it to every epoch exactly: one solve of the linearised system per satellite
with it on that satellite's rows, ``dx_s = (J'J)^-1 J' e_s``; the covariance at each epoch is
``sum_s dx_s dx_s'`` (the satellites independent), added to the residuals' model. Where
odometry, map matches or a barometer hold the position, the solve shows that a range error
reaches it less. Of the time scales each epoch takes the one of largest trace.

The residuals' model carries the visible share already where it fitted a Gauss-Markov part
slow enough, so adding the whole error counts that share twice there. It was kept because it
covers better than adding only the absorbed share ``h c^2``: the residuals' model lets a slow
part average down at its correlation time, which a satellite's error does not while the
receiver stands (multipath at a stop: TST ``gnss_fgo_nlos`` at epochs 275-315, a 3.6 m
horizontal error with a 0.8 m sigma) or while the geometry stays. On 40 synthetic flights with a constant error per
satellite the rms of error / sigma came out 1.07 / 1.29 / 1.14 (E / N / U) adding the whole,
1.31 / 1.57 / 1.47 adding the absorbed share, 1.37 / 1.71 / 1.45 with the residuals' model
fitted to the residuals less the satellites' means, 1.62 / 1.93 / 1.86 without the part.
Units: ECEF metres. No truth.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MAX_LEVERAGE = 0.5  # a range's epoch leverage is taken as at most this


@dataclass(frozen=True)
class RangeRows:
    """The pseudorange rows of a linearised graph: row indices, their satellite, epoch and time
    [s], their whitening ``|J_pos|`` [1/m] (the robust weight's root over sigma), sigma [m],
    and their whitened Jacobian: on the position (n, 3) and on the clock (n,), with the
    clock's column (one per system and epoch)."""

    rows: np.ndarray
    satellite: np.ndarray
    epoch: np.ndarray
    t_s: np.ndarray
    whiten: np.ndarray
    sigma_m: np.ndarray
    pos_jac: np.ndarray
    clock_jac: np.ndarray
    clock_col: np.ndarray


def epoch_leverage(G_rows: np.ndarray) -> np.ndarray:
    """The hat matrix diagonal of one epoch's whitened least squares (rows x (3 + clocks)):
    how much of a range error the epoch's own position and clocks absorb. 1 where the epoch
    does not fix them (fewer rows than unknowns, or singular)."""
    G = np.asarray(G_rows, float)
    if G.shape[0] <= G.shape[1]:
        return np.ones(G.shape[0])
    q, r = np.linalg.qr(G)
    d = np.abs(np.diag(r))
    if d.size == 0 or d.min() <= 1e-9 * max(d.max(), 1e-300):
        return np.ones(G.shape[0])
    return np.sum(q * q, axis=1)


def epoch_leverages(rr: RangeRows) -> np.ndarray:
    """Per range row: ``epoch_leverage`` of its epoch's rows (position and clocks free)."""
    out = np.ones(rr.rows.size)
    order = np.argsort(rr.epoch, kind="stable")
    bounds = np.flatnonzero(np.diff(rr.epoch[order])) + 1
    for idx in np.split(order, bounds):
        clocks, col = np.unique(rr.clock_col[idx], return_inverse=True)
        G = np.zeros((idx.size, 3 + clocks.size))
        G[:, :3] = rr.pos_jac[idx]
        G[np.arange(idx.size), 3 + col] = rr.clock_jac[idx]
        out[idx] = epoch_leverage(G)
    return out


def satellite_means(
    rr: RangeRows,
    whitened_resid: np.ndarray,
    scale_s: float,
    clip: float = 4.0,
    min_effective: float = 10.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Per range row: its satellite's two-sided exponentially weighted mean residual around its
    time at ``scale_s`` [whitened, -] (robust weights in, residuals clipped at ``clip``), and
    that mean squared less its white part (the weighted variance over the effective count;
    0 where not positive or fewer than ``min_effective`` weighted epochs lie within the
    scale)."""
    z = np.clip(np.asarray(whitened_resid, float), -clip, clip)
    w = np.clip((rr.whiten * rr.sigma_m) ** 2, 0.0, 1.0)  # the robust weight
    # the rows on a grid of epochs x satellites (zero weight where a satellite is absent)
    times, e = np.unique(rr.t_s, return_inverse=True)
    sats, s = np.unique(rr.satellite, return_inverse=True)
    grid = np.zeros((times.size, 4, sats.size))
    np.add.at(grid, (e, 0, s), w)
    np.add.at(grid, (e, 1, s), w * z)
    np.add.at(grid, (e, 2, s), w * z * z)
    np.add.at(grid, (e, 3, s), w * w)
    decay = np.exp(-np.diff(times) / scale_s)
    one = _two_sided(grid[:, :3], decay)  # sum K w, sum K w z, sum K w z^2
    sw, swz, swz2 = one[e, 0, s], one[e, 1, s], one[e, 2, s]
    sw2 = _two_sided(grid[:, 3:], decay**2)[e, 0, s]  # sum K^2 w^2
    with np.errstate(invalid="ignore", divide="ignore"):
        m = swz / sw
        var = swz2 / sw - m * m
        n_eff = sw * sw / sw2
        lasting2 = m * m - np.maximum(var, 0.0) / n_eff
    good = (sw > 0) & (n_eff >= min_effective) & (lasting2 > 0) & np.isfinite(m)
    return np.where(np.isfinite(m), m, 0.0), np.where(good, lasting2, 0.0)


def lasting_errors_m(
    rr: RangeRows, whitened_resid: np.ndarray, leverage: np.ndarray, scale_s: float
) -> np.ndarray:
    """Per range row: its satellite's lasting error [m] around its time at time scale
    ``scale_s``: the visible share (``satellite_means``) over ``1 - h`` (``leverage``: each
    row's epoch hat diagonal, ``epoch_leverages``; capped at ``MAX_LEVERAGE``), signed as the
    satellite's mean residual."""
    m, lasting2 = satellite_means(rr, whitened_resid, scale_s)
    c2 = lasting2 / (1.0 - np.minimum(leverage, MAX_LEVERAGE))
    out = np.sign(m) * np.sqrt(c2) * rr.sigma_m
    return np.where(np.isfinite(out), out, 0.0)


def _two_sided(x: np.ndarray, decay: np.ndarray) -> np.ndarray:
    """``sum_j decay^|i-j| x_j`` along axis 0 (``decay`` between consecutive rows, so the kernel
    is exp(-|t_i - t_j| / scale)): a forward and a backward recursion, O(rows)."""
    fwd, bwd = x.copy(), x.copy()
    for k in range(1, x.shape[0]):
        fwd[k] += decay[k - 1] * fwd[k - 1]
    for k in range(x.shape[0] - 2, -1, -1):
        bwd[k] += decay[k] * bwd[k + 1]
    return fwd + bwd - x


def lasting_position_cov(
    solve,
    n_rows: int,
    rr: RangeRows,
    errors_m: np.ndarray,
    position_cols: dict[int, int],
) -> dict[int, np.ndarray]:
    """Position covariance [m^2, ECEF] per key of the lasting errors ``errors_m`` (one per
    range row): ``solve`` maps whitened row errors (rows x columns) to the solution's error;
    one column per satellite, the satellites independent of each other."""
    sats = np.unique(rr.satellite)
    E = np.zeros((n_rows, sats.size))
    col = np.searchsorted(sats, rr.satellite)
    E[rr.rows, col] = errors_m * rr.whiten
    dx = np.asarray(solve(E)).reshape(-1, sats.size)
    out = {}
    for key, c0 in position_cols.items():
        d = dx[c0 : c0 + 3]
        out[key] = d @ d.T
    return out

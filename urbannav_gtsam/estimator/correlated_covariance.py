"""The smoothed trajectory's covariance when the measurement errors are correlated.

The graph takes every pseudorange, Doppler, odometry step and map match as independent, so its
marginals (``gtsam.Marginals``) assume that averaging N epochs divides the variance by N. NLOS
and multipath errors last seconds to minutes, orbit, clock and atmosphere residuals the whole
flight, and a map's error stays while the sensor passes a building; then the smoother's
marginals are several times too small (on the real TST drive 37 % of the smoothed epochs lay
beyond 3 sigma). The estimate stays the graph's; this module gives the covariance that
estimate has if the errors are as the graph's own residuals show them (no truth):

1. Linearise the solved graph (the robust kernels' weights included, rejected factors left
   out): whitened Jacobian ``J`` and residual ``b``; the solution's error is
   ``dx = (J'J)^-1 J' e`` for a whitened measurement error ``e``.
2. Per measurement kind (``FactorStream.kind``), in bands of its factors' sigma (quartiles:
   a front-end that widened some sigmas, as the NLOS de-weighting does, changed their errors
   otherwise), from its residuals:
   - the variance factor ``s^2 = sum(b^2) / redundancy``, the redundancy being the sum of
     ``1 - h_ii`` over its rows (``h_ii`` the hat matrix's diagonal, by Hutchinson's estimator);
   - the residuals' autocorrelation within each stream (one satellite's pseudoranges, the
     odometry chain) at lags of 1 to 180 epochs, fitted by a white part plus up to two
     first-order Gauss-Markov parts, ``acf(dt) = a1 exp(-dt/tau1) + a2 exp(-dt/tau2)``, each
     part kept only where it explains the autocorrelation beyond its noise (``ADD_PART_CHI2``).
   Kinds whose error the state follows too closely for the residuals to show it (the map
   matches: the position follows the map's error) have their correlation stated instead, in
   time or in space (``stated``).
3. Draw ``samples`` whitened errors with those statistics (a Gauss-Markov part a recursion over
   the stream's times; a part in space an exponential kernel over where the measurements were
   taken), solve for ``dx`` once per draw with one sparse factorisation, and take each epoch's
   position covariance from the draws.

With independent errors this reproduces the graph's marginals within the Monte Carlo spread
(``tests/test_correlated_covariance.py``). The draws use a fixed seed, so a replay stays
reproducible. Units: ECEF metres in, ECEF m^2 out.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace

import gtsam
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spl

from urbannav_gtsam.estimator.lasting_range_error import (
    RangeRows,
    epoch_leverages,
    lasting_errors_m,
    lasting_position_cov,
)

log = logging.getLogger("urbannav_gtsam.estimator")

LAGS_EPOCHS = (1, 2, 3, 5, 8, 12, 20, 30, 45, 60, 90, 120, 180)
TAU_GRID_S = np.geomspace(0.5, 3600.0, 48)
# A Gauss-Markov part is added to the fit only if it lowers the weighted squared misfit by more
# than chi^2 (2 dof) at 99 %: the autocorrelation of a few hundred epochs is noisy, and a
# spurious slow part of a few percent would undo the averaging of a whole flight.
ADD_PART_CHI2 = 9.21
MAX_SPATIAL_ROWS = 3000  # a stream correlated in space with more rows than this: over time


@dataclass(frozen=True)
class FactorStream:
    """What a factor measures, for the error model: its ``kind`` (the residuals of one kind share
    a variance factor and a correlation), ``stream`` (the factors whose errors are correlated
    with each other, e.g. one satellite's pseudoranges; None: independent of every other), its
    time ``t_s`` [s since the first epoch] and its epoch (for the distance along the path)."""

    kind: str
    stream: str | None
    t_s: float
    epoch: int = -1


@dataclass
class KindErrorModel:
    """The error model of one measurement kind, fitted to its residuals (whitened units)."""

    kind: str
    rows: int
    redundancy: float
    scale: float  # sqrt of the variance factor [-]
    shares: tuple[float, ...]  # share of the variance in each Gauss-Markov part [-]
    taus_s: tuple[float, ...]  # their correlation times [s] (along "space": lengths [m])
    acf: dict[int, float] = field(default_factory=dict)  # lag [epochs] -> autocorrelation
    along: str = "time"  # "time", or "space": correlated over the distance between positions

    @property
    def correlated_share(self) -> float:
        return float(sum(self.shares))

    def describe(self) -> str:
        unit = "m" if self.along == "space" else "s"
        parts = ", ".join(
            f"{a:.0%} over {t:.0f} {unit}" for a, t in zip(self.shares, self.taus_s) if a > 0
        )
        return f"{self.kind} scale {self.scale:.2f}" + (
            f", correlated {parts}" if parts else ", white"
        )

    def as_dict(self) -> dict:
        return {
            "rows": self.rows,
            "redundancy": round(self.redundancy, 1),
            "scale": round(self.scale, 3),
            "gauss_markov": [
                {
                    "share": round(a, 3),
                    ("length_m" if self.along == "space" else "tau_s"): round(t, 1),
                }
                for a, t in zip(self.shares, self.taus_s)
            ],
        }


@dataclass
class CorrelatedCovariance:
    """Position covariances [m^2, ECEF] by key and the fitted error model of each kind."""

    position_cov: dict[int, np.ndarray]
    models: dict[str, KindErrorModel]
    lasting_rms_m: dict[float, float] = field(default_factory=dict)  # time scale [s] -> rms [m]


def fit_gauss_markov(
    lags_s: np.ndarray, acf: np.ndarray, weights: np.ndarray
) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Shares and correlation times [s] of ``acf(dt) = a1 exp(-dt/tau1) + a2 exp(-dt/tau2)``
    (multipath lasts seconds, orbit, clock and atmosphere residuals the whole flight) by
    weighted least squares over a grid of ``tau1 <= tau2``, with ``a >= 0`` and
    ``a1 + a2 <= 1``. ``weights``: the inverse variance of each autocorrelation value. Each part
    must lower the weighted misfit by ``ADD_PART_CHI2``; empty when nothing is correlated."""
    ok = np.isfinite(acf) & (weights > 0)
    if not np.any(ok) or float(np.max(acf[ok])) <= 0.0:
        return (), ()
    lags_s, acf, w = lags_s[ok], acf[ok], np.sqrt(weights[ok])
    A = np.exp(-lags_s[:, None] / TAU_GRID_S[None, :]) * w[:, None]  # (lags, taus), weighted
    y = acf * w
    yy, G, r = float(y @ y), A.T @ A, A.T @ y
    d = np.diag(G)
    # one part: the non-negative least-squares share of each tau, capped at 1
    a1 = np.clip(r / d, 0.0, 1.0)
    sse1 = yy - 2.0 * a1 * r + a1**2 * d
    # two parts tau_i < tau_j: the best of both, i alone and j alone with shares >= 0, the pair
    # then scaled down to a sum of 1 where it exceeds it
    i, j = np.triu_indices(TAU_GRID_S.size, k=1)
    gii, gjj, gij, ri, rj = d[i], d[j], G[i, j], r[i], r[j]
    det = gii * gjj - gij**2
    with np.errstate(divide="ignore", invalid="ignore"):
        xi, xj = (gjj * ri - gij * rj) / det, (gii * rj - gij * ri) / det
    both = (det > 1e-12 * gii * gjj) & (xi >= 0) & (xj >= 0)
    cand = [
        (np.where(both, xi, 0.0), np.where(both, xj, 0.0), both),
        (np.maximum(ri / gii, 0.0), np.zeros_like(ri), ri >= 0),
        (np.zeros_like(rj), np.maximum(rj / gjj, 0.0), rj >= 0),
    ]
    ai, aj = np.zeros_like(ri), np.zeros_like(rj)
    best_r = np.full(ri.shape, np.inf)
    for ci, cj, feasible in cand:
        res = yy - 2.0 * (ci * ri + cj * rj) + ci**2 * gii + 2.0 * ci * cj * gij + cj**2 * gjj
        take = feasible & (res < best_r)
        ai, aj, best_r = np.where(take, ci, ai), np.where(take, cj, aj), np.where(take, res, best_r)
    scale = 1.0 / np.maximum(ai + aj, 1.0)
    ai, aj = ai * scale, aj * scale
    sse2 = yy - 2.0 * (ai * ri + aj * rj) + ai**2 * gii + 2.0 * ai * aj * gij + aj**2 * gjj
    best = {0: (yy, (), ())}
    k1, k2 = int(np.argmin(sse1)), int(np.argmin(sse2))
    best[1] = (float(sse1[k1]), (float(a1[k1]),), (float(TAU_GRID_S[k1]),))
    best[2] = (
        float(sse2[k2]),
        (float(ai[k2]), float(aj[k2])),
        (float(TAU_GRID_S[i[k2]]), float(TAU_GRID_S[j[k2]])),
    )
    chosen = best[0]
    for parts in (1, 2):
        if chosen[0] - best[parts][0] > ADD_PART_CHI2:
            chosen = best[parts]
    return chosen[1], chosen[2]


@dataclass
class _LinearSystem:
    """The solved graph linearised: whitened Jacobian ``J`` (rows x columns), residual ``b``,
    each key's first column, and per row its factor and its row within that factor."""

    J: sp.csr_matrix
    b: np.ndarray
    offset: dict[int, int]
    factor_of_row: np.ndarray
    row_in_factor: np.ndarray

    @classmethod
    def of(cls, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> _LinearSystem:
        gfg = graph.linearize(values)
        trip = gfg.sparseJacobian_()
        rows, cols, vals = trip[0].astype(np.int64) - 1, trip[1].astype(np.int64) - 1, trip[2]
        dims = values.dims()
        offset, n = {}, 0
        for key in sorted(gfg.keys()):
            offset[key] = n
            n += int(dims[key])
        row_dims = np.array([len(gfg.at(i).jacobian()[1]) for i in range(gfg.size())], np.int64)
        m = int(row_dims.sum())
        is_b = cols == n  # the last column holds the right-hand side
        J = sp.csr_matrix((vals[~is_b], (rows[~is_b], cols[~is_b])), shape=(m, n))
        b = np.zeros(m)
        np.add.at(b, rows[is_b], vals[is_b])
        factor_of_row = np.repeat(np.arange(gfg.size()), row_dims)
        row_in_factor = np.arange(m) - np.repeat(np.cumsum(row_dims) - row_dims, row_dims)
        return cls(J, b, offset, factor_of_row, row_in_factor)

    def solver(self):
        """``e -> dx``: the solution's error for whitened row errors ``e`` (rows x draws)."""
        try:
            # symmetric positive definite: a symmetric fill-reducing order and no pivoting
            # (with partial pivoting SuperLU filled 40x more of the factor at 2000 epochs)
            lu = spl.splu(
                (self.J.T @ self.J).tocsc(),
                permc_spec="MMD_AT_PLUS_A",
                diag_pivot_thresh=0.0,
                options={"SymmetricMode": True},
            )
        except RuntimeError as exc:
            raise RuntimeError(
                f"the smoothed graph's normal equations are singular ({exc})"
            ) from exc
        return lambda e: lu.solve(np.asarray(self.J.T @ e))


def correlated_covariance(
    graph: gtsam.NonlinearFactorGraph,
    values: gtsam.Values,
    streams: list[FactorStream | None],
    position_keys: list[int],
    samples: int = 200,
    seed: int = 0,
    min_rows: int = 30,
    stated: dict[str, tuple[float, float, str]] | None = None,
    epoch_pos_m: np.ndarray | None = None,
    lasting_scales_s: tuple[float, ...] = (),
    lasting_kind: str = "pseudorange",
) -> CorrelatedCovariance:
    """Position covariances of ``position_keys`` at ``values`` under the error model fitted to
    ``graph``'s residuals (see the module docstring).

    ``streams``: one entry per factor of ``graph`` (None: a model factor, white at its own
    sigma: priors, motion and clock models). Kinds with fewer than ``min_rows`` rows keep the
    graph's white model. ``stated``: kind -> (share, correlation scale, along) of a Gauss-Markov
    part stated rather than fitted, for kinds whose error the state follows so closely that
    the residuals cannot show it (the map matches: the position follows the map's error); such
    a kind keeps the graph's sigma (scale 1). ``along`` "time" (scale in s) or "space" (scale
    in m of the distance between the positions ``epoch_pos_m`` (one ECEF row per epoch) where
    the measurements were taken: a map's error stays while the sensor hovers, changes as it
    passes buildings and is the same again when it comes back). ``lasting_scales_s``: time
    scales [s] at which the satellites' lasting range errors (``lasting_range_error``, rows of
    ``lasting_kind``) are added to the covariance, the largest per epoch (empty: none). Raises
    RuntimeError if the linearised system is singular.
    """
    stated = stated or {}
    if len(streams) != graph.size():
        raise ValueError(f"{len(streams)} stream entries for a graph of {graph.size()} factors")
    ls = _LinearSystem.of(graph, values)
    solve = ls.solver()
    rng = np.random.default_rng(seed)
    m = ls.J.shape[0]
    # The hat matrix's diagonal: E[e_i (J dx)_i] for unit white e (Hutchinson's estimator).
    probe = rng.standard_normal((m, 64))
    hat = np.mean(probe * (ls.J @ solve(probe)), axis=1)

    factor_sigma = _row_sigmas(graph, streams)
    row_kind = _row_kinds(streams, factor_sigma, ls.factor_of_row, set(stated), min_rows)
    t_row = np.array([s.t_s if s is not None else np.nan for s in streams])[ls.factor_of_row]
    stream_rows = _stream_rows(streams, ls, row_kind, t_row)
    rr = _range_rows(graph, streams, factor_sigma, ls, lasting_kind) if lasting_scales_s else None
    models, row_scale = _fit_models(
        row_kind, ls.b, hat, stream_rows, t_row, stated, min_rows, epoch_pos_m is not None
    )
    spatial = _spatial_streams(streams, ls, stream_rows, models, t_row, epoch_pos_m)

    sums = {key: np.zeros((3, 3)) for key in position_keys}
    drawn = 0
    while drawn < samples:
        batch = min(50, samples - drawn)
        e = rng.standard_normal((m, batch))
        for key, idx in stream_rows.items():
            model = models.get(key[0])
            if model is None or model.correlated_share <= 0.0:
                continue
            if key in spatial:
                a = model.correlated_share
                part = spatial[key] @ rng.standard_normal((idx.size, batch))
                e[idx] = np.sqrt(1.0 - a) * e[idx] + np.sqrt(a) * part
            else:
                e[idx] = _mix_gauss_markov(e[idx], rng, t_row[idx], model)
        dx = solve(e * row_scale[:, None])
        for key in position_keys:
            d = dx[ls.offset[key] : ls.offset[key] + 3]
            sums[key] += d @ d.T
        drawn += batch
    cov = {key: s / samples for key, s in sums.items()}
    lasting: dict[float, float] = {}
    if rr is not None:
        extra, lasting = _lasting_cov(ls, solve, rr, position_keys, lasting_scales_s)
        cov = {key: c + extra[key] for key, c in cov.items()}
    return CorrelatedCovariance(cov, models, lasting)


def _range_rows(
    graph: gtsam.NonlinearFactorGraph,
    streams: list[FactorStream | None],
    sig: np.ndarray,
    ls: _LinearSystem,
    kind: str,
) -> RangeRows | None:
    """The rows of ``kind`` (one-row factors on a position and a clock key) with a stream, and
    their whitened Jacobian blocks; ``sig`` each factor's sigma (``_row_sigmas``)."""
    rows, pos_col, clk_col = [], [], []
    for i in np.flatnonzero(ls.row_in_factor == 0):
        f = int(ls.factor_of_row[i])
        s = streams[f]
        if s is None or s.kind != kind or s.stream is None or not np.isfinite(sig[f]):
            continue
        keys = graph.at(f).keys()
        rows.append(int(i))
        pos_col.append(ls.offset[keys[0]])
        clk_col.append(ls.offset[keys[1]])
    if not rows:
        return None
    rows_a, pos_a, clk_a = np.asarray(rows), np.asarray(pos_col), np.asarray(clk_col)
    jr = ls.J[rows_a].tocoo()
    pos_jac, clk_jac = np.zeros((rows_a.size, 3)), np.zeros(rows_a.size)
    j = jr.col - pos_a[jr.row]
    in_pos = (j >= 0) & (j < 3)
    pos_jac[jr.row[in_pos], j[in_pos]] = jr.data[in_pos]
    in_clk = jr.col == clk_a[jr.row]
    clk_jac[jr.row[in_clk]] = jr.data[in_clk]
    f_of = ls.factor_of_row[rows_a]
    return RangeRows(
        rows=rows_a,
        satellite=np.array([streams[f].stream for f in f_of]),
        epoch=np.array([streams[f].epoch for f in f_of]),
        t_s=np.array([streams[f].t_s for f in f_of], float),
        whiten=np.linalg.norm(pos_jac, axis=1),
        sigma_m=sig[f_of],
        pos_jac=pos_jac,
        clock_jac=clk_jac,
        clock_col=clk_a,
    )


def _whitened(ls: _LinearSystem, rr: RangeRows) -> np.ndarray:
    """The range rows' residuals over their sigma, without the robust weight [-] (0 where the
    kernel ignores the row)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        z = ls.b[rr.rows] / (rr.whiten * rr.sigma_m)
    return np.where(rr.whiten * rr.sigma_m > 1e-3, z, 0.0)


def _lasting_cov(
    ls: _LinearSystem,
    solve,
    rr: RangeRows,
    position_keys: list[int],
    scales_s: tuple[float, ...],
) -> tuple[dict[int, np.ndarray], dict[float, float]]:
    """Per key the lasting range errors' position covariance [m^2], the largest trace of the
    time scales; and per scale the rms lasting error [m] over the rows."""
    lev = epoch_leverages(rr)
    z = _whitened(ls, rr)
    cols = {key: ls.offset[key] for key in position_keys}
    best = {key: np.zeros((3, 3)) for key in position_keys}
    rms = {}
    for scale in scales_s:
        err = lasting_errors_m(rr, z, lev, float(scale))
        rms[float(scale)] = float(np.sqrt(np.mean(err**2)))
        cov = lasting_position_cov(solve, ls.J.shape[0], rr, err, cols)
        for key, c in cov.items():
            if np.trace(c) > np.trace(best[key]):
                best[key] = c
    return best, rms


def _row_kinds(
    streams: list[FactorStream | None],
    factor_sigma: np.ndarray,
    factor_of_row: np.ndarray,
    stated: set[str],
    min_rows: int,
) -> np.ndarray:
    """Per row: its error model's name, the factor's kind ("" for model factors), in bands of
    the factors' sigma for fitted kinds (a front-end that widened some sigmas, as the NLOS
    de-weighting does, changed their errors otherwise)."""
    kinds = np.array([s.kind if s is not None else "" for s in streams], dtype=object)
    row_kind = kinds[factor_of_row].copy()
    row_sigma = factor_sigma[factor_of_row]
    for kind in sorted({k for k in kinds if k} - stated):
        bands = _sigma_bands(row_sigma, row_kind == kind, min_rows)
        if len(bands) > 1:
            for band in bands:
                lo, hi = np.min(row_sigma[band]), np.max(row_sigma[band])
                row_kind[band] = f"{kind} (sigma {lo:.3g}-{hi:.3g})"
    return row_kind


def _stream_rows(
    streams: list[FactorStream | None],
    ls: _LinearSystem,
    row_kind: np.ndarray,
    t_row: np.ndarray,
) -> dict[tuple, np.ndarray]:
    """(model name, stream, row within the factor) -> its rows in time order."""
    out: dict[tuple, list[int]] = {}
    for i in range(ls.J.shape[0]):
        s = streams[ls.factor_of_row[i]]
        if s is not None and s.stream is not None:
            out.setdefault((row_kind[i], s.stream, int(ls.row_in_factor[i])), []).append(i)
    return {k: np.asarray(v)[np.argsort(t_row[v], kind="stable")] for k, v in out.items()}


def _fit_models(
    row_kind: np.ndarray,
    b: np.ndarray,
    hat: np.ndarray,
    stream_rows: dict[tuple, np.ndarray],
    t_row: np.ndarray,
    stated: dict[str, tuple[float, float, str]],
    min_rows: int,
    have_positions: bool,
) -> tuple[dict[str, KindErrorModel], np.ndarray]:
    """The error model of each row kind, and each row's scale (1 where none is fitted)."""
    epoch_times = np.unique(t_row[np.isfinite(t_row)])
    dt_nominal = float(np.median(np.diff(epoch_times))) if epoch_times.size > 1 else 1.0
    models: dict[str, KindErrorModel] = {}
    row_scale = np.ones(b.size)
    for kind in sorted({k for k in row_kind if k}):
        sel = row_kind == kind
        n_rows = int(np.sum(sel))
        redundancy = float(np.sum(1.0 - hat[sel]))
        if kind in stated:
            share, scale_c, along = stated[kind]
            if along == "space" and not have_positions:
                raise ValueError(f"{kind}: a correlation in space needs epoch_pos_m")
            models[kind] = KindErrorModel(
                kind, n_rows, redundancy, 1.0, (share,), (scale_c,), along=along
            )
            continue
        if n_rows < min_rows or redundancy < 0.5 * min_rows:
            continue
        scale = float(np.sqrt(np.sum(b[sel] ** 2) / redundancy))
        row_scale[sel] = scale
        acf, weight = _stream_acf(
            [r for key, r in stream_rows.items() if key[0] == kind], b, t_row, dt_nominal
        )
        shares, taus = (), ()  # white unless its streams show pairs at some lag
        if acf:
            lags = np.array(list(acf), float)
            rho = np.array(list(acf.values()))
            shares, taus = fit_gauss_markov(
                lags * dt_nominal, rho, np.array(list(weight.values())) / _bartlett(lags, rho)
            )
        models[kind] = KindErrorModel(kind, n_rows, redundancy, scale, shares, taus, acf)
    return models, row_scale


def _spatial_streams(
    streams: list[FactorStream | None],
    ls: _LinearSystem,
    stream_rows: dict[tuple, np.ndarray],
    models: dict[str, KindErrorModel],
    t_row: np.ndarray,
    epoch_pos_m: np.ndarray | None,
) -> dict[tuple, np.ndarray]:
    """Stream -> square root of its correlation in space, for the streams of kinds correlated
    in space (a stream too long for a dense factor is correlated over time instead, at its
    median speed: ``models`` is updated)."""
    m = ls.J.shape[0]
    pos_row = np.full((m, 3), np.nan)
    if epoch_pos_m is not None:
        epoch_row = np.array([s.epoch if s is not None else -1 for s in streams])[ls.factor_of_row]
        ok = epoch_row >= 0
        pos_row[ok] = np.asarray(epoch_pos_m, float)[epoch_row[ok]]
    spatial = {}
    for key, idx in stream_rows.items():
        model = models.get(key[0])
        if model is None or model.along != "space":
            continue
        if not np.all(np.isfinite(pos_row[idx])):
            raise ValueError(f"{key[0]}: a correlation in space needs each factor's epoch")
        if idx.size <= MAX_SPATIAL_ROWS:
            spatial[key] = _spatial_factor(pos_row[idx], model.taus_s[0])
            continue
        speed = np.median(
            np.linalg.norm(np.diff(pos_row[idx], axis=0), axis=1)
            / np.maximum(np.diff(t_row[idx]), 1e-3)
        )
        tau = model.taus_s[0] / max(float(speed), 0.5)
        log.info("%s: %d rows, correlated over %.0f s instead of in space", key[0], idx.size, tau)
        models[key[0]] = replace(model, taus_s=(tau,), along="time")
    return spatial


def _row_sigmas(
    graph: gtsam.NonlinearFactorGraph, streams: list[FactorStream | None]
) -> np.ndarray:
    """Per factor: its sigma before any robust reweighting, for one-row measurement factors
    (NaN for the others)."""
    out = np.full(graph.size(), np.nan)
    for i, s in enumerate(streams):
        if s is None:
            continue
        f = graph.at(i)
        if not hasattr(f, "noiseModel"):  # a linear container (the barometer's height factor)
            continue
        model = f.noiseModel()
        if isinstance(model, gtsam.noiseModel.Robust):
            model = model.noise()
        sig = np.asarray(model.sigmas(), float)
        if sig.size == 1:
            out[i] = float(sig[0])
    return out


def _sigma_bands(row_sigma: np.ndarray, sel: np.ndarray, min_rows: int) -> list[np.ndarray]:
    """The rows of ``sel`` in bands of their sigma (quartiles of log sigma, bands of fewer
    than ``min_rows`` rows merged into the next): each band gets its own error model, so a
    front-end that widened some sigmas (NLOS de-weighting) by more or less than their errors
    grew does not rescale the others. One band when the rows have no single sigma."""
    idx = np.flatnonzero(sel)
    sig = row_sigma[idx]
    if not np.all(np.isfinite(sig)) or idx.size < 2 * min_rows:
        return [idx]
    edges = np.unique(np.quantile(np.log(sig), [0.25, 0.5, 0.75]))
    band = np.searchsorted(edges, np.log(sig), side="right")
    out, cur = [], np.zeros(0, np.int64)
    for j in range(edges.size + 1):
        cur = np.concatenate([cur, idx[band == j]])
        if cur.size >= min_rows:
            out.append(cur)
            cur = np.zeros(0, np.int64)
    if cur.size:
        if out:
            out[-1] = np.concatenate([out[-1], cur])
        else:
            out.append(cur)
    return out


def _bartlett(lags: np.ndarray, rho: np.ndarray) -> np.ndarray:
    """Bartlett's variance factor of each autocorrelation estimate, ``1 + 2 sum_{k<L} rho_k^2``
    (times 1 / pairs), with rho interpolated between the lags measured."""
    k = np.arange(1, int(lags.max()) + 1)
    r2 = np.interp(k, lags, rho) ** 2
    cum = np.concatenate([[0.0], np.cumsum(r2)])
    return 1.0 + 2.0 * cum[lags.astype(int) - 1]


def _stream_acf(
    streams: list[np.ndarray], b: np.ndarray, t_row: np.ndarray, dt_nominal: float
) -> tuple[dict[int, float], dict[int, float]]:
    """Autocorrelation of the residuals ``b`` pooled over the streams (each a time-ordered array
    of row indices) at ``LAGS_EPOCHS``, taken over pairs exactly that many epochs apart; and the
    number of pairs behind each lag (the fit's weights)."""
    acf, weight = {}, {}
    for lag in LAGS_EPOCHS:
        num = den = 0.0
        pairs = 0
        for idx in streams:
            if idx.size <= lag:
                continue
            t = t_row[idx]
            ok = np.abs((t[lag:] - t[:-lag]) - lag * dt_nominal) < 0.5 * dt_nominal
            x0, x1 = b[idx[:-lag]][ok], b[idx[lag:]][ok]
            num += float(np.sum(x0 * x1))
            den += 0.5 * float(np.sum(x0**2 + x1**2))
            pairs += int(np.sum(ok))
        if pairs >= 10 and den > 0:
            acf[lag], weight[lag] = num / den, float(pairs)
    return acf, weight


def _spatial_factor(pos_m: np.ndarray, length_m: float) -> np.ndarray:
    """A square root ``L`` (``L L' = K``) of ``K = exp(-|p_i - p_j| / length)`` over the
    positions [m] of one stream's rows: an exponential kernel, positive semi-definite in 3D
    (rows at one place make it singular, hence the eigen-decomposition and not Cholesky).
    Distances are taken in float64 ECEF, which holds them to micrometres."""
    d = np.linalg.norm(pos_m[:, None, :] - pos_m[None, :, :], axis=2)
    lam, u = np.linalg.eigh(np.exp(-d / length_m))
    return u * np.sqrt(np.clip(lam, 0.0, None))


def _mix_gauss_markov(
    white: np.ndarray, rng: np.random.Generator, coord: np.ndarray, model: KindErrorModel
) -> np.ndarray:
    """Unit-variance errors along one stream (rows in time order, one column per draw): the
    white share of ``white`` plus each first-order Gauss-Markov part of ``model`` over the
    stream's own times ``coord``."""
    out = np.sqrt(max(1.0 - model.correlated_share, 0.0)) * white
    for a, tau in zip(model.shares, model.taus_s):
        if a <= 0.0:
            continue
        innov = rng.standard_normal(white.shape)
        gm = np.empty_like(innov)
        gm[0] = innov[0]
        phi = np.exp(-np.abs(np.diff(coord)) / tau)
        q = np.sqrt(1.0 - phi**2)
        for i in range(1, gm.shape[0]):
            gm[i] = phi[i - 1] * gm[i - 1] + q[i - 1] * innov[i]
        out += np.sqrt(a) * gm
    return out

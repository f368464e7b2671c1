"""The smoothed covariance under time-correlated errors (estimator.correlated_covariance)."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

import factors as F
from urbannav_gtsam.estimator.correlated_covariance import (
    FactorStream,
    correlated_covariance,
    fit_gauss_markov,
)

N_EPOCHS = 300
SIGMA_M = 1.0


def _static_graph(errors: np.ndarray) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values, list]:
    """A receiver standing still for N epochs (1 s apart): a tight zero-motion factor between
    epochs and, at each epoch, a measured position (sigma 1 m) whose errors are ``errors``."""
    graph, values, streams = gtsam.NonlinearFactorGraph(), gtsam.Values(), []
    for k in range(N_EPOCHS):
        graph.add(F.position(F.X(k), errors[k], np.eye(3) * SIGMA_M**2))
        streams.append(FactorStream("position", "receiver", float(k), k))
        if k:
            graph.add(F.between_point3(F.X(k - 1), F.X(k), np.zeros(3), np.eye(3) * 1e-6))
            streams.append(None)
        values.insert(F.X(k), np.zeros(3))
    result = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()
    return graph, result, streams


def _ar1(rng: np.random.Generator, tau_s: float) -> np.ndarray:
    phi = np.exp(-1.0 / tau_s)
    e = np.empty((N_EPOCHS, 3))
    e[0] = rng.standard_normal(3)
    for k in range(1, N_EPOCHS):
        e[k] = phi * e[k - 1] + np.sqrt(1 - phi**2) * rng.standard_normal(3)
    return e * SIGMA_M


def test_white_errors_give_the_graphs_own_marginals():
    rng = np.random.default_rng(1)
    graph, values, streams = _static_graph(rng.standard_normal((N_EPOCHS, 3)) * SIGMA_M)
    res = correlated_covariance(graph, values, streams, [F.X(0), F.X(N_EPOCHS // 2)])
    marg = gtsam.Marginals(graph, values)
    model = res.models["position"]
    assert model.scale == pytest.approx(1.0, abs=0.1)
    assert model.correlated_share < 0.15
    for key, cov in res.position_cov.items():
        white = np.sqrt(np.diag(np.asarray(marg.marginalCovariance(key))))
        assert np.sqrt(np.diag(cov)) == pytest.approx(white, rel=0.3)


def test_correlated_errors_widen_the_sigma_to_what_averaging_really_gives():
    """AR(1) errors with a 20 s correlation time: the mean of 300 epochs has the variance
    sigma^2 / N^2 * sum_ij rho^|i-j|, about 6x the white 1 / N; the sigma must follow it (on
    average over four flights: one 300 s realisation fixes a 20 s process only roughly, and the
    residuals of a state that averages them understate correlated errors a little)."""
    tau = 20.0
    lag = np.abs(np.subtract.outer(np.arange(N_EPOCHS), np.arange(N_EPOCHS)))
    truth = SIGMA_M * np.sqrt(np.sum(np.exp(-lag / tau))) / N_EPOCHS
    white = SIGMA_M / np.sqrt(N_EPOCHS)
    assert truth > 4 * white
    sigmas = []
    for seed in (2, 5, 6, 7):
        graph, values, streams = _static_graph(_ar1(np.random.default_rng(seed), tau))
        res = correlated_covariance(graph, values, streams, [F.X(N_EPOCHS // 2)], samples=100)
        sigmas.append(np.sqrt(np.diag(res.position_cov[F.X(N_EPOCHS // 2)])))
        assert res.models["position"].correlated_share > 0.5
    sig = np.mean(sigmas, axis=0)
    assert np.all(sig > 0.6 * truth) and np.all(sig < 1.5 * truth)


def test_a_stated_correlation_is_used_where_the_residuals_cannot_show_it():
    rng = np.random.default_rng(3)
    graph, values, streams = _static_graph(rng.standard_normal((N_EPOCHS, 3)) * SIGMA_M)
    key = F.X(N_EPOCHS // 2)
    res = correlated_covariance(
        graph, values, streams, [key], stated={"position": (1.0, 1e4, "time")}
    )
    model = res.models["position"]
    model = res.models["position"]
    assert (model.scale, model.shares, model.taus_s) == (1.0, (1.0,), (1e4,))
    # one error for the whole stay: no averaging, the sigma of a single epoch
    assert np.sqrt(np.diag(res.position_cov[key])) == pytest.approx(np.full(3, SIGMA_M), rel=0.2)


def test_the_draws_are_reproducible():
    graph, values, streams = _static_graph(_ar1(np.random.default_rng(4), 10.0))
    a = correlated_covariance(graph, values, streams, [F.X(7)], samples=40)
    b = correlated_covariance(graph, values, streams, [F.X(7)], samples=40)
    np.testing.assert_array_equal(a.position_cov[F.X(7)], b.position_cov[F.X(7)])


def test_one_stream_entry_per_factor_is_required():
    graph, values, streams = _static_graph(np.zeros((N_EPOCHS, 3)))
    with pytest.raises(ValueError, match="stream entries"):
        correlated_covariance(graph, values, streams[:-1], [F.X(0)])


def test_the_fit_recovers_a_fast_and_a_slow_part():
    lags = np.array([1, 2, 3, 5, 8, 12, 20, 30, 45, 60, 90, 120], float)
    acf = 0.4 * np.exp(-lags / 3.0) + 0.5 * np.exp(-lags / 300.0)
    pairs = np.full_like(lags, 5000.0)  # inverse variances of the autocorrelation values
    shares, taus = fit_gauss_markov(lags, acf, pairs)
    assert len(shares) == 2
    assert shares[0] == pytest.approx(0.4, abs=0.05) and taus[0] == pytest.approx(3.0, rel=0.25)
    assert shares[1] == pytest.approx(0.5, abs=0.05) and taus[1] == pytest.approx(300.0, rel=0.4)
    assert fit_gauss_markov(lags, -np.abs(acf), pairs) == ((), ())
    # a few percent of noise in an uncorrelated residual is not taken for a slow part
    noise = np.random.default_rng(0).normal(0.0, 0.03, lags.size)
    assert fit_gauss_markov(lags, noise, np.full_like(lags, 1 / 0.03**2)) == ((), ())


def test_a_map_error_correlated_in_space_stays_while_hovering_and_returns_with_the_place():
    """Correlated over 30 m in space: a hover over one place does not average its map error
    down (time alone would); a flight that passes ten places and comes back averages about ten
    errors, not twenty."""
    rng = np.random.default_rng(5)
    graph, values, streams = _static_graph(rng.standard_normal((N_EPOCHS, 3)) * SIGMA_M)
    key = F.X(N_EPOCHS // 2)
    stated = {"position": (1.0, 30.0, "space")}
    hover = np.zeros((N_EPOCHS, 3))
    res = correlated_covariance(graph, values, streams, [key], stated=stated, epoch_pos_m=hover)
    assert np.sqrt(np.diag(res.position_cov[key])) == pytest.approx(np.full(3, SIGMA_M), rel=0.2)
    # ten places 1 km apart, visited twice (there and back): about ten independent errors
    place = np.concatenate([np.repeat(np.arange(10), 15), np.repeat(np.arange(10)[::-1], 15)])
    there_and_back = np.c_[place * 1000.0, np.zeros(N_EPOCHS), np.zeros(N_EPOCHS)]
    res = correlated_covariance(
        graph, values, streams, [key], stated=stated, epoch_pos_m=there_and_back, samples=400
    )
    assert np.sqrt(np.diag(res.position_cov[key])) == pytest.approx(
        np.full(3, SIGMA_M / np.sqrt(10)), rel=0.2
    )
    with pytest.raises(ValueError, match="needs epoch_pos_m"):
        correlated_covariance(graph, values, streams, [key], stated=stated)


def test_a_stated_correlation_takes_exactly_one_scale():
    from pydantic import ValidationError

    from urbannav_gtsam.estimator.config import SmoothedSigmaConfig, StatedCorrelation

    assert StatedCorrelation(share=0.5, tau_s=3.0).as_tuple() == (0.5, 3.0, "time")
    assert SmoothedSigmaConfig().stated["map_match"].as_tuple() == (0.8, 30.0, "space")
    for kw in ({}, {"tau_s": 3.0, "length_m": 30.0}):
        with pytest.raises(ValidationError, match="exactly one"):
            StatedCorrelation(share=0.5, **kw)
    with pytest.raises(ValidationError):
        SmoothedSigmaConfig(stated={"pseudorange": {"share": 0.5, "tau_s": 3.0}})

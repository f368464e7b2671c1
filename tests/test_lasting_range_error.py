"""Lasting pseudorange errors in the smoothed sigma (``estimator.lasting_range_error``,
``fgo.smoothed_sigma.lasting_scales_s``)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from gnss_helpers import open_sky_with_satellite_biases, run_estimator

from urbannav_gtsam.estimator import FgoConfig
from urbannav_gtsam.estimator.config import SmoothedSigmaConfig
from urbannav_gtsam.estimator.lasting_range_error import (
    RangeRows,
    epoch_leverage,
    lasting_errors_m,
)
from urbannav_gtsam.geodesy import ecef_to_lla, enu_rotation


def test_epoch_leverage_sums_to_the_unknowns_and_is_one_when_nothing_is_fixed():
    rng = np.random.default_rng(0)
    G = np.column_stack([rng.normal(size=(9, 3)), np.ones(9)])
    h = epoch_leverage(G)
    assert h.sum() == pytest.approx(4.0)
    assert np.all((h > 0) & (h < 1))
    assert np.all(epoch_leverage(G[:4]) == 1.0)  # as many rows as unknowns: no redundancy
    G[:, 1] = G[:, 0]
    assert np.all(epoch_leverage(G) == 1.0)  # singular


def _rows(n_epochs: int, sats: list[str]) -> RangeRows:
    sat = np.repeat(np.array(sats)[None, :], n_epochs, axis=0).ravel()
    ep = np.repeat(np.arange(n_epochs), len(sats))
    m = sat.size
    return RangeRows(
        rows=np.arange(m),
        satellite=sat,
        epoch=ep,
        t_s=ep.astype(float),
        whiten=np.full(m, 0.5),
        sigma_m=np.full(m, 2.0),
        pos_jac=np.zeros((m, 3)),
        clock_jac=np.zeros(m),
        clock_col=np.zeros(m, int),
    )


def test_lasting_errors_find_a_constant_bias_and_not_white_noise():
    """Satellite A has a constant residual of 1 sigma over white noise of 0.3 sigma, B only the
    noise: A's lasting error is its residual over sqrt(1 - h), the share its epochs leave (here
    h = 0.4), B's about zero; the sign follows the residual."""
    rr = _rows(200, ["A", "B"])
    rng = np.random.default_rng(1)
    z = rng.normal(size=rr.rows.size) * 0.3
    z[rr.satellite == "A"] -= 1.0
    lev = np.full(rr.rows.size, 0.4)
    err = lasting_errors_m(rr, z, lev, 60.0)
    a, b = err[rr.satellite == "A"], err[rr.satellite == "B"]
    assert np.median(a) == pytest.approx(-2.0 / np.sqrt(0.6), rel=0.1)  # sigma 2 m
    assert np.median(np.abs(b)) < 0.15
    # a down-weighted row counts less, one the kernel ignores not at all
    rr0 = dataclasses.replace(rr, whiten=np.where(rr.satellite == "A", 0.0, rr.whiten))
    assert np.all(lasting_errors_m(rr0, z, lev, 60.0)[rr.satellite == "A"] == 0.0)


def _smoothed_run(bias_seed: int, scales: tuple[float, ...]):
    """120 open-sky epochs with a constant error of 3 m per satellite (the factors' sigma is
    about 4 m): per epoch the smoothed estimate's |error| / sigma per ENU axis, and the rms
    lasting error per time scale [m]."""
    scen, epochs = open_sky_with_satellite_biases(bias_seed)
    cfg = FgoConfig()
    cfg = cfg.model_copy(
        update={
            "batch": cfg.batch.model_copy(update={"executor": "inline"}),
            "smoothed_sigma": SmoothedSigmaConfig(lasting_scales_s=scales),
        }
    )
    est = run_estimator(cfg, epochs)
    est.finish()
    smoothed = est.smoothed_trajectory()
    z = []
    for k, e in enumerate(smoothed):
        truth = scen.truth.pos_ecef_m[k]
        lat, lon, _ = ecef_to_lla(truth)
        err = enu_rotation(float(lat), float(lon)) @ (e.pos_ecef_m - truth)
        z.append(np.abs(err) / e.sigma_enu_m)
    return smoothed, np.array(z), est.smoothed_lasting_rms_m


@pytest.mark.parametrize("bias_seed", [3, 4])
def test_the_smoothed_sigma_covers_lasting_satellite_errors(bias_seed):
    """The residuals' own error model covers a part of the lasting error (its slow part): the
    smoothed error lies about 2 sigmas off on the worst axis at the median. With the lasting part
    every epoch is within 1.7 on every axis and each closer than before; the positions are the
    same."""
    off, z_off, rms_off = _smoothed_run(bias_seed, ())
    on, z_on, rms_on = _smoothed_run(bias_seed, (30.0, 120.0, 480.0))
    assert rms_off == {}
    assert set(rms_on) == {30.0, 120.0, 480.0}  # metrics.json's stats show them
    assert 0.5 < rms_on[480.0] < 6.0  # m: the errors are 3 m per satellite
    for a, b in zip(on, off, strict=True):
        assert a.pos_ecef_m == pytest.approx(b.pos_ecef_m, abs=1e-9)
    assert np.max(np.median(z_off, axis=0)) > 1.9
    assert np.all(z_on < 1.7)
    assert np.all(z_on < z_off)


def test_config_refuses_a_time_scale_below_two_seconds():
    with pytest.raises(ValueError, match="lasting_scales_s"):
        SmoothedSigmaConfig(lasting_scales_s=(1.0, 30.0))
    assert SmoothedSigmaConfig(lasting_scales_s=()).lasting_scales_s == ()

"""The online sigma's floor for pseudorange errors that stay with a satellite
(``online_sigma.satellite_bias_scales_epochs``, ``gnss.consistency``)."""

from __future__ import annotations

import numpy as np
import pytest
from gnss_helpers import open_sky_with_satellite_biases, run_estimator

from urbannav_gtsam.estimator import FgoConfig
from urbannav_gtsam.estimator.config import OnlineSigmaConfig
from urbannav_gtsam.geodesy import ecef_to_lla, enu_rotation
from urbannav_gtsam.gnss.consistency import (
    LastingErrorAverager,
    SatelliteBiasTracker,
    lasting_error_terms,
)

RX = np.array([-2418000.0, 5386000.0, 2405000.0])  # Hong Kong, ECEF [m]


def _geometry(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    up = RX / np.linalg.norm(RX)
    dirs = rng.normal(size=(n, 3))
    dirs -= np.outer(dirs @ up, up) * 0.7
    dirs += up * 1.2
    dirs /= np.linalg.norm(dirs, axis=1)[:, None]
    system = np.array(["G"] * (n // 2) + ["C"] * (n - n // 2))
    return RX + dirs * 2.0e7, system


def _hat(sat, system):
    u = (sat - RX) / np.linalg.norm(sat - RX, axis=1)[:, None]
    g = np.column_stack([-u, system == "G", system == "C"]).astype(float)
    return g @ np.linalg.solve(g.T @ g, g.T)


def _sandwich(terms):
    sens, c2, _ = terms
    return (sens * c2[:, 0]) @ sens.T


def test_lasting_error_terms_give_the_dop_matrix_for_equal_errors():
    """Every satellite's lasting error of variance v (as the tracker sees it, (1 - h_ii) v):
    the position covariance is v sigma^2 (G'G)^-1; an outlier the weights ignore adds nothing."""
    n, v = 24, 0.5
    sat, system = _geometry(n)
    hat = np.diag(_hat(sat, system))
    assert hat.max() < 0.5  # the solution leaves every range more than the floor of 1 - h_ii
    u = (sat - RX) / np.linalg.norm(sat - RX, axis=1)[:, None]
    g = np.column_stack([-u, system == "G", system == "C"]).astype(float)
    ones = np.ones(n)
    terms = lasting_error_terms(sat, RX, 2.0 * ones, ones, system, v * (1.0 - hat))
    single = 4.0 * np.linalg.inv(g.T @ g)[:3, :3]
    assert terms[2] == pytest.approx(single)
    assert _sandwich(terms) == pytest.approx(v * single)
    sat2, system2 = np.vstack([sat, sat[:1] * 1.01]), np.append(system, "G")
    w = np.append(ones, 0.0)  # one more range, rejected, with a huge lasting error
    lasting = np.append(v * (1.0 - hat), 1e6)
    terms2 = lasting_error_terms(sat2, RX, 2.0 * np.append(ones, 1), w, system2, lasting)
    assert _sandwich(terms2) == pytest.approx(v * single)
    four = [0, 1, 12, 13]  # two systems: 5 unknowns
    assert lasting_error_terms(sat[four], RX, ones[:4], ones[:4], system[four], ones[:4]) is None
    assert lasting_error_terms(sat, RX, ones, ones, system, np.full(n, np.nan)) is None


def test_averager_keeps_a_steady_sky_and_discounts_a_passing_satellite():
    n = 14
    sat, system = _geometry(n)
    ids = [f"{s}{i:02d}" for i, s in enumerate(system)]
    ones = np.ones(n)
    sens, c2, _ = lasting_error_terms(sat, RX, ones, ones, system, 0.5 * ones)
    steady = LastingErrorAverager((30.0,))
    for _ in range(400):
        cov = steady.add(ids, sens, c2, np.full(3, 50.0))
    assert cov == pytest.approx((sens * c2[:, 0]) @ sens.T, rel=1e-3)
    # one satellite with a large error seen one epoch in ten: a tenth of its sensitivity
    passing = LastingErrorAverager((30.0,))
    big = c2.copy()
    big[0] = 100.0
    for e in range(400):
        keep = np.ones(n, bool) if e % 10 == 0 else np.arange(n) != 0
        s_e = np.where(keep, sens, 0.0)
        cov = passing.add(
            [i for i, k in zip(ids, keep) if k], s_e[:, keep], big[keep], 50.0 * ones[:3]
        )
    full = (sens * big[:, 0]) @ sens.T
    alone = np.outer(sens[:, 0], sens[:, 0]) * 100.0
    assert np.trace(cov) < np.trace(full - 0.9 * alone)


@pytest.mark.parametrize("v_c", [0.0, 0.5])
def test_tracker_finds_the_lasting_part_of_the_residuals(v_c):
    """Residuals (I - H)(c + w): c constant per satellite with variance v_c, w white with
    unit variance; the tracker's squared means over 1 - h_ii average to v_c, whatever the
    white part."""
    n = 14
    sat, system = _geometry(n, seed=1)
    hat = _hat(sat, system)
    ids = [f"{s}{i:02d}" for i, s in enumerate(system)]
    found = []
    for trial in range(40):
        rng = np.random.default_rng(100 + trial)
        c = rng.normal(size=n) * np.sqrt(v_c)
        tr = SatelliteBiasTracker((60.0,))
        for _ in range(300):
            out = tr.add(ids, (np.eye(n) - hat) @ (c + rng.normal(size=n)), np.ones(n, bool))
        found.append(np.mean(out[:, 0] / (1.0 - np.diag(hat))))
    assert np.mean(found) == pytest.approx(v_c, abs=0.05)


def test_tracker_forgets_a_lost_satellite_and_waits_for_enough_epochs():
    n = 10
    _, system = _geometry(n)
    ids = [f"{s}{i:02d}" for i, s in enumerate(system)]
    tr = SatelliteBiasTracker((60.0, 240.0), min_effective=10)
    r = np.ones(n)
    used = np.ones(n, bool)
    for _ in range(5):
        assert np.all(np.isnan(tr.add(ids, r, used)))  # too few epochs yet
    for _ in range(20):
        out = tr.add(ids, r, used)
    assert out == pytest.approx(np.ones((n, 2)), abs=0.01)  # a constant residual: all lasting
    used[3] = False
    assert np.all(np.isnan(tr.add(ids, r, used)[3]))
    tr.add(ids[1:], r[1:], used[1:])
    assert ids[0] not in tr._sums


def _run(epochs, **online):
    cfg = FgoConfig()
    cfg = cfg.model_copy(
        update={
            "batch": cfg.batch.model_copy(update={"executor": "inline"}),
            "online_sigma": OnlineSigmaConfig(**online),
        }
    )
    return run_estimator(cfg, epochs)


def _biased_run(bias_seed: int, **online):
    """120 open-sky epochs with a constant error of 3 m per satellite (the factors' sigma is
    11 m); per epoch from the 60th the online estimate's |error| / sigma per ENU axis."""
    scen, epochs = open_sky_with_satellite_biases(bias_seed)
    online = _run(epochs, **online).online_trajectory()
    z = []
    for k in range(60, 120):
        truth = scen.truth.pos_ecef_m[k]
        lat, lon, _ = ecef_to_lla(truth)
        err = enu_rotation(float(lat), float(lon)) @ (online[k].pos_ecef_m - truth)
        z.append(np.abs(err) / online[k].sigma_enu_m)
    return online, np.array(z)


def test_the_floor_covers_a_satellite_bias_on_the_up_axis():
    """The lasting error puts the online height about 4 of its sigmas off without the floor;
    with it, within 2, and E, N and every position are as they were."""
    off, z_off = _biased_run(3, satellite_bias_scales_epochs=())
    on, z_on = _biased_run(3, satellite_bias_scales_epochs=(30, 120, 480), satellite_bias_axes="up")
    for a, b in zip(on, off, strict=True):
        assert a.pos_ecef_m == pytest.approx(b.pos_ecef_m, abs=1e-9)
        assert a.sigma_enu_m[:2] == pytest.approx(b.sigma_enu_m[:2])
    assert np.median(z_off[:, 2]) > 3.0
    assert np.median(z_on[:, 2]) < 2.0
    assert np.max(z_on[:, 2]) < 2.5


def test_the_floor_on_every_axis():
    """Here the lasting error is mostly north: 4 sigmas without the floor, within 2 with it
    on every axis."""
    _, z_off = _biased_run(4, satellite_bias_scales_epochs=())
    _, z_on = _biased_run(4, satellite_bias_scales_epochs=(30, 120, 480), satellite_bias_axes="all")
    assert np.median(z_off[:, 1]) > 3.0
    assert np.all(np.median(z_on, axis=0) < 2.0)
    assert np.all(z_on <= z_off + 1e-9)


def test_config_refuses_a_time_scale_below_two_epochs():
    with pytest.raises(ValueError, match="satellite_bias_scales_epochs"):
        OnlineSigmaConfig(satellite_bias_scales_epochs=(1, 30))
    with pytest.raises(ValueError, match="satellite_bias_axes"):
        OnlineSigmaConfig(satellite_bias_axes="north")
    assert OnlineSigmaConfig(satellite_bias_scales_epochs=()).satellite_bias_scales_epochs == ()

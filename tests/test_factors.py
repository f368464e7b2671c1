"""Tests of the native GTSAM factor builders in the top-level ``factors`` package.

Conventions checked here are those of ``gtsam.PseudorangeFactor`` / ``gtsam.DopplerFactor``:
ECEF metres, receiver clock keys in seconds, the Sagnac term inside the factor.
"""

from __future__ import annotations

import itertools

import gtsam
import numpy as np
import pytest

import factors as F

C = 299792458.0
OMEGA_E = 7.2921151467e-5

RX = np.array([-2418000.0, 5386000.0, 2405000.0])  # Hong Kong-ish ECEF [m]
SAT = np.array([-12.0e6, 20.0e6, 10.0e6])  # a satellite well above the horizon [m]
SAT_CLOCK_S = 1.0e-4
RX_BIAS_S = 2.0e-4


def _sagnac(sat: np.ndarray, rx: np.ndarray) -> float:
    return OMEGA_E * (sat[0] * rx[1] - sat[1] * rx[0]) / C


def _true_pseudorange(sat=SAT, rx=RX, b=RX_BIAS_S, dts=SAT_CLOCK_S) -> float:
    return float(np.linalg.norm(sat - rx) + _sagnac(sat, rx) + C * (b - dts))


def _pr_values(rx=RX, b=RX_BIAS_S, k: int = 0, system: str = "G") -> gtsam.Values:
    v = gtsam.Values()
    v.insert(F.X(k), np.asarray(rx, float))
    v.insert(F.B(system, k), float(b))
    return v


def _err(factor, values) -> float:
    return float(np.asarray(factor.unwhitenedError(values)).ravel()[0])


# ---------------------------------------------------------------------------- pseudorange
def test_pseudorange_zero_error_at_truth_sagnac_inside():
    f = F.pseudorange(F.X(0), F.B("G", 0), _true_pseudorange(), SAT, SAT_CLOCK_S, sigma_m=3.0)
    assert isinstance(f, gtsam.PseudorangeFactor)
    v = _pr_values()
    assert abs(_err(f, v)) < 1e-6
    assert f.error(v) < 1e-12


def test_pseudorange_sagnac_added_twice_gives_sagnac_error():
    sag = _sagnac(SAT, RX)
    assert abs(sag) > 1.0  # the term is metres: large enough to matter
    f = F.pseudorange(F.X(0), F.B("G", 0), _true_pseudorange() + sag, SAT, SAT_CLOCK_S, sigma_m=3.0)
    e = _err(f, _pr_values())
    # error = predicted - measured: the extra Sagnac in the measurement shows up with minus sign
    assert abs(abs(e) - abs(sag)) < 1e-6
    assert e == pytest.approx(-sag, abs=1e-6)


def test_pseudorange_without_sagnac_in_model_is_wrong():
    """A measurement built without Sagnac leaves the Sagnac term as the residual (it is in the factor)."""
    pr = float(np.linalg.norm(SAT - RX) + C * (RX_BIAS_S - SAT_CLOCK_S))
    f = F.pseudorange(F.X(0), F.B("G", 0), pr, SAT, SAT_CLOCK_S, sigma_m=3.0)
    assert _err(f, _pr_values()) == pytest.approx(_sagnac(SAT, RX), abs=1e-6)


def test_pseudorange_clock_units_seconds():
    f = F.pseudorange(F.X(0), F.B("G", 0), _true_pseudorange(), SAT, SAT_CLOCK_S, sigma_m=3.0)
    e_rx = _err(f, _pr_values(b=RX_BIAS_S + 1e-9))
    assert e_rx == pytest.approx(C * 1e-9, abs=1e-6)
    assert e_rx == pytest.approx(0.2998, abs=1e-4)
    f_sat = F.pseudorange(
        F.X(0), F.B("G", 0), _true_pseudorange(), SAT, SAT_CLOCK_S + 1e-9, sigma_m=3.0
    )
    assert _err(f_sat, _pr_values()) == pytest.approx(-C * 1e-9, abs=1e-6)


def test_pseudorange_whitening_uses_sigma():
    sigma = 2.5
    f = F.pseudorange(
        F.X(0), F.B("G", 0), _true_pseudorange() + 5.0, SAT, SAT_CLOCK_S, sigma_m=sigma
    )
    v = _pr_values()
    assert f.error(v) == pytest.approx(0.5 * (5.0 / sigma) ** 2, rel=1e-9)


def test_pseudorange_robust_kernel_wraps_noise():
    f = F.pseudorange(
        F.X(0), F.B("G", 0), _true_pseudorange() + 50.0, SAT, SAT_CLOCK_S, 1.0, "cauchy", 2.0
    )
    assert isinstance(f.noiseModel(), gtsam.noiseModel.Robust)
    g = F.pseudorange(F.X(0), F.B("G", 0), _true_pseudorange() + 50.0, SAT, SAT_CLOCK_S, 1.0)
    v = _pr_values()
    assert f.error(v) < g.error(v)  # the kernel down-weights a 50-sigma residual


# ---------------------------------------------------------------------------- doppler
SAT_VEL = np.array([1000.0, -2000.0, 2500.0])
RX_VEL = np.array([3.0, -4.0, 1.0])
WAVELENGTH = 0.1902936728


def _doppler_case(dt=1.0, b0=RX_BIAS_S, drift_sps=1.0e-8, sat_drift=1.0e-11, rx_vel=RX_VEL):
    b1 = b0 + drift_sps * dt
    los = (SAT - RX) / np.linalg.norm(SAT - RX)
    range_rate = los @ (SAT_VEL - rx_vel) + C * (b1 - b0) / dt - C * sat_drift
    doppler_hz = -range_rate / WAVELENGTH
    f = F.doppler(
        F.V(1),
        F.B("G", 0),
        F.B("G", 1),
        doppler_hz,
        WAVELENGTH,
        SAT,
        SAT_VEL,
        RX,
        dt,
        sat_drift,
        0.05,
    )
    v = gtsam.Values()
    v.insert(F.V(1), np.asarray(rx_vel, float))
    v.insert(F.B("G", 0), b0)
    v.insert(F.B("G", 1), b1)
    return f, v, doppler_hz


def test_doppler_zero_error_up_to_sagnac_rate():
    f, v, _ = _doppler_case()
    assert isinstance(f, gtsam.DopplerFactor)
    e = _err(f, v)
    # gtsam.DopplerFactor includes the Sagnac rate; it is sub-mm/s here, far below 1 cm/s
    sag_rate = (
        OMEGA_E
        * (SAT_VEL[0] * RX[1] + SAT[0] * RX_VEL[1] - SAT_VEL[1] * RX[0] - SAT[1] * RX_VEL[0])
        / C
    )
    assert abs(e) < 0.01
    assert e == pytest.approx(
        sag_rate, abs=1e-6
    )  # empirically: error = predicted - measured range rate


def test_doppler_exact_with_sagnac_rate():
    """With the Sagnac rate in the measurement (the synthetic model) the error is zero."""
    sag_rate = (
        OMEGA_E
        * (SAT_VEL[0] * RX[1] + SAT[0] * RX_VEL[1] - SAT_VEL[1] * RX[0] - SAT[1] * RX_VEL[0])
        / C
    )
    _, v, doppler_hz = _doppler_case()
    f = F.doppler(
        F.V(1),
        F.B("G", 0),
        F.B("G", 1),
        doppler_hz - sag_rate / WAVELENGTH,
        WAVELENGTH,
        SAT,
        SAT_VEL,
        RX,
        1.0,
        1.0e-11,
        0.05,
    )
    assert abs(_err(f, v)) < 1e-8


def test_doppler_error_in_range_rate_units():
    """The error is a range rate [m/s]: 1 Hz of Doppler is one wavelength per second; bias step / dt is drift."""
    f, v, dop = _doppler_case(dt=0.5)
    e0 = _err(f, v)
    f2 = F.doppler(
        F.V(1),
        F.B("G", 0),
        F.B("G", 1),
        dop + 1.0,
        WAVELENGTH,
        SAT,
        SAT_VEL,
        RX,
        0.5,
        1.0e-11,
        0.05,
    )
    assert _err(f2, v) - e0 == pytest.approx(WAVELENGTH, abs=1e-6)
    v2 = gtsam.Values(v)
    v2.update(F.B("G", 1), v.atDouble(F.B("G", 1)) + 1e-9)
    assert _err(f, v2) - e0 == pytest.approx(C * 1e-9 / 0.5, abs=1e-6)


# ---------------------------------------------------------------------------- motion
def _random_motion_values(rng: np.random.Generator, scale: float = 5.0) -> gtsam.Values:
    v = gtsam.Values()
    for key in (F.X(0), F.V(0), F.X(1), F.V(1)):
        v.insert(key, rng.normal(size=3) * scale)
    return v


def test_constant_velocity_native_and_linear_agree():
    psd = np.array([1.0, 2.0, 0.5])
    native = F.constant_velocity(0, 1, 0.3, 1.3, psd)
    linear = F.constant_velocity(0, 1, 0.3, 1.3, psd, linear=True)
    assert isinstance(linear, gtsam.LinearContainerFactor)
    assert set(native.keys()) == set(linear.keys()) == {F.X(0), F.V(0), F.X(1), F.V(1)}
    rng = np.random.default_rng(42)
    for _ in range(10):
        v = _random_motion_values(rng)
        assert linear.error(v) == pytest.approx(native.error(v), rel=1e-9, abs=1e-9)


def test_constant_velocity_zero_on_constant_velocity_motion():
    psd = np.ones(3)
    dt = 0.7
    x0, v0 = np.array([1.0, 2.0, 3.0]), np.array([4.0, -5.0, 0.5])
    vals = gtsam.Values()
    vals.insert(F.X(0), x0)
    vals.insert(F.V(0), v0)
    vals.insert(F.X(1), x0 + dt * v0)
    vals.insert(F.V(1), v0)
    for lin in (False, True):
        assert F.constant_velocity(0, 1, 10.0, 10.0 + dt, psd, linear=lin).error(vals) < 1e-12


def test_constant_velocity_linear_is_clonable():
    linear = F.constant_velocity(0, 1, 0.0, 1.0, np.ones(3), linear=True)
    clone = linear.clone()
    v = _random_motion_values(np.random.default_rng(1))
    assert clone.error(v) == pytest.approx(linear.error(v), rel=1e-12)


def test_wnoa_covariance_blocks():
    q = np.array([1.0, 2.0, 3.0])
    cov = F.wnoa_covariance(2.0, q)
    assert cov.shape == (6, 6)
    np.testing.assert_allclose(np.diag(cov)[:3], q * 8.0 / 3.0)
    np.testing.assert_allclose(np.diag(cov)[3:], q * 2.0)
    np.testing.assert_allclose(np.diag(cov[:3, 3:]), q * 2.0)
    np.testing.assert_allclose(cov, cov.T)


# ---------------------------------------------------------------------------- clock
def _clock_values(b0, b1, d0, d1) -> gtsam.Values:
    v = gtsam.Values()
    v.insert(F.B("G", 0), float(b0))
    v.insert(F.B("G", 1), float(b1))
    v.insert(F.D(0), float(d0))
    v.insert(F.D(1), float(d1))
    return v


def _clock_error(fs, v) -> float:
    return sum(f.error(v) for f in fs)


def test_clock_zero_error_on_model():
    dt, d0, b0 = 0.5, 3.0, 1.0e-4
    fs = F.clock([(F.B("G", 0), F.B("G", 1))], 0, 1, dt, bias_psd_m2=1.0, drift_psd_m2=0.1)
    assert len(fs) == 2  # one bias row per system + the drift row
    v = _clock_values(b0, b0 + dt * d0 / C, d0, d0)
    assert _clock_error(fs, v) < 1e-12


def test_clock_error_grows_with_mismatch():
    dt, d0, b0 = 1.0, 3.0, 1.0e-4
    fs = F.clock([(F.B("G", 0), F.B("G", 1))], 0, 1, dt, 1.0, 0.1)
    errs = [
        _clock_error(fs, _clock_values(b0, b0 + (dt * d0 + m) / C, d0, d0))
        for m in (0.0, 0.5, 1.0, 2.0)
    ]
    assert all(a < b for a, b in itertools.pairwise(errs))
    errs_d = [
        _clock_error(fs, _clock_values(b0, b0 + dt * d0 / C, d0, d0 + m)) for m in (0.0, 0.1, 0.3)
    ]
    assert all(a < b for a, b in itertools.pairwise(errs_d))


@pytest.mark.parametrize("dt,bias_psd", [(1.0, 1.0), (0.2, 4.0), (2.0, 0.25)])
def test_clock_error_value_known_mismatch(dt, bias_psd):
    d0, b0, mismatch = 2.0, 5.0e-5, 1.5  # c*(b1 - b0) - dt*d0 = 1.5 m
    fs = F.clock([(F.B("G", 0), F.B("G", 1))], 0, 1, dt, bias_psd, 0.1)
    v = _clock_values(b0, b0 + (dt * d0 + mismatch) / C, d0, d0)
    sigma = np.sqrt(bias_psd * dt)
    assert _clock_error(fs, v) == pytest.approx(0.5 * (mismatch / sigma) ** 2, rel=1e-6)


def test_clock_drift_error_value():
    dt, drift_psd = 0.5, 0.1
    fs = F.clock([(F.B("G", 0), F.B("G", 1))], 0, 1, dt, 1.0, drift_psd)
    v = _clock_values(0.0, 2.0 * dt / C, 2.0, 2.3)
    assert _clock_error(fs, v) == pytest.approx(0.5 * 0.3**2 / (drift_psd * dt), rel=1e-6)


def test_clock_multiple_systems_share_drift():
    fs = F.clock([(F.B("G", 0), F.B("G", 1)), (F.B("C", 0), F.B("C", 1))], 0, 1, 1.0, 1.0, 0.1)
    assert len(fs) == 3
    keys = [set(f.keys()) for f in fs]
    assert {F.B("G", 0), F.B("G", 1), F.D(0)} in keys
    assert {F.B("C", 0), F.B("C", 1), F.D(0)} in keys
    assert {F.D(0), F.D(1)} in keys


# ---------------------------------------------------------------------------- robust
def test_robust_none_returns_base():
    base = gtsam.noiseModel.Isotropic.Sigma(1, 2.0)
    assert F.robust("none", base) is base
    np.testing.assert_array_equal(
        F.robust_weight("none", 1.345, np.array([0.0, 3.0, -50.0])), np.ones(3)
    )


@pytest.mark.parametrize("kind", ["huber", "cauchy", "dcs", "tukey"])
def test_robust_wraps_in_robust_model(kind):
    base = gtsam.noiseModel.Isotropic.Sigma(1, 2.0)
    model = F.robust(kind, base, 2.0)
    assert isinstance(model, gtsam.noiseModel.Robust)


_GTSAM_EST = {
    "huber": gtsam.noiseModel.mEstimator.Huber,
    "cauchy": gtsam.noiseModel.mEstimator.Cauchy,
    "dcs": gtsam.noiseModel.mEstimator.DCS,
    "tukey": gtsam.noiseModel.mEstimator.Tukey,
}


@pytest.mark.parametrize("kind", ["huber", "cauchy", "dcs", "tukey"])
@pytest.mark.parametrize("k", [1.345, 2.0, 4.685])
def test_robust_weight_matches_gtsam(kind, k):
    errs = np.array([0.0, 0.3, -1.0, 1.5, 2.5, -4.0, 10.0, 100.0])
    got = F.robust_weight(kind, k, errs)
    ref = _GTSAM_EST[kind].Create(k)
    expected = np.array([ref.weight(abs(e)) for e in errs])
    np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-15)
    assert np.all((got >= 0.0) & (got <= 1.0 + 1e-12))
    assert got[0] == pytest.approx(1.0)


def test_robust_weight_symmetric():
    e = np.array([0.5, 3.0, 7.0])
    np.testing.assert_allclose(
        F.robust_weight("cauchy", 2.0, e), F.robust_weight("cauchy", 2.0, -e)
    )


def test_m_estimator_kinds():
    assert F.m_estimator("none", 1.0) is None
    assert isinstance(F.m_estimator("huber", 1.0), gtsam.noiseModel.mEstimator.Huber)


@pytest.mark.parametrize(
    "call",
    [
        lambda: F.robust("bogus", gtsam.noiseModel.Isotropic.Sigma(1, 1.0)),
        lambda: F.robust_weight("bogus", 1.0, np.array([1.0])),
        lambda: F.m_estimator("Huber", 1.0),
    ],
)
def test_robust_unknown_kind_raises(call):
    with pytest.raises(ValueError, match="unknown robust kernel"):
        call()


# ---------------------------------------------------------------------------- keys
def test_keys_distinct_per_system_and_type():
    k = 7
    keys = [F.X(k), F.V(k), F.D(k)] + [F.B(s, k) for s in ("G", "C", "E", "R", "J")]
    assert len(set(keys)) == len(keys)
    assert F.B("G", k) != F.B("C", k)
    assert F.X(k) != F.X(k + 1)
    assert F.B("G", k) != F.B("G", k + 1)


def test_keys_unknown_system_raises():
    with pytest.raises(ValueError, match="unknown GNSS system"):
        F.B("X", 0)


def test_keys_describe():
    assert F.describe(F.X(12)) == "position 12"
    assert F.describe(F.V(3)) == "velocity 3"
    assert F.describe(F.D(0)) == "clock drift 0"
    assert F.describe(F.B("G", 12)) == "clock G 12"
    assert F.describe(F.B("C", 4)) == "clock C 4"


# ---------------------------------------------------------------------------- priors
def test_priors_zero_at_value_and_whitened():
    p = F.prior_point3(F.X(0), np.array([1.0, 2.0, 3.0]), np.diag([4.0, 4.0, 4.0]))
    v = gtsam.Values()
    v.insert(F.X(0), np.array([1.0, 2.0, 5.0]))
    assert p.error(v) == pytest.approx(0.5 * (2.0 / 2.0) ** 2)
    s = F.prior_scalar(F.B("G", 0), 1e-4, 1e-7)
    v.insert(F.B("G", 0), 1e-4 + 2e-7)
    assert s.error(v) == pytest.approx(0.5 * 4.0, rel=1e-6)
    b = F.between_point3(F.X(0), F.X(1), np.array([1.0, 0.0, 0.0]), np.eye(3))
    v.insert(F.X(1), np.array([2.0, 2.0, 5.0]))
    assert b.error(v) == pytest.approx(0.0, abs=1e-12)

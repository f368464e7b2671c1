"""Integrity before publication: garbage is not published as a fix, the epoch is counted as
failed with its reason and the estimator recovers instead of raising."""

from __future__ import annotations

import numpy as np
import pytest

from urbannav_gtsam.config import RunConfig, load_config
from urbannav_gtsam.datasets.synthetic import SyntheticDataset
from urbannav_gtsam.geodesy import ecef_to_lla, lla_to_ecef
from urbannav_gtsam.integrity import (
    HEIGHT,
    RESIDUALS,
    SOLVER,
    SPEED_H,
    IntegrityConfig,
    IntegrityGate,
)
from urbannav_gtsam.pipeline import Replay
from urbannav_gtsam.records import Estimate, GpsTime
from urbannav_gtsam.results import write_outputs


def _est(tow: float, e_m: float = 0.0, h_m: float = 10.0, sigma_m: float = 2.0) -> Estimate:
    lat, lon = np.radians(22.3), np.radians(114.18)
    pos = lla_to_ecef(lat, lon, h_m)
    east = np.array([-np.sin(lon), np.cos(lon), 0.0])
    return Estimate(GpsTime(2051, tow), pos + e_m * east, np.zeros(3), np.full(3, sigma_m))


def test_gate_bounds_speed_and_residuals():
    gate = IntegrityGate(IntegrityConfig(), platform="car")
    assert gate.check(_est(0.0)) is None
    assert gate.check(_est(1.0, h_m=16_000e3))[0] == HEIGHT
    assert gate.check(_est(1.0, h_m=-900.0))[0] == HEIGHT
    assert gate.check(_est(1.0, e_m=60.0)) is None  # 60 m/s: a fast car
    assert gate.check(_est(2.0, e_m=300.0))[0] == SPEED_H  # 240 m in 1 s
    assert gate.check(_est(2.0, e_m=120.0), residuals_m=np.full(8, 5.0)) is None
    assert (
        gate.check(_est(3.0, e_m=120.0), residuals_m=np.full(8, 3e4)) is None
    )  # a common clock offset
    spread = np.random.default_rng(0).uniform(-3e6, 3e6, 8)
    assert gate.check(_est(3.0, e_m=120.0), residuals_m=spread)[0] == RESIDUALS
    two_clocks = np.r_[np.full(4, 1e4), np.full(4, -2e4)] + np.arange(8)
    assert gate.check(_est(4.0, e_m=120.0), two_clocks, ["G"] * 4 + ["C"] * 4) is None
    uav = IntegrityGate(IntegrityConfig(), platform="uav")
    assert uav.check(_est(0.0)) is None and uav.check(_est(1.0, e_m=100.0))[0] == SPEED_H
    assert (
        IntegrityGate(IntegrityConfig(), None).max_h_mps == 70.0
    )  # unknown platform: the looser limits


def test_integrity_config_has_units_and_is_strict():
    cfg = RunConfig()
    assert (
        cfg.integrity.max_height_m == 10_000.0
        and cfg.integrity.car_max_horizontal_speed_mps == 70.0
    )
    assert cfg.integrity.uav_max_vertical_speed_mps == 15.0
    with pytest.raises(ValueError):
        RunConfig.model_validate({"integrity": {"max_height": 5}})


def _random_pseudoranges(ds: SyntheticDataset, first: int = 0, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    for ep in ds.gnss_epochs[first:]:
        ep.pseudorange_m[:] = rng.uniform(2.0e7, 2.6e7, len(ep.pseudorange_m))


def _heights(estimates) -> np.ndarray:
    return np.array([ecef_to_lla(np.asarray(e.pos_ecef_m, float))[2] for e in estimates])


@pytest.mark.parametrize("preset", ["gnss_fgo", "gnss_wls", "gnss_ekf"])
def test_random_pseudoranges_never_published(preset, tmp_path):
    """The issue's reproduction on synthetic data: a good start, then pseudoranges replaced by
    random plausible values (2.0e7-2.6e7 m). No published epoch above 10 km, no exception, the
    failures counted in metrics.json["faults"] and listed with their reason."""
    ds = SyntheticDataset(n_epochs=60)
    _random_pseudoranges(ds, first=20)
    cfg = load_config(preset)
    result = Replay(ds, cfg).run()
    for traj in (result.estimates, result.online):
        assert len(traj) >= 15
        assert np.all(np.abs(_heights(traj)) < 10_000.0)
    metrics = write_outputs(result, ds, cfg, tmp_path)
    n_failed = sum(v for k, v in metrics["faults"].items() if "integrity" in k)
    assert (
        n_failed >= 1
        and metrics["failed_epochs"]
        and metrics["failed_epochs"][0]["reason"].startswith("integrity")
    )


def test_all_random_pseudoranges_is_a_clean_failure():
    ds = SyntheticDataset(n_epochs=30)
    _random_pseudoranges(ds)
    result = Replay(ds, load_config("gnss_fgo")).run()
    assert np.all(np.abs(_heights(result.estimates)) < 10_000.0) if result.estimates else True


def test_solver_failure_restarts_the_estimator(monkeypatch):
    """gtsam's IndeterminantLinearSystem (a RuntimeError) inside an epoch: that epoch fails with a
    reason and the replay carries on with a fresh estimator."""
    from urbannav_gtsam.estimator.fgo import FactorGraphEstimator

    original = FactorGraphEstimator.add_epoch
    calls = {"n": 0}

    def flaky(self, prs, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 10:
            raise RuntimeError(
                "Indeterminant linear system detected while working near variable 7782220156096217406 "
                "(Symbol: c406)."
            )
        return original(self, prs, *args, **kwargs)

    monkeypatch.setattr(FactorGraphEstimator, "add_epoch", flaky)
    ds = SyntheticDataset(n_epochs=30)
    result = Replay(ds, load_config("gnss_fgo")).run()
    assert result.faults.get("skipped: " + SOLVER) == 1
    assert len(result.estimates) == 29 and len(result.estimators) == 2

"""The online outputs a navigation user gets: status/reason and protection levels per epoch,
fixed-lag trajectories, per-epoch latency (protection.py, lagged.py, outputs.py, metrics.py)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from urbannav_gtsam.config import OutputsConfig, load_config
from urbannav_gtsam.geodesy import LocalFrame, covariance_enu, enu_rotation, sigma_enu
from urbannav_gtsam.integrity import HEIGHT, RESIDUALS
from urbannav_gtsam.lagged import TOLERANCE_S, LagRecorder, lag_name
from urbannav_gtsam.metrics import misleading_stats
from urbannav_gtsam.outputs import (
    CSV_HEADER,
    CSV_HEADER_V1,
    read_trajectory_csv,
    write_trajectory_csv,
)
from urbannav_gtsam.protection import (
    FEW_SATELLITES,
    NO_GNSS_MOTION_MODEL,
    NO_GNSS_ODOMETRY,
    horizontal_major_sigma_m,
    k_factors,
    label,
    protection_levels,
    refused,
)
from urbannav_gtsam.records import Estimate, GpsTime

ORIGIN = np.array([-2418293.259, 5385974.0, 2405184.731])  # Hong Kong, ECEF [m]
K = k_factors(1e-7)


def _est(tow: float, n_sats: int = 8, sig=(1.0, 2.0, 3.0), cov=None) -> Estimate:
    return Estimate(
        GpsTime(2051, tow),
        ORIGIN + np.array([tow, 0.0, 0.0]),
        np.zeros(3),
        np.asarray(sig, float),
        n_sats=n_sats,
        cov_enu_m2=cov,
    )


# ------------------------------------------------------------------------ protection levels


def test_k_factors_at_1e7():
    kh, kv = k_factors(1e-7)
    assert kh == pytest.approx(math.sqrt(-2 * math.log(1e-7)))  # Rayleigh bound: 5.68
    assert kv == pytest.approx(5.3267, abs=1e-3)  # two-sided normal quantile
    with pytest.raises(ValueError):
        k_factors(0.0)


def test_hpl_uses_the_major_axis_with_the_cross_term():
    c = np.array([[4.0, 3.0, 0.0], [3.0, 4.0, 0.0], [0.0, 0.0, 9.0]])  # tilted ellipse
    e = _est(0.0, sig=np.sqrt(np.diag(c)), cov=c)
    major = math.sqrt(np.linalg.eigvalsh(c[:2, :2]).max())  # sqrt(7)
    assert horizontal_major_sigma_m(e) == pytest.approx(major)
    hpl, vpl = protection_levels(e, K)
    assert hpl == pytest.approx(K[0] * major) and vpl == pytest.approx(K[1] * 3.0)
    no_cov = _est(0.0, sig=np.sqrt(np.diag(c)))  # the sigmas alone: cross term 0
    assert horizontal_major_sigma_m(no_cov) == pytest.approx(2.0)
    assert math.isnan(protection_levels(_est(0.0, sig=(np.nan,) * 3), K)[0])


def test_hpl_bounds_gaussian_errors_at_the_stated_risk():
    """Sampled errors of an honest covariance exceed HPL / VPL at most at about the risk."""
    rng = np.random.default_rng(3)
    c = np.array([[9.0, -4.0, 1.0], [-4.0, 4.0, 0.0], [1.0, 0.0, 16.0]])
    k = k_factors(1e-2)  # a risk a sample can see
    hpl, vpl = protection_levels(_est(0.0, cov=c), k)
    err = rng.multivariate_normal(np.zeros(3), c, size=200_000)
    assert np.mean(np.hypot(err[:, 0], err[:, 1]) > hpl) <= 1e-2
    assert np.mean(np.abs(err[:, 2]) > vpl) == pytest.approx(1e-2, rel=0.1)


def test_covariance_enu_matches_the_sigmas():
    a = np.random.default_rng(0).normal(size=(3, 3))
    cov = a @ a.T
    enu = covariance_enu(cov, ORIGIN)
    np.testing.assert_allclose(np.sqrt(np.diag(enu)), sigma_enu(cov, ORIGIN))
    lat, lon = LocalFrame(ORIGIN).lat_rad, LocalFrame(ORIGIN).lon_rad
    r = enu_rotation(lat, lon)
    np.testing.assert_allclose(enu, r @ cov @ r.T, atol=1e-12)


def test_status_and_reason():
    assert (label(_est(0.0, 8), K).status, label(_est(0.0, 8), K).reason) == ("fix", "")
    assert label(_est(0.0, 0), K).reason == NO_GNSS_MOTION_MODEL
    few = label(_est(0.0, 3), K)
    assert (few.status, few.reason) == ("coast", FEW_SATELLITES)
    odo = label(_est(0.0, 0), K, coast_reason=NO_GNSS_ODOMETRY)
    assert (odo.status, odo.reason) == ("coast", NO_GNSS_ODOMETRY) and np.isfinite(odo.hpl_m)
    bad = _est(0.0)
    out = refused(bad, HEIGHT, K)
    assert (out.status, out.reason) == ("failed", "height_out_of_bounds") and bad.status == "fix"
    assert refused(bad, RESIDUALS, K).reason == "residuals_inconsistent"


def test_outputs_config_validates_lags():
    assert OutputsConfig(lags_s=[10, 2, 2]).lags_s == [2.0, 10.0]
    with pytest.raises(ValueError):
        OutputsConfig(lags_s=[-1])
    with pytest.raises(ValueError):
        OutputsConfig(integrity_risk_per_epoch=1.5)
    assert load_config("gnss_fgo").outputs.lags_s == [2.0, 10.0]


# ------------------------------------------------------------------------ the CSV files


def test_csv_carries_status_reason_and_protection_levels(tmp_path: Path):
    good = [label(_est(float(t)), K) for t in range(5)]
    good[2] = label(_est(2.0, 0), K, coast_reason=NO_GNSS_ODOMETRY)
    bad = [refused(_est(2.5), HEIGHT, K)]
    path = write_trajectory_csv(tmp_path / "t.csv", good, bad)
    lines = path.read_text().splitlines()
    assert lines[0] == CSV_HEADER and len(lines) == 7
    assert lines[4].split(",")[11:13] == ["failed", "height_out_of_bounds"]  # in time order
    back = read_trajectory_csv(path)
    assert [e.status for e in back] == ["fix", "fix", "coast", "fix", "fix"]
    assert back[2].reason == NO_GNSS_ODOMETRY and back[0].reason == ""
    assert back[1].hpl_m == pytest.approx(good[1].hpl_m, abs=1e-3)
    assert back[1].vpl_m == pytest.approx(good[1].vpl_m, abs=1e-3)
    every = read_trajectory_csv(path, include_failed=True)
    assert len(every) == 6 and every[3].status == "failed"


def test_reader_reads_files_written_before_the_integrity_columns(tmp_path: Path):
    p = tmp_path / "old.csv"
    row = "2051,1.000000,-2418293.259,5385974.000,2405184.731,22.3,114.18,10.0,1,2,3"
    p.write_text(CSV_HEADER_V1 + "\n" + row + "\n")
    (e,) = read_trajectory_csv(p)
    assert e.status == "fix" and e.reason == "" and math.isnan(e.hpl_m) and math.isnan(e.vpl_m)
    np.testing.assert_allclose(e.sigma_enu_m, [1, 2, 3])
    q = tmp_path / "short.csv"  # the new header, a row without the new fields
    q.write_text(CSV_HEADER + "\n" + row + "\n")
    assert read_trajectory_csv(q)[0].status == "fix"


# ------------------------------------------------------------------------ metrics


def test_misleading_epochs_are_counted():
    err = np.array([[3.0, 4.0, 0.0], [1.0, 0.0, 9.0], [0.0, 0.0, 0.0], [np.nan] * 3, [1, 1, 1]])
    pl = np.array([[4.9, 20.0], [10.0, 8.0], [1.0, 1.0], [1.0, 1.0], [np.nan, 1.0]])
    m = misleading_stats(err, pl)
    assert m["misleading_epochs"] == 2 and m["protected_epochs"] == 3
    assert m["misleading_share"] == pytest.approx(2 / 3)
    assert misleading_stats(err[3:4], pl[3:4])["misleading_share"] is None


# ------------------------------------------------------------------------ fixed lags


class _FakeGraph:
    """Answers ``lagged_estimate(k)`` with epoch k's position moved by the number of calls so far."""

    def __init__(self) -> None:
        self.calls: list[int] = []

    def lagged_estimate(self, k: int) -> Estimate:
        self.calls.append(k)
        return _est(float(k), sig=(0.5, 0.5, 1.0))


def test_lag_recorder_takes_each_epoch_l_seconds_later_and_flushes_at_the_end():
    rec, graph = LagRecorder([2.0], K), _FakeGraph()
    for k in range(6):  # tags a few ms off the whole second, as a receiver's
        online = label(_est(k + (0.003 if k % 2 else -0.002), 8), K)
        rec.record(online, graph, k)
        # epoch k - 2 is taken when epoch k arrives, though k - (k - 2) is 1.995 s
        assert graph.calls == list(range(max(k - 1, 0)))
    assert TOLERANCE_S > 0.005
    rec.flush(graph)
    assert graph.calls == list(range(6)) and len(rec.out[2.0]) == 6
    assert [e.time.tow for e in rec.out[2.0]] == sorted(e.time.tow for e in rec.out[2.0])
    assert rec.out[2.0][0].hpl_m == pytest.approx(K[0] * 0.5)  # from the lagged sigma
    causal = LagRecorder([2.0, 10.0], K)
    causal.record(label(_est(0.0), K))  # no graph: the online estimate, at once
    assert len(causal.out[2.0]) == len(causal.out[10.0]) == 1
    assert lag_name(2.0) == "lag2s" and lag_name(0.5) == "lag0.5s"


def test_a_replay_writes_the_online_outputs(tmp_path: Path):
    """A 40-epoch synthetic replay: lag files beside the online one, the same keys in
    metrics.json, per-epoch latency, status and protection levels in every trajectory file."""
    from urbannav_gtsam.datasets.synthetic import SyntheticDataset, make_open_sky_scenario
    from urbannav_gtsam.pipeline import Replay
    from urbannav_gtsam.results import ONLINE_KEYS, write_outputs

    cfg = load_config("gnss_fgo")
    ds = SyntheticDataset(scenario=make_open_sky_scenario(n_epochs=40, seed=2))
    result = Replay(ds, cfg).run()
    assert len(result.epoch_times_s) == 40
    assert sorted(result.lagged) == [2.0, 10.0]
    assert all(len(v) == len(result.online) for v in result.lagged.values())
    m = write_outputs(result, ds, cfg, tmp_path)
    for name in ("online", "lag2s", "lag10s"):
        assert set(ONLINE_KEYS) <= set(m[name]), name
        assert m[name]["availability"] == 1.0 and m[name]["protected_epochs"] > 0
    assert m["online"]["status"]["fix"] == 40
    assert m["latency_ms"]["epochs"] == 40 and m["latency_ms"]["p99"] >= m["latency_ms"]["p50"]
    assert m["misleading_share"] is not None
    disk = json.loads((tmp_path / "metrics.json").read_text())
    assert disk["lag10s"] == m["lag10s"]
    for f in ("trajectory.csv", "trajectory_online.csv", "trajectory_lag2s.csv"):
        rows = read_trajectory_csv(tmp_path / f)
        assert len(rows) == 40 and all(r.status == "fix" for r in rows), f
        assert all(np.isfinite(r.hpl_m) and np.isfinite(r.vpl_m) for r in rows), f
    # later knowledge is no worse on average than the online estimate here (open sky)
    assert m["lag10s"]["rmse_2d_m"] <= m["online"]["rmse_2d_m"] * 1.05


def test_a_refused_estimate_is_kept_as_a_failed_row(tmp_path: Path):
    """The gate's refusal of an epoch (here: 1000 km up) is listed with status ``failed`` and the
    gate's reason key in trajectory_online.csv, and not published (not in the online estimates)."""
    from urbannav_gtsam.datasets.synthetic import SyntheticDataset
    from urbannav_gtsam.navigator import Navigator

    ds = SyntheticDataset(n_epochs=5)
    nav = Navigator(load_config("gnss_fgo"), ds.context)
    up = _est(0.0)
    up.pos_ecef_m = ORIGIN * (1 + 1e6 / np.linalg.norm(ORIGIN))
    assert not nav._passes(up, None)
    (row,) = nav.result.refused_online
    assert (row.status, row.reason) == ("failed", "height_out_of_bounds")
    assert nav.result.online == [] and nav.result.failures[0].time == up.time
    path = write_trajectory_csv(tmp_path / "o.csv", nav.result.online, nav.result.refused_online)
    assert read_trajectory_csv(path) == []
    assert read_trajectory_csv(path, include_failed=True)[0].reason == "height_out_of_bounds"

"""Tests of the GNSS factor-graph estimator, the EKF baseline and the replay pipeline.

All on the built-in synthetic open-sky scenario (no atmosphere: the front-end runs with
``iono="none", tropo="none"``). Epoch 0 is initialised from ``first_fix`` with the clocks minus
c * clock_tag_offset_s, exactly as ``urbannav_gtsam.pipeline`` does.
"""

from __future__ import annotations

import dataclasses
import json
import logging

import gtsam
import numpy as np
import pytest
from cli_helpers import METRIC_KEYS

import factors as F
from urbannav_gtsam.config import load_config
from urbannav_gtsam.datasets.synthetic import SyntheticDataset, make_open_sky_scenario
from urbannav_gtsam.estimator import FactorGraphEstimator, FgoConfig, InlineExecutor
from urbannav_gtsam.estimator.ekf import GnssEkf
from urbannav_gtsam.estimator.executor import BatchJob, solve
from urbannav_gtsam.geodesy import LocalFrame
from urbannav_gtsam.gnss.config import GnssConfig
from urbannav_gtsam.gnss.frontend import GnssFrontEnd
from urbannav_gtsam.gnss.wls import first_fix
from urbannav_gtsam.pipeline import Replay, _clock_without_tag
from urbannav_gtsam.records import SPEED_OF_LIGHT, Estimate
from urbannav_gtsam.results import write_outputs

N_EPOCHS = 60


# ---------------------------------------------------------------------------- helpers
@pytest.fixture(scope="module")
def scenario():
    return make_open_sky_scenario(n_epochs=N_EPOCHS, seed=0)


@pytest.fixture(scope="module")
def frontend():
    return GnssFrontEnd(GnssConfig(iono="none", tropo="none"), None)


def _cfg(**batch) -> FgoConfig:
    cfg = FgoConfig()
    return cfg.model_copy(update={"batch": cfg.batch.model_copy(update=batch)})


def _feed(est, epochs, frontend, step=None):
    """Run epochs through ``est`` as the pipeline does; returns the online estimates."""
    out = []
    for k, ep in enumerate(epochs):
        if k == 0:
            fix = first_fix(ep, frontend)
            assert fix is not None
            prs = frontend.measurements(ep, fix.pos_ecef_m)
            clocks = _clock_without_tag(fix.clock_bias_m, prs.clock_tag_offset_s)
            if isinstance(est, GnssEkf):
                out.append(est.step(prs, fix.pos_ecef_m, clocks))
            else:
                out.append(est.add_epoch(prs, fix.pos_ecef_m, clocks, np.asarray(fix.covariance)))
            continue
        if isinstance(est, GnssEkf):
            pred = est.x[:3] + est.x[3:6] * (ep.time - est._t_prev)
        else:
            last = est.estimate()
            pred = last.pos_ecef_m + last.vel_ecef_mps * (ep.time - last.time)
        prs = frontend.measurements(ep, pred)
        assert prs is not None
        out.append(est.step(prs) if isinstance(est, GnssEkf) else est.add_epoch(prs))
    return out


def _errors(estimates, scenario, idx=None):
    """(2D, 3D) errors [m] of estimates against truth (same index order unless ``idx`` given)."""
    frame = LocalFrame(scenario.origin_ecef_m)
    idx = np.arange(len(estimates)) if idx is None else np.asarray(idx)
    p = np.array([e.pos_ecef_m for e in estimates])
    d = frame.to_enu(p) - frame.to_enu(scenario.truth.pos_ecef_m[idx])
    return np.linalg.norm(d[:, :2], axis=1), np.linalg.norm(d, axis=1)


def _positions(estimates) -> np.ndarray:
    return np.array([e.pos_ecef_m for e in estimates])


class RecordingExecutor(InlineExecutor):
    """Inline executor that keeps each submitted job (graph and initial values)."""

    def __init__(self):
        self.jobs: list[BatchJob] = []

    def submit(self, job):
        self.jobs.append(
            BatchJob(
                gtsam.NonlinearFactorGraph(job.graph),
                gtsam.Values(job.initial),
                job.last_epoch,
                job.solver,
                job.gnc_loss,
                job.gnc_inlier_probability,
                job.max_iterations,
                list(job.robust_factor_indices),
            )
        )
        return super().submit(job)


@pytest.fixture(scope="module")
def default_run(scenario, frontend):
    """Default FgoConfig (thread executor, re-solve every 100 epochs = only the final one)."""
    est = FactorGraphEstimator(FgoConfig())
    online = _feed(est, scenario.epochs, frontend)
    est.finish()
    return est, online


# ---------------------------------------------------------------------------- factor graph
def test_fgo_online_accuracy(default_run, scenario):
    est, online = default_run
    assert len(online) == N_EPOCHS
    e2, _ = _errors(online, scenario)
    assert np.median(e2) < 1.5
    assert est.recoveries == []


def test_fgo_smoothed_accuracy_and_velocity(default_run, scenario):
    est, _ = default_run
    sm = est.smoothed_trajectory()
    assert len(sm) == N_EPOCHS
    assert [e.time for e in sm] == scenario.truth.times
    _, e3 = _errors(sm, scenario)
    assert np.median(e3) < 1.0
    vel = np.array([e.vel_ecef_mps for e in sm])
    verr = np.linalg.norm(vel - scenario.truth_vel_ecef_mps, axis=1)
    # epoch 0 has no Doppler (the factor needs the bias at k-1) and the truth accelerates on a
    # circle (0.5 m/s^2): its velocity is only pinned by the motion model, so allow 1 m/s there
    assert verr[0] < 1.0
    assert np.all(verr[1:] < 0.5), np.round(verr, 3)
    assert np.median(verr) < 0.2


def test_fgo_smoothed_sigma_finite_positive(default_run):
    est, online = default_run
    for e in est.smoothed_trajectory():
        assert e.sigma_enu_m.shape == (3,)
        assert np.all(np.isfinite(e.sigma_enu_m)) and np.all(e.sigma_enu_m > 0)
    for e in online:
        assert np.all(np.isfinite(e.sigma_enu_m)) and np.all(e.sigma_enu_m > 0)


def test_fgo_clock_estimate_matches_truth(default_run, scenario):
    est, _ = default_run
    sm = est.smoothed_trajectory(with_sigma=False)
    for s in scenario.systems:
        got = np.array([e.clock_bias_m[s] for e in sm])
        truth = SPEED_OF_LIGHT * scenario.rx_clock_s[s]
        # the clock is estimated jointly with the position: metres, not kilometres
        assert np.median(np.abs(got - truth)) < 3.0


def test_fgo_batch_inline_merge_matches_direct_solve(scenario, frontend):
    rec = RecordingExecutor()
    est = FactorGraphEstimator(
        _cfg(executor="inline", every_n_epochs=20, final=False), executor=rec
    )
    _feed(
        est, scenario.epochs[:20], frontend
    )  # epoch 19 submits; inline -> done, merged on the next collect
    assert len(rec.jobs) == 1 and rec.jobs[0].last_epoch == 19
    est.finish()  # collects (merges) the pending result; no final solve
    assert len(est.batch_results) == 1
    res = est.batch_results[0]
    assert res.last_epoch == 19 and res.error_after <= res.error_before
    job = rec.jobs[0]
    assert job.graph.size() == est.graph.size()
    direct = solve(BatchJob(est.graph, job.initial, job.last_epoch))
    for k in range(20):
        d = np.linalg.norm(est.estimate(k).pos_ecef_m - direct.values.atPoint3(F.X(k)))
        assert d < 0.01, (k, d)
        dv = np.linalg.norm(est.estimate(k).vel_ecef_mps - direct.values.atPoint3(F.V(k)))
        assert dv < 0.01, (k, dv)


def test_fgo_batch_inline_during_replay(scenario, frontend):
    """Re-solves every 20 epochs are merged while epochs keep arriving (no final solve)."""
    est = FactorGraphEstimator(_cfg(executor="inline", every_n_epochs=20, final=False))
    online = _feed(est, scenario.epochs, frontend)
    # submitted after epochs 19 and 39 (and 59); merged at the next epoch
    assert len(est.batch_results) == 2
    assert [r.last_epoch for r in est.batch_results] == [19, 39]
    est.finish()
    assert [r.last_epoch for r in est.batch_results] == [19, 39, 59]
    assert est.recoveries == []
    e2, _ = _errors(online, scenario)
    assert np.median(e2) < 1.5
    # after merging the last re-solve, the estimate is the full LM solution
    final = est.batch_results[-1].values
    for k in range(N_EPOCHS):
        assert np.linalg.norm(est.estimate(k).pos_ecef_m - final.atPoint3(F.X(k))) < 0.01


def test_fgo_thread_executor_matches_inline(scenario, frontend):
    runs = {}
    for kind in ("inline", "thread"):
        est = FactorGraphEstimator(_cfg(executor=kind, every_n_epochs=20))
        _feed(est, scenario.epochs, frontend)
        est.finish()
        assert est.batch_results, kind
        assert est.batch_results[-1].last_epoch == N_EPOCHS - 1
        assert est.recoveries == []
        runs[kind] = _positions(est.smoothed_trajectory(with_sigma=False))
    d = np.linalg.norm(runs["thread"] - runs["inline"], axis=1)
    assert d.max() < 0.01, d.max()


def test_fgo_isam2_vs_batch_agreement_recorded(default_run):
    est, _ = default_run
    agree = getattr(est, "isam2_vs_batch_m", None)
    if agree is None:
        pytest.skip("estimator does not record isam2_vs_batch_m")
    assert agree.shape == (N_EPOCHS,)
    assert np.all(np.isfinite(agree)) and np.median(agree) < 0.5


# ---------------------------------------------------------------------------- GNC
OUTLIER_EPOCHS = range(20, 30)


def _outlier_epochs(scenario):
    """The scenario with +80 m on two satellites (the same two) in epochs 20..29."""
    bad = list(scenario.epochs[OUTLIER_EPOCHS[0]].sat_id[[1, 5]])
    epochs = []
    for k, ep in enumerate(scenario.epochs):
        if k in OUTLIER_EPOCHS:
            m = np.isin(ep.sat_id, bad)
            assert m.sum() == 2
            ep = dataclasses.replace(ep, pseudorange_m=ep.pseudorange_m + 80.0 * m)
        epochs.append(ep)
    return epochs, bad


@pytest.fixture(scope="module")
def gnc_run(scenario, frontend):
    epochs, bad = _outlier_epochs(scenario)
    cfg = _cfg(solver="gnc", executor="inline", every_n_epochs=20)
    est = FactorGraphEstimator(cfg)
    _feed(est, epochs, frontend)
    est.finish()
    return est, bad


def test_gnc_uses_linear_motion_and_runs(gnc_run, scenario):
    est, _ = gnc_run
    assert est.cfg.use_linear_motion is True
    assert _cfg(solver="lm").use_linear_motion is False
    kinds = {type(est.graph.at(i)).__name__ for i in range(est.graph.size())}
    assert "WnoaMotionFactorPoint3" not in kinds
    motion = [
        est.graph.at(i)
        for i in range(est.graph.size())
        if isinstance(est.graph.at(i), gtsam.LinearContainerFactor)
        and F.X(1) in est.graph.at(i).keys()  # noqa: SIM118 (a gtsam factor is not a container)
    ]
    assert motion, "no linear constant-velocity factor on x1"
    _, e3 = _errors(est.smoothed_trajectory(with_sigma=False), scenario)
    assert e3.max() < 2.0


def _outlier_weights(est, bad) -> tuple[np.ndarray, np.ndarray]:
    """Inlier weights of the injected outliers, and of every other pseudorange."""
    out_w, in_w = [], []
    for k, lab in enumerate(est.satellite_labels()):
        m = np.isin(lab.sat_id, bad) & (k in OUTLIER_EPOCHS)
        out_w += list(lab.weight[m])
        in_w += list(lab.weight[~m])
    return np.asarray(out_w), np.asarray(in_w)


def test_gnc_batch_succeeds_and_rejects_outliers(gnc_run, scenario):
    """GNC over LM actually runs (its graph holds LinearContainerFactors) and zeroes the +80 m ranges."""
    est, bad = gnc_run
    assert est.recoveries == [], est.recoveries
    assert est.batch_results and est.batch_results[-1].weights is not None
    out_w, in_w = _outlier_weights(est, bad)
    assert len(out_w) == 2 * len(OUTLIER_EPOCHS)
    assert np.all(out_w < 0.5)
    assert np.mean(in_w > 0.5) > 0.9
    _, e3 = _errors(est.smoothed_trajectory(with_sigma=False), scenario)
    assert e3.max() < 2.0


def test_robust_kernel_weights_flag_outliers(scenario, frontend):
    """With LM (no GNC) the Cauchy kernel weights still flag the +80 m pseudoranges."""
    epochs, bad = _outlier_epochs(scenario)
    est = FactorGraphEstimator(_cfg(executor="inline", every_n_epochs=0))
    _feed(est, epochs, frontend)
    est.finish()
    assert est.recoveries == []
    out_w, in_w = _outlier_weights(est, bad)
    assert np.all(out_w < 0.5)
    assert np.mean(in_w > 0.5) > 0.9
    _, e3 = _errors(est.smoothed_trajectory(with_sigma=False), scenario)
    assert e3.max() < 2.0


# ---------------------------------------------------------------------------- clock tags
def test_clock_tag_jumps(scenario, frontend):
    """Receiver tags off the grid by -4 ms / +3 ms, pseudoranges longer by c*offset (as a receiver does)."""
    offsets = {
        0: -0.004,
        1: -0.004,
        10: -0.004,
        11: -0.004,
        12: -0.004,
        30: 0.003,
        31: 0.003,
        45: -0.004,
    }
    epochs = []
    for k, ep in enumerate(scenario.epochs):
        off = offsets.get(k, 0.0)
        if off:
            ep = dataclasses.replace(
                ep, time=ep.time.add(off), pseudorange_m=ep.pseudorange_m + SPEED_OF_LIGHT * off
            )
        epochs.append(ep)
    # the front-end turns the tag into clock_tag_offset_s
    prs = frontend.measurements(epochs[10], scenario.truth.pos_ecef_m[10])
    assert prs.clock_tag_offset_s == pytest.approx(-0.004, abs=1e-9)

    est = FactorGraphEstimator(_cfg(executor="inline", every_n_epochs=20))
    online = _feed(est, epochs, frontend)
    assert est.recoveries == []
    e2, e3 = _errors(online, scenario)
    assert np.median(e2) < 1.5 and e3.max() < 5.0
    est.finish()
    assert est.recoveries == []
    sm = est.smoothed_trajectory(with_sigma=False)
    _, e3s = _errors(sm, scenario)
    assert e3s.max() < 2.0
    # the clock held in the graph is the smooth one: no c * 4 ms (1200 km) steps
    bias = np.array([e.clock_bias_m["G"] for e in sm])
    assert np.max(np.abs(np.diff(bias))) < 10.0
    assert np.median(np.abs(bias - SPEED_OF_LIGHT * scenario.rx_clock_s["G"])) < 3.0


def test_clock_tag_on_pseudorange_set(scenario, frontend):
    """Same, rebuilding the PseudorangeSet directly (tag moved, clock_tag_offset_s set, ranges + c*offset)."""
    offsets = {5: -0.004, 6: -0.004, 20: 0.003}
    est = FactorGraphEstimator(_cfg(executor="inline", every_n_epochs=0))
    online = []
    for k, ep in enumerate(scenario.epochs[:30]):
        if k == 0:
            fix = first_fix(ep, frontend)
            prs = frontend.measurements(ep, fix.pos_ecef_m)
            online.append(
                est.add_epoch(
                    prs,
                    fix.pos_ecef_m,
                    _clock_without_tag(fix.clock_bias_m, prs.clock_tag_offset_s),
                )
            )
            continue
        last = est.estimate()
        prs = frontend.measurements(ep, last.pos_ecef_m + last.vel_ecef_mps * (ep.time - last.time))
        off = offsets.get(k, 0.0)
        if off:
            prs = dataclasses.replace(
                prs,
                time=prs.time.add(off),
                clock_tag_offset_s=off,
                pseudorange_m=prs.pseudorange_m + SPEED_OF_LIGHT * off,
            )
        online.append(est.add_epoch(prs))
    est.finish()
    assert est.recoveries == []
    _, e3 = _errors(est.smoothed_trajectory(with_sigma=False), scenario, idx=range(30))
    assert e3.max() < 2.0


# ---------------------------------------------------------------------------- library API
def test_library_api(scenario, frontend):
    est = FactorGraphEstimator(_cfg(executor="inline", every_n_epochs=0, final=False))
    assert est.num_epochs == 0
    online = _feed(est, scenario.epochs[:10], frontend)
    assert est.num_epochs == 10
    assert all(isinstance(e, Estimate) for e in online)
    assert [e.time for e in online] == scenario.truth.times[:10]
    assert all(e.n_sats >= 4 for e in online)
    last = est.estimate()
    assert isinstance(last, Estimate) and last.time == scenario.epochs[9].time
    assert last.pos_ecef_m.shape == (3,) and last.vel_ecef_mps.shape == (3,)
    assert set(last.clock_bias_m) == set(scenario.systems)
    assert est.estimate(3).time == scenario.epochs[3].time
    for k in (0, 5, None):
        cov = est.covariance(k)
        assert cov.shape == (3, 3)
        np.testing.assert_allclose(cov, cov.T, atol=1e-9 * np.abs(cov).max())
        assert np.all(np.linalg.eigvalsh(0.5 * (cov + cov.T)) > 0)
    assert len(est.online_trajectory()) == 10
    assert len(est.update_times_s) == 10
    est.finish()


def test_first_epoch_needs_first_fix(scenario, frontend):
    est = FactorGraphEstimator(_cfg(executor="inline"))
    prs = frontend.measurements(scenario.epochs[0], scenario.truth.pos_ecef_m[0])
    with pytest.raises(ValueError, match="first fix"):
        est.add_epoch(prs)
    assert est.num_epochs == 0


def test_non_increasing_time_raises(scenario, frontend):
    est = FactorGraphEstimator(_cfg(executor="inline", every_n_epochs=0, final=False))
    _feed(est, scenario.epochs[:3], frontend)
    for ep in (scenario.epochs[2], scenario.epochs[1]):
        prs = frontend.measurements(ep, scenario.truth.pos_ecef_m[2])
        with pytest.raises(ValueError, match="not after"):
            est.add_epoch(prs)
    assert est.num_epochs == 3
    # the estimator is still usable afterwards
    prs = frontend.measurements(scenario.epochs[3], scenario.truth.pos_ecef_m[3])
    assert isinstance(est.add_epoch(prs), Estimate)


# ---------------------------------------------------------------------------- EKF
def test_ekf_accuracy(scenario, frontend):
    ekf = GnssEkf()
    out = _feed(ekf, scenario.epochs, frontend)
    assert len(out) == N_EPOCHS
    e2, _ = _errors(out, scenario)
    assert np.median(e2) < 2.0
    assert all(np.all(np.isfinite(e.sigma_enu_m)) for e in out)


def test_ekf_first_epoch_needs_fix(scenario, frontend):
    prs = frontend.measurements(scenario.epochs[0], scenario.truth.pos_ecef_m[0])
    with pytest.raises(ValueError):
        GnssEkf().step(prs)


# ---------------------------------------------------------------------------- pipeline
@pytest.fixture(scope="module")
def dataset40():
    return SyntheticDataset(n_epochs=40)


@pytest.mark.parametrize(
    "preset,method", [("gnss_wls", "wls"), ("gnss_ekf", "ekf"), ("gnss_fgo", "fgo")]
)
def test_pipeline_replay_and_outputs(preset, method, dataset40, tmp_path):
    cfg = load_config(preset)
    assert cfg.method == method
    result = Replay(dataset40, cfg).run()
    assert len(result.estimates) == 40
    assert len(result.online) == 40
    assert result.skipped == []
    assert [e.time for e in result.estimates] == [ep.time for ep in dataset40.gnss_epochs]
    metrics = write_outputs(result, dataset40, cfg, tmp_path)
    for name in ("trajectory.csv", "trajectory_tum.txt", "metrics.json"):
        assert (tmp_path / name).is_file() and (tmp_path / name).stat().st_size > 0, name
    data = json.loads((tmp_path / "metrics.json").read_text())
    missing = [k for k in METRIC_KEYS if k not in data]
    assert not missing, missing
    assert data["dataset"] == dataset40.name and data["config"] == preset
    assert data["epochs"] == 40 and data["availability"] == pytest.approx(1.0)
    assert data["rmse_2d_m"] < 3.0 and data["rmse_3d_m"] < 5.0
    assert data["regions"] == {}
    assert metrics["rmse_2d_m"] == pytest.approx(data["rmse_2d_m"])
    lines = (tmp_path / "trajectory_tum.txt").read_text().strip().splitlines()
    assert len([ln for ln in lines if not ln.startswith("#")]) == 40


def _three_satellite_epoch(k: int = 20):
    ds = SyntheticDataset(n_epochs=40)
    ep = ds.gnss_epochs[k]
    mask = np.zeros(len(ep), bool)
    mask[:3] = True
    ds.gnss_epochs[k] = ep.select(mask)
    assert len(ds.gnss_epochs[k]) == 3
    return ds, ep


def test_pipeline_skips_epoch_with_three_satellites(caplog):
    """A single-point fix needs 4 satellites: WLS logs and skips the epoch."""
    ds, ep = _three_satellite_epoch()
    with caplog.at_level(logging.INFO):
        result = Replay(ds, load_config("gnss_wls")).run()
    assert [t for t, _ in result.skipped] == [str(ep.time)]
    assert len(result.estimates) == 39
    assert str(ep.time.tow) in caplog.text or f"{ep.time.tow:.3f}" in caplog.text


@pytest.mark.parametrize("preset", ["gnss_ekf", "gnss_fgo"])
def test_running_estimator_uses_epoch_with_three_satellites(preset):
    """Once an estimator runs, the motion model carries an epoch with 3 (or fewer) satellites."""
    ds, _ep = _three_satellite_epoch()
    result = Replay(ds, load_config(preset)).run()
    assert result.skipped == [] and len(result.estimates) == 40


def test_pipeline_time_gap_restarts_estimator():
    ds = SyntheticDataset(n_epochs=60)
    ds.gnss_epochs = ds.gnss_epochs[:10] + ds.gnss_epochs[45:]  # a 36 s gap > max_gap_s (30 s)
    cfg = load_config("gnss_fgo")
    result = Replay(ds, cfg).run()
    assert len(result.estimators) == 2
    assert [est.num_epochs for est in result.estimators] == [10, 15]
    assert len(result.estimates) == 25 and result.skipped == []


@pytest.mark.parametrize("preset", ["gnss_wls", "gnss_ekf", "gnss_fgo"])
def test_pipeline_repeated_epoch_skipped(preset):
    ds = SyntheticDataset(n_epochs=20)
    ds.gnss_epochs.insert(5, ds.gnss_epochs[4])
    result = Replay(ds, load_config(preset)).run()
    assert len(result.estimates) == 20
    assert result.skipped == [(str(ds.gnss_epochs[4].time), "time does not increase")]


def test_fgo_system_appears_and_vanishes(scenario, frontend):
    """BeiDou missing for epochs 0-4 (its clock chain starts at 5) and 20-24 (the chain carries on)."""
    epochs = [
        ep.select(ep.system == "G") if (k < 5 or 20 <= k < 25) else ep
        for k, ep in enumerate(scenario.epochs)
    ]
    est = FactorGraphEstimator(_cfg(executor="inline", every_n_epochs=20))
    online = _feed(est, epochs, frontend)
    assert set(online[2].clock_bias_m) == {"G"}
    assert set(online[10].clock_bias_m) == {"G", "C"}
    est.finish()
    assert est.recoveries == []
    sm = est.smoothed_trajectory(with_sigma=False)
    _, e3 = _errors(sm, scenario)
    assert e3.max() < 2.0
    isb = np.array([e.clock_bias_m["C"] - e.clock_bias_m["G"] for e in sm[5:]])
    assert (
        np.median(np.abs(isb - SPEED_OF_LIGHT * 2.0e-8)) < 2.0
    )  # the scenario's BeiDou inter-system bias


def test_fgo_linear_motion_matches_native(scenario, frontend):
    """linear_motion=True (LinearContainerFactor) gives the same LM solution as the native WNOA factor."""
    runs = []
    for linear in (False, True):
        cfg = _cfg(executor="inline", every_n_epochs=0).model_copy(update={"linear_motion": linear})
        assert cfg.use_linear_motion is linear
        est = FactorGraphEstimator(cfg)
        _feed(est, scenario.epochs[:30], frontend)
        est.finish()
        runs.append(_positions(est.smoothed_trajectory(with_sigma=False)))
    assert np.max(np.linalg.norm(runs[0] - runs[1], axis=1)) < 0.01


def test_fgo_qr_factorization(scenario, frontend):
    cfg = FgoConfig.model_validate(
        {"isam2": {"factorization": "qr"}, "batch": {"executor": "inline"}}
    )
    est = FactorGraphEstimator(cfg)
    online = _feed(est, scenario.epochs[:30], frontend)
    assert est.recoveries == []
    e2, _ = _errors(online, scenario)
    assert np.median(e2) < 1.5


def test_satellite_labels_residuals(scenario, frontend):
    """Labels carry each pseudorange's residual [m] at the estimate: +80 m outliers stand out."""
    epochs, bad = _outlier_epochs(scenario)
    est = FactorGraphEstimator(_cfg(executor="inline", every_n_epochs=0))
    _feed(est, epochs, frontend)
    est.finish()
    labels = est.satellite_labels()
    assert len(labels) == est.num_epochs
    k = OUTLIER_EPOCHS[0]
    m = np.isin(labels[k].sat_id, bad)
    assert np.all(labels[k].residual_m[m] > 50.0)
    assert np.all(np.abs(labels[k].residual_m[~m]) < 10.0)
    assert labels[k].elevation_rad.shape == labels[k].sat_id.shape


def test_isam2_failure_is_recovered(scenario, frontend, caplog, monkeypatch):
    """An iSAM2 update that throws (e.g. an indeterminant system) is logged and rebuilt with QR."""
    est = FactorGraphEstimator(_cfg(executor="inline", every_n_epochs=0))
    calls = {"n": 0}

    class Flaky:
        def __init__(self, inner):
            self._inner = inner

        def update(self, *a, **kw):
            calls["n"] += 1
            if calls["n"] == 6:
                raise RuntimeError(
                    "Indeterminant linear system detected while working near variable x5"
                )
            return self._inner.update(*a, **kw)

        def __getattr__(self, name):
            return getattr(self._inner, name)

    est._isam = Flaky(est._isam)
    with caplog.at_level(logging.WARNING, logger="urbannav_gtsam.estimator"):
        _feed(est, scenario.epochs[:20], frontend)
    assert est.recoveries and "Indeterminant" in est.recoveries[0]
    assert any("rebuilding with QR" in r.getMessage() for r in caplog.records)
    assert est.num_epochs == 20
    e2, _ = _errors(est.online_trajectory(), scenario)
    assert np.median(e2) < 2.0

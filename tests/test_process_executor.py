"""The periodic re-solve in a worker process with its own copy of the graph (``executor: process``)."""

from __future__ import annotations

import logging
import time

import gtsam
import numpy as np
import pytest

import factors as F
from urbannav_gtsam.config import load_config
from urbannav_gtsam.datasets import open_dataset
from urbannav_gtsam.estimator import fgo
from urbannav_gtsam.estimator.executor import BatchJob, ThreadExecutor, job_graph, solve
from urbannav_gtsam.estimator.process import ProcessExecutor
from urbannav_gtsam.metrics import latency_stats
from urbannav_gtsam.pipeline import Replay


def _replay(path, executor: str):
    cfg = load_config("gnss_fgo")
    cfg.fgo.batch.executor = executor
    cfg.fgo.batch.every_n_epochs = 8
    cfg.fgo.batch.merge_lag_epochs = 3
    ds = open_dataset(path, systems=tuple(cfg.gnss.systems))
    return Replay(ds, cfg).run()


def test_replay_with_the_worker_process_matches_the_thread(short_flight, caplog) -> None:
    """Re-solves in the worker merge at the same epochs as the thread's: the same trajectory;
    the worker solved them (no fall-back to the local thread)."""
    with caplog.at_level(logging.WARNING):
        thread, proc = _replay(short_flight, "thread"), _replay(short_flight, "process")
    assert "local thread from now on" not in caplog.text
    est = proc.estimators[0]
    assert est._executor.solved_in_worker >= 3
    assert len(est.batch_results) == len(thread.estimators[0].batch_results) >= 3
    for a, b in zip(thread.online, proc.online, strict=True):
        assert np.linalg.norm(a.pos_ecef_m - b.pos_ecef_m) < 1e-6
    for a, b in zip(thread.estimates, proc.estimates, strict=True):
        assert np.linalg.norm(a.pos_ecef_m - b.pos_ecef_m) < 1e-6
    assert not est.recoveries
    assert len(proc.epoch_waits_s) == len(proc.epoch_times_s)


def _chain(n: int, kernel=None) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
    """A prior and between factors on Point3 keys X(0..n-1) (with ``kernel`` on the betweens)."""
    noise = gtsam.noiseModel.Isotropic.Sigma(3, 0.5)
    if kernel is not None:
        noise = gtsam.noiseModel.Robust.Create(kernel, noise)
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    rng = np.random.default_rng(1)
    graph.add(F.prior_point3(F.X(0), np.zeros(3), np.eye(3)))
    values.insert(F.X(0), np.zeros(3))
    for i in range(1, n):
        graph.add(gtsam.BetweenFactorPoint3(F.X(i - 1), F.X(i), np.array([1.0, 0, 0]), noise))
        values.insert(F.X(i), np.array([i, 0, 0]) + rng.normal(size=3))
    return graph, values


def _same(a, b, n: int) -> float:
    return max(
        np.linalg.norm(a.values.atPoint3(F.X(i)) - b.values.atPoint3(F.X(i))) for i in range(n)
    )


def test_the_copy_follows_appends_and_replacements() -> None:
    """Synced in pieces (appended factors, a replaced one), the worker solves what a local
    solve of the final graph gives."""
    graph, values = _chain(30)
    ex = ProcessExecutor()
    try:
        part = gtsam.NonlinearFactorGraph()
        for i in range(12):
            part.add(graph.at(i))
        ex.sync(part, values, [])
        ex.sync(graph, values, [])
        moved = gtsam.BetweenFactorPoint3(
            F.X(4), F.X(5), np.array([2.0, 0, 0]), gtsam.noiseModel.Isotropic.Sigma(3, 0.5)
        )
        graph.replace(5, moved)
        ex.sync(graph, values, [5])
        job = BatchJob(gtsam.NonlinearFactorGraph(graph), gtsam.Values(values), 29)
        got = ex.submit(job).result(timeout=120)
        assert ex.solved_in_worker == 1
        assert _same(got, solve(job), 30) < 1e-9
    finally:
        ex.shutdown()


def test_a_job_before_any_sync_is_solved_locally() -> None:
    """No child is started for a replay's only (final) solve."""
    graph, values = _chain(10)
    ex = ProcessExecutor()
    job = BatchJob(graph, values, 9)
    got = ex.submit(job).result(timeout=60)
    ex.shutdown()
    assert ex.solved_locally == 1 and ex.solved_in_worker == 0
    assert _same(got, solve(job), 10) == 0.0


def test_a_worker_that_dies_leaves_no_job_unsolved(caplog) -> None:
    graph, values = _chain(20)
    ex = ProcessExecutor()
    try:
        ex.sync(graph, values, [])
        ex._proc.kill()
        ex._proc.wait()
        job = BatchJob(graph, values, 19)
        with caplog.at_level(logging.WARNING):
            got = ex.submit(job).result(timeout=60)
        assert _same(got, solve(job), 20) == 0.0
        assert "exited" in caplog.text or "local thread" in caplog.text
    finally:
        ex.shutdown()


def test_a_factor_that_does_not_serialise_faithfully_is_solved_locally(caplog) -> None:
    """GTSAM 4.3's Tukey kernel comes back from serialisation with another threshold: the graph
    is not sent, the job is solved in the local thread, and the log says so."""
    graph, values = _chain(10, gtsam.noiseModel.mEstimator.Tukey.Create(4.685))
    ex = ProcessExecutor()
    with caplog.at_level(logging.WARNING):
        ex.sync(graph, values, [])
        got = ex.submit(BatchJob(graph, values, 9)).result(timeout=60)
    ex.shutdown()
    assert "Tukey" in caplog.text and ex.solved_in_worker == 0
    assert _same(got, solve(BatchJob(graph, values, 9)), 10) == 0.0


def test_job_graph_excludes_and_strips() -> None:
    graph, values = _chain(6, gtsam.noiseModel.mEstimator.Cauchy.Create(1.0))
    lm = BatchJob(graph, values, 5, exclude=frozenset({2, 3}))
    assert job_graph(lm).size() == graph.size() - 2
    gnc = BatchJob(graph, values, 5, solver="gnc", robust_factor_indices=[1, 2], strip_robust=True)
    g = job_graph(gnc)
    assert g.size() == graph.size()
    kinds = [isinstance(g.at(i).noiseModel(), gtsam.noiseModel.Robust) for i in range(g.size())]
    assert kinds == [False, False, False, True, True, True]
    with pytest.raises(ValueError, match="cannot exclude"):
        solve(BatchJob(graph, values, 5, solver="gnc", exclude=frozenset({1})))


def test_latency_leaves_out_the_waits_and_reports_them() -> None:
    s = latency_stats([0.010, 0.020, 0.530], [0.0, 0.0, 0.500])
    assert s["max"] == pytest.approx(30.0) and s["waited"] == {
        "epochs": 1,
        "total": pytest.approx(500.0),
        "max": pytest.approx(500.0),
    }
    assert "waited" not in latency_stats([0.01])


class _SlowExecutor(ThreadExecutor):
    """A thread executor whose solves take at least 0.4 s (the sleep releases the GIL)."""

    def submit(self, job):
        def slow():
            time.sleep(0.4)
            return solve(job)

        return self._pool.submit(slow)


def test_a_replay_that_outruns_its_re_solve_reports_the_wait(short_flight, monkeypatch) -> None:
    """An epoch at which a re-solve is due but not done waits for it: the wait is recorded per
    epoch and metrics' latency leaves it out and reports it under ``waited``."""
    monkeypatch.setattr(fgo, "make_executor", lambda kind, address=None: _SlowExecutor())
    cfg = load_config("gnss_fgo")
    cfg.fgo.batch.every_n_epochs, cfg.fgo.batch.merge_lag_epochs = 10, 1
    res = Replay(open_dataset(short_flight, systems=tuple(cfg.gnss.systems)), cfg).run()
    waits = np.asarray(res.epoch_waits_s)
    assert len(waits) == len(res.epoch_times_s) and np.sum(waits > 0.2) >= 2
    stats = latency_stats(res.epoch_times_s, res.epoch_waits_s)
    assert stats["waited"]["epochs"] >= 2
    assert stats["waited"]["total"] == pytest.approx(1e3 * waits.sum())
    assert stats["mean"] == pytest.approx(1e3 * np.mean(np.asarray(res.epoch_times_s) - waits))

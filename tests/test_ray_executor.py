"""The periodic re-solve on a Ray worker: the graph's codec, and a replay that matches the thread executor."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

import factors as F
from urbannav_gtsam.config import load_config
from urbannav_gtsam.datasets import open_dataset
from urbannav_gtsam.estimator.executor import BatchJob, solve
from urbannav_gtsam.pipeline import Replay


def _replay(path, executor: str, linear_motion: bool | None = None):
    cfg = load_config("gnss_fgo")
    cfg.fgo.batch.executor = executor
    cfg.fgo.batch.every_n_epochs = 8
    cfg.fgo.batch.merge_lag_epochs = 3
    cfg.fgo.linear_motion = linear_motion
    ds = open_dataset(path, systems=tuple(cfg.gnss.systems))
    return Replay(ds, cfg).run()


@pytest.mark.parametrize("linear_motion", [True, False])
def test_codec_round_trip_solves_the_same(short_flight, linear_motion) -> None:
    """Every factor kind of the GNSS graph (native pseudorange/Doppler with robust models, priors,
    linear containers with clock doubles, WNOA motion) survives the codec: same error, same LM result."""
    pytest.importorskip("ray")
    from urbannav_gtsam.estimator.remote import decode_job, encode_job

    cfg = load_config("gnss_fgo")
    cfg.fgo.batch.final, cfg.fgo.batch.every_n_epochs, cfg.fgo.linear_motion = (
        False,
        0,
        linear_motion,
    )
    est = (
        Replay(open_dataset(short_flight, systems=tuple(cfg.gnss.systems)), cfg).run().estimators[0]
    )
    est._refresh_values()
    kinds = {type(est.graph.at(i)).__name__ for i in range(est.graph.size())}
    assert {"PseudorangeFactor", "DopplerFactor"} <= kinds
    assert ("LinearContainerFactor" if linear_motion else "WnoaMotionFactorPoint3") in kinds
    job = BatchJob(
        gtsam.NonlinearFactorGraph(est.graph), gtsam.Values(est._values), est.num_epochs - 1
    )
    back = decode_job(encode_job(job))
    assert back.graph.size() == job.graph.size()
    assert back.graph.error(back.initial) == pytest.approx(job.graph.error(job.initial), rel=1e-12)
    a, b = solve(job), solve(back)
    d = max(
        np.linalg.norm(a.values.atPoint3(F.X(k)) - b.values.atPoint3(F.X(k)))
        for k in range(est.num_epochs)
    )
    assert d < 1e-6 and a.iterations == b.iterations


def test_replay_with_ray_executor_matches_thread(short_flight, ray_local, caplog) -> None:
    """With merge_lag_epochs set, re-solves on Ray merge at the same epochs as the thread's: same trajectory."""
    thread, ray_ = _replay(short_flight, "thread"), _replay(short_flight, "ray")
    assert "not sent to Ray" not in caplog.text  # every re-solve went to a Ray worker
    assert len(ray_.estimators[0].batch_results) == len(thread.estimators[0].batch_results) >= 3
    assert len(ray_.estimates) == len(thread.estimates)
    for a, b in zip(thread.estimates, ray_.estimates):
        assert np.linalg.norm(a.pos_ecef_m - b.pos_ecef_m) < 1e-6
    for a, b in zip(thread.online, ray_.online):
        assert np.linalg.norm(a.pos_ecef_m - b.pos_ecef_m) < 1e-6
    assert not ray_.estimators[0].recoveries  # no re-solve failed over to the iSAM2 estimate


def test_a_factor_that_does_not_round_trip_is_solved_locally(ray_local, caplog) -> None:
    """GTSAM's Tukey kernel comes back from serialisation with another threshold: the Ray
    executor refuses to send it, solves that job in its local thread and says so."""
    from urbannav_gtsam.estimator.remote import (
        RayExecutor,
        RemoteSolveError,
        encode_job,
    )

    graph = gtsam.NonlinearFactorGraph()
    graph.add(F.position(F.X(0), np.zeros(3), np.eye(3)))
    graph.add(
        F.between_point3(F.X(0), F.X(1), np.ones(3), np.eye(3) * 0.1, kernel="tukey", kernel_k=3.0)
    )
    values = gtsam.Values()
    values.insert(F.X(0), np.full(3, 0.5))
    values.insert(F.X(1), np.array([2.0, 0.0, 1.0]))
    job = BatchJob(graph, values, 1)
    with pytest.raises(RemoteSolveError, match="Tukey"):
        encode_job(job)
    ex = RayExecutor()
    got = ex.submit(job).result()
    ex.shutdown()
    want = solve(BatchJob(graph, gtsam.Values(values), 1))
    assert "solved in a local thread" in caplog.text
    np.testing.assert_allclose(got.values.atPoint3(F.X(1)), want.values.atPoint3(F.X(1)), atol=1e-9)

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
    cfg.fgo.batch.final, cfg.fgo.batch.every_n_epochs, cfg.fgo.linear_motion = False, 0, linear_motion
    est = Replay(open_dataset(short_flight, systems=tuple(cfg.gnss.systems)), cfg).run().estimators[0]
    est._refresh_values()
    kinds = {type(est.graph.at(i)).__name__ for i in range(est.graph.size())}
    assert {"PseudorangeFactor", "DopplerFactor"} <= kinds
    assert ("LinearContainerFactor" if linear_motion else "WnoaMotionFactorPoint3") in kinds
    job = BatchJob(gtsam.NonlinearFactorGraph(est.graph), gtsam.Values(est._values), est.num_epochs - 1)
    back = decode_job(encode_job(job))
    assert back.graph.size() == job.graph.size()
    assert back.graph.error(back.initial) == pytest.approx(job.graph.error(job.initial), rel=1e-12)
    a, b = solve(job), solve(back)
    d = max(np.linalg.norm(a.values.atPoint3(F.X(k)) - b.values.atPoint3(F.X(k))) for k in range(est.num_epochs))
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

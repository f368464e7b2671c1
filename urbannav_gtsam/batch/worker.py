"""What runs inside a sweep's Ray tasks (plain functions; Ray itself is in ``runner``).

:func:`make_dataset` simulates one dataset into its folder (a temporary sibling renamed into
place, so an interrupted batch never leaves half a dataset); :func:`run_job` replays one job the
way ``urbannav replay`` does (``open_dataset``, the config, ``Replay``, ``write_outputs``) into
its job folder and never raises: an exception becomes ``status: failed`` with its message.
"""

from __future__ import annotations

import logging
import os
import shutil
import time
import traceback
from pathlib import Path

from ..estimator.remote import SINGLE_THREAD_ENV
from .jobs import DatasetSource, Job


def _message(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}"[:500]


def make_dataset(source: DatasetSource) -> dict:
    """Simulate ``source`` into ``source.folder`` unless a complete one is there; returns
    ``{"ok", "error", "runtime_s", "made"}``."""
    from ..datasets.simulated import is_simulated_folder

    t0 = time.perf_counter()
    target = Path(source.folder)
    if is_simulated_folder(target):
        return {"ok": True, "error": None, "runtime_s": 0.0, "made": False}
    try:
        from ..sim import (  # the simulator is a leaf: only a sweep of simulated data loads it
            SimConfig,
            simulate,
        )

        sim = source.simulate
        cfg = SimConfig.model_validate(sim["config"])
        tmp = target.parent / f".{target.name}.tmp-{os.getpid()}"
        if tmp.exists():
            shutil.rmtree(tmp)
        simulate(
            tmp,
            cfg,
            city="procedural" if sim["city"] == "procedural" else Path(sim["city"]),
            path=Path(sim["path"]) if sim["path"] else None,
            nav=[Path(n) for n in sim["nav"]] if sim["nav"] else None,
            name=target.name,
        )
        if target.exists():  # an incomplete folder of an earlier, interrupted batch
            shutil.rmtree(target)
        os.replace(tmp, target)
    except Exception as exc:
        return {
            "ok": False,
            "error": f"simulating the dataset: {_message(exc)}",
            "runtime_s": time.perf_counter() - t0,
            "made": False,
        }
    return {"ok": True, "error": None, "runtime_s": time.perf_counter() - t0, "made": True}


def run_job(job: Job, out: Path, dataset: dict | None = None) -> dict:
    """Replay ``job`` into ``out/jobs/<id>``; ``dataset``: the result of :func:`make_dataset`
    for a simulated dataset. Returns ``{"status": "ok" | "failed", "error", "runtime_s", "cpu_s"}``
    (runtime: the job's wall time on the worker [s], from opening the data to the last file;
    cpu: the worker process's CPU time over it [s])."""
    t0, c0 = time.perf_counter(), time.process_time()
    job_dir = job.dir(out)
    job_dir.mkdir(parents=True, exist_ok=True)
    if dataset is not None and not dataset["ok"]:
        return {"status": "failed", "error": dataset["error"], "runtime_s": 0.0}
    root = logging.getLogger()
    handler = logging.FileHandler(job_dir / "replay.log", mode="w")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    old_level = root.level
    root.addHandler(handler)
    root.setLevel(logging.INFO)
    try:
        return {
            **_replay(job, job_dir),
            "runtime_s": time.perf_counter() - t0,
            "cpu_s": time.process_time() - c0,
        }
    except Exception as exc:
        logging.getLogger("urbannav_gtsam.batch").error(
            "job %s failed:\n%s", job.id, traceback.format_exc()
        )
        return {"status": "failed", "error": _message(exc), "runtime_s": time.perf_counter() - t0}
    finally:
        root.removeHandler(handler)
        handler.close()
        root.setLevel(old_level)


def _replay(job: Job, job_dir: Path) -> dict:
    from ..config import RunConfig
    from ..datasets import open_dataset
    from ..outputs import LiveTrajectoryWriter, write_run_status
    from ..pipeline import Replay
    from ..results import write_outputs

    for k, v in SINGLE_THREAD_ENV.items():
        os.environ.setdefault(k, v)
    cfg = RunConfig.model_validate(job.config)
    if cfg.lidar.icp.max_threads == 0:
        cfg.lidar.icp.max_threads = (
            1  # one job, one CPU (a run-time setting, not part of the config's hash)
        )
    write_run_status(
        job_dir / "run.json", "running"
    )  # as a replay does: a job that dies here is never 'complete'
    src = job.dataset
    path = Path(src.folder)
    if not path.exists():
        return {"status": "failed", "error": f"dataset {path} does not exist"}
    dataset = open_dataset(
        path,
        truth=src.truth,
        systems=tuple(cfg.gnss.systems),
        clip_to_truth=cfg.dataset.clip_to_truth,
        truth_margin_s=cfg.dataset.truth_margin_s,
    )
    result = Replay(
        dataset, cfg, sinks=[LiveTrajectoryWriter(job_dir / "trajectory_online.csv")]
    ).run(progress=False)
    if not result.estimates:
        return {
            "status": "failed",
            "error": f"no epoch of {dataset.name} could be solved ({len(result.skipped)} skipped)",
        }
    write_outputs(result, dataset, cfg, job_dir)
    if result.interrupted:
        return {"status": "failed", "error": "the replay was interrupted"}
    return {"status": "ok", "error": None}

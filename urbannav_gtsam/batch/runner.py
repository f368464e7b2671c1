"""Running a sweep on Ray: a task per simulated dataset and per job, timeouts, resume, progress.

Each job is one Ray task with ``num_cpus=1`` and single-threaded numeric libraries; each
simulated dataset is one task, made once, that the jobs replaying it depend on. Ray starts
locally (``--workers`` CPUs, default all) unless an address is given (``auto``,
``ray://host:port``: an existing cluster; then the package must be installed on every node and
``--out`` must be a folder every node sees). At most ``workers`` jobs are in flight at once; a
job's ``--job-timeout-s`` counts from when it is in flight and its dataset exists.

A job that raises, crashes its worker or whose replay's ``run.json`` is not complete is a
``failed`` row; one over its timeout is cancelled (``ray.cancel(force=True)``) and is a
``timeout`` row; the others go on. Jobs already done with the same resume key are skipped
(:func:`~urbannav_gtsam.batch.jobs.is_done`). Ctrl-C cancels what is in flight, records those
jobs as ``interrupted`` (run again on resume), writes the report and re-raises.
"""

from __future__ import annotations

import json
import logging
import time
from collections import deque
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

from ..atomic import atomic_write_text
from ..estimator.remote import ensure_ray
from .jobs import (
    JOB_FILE,
    Job,
    code_version,
    expand,
    is_done,
    read_job_record,
    replay_status,
)
from .spec import LoadedSpec
from .worker import make_dataset, run_job

log = logging.getLogger("urbannav_gtsam.batch")


@dataclass
class BatchOutcome:
    jobs: list[Job]
    records: dict[str, dict]  # job id -> its job.json
    skipped: int  # done in an earlier run with the same key
    out: Path
    csv_path: Path | None = None
    summary_path: Path | None = None
    notes: list[str] = field(default_factory=list)

    def count(self, status: str) -> int:
        return sum(1 for r in self.records.values() if r.get("status") == status)

    @property
    def all_ok(self) -> bool:
        return all(self.records.get(j.id, {}).get("status") == "ok" for j in self.jobs)


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def _record(job: Job, out: Path, status: str, error: str | None = None, **extra) -> dict:
    rec = {
        "id": job.id,
        "status": status,
        "error": error,
        "dataset": job.dataset.label,
        "seed": job.dataset.seed,
        "config": job.config_name,
        "key": job.key,
        **extra,
    }
    atomic_write_text(job.dir(out) / JOB_FILE, json.dumps(rec, indent=2, default=str) + "\n")
    return json.loads(json.dumps(rec, default=str))


def run_batch(
    spec: LoadedSpec,
    out: Path,
    *,
    address: str | None = None,
    workers: int | None = None,
    job_timeout_s: float | None = None,
    progress: bool = True,
    plots: bool = True,
) -> BatchOutcome:
    """Run every job of ``spec`` not already done into ``out``; write batch.csv and summary.md."""
    from tqdm import tqdm

    from .report import write_report

    out = Path(out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    version = code_version()
    jobs = expand(spec, out, version)
    atomic_write_text(
        out / "batch.json",
        json.dumps(
            {
                "spec": str(spec.path.resolve()),
                "spec_text": spec.path.read_text(encoding="utf-8"),
                "code": version,
                "started": _now(),
                "jobs": [j.id for j in jobs],
            },
            indent=2,
        )
        + "\n",
    )
    records: dict[str, dict] = {}
    pending: deque[Job] = deque()
    for j in jobs:
        if is_done(j, out):
            records[j.id] = read_job_record(j.dir(out))
        else:
            pending.append(j)
    outcome = BatchOutcome(jobs, records, len(jobs) - len(pending), out)
    if pending:
        _run(pending, out, outcome, address, workers, job_timeout_s, progress, tqdm)
    outcome.csv_path, outcome.summary_path = write_report(
        out, jobs, records, plots=plots, notes=outcome.notes
    )
    return outcome


def _run(
    pending: deque[Job],
    out: Path,
    outcome: BatchOutcome,
    address,
    workers,
    job_timeout_s,
    progress,
    tqdm,
) -> None:
    import ray

    started = ensure_ray(address, workers)
    records = outcome.records
    try:
        sim_task = ray.remote(num_cpus=1, max_retries=0)(make_dataset)
        job_task = ray.remote(num_cpus=1, max_retries=0)(run_job)
        cap = workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
        sims: dict[str, object] = {}
        for j in pending:
            if j.dataset.simulate is not None and str(j.dataset.folder) not in sims:
                sims[str(j.dataset.folder)] = sim_task.remote(j.dataset)
        inflight: dict[
            object, list
        ] = {}  # ref -> [job, dataset ref or None, started (monotonic) or None]
        counts = {"ok": 0, "failed": 0, "timeout": 0}
        bar = tqdm(
            total=len(outcome.jobs),
            initial=outcome.skipped,
            disable=not progress,
            unit="job",
            desc="batch",
            dynamic_ncols=True,
        )

        def finish(
            job: Job, status: str, error: str | None, t_start: float | None, **extra
        ) -> None:
            wall = time.monotonic() - t_start if t_start is not None else None
            records[job.id] = _record(
                job, out, status, error, wall_s=wall, finished=_now(), **extra
            )
            counts[
                "ok" if status == "ok" else ("timeout" if status == "timeout" else "failed")
            ] += 1
            bar.update(1)

        shown = ""
        try:
            while pending or inflight:
                while pending and len(inflight) < cap:
                    j = pending.popleft()
                    dep = sims.get(str(j.dataset.folder))
                    _record(j, out, "running", started=_now())
                    ref = job_task.remote(j, out, dep)
                    inflight[ref] = [j, dep, None if dep is not None else time.monotonic()]
                refs = list(inflight)
                ready, _ = ray.wait(refs, num_returns=1, timeout=0.2)
                if ready:
                    ready, _ = ray.wait(refs, num_returns=len(refs), timeout=0)
                for ref in ready:
                    j, _dep, t0 = inflight.pop(ref)
                    try:
                        res = ray.get(ref)
                    except (
                        ray.exceptions.RayError
                    ) as exc:  # the worker died or the task could not run
                        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
                        finish(j, "failed", f"{type(exc).__name__}: {first}"[:500], t0)
                        continue
                    status, error = res["status"], res["error"]
                    if status == "ok":
                        rs = replay_status(j.dir(out))
                        if rs != "complete":
                            status, error = "failed", f"the replay's run.json status is {rs!r}"
                    finish(
                        j, status, error, t0, runtime_s=res.get("runtime_s"), cpu_s=res.get("cpu_s")
                    )
                now = time.monotonic()
                for ref, item in list(inflight.items()):
                    j, dep, t0 = item
                    if t0 is None and dep is not None and ray.wait([dep], timeout=0)[0]:
                        item[2] = t0 = now
                    if job_timeout_s is not None and t0 is not None and now - t0 > job_timeout_s:
                        ray.cancel(ref, force=True)
                        del inflight[ref]
                        finish(
                            j, "timeout", f"over --job-timeout-s {job_timeout_s:g} s: cancelled", t0
                        )
                text = (
                    f"ok {counts['ok']}, failed {counts['failed'] + counts['timeout']}, "
                    f"running {sum(1 for it in inflight.values() if it[2] is not None)}"
                )
                if text != shown:
                    bar.set_postfix_str(text)
                    shown = text
        except KeyboardInterrupt:
            for ref, (j, _dep, _t0) in inflight.items():
                ray.cancel(ref, force=True)
                records[j.id] = _record(
                    j, out, "interrupted", "interrupted by Ctrl-C", finished=_now()
                )
            outcome.notes.append(
                f"interrupted: {len(inflight)} jobs cancelled, {len(pending)} not started; "
                "run the same command again to resume"
            )
            from .report import write_report

            write_report(out, outcome.jobs, records, plots=False, notes=outcome.notes)
            raise
        finally:
            bar.close()
    finally:
        if started:
            ray.shutdown()

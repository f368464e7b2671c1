"""Benchmark of the Ray sweep and the Ray re-solve executor (ratios within one run).

1. Speed-up: the same 8 short jobs (simulated flights without LiDAR, gnss_fgo) through
   ``run_batch`` with 1 and with 2 workers on one local Ray (each task ``num_cpus=1``,
   single-threaded), interleaved ``--rounds`` times; speed-up = best time(1 worker) / best
   time(2 workers). Target >= 1.7 on 2 idle cores.
2. Ray's per-task overhead: the round trip of a no-op task, against the mean job time.
3. The periodic re-solve through ``RayExecutor`` (serialise, task, decode) against
   ``ThreadExecutor`` on the same graph: latency ratio, submit to result.

Run: ``python scripts/bench_batch.py [--duration-s 90] [--repeats 5] [--rounds 2]``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

import gtsam


def _simulate(root: Path, seeds: list[int], duration_s: float) -> list[Path]:
    from urbannav_gtsam.sim import SimConfig, simulate

    out = []
    for s in seeds:
        cfg = SimConfig(seed=s, duration_s=duration_s)
        cfg.lidar.enabled = False
        simulate(root / f"seed{s}", cfg)
        out.append(root / f"seed{s}")
    return out


def _spec(root: Path, name: str, paths: list[Path]) -> Path:
    p = root / f"{name}.yaml"
    p.write_text(
        "datasets:\n" + "".join(f"  - path: {d}\n" for d in paths) + "configs: [gnss_fgo]\n"
    )
    return p


def _sweep(spec: Path, out: Path, workers: int) -> tuple[float, list[float], float]:
    from urbannav_gtsam.batch import load_spec
    from urbannav_gtsam.batch.runner import run_batch

    t0 = time.perf_counter()
    res = run_batch(load_spec(spec), out, workers=workers, progress=False, plots=False)
    wall = time.perf_counter() - t0
    bad = [j.id for j in res.jobs if res.records[j.id]["status"] != "ok"]
    if bad:
        raise SystemExit(f"jobs failed: {bad}")
    return (
        wall,
        [res.records[j.id]["runtime_s"] for j in res.jobs],
        sum(res.records[j.id]["cpu_s"] for j in res.jobs),
    )


def _resolve_latency(dataset: Path, repeats: int) -> tuple[float, float, int]:
    from urbannav_gtsam.config import load_config
    from urbannav_gtsam.datasets import open_dataset
    from urbannav_gtsam.estimator.executor import BatchJob, ThreadExecutor
    from urbannav_gtsam.estimator.remote import RayExecutor
    from urbannav_gtsam.pipeline import Replay

    cfg = load_config("gnss_fgo")
    cfg.fgo.batch.final, cfg.fgo.batch.every_n_epochs = False, 0
    est = Replay(open_dataset(dataset, systems=tuple(cfg.gnss.systems)), cfg).run().estimators[0]
    est._refresh_values()

    def job() -> BatchJob:
        return BatchJob(
            gtsam.NonlinearFactorGraph(est.graph), gtsam.Values(est._values), est.num_epochs - 1
        )

    def latency(ex) -> float:
        times = []
        for _ in range(repeats + 1):
            j = job()
            t0 = time.perf_counter()
            ex.submit(j).result()
            times.append(time.perf_counter() - t0)
        ex.shutdown()
        return statistics.median(times[1:])  # the first warms the worker up

    from urbannav_gtsam.estimator.remote import decode_job, encode_job

    j = job()
    t0 = time.perf_counter()
    payload = encode_job(j)
    t1 = time.perf_counter()
    decode_job(payload)
    codec = (t1 - t0, time.perf_counter() - t1)
    return latency(ThreadExecutor()), latency(RayExecutor()), est.graph.size(), codec


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration-s", type=float, default=90.0, help="flight length per job [s]")
    ap.add_argument("--repeats", type=int, default=5, help="re-solves per executor")
    ap.add_argument(
        "--rounds",
        type=int,
        default=2,
        help="1- and 2-worker sweeps, interleaved; the best of each",
    )
    args = ap.parse_args()

    import ray

    from urbannav_gtsam.estimator.remote import ensure_ray

    with tempfile.TemporaryDirectory(prefix="bench_batch_") as tmp:
        root = Path(tmp)
        t0 = time.perf_counter()
        data = _simulate(root / "data", list(range(8)), args.duration_s)
        print(
            f"simulated 8 flights of {args.duration_s:.0f} s (no LiDAR) in {time.perf_counter() - t0:.1f} s"
        )
        ensure_ray(None, 2)  # one local Ray with 2 CPUs for every measurement below
        _sweep(
            _spec(root, "warmup", data[:2]), root / "warmup", 2
        )  # start both workers, import the package
        runs: dict[int, list] = {1: [], 2: []}
        for r in range(args.rounds):  # interleaved, best of each: the machine's other load drifts
            for w in (1, 2):
                runs[w].append(_sweep(_spec(root, f"w{w}", data), root / f"w{w}-{r}", w))
        (t1, rt1, cpu1), (t2, rt2, cpu2) = min(runs[1]), min(runs[2])
        print(
            f"8 jobs, 1 worker: {t1:.2f} s (mean job {statistics.mean(rt1):.2f} s); "
            f"2 workers: {t2:.2f} s (mean job {statistics.mean(rt2):.2f} s)"
        )
        print(f"speed-up 2 vs 1 worker: {t1 / t2:.2f}x (target >= 1.7)")
        print(
            f"CPU the jobs got per second of the sweep: {cpu1 / t1:.2f} cores with 1 worker, {cpu2 / t2:.2f} with 2 "
            f"(job CPU time {cpu1:.1f} s vs {cpu2:.1f} s)"
        )

        noop = ray.remote(num_cpus=1)(lambda: None)
        ray.get(noop.remote())
        n = 200
        t0 = time.perf_counter()
        for _ in range(n):
            ray.get(noop.remote())
        rt = (time.perf_counter() - t0) / n
        print(
            f"Ray per-task overhead (no-op round trip): {rt * 1e3:.2f} ms = {rt / statistics.mean(rt1):.4f} of a "
            f"mean job"
        )

        thread_s, ray_s, factors, (enc, dec) = _resolve_latency(data[0], args.repeats)
        print(
            f"re-solve of a {factors}-factor graph: thread {thread_s * 1e3:.1f} ms, ray {ray_s * 1e3:.1f} ms; "
            f"ray / thread latency = {ray_s / thread_s:.2f}x (of it: encode {enc * 1e3:.1f} ms, decode on the "
            f"worker {dec * 1e3:.1f} ms)"
        )
        print(
            f"load average (1 min) at the end: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores "
            "(other processes share the cores: the speed-up is only meaningful on an idle machine)"
        )
        ray.shutdown()


if __name__ == "__main__":
    main()

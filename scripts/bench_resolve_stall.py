#!/usr/bin/env python3
"""How long a re-solve in a background thread stops the epoch loop; prints ratios, asserts nothing.

The estimator's periodic re-solve (``fgo.batch.executor: thread``) and a lagged window
re-solve (``fgo.window.merge_lag_epochs > 0``) run GTSAM's optimizer in a thread. If the
Python wrapper holds the GIL through ``optimize()``, the main thread (the epoch loop) gets no
Python time until the solve ends. This runs LM on a chain of Point3 factors in a thread while
the main thread ticks (a little Python work every 10 ms) and prints the longest gap between
ticks over the LM's run time: about 0 if the GIL is released, about 1 if it is held (GTSAM 4.3
from PyPI: 1.0). Then the same LM through the estimator's default executor, the worker process
that keeps a copy of the graph (``estimator.process.ProcessExecutor``): the same ratio, which
should be about 0, and the gap over the longest gap with the thread.

Usage: python scripts/bench_resolve_stall.py [--factors 40000]
"""

from __future__ import annotations

import argparse
import itertools
import threading
import time

import gtsam
import numpy as np


def chain(n: int) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
    """A prior and n-1 between factors on Point3 keys, initial values perturbed by 1 m."""
    rng = np.random.default_rng(0)
    noise = gtsam.noiseModel.Isotropic.Sigma(3, 1.0)
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    for i in range(n):
        values.insert(i, np.array([i, 0.0, 0.0]) + rng.normal(size=3))
        if i == 0:
            graph.add(gtsam.PriorFactorPoint3(0, np.zeros(3), noise))
        else:
            graph.add(gtsam.BetweenFactorPoint3(i - 1, i, np.array([1.0, 0.0, 0.0]), noise))
    return graph, values


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--factors", type=int, default=40000)
    args = ap.parse_args(argv)
    graph, values = chain(args.factors)
    span: list[float] = []

    def solve() -> None:
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(50)
        opt = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
        t0 = time.perf_counter()
        opt.optimize()
        span.extend([t0, time.perf_counter()])

    ticks = [time.perf_counter()]
    worker = threading.Thread(target=solve)
    worker.start()
    while worker.is_alive():
        sum(range(20000))  # the loop's own Python work
        time.sleep(0.01)
        ticks.append(time.perf_counter())
    worker.join()
    t0, t1 = span
    inside = [b - a for a, b in itertools.pairwise(ticks) if b > t0 and a < t1]
    gap = max(inside, default=t1 - t0)
    print(
        f"LM on {graph.size()} factors in a thread: {t1 - t0:.2f} s; the main thread's longest "
        f"gap between 10 ms ticks meanwhile {gap:.2f} s; gap / LM time {gap / (t1 - t0):.2f} "
        "(about 0: the solve runs beside the loop; about 1: it holds the GIL)"
    )
    pgap, lm_s = _in_worker_process(graph, values)
    print(
        f"the same LM in the worker process: {lm_s:.2f} s; the main thread's longest gap "
        f"{pgap:.3f} s; gap / LM time {pgap / lm_s:.3f}; gap / the thread's gap {pgap / gap:.3f}"
    )
    return 0


def _in_worker_process(graph, values) -> tuple[float, float]:
    """Longest gap between the main thread's ticks while the worker process solves, and the
    solve's own time [s] (the graph is sent before the clock starts, as the estimator sends it
    epoch by epoch)."""
    from urbannav_gtsam.estimator.executor import BatchJob
    from urbannav_gtsam.estimator.process import ProcessExecutor

    ex = ProcessExecutor()
    try:
        ex.sync(graph, values, [])
        warm = ex.submit(BatchJob(graph, values, 0, max_iterations=1))  # the child is up
        warm.result()
        fut = ex.submit(BatchJob(graph, values, 0, max_iterations=50))
        ticks = [time.perf_counter()]
        while not fut.done():
            sum(range(20000))
            time.sleep(0.01)
            ticks.append(time.perf_counter())
        result = fut.result()
    finally:
        ex.shutdown()
    return max(b - a for a, b in itertools.pairwise(ticks)), result.runtime_s


if __name__ == "__main__":
    raise SystemExit(main())

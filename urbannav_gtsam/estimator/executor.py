"""Where the full re-solve runs: behind a tiny interface so a remote backend can replace it.

A ``BatchJob`` is self-contained (graph, initial values, solver settings); a ``BatchExecutor``
turns it into a ``concurrent.futures.Future`` of a ``BatchResult``. ``process.ProcessExecutor``
is the paper's "cloud offload" done on this machine, in a worker process that keeps its own
copy of the graph (``sync`` sends it each epoch's new factors); ``ThreadExecutor`` runs it in a
thread of this process, which GTSAM's Python wrapper stops while it solves (it holds the GIL,
``scripts/bench_resolve_stall.py``); ``InlineExecutor`` runs in the caller (deterministic, for
tests); ``remote.RayExecutor`` sends it to a Ray worker (local or on a cluster).
"""

from __future__ import annotations

import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, fields
from typing import Protocol

import gtsam
import numpy as np


@dataclass
class BatchJob:
    """A full re-solve request. ``robust_factor_indices`` are the factors GNC may reject."""

    graph: gtsam.NonlinearFactorGraph
    initial: gtsam.Values
    last_epoch: int
    solver: str = "lm"  # "lm" | "gnc"
    gnc_loss: str = "tls"
    gnc_inlier_probability: float = 0.99
    max_iterations: int = 100
    relative_error_tol: float = 1e-5
    robust_factor_indices: list[int] = field(default_factory=list)
    gnc_step: float = (
        1.4  # GNC: factor on its control parameter per outer iteration (GTSAM's default)
    )
    exclude: frozenset[int] = frozenset()  # factors of ``graph`` the solve leaves out
    strip_robust: bool = False  # solve the robust factors without their M-estimators (for GNC)
    # The joint marginal to return (``BatchResult.marginal``): over ``marginal_keys``, of the
    # factors of ``graph`` before index ``marginal_cut`` (not excluded) at the solution; what
    # the epochs those factors cover know of the keys that later factors share with them.
    marginal_cut: int = 0  # 0: none
    marginal_keys: list[int] = field(default_factory=list)
    # A hint for an executor that keeps the last result it computed (``process``): ``initial``
    # equals ``initial_base.values`` (a result the estimator merged) but at ``initial_fresh_keys``
    # (and the keys the base lacks), so only those need sending. The others ignore it.
    initial_base: BatchResult | None = None
    initial_fresh_keys: list[int] | None = None


#: BatchJob fields that are not settings: the data, and the hint of what the data repeats
JOB_DATA_FIELDS = ("graph", "initial", "initial_base", "initial_fresh_keys")


def job_settings(job: BatchJob) -> dict:
    """The job's plain settings (picklable), without its graph, values and their hint."""
    return {f.name: getattr(job, f.name) for f in fields(job) if f.name not in JOB_DATA_FIELDS}


def job_graph(job: BatchJob) -> gtsam.NonlinearFactorGraph:
    """The graph the job solves: ``job.graph`` without its ``exclude`` factors and, with
    ``strip_robust``, its robust factors at their Gaussian noise (GNC brings its own loss).
    Factor indices (and so GNC's weights) stay those of ``job.graph`` when nothing is excluded."""
    if not job.exclude and not job.strip_robust:
        return job.graph
    robust = set(job.robust_factor_indices) if job.strip_robust else set()
    out = gtsam.NonlinearFactorGraph()
    for i in range(job.graph.size()):
        if i in job.exclude:
            continue
        f = job.graph.at(i)
        if i in robust and isinstance(f.noiseModel(), gtsam.noiseModel.Robust):
            f = f.cloneWithNewNoiseModel(f.noiseModel().noise())
        out.add(f)
    return out


@dataclass
class BatchResult:
    values: gtsam.Values
    last_epoch: int
    runtime_s: float
    error_before: float
    error_after: float
    iterations: int
    weights: np.ndarray | None = None  # GNC weight per factor of the job's graph (1 = inlier)
    # joint covariance over the job's ``marginal_keys`` in order (3 rows per Point3, 1 per
    # double; m, m/s, s), or None (not asked, a GNC solve, or it failed: see the log)
    marginal: np.ndarray | None = None


def cut_marginal(job: BatchJob, values: gtsam.Values) -> np.ndarray | None:
    """The joint covariance over ``job.marginal_keys`` of the factors of ``job.graph`` before
    ``job.marginal_cut`` (those not excluded), linearised at ``values``; None if not asked or
    singular or not reached by those factors."""
    if job.marginal_cut <= 0 or not job.marginal_keys:
        return None
    old = gtsam.NonlinearFactorGraph()
    for i in range(min(job.marginal_cut, job.graph.size())):
        if i not in job.exclude:
            old.add(job.graph.at(i))
    try:
        marg = gtsam.Marginals(old, values)
        return np.asarray(
            marg.jointMarginalCovariance(gtsam.KeyVector(job.marginal_keys)).fullMatrix()
        )
    except (RuntimeError, IndexError):  # singular, or a key the factors before the cut lack
        return None


def solve(job: BatchJob) -> BatchResult:
    """Run Levenberg-Marquardt (or GNC over LM) on the whole graph."""
    if job.exclude and job.solver == "gnc":
        raise ValueError("a GNC job judges every factor: it cannot exclude any")
    t0 = time.perf_counter()
    graph = job_graph(job)
    lm = gtsam.LevenbergMarquardtParams()
    lm.setMaxIterations(job.max_iterations)
    lm.setRelativeErrorTol(job.relative_error_tol)
    lm.setAbsoluteErrorTol(1e-6)
    err0 = graph.error(job.initial)
    weights = None
    if job.solver == "gnc":
        params = gtsam.GncLMParams(lm)
        params.setLossType(gtsam.GncLossType.TLS if job.gnc_loss == "tls" else gtsam.GncLossType.GM)
        params.setLambdaStep(job.gnc_step)
        params.setAllowNonNoiseModelFactors(True)  # the linear clock / motion containers
        robust = set(job.robust_factor_indices)
        params.setKnownInliers([i for i in range(graph.size()) if i not in robust])
        opt = gtsam.GncLMOptimizer(graph, job.initial, params)
        opt.setInlierCostThresholdsAtProbability(job.gnc_inlier_probability)
        values = opt.optimize()
        weights = np.asarray(opt.getWeights(), float)
        iterations = -1
    else:
        opt = gtsam.LevenbergMarquardtOptimizer(graph, job.initial, lm)
        values = opt.optimize()
        iterations = opt.iterations()
    # with GNC the cut would need its weights: such a result is merged in full
    marginal = cut_marginal(job, values) if job.solver == "lm" else None
    return BatchResult(
        values,
        job.last_epoch,
        time.perf_counter() - t0,
        err0,
        graph.error(values),
        iterations,
        weights,
        marginal,
    )


class BatchExecutor(Protocol):
    def sync(
        self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, replaced: list[int]
    ) -> None:
        """The estimator's graph after an epoch (factors only appended to it; ``replaced``: the
        indices it replaced since the last call), so an executor that keeps a copy can follow
        it a little each epoch rather than all at once at the next submit."""
        ...

    def submit(self, job: BatchJob) -> Future: ...
    def shutdown(self) -> None: ...


class ThreadExecutor:
    """One background worker thread. GTSAM's Python wrapper holds the GIL while it solves, so
    the caller's thread stops for as long as the solve runs (``process.ProcessExecutor`` does
    not)."""

    def __init__(self) -> None:
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="batch-resolve")

    def sync(self, graph, values, replaced) -> None:
        pass

    def submit(self, job: BatchJob) -> Future:
        return self._pool.submit(solve, job)

    def shutdown(self) -> None:
        self._pool.shutdown(wait=True)


class InlineExecutor:
    """Runs the job immediately in the caller; the returned future is already done."""

    def sync(self, graph, values, replaced) -> None:
        pass

    def submit(self, job: BatchJob) -> Future:
        fut: Future = Future()
        try:
            fut.set_result(solve(job))
        except Exception as exc:
            fut.set_exception(exc)
        return fut

    def shutdown(self) -> None:
        pass


def make_executor(kind: str, ray_address: str | None = None) -> BatchExecutor:
    """``process`` | ``thread`` | ``inline`` | ``ray`` (a Ray task per re-solve; ``ray_address``
    as in ``ray.init``: None = the running session or a new local one)."""
    if kind == "process":
        from .process import ProcessExecutor

        return ProcessExecutor()
    if kind == "thread":
        return ThreadExecutor()
    if kind == "inline":
        return InlineExecutor()
    if kind == "ray":
        from .remote import RayExecutor  # imports Ray: only when asked for

        return RayExecutor(ray_address)
    raise ValueError(
        f"unknown batch executor {kind!r}; expected 'process', 'thread', 'inline' or 'ray'"
    )

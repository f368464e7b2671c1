"""The full re-solve as a Ray task: a ``BatchJob`` made into plain bytes, solved on a worker.

What GTSAM's Python wrapper (4.3) can carry, checked on the estimator's graphs:

* ``NonlinearFactorGraph.serialize()`` / ``deserialize()`` (and pickling, which uses them) work
  for ``PseudorangeFactor``, ``DopplerFactor``, ``PriorFactorPoint3`` / ``PriorFactorDouble``,
  ``BetweenFactorPoint3`` with Gaussian, isotropic and robust (Cauchy, Huber, ...) noise models.
* They fail ("unregistered class") for a ``Values`` holding ``double`` (the clock keys), hence
  for every ``LinearContainerFactor`` (its linearisation point holds the clock doubles), and for
  ``WnoaMotionFactorPoint3`` (not registered, and no accessor for its parameters).

* The ``Tukey`` M-estimator serialises but comes back with another threshold (a different
  error); Cauchy, Huber and DCS come back exact.

So values travel as plain arrays (``Point3`` and ``double`` keys, exact float64), and the two
linear factor kinds travel as their linearisation at the job's initial values (a
``JacobianFactor`` / ``HessianFactor``, which serialise), rebuilt on the worker as a
``LinearContainerFactor`` anchored at the same values. For a linear factor that is the same
factor (its error agrees to rounding); on the simulator's GNSS graphs the LM re-solve on Ray
came out identical to the thread's. The first factor of every other kind (class, noise model,
M-estimator) is checked once per process: serialised alone and its error compared. A kind
that fails raises :class:`RemoteSolveError` at submission, and :class:`RayExecutor` then
solves that job in its local thread and says so in the log (never silently).

Ray is imported only here and only when a ``RayExecutor`` is made (``fgo.batch.executor: ray``).
"""

from __future__ import annotations

import logging
import os
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import gtsam
import numpy as np

import factors as F

from .executor import BatchJob, BatchResult, job_settings, solve

log = logging.getLogger("urbannav_gtsam.estimator")

#: Single-threaded numeric libraries in a Ray worker (one task = one CPU).
SINGLE_THREAD_ENV = {
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "TBB_NUM_THREADS": "1",
    "NUMEXPR_NUM_THREADS": "1",
}

_LINEAR_KINDS = ("LinearContainerFactor", "WnoaMotionFactorPoint3")


class RayUnavailableError(RuntimeError):
    """Ray could not be started or the cluster at the given address could not be joined."""


class RemoteSolveError(RuntimeError):
    """A job that cannot be sent to a Ray worker (a factor type that does not serialise)."""


# ---------------------------------------------------------------------- codec
def encode_values(values: gtsam.Values) -> dict:
    """``Values`` of ``Point3`` and ``double`` keys as arrays (exact float64)."""
    p_keys, p_vals, d_keys, d_vals = [], [], [], []
    for key in values.keys():  # noqa: SIM118 - gtsam.Values is not iterable
        point_first = F.is_point3(key)  # positions, velocities, map corrections
        for is_point in (True, False) if point_first else (False, True):
            try:
                if is_point:
                    p_vals.append(values.atPoint3(key))
                    p_keys.append(key)
                else:
                    d_vals.append(values.atDouble(key))
                    d_keys.append(key)
                break
            except RuntimeError:
                continue
        else:
            raise RemoteSolveError(
                f"value {gtsam.Symbol(key).string()} is neither a Point3 nor a double"
            )
    return {
        "p_keys": np.array(p_keys, np.uint64),
        "p_vals": np.array(p_vals, float).reshape(-1, 3),
        "d_keys": np.array(d_keys, np.uint64),
        "d_vals": np.array(d_vals, float),
    }


def decode_values(data: dict) -> gtsam.Values:
    out = gtsam.Values()
    for key, v in zip(data["p_keys"].tolist(), data["p_vals"]):
        out.insert(int(key), np.array(v))
    for key, v in zip(data["d_keys"].tolist(), data["d_vals"].tolist()):
        out.insert(int(key), float(v))
    return out


def encode_graph(graph: gtsam.NonlinearFactorGraph, at: gtsam.Values) -> dict:
    """The graph as serialised text: the factors that serialise as one graph, the linear ones
    (see the module docstring) as their Gaussian factors linearised ``at`` the given values."""
    plain = gtsam.NonlinearFactorGraph()
    order: list[tuple[str, int]] = []  # ("p", index in plain) | ("j"/"h", index in linear)
    jac, hes = gtsam.GaussianFactorGraph(), gtsam.GaussianFactorGraph()
    for i in range(graph.size()):
        f = graph.at(i)
        if type(f).__name__ in _LINEAR_KINDS:
            g = f.linearize(at)
            if isinstance(g, gtsam.JacobianFactor):
                order.append(("j", jac.size()))
                jac.add(g)
            else:
                order.append(("h", hes.size()))
                hes.add(g)
        else:
            _check_round_trip(f, at)
            order.append(("p", plain.size()))
            plain.add(f)
    return {
        "plain": plain.serialize(),
        "jacobian": jac.serialize() if jac.size() else "",
        "hessian": hes.serialize() if hes.size() else "",
        "order": order,
    }


#: factor kind (class, noise model, M-estimator) -> None if it round-trips, else why not
_ROUND_TRIP: dict[tuple[str, str | None, str | None], str | None] = {}


def _signature(f) -> tuple[str, str | None, str | None]:
    nm = f.noiseModel() if hasattr(f, "noiseModel") else None
    est = type(nm.robust()).__name__ if isinstance(nm, gtsam.noiseModel.Robust) else None
    return type(f).__name__, (type(nm).__name__ if nm is not None else None), est


def _check_round_trip(f, at: gtsam.Values) -> None:
    """The first factor of each kind is serialised alone and its error compared at ``at``: a
    kind that does not serialise, or comes back different, raises :class:`RemoteSolveError`
    (found so: GTSAM 4.3's ``Tukey`` M-estimator comes back with another threshold)."""
    sig = _signature(f)
    if sig not in _ROUND_TRIP:
        one = gtsam.NonlinearFactorGraph()
        one.add(f)
        try:
            back = gtsam.NonlinearFactorGraph()
            back.deserialize(one.serialize())
            e0, e1 = f.error(at), back.at(0).error(at)
            _ROUND_TRIP[sig] = (
                None
                if abs(e0 - e1) <= 1e-9 * max(1.0, abs(e0))
                else f"error {e0:g} comes back as {e1:g}"
            )
        except RuntimeError as exc:
            _ROUND_TRIP[sig] = str(exc)
    why = _ROUND_TRIP[sig]
    if why is not None:
        raise RemoteSolveError(
            f"{' / '.join(x for x in sig if x)} does not serialise faithfully: {why}"
        )


def decode_graph(data: dict, at: gtsam.Values) -> gtsam.NonlinearFactorGraph:
    plain = gtsam.NonlinearFactorGraph()
    plain.deserialize(data["plain"])
    linear = {}
    for kind, name in (("j", "jacobian"), ("h", "hessian")):
        g = gtsam.GaussianFactorGraph()
        if data[name]:
            g.deserialize(data[name])
        linear[kind] = g
    out = gtsam.NonlinearFactorGraph()
    for kind, i in data["order"]:
        if kind == "p":
            out.add(plain.at(i))
        else:
            gf = linear[kind].at(i)
            out.add(gtsam.LinearContainerFactor(gf, at))  # keeps only the factor's keys of ``at``
    return out


def encode_job(job: BatchJob) -> dict:
    settings = job_settings(job)
    return {
        "graph": encode_graph(job.graph, job.initial),
        "initial": encode_values(job.initial),
        "settings": settings,
    }


def decode_job(data: dict) -> BatchJob:
    initial = decode_values(data["initial"])
    return BatchJob(graph=decode_graph(data["graph"], initial), initial=initial, **data["settings"])


def encode_result(r: BatchResult) -> dict:
    return {
        "values": encode_values(r.values),
        "last_epoch": r.last_epoch,
        "runtime_s": r.runtime_s,
        "error_before": r.error_before,
        "error_after": r.error_after,
        "iterations": r.iterations,
        "weights": r.weights,
        "marginal": r.marginal,
    }


def decode_result(data: dict) -> BatchResult:
    return BatchResult(
        decode_values(data["values"]),
        data["last_epoch"],
        data["runtime_s"],
        data["error_before"],
        data["error_after"],
        data["iterations"],
        data["weights"],
        data.get("marginal"),
    )


def solve_encoded(data: dict) -> dict:
    """What the Ray task runs: decode, solve (``executor.solve``), encode."""
    return encode_result(solve(decode_job(data)))


# ---------------------------------------------------------------------- Ray
def ensure_ray(address: str | None = None, num_cpus: int | None = None) -> bool:
    """Join Ray: the session this process already has, else ``address`` (``auto``: the cluster
    of ``ray start`` on this machine, ``ray://host:port``: a remote one), else a new local Ray
    with ``num_cpus`` CPUs (default all). Workers run single-threaded numeric libraries; local
    ones import this very package (a source checkout need not be installed). Returns whether
    Ray was started or joined here (then the caller shuts it down)."""
    import ray

    if ray.is_initialized():
        return False
    env = dict(SINGLE_THREAD_ENV)
    kwargs: dict = {}
    if address is None:
        root = str(Path(__file__).resolve().parents[2])
        env["PYTHONPATH"] = os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p)
        kwargs["num_cpus"] = num_cpus or os.cpu_count() or 1
    try:
        ray.init(
            address=address or "local",
            runtime_env={"env_vars": env},
            include_dashboard=False,
            logging_level=logging.WARNING,
            log_to_driver=False,
            **kwargs,
        )
    except (ConnectionError, RuntimeError, ValueError) as exc:
        raise RayUnavailableError(
            f"cannot {'join Ray at ' + repr(address) if address else 'start a local Ray'}: "
            f"{' '.join(str(exc).split())}"
        ) from exc
    return True


@dataclass
class _Remote:
    fn: object = None


_REMOTE = _Remote()


def _remote_solve():
    if _REMOTE.fn is None:
        import ray

        _REMOTE.fn = ray.remote(num_cpus=1, max_retries=0)(solve_encoded)
    return _REMOTE.fn


class RayExecutor:
    """Each re-solve is one Ray task (``num_cpus=1``); a local thread waits for it and decodes
    the result, so the estimator sees the same ``Future`` of a ``BatchResult`` as with
    ``ThreadExecutor``."""

    def __init__(self, address: str | None = None) -> None:
        ensure_ray(address)
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="ray-resolve")
        self._warned = False

    def sync(self, graph, values, replaced) -> None:
        pass  # each Ray task carries its whole graph

    def submit(self, job: BatchJob) -> Future:
        try:
            payload = encode_job(job)
        except RemoteSolveError as exc:
            if not self._warned:
                log.warning("re-solve not sent to Ray (%s): solved in a local thread instead", exc)
                self._warned = True
            return self._pool.submit(solve, job)
        ref = _remote_solve().remote(payload)
        return self._pool.submit(self._wait, ref)

    @staticmethod
    def _wait(ref) -> BatchResult:
        import ray

        try:
            return decode_result(ray.get(ref))
        except ray.exceptions.RayError as exc:  # the estimator logs it and keeps its iSAM2 estimate
            raise RuntimeError(f"Ray re-solve failed: {exc}") from exc

    def shutdown(self) -> None:
        self._pool.shutdown(wait=True)

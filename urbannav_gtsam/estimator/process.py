"""The periodic re-solve in a worker process that keeps its own copy of the estimator's graph.

GTSAM's Python wrapper (4.3) holds the GIL for the whole of ``optimize()``, so a re-solve in a
thread of the estimator's process stops the epoch loop for as long as it solves (0.6-2.2 s
late in the whole TST file; ``scripts/bench_resolve_stall.py``). Here it runs in a child
process (``python -m urbannav_gtsam.estimator.process``, so the user's ``__main__`` is never
re-imported) on the other core.

Sending the whole graph with each job cost more than the solve (``remote.encode_job``: about
30 us per factor, 1.5 s at the end of the TST file), so the child keeps a copy: the estimator's
graph only grows, and each epoch :meth:`ProcessExecutor.sync` sends the factors added since
the last call (and any it replaced), encoded as for Ray (``remote.encode_graph``: plain factors
serialised, the linear ones as their Gaussian factors). A job then carries only its values
(arrays) and settings; the child checks that its copy has as many factors as the job's graph.
The child also keeps its last solution: a job that says its values are that solution's but at
some keys (``BatchJob.initial_base``, ``initial_fresh_keys``: a bounded iSAM2's keys) is sent
those keys' values only, so its encoding does not grow with the flight either.

A factor kind that does not serialise faithfully (``remote.RemoteSolveError``), a child that
cannot be started or that dies: the executor says so in the log once and solves every later
job in a local thread, as ``ThreadExecutor`` does (never silently, never a lost re-solve).
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import os
import pickle
import queue
import signal
import subprocess
import sys
import threading
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import BinaryIO

import gtsam

import factors as F

from .executor import BatchJob, BatchResult, job_settings, solve
from .remote import (
    _LINEAR_KINDS,
    SINGLE_THREAD_ENV,
    RemoteSolveError,
    decode_graph,
    decode_result,
    decode_values,
    encode_graph,
    encode_result,
    encode_values,
)

log = logging.getLogger("urbannav_gtsam.estimator")

_PROTOCOL = pickle.HIGHEST_PROTOCOL


def _linear_keys(graph: gtsam.NonlinearFactorGraph) -> set[int]:
    return {
        key
        for i in range(graph.size())
        if type(f := graph.at(i)).__name__ in _LINEAR_KINDS
        for key in f.keys()  # noqa: SIM118 (a gtsam factor)
    }


def encode_factors(
    graph: gtsam.NonlinearFactorGraph, first: int, replaced: list[int], at: gtsam.Values
) -> dict:
    """Factors ``first..`` of ``graph`` and the replaced ones (indices below ``first``), with the
    values their linear factors were linearised at (raises ``RemoteSolveError``)."""
    sub = gtsam.NonlinearFactorGraph()
    for i in range(first, graph.size()):
        sub.add(graph.at(i))
    replaced = sorted({i for i in replaced if i < first})
    for i in replaced:
        sub.add(graph.at(i))
    lin = gtsam.Values()
    for key in _linear_keys(sub):
        if not at.exists(key):
            raise RemoteSolveError(f"no value for {gtsam.Symbol(key).string()} to linearise at")
        _copy_value(at, key, lin)
    return {
        "first": first,
        "n_new": graph.size() - first,
        "replaced": replaced,
        "graph": encode_graph(sub, at),
        "at": encode_values(lin),
    }


def _copy_value(src: gtsam.Values, key: int, dst: gtsam.Values) -> None:
    if F.is_point3(key):  # positions, velocities, map corrections
        dst.insert(key, src.atPoint3(key))
    else:
        dst.insert(key, src.atDouble(key))


def apply_factors(mirror: gtsam.NonlinearFactorGraph, msg: dict) -> None:
    """Append (and replace) what :func:`encode_factors` encoded to the child's copy."""
    if mirror.size() != msg["first"]:
        raise RuntimeError(
            f"graph copy out of step: it has {mirror.size()} factors, the update starts at "
            f"{msg['first']}"
        )
    sub = decode_graph(msg["graph"], decode_values(msg["at"]))
    n_new = msg["n_new"]
    for j in range(n_new):
        mirror.add(sub.at(j))
    for j, i in enumerate(msg["replaced"]):
        mirror.replace(i, sub.at(n_new + j))


def _subset(values: gtsam.Values, keys: list[int]) -> gtsam.Values:
    """The values of ``keys`` (Point3 or double) from ``values``."""
    out = gtsam.Values()
    for key in keys:
        out.insert(key, values.atPoint3(key) if F.is_point3(key) else values.atDouble(key))
    return out


# ---------------------------------------------------------------------- the child
def serve(inp: BinaryIO, out: BinaryIO) -> None:
    """The child's loop: ``sync`` messages update its copy, ``solve`` ones are answered with an
    encoded ``BatchResult`` (or the error); ``stop`` or end of input ends it."""
    mirror = gtsam.NonlinearFactorGraph()
    broken: str | None = None  # a failed sync: every later solve reports it
    last: tuple[int, gtsam.Values] | None = None  # the last job solved here, its solution
    while True:
        try:
            msg = pickle.load(inp)
        except EOFError:
            return
        op = msg["op"]
        if op == "stop":
            return
        if op == "sync":
            if broken is None:
                try:
                    apply_factors(mirror, msg)
                except Exception as exc:  # reported with the next solve
                    broken = f"update of the graph copy failed: {exc}"
            continue
        reply: dict = {"id": msg["id"]}
        if broken is None and mirror.size() != msg["n_factors"]:
            broken = (
                f"graph copy out of step: {mirror.size()} factors, the job has {msg['n_factors']}"
            )
        if broken is None and "base" in msg and (last is None or last[0] != msg["base"]):
            broken = f"the job's values build on job {msg['base']}, not on the last solved here"
        if broken is not None:  # the parent solves this job and all later ones itself
            reply["desync"] = broken
            pickle.dump(reply, out, protocol=_PROTOCOL)
            out.flush()
            continue
        try:
            initial = decode_values(msg["values"])
            if "base" in msg:  # only the values changed since the solution of job ``base``
                fresh, initial = initial, gtsam.Values(last[1])
                initial.insert_or_assign(fresh)
            job = BatchJob(graph=mirror, initial=initial, **msg["settings"])
            result = solve(job)
            reply["result"] = encode_result(result)
            last = (msg["id"], result.values)
        except Exception as exc:
            reply["error"] = f"{type(exc).__name__}: {exc}"
        pickle.dump(reply, out, protocol=_PROTOCOL)
        out.flush()


def main() -> None:
    """Entry point of the child: frames on stdin/stdout; anything printed goes to stderr. Ctrl-C
    is the parent's to handle (it stops the child, or the child's input ends with it)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    out = os.fdopen(os.dup(sys.stdout.fileno()), "wb")
    os.dup2(sys.stderr.fileno(), sys.stdout.fileno())
    serve(sys.stdin.buffer, out)


# ---------------------------------------------------------------------- the parent
class ProcessExecutor:
    """Re-solves in one child process with its own copy of the graph (module docstring).

    The child starts at the first ``sync``; a job submitted before (a replay's only, final
    solve) is solved in a local thread. Jobs must come from one estimator whose graph only grows
    (``FactorGraphEstimator``, which syncs each epoch once its periodic re-solves are near); the
    results are those of ``executor.solve`` on the same graph and values. A job the child
    cannot solve for want of its graph (a failed update, a child that died) is solved in the
    local thread instead, and so is every later one.
    """

    def __init__(self) -> None:
        self._proc: subprocess.Popen | None = None
        self._outbox: queue.Queue = queue.Queue()  # frames for the child, sent by a thread
        self._jobs: dict[int, tuple[Future, BatchJob]] = {}  # sent to the child, not answered
        self._lock = threading.Lock()
        self._ids = itertools.count()
        self._synced = 0  # factors the child's copy holds (once every sync has arrived)
        self._fallback: str | None = None  # why jobs are solved in a local thread
        self._local: ThreadPoolExecutor | None = None
        self._threads: list[threading.Thread] = []
        self._closed = False  # the child's output has ended
        self._stopping = False
        self.solved_in_worker = 0  # jobs the child solved
        self.values_sent: list[int] = []  # per job sent to the child: the values it carried
        # the child's last result (as decoded here) and its job id: a job whose values build on
        # it (``BatchJob.initial_base``) sends only those that changed since
        self._last_result: tuple[BatchResult, int] | None = None
        self.solved_locally = 0  # jobs solved in the local thread (see ``_fallback``)

    # -------------------------------------------------------------- public
    def sync(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, replaced) -> None:
        if self._fallback is not None or (graph.size() == self._synced and not replaced):
            return
        if graph.size() < self._synced:
            self._fall_back(
                f"the graph shrank from {self._synced} to {graph.size()} factors: it is not "
                "the one the worker copies"
            )
            return
        if self._proc is None and not self._start():
            return
        try:
            msg = encode_factors(graph, self._synced, list(replaced), values)
        except RemoteSolveError as exc:
            self._fall_back(str(exc))
            return
        self._outbox.put({"op": "sync", **msg})
        self._synced = graph.size()

    def submit(self, job: BatchJob) -> Future:
        if self._proc is not None:
            self.sync(job.graph, job.initial, [])
        if self._proc is None or self._fallback is not None:
            self.solved_locally += 1
            return self._local_pool().submit(solve, job)
        fut: Future = Future()
        with self._lock:
            if self._closed:  # the child has gone (the receiver said why)
                self.solved_locally += 1
                return self._local_pool().submit(solve, job)
            base = None
            if (  # the child's last solution is the job's base, and nothing is in flight
                job.initial_fresh_keys is not None
                and self._last_result is not None
                and self._last_result[0] is job.initial_base
                and not self._jobs
            ):
                base = self._last_result[1]
            job_id = next(self._ids)
            self._jobs[job_id] = (fut, job)
        values = job.initial if base is None else _subset(job.initial, job.initial_fresh_keys)
        msg = {
            "op": "solve",
            "id": job_id,
            "n_factors": job.graph.size(),
            "values": encode_values(values),
            "settings": job_settings(job),
        }
        if base is not None:
            msg["base"] = base
        self.values_sent.append(values.size())
        self._outbox.put(msg)
        return fut

    def shutdown(self) -> None:
        if self._proc is not None:
            self._stopping = True
            self._outbox.put({"op": "stop"})
            self._outbox.put(None)
            for t in self._threads:
                t.join(timeout=30)
            try:
                self._proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
            self._proc = None
        if self._local is not None:
            self._local.shutdown(wait=True)

    # -------------------------------------------------------------- internals
    def _start(self) -> bool:
        root = str(Path(__file__).resolve().parents[2])  # a source checkout need not be installed
        env = {**os.environ, **SINGLE_THREAD_ENV}
        env["PYTHONPATH"] = os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p)
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-m", "urbannav_gtsam.estimator.process"],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                env=env,
            )
        except OSError as exc:
            self._fall_back(f"cannot start the re-solve worker process: {exc}")
            return False
        self._threads = [
            threading.Thread(target=self._send_loop, name="resolve-send", daemon=True),
            threading.Thread(target=self._receive_loop, name="resolve-receive", daemon=True),
        ]
        for t in self._threads:
            t.start()
        return True

    def _send_loop(self) -> None:
        """Writes the outbox to the child (a full pipe blocks this thread, not the epoch loop)."""
        stdin = self._proc.stdin
        while (msg := self._outbox.get()) is not None:
            try:
                pickle.dump(msg, stdin, protocol=_PROTOCOL)
                stdin.flush()
            except (BrokenPipeError, OSError):
                break  # the receiver reports the child's exit
        with contextlib.suppress(OSError):
            stdin.close()

    def _receive_loop(self) -> None:
        """Resolves the futures from the child's replies; on its exit fails the pending ones."""
        stdout = self._proc.stdout
        while True:
            try:
                reply = pickle.load(stdout)
            except (EOFError, OSError, pickle.UnpicklingError):
                break
            with self._lock:
                fut, job = self._jobs.pop(reply["id"], (None, None))
            if fut is None:
                continue
            if "desync" in reply:
                self._fall_back(f"the re-solve worker lost the graph ({reply['desync']})")
                self._solve_locally(fut, job)
            elif "error" in reply:
                fut.set_exception(RuntimeError(f"re-solve worker: {reply['error']}"))
            else:
                self.solved_in_worker += 1
                result = decode_result(reply["result"])
                with self._lock:
                    self._last_result = (result, reply["id"])
                fut.set_result(result)
        proc = self._proc
        code = proc.wait() if proc is not None else None
        with self._lock:
            self._closed = True
            pending, self._jobs = self._jobs, {}
        if pending or not self._stopping:
            self._fall_back(f"the re-solve worker process exited (code {code})")
        for fut, job in pending.values():
            self._solve_locally(fut, job)

    def _solve_locally(self, fut: Future, job: BatchJob) -> None:
        """Solve a job the child did not, in the local thread, into its future."""

        self.solved_locally += 1

        def run() -> None:
            try:
                fut.set_result(solve(job))
            except Exception as exc:
                fut.set_exception(exc)

        self._local_pool().submit(run)

    def _fall_back(self, why: str) -> None:
        if self._fallback is None:
            self._fallback = why
            log.warning("re-solves run in a local thread from now on: %s", why)

    def _local_pool(self) -> ThreadPoolExecutor:
        if self._local is None:
            self._local = ThreadPoolExecutor(max_workers=1, thread_name_prefix="batch-resolve")
        return self._local


if __name__ == "__main__":
    main()

"""The reused reader process: cases run in a spawned worker with a per-case timeout.

A segfault in C code (pyrtklib, GEOS, PROJ) or a hang kills only the worker; :class:`Worker`
reports it as ``crash`` or ``hang`` and starts a new one for the next case. The child finds
:func:`_serve` by its module name, ``urbannav_gtsam.fuzz.worker``.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
from typing import Any

from urbannav_gtsam.fuzz.oracles import run_case_inline


def _serve(conn) -> None:
    """The worker's loop: import the readers once, then run each (call, paths, extra) sent."""
    import logging
    import warnings

    logging.disable(logging.CRITICAL)
    warnings.simplefilter("ignore")
    # the readers, imported once (not per case)
    import urbannav_gtsam.config
    import urbannav_gtsam.datasets.calibration
    import urbannav_gtsam.datasets.truth
    import urbannav_gtsam.evaluate
    import urbannav_gtsam.gnss.rinex
    import urbannav_gtsam.lidar.compass
    import urbannav_gtsam.lidar.odometry
    import urbannav_gtsam.lidar.scan_files
    import urbannav_gtsam.maps.readers  # noqa: F401

    conn.send("ready")
    while True:
        try:
            msg = conn.recv()
        except EOFError:
            return
        if msg is None:
            return
        call, paths, extra = msg
        conn.send(run_case_inline(call, paths, extra))


class Worker:
    """A reused reader process with a per-case timeout; restarted after a crash or hang."""

    def __init__(self, timeout_s: float = 10.0) -> None:
        self.timeout_s = timeout_s
        self.proc: mp.process.BaseProcess | None = None
        self.conn = None
        self.restarts = 0

    def start(self) -> None:
        ctx = mp.get_context("spawn")
        parent, child = ctx.Pipe()
        self.proc = ctx.Process(target=_serve, args=(child,), daemon=True)
        self.proc.start()
        child.close()
        self.conn = parent
        if not parent.poll(120) or parent.recv() != "ready":
            raise RuntimeError("fuzz worker did not start")

    def stop(self) -> None:
        if self.proc is None:
            return
        with contextlib.suppress(OSError, BrokenPipeError):
            self.conn.send(None)
        self.proc.join(2)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(2)
        self.conn.close()
        self.proc = None

    def _kill(self) -> None:
        if self.proc is not None:
            self.proc.kill()
            self.proc.join(5)
            self.conn.close()
            self.proc = None
        self.restarts += 1

    def run(self, call: str, paths: dict[str, str], extra: dict[str, Any]) -> tuple[str, str, str]:
        """Like :func:`run_case_inline`, plus ``hang`` (timeout) and ``crash`` for a dead worker."""
        if self.proc is None:
            self.start()
        try:
            self.conn.send((call, paths, extra))
            if self.conn.poll(self.timeout_s):
                return self.conn.recv()
        except (EOFError, OSError, BrokenPipeError):
            pass
        else:  # timeout
            if self.proc.is_alive():
                self._kill()
                return "hang", f"no result within {self.timeout_s:g} s", ""
        self.proc.join(5)
        code = self.proc.exitcode
        self._kill()
        sig = f"signal {-code}" if code is not None and code < 0 else f"exit code {code}"
        return "crash", f"worker process died ({sig})", f"worker died: {sig}"

    def __enter__(self) -> Worker:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

"""Fixed-lag outputs: each published epoch as the navigator knows it L seconds later.

For a user who can wait a little (``outputs.lags_s``, e.g. 2 s and 10 s): the estimate of epoch
t is taken when the first epoch at least L seconds after it (less :data:`TOLERANCE_S`, receiver
time tags jitter by milliseconds) has been added. For the factor graph that is the iSAM2
estimate of epoch t at that moment (``FactorGraphEstimator.lagged_estimate``: position, velocity
and its marginal covariance, background re-solves merged so far included); for causal estimators
(WLS, EKF) it equals the online estimate. Epochs whose lag is not reached when their graph ends
(the end of the stream, a restart) take the graph's estimate at that moment, before its final
solve. The status and reason are the online epoch's; the protection levels are recomputed from
the lagged covariance. Written as ``trajectory_lag{L}s.csv`` and scored in ``metrics.json``
under ``lag{L}s`` (:func:`lag_name`).
"""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import replace

from .protection import protection_levels
from .records import Estimate

log = logging.getLogger("urbannav_gtsam.lagged")

#: An epoch counts as L seconds later when it is at least L - TOLERANCE_S later [s].
TOLERANCE_S = 0.1


def lag_name(lag_s: float) -> str:
    """``lag2s`` for 2 s: the metrics.json key; the file is ``trajectory_{lag_name}.csv``."""
    return f"lag{lag_s:g}s"


class LagRecorder:
    """Collects the fixed-lag estimates (see the module docstring); ``out[L]`` in time order."""

    def __init__(self, lags_s: list[float], k: tuple[float, float]) -> None:
        self.lags = [float(x) for x in lags_s]
        self.k = k
        self.out: dict[float, list[Estimate]] = {lag: [] for lag in self.lags}
        self._pending: dict[float, deque] = {lag: deque() for lag in self.lags}

    def record(self, online: Estimate, graph=None, k: int | None = None) -> None:
        """A published online estimate; ``graph``: the ``FactorGraphEstimator`` holding it as
        epoch ``k`` (None: a causal estimator, the lagged estimate is the online one). Then the
        pending epochs this one is L seconds after are taken."""
        if not self.lags:
            return
        for lag in self.lags:
            if graph is None:
                self.out[lag].append(replace(online))
            else:
                self._pending[lag].append((online, graph, k))
        self.advance(online)

    def advance(self, now: Estimate) -> None:
        """Take every pending epoch that ``now`` (the newest epoch's estimate) is L seconds after."""
        for lag, q in self._pending.items():
            while q and (now.time - q[0][0].time) >= lag - TOLERANCE_S:
                self._take(lag, *q.popleft())

    def flush(self, graph=None) -> None:
        """Take the pending epochs of ``graph`` (all when None) at its current estimate: it ends."""
        for lag, q in self._pending.items():
            keep: deque = deque()
            while q:
                item = q.popleft()
                if graph is None or item[1] is graph:
                    self._take(lag, *item)
                else:
                    keep.append(item)
            self._pending[lag] = keep

    def _take(self, lag: float, online: Estimate, graph, k: int) -> None:
        try:
            est = graph.lagged_estimate(k)
        except (RuntimeError, IndexError) as exc:  # a broken iSAM2: what was published
            log.debug("lagged estimate of epoch %s failed (%s): the online one", online.time, exc)
            est = replace(online)
        est.n_sats, est.status, est.reason = online.n_sats, online.status, online.reason
        est.hpl_m, est.vpl_m = protection_levels(est, self.k)
        self.out[lag].append(est)

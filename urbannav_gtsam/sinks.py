"""What the navigator hands on per epoch (``EpochRecord``) and the ``Sink`` base class.

A sink (the live trajectory writer, the Rerun viewer, an application's own) subclasses
:class:`Sink` and overrides what it needs; every hook is a no-op by default.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .records import Estimate, GnssEpoch, PseudorangeSet


@dataclass
class EpochRecord:
    """What one processed epoch hands to the sinks (viewer, live writers).

    ``measurements``: what the estimator used (after the building map, if any);
    ``visibility``: (measurements before the map stage, their ``VisibilityLabels``) or None;
    ``estimate``: the online estimate; ``step_time_s``: wall time of front-end + estimator [s];
    ``lidar``: what the LiDAR front-ends saw (``lidar.view.LidarView``), or None;
    ``spp_ecef_m``: the epoch's GPS-only single-point fix, the viewer's baseline, or None.
    """

    epoch: GnssEpoch
    measurements: PseudorangeSet
    estimate: Estimate
    visibility: tuple | None
    step_time_s: float
    lidar: Any = None
    spp_ecef_m: np.ndarray | None = None  # the epoch's single-point fix (ECEF [m]), if computed


class Sink:
    """Receives every processed epoch of the first (online) pass; ``on_finish`` gets the result.
    ``on_start(replay)`` gets the ``pipeline.Replay`` (its ``cfg``, ``dataset`` and ``nlos``)."""

    def on_start(self, replay) -> None:
        """Before the first message."""

    def on_epoch(self, record: EpochRecord) -> None:
        """After each published epoch of the online pass."""

    def on_finish(self, result) -> None:
        """With the ``pipeline.ReplayResult`` once the outputs are known."""

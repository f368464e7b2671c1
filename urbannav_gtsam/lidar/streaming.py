"""LiDAR sources that grow as their messages arrive (the Navigator's odometry and heading).

Each answers the queries of its precomputed counterpart (``covers``, ``delta``, ``pose_at``,
``rotation_at``; ``covers``/``heading_enu`` for a heading) over what has arrived so far, and
``settled(t, now)``: whether a message after ``now`` (the latest message time) could still change
its answer at ``t``. Messages come in time order; the answers over the messages so far equal
those of the precomputed source over the whole recording wherever ``settled`` holds.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from urbannav_gtsam.lidar.compass import SampledHeading
from urbannav_gtsam.lidar.icp_odometry import IcpConfig, IncrementalKissIcp, SegmentedOdometry
from urbannav_gtsam.lidar.odometry import PrecomputedOdometry
from urbannav_gtsam.records import GpsTime, Heading, LidarPose


class KissIcpOdometry(SegmentedOdometry):
    """KISS-ICP registering each scan as it arrives (``add_scan``); the segments so far behind
    the :class:`SegmentedOdometry` interface."""

    def __init__(self, cfg: IcpConfig) -> None:
        self.icp = IncrementalKissIcp(cfg)
        self.report = self.icp.report

    @property
    def segments(self) -> list[PrecomputedOdometry]:
        return self.icp.segments

    @property
    def source(self) -> str:
        return ", ".join(s.source for s in self.segments) or "KISS-ICP (no segment yet)"

    def add_scan(self, scan) -> bool:
        return self.icp.add_scan(scan)

    def settled(self, t: GpsTime, now: GpsTime) -> bool:
        return self.icp.settled(t, now)

    def close(self) -> None:
        self.icp.close()


class StreamedPoses:
    """Precomputed odometry poses (:class:`~urbannav_gtsam.records.LidarPose`) as they arrive:
    one :class:`PrecomputedOdometry` over the poses so far (rebuilt after each new pose)."""

    def __init__(self, source: str = "precomputed LiDAR odometry") -> None:
        self.source = source
        self._ref: GpsTime | None = None
        self._t: list[float] = []
        self._pos: list[np.ndarray] = []
        self._rot: list[np.ndarray] = []
        self._odom: PrecomputedOdometry | None = None

    def add_pose(self, pose: LidarPose) -> None:
        if self._ref is None:
            self._ref = pose.time
        t = pose.time - self._ref
        if self._t and t <= self._t[-1]:
            return  # not after the last pose: the odometry's times must increase
        self._t.append(t)
        self._pos.append(np.asarray(pose.position_m, float))
        self._rot.append(np.asarray(pose.rotation, float))
        self._odom = None

    @property
    def odometry(self) -> PrecomputedOdometry | None:
        if self._odom is None and len(self._t) >= 2:
            self._odom = PrecomputedOdometry(
                self._ref,
                np.asarray(self._t),
                np.asarray(self._pos),
                np.asarray(self._rot),
                self.source,
            )
        return self._odom

    @property
    def segments(self) -> list[PrecomputedOdometry]:
        o = self.odometry
        return [o] if o is not None else []

    def settled(self, t: GpsTime, now: GpsTime) -> bool:
        return bool(self._t) and self._ref.add(self._t[-1]) - t >= -1e-9

    def covers(self, t0: GpsTime, t1: GpsTime) -> bool:
        o = self.odometry
        return o is not None and o.covers(t0, t1)

    def delta(self, t0: GpsTime, t1: GpsTime):
        o = self.odometry
        return o.delta(t0, t1) if o is not None else (np.full(3, np.nan), math.nan, math.nan)

    def pose_at(self, t: GpsTime):
        o = self.odometry
        return o.pose_at(t) if o is not None else (np.full(3, np.nan), math.nan)

    def rotation_at(self, t: GpsTime) -> np.ndarray:
        o = self.odometry
        return o.rotation_at(t) if o is not None else np.full((3, 3), np.nan)


class StreamedHeading(SampledHeading):
    """Heading readings (:class:`~urbannav_gtsam.records.Heading`) as they arrive, interpolated
    like :class:`~urbannav_gtsam.lidar.compass.CompassFile` over the readings so far."""

    def __init__(
        self, description: str = "compass", simulated: bool = False, path: Path | None = None
    ) -> None:
        """``path``: the compass file the readings come from (for the run's provenance), or None."""
        self.description = description
        self.simulated = simulated
        self.path = path
        self.ref = None
        self._t: list[float] = []
        self._yaw: list[float] = []
        self._sig: list[float] = []
        self._cache: tuple[np.ndarray, np.ndarray] | None = None

    def add_heading(self, h: Heading) -> None:
        if self.ref is None:
            self.ref = h.time
        t = h.time - self.ref
        if self._t and t <= self._t[-1]:
            return
        self._t.append(t)
        self._yaw.append(float(h.yaw_enu_rad))
        self._sig.append(float(h.sigma_rad))
        self._cache = None

    def _arrays(self) -> tuple[np.ndarray, np.ndarray]:
        if self._cache is None:
            self._cache = (np.asarray(self._t), np.unwrap(np.asarray(self._yaw)))
        return self._cache

    @property
    def t_s(self) -> np.ndarray:  # type: ignore[override]
        return self._arrays()[0]

    @property
    def samples_rad(self) -> np.ndarray:  # type: ignore[override]
        return self._arrays()[1]

    @property
    def sigma_rad(self) -> float:
        return float(np.median(self._sig)) if self._sig else math.nan

    def covers(self, t: GpsTime) -> bool:
        return bool(self._t) and super().covers(t)

    def settled(self, t: GpsTime, now: GpsTime) -> bool:
        return bool(self._t) and self.ref.add(self._t[-1]) - t >= -1e-9

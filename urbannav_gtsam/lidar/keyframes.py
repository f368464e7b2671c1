"""Keyframes: one levelled scan per GNSS-rate step, in ENU axes, for map matching and loop closure.

The scans are read once, in time order. A scan within ``max_offset_s`` of the ``every_s``
grid of GPS time (where the 1 Hz epochs and the odometry-only bridge epochs fall) is turned by
the mount yaw into the level body frame (x along the heading, y left, z up; the sensor is
level), voxel-downsampled and kept as OFFSETS [m] from the sensor. The heading that turns it
into ENU axes is asked for only when the keyframe is used (``KeyframeIndex.points_enu``), so a
heading learned online (``heading_alignment``) serves as well as a compass. A keyframe carries
no position: it is anchored at the state of its epoch, so every re-solve of the graph
re-anchors it.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from urbannav_gtsam.lidar.odometry import rot_z
from urbannav_gtsam.records import GpsTime

log = logging.getLogger("urbannav_gtsam.lidar")


@dataclass
class Keyframe:
    """One scan: its GPS ``time`` and ``points`` (N, 3) float32 offsets [m] from the sensor in the
    level body frame (ENU axes when its index has no heading)."""

    time: GpsTime
    points: np.ndarray


def voxel_downsample(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """One centroid per occupied voxel of edge ``voxel_m`` [m] (Open3D's voxel grid)."""
    import open3d as o3d

    if len(points) == 0:
        return np.zeros((0, 3))
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, float)))
    return np.asarray(pc.voxel_down_sample(float(voxel_m)).points)


class KeyframeMaker:
    """Makes keyframes from scans offered one at a time in time order (see the module
    docstring): ``offer(scan)`` returns the scan's keyframe, or None when it is off the grid,
    too soon after the last keyframe, or has no finite point in range."""

    def __init__(
        self,
        *,
        mount_yaw_rad: float = 0.0,
        every_s: float = 1.0,
        max_offset_s: float = 0.06,
        voxel_m: float = 0.5,
        max_range_m: float = 100.0,
    ) -> None:
        self.every_s, self.max_offset_s = every_s, max_offset_s
        self.voxel_m, self.max_range_m = voxel_m, max_range_m
        self._turn = rot_z(mount_yaw_rad)
        self._last = -math.inf

    def offer(self, scan) -> Keyframe | None:
        t = GpsTime(int(scan.week), float(scan.tow))
        s = t.total_seconds
        every, off = self.every_s, self.max_offset_s
        if abs(s - every * round(s / every)) > off or s - self._last < every - off:
            return None
        pts = np.asarray(scan.points, float).reshape(-1, 3)
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        pts = pts[np.linalg.norm(pts, axis=1) <= self.max_range_m]
        if len(pts) == 0:
            return None
        self._last = s
        return Keyframe(t, voxel_downsample(pts @ self._turn.T, self.voxel_m).astype(np.float32))


def build_keyframes(
    scans: Iterable,
    *,
    mount_yaw_rad: float = 0.0,
    every_s: float = 1.0,
    max_offset_s: float = 0.06,
    voxel_m: float = 0.5,
    max_range_m: float = 100.0,
) -> list[Keyframe]:
    """Keyframes from ``scans`` (``week``, ``tow``, sensor-frame ``points``), see the module
    docstring. Scans with no finite point in range are left out."""
    maker = KeyframeMaker(
        mount_yaw_rad=mount_yaw_rad,
        every_s=every_s,
        max_offset_s=max_offset_s,
        voxel_m=voxel_m,
        max_range_m=max_range_m,
    )
    out = [kf for kf in (maker.offer(scan) for scan in scans) if kf is not None]
    log.info("LiDAR keyframes: %d (one per %.1f s)", len(out), every_s)
    return out


class KeyframeIndex:
    """Keyframes by time: ``at(t)`` is the keyframe within ``max_offset_s`` of ``t``, or None;
    ``yaw(kf)`` [rad, CCW from East] and ``points_enu(kf)`` turn a keyframe to ENU axes with
    ``heading`` (``covers``/``heading_enu``), asked at use time. Without a heading the points are
    taken as ENU already (yaw 0)."""

    def __init__(self, keyframes: list[Keyframe], max_offset_s: float = 0.06, heading=None) -> None:
        self.keyframes = list(keyframes)
        self.max_offset_s = max_offset_s
        self.heading = heading
        self._times = [k.time.total_seconds for k in self.keyframes]
        self._t = np.array(self._times)

    def add(self, kf: Keyframe) -> None:
        """Append a keyframe later than every one held (the streaming replay's order)."""
        self.keyframes.append(kf)
        self._times.append(kf.time.total_seconds)
        self._t = np.array(self._times)

    def yaw(self, kf: Keyframe) -> float:
        """The heading [rad] at the keyframe's time; NaN when the heading does not cover it."""
        h = self.heading
        if h is None:
            return 0.0
        return float(h.heading_enu(kf.time)) if h.covers(kf.time) else math.nan

    def points_enu(self, kf: Keyframe) -> np.ndarray | None:
        """(N, 3) offsets [m] in ENU axes, or None without a heading at its time."""
        yaw = self.yaw(kf)
        if not math.isfinite(yaw):
            return None
        return (
            kf.points
            if yaw == 0.0 and self.heading is None
            else (kf.points @ rot_z(yaw).T.astype(np.float32))
        )

    def __len__(self) -> int:
        return len(self.keyframes)

    def at(self, t: GpsTime) -> Keyframe | None:
        if len(self._t) == 0:
            return None
        s = t.total_seconds
        i = int(np.searchsorted(self._t, s))
        best = min(
            (j for j in (i - 1, i) if 0 <= j < len(self._t)), key=lambda j: abs(self._t[j] - s)
        )
        return self.keyframes[best] if abs(self._t[best] - s) <= self.max_offset_s else None

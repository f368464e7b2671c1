"""Keyframes: one levelled scan per GNSS-rate step, in ENU axes, for map matching and loop closure.

The scans are read once, in time order. A scan within ``max_offset_s`` of the ``every_s``
grid of GPS time (where the 1 Hz epochs and the odometry-only bridge epochs fall) is turned to
ENU axes by the heading (compass + mount yaw; the sensor is level), voxel-downsampled and kept
as OFFSETS [m] from the sensor (x East, y North, z Up). A keyframe carries no position: it is
anchored at the state of its epoch, so every re-solve of the graph re-anchors it.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from urbannav_gtsam.records import GpsTime

log = logging.getLogger("urbannav_gtsam.lidar")


@dataclass
class Keyframe:
    """One scan: its GPS ``time`` and ``points`` (N, 3) float32 offsets [m] from the sensor, ENU axes."""

    time: GpsTime
    points: np.ndarray


def voxel_downsample(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """One centroid per occupied voxel of edge ``voxel_m`` [m] (Open3D's voxel grid)."""
    import open3d as o3d

    if len(points) == 0:
        return np.zeros((0, 3))
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, float)))
    return np.asarray(pc.voxel_down_sample(float(voxel_m)).points)


def build_keyframes(scans: Iterable, heading, *, mount_yaw_rad: float = 0.0, every_s: float = 1.0,
                    max_offset_s: float = 0.06, voxel_m: float = 0.5, max_range_m: float = 100.0) -> list[Keyframe]:
    """Keyframes from ``scans`` (``week``, ``tow``, sensor-frame ``points``) and ``heading``
    (``covers(t)``, ``heading_enu(t)`` [rad]); see the module docstring. Scans without a heading,
    or with no finite point in range, are left out."""
    out: list[Keyframe] = []
    last = -math.inf
    for scan in scans:
        t = GpsTime(int(scan.week), float(scan.tow))
        s = t.total_seconds
        if abs(s - every_s * round(s / every_s)) > max_offset_s or s - last < every_s - max_offset_s:
            continue
        yaw = heading.heading_enu(t) if heading.covers(t) else math.nan
        pts = np.asarray(scan.points, float).reshape(-1, 3)
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        pts = pts[np.linalg.norm(pts, axis=1) <= max_range_m]
        if not math.isfinite(yaw) or len(pts) == 0:
            continue
        last = s
        c, sn = math.cos(yaw + mount_yaw_rad), math.sin(yaw + mount_yaw_rad)
        enu = pts @ np.array([[c, -sn, 0.0], [sn, c, 0.0], [0.0, 0.0, 1.0]]).T
        out.append(Keyframe(t, voxel_downsample(enu, voxel_m).astype(np.float32)))
    log.info("LiDAR keyframes: %d (one per %.1f s)", len(out), every_s)
    return out


class KeyframeIndex:
    """Keyframes by time: ``at(t)`` is the keyframe within ``max_offset_s`` of ``t``, or None."""

    def __init__(self, keyframes: list[Keyframe], max_offset_s: float = 0.06) -> None:
        self.keyframes = keyframes
        self.max_offset_s = max_offset_s
        self._t = np.array([k.time.total_seconds for k in keyframes])

    def __len__(self) -> int:
        return len(self.keyframes)

    def at(self, t: GpsTime) -> Keyframe | None:
        if len(self._t) == 0:
            return None
        s = t.total_seconds
        i = int(np.searchsorted(self._t, s))
        best = min((j for j in (i - 1, i) if 0 <= j < len(self._t)), key=lambda j: abs(self._t[j] - s))
        return self.keyframes[best] if abs(self._t[best] - s) <= self.max_offset_s else None

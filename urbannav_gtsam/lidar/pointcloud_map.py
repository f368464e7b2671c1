"""The point-cloud map: scans anchored at the estimated trajectory, in the local ENU frame.

Each scan used (one per ``every_s`` seconds) is placed at the estimated position at its time,
turned by the heading (compass + mount yaw; the sensor is level), voxel-downsampled, merged and
downsampled again. The result is what the LiDAR saw, where the estimator believes it was: walls
that come out doubled or smeared show a trajectory or heading error at a glance. Written as a
binary little-endian PLY (x, y, z float32, metres, ENU at the dataset origin) and as LAS 1.4
(:func:`write_las`, same frame, millimetre resolution).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from urbannav_gtsam.geodesy import LocalFrame
from urbannav_gtsam.records import Estimate, GpsTime


def build_map(
    scans: Iterable,
    estimates: Sequence[Estimate],
    heading,
    origin_ecef_m: np.ndarray,
    *,
    mount_yaw_rad: float = 0.0,
    every_s: float = 1.0,
    voxel_m: float = 0.5,
    max_range_m: float = 60.0,
) -> np.ndarray:
    """(N,3) float32 ENU points [m] of the map (see the module docstring).

    ``scans``: objects with ``week``, ``tow``, ``points`` (sensor frame); ``estimates``: the
    trajectory (ECEF, time-ordered); ``heading``: ``heading_enu(t)`` [rad]. Scans outside the
    trajectory's span, or without a heading, are left out; points beyond ``max_range_m`` too.
    """
    import open3d as o3d

    if not estimates:
        return np.zeros((0, 3), np.float32)
    frame = LocalFrame(origin_ecef_m)
    ref = estimates[0].time
    t_est = np.array([e.time - ref for e in estimates])
    enu = frame.to_enu(np.array([e.pos_ecef_m for e in estimates]))
    parts: list[np.ndarray] = []
    last: float | None = None
    for scan in scans:
        t = GpsTime(int(scan.week), float(scan.tow))
        s = t - ref
        if s < t_est[0] or s > t_est[-1] or (last is not None and s - last < every_s - 1e-6):
            continue
        yaw = heading.heading_enu(t)
        if not math.isfinite(yaw):
            continue
        pts = np.asarray(scan.points, float).reshape(-1, 3)
        pts = pts[np.all(np.isfinite(pts), axis=1) & (np.linalg.norm(pts, axis=1) <= max_range_m)]
        if len(pts) == 0:
            continue
        last = s
        c, sn = math.cos(yaw + mount_yaw_rad), math.sin(yaw + mount_yaw_rad)
        rz = np.array([[c, -sn, 0.0], [sn, c, 0.0], [0.0, 0.0, 1.0]])
        pos = np.array([np.interp(s, t_est, enu[:, k]) for k in range(3)])
        pc = o3d.geometry.PointCloud(
            o3d.utility.Vector3dVector(pts @ rz.T + pos)
        ).voxel_down_sample(voxel_m)
        parts.append(np.asarray(pc.points))
    if not parts:
        return np.zeros((0, 3), np.float32)
    merged = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.concatenate(parts)))
    return np.asarray(merged.voxel_down_sample(voxel_m).points, np.float32)


def build_map_from_keyframes(
    keyframes,
    estimates: Sequence[Estimate],
    origin_ecef_m: np.ndarray,
    *,
    voxel_m: float = 0.5,
    max_range_m: float = 60.0,
) -> np.ndarray:
    """(N,3) float32 ENU points [m] of the map from the replay's keyframes (``lidar.keyframes.
    KeyframeIndex``: one levelled scan per second, already downsampled, turned by its heading),
    each placed at the estimated position at its time: the same map as ``build_map`` without
    reading the scans again."""
    import open3d as o3d

    if not estimates or keyframes is None or len(keyframes) == 0:
        return np.zeros((0, 3), np.float32)
    frame = LocalFrame(origin_ecef_m)
    ref = estimates[0].time
    t_est = np.array([e.time - ref for e in estimates])
    enu = frame.to_enu(np.array([e.pos_ecef_m for e in estimates]))
    parts = []
    for kf in keyframes.keyframes:
        s = kf.time - ref
        pts = keyframes.points_enu(kf)
        if s < t_est[0] or s > t_est[-1] or pts is None:
            continue
        pts = np.asarray(pts, float)
        pts = pts[np.linalg.norm(pts, axis=1) <= max_range_m]
        pos = np.array([np.interp(s, t_est, enu[:, k]) for k in range(3)])
        parts.append(pts + pos)
    if not parts:
        return np.zeros((0, 3), np.float32)
    merged = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.concatenate(parts)))
    return np.asarray(merged.voxel_down_sample(voxel_m).points, np.float32)


def write_ply(path: Path, points: np.ndarray) -> Path:
    """Binary little-endian PLY of (N,3) points (x, y, z float32 [m]), written atomically."""
    from urbannav_gtsam.atomic import atomic_write_bytes

    pts = np.ascontiguousarray(np.asarray(points, "<f4").reshape(-1, 3))
    head = (
        f"ply\nformat binary_little_endian 1.0\ncomment urbannav-gtsam point-cloud map, ENU [m] at the "
        f"dataset origin\nelement vertex {len(pts)}\nproperty float x\nproperty float y\nproperty float z\n"
        "end_header\n"
    ).encode("ascii")
    return atomic_write_bytes(Path(path), head + pts.tobytes())


#: LAS coordinate resolution [m] (x, y, z).
LAS_SCALE_M = 0.001
#: ``user_id`` of the VLR that records the ENU frame (see :func:`write_las`).
LAS_FRAME_VLR_USER_ID = "urbannav-gtsam"
LAS_FRAME_VLR_RECORD_ID = 1


def write_las(path: Path, points: np.ndarray, origin_ecef_m: np.ndarray | None = None) -> Path:
    """LAS 1.4, point format 6, of (N,3) points [m], written atomically; returns ``path``.

    Coordinates are in the same **local ENU frame** as :func:`write_ply` (x = east, y = north,
    z = up, metres, at the dataset origin), *not* a projected CRS: the file carries no CRS
    record, and GIS tools will show it at the wrong place unless told the frame. Stored as
    integers with scale 0.001 m (so read-back coordinates are within 0.5 mm) and offsets at
    the minimum (rounded to the millimetre). Rows with a NaN or infinite coordinate are dropped;
    an empty array gives a valid file with no points. Every point has return 1 of 1.

    ``origin_ecef_m``: the frame's ECEF origin [m]; when given it is recorded in a VLR
    (``user_id`` :data:`LAS_FRAME_VLR_USER_ID`, ``record_id`` 1) whose data is UTF-8 JSON
    ``{"frame": "ENU", "units": "m", "origin_ecef_m": [x, y, z], "origin_lat_deg": ...,
    "origin_lon_deg": ..., "origin_h_m": ...}`` (WGS84, ellipsoidal height), and the header's
    system identifier says ``local ENU [m]`` either way.
    """
    import io
    import json

    import laspy

    from urbannav_gtsam.atomic import atomic_write_bytes
    from urbannav_gtsam.geodesy import ecef_to_lla

    pts = np.asarray(points, float).reshape(-1, 3)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales = np.full(3, LAS_SCALE_M)
    lo = pts.min(axis=0) if len(pts) else np.zeros(3)
    header.offsets = np.floor(lo / LAS_SCALE_M) * LAS_SCALE_M
    if len(pts) and float(np.max(pts.max(axis=0) - header.offsets)) > 2.0e6:
        raise ValueError("write_las: points span more than 2000 km: not a local ENU map")
    header.system_identifier = "urbannav-gtsam local ENU [m]"
    header.generating_software = "urbannav-gtsam"
    if origin_ecef_m is not None:
        origin = np.asarray(origin_ecef_m, float).reshape(3)
        lat, lon, h = (float(v) for v in ecef_to_lla(origin))
        doc = {
            "frame": "ENU",
            "units": "m",
            "origin_ecef_m": [round(float(v), 4) for v in origin],
            "origin_lat_deg": round(math.degrees(lat), 10),
            "origin_lon_deg": round(math.degrees(lon), 10),
            "origin_h_m": round(h, 4),
        }
        header.vlrs.append(
            laspy.VLR(
                user_id=LAS_FRAME_VLR_USER_ID,
                record_id=LAS_FRAME_VLR_RECORD_ID,
                description="local ENU frame origin",
                record_data=json.dumps(doc, allow_nan=False).encode("utf-8"),
            )
        )
    las = laspy.LasData(header)
    las.x, las.y, las.z = pts[:, 0], pts[:, 1], pts[:, 2]
    if len(pts):
        las.return_number = np.ones(len(pts), np.uint8)
        las.number_of_returns = np.ones(len(pts), np.uint8)
    buf = io.BytesIO()
    las.write(buf, do_compress=False)
    return atomic_write_bytes(Path(path), buf.getvalue())

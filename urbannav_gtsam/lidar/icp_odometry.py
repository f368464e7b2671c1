"""LiDAR odometry by KISS-ICP (point-to-point ICP against a local voxel map) on raw scans.

Input: scans in time order (GPS week, time of week [s], points (N,3) in the sensor frame [m]).
Output: a :class:`~urbannav_gtsam.lidar.odometry.PrecomputedOdometry` of the sensor poses
(sensor-to-world, the world being the first accepted scan's sensor frame), the same object the
replay uses for precomputed poses, plus a report of the scans that were skipped and why.

Bad scans never stop the odometry: non-finite points are dropped; a scan with fewer than
``min_points`` points left (empty, all-NaN, a sensor dropout) is skipped with a log line and a
count; a gap of more than ``max_gap_s`` between accepted scans (or an ICP step faster than
``max_speed_mps``, a diverged registration) ends the current odometry segment, and a new one starts:
the replay then bridges nothing across that gap with LiDAR (GNSS alone carries the estimate).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from urbannav_gtsam.lidar.odometry import PrecomputedOdometry
from urbannav_gtsam.records import GpsTime

log = logging.getLogger("urbannav_gtsam.lidar")


class IcpConfig(BaseModel):
    """KISS-ICP settings (units in the names)."""

    model_config = ConfigDict(extra="forbid")
    voxel_size_m: float = Field(1.5, gt=0, description="KISS-ICP map voxel size [m]")
    max_range_m: float = Field(100.0, gt=0)
    min_range_m: float = Field(0.5, ge=0)
    min_points: int = Field(
        2000,
        ge=10,
        description="scans with fewer finite points are skipped (too little "
        "structure in range to register)",
    )
    scan_interval_s: float = Field(
        0.45,
        ge=0,
        description="use the first good scan at least this long after the last one used (0.45: 2 Hz from "
        "a 10 Hz LiDAR; on the simulator 1 s steps are better at 2 Hz than at 5 Hz: 4 cm against 5 cm median). By time, "
        "not by count: KISS-ICP predicts with the last step, so the steps must stay regular when scans are skipped",
    )
    warmup_scans: int = Field(
        10,
        ge=0,
        description="scans used at the full rate when a segment starts: from rest, KISS-ICP's constant-velocity "
        "guess is zero and a 2.5 m step along a self-similar street locks onto the wrong facade recess",
    )
    max_gap_s: float = Field(
        1.5, gt=0, description="a longer gap between used scans starts a new segment [s]"
    )
    max_speed_mps: float = Field(
        25.0, gt=0, description="a faster step between used scans is a failed registration"
    )
    max_iterations: int = Field(
        50, ge=5, description="ICP iterations per scan (KISS-ICP's default is 500)"
    )
    max_points_per_voxel: int = Field(20, ge=1)
    max_threads: int = Field(
        0, ge=0, description="KISS-ICP registration threads; 0 = every core (a sweep job sets 1)"
    )
    vertical_sigma_m: float = Field(
        3.0,
        gt=0,
        description="vertical sigma per odometry step [m]: a level VLP-16 at 30 m sees no ground, and "
        "KISS-ICP's vertical steps on the simulator are poor (0.4-1.7 m RMS per 1 s) whatever the scan's vertical "
        "information, so the vertical is left to GNSS and the motion model",
    )
    degeneracy_ratio: float = Field(
        0.03,
        gt=0,
        lt=1,
        description="a horizontal direction whose point-to-plane information (sum of n n^T over the "
        "scan's normals) is below this share of the strongest is degenerate: ICP cannot see motion along it (a corridor)",
    )
    degenerate_sigma_m: float = Field(
        5.0, gt=0, description="odometry sigma per step along a degenerate direction [m]"
    )
    normals_voxel_m: float = Field(
        1.0, gt=0, description="voxel size for the degeneracy normals [m]"
    )


@dataclass
class IcpReport:
    """What the ICP front-end did: scans used, skipped per reason, segments, time per scan."""

    used: int = 0
    skipped: dict[str, int] = field(default_factory=dict)
    degenerate_scans: int = 0
    segments: int = 0
    ms_per_scan: float = 0.0

    def skip(self, reason: str) -> None:
        self.skipped[reason] = self.skipped.get(reason, 0) + 1


def _information(points: np.ndarray, voxel_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Translation information of a scan for point-to-plane ICP: eigenvalues of sum(n n^T) over its
    normals, as shares of the largest (ascending), and the eigenvectors (columns, sensor frame).
    A share near 0 means ICP cannot observe motion along that axis (a corridor along the street,
    the vertical when only walls are in view)."""
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    pc = pc.voxel_down_sample(voxel_m)
    if len(pc.points) < 10:
        return np.zeros(3), np.eye(3)
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(12))
    n = np.asarray(pc.normals)
    w, v = np.linalg.eigh(n.T @ n)
    return np.clip(w / max(w[-1], 1e-12), 0.0, 1.0), v


def _new_icp(cfg: IcpConfig):
    from kiss_icp.config import KISSConfig
    from kiss_icp.kiss_icp import KissICP

    kc = KISSConfig()
    kc.data.max_range, kc.data.min_range, kc.data.deskew = cfg.max_range_m, cfg.min_range_m, False
    kc.mapping.voxel_size = cfg.voxel_size_m
    kc.mapping.max_points_per_voxel = cfg.max_points_per_voxel
    kc.registration.max_num_iterations = cfg.max_iterations
    kc.registration.max_num_threads = cfg.max_threads
    return KissICP(kc)


def kiss_icp_odometry(
    scans: Iterable, cfg: IcpConfig | None = None
) -> tuple[list[PrecomputedOdometry], IcpReport]:
    """Run KISS-ICP over ``scans`` (objects with ``week``, ``tow``, ``points``); returns one
    odometry per continuous segment (at least two scans) and the report."""
    icp = IncrementalKissIcp(cfg)
    for scan in scans:
        icp.add_scan(scan)
    icp.close()
    return icp.closed_segments, icp.report


class _GrowingSegment:
    """The poses of one KISS-ICP segment so far; ``odometry`` is a :class:`PrecomputedOdometry`
    of them (rebuilt when a pose was added since the last query), or None below two poses."""

    def __init__(self, ref: GpsTime, index: int) -> None:
        self.ref, self.index = ref, index
        self.times: list[float] = []
        self.poses: list[np.ndarray] = []
        self.ratios: list[tuple[np.ndarray, np.ndarray]] = []
        self._odometry: PrecomputedOdometry | None = None

    def append(self, t_s: float, pose: np.ndarray, ratio: tuple[np.ndarray, np.ndarray]) -> None:
        self.times.append(t_s)
        self.poses.append(pose)
        self.ratios.append(ratio)
        self._odometry = None

    @property
    def odometry(self) -> PrecomputedOdometry | None:
        if self._odometry is None and len(self.times) >= 2:
            mats = np.asarray(self.poses)
            seg = PrecomputedOdometry(
                self.ref,
                np.asarray(self.times),
                mats[:, :3, 3],
                mats[:, :3, :3],
                source=f"KISS-ICP segment {self.index + 1}",
            )
            seg.information_ratio = np.array(
                [r for r, _ in self.ratios]
            )  # (N,3) ascending, of the strongest
            seg.information_axes = np.array(
                [v for _, v in self.ratios]
            )  # (N,3,3) columns, sensor frame
            self._odometry = seg
        return self._odometry


class IncrementalKissIcp:
    """KISS-ICP fed one scan at a time (``add_scan``), in time order: the odometry so far is
    :attr:`segments` (closed ones and the open one once it holds two poses), behind the
    one-odometry interface of :class:`SegmentedOdometry`. ``settled(t, now)`` says whether a later
    scan can still change what the odometry says at ``t`` (``now``: the latest message time)."""

    def __init__(self, cfg: IcpConfig | None = None) -> None:
        self.cfg = cfg or IcpConfig()
        self.report = IcpReport()
        self.closed_segments: list[PrecomputedOdometry] = []
        self._open: _GrowingSegment | None = None
        self._icp = None
        self._last_t: GpsTime | None = None  # the last scan used
        self._carry: np.ndarray | None = (
            None  # body-frame velocity [m/s] at the end of the last segment
        )
        self._t_cpu = 0.0

    # ---- the odometry so far ------------------------------------------------------------------
    @property
    def segments(self) -> list[PrecomputedOdometry]:
        """The segments so far (a segment starts after a scan gap or a failed registration)."""
        open_ = self._open.odometry if self._open is not None else None
        return self.closed_segments + ([open_] if open_ is not None else [])

    @property
    def last_used(self) -> GpsTime | None:
        """Time of the last scan registered."""
        return self._last_t

    def settled(self, t: GpsTime, now: GpsTime) -> bool:
        """True when no scan after ``now`` can change the odometry at ``t``: a scan at or after
        ``t`` is registered, or the open segment must end before ``t`` (more than ``max_gap_s``
        from its last scan to ``now``), or none is open and ``now`` (the latest scan) is past ``t``."""
        last = self._last_t
        if last is None:  # nothing registered yet: a segment can only start after ``now``
            return now is not None and now - t >= 0
        return last - t >= -1e-9 or now - last > self.cfg.max_gap_s

    # ---- feeding ------------------------------------------------------------------------------
    def close(self) -> None:
        """End the open segment (a gap, a failed registration, the end of the scans)."""
        seg = self._open
        if seg is not None and len(seg.times) >= 2:
            times, poses = seg.times, seg.poses
            dt = times[-1] - times[-2]
            if dt > 0:
                self._carry = poses[-2][:3, :3].T @ (poses[-1][:3, 3] - poses[-2][:3, 3]) / dt
                self._carry[2] = 0.0
            odom = seg.odometry
            n_deg = int(np.sum(odom.information_ratio[:, 0] < self.cfg.degeneracy_ratio))
            self.report.degenerate_scans += n_deg
            self.closed_segments.append(odom)
        self._icp, self._open = None, None
        self.report.segments = len(self.closed_segments)

    def _start(self, t: GpsTime) -> None:
        self._icp = _new_icp(self.cfg)
        self._open = _GrowingSegment(t, len(self.closed_segments))

    def add_scan(self, scan) -> bool:
        """Register one scan (``week``, ``tow``, sensor-frame ``points``); True if it was used."""
        cfg, report = self.cfg, self.report
        t = GpsTime(int(scan.week), float(scan.tow))
        last_t = self._last_t
        if last_t is not None and t - last_t <= 0:
            report.skip("not after the last scan registered")  # out of order: ICP needs time order
            return False
        n_used = len(self._open.times) if self._open is not None else 0
        if (
            last_t is not None
            and n_used >= cfg.warmup_scans
            and t - last_t < cfg.scan_interval_s - 1e-6
        ):
            return False
        pts = np.asarray(scan.points, float).reshape(-1, 3)
        finite = np.all(np.isfinite(pts), axis=1)
        if not finite.all():
            report.skip("non-finite points dropped")
            pts = pts[finite]
        if len(pts) < cfg.min_points:
            report.skip("too few points")
            log.info("LiDAR scan at %s skipped: %d points (need %d)", t, len(pts), cfg.min_points)
            return False
        if last_t is not None and t - last_t > cfg.max_gap_s:
            log.warning("LiDAR gap of %.1f s before %s: odometry segment ends", t - last_t, t)
            report.skip("gap: new segment")
            self.close()
        c0 = time.perf_counter()
        if self._icp is None:
            self._start(t)
        elif len(self._open.poses) == 1 and self._carry is not None:
            # a segment that starts moving: KISS-ICP's first guess would be "at rest", which locks
            # onto the wrong recess of a self-similar street; take the body velocity from before the gap
            guess = np.eye(4)
            guess[:3, 3] = self._carry * (t - last_t)
            self._icp.last_delta = guess
        self._icp.register_frame(pts, np.zeros(len(pts)))
        pose = np.asarray(self._icp.last_pose, float).copy()
        self._t_cpu += time.perf_counter() - c0
        poses = self._open.poses
        step_m = np.linalg.norm(pose[:3, 3] - poses[-1][:3, 3]) if poses else 0.0
        if poses and step_m > cfg.max_speed_mps * max(t - last_t, 1e-3):
            log.warning(
                "LiDAR scan at %s: ICP step of %.1f m in %.2f s: registration failed, new segment",
                t,
                step_m,
                t - last_t,
            )
            report.skip("failed registration: new segment")
            self.close()
            self._start(t)
            self._icp.register_frame(pts, np.zeros(len(pts)))
            pose = np.asarray(self._icp.last_pose, float).copy()
        self._open.append(t - self._open.ref, pose, _information(pts, cfg.normals_voxel_m))
        report.used += 1
        report.ms_per_scan = 1e3 * self._t_cpu / max(report.used, 1)
        self._last_t = t
        return True


class SegmentedOdometry:
    """Several :class:`PrecomputedOdometry` segments behind the one-odometry interface
    (``covers``, ``delta``, ``pose_at``): a query is answered by the segment covering both times."""

    def __init__(
        self, segments: list[PrecomputedOdometry], report: IcpReport | None = None
    ) -> None:
        if not segments:
            raise ValueError("no odometry segment (every scan was skipped)")
        self.segments = segments
        self.report = report
        self.source = ", ".join(s.source for s in segments)

    def _segment(self, t0: GpsTime, t1: GpsTime) -> PrecomputedOdometry | None:
        return next((s for s in self.segments if s.covers(t0, t1)), None)

    def covers(self, t0: GpsTime, t1: GpsTime) -> bool:
        return self._segment(t0, t1) is not None

    def segment_index(self, t: GpsTime) -> int:
        """Index of the segment holding ``t`` (0: the first; later ones follow a KISS-ICP restart
        after a scan gap), or -1 outside every segment."""
        return next((i for i, seg in enumerate(self.segments) if seg.covers(t, t)), -1)

    def delta(self, t0: GpsTime, t1: GpsTime):
        seg = self._segment(t0, t1)
        return (
            seg.delta(t0, t1)
            if seg is not None
            else (np.full(3, np.nan), float("nan"), float("nan"))
        )

    def pose_at(self, t: GpsTime):
        seg = self._segment(t, t)
        return seg.pose_at(t) if seg is not None else (np.full(3, np.nan), float("nan"))

    def rotation_at(self, t: GpsTime) -> np.ndarray:
        seg = self._segment(t, t)
        return seg.rotation_at(t) if seg is not None else np.full((3, 3), np.nan)

    def degenerate_axes(self, t0: GpsTime, t1: GpsTime, ratio: float) -> np.ndarray:
        """(K,3) unit horizontal-ish directions, in the odometry world frame, along which some scan of
        the step t0..t1 had less than ``ratio`` of its strongest information (empty: well posed)."""
        seg = self._segment(t0, t1)
        info = getattr(seg, "information_ratio", None)
        if seg is None or info is None:
            return np.zeros((0, 3))
        k = np.flatnonzero((seg.t_s >= (t0 - seg.ref) - 1e-9) & (seg.t_s <= (t1 - seg.ref) + 1e-9))
        k = (
            k
            if len(k)
            else [int(np.clip(np.searchsorted(seg.t_s, t0 - seg.ref), 0, len(seg.t_s) - 1))]
        )
        axes = [
            seg.rotations[i] @ seg.information_axes[i][:, j]
            for i in k
            for j in range(3)
            if info[i, j] < ratio
        ]
        axes = [
            a for a in axes if abs(a[2]) < 0.7
        ]  # horizontal ones: the vertical has its own sigma
        if not axes:
            return np.zeros((0, 3))
        # merge near-parallel directions (one per axis is enough)
        out: list[np.ndarray] = []
        for a in axes:
            if all(abs(float(a @ b)) < 0.9 for b in out):
                out.append(a / np.linalg.norm(a))
        return np.asarray(out)

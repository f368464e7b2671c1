"""Precomputed LiDAR odometry (poses from a file) interpolated at GPS times.

Frames: the *odometry world frame* is the sensor (LiDAR) frame of the first scan (first pose is
identity); poses are sensor-to-world (``p_world = R @ p_sensor + t``). Positions in metres, yaw in
radians about the odometry frame's z axis, counter-clockwise positive (``atan2(R[1,0], R[0,0])``).

Times are GPS time; internally they are stored as seconds [s] relative to a reference
:class:`GpsTime` (``ref``, the first scan time). UNIX stamps are converted with the constants of
:mod:`urbannav_gtsam.datasets.truth`::

    gps_seconds = unix - 315964800 + 18 + time_offset_s

UrbanNav TST 2019-04-28: ``time_offset_s`` about -2.8 s, estimated from the data by the
calibration pass (:mod:`urbannav_gtsam.lidar.self_calibration`: -2.81 s; the -2.75 s found by
comparing the odometry with the truth track is a check only).

Outside the odometry time span :meth:`PrecomputedOdometry.pose_at` and
:meth:`PrecomputedOdometry.delta` return NaN (no exception); check with
:meth:`PrecomputedOdometry.covers` first.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Protocol

import numpy as np

from urbannav_gtsam.datasets.truth import GPS_UTC_LEAP_S, UNIX_TO_GPS_EPOCH_S
from urbannav_gtsam.errors import UrbanNavError
from urbannav_gtsam.records import SECONDS_PER_WEEK, GpsTime

SCAN_PERIOD_S = 0.1  # UrbanNav HDL-32E scan period [s] (10 Hz)


class OdometryFileError(UrbanNavError):
    """An odometry file (or its times) is malformed; the message names the file and line."""


class HeadingSource(Protocol):
    """Anything giving a vehicle heading as ENU yaw [rad, from East, counter-clockwise]."""

    def heading_enu(self, t: GpsTime) -> float: ...


def unix_to_gps(
    unix_s: float, time_offset_s: float = 0.0, leap_s: float = GPS_UTC_LEAP_S
) -> GpsTime:
    """UNIX time [s, UTC] to :class:`GpsTime` (adds the leap seconds and ``time_offset_s`` [s])."""
    since = unix_s - UNIX_TO_GPS_EPOCH_S + leap_s + time_offset_s
    week = math.floor(since / SECONDS_PER_WEEK)
    return GpsTime(week, since - week * SECONDS_PER_WEEK)


def read_numeric_rows(path: Path, ncol: int, what: str) -> list[tuple[int, list[float]]]:
    """(line number, values) of each non-empty, non-``#`` line with exactly ``ncol`` finite floats.

    Raises :class:`OdometryFileError` naming ``path`` and the line for a missing file, a wrong column
    count, a non-numeric or a non-finite (NaN/inf) value, or no data at all.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise OdometryFileError(f"{path}: cannot read {what} file ({exc})") from exc
    rows: list[tuple[int, list[float]]] = []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        tokens = line.replace(",", " ").split()
        if len(tokens) != ncol:
            raise OdometryFileError(
                f"{path}:{lineno}: {len(tokens)} columns, expected {ncol} ({what})"
            )
        try:
            values = [float(tok) for tok in tokens]
        except ValueError:
            raise OdometryFileError(f"{path}:{lineno}: non-numeric value in {line!r}") from None
        if not all(math.isfinite(v) for v in values):
            raise OdometryFileError(f"{path}:{lineno}: non-finite value in {line!r}")
        rows.append((lineno, values))
    if not rows:
        raise OdometryFileError(f"{path}: {what} file has no data rows")
    return rows


#: A quaternion whose norm is further than this from 1 is degenerate (all zeros, a scale error).
QUATERNION_NORM_TOLERANCE = 0.1


def unit_quaternions(path: Path, rows: list[tuple[int, list[float]]], start: int) -> np.ndarray:
    """(N, 4) quaternions ``qx qy qz qw`` from columns ``start..start+3`` of ``rows`` (line
    number, values), normalised; an :class:`OdometryFileError` naming the file and line for the
    first degenerate one (norm off 1 by more than :data:`QUATERNION_NORM_TOLERANCE`, e.g. all zeros)."""
    q = np.array([v[start : start + 4] for _, v in rows], float).reshape(-1, 4)
    n = np.linalg.norm(q, axis=1)
    bad = np.flatnonzero(np.abs(n - 1.0) > QUATERNION_NORM_TOLERANCE)
    if bad.size:
        lineno = rows[int(bad[0])][0]
        raise OdometryFileError(
            f"{path}:{lineno}: degenerate orientation quaternion (norm {n[bad[0]]:.3g}, "
            f"{bad.size} such rows): expected unit quaternions qx qy qz qw"
        )
    return q / n[:, None]


def quat_to_rot(qx: float, qy: float, qz: float, qw: float) -> np.ndarray:
    """3x3 rotation matrix of a (normalised) Hamilton quaternion ``(qx, qy, qz, qw)``."""
    q = np.array([qx, qy, qz, qw], float)
    n = float(np.linalg.norm(q))
    if n == 0.0:
        raise ValueError("zero quaternion")
    x, y, z, w = q / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def wrap_pi(angle: float) -> float:
    """Angle [rad] wrapped to [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def rot_z(yaw_rad: float) -> np.ndarray:
    """3x3 rotation about z (Up) by ``yaw_rad`` [rad], counter-clockwise positive."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class PrecomputedOdometry:
    """LiDAR odometry poses at known GPS times, linearly interpolated in between.

    Attributes:
      ref: reference :class:`GpsTime` (the first pose's time).
      t_s: (N,) [s] pose times relative to ``ref``, strictly increasing.
      positions_m: (N,3) [m] sensor position in the odometry world frame (first scan's sensor frame).
      rotations: (N,3,3) sensor-to-world rotations.
      yaw_rad: (N,) [rad] unwrapped yaw about the odometry frame's z axis (CCW).
      source: description of where the poses came from.
    """

    def __init__(
        self,
        ref: GpsTime,
        t_s: np.ndarray,
        positions_m: np.ndarray,
        rotations: np.ndarray,
        source: str = "",
    ) -> None:
        t_s = np.asarray(t_s, float)
        positions_m = np.asarray(positions_m, float)
        rotations = np.asarray(rotations, float)
        n = len(t_s)
        if n < 2 or positions_m.shape != (n, 3) or rotations.shape != (n, 3, 3):
            raise OdometryFileError(
                f"{source}: need N>=2 times, (N,3) positions, (N,3,3) rotations"
            )
        if not (
            np.all(np.isfinite(t_s))
            and np.all(np.isfinite(positions_m))
            and np.all(np.isfinite(rotations))
        ):
            raise OdometryFileError(f"{source}: non-finite times or poses")
        bad = np.flatnonzero(np.diff(t_s) <= 0.0)
        if bad.size:
            raise OdometryFileError(
                f"{source}: pose times not increasing at row {bad[0] + 1} (0-based)"
            )
        self.ref = ref
        self.t_s = t_s
        self.positions_m = positions_m
        self.rotations = rotations
        self.yaw_rad = np.unwrap(np.arctan2(rotations[:, 1, 0], rotations[:, 0, 0]))
        steps = np.linalg.norm(np.diff(positions_m, axis=0), axis=1)
        self._arc_m = np.concatenate([[0.0], np.cumsum(steps)])  # path length at each pose [m]
        self.source = source

    def __len__(self) -> int:
        return len(self.t_s)

    # ---- constructors -------------------------------------------------------------------------
    @staticmethod
    def _read_kitti(path: Path) -> tuple[list[int], np.ndarray, np.ndarray]:
        rows = read_numeric_rows(path, 12, "KITTI pose (3x4 row-major)")
        mats = np.array([v for _, v in rows]).reshape(-1, 3, 4)
        return [ln for ln, _ in rows], mats[:, :, 3].copy(), mats[:, :, :3].copy()

    @classmethod
    def from_kitti(cls, path: Path, times: Sequence[GpsTime]) -> PrecomputedOdometry:
        """Poses from a KITTI file (one 3x4 row-major sensor-to-world pose per line) at ``times``.

        ``times`` gives one GPS time per data line (same count, strictly increasing).
        """
        path = Path(path)
        lines, pos, rot = cls._read_kitti(path)
        if len(times) != len(lines):
            raise OdometryFileError(f"{path}: {len(lines)} poses but {len(times)} times")
        ref = times[0]
        t_s = np.array([t - ref for t in times], float)
        bad = np.flatnonzero(np.diff(t_s) <= 0.0)
        if bad.size:
            raise OdometryFileError(
                f"{path}:{lines[bad[0] + 1]}: time not after the previous pose's time"
            )
        return cls(ref, t_s, pos, rot, source=str(path))

    @classmethod
    def from_tum(cls, path: Path, time_offset_s: float = 0.0) -> PrecomputedOdometry:
        """Poses from a TUM file ``unix_t x y z qx qy qz qw`` (UNIX time [s], position [m], quaternion).

        GPS time = unix - 315964800 + 18 + ``time_offset_s`` [s].
        """
        path = Path(path)
        rows = read_numeric_rows(path, 8, "TUM pose (t x y z qx qy qz qw)")
        unix = np.array([v[0] for _, v in rows])
        bad = np.flatnonzero(np.diff(unix) <= 0.0)
        if bad.size:
            raise OdometryFileError(
                f"{path}:{rows[bad[0] + 1][0]}: time not after the previous line's time"
            )
        ref = unix_to_gps(float(unix[0]), time_offset_s)
        pos = np.array([v[1:4] for _, v in rows])
        rot = np.array([quat_to_rot(*q) for q in unit_quaternions(path, rows, 4)])
        return cls(ref, unix - unix[0], pos, rot, source=str(path))

    @classmethod
    def from_urbannav(cls, folder: Path, time_offset_s: float = 0.0) -> PrecomputedOdometry:
        """UrbanNav TST odometry: 10 Hz KITTI poses timed by the 1 Hz TUM stamps.

        ``folder`` is the drive folder holding ``lidar_odometry/``. 10 Hz row ``10j`` has the stamp of
        TUM row ``j``; rows in between get linearly interpolated times; the rows after the last TUM
        stamp (10 on the TST drive) are KEPT, extrapolated at 0.1 s per row. GPS time =
        unix - 315964800 + 18 + ``time_offset_s`` (the replay takes it from the calibration pass,
        ``lidar.self_calibration``: -2.81 s on TST; -2.75 s was fitted against the truth).
        """
        folder = Path(folder)
        kitti = folder / "lidar_odometry" / "simple_10hz_kitti.txt"
        tum = folder / "lidar_odometry" / "simple_1hz_tum.txt"
        lines, pos, rot = cls._read_kitti(kitti)
        rows = read_numeric_rows(tum, 8, "TUM pose (t x y z qx qy qz qw)")
        unix = np.array([v[0] for _, v in rows])
        bad = np.flatnonzero(np.diff(unix) <= 0.0)
        if bad.size:
            raise OdometryFileError(
                f"{tum}:{rows[bad[0] + 1][0]}: time not after the previous line's time"
            )
        n = len(lines)
        if n < 10 * (len(unix) - 1) + 1:
            raise OdometryFileError(
                f"{kitti}: {n} poses, too few for {len(unix)} 1 Hz stamps in {tum}"
            )
        rel = unix - unix[0]
        idx = np.arange(n, dtype=float)
        t_s = np.interp(idx, 10.0 * np.arange(len(unix)), rel)
        last = 10 * (len(unix) - 1)
        t_s[last:] = rel[-1] + SCAN_PERIOD_S * (idx[last:] - last)
        ref = unix_to_gps(float(unix[0]), time_offset_s)
        return cls(ref, t_s, pos, rot, source=f"{kitti} (times from {tum})")

    # ---- queries ------------------------------------------------------------------------------
    def times(self) -> list[GpsTime]:
        """GPS time of each pose."""
        return [self.ref.add(float(s)) for s in self.t_s]

    def covers(self, t0: GpsTime, t1: GpsTime) -> bool:
        """True if both times lie within the pose time span (inclusive)."""
        lo, hi = self.t_s[0], self.t_s[-1]
        return all(lo - 1e-9 <= (t - self.ref) <= hi + 1e-9 for t in (t0, t1))

    def pose_at(self, t: GpsTime) -> tuple[np.ndarray, float]:
        """(position (3,) [m, odometry world frame], yaw [rad, CCW about z, unwrapped]) at ``t``.

        Linear interpolation of position and of the unwrapped yaw; NaNs outside the time span.
        """
        s = t - self.ref
        if not (self.t_s[0] - 1e-9 <= s <= self.t_s[-1] + 1e-9):
            return np.full(3, np.nan), math.nan
        pos = np.array([np.interp(s, self.t_s, self.positions_m[:, k]) for k in range(3)])
        return pos, float(np.interp(s, self.t_s, self.yaw_rad))

    def rotation_at(self, t: GpsTime) -> np.ndarray:
        """Sensor-to-world rotation (3,3) of the last pose at or before ``t`` (the first pose before
        the span, the last after it)."""
        i = int(
            np.clip(
                np.searchsorted(self.t_s, (t - self.ref) + 1e-9, side="right") - 1,
                0,
                len(self.t_s) - 1,
            )
        )
        return self.rotations[i]

    def delta(self, t0: GpsTime, t1: GpsTime) -> tuple[np.ndarray, float, float]:
        """Motion from ``t0`` to ``t1``: (dp (3,) [m], dyaw [rad], path_length [m]).

        ``dp = p(t1) - p(t0)`` in the odometry world frame (first scan's sensor frame), ``dyaw`` the
        yaw change (CCW), ``path_length`` the sum of the 10 Hz step lengths between the two times
        (partial steps at the ends interpolated). All NaN if either time is outside the span.
        """
        if not self.covers(t0, t1):
            return np.full(3, np.nan), math.nan, math.nan
        p0, y0 = self.pose_at(t0)
        p1, y1 = self.pose_at(t1)
        arc = np.interp([t0 - self.ref, t1 - self.ref], self.t_s, self._arc_m)
        return p1 - p0, y1 - y0, float(abs(arc[1] - arc[0]))


def odometry_delta_enu(
    odom: PrecomputedOdometry,
    compass: HeadingSource,
    t0: GpsTime,
    t1: GpsTime,
    mount_yaw_rad: float = math.radians(1.0),
    level: bool = False,
) -> tuple[np.ndarray, float]:
    """Odometry displacement t0 -> t1 rotated into ENU with a heading (paper eq. 10).

    ``mount_yaw_rad`` [rad] is the yaw of the LiDAR x axis relative to the vehicle heading given by
    ``compass`` (CCW positive), so the sensor's ENU yaw is ``heading + mount_yaw``. Then::

        yaw_offset = heading_enu(t0) + mount_yaw - odom_yaw(t0)      (odometry world -> ENU, about Up)
        delta_enu  = Rz(yaw_offset) @ dp_odom

    With ``level`` the world-frame step is first levelled: ``dp <- Rz(yaw(R0)) @ R0^T @ dp`` with
    R0 the sensor rotation at t0, for a level sensor whose odometry world frame drifts in roll and
    pitch (KISS-ICP on the simulator's VLP-16: up to 13 deg, which tips a 5 m step by 1 m).
    Returns (delta_enu (3,) [m, E N U], yaw_offset [rad, wrapped to [-pi, pi)]); NaN outside the
    odometry span. Measured on UrbanNav TST (SimulatedCompass without noise, yaw_to_enu +42 deg,
    time offset -2.75 s, 1 s steps vs the LLH truth): median horizontal delta error 0.19 m for
    mount -1 deg, 0.12 m for 0 deg, 0.076 m for +1 deg (minimum; 0.5..1.5 deg all < 0.1 m), so the
    LiDAR x axis is about 1 deg counter-clockwise of the truth heading and the default is +1 deg.
    Only ``yaw_to_enu + mount_yaw`` (about 43 deg) is observable from this test; the 42 deg
    comes from matching truth positions.
    """
    dp, _, _ = odom.delta(t0, t1)
    _, yaw0 = odom.pose_at(t0)
    yaw_offset = (
        wrap_pi(compass.heading_enu(t0) + mount_yaw_rad - yaw0) if math.isfinite(yaw0) else math.nan
    )
    if not math.isfinite(yaw_offset):
        return np.full(3, np.nan), math.nan
    if level:
        # take out the roll/pitch the odometry's world frame has accumulated by t0: the step seen
        # in the sensor frame at t0, turned back by that frame's yaw only (the sensor is level:
        # roll and pitch come from gravity / the airframe, not from the odometry)
        rs = odom.rotation_at(t0)
        dp = rot_z(math.atan2(rs[1, 0], rs[0, 0])) @ rs.T @ dp
    return rot_z(yaw_offset) @ dp, yaw_offset


def unaligned_step(
    odom, t0: GpsTime, t1: GpsTime, max_step_m: float | None, level: bool = False
) -> tuple[np.ndarray, np.ndarray] | None:
    """An odometry step t0 -> t1 usable WITHOUT a heading: when its horizontal length d is at most
    ``max_step_m`` [m] (standing still, creeping), the ENU step is (0, 0, dz) with the unknown
    direction as horizontal variance d^2 / 2 per axis (a point on a circle of radius d at a
    uniform angle). Returns (delta_enu (3,) [m], extra covariance (3, 3) [m^2]) or None (longer
    step, no odometry, or ``max_step_m`` None). A car at a red light is held still by it before
    the heading alignment has seen any motion."""
    if max_step_m is None or not odom.covers(t0, t1):
        return None
    dp = np.asarray(odom.delta(t0, t1)[0], float)
    if level:
        rs = odom.rotation_at(t0)
        dp = rot_z(math.atan2(rs[1, 0], rs[0, 0])) @ rs.T @ dp
    d = float(np.hypot(dp[0], dp[1]))
    if not np.all(np.isfinite(dp)) or d > max_step_m:
        return None
    return np.array([0.0, 0.0, dp[2]]), np.diag([0.5 * d * d, 0.5 * d * d, 0.0])

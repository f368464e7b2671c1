"""SIMULATED heading source: the truth orientation plus a random-walk bias and white noise.

The UrbanNav TST drive has no compass/heading sensor in this project; this class stands in for
one, built from the SPAN-CPT truth orientation. It is NOT a measurement and must be reported as
simulated wherever it is used (``SimulatedCompass.simulated is True``).

Frames: ENU yaw = angle of the vehicle's forward (x) axis from East, counter-clockwise [rad].
The truth file ``groundtruth/span_cpt_local_tum.txt`` is in a local frame rotated from ENU by
``yaw_to_enu_rad`` about Up (ENU = Rz(yaw_to_enu) @ local, about +42 deg on TST), so
``ENU yaw = local yaw (z rotation of the quaternion) + yaw_to_enu``.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from urbannav_gtsam.lidar.odometry import (
    OdometryFileError,
    read_numeric_rows,
    unit_quaternions,
    unix_to_gps,
    wrap_pi,
)
from urbannav_gtsam.records import GpsTime


class SampledHeading:
    """A heading known at sample times ``ref + t_s`` [s] as unwrapped ENU yaws ``samples_rad``
    (from East, CCW), linearly interpolated; subclasses fill the three attributes."""

    ref: GpsTime
    t_s: np.ndarray
    samples_rad: np.ndarray

    def covers(self, t: GpsTime) -> bool:
        """True if ``t`` is within the sample time span."""
        s = t - self.ref
        return bool(self.t_s[0] - 1e-9 <= s <= self.t_s[-1] + 1e-9)

    def heading_enu(self, t: GpsTime) -> float:
        """ENU yaw [rad, from East CCW, wrapped to [-pi, pi)] at ``t``; NaN outside the span."""
        if not self.covers(t):
            return math.nan
        value = np.interp(t - self.ref, self.t_s, self.samples_rad)
        return float((value + math.pi) % (2.0 * math.pi) - math.pi)


class SimulatedCompass(SampledHeading):
    """Simulated heading = interpolated truth yaw + slow random-walk bias + white noise.

    Noise is drawn once on the truth sample grid (deterministic per ``seed``) and linearly
    interpolated, so repeated calls at the same time return the same value. Between grid samples
    the interpolated white noise has a smaller spread than ``sigma_rad`` (at most 1/sqrt(2) lower,
    midway); at grid samples it is exactly N(0, sigma_rad^2).

    Attributes:
      simulated: always True.
      description: human-readable label with the noise settings.
      sigma_rad: white noise 1-sigma [rad].
      ref: reference GpsTime; t_s (N,) [s] truth sample times relative to it.
      yaw_true_rad: (N,) [rad] unwrapped truth ENU yaw; bias_rad, noise_rad: (N,) [rad].
    """

    simulated: bool = True

    def __init__(
        self,
        ref: GpsTime,
        t_s: np.ndarray,
        yaw_enu_rad: np.ndarray,
        noise_deg: float = 1.0,
        bias_walk_deg_per_sqrt_s: float = 0.05,
        seed: int = 0,
        source: str = "",
    ) -> None:
        self.ref = ref
        self.t_s = np.asarray(t_s, float)
        if len(self.t_s) < 2 or np.any(np.diff(self.t_s) <= 0.0):
            raise OdometryFileError(f"{source}: need >= 2 strictly increasing truth times")
        self.yaw_true_rad = np.unwrap(np.asarray(yaw_enu_rad, float))
        self.sigma_rad = math.radians(noise_deg)
        rng = np.random.default_rng(seed)
        walk = (
            math.radians(bias_walk_deg_per_sqrt_s)
            * np.sqrt(np.diff(self.t_s))
            * rng.standard_normal(len(self.t_s) - 1)
        )
        self.bias_rad = np.concatenate([[0.0], np.cumsum(walk)])
        self.noise_rad = self.sigma_rad * rng.standard_normal(len(self.t_s))
        self.samples_rad = self.yaw_true_rad + self.bias_rad + self.noise_rad
        self.simulated = True
        self.description = (
            f"SIMULATED compass from truth orientation ({source}): white noise {noise_deg} deg 1-sigma, "
            f"bias random walk {bias_walk_deg_per_sqrt_s} deg/sqrt(s), seed {seed}"
        )

    @classmethod
    def from_urbannav_truth(cls, folder: Path, **options) -> SimulatedCompass:
        """From ``folder/groundtruth/span_cpt_local_tum.txt``; ``options`` as for :meth:`from_tum_file`."""
        return cls.from_tum_file(Path(folder) / "groundtruth" / "span_cpt_local_tum.txt", **options)

    @classmethod
    def from_tum_file(
        cls,
        path: Path,
        yaw_to_enu_rad: float = float(np.radians(42.0)),
        time_offset_s: float = -2.75,
        noise_deg: float = 1.0,
        bias_walk_deg_per_sqrt_s: float = 0.05,
        seed: int = 0,
    ) -> SimulatedCompass:
        """From a TUM orientation file (unix t, x y z, qx qy qz qw); a degenerate quaternion (all
        zeros) is an :class:`OdometryFileError` naming the file and line.

        GPS time = unix - 315964800 + 18 + ``time_offset_s`` [s]; ENU yaw = quaternion yaw +
        ``yaw_to_enu_rad`` [rad].
        """
        path = Path(path)
        rows = read_numeric_rows(path, 8, "TUM truth (t x y z qx qy qz qw)")
        unix = np.array([v[0] for _, v in rows])
        bad = np.flatnonzero(np.diff(unix) <= 0.0)
        if bad.size:
            raise OdometryFileError(
                f"{path}:{rows[bad[0] + 1][0]}: time not after the previous line's time"
            )
        q = unit_quaternions(path, rows, 4)
        qx, qy, qz, qw = q.T
        yaw_local = np.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
        ref = unix_to_gps(float(unix[0]), time_offset_s)
        return cls(
            ref,
            unix - unix[0],
            yaw_local + yaw_to_enu_rad,
            noise_deg,
            bias_walk_deg_per_sqrt_s,
            seed,
            str(path),
        )

    def heading_north_rad(self, t: GpsTime) -> float:
        """Simulated heading from North, clockwise [rad] in [0, 2pi): ``pi/2 - ENU yaw``; NaN outside."""
        return float((math.pi / 2.0 - self.heading_enu(t)) % (2.0 * math.pi))


class CompassFile(SampledHeading):
    """A recorded (or simulated) heading file ``week,tow,heading_deg,sigma_deg`` (heading from
    north, clockwise [deg]; ``#`` comments), e.g. the simulator's ``compass/heading.csv``.

    ``heading_enu(t)`` interpolates the unwrapped heading and returns the ENU yaw [rad, from
    East CCW, wrapped to [-pi, pi)]; NaN outside the file's span. ``simulated`` is taken from the
    file's header comment ("SIMULATED").
    """

    def __init__(self, path: Path) -> None:
        path = Path(path)
        if not path.is_file():
            raise OdometryFileError(f"{path}: compass file does not exist")
        self.path = path
        text = path.read_text(encoding="utf-8", errors="replace")
        self.simulated = "SIMULATED" in text[:400]
        rows = read_numeric_rows(path, 4, "compass (week,tow,heading_deg,sigma_deg)")
        week = np.array([v[0] for _, v in rows])
        tow = np.array([v[1] for _, v in rows])
        self.ref = GpsTime(int(week[0]), float(tow[0]))
        self.t_s = (week - week[0]) * 604800.0 + (tow - tow[0])
        bad = np.flatnonzero(np.diff(self.t_s) <= 0.0)
        if bad.size:
            raise OdometryFileError(
                f"{path}:{rows[bad[0] + 1][0]}: time not after the previous line's time"
            )
        heading = np.array([v[2] for _, v in rows])  # finite: read_numeric_rows checks
        self.samples_rad = np.unwrap(np.radians(90.0 - heading))
        self.sigma_rad = float(np.radians(np.median([v[3] for _, v in rows])))
        kind = "SIMULATED compass" if self.simulated else "compass"
        self.description = (
            f"{kind} from {path} ({len(rows)} samples, sigma {np.degrees(self.sigma_rad):.2f} deg)"
        )


class HeadingMonitor:
    """A heading source checked against the LiDAR odometry's yaw increments (a degraded compass).

    A compass reading is rejected when the compass JUMPS: its change since the previous reading
    differs from the odometry's yaw change over the same interval by more than ``threshold_deg``,
    and the compass's change departs from its own previous change by ``threshold_deg`` more than
    the odometry's does (a platform's turn rate is continuous: a spike, a magnetic disturbance;
    when it is the odometry's yaw that slipped or drifts, the compass is kept). While rejecting,
    the heading is the last trusted one propagated by the odometry's yaw; the compass is trusted again once it is back within
    ``threshold_deg`` of that prediction (the spike is over), or after ``max_reject_s`` in a row:
    a disturbance is transient, and a jump that lasts is the odometry's (KISS-ICP dragged by
    traffic passing under the default city's deck jumped and drifted tens of degrees; trusted
    for 20 s, as until 2026-12-21, it took seed 4's `full` 194 m off). A slow divergence between
    the two is never a jump: it is the odometry's yaw that drifts, and the compass, whose only
    drift is its own bias walk, keeps the heading. ``rejected`` counts rejections. Queries must
    come in non-decreasing time (the replay's order).
    """

    def __init__(
        self, compass, odometry, threshold_deg: float = 5.0, max_reject_s: float = 5.0
    ) -> None:
        self.compass, self.odometry = compass, odometry
        self.threshold_rad = math.radians(threshold_deg)
        self.max_reject_s = float(max_reject_s)
        self.simulated = getattr(compass, "simulated", False)
        self.description = getattr(compass, "description", "compass")
        self.reset()

    def reset(self) -> None:
        """Forget the trusted heading and the count (a new pass over the data)."""
        self.rejected = 0
        self._ref: tuple[GpsTime, float] | None = None  # (time, heading given out [rad])
        self._raw: tuple[GpsTime, float] | None = None  # (time, last compass reading [rad])
        self._steps: tuple[float, float] | None = None  # last (compass, odometry) yaw change
        self._reject_since: GpsTime | None = None

    def heading_enu(self, t: GpsTime) -> float:
        """ENU yaw [rad, from East CCW, wrapped] at ``t``: the compass, unless it has just jumped
        against the odometry's yaw (then the heading propagated by the odometry)."""
        if self._ref is not None and abs(t - self._ref[0]) < 1e-9:
            return self._ref[1]
        h = self.compass.heading_enu(t)
        raw, self._raw = self._raw, ((t, h) if math.isfinite(h) else self._raw)
        if self._ref is not None and math.isfinite(h) and self.odometry.covers(self._ref[0], t):
            yaw_ref, yaw_now = self.odometry.pose_at(self._ref[0])[1], self.odometry.pose_at(t)[1]
            pred = self._ref[1] + (yaw_now - yaw_ref)
            if self._reject_since is None:
                reject = False
                if raw is not None and self.odometry.covers(raw[0], t):
                    d_odo = yaw_now - self.odometry.pose_at(raw[0])[1]
                    d_cmp = wrap_pi(h - raw[1])
                    if abs(wrap_pi(d_cmp - d_odo)) > self.threshold_rad and self._steps is not None:
                        # the compass jumped if its turn rate changed from its last step by
                        # threshold more than the odometry's did (a platform's turn rate is
                        # continuous; a spike is not; a steady disagreement is the ICP's drift)
                        reject = (
                            abs(wrap_pi(d_cmp - self._steps[0])) - abs(d_odo - self._steps[1])
                            > self.threshold_rad
                        )
                    self._steps = (d_cmp, d_odo)
            else:
                too_long = t - self._reject_since > self.max_reject_s
                reject = abs(wrap_pi(h - pred)) > self.threshold_rad and not too_long
            if reject:
                self.rejected += 1
                self._reject_since = self._reject_since or t
                h = float(wrap_pi(pred))
            else:
                self._reject_since = None
        self._ref = (t, h)
        return h


#: The constants the TST oracle heading was fitted with against the truth (an ablation only):
#: the local truth frame's turn from ENU and the LiDAR x axis against the SPAN-CPT axis [deg].
ORACLE_TST_YAW_TO_ENU_DEG = 42.0
ORACLE_TST_MOUNT_YAW_DEG = 1.0


def oracle_heading(dataset, time_offset_s: float, lc):
    """ABLATION: a heading SIMULATED from the UrbanNav truth orientation
    (``groundtruth/span_cpt_local_tum.txt``) plus ``lc.compass_noise_deg`` white noise and a
    ``lc.compass_bias_walk_deg_per_sqrt_s`` bias walk, with the frame turn and mount yaw fitted
    against the truth. Returns (compass, the mount yaw as a ``CalibrationValue``, derived from the
    truth). The truth is in the loop of any replay that uses it."""
    from urbannav_gtsam.datasets.base import DatasetError
    from urbannav_gtsam.lidar.self_calibration import CalibrationValue

    folder = getattr(dataset, "path", None)
    path = None if folder is None else Path(folder) / "groundtruth" / "span_cpt_local_tum.txt"
    if path is None or not path.is_file():
        raise DatasetError(
            f"{dataset.name}: lidar.oracle_heading needs a truth orientation "
            "(groundtruth/span_cpt_local_tum.txt) and the dataset has none"
        )
    compass = SimulatedCompass.from_tum_file(
        path,
        yaw_to_enu_rad=math.radians(ORACLE_TST_YAW_TO_ENU_DEG),
        time_offset_s=time_offset_s,
        noise_deg=lc.compass_noise_deg,
        bias_walk_deg_per_sqrt_s=lc.compass_bias_walk_deg_per_sqrt_s,
        seed=lc.compass_seed,
    )
    compass.truth_file = path
    mount = CalibrationValue(
        ORACLE_TST_MOUNT_YAW_DEG if lc.mount_yaw_deg is None else float(lc.mount_yaw_deg),
        "deg",
        "oracle" if lc.mount_yaw_deg is None else "config",
        "LiDAR x axis against the SPAN-CPT truth axis (1 s odometry steps against the truth)"
        if lc.mount_yaw_deg is None
        else "lidar.mount_yaw_deg",
    )
    return compass, mount

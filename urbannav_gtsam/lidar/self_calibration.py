"""LiDAR self-calibration from the recording itself: the odometry time offset and the mount yaw.

No truth is read here. One explicit pass over the recording before the replay (logged, and
storable in a calibration file for reuse, see :func:`write_calibration_file`):

* **Odometry time offset** [s]: added to the odometry's GPS-converted stamps. The horizontal
  speed of the odometry, |p(t + 0.5 s) - p(t - 0.5 s)| / 1 s, is compared with the horizontal
  speed of the GNSS Doppler velocity (``gnss.wls.wls_velocity`` at each epoch's single-point fix,
  Cauchy-reweighted) for every trial offset on a grid; the offset minimising the median absolute
  speed difference wins (refined by a parabola through the grid minimum). A car's stops and starts
  give the speed profile its shape; the Doppler's NLOS tails are what the median ignores.
* **Mount yaw** [deg]: yaw of the LiDAR x axis relative to the direction of travel (a car moves
  along its own axis: the vehicle heading). Each 1 s odometry step of a moving, hardly turning
  vehicle, seen in the sensor frame at its start, points at ``-mount_yaw`` (or ``pi - mount_yaw``
  for a sensor mounted backwards); the circular median over the drive is the estimate. It is also
  checked against the GNSS Doppler direction: once the odometry world frame is turned to ENU by
  the median difference of the two directions of travel, the sensor's ENU yaw minus the Doppler
  course gives the same mount yaw (reported as ``doppler_check_deg``).

The mount yaw matters only with a heading from a compass (the odometry's step is turned by
``compass heading + mount yaw - odometry yaw``); a heading aligned to GNSS (``gnss_aligned``)
turns the step by the learned offset alone and the mount yaw cancels.

Units: seconds, metres, degrees as the names say; times GPST.
"""

from __future__ import annotations

import logging
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import yaml

from urbannav_gtsam.errors import UrbanNavError

log = logging.getLogger("urbannav_gtsam.calibration")

#: How a calibration value was obtained (``inputs.calibration.*.method`` in run.json).
METHODS = ("estimated_from_data", "calibration_file", "config", "cited", "dataset", "none")

CALIBRATION_SCHEMA = 1


class CalibrationFileError(UrbanNavError):
    """A calibration file that cannot be read or is malformed (message names the file)."""


@dataclass
class CalibrationValue:
    """One calibration constant and where it came from (``method``: see :data:`METHODS`)."""

    value: float | None
    unit: str
    method: str
    source: str = ""
    details: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass
class DopplerTrack:
    """Per-epoch GNSS Doppler velocity: times [s GPST, week * 604800 + tow], ENU velocity [m/s]
    (N, 3) at the single-point fix, horizontal 1-sigma [m/s] (N,)."""

    t_s: np.ndarray
    vel_enu_mps: np.ndarray
    sigma_h_mps: np.ndarray

    def __len__(self) -> int:
        return len(self.t_s)


def doppler_velocity_at(
    epoch, frontend, pos_ecef_m: np.ndarray, min_satellites: int = 6, cauchy_k: float = 2.0
) -> tuple[np.ndarray, float] | None:
    """The epoch's Doppler velocity at a position (ECEF [m], e.g. its single-point fix): (ENU
    velocity (3,) [m/s], horizontal 1-sigma per axis [m/s], the covariance scaled by the
    residuals), or None (fewer than ``min_satellites`` range rates)."""
    from urbannav_gtsam.lidar.doppler_check import doppler_velocity_at

    prs = frontend.measurements(epoch, pos_ecef_m)
    if prs is None:
        return None
    d = doppler_velocity_at(prs, pos_ecef_m, cauchy_k=cauchy_k, min_satellites=min_satellites)
    if d is None or not np.all(np.isfinite(d.vel_enu_mps)):
        return None
    return d.vel_enu_mps, math.sqrt(max(0.5 * (d.cov_enu[0, 0] + d.cov_enu[1, 1]), 0.0))


def doppler_track(
    dataset, gnss_cfg, min_satellites: int = 6, cauchy_k: float = 2.0
) -> DopplerTrack:
    """The Doppler velocity of every epoch of ``dataset`` with a single-point fix and at least
    ``min_satellites`` range rates (see :func:`doppler_velocity_at`)."""
    from urbannav_gtsam.gnss.frontend import GnssFrontEnd
    from urbannav_gtsam.gnss.wls import first_fix
    from urbannav_gtsam.records import SECONDS_PER_WEEK

    frontend = GnssFrontEnd(gnss_cfg, getattr(dataset, "iono_params", None))
    ts, vs, ss = [], [], []
    for epoch in dataset:
        fix = first_fix(epoch, frontend)
        if fix is None:
            continue
        found = doppler_velocity_at(epoch, frontend, fix.pos_ecef_m, min_satellites, cauchy_k)
        if found is None:
            continue
        ts.append(epoch.time.week * SECONDS_PER_WEEK + epoch.time.tow)
        vs.append(found[0])
        ss.append(found[1])
    return DopplerTrack(np.asarray(ts, float), np.asarray(vs, float).reshape(-1, 3), np.asarray(ss))


def _odometry_abs_times(odom) -> np.ndarray:
    """Odometry pose times [s GPST, week * 604800 + tow] (``PrecomputedOdometry``)."""
    from urbannav_gtsam.records import SECONDS_PER_WEEK

    return odom.ref.week * SECONDS_PER_WEEK + odom.ref.tow + np.asarray(odom.t_s, float)


def _odometry_speed(odom, t_abs: np.ndarray, half_s: float = 0.5) -> np.ndarray:
    """Horizontal odometry speed [m/s] at absolute times (NaN outside), over +-``half_s``."""
    ta = _odometry_abs_times(odom)
    p = np.asarray(odom.positions_m, float)
    lo, hi = t_abs - half_s, t_abs + half_s
    ok = (lo >= ta[0]) & (hi <= ta[-1])
    d = np.stack([np.interp(hi, ta, p[:, k]) - np.interp(lo, ta, p[:, k]) for k in range(2)], 1)
    out = np.hypot(d[:, 0], d[:, 1]) / (2.0 * half_s)
    out[~ok] = np.nan
    return out


def estimate_time_offset(
    odom,
    track: DopplerTrack,
    search_s: float = 10.0,
    step_s: float = 0.05,
    min_pairs: int = 60,
) -> CalibrationValue:
    """The offset [s] to add to the odometry's stamps so its speed matches the Doppler speed
    (see the module docstring); ``odom`` read with no offset. ``value`` None when fewer than
    ``min_pairs`` epochs overlap at every trial offset, or the minimum is at the search edge."""
    speed = np.hypot(track.vel_enu_mps[:, 0], track.vel_enu_mps[:, 1])
    grid = np.arange(-search_s, search_s + 0.5 * step_s, step_s)
    cost = np.full(len(grid), np.nan)
    pairs = np.zeros(len(grid), int)
    for i, tau in enumerate(grid):
        v = _odometry_speed(odom, track.t_s - tau)  # odometry stamp + tau = GPS time
        ok = np.isfinite(v)
        pairs[i] = int(ok.sum())
        if pairs[i] >= min_pairs:
            cost[i] = float(np.median(np.abs(v[ok] - speed[ok])))
    details = {
        "epochs": len(track),
        "search_s": [-search_s, search_s],
        "grid_step_s": step_s,
        "signal": "horizontal speed, odometry over 1 s vs GNSS Doppler (WLS, Cauchy k=2)",
    }
    if not np.any(np.isfinite(cost)):
        return CalibrationValue(
            None, "s", "none", "too few epochs with Doppler and odometry", details
        )
    k = int(np.nanargmin(cost))
    tau = float(grid[k])
    if 0 < k < len(grid) - 1 and np.all(np.isfinite(cost[k - 1 : k + 2])):
        c0, c1, c2 = cost[k - 1 : k + 2]
        den = c0 - 2 * c1 + c2
        if den > 0:
            tau += float(np.clip(0.5 * (c0 - c2) / den, -1.0, 1.0)) * step_s
    else:
        details["warning"] = "minimum at the edge of the search"
        return CalibrationValue(None, "s", "none", "no interior minimum", details)
    # a width: offsets whose cost stays within 10 % of the minimum
    near = grid[np.isfinite(cost) & (cost <= 1.1 * cost[k])]
    details.update(
        {
            "median_abs_speed_difference_mps": round(float(cost[k]), 4),
            "pairs": int(pairs[k]),
            "within_10pct_of_minimum_s": [round(float(near.min()), 3), round(float(near.max()), 3)],
            "cost_at_zero_offset_mps": round(float(cost[int(np.argmin(np.abs(grid)))]), 4),
        }
    )
    return CalibrationValue(
        round(tau, 3), "s", "estimated_from_data", "odometry speed vs GNSS Doppler speed", details
    )


def _circular_median(a: np.ndarray) -> float:
    ref = float(np.angle(np.sum(np.exp(1j * a))))
    return ref + float(np.median(np.angle(np.exp(1j * (a - ref)))))


def estimate_mount_yaw(
    odom,
    track: DopplerTrack | None = None,
    min_speed_mps: float = 3.0,
    max_yaw_rate_deg_s: float = 3.0,
    step_s: float = 1.0,
) -> CalibrationValue:
    """Yaw [deg] of the LiDAR x axis relative to the direction of travel (see the module
    docstring), from 1 s odometry steps at >= ``min_speed_mps`` turning at most
    ``max_yaw_rate_deg_s``; ``odom`` is a ``PrecomputedOdometry`` already on GPS time. With a
    Doppler ``track`` the same angle is also found against the Doppler course
    (``details.doppler_check_deg``)."""
    ta = _odometry_abs_times(odom)
    t0 = np.arange(ta[0], ta[-1] - step_s, step_s)
    p = np.asarray(odom.positions_m, float)
    yaw = np.asarray(odom.yaw_rad, float)
    p0 = np.stack([np.interp(t0, ta, p[:, k]) for k in range(3)], 1)
    p1 = np.stack([np.interp(t0 + step_s, ta, p[:, k]) for k in range(3)], 1)
    dyaw = np.interp(t0 + step_s, ta, yaw) - np.interp(t0, ta, yaw)
    idx = np.clip(np.searchsorted(ta, t0, side="right") - 1, 0, len(ta) - 1)
    rot = np.asarray(odom.rotations, float)[idx]
    d_sensor = np.einsum("nji,nj->ni", rot, p1 - p0)  # R^T dp: the step in the sensor frame at t0
    speed = np.hypot(d_sensor[:, 0], d_sensor[:, 1]) / step_s
    ok = (speed >= min_speed_mps) & (np.abs(np.degrees(dyaw)) / step_s <= max_yaw_rate_deg_s)
    details: dict = {
        "steps": int(ok.sum()),
        "min_speed_mps": min_speed_mps,
        "max_yaw_rate_deg_per_s": max_yaw_rate_deg_s,
    }
    if ok.sum() < 20:
        return CalibrationValue(
            None, "deg", "none", "too few straight, moving odometry steps", details
        )
    travel = np.arctan2(d_sensor[ok, 1], d_sensor[ok, 0])  # direction of travel in the sensor frame
    backwards = float(np.mean(np.cos(travel) < 0)) > 0.5
    if backwards:
        travel = np.angle(np.exp(1j * (travel - math.pi)))
    mount = -_circular_median(travel)
    spread = np.degrees(np.abs(np.angle(np.exp(1j * (travel + mount)))))
    details.update(
        {
            "sensor_x_points_backwards": backwards,
            "median_abs_deviation_deg": round(float(np.median(spread)), 3),
        }
    )
    if track is not None and len(track):
        details["doppler_check_deg"] = _mount_against_doppler(odom, track, min_speed_mps)
    return CalibrationValue(
        round(math.degrees(mount) + (180.0 if backwards else 0.0), 3),
        "deg",
        "estimated_from_data",
        "odometry direction of travel in the sensor frame (car: travels along its axis)",
        details,
    )


def _mount_against_doppler(odom, track: DopplerTrack, min_speed_mps: float) -> float | None:
    """Mount yaw [deg] against the GNSS Doppler course: the world->ENU turn is the median
    difference of the two directions of travel; the sensor's ENU yaw minus the course, median."""
    ta = _odometry_abs_times(odom)
    vh = np.hypot(track.vel_enu_mps[:, 0], track.vel_enu_mps[:, 1])
    t = track.t_s
    ok = (vh >= min_speed_mps) & (t - 0.5 >= ta[0]) & (t + 0.5 <= ta[-1])
    if ok.sum() < 20:
        return None
    t = t[ok]
    p = np.asarray(odom.positions_m, float)
    dp = np.stack(
        [np.interp(t + 0.5, ta, p[:, k]) - np.interp(t - 0.5, ta, p[:, k]) for k in range(2)], 1
    )
    course = np.arctan2(track.vel_enu_mps[ok, 1], track.vel_enu_mps[ok, 0])
    theta = _circular_median(course - np.arctan2(dp[:, 1], dp[:, 0]))  # world -> ENU
    yaw_world = np.interp(t, ta, np.asarray(odom.yaw_rad, float))
    return round(math.degrees(_circular_median(yaw_world + theta - course)), 3)


# ---- calibration files ------------------------------------------------------------------------
def write_calibration_file(path: Path, values: dict[str, CalibrationValue], dataset: str) -> Path:
    """Store calibration values (``odometry_time_offset_s``, ``mount_yaw_deg``, ...) as YAML."""
    from urbannav_gtsam.atomic import atomic_write_text

    doc = {
        "schema": CALIBRATION_SCHEMA,
        "dataset": dataset,
        "values": {k: v.as_dict() for k, v in values.items()},
    }
    return atomic_write_text(Path(path), yaml.safe_dump(doc, sort_keys=False))


def read_calibration_file(path: Path) -> dict[str, CalibrationValue]:
    """Calibration values from a file written by :func:`write_calibration_file` (method becomes
    ``calibration_file``, the original method kept in ``details.estimated_by``)."""
    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise CalibrationFileError(f"{path}: cannot read the calibration file ({exc})") from exc
    except yaml.YAMLError as exc:
        raise CalibrationFileError(f"{path}: not valid YAML ({exc})") from exc
    if not isinstance(doc, dict) or not isinstance(doc.get("values"), dict):
        raise CalibrationFileError(f"{path}: expected a mapping with 'values' (urbannav calibrate)")
    out = {}
    for name, v in doc["values"].items():
        if not isinstance(v, dict) or "value" not in v:
            raise CalibrationFileError(f"{path}: calibration value {name!r} has no 'value'")
        value = v["value"]
        if value is not None and not isinstance(value, (int, float)):
            raise CalibrationFileError(f"{path}: calibration value {name!r} is not a number")
        details = dict(v.get("details") or {})
        details["estimated_by"] = v.get("method")
        out[str(name)] = CalibrationValue(
            None if value is None else float(value),
            str(v.get("unit", "")),
            "calibration_file",
            f"{path}: {v.get('source', '')}",
            details,
        )
    return out


def calibrate_precomputed_odometry(
    dataset, gnss_cfg, folder: Path, time_offset: CalibrationValue | None = None
) -> dict[str, CalibrationValue]:
    """The calibration pass for an UrbanNav-style precomputed odometry (``lidar_odometry/``):
    the time offset (unless ``time_offset`` is given), then the mount yaw on the corrected
    times; logged."""
    from urbannav_gtsam.lidar.odometry import PrecomputedOdometry

    track = doppler_track(dataset, gnss_cfg)
    if time_offset is None:
        raw = PrecomputedOdometry.from_urbannav(Path(folder), time_offset_s=0.0)
        time_offset = estimate_time_offset(raw, track)
        log.info(
            "calibration pass: odometry time offset %s s (%s; %s)",
            time_offset.value,
            time_offset.source,
            time_offset.details,
        )
    shifted = PrecomputedOdometry.from_urbannav(
        Path(folder), time_offset_s=time_offset.value if time_offset.value is not None else 0.0
    )
    mount = estimate_mount_yaw(shifted, track)
    log.info(
        "calibration pass: LiDAR mount yaw %s deg (%s; %s)",
        mount.value,
        mount.source,
        mount.details,
    )
    return {"odometry_time_offset_s": time_offset, "mount_yaw_deg": mount}


def resolve_lidar_calibration(cfg, dataset, odometry_kind: str) -> dict[str, CalibrationValue]:
    """The odometry time offset [s] and mount yaw [deg] a replay uses, each from the first of:
    the config (``lidar.odometry_time_offset_s`` / ``lidar.mount_yaw_deg``), the dataset (a
    stated mount yaw, e.g. the simulator's 0; KISS-ICP's scans carry their own times), the
    calibration file (``lidar.calibration_file``), the calibration pass over the recording
    (precomputed odometry). A :class:`CalibrationFileError` when the pass cannot estimate one."""
    from urbannav_gtsam.datasets.base import DatasetError

    lc = cfg.lidar
    stored = read_calibration_file(Path(lc.calibration_file)) if lc.calibration_file else {}
    offset: CalibrationValue | None = None
    if lc.odometry_time_offset_s is not None:
        offset = CalibrationValue(
            float(lc.odometry_time_offset_s), "s", "config", "lidar.odometry_time_offset_s"
        )
    elif odometry_kind != "precomputed":
        offset = CalibrationValue(0.0, "s", "dataset", "KISS-ICP on the scans' own GPS times")
    elif stored.get("odometry_time_offset_s") is not None:
        offset = stored["odometry_time_offset_s"]
    mount: CalibrationValue | None = None
    stated = getattr(dataset, "lidar_mount_yaw_deg", None)
    if lc.mount_yaw_deg is not None:
        mount = CalibrationValue(float(lc.mount_yaw_deg), "deg", "config", "lidar.mount_yaw_deg")
    elif stated is not None:
        mount = CalibrationValue(
            float(stated), "deg", "dataset", f"{dataset.name}: stated by the dataset"
        )
    elif stored.get("mount_yaw_deg") is not None:
        mount = stored["mount_yaw_deg"]
    if (offset is None or mount is None) and odometry_kind == "precomputed":
        if not hasattr(dataset, "gnss_epochs"):  # a navigator's context: no recording to pass over
            raise DatasetError(
                f"{dataset.name}: the LiDAR odometry's time offset and mount yaw are not given and the "
                "calibration pass needs the whole recording: set lidar.odometry_time_offset_s and "
                "lidar.mount_yaw_deg or lidar.calibration_file (urbannav calibrate), or build the context "
                "with pipeline.calibrated_context(cfg, dataset)"
            )
        log.info(
            "calibration pass over %s (no calibration file given: `urbannav calibrate` stores one)",
            dataset.name,
        )
        found = calibrate_precomputed_odometry(dataset, cfg.gnss, Path(dataset.path), offset)
        offset = offset or found["odometry_time_offset_s"]
        mount = mount or found["mount_yaw_deg"]
    if offset is None or offset.value is None:
        raise DatasetError(
            f"{dataset.name}: the LiDAR odometry's time offset could not be estimated from the data "
            f"({offset.details if offset else ''}); set lidar.odometry_time_offset_s or lidar.calibration_file"
        )
    if mount is None or mount.value is None:
        log.warning("%s: no mount yaw stated or estimated: 0 deg", dataset.name)
        mount = CalibrationValue(0.0, "deg", "none", "not stated, not estimable: 0")
    return {"odometry_time_offset_s": offset, "mount_yaw_deg": mount}

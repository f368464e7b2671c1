"""Paths for the simulator: the designed UAV flight through the procedural city, or a file (a
UAV's flight, or with ``SimConfig.platform`` "car" a drive's road, the sensor head above it).

A :class:`FlightPath` is sampled at a fixed rate in the city's local ENU frame [m] (x east,
y north, z up from the ground at the origin), with velocity [m/s], heading (yaw from ENU east,
counter-clockwise [rad], the direction of flight) and a region label per sample:
``friendly`` (open sky), ``challenged`` (urban canyon) or ``denied`` (covered, < 4 satellites).

The designed path (:func:`designed_path`) starts over the park at 40 m, flies the canyon at
30 m, climbs to 50 m along the avenue, drops to 22 m through the covered alley (about 70 s
under the deck, labelled denied from 15 m inside either end), climbs out over the park, returns
to the canyon's west entrance 10 m beside its outbound leg, where the LiDAR sees the same
facades again (a loop closure), and flies home 10 m beside the outbound leg.
Corners are rounded by a Gaussian smoothing of the densely sampled polyline (sigma 1.5 s).
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import pairwise
from pathlib import Path

import numpy as np

from urbannav_gtsam.errors import UrbanNavError
from urbannav_gtsam.geodesy import LocalFrame
from urbannav_gtsam.records import GpsTime

FRIENDLY, CHALLENGED, DENIED = "friendly", "challenged", "denied"

#: (x, y, z, speed to the next waypoint [m/s], region of the leg to the next waypoint)
_WAYPOINTS: tuple[tuple[float, float, float, float, str], ...] = (
    (-380.0, 0.0, 40.0, 6.0, FRIENDLY),
    (-130.0, 0.0, 40.0, 5.0, CHALLENGED),
    (-100.0, 0.0, 30.0, 5.0, CHALLENGED),
    (400.0, 0.0, 30.0, 5.0, FRIENDLY),
    (400.0, 30.0, 50.0, 5.0, FRIENDLY),
    (400.0, 240.0, 50.0, 4.0, CHALLENGED),
    (350.0, 240.0, 22.0, 4.0, CHALLENGED),
    (330.0, 240.0, 22.0, 4.0, DENIED),
    (60.0, 240.0, 22.0, 4.0, CHALLENGED),
    (30.0, 240.0, 22.0, 5.0, FRIENDLY),
    (-10.0, 240.0, 40.0, 6.0, FRIENDLY),
    (-150.0, 240.0, 40.0, 6.0, FRIENDLY),
    (-135.0, 10.0, 40.0, 6.0, FRIENDLY),
    (-380.0, 10.0, 40.0, 0.0, FRIENDLY),
)


class PathError(UrbanNavError):
    """A flight path file is unreadable or the path does not fit the city."""


@dataclass
class FlightPath:
    """Samples of a flight: ``t_s`` (N,) seconds from the start; ``pos_enu_m`` (N,3) [m];
    ``vel_enu_mps`` (N,3) [m/s]; ``yaw_rad`` (N,) heading from ENU east, CCW [rad];
    ``region`` (N,) labels (see the module docstring), or None when not designed."""

    t_s: np.ndarray
    pos_enu_m: np.ndarray
    vel_enu_mps: np.ndarray
    yaw_rad: np.ndarray
    region: np.ndarray | None

    def __len__(self) -> int:
        return len(self.t_s)

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0]) if len(self.t_s) else 0.0

    def truncated(self, duration_s: float) -> FlightPath:
        """The first ``duration_s`` seconds of the path."""
        keep = self.t_s <= self.t_s[0] + duration_s + 1e-9
        return FlightPath(
            self.t_s[keep],
            self.pos_enu_m[keep],
            self.vel_enu_mps[keep],
            self.yaw_rad[keep],
            None if self.region is None else self.region[keep],
        )

    def at(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position [m], velocity [m/s] and yaw [rad] interpolated at times ``t_s`` [s]."""
        t = np.asarray(t_s, float)
        pos = np.stack([np.interp(t, self.t_s, self.pos_enu_m[:, i]) for i in range(3)], axis=-1)
        vel = np.stack([np.interp(t, self.t_s, self.vel_enu_mps[:, i]) for i in range(3)], axis=-1)
        yaw = np.interp(t, self.t_s, np.unwrap(self.yaw_rad))
        return pos, vel, np.arctan2(np.sin(yaw), np.cos(yaw))

    def region_at(self, t_s: np.ndarray) -> np.ndarray | None:
        """Region label of the nearest sample at each time (None if the path has none)."""
        if self.region is None:
            return None
        idx = np.clip(np.searchsorted(self.t_s, np.asarray(t_s, float)), 0, len(self.t_s) - 1)
        return self.region[idx]


def _finish(t: np.ndarray, pos: np.ndarray, region: np.ndarray | None) -> FlightPath:
    vel = np.gradient(pos, t, axis=0)
    yaw = np.arctan2(vel[:, 1], vel[:, 0])
    # hovering samples keep the last heading
    slow = np.hypot(vel[:, 0], vel[:, 1]) < 0.2
    for i in np.flatnonzero(slow):
        yaw[i] = yaw[i - 1] if i > 0 else 0.0
    return FlightPath(t, pos, vel, yaw, region)


def designed_path(rate_hz: float = 10.0, smooth_sigma_s: float = 1.5) -> FlightPath:
    """The designed flight through :func:`urbannav_gtsam.sim.city.procedural_city` (module docstring)."""
    dense_dt = 0.05
    ts, ps, rs = [0.0], [np.array(_WAYPOINTS[0][:3])], [_WAYPOINTS[0][4]]
    t = 0.0
    for (x0, y0, z0, v, reg), (x1, y1, z1, *_rest) in pairwise(_WAYPOINTS):
        a, b = np.array([x0, y0, z0]), np.array([x1, y1, z1])
        length = float(np.linalg.norm(b - a))
        n = max(1, int(np.ceil(length / v / dense_dt)))
        for k in range(1, n + 1):
            ts.append(t + k * length / v / n)
            ps.append(a + (b - a) * k / n)
            rs.append(reg)
        t += length / v
    t_dense, p_dense = np.asarray(ts), np.asarray(ps)
    # uniform resampling, then Gaussian smoothing of the corners (edges padded with the end points)
    t_u = np.arange(0.0, t_dense[-1] + 1e-9, dense_dt)
    p_u = np.stack([np.interp(t_u, t_dense, p_dense[:, i]) for i in range(3)], axis=1)
    half = int(4 * smooth_sigma_s / dense_dt)
    kern = np.exp(-0.5 * (np.arange(-half, half + 1) * dense_dt / smooth_sigma_s) ** 2)
    kern /= kern.sum()
    padded = np.concatenate([np.repeat(p_u[:1], half, 0), p_u, np.repeat(p_u[-1:], half, 0)])
    p_s = np.stack([np.convolve(padded[:, i], kern, mode="valid") for i in range(3)], axis=1)
    reg_u = np.asarray(rs)[np.clip(np.searchsorted(t_dense, t_u), 0, len(rs) - 1)]
    t_out = np.arange(0.0, t_u[-1] + 1e-9, 1.0 / rate_hz)
    pos = np.stack([np.interp(t_out, t_u, p_s[:, i]) for i in range(3)], axis=1)
    region = reg_u[np.clip(np.round(t_out / dense_dt).astype(int), 0, len(reg_u) - 1)]
    return _finish(t_out, pos, region)


def path_from_file(
    path: Path, frame: LocalFrame, rate_hz: float = 10.0
) -> tuple[FlightPath, GpsTime | None]:
    """A flight path from a trajectory file, resampled at ``rate_hz``.

    Formats (by column count, see :func:`urbannav_gtsam.datasets.truth.read_truth`): CSV
    ``week,tow,lat_deg,lon_deg,h_m`` (ellipsoidal height; its times are GPST) or TUM
    ``t x y z qx qy qz qw`` in the city's local ENU frame [m] (only time differences are used).
    Returns the path and the GPST of its first sample (None for TUM).
    """
    from urbannav_gtsam.datasets.truth import TruthError, read_truth_rows, truth_from_rows

    path = Path(path)
    try:
        # file order (the truth is sorted by time); rows with empty fields skipped with a warning
        fmt, rows = read_truth_rows(path)
        truth = truth_from_rows(path, fmt, rows, origin_ecef_m=frame.origin_ecef_m, leap_s=0.0)
    except TruthError as exc:
        raise PathError(str(exc)) from exc
    stamps = [
        float(tok[0]) * 604800.0 + float(tok[1]) if fmt == "llh" else float(tok[0])
        for _, tok in rows
    ]
    back = [i for i in range(1, len(stamps)) if stamps[i] <= stamps[i - 1]]
    if back:
        raise PathError(f"{path}:{rows[back[0]][0]}: time is not after the previous row's")
    if len(truth) < 2:
        raise PathError(f"{path}: a flight path needs at least two samples, found {len(truth)}")
    t0 = truth.times[0]
    t = np.array([tt - t0 for tt in truth.times])
    if np.any(np.diff(t) <= 0.0):
        raise PathError(f"{path}: times are not strictly increasing")
    if t[-1] > 4 * 3600.0:
        raise PathError(f"{path}: the path lasts {t[-1]:.0f} s; the simulator takes at most 4 h")
    enu = frame.to_enu(truth.pos_ecef_m)
    t_out = np.arange(0.0, t[-1] + 1e-9, 1.0 / rate_hz)
    pos = np.stack([np.interp(t_out, t, enu[:, i]) for i in range(3)], axis=1)
    return _finish(t_out, pos, None), (None if fmt == "tum" else t0)


def free_street(bmap, z_m: float) -> tuple[float, float, float]:
    """(north, east0, east1) [m, the map's local ENU] of the longest east-west line at height
    ``z_m`` above the map's ground that misses every building of ``bmap`` (a ``BuildingMap``):
    a street a path can follow (the Shibuya flights of the tests and ``scripts/``)."""
    lo, hi = bmap.bounds_enu
    xs = np.arange(lo[0] + 5, hi[0] - 5, 1.0)
    best = (0, 0.0, 0.0, 0.0)
    for y in np.arange(lo[1] + 20, hi[1] - 20, 4.0):
        inside = bmap.inside(np.column_stack([xs, np.full_like(xs, y), np.full_like(xs, z_m)]))
        start = 0
        for i, v in enumerate(inside):
            if v:
                start = i + 1
            elif i - start + 1 > best[0]:
                best = (i - start + 1, float(y), float(xs[start]), float(xs[i]))
    return best[1:]

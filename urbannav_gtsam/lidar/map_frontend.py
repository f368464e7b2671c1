"""The LiDAR map-matching front-end: walls in the scans, matched against the building map.

As each keyframe is made (one levelled scan per second, see ``keyframes``) its walls are
fitted in its level body frame (a plumb wall stays plumb under a turn about the vertical) and
the points Z_s sampled (``walls``); at use they are turned to ENU by the heading at that time. At each epoch of the replay the wall points of the scan at that time are
matched by the particle filter (``map_matching``) around the estimate the front-end is handed,
and an accepted match comes back as a position measurement in ECEF for the factor graph (the
paper's eqs. 15-16). A match far outside what the estimate and the match together allow (the
``gate_chi2`` test) is logged and dropped.

Walls that the accepted match cannot explain (no mapped wall behind them) are new structures:
placed in the map frame at the match and seen at ``new_wall_min_views`` epochs, they are added
to the building map (``BuildingMap.add_wall``); the mapped, globally referenced buildings are
never moved.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from urbannav_gtsam.lidar.keyframes import KeyframeIndex, rot_z
from urbannav_gtsam.lidar.map_matching import (
    MapMatch,
    MapMatchConfig,
    ParticleMapMatcher,
)
from urbannav_gtsam.lidar.view import LidarView
from urbannav_gtsam.lidar.walls import (
    Wall,
    WallConfig,
    fit_planes,
    sample_floor_points,
    sample_wall_points,
)
from urbannav_gtsam.records import GpsTime

log = logging.getLogger("urbannav_gtsam.lidar")


class MapFrontEndConfig(BaseModel):
    """Wall fitting and particle map matching against the building map (see ``lidar.map_frontend``)."""

    model_config = ConfigDict(extra="forbid")
    enabled: bool = False
    max_time_offset_s: float = Field(
        0.06, ge=0, description="a keyframe this close to an epoch serves it [s]"
    )
    walls: WallConfig = Field(default_factory=WallConfig)
    matching: MapMatchConfig = Field(default_factory=MapMatchConfig)
    gate_chi2: float | None = Field(
        18.4,
        gt=0,
        description="drop a match whose 2D Mahalanobis distance squared "
        "from the estimate exceeds this (estimate + match covariance); None: keep all",
    )
    match_height: bool = Field(
        True,
        description="also match the height against horizontal map surfaces seen in "
        "the scan (a deck's underside, roofs)",
    )
    update_map: bool = Field(
        True, description="add walls the map lacks (seen at new_wall_min_views epochs)"
    )
    new_wall_min_views: int = Field(3, ge=1)
    new_wall_residual_m: float = Field(
        1.5,
        gt=0,
        description="a fitted wall whose points lie farther than this (median, "
        "2D) from every mapped wall at the accepted match is new [m]",
    )
    new_wall_max_range_m: float = Field(
        40.0,
        gt=0,
        description="only points this close to the sensor count (a heading "
        "error of 1 deg moves a point 50 m away by almost 1 m) [m]",
    )
    view_points: int = Field(4000, ge=0, description="scan points handed to the viewer per epoch")


@dataclass
class _ScanWalls:
    time: GpsTime
    walls: list[Wall]
    points: np.ndarray  # Z_s, offsets ENU [m]
    floor_points: np.ndarray  # points on horizontal surfaces, offsets ENU [m]
    scan: np.ndarray  # a thinned copy of the scan for the viewer, offsets ENU [m]


@dataclass
class _NewWall:
    p0: np.ndarray
    p1: np.ndarray
    bottom: float
    top: float
    views: int = 1
    added: bool = False


@dataclass
class MapMatchStats:
    """Counts of the front-end's decisions over a replay."""

    scans: int = 0
    tried: int = 0
    accepted: int = 0
    gated: int = 0
    rejected: dict[str, int] = field(default_factory=dict)
    walls_added: int = 0
    matches: list[tuple[GpsTime, np.ndarray]] = field(
        default_factory=list
    )  # accepted: (time, ECEF [m])

    def as_dict(self) -> dict:
        """Counts for metrics.json (the matches themselves are scored there against the truth)."""
        return {
            "scans_fitted": self.scans,
            "tried": self.tried,
            "accepted": self.accepted,
            "gated": self.gated,
            "rejected": dict(sorted(self.rejected.items())),
            "walls_added": self.walls_added,
        }


class MapMatchingFrontEnd:
    """See the module docstring. ``keyframes``: the replay's ``KeyframeIndex``;
    ``building_map``: a ``maps.BuildingMap`` (walls found missing are added to it)."""

    def __init__(self, keyframes: KeyframeIndex, building_map, cfg: MapFrontEndConfig) -> None:
        self.cfg = cfg
        self.map = building_map
        self.matcher = ParticleMapMatcher(building_map, cfg.matching)
        self.stats = MapMatchStats()
        self._new_walls: list[_NewWall] = []
        self._keyframes = keyframes
        self._scans: dict[int, _ScanWalls] = {}  # id(keyframe) -> its walls
        self._rng = np.random.default_rng(cfg.matching.seed)  # walls: one stream in keyframe order
        for kf in keyframes.keyframes:
            self.fit_keyframe(kf)
        if len(self._scans):
            log.info(
                "map matching: %d scans fitted, %d with at least %d walls",
                len(self._scans),
                sum(len(s.walls) >= cfg.matching.min_walls for s in self._scans.values()),
                cfg.matching.min_walls,
            )

    def fit_keyframe(self, kf) -> None:
        """Fit the walls of a keyframe (in its level body frame) and sample their points; the
        keyframes come in time order (as they are made), the walls' random draws one stream."""
        cfg, rng = self.cfg, self._rng
        body = np.asarray(kf.points, float)
        walls, floors = fit_planes(body, cfg.walls, rng)
        step = max(1, len(body) // max(cfg.view_points, 1))
        zs = sample_wall_points(walls, cfg.walls.samples_per_wall, rng)
        floor_pts = (
            sample_floor_points(floors, cfg.walls.samples_per_wall, rng)
            if cfg.match_height
            else None
        )
        self._scans[id(kf)] = _ScanWalls(kf.time, walls, zs, floor_pts, kf.points[::step])
        self.stats.scans = len(self._scans)

    def reset(self) -> None:
        """Start a new pass: counts and the particle generator from the start (walls added to the map stay)."""
        n = self.stats.scans
        walls_added = self.stats.walls_added
        self.stats = MapMatchStats(scans=n, walls_added=walls_added)
        self.matcher = ParticleMapMatcher(self.map, self.cfg.matching)

    def _scan_at(self, t: GpsTime) -> _ScanWalls | None:
        """The keyframe's walls at ``t`` turned to ENU axes by the heading then, or None."""
        kf = self._keyframes.at(t)
        sw = None if kf is None else self._scans.get(id(kf))
        if sw is None:
            return None
        yaw = self._keyframes.yaw(kf)
        if not np.isfinite(yaw):
            self.stats.rejected["no heading yet"] = self.stats.rejected.get("no heading yet", 0) + 1
            return None
        if yaw == 0.0 and self._keyframes.heading is None:
            return sw
        r3 = rot_z(yaw)
        r2 = r3[:2, :2]

        def turn(p):
            return None if p is None else np.asarray(p, float) @ r3.T

        walls = [
            Wall(
                r2 @ w.normal,
                w.offset_m,
                w.segment @ r2.T,
                w.bottom_m,
                w.top_m,
                w.points @ r3.T,
                w.rmse_m,
            )
            for w in sw.walls
        ]
        return _ScanWalls(
            sw.time, walls, turn(sw.points), turn(sw.floor_points), turn(sw.scan).astype(np.float32)
        )

    def match(
        self,
        t: GpsTime,
        pos_ecef_m: np.ndarray,
        vel_ecef_mps: np.ndarray,
        sigma_enu_m: np.ndarray | None,
    ) -> tuple[tuple[np.ndarray, np.ndarray] | None, LidarView | None]:
        """Map-match the scan at ``t`` around ``pos_ecef_m`` [m] (moving at ``vel_ecef_mps``,
        with ENU 1-sigma ``sigma_enu_m`` [m]). Returns ((position ECEF [m], 3x3 covariance ECEF
        [m^2]) at ``t`` or None, and what the viewer should show, or None without a scan)."""
        sw = self._scan_at(t)
        if sw is None:
            return None, None
        frame = self.map.frame
        dt = sw.time - t  # the scan's own time: match where the sensor was then
        center = frame.to_enu(np.asarray(pos_ecef_m, float) + dt * np.asarray(vel_ecef_mps, float))
        sig = np.asarray(sigma_enu_m, float) if sigma_enu_m is not None else np.full(3, np.nan)
        cov = np.diag(np.where(np.isfinite(sig), sig, self.cfg.matching.search_sigma_max_m) ** 2)
        self.stats.tried += 1
        m = self.matcher.match(sw.points, center, cov, len(sw.walls), sw.floor_points)
        view = self._view(pos_ecef_m, sw, m, center)
        if not m.accepted:
            key = m.reason.split(" (")[0].split(" explains")[0]
            self.stats.rejected[key] = self.stats.rejected.get(key, 0) + 1
            return None, view
        d = m.position_enu_m[:2] - center[:2]
        if self.cfg.gate_chi2 is not None:
            s = cov[:2, :2] + m.covariance_enu_m2[:2, :2]
            d2 = float(d @ np.linalg.solve(s, d))
            if d2 > self.cfg.gate_chi2:
                self.stats.gated += 1
                log.info(
                    "map match at %s dropped: %.1f m from the estimate (chi2 %.0f > %.1f)",
                    t,
                    float(np.linalg.norm(d)),
                    d2,
                    self.cfg.gate_chi2,
                )
                view.best_enu_m, view.reason = None, "gated: too far from the estimate"
                return None, view
        self.stats.accepted += 1
        if self.cfg.update_map:
            self._track_new_walls(sw, m)
        r = frame.rotation  # ECEF -> ENU
        pos_ecef = frame.to_ecef(m.position_enu_m) - dt * np.asarray(vel_ecef_mps, float)
        self.stats.matches.append((t, pos_ecef))
        return (pos_ecef, r.T @ m.covariance_enu_m2 @ r), view

    def _view(
        self, pos_ecef_m: np.ndarray, sw: _ScanWalls, m: MapMatch, center: np.ndarray
    ) -> LidarView:
        parts = m.particles_enu_m - center if len(m.particles_enu_m) else None
        best = (m.position_enu_m - center) if m.accepted else None
        return LidarView(
            np.asarray(pos_ecef_m, float),
            sw.scan,
            sw.points,
            parts,
            m.weights if len(m.weights) else None,
            best,
            m.reason,
        )

    # ------------------------------------------------------------------ map update
    def _track_new_walls(self, sw: _ScanWalls, m: MapMatch) -> None:
        """Walls the map cannot explain from the accepted match, accumulated until seen enough."""
        cfg = self.cfg
        pos = m.position_enu_m
        for w in sw.walls:
            pts = w.points[np.linalg.norm(w.points[:, :2], axis=1) <= cfg.new_wall_max_range_m]
            if len(pts) < 5:
                continue
            if (
                np.median(self.map.distance_to_walls(pts[:, :2] + pos[:2]))
                <= cfg.new_wall_residual_m
            ):
                continue  # the map has this wall
            p0, p1 = w.segment[0] + pos[:2], w.segment[1] + pos[:2]
            bottom, top = w.bottom_m + pos[2], w.top_m + pos[2]
            for nw in self._new_walls:
                if _same_wall(nw, p0, p1):
                    nw.views += 1
                    nw.p0, nw.p1 = _longer(nw.p0, nw.p1, p0, p1)
                    nw.bottom, nw.top = min(nw.bottom, bottom), max(nw.top, top)
                    if nw.views >= cfg.new_wall_min_views and not nw.added:
                        self.map.add_wall(nw.p0, nw.p1, nw.bottom, nw.top)
                        nw.added = True
                        self.stats.walls_added += 1
                        log.info(
                            "building map: new wall %.1f m long at E %.1f N %.1f (seen %d times) added",
                            float(np.linalg.norm(nw.p1 - nw.p0)),
                            *(0.5 * (nw.p0 + nw.p1)),
                            nw.views,
                        )
                    break
            else:
                self._new_walls.append(_NewWall(p0, p1, bottom, top))


def _same_wall(
    nw: _NewWall, p0: np.ndarray, p1: np.ndarray, dist_m: float = 1.0, angle_deg: float = 10.0
) -> bool:
    """Whether segment p0-p1 lies along the tracked wall (direction and line distance)."""
    a, b = nw.p1 - nw.p0, p1 - p0
    la, lb = np.linalg.norm(a), np.linalg.norm(b)
    if la < 1e-6 or lb < 1e-6:
        return False
    if abs(float(a @ b)) / (la * lb) < math.cos(math.radians(angle_deg)):
        return False
    n = np.array([-a[1], a[0]]) / la
    mid = 0.5 * (p0 + p1)
    if abs(float(n @ (mid - nw.p0))) > dist_m:
        return False
    s = (mid - nw.p0) @ a / la
    return -lb <= s <= la + lb  # overlapping or adjacent along the line


def _longer(
    a0: np.ndarray, a1: np.ndarray, b0: np.ndarray, b1: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The extent of two collinear segments along the first one's direction."""
    u = (a1 - a0) / np.linalg.norm(a1 - a0)
    pts = [a0, a1, b0, b1]
    s = [float((p - a0) @ u) for p in pts]
    return a0 + u * min(s), a0 + u * max(s)

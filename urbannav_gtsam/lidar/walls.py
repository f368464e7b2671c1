"""Walls from a LiDAR scan: vertical planes found by MSAC, and the points sampled from them.

The paper (Chen & Gao 2019, sec. 3.3.2) fits planes with MSAC and samples points from each
plane: the set Z_s that map matching compares with the building map. Here the planes are
*plumb* (buildings' walls are): a hypothesis needs two points only (the plane through them that
contains the vertical), so far fewer samples find a wall than with a free 3-point plane, and
roofs, the ground and vegetation never come out as walls. The MSAC score (Torr & Zisserman
2000: each point costs min(r^2, t^2)) picks the hypothesis; a least-squares refit on its
inliers (2D principal axis of their E, N) gives the wall, and each wall is split where its
inliers leave a gap along it, so two facades on one line are two walls.

Frames: the input points are OFFSETS [m] from the sensor in ENU axes (x East, y North, z Up),
i.e. a levelled scan turned by the heading; the walls come out in the same frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field


class WallConfig(BaseModel):
    """Plumb-plane MSAC on a voxel-downsampled scan (metres)."""

    model_config = ConfigDict(extra="forbid")
    voxel_m: float = Field(0.5, gt=0, description="voxel size of the downsample before fitting [m]")
    max_range_m: float = Field(80.0, gt=0, description="points farther than this are left out [m]")
    min_height_m: float = Field(
        -60.0, description="points lower than this below the sensor are left out [m]"
    )
    threshold_m: float = Field(0.3, gt=0, description="MSAC inlier threshold (point to plane) [m]")
    iterations: int = Field(
        60, ge=10, description="2-point hypotheses per plane (a point and one of its neighbours)"
    )
    neighbours: int = Field(
        24, ge=2, description="nearest points the second point of a hypothesis is drawn from"
    )
    score_points: int = Field(
        1000, ge=100, description="points scoring each hypothesis (a random subset)"
    )
    max_walls: int = Field(10, ge=1, description="planes extracted per scan")
    min_points: int = Field(40, ge=5, description="inliers a wall needs (after the downsample)")
    min_length_m: float = Field(
        4.0, gt=0, description="a wall shorter than this along its length is dropped [m]"
    )
    min_height_span_m: float = Field(
        2.0, gt=0, description="a wall's inliers span at least this in height [m]"
    )
    max_gap_m: float = Field(
        3.0, gt=0, description="inliers farther apart than this along a wall split it [m]"
    )
    max_floors: int = Field(
        3, ge=0, description="horizontal surfaces extracted per scan (after the walls)"
    )
    min_floor_width_m: float = Field(
        2.0,
        gt=0,
        description="a horizontal surface's inliers spread at least this "
        "across (1-sigma of their E, N along the narrow axis) [m]",
    )
    samples_per_wall: int = Field(
        15, ge=1, description="points sampled from each wall for map matching (Z_s)"
    )


@dataclass
class Wall:
    """A vertical plane in the scan (offsets from the sensor, ENU axes, metres).

    ``normal`` (2,): unit horizontal normal (E, N), pointing from the wall towards the sensor;
    ``offset_m``: the plane is ``normal . p + offset_m = 0`` for p = (E, N);
    ``segment`` (2, 2): the wall's ends (E, N) along its inliers; ``bottom_m``/``top_m``: the
    inliers' lowest/highest z; ``points`` (K, 3): the inliers; ``rmse_m``: their distance RMS.
    """

    normal: np.ndarray
    offset_m: float
    segment: np.ndarray
    bottom_m: float
    top_m: float
    points: np.ndarray
    rmse_m: float

    @property
    def length_m(self) -> float:
        return float(np.linalg.norm(self.segment[1] - self.segment[0]))


@dataclass
class Floor:
    """A horizontal surface in the scan: ``height_m`` of its plane relative to the sensor [m] (a
    deck's underside above, the ground below), its inliers ``points`` (K, 3) and ``rmse_m``."""

    height_m: float
    points: np.ndarray
    rmse_m: float


def _downsample(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """Voxel-grid downsample (one centroid per occupied voxel, Open3D)."""
    if len(points) == 0:
        return points
    from urbannav_gtsam.lidar.keyframes import voxel_downsample

    return voxel_downsample(points, voxel_m)


def _refit(xy: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares plumb plane through (K,2) points: unit normal (2,) and offset."""
    c = xy.mean(axis=0)
    _, _, vt = np.linalg.svd(xy - c, full_matrices=False)
    n = vt[-1]
    return n, -float(n @ c)


def _split(points: np.ndarray, normal: np.ndarray, offset: float, cfg: WallConfig) -> list[Wall]:
    """Walls from the inliers of one plane, split at gaps along it."""
    along = np.array([-normal[1], normal[0]])
    s = points[:, :2] @ along
    order = np.argsort(s)
    s, pts = s[order], points[order]
    cuts = np.flatnonzero(np.diff(s) > cfg.max_gap_m) + 1
    walls = []
    for part, sp in zip(np.split(pts, cuts), np.split(s, cuts), strict=True):
        if (
            len(part) < cfg.min_points
            or sp[-1] - sp[0] < cfg.min_length_m
            or np.ptp(part[:, 2]) < cfg.min_height_span_m
        ):  # a ring of returns on a floor is no wall
            continue
        n, d = _refit(part[:, :2])
        if (
            d < 0
        ):  # the sensor (the origin) is at signed distance d: make it positive (normal faces it)
            n, d = -n, -d
        a = np.array([-n[1], n[0]])
        t = part[:, :2] @ a
        foot = -d * n  # the plane's point nearest the sensor
        lo, hi = np.percentile(t, [2, 98])
        seg = np.stack([foot + a * lo, foot + a * hi])
        r = part[:, :2] @ n + d
        walls.append(
            Wall(
                n,
                float(d),
                seg,
                float(part[:, 2].min()),
                float(part[:, 2].max()),
                part,
                float(np.sqrt(np.mean(r**2))),
            )
        )
    return walls


def fit_walls(
    points_enu: np.ndarray, cfg: WallConfig | None = None, rng: np.random.Generator | None = None
) -> list[Wall]:
    """Vertical walls in one scan (see the module docstring).

    ``points_enu`` (N, 3): offsets [m] from the sensor in ENU axes. Non-finite points are
    dropped; an empty scan gives no walls. ``rng`` makes the sampling reproducible (default: a
    generator seeded 0, so the same scan always gives the same walls).
    """
    return fit_planes(points_enu, cfg, rng)[0]


def fit_planes(
    points_enu: np.ndarray, cfg: WallConfig | None = None, rng: np.random.Generator | None = None
) -> tuple[list[Wall], list[Floor]]:
    """Vertical walls (as ``fit_walls``), then horizontal surfaces among the points left (a deck's
    underside, a roof seen from above, the ground): 1-point MSAC on height, kept when the
    inliers spread over an area (not a line of points on one wall)."""
    cfg = cfg or WallConfig()
    rng = rng or np.random.default_rng(0)
    p = np.asarray(points_enu, float).reshape(-1, 3)
    p = p[np.all(np.isfinite(p), axis=1)]
    p = p[(np.linalg.norm(p[:, :2], axis=1) <= cfg.max_range_m) & (p[:, 2] >= cfg.min_height_m)]
    p = _downsample(p, cfg.voxel_m)
    walls: list[Wall] = []
    t2 = cfg.threshold_m**2
    knn = _Knn(p, cfg.neighbours)  # nearest points of the (original) downsampled cloud
    alive = np.ones(len(p), bool)
    index = np.arange(len(p))  # positions of the remaining points in the original array
    for _ in range(cfg.max_walls):
        if len(p) < cfg.min_points:
            break
        xy = p[:, :2]
        score_idx = rng.choice(len(p), size=min(cfg.score_points, len(p)), replace=False)
        # Local 2-point samples: a random point and one of its nearest neighbours still unexplained
        # lie on the same surface far more often than two random points (a wall holds 5-20 %).
        first = rng.integers(0, len(p), size=cfg.iterations)
        near = knn(p[first])
        cand = near[np.arange(len(first)), rng.integers(1, near.shape[1], size=cfg.iterations)]
        pos = np.full(len(alive), -1)
        pos[index] = np.arange(len(p))
        second = np.where(alive[cand], pos[cand], rng.integers(0, len(p), size=cfg.iterations))
        pairs = np.stack([first, second], axis=1)
        d = xy[pairs[:, 1]] - xy[pairs[:, 0]]
        length = np.linalg.norm(d, axis=1)
        ok = length > 2.0 * cfg.voxel_m
        if not ok.any():
            break
        pairs, d, length = pairs[ok], d[ok], length[ok]
        normals = np.stack([-d[:, 1], d[:, 0]], axis=1) / length[:, None]
        offsets = -np.einsum("ij,ij->i", normals, xy[pairs[:, 0]])
        r2 = (xy[score_idx] @ normals.T + offsets) ** 2  # (S, H)
        cost = np.minimum(r2, t2).sum(axis=0)  # MSAC
        best = int(np.argmin(cost))
        n, off = normals[best], float(offsets[best])
        inl = np.abs(xy @ n + off) < cfg.threshold_m
        if inl.sum() < cfg.min_points:
            break
        n, off = _refit(xy[inl])  # least squares on the inliers, then the inliers again
        inl = np.abs(xy @ n + off) < cfg.threshold_m
        walls.extend(_split(p[inl], n, off, cfg))
        alive[index[inl]] = False
        p, index = p[~inl], index[~inl]
    return walls, _fit_floors(p, cfg, rng)


class _Knn:
    """The k nearest points (indices into ``p``, itself first) of query points: Open3D's KNN."""

    def __init__(self, p: np.ndarray, k: int) -> None:
        import open3d as o3d

        self._o3d = o3d
        self.k = max(2, min(k, len(p)))
        self._nns = o3d.core.nns.NearestNeighborSearch(
            o3d.core.Tensor(np.ascontiguousarray(p, np.float64))
        )
        self._nns.knn_index()

    def __call__(self, q: np.ndarray) -> np.ndarray:
        idx, _ = self._nns.knn_search(
            self._o3d.core.Tensor(np.ascontiguousarray(q, np.float64)), self.k
        )
        out = idx.numpy().astype(np.int64)
        return out if out.shape[1] > 1 else np.repeat(out, 2, axis=1)


def _fit_floors(p: np.ndarray, cfg: WallConfig, rng: np.random.Generator) -> list[Floor]:
    floors: list[Floor] = []
    t2 = cfg.threshold_m**2
    for _ in range(cfg.max_floors):
        if len(p) < cfg.min_points:
            break
        z = p[:, 2]
        hyp = z[rng.integers(0, len(p), size=min(cfg.iterations, len(p)))]
        sub = z[rng.choice(len(p), size=min(cfg.score_points, len(p)), replace=False)]
        cost = np.minimum((sub[:, None] - hyp[None, :]) ** 2, t2).sum(axis=0)
        h = float(hyp[int(np.argmin(cost))])
        inl = np.abs(z - h) < cfg.threshold_m
        if inl.sum() < cfg.min_points:
            break
        h = float(np.mean(z[inl]))
        inl = np.abs(z - h) < cfg.threshold_m
        pts = p[inl]
        p = p[~inl]
        ev = np.linalg.eigvalsh(np.cov(pts[:, :2].T)) if len(pts) > 2 else np.zeros(2)
        if np.sqrt(max(ev[0], 0.0)) >= cfg.min_floor_width_m:  # an area, not a strip along one wall
            floors.append(Floor(h, pts, float(np.sqrt(np.mean((pts[:, 2] - h) ** 2)))))
    return floors


def sample_wall_points(
    walls: list[Wall],
    per_wall: int,
    rng: np.random.Generator | None = None,
    min_incidence_cos: float = 0.4,
) -> np.ndarray:
    """(M, 3) points drawn from each wall's inliers (at most ``per_wall`` each): the set Z_s.

    Only points whose ray meets the wall at ``|cos(incidence)| >= min_incidence_cos`` are drawn:
    at grazing incidence a heading error of 1 deg moves the range along the ray by metres, which
    would make a correct position look wrong to map matching.
    """
    rng = rng or np.random.default_rng(0)
    out = []
    for w in walls:
        p = w.points
        ray = p / np.maximum(np.linalg.norm(p, axis=1, keepdims=True), 1e-9)
        p = p[np.abs(ray[:, :2] @ w.normal) >= min_incidence_cos]
        k = min(per_wall, len(p))
        if k:
            out.append(p[rng.choice(len(p), size=k, replace=False)])
    return np.concatenate(out) if out else np.zeros((0, 3))


def sample_floor_points(
    floors: list[Floor],
    per_floor: int,
    rng: np.random.Generator | None = None,
    min_elevation_deg: float = 3.0,
) -> np.ndarray:
    """(M, 3) points drawn from each horizontal surface (rays steeper than ``min_elevation_deg``:
    a near-horizontal ray's range along a floor is metres per cm of height)."""
    rng = rng or np.random.default_rng(0)
    out = []
    for f in floors:
        p = f.points
        el = np.degrees(np.arctan2(np.abs(p[:, 2]), np.linalg.norm(p[:, :2], axis=1)))
        p = p[el >= min_elevation_deg]
        k = min(per_floor, len(p))
        if k:
            out.append(p[rng.choice(len(p), size=k, replace=False)])
    return np.concatenate(out) if out else np.zeros((0, 3))


def wall_heading_spread_deg(walls: list[Wall]) -> float:
    """The largest angle [deg, 0..90] between any two walls' directions: near 0 when every wall
    is parallel (a straight canyon, where matching cannot fix the position along it)."""
    best = 0.0
    for i, a in enumerate(walls):
        for b in walls[i + 1 :]:
            c = abs(float(a.normal @ b.normal))
            best = max(best, math.degrees(math.acos(min(1.0, c))))
    return best

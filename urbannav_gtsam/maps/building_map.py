"""A 3D building map in a local ENU frame: NLOS prediction by ray casting and 2D wall outlines.

Chen & Gao (2019) use a 3D building map twice: (1) line-of-sight rays from the receiver towards
each satellite predict which signals are blocked (NLOS), and (2) the building walls, reduced to
2D segments, are what LiDAR scans are matched against. ``BuildingMap`` provides both.

Frames and units
----------------
Everything is in one local ENU frame [m] anchored at ``origin_ecef_m`` (``geodesy.LocalFrame``):
x = east, y = north, z = up, all metres. Open3D ray casting (Embree) works in float32, which has
~0.5 m resolution at ECEF magnitudes (6.4e6 m) but < 0.1 mm within a few km of the origin: the mesh
is therefore built and cast in ENU, never in ECEF. Angles are radians unless named ``_deg``.

Heights
-------
A building record's ``top_m`` is either absolute (``relative=False``: a height in the file's
vertical datum, e.g. the GNSS_RUMS KML roof altitude above Hong Kong mean sea level) or relative to
local ground (``relative=True``: e.g. PLATEAU ``measuredHeight``).

- absolute: roof ellipsoidal height = ``top_m + height_offset_m``, where ``height_offset_m`` is the
  datum offset from the file's heights to the WGS84 ellipsoid. For Hong Kong MSL (HKPD) heights it
  is a few metres (geoid undulation minus the HKPD-MSL difference); it is a configuration value,
  not something this module estimates.
- relative: roof ellipsoidal height = ground + ``top_m``, ground = ``ground_height_m`` (ellipsoidal)
  if given, else the origin's ellipsoidal height.
- base: ``base_m`` (same sense as ``top_m``) when given, else 50 m below ground (so a ray from a
  receiver at street level, or a little below it through height error, cannot pass under a wall).

Footprint vertices (lon, lat) go to ECEF at the ground height (``lla_to_ecef``) and then to ENU,
keeping E, N. Per building, ellipsoidal heights become ENU z at the footprint's centroid (this
includes Earth curvature: the ENU z of a point at fixed height drops by d^2 / 2R, 8 cm at 1 km).
Roofs are flat and walls vertical in ENU; a true plumb-line wall at distance d from the origin is
tilted by d / R (1.6e-4 rad at 1 km) in ENU, so the approximation errs by < 1 cm near the ground
and ~1.6 cm per 100 m of height at 1 km. Keep the origin near the area (crop radius ~1 km).

Rays starting inside a building
-------------------------------
The extruded mesh has walls and a roof (no floor; the base is deep below ground; only raised
structures such as decks, with a base above ground, get a floor), so a ray starting
inside a footprint and below its roof hits the inside of a wall or the roof and reports *blocked*.
``los_blocked`` returns exactly what the ray cast gives; a receiver estimate inside a building is a
wrong estimate, which callers should detect separately with ``inside``.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from shapely.geometry import MultiPolygon, Point, Polygon
from shapely.geometry.polygon import orient

from urbannav_gtsam.geodesy import LocalFrame, ecef_to_lla, lla_to_ecef
from urbannav_gtsam.maps.building import Building

__all__ = ["DEFAULT_BASE_DEPTH_M", "BuildingMap", "default_cache_dir"]

#: Extrusion depth below ground [m] when a building has no base height.
DEFAULT_BASE_DEPTH_M = 50.0
#: Bumped whenever the cache layout or the mesh construction changes.
_CACHE_VERSION = 2  # 2: floors under raised structures
_MIN_EDGE_M = 1e-3


def default_cache_dir() -> Path:
    """``$URBANNAV_CACHE/maps`` if the env var is set, else ``~/.cache/urbannav_gtsam/maps``."""
    root = os.environ.get("URBANNAV_CACHE")
    base = Path(root).expanduser() if root else Path.home() / ".cache" / "urbannav_gtsam"
    return base / "maps"


def _polygon_parts(geom: Any) -> list[Polygon]:
    """Valid, non-empty, CCW-oriented polygons of a footprint (MultiPolygons are split)."""
    if geom is None or geom.is_empty:
        return []
    if not geom.is_valid:
        geom = shapely.make_valid(geom)
    if isinstance(geom, Polygon):
        parts = [geom]
    elif isinstance(geom, MultiPolygon):
        parts = list(geom.geoms)
    else:  # GeometryCollection from make_valid
        parts = [g for g in getattr(geom, "geoms", []) if isinstance(g, Polygon)]
    return [orient(p, 1.0) for p in parts if not p.is_empty and p.area > 0.0]


def _triangulate_roof(poly: Polygon) -> np.ndarray:
    """Triangles (T, 3, 2) covering ``poly`` (holes respected) [m, ENU E/N]."""
    if hasattr(shapely, "constrained_delaunay_triangles"):
        tris = list(shapely.constrained_delaunay_triangles(poly).geoms)
    else:  # shapely < 2.1: Delaunay of the vertices, keep triangles inside the polygon
        from shapely.ops import triangulate

        tris = [t for t in triangulate(poly) if poly.contains(t.centroid)]
    out = [np.asarray(t.exterior.coords)[:3, :2] for t in tris if t.area > 0.0]
    return np.asarray(out, float).reshape(-1, 3, 2)


def _box_mesh(
    p0: np.ndarray, p1: np.ndarray, bottom: float, top: float, thickness: float
) -> tuple[np.ndarray, np.ndarray]:
    """A closed box around the 2D segment p0-p1: vertices (8, 3), triangles (12, 3) [m, ENU]."""
    d = p1 - p0
    length = float(np.hypot(*d))
    if length <= 0.0:
        raise ValueError("add_wall: p0 and p1 coincide")
    n = np.array([-d[1], d[0]]) / length * (0.5 * thickness)
    c2 = np.array([p0 - n, p1 - n, p1 + n, p0 + n])  # CCW footprint of the slab
    v = np.vstack(
        [np.column_stack([c2, np.full(4, bottom)]), np.column_stack([c2, np.full(4, top)])]
    )
    t = [[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7]]  # bottom, top
    for i in range(4):
        j = (i + 1) % 4
        t += [[i, j, 4 + j], [i, 4 + j, 4 + i]]
    return v, np.asarray(t, np.int64)


def _segment_distances(xy: np.ndarray, segments: np.ndarray) -> np.ndarray:
    """(N, K) 2D distances [m] of points ``xy`` (N, 2) to segments (K, 2, 2)."""
    a, b = segments[:, 0], segments[:, 1]
    ab = b - a
    t = np.einsum("nkj,kj->nk", xy[:, None, :] - a[None], ab) / np.maximum(
        np.einsum("kj,kj->k", ab, ab), 1e-18
    )
    foot = a[None] + np.clip(t, 0.0, 1.0)[..., None] * ab[None]
    return np.linalg.norm(xy[:, None, :] - foot, axis=2)


class BuildingMap:
    """Extruded building footprints in a local ENU frame [m], with Open3D ray casting.

    Attributes (all ENU, metres):
      ``frame``: the ``LocalFrame`` at ``origin_ecef_m``;
      ``footprints_enu``: list of shapely Polygons (E, N), one per kept building part;
      ``top_z``, ``base_z``: (B,) roof and base ENU z of each footprint;
      ``names``: (B,) building names;
      ``vertices`` (V, 3) float64 / ``triangles`` (T, 3) int: the mesh (walls + roofs + added walls);
      ``walls`` (K, 2, 2): 2D wall segments (E, N) of every footprint edge (holes included) and of
      walls added with ``add_wall``; ``wall_heights`` (K, 2): bottom/top ENU z of each segment;
      ``n_footprint_walls``: ``walls[:n_footprint_walls]`` are the footprint edges, the rest
      (``walls[n_footprint_walls:]``) were added with ``add_wall``, in order.
    """

    def __init__(
        self,
        buildings: Sequence[Building],
        origin_ecef_m: np.ndarray,
        *,
        height_offset_m: float = 0.0,
        ground_height_m: float | None = None,
        crop_radius_m: float | None = 1000.0,
    ) -> None:
        """Build the map from ``buildings`` around ``origin_ecef_m`` (ECEF [m], the ENU anchor).

        ``height_offset_m``: file-datum to WGS84-ellipsoid offset [m] added to absolute heights.
        ``ground_height_m``: ellipsoidal ground height [m] for relative heights and default bases
        (default: the origin's ellipsoidal height). ``crop_radius_m``: keep buildings whose footprint
        comes within this horizontal distance [m] of the origin (None keeps all).
        """
        self._init_frame(origin_ecef_m)
        self.height_offset_m = float(height_offset_m)
        self.crop_radius_m = None if crop_radius_m is None else float(crop_radius_m)
        ground = float(self.origin_lla[2]) if ground_height_m is None else float(ground_height_m)
        self.ground_height_m = ground
        self.n_skipped = 0

        footprints: list[Polygon] = []
        tops: list[float] = []
        bases: list[float] = []
        names: list[str] = []
        origin_pt = Point(0.0, 0.0)
        for b in buildings:
            if b.relative:
                top_h = ground + float(b.top_m)
                base_h = (
                    ground - DEFAULT_BASE_DEPTH_M if b.base_m is None else ground + float(b.base_m)
                )
            else:
                top_h = float(b.top_m) + self.height_offset_m
                base_h = (
                    ground - DEFAULT_BASE_DEPTH_M
                    if b.base_m is None
                    else float(b.base_m) + self.height_offset_m
                )
            if not np.isfinite(top_h) or not np.isfinite(base_h) or top_h <= base_h:
                self.n_skipped += 1
                continue
            # footprint vertices are converted at ground height (clipped into the building's
            # extent): walls are plumb lines, and receivers live near the ground.
            conv_h = min(max(ground, base_h), top_h)
            for part in _polygon_parts(b.footprint_lonlat):
                poly = self._lonlat_polygon_to_enu(part, conv_h)
                if poly is None:
                    self.n_skipped += 1
                    continue
                if self.crop_radius_m is not None and poly.distance(origin_pt) > self.crop_radius_m:
                    continue
                top_z, base_z = self._heights_to_z(part, top_h, base_h)
                footprints.append(poly)
                tops.append(top_z)
                bases.append(base_z)
                names.append(b.name)
        self._set_footprints(footprints, np.asarray(tops, float), np.asarray(bases, float), names)
        self._build_mesh()

    # ------------------------------------------------------------------ construction helpers
    def _init_frame(self, origin_ecef_m: np.ndarray) -> None:
        self.origin_ecef_m = np.asarray(origin_ecef_m, float).reshape(3)
        self.frame = LocalFrame(self.origin_ecef_m)
        self.origin_lla = ecef_to_lla(self.origin_ecef_m)  # (lat rad, lon rad, h m)
        self._scene: Any = None
        self._scene_dirty = True
        self.loaded_from_cache = False

    def _lonlat_polygon_to_enu(self, poly: Polygon, h: float) -> Polygon | None:
        """A lon/lat [deg] polygon to ENU (E, N) [m], each vertex converted at ellipsoidal height h."""

        def ring(coords: Any) -> np.ndarray:
            ll = np.asarray(coords, float)[:, :2]
            ecef = lla_to_ecef(np.radians(ll[:, 1]), np.radians(ll[:, 0]), np.full(len(ll), h))
            return self.frame.to_enu(ecef)[:, :2]

        out = Polygon(ring(poly.exterior.coords), [ring(r.coords) for r in poly.interiors])
        if not out.is_valid:
            out = shapely.make_valid(out)
            parts = _polygon_parts(out)
            if not parts:
                return None
            out = max(parts, key=lambda p: p.area)
        out = orient(out, 1.0)
        return out if out.area > 0.0 else None

    def _heights_to_z(
        self, poly_lonlat: Polygon, top_h: float, base_h: float
    ) -> tuple[float, float]:
        """ENU z [m] of ellipsoidal heights top_h/base_h [m] at the footprint centroid."""
        c = poly_lonlat.centroid
        lat, lon = np.radians(c.y), np.radians(c.x)
        ecef = lla_to_ecef(np.full(2, lat), np.full(2, lon), np.array([top_h, base_h]))
        z = self.frame.to_enu(ecef)[:, 2]
        return float(z[0]), float(z[1])

    def _set_footprints(
        self, footprints: list[Polygon], tops: np.ndarray, bases: np.ndarray, names: Sequence[str]
    ) -> None:
        self.footprints_enu = footprints
        self.top_z = np.asarray(tops, float).reshape(-1)
        self.base_z = np.asarray(bases, float).reshape(-1)
        self.names = np.asarray(list(names), dtype=str)
        self._tree = shapely.STRtree(footprints)

    def _build_mesh(self) -> None:
        """Extrude every footprint: two triangles per ring edge (walls) + a triangulated roof."""
        verts: list[np.ndarray] = []
        tris: list[np.ndarray] = []
        segs: list[np.ndarray] = []
        seg_h: list[np.ndarray] = []
        nv = 0
        for poly, top, base in zip(self.footprints_enu, self.top_z, self.base_z):
            for r in [poly.exterior, *poly.interiors]:
                xy = np.asarray(r.coords, float)[:, :2]
                p0, p1 = xy[:-1], xy[1:]
                keep = np.hypot(*(p1 - p0).T) > _MIN_EDGE_M
                p0, p1 = p0[keep], p1[keep]
                k = len(p0)
                if k == 0:
                    continue
                # per edge 4 vertices: b0, b1, t1, t0
                v = np.empty((k, 4, 3))
                v[:, 0, :2], v[:, 1, :2], v[:, 2, :2], v[:, 3, :2] = p0, p1, p1, p0
                v[:, :2, 2], v[:, 2:, 2] = base, top
                idx = nv + 4 * np.arange(k)[:, None]
                t = np.concatenate([idx + [0, 1, 2], idx + [0, 2, 3]])
                verts.append(v.reshape(-1, 3))
                tris.append(t)
                nv += 4 * k
                segs.append(np.stack([p0, p1], axis=1))
                seg_h.append(np.tile([base, top], (k, 1)))
            roof = _triangulate_roof(poly)
            # a raised structure (deck, bridge) also gets a floor, so rays from below stop at its underside
            levels = [top] + ([base] if base > -0.5 * DEFAULT_BASE_DEPTH_M else [])
            for z in levels if len(roof) else []:
                rv = np.concatenate([roof, np.full((*roof.shape[:2], 1), z)], axis=2).reshape(-1, 3)
                verts.append(rv)
                tris.append(nv + np.arange(len(rv)).reshape(-1, 3))
                nv += len(rv)
        self.vertices = np.concatenate(verts) if verts else np.zeros((0, 3))
        self.triangles = (
            np.concatenate(tris).astype(np.int64) if tris else np.zeros((0, 3), np.int64)
        )
        self.walls = np.concatenate(segs) if segs else np.zeros((0, 2, 2))
        self.wall_heights = np.concatenate(seg_h) if seg_h else np.zeros((0, 2))
        self.n_footprint_walls = len(self.walls)  # add_wall appends after these
        self._scene_dirty = True

    # ------------------------------------------------------------------ basic properties
    def __len__(self) -> int:
        """Number of kept buildings (footprint parts)."""
        return len(self.footprints_enu)

    def __repr__(self) -> str:
        return (
            f"BuildingMap({len(self)} buildings, {len(self.triangles)} triangles, "
            f"{len(self.walls)} walls)"
        )

    @property
    def bounds_enu(self) -> np.ndarray:
        """(2, 3) array [[min E, min N, min z], [max E, max N, max z]] of the mesh [m, ENU]."""
        if len(self.vertices) == 0:
            return np.full((2, 3), np.nan)
        return np.stack([self.vertices.min(axis=0), self.vertices.max(axis=0)])

    def to_enu(self, xyz_ecef_m: np.ndarray) -> np.ndarray:
        """ECEF points [m] to this map's ENU frame [m]."""
        return self.frame.to_enu(xyz_ecef_m)

    def direction_enu(self, sat_ecef_m: np.ndarray, rx_ecef_m: np.ndarray) -> np.ndarray:
        """Unit line-of-sight vectors, in the map's ENU frame, from receiver(s) to satellites.

        ``sat_ecef_m`` (N, 3) or (3,), ``rx_ecef_m`` (3,) or (M, 3), both ECEF [m]. Returns (N, 3)
        for one receiver, (M, N, 3) for M receivers. The rotation is the map frame's (not the
        receiver's own local frame), consistent with the mesh.
        """
        sat = np.asarray(sat_ecef_m, float).reshape(-1, 3)
        rx = np.asarray(rx_ecef_m, float)
        d = sat[None, :, :] - rx.reshape(-1, 1, 3)
        d = d @ self.frame.rotation.T
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        return d[0] if rx.ndim == 1 else d

    # ------------------------------------------------------------------ 2D queries
    def inside(self, points_enu: np.ndarray) -> np.ndarray:
        """(M,) bool: point inside any footprint (E, N), and below that roof when z is given.

        ``points_enu``: (M, 2) or (M, 3) [m, ENU] (a single (2,) / (3,) point gives shape (1,)).
        Points on a footprint boundary count as inside. Walls added by ``add_wall`` are ignored.
        """
        p = np.atleast_2d(np.asarray(points_enu, float))
        if len(self.footprints_enu) == 0:
            return np.zeros(len(p), bool)
        pts = shapely.points(p[:, :2])
        pi, bi = self._tree.query(pts, predicate="intersects")
        ok = np.ones(len(pi), bool)
        if p.shape[1] >= 3:
            z = p[pi, 2]
            ok = (z <= self.top_z[bi]) & (z >= self.base_z[bi])
        out = np.zeros(len(p), bool)
        out[pi[ok]] = True
        return out

    def covers(self, points_enu: np.ndarray, radius_m: float) -> bool | np.ndarray:
        """Whether a mapped building footprint lies within ``radius_m`` [m] (2D) of the point(s).

        The map's coverage test (outside it, NLOS prediction has nothing to say). ``points_enu``:
        (2,)/(3,) gives a bool, (M, 2|3) gives (M,) bool [m, ENU]. Added walls are not counted.
        """
        p = np.asarray(points_enu, float)
        single = p.ndim == 1
        p = np.atleast_2d(p)
        out = np.zeros(len(p), bool)
        if len(self.footprints_enu):
            pi, _ = self._tree.query(
                shapely.points(p[:, :2]), predicate="dwithin", distance=float(radius_m)
            )
            out[pi] = True
        return bool(out[0]) if single else out

    def walls_within(self, point_enu: np.ndarray, radius_m: float) -> np.ndarray:
        """Indices into ``walls`` of segments within ``radius_m`` [m] (2D) of ``point_enu`` (E, N[, U])."""
        if len(self.walls) == 0:
            return np.zeros(0, np.int64)
        d = _segment_distances(np.asarray(point_enu, float).reshape(1, -1)[:, :2], self.walls)[0]
        return np.flatnonzero(d <= radius_m)

    def distance_to_walls(self, points_enu: np.ndarray, radius_m: float = 30.0) -> np.ndarray:
        """(N,) 2D distance [m] of points (E, N[, U]) to the nearest wall segment (footprint edges
        and added walls); inf where no wall lies within ``radius_m`` [m] of the points' extent."""
        xy = np.atleast_2d(np.asarray(points_enu, float))[:, :2]
        if len(xy) == 0:
            return np.zeros(0)
        idx = self.walls_within(xy.mean(axis=0), radius_m + float(np.ptp(xy, axis=0).max()))
        if len(idx) == 0:
            return np.full(len(xy), np.inf)
        return _segment_distances(xy, self.walls[idx]).min(axis=1)

    # ------------------------------------------------------------------ ray casting
    @property
    def scene(self) -> Any:
        """The Open3D ``RaycastingScene`` (float32 ENU), rebuilt lazily after ``add_wall``."""
        if self._scene is None or self._scene_dirty:
            import open3d as o3d

            scene = o3d.t.geometry.RaycastingScene()
            if len(self.triangles):
                scene.add_triangles(
                    o3d.core.Tensor(np.ascontiguousarray(self.vertices, np.float32)),
                    o3d.core.Tensor(np.ascontiguousarray(self.triangles, np.uint32)),
                )
            self._scene = scene
            self._scene_dirty = False
        return self._scene

    def _cast(self, rx_enu: np.ndarray, directions_enu: np.ndarray) -> tuple[np.ndarray, bool]:
        """Hit distances [m] (inf = no hit), shape (M, N), and whether rx was a single point."""
        import open3d as o3d

        rx = np.asarray(rx_enu, float)
        single = rx.ndim == 1
        rx = rx.reshape(-1, 3)
        d = np.asarray(directions_enu, float)
        if d.ndim == 1:
            d = d.reshape(1, 3)
        d = d / np.linalg.norm(d, axis=-1, keepdims=True)
        m = len(rx)
        if d.ndim == 2:
            n = len(d)
            d = np.broadcast_to(d[None], (m, n, 3))
        else:
            if d.shape[0] != m:
                raise ValueError(f"directions (M, N, 3) must match {m} receivers, got {d.shape}")
            n = d.shape[1]
        rays = np.empty((m, n, 6), np.float32)
        rays[..., :3] = rx[:, None, :]
        rays[..., 3:] = d
        if len(self.triangles) == 0 or m * n == 0:
            return np.full((m, n), np.inf), single
        ans = self.scene.cast_rays(o3d.core.Tensor(rays.reshape(-1, 6)))
        t = ans["t_hit"].numpy().reshape(m, n).astype(float)
        return t, single

    def los_blocked(
        self, rx_enu: np.ndarray, directions_enu: np.ndarray, max_range_m: float = 2000.0
    ) -> np.ndarray:
        """True where the ray from the receiver towards a satellite hits a building within range.

        ``rx_enu``: (M, 3) or (3,) receiver positions [m, ENU]; ``directions_enu``: (N, 3) unit
        vectors towards the satellites (shared by all receivers) or (M, N, 3) per receiver (e.g.
        from ``direction_enu``); normalised here anyway. Returns (M, N) bool, or (N,) for a single
        receiver. All M*N rays go to Open3D in one ``cast_rays`` call. Rays from a receiver inside a
        building hit the inside of its walls/roof and report blocked (see module docstring; check
        such receivers with ``inside``).
        """
        t, single = self._cast(rx_enu, directions_enu)
        out = t <= max_range_m
        return out[0] if single else out

    def ray_ranges(
        self, rx_enu: np.ndarray, directions_enu: np.ndarray, max_range_m: float = 200.0
    ) -> np.ndarray:
        """Distance [m] along each ray to the first building surface; inf where none within range.

        Same shapes as ``los_blocked``. These are the virtual LiDAR ranges for map matching.
        """
        t, single = self._cast(rx_enu, directions_enu)
        t = np.where(t <= max_range_m, t, np.inf)
        return t[0] if single else t

    def sky_mask(
        self,
        rx_enu: np.ndarray,
        elevations_deg: Sequence[float] = tuple(range(5, 90, 10)),
        n_azimuth: int = 36,
    ) -> np.ndarray:
        """Building skyline [rad] per azimuth, from ray casts on an elevation x azimuth grid.

        Azimuths are ``2 pi k / n_azimuth`` from north, clockwise (k = 0..n_azimuth-1). The mask value
        is the highest sampled elevation whose ray is blocked (0 when none is): a lower bound of the
        true skyline, with the resolution of ``elevations_deg``. ``rx_enu`` (3,) gives (n_azimuth,);
        (M, 3) gives (M, n_azimuth).
        """
        el = np.radians(np.asarray(elevations_deg, float))
        blocked, single = self._sky_grid(rx_enu, el, n_azimuth)  # (M, n_el, n_az)
        mask = np.where(blocked, el[None, :, None], 0.0).max(axis=1)
        return mask[0] if single else mask

    def blocked_sky_fraction(
        self,
        rx_enu: np.ndarray,
        elevations_deg: Sequence[float] = tuple(range(5, 90, 10)),
        n_azimuth: int = 36,
    ) -> float | np.ndarray:
        """Solid-angle-weighted fraction [0, 1] of the sampled sky that buildings block.

        A multipath/proximity measure: each grid ray is weighted by cos(elevation) (the solid angle
        of its elevation band). Returns a float for one receiver (3,), (M,) for (M, 3).
        """
        el = np.radians(np.asarray(elevations_deg, float))
        blocked, single = self._sky_grid(rx_enu, el, n_azimuth)
        w = np.cos(el)[None, :, None] * np.ones_like(blocked, float)
        frac = (blocked * w).sum(axis=(1, 2)) / w.sum(axis=(1, 2))
        return float(frac[0]) if single else frac

    def _sky_grid(
        self, rx_enu: np.ndarray, el: np.ndarray, n_azimuth: int
    ) -> tuple[np.ndarray, bool]:
        az = 2.0 * np.pi * np.arange(n_azimuth) / n_azimuth
        e, a = np.meshgrid(el, az, indexing="ij")
        d = np.stack([np.cos(e) * np.sin(a), np.cos(e) * np.cos(a), np.sin(e)], axis=-1).reshape(
            -1, 3
        )
        rx = np.asarray(rx_enu, float)
        t, _ = self._cast(rx.reshape(-1, 3), d)
        return np.isfinite(t).reshape(-1, len(el), n_azimuth), rx.ndim == 1

    # ------------------------------------------------------------------ updates
    def add_wall(
        self,
        p0_enu: np.ndarray,
        p1_enu: np.ndarray,
        bottom_m: float,
        top_m: float,
        thickness_m: float = 0.3,
    ) -> int:
        """Add a wall found later (e.g. by LiDAR plane fitting) as a thin closed box.

        ``p0_enu``, ``p1_enu``: (2,) segment ends (E, N) [m]; ``bottom_m``/``top_m``: ENU z [m];
        ``thickness_m``: box thickness [m], centred on the segment. The segment is appended to
        ``walls``/``wall_heights``; the ray-casting scene is rebuilt on the next query. Returns the
        new wall's index in ``walls``. The wall is not a building: ``len`` and ``inside`` ignore it.
        """
        p0 = np.asarray(p0_enu, float).reshape(-1)[:2]
        p1 = np.asarray(p1_enu, float).reshape(-1)[:2]
        if not top_m > bottom_m:
            raise ValueError(f"add_wall: top_m {top_m} must exceed bottom_m {bottom_m}")
        v, t = _box_mesh(p0, p1, float(bottom_m), float(top_m), float(thickness_m))
        self.triangles = np.concatenate([self.triangles, t + len(self.vertices)])
        self.vertices = np.concatenate([self.vertices, v])
        self.walls = np.concatenate([self.walls, np.stack([p0, p1])[None]])
        self.wall_heights = np.concatenate([self.wall_heights, [[float(bottom_m), float(top_m)]]])
        self._scene_dirty = True
        return len(self.walls) - 1

    # ------------------------------------------------------------------ file loading and cache
    @classmethod
    def from_file(
        cls,
        path: str | Path,
        origin_ecef_m: np.ndarray,
        *,
        height_offset_m: float = 0.0,
        ground_height_m: float | None = None,
        crop_radius_m: float | None = 1000.0,
        cache_dir: Path | None = None,
        use_cache: bool = True,
        **reader_kw: Any,
    ) -> BuildingMap:
        """Read a building file (KML, GPKG, ...) with ``readers.read_buildings`` and build the map.

        The cropped mesh, footprints and walls are cached as an ``.npz`` (no pickle) under
        ``cache_dir`` (default ``default_cache_dir()``), keyed by a SHA-256 of the file bytes, the
        origin (mm), the height offset, ground height, crop radius and reader keywords.
        ``use_cache=False`` neither reads nor writes the cache. Attribute ``loaded_from_cache``
        tells which path was taken.
        """
        path = Path(path)
        cache_file: Path | None = None
        if use_cache:
            cache_dir = default_cache_dir() if cache_dir is None else Path(cache_dir)
            key = _cache_key(
                path, origin_ecef_m, height_offset_m, ground_height_m, crop_radius_m, reader_kw
            )
            cache_file = cache_dir / f"{path.stem}-{key[:24]}.npz"
            if cache_file.is_file():
                try:
                    m = cls._load_npz(cache_file, origin_ecef_m)
                    m.loaded_from_cache = True
                    return m
                except (OSError, ValueError, KeyError):
                    pass  # corrupt or stale cache: rebuild
        from urbannav_gtsam.maps.readers import (
            read_buildings,  # looked up at call time (tests substitute it)
        )

        buildings = read_buildings(path, **reader_kw)
        m = cls(
            buildings,
            origin_ecef_m,
            height_offset_m=height_offset_m,
            ground_height_m=ground_height_m,
            crop_radius_m=crop_radius_m,
        )
        m.loaded_from_cache = False
        if cache_file is not None:
            # A read-only cache location: caching is best-effort.
            with contextlib.suppress(OSError):
                m._save_npz(cache_file)
        return m

    def _save_npz(self, file: Path) -> None:
        """Write footprints, heights, names, mesh and walls to ``file`` (atomic rename)."""
        coords: list[np.ndarray] = []
        ring_len: list[int] = []
        ring_count: list[int] = []
        for poly in self.footprints_enu:
            rings = [poly.exterior, *poly.interiors]
            ring_count.append(len(rings))
            for r in rings:
                c = np.asarray(r.coords, float)[:, :2]
                coords.append(c)
                ring_len.append(len(c))
        file.parent.mkdir(parents=True, exist_ok=True)
        tmp = file.with_name(file.name + f".{os.getpid()}.{time.time_ns()}.tmp.npz")
        np.savez(
            tmp,
            version=np.int64(_CACHE_VERSION),
            origin_ecef_m=self.origin_ecef_m,
            meta=np.array(
                [
                    self.height_offset_m,
                    self.ground_height_m,
                    np.nan if self.crop_radius_m is None else self.crop_radius_m,
                    float(self.n_skipped),
                ]
            ),
            coords=np.concatenate(coords) if coords else np.zeros((0, 2)),
            ring_len=np.asarray(ring_len, np.int64),
            ring_count=np.asarray(ring_count, np.int64),
            top_z=self.top_z,
            base_z=self.base_z,
            names=self.names,
            vertices=self.vertices,
            triangles=self.triangles,
            walls=self.walls,
            wall_heights=self.wall_heights,
        )
        os.replace(tmp, file)

    @classmethod
    def _load_npz(cls, file: Path, origin_ecef_m: np.ndarray) -> BuildingMap:
        with np.load(file, allow_pickle=False) as z:
            if int(z["version"]) != _CACHE_VERSION:
                raise ValueError("cache version mismatch")
            if not np.allclose(
                z["origin_ecef_m"], np.asarray(origin_ecef_m, float).reshape(3), atol=1e-3, rtol=0.0
            ):
                raise ValueError("cache origin mismatch")
            m = cls.__new__(cls)
            m._init_frame(z["origin_ecef_m"])
            off, ground, radius, skipped = (float(x) for x in z["meta"])
            m.height_offset_m, m.ground_height_m = off, ground
            m.crop_radius_m = None if np.isnan(radius) else radius
            m.n_skipped = int(skipped)
            coords, ring_len, ring_count = z["coords"], z["ring_len"], z["ring_count"]
            starts = np.concatenate([[0], np.cumsum(ring_len)])
            polys: list[Polygon] = []
            r = 0
            for cnt in ring_count:
                rings = [coords[starts[i] : starts[i + 1]] for i in range(r, r + int(cnt))]
                polys.append(Polygon(rings[0], rings[1:]))
                r += int(cnt)
            m._set_footprints(polys, z["top_z"], z["base_z"], list(z["names"]))
            m.vertices = np.array(z["vertices"], float)
            m.triangles = np.array(z["triangles"], np.int64)
            m.walls = np.array(z["walls"], float)
            m.wall_heights = np.array(z["wall_heights"], float)
            m.n_footprint_walls = len(
                m.walls
            )  # the cache is written before any add_wall (from_file)
        return m


def _cache_key(
    path: Path,
    origin_ecef_m: np.ndarray,
    height_offset_m: float,
    ground_height_m: float | None,
    crop_radius_m: float | None,
    reader_kw: dict[str, Any],
) -> str:
    """SHA-256 hex of the file bytes and every parameter that changes the built map."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    params = {
        "v": _CACHE_VERSION,
        "origin_mm": [round(float(x) * 1000.0) for x in np.asarray(origin_ecef_m).reshape(3)],
        "offset": float(height_offset_m),
        "ground": None if ground_height_m is None else float(ground_height_m),
        "radius": None if crop_radius_m is None else float(crop_radius_m),
        "reader": {k: repr(v) for k, v in sorted(reader_kw.items())},
    }
    h.update(json.dumps(params, sort_keys=True).encode())
    return h.hexdigest()

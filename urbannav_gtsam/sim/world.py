"""The simulated world: what really stands in the city, which the building map only approximates.

The simulator's sensors see a *world* derived from the building map (the file the estimator
reads); the world is never handed to the estimator. With ``MapErrorSettings(mode="realistic")``
(the default) the world differs from the map the way real maps differ from real cities:

* every map building's footprint is shifted (``shift_m``: a magnitude drawn uniformly in the
  range, a uniform direction) and rotated about its centroid (``rotation_sigma_deg``, Gaussian),
  and its roof height is off (``roof_sigma_m``, Gaussian; a raised structure's underside stays);
* ``demolished_share`` of the map buildings are absent from the world (raised structures, such
  as the procedural city's deck, and the buildings that carry them are kept: a deck does not
  float, and removing one would change what the scenario is);
* ``new_building_share`` of the world buildings are missing from the map: blocks of 12-30 m
  sides, aligned with their nearest map building, heights between the map's 10th and 90th
  percentiles, placed in open ground at least ``new_building_clearance_m`` from the path;
* street clutter that no map has, placed beside the path (``*_per_km`` of path, Poisson counts):
  double-decker buses (11 x 2.5 x 4.4 m) and cars (4.5 x 1.8 x 1.5 m) 2.8-4.0 m to either side
  of the path (the next lane or the kerb), only where a map building is within 40 m (a street);
  trees (a 0.4 m trunk under an octagonal canopy, 6-12 m tall) and poles (0.3 m, 6-10 m)
  4.5-8 m to either side;
* moving traffic: ``moving_share`` of the buses and cars drive (:class:`MovingVehicle`). Each
  drives its lane (the lateral offset a parked one gets, on its side of the path) in either
  direction, at a constant speed along the path's arc length drawn in ``car_speed_mps`` /
  ``bus_speed_mps``. Its route is the stretch of that lane around its start (at most
  ``moving_route_max_m``, at least ``moving_route_min_m``) where it stays on the street and
  clear of buildings, earlier clutter and the path (the same rules as a parked one, checked
  every 1 m); the whole stretch is kept free of later clutter. At the stretch's end (a corner,
  a parked vehicle, the end of the path, or the length cap) it WRAPS: it leaves and re-enters
  at the other end, as the next vehicle of a stream would. Parked vehicles stay static.

Vehicles block and reflect GNSS (they are in the GNSS world; a moving one where it is at the
epoch, see :mod:`urbannav_gtsam.sim.gnss`); LiDAR sees every object (a moving vehicle where it is
at the scan's time); trees and poles are in the LiDAR world only (foliage attenuation and thin-pole diffraction are not modelled). Nothing is placed
inside another object or a building, and nothing comes within ``clutter_clearance_m`` of a path
sample lower than its top + 2 m (a car's own lane stays free; a UAV above the clutter is not
constrained); a perturbed building that would come closer to the path than the map's building
(or than 2 m) keeps the map's footprint. Every draw comes from the generator handed in, so the
world is deterministic in the seed.

Frames: local ENU at the scenario origin [m]; heights of :class:`Building` records relative to
the map's ground height (``relative=True``) unless they kept a map building's own sense.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import shapely
from pydantic import BaseModel, ConfigDict, Field, model_validator
from shapely import affinity
from shapely.geometry import Polygon

from urbannav_gtsam.geodesy import LocalFrame, ecef_to_lla, lla_to_ecef
from urbannav_gtsam.maps.building import Building

#: Clutter kinds, the GNSS-visible ones, and their sizes (length x width x height [m]).
BUS_SIZE_M = (11.0, 2.5, 4.4)
CAR_SIZE_M = (4.5, 1.8, 1.5)
VEHICLES = ("bus", "car")
CLUTTER_KINDS = ("bus", "car", "tree", "pole")
_STREET_RADIUS_M = 40.0  # vehicles only where a map building is this near (a street)
_PATH_MARGIN_M = 2.0  # path samples lower than an object's top + this are kept clear


class MapErrorSettings(BaseModel):
    """How the simulated world differs from the building map (module docstring; units in names).

    ``mode="none"``: the world is the map (no clutter): the perfect-map simulation of old."""

    model_config = ConfigDict(extra="forbid")
    mode: Literal["realistic", "none"] = "realistic"
    shift_m: tuple[float, float] = Field(
        (0.5, 1.0), description="footprint shift magnitude range per building [m]"
    )
    rotation_sigma_deg: float = Field(1.0, ge=0, description="footprint rotation 1-sigma [deg]")
    roof_sigma_m: float = Field(2.5, ge=0, description="roof height error 1-sigma [m]")
    demolished_share: float = Field(
        0.03, ge=0, lt=1, description="share of map buildings absent from the world"
    )
    new_building_share: float = Field(
        0.05, ge=0, lt=1, description="share of world buildings missing from the map"
    )
    new_building_clearance_m: float = Field(
        8.0, ge=0, description="new buildings stay this far from the path [m]"
    )
    buses_per_km: float = Field(6.0, ge=0, description="double-decker buses per km of path")
    cars_per_km: float = Field(40.0, ge=0, description="parked and moving cars per km of path")
    trees_per_km: float = Field(25.0, ge=0, description="street trees per km of path")
    poles_per_km: float = Field(25.0, ge=0, description="lamp and sign poles per km of path")
    clutter_clearance_m: float = Field(
        1.5, ge=0, description="clutter keeps this far from low path samples (a car's lane) [m]"
    )
    moving_share: float = Field(
        0.25, ge=0, le=1, description="share of the buses and cars that drive (the rest park)"
    )
    car_speed_mps: tuple[float, float] = Field(
        (3.0, 15.0), description="range of a moving car's constant speed [m/s]"
    )
    bus_speed_mps: tuple[float, float] = Field(
        (3.0, 10.0), description="range of a moving bus's constant speed [m/s]"
    )
    moving_route_max_m: float = Field(
        100.0, gt=0, description="a moving vehicle's route spans at most this much path [m]"
    )
    moving_route_min_m: float = Field(
        30.0, ge=0, description="a moving vehicle needs a clear route at least this long [m]"
    )

    @model_validator(mode="before")
    @classmethod
    def _mode_only(cls, data):
        """``map_error: none`` (a bare mode, as on the command line) is the settings of that mode."""
        return {"mode": data} if isinstance(data, str) else data

    @model_validator(mode="after")
    def _shift_ordered(self) -> MapErrorSettings:
        lo, hi = self.shift_m
        if not 0.0 <= lo <= hi:
            raise ValueError(f"shift_m {self.shift_m}: need 0 <= low <= high [m]")
        for name in ("car_speed_mps", "bus_speed_mps"):
            lo, hi = getattr(self, name)
            if not 0.0 < lo <= hi:
                raise ValueError(f"{name} {(lo, hi)}: need 0 < low <= high [m/s]")
        if self.moving_route_min_m > self.moving_route_max_m:
            raise ValueError("moving_route_min_m must not exceed moving_route_max_m [m]")
        return self


@dataclass
class WorldSummary:
    """What :func:`build_world` changed (written to ``world/world.json`` and ``scenario.json``)."""

    map_buildings: int
    world_buildings: int
    moved: int
    kept_exact_for_path: list[str] = field(default_factory=list)
    demolished: list[str] = field(default_factory=list)
    new: list[str] = field(default_factory=list)
    clutter: dict[str, int] = field(default_factory=dict)
    moving: dict = field(default_factory=dict)
    shift_m_mean: float = 0.0
    rotation_deg_rms: float = 0.0
    roof_error_m_rms: float = 0.0

    def to_dict(self) -> dict:
        return {
            "map_buildings": self.map_buildings,
            "world_buildings": self.world_buildings,
            "moved": self.moved,
            "kept_exact_for_path": self.kept_exact_for_path,
            "demolished": self.demolished,
            "new": self.new,
            "clutter": self.clutter,
            "moving": self.moving,
            "shift_m_mean": round(self.shift_m_mean, 3),
            "rotation_deg_rms": round(self.rotation_deg_rms, 3),
            "roof_error_m_rms": round(self.roof_error_m_rms, 3),
        }


_EARTH_RADIUS_M = 6_371_000.0


@dataclass
class MovingBoxes:
    """Moving vehicles at one instant, as upright boxes in local ENU [m] (K boxes).

    ``centre_xy_m`` (K,2) footprint centres (E, N) [m]; ``heading_xy`` (K,2) unit vectors of the
    long axis (the direction of travel); ``half_size_m`` (K,2) half length and half width [m];
    ``z_m`` (K,2) ENU z of the bottom (1 m below the ground, as a parked vehicle's mesh reaches
    below it) and of the roof [m]; ``velocity_enu_mps`` (K,3) [m/s]; ``names`` (K,)."""

    centre_xy_m: np.ndarray
    heading_xy: np.ndarray
    half_size_m: np.ndarray
    z_m: np.ndarray
    velocity_enu_mps: np.ndarray
    names: list[str]

    def __len__(self) -> int:
        return len(self.names)

    def select(self, keep: np.ndarray) -> MovingBoxes:
        """The boxes where the boolean mask ``keep`` (K,) is True."""
        k = np.asarray(keep, bool)
        return MovingBoxes(
            self.centre_xy_m[k],
            self.heading_xy[k],
            self.half_size_m[k],
            self.z_m[k],
            self.velocity_enu_mps[k],
            [n for n, f in zip(self.names, k) if f],
        )

    def corners_xy(self) -> np.ndarray:
        """(K,4,2) footprint corners [m ENU], counter-clockwise."""
        u = self.heading_xy * self.half_size_m[:, :1]
        v = (
            np.column_stack([-self.heading_xy[:, 1], self.heading_xy[:, 0]])
            * self.half_size_m[:, 1:]
        )
        c = self.centre_xy_m
        return np.stack([c - u - v, c + u - v, c + u + v, c - u + v], axis=1)

    def mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """Closed box meshes: vertices (8K,3) [m ENU] and triangles (12K,3) (Open3D, float32-safe)."""
        k = len(self)
        cxy = self.corners_xy()
        bottom = np.concatenate([cxy, np.repeat(self.z_m[:, None, :1], 4, 1)], axis=2)
        top = np.concatenate([cxy, np.repeat(self.z_m[:, None, 1:], 4, 1)], axis=2)
        verts = np.concatenate([bottom, top], axis=1).reshape(-1, 3)
        t = [[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7]]
        for i in range(4):
            j = (i + 1) % 4
            t += [[i, j, 4 + j], [i, 4 + j, 4 + i]]
        tris = (np.asarray(t, np.int64)[None] + 8 * np.arange(k)[:, None, None]).reshape(-1, 3)
        return verts, tris

    def walls(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The 4K side faces: segments (4K,2,2) [m ENU], (bottom, top) z (4K,2) [m] and the
        velocity (4K,3) [m/s] of the box each belongs to."""
        cxy = self.corners_xy()
        seg = np.stack([cxy, np.roll(cxy, -1, axis=1)], axis=2).reshape(-1, 2, 2)
        return seg, np.repeat(self.z_m, 4, axis=0), np.repeat(self.velocity_enu_mps, 4, axis=0)

    def ray_hits(self, origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """Distance [m] along each unit ray (N,3) from ``origins`` (N,3) (or (3,)) to the first box
        it meets (inf: none; a ray starting inside a box hits its inside). Slab method, float64."""
        d = np.asarray(dirs, float).reshape(-1, 3)
        o = np.broadcast_to(np.asarray(origins, float), d.shape)
        out = np.full(len(d), np.inf)
        if len(self) == 0 or len(d) == 0:
            return out
        u = self.heading_xy  # (K,2)
        v = np.column_stack([-u[:, 1], u[:, 0]])
        rel = o[:, None, :2] - self.centre_xy_m[None]  # (N,K,2)
        lo_ = np.stack(
            [
                np.einsum("nkj,kj->nk", rel, u),
                np.einsum("nkj,kj->nk", rel, v),
                np.repeat(o[:, 2:3], len(self), 1),
            ],
            axis=-1,
        )  # ray origins in the box frames (N,K,3)
        ld = np.stack([d[:, :2] @ u.T, d[:, :2] @ v.T, np.repeat(d[:, 2:3], len(self), 1)], axis=-1)
        half = np.concatenate([self.half_size_m, np.zeros((len(self), 1))], axis=1)
        lo_b = -half
        hi_b = half.copy()
        lo_b[:, 2], hi_b[:, 2] = self.z_m[:, 0], self.z_m[:, 1]
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (lo_b[None] - lo_) / ld
            t2 = (hi_b[None] - lo_) / ld
        par = ld == 0.0  # parallel to a slab: inside it or never
        inside = (lo_ >= lo_b[None]) & (lo_ <= hi_b[None])
        tmin = np.where(par, np.where(inside, -np.inf, np.inf), np.minimum(t1, t2))
        tmax = np.where(par, np.where(inside, np.inf, -np.inf), np.maximum(t1, t2))
        tn, tf = tmin.max(axis=-1), tmax.min(axis=-1)
        hit = (tn <= tf) & (tf >= 0.0)
        t = np.where(tn >= 0.0, tn, tf)
        t = np.where(hit, t, np.inf)
        return t.min(axis=1)


@dataclass
class MovingVehicle:
    """A bus or car that drives its lane beside the path (module docstring), in local ENU [m].

    ``route_xy_m`` (M,2): its footprint centre at every metre of its route [m ENU];
    ``route_tangent`` (M,2): the unit direction of increasing path arc length there;
    ``route_ground_z_m`` (M,): the ENU z of the ground under it [m] (Earth curvature included);
    ``route_path_s_m`` (M,): the path's arc length [m] each route sample sits beside.
    It moves at ``speed_mps`` [m/s] in ``direction`` (+1: with the path's arc length, -1:
    against), starting ``start_m`` [m] along its route at t = 0 (times in seconds from the
    scenario's start), and wraps from the route's end to its start (module docstring)."""

    name: str
    kind: str
    size_m: tuple[float, float, float]
    speed_mps: float
    direction: int
    start_m: float
    route_xy_m: np.ndarray
    route_tangent: np.ndarray
    route_ground_z_m: np.ndarray
    route_path_s_m: np.ndarray

    @property
    def route_length_m(self) -> float:
        return float(len(self.route_xy_m) - 1)

    def _along(self, t_s: np.ndarray) -> np.ndarray:
        span = self.route_length_m
        u = self.start_m + self.direction * self.speed_mps * np.asarray(t_s, float)
        return np.mod(u, span) if span > 0 else np.zeros_like(u)

    def pose_at(self, t_s: float | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """At times ``t_s`` [s]: footprint centre (…,2) [m ENU], unit heading (…,2) (the
        direction of travel) and ground z (…) [m]."""
        u = self._along(t_s)
        i = np.clip(np.floor(u).astype(int), 0, max(len(self.route_xy_m) - 2, 0))
        f = (u - i)[..., None]
        j = np.minimum(i + 1, len(self.route_xy_m) - 1)
        xy = (1.0 - f) * self.route_xy_m[i] + f * self.route_xy_m[j]
        tan = (1.0 - f) * self.route_tangent[i] + f * self.route_tangent[j]
        tan = self.direction * tan / np.linalg.norm(tan, axis=-1, keepdims=True)
        z = (1.0 - f[..., 0]) * self.route_ground_z_m[i] + f[..., 0] * self.route_ground_z_m[j]
        return xy, tan, z

    def footprint_at(self, t_s: float) -> Polygon:
        """The footprint polygon (E, N) [m ENU] at time ``t_s`` [s]."""
        xy, tan, _ = self.pose_at(float(t_s))
        return _rect(xy, tan, self.size_m[0], self.size_m[1])


class MovingFleet:
    """Moving vehicles stacked for fast look-ups: :meth:`at` gives all of them at one time as
    :class:`MovingBoxes` (the same poses as :meth:`MovingVehicle.pose_at`, vectorised)."""

    def __init__(self, vehicles: list[MovingVehicle]) -> None:
        self.vehicles = list(vehicles)
        k = len(self.vehicles)
        m = max((len(v.route_xy_m) for v in self.vehicles), default=1)
        self._xy = np.zeros((k, m, 2))
        self._tan = np.tile([1.0, 0.0], (k, m, 1))
        self._z = np.zeros((k, m))
        for i, v in enumerate(self.vehicles):
            n = len(v.route_xy_m)
            self._xy[i, :n], self._tan[i, :n], self._z[i, :n] = (
                v.route_xy_m,
                v.route_tangent,
                v.route_ground_z_m,
            )
        self._len = np.array([v.route_length_m for v in self.vehicles])
        self._start = np.array([v.start_m for v in self.vehicles])
        self._dir = np.array([v.direction for v in self.vehicles], float)
        self._speed = np.array([v.speed_mps for v in self.vehicles])
        size = np.array([v.size_m for v in self.vehicles], float).reshape(k, 3)
        self._half = 0.5 * size[:, :2]
        self._height = size[:, 2]
        self._names = [v.name for v in self.vehicles]

    def __len__(self) -> int:
        return len(self.vehicles)

    def at(self, t_s: float) -> MovingBoxes:
        """Every vehicle at time ``t_s`` [s from the scenario start] as boxes (ENU [m])."""
        k = len(self)
        if k == 0:
            z2, z3 = np.zeros((0, 2)), np.zeros((0, 3))
            return MovingBoxes(z2, z2, z2, z2, z3, [])
        u = self._start + self._dir * self._speed * float(t_s)
        u = np.where(self._len > 0, np.mod(u, np.where(self._len > 0, self._len, 1.0)), 0.0)
        i = np.clip(np.floor(u).astype(int), 0, np.maximum(self._len.astype(int) - 1, 0))
        j = np.minimum(i + 1, self._len.astype(int))
        f = (u - i)[:, None]
        r = np.arange(k)
        xy = (1.0 - f) * self._xy[r, i] + f * self._xy[r, j]
        tan = (1.0 - f) * self._tan[r, i] + f * self._tan[r, j]
        tan = self._dir[:, None] * tan / np.linalg.norm(tan, axis=1, keepdims=True)
        g = (1.0 - f[:, 0]) * self._z[r, i] + f[:, 0] * self._z[r, j]
        vel = np.column_stack([tan * self._speed[:, None], np.zeros(k)])
        return MovingBoxes(
            xy, tan, self._half, np.column_stack([g - 1.0, g + self._height]), vel, self._names
        )


def moving_boxes_at(vehicles: list[MovingVehicle], t_s: float) -> MovingBoxes:
    """Every vehicle of ``vehicles`` at time ``t_s`` [s from the scenario start] as boxes (for
    many times, build one :class:`MovingFleet`)."""
    return MovingFleet(vehicles).at(t_s)


@dataclass
class World:
    """The world's records: ``structures`` (buildings, GNSS and LiDAR), ``vehicles`` (parked:
    GNSS and LiDAR), ``street_furniture`` (trees and poles: LiDAR only) and ``moving`` (the
    vehicles that drive: GNSS and LiDAR at each epoch's and scan's time), plus the summary."""

    structures: list[Building]
    vehicles: list[Building]
    street_furniture: list[Building]
    summary: WorldSummary
    moving: list[MovingVehicle] = field(default_factory=list)

    def moving_at(self, t_s: float) -> MovingBoxes:
        """The moving vehicles at time ``t_s`` [s from the scenario start] (boxes, ENU [m])."""
        return MovingFleet(self.moving).at(t_s)

    @property
    def gnss_buildings(self) -> list[Building]:
        return self.structures + self.vehicles

    @property
    def lidar_buildings(self) -> list[Building]:
        return self.structures + self.vehicles + self.street_furniture


class _Geo:
    """ENU (E, N) <-> lon/lat [deg] polygons, vertices at the ground height (the map's convention:
    lon/lat at the ground height to ECEF to ENU, keep E, N)."""

    def __init__(self, frame: LocalFrame, ground_h: float) -> None:
        self.frame, self.ground_h = frame, ground_h

    def _ring_to_enu(self, coords) -> np.ndarray:
        ll = np.asarray(coords, float)[:, :2]
        h = np.full(len(ll), self.ground_h)
        return self.frame.to_enu(lla_to_ecef(np.radians(ll[:, 1]), np.radians(ll[:, 0]), h))[:, :2]

    def _ring_to_lonlat(self, coords) -> list[tuple[float, float]]:
        xy = np.asarray(coords, float)[:, :2]
        h = np.full(len(xy), self.ground_h)
        z = np.zeros(len(xy))
        for _ in range(3):  # the ENU z of the ground height under each vertex (curvature)
            lla = ecef_to_lla(self.frame.to_ecef(np.column_stack([xy, z])))
            z = self.frame.to_enu(lla_to_ecef(lla[:, 0], lla[:, 1], h))[:, 2]
        lla = ecef_to_lla(self.frame.to_ecef(np.column_stack([xy, z])))
        return [(math.degrees(lo), math.degrees(la)) for la, lo in lla[:, :2]]

    def to_enu(self, poly_lonlat: Polygon) -> Polygon:
        if poly_lonlat.is_empty or not isinstance(poly_lonlat, Polygon):
            return Polygon()
        return Polygon(
            self._ring_to_enu(poly_lonlat.exterior.coords),
            [self._ring_to_enu(r.coords) for r in poly_lonlat.interiors],
        )

    def to_lonlat(self, poly_enu: Polygon) -> Polygon:
        return Polygon(
            self._ring_to_lonlat(poly_enu.exterior.coords),
            [self._ring_to_lonlat(r.coords) for r in poly_enu.interiors],
        )


class _PathClearance:
    """Horizontal distances from objects to the path segments lower than a given height."""

    def __init__(self, pos_enu_m: np.ndarray, ground_z_m: np.ndarray) -> None:
        p = np.asarray(pos_enu_m, float)
        self.xy = p[:, :2]
        # height of each segment above the ground under it [m]; its lowest end counts
        rel = p[:, 2] - ground_z_m
        self.seg_low = np.minimum(rel[:-1], rel[1:])
        self.seg_high = np.maximum(rel[:-1], rel[1:])
        self.segs = shapely.linestrings(np.stack([self.xy[:-1], self.xy[1:]], axis=1))
        self.tree = shapely.STRtree(self.segs)
        self.line = shapely.LineString(self.xy) if len(self.xy) > 1 else None

    def distance(self, poly: Polygon, base_rel_m: float, top_rel_m: float, radius_m: float):
        """Distance [m] (capped at ``radius_m``) of ``poly`` to the path segments whose height
        range meets [base - margin, top + margin] (heights above the ground [m])."""
        idx = self.tree.query(poly, predicate="dwithin", distance=radius_m)
        if len(idx) == 0:
            return radius_m
        keep = idx[
            (self.seg_low[idx] < top_rel_m + _PATH_MARGIN_M)
            & (self.seg_high[idx] > base_rel_m - _PATH_MARGIN_M)
        ]
        if len(keep) == 0:
            return radius_m
        return float(min(radius_m, shapely.distance(poly, self.segs[keep]).min()))

    def point_at(self, s_m: float) -> tuple[np.ndarray, np.ndarray]:
        """(E, N) point [m] at arc length ``s_m`` along the path and the unit tangent there."""
        pt = self.line.interpolate(s_m)
        ahead = self.line.interpolate(min(s_m + 1.0, self.line.length))
        behind = self.line.interpolate(max(s_m - 1.0, 0.0))
        t = np.array([ahead.x - behind.x, ahead.y - behind.y])
        n = float(np.hypot(*t))
        return np.array([pt.x, pt.y]), (t / n if n > 1e-9 else np.array([1.0, 0.0]))


def _rect(centre: np.ndarray, tangent: np.ndarray, length: float, width: float) -> Polygon:
    u = tangent * (0.5 * length)
    v = np.array([-tangent[1], tangent[0]]) * (0.5 * width)
    c = centre
    return Polygon([c - u - v, c + u - v, c + u + v, c - u + v])


def _octagon(centre: np.ndarray, radius: float) -> Polygon:
    a = np.arange(8) * (math.pi / 4.0) + math.pi / 8.0
    return Polygon(
        np.column_stack([centre[0] + radius * np.cos(a), centre[1] + radius * np.sin(a)])
    )


def _orientation_deg(poly: Polygon) -> float:
    """Direction [deg] of the long side of a footprint's minimum rotated rectangle."""
    rect = np.asarray(poly.minimum_rotated_rectangle.exterior.coords)[:3]
    e1, e2 = rect[1] - rect[0], rect[2] - rect[1]
    e = e1 if np.hypot(*e1) >= np.hypot(*e2) else e2
    return math.degrees(math.atan2(e[1], e[0]))


def build_world(
    buildings: list[Building],
    bmap,
    pos_enu_m: np.ndarray,
    road_z_m: np.ndarray | None,
    cfg: MapErrorSettings,
    rng: np.random.Generator,
) -> World:
    """The world of the map ``buildings`` (the records the map ``bmap`` was built from) along a
    path ``pos_enu_m`` (N,3) [m ENU] (module docstring). ``road_z_m`` (N,): the ENU z of the
    ground under each path sample (a car's road), or None (flat ground at z = 0)."""
    ground_h = float(bmap.ground_height_m)
    geo = _Geo(bmap.frame, ground_h)
    pos = np.asarray(pos_enu_m, float)
    ground_z = np.zeros(len(pos)) if road_z_m is None else np.asarray(road_z_m, float)
    clear = _PathClearance(pos, ground_z)
    summary = WorldSummary(map_buildings=len(buildings), world_buildings=0, moved=0)
    if cfg.mode == "none":
        summary.world_buildings = len(buildings)
        return World(list(buildings), [], [], summary)

    # the map buildings as they stand (heights above the ground for the path clearances)
    enu = [geo.to_enu(b.footprint_lonlat) for b in buildings]
    tops = np.array([_rel_height(bmap, b.top_m, b.relative, ground_h) for b in buildings])
    bases = np.array(
        [
            -50.0 if b.base_m is None else _rel_height(bmap, b.base_m, b.relative, ground_h)
            for b in buildings
        ]
    )
    n = len(buildings)
    # every draw happens whatever is kept, so one change does not reshuffle the rest
    mag = rng.uniform(cfg.shift_m[0], cfg.shift_m[1], n)
    ang = rng.uniform(0.0, 2.0 * math.pi, n)
    rot = rng.normal(0.0, cfg.rotation_sigma_deg, n)
    droof = rng.normal(0.0, cfg.roof_sigma_m, n)
    raised = bases > 0.0
    n_demolish = round(cfg.demolished_share * n)
    # a raised structure (a deck) and the buildings that carry it (touching its footprint) stay
    decks = [enu[i] for i in np.flatnonzero(raised) if not enu[i].is_empty]
    carries = np.array([any(p.distance(d) < 1.0 for d in decks) for p in enu], bool)
    candidates = np.flatnonzero(~raised & ~carries)
    demolish = set(
        rng.choice(candidates, size=min(n_demolish, len(candidates)), replace=False).tolist()
        if n_demolish and len(candidates)
        else []
    )
    structures: list[Building] = []
    shifts, rots, roofs = [], [], []
    for i, b in enumerate(buildings):
        if i in demolish:
            summary.demolished.append(b.name or b.source)
            continue
        poly = enu[i]
        if poly.is_empty:
            structures.append(b)
            continue
        c = poly.centroid
        moved = affinity.rotate(poly, float(rot[i]), origin=c)
        moved = affinity.translate(moved, mag[i] * math.cos(ang[i]), mag[i] * math.sin(ang[i]))
        top_rel = max(tops[i] + droof[i], max(bases[i], 0.0) + 2.0, 3.0)
        d_map = clear.distance(poly, bases[i], max(tops[i], top_rel), 10.0)
        d_world = clear.distance(moved, bases[i], max(tops[i], top_rel), 10.0)
        if d_world < min(d_map, 2.0):
            summary.kept_exact_for_path.append(b.name or b.source)
            moved = poly
        else:
            shifts.append(mag[i])
            rots.append(rot[i])
            summary.moved += 1
        roofs.append(top_rel - tops[i])
        top_m = b.top_m + (top_rel - tops[i])
        structures.append(
            Building(geo.to_lonlat(moved), top_m, b.relative, b.base_m, b.name, b.source)
        )
    world_polys = [geo.to_enu(s.footprint_lonlat) for s in structures]

    # new buildings in open ground
    n_new = round(cfg.new_building_share / (1.0 - cfg.new_building_share) * len(structures))
    lo, hi = bmap.bounds_enu[0, :2] - 30.0, bmap.bounds_enu[1, :2] + 30.0
    h_lo, h_hi = (
        np.percentile(tops[~raised], [10, 90]) if np.any(~raised) else np.array([10.0, 30.0])
    )
    tree = shapely.STRtree(world_polys) if world_polys else None
    added: list[Polygon] = []
    for _ in range(300 if n_new else 0):
        if len(added) >= n_new:
            break
        centre = rng.uniform(lo, hi)
        width, length = rng.uniform(12.0, 30.0, 2)
        h = float(np.round(rng.uniform(h_lo, h_hi), 1))
        near = tree.nearest(shapely.Point(centre)) if tree is not None else None
        heading = _orientation_deg(world_polys[near]) if near is not None else 0.0
        cand = affinity.rotate(
            _rect(centre, np.array([1.0, 0.0]), length, width), heading, origin="centroid"
        )
        if tree is not None and len(tree.query(cand, predicate="dwithin", distance=4.0)):
            continue
        if any(cand.distance(a) < 4.0 for a in added):
            continue
        if clear.distance(cand, -50.0, h, cfg.new_building_clearance_m) < (
            cfg.new_building_clearance_m
        ):
            continue
        added.append(cand)
        name = f"new_{len(added) - 1}"
        summary.new.append(name)
        structures.append(Building(geo.to_lonlat(cand), h, True, None, name, "world"))
    world_polys += added
    summary.world_buildings = len(structures)
    summary.shift_m_mean = float(np.mean(shifts)) if shifts else 0.0
    summary.rotation_deg_rms = float(np.sqrt(np.mean(np.square(rots)))) if rots else 0.0
    summary.roof_error_m_rms = float(np.sqrt(np.mean(np.square(roofs)))) if roofs else 0.0

    vehicles, furniture, moving, summary.clutter = _clutter(
        cfg, rng, clear, pos, ground_z, world_polys, enu, geo
    )
    summary.moving = {
        kind: {
            "count": len(sel),
            "speeds_mps": [round(v.speed_mps, 2) for v in sel],
            "route_m": [round(v.route_length_m, 1) for v in sel],
        }
        for kind in VEHICLES
        for sel in [[v for v in moving if v.kind == kind]]
    }
    return World(structures, vehicles, furniture, summary, moving)


def _rel_height(bmap, value: float, relative: bool, ground_h: float) -> float:
    """A building record's height as metres above the ground."""
    return float(value) if relative else float(value) + bmap.height_offset_m - ground_h


def _clutter(cfg, rng, clear, pos, ground_z, world_polys, map_polys, geo):
    """Vehicles, street furniture and the count of each kind, beside the path (module docstring)."""
    counts = dict.fromkeys(CLUTTER_KINDS, 0)
    if clear.line is None or clear.line.length < 1.0:
        return [], [], counts
    length_km = clear.line.length / 1000.0
    map_tree = shapely.STRtree([p for p in map_polys if not p.is_empty]) if map_polys else None
    obstacles = shapely.STRtree(world_polys) if world_polys else None
    placed: list[Polygon] = []
    vehicles: list[Building] = []
    furniture: list[Building] = []
    from scipy.spatial import cKDTree

    xy_tree = cKDTree(pos[:, :2])
    specs = (
        ("bus", cfg.buses_per_km, (2.8, 4.0)),
        ("car", cfg.cars_per_km, (2.8, 4.0)),
        ("tree", cfg.trees_per_km, (4.5, 8.0)),
        ("pole", cfg.poles_per_km, (4.5, 8.0)),
    )
    moving: list[MovingVehicle] = []
    for kind, per_km, (off_lo, off_hi) in specs:
        want = int(rng.poisson(per_km * length_km)) if per_km > 0 else 0
        got = 0
        for _ in range(8 * want):  # (moving routes take room: more tries than 4 x)
            if got >= want:
                break
            s = float(rng.uniform(0.0, clear.line.length))
            side = 1.0 if rng.uniform() < 0.5 else -1.0
            off = float(rng.uniform(off_lo, off_hi))
            drives, speed, direction = False, 0.0, 1
            if kind in VEHICLES and cfg.moving_share > 0.0:  # no draws: the static world of old
                drives = bool(rng.uniform() < cfg.moving_share)
                lo_v, hi_v = cfg.bus_speed_mps if kind == "bus" else cfg.car_speed_mps
                speed = float(rng.uniform(lo_v, hi_v))
                direction = 1 if rng.uniform() < 0.5 else -1
            p, t = clear.point_at(s)
            centre = p + side * off * np.array([-t[1], t[0]])
            # the ground under the object: the road height of the nearest path sample
            k = int(xy_tree.query(centre)[1])
            g_rel = float(ground_z[k])  # ENU z of the ground there (flat ground: 0)
            parts: list[tuple[Polygon, float, float | None]] = []  # (poly, top, base) above ground
            if kind == "bus":
                poly = _rect(centre, t, BUS_SIZE_M[0], BUS_SIZE_M[1])
                parts.append((poly, BUS_SIZE_M[2], None))
            elif kind == "car":
                poly = _rect(centre, t, CAR_SIZE_M[0], CAR_SIZE_M[1])
                parts.append((poly, CAR_SIZE_M[2], None))
            elif kind == "tree":
                height = float(rng.uniform(6.0, 12.0))
                radius = float(rng.uniform(1.5, 3.0))
                poly = _octagon(centre, radius)
                parts.append((_rect(centre, t, 0.4, 0.4), 2.6, None))
                parts.append((poly, height, 2.5))
            else:
                height = float(rng.uniform(6.0, 10.0))
                poly = _rect(centre, t, 0.3, 0.3)
                parts.append((poly, height, None))
            top = max(h for _, h, _ in parts)
            if kind in VEHICLES and (
                map_tree is None
                or not len(map_tree.query(poly, predicate="dwithin", distance=_STREET_RADIUS_M))
            ):
                continue  # vehicles only on streets
            if obstacles is not None and len(
                obstacles.query(poly, predicate="dwithin", distance=0.3)
            ):
                continue
            if any(poly.distance(q) < 0.3 for q in placed):
                continue
            base_rel = g_rel  # the local ground's height above the map's ground [m]
            if clear.distance(poly, -50.0, top, cfg.clutter_clearance_m) < (
                cfg.clutter_clearance_m
            ):
                continue
            name = f"clutter_{kind}_{got}"
            if drives:
                size = BUS_SIZE_M if kind == "bus" else CAR_SIZE_M
                route = _route(cfg, clear, s, side, off, size, placed, obstacles, map_tree)
                if route is None:
                    continue
                xy, tan, s_route, strip = route
                k = int(np.clip(np.round(s - s_route[0]), 0, len(xy) - 1))
                g = ground_z[xy_tree.query(xy)[1]] - np.sum(xy**2, axis=1) / (2 * _EARTH_RADIUS_M)
                moving.append(
                    MovingVehicle(
                        f"moving_{kind}_{sum(v.kind == kind for v in moving)}",
                        kind,
                        size,
                        speed,
                        direction,
                        float(k),
                        xy,
                        tan,
                        g,
                        s_route,
                    )
                )
                placed.append(strip)  # the whole route stays free of later clutter
                got += 1
                continue
            placed.append(poly)
            for j, (part, h, base) in enumerate(parts):
                rec = Building(
                    geo.to_lonlat(part),
                    round(base_rel + h, 3),
                    True,
                    None if base is None else round(base_rel + base, 3),
                    name if len(parts) == 1 else f"{name}_{('trunk', 'canopy')[j]}",
                    "world",
                )
                (vehicles if kind in VEHICLES else furniture).append(rec)
            got += 1
        counts[kind] = got
    return vehicles, furniture, moving, counts


def _lane_poses(clear, s_m: np.ndarray, side: float, off_m: float):
    """Footprint centres (M,2) [m ENU] and unit path tangents (M,2) at path arc lengths ``s_m``
    (M,) [m], ``off_m`` to the ``side`` (+1 left, -1 right) of the path."""
    line, length = clear.line, clear.line.length
    pt = shapely.get_coordinates(shapely.line_interpolate_point(line, s_m))
    ahead = shapely.get_coordinates(
        shapely.line_interpolate_point(line, np.minimum(s_m + 1, length))
    )
    behind = shapely.get_coordinates(shapely.line_interpolate_point(line, np.maximum(s_m - 1, 0)))
    t = ahead - behind
    n = np.linalg.norm(t, axis=1, keepdims=True)
    t = np.where(n > 1e-9, t / np.maximum(n, 1e-12), np.array([1.0, 0.0]))
    normal = np.column_stack([-t[:, 1], t[:, 0]])
    return pt + side * off_m * normal, t


def _rects(centres: np.ndarray, tangents: np.ndarray, length: float, width: float) -> np.ndarray:
    """Rectangles (shapely array, M) of ``length`` x ``width`` [m] centred at ``centres`` (M,2)."""
    u = tangents * (0.5 * length)
    v = np.column_stack([-tangents[:, 1], tangents[:, 0]]) * (0.5 * width)
    c = centres
    ring = np.stack([c - u - v, c + u - v, c + u + v, c - u + v, c - u - v], axis=1)
    return shapely.polygons(ring)


def _route(cfg, clear, s0, side, off, size, placed, obstacles, map_tree):
    """The clear route of a moving vehicle starting at path arc length ``s0`` [m] (module
    docstring): (centres (M,2), tangents (M,2), path arc lengths (M,) at 1 m steps, the swept
    strip polygon), or None if shorter than ``moving_route_min_m``."""
    half = 0.5 * cfg.moving_route_max_m
    s = np.arange(max(0.0, s0 - half), min(clear.line.length, s0 + half) + 1e-9, 1.0)
    if len(s) < 2:
        return None
    xy, tan = _lane_poses(clear, s, side, off)
    rects = _rects(xy, tan, size[0], size[1])
    ok = np.zeros(len(s), bool)
    if map_tree is not None:  # on a street
        ok[np.unique(map_tree.query(rects, predicate="dwithin", distance=_STREET_RADIUS_M)[0])] = (
            True
        )
    if obstacles is not None:  # clear of the buildings
        ok[obstacles.query(rects, predicate="dwithin", distance=0.3)[0]] = False
    if placed:  # clear of the clutter placed before
        ok[shapely.STRtree(placed).query(rects, predicate="dwithin", distance=0.3)[0]] = False
    ri, si = clear.tree.query(rects, predicate="dwithin", distance=cfg.clutter_clearance_m)
    low = (clear.seg_low[si] < size[2] + _PATH_MARGIN_M) & (clear.seg_high[si] > -50.0)
    ok[ri[low]] = False  # clear of the path's own lane (a UAV above it: no constraint)
    k0 = int(np.argmin(np.abs(s - s0)))
    if not ok[k0]:
        return None
    bad = np.flatnonzero(~ok)
    a = int(bad[bad < k0].max()) + 1 if np.any(bad < k0) else 0
    b = int(bad[bad > k0].min()) - 1 if np.any(bad > k0) else len(s) - 1
    if s[b] - s[a] < max(cfg.moving_route_min_m, 1.0):
        return None
    sel = slice(a, b + 1)
    return xy[sel], tan[sel], s[sel], shapely.union_all(rects[sel])


def road_surface(
    pos_enu_m: np.ndarray, road_z_m: np.ndarray, margin_m: float = 120.0, cell_m: float = 5.0
) -> tuple[np.ndarray, np.ndarray]:
    """A ground mesh that follows a car's road: a grid of ``cell_m`` [m] over the path's extent
    plus ``margin_m`` [m], each vertex at the road height (ENU z [m]) of the nearest path sample.
    Returns (vertices (V,3) [m ENU], triangles (T,3))."""
    from scipy.spatial import cKDTree

    xy = np.asarray(pos_enu_m, float)[:, :2]
    lo, hi = xy.min(axis=0) - margin_m, xy.max(axis=0) + margin_m
    gx = np.arange(lo[0], hi[0] + cell_m, cell_m)
    gy = np.arange(lo[1], hi[1] + cell_m, cell_m)
    X, Y = np.meshgrid(gx, gy)
    grid = np.column_stack([X.ravel(), Y.ravel()])
    z = np.asarray(road_z_m, float)[cKDTree(xy).query(grid)[1]]
    verts = np.column_stack([grid, z])
    nx, ny = len(gx), len(gy)
    i = (np.arange(ny - 1)[:, None] * nx + np.arange(nx - 1)[None, :]).ravel()
    tris = np.concatenate(
        [np.column_stack([i, i + 1, i + nx + 1]), np.column_stack([i, i + nx + 1, i + nx])]
    )
    return verts, tris.astype(np.int64)

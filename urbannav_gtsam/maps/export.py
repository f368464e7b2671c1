"""Writing a ``BuildingMap`` back out: a GeoJSON building file the project's reader reads again.

``write_building_map_geojson`` writes a FeatureCollection in lon/lat [deg] WGS84 (RFC 7946) in the
form :mod:`urbannav_gtsam.maps.readers` reads and :mod:`urbannav_gtsam.sim.city` writes:

* one Polygon feature per footprint (holes kept), ``properties``: ``name``, ``source: "map"``,
  ``height`` = roof above ground [m] and, for a raised structure (base above ground),
  ``min_height`` = its underside above ground [m]; heights are *relative* (the reader's
  ``height``/``min_height`` fields), so no vertical datum offset is involved;
* one thin Polygon feature per wall added with ``BuildingMap.add_wall`` (LiDAR plane fits), the
  0.3 m thick slab ``add_wall`` builds, ``properties``: ``name`` ``lidar_wall_<i>``,
  ``source: "lidar"``, ``wall_index`` (its index in ``walls``), ``height``/``min_height`` as above.

"Ground" is the map's ``ground_height_m`` (ellipsoidal [m]; by default the origin's ellipsoidal
height), recorded with the origin in a foreign member ``urbannav`` of the collection. Each feature
also carries ``roof_h_ellipsoid_m``/``base_h_ellipsoid_m`` (WGS84 ellipsoidal heights [m], for
information; the reader does not use them).

Reading back: ``BuildingMap.from_file(path, bmap.origin_ecef_m,
ground_height_m=bmap.ground_height_m)`` (the default ground when the map used the default) gives
the same footprints (E/N within millimetres) and roof/base heights (within millimetres), with two
documented differences:

* an added wall comes back as a thin *building* (it counts in ``len``, ``inside`` and
  ``footprints_enu``, and its outline gives four wall segments), extruded from the map's default
  base (:data:`~urbannav_gtsam.maps.building_map.DEFAULT_BASE_DEPTH_M` below ground) unless its
  bottom was above ground;
* a base at or below ground comes back at that default base (the reader's ``min_height`` only
  describes raised structures); a roof at or below ground cannot be written as a relative
  height and the reader skips such a footprint (a warning is logged here).

Footprint vertices are converted at the height the map converted them at (ground, clipped into
the building's extent), so the round trip is exact up to rounding (lon/lat to 1e-9 deg, ~0.1 mm;
heights to the millimetre).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import numpy as np

from urbannav_gtsam.atomic import atomic_write_text
from urbannav_gtsam.geodesy import LocalFrame, ecef_to_lla, lla_to_ecef

__all__ = ["WALL_THICKNESS_M", "write_building_map_geojson"]

logger = logging.getLogger("urbannav_gtsam.maps")

#: Thickness [m] of an added wall's slab (``BuildingMap.add_wall``'s default; the map does not
#: store the thickness it was given).
WALL_THICKNESS_M = 0.3
_RAISED_M = 1e-3  # a base this far above ground counts as raised (written as min_height)


def _enu_to_lonlat(frame: LocalFrame, xy: np.ndarray, h: float) -> list[list[float]]:
    """[[lon, lat], ...] [deg] of ENU (E, N) points [m] on the ellipsoidal height ``h`` [m]:
    the inverse of the map's conversion (vertex at lon/lat, height h -> ENU, keep E, N)."""
    xy = np.asarray(xy, float).reshape(-1, 2)
    hh = np.full(len(xy), float(h))
    z = hh - float(ecef_to_lla(frame.origin_ecef_m)[2])  # first guess; curvature fixed below
    for _ in range(2):
        lla = ecef_to_lla(frame.to_ecef(np.column_stack([xy, z])))
        z = frame.to_enu(lla_to_ecef(lla[:, 0], lla[:, 1], hh))[:, 2]
    lla = ecef_to_lla(frame.to_ecef(np.column_stack([xy, z])))
    return [
        [round(float(np.degrees(lon)), 9), round(float(np.degrees(lat)), 9)]
        for lat, lon in lla[:, :2]
    ]


def _height_at(frame: LocalFrame, e: float, n: float, z: float) -> float:
    """Ellipsoidal height [m] of the ENU point (e, n, z) [m]."""
    return float(ecef_to_lla(frame.to_ecef(np.array([e, n, z])))[2])


def _heights(
    frame: LocalFrame, e: float, n: float, top_z: float, base_z: float, ground: float, label: str
) -> tuple[dict[str, Any], float, float]:
    """(height properties, roof h, base h) of an extent top_z/base_z [m ENU] at (e, n)."""
    top_h, base_h = _height_at(frame, e, n, top_z), _height_at(frame, e, n, base_z)
    rel_top, rel_base = top_h - ground, base_h - ground
    if rel_top <= 0.0:
        logger.warning(
            "%s: roof %.3f m is not above ground: the reader will skip it", label, rel_top
        )
    props: dict[str, Any] = {
        "height": round(rel_top, 3),
        "roof_h_ellipsoid_m": round(top_h, 3),
        "base_h_ellipsoid_m": round(base_h, 3),
    }
    if rel_base > _RAISED_M and rel_base < rel_top:
        props["min_height"] = round(rel_base, 3)
    return props, top_h, base_h


def _feature(rings: list[list[list[float]]], props: dict[str, Any]) -> dict[str, Any]:
    return {
        "type": "Feature",
        "properties": props,
        "geometry": {"type": "Polygon", "coordinates": rings},
    }


def write_building_map_geojson(bmap: Any, path: Path) -> Path:
    """Write ``bmap`` (a ``BuildingMap``) as a GeoJSON FeatureCollection (lon/lat WGS84),
    atomically; returns ``path``. Layout, properties and the read-back contract: see the
    module docstring. Footprints or walls with non-finite coordinates are left out."""
    frame: LocalFrame = bmap.frame
    origin_h = float(ecef_to_lla(frame.origin_ecef_m)[2])
    ground = float(getattr(bmap, "ground_height_m", origin_h))
    features: list[dict[str, Any]] = []
    names = list(getattr(bmap, "names", []))
    for i, poly in enumerate(bmap.footprints_enu):
        top_z, base_z = float(bmap.top_z[i]), float(bmap.base_z[i])
        xy = (
            np.asarray(poly.exterior.coords, float)[:, :2]
            if not poly.is_empty
            else np.zeros((0, 2))
        )
        if len(xy) < 4 or not (
            np.all(np.isfinite(xy)) and np.isfinite(top_z) and np.isfinite(base_z)
        ):
            continue
        name = str(names[i]) if i < len(names) else ""
        c = poly.centroid
        props, top_h, base_h = _heights(
            frame, c.x, c.y, top_z, base_z, ground, name or f"footprint {i}"
        )
        conv_h = min(max(ground, base_h), top_h)  # as BuildingMap converts footprint vertices
        rings = [
            _enu_to_lonlat(frame, np.asarray(r.coords, float)[:, :2], conv_h)
            for r in [poly.exterior, *poly.interiors]
        ]
        features.append(_feature(rings, {"name": name, "source": "map", **props}))
    walls = np.asarray(bmap.walls, float).reshape(-1, 2, 2)
    heights = np.asarray(bmap.wall_heights, float).reshape(-1, 2)
    n_fp = int(getattr(bmap, "n_footprint_walls", len(walls)))
    for k in range(n_fp, len(walls)):
        p0, p1 = walls[k]
        bottom, top = heights[k]
        d = p1 - p0
        length = float(np.hypot(*d))
        if (
            not (np.all(np.isfinite(walls[k])) and np.isfinite(bottom) and np.isfinite(top))
            or length <= 0.0
        ):
            continue
        nrm = np.array([-d[1], d[0]]) / length * (0.5 * WALL_THICKNESS_M)
        slab = np.array(
            [p0 - nrm, p1 - nrm, p1 + nrm, p0 + nrm, p0 - nrm]
        )  # CCW, as add_wall's box
        mid = 0.5 * (p0 + p1)
        name = f"lidar_wall_{k - n_fp}"
        props, top_h, base_h = _heights(
            frame, mid[0], mid[1], float(top), float(bottom), ground, name
        )
        conv_h = min(max(ground, base_h), top_h)
        features.append(
            _feature(
                [_enu_to_lonlat(frame, slab, conv_h)],
                {"name": name, "source": "lidar", "wall_index": k, **props},
            )
        )
    doc = {
        "type": "FeatureCollection",
        "name": "urbannav-gtsam building map (footprints + LiDAR walls)",
        "urbannav": {
            "origin_ecef_m": [round(float(v), 4) for v in frame.origin_ecef_m],
            "ground_height_m": round(ground, 4),
            "heights": "height/min_height [m] above ground_height_m (WGS84 ellipsoidal)",
        },
        "features": features,
    }
    return atomic_write_text(
        Path(path), json.dumps(doc, allow_nan=False, sort_keys=True, separators=(",", ":")) + "\n"
    )

"""A seeded procedural city, written as a GeoJSON building file the building map reads.

Layout in the local ENU frame of the city origin [m] (x east, y north; heights above ground):

* a park (open ground, no buildings) west of x = -110: the GPS-friendly start and finish;
* the canyon: a 30 m wide street along y = 0 (x -100..380) between towers 45-90 m tall,
  with five 12 m cross streets;
* the covered alley: a 10 m wide alley along y = 240 between 60-100 m towers (x 40..380),
  roofed by a deck (an elevated slab from 32 to 40 m above ground) over x = 45..345:
  GPS-denied below it; west of x = 28 it runs between low (12-25 m) buildings;
* an avenue along x = 400 with low buildings (10-25 m) to its east, and mid-rise blocks
  (15-40 m) between the canyon and the alley.

Heights are drawn from the seed; the layout is fixed so the designed flight path
(:mod:`urbannav_gtsam.sim.path`) always fits. Facades have seeded recesses (0.6-1.5 m deep, every
6-14 m) so a LiDAR sees structure along a street. Footprints are axis-aligned blocks in ENU,
converted to lon/lat at the ground height; GeoJSON properties are ``height`` (roof above
ground, m) and, for the deck, ``min_height`` (its underside above ground, m).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from urbannav_gtsam.atomic import atomic_write_text
from urbannav_gtsam.geodesy import LocalFrame, ecef_to_lla

#: Default city origin: (lat deg, lon deg, ellipsoidal ground height m), in Hong Kong's latitude band.
DEFAULT_ORIGIN_LLA = (22.2988, 114.1722, 5.0)

CANYON_Y = (-15.0, 15.0)
ALLEY_Y = (235.0, 245.0)
DECK_X = (45.0, 345.0)
DECK_Z = (32.0, 40.0)
PARK_X_MAX = -110.0


@dataclass(frozen=True)
class Box:
    """An axis-aligned building in ENU [m]: footprint x0..x1, y0..y1; roof ``top`` and underside
    ``base`` above ground (base 0 = standing on the ground). ``recesses``: facade recesses as
    (side, start, width, depth) [m] along the side ('s', 'e', 'n', 'w'), so LiDAR sees structure
    along a street (plain walls make ICP degenerate along them)."""

    name: str
    x0: float
    x1: float
    y0: float
    y1: float
    top: float
    base: float = 0.0
    recesses: tuple[tuple[str, float, float, float], ...] = ()

    def outline_enu(self) -> list[tuple[float, float]]:
        """Closed CCW outline (E, N) [m] with the recesses cut in."""
        x0, x1, y0, y1 = self.x0, self.x1, self.y0, self.y1
        by_side: dict[str, list[tuple[float, float, float]]] = {}
        for side, a, w, d in self.recesses:
            by_side.setdefault(side, []).append((a, w, d))
        pts: list[tuple[float, float]] = []

        def edge(p, q, inward, side):  # walk p -> q, cutting recesses `inward` (unit (dx, dy))
            pts.append(p)
            length = float(np.hypot(q[0] - p[0], q[1] - p[1]))
            ux, uy = (q[0] - p[0]) / length, (q[1] - p[1]) / length
            for a, w, d in sorted(by_side.get(side, [])):
                a0, a1 = p[0] + ux * a, p[1] + uy * a
                b0, b1 = p[0] + ux * (a + w), p[1] + uy * (a + w)
                pts.extend(
                    [
                        (a0, a1),
                        (a0 + inward[0] * d, a1 + inward[1] * d),
                        (b0 + inward[0] * d, b1 + inward[1] * d),
                        (b0, b1),
                    ]
                )

        edge((x0, y0), (x1, y0), (0.0, 1.0), "s")
        edge((x1, y0), (x1, y1), (-1.0, 0.0), "e")
        edge((x1, y1), (x0, y1), (0.0, -1.0), "n")
        edge((x0, y1), (x0, y0), (1.0, 0.0), "w")
        pts.append(pts[0])
        return [(round(x, 3), round(y, 3)) for x, y in pts]


def _with_recesses(b: Box, rng: np.random.Generator) -> Box:
    """Recesses 0.6-1.5 m deep, 2-5 m wide, every 6-14 m along each side (not within 2 m of a corner)."""
    rec = []
    for side, length in (
        ("s", b.x1 - b.x0),
        ("e", b.y1 - b.y0),
        ("n", b.x1 - b.x0),
        ("w", b.y1 - b.y0),
    ):
        a = 2.0 + float(rng.uniform(0.0, 6.0))
        while True:
            w = float(rng.uniform(2.0, 5.0))
            if a + w > length - 2.0:
                break
            rec.append((side, round(a, 2), round(w, 2), round(float(rng.uniform(0.6, 1.5)), 2)))
            a += w + float(rng.uniform(4.0, 10.0))
    return Box(b.name, b.x0, b.x1, b.y0, b.y1, b.top, b.base, tuple(rec))


def _row(
    prefix: str,
    xs: list[tuple[float, float]],
    y0: float,
    y1: float,
    lo: float,
    hi: float,
    rng: np.random.Generator,
) -> list[Box]:
    return [
        Box(f"{prefix}{i}", a, b, y0, y1, float(np.round(rng.uniform(lo, hi), 1)))
        for i, (a, b) in enumerate(xs)
    ]


def procedural_city(seed: int = 0) -> list[Box]:
    """The buildings of the procedural city (see the module docstring); heights depend on ``seed``."""
    rng = np.random.default_rng([seed, 1])
    canyon_blocks = [
        (-100.0, -30.0),
        (-18.0, 50.0),
        (62.0, 130.0),
        (142.0, 210.0),
        (222.0, 290.0),
        (302.0, 380.0),
    ]
    boxes: list[Box] = []
    boxes += _row("canyon_south_", canyon_blocks, -75.0, CANYON_Y[0], 45.0, 90.0, rng)
    boxes += _row("canyon_north_", canyon_blocks, CANYON_Y[1], 75.0, 45.0, 90.0, rng)
    # mid-rise blocks between the canyon and the alley (streets at x = -24, 56, 136, 216, 296)
    mid = [
        (-100.0, -30.0),
        (-18.0, 50.0),
        (62.0, 130.0),
        (142.0, 210.0),
        (222.0, 290.0),
        (302.0, 380.0),
    ]
    boxes += _row("mid_a_", mid, 82.0, 140.0, 15.0, 40.0, rng)
    boxes += _row("mid_b_", mid, 152.0, 200.0, 15.0, 40.0, rng)
    # the alley: continuous towers on both sides of the covered part
    alley = [(40.0, 160.0), (160.0, 260.0), (260.0, 380.0)]
    boxes += _row("alley_south_", alley, 200.0, ALLEY_Y[0], 60.0, 100.0, rng)
    boxes += _row("alley_north_", alley, ALLEY_Y[1], 300.0, 60.0, 100.0, rng)
    # west of the deck the alley opens between low buildings
    low = [(-100.0, -30.0), (-18.0, 28.0)]
    boxes += _row("alley_low_south_", low, 200.0, ALLEY_Y[0], 12.0, 25.0, rng)
    boxes += _row("alley_low_north_", low, ALLEY_Y[1], 300.0, 12.0, 25.0, rng)
    boxes.append(
        Box("deck", DECK_X[0], DECK_X[1], ALLEY_Y[0] - 0.5, ALLEY_Y[1] + 0.5, DECK_Z[1], DECK_Z[0])
    )
    # low buildings east of the avenue (x = 390..410)
    east = [(-60.0, 0.0), (12.0, 80.0), (92.0, 160.0), (172.0, 240.0), (252.0, 320.0)]
    for i, (y0, y1) in enumerate(east):
        boxes.append(
            Box(f"east_{i}", 410.0, 460.0, y0, y1, float(np.round(rng.uniform(10.0, 25.0), 1)))
        )
    facade = np.random.default_rng([seed, 2])
    return [b if b.base > 0.0 else _with_recesses(b, facade) for b in boxes]


def boxes_to_geojson(boxes: list[Box], origin_lla_deg: tuple[float, float, float]) -> dict:
    """GeoJSON FeatureCollection of the boxes (lon/lat WGS84 at ground height, heights above ground)."""
    from urbannav_gtsam.geodesy import lla_to_ecef

    lat, lon, h = origin_lla_deg
    frame = LocalFrame(lla_to_ecef(np.radians(lat), np.radians(lon), h))
    features = []
    for b in boxes:
        xy = np.asarray(b.outline_enu(), float)
        enu = np.column_stack([xy, np.zeros(len(xy))])
        lla = ecef_to_lla(frame.to_ecef(enu))
        ring = [[round(float(np.degrees(p[1])), 9), round(float(np.degrees(p[0])), 9)] for p in lla]
        props: dict = {"name": b.name, "height": b.top}
        if b.base > 0.0:
            props["min_height"] = b.base
        features.append(
            {
                "type": "Feature",
                "properties": props,
                "geometry": {"type": "Polygon", "coordinates": [ring]},
            }
        )
    return {
        "type": "FeatureCollection",
        "name": "urbannav-gtsam procedural city (SIMULATED)",
        "features": features,
    }


def write_city(path: Path, boxes: list[Box], origin_lla_deg: tuple[float, float, float]) -> Path:
    """Write the city as GeoJSON (sorted keys, fixed precision: byte-identical for a seed)."""
    doc = boxes_to_geojson(boxes, origin_lla_deg)
    return atomic_write_text(Path(path), json.dumps(doc, indent=1, sort_keys=True) + "\n")

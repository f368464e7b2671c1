"""A flight path over a real street of the PLATEAU Shibuya model: the held-out city of issue 12.

    python scripts/shibuya_street_path.py [--data ../shared/data] [--out PATH.csv] [--min-s 120]

The longest east-west line at 30 m above the ground that misses every building of
``plateau_shibuya/shibuya_buildings.gpkg`` (the street ``tests/test_sim_scenario.py`` flies),
flown there and back at 5 m/s (at least once, and for at least ``--min-s`` seconds). Each turn is a
half circle (3 m radius, or less where that would touch a building) flown at 1 m/s (a drone that
never hovers, so its heading stays defined), offset to whichever side keeps clear of the buildings. Writes ``week,tow,lat,lon,h``
(GPS week 2400, the built-in constellation's day; degrees, ellipsoidal metres) for
``urbannav simulate --city GPKG --path PATH.csv`` or a sweep's ``simulate`` entry
(``scripts/sweeps/shibuya_street.yaml``).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from urbannav_gtsam.geodesy import LocalFrame, ecef_to_lla, lla_to_ecef
from urbannav_gtsam.maps import BuildingMap
from urbannav_gtsam.maps.readers import read_buildings
from urbannav_gtsam.sim.path import free_street

HEIGHT_M = 30.0  # above the ground
GROUND_M = 5.0  # ellipsoidal height of the ground at the origin [m] (as the test)
SPEED_MPS = 5.0  # along the street
TURN_SPEED_MPS = 1.0  # in the turns: a half circle of 1.5 m takes 5 s (36 deg/s)
TURN_RADII_M = (3.0, 2.0, 1.5, 1.0, 0.5)  # the largest turn that keeps clear


def racetrack(
    north: float, e0: float, e1: float, side: float, r: float, min_s: float
) -> np.ndarray:
    """(N, 3) ENU samples at 1 s: legs along the street at ``SPEED_MPS`` joined by half circles
    on ``side`` (+1 north, -1 south) of radius ``r`` [m] flown at ``TURN_SPEED_MPS``, there and
    back at least once and for at least ``min_s`` seconds."""
    n2 = north + side * 2 * r
    leg, arc = e1 - e0, math.pi * r
    lap = 2 * leg + 2 * arc  # one there-and-back [m]

    def at(d: float) -> tuple[float, float, bool]:
        d %= lap
        if d < leg:  # east along the street
            return e0 + d, north, False
        if d < leg + arc:  # turn at the east end
            a = (d - leg) / r
            return e1 + r * math.sin(a), north + side * r * (1 - math.cos(a)), True
        if d < 2 * leg + arc:  # west, on the offset line
            return e1 - (d - leg - arc), n2, False
        a = (d - 2 * leg - arc) / r  # turn back at the west end
        return e0 - r * math.sin(a), n2 - side * r * (1 - math.cos(a)), True

    out, d, steps = [], 0.0, 100  # 1 s per sample, integrated in 10 ms steps
    while d < lap or len(out) < min_s + 1:
        x, y, _ = at(d)
        out.append((x, y))
        for _ in range(steps):
            d += (TURN_SPEED_MPS if at(d)[2] else SPEED_MPS) / steps
    enu = np.array(out, float)
    return np.column_stack([enu, np.full(len(enu), HEIGHT_M)])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--data", type=Path, default=Path(__file__).parents[1] / ".." / "shared" / "data"
    )
    ap.add_argument("--out", type=Path, default=Path("shibuya_street.csv"))
    ap.add_argument("--min-s", type=float, default=120.0)
    args = ap.parse_args()
    gpkg = args.data / "plateau_shibuya" / "shibuya_buildings.gpkg"
    if not gpkg.is_file():
        raise SystemExit(f"{gpkg}: not found (the shared data folder, --data)")
    cents = np.array(
        [
            [b.footprint_lonlat.centroid.x, b.footprint_lonlat.centroid.y]
            for b in read_buildings(gpkg)
        ]
    )
    lon, lat = np.median(cents, axis=0)
    origin = lla_to_ecef(np.radians(lat), np.radians(lon), GROUND_M)
    bmap = BuildingMap.from_file(
        gpkg, origin, ground_height_m=GROUND_M, crop_radius_m=None, use_cache=False
    )
    north, e0, e1 = free_street(bmap, HEIGHT_M)
    e0, e1 = e0 + 5.0, e1 - 5.0  # 5 m clear of the buildings at the ends
    for r, side in ((r, side) for r in TURN_RADII_M for side in (1.0, -1.0)):
        enu = racetrack(north, e0, e1, side, r, args.min_s)
        if not bmap.inside(enu).any():
            break
    else:
        raise SystemExit(f"{gpkg}: no clear turn at either side of the street at N {north:.0f} m")
    lla = ecef_to_lla(LocalFrame(origin).to_ecef(enu))
    args.out.write_text(
        "".join(
            f"2400,{266400 + k:.1f},{math.degrees(p[0]):.9f},{math.degrees(p[1]):.9f},{p[2]:.3f}\n"
            for k, p in enumerate(lla)
        )
    )
    print(
        f"{args.out}: {len(enu)} s over the street at N {north:.0f} m, E {e0:.0f}..{e1:.0f} m "
        f"({e1 - e0:.0f} m), {HEIGHT_M:.0f} m up, turns of {r:g} m to the "
        f"{'north' if side > 0 else 'south'}"
    )


if __name__ == "__main__":
    main()

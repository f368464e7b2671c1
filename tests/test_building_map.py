"""BuildingMap on a synthetic street canyon (and on the real TST map when its reader exists).

The synthetic city: origin lat 22.30 deg, lon 114.18 deg, h 10 m; a north-south street 20 m wide
between two 20 m tall boxes, E in [-30, -10] and [10, 30], N in [-50, 50] (ENU metres).
"""

from __future__ import annotations

import sys
import types
from pathlib import Path

import numpy as np
import pytest
from shapely.geometry import Polygon

from urbannav_gtsam.geodesy import (
    LocalFrame,
    ecef_to_lla,
    elevation_azimuth,
    lla_to_ecef,
)
from urbannav_gtsam.maps import Building, BuildingMap

LAT0, LON0, H0 = 22.30, 114.18, 10.0
ORIGIN = lla_to_ecef(np.radians(LAT0), np.radians(LON0), H0)
FRAME = LocalFrame(ORIGIN)
RX = np.array([0.0, 0.0, 1.5])  # street level, ENU [m]


def rect_lonlat(e0: float, e1: float, n0: float, n1: float, frame: LocalFrame = FRAME) -> Polygon:
    """ENU rectangle (ground level) -> lon/lat [deg] polygon."""
    enu = np.array([[e0, n0, 0.0], [e1, n0, 0.0], [e1, n1, 0.0], [e0, n1, 0.0]])
    lla = ecef_to_lla(frame.to_ecef(enu))
    return Polygon(np.column_stack([np.degrees(lla[:, 1]), np.degrees(lla[:, 0])]))


def street(top_m: float = 20.0, relative: bool = True) -> list[Building]:
    return [
        Building(rect_lonlat(-30, -10, -50, 50), top_m, relative, name="west"),
        Building(rect_lonlat(10, 30, -50, 50), top_m, relative, name="east"),
    ]


def unit(az_deg: float, el_deg: float) -> np.ndarray:
    a, e = np.radians(az_deg), np.radians(el_deg)
    return np.array([np.cos(e) * np.sin(a), np.cos(e) * np.cos(a), np.sin(e)])


@pytest.fixture(scope="module")
def city() -> BuildingMap:
    return BuildingMap(street(), ORIGIN)


def test_los_basic(city: BuildingMap) -> None:
    dirs = np.array([unit(0, 90), unit(90, 10), unit(0, 10), unit(270, 10), unit(180, 10)])
    assert city.los_blocked(RX, dirs).tolist() == [False, True, False, True, False]
    # batched (M, N) and per-receiver (M, N, 3) directions
    rx = np.array([RX, [200.0, 0.0, 1.5]])
    out = city.los_blocked(rx, dirs)
    assert out.shape == (2, 5) and not out[1].any()
    per = city.los_blocked(rx, np.broadcast_to(dirs, (2, 5, 3)))
    np.testing.assert_array_equal(per, out)
    # range limit: the wall 10 m away is not within 5 m
    assert not city.los_blocked(RX, unit(90, 10), max_range_m=5.0).any()


def test_inside_and_rays_from_inside(city: BuildingMap) -> None:
    pts = np.array([[20.0, 0.0, 5.0], [20.0, 0.0, 25.0], [0.0, 0.0, 1.5], [-20.0, 40.0, 0.0]])
    assert city.inside(pts).tolist() == [True, False, False, True]
    assert city.inside(pts[:, :2]).tolist() == [True, True, False, True]
    # documented: a receiver inside a building sees (almost) everything blocked
    assert city.los_blocked(pts[0], np.array([unit(0, 90), unit(45, 30)])).all()


def test_ray_range_exact_and_enu_precision() -> None:
    m = BuildingMap(street(), ORIGIN)
    r = m.ray_ranges(RX, np.array([unit(90, 0), unit(270, 0), unit(0, 0)]))
    assert abs(r[0] - 10.0) < 0.01 and abs(r[1] - 10.0) < 0.01 and np.isinf(r[2])
    # the same physical query in a map anchored 1 km away still gives < 1 cm
    origin2 = FRAME.to_ecef(np.array([1000.0, 0.0, 0.0]))
    m2 = BuildingMap(street(), origin2)
    rx2 = m2.to_enu(FRAME.to_ecef(RX))
    d2 = m2.frame.rotation @ FRAME.rotation.T @ unit(90, 0)
    assert abs(m2.ray_ranges(rx2, d2)[0] - 10.0) < 0.01
    # whereas float32 ECEF coordinates alone are off by decimetres
    pts = FRAME.to_ecef(np.random.default_rng(0).uniform(-500, 500, (20, 3)))
    assert np.abs(pts.astype(np.float32).astype(float) - pts).max() > 0.05


def test_walls(city: BuildingMap) -> None:
    assert city.walls.shape == (8, 2, 2) and city.wall_heights.shape == (8, 2)
    np.testing.assert_allclose(city.wall_heights[:, 1], 20.0, atol=0.01)
    np.testing.assert_allclose(city.wall_heights[:, 0], -50.0, atol=0.01)
    near = city.walls_within(RX, 10.5)
    assert len(near) == 2  # the two street-facing walls
    xs = city.walls[near][:, :, 0]
    np.testing.assert_allclose(np.sort(np.abs(xs).ravel()), 10.0, atol=0.01)
    assert len(city) == 2
    b = city.bounds_enu
    np.testing.assert_allclose(b[:, :2], [[-30, -50], [30, 50]], atol=0.01)


def test_sky(city: BuildingMap) -> None:
    mask = city.sky_mask(RX)
    assert mask.shape == (36,)
    assert mask[9] > np.radians(50) and mask[27] > np.radians(50)  # east / west walls
    assert mask[0] == 0.0 and mask[18] == 0.0  # along the street
    street_f = city.blocked_sky_fraction(RX)
    open_f = city.blocked_sky_fraction(np.array([300.0, 0.0, 1.5]))
    assert 0.0 < street_f <= 1.0 and open_f == 0.0 and street_f > open_f
    assert city.blocked_sky_fraction(np.array([RX, RX])).shape == (2,)


def test_add_wall_blocks() -> None:
    m = BuildingMap(street(), ORIGIN)
    d = unit(0, 10)
    assert not m.los_blocked(RX, d)[0]
    k = m.add_wall([-10.0, 20.0], [10.0, 20.0], -5.0, 15.0)
    assert k == 8 and m.walls.shape == (9, 2, 2)
    assert m.los_blocked(RX, d)[0]
    assert abs(m.ray_ranges(RX, unit(0, 0))[0] - (20.0 - 0.15)) < 0.01
    assert len(m) == 2


def test_height_offset_grazing_ray() -> None:
    # absolute roof 30 m (file datum) -> ellipsoidal 30 + offset; origin h 10 -> ENU z ~ 20 + offset
    el = np.degrees(np.arctan2(21.0 - 1.5, 10.0))  # passes 1 m above the near roof edge
    d = unit(90, el)
    assert not BuildingMap(street(30.0, relative=False), ORIGIN).los_blocked(RX, d)[0]
    assert BuildingMap(street(30.0, relative=False), ORIGIN, height_offset_m=3.0).los_blocked(
        RX, d
    )[0]
    assert not BuildingMap(street(30.0, False), ORIGIN, height_offset_m=-3.0).los_blocked(RX, d)[0]


def test_absolute_vs_relative_heights() -> None:
    rel = BuildingMap(street(20.0, True), ORIGIN)
    ab = BuildingMap(street(30.0, False), ORIGIN)
    np.testing.assert_allclose(rel.top_z, ab.top_z, atol=1e-6)
    np.testing.assert_allclose(rel.top_z, 20.0, atol=0.01)
    # ground_height_m moves relative buildings only; height_offset_m absolute only
    np.testing.assert_allclose(
        BuildingMap(street(20.0, True), ORIGIN, ground_height_m=15.0).top_z, 25.0, atol=0.01
    )
    np.testing.assert_allclose(
        BuildingMap(street(20.0, True), ORIGIN, height_offset_m=5.0).top_z, 20.0, atol=0.01
    )
    np.testing.assert_allclose(
        BuildingMap(street(30.0, False), ORIGIN, ground_height_m=15.0).top_z, 20.0, atol=0.01
    )
    # explicit base
    b = Building(rect_lonlat(10, 30, -50, 50), 20.0, True, base_m=2.0)
    m = BuildingMap([b], ORIGIN)
    np.testing.assert_allclose(m.base_z, 2.0, atol=0.01)
    assert not m.los_blocked(RX, unit(90, 0))[0]  # horizontal ray passes under a raised base
    # a building with its top below its base is skipped
    assert (
        len(BuildingMap([Building(rect_lonlat(10, 30, -50, 50), 1.0, True, base_m=5.0)], ORIGIN))
        == 0
    )


def test_crop() -> None:
    far = Building(rect_lonlat(2000, 2020, 0, 20), 20.0, True, name="far")
    assert len(BuildingMap(street() + [far], ORIGIN)) == 2
    assert len(BuildingMap(street() + [far], ORIGIN, crop_radius_m=None)) == 3


def test_concave_footprint_with_hole() -> None:
    # an L-shaped courtyard building: a vertical ray over the notch must be LOS
    enu = [(0, 0), (40, 0), (40, 10), (10, 10), (10, 40), (0, 40)]
    lla = ecef_to_lla(FRAME.to_ecef(np.array([[e + 50, n, 0.0] for e, n in enu])))
    ring = np.column_stack([np.degrees(lla[:, 1]), np.degrees(lla[:, 0])])
    hole_enu = [(2, 2), (8, 2), (8, 8), (2, 8)]
    hl = ecef_to_lla(FRAME.to_ecef(np.array([[e + 50, n, 0.0] for e, n in hole_enu])))
    hole = np.column_stack([np.degrees(hl[:, 1]), np.degrees(hl[:, 0])])
    m = BuildingMap([Building(Polygon(ring, [hole]), 20.0, True)], ORIGIN)
    up = unit(0, 90)
    rx = np.array([[75.0, 25.0, 1.5], [70.0, 5.0, 1.5], [55.0, 5.0, 1.5], [55.0, 25.0, 30.0]])
    # notch: LOS; on the roof-covered part (inside): blocked; courtyard hole: LOS; above roof: LOS
    assert m.los_blocked(rx, up[None]).ravel().tolist() == [False, True, False, False]
    assert len(m.walls) == 10
    assert m.inside(rx).tolist() == [False, True, False, False]


def test_direction_enu(city: BuildingMap) -> None:
    rx_ecef = FRAME.to_ecef(RX)
    sats = lla_to_ecef(
        np.radians([22.3, 40.0]), np.radians([114.18, 100.0]), np.array([2.0e7, 2.0e7])
    )
    d = city.direction_enu(sats, rx_ecef)
    assert d.shape == (2, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
    el, _ = elevation_azimuth(rx_ecef, sats)
    np.testing.assert_allclose(np.arcsin(d[:, 2]), el, atol=1e-6)
    assert city.direction_enu(sats, np.stack([rx_ecef, rx_ecef])).shape == (2, 2, 3)
    assert not city.los_blocked(RX, d[0])[0]  # satellite overhead


def _fake_readers(monkeypatch: pytest.MonkeyPatch, buildings: list[Building]) -> list[int]:
    calls: list[int] = []

    def read_buildings(path: Path, **kw: object) -> list[Building]:
        calls.append(1)
        return buildings

    mod = types.ModuleType("urbannav_gtsam.maps.readers")
    mod.read_buildings = read_buildings  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "urbannav_gtsam.maps.readers", mod)
    return calls


def test_cache_round_trip(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    src = tmp_path / "city.kml"
    src.write_text("<kml/>")
    bld = street() + [Building(rect_lonlat(50, 80, 0, 30), 35.0, False, name="abs")]
    calls = _fake_readers(monkeypatch, bld)
    cache = tmp_path / "cache"
    cold = BuildingMap.from_file(src, ORIGIN, height_offset_m=1.0, cache_dir=cache)
    warm = BuildingMap.from_file(src, ORIGIN, height_offset_m=1.0, cache_dir=cache)
    assert len(calls) == 1 and not cold.loaded_from_cache and warm.loaded_from_cache
    assert len(list(cache.glob("*.npz"))) == 1
    for a in ("vertices", "triangles", "walls", "wall_heights", "top_z", "base_z", "names"):
        np.testing.assert_array_equal(getattr(cold, a), getattr(warm, a))
    assert all(p.equals(q) for p, q in zip(cold.footprints_enu, warm.footprints_enu))
    dirs = np.array([unit(a, 10) for a in range(0, 360, 30)])
    np.testing.assert_array_equal(cold.los_blocked(RX, dirs), warm.los_blocked(RX, dirs))
    assert warm.inside(np.array([[20.0, 0.0, 5.0]]))[0] and len(warm) == 3
    # another offset is another key; the env var relocates the default cache
    BuildingMap.from_file(src, ORIGIN, height_offset_m=2.0, cache_dir=cache)
    assert len(calls) == 2
    monkeypatch.setenv("URBANNAV_CACHE", str(tmp_path / "env"))
    BuildingMap.from_file(src, ORIGIN)
    assert len(list((tmp_path / "env" / "maps").glob("*.npz"))) == 1


def test_real_tst_map(shared_data: Path, tmp_path: Path) -> None:
    pytest.importorskip("urbannav_gtsam.maps.readers")
    kml = shared_data / "urbannav_hk_tst_20190428" / "buildings" / "tst_buildings.kml"
    truth = shared_data / "urbannav_hk_tst_20190428" / "groundtruth" / "span_cpt_llh.csv"
    if not kml.is_file() or not truth.is_file():
        pytest.skip("TST building map or truth missing")
    row = np.loadtxt(truth, delimiter=",", max_rows=1)
    origin = lla_to_ecef(np.radians(row[2]), np.radians(row[3]), row[4])
    m = BuildingMap.from_file(kml, origin, cache_dir=tmp_path)
    assert 10 <= len(m) <= 39 and len(m.walls) > 4 * len(m)
    assert not m.los_blocked(np.zeros(3), unit(0, 90))[0]
    assert not m.inside(np.zeros((1, 3)))[0]
    assert 0.0 < m.blocked_sky_fraction(np.zeros(3)) < 1.0


def test_covers(city: BuildingMap) -> None:
    assert city.covers(RX, 60.0) is True
    assert city.covers(np.array([300.0, 0.0, 1.5]), 60.0) is False
    assert city.covers(np.array([[0.0, 0.0], [69.0, 0.0], [71.0, 0.0]]), 40.0).tolist() == [
        True,
        True,
        False,
    ]
    assert BuildingMap([], ORIGIN).covers(RX, 1e4) is False


def test_distance_to_walls(city: BuildingMap) -> None:
    """2D distance to the nearest wall: the street's facades stand at E = -10 and +10."""
    d = city.distance_to_walls(np.array([[0.0, 0.0], [-9.0, 5.0], [9.5, -20.0]]))
    np.testing.assert_allclose(d, [10.0, 1.0, 0.5], atol=1e-9)
    assert np.isinf(city.distance_to_walls(np.array([[500.0, 0.0]]))).all()
    assert city.distance_to_walls(np.zeros((0, 2))).shape == (0,)

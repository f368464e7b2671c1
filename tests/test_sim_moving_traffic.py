"""Moving traffic in the simulated world (issue 13, point 3): tiny worlds, seconds."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from shapely.geometry import Polygon

from urbannav_gtsam.geodesy import LocalFrame, ecef_to_lla, lla_to_ecef
from urbannav_gtsam.maps import BuildingMap
from urbannav_gtsam.maps.building import Building
from urbannav_gtsam.sim.city import DEFAULT_ORIGIN_LLA
from urbannav_gtsam.sim.gnss import ReflectionTracer
from urbannav_gtsam.sim.lidar import LidarSimulator, Vlp16Model
from urbannav_gtsam.sim.world import (
    CAR_SIZE_M,
    MapErrorSettings,
    MovingVehicle,
    build_world,
    moving_boxes_at,
)

GROUND_H = DEFAULT_ORIGIN_LLA[2]
ORIGIN = lla_to_ecef(
    math.radians(DEFAULT_ORIGIN_LLA[0]), math.radians(DEFAULT_ORIGIN_LLA[1]), GROUND_H
)
FRAME = LocalFrame(ORIGIN)


def _box(e0: float, e1: float, n0: float, n1: float, top_m: float, name: str) -> Building:
    enu = np.array([[e0, n0, 0.0], [e1, n0, 0.0], [e1, n1, 0.0], [e0, n1, 0.0], [e0, n0, 0.0]])
    lla = ecef_to_lla(FRAME.to_ecef(enu))
    ring = np.column_stack([np.degrees(lla[:, 1]), np.degrees(lla[:, 0])])
    return Building(Polygon(ring), top_m, True, None, name, "test")


@pytest.fixture(scope="module")
def street():
    """A 300 m street between two rows of 45 m blocks (facades 10 m from its centre line) and a
    car's road along the centre line, 0.2 m above the ground (sensor head 1.9 m above it)."""
    buildings = [
        _box(x, x + 45.0, n0, n1, 20.0, f"b{k}_{j}")
        for k, x in enumerate(np.arange(-150.0, 150.0, 50.0))
        for j, (n0, n1) in enumerate([(10.0, 30.0), (-30.0, -10.0)])
    ]
    bmap = BuildingMap(buildings, ORIGIN, ground_height_m=GROUND_H, crop_radius_m=None)
    x = np.arange(-145.0, 145.0 + 1e-9, 1.0)
    road_z = np.full(len(x), 0.2)
    pos = np.column_stack([x, np.zeros_like(x), road_z + 1.9])
    return buildings, bmap, pos, road_z


CFG = MapErrorSettings(
    buses_per_km=15.0, cars_per_km=60.0, trees_per_km=10.0, poles_per_km=10.0, moving_share=0.5
)


def _world(street, seed: int, cfg: MapErrorSettings = CFG):
    buildings, bmap, pos, road_z = street
    return build_world(buildings, bmap, pos, road_z, cfg, np.random.default_rng(seed))


def test_moving_traffic_is_deterministic_in_the_seed(street):
    a, b, c = _world(street, 4), _world(street, 4), _world(street, 5)
    assert a.moving, "premise: the street holds moving vehicles"
    key = [(v.name, v.speed_mps, v.direction, v.start_m) for v in a.moving]
    assert key == [(v.name, v.speed_mps, v.direction, v.start_m) for v in b.moving]
    for va, vb in zip(a.moving, b.moving):
        np.testing.assert_array_equal(va.route_xy_m, vb.route_xy_m)
    assert key != [(v.name, v.speed_mps, v.direction, v.start_m) for v in c.moving]
    assert a.summary.moving == b.summary.moving
    assert sum(m["count"] for m in a.summary.moving.values()) == len(a.moving)
    # the stacked look-up is the per-vehicle pose
    for t in (0.0, 4.2, 33.3):
        boxes = a.moving_at(t)
        for k, v in enumerate(a.moving):
            xy, tan, g = v.pose_at(t)
            np.testing.assert_allclose(boxes.centre_xy_m[k], xy, atol=1e-9)
            np.testing.assert_allclose(boxes.heading_xy[k], tan, atol=1e-9)
            assert boxes.z_m[k, 1] == pytest.approx(g + v.size_m[2])
    # moving_share 0: nobody drives, and nothing moving reaches the GNSS or LiDAR worlds
    still = _world(street, 4, CFG.model_copy(update={"moving_share": 0.0}))
    assert not still.moving and len(still.moving_at(3.0)) == 0


def test_moving_vehicles_drive_their_lane_clear_of_buildings_and_the_path(street):
    w = _world(street, 4)
    _, _, pos, _ = street
    lane = shapely.LineString(pos[:, :2])
    from urbannav_gtsam.sim.world import _Geo

    geo = _Geo(FRAME, GROUND_H)
    walls = shapely.union_all([geo.to_enu(b.footprint_lonlat) for b in w.structures])
    parked = shapely.union_all(
        [geo.to_enu(b.footprint_lonlat) for b in w.vehicles + w.street_furniture]
    )
    cfg = CFG
    for v in w.moving:
        lo, hi = cfg.bus_speed_mps if v.kind == "bus" else cfg.car_speed_mps
        assert lo <= v.speed_mps <= hi and v.direction in (-1, 1)
        assert cfg.moving_route_min_m <= v.route_length_m <= cfg.moving_route_max_m
        a, b = v.footprint_at(0.0), v.footprint_at(1.0)
        moved = math.dist(a.centroid.coords[0], b.centroid.coords[0])
        assert moved == pytest.approx(v.speed_mps, abs=0.2) or moved > 10.0  # or it wrapped
        for t in np.arange(0.0, 60.0, 0.25):
            fp = v.footprint_at(float(t))
            assert fp.distance(walls) > 0.29, (v.name, t)
            assert fp.distance(lane) >= cfg.clutter_clearance_m - 1e-6, (v.name, t)
            assert fp.distance(parked) > 0.29, (v.name, t)
    # two moving vehicles never overlap
    for t in (0.0, 7.3, 21.9):
        fps = [v.footprint_at(t) for v in w.moving]
        for i in range(len(fps)):
            for j in range(i + 1, len(fps)):
                assert not fps[i].intersects(fps[j]), (t, i, j)


def _one_car(speed: float = 10.0) -> MovingVehicle:
    """A car driving east along y = 8 m from x = -40 m (a 100 m route), ground at z = 0."""
    x = np.arange(-40.0, 60.0 + 1e-9, 1.0)
    xy = np.column_stack([x, np.full_like(x, 8.0)])
    tan = np.tile([1.0, 0.0], (len(x), 1))
    return MovingVehicle(
        "moving_car_0", "car", CAR_SIZE_M, speed, 1, 0.0, xy, tan, np.zeros(len(x)), x + 40.0
    )


def test_moving_vehicle_pose_and_wrap():
    car = _one_car()
    xy, tan, _ = car.pose_at(np.array([0.0, 2.5, 10.5]))
    np.testing.assert_allclose(xy, [[-40.0, 8.0], [-15.0, 8.0], [-35.0, 8.0]], atol=1e-9)
    np.testing.assert_allclose(tan, [[1.0, 0.0]] * 3)
    back = MovingVehicle(**{**car.__dict__, "direction": -1, "start_m": 50.0})
    xy, tan, _ = back.pose_at(np.array([0.0, 1.0]))
    np.testing.assert_allclose(xy, [[10.0, 8.0], [0.0, 8.0]], atol=1e-9)
    np.testing.assert_allclose(tan, [[-1.0, 0.0]] * 2)
    boxes = moving_boxes_at([car], 1.0)
    np.testing.assert_allclose(boxes.velocity_enu_mps, [[10.0, 0.0, 0.0]])
    np.testing.assert_allclose(boxes.z_m, [[-1.0, CAR_SIZE_M[2]]])
    # the analytic ray test agrees with the mesh
    o = np.array([[-30.0, 0.0, 1.0], [-30.0, 0.0, 1.0], [-30.0, 0.0, 3.0]])
    d = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    np.testing.assert_allclose(boxes.ray_hits(o, d), [8.0 - 0.9, np.inf, np.inf])


def test_a_scan_sees_a_moving_box_where_it_is_at_the_scan_time():
    model = Vlp16Model(range_noise_m=0.0)
    lsim = LidarSimulator(np.zeros((0, 3)), np.zeros((0, 3), int), ground_z_m=-5.0, model=model)
    car = _one_car()
    pos = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    times = [2.0, 6.0]  # the car's centre at x = -20 m, then x = +20 m
    extra = [moving_boxes_at([car], t).mesh() for t in times]
    ranges = lsim.scans(pos, np.zeros(2), np.random.default_rng(0), extra)
    d = model.directions  # (n_beams, n_az, 3) in the sensor frame: yaw 0 is ENU
    xs = []
    for r in ranges:
        pts = r[..., None] * d + pos[0]
        hit = (r > 0) & (pts[..., 2] > -4.9)  # not the ground
        assert hit.sum() > 50 and np.all(np.abs(pts[hit, 1] - 8.0) < 0.95)  # on the car
        xs.append(float(np.mean(pts[hit, 0])))
    assert xs[0] == pytest.approx(-20.0, abs=2.3) and xs[1] == pytest.approx(20.0, abs=2.3)
    # without the moving mesh the scan is the ground only, with the same noise draws
    noisy = Vlp16Model(range_noise_m=0.03)
    ls2 = LidarSimulator(np.zeros((0, 3)), np.zeros((0, 3), int), ground_z_m=-5.0, model=noisy)
    a = ls2.scans(pos, np.zeros(2), np.random.default_rng(1), extra)
    b = ls2.scans(pos, np.zeros(2), np.random.default_rng(1))
    same = (a == b).mean()
    assert 0.9 < same < 1.0


def test_gnss_blocking_by_a_moving_box_at_one_epoch_not_another():
    # the static world: one far building (the tracer needs a map); a bus drives past the receiver
    bmap = BuildingMap(
        [_box(300.0, 320.0, 300.0, 320.0, 10.0, "far")],
        ORIGIN,
        ground_height_m=GROUND_H,
        crop_radius_m=None,
    )
    tracer = ReflectionTracer(bmap, 100.0)
    x = np.arange(-60.0, 60.0 + 1e-9, 1.0)
    bus = MovingVehicle(
        "moving_bus_0",
        "bus",
        (11.0, 2.5, 4.4),
        5.0,
        1,
        0.0,
        np.column_stack([x, np.full_like(x, 4.0)]),
        np.tile([1.0, 0.0], (len(x), 1)),
        np.zeros(len(x)),
        x + 60.0,
    )
    rx = np.array([0.0, 0.0, 1.9])
    el = math.radians(15.0)
    north = np.array([[0.0, math.cos(el), math.sin(el)]])  # low satellite north, over the bus
    blocked_static, _, _ = tracer.trace(rx, north)
    assert not blocked_static[0]
    at_rx = moving_boxes_at([bus], 12.0)  # bus centre at x = 0: in the way
    away = moving_boxes_at([bus], 0.0)  # bus centre at x = -60 m
    assert tracer.trace(rx, north, at_rx)[0][0]
    assert not tracer.trace(rx, north, away)[0][0]
    # a south satellite reflects off the passing bus's side (NLOS-able geometry) with its
    # excess 2 d (n . u), d = 4 - 1.25 m; the wall's velocity is the bus's
    south = np.array([[0.0, -math.cos(el), math.sin(el)]])
    blocked, excess, normal, vel = tracer.trace_moving(rx, south, at_rx)
    assert not blocked[0]
    assert excess[0] == pytest.approx(2.0 * 2.75 * math.cos(el), abs=0.01)
    np.testing.assert_allclose(normal[0], [0.0, -1.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(vel[0], [5.0, 0.0, 0.0])
    assert np.isnan(tracer.trace(rx, south, away)[1][0])

"""LiDAR walls (plumb-plane MSAC), particle map matching (eq. 14), the map update and loop closure,
on small synthetic cities whose scans the simulator ray-casts (local ENU metres).

City A: four 30 m tall blocks around a crossing at the origin (streets 20 m wide along x and
y), plus a deck (z 30..34 m) over the east street. City B: one straight street along y between
two 400 m long walls (a canyon: nothing tells positions along it apart).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from shapely.geometry import Polygon

from urbannav_gtsam.geodesy import LocalFrame, ecef_to_lla, lla_to_ecef
from urbannav_gtsam.lidar.keyframes import Keyframe, KeyframeIndex, rot_z
from urbannav_gtsam.lidar.loop_closure import LoopCloser, LoopClosureConfig
from urbannav_gtsam.lidar.map_frontend import MapFrontEndConfig, MapMatchingFrontEnd
from urbannav_gtsam.lidar.map_matching import MapMatchConfig, ParticleMapMatcher
from urbannav_gtsam.lidar.walls import (
    fit_planes,
    fit_walls,
    sample_floor_points,
    sample_wall_points,
)
from urbannav_gtsam.maps import Building, BuildingMap
from urbannav_gtsam.records import GpsTime
from urbannav_gtsam.sim.lidar import LidarSimulator, Vlp16Model, ranges_to_points

ORIGIN = lla_to_ecef(np.radians(22.30), np.radians(114.18), 10.0)
FRAME = LocalFrame(ORIGIN)
MODEL = Vlp16Model(range_noise_m=0.03)
T0 = GpsTime(2300, 100000.0)

BLOCKS_A = [
    (-70, -10, -70, -10, 30.0),
    (10, 70, -70, -10, 30.0),
    (-70, -10, 10, 70, 30.0),
    (10, 50, 10, 70, 30.0),
]
DECK_A = (10, 120, -10, 10, 30.0, 34.0)  # E0, E1, N0, N1, bottom, top: over the east street
BLOCKS_B = [(-40, -10, -200, 200, 40.0), (10, 40, -200, 200, 40.0)]


def rect_lonlat(e0: float, e1: float, n0: float, n1: float) -> Polygon:
    enu = np.array([[e0, n0, 0.0], [e1, n0, 0.0], [e1, n1, 0.0], [e0, n1, 0.0]])
    lla = ecef_to_lla(FRAME.to_ecef(enu))
    return Polygon(np.column_stack([np.degrees(lla[:, 1]), np.degrees(lla[:, 0])]))


def make_map(blocks, deck=None) -> BuildingMap:
    bs = [
        Building(rect_lonlat(e0, e1, n0, n1), top, True, name=f"b{i}")
        for i, (e0, e1, n0, n1, top) in enumerate(blocks)
    ]
    if deck is not None:
        e0, e1, n0, n1, bottom, top = deck
        bs.append(Building(rect_lonlat(e0, e1, n0, n1), top, True, base_m=bottom, name="deck"))
    return BuildingMap(bs, ORIGIN, crop_radius_m=None)


@pytest.fixture(scope="module")
def city_a() -> BuildingMap:
    return make_map(BLOCKS_A, DECK_A)


@pytest.fixture(scope="module")
def city_b() -> BuildingMap:
    return make_map(BLOCKS_B)


def scan_enu(
    bmap: BuildingMap, pos: np.ndarray, yaw: float = 0.3, seed: int = 0, ground_z_m: float = 0.0
) -> np.ndarray:
    """A simulated scan at ``pos`` [m, ENU], as offsets from the sensor in ENU axes."""
    sim = LidarSimulator(bmap.vertices, bmap.triangles, ground_z_m=ground_z_m, model=MODEL)
    pts = ranges_to_points(
        sim.scan(np.asarray(pos, float), yaw, np.random.default_rng(seed)), MODEL
    )
    c, s = math.cos(yaw), math.sin(yaw)
    return pts.astype(float) @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]).T


def test_walls_are_the_mapped_facades(city_a: BuildingMap) -> None:
    """Every fitted wall lies on a mapped facade (plane within 0.15 m, direction within 1 deg);
    the ground and the deck's underside come out as horizontal surfaces, not walls."""
    pos = np.array([0.0, 0.0, 12.0])
    walls, floors = fit_planes(scan_enu(city_a, pos))
    assert len(walls) >= 4
    segs = city_a.walls
    for w in walls:
        mid = 0.5 * (w.segment[0] + w.segment[1]) + pos[:2]
        best = np.inf
        for a, b in segs:
            d = b - a
            n = np.array([-d[1], d[0]]) / np.linalg.norm(d)
            if abs(abs(float(n @ w.normal)) - 1.0) < 1 - math.cos(math.radians(1.0)):
                best = min(best, abs(float(n @ (mid - a))))
        assert best < 0.15, f"wall at {mid} is on no mapped facade"
        assert w.rmse_m < 0.1
    heights = sorted(f.height_m for f in floors)
    assert any(abs(h + 12.0) < 0.1 for h in heights)  # the ground, 12 m below
    assert len(sample_wall_points(walls, 15)) >= 4 * 10
    assert len(sample_floor_points(floors, 15)) > 0


def test_empty_and_nan_scans_give_no_walls() -> None:
    assert fit_walls(np.zeros((0, 3))) == []
    assert fit_planes(np.full((500, 3), np.nan)) == ([], [])
    assert len(sample_wall_points([], 10)) == 0


def test_matching_recovers_the_position(city_a: BuildingMap) -> None:
    """From 3 m off with a 3 m sigma, the match lands within 0.3 m, with a sigma under 1 m in
    both horizontal directions; the deck's underside fixes the height too."""
    truth = np.array([60.0, 0.0, 20.0])  # under the deck
    pts = scan_enu(city_a, truth)
    walls, floors = fit_planes(pts)
    m = ParticleMapMatcher(city_a, MapMatchConfig()).match(
        sample_wall_points(walls, 15),
        truth + [2.5, -1.8, 2.0],
        np.diag([9.0, 9.0, 4.0]),
        len(walls),
        sample_floor_points(floors, 15),
    )
    assert m.accepted, m.reason
    assert np.linalg.norm(m.position_enu_m[:2] - truth[:2]) < 0.3
    assert abs(m.position_enu_m[2] - truth[2]) < 0.3
    assert np.all(np.sqrt(np.linalg.eigvalsh(m.covariance_enu_m2[:2, :2])) < 1.0)
    assert m.covariance_enu_m2[2, 2] < 1.0
    assert np.isclose(m.weights.sum(), 1.0) and len(m.particles_enu_m) == len(m.weights)


def test_height_is_matched_on_overhead_surfaces_only_by_default(city_a: BuildingMap) -> None:
    """A drone above the roofs: with ``height_surfaces: all`` the roofs below fix its height (a
    roof is a building map's weakest coordinate: on the default city's seeds 4 and 7 they pulled
    the smoothed height 3-4 m off); by default ("overhead") only surfaces above the sensor do, so
    the height is left to the estimate (``vertical_sigma_m``). Under the deck it still is fixed."""
    above = np.array([0.0, -40.0, 40.0])  # over the street between blocks, 10 m above the roofs
    _, floors = fit_planes(scan_enu(city_a, above))
    fp = sample_floor_points(floors, 15)
    guess = above + [0.0, 0.0, 2.0]
    z_all, var_all = ParticleMapMatcher(
        city_a, MapMatchConfig(height_surfaces="all")
    )._match_height(fp, guess, 2.0)
    assert abs(z_all - above[2]) < 0.3 and var_all < 1.0  # the roofs below fix it
    default = ParticleMapMatcher(city_a, MapMatchConfig())
    z, var = default._match_height(fp, guess, 2.0)
    assert z == guess[2] and var == MapMatchConfig().vertical_sigma_m ** 2
    under = np.array([60.0, 0.0, 20.0])  # under the deck: its underside is overhead
    _, floors = fit_planes(scan_enu(city_a, under))
    z, var = default._match_height(sample_floor_points(floors, 15), under + [0, 0, 2.0], 2.0)
    assert abs(z - under[2]) < 0.3 and var < 1.0
    none = ParticleMapMatcher(city_a, MapMatchConfig(height_surfaces="none"))
    assert none._match_height(sample_floor_points(floors, 15), under, 2.0)[1] > 1e3


def test_canyon_leaves_the_along_street_direction_free(city_b: BuildingMap) -> None:
    """Two parallel walls fix the position across the street only: the match's sigma along the
    street is huge (no information is made up), across it under 1 m."""
    truth = np.array([0.0, 30.0, 15.0])
    walls = fit_walls(scan_enu(city_b, truth))
    m = ParticleMapMatcher(city_b, MapMatchConfig()).match(
        sample_wall_points(walls, 15), truth + [1.5, 2.0, 0.0], np.diag([9.0, 9.0, 4.0]), len(walls)
    )
    assert m.accepted, m.reason
    assert abs(m.position_enu_m[0] - truth[0]) < 0.3
    info = np.linalg.inv(m.covariance_enu_m2[:2, :2])  # what the graph sees
    assert np.sqrt(1.0 / info[1, 1]) > 100.0
    assert np.sqrt(1.0 / info[0, 0]) < 1.0


def test_no_match_without_walls_or_with_the_wrong_map(
    city_a: BuildingMap, city_b: BuildingMap
) -> None:
    """No walls: no match. Walls of a 20 m street against a map of a 40 m street: the best
    particle explains too few points, and no measurement is made (the paper's threshold)."""
    matcher = ParticleMapMatcher(city_a, MapMatchConfig())
    m = matcher.match(np.zeros((0, 3)), np.zeros(3), None, 0)
    assert not m.accepted and "too few walls" in m.reason
    m = matcher.match(np.full((50, 3), np.nan), np.zeros(3), None, 4)
    assert not m.accepted
    truth = np.array([0.0, 30.0, 15.0])
    walls = fit_walls(scan_enu(city_b, truth))
    wide = make_map([(-60, -20, -200, 200, 40.0), (20, 60, -200, 200, 40.0)])
    m = ParticleMapMatcher(wide, MapMatchConfig()).match(
        sample_wall_points(walls, 15), truth, np.diag([9.0, 9.0, 4.0]), len(walls)
    )
    assert not m.accepted and "explains" in m.reason


def _keyframes(
    bmap: BuildingMap, positions: list[np.ndarray], ground_z_m: float = 0.0
) -> KeyframeIndex:
    return KeyframeIndex(
        [
            Keyframe(
                T0.add(float(i)),
                scan_enu(bmap, p, seed=i, ground_z_m=ground_z_m).astype(np.float32),
            )
            for i, p in enumerate(positions)
        ]
    )


def test_frontend_adds_a_wall_the_map_lacks(city_a: BuildingMap) -> None:
    """A box standing in the real scene but not in the map: after three accepted matches that
    see it, its facade is added to the map (and the mapped walls are left alone)."""
    scene = make_map(
        [*BLOCKS_A, (-8.0, -3.0, 30.0, 60.0, 25.0)], DECK_A
    )  # a kiosk in the north street
    bmap = make_map(BLOCKS_A, DECK_A)
    n0 = len(bmap.walls)
    poses = [np.array([2.0, y, 12.0]) for y in (5.0, 7.0, 9.0, 11.0, 13.0)]
    kfs = _keyframes(scene, poses)
    fe = MapMatchingFrontEnd(kfs, bmap, MapFrontEndConfig(enabled=True, new_wall_min_views=3))
    for i, p in enumerate(poses):
        ecef = FRAME.to_ecef(p + [0.5, -0.4, 0.0])
        meas, view = fe.match(T0.add(float(i)), ecef, np.zeros(3), np.array([2.0, 2.0, 2.0]))
        assert view is not None and view.scan_enu_m is not None
        if meas is not None:
            assert np.linalg.norm(FRAME.to_enu(meas[0])[:2] - p[:2]) < 0.5
    assert fe.stats.accepted >= 3
    assert fe.stats.walls_added >= 1 and len(bmap.walls) > n0
    added = bmap.walls[n0:]
    mid = added.mean(axis=1)
    assert np.any((mid[:, 0] > -9.0) & (mid[:, 0] < -2.0) & (mid[:, 1] > 29.0) & (mid[:, 1] < 61.0))
    assert np.array_equal(bmap.walls[:n0], city_a.walls)


def test_keyframes_are_turned_by_the_heading_at_use(city_a: BuildingMap) -> None:
    """Keyframes kept in the level body frame and turned by a heading when used give the same
    match as ENU keyframes; before the heading covers a keyframe, it is skipped."""

    class Heading:
        def __init__(self, yaw: float, start: GpsTime) -> None:
            self.yaw, self.start = yaw, start

        def covers(self, t: GpsTime) -> bool:
            return t - self.start >= 0.0

        def heading_enu(self, t: GpsTime) -> float:
            return self.yaw if self.covers(t) else float("nan")

    yaw = 1.1
    poses = [np.array([2.0, y, 12.0]) for y in (-6.0, -4.0, 5.0)]
    enu = _keyframes(city_a, poses)
    body = KeyframeIndex(
        [
            Keyframe(k.time, (k.points.astype(float) @ rot_z(-yaw).T).astype(np.float32))
            for k in enu.keyframes
        ],
        heading=Heading(yaw, T0.add(1.0)),
    )
    cfg = MapFrontEndConfig(enabled=True, update_map=False)
    fe_enu, fe_body = MapMatchingFrontEnd(enu, city_a, cfg), MapMatchingFrontEnd(body, city_a, cfg)
    for i, p in enumerate(poses):
        t, x = T0.add(float(i)), FRAME.to_ecef(p + [0.6, -0.5, 0.0])
        a, _ = fe_enu.match(t, x, np.zeros(3), np.full(3, 2.0))
        b, view = fe_body.match(t, x, np.zeros(3), np.full(3, 2.0))
        if i == 0:
            assert b is None and view is None and fe_body.stats.rejected["no heading yet"] == 1
            continue
        assert (
            a is not None and b is not None
        )  # the same walls (up to MSAC's draws): the same place
        assert np.linalg.norm(FRAME.to_enu(a[0])[:2] - FRAME.to_enu(b[0])[:2]) < 0.15
        assert np.linalg.norm(FRAME.to_enu(b[0])[:2] - p[:2]) < 0.3


def test_loop_closure_accepts_a_true_loop_and_rejects_the_rest(
    city_a: BuildingMap, city_b: BuildingMap
) -> None:
    cfg = LoopClosureConfig(enabled=True, min_time_gap_s=1.0, attempt_every_s=0.0)
    old, new = np.array([0.0, -5.0, 12.0]), np.array([6.0, 3.0, 12.0])
    kfs = _keyframes(city_a, [old, new])
    lc = LoopCloser(kfs, cfg)
    assert lc.close(0, T0, old, None) is None  # the first state: recorded, nothing to close
    guess = new + [1.2, -0.8, 0.0]  # the graph's estimate of the new state is 1.4 m off
    found = lc.close(1, T0.add(1.0), guess, lambda ks: np.array([old for _ in ks]))
    assert found is not None, lc.stats.candidates[-1].reason
    j, delta, _ = found
    assert j == 0 and np.linalg.norm(delta[:2] - (new - old)[:2]) < 0.2
    assert lc.stats.as_dict()["accepted"] == 1
    # a canyon's parallel walls (the ground out of range): nothing fixes the position along the street
    # (rejected by its fitness already; with the other checks opened up, by the degeneracy check)
    kb = _keyframes(
        city_b, [np.array([0.0, 0.0, 15.0]), np.array([0.0, 8.0, 15.0])], ground_z_m=-500.0
    )
    open_cfg = cfg.model_copy(
        update={"min_fitness": 0.01, "max_rmse_m": 10.0, "max_correction_m": 100.0}
    )
    for c in (cfg, open_cfg):
        lc = LoopCloser(kb, c)
        lc.close(0, T0, np.array([0.0, 0.0, 15.0]), None)
        assert (
            lc.close(1, T0.add(1.0), np.array([0.0, 8.0, 15.0]), lambda ks: np.zeros((len(ks), 3)))
            is None
        )
    assert "degenerate" in lc.stats.candidates[-1].reason
    # nothing within range over open ground
    empty = KeyframeIndex(
        [Keyframe(T0, np.zeros((5, 3), np.float32)), Keyframe(T0.add(1.0), np.zeros((5, 3)))]
    )
    lc = LoopCloser(empty, cfg)
    lc.close(0, T0, np.zeros(3), None)
    assert lc.close(1, T0.add(1.0), np.zeros(3), lambda ks: np.zeros((len(ks), 3))) is None
    assert "too few points" in lc.stats.candidates[-1].reason


def test_estimator_position_and_loop_factors() -> None:
    """A map-match position pulls the estimate; a loop closure must point at an earlier epoch."""
    from urbannav_gtsam.estimator.config import FgoConfig
    from urbannav_gtsam.estimator.fgo import FactorGraphEstimator
    from urbannav_gtsam.records import PseudorangeSet

    est = FactorGraphEstimator(FgoConfig(batch={"every_n_epochs": 0, "final": False}))
    p0 = FRAME.to_ecef(np.array([0.0, 0.0, 10.0]))
    est.add_epoch(PseudorangeSet.empty(T0), p0, {"G": 0.0}, np.eye(3) * 100.0)
    target = FRAME.to_ecef(np.array([5.0, 0.0, 10.0]))
    e = est.add_epoch(PseudorangeSet.empty(T0.add(1.0)), position=(target, np.eye(3) * 0.01))
    assert np.linalg.norm(e.pos_ecef_m - target) < 0.5 and est.map_matches == 1
    with pytest.raises(ValueError, match="not an earlier epoch"):
        est.add_epoch(PseudorangeSet.empty(T0.add(2.0)), loops=[(5, np.zeros(3), np.eye(3))])


def test_walls_in_a_real_hong_kong_street_frame(shared_data) -> None:
    """A real HDL-32E frame from a Hong Kong street (UrbanNav, 64,672 points): the plumb-plane
    MSAC finds several facades, each a thin plane, and the road as a horizontal surface about
    2 m below the roof-mounted sensor."""
    path = shared_data / "lidar_scans" / "urbannav_frame" / "hk_street_hdl32.pcd"
    if not path.is_file():
        pytest.skip(f"{path} not found: real-frame wall check skipped")
    from urbannav_gtsam.lidar.scan_files import read_scan_file

    walls, floors = fit_planes(read_scan_file(path).astype(float))
    assert len(walls) >= 6
    assert all(w.rmse_m < 0.2 and w.top_m - w.bottom_m >= 2.0 for w in walls)
    assert sum(w.length_m for w in walls) > 100.0
    assert any(-2.5 < f.height_m < -1.5 for f in floors)


def test_full_fusion_without_scans_is_a_clear_error(shared_data) -> None:
    """The TST drive has no raw scans, and scans made from the truth never enter a replay: the
    full preset refuses with an error naming the dataset and the way out (simulate a drive)."""
    folder = shared_data / "urbannav_hk_tst_20190428"
    if not (folder / "lidar_odometry").is_dir():
        pytest.skip(
            f"{folder} (UrbanNav TST) not found: the no-scans check needs a dataset without scans"
        )
    from urbannav_gtsam.config import load_config
    from urbannav_gtsam.datasets import DatasetError, open_dataset
    from urbannav_gtsam.pipeline import Replay

    with pytest.raises(
        DatasetError,
        match=r"urbannav_hk_tst_20190428: full needs raw LiDAR scans.*urbannav simulate --platform car",
    ):
        Replay(open_dataset(folder), load_config("full"))

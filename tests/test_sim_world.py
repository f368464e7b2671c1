"""The simulated world differs from the map (issue 13): short flights and drives only."""

from __future__ import annotations

import hashlib
import json
import logging
import math

import numpy as np
import pytest
import shapely

from urbannav_gtsam.datasets import open_dataset
from urbannav_gtsam.geodesy import LocalFrame, ecef_to_lla, lla_to_ecef
from urbannav_gtsam.sim import PathError, SimConfig, simulate
from urbannav_gtsam.sim.city import DEFAULT_ORIGIN_LLA
from urbannav_gtsam.sim.scenario import LidarSimSettings
from urbannav_gtsam.sim.world import MapErrorSettings

SHORT = {"seed": 7, "duration_s": 25.0, "lidar": LidarSimSettings(rate_hz=2.0)}


def _footprints(path, origin):
    from urbannav_gtsam.maps import BuildingMap

    bmap = BuildingMap.from_file(
        path, origin, ground_height_m=5.0, crop_radius_m=None, use_cache=False
    )
    return {str(n): (p, t) for n, p, t in zip(bmap.names, bmap.footprints_enu, bmap.top_z)}


def test_world_differs_from_the_map_and_the_replay_reads_only_the_map(tmp_path):
    out = tmp_path / "w"  # 60 s: over the park and into the canyon (where vehicles park)
    simulate(
        out, SimConfig(**{**SHORT, "duration_s": 60.0, "lidar": LidarSimSettings(rate_hz=1.0)})
    )
    meta = json.loads((out / "scenario.json").read_text())
    assert meta["map_error"]["mode"] == "realistic" and meta["world"]["differs_from_map"]
    assert meta["platform"] == "uav"
    origin = np.asarray(meta["origin_ecef_m"])
    world = _footprints(out / "world" / "world.geojson", origin)
    city = _footprints(out / "buildings" / "city.geojson", origin)
    moved = [
        math.dist(world[n][0].centroid.coords[0], city[n][0].centroid.coords[0])
        for n in city
        if n in world
    ]
    roof = [world[n][1] - city[n][1] for n in city if n in world]
    assert len(moved) >= 0.9 * len(city) and min(moved) >= 0.45 and max(moved) <= 1.05
    assert 1.0 < float(np.sqrt(np.mean(np.square(roof)))) < 4.5
    summary = json.loads((out / "world" / "world.json").read_text())
    assert summary["demolished"] and all(n not in world for n in summary["demolished"])
    assert summary["new"] and all(n in world and n not in city for n in summary["new"])
    kinds = {n.split("_")[1] for n in world if n.startswith("clutter_")}
    assert kinds == {"bus", "car", "tree", "pole"}, kinds
    # the designed flight stays clear of the world; the clutter stays below it
    truth = open_dataset(out).truth
    enu = LocalFrame(origin).to_enu(truth.pos_ecef_m)
    clutter_top = max(t for n, (_, t) in world.items() if n.startswith("clutter_"))
    assert clutter_top <= 12.5 < enu[:, 2].min() - 5.0
    pts = shapely.points(enu[:, :2])
    for n, (poly, top) in world.items():
        assert not np.any(shapely.contains(poly, pts) & (enu[:, 2] < top)), n
    # the estimator's dataset points at the map, never at the world
    ds = open_dataset(out)
    assert ds.buildings == out / "buildings" / "city.geojson" and ds.platform == "uav"
    # a UAV carries a barometer: pressure altitude = height + a drifting offset + 0.3 m noise
    from urbannav_gtsam.datasets.barometer import read_barometer

    baro = list(read_barometer(ds.barometer))
    assert len(baro) == 601 and abs(baro[0].time - ds.truth.times[0]) < 1e-3  # 10 Hz, 60 s
    h = ecef_to_lla(ds.truth.pos_ecef_m)[:, 2]
    off = np.array([b.pressure_altitude_m for b in baro[::10]]) - h
    assert np.std(np.diff(off)) < 0.6 and abs(np.mean(off)) < 150.0  # noise; offset ~30 m rms


#: sha256 (first 16 hex) of a seed-7, 25 s, 2 Hz LiDAR simulation before the world existed
#: (main at b1cf429; the GNSS files and the truth's time tags as of simulator v7, whose epochs
#: are tagged at a fixed offset from the GPS second): map_error "none" must give the very same
#: data files.
PERFECT_MAP_FILES = {
    "buildings/city.geojson": "76906809133ee83c",
    "compass/heading.csv": "a22bf2d1ba41dd05",
    "gnss/sim.nav": "38b4ae49bdffc2ed",
    "gnss/sim.obs": "dbeb5a2f66bde037",
    "groundtruth/satellites.csv": "7d84709300f57d54",
    "groundtruth/truth_llh.csv": "c13653a6ef14a051",
    "groundtruth/truth_tum.txt": "b6ed8fd885744479",
    "lidar/scans_00000.npz": "b77be06be399f05a",
    "lidar/sensor.json": "ed0e273d77488851",
}


def test_map_error_none_reproduces_the_perfect_map_dataset(tmp_path):
    out = tmp_path / "none"
    simulate(out, SimConfig(**SHORT, map_error="none"))
    got = {
        rel: hashlib.sha256((out / rel).read_bytes()).hexdigest()[:16] for rel in PERFECT_MAP_FILES
    }
    assert got == PERFECT_MAP_FILES
    assert not (out / "world").exists()
    meta = json.loads((out / "scenario.json").read_text())
    assert meta["map_error"]["mode"] == "none" and not meta["world"]["differs_from_map"]
    # the realistic world changes what the sensors saw, not the truth or the compass
    real = tmp_path / "real"
    simulate(real, SimConfig(**SHORT))
    for rel in ("groundtruth/truth_llh.csv", "compass/heading.csv", "buildings/city.geojson"):
        assert (real / rel).read_bytes() == (out / rel).read_bytes(), rel
    assert (real / "gnss/sim.obs").read_bytes() != (out / "gnss/sim.obs").read_bytes()


def test_map_error_settings_accept_a_bare_mode_and_check_ranges():
    assert MapErrorSettings.model_validate("none").mode == "none"
    assert SimConfig.model_validate({"map_error": "none"}).map_error.mode == "none"
    with pytest.raises(ValueError):
        MapErrorSettings(shift_m=(1.0, 0.5))


def _canyon_drive_csv(path, bad_rows: int = 0):
    """A 20 s drive along the procedural canyon's south lane, road 0.2 m above the ground
    (a car's path: below the UAV's 1 m floor), as a week,tow,lat,lon,h CSV."""
    lat, lon, h = DEFAULT_ORIGIN_LLA
    frame = LocalFrame(lla_to_ecef(math.radians(lat), math.radians(lon), h))
    t = np.arange(0.0, 21.0)
    enu = np.column_stack([-90.0 + 8.0 * t, np.full_like(t, -5.0), np.full_like(t, 0.2)])
    lla = ecef_to_lla(frame.to_ecef(enu))
    rows = [
        f"2400,{266400 + k:.1f},{math.degrees(p[0]):.9f},{math.degrees(p[1]):.9f},{p[2]:.3f}\n"
        for k, p in enumerate(lla)
    ]
    for k in range(bad_rows):
        rows.insert(3 + 4 * k, f"2400,{266400.5 + k:.1f},,,\n")
    path.write_text("".join(rows))
    return path


def test_car_platform_drives_a_road_path(tmp_path, caplog):
    path = _canyon_drive_csv(tmp_path / "drive.csv", bad_rows=2)
    cfg = SimConfig(seed=3, lidar=LidarSimSettings(rate_hz=2.0))
    with pytest.raises(PathError, match="--platform car"):
        simulate(tmp_path / "uav", cfg, path=path)
    out = tmp_path / "car"
    with caplog.at_level(logging.WARNING, logger="urbannav_gtsam.datasets"):
        simulate(out, cfg.model_copy(update={"platform": "car"}), path=path)
    assert any("skipped 2 of 23 rows" in r.getMessage() for r in caplog.records)
    meta = json.loads((out / "scenario.json").read_text())
    assert meta["platform"] == "car"
    ds = open_dataset(out)
    assert ds.platform == "car" and ds.barometer is None  # a car carries no barometer
    enu = LocalFrame(ds.origin_ecef_m).to_enu(ds.truth.pos_ecef_m)
    assert np.allclose(enu[:, 2], 0.2 + 1.9, atol=0.05)  # the sensor head above the road
    # the road is in the scans: returns below the sensor at about its height
    from urbannav_gtsam.sim.lidar import SimScanReader

    scan = next(iter(SimScanReader(ds.lidar_scans)))
    z = scan.points[:, 2]
    assert np.sum(np.abs(z + 1.9) < 0.15) > 500
    # clutter stays off the lane the car drove
    world = _footprints(out / "world" / "world.geojson", ds.origin_ecef_m)
    lane = shapely.LineString(enu[:, :2])
    near = [n for n, (p, _) in world.items() if n.startswith("clutter_") and p.distance(lane) < 1.4]
    assert not near


def test_tst_drive_resimulated_as_a_car(shared_data, tmp_path):
    """The real TST drive's truth CSV and its KML map make a labelled simulated car dataset
    (the first 30 s; the whole drive replays with ``urbannav replay DIR --config full``)."""
    tst = shared_data / "urbannav_hk_tst_20190428"
    path, kml = tst / "groundtruth" / "span_cpt_llh.csv", tst / "buildings" / "tst_buildings.kml"
    if not (path.is_file() and kml.is_file()):
        pytest.skip(f"{tst} lacks the truth CSV or the KML")
    out = tmp_path / "tst"
    cfg = SimConfig(
        duration_s=30.0,
        platform="car",
        building_height_offset_m=-3.0,
        lidar=LidarSimSettings(rate_hz=1.0),
    )
    summary = simulate(out, cfg, city=kml, path=path)
    assert summary.epochs == 31 and summary.scans == 31 and summary.mean_points_per_scan > 5000
    ds = open_dataset(out)
    assert ds.platform == "car" and ds.buildings == out / "buildings" / kml.name
    assert ds.satellite_truth and (out / "world" / "world.geojson").is_file()
    assert ds.building_height_offset_m == -3.0  # the estimator reads the map on the same datum


def test_batch_sweeps_pass_the_world_and_platform_settings():
    """``urbannav batch`` entries reach the new SimConfig fields through ``sim:``."""
    from urbannav_gtsam.batch.spec import SimulateEntry

    entry = SimulateEntry(seeds=[1], sim={"map_error": "none", "platform": "car"})
    cfg = entry.sim_config(1)
    assert cfg.map_error.mode == "none" and cfg.platform == "car"
    tuned = SimulateEntry(sim={"map_error": {"buses_per_km": 0.0, "roof_sigma_m": 1.0}})
    assert tuned.sim_config(0).map_error.buses_per_km == 0.0
    with pytest.raises(ValueError, match="map_error"):
        SimulateEntry(sim={"map_error": {"mode": "perfect"}})

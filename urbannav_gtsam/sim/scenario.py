"""Simulate a whole scenario into a dataset folder that ``urbannav replay`` reads.

Layout of the output folder (every file deterministic in the seed: same seed, same bytes)::

    scenario.json                 settings, origin, start time, per-region statistics, layout
    gnss/sim.obs                  RINEX 3.04 observations (C/D/S per system), GPST time tags
    gnss/sim.nav (or the given)   RINEX 3.04 broadcast ephemerides (built-in nominal constellation)
    buildings/city.geojson        the building map (procedural city; or a copy of the given file):
                                  what the estimator reads
    world/world.geojson           the world the sensors saw (the map with its errors, buildings it
                                  lacks and street clutter; ``map_error`` "realistic"); never read
                                  by the replay, only by scoring (absent with ``map_error`` "none")
    world/world.json              what the world changed against the map (urbannav_gtsam.sim.world),
                                  with the moving vehicles (count, speeds, route lengths per kind;
                                  world.geojson holds the static world only)
    groundtruth/truth_llh.csv     week,tow,lat_deg,lon_deg,h_m,region at the GNSS epochs
    groundtruth/truth_tum.txt     TUM at the LiDAR rate: UNIX time, ENU x y z [m] at the origin, yaw quaternion
    groundtruth/satellites.csv    per epoch and satellite: los / nlos / blocked, measured, excess, error, C/N0
    lidar/sensor.json, scans_*.npz   simulated VLP-16 range images (see urbannav_gtsam.sim.lidar)
    compass/heading.csv           week,tow,heading_deg (from north, clockwise),sigma_deg
    barometer/pressure.csv        week,tow,pressure_altitude_m,sigma_m (platform uav only)

Everything here is SIMULATED; scenario.json says so and lists what is and is not modelled.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import shutil
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from urbannav_gtsam.atomic import atomic_write_text
from urbannav_gtsam.geodesy import LocalFrame, ecef_to_lla, lla_to_ecef
from urbannav_gtsam.gnss.corrections import KLOBUCHAR_DEFAULT
from urbannav_gtsam.records import GpsTime
from urbannav_gtsam.sim.city import DEFAULT_ORIGIN_LLA, procedural_city, write_city
from urbannav_gtsam.sim.constellation import ephemerides, nominal_constellation
from urbannav_gtsam.sim.gnss import (
    GnssSimConfig,
    GnssSimulator,
    SatelliteOrbits,
    SimEpoch,
    SimulationError,
)
from urbannav_gtsam.sim.path import (
    CHALLENGED,
    DENIED,
    FRIENDLY,
    FlightPath,
    PathError,
    designed_path,
    path_from_file,
)
from urbannav_gtsam.sim.rinex_writer import write_nav, write_obs
from urbannav_gtsam.sim.world import MapErrorSettings, World, build_world, road_surface

log = logging.getLogger("urbannav_gtsam.sim")

SCENARIO_FILE = "scenario.json"
GENERATOR = "urbannav-gtsam simulator"
#: Bumped when the simulator's output for a given seed changes (invalidates cached scenarios).
# 2: facade recesses; 3: the return leg passes the canyon entrance again (loop closure);
# 4: the sensors see a world that differs from the map (map_error "realistic" by default);
# 5: a UAV carries a barometer (barometer/pressure.csv);
# 6: moving traffic (map_error moving_share of the buses and cars drive their lanes; GNSS and
#    LiDAR see them where they are at each epoch and scan)
# 7: the GNSS epochs are tagged at a fixed offset from the GPS second, written at RINEX's full
#    0.1 us, and the clock drifts inside the pseudoranges (the tags followed the clock, rounded
#    to 1 us: a 300 m step on every satellite each time the clock crossed a microsecond)
SIM_VERSION = 7
UNIX_TO_GPS_EPOCH_S = 315964800.0
LEAP_S = 18.0


class LidarSimSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")
    enabled: bool = True
    rate_hz: float = Field(10.0, gt=0, le=20)
    range_noise_m: float = Field(0.03, ge=0)
    max_range_m: float = Field(100.0, gt=0)


class CompassSimSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")
    rate_hz: float = Field(10.0, gt=0)
    noise_deg: float = Field(1.0, ge=0, description="white noise 1-sigma [deg]")
    bias0_deg: float = Field(1.0, ge=0, description="1-sigma initial bias [deg]")
    bias_walk_deg_per_sqrt_s: float = Field(
        0.05, ge=0, description="bias random walk [deg/sqrt(s)]"
    )


class BarometerSimSettings(BaseModel):
    """A drone's barometer (MS5611 / BMP388 class on a flight controller), platform uav only.

    reading = ellipsoidal height + bias(t) + white noise, at ``rate_hz``. The white noise
    (``noise_m``, 0.3 m) is the in-flight figure (prop wash and airflow over the port; the sensor
    alone resolves ~0.1 m). The bias: an offset of the pressure altitude from the ellipsoidal
    height (the unknown sea-level pressure, 1 hPa ~ 8.3 m, and the geoid; ``bias0_m``, 1-sigma
    30 m), a weather trend (``drift_mps``, 1-sigma 3 mm/s: 1.3 hPa per hour) and a thermal random
    walk (``bias_walk_m_per_sqrt_s``, 0.01 m/sqrt(s): ~0.25 m over 10 minutes). Not modelled:
    the scale error of pressure altitude against geometric height (a few % of the height
    change with the air temperature off the standard atmosphere), ground effect, dynamic
    pressure with airspeed."""

    model_config = ConfigDict(extra="forbid")
    enabled: bool = True
    rate_hz: float = Field(10.0, gt=0, le=100)
    noise_m: float = Field(0.3, ge=0, description="white noise 1-sigma [m]")
    bias0_m: float = Field(30.0, ge=0, description="1-sigma of the initial offset [m]")
    drift_mps: float = Field(0.003, ge=0, description="1-sigma of the linear bias trend [m/s]")
    bias_walk_m_per_sqrt_s: float = Field(0.01, ge=0, description="bias random walk [m/sqrt(s)]")


class SimConfig(BaseModel):
    """Everything that defines a simulated scenario (with the city, path and nav inputs)."""

    model_config = ConfigDict(extra="forbid")
    seed: int = 0
    duration_s: float | None = Field(
        None, gt=0, description="truncate the path to this many seconds"
    )
    start_week: int = Field(
        2400, ge=0, description="GPS week of the start (built-in constellation)"
    )
    start_tow_s: float = Field(
        266400.0, ge=0, lt=604800, description="GPS time of week of the start [s]"
    )
    ground_height_m: float = Field(
        DEFAULT_ORIGIN_LLA[2], description="ellipsoidal ground height of the origin [m]"
    )
    building_height_offset_m: float = Field(
        0.0,
        description="datum offset added to a building file's ABSOLUTE heights to reach the "
        "WGS84 ellipsoid [m] (e.g. Hong Kong mean-sea-level KML: the estimator's "
        "datum relation, -2.95 for UrbanNav TST); the simulated dataset hands it to the estimator; "
        "relative heights ignore it",
    )
    gnss: GnssSimConfig = Field(default_factory=GnssSimConfig)
    lidar: LidarSimSettings = Field(default_factory=LidarSimSettings)
    compass: CompassSimSettings = Field(default_factory=CompassSimSettings)
    barometer: BarometerSimSettings = Field(
        default_factory=BarometerSimSettings, description="platform uav only"
    )
    map_error: MapErrorSettings = Field(
        default_factory=MapErrorSettings,
        description="how the world the sensors see differs from the map ('none': a perfect map)",
    )
    platform: Literal["uav", "car"] = Field(
        "uav",
        description="uav: the path is the sensor's; car: the path is the road, the sensor head "
        "(GNSS antenna and LiDAR) car_sensor_height_m above it",
    )
    car_sensor_height_m: float = Field(
        1.9, gt=0, le=5, description="car: the sensor head above the road [m]"
    )


@dataclass
class SimSummary:
    """What :func:`simulate` wrote and measured (``regions``: per-region GNSS statistics)."""

    out_dir: Path
    epochs: int
    duration_s: float
    regions: dict
    scans: int
    mean_points_per_scan: float
    runtime_s: float
    files: list[str] = field(default_factory=list)
    timings_s: dict[str, float] = field(
        default_factory=dict
    )  # per stage (never written to the files)


def _rngs(seed: int) -> dict[str, np.random.Generator]:
    names = ("constellation", "gnss", "lidar", "compass", "world", "barometer")  # add at the end
    return dict(
        zip(
            names,
            (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(len(names))),
        )
    )


def _city(
    city: Literal["procedural"] | Path, seed: int, ground_h: float, out: Path
) -> tuple[Path, np.ndarray]:
    """Write or copy the building file into ``out/buildings``; returns (file, origin ECEF)."""
    bdir = out / "buildings"
    bdir.mkdir(parents=True, exist_ok=True)
    if city == "procedural":
        lat, lon, _ = DEFAULT_ORIGIN_LLA
        path = write_city(bdir / "city.geojson", procedural_city(seed), (lat, lon, ground_h))
        return path, lla_to_ecef(math.radians(lat), math.radians(lon), ground_h)
    from urbannav_gtsam.maps.readers import read_buildings

    src = Path(city)
    buildings = read_buildings(src)  # BuildingFileError names the file
    cents = np.array(
        [[b.footprint_lonlat.centroid.x, b.footprint_lonlat.centroid.y] for b in buildings]
    )
    lon, lat = np.median(cents, axis=0)
    dst = bdir / src.name
    shutil.copyfile(src, dst)
    return dst, lla_to_ecef(math.radians(lat), math.radians(lon), ground_h)


def _check_path(fp: FlightPath, bmap, where: str, car: bool = False, what: str = "") -> None:
    """The path must stay within the map's extent (+300 m) and outside buildings (of ``what``:
    the map or the world); a UAV's at least 1 m above the ground (a car's is on its road)."""
    lo, hi = bmap.bounds_enu
    margin = 300.0
    out = (
        (fp.pos_enu_m[:, 0] < lo[0] - margin)
        | (fp.pos_enu_m[:, 0] > hi[0] + margin)
        | (fp.pos_enu_m[:, 1] < lo[1] - margin)
        | (fp.pos_enu_m[:, 1] > hi[1] + margin)
    )
    if np.any(out):
        k = int(np.flatnonzero(out)[0])
        e, n, _ = fp.pos_enu_m[k]
        raise PathError(
            f"{where}: the path leaves the building map at t = {fp.t_s[k]:.1f} s (E {e:.0f} m, "
            f"N {n:.0f} m from the map origin; the map spans E {lo[0]:.0f}..{hi[0]:.0f}, "
            f"N {lo[1]:.0f}..{hi[1]:.0f} m)"
        )
    inside = bmap.inside(fp.pos_enu_m)
    if np.any(inside):
        k = int(np.flatnonzero(inside)[0])
        raise PathError(
            f"{where}: the path enters a building{what} at t = {fp.t_s[k]:.1f} s "
            f"(ENU {np.round(fp.pos_enu_m[k], 1).tolist()} m)"
        )
    if not car and np.any(fp.pos_enu_m[:, 2] < 1.0):
        k = int(np.flatnonzero(fp.pos_enu_m[:, 2] < 1.0)[0])
        raise PathError(
            f"{where}: the path is below 1 m above ground at t = {fp.t_s[k]:.1f} s "
            "(a car's path? simulate it with --platform car)"
        )


def _start_time(orbits: SatelliteOrbits) -> GpsTime:
    """A start inside a given navigation file's span: its median time of ephemeris (whole second)."""
    toes = sorted(float(orbits.nav.eph[k].toe.time) for k in range(orbits.nav.n))
    since = toes[len(toes) // 2] - UNIX_TO_GPS_EPOCH_S
    week = int(since // 604800)
    return GpsTime(week, float(round(since - week * 604800)))


def _write_truth(
    out: Path,
    fp: FlightPath,
    tags: list[GpsTime],
    t_s: np.ndarray,
    regions: np.ndarray,
    frame: LocalFrame,
    start: GpsTime,
    lidar_rate: float,
) -> None:
    gdir = out / "groundtruth"
    gdir.mkdir(parents=True, exist_ok=True)
    pos, _, _ = fp.at(t_s)
    lla = ecef_to_lla(frame.to_ecef(pos))
    lines = [
        "# SIMULATED truth (urbannav-gtsam simulator): week,tow [GPST s],lat_deg,lon_deg,h_m (ellipsoidal),region\n"
    ]
    for tag, (la, lo, h), reg in zip(tags, lla, regions):
        lines.append(
            f"{tag.week},{tag.tow:.7f},{math.degrees(la):.9f},{math.degrees(lo):.9f},{h:.4f},{reg}\n"
        )
    atomic_write_text(gdir / "truth_llh.csv", "".join(lines))
    t_l = np.arange(0.0, fp.duration_s + 1e-9, 1.0 / lidar_rate)
    p_l, _, yaw = fp.at(t_l)
    unix0 = (start.week * 604800.0 + start.tow) + UNIX_TO_GPS_EPOCH_S - LEAP_S
    header = (
        "# SIMULATED truth: UNIX time [s], x y z [m] in ENU at the scenario origin, quaternion of the yaw "
        "(body x = flight direction, z up)\n"
    )
    lines = [header]
    for tt, p, y in zip(t_l, p_l, yaw):
        lines.append(
            f"{unix0 + tt:.4f} {p[0]:.4f} {p[1]:.4f} {p[2]:.4f} 0 0 {math.sin(y / 2):.8f} {math.cos(y / 2):.8f}\n"
        )
    atomic_write_text(gdir / "truth_tum.txt", "".join(lines))


def _write_satellites(out: Path, epochs: list[SimEpoch]) -> None:
    lines = ["week,tow,sat,label,measured,excess_m,error_m,cn0_dbhz,elevation_deg,azimuth_deg\n"]
    for ep in epochs:
        for lab in ep.labels:
            ex = "" if not math.isfinite(lab.excess_m) else f"{lab.excess_m:.3f}"
            er = "" if not math.isfinite(lab.error_m) else f"{lab.error_m:.3f}"
            lines.append(
                f"{ep.tag.week},{ep.tag.tow:.7f},{lab.sat_id},{lab.label},{int(lab.measured)},{ex},{er},"
                f"{lab.cn0_dbhz:.2f},{lab.elevation_deg:.3f},{lab.azimuth_deg:.3f}\n"
            )
    atomic_write_text(out / "groundtruth" / "satellites.csv", "".join(lines))


def _write_compass(
    out: Path, fp: FlightPath, start: GpsTime, cfg: CompassSimSettings, rng: np.random.Generator
) -> None:
    t = np.arange(0.0, fp.duration_s + 1e-9, 1.0 / cfg.rate_hz)
    _, _, yaw = fp.at(t)
    heading = 90.0 - np.degrees(yaw)  # from north, clockwise
    dt = 1.0 / cfg.rate_hz
    bias = rng.normal(0.0, cfg.bias0_deg) + np.cumsum(
        rng.normal(0.0, cfg.bias_walk_deg_per_sqrt_s * math.sqrt(dt), len(t))
    )
    meas = np.mod(heading + bias + rng.normal(0.0, cfg.noise_deg, len(t)), 360.0)
    header = "# SIMULATED compass: week,tow [GPST s],heading_deg (from north, clockwise),sigma_deg"
    _write_series(out / "compass" / "heading.csv", header, start, t, meas, cfg.noise_deg)


def _write_barometer(
    out: Path,
    fp: FlightPath,
    start: GpsTime,
    frame: LocalFrame,
    cfg: BarometerSimSettings,
    rng: np.random.Generator,
) -> None:
    """``barometer/pressure.csv``: pressure altitude [m] = ellipsoidal height + bias + noise
    (:class:`BarometerSimSettings`)."""
    t = np.arange(0.0, fp.duration_s + 1e-9, 1.0 / cfg.rate_hz)
    pos, _, _ = fp.at(t)
    h = ecef_to_lla(frame.to_ecef(pos))[:, 2]
    dt = 1.0 / cfg.rate_hz
    bias = (
        rng.normal(0.0, cfg.bias0_m)
        + rng.normal(0.0, cfg.drift_mps) * t
        + np.cumsum(rng.normal(0.0, cfg.bias_walk_m_per_sqrt_s * math.sqrt(dt), len(t)))
    )
    meas = h + bias + rng.normal(0.0, cfg.noise_m, len(t))
    header = (
        "# SIMULATED barometer: week,tow [GPST s],pressure_altitude_m (ellipsoidal height + "
        "drifting offset),sigma_m"
    )
    _write_series(out / "barometer" / "pressure.csv", header, start, t, meas, cfg.noise_m)


def _write_series(
    path: Path, header: str, start: GpsTime, t: np.ndarray, values: np.ndarray, sigma: float
) -> None:
    """A simulated sensor's CSV: the header line, then ``week,tow,value,sigma`` per sample
    (``t`` [s] after ``start``; value and sigma to 3 decimals), written atomically."""
    lines = [header + "\n"]
    for tt, v in zip(t, values):
        g = start.add(float(tt))
        lines.append(f"{g.week},{g.tow:.4f},{v:.3f},{sigma:.3f}\n")
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, "".join(lines))


def _geometric_regions(epochs: list[SimEpoch]) -> np.ndarray:
    """Region labels from what the sky allowed: denied < 4 measurements; challenged with NLOS
    share >= 10 % or >= 30 % of the satellites above the mask blocked; friendly otherwise."""
    out = []
    for ep in epochs:
        n_above = len(ep.labels)
        blocked = sum(lab.label != "los" for lab in ep.labels)
        if ep.n_measured < 4:
            out.append(DENIED)
        elif ep.n_nlos >= 0.1 * max(ep.n_measured, 1) or blocked >= 0.3 * max(n_above, 1):
            out.append(CHALLENGED)
        else:
            out.append(FRIENDLY)
    return np.asarray(out)


def region_stats(epochs: list[SimEpoch], regions: np.ndarray) -> dict:
    """Per region: epochs, measured satellites (mean/min), NLOS share of the measured, blocked share."""
    stats = {}
    for reg in (FRIENDLY, CHALLENGED, DENIED):
        sel = [ep for ep, r in zip(epochs, regions) if r == reg]
        if not sel:
            continue
        meas = np.array([ep.n_measured for ep in sel])
        nlos = np.array([ep.n_nlos for ep in sel])
        above = np.array([len(ep.labels) for ep in sel])
        blocked = np.array([sum(lab.label == "blocked" for lab in ep.labels) for ep in sel])
        stats[reg] = {
            "epochs": len(sel),
            "measured_mean": round(float(meas.mean()), 2),
            "measured_min": int(meas.min()),
            "epochs_below_4": int(np.sum(meas < 4)),
            "nlos_share": round(float(nlos.sum() / max(meas.sum(), 1)), 3),
            "blocked_share_of_above_mask": round(float(blocked.sum() / max(above.sum(), 1)), 3),
        }
    return stats


def simulate(
    out_dir: Path,
    cfg: SimConfig | None = None,
    *,
    city: Literal["procedural"] | Path = "procedural",
    path: Path | None = None,
    nav: Path | Sequence[Path] | None = None,
    progress: bool = False,
    name: str | None = None,
    force: bool = False,
    run_status: bool = False,
) -> SimSummary:
    """Simulate a scenario into ``out_dir`` (layout in the module docstring).

    ``city``: "procedural" or a building file (KML/GeoJSON/GeoPackage); ``path``: a trajectory file
    (required with a building file); ``nav``: RINEX navigation file(s) for the orbits (default: the
    built-in nominal constellation); ``name``: the dataset name (default: the folder name). Raises :class:`SimulationError`, :class:`PathError` or
    :class:`~urbannav_gtsam.maps.BuildingFileError` with the offending file named.

    ``out_dir`` must be new, empty or an earlier simulation (``output_folder.claim_output_folder``:
    else :class:`~urbannav_gtsam.output_folder.OutputFolderError` and nothing is touched, unless
    ``force``); only the simulator's own files of an earlier run are removed. ``run_status``
    (the CLI): a ``run.json`` with ``status`` "running" first and "complete", "interrupted" or
    "failed" last (not by default: it holds times, and the same seed gives the same bytes).
    """
    from urbannav_gtsam.output_folder import claim_output_folder
    from urbannav_gtsam.outputs import write_run_status

    out = Path(out_dir)
    if city != "procedural" and path is None:
        raise PathError(
            f"{city}: a building file needs --path (the designed path fits only the procedural city)"
        )
    claim_output_folder(out, "simulate", force=force)
    if not run_status:
        return _simulate(out, cfg, city, path, nav, progress, name)
    write_run_status(out / "run.json", "running")
    try:
        summary = _simulate(out, cfg, city, path, nav, progress, name)
    except KeyboardInterrupt:
        write_run_status(
            out / "run.json", "interrupted", error="interrupted: the dataset is incomplete"
        )
        raise
    except BaseException as exc:
        write_run_status(
            out / "run.json", "failed", error=str(exc)[:2000], error_type=type(exc).__name__
        )
        raise
    write_run_status(
        out / "run.json", "complete", seed=(cfg or SimConfig()).seed, epochs=summary.epochs
    )
    return summary


def _simulate(
    out: Path, cfg: SimConfig | None, city, path, nav, progress: bool, name: str | None
) -> SimSummary:
    """The simulation into a claimed folder (see :func:`simulate`)."""
    from urbannav_gtsam.maps import BuildingMap
    from urbannav_gtsam.output_folder import record_files

    t_wall = time.perf_counter()
    cfg = cfg or SimConfig()
    rngs = _rngs(cfg.seed)

    bfile, origin = _city(city, cfg.seed, cfg.ground_height_m, out)
    record_files(out, "simulate", [bfile])
    frame = LocalFrame(origin)
    bmap = BuildingMap.from_file(
        bfile,
        origin,
        height_offset_m=cfg.building_height_offset_m,
        ground_height_m=cfg.ground_height_m,
        crop_radius_m=None,
        use_cache=False,
    )
    if path is None:
        fp, path_start = designed_path(cfg.lidar.rate_hz), None
    else:
        fp, path_start = path_from_file(Path(path), frame, cfg.lidar.rate_hz)
    if cfg.duration_s is not None:
        fp = fp.truncated(cfg.duration_s)
    car = cfg.platform == "car"
    where = str(path) if path is not None else "designed path"
    road_z = None
    if car:  # the path is the road: the sensor head rides above it
        road_z = fp.pos_enu_m[:, 2].copy()
        fp.pos_enu_m = fp.pos_enu_m + np.array([0.0, 0.0, cfg.car_sensor_height_m])
    _check_path(fp, bmap, where, car)
    t_world = time.perf_counter()
    world, gnss_map, lidar_map = _world(out, bfile, bmap, fp, road_z, cfg, rngs["world"])
    world_s = time.perf_counter() - t_world
    if world is not None:
        _check_path(fp, lidar_map, where, car, what=" of the world")

    # orbits: the given nav file, or the built-in constellation written as one
    gdir = out / "gnss"
    gdir.mkdir(parents=True, exist_ok=True)
    if nav is None:
        start = path_start or GpsTime(cfg.start_week, cfg.start_tow_s)
        end = start.add(fp.duration_s)
        if start.week != end.week:
            raise SimulationError(
                f"the scenario {start} .. {end} crosses a GPS week boundary; start earlier"
            )
        sats = nominal_constellation(cfg.gnss.systems, rngs["constellation"])
        nav_path = write_nav(
            gdir / "sim.nav", ephemerides(sats, start, end), KLOBUCHAR_DEFAULT, start
        )
        orbits = SatelliteOrbits([nav_path], cfg.gnss.systems)
    else:
        navs = [Path(nav)] if isinstance(nav, (str, Path)) else [Path(p) for p in nav]
        for src in navs:
            if not src.is_file():
                raise SimulationError(f"{src}: navigation file does not exist")
        orbits = SatelliteOrbits(navs, cfg.gnss.systems)  # validated where the user put them
        record_files(out, "simulate", [gdir / src.name for src in navs])
        for src in navs:
            shutil.copyfile(src, gdir / src.name)
        start = path_start or _start_time(orbits)
    where = ", ".join(p.name for p in orbits.paths)
    for when in (start, start.add(fp.duration_s)):
        usable = orbits.usable_at(when)
        if len(usable) < 4:
            raise SimulationError(
                f"{where}: only {len(usable)} satellites of {cfg.gnss.systems} have a "
                f"healthy ephemeris at GPS week {when.week}, {when.tow:.0f} s (need 4)"
            )
    iono = orbits.iono_params()
    sim = GnssSimulator(
        cfg.gnss,
        orbits,
        gnss_map,
        frame,
        iono if iono is not None else KLOBUCHAR_DEFAULT,
        rngs["gnss"],
        moving=world.moving if world is not None else (),
    )

    timings = {"setup": time.perf_counter() - t_wall - world_s, "world": world_s}
    t_stage = time.perf_counter()
    t_s = np.arange(0.0, fp.duration_s + 1e-9, 1.0 / cfg.gnss.rate_hz)
    pos, vel, _ = fp.at(t_s)
    epochs: list[SimEpoch] = []
    for k, tt in enumerate(t_s):
        epochs.append(sim.epoch(start.add(float(tt)), float(tt), pos[k], vel[k]))
        if progress and k % 60 == 0:
            log.info("GNSS epoch %d / %d", k, len(t_s))
    regions = fp.region_at(t_s) if fp.region is not None else _geometric_regions(epochs)
    obs_epochs = [(ep.tag, ep.observations) for ep in epochs if ep.observations]
    write_obs(
        gdir / "sim.obs",
        obs_epochs,
        cfg.gnss.systems,
        frame.to_ecef(pos[0]),
        1.0 / cfg.gnss.rate_hz,
    )
    tags = [ep.tag for ep in epochs]
    _write_truth(out, fp, tags, t_s, regions, frame, start, cfg.lidar.rate_hz)
    _write_satellites(out, epochs)
    _write_compass(out, fp, start, cfg.compass, rngs["compass"])
    if not car and cfg.barometer.enabled:
        _write_barometer(out, fp, start, frame, cfg.barometer, rngs["barometer"])
    timings["gnss_truth_compass"] = time.perf_counter() - t_stage
    t_stage = time.perf_counter()
    n_scans, mean_pts, lidar_regions = 0, 0.0, {}
    if cfg.lidar.enabled:
        t_scan, points = _simulate_lidar(
            out,
            fp,
            start,
            lidar_map,
            road_z,
            cfg.lidar,
            rngs["lidar"],
            world.moving if world is not None else (),
        )
        n_scans, mean_pts = len(points), float(np.mean(points)) if len(points) else 0.0
        scan_regions = fp.region_at(t_scan) if fp.region is not None else None
        if scan_regions is not None:
            lidar_regions = {
                reg: round(float(np.mean(points[scan_regions == reg])), 1)
                for reg in (FRIENDLY, CHALLENGED, DENIED)
                if np.any(scan_regions == reg)
            }
    timings["lidar"] = time.perf_counter() - t_stage
    stats = region_stats(epochs, regions)
    meta = {
        "generator": GENERATOR,
        "name": name,  # None: the folder name (so the same seed gives the same bytes anywhere)
        "sim_version": SIM_VERSION,
        "simulated": True,
        "seed": cfg.seed,
        "config": cfg.model_dump(mode="json"),
        "platform": cfg.platform,
        "map_error": cfg.map_error.model_dump(mode="json"),
        "world": (
            {"differs_from_map": False}
            if world is None
            else {
                "differs_from_map": True,
                "file": "world/world.geojson",
                **world.summary.to_dict(),
            }
        ),
        "city": "procedural" if city == "procedural" else Path(city).name,
        "path": "designed" if path is None else Path(path).name,
        "nav": "built-in nominal constellation" if nav is None else [p.name for p in orbits.paths],
        "origin_ecef_m": [round(float(v), 4) for v in origin],
        "ground_height_m": cfg.ground_height_m,
        "start": {"week": start.week, "tow": start.tow},
        "duration_s": fp.duration_s,
        "gnss_epochs": len(epochs),
        "regions": stats,
        "lidar": {
            "scans": n_scans,
            "mean_points_per_scan": round(mean_pts, 1),
            "mean_points_per_scan_by_region": lidar_regions,
        },
        "modelled": [
            "broadcast orbits and clocks (RTKLIB)",
            "Klobuchar and Saastamoinen delays with residuals",
            "single-bounce specular NLOS",
            "LOS code multipath (narrow-correlator DLL)",
            "receiver clock random walk (epochs tagged at a fixed offset from the GPS second)",
            "C/N0 by elevation, fading and reflection loss",
            "VLP-16 ray casting (level sensor)",
            "compass noise and bias",
            "barometer (UAV): white noise, offset, weather trend and thermal random walk",
            "a world that differs from the map: footprint shifts and rotations, roof errors, "
            "new and demolished buildings (map_error)",
            "street clutter: buses and cars (GNSS and LiDAR), trees and poles (LiDAR)",
            "moving traffic: a share of the buses and cars drive their lanes at constant "
            "speeds (GNSS blocking and reflection per epoch, LiDAR per scan)",
        ],
        "not_modelled": [
            "diffraction",
            "ground and multi-bounce reflections",
            "carrier phase",
            "UAV attitude other than yaw",
            "antenna pattern",
            "satellite signal outages",
            "traffic dynamics (moving vehicles keep constant speeds and wrap at their "
            "route's end; no stops, turns or lane changes)",
            "foliage attenuation of GNSS",
        ],
    }
    atomic_write_text(out / SCENARIO_FILE, json.dumps(meta, indent=2, sort_keys=True) + "\n")
    runtime = time.perf_counter() - t_wall
    files = sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file())
    return SimSummary(
        out, len(epochs), fp.duration_s, stats, n_scans, mean_pts, runtime, files, timings
    )


def _world(
    out: Path, bfile: Path, bmap, fp: FlightPath, road_z, cfg: SimConfig, rng: np.random.Generator
) -> tuple[World | None, object, object]:
    """The world the sensors see (``urbannav_gtsam.sim.world``): (world or None, the GNSS map,
    the LiDAR map). With ``map_error`` "none" both maps are the building map itself."""
    if cfg.map_error.mode == "none":
        with contextlib.suppress(OSError):  # an earlier realistic run's, emptied by the claim
            (out / "world").rmdir()
        return None, bmap, bmap
    from urbannav_gtsam.maps import BuildingMap
    from urbannav_gtsam.maps.export import write_building_map_geojson
    from urbannav_gtsam.maps.readers import read_buildings
    from urbannav_gtsam.output_folder import record_files

    world = build_world(read_buildings(bfile), bmap, fp.pos_enu_m, road_z, cfg.map_error, rng)

    def as_map(buildings):
        return BuildingMap(
            buildings,
            bmap.origin_ecef_m,
            height_offset_m=bmap.height_offset_m,
            ground_height_m=bmap.ground_height_m,
            crop_radius_m=None,
        )

    gnss_map, lidar_map = as_map(world.gnss_buildings), as_map(world.lidar_buildings)
    wdir = out / "world"
    wdir.mkdir(parents=True, exist_ok=True)
    files = [wdir / "world.geojson", wdir / "world.json"]
    record_files(out, "simulate", files)
    write_building_map_geojson(lidar_map, files[0])
    doc = {
        "note": "SIMULATED world the sensors saw; the estimator reads buildings/ only",
        "map_error": cfg.map_error.model_dump(mode="json"),
        **world.summary.to_dict(),
    }
    atomic_write_text(files[1], json.dumps(doc, indent=2, sort_keys=True) + "\n")
    return world, gnss_map, lidar_map


def _simulate_lidar(
    out: Path,
    fp: FlightPath,
    start: GpsTime,
    bmap,
    road_z: np.ndarray | None,
    cfg: LidarSimSettings,
    rng: np.random.Generator,
    moving: Sequence = (),
) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast and store the scans; returns the scan times [s from the start] and points per scan.
    ``road_z`` (a car's road heights along the path, ENU z [m]): the ground follows the road.
    ``moving`` (the world's moving vehicles): each scan also sees those it can reach at the scan's
    time (within the maximum range and above the lowest beam), as a second tiny scene."""
    from urbannav_gtsam.sim.lidar import LidarSimulator, ScanWriter, Vlp16Model

    model = Vlp16Model(
        range_noise_m=cfg.range_noise_m, max_range_m=cfg.max_range_m, rate_hz=cfg.rate_hz
    )
    if road_z is None:
        lsim = LidarSimulator(bmap.vertices, bmap.triangles, 0.0, model)
    else:
        gv, gt = road_surface(fp.pos_enu_m, road_z)
        verts = np.concatenate([bmap.vertices, gv])
        tris = np.concatenate([bmap.triangles, gt + len(bmap.vertices)])
        lsim = LidarSimulator(verts, tris, float(np.min(road_z)) - 30.0, model)
    from urbannav_gtsam.sim.world import MovingFleet

    fleet = MovingFleet(list(moving))
    t = np.arange(0.0, fp.duration_s + 1e-9, 1.0 / cfg.rate_hz)
    pos, _, yaw = fp.at(t)
    ldir = out / "lidar"  # an earlier simulation's scans were removed by claim_output_folder
    writer = ScanWriter(ldir, model)
    points = np.zeros(len(t), int)
    chunk = writer.scans_per_file
    for a in range(0, len(t), chunk):
        b = min(a + chunk, len(t))
        extra = _moving_meshes(fleet, t[a:b], pos[a:b], model) if len(fleet) else None
        ranges = lsim.scans(pos[a:b], yaw[a:b], rng, extra)
        points[a:b] = np.count_nonzero(ranges.reshape(b - a, -1), axis=1)
        times = [start.add(float(x)) for x in t[a:b]]
        writer.add(np.array([g.week for g in times]), np.array([g.tow for g in times]), ranges)
    writer.close()
    return t, points


def _moving_meshes(moving: Sequence, t_s: np.ndarray, pos: np.ndarray, model) -> list:
    """Per scan time ``t_s`` [s] and sensor position ``pos`` (N,3) [m ENU]: the box meshes of
    the moving vehicles a VLP-16 can reach then (None: none), see :func:`_simulate_lidar`."""
    from urbannav_gtsam.sim.world import MovingFleet

    fleet = moving if isinstance(moving, MovingFleet) else MovingFleet(list(moving))
    tan_low = math.tan(float(np.min(model.elevations_rad)))
    out: list = []
    for tt, p in zip(t_s, pos):
        boxes = fleet.at(float(tt))
        d = np.hypot(*(boxes.centre_xy_m - p[None, :2]).T)
        half_diag = np.hypot(*boxes.half_size_m.T)
        # in range, and not under the lowest beam even at the box's far side (horizontal [m])
        keep = (d - half_diag <= model.max_range_m) & (
            boxes.z_m[:, 1] >= p[2] + tan_low * (d + half_diag) - 0.1
        )
        out.append(boxes.select(keep).mesh() if np.any(keep) else None)
    return out


def default_scenario_dir() -> Path:
    """Cache folder of the embedded default scenario (``$URBANNAV_CACHE/scenarios`` or
    ``~/.cache/urbannav_gtsam/scenarios``), keyed by the simulator version and default settings."""
    import hashlib

    root = os.environ.get("URBANNAV_CACHE")
    base = Path(root).expanduser() if root else Path.home() / ".cache" / "urbannav_gtsam"
    key = hashlib.sha256(
        json.dumps(SimConfig().model_dump(mode="json"), sort_keys=True).encode()
    ).hexdigest()[:10]
    return base / "scenarios" / f"default-v{SIM_VERSION}-{key}"


def ensure_default_scenario() -> tuple[Path, SimSummary | None]:
    """The default scenario's folder, simulated on first use (about 20 s) and cached.

    Generation goes to a temporary sibling folder renamed into place when complete, so an
    interrupted run never leaves a half-written cache. Returns (folder, summary or None if cached).
    """
    from urbannav_gtsam.datasets.simulated import is_simulated_folder

    target = default_scenario_dir()
    if is_simulated_folder(target):
        return target, None
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.parent / f".{target.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    log.warning("simulating the default scenario into %s (once, about 20 s)", target)
    summary = simulate(tmp, SimConfig(), name="default_scenario")
    if target.exists():  # another process finished first, or a stale incomplete folder
        shutil.rmtree(target, ignore_errors=True)
    os.replace(tmp, target)
    summary.out_dir = target
    return target, summary

"""Fast unit tests of the simulator (``urbannav_gtsam.sim``) and what it writes and reads.

Covers the built-in constellation and its RINEX navigation file (through RTKLIB), the RINEX
writers against the project's reader, the single-bounce reflection geometry, the DLL multipath
model, the GeoJSON ``min_height`` (raised deck) support of the building map, the designed flight
path, the errors of bad simulator inputs and the satellite-truth reader.

Frame: local ENU [m] at the default city origin (``DEFAULT_ORIGIN_LLA``, ground height 5 m);
times GPST. Only one short simulation runs (3 s, no LiDAR); the other ``simulate`` calls fail
during input checking.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Callable, Sequence
from itertools import pairwise
from pathlib import Path

import numpy as np
import pytest
from shapely.geometry import Polygon

from urbannav_gtsam.datasets.base import DatasetError
from urbannav_gtsam.datasets.simulated import is_simulated_folder, read_satellite_truth
from urbannav_gtsam.geodesy import LocalFrame, ecef_to_lla, lla_to_ecef
from urbannav_gtsam.gnss.corrections import KLOBUCHAR_DEFAULT
from urbannav_gtsam.gnss.rinex import read_rinex
from urbannav_gtsam.maps import BuildingMap
from urbannav_gtsam.maps.building import Building
from urbannav_gtsam.maps.readers import BuildingFileError, read_buildings
from urbannav_gtsam.records import SECONDS_PER_WEEK, GpsTime
from urbannav_gtsam.sim import (
    GnssSimConfig,
    PathError,
    SimConfig,
    SimulationError,
    simulate,
)
from urbannav_gtsam.sim.city import (
    ALLEY_Y,
    DECK_X,
    DECK_Z,
    DEFAULT_ORIGIN_LLA,
    procedural_city,
    write_city,
)
from urbannav_gtsam.sim.constellation import (
    BDT_WEEK_OFFSET,
    MU,
    OMEGA_E,
    TIME_OFFSET_S,
    Ephemeris,
    NominalSatellite,
    ephemerides,
    nominal_constellation,
)
from urbannav_gtsam.sim.gnss import (
    CHIP_M,
    WAVELENGTH_M,
    ReflectionTracer,
    SatelliteOrbits,
    dll_multipath_error_m,
)
from urbannav_gtsam.sim.path import DENIED, designed_path, path_from_file
from urbannav_gtsam.sim.rinex_writer import ObsRecord, write_nav, write_obs
from urbannav_gtsam.sim.scenario import LidarSimSettings

MAPS_LOGGER = "urbannav_gtsam.maps"
GROUND_H = DEFAULT_ORIGIN_LLA[2]
ORIGIN = lla_to_ecef(
    math.radians(DEFAULT_ORIGIN_LLA[0]), math.radians(DEFAULT_ORIGIN_LLA[1]), GROUND_H
)
FRAME = LocalFrame(ORIGIN)
#: Mid-week start on the GPS (2 h) and Galileo (1 h) toe grids: Galileo's first usable toe is
#: then strictly before the start (RTKLIB wants toe < t for Galileo).
START = GpsTime(2400, 266400.0)
NO_LIDAR = LidarSimSettings(enabled=False)
#: Lagrange weights extrapolating samples at t = -3, -2, -1 s to t = +1 s (quadratic).
_EXTRAP = np.array([3.0, -8.0, 6.0])


# --------------------------------------------------------------------------- helpers


def _ring_lonlat(e0: float, e1: float, n0: float, n1: float) -> list[list[float]]:
    """Closed lon/lat [deg] ring of the ENU box e0..e1 x n0..n1 [m] at ground level."""
    enu = np.array([[e0, n0, 0.0], [e1, n0, 0.0], [e1, n1, 0.0], [e0, n1, 0.0], [e0, n0, 0.0]])
    lla = ecef_to_lla(FRAME.to_ecef(enu))
    return np.column_stack([np.degrees(lla[:, 1]), np.degrees(lla[:, 0])]).tolist()


def _box(
    e0: float, e1: float, n0: float, n1: float, top_m: float, base_m: float | None = None
) -> Building:
    """A box Building (heights above ground [m]) from its ENU footprint [m]."""
    return Building(Polygon(_ring_lonlat(e0, e1, n0, n1)), top_m, True, base_m, "box", "test")


def _llh_csv(
    path: Path, enu_m: Sequence[Sequence[float]], tows: Sequence[float], week: int = START.week
) -> Path:
    """A ``week,tow,lat_deg,lon_deg,h_m`` trajectory file of ENU points [m] at the origin frame."""
    lla = ecef_to_lla(FRAME.to_ecef(np.asarray(enu_m, float)))
    rows = [
        f"{week},{t:.3f},{math.degrees(a):.9f},{math.degrees(b):.9f},{h:.3f}\n"
        for t, (a, b, h) in zip(tows, lla)
    ]
    path.write_text("week,tow,lat_deg,lon_deg,h_m\n" + "".join(rows), encoding="utf-8")
    return path


def _toes_gpst(ephs: Sequence[Ephemeris], sat_id: str) -> list[float]:
    """Times of ephemeris of one satellite as GPST seconds since the GPS epoch."""
    out = []
    for e in ephs:
        if e.sat_id == sat_id:
            week = e.week + (BDT_WEEK_OFFSET if e.system == "C" else 0)
            out.append(week * SECONDS_PER_WEEK + e.toe_s + TIME_OFFSET_S[e.system])
    return sorted(out)


def _switch_jumps(
    orbits: SatelliteOrbits,
    sats: Sequence[NominalSatellite],
    ephs: Sequence[Ephemeris],
    start: GpsTime,
    end: GpsTime,
) -> dict[str, float]:
    """Per system, the largest position jump [m] at a possible ephemeris switch-over in [start, end].

    RTKLIB switches at the midpoint between toes (GPS, BeiDou: closest toe) or at the toe
    (Galileo: latest toe before t), so both are checked: positions 3, 2 and 1 s before are
    extrapolated (quadratic) to 1 s after and compared with the position there.
    """
    sat_no = dict(orbits.sats)
    t_start, t_end = start.total_seconds, end.total_seconds
    worst: dict[str, float] = {}
    for s in sats:
        toes = _toes_gpst(ephs, s.sat_id)
        switches = [
            t for t in toes + [(a + b) / 2 for a, b in pairwise(toes)] if t_start <= t <= t_end
        ]
        for tb in switches:
            t0 = start.add(tb - t_start)
            states = [orbits.state(sat_no[s.sat_id], t0.add(dt)) for dt in (-3.0, -2.0, -1.0, 1.0)]
            assert all(st is not None for st in states), f"{s.sat_id}: no ephemeris near {t0}"
            xs = np.array([st[0][:3] for st in states])
            jump = float(np.linalg.norm(_EXTRAP @ xs[:3] - xs[3]))
            worst[s.system] = max(worst.get(s.system, 0.0), jump)
    return worst


# --------------------------------------------------------------------------- 1. constellation + nav


def test_nominal_constellation_nav_round_trip(tmp_path: Path) -> None:
    """The built-in G/C/E constellation written as RINEX nav and read back by RTKLIB gives, for
    every satellite over a 1 h span, a healthy state (Galileo from the very first second), an
    orbit radius equal to the nominal semi-major axis within e a + 1 km, a GPS inertial speed of
    about 3.87 km/s, and positions (and clocks) continuous across every ephemeris switch-over."""
    rng = np.random.default_rng(7)
    sats = nominal_constellation("GCE", rng)
    assert {s.system for s in sats} == {"G", "C", "E"} and len(sats) == 72
    end = START.add(3600.0)
    ephs = ephemerides(sats, START, end)
    nav = write_nav(tmp_path / "nominal.nav", ephs, KLOBUCHAR_DEFAULT, START)
    orbits = SatelliteOrbits([nav], ["G", "C", "E"])
    sat_no = dict(orbits.sats)
    assert set(sat_no) == {s.sat_id for s in sats}
    np.testing.assert_allclose(orbits.iono_params(), KLOBUCHAR_DEFAULT, rtol=1e-4)
    # a Galileo toe falls exactly on the start: the previous record must serve t = start
    assert any(START.total_seconds in _toes_gpst(ephs, s.sat_id) for s in sats if s.system == "E")
    assert all(orbits.state(sat_no[s.sat_id], START) is not None for s in sats if s.system == "E")
    assert len(orbits.usable_at(START)) == len(sats)

    gps_speeds = []
    for s in sats:
        for dt in np.arange(0.0, 3600.0 + 1e-9, 120.0):
            st = orbits.state(sat_no[s.sat_id], START.add(float(dt)))
            assert st is not None, f"{s.sat_id}: no healthy state at start + {dt:.0f} s"
            rv, clk, _ = st
            r = float(np.linalg.norm(rv[:3]))
            assert abs(r - s.a_m) <= s.eccentricity * s.a_m + 1000.0, (s.sat_id, dt, r - s.a_m)
            assert abs(clk) < 1e-3  # |af0| < 0.5 ms plus the relativistic term
            if s.system == "G":
                v_inertial = rv[3:] + np.cross([0.0, 0.0, OMEGA_E["G"]], rv[:3])  # ECEF -> inertial
                gps_speeds.append(float(np.linalg.norm(v_inertial)))
    v_nominal = math.sqrt(MU["G"] / 26_559_700.0)
    assert abs(v_nominal - 3874.0) < 5.0
    assert np.all(np.abs(np.array(gps_speeds) - v_nominal) < 0.011 * v_nominal)  # e < 0.01

    jumps = _switch_jumps(orbits, sats, ephs, START, end)
    assert set(jumps) == {"G", "C", "E"}  # every system has a switch-over inside the span
    assert max(jumps.values()) < 1.0, jumps
    # clock continuity across the same switch-overs (af0 of each record propagated with af1)
    for s in [x for x in sats if x.prn in (1, 19, 24)]:
        for tb in _toes_gpst(ephs, s.sat_id):
            if START.total_seconds <= tb <= end.total_seconds:
                t0 = START.add(tb - START.total_seconds)
                c = [orbits.state(sat_no[s.sat_id], t0.add(dt))[1] for dt in (-1.0, 1.0)]
                assert abs(c[1] - c[0]) < 1e-9, s.sat_id


@pytest.mark.parametrize("tow", [0.0, 601200.0], ids=["week-start", "last-hour-of-week"])
def test_ephemerides_continuous_near_week_boundary(tmp_path: Path, tow: float) -> None:
    """Scenario starts that simulate() accepts (same GPS week at both ends) but lie within one
    ephemeris interval of a week boundary still give continuous satellite positions."""
    sats = nominal_constellation("GCE", np.random.default_rng(7))
    start = GpsTime(START.week, tow)
    end = start.add(min(3600.0, SECONDS_PER_WEEK - 1.0 - tow))
    ephs = ephemerides(sats, start, end)
    orbits = SatelliteOrbits([write_nav(tmp_path / "week.nav", ephs, None, start)], ["G", "C", "E"])
    jumps = _switch_jumps(orbits, sats, ephs, start, end)
    assert max(jumps.values()) < 1.0, jumps


# --------------------------------------------------------------------------- 2. writers -> reader


def test_rinex_writers_round_trip_through_read_rinex(tmp_path: Path) -> None:
    """write_obs/write_nav output is read by the project's RINEX reader with G, C and E satellites
    (exercising its Galileo path): every written satellite comes back with pseudorange, Doppler
    and C/N0 equal to the written values to 3 decimals (Doppler: RTKLIB keeps a float32), the
    system's carrier wavelength, and epoch times equal to the written tags within 1e-6 s."""
    rng = np.random.default_rng(11)
    sats = nominal_constellation("GCE", rng)
    nav = write_nav(
        tmp_path / "rt.nav", ephemerides(sats, START, START.add(60.0)), KLOBUCHAR_DEFAULT, START
    )
    orbits = SatelliteOrbits([nav], ["G", "C", "E"])
    written: dict[tuple[int, str], tuple[float, float, float]] = {}
    epochs = []
    tags = [START.add(k + 4.56789e-5 + 1.23e-7 * k) for k in range(4)]  # receiver clock offsets
    up = FRAME.rotation[2]
    for k, tag in enumerate(tags):
        recs = []
        for sid, sat in orbits.sats:
            pos = orbits.state(sat, tag)[0][:3]
            los = pos - ORIGIN
            if los @ up / np.linalg.norm(los) < math.sin(math.radians(5.0)):
                continue
            pr = float(np.linalg.norm(los) + rng.uniform(-2e4, 2e4))
            dop, cn0 = float(rng.uniform(-4500.0, 4500.0)), float(rng.uniform(26.0, 52.0))
            recs.append(ObsRecord(sid, pr, dop, cn0))
            written[(k, sid)] = (pr, dop, cn0)
        epochs.append((tag, recs))
    assert {sid[0] for _, sid in written} == {"G", "C", "E"}
    obs = write_obs(tmp_path / "rt.obs", epochs, ["G", "C", "E"], ORIGIN, 1.0)

    data = read_rinex([obs], [nav], systems=("G", "C", "E"))
    assert len(data.epochs) == len(tags)
    np.testing.assert_allclose(data.iono_params, KLOBUCHAR_DEFAULT, rtol=1e-4)
    for k, ep in enumerate(data.epochs):
        assert abs(ep.time - tags[k]) < 1e-6, (ep.time, tags[k])
        assert set(ep.system) == {"G", "C", "E"}
        assert {str(s) for s in ep.sat_id} == {sid for (kk, sid) in written if kk == k}
        for i, sid in enumerate(ep.sat_id):
            pr, dop, cn0 = written[(k, str(sid))]
            assert abs(ep.pseudorange_m[i] - pr) <= 5e-4 + 1e-7, sid
            assert abs(ep.doppler_hz[i] - dop) <= 5e-4 + abs(dop) * 2.0**-24, sid
            assert abs(ep.cn0_dbhz[i] - cn0) <= 5e-4 + 1e-9, sid
            assert ep.wavelength_m[i] == pytest.approx(WAVELENGTH_M[str(sid)[0]], rel=1e-12)
        assert np.all(ep.sat_var_m2 < 300.0**2) and np.all(np.isfinite(ep.sat_pos_ecef_m))


# --------------------------------------------------------------------------- 3. reflection tracer

WALL_N = 20.0  # the long wall: the south face (N = 20 m) of a 400 m x 40 m x 60 m block
WALL_NORMAL = np.array([0.0, -1.0, 0.0])  # outward, towards the receivers


@pytest.fixture(scope="module")
def wall_map() -> BuildingMap:
    return BuildingMap(
        [_box(-200.0, 200.0, WALL_N, 60.0, 60.0)],
        ORIGIN,
        ground_height_m=GROUND_H,
        crop_radius_m=None,
    )


def _unit(az_deg: float, el_deg: float) -> np.ndarray:
    """ENU unit vector of azimuth (from north, clockwise) and elevation [deg]."""
    az, el = math.radians(az_deg), math.radians(el_deg)
    return np.array([math.cos(el) * math.sin(az), math.cos(el) * math.cos(az), math.sin(el)])


@pytest.mark.parametrize(
    ("d", "az", "el"),
    [(5.0, 180.0, 30.0), (20.0, 200.0, 50.0), (50.0, 160.0, 20.0), (12.5, 135.0, 15.0)],
)
def test_reflection_excess_is_two_d_n_dot_u(
    wall_map: BuildingMap, d: float, az: float, el: float
) -> None:
    """Receiver in the open at perpendicular distance d from a long wall, satellite behind it (the
    signal reaches the wall and bounces back): not blocked, and the shortest reflection's excess
    path is 2 d (n . u) to < 1 cm with n the wall's outward normal; the specular point is on the
    wall (a mesh ray to it hits at its distance)."""
    rx = np.array([0.0, WALL_N - d, 10.0])
    u = _unit(az, el)
    n_dot_u = float(WALL_NORMAL @ u)
    assert n_dot_u > 0.0
    mirror = rx - 2.0 * d * WALL_NORMAL
    spec = mirror + (d / n_dot_u) * u  # where the mirrored receiver's ray meets the wall plane
    assert abs(spec[1] - WALL_N) < 1e-9 and 0.0 < spec[2] < 60.0 and abs(spec[0]) < 200.0  # premise
    leg = spec - rx
    assert wall_map.ray_ranges(rx, leg / np.linalg.norm(leg), 500.0) == pytest.approx(
        np.linalg.norm(leg), abs=0.01
    )

    blocked, excess, normals = ReflectionTracer(wall_map, 100.0).trace(rx, u[None])
    assert not blocked[0]
    assert abs(excess[0] - 2.0 * d * n_dot_u) < 0.01
    np.testing.assert_allclose(normals[0], WALL_NORMAL, atol=1e-6)


def test_reflection_tracer_blocked_and_no_reflection(wall_map: BuildingMap) -> None:
    """From 20 m south of the wall: a satellite behind the building, below its roof line, is
    blocked; directions with no specular point on a wall (parallel to it, satellite beyond its far
    side above the roof, or a reflection point above the roof) give no reflection (nan), unblocked."""
    rx = np.array([0.0, WALL_N - 20.0, 10.0])
    dirs = np.array(
        [
            _unit(0.0, 30.0),  # north, hits the wall at z = 21.5 m: blocked
            _unit(90.0, 30.0),  # along the wall: no specular point
            _unit(45.0, 70.0),  # over the roof; the wall faces away from the satellite
            _unit(180.0, 80.0),
        ]
    )  # south but steep: specular point at z = 123 m > roof
    blocked, excess, normals = ReflectionTracer(wall_map, 100.0).trace(rx, dirs)
    assert blocked.tolist() == [True, False, False, False]
    assert np.all(np.isnan(excess[1:]))
    np.testing.assert_array_equal(normals[1:], 0.0)
    assert np.array_equal(blocked, wall_map.los_blocked(rx, dirs))


# --------------------------------------------------------------------------- 4. DLL multipath


@pytest.mark.parametrize("system", ["G", "C"])
@pytest.mark.parametrize("spacing", [0.1, 0.5, 1.0])
@pytest.mark.parametrize("amplitude", [0.1, 0.3, 0.6])
def test_dll_multipath_error_bounds(system: str, spacing: float, amplitude: float) -> None:
    """The early-late DLL multipath error is 0 at zero excess, never exceeds a (d/2) chip / (1 - a)
    in magnitude (reached at phase pi on the plateau), and is exactly 0 from (1 + d/2) chips on."""
    chip = CHIP_M[system]
    tau = np.linspace(0.0, 3.0 * chip, 3001)
    phases = np.linspace(0.0, 2.0 * math.pi, 73)  # includes pi
    t, p = np.meshgrid(tau, phases)
    err = dll_multipath_error_m(t, amplitude, p, np.full_like(t, chip), spacing)
    bound = amplitude * spacing / 2.0 * chip / (1.0 - amplitude)
    assert np.all(np.isfinite(err))
    np.testing.assert_array_equal(err[:, 0], 0.0)
    assert np.max(np.abs(err)) <= bound * (1.0 + 1e-12)
    assert np.max(np.abs(err)) == pytest.approx(bound, rel=1e-9)
    np.testing.assert_array_equal(err[:, tau >= (1.0 + spacing / 2.0) * chip], 0.0)
    assert np.all(np.abs(err[:, (tau > 0) & (tau < (1.0 + spacing / 2.0) * chip)]).max(axis=0) > 0)


# --------------------------------------------------------------------------- 5. GeoJSON min_height


def _with_min_height(path: Path, min_height: object) -> Path:
    doc = json.loads(path.read_text())
    doc["features"][0]["properties"]["min_height"] = min_height
    path.write_text(json.dumps(doc))
    return path


def test_geojson_min_height_gives_a_raised_deck(box_building_file: Callable[..., Path]) -> None:
    """A GeoJSON building with min_height 30 and height 40 reads as base_m 30; in the map a ray
    straight up from 10 m above ground inside the footprint stops at the deck's underside (20 m
    up), not at the roof (30 m up); the space under the deck is not inside the building, the deck is."""
    path = _with_min_height(box_building_file(ORIGIN, -20.0, 20.0, -20.0, 20.0, height_m=40.0), 30)
    (b,) = read_buildings(path)
    assert b.base_m == 30.0 and b.top_m == 40.0 and b.relative
    bmap = BuildingMap.from_file(
        path, ORIGIN, ground_height_m=GROUND_H, crop_radius_m=None, use_cache=False
    )
    up = np.array([0.0, 0.0, 1.0])
    assert bmap.ray_ranges(np.array([0.0, 0.0, 10.0]), up, 500.0) == pytest.approx(20.0, abs=0.01)
    assert bmap.ray_ranges(np.array([0.0, 0.0, 35.0]), up, 500.0) == pytest.approx(5.0, abs=0.01)
    below_in_above = np.array([[0.0, 0.0, 10.0], [0.0, 0.0, 35.0], [0.0, 0.0, 45.0]])
    assert bmap.inside(below_in_above).tolist() == [False, True, False]
    np.testing.assert_allclose(bmap.wall_heights, [[30.0, 40.0]] * 4, atol=0.01)


@pytest.mark.parametrize("min_height", [40, 55.5])
def test_geojson_min_height_not_below_roof_is_ignored(
    box_building_file: Callable[..., Path], caplog: pytest.LogCaptureFixture, min_height: float
) -> None:
    """A min_height at or above the roof height is ignored with a warning naming the file (base
    None): the building stands on the ground, so a ray up from 10 m hits its roof (30 m up)."""
    path = _with_min_height(
        box_building_file(ORIGIN, -20.0, 20.0, -20.0, 20.0, height_m=40.0), min_height
    )
    with caplog.at_level(logging.WARNING, logger=MAPS_LOGGER):
        (b,) = read_buildings(path)
    assert b.base_m is None and b.top_m == 40.0
    assert any(
        path.name in r.getMessage() and "base height" in r.getMessage() for r in caplog.records
    )
    bmap = BuildingMap.from_file(
        path, ORIGIN, ground_height_m=GROUND_H, crop_radius_m=None, use_cache=False
    )
    up = np.array([0.0, 0.0, 1.0])
    assert bmap.ray_ranges(np.array([0.0, 0.0, 10.0]), up, 500.0) == pytest.approx(30.0, abs=0.01)
    assert bmap.inside(np.array([0.0, 0.0, 10.0]))[0]


# --------------------------------------------------------------------------- 6. designed path


def test_designed_path_fits_the_procedural_city(tmp_path: Path) -> None:
    """The designed path lasts 350-450 s at 20-60 m above ground, has a denied stretch of at least
    60 s (under the deck), passes within 15 m of its start after at least 200 s (loop closure),
    and no sample is inside a building of procedural_city(0)."""
    fp = designed_path()
    assert 350.0 <= fp.duration_s <= 450.0
    assert np.all(np.diff(fp.t_s) > 0) and fp.region is not None and len(fp.region) == len(fp)
    z = fp.pos_enu_m[:, 2]
    assert z.min() >= 20.0 and z.max() <= 60.0

    denied = np.flatnonzero(fp.region == DENIED)
    runs = np.split(denied, np.flatnonzero(np.diff(denied) > 1) + 1)
    longest = max(runs, key=len)
    assert fp.t_s[longest[-1]] - fp.t_s[longest[0]] >= 60.0
    p = fp.pos_enu_m[longest]  # the denied stretch is under the deck, in the alley
    assert np.all((p[:, 0] > DECK_X[0]) & (p[:, 0] < DECK_X[1]))
    assert np.all((p[:, 1] > ALLEY_Y[0]) & (p[:, 1] < ALLEY_Y[1]) & (p[:, 2] < DECK_Z[0]))

    late = fp.t_s >= 200.0
    assert np.linalg.norm(fp.pos_enu_m[late] - fp.pos_enu_m[0], axis=1).min() < 15.0

    city = write_city(tmp_path / "city.geojson", procedural_city(0), DEFAULT_ORIGIN_LLA)
    bmap = BuildingMap.from_file(
        city, ORIGIN, ground_height_m=GROUND_H, crop_radius_m=None, use_cache=False
    )
    assert len(bmap) == len(procedural_city(0))
    assert not np.any(bmap.inside(fp.pos_enu_m))


# --------------------------------------------------------------------------- 7. bad inputs


def test_path_from_file_rejects_one_row_and_repeated_times(tmp_path: Path) -> None:
    """A flight-path CSV with one row, or with a repeated time, raises PathError naming the file."""
    one = _llh_csv(tmp_path / "one.csv", [[0.0, 0.0, 30.0]], [START.tow])
    with pytest.raises(PathError, match="at least two samples") as exc:
        path_from_file(one, FRAME)
    assert str(one) in str(exc.value)
    rep = _llh_csv(
        tmp_path / "rep.csv",
        [[0.0, 0.0, 30.0], [5.0, 0.0, 30.0], [10.0, 0.0, 30.0]],
        [START.tow, START.tow + 1.0, START.tow + 1.0],
    )
    with pytest.raises(PathError, match="not after the previous") as exc:
        path_from_file(rep, FRAME)
    assert str(rep) in str(exc.value)


def test_path_from_file_rejects_decreasing_times(tmp_path: Path) -> None:
    """A flight-path CSV whose times go backwards raises PathError (not a silently reordered path)."""
    bad = _llh_csv(
        tmp_path / "back.csv",
        [[0.0, 0.0, 30.0], [5.0, 0.0, 30.0], [10.0, 0.0, 30.0]],
        [START.tow, START.tow + 2.0, START.tow + 1.0],
    )
    with pytest.raises(PathError, match="not after the previous"):
        path_from_file(bad, FRAME)


@pytest.fixture
def box_city(box_building_file: Callable[..., Path]) -> Path:
    """One 40 m x 40 m x 60 m box centred on the default origin (the map origin simulate() derives)."""
    return box_building_file(ORIGIN, -20.0, 20.0, -20.0, 20.0, height_m=60.0)


@pytest.fixture
def open_path(tmp_path: Path) -> Path:
    """A 3 s CSV flight west of the box, at 30 m, clear of it."""
    return _llh_csv(
        tmp_path / "open.csv",
        [[-100.0, 0.0, 30.0], [-95.0, 0.0, 30.0], [-90.0, 0.0, 30.0], [-85.0, 0.0, 30.0]],
        [START.tow + k for k in range(4)],
    )


def test_simulate_malformed_kml_names_the_file(tmp_path: Path, open_path: Path) -> None:
    """simulate() with a truncated KML building file raises BuildingFileError naming that file."""
    bad = tmp_path / "broken.kml"
    bad.write_text("<?xml version='1.0'?><kml><Document><Placemark><name>x</name>")
    with pytest.raises(BuildingFileError) as exc:
        simulate(
            tmp_path / "out", SimConfig(duration_s=2.0, lidar=NO_LIDAR), city=bad, path=open_path
        )
    assert exc.value.path == bad and str(bad) in str(exc.value)


def test_simulate_path_leaving_the_map(tmp_path: Path, box_city: Path) -> None:
    """A path 5 km from the only building raises PathError naming the path file: it leaves the map."""
    far = _llh_csv(
        tmp_path / "far.csv",
        [[5000.0, 0.0, 30.0], [5005.0, 0.0, 30.0]],
        [START.tow, START.tow + 1.0],
    )
    with pytest.raises(PathError, match="leaves the building map") as exc:
        simulate(
            tmp_path / "out", SimConfig(duration_s=2.0, lidar=NO_LIDAR), city=box_city, path=far
        )
    assert str(far) in str(exc.value)


def test_simulate_path_through_a_building(tmp_path: Path, box_city: Path) -> None:
    """A path crossing the box at 30 m (below its 60 m roof) raises PathError 'enters a building'."""
    through = _llh_csv(
        tmp_path / "through.csv",
        [[-50.0, 0.0, 30.0], [50.0, 0.0, 30.0]],
        [START.tow, START.tow + 20.0],
    )
    with pytest.raises(PathError, match="enters a building") as exc:
        simulate(tmp_path / "out", SimConfig(lidar=NO_LIDAR), city=box_city, path=through)
    assert str(through) in str(exc.value)


def test_simulate_nav_without_requested_systems(
    tmp_path: Path, box_city: Path, open_path: Path
) -> None:
    """A GPS-only navigation file with BeiDou and Galileo requested raises SimulationError naming it."""
    ephs = ephemerides(nominal_constellation("G", np.random.default_rng(0)), START, START.add(60.0))
    nav = write_nav(tmp_path / "gps_only.nav", ephs, None, START)
    cfg = SimConfig(duration_s=2.0, lidar=NO_LIDAR, gnss=GnssSimConfig(systems=["C", "E"]))
    with pytest.raises(SimulationError, match="no ephemeris of systems") as exc:
        simulate(tmp_path / "out", cfg, city=box_city, path=open_path, nav=nav)
    assert nav.name in str(exc.value)


def test_simulate_building_file_without_path(tmp_path: Path, box_city: Path) -> None:
    """A building file without a path raises PathError naming the building file."""
    with pytest.raises(PathError, match="needs --path") as exc:
        simulate(tmp_path / "out", SimConfig(duration_s=2.0, lidar=NO_LIDAR), city=box_city)
    assert str(box_city) in str(exc.value)


# --------------------------------------------------------------------------- 8. satellite truth

_SAT_HEADER = "week,tow,sat,label,measured,excess_m,error_m,cn0_dbhz,elevation_deg,azimuth_deg\n"


def test_read_satellite_truth_good_rows(tmp_path: Path) -> None:
    """Measured rows map (week, tow to 1 ms, sat) to their label; unmeasured rows are left out."""
    path = tmp_path / "satellites.csv"
    path.write_text(
        _SAT_HEADER + "2400,266400.0004567,G01,los,1,,,45.00,30.000,100.000\n"
        "2400,266400.0004567,C20,nlos,1,12.345,12.345,35.00,20.000,200.000\n"
        "2400,266400.0004567,E02,blocked,0,,,30.00,15.000,300.000\n"
    )
    assert read_satellite_truth(path) == {
        (2400, 266400.0, "G01"): "los",
        (2400, 266400.0, "C20"): "nlos",
    }


@pytest.mark.parametrize(
    ("bad_row", "what"),
    [
        ("2400,266401.0,G05,multipath,1,,,40.00,30.000,100.000\n", "label 'multipath'"),
        ("2400,26640x.0,G05,los,1,,,40.00,30.000,100.000\n", "not numbers"),
    ],
)
def test_read_satellite_truth_errors_name_file_and_line(
    tmp_path: Path, bad_row: str, what: str
) -> None:
    """A bad label or a non-numeric tow on line 3 raises DatasetError with the file name and ':3:'."""
    path = tmp_path / "satellites.csv"
    path.write_text(_SAT_HEADER + "2400,266400.0,G01,los,1,,,45.00,30.000,100.000\n" + bad_row)
    with pytest.raises(DatasetError) as exc:
        read_satellite_truth(path)
    msg = str(exc.value)
    assert f"{path}:3:" in msg and what in msg


# --------------------------------------------------------------------------- end to end (3 s)


def test_short_simulation_reads_back(tmp_path: Path) -> None:
    """A 3 s simulation (procedural city, designed path, no LiDAR) writes a simulated folder whose
    RINEX files the project's reader reads with G, C and E satellites, and whose satellite truth
    has exactly one label per observed (epoch, satellite)."""
    out = tmp_path / "sim"
    summary = simulate(out, SimConfig(duration_s=3.0, lidar=NO_LIDAR))
    assert summary.epochs == 4 and summary.scans == 0 and is_simulated_folder(out)
    assert not (out / "lidar").exists()
    data = read_rinex(
        [out / "gnss" / "sim.obs"], [out / "gnss" / "sim.nav"], systems=("G", "C", "E")
    )
    assert len(data.epochs) == 4
    assert set(np.concatenate([ep.system for ep in data.epochs])) == {"G", "C", "E"}
    observed = {
        (ep.time.week, round(ep.time.tow, 3), str(s)) for ep in data.epochs for s in ep.sat_id
    }
    truth = read_satellite_truth(out / "groundtruth" / "satellites.csv")
    assert set(truth) == observed
    assert set(truth.values()) <= {"los", "nlos"}

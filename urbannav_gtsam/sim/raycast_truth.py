"""SIMULATED LiDAR scans: ray-cast against a 3D building map along a (truth) path.

The UrbanNav TST 2019-04-28 drive comes with no raw LiDAR scans in this project, only the
building model and the SPAN-CPT truth. For LiDAR wall fitting / map matching on that drive this
module ray-casts a :class:`~urbannav_gtsam.sim.lidar.Vlp16Model` against the building mesh from
the true poses. These scans are NOT recorded data: every folder written here says so in its
``sensor.json`` (``"simulated": true`` and a ``"provenance"`` note) and in ``poses.csv``, and
results on them must be reported as simulated.

Frames and units:
  * Ray casting: :class:`~urbannav_gtsam.sim.lidar.LidarSimulator` (Open3D, float32) in the
    building map's local ENU frame [m] (never ECEF).
  * Sensor frame (the simulator's): x forward at the yaw, y left, z up; the sensor is level
    (roll = pitch = 0): ``p_enu = Rz(yaw) @ p_sensor + position``. Yaws [rad] are CCW from East.
  * Times: GPS week + seconds of week [s] (GPST).

Folder (the simulator's scan folder, read by ``SimScanReader`` / ``open_scan_source``):
``sensor.json`` + ``scans_NNNNN.npz`` chunks (see ``urbannav_gtsam.sim.lidar``), plus
``poses.csv`` (``week,tow,east_m,north_m,up_m,yaw_rad,ground_z_m``: the pose each scan was cast
from and its ground plane).

Ground. The simulator has one flat ground plane. A real car LiDAR sees the road about its mount
height below it wherever the road is (the car pitches with the road and the sensor is level here),
while on TST the truth ENU height varies by ~9 m (-1.9 .. 7.5 m). So by default each scan gets its
own level ground plane ``mount_height_m`` (1.9 m, a roof LiDAR) below the sensor: one simulator
per scan (building its scene is a small part of a scan's cost). One plane at the median
truth height would put the road up to 5 m above or below the car; no ground plane at all is worse
than it looks: the building walls are extruded 50 m below ground, so downward beams would hit
underground walls instead of the road.

TST heading. The heading is the SPAN-CPT body x axis from ``groundtruth/span_cpt_local_tum.txt``
(``SimulatedCompass.from_urbannav_truth`` without noise) and the scans' x axis points at
``heading + dataset.lidar_mount_yaw_deg``, the convention of ``odometry_delta_enu``. On TST that
axis points to the vehicle's REAR (the truth's direction of travel is ~178.6 deg from it, and the
real HDL-32E's SiMpLE odometry moves along its -x, ~177 deg), so these scans' x axis points
backwards as the real sensor's did; rotate with ``heading + mount_yaw`` and they land on the map.

The writing of one block of scans overlaps with the casting of the next (``scripts/bench_lidar.py``
measures the cost).
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import shutil
import tempfile
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from urbannav_gtsam.atomic import atomic_write_text
from urbannav_gtsam.records import GpsTime
from urbannav_gtsam.sim.lidar import (
    SENSOR_FILE,
    LidarSimulator,
    ScanFileError,
    ScanWriter,
    SimScanReader,
    Vlp16Model,
)

log = logging.getLogger("urbannav_gtsam.lidar")

__all__ = [
    "DEFAULT_MOUNT_HEIGHT_M",
    "POSES_FILE",
    "VERSION",
    "default_raycast_cache_dir",
    "raycast_scans",
    "raycast_truth_scans",
    "read_poses",
]

#: Bumped whenever the generated scans change for the same inputs (invalidates caches).
VERSION = 1
#: Height of the LiDAR above the road [m] (car roof mount) for the per-scan ground plane.
DEFAULT_MOUNT_HEIGHT_M = 1.9
POSES_FILE = "poses.csv"
SIMULATED_NOTE = (
    "SIMULATED scans: ray-cast (Open3D, urbannav_gtsam.sim.raycast_truth) against the 3D building "
    "model along the given (truth) path; NOT recorded LiDAR data. Buildings are extruded footprints "
    "(flat roofs, vertical walls); no vehicles, trees, people or street furniture; the ground is a "
    "level plane per scan; the sensor is level (no roll/pitch); no motion distortion within a scan."
)


def _as_times(times: Any) -> tuple[np.ndarray, np.ndarray]:
    """(weeks int64, tows float64) from a sequence of GpsTime or a (weeks, tows) pair of arrays."""
    if isinstance(times, tuple | list) and len(times) == 2 and not isinstance(times[0], GpsTime):
        weeks, tows = np.asarray(times[0]), np.asarray(times[1], dtype=np.float64)
        if weeks.ndim != 1 or tows.shape != weeks.shape:
            raise ValueError("times: (weeks, tows) must be two (N,) arrays")
        if weeks.dtype.kind not in "iu" and not (
            weeks.dtype.kind == "f" and np.all(weeks == np.round(weeks))
        ):
            raise ValueError("times: GPS weeks must be integers")
        return weeks.astype(np.int64), tows
    seq = list(times)
    if not all(isinstance(t, GpsTime) for t in seq):
        raise TypeError("times: a sequence of GpsTime or a (weeks, tows) pair of arrays")
    return (
        np.array([t.week for t in seq], np.int64).reshape(-1),
        np.array([t.tow for t in seq], np.float64).reshape(-1),
    )


def raycast_scans(
    bmap: Any,
    times: Sequence[GpsTime] | tuple[np.ndarray, np.ndarray],
    positions_enu: np.ndarray,
    yaws_rad: np.ndarray,
    out_dir: str | os.PathLike,
    *,
    model: Vlp16Model = Vlp16Model(),
    seed: int = 0,
    ground_z_m: float | np.ndarray | None = None,
    mount_height_m: float = DEFAULT_MOUNT_HEIGHT_M,
    scans_per_file: int = 100,
    provenance: dict[str, Any] | None = None,
) -> Path:
    """Ray-cast SIMULATED scans from N poses against ``bmap``'s mesh and write a scan folder.

    ``bmap``: anything with ``vertices`` (V,3) [m, local ENU] and ``triangles`` (T,3) (a
    :class:`~urbannav_gtsam.maps.BuildingMap`). ``times``: N GpsTime, or a (weeks, tows) pair of
    (N,) arrays, strictly increasing. ``positions_enu`` (N,3) [m] in bmap's ENU frame;
    ``yaws_rad`` (N,) [rad, CCW from East] of the sensor x axis (level sensor). ``ground_z_m``:
    None = a level ground ``mount_height_m`` [m] below each sensor position (see the module
    docstring); a float = one ground plane at that ENU z [m] for all scans; (N,) = per scan.
    ``model``: beam geometry and range noise; ``seed``: noise seed (same inputs, same bytes).
    ``provenance``: extra JSON-ready facts stored in ``sensor.json``'s ``provenance``.

    Writes ``out_dir`` (created if needed): the simulator's chunk files and ``sensor.json``
    (``SimScanReader`` reads it), marked ``"simulated": true`` with the note that these scans are
    ray-cast, not recorded, and ``poses.csv``. Returns ``out_dir`` as a Path.
    """
    weeks, tows = _as_times(times)
    n = len(weeks)
    p = np.asarray(positions_enu, dtype=np.float64)
    y = np.asarray(yaws_rad, dtype=np.float64)
    if p.shape != (n, 3) or y.shape != (n,):
        raise ValueError(
            f"positions_enu {p.shape} / yaws_rad {y.shape}: expected ({n},3) / ({n},) for {n} times"
        )
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(y))):
        raise ValueError("positions_enu / yaws_rad: must be finite")
    per_scan = ground_z_m is None or np.ndim(ground_z_m) > 0
    if ground_z_m is None:
        if not 0.0 <= mount_height_m < math.inf:
            raise ValueError(f"mount_height_m {mount_height_m!r}: must be a finite height >= 0 [m]")
        ground = p[:, 2] - float(mount_height_m)
        ground_desc = (
            f"level plane per scan, {float(mount_height_m):g} m below the sensor (mount height)"
        )
    else:
        ground = np.broadcast_to(np.asarray(ground_z_m, dtype=np.float64), (n,)).copy()
        if np.ndim(ground_z_m) == 0:
            ground_desc = f"one level plane at ENU z = {float(ground_z_m):g} m"
        else:
            if np.shape(ground_z_m) != (n,):
                raise ValueError(f"ground_z_m: shape {np.shape(ground_z_m)}, expected () or ({n},)")
            ground_desc = "level plane per scan at the given ENU z (poses.csv ground_z_m)"
    if not np.all(np.isfinite(ground)):
        raise ValueError("ground_z_m: must be finite")

    out = Path(out_dir)
    vertices, triangles = np.asarray(bmap.vertices), np.asarray(bmap.triangles)
    rng = np.random.default_rng(seed)
    writer = ScanWriter(out, model, scans_per_file)
    shared = (
        None
        if per_scan
        else LidarSimulator(vertices, triangles, float(ground[0]) if n else 0.0, model)
    )
    n_points = np.zeros(n, np.int64)
    t_cast = 0.0
    # compress/write block k (zlib, one core) while block k+1 is cast (Embree, all cores)
    with ThreadPoolExecutor(max_workers=1) as pool:
        pending = None
        for s in range(0, n, scans_per_file):
            e = min(n, s + scans_per_file)
            t0 = time.perf_counter()
            if shared is not None:
                block = shared.scans(p[s:e], y[s:e], rng)
            else:
                block = np.empty((e - s, model.n_beams, model.n_az), np.float32)
                for i in range(s, e):
                    sim = LidarSimulator(vertices, triangles, float(ground[i]), model)
                    block[i - s] = sim.scan(p[i], float(y[i]), rng)
            t_cast += time.perf_counter() - t0
            n_points[s:e] = (block > 0).sum(axis=(1, 2))
            if pending is not None:
                pending.result()
            pending = pool.submit(writer.add, weeks[s:e], tows[s:e], block)
        if pending is not None:
            pending.result()
    writer.close()

    # poses.csv: what each scan was cast from (deterministic text)
    lines = [
        f"# {SIMULATED_NOTE}",
        (
            "# pose of each scan: GPS week, tow [s], sensor position in the map's local ENU frame [m], "
            "sensor x-axis yaw [rad, CCW from East], ground plane ENU z [m]"
        ),
        "week,tow,east_m,north_m,up_m,yaw_rad,ground_z_m",
    ]
    lines += [
        f"{int(w)},{t:.6f},{pe:.4f},{pn:.4f},{pu:.4f},{yy:.9f},{g:.4f}"
        for w, t, (pe, pn, pu), yy, g in zip(weeks, tows, p, y, ground, strict=True)
    ]
    atomic_write_text(out / POSES_FILE, "\n".join(lines) + "\n")

    # sensor.json: the writer's description plus the simulated/provenance note
    sensor = out / SENSOR_FILE
    meta = json.loads(sensor.read_text(encoding="utf-8"))
    meta["description"] = (
        "SIMULATED (ray-cast against a building model, not recorded). " + meta["description"]
    )
    meta["simulated"] = True
    origin = getattr(bmap, "origin_ecef_m", None)
    meta["provenance"] = {
        "note": SIMULATED_NOTE,
        "generator": f"urbannav_gtsam.sim.raycast_truth v{VERSION}",
        "frame": "local ENU [m] of the building map"
        + (
            f", origin ECEF {[round(float(v), 4) for v in np.asarray(origin).reshape(3)]} m"
            if origin is not None
            else ""
        ),
        "ground": ground_desc,
        "seed": int(seed),
        "poses_file": POSES_FILE,
        "mesh_triangles": len(triangles),
        "points_per_scan": {
            "min": int(n_points.min()) if n else 0,
            "median": float(np.median(n_points)) if n else 0.0,
            "max": int(n_points.max()) if n else 0,
        },
        **(provenance or {}),
    }
    atomic_write_text(sensor, json.dumps(meta, indent=2, sort_keys=True) + "\n")
    log.debug("ray-cast %d scans into %s: %.2f s casting", n, out, t_cast)
    return out


def read_poses(
    folder: str | os.PathLike,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``poses.csv`` of a ray-cast folder: (weeks (N,) int, tows (N,) [s], positions (N,3) [m ENU],
    yaws (N,) [rad], ground z (N,) [m])."""
    path = Path(folder) / POSES_FILE
    try:
        a = np.loadtxt(path, delimiter=",", comments="#", skiprows=3, ndmin=2)
    except (OSError, ValueError) as exc:
        raise ScanFileError(f"{path}: cannot read ray-cast poses ({exc})") from exc
    if a.shape[1:] != (7,):
        raise ScanFileError(f"{path}: expected 7 columns, got {a.shape[1:]}")
    return a[:, 0].astype(np.int64), a[:, 1], a[:, 2:5], a[:, 5], a[:, 6]


def default_raycast_cache_dir() -> Path:
    """``$URBANNAV_CACHE/raycast_scans`` if the env var is set, else ``~/.cache/urbannav_gtsam/raycast_scans``."""
    root = os.environ.get("URBANNAV_CACHE")
    base = Path(root).expanduser() if root else Path.home() / ".cache" / "urbannav_gtsam"
    return base / "raycast_scans"


def _file_stamp(path: Any) -> dict[str, Any] | None:
    if path is None:
        return None
    p = Path(path)
    try:
        st = p.stat()
    except OSError:
        return {"path": str(p), "missing": True}
    return {"name": p.name, "size": st.st_size, "mtime_ns": st.st_mtime_ns}


def _truth_poses(
    dataset: Any, bmap: Any, rate_hz: float, max_duration_s: float | None
) -> tuple[list[GpsTime], np.ndarray, np.ndarray, float]:
    """Sample times, ENU positions [m], heading (truth body x yaw) [rad] and mount yaw [rad]."""
    from urbannav_gtsam.datasets.truth import truth_at
    from urbannav_gtsam.lidar.compass import SimulatedCompass

    truth = getattr(dataset, "truth", None)
    folder = getattr(dataset, "path", None)
    if truth is None or len(truth) < 2 or folder is None:
        raise ValueError(
            f"{getattr(dataset, 'name', dataset)}: needs a truth trajectory and a dataset folder"
        )
    # the truth orientation, exactly as the simulated compass reads it, WITHOUT its noise
    heading = SimulatedCompass.from_urbannav_truth(
        Path(folder), noise_deg=0.0, bias_walk_deg_per_sqrt_s=0.0
    )
    t_first, t_last = (
        min(truth.times, key=lambda t: t.total_seconds),
        max(truth.times, key=lambda t: t.total_seconds),
    )
    h_first, h_last = (
        heading.ref.add(float(heading.t_s[0])),
        heading.ref.add(float(heading.t_s[-1])),
    )
    start = t_first if t_first - h_first >= 0.0 else h_first
    span = min(t_last - start, h_last - start)
    if max_duration_s is not None:
        span = min(span, float(max_duration_s))
    if not span >= 0.0:
        raise ValueError(
            f"{getattr(dataset, 'name', dataset)}: truth positions and orientation do not overlap"
        )
    k = np.arange(math.floor(span * rate_hz + 1e-9) + 1)
    times = [start.add(float(x) / rate_hz) for x in k]
    ecef = truth_at(truth, times)
    yaw = np.array([heading.heading_enu(t) for t in times])
    ok = np.isfinite(ecef).all(axis=1) & np.isfinite(yaw)
    if not ok.all():
        log.warning(
            "%s: %d of %d ray-cast sample times fall in truth gaps and are skipped",
            getattr(dataset, "name", "dataset"),
            int((~ok).sum()),
            len(ok),
        )
    times = [t for t, good in zip(times, ok, strict=True) if good]
    enu = bmap.frame.to_enu(ecef[ok]).reshape(-1, 3)
    mount = math.radians(float(getattr(dataset, "lidar_mount_yaw_deg", 0.0) or 0.0))
    return times, enu, yaw[ok], mount


def raycast_truth_scans(
    dataset: Any,
    bmap: Any,
    cache_dir: str | os.PathLike | None = None,
    *,
    rate_hz: float = 10.0,
    seed: int = 0,
    max_duration_s: float | None = None,
    model: Vlp16Model = Vlp16Model(),
    mount_height_m: float = DEFAULT_MOUNT_HEIGHT_M,
) -> Path:
    """SIMULATED scans of an UrbanNav drive: ray-cast against ``bmap`` along the truth path (cached).

    Samples the truth every ``1 / rate_hz`` s over the span where both the truth positions
    (``dataset.truth``, ECEF -> ``bmap.frame.to_enu``, linear interpolation) and the truth
    orientation (``groundtruth/span_cpt_local_tum.txt`` read as ``SimulatedCompass.from_urbannav_truth``
    does, without noise) exist, from the first truth time for at most ``max_duration_s`` [s] (None:
    all). The sensor sits at the truth point (the SPAN-LiDAR lever arm is ignored), level, its x
    axis at ``heading + dataset.lidar_mount_yaw_deg`` (see the module docstring: on TST that axis
    points to the rear, as the real LiDAR's did); ground ``mount_height_m`` below it.

    Cache: ``cache_dir`` (default :func:`default_raycast_cache_dir`) ``/<name>-<key>``, key = a
    hash of the dataset name, the building file's and the truth files' size/mtime, the map
    (origin, height offset, ground height, crop radius, a digest of the mesh), rate, seed,
    duration, model, mount height/yaw and :data:`VERSION`. A complete cached folder is reused;
    otherwise the scans are written to a temporary folder beside it and renamed into place, so an
    interrupted run leaves no partial cache. Returns the folder.

    The default keeps the LiDAR's own rate (scan-to-scan odometry needs it; map matching at 1 Hz
    takes every 10th scan); on the TST drive about a quarter of the scans see no building within
    100 m, as the model covers only part of the path.
    """
    if not 0.0 < rate_hz < math.inf:
        raise ValueError(f"rate_hz {rate_hz!r}: must be > 0")
    name = str(getattr(dataset, "name", "dataset"))
    folder = getattr(dataset, "path", None)
    gt = Path(folder) / "groundtruth" if folder is not None else None
    mesh = hashlib.sha256()
    mesh.update(np.ascontiguousarray(bmap.vertices, np.float64).tobytes())
    mesh.update(np.ascontiguousarray(bmap.triangles, np.int64).tobytes())
    mount_yaw_deg = float(getattr(dataset, "lidar_mount_yaw_deg", 0.0) or 0.0)
    params = {
        "version": VERSION,
        "dataset": name,
        "buildings": _file_stamp(getattr(dataset, "buildings", None)),
        "truth": getattr(getattr(dataset, "truth", None), "source", ""),
        "truth_files": [_file_stamp(p) for p in sorted(gt.glob("*"))]
        if gt is not None and gt.is_dir()
        else [],
        "map": {
            "origin_mm": [
                round(float(v) * 1000.0) for v in np.asarray(bmap.origin_ecef_m).reshape(3)
            ],
            "height_offset_m": getattr(bmap, "height_offset_m", None),
            "ground_height_m": getattr(bmap, "ground_height_m", None),
            "crop_radius_m": getattr(bmap, "crop_radius_m", None),
            "mesh_sha256": mesh.hexdigest(),
        },
        "rate_hz": float(rate_hz),
        "seed": int(seed),
        "max_duration_s": None if max_duration_s is None else float(max_duration_s),
        "model": model.to_dict(),
        "mount_height_m": float(mount_height_m),
        "mount_yaw_deg": mount_yaw_deg,
    }
    key = hashlib.sha256(json.dumps(params, sort_keys=True, default=str).encode()).hexdigest()[:20]
    root = default_raycast_cache_dir() if cache_dir is None else Path(cache_dir)
    final = root / f"{name}-{key}"
    if final.is_dir():
        try:
            reader = SimScanReader(final)
            meta = json.loads((final / SENSOR_FILE).read_text(encoding="utf-8"))
            if (
                meta.get("simulated") is True
                and meta.get("provenance", {}).get("cache_key") == key
                and len(reader) == meta["provenance"].get("n_scans_expected")
            ):
                log.info(
                    "%s: reusing %d SIMULATED ray-cast scans from %s", name, len(reader), final
                )
                return final
        except (ScanFileError, OSError, ValueError, KeyError, AttributeError) as exc:
            log.warning(
                "%s: cached ray-cast scans %s unusable (%s); regenerating", name, final, exc
            )
        shutil.rmtree(final, ignore_errors=True)

    t0 = time.perf_counter()
    times, enu, heading, mount = _truth_poses(dataset, bmap, rate_hz, max_duration_s)
    if not times:
        raise ValueError(f"{name}: no truth samples to ray-cast from")
    inside = (
        np.asarray(bmap.inside(enu), bool) if hasattr(bmap, "inside") else np.zeros(len(enu), bool)
    )
    if inside.any():
        log.warning(
            "%s: %d truth poses lie inside building footprints (their scans see walls from inside)",
            name,
            int(inside.sum()),
        )
    yaws = (heading + mount + math.pi) % (2.0 * math.pi) - math.pi
    root.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=root, prefix=f".{final.name}.tmp-"))
    try:
        provenance = {
            "dataset": name,
            "dataset_path": str(folder) if folder is not None else None,
            "buildings": str(getattr(dataset, "buildings", None)),
            "path_source": "truth positions (dataset.truth, linear interpolation) and SPAN-CPT body-x "
            "yaw (groundtruth/span_cpt_local_tum.txt via SimulatedCompass.from_urbannav_truth, "
            "no noise); sensor at the truth point, level",
            "yaw": f"sensor x yaw = truth heading + mount yaw {mount_yaw_deg:g} deg (on TST the truth body x "
            "and the real LiDAR's x point to the vehicle's rear)",
            "rate_hz": float(rate_hz),
            "max_duration_s": params["max_duration_s"],
            "map": params["map"],
            "poses_inside_buildings": int(inside.sum()),
            "cache_key": key,
            "n_scans_expected": len(times),
        }
        raycast_scans(
            bmap,
            times,
            enu,
            yaws,
            tmp,
            model=model,
            seed=seed,
            mount_height_m=mount_height_m,
            provenance=provenance,
        )
        os.chmod(tmp, 0o755)
        try:
            os.rename(tmp, final)
        except OSError:
            if not (final / SENSOR_FILE).is_file():  # not a concurrent writer's finished folder
                raise
            shutil.rmtree(tmp, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    dt = time.perf_counter() - t0
    log.info(
        "%s: ray-cast %d SIMULATED scans (%.1f Hz, %.0f s of truth) in %.1f s (%.1f ms/scan) -> %s",
        name,
        len(times),
        rate_hz,
        times[-1] - times[0],
        dt,
        1e3 * dt / len(times),
        final,
    )
    return final

"""Oracles: call one reader on a case's files and judge what it returned.

Each ``call_*`` returns ``("error", exc)`` for the reader's documented error type, or
``("ok", problems)`` with the list of what is insane in its result (empty: sane).
:func:`run_case_inline` turns that into a verdict. The readers are imported inside the calls, so
only the worker process (:mod:`urbannav_gtsam.fuzz.worker`) loads them.
"""

from __future__ import annotations

import itertools
import math
import traceback
from pathlib import Path
from typing import Any

import numpy as np

#: ("error", the documented exception) or ("ok", problems found in the result)
Outcome = tuple[str, Any]


def _finite(a: Any) -> bool:
    """Every element of ``a`` (as float) is finite."""
    return bool(np.all(np.isfinite(np.asarray(a, float))))


def call_rinex(paths: dict[str, str], extra: dict[str, Any]) -> Outcome:
    """RINEX obs + GPS/BeiDou nav: epochs strictly time-ordered, finite pseudoranges and satellite positions."""
    from urbannav_gtsam.gnss.rinex import RinexError, read_rinex

    try:
        data = read_rinex(
            [paths["obs"]],
            [paths["nav_n"], paths["nav_b"]],
            ("G", "C", "E", "R"),
            allow_truncated_tail=extra.get("allow_truncated_tail", False),
        )
    except RinexError as exc:
        return "error", exc
    problems = []
    if not data.epochs:
        problems.append("no epochs returned")
    for a, b in zip(data.epochs, data.epochs[1:]):
        if not (b.time - a.time) > 0.0:
            problems.append(f"epochs not strictly time-ordered: {a.time} then {b.time}")
            break
    for e in data.epochs:
        if not math.isfinite(e.time.tow):
            problems.append(f"non-finite epoch time {e.time}")
        if len(e.pseudorange_m) == 0 or not _finite(e.pseudorange_m):
            problems.append(f"epoch {e.time}: empty or non-finite pseudoranges {e.pseudorange_m}")
        if not _finite(e.sat_pos_ecef_m):
            problems.append(f"epoch {e.time}: non-finite satellite positions")
        if problems:
            break
    return "ok", problems


def call_truth(paths: dict[str, str], extra: dict[str, Any]) -> Outcome:
    """Truth (LLH CSV or TUM at an ECEF origin): finite positions, one per time, times sorted."""
    from urbannav_gtsam.datasets.truth import TruthError, read_truth

    origin = extra.get("origin_ecef_m")
    try:
        truth = read_truth(
            Path(paths["truth"]), origin_ecef_m=None if origin is None else np.array(origin)
        )
    except TruthError as exc:
        return "error", exc
    problems = []
    pos = np.asarray(truth.pos_ecef_m)
    if pos.shape != (len(truth.times), 3) or len(truth.times) == 0:
        problems.append(f"bad shape {pos.shape} for {len(truth.times)} times")
    elif not _finite(pos):
        problems.append(
            f"non-finite truth positions (first bad row {np.flatnonzero(~np.isfinite(pos).all(axis=1))[0]})"
        )
    if not all(math.isfinite(t.tow) for t in truth.times):
        problems.append("non-finite truth times")
    elif any((b - a) < 0 for a, b in zip(truth.times, truth.times[1:])):
        problems.append("truth times not sorted")
    return "ok", problems


def call_buildings(paths: dict[str, str], extra: dict[str, Any]) -> Outcome:
    """Building files: non-empty, heights finite in [0, 1000] m, non-empty finite footprints."""
    from urbannav_gtsam.maps.readers import BuildingFileError, read_buildings

    try:
        buildings = read_buildings(paths["buildings"])
    except BuildingFileError as exc:
        return "error", exc
    problems = []
    if not buildings:
        problems.append("empty building list returned")
    for b in buildings:
        if not (math.isfinite(b.top_m) and 0.0 <= b.top_m <= 1000.0):
            problems.append(f"{b.source}: height {b.top_m!r}")
        fp = b.footprint_lonlat
        if fp.is_empty or not (fp.area > 0) or not _finite(fp.exterior.coords):
            problems.append(f"{b.source}: empty/degenerate/non-finite footprint {fp.wkt[:80]}")
        if problems:
            break
    return "ok", problems


def call_config(paths: dict[str, str], extra: dict[str, Any]) -> Outcome:
    """A YAML config: a RunConfig."""
    from urbannav_gtsam.config import ConfigError, RunConfig, load_config

    try:
        cfg = load_config(paths["config"])
    except ConfigError as exc:
        return "error", exc
    return "ok", [] if isinstance(cfg, RunConfig) else [f"returned {type(cfg).__name__}"]


def check_odometry(odom) -> list[str]:
    """Problems of a PrecomputedOdometry: fewer than 2 poses, non-finite or unordered poses."""
    problems = []
    if len(odom) < 2:
        problems.append(f"{len(odom)} poses")
    if not (_finite(odom.t_s) and _finite(odom.positions_m) and _finite(odom.rotations)):
        problems.append("non-finite poses")
    elif np.any(np.diff(odom.t_s) <= 0):
        problems.append("pose times not increasing")
    return problems


def call_odom_tum(paths: dict[str, str], extra: dict[str, Any]) -> Outcome:
    """A TUM odometry file: >= 2 finite poses with increasing times."""
    from urbannav_gtsam.lidar.odometry import OdometryFileError, PrecomputedOdometry

    try:
        odom = PrecomputedOdometry.from_tum(Path(paths["odom"]))
    except OdometryFileError as exc:
        return "error", exc
    return "ok", check_odometry(odom)


def call_odom_kitti(paths: dict[str, str], extra: dict[str, Any]) -> Outcome:
    """A KITTI pose file with its GPS times (``extra['times']``): as for TUM."""
    from urbannav_gtsam.lidar.odometry import OdometryFileError, PrecomputedOdometry
    from urbannav_gtsam.records import GpsTime

    times = [GpsTime(w, t) for w, t in extra["times"]]
    try:
        odom = PrecomputedOdometry.from_kitti(Path(paths["odom"]), times)
    except OdometryFileError as exc:
        return "error", exc
    return "ok", check_odometry(odom)


def call_scan(paths: dict[str, str], extra: dict[str, Any]) -> Outcome:
    """A PCD / PLY / KITTI .bin scan: an (N,3) float32 array of finite points."""
    from urbannav_gtsam.lidar.scan_files import ScanFileError, read_scan_file

    try:
        pts = read_scan_file(paths["scan"])
    except ScanFileError as exc:
        return "error", exc
    if (
        not isinstance(pts, np.ndarray)
        or pts.dtype != np.float32
        or pts.ndim != 2
        or pts.shape[1] != 3
    ):
        return "ok", [
            f"returned {type(pts).__name__} {getattr(pts, 'dtype', '')}{getattr(pts, 'shape', '')}"
        ]
    return "ok", [] if np.isfinite(pts).all() else ["non-finite points returned"]


def call_bag(paths: dict[str, str], extra: dict[str, Any]) -> Outcome:
    """A ROS1 bag: every scan's points an (N,3) float32 array of finite points."""
    from urbannav_gtsam.lidar.scan_files import ScanFileError, read_bag_scans

    try:
        scans = list(read_bag_scans(paths["bag"]))
    except ScanFileError as exc:
        return "error", exc
    bad = [
        f"scan {k}: points {getattr(s.points, 'dtype', '')}{getattr(s.points, 'shape', '')}"
        for k, s in enumerate(scans)
        if not (
            isinstance(s.points, np.ndarray)
            and s.points.dtype == np.float32
            and s.points.ndim == 2
            and s.points.shape[1] == 3
            and np.isfinite(s.points).all()
        )
    ]
    return "ok", bad


def call_orientation(paths: dict[str, str], extra: dict[str, Any]) -> Outcome:
    """A TUM orientation file: finite headings at increasing times."""
    from urbannav_gtsam.lidar.compass import SimulatedCompass
    from urbannav_gtsam.lidar.odometry import OdometryFileError

    try:
        c = SimulatedCompass.from_tum_file(Path(paths["ori"]))
    except OdometryFileError as exc:
        return "error", exc
    problems = []
    if not (_finite(c.samples_rad) and _finite(c.t_s)) or np.any(np.diff(c.t_s) <= 0):
        problems.append("non-finite or unordered headings")
    return "ok", problems


def call_calibration(paths: dict[str, str], extra: dict[str, Any]) -> Outcome:
    """calibration/extrinsic.yaml: every transform a finite 4x4."""
    from urbannav_gtsam.datasets.base import DatasetError
    from urbannav_gtsam.datasets.calibration import read_extrinsics

    try:
        mats = read_extrinsics(Path(paths["cal"]))
    except DatasetError as exc:
        return "error", exc
    return "ok", [
        f"{k}: not a finite 4x4"
        for k, m in mats.items()
        if not (isinstance(m, np.ndarray) and m.shape == (4, 4) and _finite(m))
    ]


def call_barometer(paths: dict[str, str], extra: dict[str, Any]) -> Outcome:
    """barometer/pressure.csv: finite readings, positive (or unstated) sigmas, strictly
    increasing times."""
    from urbannav_gtsam.datasets.barometer import read_barometer
    from urbannav_gtsam.datasets.base import DatasetError

    try:
        readings = list(read_barometer(Path(paths["baro"])))
    except DatasetError as exc:
        return "error", exc
    problems = []
    if not readings:
        problems.append("no readings returned")
    if not all(
        math.isfinite(r.pressure_altitude_m) and (math.isnan(r.sigma_m) or r.sigma_m > 0)
        for r in readings
    ):
        problems.append("a non-finite reading or a sigma <= 0 (NaN: none stated)")
    if any(not (b.time - a.time) > 0.0 for a, b in itertools.pairwise(readings)):
        problems.append("readings not strictly time-ordered")
    return "ok", problems


def call_metrics(paths: dict[str, str], extra: dict[str, Any]) -> Outcome:
    """metrics.json for ``urbannav evaluate``: its metrics a dict."""
    from urbannav_gtsam.evaluate import EvaluationError, load_run

    try:
        run = load_run(Path(paths["metrics"]).parent)
    except EvaluationError as exc:
        return "error", exc
    return "ok", [] if isinstance(run.metrics, dict) else [
        f"metrics is {type(run.metrics).__name__}"
    ]


CALLS = {
    "rinex": call_rinex,
    "truth": call_truth,
    "buildings": call_buildings,
    "config": call_config,
    "odom_tum": call_odom_tum,
    "odom_kitti": call_odom_kitti,
    "scan": call_scan,
    "bag": call_bag,
    "orientation": call_orientation,
    "calibration": call_calibration,
    "barometer": call_barometer,
    "metrics": call_metrics,
}


def run_case_inline(
    call: str, paths: dict[str, str], extra: dict[str, Any]
) -> tuple[str, str, str]:
    """(status, summary, traceback) of one reader call in this process.

    status: ``ok`` (sane result), ``documented`` (documented error naming a file), ``crash``
    (undocumented exception, or documented error not naming the file) or ``bad`` (insane result).
    """
    try:
        kind, payload = CALLS[call](paths, extra)
    except BaseException as exc:
        if isinstance(exc, (KeyboardInterrupt, SystemExit)):
            raise
        tb = traceback.format_exc()
        return "crash", f"{type(exc).__name__}: {str(exc)[:300]}", tb
    if kind == "error":
        msg = str(payload)
        if not any(p in msg for p in paths.values()):
            return (
                "crash",
                f"{type(payload).__name__} does not name the file: {msg[:300]}",
                "".join(traceback.format_exception(payload)),
            )
        return "documented", f"{type(payload).__name__}: {msg[:200]}", ""
    if payload:
        return "bad", "insane result: " + "; ".join(payload)[:400], ""
    return "ok", "", ""

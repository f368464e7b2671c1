"""Trajectory writers (CSV with ECEF + geodetic + ENU sigmas, TUM and KITTI in a local ENU frame,
KML and GeoJSON in WGS84) and the run provenance file ``run.json``.

CSV header (one row per estimate, in the given order)::

    gps_week,tow_s,x_ecef_m,y_ecef_m,z_ecef_m,lat_deg,lon_deg,h_m,sigma_e_m,sigma_n_m,sigma_u_m,
    status,reason,hpl_m,vpl_m

``tow_s`` GPS seconds of week [s] (6 decimals), ECEF [m] (mm), lat/lon [deg] (9 decimals),
ellipsoidal height [m], 1-sigma ENU [m] (``nan`` when unknown); ``status`` ``fix`` | ``coast`` |
``failed``, ``reason`` a snake_case key (empty when fine), ``hpl_m`` / ``vpl_m`` the protection
levels [m] (``nan`` when unknown); see :mod:`urbannav_gtsam.protection`. A ``failed`` row is an
estimate the integrity gate refused (its position is the refused one, for diagnosis: never use
it). Files written before these four columns (:data:`CSV_HEADER_V1`) are read as well.

TUM rows ``t x y z qx qy qz qw``: ``t`` = UNIX time [s] (UTC-based: GPS time minus the GPS-UTC
leap seconds, 6 decimals), the time base of ROS stamps and of the simulator's
``groundtruth/truth_tum.txt``, so ``evo_ape tum`` pairs the two as they are; ``x y z`` = ENU [m]
at the given ECEF origin, identity quaternion (no attitude yet).
KITTI, KML, GeoJSON and run.json: see the section comment above :func:`write_trajectory_kitti`.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import sys
from datetime import UTC, datetime
from pathlib import Path
from xml.sax.saxutils import escape

import numpy as np

from urbannav_gtsam.atomic import atomic_write_text
from urbannav_gtsam.datasets.truth import gps_to_unix_s
from urbannav_gtsam.geodesy import LocalFrame, ecef_to_lla
from urbannav_gtsam.records import Estimate, GpsTime, SatelliteLabels
from urbannav_gtsam.sinks import Sink

CSV_HEADER_V1 = (
    "gps_week,tow_s,x_ecef_m,y_ecef_m,z_ecef_m,lat_deg,lon_deg,h_m,sigma_e_m,sigma_n_m,sigma_u_m"
)
#: The trajectory CSV header: the first version's columns, then the integrity columns.
CSV_HEADER = CSV_HEADER_V1 + ",status,reason,hpl_m,vpl_m"


def _prepare(path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


class LiveTrajectoryWriter(Sink):
    """A sink that appends each online estimate to a CSV as soon as it exists (header
    :data:`CSV_HEADER`), one complete line per write, flushed: a replay killed at any point
    leaves a valid partial trajectory (at most the line being written is cut, and readers skip
    a last line without its newline)."""

    def __init__(self, path: Path) -> None:
        self.path = _prepare(path)
        self._f = self.path.open("w", encoding="utf-8")
        self._f.write(CSV_HEADER + "\n")
        self._f.flush()

    def on_epoch(self, record) -> None:
        self._f.write(_csv_line(record.estimate) + "\n")
        self._f.flush()

    def on_finish(self, result) -> None:
        self.close()

    def close(self) -> None:
        if not self._f.closed:
            os.fsync(self._f.fileno())
            self._f.close()


def write_trajectory_csv(
    path: Path, estimates: list[Estimate], refused: list[Estimate] | None = None
) -> Path:
    """Write estimates as CSV (header :data:`CSV_HEADER`); creates parent folders. ``refused``:
    estimates the integrity gate refused, merged in time order as ``failed`` rows."""
    path = _prepare(path)
    if refused:
        estimates = sorted([*estimates, *refused], key=lambda e: e.time)
    return atomic_write_text(
        path, "\n".join([CSV_HEADER] + [_csv_line(e) for e in estimates]) + "\n"
    )


def _csv_line(est: Estimate) -> str:
    xyz = np.asarray(est.pos_ecef_m, float).reshape(3)
    lat, lon, h = ecef_to_lla(xyz)
    sig = np.asarray(est.sigma_enu_m, float).reshape(3)
    reason = str(est.reason).replace(",", ";")
    return (
        f"{est.time.week:d},{est.time.tow:.6f},{xyz[0]:.3f},{xyz[1]:.3f},{xyz[2]:.3f},"
        f"{np.degrees(lat):.9f},{np.degrees(lon):.9f},{h:.3f},{sig[0]:.3f},{sig[1]:.3f},{sig[2]:.3f},"
        f"{est.status},{reason},{float(est.hpl_m):.3f},{float(est.vpl_m):.3f}"
    )


def read_trajectory_csv(path: Path, include_failed: bool = False) -> list[Estimate]:
    """Read a CSV written by :func:`write_trajectory_csv` or :class:`LiveTrajectoryWriter` back
    (velocities unknown -> NaN); an unterminated last line is skipped. Files of the first
    version (:data:`CSV_HEADER_V1`, no integrity columns) read as ``fix`` rows with unknown
    protection levels; rows cut short of the integrity columns too. ``failed`` rows (estimates
    the gate refused) are left out unless ``include_failed``."""
    text = Path(path).read_text(encoding="utf-8")
    lines = text.splitlines()
    if lines and not text.endswith("\n"):
        lines = lines[:-1]  # a line cut by a killed writer (see LiveTrajectoryWriter)
    if not lines or lines[0].strip() not in (CSV_HEADER, CSV_HEADER_V1):
        raise ValueError(f"{path}: not a trajectory CSV (expected header {CSV_HEADER!r})")
    out: list[Estimate] = []
    for line in lines[1:]:
        if not line.strip():
            continue
        f = line.split(",")
        status = f[11].strip() if len(f) > 11 and f[11].strip() else "fix"
        if status == "failed" and not include_failed:
            continue
        out.append(
            Estimate(
                time=GpsTime(int(f[0]), float(f[1])),
                pos_ecef_m=np.array([float(f[2]), float(f[3]), float(f[4])]),
                vel_ecef_mps=np.full(3, np.nan),
                sigma_enu_m=np.array([float(f[8]), float(f[9]), float(f[10])]),
                status=status,
                reason=f[12].strip() if len(f) > 12 else "",
                hpl_m=float(f[13]) if len(f) > 13 and f[13].strip() else float("nan"),
                vpl_m=float(f[14]) if len(f) > 14 and f[14].strip() else float("nan"),
            )
        )
    return out


def write_trajectory_tum(path: Path, estimates: list[Estimate], origin_ecef_m: np.ndarray) -> Path:
    """Write estimates as TUM rows in local ENU [m] at ``origin_ecef_m`` (ECEF [m]); UNIX time [s]."""
    path = _prepare(path)
    frame = LocalFrame(origin_ecef_m)
    lines = []
    for est in estimates:
        enu = frame.to_enu(np.asarray(est.pos_ecef_m, float).reshape(3))
        t = gps_to_unix_s(est.time)
        lines.append(f"{t:.6f} {enu[0]:.4f} {enu[1]:.4f} {enu[2]:.4f} 0 0 0 1")
    atomic_write_text(path, "\n".join(lines) + ("\n" if lines else ""))
    return path


SATELLITES_HEADER = (
    "gps_week,tow_s,sat_id,system,elevation_deg,cn0_dbhz,residual_m,weight,visibility,action"
)


def write_satellites_csv(path: Path, labels: list[SatelliteLabels]) -> Path:
    """Per epoch and satellite: elevation [deg], C/N0 [dB-Hz], pseudorange residual [m] at the
    estimate, the estimator's inlier weight in [0, 1] and, with a building map, its visibility
    class and action (header :data:`SATELLITES_HEADER`)."""
    path = _prepare(path)
    lines = [SATELLITES_HEADER]
    for lab in labels:
        for i in range(len(lab.sat_id)):
            vis = "" if lab.visibility is None else lab.visibility[i]
            act = "" if lab.action is None else lab.action[i]
            lines.append(
                f"{lab.time.week:d},{lab.time.tow:.6f},{lab.sat_id[i]},{lab.system[i]},"
                f"{np.degrees(lab.elevation_rad[i]):.2f},{lab.cn0_dbhz[i]:.1f},{lab.residual_m[i]:.3f},{lab.weight[i]:.4f},"
                f"{vis},{act}"
            )
    atomic_write_text(path, "\n".join(lines) + "\n")
    return path


LOOP_CLOSURES_HEADER = (
    "week_new,tow_new,week_old,tow_old,epoch_new,epoch_old,distance_m,fitness,rmse_m,"
    "correction_m,delta_e_m,delta_n_m,delta_u_m,accepted,reason"
)


def write_loop_closures_csv(path: Path, candidates: list) -> Path:
    """Every loop-closure candidate (``lidar.loop_closure.LoopCandidate``): times and epochs of
    both states, their 2D distance [m] at the estimate, the ICP fitness, point-to-plane RMSE [m],
    correction [m] and delta ENU [m] (new minus old), whether it was accepted and why not."""
    path = _prepare(path)
    lines = [LOOP_CLOSURES_HEADER]
    for c in candidates:
        d = c.delta_enu_m if c.delta_enu_m is not None else np.full(3, np.nan)
        reason = c.reason.replace(",", ";")
        lines.append(
            f"{c.t_new.week:d},{c.t_new.tow:.6f},{c.t_old.week:d},{c.t_old.tow:.6f},{c.k_new},{c.k_old},"
            f"{c.distance_m:.3f},{c.fitness:.3f},{c.rmse_m:.3f},{c.correction_m:.3f},{d[0]:.3f},{d[1]:.3f},"
            f"{d[2]:.3f},{int(c.accepted)},{reason}"
        )
    atomic_write_text(path, "\n".join(lines) + "\n")
    return path


# ---------------------------------------------------------------------------------------------
# Standard exchange formats (KITTI, KML, GeoJSON) and run provenance (run.json)
# ---------------------------------------------------------------------------------------------
#
# KITTI rows: 12 numbers, the 3x4 row-major pose [R | t] with R = identity (no attitude yet) and
# t = ENU [m] at the given ECEF origin (readable by ``evo_traj kitti``; KITTI carries no time, the
# row order is the estimate order). KML 2.2: one LineString Placemark, ``altitudeMode`` absolute,
# ``lon,lat,h`` with h the WGS84 *ellipsoidal* height [m] (no geoid model is applied, so the
# track sits a geoid undulation -- a few metres -- off KML's mean-sea-level datum). GeoJSON (RFC
# 7946, WGS84 lon/lat [deg], ellipsoidal height [m]): one LineString feature plus one Point
# feature per estimate with ``gps_week``, ``tow_s`` and the 1-sigma ENU [m] (null when unknown).
# Estimates with non-finite positions are left out of all three.

KML_NS = "http://www.opengis.net/kml/2.2"
#: Files at least this large are listed in run.json without a checksum [bytes].
CHECKSUM_MAX_BYTES = 200 * 1024 * 1024
#: Distributions whose versions run.json records (missing ones -> null).
RUN_PACKAGES = ("urbannav-gtsam", "gtsam", "numpy", "pyrtklib", "open3d")


def _finite(estimates: list[Estimate]) -> list[Estimate]:
    return [e for e in estimates if np.all(np.isfinite(np.asarray(e.pos_ecef_m, float)))]


def _lla_deg(estimates: list[Estimate]) -> np.ndarray:
    """(N, 3) lon [deg], lat [deg], ellipsoidal h [m] of the estimates."""
    if not estimates:
        return np.zeros((0, 3))
    lla = ecef_to_lla(np.array([np.asarray(e.pos_ecef_m, float).reshape(3) for e in estimates]))
    return np.column_stack([np.degrees(lla[:, 1]), np.degrees(lla[:, 0]), lla[:, 2]])


def write_trajectory_kitti(
    path: Path, estimates: list[Estimate], origin_ecef_m: np.ndarray
) -> Path:
    """Write KITTI pose rows ``1 0 0 e 0 1 0 n 0 0 1 u`` (ENU [m] at ``origin_ecef_m``, ECEF [m])."""
    path = _prepare(path)
    frame = LocalFrame(origin_ecef_m)
    lines = []
    for est in _finite(estimates):
        e, n, u = frame.to_enu(np.asarray(est.pos_ecef_m, float).reshape(3))
        lines.append(f"1 0 0 {e:.4f} 0 1 0 {n:.4f} 0 0 1 {u:.4f}")
    atomic_write_text(path, "\n".join(lines) + ("\n" if lines else ""))
    return path


def write_trajectory_kml(path: Path, estimates: list[Estimate], name: str = "trajectory") -> Path:
    """Write a KML 2.2 document with one LineString Placemark (absolute altitude, lon,lat,h)."""
    path = _prepare(path)
    good = _finite(estimates)
    coords = " ".join(f"{lon:.9f},{lat:.9f},{h:.3f}" for lon, lat, h in _lla_deg(good))
    when = ""
    if good:
        when = (
            f"<description>{len(good)} epochs, GPS week {good[0].time.week} tow {good[0].time.tow:.3f} s "
            f"to week {good[-1].time.week} tow {good[-1].time.tow:.3f} s; heights are WGS84 ellipsoidal [m]"
            "</description>"
        )
    text = (
        '<?xml version="1.0" encoding="UTF-8"?>\n'
        f'<kml xmlns="{KML_NS}">\n'
        "  <Document>\n"
        f"    <name>{escape(str(name))}</name>\n"
        '    <Style id="track"><LineStyle><color>ff0000ff</color><width>3</width></LineStyle></Style>\n'
        "    <Placemark>\n"
        f"      <name>{escape(str(name))}</name>\n"
        f"      {when}\n"
        "      <styleUrl>#track</styleUrl>\n"
        "      <LineString>\n"
        "        <tessellate>0</tessellate>\n"
        "        <altitudeMode>absolute</altitudeMode>\n"
        f"        <coordinates>{coords}</coordinates>\n"
        "      </LineString>\n"
        "    </Placemark>\n"
        "  </Document>\n"
        "</kml>\n"
    )
    atomic_write_text(path, text)
    return path


def _num(x: float, nd: int) -> float | None:
    x = float(x)
    return round(x, nd) if np.isfinite(x) else None


def write_trajectory_geojson(path: Path, estimates: list[Estimate]) -> Path:
    """Write an RFC 7946 FeatureCollection: a LineString of [lon, lat, h] (when there are at least
    two estimates) and one Point per estimate with ``gps_week``, ``tow_s``, ``sigma_{e,n,u}_m``."""
    path = _prepare(path)
    good = _finite(estimates)
    lla = _lla_deg(good)
    pos = [[round(float(lon), 9), round(float(lat), 9), round(float(h), 3)] for lon, lat, h in lla]
    features: list[dict] = []
    if len(pos) >= 2:
        features.append(
            {
                "type": "Feature",
                "geometry": {"type": "LineString", "coordinates": pos},
                "properties": {"kind": "trajectory", "epochs": len(pos)},
            }
        )
    for est, p in zip(good, pos):
        sig = np.asarray(est.sigma_enu_m, float).reshape(3)
        features.append(
            {
                "type": "Feature",
                "geometry": {"type": "Point", "coordinates": p},
                "properties": {
                    "kind": "epoch",
                    "gps_week": int(est.time.week),
                    "tow_s": round(float(est.time.tow), 6),
                    "sigma_e_m": _num(sig[0], 3),
                    "sigma_n_m": _num(sig[1], 3),
                    "sigma_u_m": _num(sig[2], 3),
                },
            }
        )
    doc = {"type": "FeatureCollection", "features": features}
    if len(lla):
        doc["bbox"] = [
            float(lla[:, 0].min()),
            float(lla[:, 1].min()),
            float(lla[:, 2].min()),
            float(lla[:, 0].max()),
            float(lla[:, 1].max()),
            float(lla[:, 2].max()),
        ]
    atomic_write_text(path, json.dumps(doc, allow_nan=False, separators=(",", ":")) + "\n")
    return path


_SHA_CACHE: dict[tuple[str, int, int], str] = {}


def file_checksum(path: Path, max_bytes: int = CHECKSUM_MAX_BYTES) -> dict:
    """``{"bytes": size, "sha256": hex}`` of a file; sha256 is null (with a ``note``) for files of
    ``max_bytes`` or more, and for missing ones. Cached per (path, size, mtime) in the process."""
    path = Path(path)
    try:
        st = path.stat()
    except OSError as exc:
        return {"bytes": None, "sha256": None, "note": f"unreadable: {exc.strerror or exc}"}
    if st.st_size >= max_bytes:
        return {
            "bytes": st.st_size,
            "sha256": None,
            "note": f"not hashed (>= {max_bytes // 2**20} MB)",
        }
    key = (str(path.resolve()), st.st_size, st.st_mtime_ns)
    if key not in _SHA_CACHE:
        h = hashlib.sha256()
        with path.open("rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        _SHA_CACHE[key] = h.hexdigest()
    return {"bytes": st.st_size, "sha256": _SHA_CACHE[key]}


def dataset_files(dataset) -> list[Path]:
    """The data files of a dataset worth a checksum: its ``obs_paths``, ``nav_paths``, the truth
    file (``truth.source`` when it is a file) and the building model; empty for in-memory ones."""
    files: list[Path] = []
    for attr in ("obs_paths", "nav_paths"):
        files.extend(Path(p) for p in (getattr(dataset, attr, None) or []))
    if getattr(dataset, "path", None) is not None and Path(dataset.path).is_file() and not files:
        files.append(Path(dataset.path))
    truth = getattr(dataset, "truth", None)
    if truth is not None and truth.source and Path(truth.source).is_file():
        files.append(Path(truth.source))
    if getattr(dataset, "buildings", None) is not None and Path(dataset.buildings).is_file():
        files.append(Path(dataset.buildings))
    return list(dict.fromkeys(files))


def region_segments(truth) -> list[list]:
    """Runs of equal region label along the truth: ``[[week, first_tow_s, last_tow_s, label], ...]``
    (empty without labels), so an evaluation can shade the epochs a run was scored by region."""
    if truth is None or truth.region is None or len(truth.region) != len(truth) or len(truth) == 0:
        return []
    labels = np.asarray(truth.region).astype(str)
    out: list[list] = []
    for t, lab in zip(truth.times, labels):
        if out and out[-1][3] == lab and out[-1][0] == t.week:
            out[-1][2] = round(float(t.tow), 6)
        else:
            out.append([int(t.week), round(float(t.tow), 6), round(float(t.tow), 6), str(lab)])
    return out


def package_versions(names=RUN_PACKAGES) -> dict[str, str | None]:
    """Installed versions (importlib.metadata) of ``names``; null for the ones not installed."""
    from importlib import metadata

    out: dict[str, str | None] = {}
    for name in names:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


#: The values of run.json's top-level ``"status"``: "running" (written first, when the run starts;
#: still there after a kill), then "complete", "interrupted" (Ctrl-C / SIGTERM: outputs cover the
#: epochs processed) or "failed" (with ``"error"``). Only "complete" outputs are a whole run.
RUN_STATUSES = ("running", "complete", "interrupted", "failed")


def write_run_status(path: Path, status: str, **fields) -> dict:
    """Set run.json's top-level ``"status"`` (and ``fields``, e.g. ``error``) at ``path``, keeping
    what an earlier write of this run put there; atomic. Returns the document."""
    if status not in RUN_STATUSES:
        raise ValueError(f"run status {status!r} not one of {RUN_STATUSES}")
    path = Path(path)
    doc: dict = {}
    try:  # a new run ("running") starts afresh; its end keeps what its start wrote
        old = json.loads(path.read_text(encoding="utf-8")) if status != "running" else {}
        doc = old if isinstance(old, dict) else {}
    except (OSError, ValueError):
        pass
    doc = {"schema": 1, **doc, "status": status, **fields}
    if status == "running":
        doc.setdefault("command", list(sys.argv))
        doc.setdefault("start_time_utc", datetime.now(UTC).isoformat(timespec="seconds"))
    else:
        doc["end_time_utc"] = datetime.now(UTC).isoformat(timespec="seconds")
    doc = _jsonable(doc)
    atomic_write_text(path, json.dumps(doc, indent=2, allow_nan=False) + "\n")
    return doc


def _jsonable(value):
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if np.isfinite(value) else None
    return value


def write_run_json(
    path: Path,
    *,
    config: dict,
    dataset,
    origin_ecef_m: np.ndarray | None = None,
    start_time: datetime | None = None,
    argv: list[str] | None = None,
    extra: dict | None = None,
    status: str = "complete",
    provenance: dict | None = None,
) -> dict:
    """Write the provenance of a run to ``path`` and return it.

    ``config``: the ``RunConfig.model_dump(mode="json")``; ``dataset``: the
    :class:`~urbannav_gtsam.datasets.base.Dataset` (name, absolute path, sha256 of its data files
    -- see :func:`dataset_files`, :func:`file_checksum` -- building model, origin, truth source and
    truth region segments, synthetic scenario parameters); ``origin_ecef_m``: the ENU anchor the
    TUM/KITTI files use (ECEF [m]; default the dataset's); ``start_time``: when the run started
    (default now, UTC); ``argv``: the command line (default ``sys.argv``); ``extra``: run results
    (runtime, epochs, estimator stats) stored under ``"run"``; ``status``: the top-level
    ``"status"`` (see :data:`RUN_STATUSES`); ``provenance``: what the estimator consumed
    (``provenance.replay_provenance``: top-level ``inputs``, ``truth_in_loop``, ``truth_use``).
    Also records the Python and package versions. NaN -> null.
    """
    if status not in RUN_STATUSES:
        raise ValueError(f"run status {status!r} not one of {RUN_STATUSES}")
    path = _prepare(path)
    origin = origin_ecef_m if origin_ecef_m is not None else getattr(dataset, "origin_ecef_m", None)
    ds_path = getattr(dataset, "path", None)
    truth = getattr(dataset, "truth", None)
    info: dict = {
        "name": getattr(dataset, "name", None),
        "kind": type(dataset).__name__,
        "path": str(Path(ds_path).resolve()) if ds_path is not None else None,
        "origin_ecef_m": None if origin is None else np.asarray(origin, float).reshape(3).round(4),
        "buildings": str(Path(dataset.buildings).resolve())
        if getattr(dataset, "buildings", None)
        else None,
        "epochs": len(dataset) if hasattr(dataset, "__len__") else None,
        "span_s": getattr(dataset, "span_s", None),
        "truth": None
        if truth is None
        else {"source": truth.source, "epochs": len(truth), "regions": region_segments(truth)},
        "files": {str(p.resolve()): file_checksum(p) for p in dataset_files(dataset)},
    }
    scen = getattr(dataset, "scenario", None)
    if scen is not None:  # the built-in synthetic scenario: enough to rebuild it
        info["synthetic"] = {
            "n_epochs": len(scen.epochs),
            "rate_hz": scen.rate_hz,
            "systems": list(scen.systems),
            "pr_sigma_m": scen.pr_sigma_m,
        }
    meta = getattr(dataset, "scenario_meta", None)
    if meta is not None:  # a simulator folder: seed and settings rebuild it (`urbannav simulate`)
        info["simulated"] = {
            k: meta.get(k) for k in ("seed", "sim_version", "city", "path", "nav", "config")
        }
    start = start_time or datetime.now(UTC)
    doc = {
        "schema": 1,
        "status": status,
        "config": config,
        "dataset": info,
        "packages": package_versions(),
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "command": list(sys.argv if argv is None else argv),
        "start_time_utc": start.astimezone(UTC).isoformat(timespec="seconds"),
        "end_time_utc": datetime.now(UTC).isoformat(timespec="seconds"),
        "run": extra or {},
    }
    if provenance:
        doc["truth_in_loop"] = bool(provenance.get("truth_in_loop", False))
        doc["inputs"] = provenance.get("inputs", {})
        doc["truth_use"] = provenance.get("truth_use", [])
    doc = _jsonable(doc)
    atomic_write_text(path, json.dumps(doc, indent=2, allow_nan=False) + "\n")
    return doc

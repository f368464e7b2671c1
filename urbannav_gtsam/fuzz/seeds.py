"""Fuzz seeds: the :class:`Seed` record and the seeds of each reader.

A reader's seeds are the synthetic files of :mod:`urbannav_gtsam.fuzz.synthetic` plus, when the
shared real-data folder is given, cut-down real UrbanNav files (the TST drive's RINEX, truth,
buildings, odometry, calibration; the LiDAR scans). The config seeds are the bundled presets.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from urbannav_gtsam.config import list_presets, resolve_config_path
from urbannav_gtsam.fuzz.synthetic import (
    synthetic_barometer,
    synthetic_extrinsics,
    synthetic_geojson,
    synthetic_geojson_projected,
    synthetic_gpkg,
    synthetic_kitti,
    synthetic_kitti_bin,
    synthetic_kml,
    synthetic_llh_csv,
    synthetic_metrics_json,
    synthetic_orientation,
    synthetic_pcd,
    synthetic_ply,
    synthetic_ros1_bag,
    synthetic_tum,
)

#: the UrbanNav drive (a folder of the shared data) whose files seed the real-data cases
DRIVE = "urbannav_hk_tst_20190428"
#: environment variable naming the shared real-data folder (``../shared/data`` of a checkout)
DATA_DIR_ENV = "URBANNAV_DATA"
#: ECEF [m] of the first UrbanNav TST truth sample (origin of the TUM truth's local frame)
TST_ORIGIN_ECEF_M = (-2418178.111, 5385969.030, 2405301.811)


def default_data_dir() -> Path | None:
    """The shared real-data folder: ``$URBANNAV_DATA``, else ``../shared/data`` beside a source
    checkout holding this package (only if that folder exists), else None (synthetic seeds only)."""
    if env := os.environ.get(DATA_DIR_ENV):
        return Path(env)
    checkout = Path(__file__).resolve().parents[2]
    beside = checkout.parent / "shared" / "data"
    if (checkout / "pyproject.toml").is_file() and beside.is_dir():
        return beside
    return None


@dataclass
class Seed:
    """One seed input: files (role -> (file name, bytes)) and how to call the reader."""

    label: str
    files: dict[str, tuple[str, bytes]]
    call: str  # key of urbannav_gtsam.fuzz.oracles.CALLS
    mutate_weights: dict[str, float] = field(default_factory=dict)  # role -> weight (default 1)
    extra: dict[str, Any] = field(default_factory=dict)


def _head_lines(path: Path, n: int) -> bytes:
    """The first ``n`` lines of a real file."""
    with path.open("rb") as fh:
        return b"".join(fh.readline() for _ in range(n))


def _rinex_seeds(data_dir: Path) -> list[Seed]:
    gnss = data_dir / DRIVE / "gnss"
    obs, nav_n, nav_b = (
        gnss / "COM3_190428_124409.obs",
        gnss / "hksc1180.19n",
        gnss / "hksc1180.19b",
    )
    if not (obs.is_file() and nav_n.is_file() and nav_b.is_file()):
        return []
    lines = obs.read_bytes().splitlines(keepends=True)
    starts = [i for i, line in enumerate(lines) if line.startswith(b">")]
    head = b"".join(lines[: starts[30]] if len(starts) > 30 else lines)
    files = {
        "obs": (obs.name, head),
        "nav_n": (nav_n.name, nav_n.read_bytes()),
        "nav_b": (nav_b.name, nav_b.read_bytes()),
    }
    return [
        Seed("COM3 obs (30 epochs) + hksc nav", files, "rinex", {"obs": 6, "nav_n": 2, "nav_b": 2})
    ]


def _truth_seeds(data_dir: Path | None) -> list[Seed]:
    seeds = [
        Seed("synthetic LLH CSV", {"truth": ("truth.csv", synthetic_llh_csv())}, "truth"),
        Seed(
            "synthetic TUM",
            {"truth": ("truth_tum.txt", synthetic_tum())},
            "truth",
            extra={"origin_ecef_m": TST_ORIGIN_ECEF_M},
        ),
    ]
    if data_dir is not None:
        gt = data_dir / DRIVE / "groundtruth"
        if (gt / "span_cpt_llh.csv").is_file():
            seeds.append(
                Seed(
                    "span_cpt_llh.csv (50 lines)",
                    {"truth": ("span_cpt_llh.csv", _head_lines(gt / "span_cpt_llh.csv", 50))},
                    "truth",
                )
            )
        if (gt / "span_cpt_local_tum.txt").is_file():
            seeds.append(
                Seed(
                    "span_cpt_local_tum.txt (50 lines)",
                    {
                        "truth": (
                            "span_cpt_local_tum.txt",
                            _head_lines(gt / "span_cpt_local_tum.txt", 50),
                        )
                    },
                    "truth",
                    extra={"origin_ecef_m": TST_ORIGIN_ECEF_M},
                )
            )
    return seeds


def _kml_head(path: Path, n_placemarks: int = 4) -> bytes:
    """The KML with only its first ``n_placemarks`` Placemarks (styles and closing tags kept)."""
    text = path.read_bytes()
    count = 0

    def keep(m: re.Match) -> bytes:
        nonlocal count
        count += 1
        return m.group(0) if count <= n_placemarks else b""

    return re.sub(rb"[ \t]*<Placemark>.*?</Placemark>\s*", keep, text, flags=re.S)


def _building_seeds(data_dir: Path | None) -> list[Seed]:
    seeds = [
        Seed("synthetic GeoPackage", {"buildings": ("city.gpkg", synthetic_gpkg())}, "buildings"),
        Seed(
            "synthetic GeoJSON", {"buildings": ("city.geojson", synthetic_geojson())}, "buildings"
        ),
        Seed(
            "synthetic GeoJSON (EPSG:2326)",
            {"buildings": ("hk1980.geojson", synthetic_geojson_projected())},
            "buildings",
        ),
        Seed("synthetic KML", {"buildings": ("city.kml", synthetic_kml())}, "buildings"),
    ]
    if data_dir is not None:
        kml = data_dir / DRIVE / "buildings" / "tst_buildings.kml"
        if kml.is_file():
            seeds.append(
                Seed(
                    "tst_buildings.kml (4 Placemarks)",
                    {"buildings": (kml.name, _kml_head(kml))},
                    "buildings",
                )
            )
    return seeds


def _config_seeds() -> list[Seed]:
    """The bundled presets (configs/ of a checkout, or the installed package's copy)."""
    paths = [resolve_config_path(name) for name in list_presets()]
    return [
        Seed(f"configs/{p.name}", {"config": (p.name, p.read_bytes())}, "config") for p in paths
    ]


def _odometry_seeds(data_dir: Path | None) -> list[Seed]:
    seeds = [
        Seed(
            "synthetic TUM odometry", {"odom": ("odom_tum.txt", synthetic_tum(50, 1.0))}, "odom_tum"
        ),
        Seed(
            "synthetic KITTI odometry",
            {"odom": ("odom_kitti.txt", synthetic_kitti(50))},
            "odom_kitti",
        ),
    ]
    if data_dir is not None:
        lo = data_dir / DRIVE / "lidar_odometry"
        if (lo / "simple_1hz_tum.txt").is_file():
            seeds.append(
                Seed(
                    "simple_1hz_tum.txt (50 lines)",
                    {"odom": ("simple_1hz_tum.txt", _head_lines(lo / "simple_1hz_tum.txt", 50))},
                    "odom_tum",
                )
            )
        if (lo / "simple_10hz_kitti.txt").is_file():
            seeds.append(
                Seed(
                    "simple_10hz_kitti.txt (50 lines)",
                    {
                        "odom": (
                            "simple_10hz_kitti.txt",
                            _head_lines(lo / "simple_10hz_kitti.txt", 50),
                        )
                    },
                    "odom_kitti",
                )
            )
    return seeds


def _extra_seeds(reader: str, data_dir: Path | None) -> list[Seed]:
    """Seeds of the small readers: orientation (zero quaternions), calibration, barometer,
    metrics.json."""
    if reader == "orientation":
        seeds = [
            Seed(
                "synthetic TUM orientation",
                {"ori": ("orientation_tum.txt", synthetic_orientation())},
                "orientation",
            )
        ]
        tum = (
            None
            if data_dir is None
            else data_dir / DRIVE / "groundtruth" / "span_cpt_local_tum.txt"
        )
        if tum is not None and tum.is_file():
            seeds.append(
                Seed(
                    "span_cpt_local_tum.txt (40 lines)",
                    {"ori": (tum.name, _head_lines(tum, 40))},
                    "orientation",
                )
            )
        return seeds
    if reader == "calibration":
        seeds = [
            Seed(
                "synthetic extrinsic.yaml",
                {"cal": ("extrinsic.yaml", synthetic_extrinsics())},
                "calibration",
            )
        ]
        cal = None if data_dir is None else data_dir / DRIVE / "calibration" / "extrinsic.yaml"
        if cal is not None and cal.is_file():
            seeds.append(
                Seed("extrinsic.yaml (TST)", {"cal": (cal.name, cal.read_bytes())}, "calibration")
            )
        return seeds
    if reader == "barometer":
        return [
            Seed(
                "synthetic barometer",
                {"baro": ("pressure.csv", synthetic_barometer())},
                "barometer",
            )
        ]
    return [
        Seed(
            "synthetic metrics.json",
            {"metrics": ("metrics.json", synthetic_metrics_json())},
            "metrics",
        )
    ]


def _pcd_head(path: Path, n_points: int) -> bytes:
    """A real PCD cut to its first ``n_points`` points (WIDTH/HEIGHT/POINTS rewritten)."""
    data = path.read_bytes()
    end = data.index(b"\nDATA ") + 1
    end = data.index(b"\n", end) + 1
    head, body = data[:end].decode("ascii"), data[end:]
    sizes = [int(v) for v in re.search(r"^SIZE (.*)$", head, re.MULTILINE).group(1).split()]
    head = re.sub(r"^WIDTH .*$", f"WIDTH {n_points}", head, flags=re.MULTILINE)
    head = re.sub(r"^HEIGHT .*$", "HEIGHT 1", head, flags=re.MULTILINE)
    head = re.sub(r"^POINTS .*$", f"POINTS {n_points}", head, flags=re.MULTILINE)
    if "DATA ascii" in head:
        body = b"".join(body.splitlines(keepends=True)[:n_points])
    else:
        body = body[: n_points * sum(sizes)]
    return head.encode() + body


def _scan_seeds(reader: str, data_dir: Path | None) -> list[Seed]:
    if reader == "scan_bag":
        return [Seed("synthetic ROS1 bag", {"bag": ("drive.bag", synthetic_ros1_bag())}, "bag")]
    if reader == "scan_pcd":
        seeds = [
            Seed(f"synthetic PCD {m}", {"scan": (f"scan_{m}.pcd", synthetic_pcd(m))}, "scan")
            for m in ("ascii", "binary")
        ]
        scans = data_dir / "lidar_scans" if data_dir is not None else None
        for rel in ("hdl32_pair/251370668.pcd", "urbannav_frame/hk_street_hdl32.pcd"):
            if scans is not None and (scans / rel).is_file():
                seeds.append(
                    Seed(
                        f"{rel} (200 points)",
                        {"scan": (Path(rel).name, _pcd_head(scans / rel, 200))},
                        "scan",
                    )
                )
        return seeds
    if reader == "scan_ply":
        return [
            Seed(f"synthetic PLY {f}", {"scan": (f"scan_{f}.ply", synthetic_ply(f))}, "scan")
            for f in ("ascii", "binary_little_endian", "binary_big_endian")
        ]
    return [Seed("synthetic KITTI .bin", {"scan": ("000000.bin", synthetic_kitti_bin())}, "scan")]


def seeds_for(reader: str, data_dir: Path | None = None, synthetic: bool = True) -> list[Seed]:
    """Seeds of ``reader``; ``data_dir`` (the shared real-data folder) None or missing gives only
    the synthetic seeds.

    ``synthetic=False`` keeps only the real-data seeds (config seeds are the bundled presets).
    """
    if data_dir is not None and not Path(data_dir).is_dir():
        data_dir = None
    if reader == "rinex":
        return _rinex_seeds(data_dir) if data_dir is not None else []
    if reader == "config":
        return _config_seeds()
    if reader in ("orientation", "calibration", "barometer", "metrics"):
        seeds = _extra_seeds(reader, data_dir)
        return seeds if synthetic else [s for s in seeds if not s.label.startswith("synthetic")]
    if reader.startswith("scan_"):
        seeds = _scan_seeds(reader, data_dir)
        return seeds if synthetic else [s for s in seeds if not s.label.startswith("synthetic")]
    fn = {"truth": _truth_seeds, "buildings": _building_seeds, "odometry": _odometry_seeds}[reader]
    seeds = fn(data_dir)
    if not synthetic:
        seeds = [s for s in seeds if not s.label.startswith("synthetic")]
    return seeds

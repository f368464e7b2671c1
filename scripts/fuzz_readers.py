#!/usr/bin/env python
"""Mutation fuzzer for the project's file readers (RINEX, truth, buildings, config, odometry, LiDAR scans, ROS bags).

Usage::

    python scripts/fuzz_readers.py [--cases 10000] [--reader all|rinex|truth|buildings|config|odometry|
                                                    scan_pcd|scan_ply|scan_bin|scan_bag] (or a comma-separated list)
                                   [--seed 0] [--timeout 10] [--out /tmp/fuzz_crashes]

Each case takes a seed file (real UrbanNav data from ``../shared/data`` beside the project root,
or a synthetic seed), applies 1-4 random mutations (byte flips, byte insert/delete, line
delete/duplicate/swap, truncation, numbers replaced by NaN/inf/huge/negative values, random
bytes, empty file), writes it to a temporary folder and calls the reader **in a worker
process** (spawned once, reused; restarted after a crash or a hang), so a segfault in C code
(pyrtklib, GEOS, PROJ) or a hang (> ``--timeout`` s) is detected and counted instead of killing
the harness.

A case passes when the reader returns a sane result (RINEX: epochs strictly time-ordered with
finite pseudoranges and satellite positions; truth: finite positions, sorted times; buildings:
finite heights in [0, 1000] m and non-empty finite footprints; odometry: >= 2 finite poses with
increasing times; LiDAR scans: an (N,3) float32 array of finite points) or raises its documented
error type with a message naming the file. Anything else is a crash (saved with a traceback under
``--out``); a timeout is a hang.

Determinism: case ``i`` of reader ``r`` uses ``random.Random(f"{seed}:{r}:{i}")``.
The mutation helpers (:func:`mutate`, :func:`seeds_for`, :func:`make_case`, :class:`Worker`)
are imported by ``tests/test_fuzz_readers.py``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import multiprocessing as mp
import random
import re
import shutil
import sys
import tempfile
import time
import traceback
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

SCRIPTS_DIR = Path(__file__).resolve().parent
PROJECT_ROOT = SCRIPTS_DIR.parent
DATA_DIR = PROJECT_ROOT.parent / "shared" / "data"
DRIVE = "urbannav_hk_tst_20190428"
CONFIG_DIR = PROJECT_ROOT / "configs"
READERS = (
    "rinex",
    "truth",
    "buildings",
    "config",
    "odometry",
    "scan_pcd",
    "scan_ply",
    "scan_bin",
    "scan_bag",
    "orientation",
    "calibration",
    "metrics",
)
DEFAULT_CRASH_DIR = Path("/tmp/fuzz_crashes")

# =============================================================================================
# mutations
# =============================================================================================

_NUMBER_RE = re.compile(rb"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eEdD][-+]?\d+)?")
SPECIAL_NUMBERS: tuple[bytes, ...] = (
    b"nan",
    b"NaN",
    b"inf",
    b"-inf",
    b"Infinity",
    b"1e309",
    b"-1e309",
    b"1e300",
    b"-1e300",
    b"1.7976931348623157e308",
    b"1e-320",
    b"-1",
    b"-0",
    b"0",
    b"-999999999",
    b"99999999999999999999",
    b"4294967296",
    b"-2147483649",
    b"1e18",
    b".",
    b"-",
    b"",
)


def _lines(data: bytes) -> list[bytes]:
    return data.splitlines(keepends=True)


def _flip_byte(data: bytes, rng: random.Random) -> bytes:
    if not data:
        return bytes([rng.randrange(256)])
    b = bytearray(data)
    for _ in range(rng.randint(1, 8)):
        k = rng.randrange(len(b))
        b[k] = b[k] ^ (1 << rng.randrange(8)) if rng.random() < 0.7 else rng.randrange(256)
    return bytes(b)


def _insert_bytes(data: bytes, rng: random.Random) -> bytes:
    k = rng.randint(0, len(data))
    pool = (
        b"\x00",
        b"\n",
        b"\r",
        b" ",
        b",",
        b"-",
        b".",
        b"e",
        b"<",
        b">",
        b"{",
        b"}",
        b"[",
        b"]",
        b'"',
        b"'",
        b":",
        b"#",
        b"\t",
        b"\xff",
        b"\xc3",
        b"&",
        b"!",
        b"*",
    )
    if rng.random() < 0.5:
        chunk = b"".join(rng.choice(pool) for _ in range(rng.randint(1, 6)))
    else:
        chunk = bytes(rng.randrange(256) for _ in range(rng.randint(1, 16)))
    return data[:k] + chunk + data[k:]


def _delete_bytes(data: bytes, rng: random.Random) -> bytes:
    if not data:
        return data
    k = rng.randrange(len(data))
    n = rng.randint(1, min(64, len(data) - k))
    return data[:k] + data[k + n :]


def _delete_line(data: bytes, rng: random.Random) -> bytes:
    lines = _lines(data)
    if not lines:
        return data
    for _ in range(rng.randint(1, 3)):
        if lines:
            del lines[rng.randrange(len(lines))]
    return b"".join(lines)


def _duplicate_line(data: bytes, rng: random.Random) -> bytes:
    lines = _lines(data)
    if not lines:
        return data
    k = rng.randrange(len(lines))
    n = rng.randint(1, min(8, len(lines) - k))
    block = lines[k : k + n]
    if block and not block[-1].endswith(b"\n"):
        block = block[:-1] + [block[-1] + b"\n"]
    at = rng.randint(0, len(lines)) if rng.random() < 0.3 else k
    return b"".join(lines[:at] + block + lines[at:])


def _swap_lines(data: bytes, rng: random.Random) -> bytes:
    lines = _lines(data)
    if len(lines) < 2:
        return data
    i, j = rng.randrange(len(lines)), rng.randrange(len(lines))
    lines[i], lines[j] = lines[j], lines[i]
    return b"".join(lines)


def _truncate(data: bytes, rng: random.Random) -> bytes:
    return data[: rng.randint(0, len(data))] if data else data


def _replace_number(data: bytes, rng: random.Random) -> bytes:
    matches = list(_NUMBER_RE.finditer(data))
    if not matches:
        return data
    out = data
    # replace from the end so earlier offsets stay valid
    for m in sorted(
        rng.sample(matches, min(len(matches), rng.randint(1, 4))), key=lambda m: -m.start()
    ):
        new = rng.choice(SPECIAL_NUMBERS)
        if rng.random() < 0.5:  # keep fixed-width columns aligned (RINEX)
            width = m.end() - m.start()
            new = new[:width].rjust(width)
        out = out[: m.start()] + new + out[m.end() :]
    return out


def _random_bytes(data: bytes, rng: random.Random) -> bytes:
    n = rng.choice((1, 16, 256, 4096))
    if rng.random() < 0.5:  # printable noise (passes "is it text" checks)
        return bytes(rng.choice(b" \n0123456789.,-+eE:#>abcGCER") for _ in range(n))
    return bytes(rng.randrange(256) for _ in range(n))


def _empty(data: bytes, rng: random.Random) -> bytes:
    return b"" if rng.random() < 0.7 else rng.choice((b"\n", b" \n\n", b"#\n", b"\x00"))


MUTATORS = {
    "flip": _flip_byte,
    "insert": _insert_bytes,
    "delete": _delete_bytes,
    "del_line": _delete_line,
    "dup_line": _duplicate_line,
    "swap_lines": _swap_lines,
    "truncate": _truncate,
    "number": _replace_number,
    "random": _random_bytes,
    "empty": _empty,
}
#: relative weights: structure-preserving mutations dominate so the readers' deeper code runs
_WEIGHTS = {
    "flip": 3,
    "insert": 2,
    "delete": 2,
    "del_line": 3,
    "dup_line": 3,
    "swap_lines": 2,
    "truncate": 2,
    "number": 6,
    "random": 0.3,
    "empty": 0.2,
}


def mutate(data: bytes, rng: random.Random) -> tuple[bytes, list[str]]:
    """``data`` with 1-4 random mutations; returns (mutated bytes, names of the mutations applied)."""
    names = list(_WEIGHTS)
    weights = [_WEIGHTS[n] for n in names]
    applied = []
    for _ in range(rng.choice((1, 1, 1, 2, 2, 3, 4))):
        name = rng.choices(names, weights)[0]
        data = MUTATORS[name](data, rng)
        applied.append(name)
        if name in ("random", "empty"):
            break
    return data, applied


# =============================================================================================
# seeds
# =============================================================================================


@dataclass
class Seed:
    """One seed input: files (role -> (file name, bytes)) and how to call the reader."""

    label: str
    files: dict[str, tuple[str, bytes]]
    call: str  # key of _CALLS
    mutate_weights: dict[str, float] = field(default_factory=dict)  # role -> weight (default 1)
    extra: dict[str, Any] = field(default_factory=dict)


def _head_lines(path: Path, n: int) -> bytes:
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


def synthetic_llh_csv(n: int = 50) -> bytes:
    rows = ["week,tow,lat_deg,lon_deg,h_m,region"]
    for k in range(n):
        rows.append(
            f"2051,{46701 + k},{22.30115538 + 1e-5 * k:.8f},{114.17900033 + 2e-5 * k:.8f},{6.6 + 0.01 * k:.4f},"
            f"{'open' if k < n // 2 else 'urban'}"
        )
    return ("\n".join(rows) + "\n").encode()


def synthetic_tum(n: int = 50, dt: float = 1.0) -> bytes:
    rows = ["# t x y z qx qy qz qw"]
    for k in range(n):
        yaw = 0.01 * k
        rows.append(
            f"{1556456283.83376 + dt * k:.5f} {1.5 * k:.4f} {0.3 * k:.4f} {0.01 * k:.4f} 0 0 "
            f"{math.sin(yaw / 2):.9f} {math.cos(yaw / 2):.9f}"
        )
    return ("\n".join(rows) + "\n").encode()


def synthetic_kitti(n: int = 50) -> bytes:
    rows = []
    for k in range(n):
        c, s = math.cos(0.01 * k), math.sin(0.01 * k)
        rows.append(f"{c:.6f} {-s:.6f} 0 {0.15 * k:.4f} {s:.6f} {c:.6f} 0 {0.03 * k:.4f} 0 0 1 0")
    return ("\n".join(rows) + "\n").encode()


#: ECEF [m] of the first UrbanNav TST truth sample (origin of the TUM truth's local frame)
TST_ORIGIN_ECEF_M = (-2418178.111, 5385969.030, 2405301.811)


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


def synthetic_geojson() -> bytes:
    lon0, lat0 = 114.1772, 22.2984
    sq = lambda x, y, d: [[x, y], [x + d, y], [x + d, y + d], [x, y + d], [x, y]]  # noqa: E731
    doc = {
        "type": "FeatureCollection",
        "features": [
            {
                "type": "Feature",
                "properties": {"height": 60.0, "name": "a"},
                "geometry": {
                    "type": "Polygon",
                    "coordinates": [sq(lon0, lat0, 4e-4), sq(lon0 + 1e-4, lat0 + 1e-4, 1e-4)],
                },
            },
            {
                "type": "Feature",
                "properties": {"measuredHeight": "35.5 m"},
                "geometry": {
                    "type": "MultiPolygon",
                    "coordinates": [[sq(lon0 + 1e-3, lat0, 2e-4)], [sq(lon0 + 2e-3, lat0, 2e-4)]],
                },
            },
            {
                "type": "Feature",
                "properties": {"roof_altitude": 80},  # a bowtie: repaired by make_valid
                "geometry": {
                    "type": "Polygon",
                    "coordinates": [
                        [
                            [lon0, lat0 + 1e-3],
                            [lon0 + 3e-4, lat0 + 1.3e-3],
                            [lon0 + 3e-4, lat0 + 1e-3],
                            [lon0, lat0 + 1.3e-3],
                            [lon0, lat0 + 1e-3],
                        ]
                    ],
                },
            },
            {
                "type": "Feature",
                "properties": {"height": 12},
                "geometry": {"type": "Point", "coordinates": [lon0, lat0]},
            },
        ],
    }
    return json.dumps(doc, indent=1).encode()


def synthetic_geojson_projected() -> bytes:
    """HK1980 Grid (EPSG:2326) coordinates in a legacy ``crs`` member: exercises reprojection."""
    e0, n0 = 836000.0, 818000.0
    ring = [[e0, n0], [e0 + 40, n0], [e0 + 40, n0 + 30], [e0, n0 + 30], [e0, n0]]
    doc = {
        "type": "FeatureCollection",
        "crs": {"type": "name", "properties": {"name": "EPSG:2326"}},
        "features": [
            {
                "type": "Feature",
                "properties": {"HEIGHT": 45.0},
                "geometry": {"type": "Polygon", "coordinates": [ring]},
            }
        ],
    }
    return json.dumps(doc, indent=1).encode()


def synthetic_kml() -> bytes:
    return b"""<?xml version="1.0" encoding="UTF-8"?>
<kml xmlns="http://www.opengis.net/kml/2.2">
<Document>
  <Placemark>
    <name>roof</name>
    <LineString><extrude>1</extrude><altitudeMode>absolute</altitudeMode>
      <coordinates>114.1772,22.2984,58 114.1775,22.2981,58 114.1779,22.2985,58 114.1777,22.2988,58 114.1772,22.2984,58</coordinates>
    </LineString>
  </Placemark>
  <Placemark>
    <name>poly</name>
    <ExtendedData><Data name="height"><value>30</value></Data></ExtendedData>
    <MultiGeometry><Polygon>
      <outerBoundaryIs><LinearRing><coordinates>114.178,22.299 114.1785,22.299 114.1785,22.2995 114.178,22.2995 114.178,22.299</coordinates></LinearRing></outerBoundaryIs>
      <innerBoundaryIs><LinearRing><coordinates>114.1781,22.2991 114.1782,22.2991 114.1782,22.2992 114.1781,22.2991</coordinates></LinearRing></innerBoundaryIs>
    </Polygon></MultiGeometry>
  </Placemark>
</Document>
</kml>
"""


def _kml_head(path: Path, n_placemarks: int = 4) -> bytes:
    """The KML with only its first ``n_placemarks`` Placemarks (styles and closing tags kept)."""
    text = path.read_bytes()
    count = 0

    def keep(m: re.Match) -> bytes:
        nonlocal count
        count += 1
        return m.group(0) if count <= n_placemarks else b""

    return re.sub(rb"[ \t]*<Placemark>.*?</Placemark>\s*", keep, text, flags=re.S)


def synthetic_gpkg() -> bytes:
    """A small GeoPackage (EPSG:6668, PLATEAU-like ``measuredHeight``) of three box buildings."""
    import tempfile

    import numpy as np
    import pyogrio.raw
    import shapely

    polys = [
        shapely.box(139.70 + 1e-4 * k, 35.66, 139.70 + 1e-4 * k + 5e-5, 35.66 + 5e-5)
        for k in range(3)
    ]
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "seed.gpkg"
        pyogrio.raw.write(
            str(path),
            geometry=shapely.to_wkb(polys),
            field_data=[np.array([12.5, 30.0, 48.2])],
            fields=["measuredHeight"],
            geometry_type="Polygon",
            crs="EPSG:6668",
            driver="GPKG",
            layer="bld",
        )
        return path.read_bytes()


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
    return [
        Seed(f"configs/{p.name}", {"config": (p.name, p.read_bytes())}, "config")
        for p in sorted(CONFIG_DIR.glob("*.yaml"))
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


def synthetic_orientation(n: int = 30) -> bytes:
    """A TUM orientation file (unix t, x y z, qx qy qz qw) turning slowly; a few rows of zero
    quaternions are among the mutations' targets (issue 16: they silently gave yaw 0)."""
    rows = []
    for k in range(n):
        yaw = 0.02 * k
        rows.append(
            f"{1556456283.8 + k:.4f} {k * 0.5:.3f} 0 0 0 0 {math.sin(yaw / 2):.6f} {math.cos(yaw / 2):.6f}\n"
        )
    return "".join(rows).encode()


def synthetic_extrinsics() -> bytes:
    """An OpenCV ``extrinsic.yaml`` as UrbanNav ships it (two 4x4 transforms)."""
    m = "   rows: 4\n   cols: 4\n   dt: d\n   data: [ {} ]\n"
    lidar = "2.67949e-08, -1, 0, 0, 1, 2.67949e-08, 0, 0, 0, 0, 1, -0.28, 0., 0., 0., 1"
    ident = "1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1"
    return (
        "%YAML:1.0\n\n# extrinsics\nbody_T_LiDAR: !!opencv-matrix\n"
        + m.format(lidar)
        + "\nbody_T_SPAN: !!opencv-matrix\n"
        + m.format(ident)
    ).encode()


def synthetic_metrics_json() -> bytes:
    """A metrics.json as ``urbannav replay`` writes it (the keys evaluate reads)."""
    doc = {
        "dataset": "d",
        "config": "gnss_fgo",
        "epochs": 10,
        "availability": 1.0,
        "rmse_2d_m": 1.5,
        "rmse_3d_m": 2.0,
        "median_2d_m": 1.2,
        "p95_2d_m": 3.0,
        "max_2d_m": 4.0,
        "regions": {},
        "faults": {"skipped: no single-point fix": 1},
        "warnings": [],
    }
    return json.dumps(doc, indent=2).encode()


def _extra_seeds(reader: str, data_dir: Path | None) -> list[Seed]:
    """Seeds of the readers issue 16 added: orientation (zero quaternions), calibration, metrics.json."""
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
    return [
        Seed(
            "synthetic metrics.json",
            {"metrics": ("metrics.json", synthetic_metrics_json())},
            "metrics",
        )
    ]


def _scan_points(n: int = 60) -> Any:
    """(n,3) float32 points [m] of a small synthetic scan (a ring of walls), one NaN row."""
    import numpy as np

    a = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    r = 8.0 + 2.0 * np.sin(3.0 * a)
    pts = np.column_stack([r * np.cos(a), r * np.sin(a), np.linspace(-1.5, 3.0, n)]).astype(
        np.float32
    )
    pts[n // 3] = np.nan
    return pts


def synthetic_pcd(mode: str, n: int = 60) -> bytes:
    """A PCD (x y z intensity + a 2-byte ``ring``) in ``ascii`` or ``binary``, organised 2 x n/2."""
    import numpy as np

    pts = _scan_points(n)
    head = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z intensity ring\n"
        f"SIZE 4 4 4 4 2\nTYPE F F F F U\nCOUNT 1 1 1 1 1\nWIDTH {n // 2}\nHEIGHT 2\n"
        f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {mode}\n"
    ).encode()
    if mode == "ascii":
        return (
            head
            + "".join(
                f"{x:.4f} {y:.4f} {z:.4f} {k % 100} {k % 32}\n"
                for k, (x, y, z) in enumerate(pts.tolist())
            ).encode()
        )
    rec = np.zeros(n, [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("i", "<f4"), ("r", "<u2")])
    rec["x"], rec["y"], rec["z"], rec["i"], rec["r"] = *pts.T, np.arange(n) % 100, np.arange(n) % 32
    return head + rec.tobytes()


def synthetic_ply(fmt: str, n: int = 60) -> bytes:
    """A PLY (vertex: double x, uchar red, float y z; then 2 faces) in ``fmt``."""
    import numpy as np

    pts = _scan_points(n)
    head = (
        f"ply\nformat {fmt} 1.0\ncomment fuzz seed\nelement vertex {n}\nproperty double x\n"
        "property uchar red\nproperty float y\nproperty float z\nelement face 2\n"
        "property list uchar int vertex_indices\nend_header\n"
    ).encode()
    if fmt == "ascii":
        return (
            head
            + (
                "".join(
                    f"{x:.4f} {k % 256} {y:.4f} {z:.4f}\n"
                    for k, (x, y, z) in enumerate(pts.tolist())
                )
                + "3 0 1 2\n3 2 3 4\n"
            ).encode()
        )
    e = "<" if fmt == "binary_little_endian" else ">"
    rec = np.zeros(n, [("x", e + "f8"), ("red", "u1"), ("y", e + "f4"), ("z", e + "f4")])
    rec["x"], rec["y"], rec["z"], rec["red"] = *pts.T, np.arange(n) % 256
    faces = b"".join(b"\x03" + np.array(f, e + "i4").tobytes() for f in ((0, 1, 2), (2, 3, 4)))
    return head + rec.tobytes() + faces


def synthetic_kitti_bin(n: int = 60) -> bytes:
    import numpy as np

    pts = _scan_points(n)
    return np.column_stack([pts, np.full(n, 0.3, np.float32)]).astype("<f4").tobytes()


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


def synthetic_ros1_bag(n_msgs: int = 2) -> bytes:
    """A small ROS1 bag: one String topic and a PointCloud2 topic with ``n_msgs`` clouds."""
    import tempfile

    import numpy as np
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    T = ts.types
    pts = _scan_points(40)
    dt = np.dtype(
        {"names": ["x", "y", "z"], "formats": ["<f4"] * 3, "offsets": [0, 4, 8], "itemsize": 16}
    )
    rec = np.zeros(len(pts), dt)
    rec["x"], rec["y"], rec["z"] = pts.T
    fields = [
        T["sensor_msgs/msg/PointField"](name=c, offset=4 * i, datatype=7, count=1)
        for i, c in enumerate("xyz")
    ]
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "seed.bag"
        with Writer(path) as w:
            c0 = w.add_connection("/status", "std_msgs/msg/String", typestore=ts)
            w.write(
                c0,
                1_556_423_000_000_000_000,
                ts.serialize_ros1(T["std_msgs/msg/String"](data="ok"), "std_msgs/msg/String"),
            )
            c = w.add_connection("/velodyne_points", "sensor_msgs/msg/PointCloud2", typestore=ts)
            for k in range(n_msgs):
                stamp = T["builtin_interfaces/msg/Time"](sec=1_556_423_000 + k, nanosec=0)
                header = T["std_msgs/msg/Header"](seq=k, stamp=stamp, frame_id="velodyne")
                msg = T["sensor_msgs/msg/PointCloud2"](
                    header=header,
                    height=1,
                    width=len(pts),
                    fields=fields,
                    is_bigendian=False,
                    point_step=16,
                    row_step=16 * len(pts),
                    data=np.frombuffer(rec.tobytes(), np.uint8),
                    is_dense=False,
                )
                w.write(
                    c,
                    (1_556_423_000 + k) * 1_000_000_000,
                    ts.serialize_ros1(msg, "sensor_msgs/msg/PointCloud2"),
                )
        return path.read_bytes()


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


def seeds_for(reader: str, data_dir: Path | None = DATA_DIR, synthetic: bool = True) -> list[Seed]:
    """Seeds of ``reader``; ``data_dir`` None (or missing) gives only the synthetic seeds.

    ``synthetic=False`` keeps only the real-data seeds (config seeds are the repo's presets).
    """
    if data_dir is not None and not Path(data_dir).is_dir():
        data_dir = None
    if reader == "rinex":
        return _rinex_seeds(data_dir) if data_dir is not None else []
    if reader == "config":
        return _config_seeds()
    if reader in ("orientation", "calibration", "metrics"):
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


# =============================================================================================
# cases
# =============================================================================================


@dataclass
class Case:
    reader: str
    index: int
    seed: Seed
    files: dict[str, tuple[str, bytes]]  # role -> (name, bytes) after mutation
    mutated_role: str
    mutations: list[str]
    extra: dict[str, Any]


def _count_data_lines(data: bytes) -> int:
    return sum(
        1
        for raw in data.decode("utf-8", "replace").splitlines()
        if raw.strip() and not raw.strip().startswith("#")
    )


def make_case(reader: str, seeds: list[Seed], rng: random.Random, index: int = 0) -> Case:
    """One fuzz case: a seed with one of its files mutated (or replaced by ``st.binary``-style noise)."""
    seed = rng.choice(seeds)
    roles = list(seed.files)
    role = rng.choices(roles, [seed.mutate_weights.get(r, 1.0) for r in roles])[0]
    name, data = seed.files[role]
    new, applied = mutate(data, rng)
    files = dict(seed.files)
    files[role] = (name, new)
    extra = dict(seed.extra)
    if seed.call == "rinex":
        extra["allow_truncated_tail"] = rng.random() < 0.3
    if seed.call == "odom_kitti":
        # GPS times, one per data line: usually as many as the mutated file has (so the parser
        # goes past the count check), sometimes the seed's count or non-increasing times
        n = _count_data_lines(new) if rng.random() < 0.85 else _count_data_lines(data)
        dt = 0.1 if rng.random() < 0.95 else rng.choice((0.0, -0.1, 1e-12))
        extra["times"] = [(2051, 46700.0 + dt * k) for k in range(n)]
    return Case(reader, index, seed, files, role, applied, extra)


# =============================================================================================
# worker side: call the reader and judge the result
# =============================================================================================


def _finite(a: Any) -> bool:
    import numpy as np

    return bool(np.all(np.isfinite(np.asarray(a, float))))


def _call_rinex(paths: dict[str, str], extra: dict[str, Any]):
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


def _call_truth(paths: dict[str, str], extra: dict[str, Any]):
    import numpy as np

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


def _call_buildings(paths: dict[str, str], extra: dict[str, Any]):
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


def _call_config(paths: dict[str, str], extra: dict[str, Any]):
    from urbannav_gtsam.config import ConfigError, RunConfig, load_config

    try:
        cfg = load_config(paths["config"])
    except ConfigError as exc:
        return "error", exc
    return "ok", [] if isinstance(cfg, RunConfig) else [f"returned {type(cfg).__name__}"]


def _check_odometry(odom) -> list[str]:
    import numpy as np

    problems = []
    if len(odom) < 2:
        problems.append(f"{len(odom)} poses")
    if not (_finite(odom.t_s) and _finite(odom.positions_m) and _finite(odom.rotations)):
        problems.append("non-finite poses")
    elif np.any(np.diff(odom.t_s) <= 0):
        problems.append("pose times not increasing")
    return problems


def _call_odom_tum(paths: dict[str, str], extra: dict[str, Any]):
    from urbannav_gtsam.lidar.odometry import OdometryFileError, PrecomputedOdometry

    try:
        odom = PrecomputedOdometry.from_tum(Path(paths["odom"]))
    except OdometryFileError as exc:
        return "error", exc
    return "ok", _check_odometry(odom)


def _call_odom_kitti(paths: dict[str, str], extra: dict[str, Any]):
    from urbannav_gtsam.lidar.odometry import OdometryFileError, PrecomputedOdometry
    from urbannav_gtsam.records import GpsTime

    times = [GpsTime(w, t) for w, t in extra["times"]]
    try:
        odom = PrecomputedOdometry.from_kitti(Path(paths["odom"]), times)
    except OdometryFileError as exc:
        return "error", exc
    return "ok", _check_odometry(odom)


def _call_scan(paths: dict[str, str], extra: dict[str, Any]):
    import numpy as np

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


def _call_bag(paths: dict[str, str], extra: dict[str, Any]):
    import numpy as np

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


def _call_orientation(paths: dict[str, str], extra: dict[str, Any]):
    import numpy as np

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


def _call_calibration(paths: dict[str, str], extra: dict[str, Any]):
    import numpy as np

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


def _call_metrics(paths: dict[str, str], extra: dict[str, Any]):
    from urbannav_gtsam.evaluate import EvaluationError, load_run

    try:
        run = load_run(Path(paths["metrics"]).parent)
    except EvaluationError as exc:
        return "error", exc
    return "ok", [] if isinstance(run.metrics, dict) else [
        f"metrics is {type(run.metrics).__name__}"
    ]


_CALLS = {
    "rinex": _call_rinex,
    "truth": _call_truth,
    "buildings": _call_buildings,
    "config": _call_config,
    "odom_tum": _call_odom_tum,
    "odom_kitti": _call_odom_kitti,
    "scan": _call_scan,
    "bag": _call_bag,
    "orientation": _call_orientation,
    "calibration": _call_calibration,
    "metrics": _call_metrics,
}


def run_case_inline(
    call: str, paths: dict[str, str], extra: dict[str, Any]
) -> tuple[str, str, str]:
    """(status, summary, traceback) of one reader call in this process.

    status: ``ok`` (sane result), ``documented`` (documented error naming a file), ``crash``
    (undocumented exception, or documented error not naming the file) or ``bad`` (insane result).
    """
    try:
        kind, payload = _CALLS[call](paths, extra)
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


def _worker_main(conn) -> None:
    import logging
    import warnings

    logging.disable(logging.CRITICAL)
    warnings.simplefilter("ignore")
    # import the readers once (not per case)
    import urbannav_gtsam.config
    import urbannav_gtsam.datasets.calibration
    import urbannav_gtsam.datasets.truth
    import urbannav_gtsam.evaluate
    import urbannav_gtsam.gnss.rinex
    import urbannav_gtsam.lidar.compass
    import urbannav_gtsam.lidar.odometry
    import urbannav_gtsam.lidar.scan_files
    import urbannav_gtsam.maps.readers  # noqa: F401

    conn.send("ready")
    while True:
        try:
            msg = conn.recv()
        except EOFError:
            return
        if msg is None:
            return
        call, paths, extra = msg
        conn.send(run_case_inline(call, paths, extra))


class Worker:
    """A reused reader process with a per-case timeout; restarted after a crash or hang."""

    def __init__(self, timeout_s: float = 10.0) -> None:
        self.timeout_s = timeout_s
        self.proc: mp.process.BaseProcess | None = None
        self.conn = None
        self.restarts = 0

    def start(self) -> None:
        if str(SCRIPTS_DIR) not in sys.path:  # spawn children re-import this module by name
            sys.path.insert(0, str(SCRIPTS_DIR))
        ctx = mp.get_context("spawn")
        parent, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker_main, args=(child,), daemon=True)
        self.proc.start()
        child.close()
        self.conn = parent
        if not parent.poll(120) or parent.recv() != "ready":
            raise RuntimeError("fuzz worker did not start")

    def stop(self) -> None:
        if self.proc is None:
            return
        with contextlib.suppress(OSError, BrokenPipeError):
            self.conn.send(None)
        self.proc.join(2)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(2)
        self.conn.close()
        self.proc = None

    def _kill(self) -> None:
        if self.proc is not None:
            self.proc.kill()
            self.proc.join(5)
            self.conn.close()
            self.proc = None
        self.restarts += 1

    def run(self, call: str, paths: dict[str, str], extra: dict[str, Any]) -> tuple[str, str, str]:
        """Like :func:`run_case_inline`, plus ``hang`` (timeout) and ``crash`` for a dead worker."""
        if self.proc is None:
            self.start()
        try:
            self.conn.send((call, paths, extra))
            if self.conn.poll(self.timeout_s):
                return self.conn.recv()
        except (EOFError, OSError, BrokenPipeError):
            pass
        else:  # timeout
            if self.proc.is_alive():
                self._kill()
                return "hang", f"no result within {self.timeout_s:g} s", ""
        self.proc.join(5)
        code = self.proc.exitcode
        self._kill()
        sig = f"signal {-code}" if code is not None and code < 0 else f"exit code {code}"
        return "crash", f"worker process died ({sig})", f"worker died: {sig}"

    def __enter__(self) -> Worker:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def write_case(case: Case, folder: Path) -> dict[str, str]:
    """Write the case's files into ``folder``; returns role -> path."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = {}
    for role, (name, data) in case.files.items():
        p = folder / name
        p.write_bytes(data)
        paths[role] = str(p)
    return paths


def run_one(worker: Worker, case: Case, tmp: Path) -> tuple[str, str, str, dict[str, str]]:
    paths = write_case(case, tmp / f"{case.reader}_{case.index}")
    status, summary, tb = worker.run(case.seed.call, paths, case.extra)
    return status, summary, tb, paths


def save_crash(case: Case, status: str, summary: str, tb: str, out_dir: Path) -> Path:
    """Save the case's files plus a README (reader, seed, mutations, traceback) under ``out_dir``."""
    folder = out_dir / f"{case.reader}_case{case.index:05d}_{status}"
    if folder.exists():
        shutil.rmtree(folder)
    write_case(case, folder)
    extra = {k: v for k, v in case.extra.items() if k != "times"}
    if "times" in case.extra:
        extra["times"] = f"{len(case.extra['times'])} GpsTime, first {case.extra['times'][:2]}"
    (folder / "README.txt").write_text(
        f"reader call: {case.seed.call}\nseed: {case.seed.label}\nmutated file: {case.files[case.mutated_role][0]}\n"
        f"mutations: {case.mutations}\nextra: {extra}\nstatus: {status}\nsummary: {summary}\n\n{tb}\n"
    )
    return folder


def signature(summary: str, tb: str) -> str:
    """A crash signature: exception type + innermost project frame (or the summary head)."""
    frames = re.findall(r'File "([^"]+)", line (\d+), in (\S+)', tb)
    proj = [f for f in frames if "urbannav_gtsam" in f[0] or "factors" in f[0]]
    where = f" @ {Path(proj[-1][0]).name}:{proj[-1][1]} {proj[-1][2]}" if proj else ""
    if where:
        return summary.split(":")[0] + where
    # insane results: the kind of problem, without the numbers / arrays / times
    text = re.sub(r"\[[^\]]*\]?|GpsTime\([^)]*\)|\(first bad row.*?\)", "", summary.split(";")[0])
    return re.sub(r"\s+", " ", re.sub(r"[-+]?\d[\d.e+-]*", "#", text)).strip()[:120]


# =============================================================================================
# driver
# =============================================================================================


@dataclass
class Stats:
    reader: str
    cases: int = 0
    ok: int = 0
    documented: int = 0
    crashes: int = 0
    bad: int = 0
    hangs: int = 0
    seconds: float = 0.0
    findings: Counter = field(default_factory=Counter)
    examples: dict[str, Path] = field(default_factory=dict)
    messages: dict[str, str] = field(default_factory=dict)


def fuzz_reader(
    reader: str,
    cases: int,
    seed: int,
    worker: Worker,
    out_dir: Path,
    tmp: Path,
    data_dir: Path = DATA_DIR,
    max_saved_per_sig: int = 3,
    time_budget_s: float | None = None,
    progress: bool = False,
) -> Stats | None:
    seeds = seeds_for(reader, data_dir)
    if not seeds:
        return None
    st = Stats(reader)
    t0 = time.perf_counter()
    saved: Counter = Counter()
    for i in range(cases):
        if time_budget_s is not None and time.perf_counter() - t0 > time_budget_s:
            break
        case = make_case(reader, seeds, random.Random(f"{seed}:{reader}:{i}"), i)
        status, summary, tb, paths = run_one(worker, case, tmp)
        for p in paths.values():
            Path(p).unlink(missing_ok=True)
        st.cases += 1
        if status == "ok":
            st.ok += 1
        elif status == "documented":
            st.documented += 1
        else:
            if status == "hang":
                st.hangs += 1
            elif status == "bad":
                st.bad += 1
            else:
                st.crashes += 1
            sig = f"[{status}] " + signature(summary, tb)
            st.findings[sig] += 1
            if saved[sig] < max_saved_per_sig:
                saved[sig] += 1
                folder = save_crash(case, status, summary, tb, out_dir)
                st.examples.setdefault(sig, folder)
                st.messages.setdefault(sig, summary)
        if progress and (i + 1) % 1000 == 0:
            print(
                f"  {reader}: {i + 1} cases, {time.perf_counter() - t0:.0f} s",
                file=sys.stderr,
                flush=True,
            )
    st.seconds = time.perf_counter() - t0
    return st


def print_table(rows: list[Stats]) -> None:
    head = (
        "reader",
        "cases",
        "returned ok",
        "documented errors",
        "crashes",
        "hangs",
        "wall time [s]",
    )
    body = [
        (r.reader, r.cases, r.ok, r.documented, r.crashes + r.bad, r.hangs, f"{r.seconds:.1f}")
        for r in rows
    ]
    widths = [max(len(str(x)) for x in col) for col in zip(head, *body)]
    fmt = " | ".join(f"{{:>{w}}}" if k else f"{{:<{w}}}" for k, w in enumerate(widths))
    print(fmt.format(*head))
    print("-+-".join("-" * w for w in widths))
    for row in body:
        print(fmt.format(*row))
    print(
        "(crashes = undocumented exceptions, worker deaths and insane results; hang = no result within the timeout)"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", type=int, default=10000, help="cases per reader (default 10000)")
    ap.add_argument(
        "--reader",
        "--readers",
        default="all",
        help=f"'all' or a comma-separated list of {', '.join(READERS)}",
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--timeout", type=float, default=10.0, help="per-case timeout [s] (a hang)")
    ap.add_argument(
        "--out", type=Path, default=DEFAULT_CRASH_DIR, help="folder for crashing inputs"
    )
    ap.add_argument(
        "--time-budget", type=float, default=None, help="stop a reader after this many seconds"
    )
    ap.add_argument("--progress", action="store_true", help="progress every 1000 cases on stderr")
    args = ap.parse_args(argv)

    readers = (
        READERS
        if args.reader == "all"
        else tuple(r.strip() for r in args.reader.split(",") if r.strip())
    )
    if unknown := [r for r in readers if r not in READERS]:
        ap.error(f"unknown reader(s) {unknown}; choose from all, {', '.join(READERS)}")
    if not DATA_DIR.is_dir():
        print(f"shared data folder {DATA_DIR} not found: only synthetic seeds / configs/ are used")
    args.out.mkdir(parents=True, exist_ok=True)
    rows: list[Stats] = []
    with tempfile.TemporaryDirectory(prefix="fuzz_readers_") as tmp, Worker(args.timeout) as worker:
        for reader in readers:
            st = fuzz_reader(
                reader,
                args.cases,
                args.seed,
                worker,
                args.out,
                Path(tmp),
                time_budget_s=args.time_budget,
                progress=args.progress,
            )
            if st is None:
                print(f"{reader}: skipped, seed files not found under {DATA_DIR / DRIVE}")
                continue
            rows.append(st)
    print()
    print_table(rows)
    any_finding = False
    for st in rows:
        for sig, n in st.findings.most_common():
            any_finding = True
            print(
                f"\n{st.reader}: {n} x {sig}\n    e.g. {st.messages[sig]}\n    saved: {st.examples[sig]}"
            )
    if not any_finding:
        print("\nno crashes or hangs")
    return 1 if any_finding else 0


if __name__ == "__main__":
    sys.exit(main())

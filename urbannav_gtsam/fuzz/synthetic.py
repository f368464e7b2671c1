"""The synthetic seed files: one small valid file per format the readers take.

They exist everywhere (no real data needed), so the fuzzer and its tests always have seeds; each
holds the features its reader must handle (holes, multipolygons, a bowtie ring, organised
clouds, a NaN point, a non-cloud bag topic, ...). Times are GPS week 2051 / UNIX 2019-04-28 (the
UrbanNav TST drive); positions are near Hong Kong TST, or Shibuya for the GeoPackage.
"""

from __future__ import annotations

import json
import math
import tempfile
from pathlib import Path

import numpy as np

from urbannav_gtsam.fuzz.writers import (
    feature,
    feature_collection_bytes,
    kitti_bin_bytes,
    pcd_bytes,
    ply_bytes,
    write_ros1_bag,
)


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


def synthetic_geojson() -> bytes:
    lon0, lat0 = 114.1772, 22.2984
    sq = lambda x, y, d: [[x, y], [x + d, y], [x + d, y + d], [x, y + d], [x, y]]  # noqa: E731
    bowtie = [
        [lon0, lat0 + 1e-3],
        [lon0 + 3e-4, lat0 + 1.3e-3],
        [lon0 + 3e-4, lat0 + 1e-3],
        [lon0, lat0 + 1.3e-3],
        [lon0, lat0 + 1e-3],
    ]
    features = [
        feature(
            "Polygon",
            [sq(lon0, lat0, 4e-4), sq(lon0 + 1e-4, lat0 + 1e-4, 1e-4)],
            {"height": 60.0, "name": "a"},
        ),
        feature(
            "MultiPolygon",
            [[sq(lon0 + 1e-3, lat0, 2e-4)], [sq(lon0 + 2e-3, lat0, 2e-4)]],
            {"measuredHeight": "35.5 m"},
        ),
        feature("Polygon", [bowtie], {"roof_altitude": 80}),  # repaired by make_valid
        feature("Point", [lon0, lat0], {"height": 12}),
    ]
    return feature_collection_bytes(features, indent=1)


def synthetic_geojson_projected() -> bytes:
    """HK1980 Grid (EPSG:2326) coordinates in a legacy ``crs`` member: exercises reprojection."""
    e0, n0 = 836000.0, 818000.0
    ring = [[e0, n0], [e0 + 40, n0], [e0 + 40, n0 + 30], [e0, n0 + 30], [e0, n0]]
    features = [feature("Polygon", [ring], {"HEIGHT": 45.0})]
    return feature_collection_bytes(features, crs="EPSG:2326", indent=1)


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


def synthetic_gpkg() -> bytes:
    """A small GeoPackage (EPSG:6668, PLATEAU-like ``measuredHeight``) of three box buildings."""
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


def synthetic_barometer() -> bytes:
    """A barometer/pressure.csv as the simulator writes it (10 Hz, 3 s)."""
    rows = [f"2400,{266700.0 + 0.1 * i:.1f},{35.0 + 0.02 * i:.3f},0.300" for i in range(30)]
    return (
        "# SIMULATED barometer: week,tow,pressure_altitude_m,sigma_m\n" + "\n".join(rows) + "\n"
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


def scan_points(n: int = 60) -> np.ndarray:
    """(n,3) float32 points [m] of a small synthetic scan (a ring of walls), one NaN row."""
    a = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    r = 8.0 + 2.0 * np.sin(3.0 * a)
    pts = np.column_stack([r * np.cos(a), r * np.sin(a), np.linspace(-1.5, 3.0, n)]).astype(
        np.float32
    )
    pts[n // 3] = np.nan
    return pts


def synthetic_pcd(mode: str, n: int = 60) -> bytes:
    """A PCD (x y z intensity + a 2-byte ``ring``) in ``ascii`` or ``binary``, organised 2 x n/2."""
    return pcd_bytes(scan_points(n), mode, intensity=np.arange(n) % 100, height=2, decimals=4)


def synthetic_ply(fmt: str, n: int = 60) -> bytes:
    """A PLY (vertex: double x, uchar red, float y z; then 2 faces) in ``fmt``."""
    return ply_bytes(
        scan_points(n),
        fmt,
        red=np.arange(n) % 256,
        faces=((0, 1, 2), (2, 3, 4)),
        comment="fuzz seed",
        decimals=4,
    )


def synthetic_kitti_bin(n: int = 60) -> bytes:
    """A KITTI ``.bin`` scan of :func:`scan_points` (intensity 0.3)."""
    return kitti_bin_bytes(scan_points(n), intensity=0.3)


def synthetic_ros1_bag(n_msgs: int = 2) -> bytes:
    """A small ROS1 bag: one String topic and a PointCloud2 topic with ``n_msgs`` clouds."""
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    T = ts.types
    pts = scan_points(40)
    dt = np.dtype(
        {"names": ["x", "y", "z"], "formats": ["<f4"] * 3, "offsets": [0, 4, 8], "itemsize": 16}
    )
    rec = np.zeros(len(pts), dt)
    rec["x"], rec["y"], rec["z"] = pts.T
    fields = [
        T["sensor_msgs/msg/PointField"](name=c, offset=4 * i, datatype=7, count=1)
        for i, c in enumerate("xyz")
    ]
    clouds = []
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
        clouds.append(((1_556_423_000 + k) * 1_000_000_000, msg))
    with tempfile.TemporaryDirectory() as tmp:
        path = write_ros1_bag(
            Path(tmp) / "seed.bag",
            {"/velodyne_points": clouds},
            ts,
            status_ns=1_556_423_000_000_000_000,
        )
        return path.read_bytes()

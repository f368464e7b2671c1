"""Writers of small, valid input files: GeoJSON buildings, PCD, PLY and KITTI ``.bin`` scans, ROS1 bags.

The fuzzer's synthetic seeds (:mod:`urbannav_gtsam.fuzz.synthetic`) and the tests write their
files with these, so one writer per format says what a valid file of that format is. Points are
(N,3) arrays [m] in the sensor frame; the writers return the file's bytes (a ROS1 bag is written
to a path: ``rosbags`` writes only to files).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

# ------------------------------------------------------------------------------ GeoJSON


def feature(geometry_type: str, coordinates: list, properties: dict[str, Any]) -> dict[str, Any]:
    """A GeoJSON Feature (``properties`` holds the height keys the building reader looks for)."""
    return {
        "type": "Feature",
        "properties": properties,
        "geometry": {"type": geometry_type, "coordinates": coordinates},
    }


def feature_collection_bytes(
    features: list[dict[str, Any]], crs: str | None = None, indent: int | None = None
) -> bytes:
    """A GeoJSON FeatureCollection; ``crs`` (e.g. ``EPSG:2326``) goes in a legacy ``crs`` member."""
    doc: dict[str, Any] = {"type": "FeatureCollection"}
    if crs is not None:
        doc["crs"] = {"type": "name", "properties": {"name": crs}}
    doc["features"] = features
    return json.dumps(doc, indent=indent).encode()


# ------------------------------------------------------------------------------ scans


def _number_format(decimals: int | None):
    """ASCII number text: ``repr`` (exact round trip of float32 values) or ``decimals`` digits."""
    return repr if decimals is None else (lambda v: f"{v:.{decimals}f}")


def pcd_bytes(
    points: np.ndarray,
    mode: str = "binary",
    *,
    intensity: np.ndarray | None = None,
    height: int = 1,
    declared_points: int | None = None,
    decimals: int | None = None,
) -> bytes:
    """A PCD v0.7 (fields x y z intensity, float32, and a 2-byte ``ring`` = index mod 32).

    ``mode`` is ``ascii`` or ``binary``; ``height`` > 1 makes an organised cloud (WIDTH = N /
    height); ``declared_points`` overrides the POINTS line (a header that lies); ``intensity``
    defaults to the point index; ``decimals`` rounds ASCII coordinates (default: exact).
    """
    n = len(points)
    inten = np.arange(n, dtype=np.float32) if intensity is None else np.asarray(intensity, "f4")
    head = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z intensity ring\n"
        "SIZE 4 4 4 4 2\nTYPE F F F F U\nCOUNT 1 1 1 1 1\n"
        f"WIDTH {n // height}\nHEIGHT {height}\nVIEWPOINT 0 0 0 1 0 0 0\n"
        f"POINTS {n if declared_points is None else declared_points}\nDATA {mode}\n"
    ).encode()
    if mode == "ascii":
        fmt = _number_format(decimals)
        return head + "".join(
            f"{fmt(x)} {fmt(y)} {fmt(z)} {i:g} {k % 32}\n"
            for k, ((x, y, z), i) in enumerate(zip(points.tolist(), inten.tolist(), strict=True))
        ).encode("ascii")
    rec = np.zeros(n, [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("i", "<f4"), ("r", "<u2")])
    rec["x"], rec["y"], rec["z"], rec["i"], rec["r"] = *points.T, inten, np.arange(n) % 32
    return head + rec.tobytes()


def ply_bytes(
    points: np.ndarray,
    fmt: str = "binary_little_endian",
    *,
    red: int | np.ndarray = 7,
    ids: bool = False,
    faces: Sequence[Sequence[int]] = ((0, 1, 2),),
    declared_vertices: int | None = None,
    comment: str = "written by urbannav_gtsam.fuzz.writers",
    decimals: int | None = None,
) -> bytes:
    """A PLY: vertex (double x, uchar red, float y, float z[, int id]) then a face list.

    ``fmt`` is ``ascii``, ``binary_little_endian`` or ``binary_big_endian``; ``ids`` adds an int
    ``id`` (the vertex index) property; ``faces`` () writes no face element;
    ``declared_vertices`` overrides the vertex count in the header.
    """
    n = len(points)
    reds = np.broadcast_to(np.asarray(red, np.uint8), (n,))
    head = (
        f"ply\nformat {fmt} 1.0\ncomment {comment}\n"
        f"element vertex {n if declared_vertices is None else declared_vertices}\n"
        "property double x\nproperty uchar red\nproperty float y\nproperty float z\n"
        + ("property int id\n" if ids else "")
    )
    if faces:
        head += f"element face {len(faces)}\nproperty list uchar int vertex_indices\n"
    head += "end_header\n"
    if fmt == "ascii":
        num = _number_format(decimals)
        body = "".join(
            f"{num(x)} {reds[k]} {num(y)} {num(z)}" + (f" {k}\n" if ids else "\n")
            for k, (x, y, z) in enumerate(points.tolist())
        )
        body += "".join(f"{len(f)} {' '.join(str(v) for v in f)}\n" for f in faces)
        return head.encode() + body.encode("ascii")
    e = "<" if fmt == "binary_little_endian" else ">"
    fields = [("x", e + "f8"), ("red", "u1"), ("y", e + "f4"), ("z", e + "f4")]
    rec = np.zeros(n, fields + ([("id", e + "i4")] if ids else []))
    rec["x"], rec["y"], rec["z"], rec["red"] = *points.T, reds
    if ids:
        rec["id"] = np.arange(n)
    face_bytes = b"".join(
        np.array([len(f)], "u1").tobytes() + np.array(f, e + "i4").tobytes() for f in faces
    )
    return head.encode() + rec.tobytes() + face_bytes


def kitti_bin_bytes(points: np.ndarray, intensity: float = 0.5) -> bytes:
    """A KITTI ``.bin`` scan: float32 little-endian x y z intensity per point."""
    rec = np.column_stack([points, np.full(len(points), intensity, np.float32)])
    return rec.astype("<f4").tobytes()


def write_ros1_bag(
    path: Path,
    topics: Mapping[str, Sequence[tuple[int, Any]]],
    typestore: Any,
    status_ns: int | None = None,
) -> Path:
    """A ROS1 bag at ``path`` of PointCloud2 ``topics`` (topic -> [(stamp [ns], message)]).

    ``status_ns`` also writes one ``std_msgs/String`` on ``/status`` at that stamp, first (a
    topic the scan reader must pass over). ``typestore`` is a ``rosbags`` ROS1 type store.
    """
    from rosbags.rosbag1 import Writer

    with Writer(path) as w:
        if status_ns is not None:
            c = w.add_connection("/status", "std_msgs/msg/String", typestore=typestore)
            msg = typestore.types["std_msgs/msg/String"](data="ok")
            w.write(c, status_ns, typestore.serialize_ros1(msg, "std_msgs/msg/String"))
        for topic, msgs in topics.items():
            c = w.add_connection(topic, "sensor_msgs/msg/PointCloud2", typestore=typestore)
            for stamp_ns, msg in msgs:
                w.write(c, stamp_ns, typestore.serialize_ros1(msg, "sensor_msgs/msg/PointCloud2"))
    return path

"""Safe readers of recorded LiDAR scans: PCD / PLY / KITTI ``.bin`` files, ROS bags, scan folders.

Points are returned as they are stored: (N,3) float32 [m] in the file's SENSOR frame (no
transform applied); rows with a non-finite x/y/z are dropped and counted (one log warning).
Times are GPS week + seconds of week [s] (GPST). The parsers are plain numpy (no Open3D / PCL
C++ readers): every header field is checked, declared counts are capped at ``MAX_POINTS`` and
compared with the data size before anything is allocated, and every problem is a
:class:`~urbannav_gtsam.lidar.scan_format.ScanFileError` whose message starts with the file path (and
``:line`` for text formats). ``open_scan_source`` picks the reader for a path.
"""

from __future__ import annotations

import itertools
import logging
import math
import os
import re
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO, Protocol, runtime_checkable

import numpy as np

from urbannav_gtsam.lidar.odometry import unix_to_gps
from urbannav_gtsam.lidar.scan_format import (
    SENSOR_FILE,
    LidarScan,
    ScanFileError,
    SimScanReader,
)
from urbannav_gtsam.records import SECONDS_PER_WEEK, GpsTime

log = logging.getLogger("urbannav_gtsam.lidar")

MAX_POINTS = 50_000_000  # largest declared point / element count accepted
MAX_HEADER_LINES, MAX_LINE_BYTES = 10_000, 65_536
MAX_ASCII_BYTES = 2**31  # largest ASCII data section read [bytes]
MAX_POINT_BYTES = 1 << 20  # largest record (point_step) accepted [bytes]
SCAN_SUFFIXES = (".pcd", ".ply", ".bin")
TIMES_FILE = "times.txt"
POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
_UINT = re.compile(r"\d{1,12}")
_PCD_KEYS = (
    "VERSION",
    "FIELDS",
    "SIZE",
    "TYPE",
    "COUNT",
    "WIDTH",
    "HEIGHT",
    "VIEWPOINT",
    "POINTS",
    "DATA",
)
_PLY_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}
_PLY_FORMATS = {"ascii": "", "binary_little_endian": "<", "binary_big_endian": ">"}


def _err(path: Path, msg: str, line: int | None = None) -> ScanFileError:
    return ScanFileError(f"{path}:{line}: {msg}" if line else f"{path}: {msg}")


def _finite_rows(path: Path, xyz: np.ndarray, warn: bool = True) -> tuple[np.ndarray, int]:
    """(M,3) float32 rows of ``xyz`` whose x/y/z are finite in float32, and the number dropped."""
    with np.errstate(over="ignore", invalid="ignore"):
        pts = np.asarray(xyz).astype(np.float32).reshape(-1, 3)
    ok = np.isfinite(pts).all(axis=1)
    dropped = int(len(pts) - ok.sum())
    if dropped and warn:
        log.warning("%s: dropped %d of %d points with non-finite x/y/z", path, dropped, len(pts))
    return np.ascontiguousarray(pts[ok] if dropped else pts), dropped


def _header(fh: BinaryIO, path: Path) -> Iterator[tuple[int, list[str]]]:
    """(line number, tokens) of header lines; the caller stops at its end marker."""
    for lineno in range(1, MAX_HEADER_LINES + 1):
        raw = fh.readline(MAX_LINE_BYTES)
        if not raw:
            raise _err(
                path,
                "empty file" if lineno == 1 else "file ends inside the header (truncated?)",
                lineno,
            )
        if len(raw) == MAX_LINE_BYTES and not raw.endswith(b"\n"):
            raise _err(
                path, f"header line longer than {MAX_LINE_BYTES} bytes (not a scan file?)", lineno
            )
        text = raw.decode("ascii", "replace")
        tok = text.split()
        if "\ufffd" in text and not (
            tok and (tok[0].startswith("#") or tok[0] in ("comment", "obj_info"))
        ):
            raise _err(path, "non-ASCII bytes in the header (not a scan file?)", lineno)
        yield lineno, tok
    raise _err(path, f"no end of header within {MAX_HEADER_LINES} lines")


def _uint(path: Path, line: int, what: str, token: str, cap: int = MAX_POINTS) -> int:
    if not _UINT.fullmatch(token) or int(token) > cap:
        raise _err(path, f"{what} {token[:40]!r} is not an integer in [0, {cap}]", line)
    return int(token)


def _ascii_rows(
    fh: BinaryIO,
    path: Path,
    line0: int,
    skip: int,
    rows: int,
    ncols: int,
    cols: list[int],
    trailing_ok: bool,
) -> np.ndarray:
    """(rows, len(cols)) float64 columns ``cols`` of the ``rows`` non-blank lines after ``skip`` ones.

    Reads the rest of ``fh``, whose first line is line ``line0`` of the file; every value must be a number.
    """
    if (left := os.fstat(fh.fileno()).st_size - fh.tell()) > MAX_ASCII_BYTES:
        raise _err(path, f"ASCII data of {left} bytes is larger than {MAX_ASCII_BYTES}")
    data = fh.read()
    kept: list[list[bytes]] = []
    linenos: list[int] = []
    lineno = line0
    for lineno, line in enumerate(data.split(b"\n"), start=line0):
        tok = line.split()
        if not tok:
            continue
        if skip:
            skip -= 1
            continue
        if len(kept) == rows:
            if trailing_ok:
                break
            raise _err(path, f"more data lines than the {rows} points the header declares", lineno)
        if len(tok) != ncols:
            raise _err(path, f"{len(tok)} values, expected {ncols}", lineno)
        if b"_" in line:  # float() accepts '1_000'
            raise _err(path, "non-numeric value (contains '_')", lineno)
        kept.append(tok)
        linenos.append(lineno)
    if skip or len(kept) < rows:
        raise _err(
            path, f"only {len(kept)} of the {rows} points the header declares (truncated?)", lineno
        )
    try:
        vals = np.array([float(t) for tok in kept for t in tok], np.float64).reshape(rows, ncols)
    except ValueError:
        for k, tok in enumerate(kept):
            for t in tok:
                try:
                    float(t)
                except ValueError:
                    raise _err(
                        path, f"non-numeric value {t[:40].decode('ascii', 'replace')!r}", linenos[k]
                    ) from None
        raise
    return vals[:, cols]


@contextmanager
def _open(path: Path) -> Iterator[BinaryIO]:
    try:
        fh = path.open("rb")
    except OSError as exc:
        raise _err(path, f"cannot read ({exc.strerror or exc})") from exc
    with fh:
        yield fh


def _binary(
    fh: BinaryIO, path: Path, dtype: np.dtype, count: int, skip: int, exact: bool
) -> np.ndarray:
    """``count`` records of ``dtype`` after ``skip`` bytes from the current offset, size-checked first."""
    left = os.fstat(fh.fileno()).st_size - fh.tell()
    need = skip + count * dtype.itemsize
    if left < need:
        raise _err(
            path,
            f"binary data holds {left} bytes, the header declares {count} points x "
            f"{dtype.itemsize} bytes{f' + {skip}' if skip else ''} = {need} (truncated: about "
            f"{(need - left + dtype.itemsize - 1) // dtype.itemsize} points missing)",
        )
    if exact and left > need:
        raise _err(
            path,
            f"{left - need} bytes of binary data after the {count} points the header declares "
            "(wrong point count?)",
        )
    fh.seek(skip, os.SEEK_CUR)
    buf = fh.read(count * dtype.itemsize)
    if len(buf) != count * dtype.itemsize:
        raise _err(path, "file shrank while reading")
    return np.frombuffer(buf, dtype, count=count)


def _xyz(rec: np.ndarray) -> np.ndarray:
    """(N,3) float64 x/y/z of a structured array (signalling NaNs cast quietly)."""
    with np.errstate(invalid="ignore", over="ignore"):
        return (
            np.column_stack([rec[a].astype(np.float64) for a in "xyz"])
            if len(rec)
            else np.zeros((0, 3))
        )


def _read_pcd(path: Path) -> np.ndarray:
    with _open(path) as fh:
        head: dict[str, tuple[int, list[str]]] = {}
        for lineno, tok in _header(fh, path):
            if not tok or tok[0].startswith("#"):
                continue
            if tok[0] not in _PCD_KEYS:
                raise _err(
                    path, f"unknown PCD header keyword {tok[0][:40]!r} (not a PCD file?)", lineno
                )
            if tok[0] in head or len(tok) < 2:
                raise _err(
                    path, f"{tok[0]} {'repeated' if tok[0] in head else 'has no value'}", lineno
                )
            head[tok[0]] = (lineno, tok[1:])
            if tok[0] == "DATA":
                break
        if missing := [
            k for k in ("FIELDS", "SIZE", "TYPE", "WIDTH", "HEIGHT", "POINTS") if k not in head
        ]:
            raise _err(path, f"PCD header lacks {', '.join(missing)}", head["DATA"][0])
        fields = head["FIELDS"][1]
        n = len(fields)
        head.setdefault(
            "COUNT", (head["FIELDS"][0], ["1"] * n)
        )  # PCL's default when COUNT is absent
        for key in ("SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "POINTS", "VIEWPOINT", "DATA"):
            want = {"SIZE": n, "TYPE": n, "COUNT": n, "VIEWPOINT": 7}.get(key, 1)
            if key in head and len(head[key][1]) != want:
                raise _err(
                    path,
                    f"{key} has {len(head[key][1])} values, expected {want} (FIELDS has {n})",
                    head[key][0],
                )
        (ls, sizes), (lt, types), (lc, counts) = head["SIZE"], head["TYPE"], head["COUNT"]
        sizes = [_uint(path, ls, "SIZE", s, 8) for s in sizes]
        counts = [_uint(path, lc, "COUNT", c, 10_000) for c in counts]
        for s, t, c in zip(sizes, types, counts, strict=True):
            if (
                t not in "IUF"
                or len(t) != 1
                or s not in (1, 2, 4, 8)
                or (t == "F" and s < 4)
                or c < 1
            ):
                raise _err(path, f"unsupported field type {t[:8]!r} size {s} count {c}", lt)
        if sum(np.multiply(sizes, counts)) > MAX_POINT_BYTES:
            raise _err(path, f"points of more than {MAX_POINT_BYTES} bytes (SIZE x COUNT)", lc)
        if "VIEWPOINT" in head:
            try:
                [float(v) for v in head["VIEWPOINT"][1]]
            except ValueError:
                raise _err(path, "VIEWPOINT values must be numbers", head["VIEWPOINT"][0]) from None
        w, h, pts = (
            _uint(path, head[k][0], k, head[k][1][0]) for k in ("WIDTH", "HEIGHT", "POINTS")
        )
        if w * h != pts:
            raise _err(path, f"POINTS {pts} != WIDTH {w} x HEIGHT {h}", head["POINTS"][0])
        if any(fields.count(a) != 1 for a in "xyz") or any(
            counts[fields.index(a)] != 1 for a in "xyz"
        ):
            raise _err(
                path,
                f"FIELDS {' '.join(fields)[:200]!r} must hold x, y and z once each (COUNT 1)",
                head["FIELDS"][0],
            )
        line, (mode,) = head["DATA"]
        idx = [fields.index(a) for a in "xyz"]
        if mode == "ascii":
            starts = np.concatenate([[0], np.cumsum(counts)]).astype(int)
            return _finite_rows(
                path,
                _ascii_rows(
                    fh,
                    path,
                    line + 1,
                    0,
                    pts,
                    int(starts[-1]),
                    [int(starts[i]) for i in idx],
                    False,
                ),
            )[0]
        if mode == "binary_compressed":
            raise _err(
                path,
                "DATA binary_compressed is not supported (convert with pcl_convert_pcd_ascii_binary)",
                line,
            )
        if mode != "binary":
            raise _err(path, f"DATA {mode[:40]!r} is not ascii or binary", line)
        offsets = np.concatenate([[0], np.cumsum(np.multiply(sizes, counts))]).astype(int)
        dtype = np.dtype(
            {
                "names": list("xyz"),
                "formats": [f"<{types[i].lower()}{sizes[i]}" for i in idx],
                "offsets": [int(offsets[i]) for i in idx],
                "itemsize": int(offsets[-1]),
            }
        )
        return _finite_rows(path, _xyz(_binary(fh, path, dtype, pts, 0, True)))[0]


def _read_ply(path: Path) -> np.ndarray:
    with _open(path) as fh:
        fmt: str | None = None
        elements: list[
            tuple[str, int, list[tuple[str, str | None]]]
        ] = []  # name, count, (prop, dtype|None=list)
        for lineno, tok in _header(fh, path):
            if lineno == 1:
                if tok != ["ply"]:
                    raise _err(path, "not a PLY file (the first line must be 'ply')", 1)
                continue
            if not tok or tok[0] in ("comment", "obj_info"):
                continue
            if tok == ["end_header"]:
                break
            if tok[0] == "format" and len(tok) == 3 and fmt is None:
                if tok[1] not in _PLY_FORMATS or tok[2] != "1.0":
                    raise _err(path, f"unsupported PLY format {' '.join(tok)[:80]!r}", lineno)
                fmt = tok[1]
            elif tok[0] == "element" and len(tok) == 3 and all(e[0] != tok[1] for e in elements):
                elements.append(
                    (tok[1], _uint(path, lineno, f"element {tok[1]!r} count", tok[2]), [])
                )
            elif (
                tok[0] == "property"
                and elements
                and tok[-1] not in [p[0] for p in elements[-1][2]]
                and (
                    (len(tok) == 3 and tok[1] in _PLY_TYPES)
                    or (
                        len(tok) == 5
                        and tok[1] == "list"
                        and tok[2] in _PLY_TYPES
                        and tok[3] in _PLY_TYPES
                    )
                )
            ):
                elements[-1][2].append((tok[-1], _PLY_TYPES[tok[1]] if len(tok) == 3 else None))
            else:
                raise _err(
                    path, f"invalid or misplaced PLY header line {' '.join(tok)[:80]!r}", lineno
                )
        if fmt is None:
            raise _err(path, "PLY header has no format line", lineno)
        names = [e[0] for e in elements]
        if "vertex" not in names:
            raise _err(path, f"PLY header has no vertex element (elements: {names})", lineno)
        k = names.index("vertex")
        count, props = elements[k][1], elements[k][2]
        pnames = [p[0] for p in props]
        if any(t is None for _, t in props):
            raise _err(path, "list properties in the vertex element are not supported", lineno)
        if any(a not in pnames or dict(props)[a] not in ("f4", "f8") for a in "xyz"):
            raise _err(
                path, f"vertex element needs float/double x, y, z properties (has {pnames})", lineno
            )
        idx = [pnames.index(a) for a in "xyz"]
        fixed_after = all(t is not None for e in elements[k + 1 :] for _, t in e[2])
        if fmt == "ascii":
            skip = sum(e[1] for e in elements[:k])
            return _finite_rows(
                path,
                _ascii_rows(
                    fh,
                    path,
                    lineno + 1,
                    skip,
                    count,
                    len(props),
                    idx,
                    trailing_ok=k + 1 < len(elements),
                ),
            )[0]
        sizes = {e[0]: sum(np.dtype(t).itemsize for _, t in e[2] if t) for e in elements}
        if any(t is None for e in elements[:k] for _, t in e[2]):
            raise _err(
                path,
                "binary PLY with list properties before the vertex element is not supported",
                lineno,
            )
        offsets = np.concatenate([[0], np.cumsum([np.dtype(t).itemsize for _, t in props])]).astype(
            int
        )
        end = _PLY_FORMATS[fmt]
        dtype = np.dtype(
            {
                "names": list("xyz"),
                "formats": [end + props[i][1] for i in idx],
                "offsets": [int(offsets[i]) for i in idx],
                "itemsize": int(offsets[-1]),
            }
        )
        skip = sum(e[1] * sizes[e[0]] for e in elements[:k])
        rec = _binary(fh, path, dtype, count, skip, exact=False)
        if fixed_after:  # no list after the vertices: the rest must be exactly the later elements
            _binary(
                fh,
                path,
                np.dtype("u1"),
                sum(e[1] * sizes[e[0]] for e in elements[k + 1 :]),
                0,
                True,
            )
        return _finite_rows(path, _xyz(rec))[0]


def _read_bin(path: Path) -> np.ndarray:
    with _open(path) as fh:
        size = os.fstat(fh.fileno()).st_size
        if size == 0 or size % 16 or size // 16 > MAX_POINTS:
            raise _err(
                path,
                "empty file"
                if size == 0
                else f"size {size} bytes is not a multiple of 16 "
                f"(float32 x, y, z, intensity rows) or above {MAX_POINTS} points: truncated or not a KITTI scan",
            )
        rec = _binary(
            fh,
            path,
            np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("i", "<f4")]),
            size // 16,
            0,
            True,
        )
        return _finite_rows(path, _xyz(rec))[0]


def read_scan_file(path: str | os.PathLike) -> np.ndarray:
    """(N,3) float32 points [m, file's sensor frame] of a ``.pcd``, ``.ply`` or KITTI ``.bin`` scan.

    Rows with non-finite x/y/z are removed (one warning with the count). Raises
    :class:`ScanFileError` (message starting with the path, ``path:line:`` for ASCII data).
    """
    p = Path(path)
    readers = {".pcd": _read_pcd, ".ply": _read_ply, ".bin": _read_bin}
    if p.suffix.lower() not in readers:
        raise _err(p, f"unknown scan file type {p.suffix!r} (accepted: {', '.join(SCAN_SUFFIXES)})")
    return readers[p.suffix.lower()](p)


class _LayoutError(ValueError):
    """A PointCloud2 field layout we cannot decode (fatal for the topic)."""


def cloud_xyz(msg: object) -> np.ndarray:
    """(H*W,3) float64 x/y/z [m] of a ``sensor_msgs/msg/PointCloud2`` (rosbags message object).

    Decodes the FLOAT32/FLOAT64 x, y, z PointFields at their offsets with ``point_step``,
    ``row_step`` and ``is_bigendian``. ValueError on inconsistent sizes, _LayoutError on fields.
    """
    fields = {f.name: f for f in msg.fields}
    if missing := [a for a in "xyz" if a not in fields]:
        raise _LayoutError(f"no {'/'.join(missing)} field (fields: {sorted(fields)})")
    kinds = {7: "f4", 8: "f8"}  # sensor_msgs/PointField FLOAT32, FLOAT64
    if bad := [a for a in "xyz" if fields[a].datatype not in kinds]:
        raise _LayoutError(f"field(s) {bad} not FLOAT32 (7) / FLOAT64 (8)")
    h, w, step, row = (int(v) for v in (msg.height, msg.width, msg.point_step, msg.row_step))
    fmt = [(">" if msg.is_bigendian else "<") + kinds[fields[a].datatype] for a in "xyz"]
    offs = [int(fields[a].offset) for a in "xyz"]
    if (
        h * w > MAX_POINTS
        or step > MAX_POINT_BYTES
        or any(o + np.dtype(f).itemsize > step for o, f in zip(offs, fmt, strict=True))
        or row < w * step
    ):
        raise ValueError(
            f"inconsistent layout: {h}x{w} points, point_step {step}, row_step {row}, offsets {offs}"
        )
    data = np.asarray(msg.data, np.uint8).reshape(-1)
    if h * w == 0:
        return np.zeros((0, 3))
    if data.size < (h - 1) * row + w * step:
        raise ValueError(
            f"data of {data.size} bytes for {h}x{w} points (row_step {row}): truncated"
        )
    dtype = np.dtype({"names": list("xyz"), "formats": fmt, "offsets": offs, "itemsize": step})
    if row == w * step:
        return _xyz(np.frombuffer(data, dtype, count=h * w))
    return np.concatenate(
        [_xyz(np.frombuffer(data, dtype, count=w, offset=r * row)) for r in range(h)]
    )


class BagScans:
    """PointCloud2 scans of a ROS1 ``.bag`` or a ROS2 bag folder (``rosbags``, no ROS install needed).

    Opening checks the bag and picks the topic (``topic`` or the only PointCloud2 topic).
    Iteration yields :class:`LidarScan` (points in the cloud's frame, time = ``header.stamp``
    UNIX -> GPS week/tow, or the bag time if the stamp is 0). Undecodable messages, or ones not
    after the previous stamp, are skipped with a warning and counted in ``skipped``; a missing
    or non-float x/y/z field or an unreadable bag raises :class:`ScanFileError` naming the bag.
    """

    def __init__(self, path: str | os.PathLike, topic: str | None = None) -> None:
        self.path, self.skipped = Path(path), 0
        with self._reader() as reader:
            tops = reader.topics
            listing = ", ".join(f"{n} ({i.msgtype})" for n, i in sorted(tops.items())) or "none"
            clouds = sorted(n for n, i in tops.items() if i.msgtype == POINTCLOUD2)
            if topic is not None and (topic not in tops or topic not in clouds):
                why = "no topic" if topic not in tops else "not a PointCloud2 topic:"
                raise _err(self.path, f"{why} {topic!r}; topics: {listing}")
            if topic is None and len(clouds) != 1:
                raise _err(
                    self.path, f"{len(clouds)} {POINTCLOUD2} topics, pass topic=; topics: {listing}"
                )
            self.topic: str = topic or clouds[0]
            self._count = int(tops[self.topic].msgcount)

    @contextmanager
    def _reader(self) -> Iterator[object]:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        try:  # rosbags parses untrusted bytes: any error there is an unreadable bag
            reader = AnyReader([self.path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
            reader.open()
        except Exception as exc:
            raise _err(self.path, f"cannot read the bag ({type(exc).__name__}: {exc})") from exc
        try:
            yield reader
        finally:
            reader.close()

    def __len__(self) -> int:
        """Messages on the topic (including any that iteration skips)."""
        return self._count

    def __iter__(self) -> Iterator[LidarScan]:
        self.skipped, dropped, last = 0, 0, None
        with self._reader() as reader:
            msgs = reader.messages(
                connections=[c for c in reader.connections if c.topic == self.topic]
            )
            for k in itertools.count():
                try:
                    item = next(msgs, None)
                except Exception as exc:
                    raise _err(
                        self.path,
                        f"{self.topic} message {k}: cannot read ({type(exc).__name__}: {exc})",
                    ) from exc
                if item is None:
                    break
                conn, t_ns, raw = item
                try:
                    msg = reader.deserialize(raw, conn.msgtype)
                    xyz = cloud_xyz(msg)
                    s = msg.header.stamp
                    t = unix_to_gps(s.sec + 1e-9 * s.nanosec if s.sec or s.nanosec else 1e-9 * t_ns)
                    if last is not None and not t - last > 0.0:
                        raise ValueError(f"stamp {t} not after the previous one {last}")
                except _LayoutError as exc:
                    raise _err(self.path, f"{self.topic} message {k}: {exc}") from exc
                except Exception as exc:
                    self.skipped += 1
                    log.warning("%s: %s message %d skipped (%s)", self.path, self.topic, k, exc)
                    continue
                pts, n = _finite_rows(self.path, xyz, warn=False)
                dropped, last = dropped + n, t
                yield LidarScan(t.week, t.tow, pts)
        if dropped:
            log.warning(
                "%s: dropped %d points with non-finite x/y/z on %s", self.path, dropped, self.topic
            )


def read_bag_scans(path: str | os.PathLike, topic: str | None = None) -> Iterator[LidarScan]:
    """Iterator of the :class:`LidarScan` of a bag (see :class:`BagScans`; errors raise here, eagerly)."""
    return iter(BagScans(path, topic))


def _read_times(path: Path) -> list[tuple[int, GpsTime]]:
    """(line number, GpsTime) of each ``times.txt`` line: ``week tow`` [s] or one UNIX time [s]."""
    try:
        text = path.read_bytes().decode("utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise _err(path, f"cannot read ({exc})") from exc
    out: list[tuple[int, GpsTime]] = []
    ncol = 0
    for lineno, raw in enumerate(text.split("\n"), start=1):
        tok = raw.replace(",", " ").split()
        if not tok or tok[0].startswith("#"):
            continue
        ncol = ncol or len(tok)
        if len(tok) != ncol or ncol > 2:
            raise _err(
                path,
                f"{len(tok)} columns, expected 1 (UNIX time [s]) or 2 (GPS week, tow [s]) on every line",
                lineno,
            )
        try:
            v = float(tok[-1]) if "_" not in tok[-1] else math.nan
        except ValueError:
            v = math.nan
        if ncol == 2:
            week = _uint(path, lineno, "GPS week", tok[0], 100_000)
            if not 0.0 <= v < SECONDS_PER_WEEK:
                raise _err(
                    path, f"time of week {tok[-1][:40]!r} is not a number in [0, 604800) s", lineno
                )
            t = GpsTime(week, v)
        elif not 0.0 < v < 1e11:
            raise _err(
                path, f"UNIX time {tok[0][:40]!r} is not a positive number of seconds", lineno
            )
        else:
            t = unix_to_gps(v)
        if out and not t - out[-1][1] > 0.0:
            raise _err(path, f"time {' '.join(tok)[:80]} is not after the previous line's", lineno)
        out.append((lineno, t))
    if not out:
        raise _err(path, "no times")
    return out


class ScanFolder:
    """A folder of ``.pcd``/``.ply``/``.bin`` scans (sorted by name) and ``times.txt`` (one time per file).

    Iteration yields :class:`LidarScan` in time order; a file that fails to read is skipped with a
    warning and counted in ``skipped`` (reset per iteration; ``skipped_files`` holds the reasons).
    """

    def __init__(self, folder: str | os.PathLike) -> None:
        self.folder = Path(folder)
        times = self.folder / TIMES_FILE
        try:
            names = sorted(
                p
                for p in self.folder.iterdir()
                if p.suffix.lower() in SCAN_SUFFIXES and not p.name.startswith(".") and p.is_file()
            )
        except OSError as exc:
            raise _err(self.folder, f"cannot list the scan folder ({exc})") from exc
        self.files: list[Path] = names
        self._times = _read_times(times)
        if len(self._times) != len(names):
            line = self._times[min(len(names), len(self._times) - 1)][0]
            raise _err(
                times,
                f"{len(self._times)} times for {len(names)} scan files in {self.folder}",
                line,
            )
        self.skipped = 0
        self.skipped_files: list[tuple[Path, str]] = []

    def __len__(self) -> int:
        return len(self.files)

    @property
    def times(self) -> list[tuple[int, float]]:
        """(GPS week, seconds of week [s]) of every file, in order."""
        return [(t.week, t.tow) for _, t in self._times]

    def __iter__(self) -> Iterator[LidarScan]:
        self.skipped, self.skipped_files = 0, []
        for path, (_, t) in zip(self.files, self._times, strict=True):
            try:
                pts = read_scan_file(path)
            except ScanFileError as exc:
                self.skipped += 1
                self.skipped_files.append((path, str(exc)))
                log.warning("scan skipped: %s", exc)
                continue
            yield LidarScan(t.week, t.tow, pts)


@runtime_checkable
class ScanSource(Protocol):
    """Anything yielding :class:`LidarScan` in time order, with a length (scans or messages)."""

    def __iter__(self) -> Iterator[LidarScan]: ...

    def __len__(self) -> int: ...


def open_scan_source(path: str | os.PathLike, topic: str | None = None) -> ScanSource:
    """The scan reader for ``path``: :class:`SimScanReader` (folder with ``sensor.json``),
    :class:`ScanFolder` (folder with ``times.txt``) or :class:`BagScans` (``.bag`` file or ROS2
    bag folder with ``metadata.yaml``; ``topic`` is used only there)."""
    p = Path(path)
    if p.is_dir():
        if (p / SENSOR_FILE).is_file():
            return SimScanReader(p)
        if (p / TIMES_FILE).is_file():
            return ScanFolder(p)
        if (p / "metadata.yaml").is_file():
            return BagScans(p, topic)
    elif p.is_file() and p.suffix == ".bag":
        return BagScans(p, topic)
    raise _err(
        p,
        ("no such file or folder" if not p.exists() else "not a scan source") + "; accepted: a "
        "simulator scan folder (sensor.json), a folder of .pcd/.ply/.bin scans with times.txt, a ROS1 "
        ".bag file or a ROS2 bag folder (metadata.yaml)",
    )

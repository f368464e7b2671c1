"""Scan file readers (PCD / PLY / KITTI .bin), ROS bags, scan folders and ``open_scan_source``.

Every test file is written with the shared writers of ``urbannav_gtsam.fuzz.writers`` (numpy,
and ``rosbags`` for bags), so the expected points are known exactly; the real scans in
``../shared/data/lidar_scans`` are read at the end.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest

from urbannav_gtsam.fuzz.writers import kitti_bin_bytes, pcd_bytes, ply_bytes, write_ros1_bag
from urbannav_gtsam.lidar.odometry import unix_to_gps
from urbannav_gtsam.lidar.scan_files import (
    BagScans,
    ScanFolder,
    ScanSource,
    cloud_xyz,
    open_scan_source,
    read_bag_scans,
    read_scan_file,
)
from urbannav_gtsam.lidar.scan_format import (
    LidarScan,
    ScanFileError,
    SimScanReader,
    Vlp16Model,
    write_scans,
)

RNG = np.random.default_rng(7)
PTS = (RNG.normal(size=(20, 3)) * 10).astype(np.float32)
NAN_ROWS = [3, 11]


def pts_with_nan() -> np.ndarray:
    p = PTS.copy()
    p[NAN_ROWS[0], 1] = np.nan
    p[NAN_ROWS[1], 2] = np.inf
    return p


def kept() -> np.ndarray:
    return np.delete(PTS, NAN_ROWS, axis=0)


# ------------------------------------------------------------------------------ writers


def write_pcd(path: Path, pts: np.ndarray, mode: str = "binary", points: int | None = None) -> Path:
    """PCD with fields x y z intensity (the point index) and a 2-byte ``ring``."""
    path.write_bytes(pcd_bytes(pts, mode, declared_points=points))
    return path


def write_ply(
    path: Path,
    pts: np.ndarray,
    fmt: str = "binary_little_endian",
    faces: bool = True,
    count: int | None = None,
) -> Path:
    """PLY: vertex (double x, uchar red, float y, float z, int id) then an optional face list."""
    path.write_bytes(
        ply_bytes(pts, fmt, ids=True, faces=((0, 1, 2),) if faces else (), declared_vertices=count)
    )
    return path


def write_bin(path: Path, pts: np.ndarray) -> Path:
    path.write_bytes(kitti_bin_bytes(pts))
    return path


# ------------------------------------------------------------------------------ round trips

FORMATS = {
    "pcd_ascii": lambda p, x: write_pcd(p / "s.pcd", x, "ascii"),
    "pcd_binary": lambda p, x: write_pcd(p / "s.pcd", x, "binary"),
    "ply_ascii": lambda p, x: write_ply(p / "s.ply", x, "ascii"),
    "ply_binary_le": lambda p, x: write_ply(p / "s.ply", x, "binary_little_endian"),
    "ply_binary_be": lambda p, x: write_ply(p / "s.ply", x, "binary_big_endian"),
    "ply_binary_le_no_faces": lambda p, x: write_ply(
        p / "s.ply", x, "binary_little_endian", faces=False
    ),
    "kitti_bin": lambda p, x: write_bin(p / "s.bin", x),
}


@pytest.mark.parametrize("fmt", list(FORMATS))
def test_round_trip(tmp_path: Path, fmt: str) -> None:
    got = read_scan_file(FORMATS[fmt](tmp_path, PTS))
    assert got.dtype == np.float32 and got.shape == PTS.shape
    np.testing.assert_array_equal(got, PTS)


@pytest.mark.parametrize("fmt", list(FORMATS))
def test_nan_rows_dropped_with_one_warning(tmp_path: Path, fmt: str, caplog) -> None:
    path = FORMATS[fmt](tmp_path, pts_with_nan())
    with caplog.at_level(logging.WARNING, logger="urbannav_gtsam.lidar"):
        got = read_scan_file(path)
    np.testing.assert_array_equal(got, kept())
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "dropped 2 of 20" in warnings[0] and str(path) in warnings[0]


def test_float32_overflow_is_dropped_not_inf(tmp_path: Path) -> None:
    path = write_pcd(tmp_path / "s.pcd", PTS, "ascii")
    text = path.read_text().splitlines()
    text[11] = "1e300 1 2 0 0"  # finite in float64, inf in float32
    path.write_text("\n".join(text) + "\n")
    got = read_scan_file(path)
    assert len(got) == len(PTS) - 1 and np.isfinite(got).all()


def test_empty_cloud_and_no_count_line(tmp_path: Path) -> None:
    p = tmp_path / "empty.pcd"
    p.write_text("FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 0\nHEIGHT 1\nPOINTS 0\nDATA binary\n")
    assert read_scan_file(p).shape == (0, 3)  # a valid 0-point cloud; COUNT defaults to 1 (PCL)


# ------------------------------------------------------------------------------ errors


def raises(path: Path, *words: str, line: int | None = None) -> str:
    with pytest.raises(ScanFileError) as exc:
        read_scan_file(path)
    msg = str(exc.value)
    prefix = f"{path}:{line}:" if line else f"{path}:"
    assert msg.startswith(prefix), msg
    for w in words:
        assert w in msg, msg
    return msg


def test_truncated_binary(tmp_path: Path) -> None:
    pcd = write_pcd(tmp_path / "t.pcd", PTS)
    pcd.write_bytes(pcd.read_bytes()[:-30])
    raises(pcd, "truncated", "20 points", "2 points missing")
    ply = write_ply(tmp_path / "t.ply", PTS, faces=False)
    ply.write_bytes(ply.read_bytes()[:-5])
    raises(ply, "truncated", "1 points missing")


def test_header_lies_about_the_count(tmp_path: Path) -> None:
    raises(
        write_pcd(tmp_path / "a.pcd", PTS, "binary", points=19), "POINTS 19 != WIDTH 20", line=10
    )
    p = tmp_path / "b.pcd"
    p.write_bytes(
        write_pcd(p, PTS)
        .read_bytes()
        .replace(b"WIDTH 20", b"WIDTH 25")
        .replace(b"POINTS 20", b"POINTS 25")
    )
    raises(p, "truncated", "25 points")
    p.write_bytes(
        write_pcd(p, PTS)
        .read_bytes()
        .replace(b"WIDTH 20", b"WIDTH 15")
        .replace(b"POINTS 20", b"POINTS 15")
    )
    raises(p, "after the 15 points")
    a = tmp_path / "c.pcd"
    a.write_bytes(
        write_pcd(a, PTS, "ascii")
        .read_bytes()
        .replace(b"WIDTH 20", b"WIDTH 30")
        .replace(b"POINTS 20", b"POINTS 30")
    )
    raises(a, "only 20 of the 30 points")
    raises(
        write_ply(tmp_path / "d.ply", PTS, "ascii", faces=False, count=10),
        "more data lines than the 10",
        line=21,
    )
    raises(
        write_ply(tmp_path / "e.ply", PTS, "binary_little_endian", faces=False, count=30),
        "truncated",
    )


def test_huge_declared_count_is_refused_before_allocating(tmp_path: Path) -> None:
    p = tmp_path / "huge.pcd"
    p.write_text(
        "FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 4000000000\nHEIGHT 1\nPOINTS 4000000000\nDATA binary\n"
    )
    raises(p, "WIDTH", "not an integer in [0, 50000000]", line=4)
    q = tmp_path / "huge.ply"
    q.write_text(
        "ply\nformat binary_little_endian 1.0\nelement vertex 999999999999\nproperty float x\nend_header\n"
    )
    raises(q, "not an integer", line=3)
    wide = tmp_path / "wide.pcd"  # 4000 fields x 8 bytes x COUNT 10000: a 320 MB record
    f = 4003
    wide.write_text(
        f"FIELDS x y z {' '.join(f'f{k}' for k in range(f - 3))}\nSIZE {' 8' * f}\nTYPE {' F' * f}\n"
        f"COUNT 1 1 1{' 10000' * (f - 3)}\nWIDTH 1\nHEIGHT 1\nPOINTS 1\nDATA binary\n"
    )
    raises(wide, "points of more than 1048576 bytes", line=4)


def test_non_ascii_comments_are_accepted(tmp_path: Path) -> None:
    p = tmp_path / "c.pcd"
    p.write_bytes(
        "# écrit à la main\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 1\nHEIGHT 1\nPOINTS 1\n"
        "DATA ascii\n1 2 3\n".encode()
    )
    np.testing.assert_array_equal(read_scan_file(p), [[1, 2, 3]])
    q = tmp_path / "c.ply"
    q.write_bytes(
        "ply\nformat ascii 1.0\ncomment José\nelement vertex 1\nproperty float x\nproperty float y\n"
        "property float z\nend_header\n1 2 3\n".encode()
    )
    np.testing.assert_array_equal(read_scan_file(q), [[1, 2, 3]])


def test_garbage_header(tmp_path: Path) -> None:
    g = bytes(RNG.integers(0, 256, 500, dtype=np.uint8))
    (tmp_path / "g.pcd").write_bytes(b"hello world\n" + g)
    raises(tmp_path / "g.pcd", "unknown PCD header keyword 'hello'", line=1)
    (tmp_path / "g.ply").write_bytes(
        b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nbogus\n"
    )
    raises(tmp_path / "g.ply", "invalid or misplaced", line=5)
    (tmp_path / "h.ply").write_bytes(g)
    raises(tmp_path / "h.ply")
    (tmp_path / "n.pcd").write_bytes(b"FIELDS x y z\nSIZE 4 4\xff\n")
    raises(tmp_path / "n.pcd", "non-ASCII", line=2)
    (tmp_path / "m.pcd").write_bytes(
        b"FIELDS x y\nSIZE 4 4\nTYPE F F\nWIDTH 1\nHEIGHT 1\nPOINTS 1\nDATA binary\n"
    )
    raises(tmp_path / "m.pcd", "must hold x, y and z", line=1)
    (tmp_path / "s.pcd").write_bytes(
        b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F\nWIDTH 1\nHEIGHT 1\nPOINTS 1\nDATA binary\n"
    )
    raises(tmp_path / "s.pcd", "TYPE has 2 values, expected 3", line=3)
    (tmp_path / "d.pcd").write_bytes(
        b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 1\nHEIGHT 1\nPOINTS 1\nDATA binary\n"[:-12]
    )
    raises(tmp_path / "d.pcd", "ends inside the header")
    (tmp_path / "v.ply").write_bytes(
        b"ply\nformat ascii 1.0\nelement vertex 1\nproperty int x\nproperty float y\n"
        b"property float z\nend_header\n1 2 3\n"
    )
    raises(tmp_path / "v.ply", "float/double x, y, z")


def test_non_numeric_ascii_value_names_the_line(tmp_path: Path) -> None:
    p = write_pcd(tmp_path / "a.pcd", PTS, "ascii")
    lines = p.read_text().splitlines()
    lines[16] = lines[16].replace(lines[16].split()[1], "abc")
    p.write_text("\n".join(lines) + "\n")
    raises(p, "non-numeric value 'abc'", line=17)
    q = write_ply(tmp_path / "a.ply", PTS, "ascii")
    lines = q.read_text().splitlines()
    lines[14] = lines[14] + " 9"
    q.write_text("\n".join(lines) + "\n")
    raises(q, "6 values, expected 5", line=15)


@pytest.mark.parametrize("name", ["e.pcd", "e.ply", "e.bin"])
def test_empty_file(tmp_path: Path, name: str) -> None:
    (tmp_path / name).write_bytes(b"")
    raises(tmp_path / name, "empty file")


def test_wrong_bin_size(tmp_path: Path) -> None:
    p = write_bin(tmp_path / "k.bin", PTS)
    p.write_bytes(p.read_bytes()[:-3])
    raises(p, f"size {20 * 16 - 3} bytes is not a multiple of 16")


def test_binary_compressed_is_refused(tmp_path: Path) -> None:
    p = tmp_path / "c.pcd"
    p.write_bytes(write_pcd(p, PTS).read_bytes().replace(b"DATA binary", b"DATA binary_compressed"))
    raises(p, "binary_compressed is not supported", line=11)


def test_missing_file_and_unknown_suffix(tmp_path: Path) -> None:
    raises(tmp_path / "nope.pcd", "cannot read")
    (tmp_path / "x.las").write_bytes(b"LASF")
    raises(tmp_path / "x.las", "unknown scan file type '.las'")


# ------------------------------------------------------------------------------ ROS bags

T0_UNIX = 1556426012.25  # 2019-04-28 04:33:32.25 UTC


def _typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS1_NOETIC)


def make_cloud(
    ts,
    pts: np.ndarray,
    stamp: float,
    *,
    f64: bool = False,
    big: bool = False,
    pad_row: int = 0,
    fields: str = "xyz",
):
    """A PointCloud2 (height 2 if the point count is even) with an intensity field between y and z."""
    T = ts.types
    e, f = (">" if big else "<"), ("f8" if f64 else "f4")
    dt = np.dtype(
        {
            "names": ["x", "y", "i", "z"],
            "formats": [e + f, e + f, e + "f4", e + f],
            "offsets": [0, 8, 16, 20] if f64 else [0, 4, 8, 12],
            "itemsize": 32 if f64 else 20,
        }
    )
    h = 2 if len(pts) % 2 == 0 else 1
    w = len(pts) // h
    rec = np.zeros(len(pts), dt)
    rec["x"], rec["y"], rec["z"], rec["i"] = *pts.T, 1.0
    rows = [rec[r * w : (r + 1) * w].tobytes() + b"\0" * pad_row for r in range(h)]
    kind = (
        T["sensor_msgs/msg/PointField"].FLOAT64 if f64 else T["sensor_msgs/msg/PointField"].FLOAT32
    )
    pf = [
        T["sensor_msgs/msg/PointField"](
            name=n, offset=dt.fields[n][1], datatype=kind if n != "i" else 7, count=1
        )
        for n in ("x", "y", "i", "z")
        if n in fields or n == "i"
    ]
    sec = int(stamp)
    time = T["builtin_interfaces/msg/Time"](sec=sec, nanosec=round((stamp - sec) * 1e9))
    seq = {"seq": 0} if "seq" in T["std_msgs/msg/Header"].__dataclass_fields__ else {}  # ROS1 only
    header = T["std_msgs/msg/Header"](**seq, stamp=time, frame_id="velodyne")
    return T["sensor_msgs/msg/PointCloud2"](
        header=header,
        height=h,
        width=w,
        fields=pf,
        is_bigendian=big,
        point_step=dt.itemsize,
        row_step=dt.itemsize * w + pad_row,
        data=np.frombuffer(b"".join(rows), np.uint8),
        is_dense=False,
    )


def write_bag(path: Path, clouds: dict[str, list], strings: bool = True) -> Path:
    """A ROS1 bag of ``clouds`` (topic -> messages 0.1 s apart from T0_UNIX), a /status string first."""
    t0_ns = int(T0_UNIX * 1e9)
    topics = {
        t: [(t0_ns + k * 100_000_000, m) for k, m in enumerate(ms)] for t, ms in clouds.items()
    }
    return write_ros1_bag(path, topics, _typestore(), status_ns=t0_ns if strings else None)


def test_ros1_bag_round_trip(tmp_path: Path) -> None:
    ts = _typestore()
    bag = write_bag(
        tmp_path / "drive.bag",
        {
            "/velodyne_points": [
                make_cloud(ts, PTS, T0_UNIX),
                make_cloud(ts, pts_with_nan(), T0_UNIX + 0.1),
            ]
        },
    )
    src = open_scan_source(bag)
    assert isinstance(src, BagScans) and isinstance(src, ScanSource) and len(src) == 2
    scans = list(src)
    assert len(scans) == 2 and all(isinstance(s, LidarScan) for s in scans)
    np.testing.assert_array_equal(scans[0].points, PTS)
    np.testing.assert_array_equal(scans[1].points, kept())
    for s, t in zip(scans, (T0_UNIX, T0_UNIX + 0.1), strict=True):
        g = unix_to_gps(t)
        assert s.week == g.week and s.tow == pytest.approx(g.tow, abs=1e-6)
    assert len(list(read_bag_scans(bag, "/velodyne_points"))) == 2


def test_ros2_bag_round_trip(tmp_path: Path) -> None:
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    folder = tmp_path / "ros2bag"
    with Writer(folder, version=8) as w:
        c = w.add_connection("/points", "sensor_msgs/msg/PointCloud2", typestore=ts)
        for k in range(2):
            msg = make_cloud(ts, PTS + k, T0_UNIX + k)
            w.write(
                c, int((T0_UNIX + k) * 1e9), ts.serialize_cdr(msg, "sensor_msgs/msg/PointCloud2")
            )
    src = open_scan_source(folder)
    assert isinstance(src, BagScans)
    scans = list(src)
    assert [s.tow for s in scans] == pytest.approx([unix_to_gps(T0_UNIX + k).tow for k in range(2)])
    np.testing.assert_array_equal(scans[1].points, PTS + 1)


def test_cloud_layouts_float64_big_endian_row_padding() -> None:
    ts = _typestore()
    for f64, big, pad in ((False, False, 0), (True, False, 0), (False, True, 3), (True, True, 8)):
        np.testing.assert_array_equal(
            cloud_xyz(make_cloud(ts, PTS, T0_UNIX, f64=f64, big=big, pad_row=pad)), PTS
        )


def test_bag_errors(tmp_path: Path) -> None:
    ts = _typestore()
    no_clouds = write_bag(tmp_path / "strings.bag", {})
    with pytest.raises(ScanFileError, match=r"no.*PointCloud2|0 sensor_msgs") as exc:
        open_scan_source(no_clouds)
    assert str(exc.value).startswith(str(no_clouds)) and "/status (std_msgs/msg/String)" in str(
        exc.value
    )
    bag = write_bag(tmp_path / "a.bag", {"/velodyne_points": [make_cloud(ts, PTS, T0_UNIX)]})
    with pytest.raises(ScanFileError) as exc:
        read_bag_scans(bag, "/points_raw")
    msg = str(exc.value)
    assert (
        msg.startswith(str(bag))
        and "'/points_raw'" in msg
        and "/velodyne_points (sensor_msgs/msg/PointCloud2)" in msg
    )
    with pytest.raises(ScanFileError, match="not a PointCloud2 topic"):
        read_bag_scans(bag, "/status")
    two = write_bag(
        tmp_path / "two.bag",
        {"/a": [make_cloud(ts, PTS, T0_UNIX)], "/b": [make_cloud(ts, PTS, T0_UNIX)]},
    )
    with pytest.raises(ScanFileError, match="2 sensor_msgs/msg/PointCloud2 topics, pass topic="):
        read_bag_scans(two)
    assert len(list(read_bag_scans(two, "/b"))) == 1
    nox = write_bag(tmp_path / "nox.bag", {"/p": [make_cloud(ts, PTS, T0_UNIX, fields="yz")]})
    with pytest.raises(ScanFileError, match=r"nox.bag: /p message 0: no x field"):
        list(read_bag_scans(nox))
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"#ROSBAG V2.0\n" + bytes(RNG.integers(0, 256, 300, dtype=np.uint8)))
    with pytest.raises(ScanFileError, match="cannot read the bag") as exc:
        read_bag_scans(junk)
    assert str(exc.value).startswith(str(junk))


def test_bag_skips_bad_and_out_of_order_messages(tmp_path: Path, caplog) -> None:
    ts = _typestore()
    bad = make_cloud(ts, PTS, T0_UNIX + 0.1)
    bad.data = bad.data[:-7]  # truncated point data
    msgs = [
        make_cloud(ts, PTS, T0_UNIX),
        bad,
        make_cloud(ts, PTS, T0_UNIX - 5),
        make_cloud(ts, PTS, T0_UNIX + 0.2),
    ]
    src = BagScans(write_bag(tmp_path / "b.bag", {"/p": msgs}))
    with caplog.at_level(logging.WARNING, logger="urbannav_gtsam.lidar"):
        scans = list(src)
    assert len(scans) == 2 and src.skipped == 2
    assert any(
        "message 1 skipped" in r.getMessage() and "truncated" in r.getMessage()
        for r in caplog.records
    )


# ------------------------------------------------------------------------------ scan folders


def make_folder(folder: Path, n: int = 4, times: str | None = None) -> Path:
    folder.mkdir()
    writers = [
        lambda p, x: write_pcd(p, x, "binary"),
        lambda p, x: write_ply(p, x, "ascii"),
        write_bin,
    ]
    for k in range(n):
        writers[k % 3](folder / f"{k:06d}{('.pcd', '.ply', '.bin')[k % 3]}", PTS + k)
    (folder / "notes.md").write_text("not a scan")
    (folder / "times.txt").write_text(
        times
        if times is not None
        else "# week tow\n" + "".join(f"2051 {46700 + 0.1 * k:.1f}\n" for k in range(n))
    )
    return folder


def test_scan_folder(tmp_path: Path) -> None:
    src = open_scan_source(make_folder(tmp_path / "scans"))
    assert isinstance(src, ScanFolder) and len(src) == 4
    scans = list(src)
    assert [(s.week, s.tow) for s in scans] == [
        (2051, pytest.approx(46700 + 0.1 * k)) for k in range(4)
    ]
    for k, s in enumerate(scans):
        np.testing.assert_array_equal(s.points, PTS + k)
    assert src.skipped == 0


def test_scan_folder_unix_times(tmp_path: Path) -> None:
    folder = make_folder(tmp_path / "u", 2, f"{T0_UNIX}\n{T0_UNIX + 0.1}\n")
    tows = [s.tow for s in ScanFolder(folder)]
    assert tows == pytest.approx([unix_to_gps(T0_UNIX).tow, unix_to_gps(T0_UNIX + 0.1).tow])


def test_scan_folder_skips_a_corrupt_file(tmp_path: Path, caplog) -> None:
    folder = make_folder(tmp_path / "c", 5)
    (folder / "000001.ply").write_bytes(b"ply\nformat ascii 1.0\ngarbage\n")
    src = ScanFolder(folder)
    with caplog.at_level(logging.WARNING, logger="urbannav_gtsam.lidar"):
        scans = list(src)
    assert len(scans) == 4 and src.skipped == 1 and src.skipped_files[0][0].name == "000001.ply"
    assert [s.tow for s in scans] == pytest.approx([46700.0, 46700.2, 46700.3, 46700.4])
    assert any("000001.ply:3:" in r.getMessage() for r in caplog.records)


@pytest.mark.parametrize(
    ("times", "words", "line"),
    [
        ("2051 1.0\n2051 2.0\n2051 3.0\n", "3 times for 4 scan files", 3),
        ("2051 1.0\n2051 2.0\n2051 3.0\n2051 4.0\n2051 5.0\n", "5 times for 4 scan files", 5),
        ("2051 1.0\n2051 2.0\n2051 1.5\n2051 4.0\n", "is not after the previous line's", 3),
        ("2051 1.0\n\n2051 2.0\n2051 nan\n2051 4.0\n", "time of week 'nan'", 4),
        ("2051 1.0\n2051 2.0 7\n", "3 columns", 2),
        ("1.0\n2.0\nxyz\n4.0\n", "UNIX time 'xyz'", 3),
    ],
)
def test_scan_folder_bad_times(tmp_path: Path, times: str, words: str, line: int) -> None:
    folder = make_folder(tmp_path / "t", 4, times)
    with pytest.raises(ScanFileError) as exc:
        ScanFolder(folder)
    assert str(exc.value).startswith(f"{folder / 'times.txt'}:{line}:") and words in str(
        exc.value
    ), str(exc.value)


def test_open_scan_source_dispatch(tmp_path: Path) -> None:
    model = Vlp16Model(n_beams=2, azimuth_step_deg=90.0, range_noise_m=0.0)
    write_scans(
        tmp_path / "sim", np.array([2051]), np.array([10.0]), np.full((1, 2, 4), 5.0), model
    )
    sim = open_scan_source(tmp_path / "sim")
    assert (
        isinstance(sim, SimScanReader)
        and isinstance(sim, ScanSource)
        and len(next(iter(sim)).points) == 8
    )
    (tmp_path / "empty").mkdir()
    for bad in (tmp_path / "empty", tmp_path / "missing", write_bin(tmp_path / "x.bin", PTS)):
        with pytest.raises(ScanFileError, match="accepted: a simulator scan folder") as exc:
            open_scan_source(bad)
        assert (
            str(exc.value).startswith(str(bad))
            and "times.txt" in str(exc.value)
            and "metadata.yaml" in str(exc.value)
        )


# ------------------------------------------------------------------------------ real scans


@pytest.fixture(scope="module")
def real_scans() -> Path:
    path = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "lidar_scans"
    if not path.is_dir():
        pytest.skip(f"real LiDAR scans not found at {path}")
    return path


@pytest.mark.parametrize(
    "name",
    ["hdl32_pair/251370668.pcd", "hdl32_pair/251371071.pcd", "urbannav_frame/hk_street_hdl32.pcd"],
)
def test_real_pcd_files(real_scans: Path, name: str) -> None:
    path = real_scans / name
    if not path.is_file():
        pytest.skip(f"{path} not present")
    pts = read_scan_file(path)
    assert pts.dtype == np.float32 and pts.shape[1] == 3 and 50_000 < len(pts) < 200_000
    assert np.isfinite(pts).all()
    r = np.linalg.norm(pts, axis=1)
    assert 0.1 < np.median(r) < 100.0 and r.max() < 300.0  # HDL-32 ranges [m]

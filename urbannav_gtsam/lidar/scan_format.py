"""The packed VLP-16 scan folder: its sensor model, scan record, writer and validating reader.

A scan folder is what the simulator writes and what the replay reads (the default scenario's
``lidar/``); reading one needs numpy only (no Open3D, no simulator).

Frames and units:
  * Sensor frame: x forward, y left, z up. The sensor is level (roll = pitch = 0) and its x axis
    points at heading ``yaw_rad`` counter-clockwise from East: ``p_enu = Rz(yaw) @ p_sensor + pos``.
  * Scan grid ``(n_beams, n_az)``: beam ``b`` has elevation ``elevations_rad[b]`` (ascending,
    beam 0 is the lowest), column ``a`` has azimuth ``a * azimuth_step`` counter-clockwise from
    sensor x. Ranges [m] along the unit beam direction; 0.0 means no return.
  * Times: GPS week + seconds of week [s] (GPST).

Storage (one folder): ``sensor.json`` (model, units, file list) and chunk files
``scans_00000.npz``, ``scans_00001.npz``, ... in time order, each holding ``week`` (int32, n),
``tow`` (float64, n) [s] and ``ranges_2mm`` (uint16, (n, n_beams, n_az)) = range / 2 mm, 0 = no
return (so at most 131.07 m). Files are byte-identical for identical inputs and written atomically.
The format id stays ``urbannav_gtsam.sim.lidar/1`` (where it was born) so existing folders read.
"""

from __future__ import annotations

import io
import json
import math
import struct
import zipfile
import zlib
from collections.abc import Iterator
from dataclasses import asdict, dataclass, fields
from functools import cached_property
from pathlib import Path

import numpy as np

from urbannav_gtsam.atomic import atomic_write_bytes
from urbannav_gtsam.errors import UrbanNavError
from urbannav_gtsam.records import SECONDS_PER_WEEK

RANGE_UNIT_M = 0.002  # storage unit of ``ranges_2mm`` [m]
FORMAT = "urbannav_gtsam.sim.lidar/1"
SENSOR_FILE = "sensor.json"
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)
# What reading a corrupt .npz can raise (NotImplementedError is a RuntimeError).
_READ_ERRORS = (
    OSError,
    EOFError,
    ValueError,
    TypeError,
    KeyError,
    RuntimeError,
    zipfile.BadZipFile,
)
_READ_ERRORS += (zlib.error, struct.error)


@dataclass(frozen=True)
class Vlp16Model:
    """VLP-16 geometry and noise: angles [deg], ranges and noise sigma [m], scan rate [Hz]."""

    n_beams: int = 16
    elevation_min_deg: float = -15.0
    elevation_max_deg: float = 15.0
    azimuth_step_deg: float = 0.2
    max_range_m: float = 100.0
    min_range_m: float = 0.5
    range_noise_m: float = 0.03
    rate_hz: float = 10.0

    def __post_init__(self) -> None:
        ok = (
            self.n_beams >= 1
            and -90.0 <= self.elevation_min_deg <= self.elevation_max_deg <= 90.0
            and 0.0 < self.azimuth_step_deg <= 360.0
            and 0.0 < self.min_range_m < self.max_range_m < math.inf
            and 0.0 <= self.range_noise_m < math.inf
            and 0.0 < self.rate_hz < math.inf
        )
        if not ok:
            raise ValueError(f"invalid LiDAR model {self}")

    @property
    def n_az(self) -> int:
        """Number of azimuth columns, ``round(360 / azimuth_step_deg)``."""
        return round(360.0 / self.azimuth_step_deg)

    @cached_property
    def elevations_rad(self) -> np.ndarray:
        """(n_beams,) beam elevations [rad] above the sensor x-y plane, ascending (read-only)."""
        e = np.radians(np.linspace(self.elevation_min_deg, self.elevation_max_deg, self.n_beams))
        e.flags.writeable = False
        return e

    @cached_property
    def azimuths_rad(self) -> np.ndarray:
        """(n_az,) column azimuths [rad] in [0, 2 pi), counter-clockwise from sensor x (read-only)."""
        a = np.arange(self.n_az) * (2.0 * math.pi / self.n_az)
        a.flags.writeable = False
        return a

    @cached_property
    def directions(self) -> np.ndarray:
        """(n_beams, n_az, 3) unit beam directions in the SENSOR frame (read-only)."""
        e, a = self.elevations_rad[:, None], self.azimuths_rad[None, :]
        d = np.stack(
            np.broadcast_arrays(np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)), -1
        )
        d.flags.writeable = False
        return d

    def to_dict(self) -> dict[str, int | float]:
        """JSON-ready dict of the fields."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> Vlp16Model:
        """Inverse of :meth:`to_dict`; ValueError/TypeError on unknown, missing or mistyped fields."""
        if not isinstance(data, dict):
            raise TypeError(f"model must be a JSON object, not {type(data).__name__}")
        names = [f.name for f in fields(cls)]
        if set(data) != set(names):
            raise ValueError(f"model fields {sorted(data)} != expected {sorted(names)}")
        for name, value in data.items():
            numeric = isinstance(value, int if name == "n_beams" else (int, float))
            if not numeric or isinstance(value, bool):
                raise TypeError(f"model field {name!r} has invalid value {value!r}")
        return cls(**{k: v if k == "n_beams" else float(v) for k, v in data.items()})


@dataclass
class LidarScan:
    """One LiDAR scan: GPS ``week``, ``tow`` [s of week] and ``points`` (N,3) float32 [m] in the
    SENSOR frame (x forward, y left, z up; returns only)."""

    week: int
    tow: float
    points: np.ndarray


class ScanFileError(UrbanNavError):
    """A scan folder is missing or malformed; the message names the file (and scan index)."""


def ranges_to_points(ranges: np.ndarray, model: Vlp16Model) -> np.ndarray:
    """(M,3) float32 SENSOR-frame points [m] of the returns (ranges > 0) of one (n_beams, n_az) scan."""
    r = np.asarray(ranges)
    if r.shape != (model.n_beams, model.n_az):
        raise ValueError(f"ranges: shape {r.shape}, expected {(model.n_beams, model.n_az)}")
    ok = r > 0
    return (model.directions[ok] * r[ok, None]).astype(np.float32)


def _bad_time_index(week: np.ndarray, tow: np.ndarray) -> tuple[int, str] | None:
    """First (index, reason) where times are non-finite, outside [0, 604800) or not increasing."""
    bad = ~np.isfinite(tow) | (tow < 0.0) | (tow >= SECONDS_PER_WEEK)
    if bad.any():
        i = int(np.argmax(bad))
        return i, f"tow {tow[i]!r} is not finite or outside [0, {SECONDS_PER_WEEK:g}) s"
    dw, dt = np.diff(week.astype(np.int64)), np.diff(tow)
    bad = ~((dw > 0) | ((dw == 0) & (dt > 0)))
    if bad.any():
        i = int(np.argmax(bad)) + 1
        return i, f"time ({week[i]}, {tow[i]!r}) is not after the previous scan's"
    return None


def _npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """A compressed ``.npz`` with fixed zip metadata (reproducible bytes)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, arr in arrays.items():
            info = zipfile.ZipInfo(name + ".npy", date_time=_ZIP_DATE)
            info.compress_type, info.create_system, info.external_attr = (
                zipfile.ZIP_DEFLATED,
                3,
                0o644 << 16,
            )
            body = io.BytesIO()
            np.lib.format.write_array(body, np.ascontiguousarray(arr), allow_pickle=False)
            zf.writestr(info, body.getvalue())
    return buf.getvalue()


class ScanWriter:
    """Stream scans to ``folder`` in chunk files of ``scans_per_file``; ``close()`` writes ``sensor.json``.

    ``add(weeks, tows, ranges)`` takes GPS weeks, times of week [s] and ranges (n, n_beams, n_az)
    [m] (0 = no return); times must increase across calls. Chunks are written as they fill, so
    memory stays at one chunk. ``sensor.json``'s file list is authoritative (stale chunks from an
    earlier, longer write are left alone).
    """

    def __init__(self, folder: Path, model: Vlp16Model, scans_per_file: int = 100) -> None:
        if scans_per_file < 1:
            raise ValueError("scans_per_file must be >= 1")
        self.folder, self.model, self.scans_per_file = Path(folder), model, int(scans_per_file)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.paths: list[Path] = []
        self.n_scans = 0
        self._w: list[np.ndarray] = []
        self._t: list[np.ndarray] = []
        self._q: list[np.ndarray] = []
        self._last: tuple[int, float] | None = None

    def add(self, weeks: np.ndarray, tows: np.ndarray, ranges: np.ndarray) -> None:
        model = self.model
        w, t = np.asarray(weeks), np.asarray(tows, dtype=np.float64)
        r = np.asarray(ranges, dtype=np.float64)
        n = len(w)
        if w.shape != (n,) or w.dtype.kind not in "iu" or t.shape != (n,):
            raise ValueError("weeks/tows: must be (N,) integer / float arrays")
        if r.shape != (n, model.n_beams, model.n_az):
            raise ValueError(f"ranges: shape {r.shape}, expected {(n, model.n_beams, model.n_az)}")
        if self._last is not None and n:
            w_all, t_all = (
                np.concatenate([[self._last[0]], w]),
                np.concatenate([[self._last[1]], t]),
            )
        else:
            w_all, t_all = w, t
        if (bad := _bad_time_index(w_all, t_all)) is not None:
            raise ValueError(f"scan {self.n_scans + bad[0] - (len(w_all) - n)}: {bad[1]}")
        if not np.all(np.isfinite(r)) or (r < 0).any() or (r > 65535 * RANGE_UNIT_M).any():
            raise ValueError(f"ranges: must be finite in [0, {65535 * RANGE_UNIT_M:.2f}] m")
        q = np.where(r > 0, np.maximum(np.rint(r / RANGE_UNIT_M), 1), 0).astype(np.uint16)
        if n:
            self._last = (int(w[-1]), float(t[-1]))
        self._w.append(w.astype(np.int32))
        self._t.append(t)
        self._q.append(q)
        self.n_scans += n
        while sum(len(x) for x in self._w) >= self.scans_per_file:
            self._flush(self.scans_per_file)

    def _flush(self, count: int) -> None:
        w, t, q = (np.concatenate(x) for x in (self._w, self._t, self._q))
        arrays = {"week": w[:count], "tow": t[:count], "ranges_2mm": q[:count]}
        path = self.folder / f"scans_{len(self.paths):05d}.npz"
        atomic_write_bytes(path, _npz_bytes(arrays))
        self.paths.append(path)
        self._w, self._t, self._q = [w[count:]], [t[count:]], [q[count:]]

    def close(self) -> list[Path]:
        """Write the last chunk and ``sensor.json``; returns the chunk files, then ``sensor.json``."""
        rest = sum(len(x) for x in self._w)
        if rest:
            self._flush(rest)
        meta = {
            "format": FORMAT,
            "description": "Simulated VLP-16 scans. Chunk files in time order, each an .npz with "
            "week (int32, n), tow (float64, n) and ranges_2mm (uint16, (n, n_beams, n_az)); beam b "
            "has elevation linspace(min, max, n_beams)[b], column a azimuth a * step CCW from sensor x "
            "(x forward, y left, z up; level, x at the ENU yaw of the vehicle).",
            "model": self.model.to_dict(),
            "units": {
                "week": "GPS week",
                "tow": "GPS seconds of week [s]",
                "ranges_2mm": f"range [m] / {RANGE_UNIT_M} (0 = no return)",
            },
            "range_unit_m": RANGE_UNIT_M,
            "n_scans": self.n_scans,
            "files": [p.name for p in self.paths],
        }
        sensor = self.folder / SENSOR_FILE
        atomic_write_bytes(sensor, (json.dumps(meta, indent=2, sort_keys=True) + "\n").encode())
        return [*self.paths, sensor]


def write_scans(
    folder: Path,
    weeks: np.ndarray,
    tows: np.ndarray,
    ranges: np.ndarray,
    model: Vlp16Model,
    scans_per_file: int = 100,
) -> list[Path]:
    """Store N scans at once (see :class:`ScanWriter`); returns the chunk files, then ``sensor.json``."""
    writer = ScanWriter(folder, model, scans_per_file)
    writer.add(weeks, tows, ranges)
    return writer.close()


def _npy_header(zf: zipfile.ZipFile, member: str) -> tuple[tuple[int, ...], np.dtype]:
    """(shape, dtype) of a ``.npy`` zip member; ValueError unless C order and the size matches."""
    info = zf.getinfo(member)
    with zf.open(info) as fh:
        version = np.lib.format.read_magic(fh)
        if version not in ((1, 0), (2, 0)):
            raise ValueError(f"{member}: unsupported .npy version {version}")
        read = (
            np.lib.format.read_array_header_1_0
            if version == (1, 0)
            else np.lib.format.read_array_header_2_0
        )
        shape, fortran, dtype = read(fh)
        if fortran or math.prod(shape) * dtype.itemsize != info.file_size - fh.tell():
            raise ValueError(f"{member}: header does not match the stored data size")
    return shape, dtype


class SimScanReader:
    """Reads a :func:`write_scans` folder, validating everything (:class:`ScanFileError`).

    Opening reads ``sensor.json`` and the small ``week``/``tow`` arrays of every chunk (times are
    checked there); ``ranges_2mm`` is loaded lazily, at most one chunk at a time.
    """

    def __init__(self, folder: Path) -> None:
        self.folder = Path(folder)
        path = self.folder / SENSOR_FILE
        try:
            meta = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ScanFileError(f"{path}: cannot read scan description ({exc})") from exc
        if not isinstance(meta, dict):
            raise ScanFileError(f"{path}: not a scan description (JSON {type(meta).__name__})")
        keys = ("format", "model", "range_unit_m", "n_scans", "files")
        if missing := [k for k in keys if k not in meta]:
            raise ScanFileError(f"{path}: not a scan description (missing keys {missing})")
        if meta["format"] != FORMAT or meta["range_unit_m"] != RANGE_UNIT_M:
            raise ScanFileError(
                f"{path}: unsupported format/unit {meta['format']!r}/{meta['range_unit_m']!r}"
            )
        try:
            self.model = Vlp16Model.from_dict(meta["model"])
        except (TypeError, ValueError) as exc:
            raise ScanFileError(f"{path}: bad model ({exc})") from exc
        files = meta["files"]
        if not isinstance(files, list) or not all(
            isinstance(f, str) and Path(f).name == f for f in files
        ):
            raise ScanFileError(f"{path}: 'files' must be a list of plain file names")
        self._files = [self.folder / f for f in files]
        counts, weeks, tows = [], [], []
        for k in range(len(files)):
            a = self._load(k, ("week", "tow"))
            counts.append(len(a["week"]))
            weeks.append(a["week"])
            tows.append(a["tow"])
        if sum(counts) != meta["n_scans"]:
            raise ScanFileError(
                f"{path}: n_scans {meta['n_scans']!r} but the chunks hold {sum(counts)}"
            )
        self._starts = np.concatenate([[0], np.cumsum(counts)]).astype(int)
        self._week = np.concatenate(weeks) if weeks else np.zeros(0, np.int32)
        self._tow = np.concatenate(tows) if tows else np.zeros(0)
        if (bad := _bad_time_index(self._week, self._tow)) is not None:
            k = int(np.searchsorted(self._starts, bad[0], side="right")) - 1
            raise ScanFileError(
                f"{self._files[k]}: scan {bad[0] - self._starts[k]} (overall {bad[0]}): {bad[1]}"
            )
        self._cache: tuple[int, np.ndarray] | None = None

    def _load(self, k: int, names: tuple[str, ...], n: int | None = None) -> dict[str, np.ndarray]:
        """Arrays ``names`` of chunk ``k`` holding ``n`` scans (None: from ``week``), validated.

        Each ``.npy`` header is checked (dtype, shape, size) before its data is read, so a
        corrupt or hostile file cannot make us allocate or unpickle anything.
        """
        path, m = self._files[k], self.model
        tails = {
            "week": (np.int32, ()),
            "tow": (np.float64, ()),
            "ranges_2mm": (np.uint16, (m.n_beams, m.n_az)),
        }
        try:
            npz = np.load(path, allow_pickle=False)
            if not isinstance(npz, np.lib.npyio.NpzFile):
                raise TypeError("not an .npz archive")
            with npz:
                arrays = {}
                for name in names:
                    if name + ".npy" not in npz.zip.namelist():
                        raise KeyError(f"missing array {name!r}")
                    shape, dtype = _npy_header(npz.zip, name + ".npy")
                    n = shape[0] if n is None and len(shape) == 1 else n
                    want = (np.dtype(tails[name][0]), (n, *tails[name][1]))
                    if (dtype, shape) != want or not n:
                        raise ValueError(
                            f"array {name!r} is {dtype}{shape}, expected {want[0]}{want[1]}"
                        )
                    arrays[name] = npz[name]
        except _READ_ERRORS as exc:
            raise ScanFileError(f"{path}: bad scan chunk ({exc})") from exc
        return arrays

    def __len__(self) -> int:
        return len(self._week)

    @property
    def times(self) -> list[tuple[int, float]]:
        """(GPS week, seconds of week [s]) of every scan, in time order."""
        return [(int(w), float(t)) for w, t in zip(self._week, self._tow, strict=True)]

    def _chunk(self, k: int) -> np.ndarray:
        if self._cache is None or self._cache[0] != k:
            n = int(self._starts[k + 1] - self._starts[k])
            self._cache = None  # release the previous chunk before loading the next
            self._cache = (k, self._load(k, ("ranges_2mm",), n)["ranges_2mm"])
        return self._cache[1]

    def ranges(self, i: int) -> np.ndarray:
        """(n_beams, n_az) float32 ranges [m] of scan ``i`` (0.0 = no return)."""
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"scan index {i} out of range for {n} scans")
        i %= n
        k = int(np.searchsorted(self._starts, i, side="right")) - 1
        return self._chunk(k)[i - self._starts[k]].astype(np.float32) * np.float32(RANGE_UNIT_M)

    def __iter__(self) -> Iterator[LidarScan]:
        """:class:`LidarScan` records (sensor-frame points) in time order."""
        for i in range(len(self)):
            pts = ranges_to_points(self.ranges(i), self.model)
            yield LidarScan(int(self._week[i]), float(self._tow[i]), pts)

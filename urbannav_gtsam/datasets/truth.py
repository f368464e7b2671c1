"""Ground-truth readers: UrbanNav-style LLH CSV and TUM trajectories, plus time interpolation.

Formats (detected from the content; ``fmt`` forces one):

* **LLH CSV** ``week,tow,lat_deg,lon_deg,h_m[,region]``: GPS week, GPS seconds of week [s],
  geodetic latitude/longitude [deg] (WGS84), ellipsoidal height [m], and an optional text region
  label. Comma- or whitespace-separated; one header line and ``#`` / ``%`` comments are tolerated.
* **TUM** ``t x y z qx qy qz qw``: ``t`` is UNIX time [s] (UTC), ``x y z`` a position [m] in a
  local frame whose ECEF origin must be given (``origin_ecef_m``). The local frame is rotated into
  ENU by ``yaw_to_enu_rad`` about the up axis (counter-clockwise positive: ENU = Rz(yaw) @ local),
  and the time is converted as::

      gps_seconds = unix - 315964800 + leap_s + time_offset_s      (leap_s = 18 since 2017)
      week        = floor(gps_seconds / 604800)
      tow         = gps_seconds - week * 604800

  i.e. ``TOW = unix - 315964800 - week*604800 + 18 + time_offset_s``; ``time_offset_s`` is any
  extra alignment offset (UrbanNav TST TUM truth: about -2.75 s). Orientation is ignored.

Rows with a wrong number of columns or with empty, non-numeric or non-finite numeric fields
(UrbanNav's own CSVs have a few) are skipped with ONE warning that counts them and names the
file and the first bad line; a file where they are the majority (or where nothing is left) is
refused with :class:`TruthError`. Other malformed content (a time of week or a latitude out of
range, a non-integer week) raises :class:`TruthError` naming the file and line number.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from urbannav_gtsam.errors import UrbanNavError
from urbannav_gtsam.geodesy import LocalFrame, lla_to_ecef
from urbannav_gtsam.records import SECONDS_PER_WEEK, GpsTime, Truth

UNIX_TO_GPS_EPOCH_S = 315964800.0  # UNIX time of the GPS epoch 1980-01-06 00:00:00 UTC [s]
GPS_UTC_LEAP_S = 18.0  # GPS - UTC since 2017-01-01 [s]


def gps_to_unix_s(t) -> float:
    """UNIX time [s] (UTC-based) of a :class:`~urbannav_gtsam.records.GpsTime` (``GPS_UTC_LEAP_S``
    leap seconds: right from 2017 on)."""
    return t.week * 604800.0 + t.tow + UNIX_TO_GPS_EPOCH_S - GPS_UTC_LEAP_S


_COMMENT_PREFIXES = ("#", "%", "//")
log = logging.getLogger("urbannav_gtsam.datasets")


MAX_GPS_WEEK = 10000  # GPS week 10000 is in the year 2171


class TruthError(UrbanNavError):
    """A truth file is empty or has a malformed line (message names file and line)."""


def _split(line: str) -> list[str]:
    return [t.strip() for t in line.split(",")] if "," in line else line.split()


def _data_lines(path: Path) -> list[tuple[int, list[str]]]:
    """(line number, tokens) of the non-empty, non-comment lines; drops one leading header."""
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise TruthError(f"{path}: cannot read truth file ({exc})") from exc
    rows: list[tuple[int, list[str]]] = []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith(_COMMENT_PREFIXES):
            continue
        tokens = _split(line)
        if not rows and tokens[0] and not _is_number(tokens[0]):
            rows.append((-lineno, tokens))  # candidate header, marked by a negative line number
            continue
        rows.append((lineno, tokens))
    if rows and rows[0][0] < 0:
        rows = rows[1:]
    if not rows:
        raise TruthError(f"{path}: truth file has no data rows")
    return rows


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _floats(path: Path, lineno: int, tokens: Sequence[str]) -> list[float]:
    values: list[float] = []
    for tok in tokens:
        try:
            v = float(tok)
        except ValueError:
            raise TruthError(f"{path}:{lineno}: non-numeric value {tok!r}") from None
        if not math.isfinite(v):
            raise TruthError(f"{path}:{lineno}: non-finite value {tok!r}")
        values.append(v)
    return values


def _row_problem(tokens: Sequence[str], ncol: int, n_numeric: int) -> str | None:
    """Why a row is unusable (wrong column count, empty/non-numeric/non-finite field), or None."""
    if len(tokens) != ncol:
        return f"{len(tokens)} columns, expected {ncol}"
    for tok in tokens[:n_numeric]:
        if not tok:
            return "empty field"
        try:
            v = float(tok)
        except ValueError:
            return f"non-numeric value {tok!r}"
        if not math.isfinite(v):
            return f"non-finite value {tok!r}"
    return None


def read_truth_rows(path: Path, fmt: str | None = None) -> tuple[str, list[tuple[int, list[str]]]]:
    """(format, usable rows in file order as (line number, tokens)) of a truth file.

    ``fmt``: "llh", "tum" or None (detect from the most common column count: 5-6 -> LLH,
    8 -> TUM). Unusable rows are skipped with one warning (module docstring); TruthError when
    they are the majority, or the file has no usable row.
    """
    path = Path(path)
    if not path.is_file():
        raise TruthError(f"{path}: truth file does not exist")
    rows = _data_lines(path)
    ncol = Counter(len(tok) for _, tok in rows).most_common(1)[0][0]
    if fmt is None:
        if ncol in (5, 6):
            fmt = "llh"
        elif ncol == 8:
            fmt = "tum"
        else:
            first = next(ln for ln, tok in rows if len(tok) == ncol)
            raise TruthError(
                f"{path}:{first}: {ncol} columns; expected 5-6 (week,tow,lat_deg,lon_deg,h_m"
                "[,region]) or 8 (TUM: t x y z qx qy qz qw)"
            )
    if fmt not in ("llh", "tum"):
        raise TruthError(f"{path}: unknown truth format {fmt!r} (expected 'llh' or 'tum')")
    if fmt == "tum":
        ncol = 8
    elif ncol not in (5, 6):
        ncol = 5
    n_numeric = 5 if fmt == "llh" else 8
    good, bad = [], []
    for lineno, tokens in rows:
        problem = _row_problem(tokens, ncol, n_numeric)
        if problem is None:
            good.append((lineno, tokens))
        else:
            bad.append((lineno, problem))
    if bad:
        first_line, first_problem = bad[0]
        if 2 * len(bad) > len(rows) or not good:
            raise TruthError(
                f"{path}:{first_line}: {first_problem}; {len(bad)} of {len(rows)} rows are "
                "unusable (empty, non-numeric or wrong column count): not a truth file"
            )
        log.warning(
            "%s: skipped %d of %d rows with empty or non-numeric fields or a wrong column count "
            "(first at line %d: %s)",
            path,
            len(bad),
            len(rows),
            first_line,
            first_problem,
        )
    return fmt, good


def read_truth(
    path: Path,
    *,
    fmt: str | None = None,
    origin_ecef_m: np.ndarray | None = None,
    yaw_to_enu_rad: float = 0.0,
    time_offset_s: float = 0.0,
    leap_s: float = GPS_UTC_LEAP_S,
) -> Truth:
    """Read a truth trajectory (LLH CSV or TUM, see the module docstring) into ECEF [m].

    ``fmt``: ``"llh"``, ``"tum"`` or None (detect: 5-6 columns -> LLH, 8 columns -> TUM).
    ``origin_ecef_m`` (ECEF [m]), ``yaw_to_enu_rad`` [rad], ``time_offset_s`` [s] and ``leap_s``
    [s] apply to TUM only. Rows are returned sorted by time.
    """
    path = Path(path)
    fmt, rows = read_truth_rows(path, fmt)
    return truth_from_rows(
        path,
        fmt,
        rows,
        origin_ecef_m=origin_ecef_m,
        yaw_to_enu_rad=yaw_to_enu_rad,
        time_offset_s=time_offset_s,
        leap_s=leap_s,
    )


def truth_from_rows(
    path: Path,
    fmt: str,
    rows: list[tuple[int, list[str]]],
    *,
    origin_ecef_m: np.ndarray | None = None,
    yaw_to_enu_rad: float = 0.0,
    time_offset_s: float = 0.0,
    leap_s: float = GPS_UTC_LEAP_S,
) -> Truth:
    """The :class:`Truth` of rows from :func:`read_truth_rows` (options: :func:`read_truth`)."""
    if fmt == "llh":
        return _read_llh(path, rows)
    if fmt == "tum":
        if origin_ecef_m is None:
            raise TruthError(
                f"{path}: TUM truth needs origin_ecef_m (ECEF origin of its local frame)"
            )
        return _read_tum(
            path, rows, np.asarray(origin_ecef_m, float), yaw_to_enu_rad, time_offset_s, leap_s
        )
    raise TruthError(f"{path}: unknown truth format {fmt!r} (expected 'llh' or 'tum')")


def _read_llh(path: Path, rows: list[tuple[int, list[str]]]) -> Truth:
    ncol = len(rows[0][1])
    times: list[GpsTime] = []
    lla = np.empty((len(rows), 3))
    labels: list[str] = []
    for i, (lineno, tokens) in enumerate(rows):
        if len(tokens) != ncol:
            raise TruthError(f"{path}:{lineno}: {len(tokens)} columns, expected {ncol}")
        week, tow, lat, lon, h = _floats(path, lineno, tokens[:5])
        if week != int(week) or not 0 <= week <= MAX_GPS_WEEK:
            raise TruthError(
                f"{path}:{lineno}: GPS week {tokens[0]!r} is not an integer in [0, {MAX_GPS_WEEK}]"
            )
        if not 0.0 <= tow < SECONDS_PER_WEEK:
            raise TruthError(
                f"{path}:{lineno}: time of week {tokens[1]!r} is outside [0, 604800) s"
            )
        if not -1000.0 <= h <= 100000.0:
            raise TruthError(f"{path}:{lineno}: ellipsoidal height {tokens[4]!r} m is not physical")
        if not (-90.0 <= lat <= 90.0) or not (-180.0 <= lon <= 360.0):
            raise TruthError(
                f"{path}:{lineno}: latitude/longitude out of range ({lat}, {lon}) [deg]"
            )
        times.append(GpsTime(int(week), tow))
        lla[i] = (lat, lon, h)
        if ncol == 6:
            labels.append(tokens[5])
    pos = lla_to_ecef(np.radians(lla[:, 0]), np.radians(lla[:, 1]), lla[:, 2])
    region = np.asarray(labels, dtype=str) if ncol == 6 else None
    return _sorted_truth(times, pos, region, str(path))


def _read_tum(
    path: Path,
    rows: list[tuple[int, list[str]]],
    origin_ecef_m: np.ndarray,
    yaw_to_enu_rad: float,
    time_offset_s: float,
    leap_s: float,
) -> Truth:
    times: list[GpsTime] = []
    local = np.empty((len(rows), 3))
    for i, (lineno, tokens) in enumerate(rows):
        if len(tokens) != 8:
            raise TruthError(
                f"{path}:{lineno}: {len(tokens)} columns, expected 8 (t x y z qx qy qz qw)"
            )
        values = _floats(path, lineno, tokens)
        since_gps_epoch = values[0] - UNIX_TO_GPS_EPOCH_S  # still UTC-based, leap added below
        week = math.floor((since_gps_epoch + leap_s + time_offset_s) / SECONDS_PER_WEEK)
        tow = (since_gps_epoch - week * SECONDS_PER_WEEK) + leap_s + time_offset_s
        times.append(GpsTime(week, tow))
        local[i] = values[1:4]
    c, s = math.cos(yaw_to_enu_rad), math.sin(yaw_to_enu_rad)
    rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    enu = local @ rz.T
    pos = LocalFrame(origin_ecef_m).to_ecef(enu)
    return _sorted_truth(times, pos, None, str(path))


def _sorted_truth(
    times: list[GpsTime], pos: np.ndarray, region: np.ndarray | None, source: str
) -> Truth:
    order = sorted(range(len(times)), key=lambda k: times[k])
    if order != list(range(len(times))):
        times = [times[k] for k in order]
        pos = pos[order]
        region = region[order] if region is not None else None
    return Truth(times=times, pos_ecef_m=np.asarray(pos, float), region=region, source=source)


def times_to_seconds(times: Sequence[GpsTime], ref: GpsTime) -> np.ndarray:
    """Seconds [s] of each GPS time relative to ``ref`` (keeps sub-microsecond precision)."""
    return np.array([t - ref for t in times], dtype=float)


def truth_at(truth: Truth, times: Sequence[GpsTime], max_gap_s: float = 1.5) -> np.ndarray:
    """Truth ECEF positions [m], (N,3), linearly interpolated in time at ``times``.

    NaN rows where a time is outside the truth span or the bracketing truth samples are more than
    ``max_gap_s`` [s] apart.
    """
    out = np.full((len(times), 3), np.nan)
    if len(truth) == 0 or len(times) == 0:
        return out
    ref = truth.times[0]
    tt = times_to_seconds(truth.times, ref)
    tq = times_to_seconds(times, ref)
    pos = np.asarray(truth.pos_ecef_m, float)
    eps = 1e-9
    idx = np.searchsorted(tt, tq, side="left")
    for k, (t, i) in enumerate(zip(tq, idx)):
        if i < len(tt) and abs(tt[i] - t) <= eps:
            out[k] = pos[i]
        elif 0 < i < len(tt) and tt[i] - tt[i - 1] <= max_gap_s:
            w = (t - tt[i - 1]) / (tt[i] - tt[i - 1])
            out[k] = (1.0 - w) * pos[i - 1] + w * pos[i]
        elif i == 0 and abs(tt[0] - t) <= eps:
            out[k] = pos[0]
    return out

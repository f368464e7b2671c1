"""RINEX 2/3 observation + navigation reader built on pyrtklib (RTKLIB 2.4.3).

``read_rinex`` validates every file with a light pure-Python pre-scan (header, epoch records,
numeric fields, record completeness) before handing it to pyrtklib, because RTKLIB silently
skips or half-parses malformed input (and pyrtklib's array wrappers have no bounds checks).
It then reads all files with ``readrnx``, computes broadcast satellite states with ``satposs``
and returns one :class:`~urbannav_gtsam.records.GnssEpoch` per receiver epoch.

Conventions (see ``records.GnssEpoch``): times are the receiver's own GPST time tags (never
rounded); satellite position/velocity in ECEF at signal transmit time [m, m/s] without the
Sagnac rotation; satellite clock [s] includes the relativistic term, not the group delay;
``group_delay_m`` is the broadcast TGD/BGD scaled to the tracked signal [m], to be subtracted
from the pseudorange (as RTKLIB ``pntpos.c: prange()`` does).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from itertools import pairwise
from pathlib import Path

import numpy as np
import pyrtklib as rtk

from urbannav_gtsam.errors import UrbanNavError
from urbannav_gtsam.records import SPEED_OF_LIGHT, GnssEpoch, GpsTime

logger = logging.getLogger("urbannav_gtsam.gnss")

_SYS_LETTER = {
    rtk.SYS_GPS: "G",
    rtk.SYS_GLO: "R",
    rtk.SYS_GAL: "E",
    rtk.SYS_QZS: "J",
    rtk.SYS_CMP: "C",
    rtk.SYS_IRN: "I",
    rtk.SYS_SBS: "S",
}
_OBS_SYSTEMS = "GRECJSI"
#: RTKLIB rejects ephemerides with a larger variance (pntpos.c MAX_VAR_EPH) [m^2].
MAX_VAR_EPH_M2 = 300.0**2


class RinexError(UrbanNavError):
    """A RINEX file is missing, not RINEX, truncated or garbled.

    ``path`` is the offending file and ``line`` the 1-based line number where known.
    """

    def __init__(self, path: Path | str, reason: str, line: int | None = None) -> None:
        self.reason = reason
        where = f"{Path(path)}" + (f":{line}" if line is not None else "")
        super().__init__(f"{where}: {reason}", path=path, line=line)


@dataclass
class RinexData:
    """Result of :func:`read_rinex`.

    ``iono_params``: the 8 GPS Klobuchar coefficients (alpha0..3 [s, s/sc, s/sc^2, s/sc^3],
    beta0..3 [s, ...]) from the nav headers (zeros if none were broadcast).
    ``iono_params_bds``: the same for BeiDou (BDSA/BDSB), zeros if absent.
    """

    epochs: list[GnssEpoch]
    iono_params: np.ndarray
    obs_paths: list[Path]
    nav_paths: list[Path]
    iono_params_bds: np.ndarray = field(default_factory=lambda: np.zeros(8))


# ----------------------------------------------------------------------------------------------
# pre-scan (validation) helpers
# ----------------------------------------------------------------------------------------------


@dataclass
class _Header:
    version: float
    file_type: str  # 'O' observation, 'N'/'G'/'H'/... navigation
    system: str  # RINEX 3 satellite system letter (col 41), or 'G'/'R'/... for RINEX 2 nav
    end_line: int  # 0-based index of the END OF HEADER line
    obs_types: dict[str, int]  # RINEX 3: system -> number of obs types; RINEX 2: {'*': n}
    first_epoch: tuple | None = None  # (year, month, day, hour, minute, second) of the first / last
    last_epoch: tuple | None = None  # observation epoch (observation files; see _epoch_key)


#: Largest RINEX file read [bytes]. pyrtklib holds a whole file in memory and the replay keeps its
#: epochs: several times the file size at peak (measured by scripts/bench_reader_memory.py), so a
#: bigger file is refused from its size before it is opened. 24 h of a 1 Hz multi-GNSS receiver
#: is below it.
MAX_RINEX_FILE_BYTES = 128 * 1024**2
#: Longest line accepted [characters] (RINEX 3 observation lines of 40 types are 643).
MAX_LINE_CHARS = 4096


class _LineStream:
    """The lines of a text file, read one at a time (memory bounded by :data:`MAX_LINE_CHARS`).

    ``lineno`` is the 1-based number of the last line handed out; ``at_eof()`` peeks."""

    def __init__(self, path: Path, max_bytes: int) -> None:
        if not path.exists():
            raise RinexError(path, "file does not exist")
        if not path.is_file():
            raise RinexError(path, "not a regular file")
        size = path.stat().st_size
        if size > max_bytes:
            raise RinexError(
                path,
                f"file of {size / 2**20:.0f} MB is larger than the {max_bytes / 2**20:.0f} MB a "
                "replay reads: split it by time (e.g. gfzrnx or RTKLIB convbin/rnx2rtkp -ts/-te) "
                "or pass a larger max_file_bytes",
            )
        try:
            self._f = path.open("rb")
        except OSError as exc:
            raise RinexError(path, f"cannot read file: {exc}") from exc
        self.path = path
        self.lineno = 0
        self._next: str | None = None
        head = self._f.read(65536)
        if not head.strip() and size <= len(head):
            self.close()
            raise RinexError(path, "file is empty")
        if b"\x00" in head:
            self.close()
            raise RinexError(path, "binary content: not a RINEX text file (compressed?)")
        self._f.seek(0)

    def _read(self) -> str | None:
        raw = self._f.readline(MAX_LINE_CHARS + 2)
        if not raw:
            return None
        if not raw.endswith(b"\n") and len(raw) > MAX_LINE_CHARS:
            raise RinexError(
                self.path,
                f"line longer than {MAX_LINE_CHARS} characters: not a RINEX text file",
                self.lineno + 1 + (self._next is not None),
            )
        return raw.decode("latin-1").rstrip("\r\n")

    def next(self) -> str | None:
        """The next line (without its end of line), or None at the end of the file."""
        line, self._next = (self._next, None) if self._next is not None else (self._read(), None)
        if line is not None:
            self.lineno += 1
        return line

    def take(self, n: int) -> list[str]:
        """Up to ``n`` next lines (fewer at the end of the file)."""
        out = []
        for _ in range(n):
            line = self.next()
            if line is None:
                break
            out.append(line)
        return out

    def at_eof(self) -> bool:
        if self._next is None:
            self._next = self._read()
        return self._next is None

    def close(self) -> None:
        self._f.close()

    def __enter__(self) -> _LineStream:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _header_lines(stream: _LineStream) -> list[str]:
    """The header lines (through END OF HEADER, at most 5001), read from the stream."""
    lines: list[str] = []
    while len(lines) <= 5001:
        line = stream.next()
        if line is None:
            break
        lines.append(line)
        if line[60:].strip() == "END OF HEADER":
            break
    return lines


def _parse_header(path: Path, lines: list[str]) -> _Header:
    first = lines[0]
    label = first[60:].strip()
    if "CRINEX" in first[60:]:
        raise RinexError(path, "Hatanaka-compressed RINEX (CRINEX) is not supported", 1)
    if label != "RINEX VERSION / TYPE":
        raise RinexError(path, "not a RINEX file (first line lacks 'RINEX VERSION / TYPE')", 1)
    try:
        version = float(first[:9])
    except ValueError:
        raise RinexError(path, f"bad RINEX version field {first[:9]!r}", 1) from None
    if not 2.0 <= version < 4.0:
        raise RinexError(path, f"unsupported RINEX version {version}", 1)
    file_type = first[20:21].upper()
    system = first[40:41].upper() or "G"
    end_line = -1
    obs_types: dict[str, int] = {}
    for i, line in enumerate(lines[1:], start=1):
        lab = line[60:].strip()
        if lab == "END OF HEADER":
            end_line = i
            break
        if lab == "SYS / # / OBS TYPES":
            if line[0:1].strip():
                try:
                    obs_types[line[0].upper()] = int(line[3:6])
                except ValueError:
                    raise RinexError(path, "bad 'SYS / # / OBS TYPES' count", i + 1) from None
        elif lab == "# / TYPES OF OBSERV" and line[:6].strip():
            try:
                obs_types["*"] = int(line[:6])
            except ValueError:
                raise RinexError(path, "bad '# / TYPES OF OBSERV' count", i + 1) from None
        if i > 5000:
            break
    if end_line < 0:
        raise RinexError(path, "no 'END OF HEADER' line: not a complete RINEX header")
    if version < 3.0 and file_type != "O":
        system = {"N": "G", "G": "R", "H": "S", "L": "E", "J": "J", "E": "E"}.get(file_type, "?")
    return _Header(version, file_type, system, end_line, obs_types)


def _check_obs_line(path: Path, line: str, lineno: int, start: int, nfields: int) -> None:
    """Check the 16-column observation fields (F14.3 + LLI + SSI) of one line."""
    tail = line[start + 16 * nfields :]
    if tail.strip():
        raise RinexError(path, "observation line has more fields than the header announces", lineno)
    for k in range(nfields):
        a = start + 16 * k
        if a >= len(line):
            break
        value = line[a : a + 14]
        if value.strip():
            if len(value) < 14:
                raise RinexError(path, "truncated observation field (line cut short)", lineno)
            try:
                number = float(value)
            except ValueError:
                raise RinexError(
                    path, f"non-numeric observation field {value.strip()!r}", lineno
                ) from None
            if not math.isfinite(number):
                raise RinexError(path, f"non-finite observation field {value.strip()!r}", lineno)
        flags = line[a + 14 : a + 16]
        if flags.strip() and not flags.strip().isdigit():
            raise RinexError(path, f"bad LLI/SSI flags {flags!r}", lineno)


def _check_epoch_time(path: Path, fields: list[str], lineno: int) -> None:
    """Check the six time fields (y m d h m s) of an epoch/record line."""
    try:
        _, mo, d, h, mi = (int(f) for f in fields[:5])
        sec = float(fields[5])
    except (ValueError, IndexError):
        raise RinexError(path, "garbled epoch record (time fields not numeric)", lineno) from None
    if not (
        1 <= mo <= 12 and 1 <= d <= 31 and 0 <= h <= 24 and 0 <= mi <= 60 and 0.0 <= sec < 61.0
    ):
        raise RinexError(path, f"epoch time out of range: {' '.join(fields[:6])}", lineno)


def _truncated(path: Path, lineno: int, what: str, allow: bool) -> None:
    """Raise for a truncated final record, or (``allow``) log a warning naming file and line."""
    if not allow:
        raise RinexError(path, f"file truncated: {what}", lineno)
    logger.warning("%s, line %d: file truncated (%s): dropping the final epoch", path, lineno, what)


def _scan_obs_v3(path: Path, lines: _LineStream, hdr: _Header, allow_tail: bool) -> list[float]:
    """Validate RINEX 3 epochs, streamed; returns the seconds of day of a dropped truncated final epoch."""
    dropped: list[float] = []
    nepochs = 0
    while (line := lines.next()) is not None:
        if not line.strip():
            continue
        lineno = lines.lineno
        if not line.startswith(">"):
            raise RinexError(
                path, f"expected an epoch record starting with '>', got {line[:20]!r}", lineno
            )
        fields = line[1:].split()
        try:
            flag = int(line[31:32])
            nsat = int(line[32:35])
        except ValueError:
            raise RinexError(
                path, "garbled epoch record (flag / number of satellites)", lineno
            ) from None
        if flag <= 1 or flag == 6:
            _check_epoch_time(path, fields, lineno)
            _note_epoch(hdr, fields)
        body = lines.take(nsat)
        if len(body) < nsat:
            _truncated(
                path, lineno, f"epoch announces {nsat} records, {len(body)} follow", allow_tail
            )
            dropped.append(_sod(fields))
            break
        if flag <= 1 or flag == 6:
            for k, obs_line in enumerate(body):
                ln = lineno + 1 + k
                last = k == nsat - 1 and lines.at_eof()
                sys_ = obs_line[0:1].upper()
                if sys_ not in _OBS_SYSTEMS or not obs_line[1:3].strip().isdigit():
                    if last and allow_tail:
                        _truncated(path, ln, "last satellite record garbled", allow_tail)
                        dropped.append(_sod(fields))
                        break
                    raise RinexError(
                        path, f"expected a satellite record like 'G05', got {obs_line[:20]!r}", ln
                    )
                if sys_ not in hdr.obs_types:
                    raise RinexError(
                        path, f"system {sys_!r} has no 'SYS / # / OBS TYPES' in the header", ln
                    )
                try:
                    _check_obs_line(path, obs_line, ln, 3, hdr.obs_types[sys_])
                except RinexError:
                    if last and allow_tail:
                        _truncated(path, ln, "last line cut short", allow_tail)
                        dropped.append(_sod(fields))
                        break
                    raise
        nepochs += 1
    if nepochs == 0 and not dropped:
        raise RinexError(path, "no epoch records after the header")
    return dropped


def _epoch_key(fields: list[str]) -> tuple | None:
    """(year, month, day, hour, minute, second) of an epoch record's time fields, comparable
    (two-digit RINEX 2 years made four-digit), or None if garbled."""
    try:
        y, mo, d, h, mi = (int(f) for f in fields[:5])
        sec = float(fields[5])
    except (ValueError, IndexError):
        return None
    if y < 100:
        y += 2000 if y < 80 else 1900
    return (y, mo, d, h, mi, sec)


def _note_epoch(hdr: _Header, fields: list[str]) -> None:
    key = _epoch_key(fields)
    if key is not None:
        hdr.first_epoch = hdr.first_epoch or key
        hdr.last_epoch = key


def _sod(fields: list[str]) -> float:
    """Seconds of day of an epoch record's time fields (used to drop a truncated final epoch)."""
    try:
        return int(fields[3]) * 3600.0 + int(fields[4]) * 60.0 + float(fields[5])
    except (ValueError, IndexError):
        return math.nan


def _scan_obs_v2(path: Path, lines: _LineStream, hdr: _Header, allow_tail: bool) -> list[float]:
    """Validate RINEX 2 epochs (epoch line + satellite list continuation + 5 fields per line), streamed."""
    if "*" not in hdr.obs_types:
        raise RinexError(path, "no '# / TYPES OF OBSERV' header line")
    ntypes = hdr.obs_types["*"]
    lines_per_sat = max(1, math.ceil(ntypes / 5))
    dropped: list[float] = []
    nepochs = 0
    while (line := lines.next()) is not None:
        if not line.strip():
            continue
        lineno = lines.lineno
        fields = line[:26].split()
        try:
            flag = int(line[28:29] or "0")
            nsat = int(line[29:32])
        except ValueError:
            raise RinexError(path, f"garbled epoch record {line[:32]!r}", lineno) from None
        if flag in (2, 3, 4, 5):
            if len(lines.take(nsat)) < nsat:
                _truncated(path, lineno, "event record incomplete", allow_tail)
                break
            continue
        _check_epoch_time(path, fields, lineno)
        _note_epoch(hdr, fields)
        nlist = max(1, math.ceil(nsat / 12))
        sat_lines = [line] + lines.take(nlist - 1)
        if len(sat_lines) < nlist:
            _truncated(path, lineno, "satellite list incomplete", allow_tail)
            dropped.append(_sod(fields))
            break
        sats = "".join(s[32:68].ljust(36) for s in sat_lines)
        for k in range(nsat):
            sid = sats[3 * k : 3 * k + 3]
            if not sid[1:].strip().isdigit() or (sid[0] not in " " + _OBS_SYSTEMS):
                raise RinexError(path, f"garbled satellite list entry {sid!r}", lineno)
        start = lineno + nlist  # 1-based line number of the first data line
        need = nsat * lines_per_sat
        body = lines.take(need)
        if len(body) < need:
            _truncated(
                path, lineno, f"epoch announces {nsat} satellites, data incomplete", allow_tail
            )
            dropped.append(_sod(fields))
            break
        for k, obs_line in enumerate(body):
            ln = start + k
            nf = min(5, ntypes - 5 * (k % lines_per_sat))
            try:
                _check_obs_line(path, obs_line, ln, 0, nf)
            except RinexError:
                if k == need - 1 and lines.at_eof() and allow_tail:
                    _truncated(path, ln, "last line cut short", allow_tail)
                    dropped.append(_sod(fields))
                    break
                raise
        nepochs += 1
    if nepochs == 0 and not dropped:
        raise RinexError(path, "no epoch records after the header")
    return dropped


def _check_nav_fields(path: Path, line: str, lineno: int, starts: Sequence[int]) -> None:
    for a in starts:
        if a >= len(line):
            break
        value = line[a : a + 19]
        if not value.strip():
            continue
        if len(value) < 19:
            raise RinexError(path, "truncated navigation field (line cut short)", lineno)
        try:
            number = float(value.replace("D", "E").replace("d", "e"))
        except ValueError:
            raise RinexError(
                path, f"non-numeric navigation field {value.strip()!r}", lineno
            ) from None
        if not math.isfinite(number):
            raise RinexError(path, f"non-finite navigation field {value.strip()!r}", lineno)


def _scan_nav(path: Path, lines: _LineStream, hdr: _Header) -> None:
    """Validate navigation records, streamed: record starts, line counts per system, numeric fields."""
    if hdr.file_type not in ("N", "G", "H", "L", "J", "E"):
        raise RinexError(path, f"not a RINEX navigation file (type {hdr.file_type!r})", 1)
    v3 = hdr.version >= 3.0
    off = 4 if v3 else 3
    nrec = 0
    while (line := lines.next()) is not None:
        if not line.strip():
            continue
        lineno = lines.lineno
        if v3:
            sys_ = line[0:1].upper()
            if sys_ not in _OBS_SYSTEMS or not line[1:3].strip().isdigit():
                raise RinexError(
                    path,
                    f"expected a navigation record like 'G05 2019 ...', got {line[:20]!r}",
                    lineno,
                )
        else:
            sys_ = hdr.system
            if not line[0:2].strip().isdigit():
                raise RinexError(
                    path, f"expected a navigation record (PRN, epoch), got {line[:20]!r}", lineno
                )
        if sys_ in ("R", "S"):
            ncont = 4 if (sys_ == "R" and hdr.version >= 3.05) else 3
        else:
            ncont = 7
        _check_epoch_time(path, (line[3:23] if v3 else line[2:22]).split(), lineno)
        _check_nav_fields(path, line, lineno, [off + 19, off + 38, off + 57])
        body = lines.take(ncont)
        if len(body) < ncont:
            raise RinexError(
                path,
                f"file truncated: navigation record has {len(body) + 1} of {ncont + 1} lines",
                lineno,
            )
        for k, cont in enumerate(body):
            ln = lineno + 1 + k
            if cont[:off].strip():
                raise RinexError(path, "navigation record continuation line expected", ln)
            _check_nav_fields(path, cont, ln, [off, off + 19, off + 38, off + 57])
        nrec += 1
    if nrec == 0:
        raise RinexError(path, "no navigation records after the header")


def _validate(
    path: Path, kind: str, allow_tail: bool, max_bytes: int = MAX_RINEX_FILE_BYTES
) -> tuple[_Header, list[float]]:
    """Pre-scan one file as a stream (memory bounded, stops at the first bad line); ``kind`` is
    'obs' or 'nav'. A file above ``max_bytes`` is refused unread. Returns its header and dropped
    epoch times."""
    with _LineStream(path, max_bytes) as lines:
        head = _header_lines(lines)
        hdr = _parse_header(path, head)
        if kind == "obs":
            if hdr.file_type != "O":
                raise RinexError(path, f"not a RINEX observation file (type {hdr.file_type!r})", 1)
            if hdr.version >= 3.0:
                if not hdr.obs_types:
                    raise RinexError(path, "no 'SYS / # / OBS TYPES' header lines")
                return hdr, _scan_obs_v3(path, lines, hdr, allow_tail)
            return hdr, _scan_obs_v2(path, lines, hdr, allow_tail)
        if hdr.file_type == "O":
            raise RinexError(path, "an observation file was given as navigation file", 1)
        _scan_nav(path, lines, hdr)
        return hdr, []


# ----------------------------------------------------------------------------------------------
# pyrtklib helpers
# ----------------------------------------------------------------------------------------------


def _gpst(t: rtk.gtime_t) -> GpsTime:
    week = rtk.Arr1Dint(1)
    tow = rtk.time2gpst(t, week)
    return GpsTime(int(week[0]), float(tow))


class _GroupDelays:
    """Broadcast group delays per satellite: TGD/BGD (eph) and -dtaun (GLONASS geph) [s]."""

    def __init__(self, nav: rtk.nav_t) -> None:
        self._eph: dict[int, list[tuple[float, list[float]]]] = {}
        eph = nav.eph
        for k in range(nav.n):
            e = eph[k]
            toe = float(e.toe.time) + float(e.toe.sec)
            self._eph.setdefault(int(e.sat), []).append((toe, [float(v) for v in e.tgd]))
        self._geph: dict[int, list[tuple[float, float]]] = {}
        geph = nav.geph
        for k in range(nav.ng):
            g = geph[k]
            toe = float(g.toe.time) + float(g.toe.sec)
            self._geph.setdefault(int(g.sat), []).append((toe, float(g.dtaun)))

    def tgd(self, sat: int, t: float) -> list[float] | None:
        """TGD array [s] of the ephemeris with toe closest to ``t`` [s since 1970], or None."""
        cands = self._eph.get(sat)
        if not cands:
            return None
        return min(cands, key=lambda c: abs(c[0] - t))[1]

    def dtaun(self, sat: int, t: float) -> float | None:
        cands = self._geph.get(sat)
        if not cands:
            return None
        return min(cands, key=lambda c: abs(c[0] - t))[1]


def _group_delay_m(
    sys_letter: str, sat: int, code: int, freq_hz: float, t: float, gd: _GroupDelays
) -> float:
    """Metres to subtract from the pseudorange of ``code`` (RTKLIB pntpos.c prange() rules).

    GPS/QZSS L1: c*TGD; L2: (f1/f2)^2*c*TGD; other bands 0. GLONASS G1: -c*dtaun/(gamma-1),
    gamma = (f_G1/f_G2)^2. Galileo: c*BGD (E1/E5a if F/NAV is selected in RTKLIB, else E1/E5b).
    BeiDou B1I (code 2I or 1I): c*TGD1; B1Cp: c*TGD_B1Cp; B1Cd: c*(TGD_B1Cp + ISC_B1Cd);
    B2I/B2b (band 7): c*TGD2; B3I: 0 (reference signal).
    """
    c = SPEED_OF_LIGHT
    if sys_letter == "R":
        dtaun = gd.dtaun(sat, t)
        if dtaun is None:
            return 0.0
        gamma = (rtk.FREQ1_GLO / rtk.FREQ2_GLO) ** 2
        return (-dtaun * c) / (gamma - 1.0)
    tgd = gd.tgd(sat, t)
    if tgd is None:
        return 0.0
    if sys_letter in ("G", "J"):
        if abs(freq_hz - rtk.FREQ1) < 1e3:
            return tgd[0] * c
        if abs(freq_hz - rtk.FREQ2) < 1e3:
            return (rtk.FREQ1 / rtk.FREQ2) ** 2 * tgd[0] * c
        return 0.0
    if sys_letter == "E":
        return (tgd[0] if rtk.getseleph(rtk.SYS_GAL) else tgd[1]) * c
    if sys_letter == "C":
        if code in (rtk.CODE_L2I, rtk.CODE_L1I):
            return tgd[0] * c
        if code == rtk.CODE_L1P:
            return tgd[2] * c
        if code in (rtk.CODE_L1D, rtk.CODE_L1X):
            return (tgd[2] + tgd[4]) * c
        if code in (rtk.CODE_L7I, rtk.CODE_L7Q, rtk.CODE_L7X):
            return tgd[1] * c
        return 0.0
    return 0.0


def read_rinex(
    obs_paths: Sequence[Path | str],
    nav_paths: Sequence[Path | str],
    systems: Sequence[str] = ("G", "C", "E", "R"),
    allow_truncated_tail: bool = False,
) -> RinexData:
    """Read RINEX 2/3 observation and navigation files into per-epoch records.

    Per epoch and satellite of ``systems`` (RINEX letters), the first frequency slot with a
    nonzero pseudorange is used (GPS/Galileo/QZSS L1 C1C, BeiDou B1I C2I, GLONASS G1 on typical
    receivers): pseudorange [m], Doppler [Hz], C/N0 [dB-Hz], carrier wavelength [m] (sat2freq;
    GLONASS uses the nav frequency channel), broadcast satellite position/velocity [m, m/s ECEF],
    clock [s] and drift [s/s] at transmit time (RTKLIB ``satposs``), ephemeris variance [m^2] and
    group delay [m]. Satellites without a (healthy) ephemeris are dropped (debug log).
    iono/tropo/elevation/azimuth are NaN (the front-end computes them).

    Every file is validated first; a missing, non-RINEX, truncated or garbled file raises
    :class:`RinexError` naming the file and line. With ``allow_truncated_tail`` a truncated final
    epoch of an observation file is dropped with a warning instead.
    """
    obs_list = [Path(p) for p in obs_paths]
    nav_list = [Path(p) for p in nav_paths]
    wanted = {s.upper() for s in systems}
    if not obs_list:
        raise RinexError("<none>", "no observation files given")
    if not nav_list:
        raise RinexError(obs_list[0], "no navigation files given: broadcast ephemeris is required")

    dropped_tags: list[float] = []
    spans: list[tuple[tuple, tuple, Path]] = []
    for p in obs_list:
        hdr, dropped = _validate(p, "obs", allow_truncated_tail)
        dropped_tags.extend(dropped)
        if hdr.first_epoch is not None:
            spans.append((hdr.first_epoch, hdr.last_epoch, p))
    _check_no_overlap(spans)
    for p in nav_list:
        _validate(p, "nav", False)

    obs, sta = rtk.obs_t(), rtk.sta_t()
    for p in obs_list:
        if rtk.readrnx(str(p), 1, "", obs, rtk.nav_t(), sta) != 1:
            raise RinexError(p, "pyrtklib readrnx failed to read the observation file")
    if obs.n <= 0:
        raise RinexError(obs_list[0], "no observations read")
    nav = rtk.nav_t()  # ephemerides only from the nav files
    for p in nav_list:
        before = nav.n + nav.ng
        if rtk.readrnx(str(p), 1, "", rtk.obs_t(), nav, sta) != 1:
            raise RinexError(p, "pyrtklib readrnx failed to read the navigation file")
        if nav.n + nav.ng == before:
            logger.warning("%s: no ephemeris records read", p)
    if nav.n + nav.ng == 0:
        raise RinexError(nav_list[0], "no broadcast ephemeris in the navigation files")
    rtk.sortobs(obs)
    rtk.uniqnav(nav)
    iono = np.array([float(v) for v in nav.ion_gps][:8])
    iono_bds = np.array([float(v) for v in nav.ion_cmp][:8])

    epochs = _build_epochs(obs, nav, wanted, dropped_tags, obs_list[0])
    if not epochs:
        raise RinexError(
            nav_list[0],
            f"no satellite of systems {sorted(wanted)} has a usable broadcast ephemeris "
            f"(or no observations of those systems in {obs_list[0].name})",
        )
    return RinexData(epochs, iono, obs_list, nav_list, iono_bds)


def _check_no_overlap(spans: list[tuple[tuple, tuple, Path]]) -> None:
    """Observation files whose epoch spans overlap are an error: merged, the epochs of one would
    silently win over the other's (two receivers, or a file copied twice)."""
    spans = sorted(spans, key=lambda s: s[0])

    def fmt(t: tuple) -> str:
        return f"{t[0]:04d}-{t[1]:02d}-{t[2]:02d} {t[3]:02d}:{t[4]:02d}:{t[5]:06.3f}"

    for (a0, a1, pa), (b0, b1, pb) in pairwise(spans):
        if b0 <= a1:
            raise RinexError(
                pb,
                f"its epochs {fmt(b0)} .. {fmt(b1)} overlap those of {pa.name} ({fmt(a0)} .. "
                f"{fmt(a1)}): two receivers, or the same data twice? Keep one observation file in "
                "the folder, or replay one file (urbannav replay FILE.obs)",
            )


def _build_epochs(
    obs: rtk.obs_t, nav: rtk.nav_t, wanted: set[str], dropped_sod: list[float], obs_path: Path
) -> list[GnssEpoch]:
    data = obs.data
    nobs = int(obs.n)
    gd = _GroupDelays(nav)
    nfreq = int(rtk.NFREQ)
    epochs: list[GnssEpoch] = []
    prn_buf = rtk.Arr1Dint(1)
    sys_cache: dict[int, tuple[str, int]] = {}
    i = 0
    while i < nobs:
        t0 = data[i].time
        j = i + 1
        while j < nobs:
            tj = data[j].time
            if tj.time != t0.time or abs(tj.sec - t0.sec) > 1e-9:
                break
            j += 1
        n = j - i
        start = i
        i = j
        gtime = _gpst(t0)
        if dropped_sod:
            sod = math.fmod(gtime.tow, 86400.0)
            if any(abs(sod - d) < 1e-6 for d in dropped_sod):
                continue
        sub = data[start : start + n]
        rs = rtk.Arr1Ddouble(6 * n)
        dts = rtk.Arr1Ddouble(2 * n)
        var = rtk.Arr1Ddouble(n)
        svh = rtk.Arr1Dint(n)
        rtk.satposs(t0, sub.ptr, n, nav, rtk.EPHOPT_BRDC, rs, dts, var, svh)
        rs_np = np.array(list(rs)).reshape(n, 6)
        dts_np = np.array(list(dts)).reshape(n, 2)
        t_abs = float(t0.time) + float(t0.sec)
        rows: list[tuple] = []
        for k in range(n):
            d = sub[k]
            sat = int(d.sat)
            if sat not in sys_cache:
                sys_id = rtk.satsys(sat, prn_buf)
                sys_cache[sat] = (_SYS_LETTER.get(sys_id, "?"), int(prn_buf[0]))
            letter, prn = sys_cache[sat]
            if letter not in wanted:
                continue
            sat_id = f"{letter}{prn:02d}"
            P = d.P
            slot = next((f for f in range(nfreq) if P[f] != 0.0), -1)
            if slot < 0:
                continue
            pr = float(P[slot])
            if not np.any(rs_np[k, :3]) or svh[k] < 0:
                logger.debug("%s %s: no broadcast ephemeris, satellite dropped", gtime, sat_id)
                continue
            health = int(svh[k]) & (0xFE if letter == "J" else 0xFFFFFFFF)
            if health != 0:
                logger.debug(
                    "%s %s: unhealthy (svh=%d), satellite dropped", gtime, sat_id, int(svh[k])
                )
                continue
            if var[k] > MAX_VAR_EPH_M2:
                logger.debug(
                    "%s %s: ephemeris variance %.0f m^2 too large, dropped", gtime, sat_id, var[k]
                )
                continue
            code = int(d.code[slot])
            freq = float(rtk.sat2freq(sat, code, nav))
            if freq <= 0.0:
                logger.debug(
                    "%s %s: unknown carrier frequency (code %d), dropped", gtime, sat_id, code
                )
                continue
            dop = float(d.D[slot])
            snr = float(d.SNR[slot]) * float(rtk.SNR_UNIT)
            rows.append(
                (
                    letter,
                    prn,
                    sat_id,
                    pr,
                    dop if dop != 0.0 else np.nan,
                    snr if snr > 0.0 else np.nan,
                    SPEED_OF_LIGHT / freq,
                    k,
                    _group_delay_m(letter, sat, code, freq, t_abs, gd),
                )
            )
        if not rows:
            logger.debug("%s: epoch %s has no usable satellites, skipped", obs_path, gtime)
            continue
        ks = np.array([r[7] for r in rows], int)
        m = len(rows)
        nan = np.full(m, np.nan)
        epochs.append(
            GnssEpoch(
                time=gtime,
                system=np.array([r[0] for r in rows]),
                prn=np.array([r[1] for r in rows], int),
                sat_id=np.array([r[2] for r in rows]),
                pseudorange_m=np.array([r[3] for r in rows]),
                doppler_hz=np.array([r[4] for r in rows]),
                cn0_dbhz=np.array([r[5] for r in rows]),
                wavelength_m=np.array([r[6] for r in rows]),
                sat_pos_ecef_m=rs_np[ks, :3].copy(),
                sat_vel_ecef_mps=rs_np[ks, 3:].copy(),
                sat_clock_s=dts_np[ks, 0].copy(),
                sat_clock_drift_sps=dts_np[ks, 1].copy(),
                group_delay_m=np.array([r[8] for r in rows]),
                sat_var_m2=np.array([float(var[int(k)]) for k in ks]),
                iono_m=nan.copy(),
                tropo_m=nan.copy(),
                elevation_rad=nan.copy(),
                azimuth_rad=nan.copy(),
            )
        )
    return epochs

"""RINEX 3.04 observation and navigation writers for the simulator (fixed formats, no timestamps).

Only what the simulator produces: GPS, BeiDou and Galileo broadcast ephemerides; code
pseudorange, Doppler and C/N0 on one signal per system (GPS L1 C/A ``C1C``, Galileo E1 ``C1C``,
BeiDou B1I ``C2I``). The "date" in ``PGM / RUN BY / DATE`` is the first epoch's, so the same
scenario always gives the same bytes. Both files are read by RTKLIB (``rnx2rtkp``) and by the
project's own reader (:func:`urbannav_gtsam.gnss.rinex.read_rinex`).
"""

from __future__ import annotations

import datetime as _dt
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from urbannav_gtsam.atomic import atomic_write_text
from urbannav_gtsam.records import GpsTime
from urbannav_gtsam.sim.constellation import BDT_WEEK_OFFSET, Ephemeris

GPS_EPOCH = _dt.datetime(1980, 1, 6)
#: Observation codes written per system: pseudorange, Doppler, C/N0.
OBS_CODES = {"G": ("C1C", "D1C", "S1C"), "E": ("C1C", "D1C", "S1C"), "C": ("C2I", "D2I", "S2I")}
LEAP_SECONDS = 18


def gpst_datetime(t: GpsTime) -> _dt.datetime:
    """Calendar date-time (GPST, no leap seconds) of a GPS week/time of week (to 1 us: use
    ``_minute_and_seconds`` for an epoch's time tag)."""
    return GPS_EPOCH + _dt.timedelta(weeks=t.week, seconds=t.tow)


def _minute_and_seconds(t: GpsTime) -> tuple[_dt.datetime, float]:
    """The calendar minute of ``t`` and the seconds into it at full float precision.

    A ``datetime`` holds whole microseconds: a time tag rounded to 1 us is off by up to
    0.5 us (150 m of range) from the pseudoranges measured at it, and steps by 1 us (300 m, on
    every satellite at once) whenever the drifting receiver clock crosses a microsecond.
    """
    whole = math.floor(t.tow)
    base = gpst_datetime(GpsTime(t.week, float(whole)))
    minute = base.replace(second=0)
    return minute, base.second + (t.tow - whole)


def _label(text: str, label: str) -> str:
    return f"{text:<60.60}{label}\n"


def _d19(x: float) -> str:
    """RINEX D19.12 field (e.g. ' 1.234567890123D-04')."""
    return f"{x: .12E}".replace("E", "D")


@dataclass
class ObsRecord:
    """One satellite's observations at an epoch: pseudorange [m], Doppler [Hz], C/N0 [dB-Hz]."""

    sat_id: str
    pseudorange_m: float
    doppler_hz: float
    cn0_dbhz: float


def write_nav(
    path: Path, ephs: Sequence[Ephemeris], iono_params: np.ndarray | None, first: GpsTime
) -> Path:
    """Write a mixed RINEX 3.04 navigation file (GPS LNAV, BeiDou D1, Galileo I/NAV records)."""
    date = gpst_datetime(first).strftime("%Y%m%d %H%M%S")
    lines = [
        _label("     3.04           N: GNSS NAV DATA    M: MIXED", "RINEX VERSION / TYPE"),
        _label(f"{'urbannav-gtsam':<20}{'simulator':<20}{date} GPS", "PGM / RUN BY / DATE"),
        _label("SIMULATED ephemerides (urbannav_gtsam.sim.constellation)", "COMMENT"),
    ]
    if iono_params is not None:
        a, b = np.asarray(iono_params, float)[:4], np.asarray(iono_params, float)[4:8]
        for name, vals in (("GPSA", a), ("GPSB", b)):
            lines.append(
                _label(f"{name} " + "".join(f"{v:12.4E}" for v in vals), "IONOSPHERIC CORR")
            )
    lines.append(_label(f"{LEAP_SECONDS:6d}", "LEAP SECONDS"))
    lines.append(_label("", "END OF HEADER"))
    for e in ephs:
        lines.extend(_nav_record(e))
    return atomic_write_text(Path(path), "".join(lines))


def _nav_record(e: Ephemeris) -> list[str]:
    gps_week = e.week + (BDT_WEEK_OFFSET if e.system == "C" else 0)
    toc = GPS_EPOCH + _dt.timedelta(
        weeks=gps_week, seconds=e.toe_s
    )  # calendar in the system's time
    head = f"{e.sat_id} {toc:%Y %m %d %H %M %S}" + _d19(e.af0) + _d19(e.af1) + _d19(e.af2) + "\n"
    ttm = e.toe_s - 3600.0 if e.toe_s >= 3600.0 else e.toe_s
    if e.system == "G":
        o6 = (0.0, 1.0, float(e.week), 0.0)  # IDOT, codes on L2, GPS week, L2 P flag
        o7 = (2.0, 0.0, 0.0, float(e.iode))  # SV accuracy [m], health, TGD [s], IODC
        o8 = (ttm, 4.0, 0.0, 0.0)  # transmission time, fit interval [h]
    elif e.system == "C":
        o6 = (0.0, 0.0, float(e.week), 0.0)  # IDOT, spare, BDT week, spare
        o7 = (2.0, 0.0, 0.0, 0.0)  # SV accuracy, SatH1, TGD1, TGD2 [s]
        o8 = (ttm, float(e.iode), 0.0, 0.0)  # transmission time, AODC
    else:  # Galileo I/NAV (data sources bit 0) with E5b/E1 and E5a/E1 BGD zero
        o6 = (0.0, 517.0, float(e.week), 0.0)  # IDOT, data sources, GAL week, spare
        o7 = (3.12, 0.0, 0.0, 0.0)  # SISA [m], health, BGD E5a/E1, BGD E5b/E1 [s]
        o8 = (ttm, 0.0, 0.0, 0.0)
    orbit = [
        (float(e.iode), 0.0, 0.0, e.m0),  # IODE/AODE/IODnav, Crs, delta n, M0
        (0.0, e.eccentricity, 0.0, e.sqrt_a),  # Cuc, e, Cus, sqrt(A)
        (e.toe_s, 0.0, e.omega0, 0.0),  # Toe, Cic, OMEGA0, Cis
        (e.i0, 0.0, e.omega, 0.0),  # i0, Crc, omega, OMEGA DOT
        o6,
        o7,
        o8,
    ]
    return [head] + ["    " + "".join(_d19(v) for v in row) + "\n" for row in orbit]


def write_obs(
    path: Path,
    epochs: Sequence[tuple[GpsTime, Sequence[ObsRecord]]],
    systems: Sequence[str],
    approx_ecef_m: np.ndarray,
    interval_s: float,
    marker: str = "SIM",
) -> Path:
    """Write a mixed RINEX 3.04 observation file; epoch time tags are GPST receiver times."""
    if not epochs:
        raise ValueError(f"{path}: no epochs to write")
    first = epochs[0][0]
    t0 = gpst_datetime(first)
    x, y, z = (float(v) for v in approx_ecef_m)
    lines = [
        _label("     3.04           OBSERVATION DATA    M: MIXED", "RINEX VERSION / TYPE"),
        _label(
            f"{'urbannav-gtsam':<20}{'simulator':<20}{t0:%Y%m%d %H%M%S} GPS", "PGM / RUN BY / DATE"
        ),
        _label("SIMULATED observations (urbannav_gtsam.sim)", "COMMENT"),
        _label(marker, "MARKER NAME"),
        _label(f"{'urbannav-gtsam':<20}{'simulator':<40}", "OBSERVER / AGENCY"),
        _label(f"{'0':<20}{'SIMULATED':<20}{'1':<20}", "REC # / TYPE / VERS"),
        _label(f"{'0':<20}{'SIMULATED':<20}", "ANT # / TYPE"),
        _label(f"{x:14.4f}{y:14.4f}{z:14.4f}", "APPROX POSITION XYZ"),
        _label(f"{0.0:14.4f}{0.0:14.4f}{0.0:14.4f}", "ANTENNA: DELTA H/E/N"),
    ]
    for sys in systems:
        codes = OBS_CODES[sys]
        lines.append(_label(f"{sys}  {len(codes):3d} " + " ".join(codes), "SYS / # / OBS TYPES"))
    lines.append(_label(f"{interval_s:10.3f}", "INTERVAL"))
    t0, sec = _minute_and_seconds(first)
    lines.append(
        _label(
            f"  {t0.year:4d}    {t0.month:2d}    {t0.day:2d}    {t0.hour:2d}    {t0.minute:2d}"
            f"{sec:13.7f}     GPS",
            "TIME OF FIRST OBS",
        )
    )
    lines.append(_label("", "END OF HEADER"))
    order = {s: i for i, s in enumerate(systems)}
    for t, recs in epochs:
        recs = sorted(
            (r for r in recs if r.sat_id[0] in order), key=lambda r: (order[r.sat_id[0]], r.sat_id)
        )
        dt, sec = _minute_and_seconds(t)
        lines.append(
            f"> {dt.year:4d} {dt.month:02d} {dt.day:02d} {dt.hour:02d} {dt.minute:02d}{sec:11.7f}"
            f"  0{len(recs):3d}\n"
        )
        for r in recs:
            ssi = max(1, min(9, int(r.cn0_dbhz // 6)))
            lines.append(
                f"{r.sat_id}{r.pseudorange_m:14.3f} {ssi}{r.doppler_hz:14.3f} {ssi}{r.cn0_dbhz:14.3f}\n"
            )
    return atomic_write_text(Path(path), "".join(lines))

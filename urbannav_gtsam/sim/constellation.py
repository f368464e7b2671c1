"""Built-in nominal GNSS constellations as broadcast (Keplerian) ephemerides.

When the simulator is given no RINEX navigation file it writes one from these published nominal
orbits, then computes every satellite state from that file with RTKLIB (the same code the replay
uses), so the simulated observations and the navigation message agree exactly:

* GPS: the 24-slot reference constellation of the GPS SPS Performance Standard (4th ed., 2008,
  Table 3.1-1): six planes at 55 deg, semi-major axis 26 559.7 km, the slot RAAN and argument of
  latitude as tabulated. The table's epoch (0000Z 1 July 1993, Greenwich hour angle
  18h36m14.4s) is mapped onto the simulation start: the geometry, not the date, is reproduced.
* BeiDou-3 MEO: Walker 24/3/1 at 21 528 km altitude (a = 27 906.1 km), 55 deg (PRN 19-42).
* Galileo: Walker 24/3/1 at a = 29 600.318 km, 56 deg (PRN 1-24).

Orbits are unperturbed Kepler ellipses (harmonic corrections, nodal rate and delta-n are zero)
with a small eccentricity; clocks are af0 + af1 dt. Each satellite gets one ephemeris every
``interval_s`` (GPS 2 h, BeiDou and Galileo 1 h), all describing the same orbit, so RTKLIB's
ephemeris switch-over causes no jump. BeiDou times are BDT (GPST - 14 s), as in real messages.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from urbannav_gtsam.records import GpsTime

#: Earth rotation rate [rad/s] and gravitational constant [m^3/s^2] per system, as RTKLIB uses them.
OMEGA_E = {"G": 7.2921151467e-5, "E": 7.2921151467e-5, "C": 7.292115e-5}
MU = {"G": 3.9860050e14, "E": 3.986004418e14, "C": 3.986004418e14}
#: Offset of the system time scale from GPST [s] (BDT = GPST - 14 s).
TIME_OFFSET_S = {"G": 0.0, "E": 0.0, "C": 14.0}
#: Ephemeris spacing [s] per system (inside RTKLIB's MAXDTOE validity of 7200/21600/14400 s).
INTERVAL_S = {"G": 7200.0, "E": 3600.0, "C": 3600.0}
BDT_WEEK_OFFSET = 1356

# GPS SPS PS 2008, Table 3.1-1: slot -> (RAAN deg, argument of latitude deg) at the table epoch.
_GPS_SLOTS: tuple[tuple[str, float, float], ...] = (
    ("A1", 272.847, 268.126),
    ("A2", 272.847, 161.786),
    ("A3", 272.847, 11.676),
    ("A4", 272.847, 41.806),
    ("B1", 332.847, 80.956),
    ("B2", 332.847, 173.336),
    ("B3", 332.847, 309.976),
    ("B4", 332.847, 204.376),
    ("C1", 32.847, 111.876),
    ("C2", 32.847, 11.796),
    ("C3", 32.847, 339.666),
    ("C4", 32.847, 241.556),
    ("D1", 92.847, 135.226),
    ("D2", 92.847, 265.446),
    ("D3", 92.847, 35.156),
    ("D4", 92.847, 167.356),
    ("E1", 152.847, 197.046),
    ("E2", 152.847, 302.596),
    ("E3", 152.847, 66.066),
    ("E4", 152.847, 333.686),
    ("F1", 212.847, 238.886),
    ("F2", 212.847, 345.226),
    ("F3", 212.847, 105.206),
    ("F4", 212.847, 135.346),
)
_GPS_A_M, _GPS_INC_DEG = 26_559_700.0, 55.0
_GREENWICH_HOUR_ANGLE_DEG = (18.0 + 36.0 / 60.0 + 14.4 / 3600.0) * 15.0


@dataclass(frozen=True)
class NominalSatellite:
    """One satellite's orbit at the simulation start (inertial elements, angles in rad)."""

    system: str
    prn: int
    a_m: float
    inclination_rad: float
    raan_rad: float  # right ascension of the ascending node, inertial
    arg_latitude_rad: float  # argument of latitude at the simulation start
    eccentricity: float
    arg_perigee_rad: float
    af0_s: float
    af1_sps: float

    @property
    def sat_id(self) -> str:
        return f"{self.system}{self.prn:02d}"


@dataclass(frozen=True)
class Ephemeris:
    """One broadcast ephemeris record in the system's own time scale (RINEX 3 navigation fields).

    ``week``/``toe_s``: system week and time of ephemeris [s of week] (BDT for BeiDou, GST =
    GPST for Galileo); angles in rad; ``sqrt_a`` [m^0.5]; clock af0 [s], af1 [s/s], af2 [s/s^2].
    """

    system: str
    prn: int
    week: int
    toe_s: float
    sqrt_a: float
    eccentricity: float
    i0: float
    omega0: float
    omega: float
    m0: float
    af0: float
    af1: float
    af2: float = 0.0
    iode: int = 0

    @property
    def sat_id(self) -> str:
        return f"{self.system}{self.prn:02d}"


def _walker(
    system: str,
    a_m: float,
    inc_deg: float,
    planes: int,
    per_plane: int,
    first_prn: int,
    raan0_deg: float,
) -> list[tuple[int, float, float, float, float]]:
    """Walker T/P/1 slots: (prn, a, inc, raan, arg. latitude) [m, rad]."""
    total = planes * per_plane
    out = []
    for p in range(planes):
        for k in range(per_plane):
            u = 2.0 * math.pi * (k / per_plane + p / total)
            raan = math.radians(raan0_deg + 360.0 * p / planes)
            out.append((first_prn + p * per_plane + k, a_m, math.radians(inc_deg), raan, u))
    return out


def nominal_constellation(
    systems: Sequence[str], rng: np.random.Generator
) -> list[NominalSatellite]:
    """The nominal satellites of ``systems`` (letters among G, C, E), with random small
    eccentricities (0.001-0.01), perigees and clock offsets (|af0| < 0.5 ms, af1 ~ 1e-11)."""
    slots: list[tuple[str, int, float, float, float, float]] = []
    for sys in systems:
        if sys == "G":
            slots += [
                (
                    "G",
                    i + 1,
                    _GPS_A_M,
                    math.radians(_GPS_INC_DEG),
                    math.radians(raan),
                    math.radians(u),
                )
                for i, (_, raan, u) in enumerate(_GPS_SLOTS)
            ]
        elif sys == "C":
            slots += [("C", *s) for s in _walker("C", 27_906_100.0, 55.0, 3, 8, 19, 20.0)]
        elif sys == "E":
            slots += [("E", *s) for s in _walker("E", 29_600_318.0, 56.0, 3, 8, 1, 40.0)]
        else:
            raise ValueError(
                f"the built-in constellation has systems G, C and E, not {sys!r} "
                "(give a RINEX navigation file for others)"
            )
    sats = []
    for sys, prn, a, inc, raan, u in slots:
        sats.append(
            NominalSatellite(
                system=sys,
                prn=prn,
                a_m=a,
                inclination_rad=inc,
                raan_rad=raan,
                arg_latitude_rad=u,
                eccentricity=float(rng.uniform(0.001, 0.01)),
                arg_perigee_rad=float(rng.uniform(-math.pi, math.pi)),
                af0_s=float(rng.uniform(-5e-4, 5e-4)),
                af1_sps=float(rng.normal(0.0, 1e-11)),
            )
        )
    return sats


def _wrap(angle: float) -> float:
    return math.atan2(math.sin(angle), math.cos(angle))


def ephemerides(sats: Sequence[NominalSatellite], start: GpsTime, end: GpsTime) -> list[Ephemeris]:
    """Ephemeris records covering [start, end] (GPST) for every satellite, one per system interval.

    At the simulation start the Greenwich hour angle is the SPS table's; each record's mean anomaly
    and node longitude are propagated with the system's own constants, so the records of one
    satellite describe one orbit.
    """
    gha0 = math.radians(_GREENWICH_HOUR_ANGLE_DEG)
    out: list[Ephemeris] = []
    t0 = start.total_seconds
    for s in sats:
        off, step, we, mu = (
            TIME_OFFSET_S[s.system],
            INTERVAL_S[s.system],
            OMEGA_E[s.system],
            MU[s.system],
        )
        n = math.sqrt(mu / s.a_m**3)
        # toe on the system's own grid, from one interval before the start to one after the end
        sys_start = start.total_seconds - off
        first = math.floor(sys_start / step) * step - step  # Galileo needs toe < t (RTKLIB seleph)
        k = 0
        while True:
            toe_abs_sys = first + k * step  # system time [s since the GPS epoch, shifted by off]
            if toe_abs_sys > end.total_seconds - off + step:
                break
            k += 1
            toe_gpst = toe_abs_sys + off
            week, tow = divmod(toe_abs_sys, 604800.0)
            dt = toe_gpst - t0  # [s] from the simulation start
            u = s.arg_latitude_rad + n * dt
            m0 = _wrap(
                u - s.arg_perigee_rad
            )  # mean anomaly at toe (small-e approximation of the slot)
            # node longitude: Omega_k = Omega0 - we * t_sys  must equal  raan - (gha0 + we * (t - t0))
            # (t_sys of week counts from this record's own system week)
            omega0 = _wrap(s.raan_rad - gha0 + we * (start.total_seconds - off - week * 604800.0))
            sys_week = int(week) - (BDT_WEEK_OFFSET if s.system == "C" else 0)
            out.append(
                Ephemeris(
                    system=s.system,
                    prn=s.prn,
                    week=sys_week,
                    toe_s=float(tow),
                    sqrt_a=math.sqrt(s.a_m),
                    eccentricity=s.eccentricity,
                    i0=s.inclination_rad,
                    omega0=omega0,
                    omega=s.arg_perigee_rad,
                    m0=m0,
                    af0=s.af0_s + s.af1_sps * dt,
                    af1=s.af1_sps,
                    iode=int(k % 256),
                )
            )
    out.sort(key=lambda e: (e.system, e.prn, e.week, e.toe_s))
    return out

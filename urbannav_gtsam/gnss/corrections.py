"""Receiver-position-dependent corrections: geometry, broadcast ionosphere, troposphere.

All functions are vectorised over the satellites of one epoch. Receiver position in ECEF [m]
(WGS84); angles in radians; delays are slant delays in metres, positive (to be subtracted from
the pseudorange). The models reproduce RTKLIB 2.4.3 (``satazel``, ``ionmodel``, ``tropmodel``)
including its validity rules, and are checked against pyrtklib in the tests.
"""

from __future__ import annotations

import numpy as np

from urbannav_gtsam.geodesy import WGS84_A, ecef_to_lla
from urbannav_gtsam.geodesy import elevation_azimuth as _geodesy_elevation_azimuth
from urbannav_gtsam.records import SPEED_OF_LIGHT, GpsTime

#: GPS L1 carrier frequency [Hz] and wavelength [m].
FREQ_L1_HZ = 1.57542e9
WAVELENGTH_L1_M = SPEED_OF_LIGHT / FREQ_L1_HZ

#: RTKLIB's default Klobuchar parameters (2004/1/1), used when the broadcast set is all zero.
KLOBUCHAR_DEFAULT = np.array(
    [0.1118e-07, -0.7451e-08, -0.5961e-07, 0.1192e-06, 0.1167e06, -0.2294e06, -0.1311e06, 0.1049e07]
)

#: Relative humidity used by RTKLIB's Saastamoinen correction [-].
REL_HUMIDITY = 0.7


def elevation_azimuth(
    rx_ecef_m: np.ndarray, sat_ecef_m: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Elevation and azimuth [rad] (azimuth clockwise from north) of satellites (N,3) ECEF [m].

    Like RTKLIB ``satazel``: if the receiver is at (or near) the Earth's centre (ellipsoidal height
    <= -WGS84_A, e.g. an uninitialised (0,0,0) position), every satellite gets elevation pi/2 and
    azimuth 0, so no satellite is masked before a first position exists.
    """
    rx = np.asarray(rx_ecef_m, float).reshape(3)
    sat = np.asarray(sat_ecef_m, float).reshape(-1, 3)
    if np.linalg.norm(rx) < 1.0 or ecef_to_lla(rx)[2] <= -WGS84_A:
        return np.full(sat.shape[0], np.pi / 2.0), np.zeros(sat.shape[0])
    return _geodesy_elevation_azimuth(rx, sat)


def _receiver_lla(rx_ecef_m: np.ndarray) -> np.ndarray:
    rx = np.asarray(rx_ecef_m, float).reshape(3)
    if np.linalg.norm(rx) < 1.0:
        return np.array([0.0, 0.0, -WGS84_A])
    return ecef_to_lla(rx)


def klobuchar_delay_m(
    time: GpsTime,
    rx_ecef_m: np.ndarray,
    azimuth_rad: np.ndarray,
    elevation_rad: np.ndarray,
    iono_params: np.ndarray | None,
    wavelength_m: np.ndarray | float = WAVELENGTH_L1_M,
) -> np.ndarray:
    """Broadcast (Klobuchar) slant ionospheric delay [m] at each signal's frequency.

    ``iono_params`` are the 8 GPS alpha/beta coefficients (s, s/sc, ...; RINEX ION ALPHA/BETA or
    IONOSPHERIC CORR GPSA/GPSB); ``None`` or all zero falls back to RTKLIB's default set. The
    GPS-L1 delay (RTKLIB ``ionmodel``) is scaled by (lambda/lambda_L1)^2 = (f_L1/f)^2. ``time`` is
    GPST (only the time of week matters). Zero where elevation <= 0 or receiver height < -1 km.
    """
    az = np.asarray(azimuth_rad, float)
    el = np.asarray(elevation_rad, float)
    lam = np.broadcast_to(np.asarray(wavelength_m, float), el.shape)
    lat, lon, h = _receiver_lla(rx_ecef_m)
    if h < -1e3:
        return np.zeros(el.shape)
    ion = KLOBUCHAR_DEFAULT if iono_params is None else np.asarray(iono_params, float).reshape(8)
    if np.linalg.norm(ion) <= 0.0:
        ion = KLOBUCHAR_DEFAULT
    el_sc = el / np.pi  # semicircles
    psi = 0.0137 / (el_sc + 0.11) - 0.022
    phi = np.clip(lat / np.pi + psi * np.cos(az), -0.416, 0.416)
    lam_i = lon / np.pi + psi * np.sin(az) / np.cos(phi * np.pi)
    phi_m = phi + 0.064 * np.cos((lam_i - 1.617) * np.pi)
    tt = 43200.0 * lam_i + time.tow
    tt = tt - np.floor(tt / 86400.0) * 86400.0
    f = 1.0 + 16.0 * (0.53 - el_sc) ** 3
    amp = ion[0] + phi_m * (ion[1] + phi_m * (ion[2] + phi_m * ion[3]))
    per = ion[4] + phi_m * (ion[5] + phi_m * (ion[6] + phi_m * ion[7]))
    amp = np.maximum(amp, 0.0)
    per = np.maximum(per, 72000.0)
    x = 2.0 * np.pi * (tt - 50400.0) / per
    delay_s = f * np.where(
        np.abs(x) < 1.57, 5e-9 + amp * (1.0 + x * x * (-0.5 + x * x / 24.0)), 5e-9
    )
    delay_l1 = SPEED_OF_LIGHT * delay_s
    out = delay_l1 * (lam / WAVELENGTH_L1_M) ** 2
    return np.where(el > 0.0, out, 0.0)


def saastamoinen_delay_m(
    rx_ecef_m: np.ndarray, elevation_rad: np.ndarray, humidity: float = REL_HUMIDITY
) -> np.ndarray:
    """Saastamoinen slant tropospheric delay [m] with a standard atmosphere (RTKLIB ``tropmodel``).

    Uses the receiver's ellipsoidal height (as RTKLIB does, no geoid) and relative ``humidity``
    [0..1]. Zero where elevation <= 0 or receiver height outside [-100 m, 10 km].
    """
    el = np.asarray(elevation_rad, float)
    lat, _, h = _receiver_lla(rx_ecef_m)
    if h < -100.0 or h > 1e4:
        return np.zeros(el.shape)
    hgt = max(h, 0.0)
    pres = 1013.25 * (1.0 - 2.2557e-5 * hgt) ** 5.2568
    temp = 15.0 - 6.5e-3 * hgt + 273.16
    e = 6.108 * humidity * np.exp((17.15 * temp - 4684.0) / (temp - 38.45))
    cos_z = np.cos(np.pi / 2.0 - el)
    with np.errstate(divide="ignore", invalid="ignore"):
        trph = 0.0022768 * pres / (1.0 - 0.00266 * np.cos(2.0 * lat) - 0.00028 * hgt / 1e3) / cos_z
        trpw = 0.002277 * (1255.0 / temp + 0.05) * e / cos_z
    return np.where(el > 0.0, trph + trpw, 0.0)

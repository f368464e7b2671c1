"""WGS84 conversions between ECEF, geodetic (lat, lon, h) and local ENU frames.

Angles in radians unless a name says ``_deg``; lengths in metres; h is ellipsoidal height.
Vectorised: every function takes (3,) or (N, 3) arrays.
"""

from __future__ import annotations

import numpy as np

WGS84_A = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)


def lla_to_ecef(lat: np.ndarray, lon: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Geodetic latitude/longitude [rad] and ellipsoidal height [m] to ECEF [m], shape (..., 3)."""
    lat, lon, h = np.asarray(lat, float), np.asarray(lon, float), np.asarray(h, float)
    n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)
    x = (n + h) * np.cos(lat) * np.cos(lon)
    y = (n + h) * np.cos(lat) * np.sin(lon)
    z = (n * (1.0 - WGS84_E2) + h) * np.sin(lat)
    return np.stack([x, y, z], axis=-1)


def ecef_to_lla(xyz: np.ndarray) -> np.ndarray:
    """ECEF [m] to (lat [rad], lon [rad], h [m]) stacked on the last axis (iterative, < 1 mm)."""
    xyz = np.asarray(xyz, float)
    x, y, z = xyz[..., 0], xyz[..., 1], xyz[..., 2]
    p = np.hypot(x, y)
    lon = np.arctan2(y, x)
    lat = np.arctan2(z, p * (1.0 - WGS84_E2))
    h = np.zeros_like(p)
    for _ in range(6):
        n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)
        h = p / np.maximum(np.cos(lat), 1e-12) - n
        lat = np.arctan2(z, p * (1.0 - WGS84_E2 * n / (n + h)))
    return np.stack([lat, lon, h], axis=-1)


def enu_rotation(lat: float, lon: float) -> np.ndarray:
    """3x3 rotation taking ECEF vectors to ENU at (lat, lon) [rad]: enu = R @ ecef_vec."""
    sl, cl = np.sin(lat), np.cos(lat)
    so, co = np.sin(lon), np.cos(lon)
    return np.array([[-so, co, 0.0], [-sl * co, -sl * so, cl], [cl * co, cl * so, sl]])


class LocalFrame:
    """A local ENU frame anchored at an ECEF origin [m]."""

    def __init__(self, origin_ecef_m: np.ndarray) -> None:
        self.origin_ecef_m = np.asarray(origin_ecef_m, float).reshape(3)
        lat, lon, _ = ecef_to_lla(self.origin_ecef_m)
        self.lat_rad, self.lon_rad = float(lat), float(lon)
        self.rotation = enu_rotation(self.lat_rad, self.lon_rad)

    def to_enu(self, xyz_ecef_m: np.ndarray) -> np.ndarray:
        """ECEF points [m] to ENU [m] in this frame."""
        return (np.asarray(xyz_ecef_m, float) - self.origin_ecef_m) @ self.rotation.T

    def to_ecef(self, enu_m: np.ndarray) -> np.ndarray:
        """ENU points [m] in this frame to ECEF [m]."""
        return np.asarray(enu_m, float) @ self.rotation + self.origin_ecef_m


def elevation_azimuth(
    rx_ecef_m: np.ndarray, sat_ecef_m: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Elevation and azimuth [rad] (azimuth from north, clockwise) of satellites seen from rx."""
    lat, lon, _ = ecef_to_lla(np.asarray(rx_ecef_m, float).reshape(3))
    los = np.asarray(sat_ecef_m, float).reshape(-1, 3) - np.asarray(rx_ecef_m, float).reshape(3)
    enu = los @ enu_rotation(float(lat), float(lon)).T
    el = np.arctan2(enu[:, 2], np.hypot(enu[:, 0], enu[:, 1]))
    az = np.mod(np.arctan2(enu[:, 0], enu[:, 1]), 2.0 * np.pi)
    return el, az


def sigma_enu(cov_ecef: np.ndarray, pos_ecef_m: np.ndarray) -> np.ndarray:
    """1-sigma [m] along East, North, Up of a 3x3 ECEF position covariance [m^2] at a position."""
    lat, lon, _ = ecef_to_lla(np.asarray(pos_ecef_m, float))
    r = enu_rotation(float(lat), float(lon))
    return np.sqrt(np.clip(np.diag(r @ np.asarray(cov_ecef, float) @ r.T), 0.0, None))


def covariance_enu(cov_ecef: np.ndarray, pos_ecef_m: np.ndarray) -> np.ndarray:
    """A 3x3 ECEF position covariance [m^2] rotated into ENU [m^2] at a position (E, N, U order,
    cross terms kept: the horizontal error ellipse needs the E/N one)."""
    lat, lon, _ = ecef_to_lla(np.asarray(pos_ecef_m, float))
    r = enu_rotation(float(lat), float(lon))
    c = r @ np.asarray(cov_ecef, float).reshape(3, 3) @ r.T
    return 0.5 * (c + c.T)

"""Trajectory writers (CSV with ECEF + geodetic + ENU sigmas, and TUM in a local ENU frame).

CSV header (one row per estimate, in the given order)::

    gps_week,tow_s,x_ecef_m,y_ecef_m,z_ecef_m,lat_deg,lon_deg,h_m,sigma_e_m,sigma_n_m,sigma_u_m

``tow_s`` GPS seconds of week [s] (6 decimals), ECEF [m] (mm), lat/lon [deg] (9 decimals),
ellipsoidal height [m], 1-sigma ENU [m] (``nan`` when unknown).

TUM rows ``t x y z qx qy qz qw``: ``t`` = GPS seconds since the GPS epoch (week*604800 + tow,
3 decimals), ``x y z`` = ENU [m] at the given ECEF origin, identity quaternion (no attitude yet).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from urbannav_gtsam.geodesy import LocalFrame, ecef_to_lla
from urbannav_gtsam.records import SECONDS_PER_WEEK, Estimate, GpsTime, SatelliteLabels

CSV_HEADER = "gps_week,tow_s,x_ecef_m,y_ecef_m,z_ecef_m,lat_deg,lon_deg,h_m,sigma_e_m,sigma_n_m,sigma_u_m"


def _prepare(path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


def write_trajectory_csv(path: Path, estimates: list[Estimate]) -> Path:
    """Write estimates as CSV (header :data:`CSV_HEADER`); creates parent folders."""
    path = _prepare(path)
    lines = [CSV_HEADER]
    for est in estimates:
        xyz = np.asarray(est.pos_ecef_m, float).reshape(3)
        lat, lon, h = ecef_to_lla(xyz)
        sig = np.asarray(est.sigma_enu_m, float).reshape(3)
        lines.append(
            f"{est.time.week:d},{est.time.tow:.6f},{xyz[0]:.3f},{xyz[1]:.3f},{xyz[2]:.3f},"
            f"{np.degrees(lat):.9f},{np.degrees(lon):.9f},{h:.3f},{sig[0]:.3f},{sig[1]:.3f},{sig[2]:.3f}"
        )
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def read_trajectory_csv(path: Path) -> list[Estimate]:
    """Read a CSV written by :func:`write_trajectory_csv` back (velocities unknown -> NaN)."""
    lines = Path(path).read_text(encoding="utf-8").splitlines()
    if not lines or lines[0].strip() != CSV_HEADER:
        raise ValueError(f"{path}: not a trajectory CSV (expected header {CSV_HEADER!r})")
    out: list[Estimate] = []
    for line in lines[1:]:
        if not line.strip():
            continue
        f = line.split(",")
        out.append(
            Estimate(
                time=GpsTime(int(f[0]), float(f[1])),
                pos_ecef_m=np.array([float(f[2]), float(f[3]), float(f[4])]),
                vel_ecef_mps=np.full(3, np.nan),
                sigma_enu_m=np.array([float(f[8]), float(f[9]), float(f[10])]),
            )
        )
    return out


def write_trajectory_tum(path: Path, estimates: list[Estimate], origin_ecef_m: np.ndarray) -> Path:
    """Write estimates as TUM rows in local ENU [m] at ``origin_ecef_m`` (ECEF [m]); GPS-seconds time."""
    path = _prepare(path)
    frame = LocalFrame(origin_ecef_m)
    lines = []
    for est in estimates:
        enu = frame.to_enu(np.asarray(est.pos_ecef_m, float).reshape(3))
        t = est.time.week * SECONDS_PER_WEEK + est.time.tow
        lines.append(f"{t:.3f} {enu[0]:.4f} {enu[1]:.4f} {enu[2]:.4f} 0 0 0 1")
    path.write_text("\n".join(lines) + ("\n" if lines else ""), encoding="utf-8")
    return path


SATELLITES_HEADER = "gps_week,tow_s,sat_id,system,elevation_deg,cn0_dbhz,residual_m,weight,visibility,action"


def write_satellites_csv(path: Path, labels: list[SatelliteLabels]) -> Path:
    """Per epoch and satellite: elevation [deg], C/N0 [dB-Hz], pseudorange residual [m] at the
    estimate, the estimator's inlier weight in [0, 1] and, with a building map, its visibility
    class and action (header :data:`SATELLITES_HEADER`)."""
    path = _prepare(path)
    lines = [SATELLITES_HEADER]
    for lab in labels:
        for i in range(len(lab.sat_id)):
            vis = "" if lab.visibility is None else lab.visibility[i]
            act = "" if lab.action is None else lab.action[i]
            lines.append(
                f"{lab.time.week:d},{lab.time.tow:.6f},{lab.sat_id[i]},{lab.system[i]},"
                f"{np.degrees(lab.elevation_rad[i]):.2f},{lab.cn0_dbhz[i]:.1f},{lab.residual_m[i]:.3f},{lab.weight[i]:.4f},"
                f"{vis},{act}"
            )
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path

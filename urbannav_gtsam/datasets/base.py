"""The ``Dataset`` base class every adapter implements (modelled on KISS-ICP's dataset registry).

A dataset is a time-ordered stream of records plus the static context a run needs:

* ``gnss_epochs``: :class:`~urbannav_gtsam.records.GnssEpoch` list, time-ordered (GPST).
* ``truth``: optional :class:`~urbannav_gtsam.records.Truth` (ECEF [m]).
* ``origin_ecef_m``: the local ENU anchor, ECEF [m], shape (3,). The first truth point when truth
  exists, else a position the adapter knows (RINEX header ``APPROX POSITION XYZ``), else ``None``
  and the pipeline sets it (e.g. from the first epoch's fix).
* ``iono_params``: broadcast Klobuchar alpha/beta (8,) or ``None`` when the nav files carry none
  (the GNSS front-end then uses RTKLIB's default set, as rnx2rtkp does).
* ``atmosphere_free``: True when the pseudoranges carry no ionospheric or tropospheric delay
  (synthetic scenarios): the pipeline then turns both models off.
* ``buildings``: path of a 3D building model (KML/GeoJSON/GeoPackage) or ``None``.
* ``building_ground_height_m``: ellipsoidal height [m] of the ground that relative building
  heights stand on, when the dataset knows it (simulated scenarios); ``None``: the origin's height.
* ``lidar_odometry``: path of a precomputed LiDAR odometry folder, or ``None``.
* ``lidar_scans``: folder of raw scans (the simulator's ``lidar/``), or ``None``.
* ``compass``: heading file (``week,tow,heading_deg,sigma_deg``), or ``None``.
* ``lidar_mount_yaw_deg``: yaw of the LiDAR x axis relative to the compass heading [deg], or
  ``None`` when the dataset does not state it (the calibration pass estimates it).
* ``building_height_offset_m``: the building file's height datum to the WGS84 ellipsoid [m]
  (absolute heights), with ``building_height_source`` saying where it comes from; 0 by default.
* ``platform``: 'car', 'uav' or None (unknown): the speed limits of the integrity gate.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from urbannav_gtsam.errors import UrbanNavError
from urbannav_gtsam.records import GnssEpoch, Truth


class DatasetError(UrbanNavError):
    """A path is missing or does not match any known dataset layout, or files are missing."""


class Dataset:
    """Base class of all dataset adapters; subclasses fill the attributes in ``__init__``.

    Iterating yields the records in time order (for now only ``GnssEpoch``; LiDAR records later).
    """

    name: str = "dataset"
    path: Path | None = None
    truth: Truth | None = None
    origin_ecef_m: np.ndarray | None = None
    buildings: Path | None = None
    building_ground_height_m: float | None = None
    lidar_odometry: Path | None = None
    lidar_scans: Path | None = None
    compass: Path | None = None
    lidar_mount_yaw_deg: float | None = 0.0
    building_height_offset_m: float = 0.0
    building_height_source: str = "none: the building file's heights are taken as ellipsoidal"
    platform: str | None = None
    iono_params: np.ndarray | None = None
    atmosphere_free: bool = False
    gnss_epochs: list[GnssEpoch]

    def __init__(self) -> None:
        self.gnss_epochs = []

    def __iter__(self) -> Iterator[GnssEpoch]:
        """Records in time order (currently only GNSS epochs)."""
        return iter(self.gnss_epochs)

    def __len__(self) -> int:
        return len(self.gnss_epochs)

    @property
    def span_s(self) -> float:
        """Data span [s]: last minus first GNSS epoch time (0 with fewer than two epochs)."""
        if len(self.gnss_epochs) < 2:
            return 0.0
        return float(self.gnss_epochs[-1].time - self.gnss_epochs[0].time)

    def _origin_from_truth(self) -> None:
        """Set ``origin_ecef_m`` to the first truth point when truth exists."""
        if self.truth is not None and len(self.truth) > 0:
            self.origin_ecef_m = np.asarray(self.truth.pos_ecef_m[0], float).copy()

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(name={self.name!r}, path={self.path}, epochs={len(self)}, "
            f"span_s={self.span_s:.1f}, truth={len(self.truth) if self.truth else 0})"
        )


def clip_epochs_to_truth(
    epochs: list[GnssEpoch], truth: Truth | None, margin_s: float
) -> list[GnssEpoch]:
    """GNSS epochs within [first truth - margin_s, last truth + margin_s] (all when no truth)."""
    if truth is None or len(truth) == 0:
        return list(epochs)
    first, last = min(truth.times), max(truth.times)
    return [e for e in epochs if (e.time - first) >= -margin_s and (e.time - last) <= margin_s]

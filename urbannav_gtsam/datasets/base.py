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
* ``platform``: 'car', 'uav' or None (unknown): the platform the config's ``platform: auto``
  takes (the integrity gate's speed limits, the vertical models: ``vertical``).
* ``barometer``: a barometer file (``week,tow,pressure_altitude_m,sigma_m``, see
  ``datasets.barometer``), or ``None``.
"""

from __future__ import annotations

import heapq
from collections.abc import Callable, Collection, Iterable, Iterator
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
    barometer: Path | None = None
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

    #: message kinds of :meth:`messages`
    MESSAGE_KINDS = ("gnss", "pose", "heading", "scan", "baro")

    @property
    def context(self):
        """What a navigator knows before the first message (``context.NavContext``): origin,
        building map path, calibration, which sensor streams the recording has; no sensor data."""
        from urbannav_gtsam.context import NavContext

        compass = getattr(self, "compass", None)
        simulated = False
        if compass is not None:
            try:
                with open(compass, encoding="utf-8", errors="replace") as fh:
                    simulated = "SIMULATED" in fh.read(400)
            except OSError:
                simulated = False
        return NavContext(
            name=self.name,
            origin_ecef_m=None if self.origin_ecef_m is None else np.asarray(self.origin_ecef_m),
            path=self.path,
            buildings=self.buildings,
            building_ground_height_m=self.building_ground_height_m,
            platform=self.platform,
            barometer=getattr(self, "barometer", None),
            iono_params=self.iono_params,
            atmosphere_free=bool(self.atmosphere_free),
            calibration=getattr(self, "calibration", None),
            lidar_mount_yaw_deg=None
            if self.lidar_mount_yaw_deg is None
            else float(self.lidar_mount_yaw_deg),
            building_height_offset_m=float(getattr(self, "building_height_offset_m", 0.0) or 0.0),
            building_height_source=str(getattr(self, "building_height_source", "") or ""),
            lidar_odometry=self.lidar_odometry,
            lidar_scans=self.lidar_scans,
            compass=compass,
            compass_simulated=simulated,
        )

    def messages(
        self,
        kinds: Collection[str] | None = None,
        *,
        scans: Path | None = None,
        scan_source: Callable[[Path], Iterable] | None = None,
    ) -> Iterable:
        """The recording's messages in time order (GPST; a sensor message before a GNSS epoch of
        the same time), read from the files as they are iterated; iterable more than once.

        ``kinds``: which of 'gnss' (``GnssEpoch``), 'pose' (``LidarPose`` of ``lidar_odometry/``,
        stamped as recorded: the navigator applies ``lidar.odometry_time_offset_s``), 'heading'
        (``Heading`` of the compass file), 'scan' (raw scans) and 'baro' (``Barometer`` of the
        barometer file) to include (default: all the
        recording has). ``scans``: the scan folder (default ``lidar_scans``); ``scan_source``:
        the reader factory (default ``lidar.scan_files.open_scan_source``)."""
        kinds = set(self.MESSAGE_KINDS if kinds is None else kinds)
        unknown = kinds - set(self.MESSAGE_KINDS)
        if unknown:
            raise ValueError(f"unknown message kinds {sorted(unknown)}; known {self.MESSAGE_KINDS}")
        return _Messages(self, kinds, scans, scan_source)

    def _messages(self, kinds: set[str], scans, scan_source) -> Iterator:
        streams: list[Iterator] = []
        if "gnss" in kinds:
            streams.append(((e.time.total_seconds, 1, i, e) for i, e in enumerate(self)))
        if "pose" in kinds and self.lidar_odometry is not None and self.path is not None:
            streams.append(self._keyed(_pose_messages(Path(self.path))))
        if "heading" in kinds and getattr(self, "compass", None) is not None:
            streams.append(self._keyed(_heading_messages(Path(self.compass))))
        if "baro" in kinds and getattr(self, "barometer", None) is not None:
            from urbannav_gtsam.datasets.barometer import read_barometer

            streams.append(self._keyed(read_barometer(Path(self.barometer))))
        folder = scans if scans is not None else self.lidar_scans
        if "scan" in kinds and folder is not None:
            if scan_source is None:
                from urbannav_gtsam.lidar.scan_files import open_scan_source as scan_source
            streams.append(
                (
                    (float(s.week) * 604800.0 + float(s.tow), 0, i, s)
                    for i, s in enumerate(scan_source(Path(folder)))
                )
            )
        for *_, msg in heapq.merge(*streams, key=lambda k: k[:3]):
            yield msg

    @staticmethod
    def _keyed(msgs: Iterable) -> Iterator:
        return ((m.time.total_seconds, 0, i, m) for i, m in enumerate(msgs))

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


class _Messages:
    """A dataset's messages (``Dataset.messages``): each iteration reads them again."""

    def __init__(self, dataset: Dataset, kinds: set[str], scans, scan_source) -> None:
        self._args = (dataset, kinds, scans, scan_source)

    def __iter__(self) -> Iterator:
        dataset, kinds, scans, scan_source = self._args
        return dataset._messages(kinds, scans, scan_source)


def _pose_messages(folder: Path) -> Iterator:
    """UrbanNav ``lidar_odometry/`` as ``LidarPose`` messages, stamped as recorded (no offset)."""
    from urbannav_gtsam.lidar.odometry import OdometryFileError, PrecomputedOdometry
    from urbannav_gtsam.records import LidarPose

    try:
        odom = PrecomputedOdometry.from_urbannav(folder, time_offset_s=0.0)
    except OdometryFileError as exc:
        raise DatasetError(str(exc)) from exc
    for s, p, r in zip(odom.t_s, odom.positions_m, odom.rotations, strict=True):
        yield LidarPose(odom.ref.add(float(s)), p, r)


def _heading_messages(path: Path) -> Iterator:
    """A compass file (``week,tow,heading_deg,sigma_deg``) as ``Heading`` messages."""
    from urbannav_gtsam.lidar import compass as compass_mod
    from urbannav_gtsam.lidar.odometry import OdometryFileError
    from urbannav_gtsam.records import Heading

    try:
        c = compass_mod.CompassFile(path)
    except OdometryFileError as exc:
        raise DatasetError(str(exc)) from exc
    for s, yaw in zip(c.t_s, c.samples_rad, strict=True):
        yield Heading(c.ref.add(float(s)), float(yaw), c.sigma_rad)


def clip_epochs_to_truth(
    epochs: list[GnssEpoch], truth: Truth | None, margin_s: float
) -> list[GnssEpoch]:
    """GNSS epochs within [first truth - margin_s, last truth + margin_s] (all when no truth)."""
    if truth is None or len(truth) == 0:
        return list(epochs)
    first, last = min(truth.times), max(truth.times)
    return [e for e in epochs if (e.time - first) >= -margin_s and (e.time - last) <= margin_s]

"""UrbanNav layout adapter (e.g. ``urbannav_hk_tst_20190428/``).

Expected folder layout::

    <name>/gnss/*.obs (+ *.YYo / *.rnx obs)     RINEX observations
    <name>/gnss/*.YYn, *.YYb, *.nav, ...         broadcast navigation (required)
    <name>/groundtruth/span_cpt_llh.csv          truth: week,tow,lat_deg,lon_deg,h_m (GPST)
    <name>/buildings/*.kml (or *.gpkg)           3D building model (optional)
    <name>/lidar_odometry/                       LiDAR odometry (noted for later use)
    <name>/calibration/                          extrinsics (optional)

The dataset name is the folder name. Truth defaults to ``groundtruth/span_cpt_llh.csv`` (or the
only ``*_llh.csv`` there) unless ``truth`` is given; ``origin_ecef_m`` is its first point.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from urbannav_gtsam.datasets.base import Dataset, DatasetError
from urbannav_gtsam.datasets.rinex_folder import load_gnss, require_rinex_files
from urbannav_gtsam.datasets.truth import read_truth

DEFAULT_TRUTH_NAME = "span_cpt_llh.csv"

#: Ellipsoidal minus mean-sea-level height in Tsim Sha Tsui [m]: the EGM2008 geoid undulation N
#: (NGA, Pavlis et al. 2012, J. Geophys. Res. 117, B04406) is about -2.9 .. -3.0 m there; the
#: midpoint is taken, and MSL is taken as the geoid (their difference, the sea-surface topography,
#: is at the decimetre level). The 0.146 m of EPSG:7977 relates Hong Kong Principal Datum to
#: Chart Datum, not to MSL, and is not applied. NOT fitted against the truth (the C/N0 check of
#: scripts/check_nlos_cn0.py is flat between about -6 and -2 m and only confirms the range).
HK_MSL_TO_WGS84_ELLIPSOID_M = -2.95
HK_MSL_TO_WGS84_SOURCE = (
    "EGM2008 geoid undulation at Tsim Sha Tsui, -2.9 .. -3.0 m (NGA; Pavlis et al. 2012), midpoint; "
    "building heights taken as HK mean-sea-level heights"
)


def is_urbannav_folder(path: Path) -> bool:
    """True if ``path`` is a folder with ``gnss/`` and ``groundtruth/`` subfolders."""
    path = Path(path)
    return path.is_dir() and (path / "gnss").is_dir() and (path / "groundtruth").is_dir()


def _default_truth(folder: Path) -> Path | None:
    gt = folder / "groundtruth"
    if (gt / DEFAULT_TRUTH_NAME).is_file():
        return gt / DEFAULT_TRUTH_NAME
    candidates = sorted(gt.glob("*_llh.csv"))
    return candidates[0] if len(candidates) == 1 else None


class UrbanNavDataset(Dataset):
    """An UrbanNav drive folder (see the module docstring); times GPST, positions ECEF [m].

    Extra attributes: ``obs_paths``, ``nav_paths``, ``calibration`` (folder or None),
    ``lidar_odometry`` (folder or None), ``building_height_offset_m`` (the HK MSL -> WGS84
    ellipsoid relation [m], cited) and ``building_height_source``.
    """

    def __init__(
        self,
        path: Path,
        *,
        truth: Path | None = None,
        systems: Sequence[str] = ("G", "C", "E", "R"),
        clip_to_truth: bool = True,
        truth_margin_s: float = 5.0,
        truth_options: Mapping[str, Any] | None = None,
    ) -> None:
        super().__init__()
        path = Path(path)
        if not is_urbannav_folder(path):
            raise DatasetError(
                f"{path}: not an UrbanNav folder (expected gnss/ and groundtruth/ subfolders)"
            )
        gnss = path / "gnss"
        obs, nav = require_rinex_files(gnss)
        self.name = path.name
        self.path = path
        truth_path = Path(truth) if truth is not None else _default_truth(path)
        if truth_path is None:
            raise DatasetError(
                f"{path / 'groundtruth'}: no truth file ({DEFAULT_TRUTH_NAME} or one *_llh.csv)"
            )
        if not truth_path.is_file():
            raise DatasetError(f"{truth_path}: truth file does not exist")
        self.truth = read_truth(truth_path, **dict(truth_options or {}))
        buildings = sorted((path / "buildings").glob("*.kml")) + sorted(
            (path / "buildings").glob("*.gpkg")
        )
        self.buildings = buildings[0] if buildings else None
        self.lidar_odometry = (
            path / "lidar_odometry" if (path / "lidar_odometry").is_dir() else None
        )
        self.calibration = path / "calibration" if (path / "calibration").is_dir() else None
        # the LiDAR mount yaw is not stated by the dataset: the calibration pass estimates it from
        # the odometry (lidar/self_calibration.py); +1 deg against the SPAN-CPT axis is a truth fit
        self.lidar_mount_yaw_deg = None
        # building heights: Hong Kong mean-sea-level heights -> WGS84 ellipsoid (see the constant)
        self.building_height_offset_m = HK_MSL_TO_WGS84_ELLIPSOID_M
        self.building_height_source = HK_MSL_TO_WGS84_SOURCE
        self.platform = "car"  # UrbanNav HK drives
        load_gnss(self, obs, nav, systems, gnss, clip_to_truth, truth_margin_s)

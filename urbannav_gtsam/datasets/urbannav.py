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
    ``lidar_odometry`` (folder or None, not read yet).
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
        # LiDAR x axis vs the SPAN-CPT heading on TST: +1 deg (1 s odometry steps against the truth,
        # see lidar.odometry.odometry_delta_enu)
        self.lidar_mount_yaw_deg = 1.0
        self.platform = "car"  # UrbanNav HK drives
        load_gnss(self, obs, nav, systems, gnss, clip_to_truth, truth_margin_s)

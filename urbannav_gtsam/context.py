"""What a navigator knows before the first message: the ``NavContext`` of a dataset.

Never sensor data: the local origin, where the building map is (or the map itself, already
loaded), the calibration folder, which sensor streams the recording has (so the front-ends can
be chosen), and, for a second pass over the same messages, the first pass's smoothed track.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np


@dataclass
class NavContext:
    """The static context of a run (see the module docstring). Positions ECEF [m].

        ``lidar_odometry`` / ``lidar_scans`` / ``compass``: where those streams come from (a folder or
        file, or None when the recording has none): their messages arrive through ``push``, the paths
        only say what will come (and name the source in logs). ``path``: the dataset folder (the
        truth orientation a SIMULATED compass is made from on TST lives there). ``building_map``: a
        loaded ``maps.BuildingMap`` to use instead of reading ``buildings`` (a second pass shares the
        first's, with the walls LiDAR added). ``lidar_calibration``: the LiDAR odometry time offset and
    mount yaw already resolved (name -> ``lidar.self_calibration.CalibrationValue``; the replay's
    calibration pass over the whole recording, see ``pipeline.calibrated_context``), or None: then
    the config, the dataset's stated mount yaw or ``lidar.calibration_file`` must give them.
    ``map_positions``: (week, tow rounded to 1 us) -> (ECEF
        [m], ENU sigma [m]) the building map looks from (a second pass: the smoothed track).
    """

    name: str = "dataset"
    origin_ecef_m: np.ndarray | None = None
    path: Path | None = None
    buildings: Path | None = None
    building_ground_height_m: float | None = None
    building_map: Any = None
    platform: str | None = (
        None  # the dataset's: 'car', 'uav' or None (see vertical.resolve_platform)
    )
    barometer: Path | None = None  # barometer file (its readings arrive through push)
    iono_params: np.ndarray | None = None
    atmosphere_free: bool = False
    calibration: Path | None = None
    lidar_mount_yaw_deg: float | None = 0.0  # None: not stated (the calibration pass estimates it)
    building_height_offset_m: float = 0.0  # the building file's height datum to WGS84 [m]
    building_height_source: str = "none: the building file's heights are taken as ellipsoidal"
    lidar_odometry: Path | None = None
    lidar_scans: Path | None = None
    compass: Path | None = None
    compass_simulated: bool = False
    lidar_calibration: dict | None = None
    map_positions: dict | None = field(default=None, repr=False)

    def with_(self, **changes) -> NavContext:
        """A copy with ``changes`` (e.g. ``map_positions`` for a second pass)."""
        return replace(self, **changes)

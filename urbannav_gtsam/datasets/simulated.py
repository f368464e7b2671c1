"""Adapter for a folder written by the simulator (``urbannav simulate``; layout in
:mod:`urbannav_gtsam.sim.scenario`), recognised by its ``scenario.json``.

The GNSS data go through the same RINEX reader as real data. Beyond the RINEX-folder fields the
dataset carries: per-epoch ``region`` labels in its truth, ``satellite_truth`` (the simulator's
LOS/NLOS label of every measured satellite, to score the building-map classifier),
``building_ground_height_m`` (the ellipsoidal ground the relative building heights stand on),
the ``lidar_scans`` folder, ``compass`` and ``barometer`` files, and ``platform`` ("uav" or
"car"). The
``buildings`` file is the MAP the estimator may use; the world the sensors saw (``world/``) is
not exposed. ``origin_ecef_m`` is the scenario origin (the city's ENU anchor), not the first
truth point.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from urbannav_gtsam.datasets.base import Dataset, DatasetError
from urbannav_gtsam.datasets.rinex_folder import load_gnss, require_rinex_files
from urbannav_gtsam.datasets.truth import read_truth

SCENARIO_FILE = "scenario.json"
GENERATOR = "urbannav-gtsam simulator"
SATELLITE_LABELS = ("los", "nlos", "blocked")


def is_simulated_folder(path: Path) -> bool:
    """True for a folder with a ``scenario.json`` written by the simulator and a ``gnss/`` folder."""
    path = Path(path)
    f = path / SCENARIO_FILE
    if not (path.is_dir() and f.is_file() and (path / "gnss").is_dir()):
        return False
    try:
        return json.loads(f.read_text(encoding="utf-8")).get("generator") == GENERATOR
    except (OSError, ValueError, AttributeError):
        return False


def read_satellite_truth(path: Path) -> dict[tuple[int, float, str], str]:
    """(week, tow rounded to 1 ms, sat id) -> 'los' | 'nlos' | 'blocked' from ``satellites.csv``
    (measured satellites only); errors name the file and line."""
    out: dict[tuple[int, float, str], str] = {}
    with open(path, encoding="utf-8") as fh:
        header = fh.readline().strip().split(",")
        need = ["week", "tow", "sat", "label", "measured"]
        if header[: len(need)] != need:
            raise DatasetError(f"{path}:1: header {header[:5]} is not {need}")
        for lineno, line in enumerate(fh, start=2):
            parts = line.rstrip("\n").split(",")
            if len(parts) < len(need):
                raise DatasetError(
                    f"{path}:{lineno}: {len(parts)} fields, expected at least {len(need)}"
                )
            try:
                week, tow, measured = int(parts[0]), float(parts[1]), int(parts[4])
            except ValueError:
                raise DatasetError(f"{path}:{lineno}: week/tow/measured are not numbers") from None
            if parts[3] not in SATELLITE_LABELS:
                raise DatasetError(
                    f"{path}:{lineno}: label {parts[3]!r} is not one of {SATELLITE_LABELS}"
                )
            if measured:
                out[(week, round(tow, 3), parts[2])] = parts[3]
    return out


class SimulatedDataset(Dataset):
    """A simulated scenario folder (see the module docstring). Times GPST, positions ECEF [m]."""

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
        if not is_simulated_folder(path):
            raise DatasetError(
                f"{path}: not a simulated scenario (no {SCENARIO_FILE} from the simulator)"
            )
        try:
            meta = json.loads((path / SCENARIO_FILE).read_text(encoding="utf-8"))
            origin = np.asarray(meta["origin_ecef_m"], float).reshape(3)
            ground = float(meta["ground_height_m"])
        except (KeyError, TypeError, ValueError) as exc:
            raise DatasetError(
                f"{path / SCENARIO_FILE}: missing or bad origin_ecef_m / ground_height_m ({exc})"
            ) from exc
        self.scenario_meta = meta
        self.name = str(meta.get("name") or path.name)
        # "uav" or "car" (scenario.json's platform; scenarios before it were all UAV flights)
        self.platform = str(meta.get("platform") or "uav")
        if self.platform not in ("uav", "car"):
            raise DatasetError(
                f"{path / SCENARIO_FILE}: platform {self.platform!r} is not 'uav' or 'car'"
            )
        self.path = path
        truth_path = Path(truth) if truth is not None else path / "groundtruth" / "truth_llh.csv"
        if not truth_path.is_file():
            raise DatasetError(f"{truth_path}: truth file does not exist")
        self.truth = read_truth(truth_path, **dict(truth_options or {}))
        obs, nav = require_rinex_files(path / "gnss")
        load_gnss(self, obs, nav, systems, path / "gnss", clip_to_truth, truth_margin_s)
        self.origin_ecef_m = origin
        self.building_ground_height_m = ground
        # the datum relation the simulator read the building file's absolute heights with
        # (``urbannav simulate --height-offset``): the map's, so the estimator reads it alike
        try:
            offset = float((meta.get("config") or {}).get("building_height_offset_m") or 0.0)
        except (TypeError, ValueError) as exc:
            raise DatasetError(
                f"{path / SCENARIO_FILE}: bad config.building_height_offset_m ({exc})"
            ) from exc
        self.building_height_offset_m = offset
        if offset:
            self.building_height_source = "the datum relation the simulator used (scenario.json config.building_height_offset_m)"
        bdir = path / "buildings"
        found = sorted(
            p
            for p in bdir.glob("*")
            if p.suffix.lower() in (".geojson", ".json", ".kml", ".kmz", ".gpkg")
        )
        self.buildings = found[0] if found else None
        sat_file = path / "groundtruth" / "satellites.csv"
        self.satellite_truth_path = sat_file if sat_file.is_file() else None
        self.lidar_scans = path / "lidar" if (path / "lidar" / "sensor.json").is_file() else None
        self.compass = (
            path / "compass" / "heading.csv"
            if (path / "compass" / "heading.csv").is_file()
            else None
        )
        baro = path / "barometer" / "pressure.csv"
        self.barometer = baro if baro.is_file() else None  # a UAV's (simulator v5 on)
        self.lidar_odometry = None
        self._satellite_truth: dict | None = None

    @property
    def satellite_truth(self) -> dict[tuple[int, float, str], str] | None:
        """The simulator's label of every measured satellite (read on first use), or None."""
        if self._satellite_truth is None and self.satellite_truth_path is not None:
            self._satellite_truth = read_satellite_truth(self.satellite_truth_path)
        return self._satellite_truth

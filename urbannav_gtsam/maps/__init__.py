"""3D building maps: the ``Building`` record, file readers and the ENU ``BuildingMap``.

``read_buildings`` / ``BuildingFileError`` come from ``readers.py`` and are imported lazily, so the
package (and ``BuildingMap`` built from in-memory ``Building`` lists) works without it.
"""

from __future__ import annotations

from typing import Any

from urbannav_gtsam.maps.building import Building
from urbannav_gtsam.maps.building_map import BuildingMap

__all__ = ["Building", "BuildingFileError", "BuildingMap", "read_buildings"]

_LAZY = {"read_buildings", "BuildingFileError"}


def __getattr__(name: str) -> Any:
    """Lazy access to ``readers.read_buildings`` / ``readers.BuildingFileError``."""
    if name in _LAZY:
        try:
            from urbannav_gtsam.maps import readers
        except ImportError as exc:  # readers.py missing or its optional deps absent
            raise AttributeError(
                f"urbannav_gtsam.maps.{name} is unavailable: cannot import readers ({exc})") from exc
        return getattr(readers, name)
    raise AttributeError(f"module 'urbannav_gtsam.maps' has no attribute {name!r}")

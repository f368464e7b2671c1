"""3D building maps: the ``Building`` record, file readers and the ray-cast ENU ``BuildingMap``."""

from urbannav_gtsam.maps.building import Building
from urbannav_gtsam.maps.building_map import BuildingMap
from urbannav_gtsam.maps.readers import BuildingFileError, read_buildings

__all__ = ["Building", "BuildingFileError", "BuildingMap", "read_buildings"]

"""LiDAR front-end: precomputed LiDAR odometry and a (simulated) heading source.

* :class:`~urbannav_gtsam.lidar.odometry.PrecomputedOdometry` - poses from a file (KITTI/TUM),
  interpolated at GPS times, relative motion between two times.
* :class:`~urbannav_gtsam.lidar.compass.SimulatedCompass` - a heading derived from the truth
  orientation plus noise (SIMULATED, not a sensor of the drive).
* :func:`~urbannav_gtsam.lidar.odometry.odometry_delta_enu` - odometry displacement rotated into
  ENU with a heading (paper eq. 10).
"""

from urbannav_gtsam.lidar.compass import SimulatedCompass
from urbannav_gtsam.lidar.odometry import (
    OdometryFileError,
    PrecomputedOdometry,
    odometry_delta_enu,
)

__all__ = ["OdometryFileError", "PrecomputedOdometry", "SimulatedCompass", "odometry_delta_enu"]

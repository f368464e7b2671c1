"""What the LiDAR front-ends saw at one epoch, handed to sinks (the Rerun viewer) for display.

All point sets are OFFSETS [m] from ``sensor_ecef_m`` (the estimate the front-ends looked
from) in the local ENU axes (x East, y North, z Up). Within a few km of the map origin the ENU
axes at the sensor and at the origin differ by well under 0.05 deg, so a sink may add the
offsets to the sensor's position in its own local ENU frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class LidarView:
    """One epoch of the LiDAR front-ends (offsets from the sensor, ENU axes, metres).

    ``scan_enu_m`` (N,3): the scan used at this epoch, levelled and turned by the heading;
    ``wall_points_enu_m`` (M,3): the points sampled from the fitted vertical planes (the paper's
    Z_s), or None; ``particles_enu_m`` (P,3) and ``particle_weights`` (P,) (normalised, sum 1):
    the map-matching particles, or None; ``best_enu_m`` (3,): the accepted map match, or None
    when no particle passed the threshold; ``reason``: why no match was made ('' when one was).
    """

    sensor_ecef_m: np.ndarray
    scan_enu_m: np.ndarray | None = None
    wall_points_enu_m: np.ndarray | None = None
    particles_enu_m: np.ndarray | None = None
    particle_weights: np.ndarray | None = None
    best_enu_m: np.ndarray | None = None
    reason: str = ""

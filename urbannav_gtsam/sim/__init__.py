"""Urban UAV and car simulator: procedural city, path, ray-traced GNSS, LiDAR and compass.

The sensors see a world that differs from the building map the estimator reads
(:mod:`urbannav_gtsam.sim.world`, ``SimConfig.map_error``); ``SimConfig.platform`` "car" takes a
drive's path as the road under the sensor head.

``simulate(out_dir, SimConfig(...), city=..., path=..., nav=...)`` writes a dataset folder
(layout in :mod:`urbannav_gtsam.sim.scenario`) that ``urbannav replay`` reads like real data;
``ensure_default_scenario()`` builds and caches the embedded default.
"""

from urbannav_gtsam.sim.gnss import GnssSimConfig, SimulationError
from urbannav_gtsam.sim.path import PathError
from urbannav_gtsam.sim.scenario import (
    SimConfig,
    SimSummary,
    default_scenario_dir,
    ensure_default_scenario,
    simulate,
)
from urbannav_gtsam.sim.world import MapErrorSettings

__all__ = [
    "GnssSimConfig",
    "MapErrorSettings",
    "PathError",
    "SimConfig",
    "SimSummary",
    "SimulationError",
    "default_scenario_dir",
    "ensure_default_scenario",
    "simulate",
]

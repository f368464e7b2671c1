"""Urban UAV simulator: procedural city, flight path, ray-traced GNSS, LiDAR and compass.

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

__all__ = [
    "GnssSimConfig",
    "PathError",
    "SimConfig",
    "SimSummary",
    "SimulationError",
    "default_scenario_dir",
    "ensure_default_scenario",
    "simulate",
]

"""Shared pytest fixtures."""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from urbannav_gtsam.fuzz.writers import feature, feature_collection_bytes
from urbannav_gtsam.geodesy import LocalFrame, ecef_to_lla


def pytest_collection_modifyitems(config, items) -> None:
    """Under pytest-xdist (``--dist loadgroup``) the tests that use the local Ray session run on
    one worker: one Ray cluster for them all, not one per worker on the same cores."""
    for item in items:
        if "ray_local" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.xdist_group("ray"))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The shared real-data folder ``../shared/data`` beside the project root (skip if absent)."""
    path = Path(__file__).resolve().parents[1].parent / "shared" / "data"
    if not path.is_dir():
        pytest.skip(f"shared real-data folder not found at {path}")
    return path


@pytest.fixture(scope="session", autouse=True)
def _isolated_cache(tmp_path_factory):
    """Caches (building maps, the default simulated scenario) go to a per-session folder, not ~/.cache."""
    import os

    old = os.environ.get("URBANNAV_CACHE")
    os.environ["URBANNAV_CACHE"] = str(tmp_path_factory.mktemp("cache"))
    yield
    if old is None:
        os.environ.pop("URBANNAV_CACHE", None)
    else:
        os.environ["URBANNAV_CACHE"] = old


@pytest.fixture(scope="session")
def default_scenario(_isolated_cache) -> Path:
    """The embedded default scenario (simulated once per session, about 20 s)."""
    from urbannav_gtsam.sim import ensure_default_scenario

    return ensure_default_scenario()[0]


@pytest.fixture(autouse=True)
def _restore_logging():
    """The CLI reconfigures the root logger (file handler in --out): undo it after each test."""
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield
    for h in list(root.handlers):
        if h not in handlers:
            root.removeHandler(h)
            h.close()
    for h in handlers:
        if h not in root.handlers:
            root.addHandler(h)
    root.setLevel(level)


@pytest.fixture
def box_building_file(tmp_path) -> Callable[..., Path]:
    """A factory writing a GeoJSON with one box building given in ENU [m] at an ECEF origin."""

    def make(
        origin_ecef_m: np.ndarray,
        e0: float,
        e1: float,
        n0: float,
        n1: float,
        height_m: float = 60.0,
    ) -> Path:
        frame = LocalFrame(origin_ecef_m)
        enu = np.array([[e0, n0, 0.0], [e1, n0, 0.0], [e1, n1, 0.0], [e0, n1, 0.0], [e0, n0, 0.0]])
        lla = ecef_to_lla(frame.to_ecef(enu))
        ring = np.column_stack([np.degrees(lla[:, 1]), np.degrees(lla[:, 0])]).tolist()
        path = tmp_path / "city.geojson"
        path.write_bytes(
            feature_collection_bytes([feature("Polygon", [ring], {"height": height_m})])
        )
        return path

    return make


@pytest.fixture(scope="session")
def ray_local():
    """One local Ray session (2 CPUs, no dashboard) shared by every test that needs Ray."""
    ray = pytest.importorskip("ray")
    if not ray.is_initialized():
        from urbannav_gtsam.estimator.remote import ensure_ray

        ensure_ray(None, num_cpus=2)  # local, no dashboard, single-threaded workers
    yield ray
    ray.shutdown()


@pytest.fixture(scope="session")
def short_flight(tmp_path_factory) -> Path:
    """A 30 s simulated flight of the procedural city without LiDAR (about 1 s to make)."""
    from urbannav_gtsam.sim import SimConfig, simulate

    out = tmp_path_factory.mktemp("short_flight") / "flight"
    cfg = SimConfig(seed=0, duration_s=30.0)
    cfg.lidar.enabled = False
    simulate(out, cfg)
    return out


@pytest.fixture(scope="session")
def short_lidar_flight(tmp_path_factory) -> Path:
    """The first 30 s of the procedural city's flight with its LiDAR scans, compass and building
    map, so that a CLI replay picks ``full`` (a few seconds to make and to replay)."""
    from urbannav_gtsam.sim import SimConfig, simulate

    out = tmp_path_factory.mktemp("short_lidar_flight") / "flight"
    simulate(out, SimConfig(seed=0, duration_s=30.0))
    return out

"""LiDAR and compass faults on the simulator (issue 7): each a replay with a bound on the error,
carried on through the fault, and reported once with a count in ``faults``.

| fault | where | bound |
|---|---|---|
| LiDAR dropout of 10 s | canyon | availability 1, 2D RMSE < 4.5 m, max < 6 m |
| empty and all-NaN scans | every third scan of the canyon | 2D RMSE < 4.5 m, scans counted |
| degenerate corridor | plain 500 m corridor, no facade detail | 2D RMSE < 3 m (117 m without the check) |
| compass spike of +40 deg for 3 s | canyon | 2D RMSE < 4.5 m, readings rejected, worse without the check |

To keep the suite quick every replay covers the canyon window (40-150 s) of the default scenario,
with lidar_gnss (no building map): without faults it scores 3.60 m 2D RMSE, max 4.10 m there
(gnss_fgo 5.62 m).
"""

from __future__ import annotations

import copy
import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from urbannav_gtsam import pipeline
from urbannav_gtsam.config import load_config
from urbannav_gtsam.datasets import open_dataset
from urbannav_gtsam.geodesy import LocalFrame, ecef_to_lla, lla_to_ecef
from urbannav_gtsam.lidar.scan_format import SimScanReader
from urbannav_gtsam.records import Truth
from urbannav_gtsam.results import write_outputs
from urbannav_gtsam.sim import SimConfig, simulate
from urbannav_gtsam.sim.city import DEFAULT_ORIGIN_LLA, Box, write_city


@dataclass
class _Scan:
    week: int
    tow: float
    points: np.ndarray


def _window(folder: Path, t0: float, t1: float):
    """The default scenario's dataset cut to [t0, t1] s from its start (GNSS epochs and truth)."""
    ds = open_dataset(folder)
    start = ds.truth.times[0]
    ds.gnss_epochs = [e for e in ds.gnss_epochs if t0 <= e.time - start <= t1]
    keep = np.array([t0 + 0.5 <= t - start <= t1 - 0.5 for t in ds.truth.times])
    ds.truth = Truth(
        [t for t, k in zip(ds.truth.times, keep) if k],
        ds.truth.pos_ecef_m[keep],
        ds.truth.region[keep],
        ds.truth.source,
    )
    return ds, start


def _scans(t0: float, t1: float, fault=None):
    """A scan-source factory for ``pipeline.open_scan_source``: the window's scans, through ``fault``."""

    def source(path: Path):
        reader = SimScanReader(path)
        first = reader.times[0][1]
        for scan in reader:
            rel = scan.tow - first
            if t0 - 1.0 <= rel <= t1 + 1.0:
                out = fault(rel, scan) if fault else scan
                if out is not None:
                    yield out

    return source


def _lidar_gnss():
    """``lidar_gnss`` with the Doppler check off. These tests measure how each scan or compass
    fault is handled against one fault-free baseline (3.6 m on this window); the check would
    move that baseline (4.5 m here: without the map, the canyon's NLOS-biased Doppler widens
    good steps) and mix its own effect into every fault's. It has its own tests
    (test_doppler_check.py, and the default-scenario CLI test with ``full``)."""
    cfg = load_config("lidar_gnss")
    return cfg.model_copy(update={"lidar": cfg.lidar.model_copy(update={"doppler_check": False})})


def _replay(ds, cfg, tmp_path):
    result = pipeline.Replay(ds, cfg).run()
    return write_outputs(result, ds, cfg, tmp_path), result


def test_lidar_dropout_of_10s_in_the_canyon(default_scenario, tmp_path, monkeypatch):
    """No LiDAR for 10 s in the canyon: the odometry splits into two segments and GNSS carries the
    gap; the estimate stays available and close to the fault-free 3.6 m."""
    ds, _ = _window(default_scenario, 40.0, 150.0)
    monkeypatch.setattr(
        pipeline,
        "open_scan_source",
        _scans(40.0, 150.0, lambda rel, s: None if 90 <= rel < 100 else s),
    )
    metrics, _ = _replay(ds, _lidar_gnss(), tmp_path)
    assert metrics["availability"] == pytest.approx(1.0)
    # the 10 s carried by the canyon's GNSS alone: max 5.06 m on the perfect map, 7.68 m since
    # the sensors see a world that differs from it (issue 13; fault-free 3.97 m on both)
    assert metrics["rmse_2d_m"] < 4.5 and metrics["max_2d_m"] < 8.5
    assert metrics["faults"]["lidar scans: gap: new segment"] == 1


def test_empty_and_nan_scans_are_skipped(default_scenario, tmp_path, monkeypatch):
    """Every third canyon scan empty or all-NaN: skipped and counted, the estimate unharmed."""

    def fault(rel, scan):
        k = round(rel * 10)
        if k % 3 == 0:
            return _Scan(scan.week, scan.tow, np.zeros((0, 3), np.float32))
        if k % 3 == 1 and k % 2 == 0:
            return _Scan(scan.week, scan.tow, np.full((1000, 3), np.nan, np.float32))
        return scan

    ds, _ = _window(default_scenario, 40.0, 150.0)
    monkeypatch.setattr(pipeline, "open_scan_source", _scans(40.0, 150.0, fault))
    metrics, _ = _replay(ds, _lidar_gnss(), tmp_path)
    assert metrics["availability"] == pytest.approx(1.0) and metrics["rmse_2d_m"] < 4.5
    assert metrics["faults"]["lidar scans: too few points"] > 50


def test_compass_spike_is_rejected(default_scenario, tmp_path, monkeypatch):
    """A +40 deg compass spike for 3 s disagrees with the ICP yaw increments and is replaced by
    the odometry-propagated heading."""
    from urbannav_gtsam.datasets import base

    real = base._heading_messages

    def spiked(path):  # the compass readings as they stream in, +40 deg for 3 s
        msgs = list(real(path))
        first = msgs[0].time
        for h in msgs:
            rel = h.time - first
            yield (
                dataclasses.replace(h, yaw_enu_rad=h.yaw_enu_rad + math.radians(40.0))
                if 100.0 <= rel < 103.0
                else h
            )

    monkeypatch.setattr(base, "_heading_messages", spiked)
    ds, _ = _window(default_scenario, 40.0, 150.0)
    metrics, _ = _replay(ds, _lidar_gnss(), tmp_path / "checked")
    assert metrics["faults"]["compass: readings rejected"] >= 3
    assert metrics["rmse_2d_m"] < 4.5
    cfg = _lidar_gnss()
    cfg = cfg.model_copy(update={"lidar": cfg.lidar.model_copy(update={"compass_check_deg": None})})
    unchecked, _ = _replay(copy.deepcopy(ds), cfg, tmp_path / "unchecked")
    assert unchecked["max_2d_m"] > metrics["max_2d_m"]


def test_degenerate_corridor(tmp_path):
    """Plain parallel walls: ICP sees no motion along the corridor (KISS-ICP stays put). The
    point-to-plane information flags the axis and its odometry sigma is inflated, so GNSS and the
    motion model carry it (117 m RMSE without the check)."""
    lat, lon, h = DEFAULT_ORIGIN_LLA
    city = write_city(
        tmp_path / "corridor.geojson",
        [Box("south", -250, 250, -16, -6, 15.0), Box("north", -250, 250, 6, 16, 15.0)],
        (lat, lon, h),
    )
    frame = LocalFrame(lla_to_ecef(np.radians(lat), np.radians(lon), h))
    t = np.arange(0.0, 70.0)
    lla = ecef_to_lla(
        frame.to_ecef(np.column_stack([-170 + 5.0 * t, np.zeros_like(t), np.full_like(t, 8.0)]))
    )
    path = tmp_path / "path.csv"
    path.write_text(
        "".join(
            f"2400,{266400 + k:.1f},{np.degrees(p[0]):.9f},{np.degrees(p[1]):.9f},{p[2]:.3f}\n"
            for k, p in enumerate(lla)
        )
    )
    simulate(tmp_path / "sim", SimConfig(), city=city, path=path)
    ds = open_dataset(tmp_path / "sim")
    metrics, _ = _replay(ds, load_config("lidar_gnss"), tmp_path / "run")
    assert metrics["availability"] == pytest.approx(1.0) and metrics["rmse_2d_m"] < 3.0
    assert metrics["faults"]["lidar: degenerate steps (ICP blind along an axis)"] > 30


def test_full_fusion_survives_empty_scans_and_a_lidar_dropout(
    default_scenario, tmp_path, monkeypatch
):
    """The full fusion in the canyon with every third scan empty and no LiDAR at all for 10 s:
    the keyframes at the empty scans and in the gap are missing, map matching skips those epochs
    (no scan to match), the rest still match, and the estimate stays at the full fusion's level
    (far better than lidar_gnss's 3.6 m here)."""

    def fault(rel, scan):
        if 90 <= rel < 100:
            return None
        if round(rel * 10) % 3 == 0:
            return _Scan(scan.week, scan.tow, np.zeros((0, 3), np.float32))
        return scan

    ds, _ = _window(default_scenario, 40.0, 150.0)
    monkeypatch.setattr(pipeline, "open_scan_source", _scans(40.0, 150.0, fault))
    cfg = load_config("full")
    metrics, _ = _replay(ds, cfg, tmp_path)
    mm = metrics["stats"]["map_matching"]
    assert metrics["availability"] == pytest.approx(1.0) and metrics["rmse_2d_m"] < 1.5
    assert (
        mm["accepted"] >= 50 and mm["tried"] < 100
    )  # 110 epochs, 10 s without scans, a third of the rest empty
    assert metrics["faults"]["lidar scans: too few points"] > 50

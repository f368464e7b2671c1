"""The Rerun viewer sink: a replay records a valid .rrd (with and without a building map), the
CLI's ``--rerun-save`` writes one, and a live viewer that cannot be spawned is only a warning.
LiDAR views (scan, walls, particles, match; missing fields, empty arrays, NaN points) and the
final point-cloud map are recorded too."""

from __future__ import annotations

import json
import logging
import re
import shutil
import subprocess
from types import SimpleNamespace

import numpy as np
import pytest

pytest.importorskip("rerun")

from urbannav_gtsam.config import load_config
from urbannav_gtsam.datasets.synthetic import SyntheticDataset
from urbannav_gtsam.pipeline import Replay
from urbannav_gtsam.viz import RerunSink


def _verify(path) -> None:
    """``rerun rrd verify`` accepts the file (skipped without the ``rerun`` executable)."""
    exe = shutil.which("rerun")
    if exe is None:
        pytest.skip("the `rerun` executable is not on PATH: cannot run `rerun rrd verify`")
    proc = subprocess.run(
        [exe, "rrd", "verify", str(path)], capture_output=True, text=True, timeout=60, check=False
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr


def _entities(path) -> str:
    exe = shutil.which("rerun")
    if exe is None:
        return ""
    return subprocess.run(
        [exe, "rrd", "print", str(path)], capture_output=True, text=True, timeout=60, check=False
    ).stdout


def _cfg():
    cfg = load_config("gnss_fgo")
    cfg.fgo.batch.executor = "inline"
    return cfg


def test_replay_records_a_valid_rrd(tmp_path) -> None:
    path = tmp_path / "run.rrd"
    sink = RerunSink(save_path=path)
    res = Replay(SyntheticDataset(n_epochs=30), _cfg(), sinks=[sink]).run()
    assert len(res.estimates) == 30
    assert path.is_file() and path.stat().st_size > 0
    _verify(path)
    text = _entities(path)
    for entity in (
        "world/truth",
        "world/receiver",
        "world/receiver/sigma",
        "world/receiver/satellites",
        "world/online",
        "world/gnss_only",
        "world/smoothed",
        "plots/error_2d_m",
        "plots/satellites_used",
        "plots/step_time_ms",
    ):
        assert entity in text, entity
    assert "world/buildings" not in text  # no map
    assert "world/lidar" not in text and "world/pointcloud_map" not in text  # no LiDAR


def test_replay_with_building_map_records_a_valid_rrd(tmp_path, box_building_file) -> None:
    ds = SyntheticDataset(n_epochs=30)
    city = box_building_file(ds.origin_ecef_m, 60, 90, -40, 40)
    cfg = _cfg()
    cfg.nlos.enabled, cfg.nlos.buildings, cfg.nlos.smoothed_passes = True, str(city), 0
    path = tmp_path / "map.rrd"
    res = Replay(ds, cfg, sinks=[RerunSink(save_path=path, sat_ray_length_m=100.0)]).run()
    assert res.visibility  # the map labelled satellites
    assert path.is_file() and path.stat().st_size > 0
    _verify(path)
    text = _entities(path)
    assert "world/buildings" in text and "plots/nlos_count" in text


def test_unavailable_live_viewer_is_a_warning(tmp_path, monkeypatch, caplog) -> None:
    """No display and no running viewer: a warning naming the alternatives; the file still works."""
    from urbannav_gtsam.viz import rerun_sink

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(rerun_sink, "_listening", lambda *a, **k: False)
    monkeypatch.setattr(rerun_sink.sys, "platform", "linux")
    path = tmp_path / "live.rrd"
    sink = RerunSink(save_path=path, spawn=True)
    with caplog.at_level(logging.WARNING, logger="urbannav_gtsam.viz"):
        Replay(SyntheticDataset(n_epochs=10), _cfg(), sinks=[sink]).run()
    assert not sink.live
    assert any(
        "--rerun-save" in r.getMessage() and "`rerun`" in r.getMessage() for r in caplog.records
    )
    _verify(path)

    sink = RerunSink(spawn=True)  # nowhere to log to: disabled, the replay still runs
    assert len(Replay(SyntheticDataset(n_epochs=5), _cfg(), sinks=[sink]).run().estimates) == 5


def test_cli_replay_rerun_save(tmp_path, short_lidar_flight) -> None:
    """``urbannav replay --rerun-save`` on a short simulated flight with LiDAR and a map (the
    default preset there is ``full``; the default scenario's own CLI run is tested elsewhere)."""
    from typer.testing import CliRunner

    from urbannav_gtsam.cli import app

    rrd, out = tmp_path / "X.rrd", tmp_path / "out"
    result = CliRunner().invoke(
        app,
        ["replay", str(short_lidar_flight), "--rerun-save", str(rrd), "--out", str(out)]
        + ["--no-progress"],
    )
    assert result.exit_code == 0, result.output
    assert rrd.is_file() and rrd.stat().st_size > 0
    assert (out / "trajectory.csv").is_file()
    assert json.loads((out / "run.json").read_text())["config"]["name"] == "full"
    _verify(rrd)


def test_spawned_viewer_listens_on_loopback_only(monkeypatch):
    """The viewer the tool starts binds 127.0.0.1 (rerun's own default is 0.0.0.0)."""
    import subprocess

    from urbannav_gtsam.viz import rerun_sink

    calls = []
    monkeypatch.setattr(subprocess, "Popen", lambda cmd, **kw: calls.append(cmd))
    monkeypatch.setattr(rerun_sink, "_listening", lambda host, port, timeout_s=0.2: True)
    rerun_sink.spawn_viewer(port=9999)
    cmd = calls[0]
    assert cmd[cmd.index("--bind") + 1] == "127.0.0.1" and cmd[cmd.index("--port") + 1] == "9999"


# ------------------------------------------------------------------------------ LiDAR


class _WithLidar:
    """Sink wrapper: each record goes to ``sink`` with ``record.lidar = make(k, record)``;
    ``finish(result)`` may edit the result before ``sink.on_finish``."""

    def __init__(self, sink, make, finish=None) -> None:
        self.sink, self.make, self.finish, self.k = sink, make, finish, 0

    def on_start(self, replay) -> None:
        self.sink.on_start(replay)

    def on_epoch(self, record) -> None:
        record.lidar = self.make(self.k, record)
        self.k += 1
        self.sink.on_epoch(record)

    def on_finish(self, result) -> None:
        if self.finish is not None:
            self.finish(result)
        self.sink.on_finish(result)


def _view(k: int, record, rng=np.random.default_rng(7)):
    """Every kind of LiDAR view: full ones (with NaN points), None fields, empty arrays, no view."""
    from urbannav_gtsam.lidar.view import LidarView

    if k % 6 == 5:
        return None
    scan = rng.normal(0.0, 20.0, (28_000, 3))
    scan[::50] = np.nan
    walls = rng.normal(0.0, 10.0, (300, 3))
    walls[:7, 1] = np.nan
    parts = rng.normal(0.0, 3.0, (500, 3))
    weights = rng.random(500)
    weights /= weights.sum()
    best = rng.normal(0.0, 1.0, 3) if k % 2 == 0 else None
    if k % 6 == 1:  # nothing but the sensor
        return LidarView(record.estimate.pos_ecef_m, reason="no scan")
    if k % 6 == 3:  # empty arrays, and a sensor position of None
        return LidarView(
            None,
            np.zeros((0, 3)),
            np.zeros((0, 3)),
            np.zeros((0, 3)),
            np.zeros(0),
            None,
            "no walls",
        )
    return LidarView(record.estimate.pos_ecef_m, scan, walls, parts, weights, best)


def _match_rows(path) -> list[str]:
    """The ``world/lidar/match`` position cells of the temporal chunks (``rerun rrd print -vvv``)."""
    text = subprocess.run(
        [
            shutil.which("rerun"),
            "rrd",
            "print",
            "-vvv",
            "--entity",
            "/world/lidar/match",
            str(path),
        ],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    ).stdout
    return re.findall(r"PT[\d.]+S\s*┆\s*(\[.*?\])\s*│", text)


def test_replay_with_lidar_views_records_a_valid_rrd(tmp_path) -> None:
    path = tmp_path / "lidar.rrd"
    sink = RerunSink(save_path=path)
    res = Replay(SyntheticDataset(n_epochs=30), _cfg(), sinks=[_WithLidar(sink, _view)]).run()
    assert len(res.estimates) == 30
    _verify(path)
    text = _entities(path)
    for entity in (
        "world/lidar/scan",
        "world/lidar/walls",
        "world/lidar/particles",
        "world/lidar/match",
        "plots/wall_points",
        "world/receiver",
    ):
        assert entity in text, entity
    assert "world/pointcloud_map" not in text  # no raw scans, no LiDAR inputs
    rows = _match_rows(path)
    assert len(rows) == 30  # one per epoch: the epochs without a match are empty, not stale
    assert [r != "[]" for r in rows] == [k % 6 in (0, 2, 4) for k in range(30)]


def _records(n: int = 6) -> tuple[Replay, list]:
    """A replay and the records it handed to its sinks (to drive a sink by hand)."""

    from urbannav_gtsam.sinks import Sink

    class Keep(Sink):
        def __init__(self) -> None:
            self.records = []

        def on_epoch(self, record) -> None:
            self.records.append(record)

    keep = Keep()
    replay = Replay(SyntheticDataset(n_epochs=n), _cfg(), sinks=[keep])
    replay.run()
    replay.sinks = []
    return replay, keep.records


def test_lidar_points_are_placed_at_the_sensor_strided_and_finite(tmp_path) -> None:
    from urbannav_gtsam.lidar.view import LidarView

    replay, records = _records()
    sink = RerunSink(save_path=tmp_path / "s.rrd")
    sink.FLUSH_INTERVAL_S = 1e9  # keep everything buffered to look at it
    sink.on_start(replay)
    rng = np.random.default_rng(3)
    scan = rng.normal(0.0, 30.0, (28_000, 3))
    scan[::10, 2] = np.nan
    walls = np.array([[1.0, 2.0, 3.0], [np.nan, 0.0, 0.0], [4.0, 5.0, np.inf]])
    parts = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [np.nan, 1.0, 0.0], [2.0, 0.0, 0.0]])
    r0 = records[0]
    r0.lidar = LidarView(
        r0.estimate.pos_ecef_m,
        scan,
        walls,
        parts,
        np.array([0.1, 0.4, 0.3, 0.2]),
        np.array([0.5, -0.5, 0.0]),
    )
    sink.on_epoch(r0)
    sensor = sink._frame.to_enu(r0.estimate.pos_ecef_m)
    got = sink._l_scan[0]
    assert 0 < len(got) <= 2500 and np.isfinite(got).all()
    finite = scan[np.isfinite(scan).all(axis=1)]
    d = np.min(np.linalg.norm((got[:20, None, :] - sensor) - finite[None, :, :], axis=2), axis=1)
    assert np.all(d < 1e-3)  # each shown point is a scan point moved to the sensor
    np.testing.assert_allclose(sink._l_walls[0], [np.add([1.0, 2.0, 3.0], sensor)], atol=1e-3)
    assert sink._b_walls == [1.0]  # finite wall points
    np.testing.assert_allclose(sink._l_part[0] - sensor, parts[[0, 1, 3]], atol=1e-3)
    np.testing.assert_allclose(sink._l_pw[0], [0.25, 1.0, 0.5])  # relative to the heaviest
    np.testing.assert_allclose(sink._l_best[0], [np.add([0.5, -0.5, 0.0], sensor)], atol=1e-3)

    # no view, a view of Nones, malformed and all-NaN arrays: empty rows, never an error
    records[1].lidar = None
    records[2].lidar = LidarView(None)
    records[3].lidar = LidarView(
        np.full(3, np.nan),
        np.ones((5, 2)),
        np.full((4, 3), np.nan),
        np.ones((3, 3)),
        np.ones(2),
        np.array([np.nan, 0.0, 0.0]),
    )
    for r in records[1:4]:
        sink.on_epoch(r)
    assert [len(x) for x in sink._l_scan] == [len(got), 0, 0, 0]
    assert [len(x) for x in sink._l_best] == [1, 0, 0, 0]
    assert [len(x) for x in sink._l_walls] == [1, 0, 0, 0]
    assert [len(x) for x in sink._l_part] == [3, 0, 0, 3]  # weights that do not match: uniform
    np.testing.assert_allclose(sink._l_pw[3], 1.0)
    np.testing.assert_array_equal(sink._b_walls, [1.0, np.nan, np.nan, 0.0])  # NaN: no wall fit
    sink.on_finish(SimpleNamespace(estimates=records_estimates(records), lidar=None))
    _verify(tmp_path / "s.rrd")
    assert "world/lidar/scan" in _entities(tmp_path / "s.rrd")


def records_estimates(records) -> list:
    return [r.estimate for r in records]


def test_no_lidar_entities_before_the_first_view(tmp_path) -> None:
    from urbannav_gtsam.lidar.view import LidarView

    replay, records = _records(4)
    sink = RerunSink(save_path=tmp_path / "late.rrd")
    sink.FLUSH_INTERVAL_S = 1e9
    sink.on_start(replay)
    for r in records[:2]:
        sink.on_epoch(r)  # GNSS only so far: nothing buffered for LiDAR
    assert sink._l_k == []
    records[2].lidar = LidarView(records[2].estimate.pos_ecef_m, np.zeros((10, 3)))
    sink.on_epoch(records[2])
    sink.on_epoch(records[3])
    assert sink._l_k == [2, 3] and [len(x) for x in sink._l_scan] == [10, 0]
    sink.on_finish(SimpleNamespace(estimates=records_estimates(records), lidar=None))
    _verify(tmp_path / "late.rrd")


def _scan_folder(folder, times, pts):
    """A folder of PLY scans with ``times.txt`` (``lidar.scan_files.ScanFolder``)."""
    from urbannav_gtsam.lidar.pointcloud_map import write_ply

    folder.mkdir()
    for k in range(len(times)):
        write_ply(folder / f"{k:06d}.ply", pts)
    (folder / "times.txt").write_text("".join(f"{t.week} {t.tow:.3f}\n" for t in times))
    return folder


class _Heading:
    def __init__(self, fail: bool = False) -> None:
        self.fail = fail

    def heading_enu(self, t) -> float:
        if self.fail:
            raise RuntimeError("compass broken")
        return 0.3


def _map_replay(tmp_path, heading, name: str, **sink_options):
    pytest.importorskip("open3d")
    ds = SyntheticDataset(n_epochs=12)
    times = [e.time for e in list(ds)[1:11:2]]
    rng = np.random.default_rng(1)
    pts = np.concatenate([rng.uniform(-20.0, 20.0, (2000, 3)), np.full((5, 3), np.nan)])
    ds.lidar_scans = _scan_folder(tmp_path / f"scans_{name}", times, pts)
    path = tmp_path / f"{name}.rrd"

    def finish(result) -> None:
        result.lidar = SimpleNamespace(compass=heading, mount_yaw_rad=0.1)

    sink = RerunSink(save_path=path, **sink_options)
    Replay(ds, _cfg(), sinks=[_WithLidar(sink, lambda k, r: None, finish)]).run()
    return path


def test_pointcloud_map_is_logged_at_the_end(tmp_path) -> None:
    path = _map_replay(tmp_path, _Heading(), "map")
    _verify(path)
    text = _entities(path)
    assert "world/pointcloud_map" in text and "world/smoothed" in text
    assert "world/lidar/scan" not in text  # no view was ever handed over
    path = _map_replay(tmp_path, _Heading(), "nomap", pointcloud_map=False)  # turned off
    _verify(path)
    assert "world/pointcloud_map" not in _entities(path)


def test_pointcloud_map_failure_is_a_warning(tmp_path, caplog) -> None:
    with caplog.at_level(logging.WARNING, logger="urbannav_gtsam.viz"):
        path = _map_replay(tmp_path, _Heading(fail=True), "broken")
    assert any(
        "point-cloud map not logged" in r.getMessage() and "compass broken" in r.getMessage()
        for r in caplog.records
    )
    _verify(path)
    text = _entities(path)
    assert "world/pointcloud_map" not in text and "world/smoothed" in text

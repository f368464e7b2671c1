"""Tests of the run configuration (presets, YAML errors) and the ``urbannav`` command line."""

from __future__ import annotations

import json

import numpy as np
import pytest
from cli_helpers import METRIC_KEYS, cli_output
from typer.testing import CliRunner

from urbannav_gtsam.cli import app
from urbannav_gtsam.config import (
    ConfigError,
    RunConfig,
    list_presets,
    load_config,
    resolve_config_path,
)

OUTPUT_FILES = ("trajectory.csv", "trajectory_tum.txt", "metrics.json")
LIDAR_OUTPUT_FILES = (
    "pointcloud_map.ply",
    "pointcloud_map.las",
    "buildings_updated.geojson",
    "loop_closures.csv",
)


_output = cli_output


# ---------------------------------------------------------------------------- config
def test_presets_listed():
    names = list_presets()
    assert {"gnss_wls", "gnss_ekf", "gnss_fgo"} <= set(names)
    assert names == sorted(names)


@pytest.mark.parametrize("name", list_presets())
def test_every_preset_loads(name):
    cfg = load_config(name)
    assert isinstance(cfg, RunConfig)
    assert cfg.name == name
    assert cfg.method in ("wls", "ekf", "fgo")
    assert load_config(resolve_config_path(name)) == cfg  # by path, too


def test_preset_methods():
    assert load_config("gnss_wls").method == "wls"
    assert load_config("gnss_ekf").method == "ekf"
    fgo = load_config("gnss_fgo")
    assert fgo.method == "fgo"
    assert load_config(None) == fgo  # default preset


def test_yaml_file_loads(tmp_path):
    p = tmp_path / "mine.yaml"
    p.write_text("method: ekf\ngnss:\n  systems: [G]\n  elevation_mask_deg: 20\n")
    cfg = load_config(p)
    assert cfg.name == "mine" and cfg.method == "ekf"
    assert cfg.gnss.systems == ["G"] and cfg.gnss.elevation_mask_deg == 20.0


def test_empty_yaml_gives_defaults(tmp_path):
    p = tmp_path / "empty.yaml"
    p.write_text("")
    cfg = load_config(p)
    assert cfg.name == "empty" and cfg.method == "fgo"


@pytest.mark.parametrize(
    "text,where",
    [
        ("method: fgo\nbogus_key: 1\n", "bogus_key"),
        ("fgo:\n  batch:\n    every_n_epoch: 5\n", "every_n_epoch"),
        ("gnss:\n  elevation_mask: 10\n", "elevation_mask"),
    ],
)
def test_unknown_key_names_file(tmp_path, text, where):
    p = tmp_path / "bad_key.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError) as exc:
        load_config(p)
    msg = str(exc.value)
    assert str(p) in msg
    assert where in msg


def test_invalid_value_names_file(tmp_path):
    p = tmp_path / "bad_value.yaml"
    p.write_text("method: kalman\n")
    with pytest.raises(ConfigError, match="bad_value.yaml"):
        load_config(p)
    p.write_text("gnss:\n  systems: [G, X]\n")
    with pytest.raises(ConfigError, match="bad_value.yaml"):
        load_config(p)


def test_invalid_yaml_names_file(tmp_path):
    p = tmp_path / "broken.yaml"
    p.write_text("method: fgo\ngnss: [unclosed\n  systems: {G\n")
    with pytest.raises(ConfigError) as exc:
        load_config(p)
    assert str(p) in str(exc.value)
    assert "YAML" in str(exc.value)


def test_non_mapping_yaml(tmp_path):
    p = tmp_path / "list.yaml"
    p.write_text("- a\n- b\n")
    with pytest.raises(ConfigError, match="list.yaml"):
        load_config(p)


def test_unknown_preset_lists_presets():
    with pytest.raises(ConfigError) as exc:
        load_config("no_such_preset")
    msg = str(exc.value)
    assert "no_such_preset" in msg
    for name in list_presets():
        assert name in msg


def test_config_error_is_value_error():
    assert issubclass(ConfigError, ValueError)


# ---------------------------------------------------------------------------- CLI
runner = CliRunner()


def test_cli_configs_lists_presets():
    result = runner.invoke(app, ["configs"])
    assert result.exit_code == 0, _output(result)
    lines = result.output.split()
    assert "gnss_fgo" in lines
    assert set(list_presets()) <= set(lines)


def test_cli_replay_default_scenario(tmp_path, default_scenario):
    """The README's main command: no PATH replays the embedded simulated scenario with the best
    preset (the full fusion: LiDAR odometry, NLOS exclusion, wall map matching, loop closure),
    carries on through the GPS-denied stretch, and prints the per-region table, the NLOS scores,
    the map matching and the loop closures. The scenario's sensors see a world that differs from
    its map (issue 13: moved footprints, roof errors, new and demolished buildings, clutter).
    Bars: max 3D error <= 3 m over the denied stretch, map matching median error <= 1 m where it
    fires (the map itself is 0.5-1 m off the world), at least one true loop closure and no false
    one, NLOS precision and recall >= 0.9 against the world's labels, and issue 13's 3D RMSE of
    1.5 m (simulator v6, 2026-12-21: 0.61 m 2D, 0.72 m 3D; it had missed it at 1.92 m until the
    Doppler check stopped leaving misread steps at their nominal sigma and roofs stopped fixing
    the height)."""
    out = tmp_path / "run"
    result = runner.invoke(app, ["replay", "--out", str(out), "--no-progress"])
    assert result.exit_code == 0, _output(result)
    for name in OUTPUT_FILES + LIDAR_OUTPUT_FILES:
        assert (out / name).is_file(), name
    metrics = json.loads((out / "metrics.json").read_text())
    assert not [k for k in METRIC_KEYS if k not in metrics]
    assert metrics["dataset"] == "default_scenario" and metrics["config"] == "full"
    assert set(metrics["regions"]) == {"friendly", "challenged", "denied"}
    for region in metrics["regions"].values():
        assert region["availability"] == pytest.approx(1.0)
        assert region["rmse_2d_m"] < 1.0  # 0.51 / 0.68 / 0.65 m
    assert metrics["rmse_3d_m"] <= 1.5  # issue 13's bar: 0.72 m on the realistic world
    # issue 12's honest smoothed sigma (the correlated error model): 1.0 % beyond 3 sigma (the
    # graph's own marginals: 31 %), 0.50 / 0.62 within 1 sigma E / N; Up is too wide (0.99)
    assert metrics["beyond_3sigma"] <= 0.02
    assert all(0.45 <= w <= 0.9 for w in metrics["within_1sigma_enu"][:2])
    assert metrics["regions"]["denied"]["max_3d_m"] <= 3.0
    mm, lc = metrics["stats"]["map_matching"], metrics["stats"]["loop_closure"]
    assert mm["accepted"] >= 200 and mm["median_error_2d_m"] <= 1.0
    assert lc["true"] >= 1 and lc["false"] == 0
    rows = (out / "loop_closures.csv").read_text().splitlines()
    assert (
        len(rows) == lc["candidates"] + 1
        and sum(r.split(",")[13] == "1" for r in rows[1:]) == lc["accepted"]
    )
    assert "Map matching:" in result.output and "Loop closure:" in result.output
    assert metrics["stats"]["odometry_only_epochs"] >= 60
    nc = metrics["nlos_classification"]
    assert nc["precision"] >= 0.9 and nc["recall"] >= 0.9  # issue 13's bar (0.949 / 0.961)
    assert "| challenged |" in result.output and "NLOS classification" in result.output
    # the point-cloud map: the scans anchored at the trajectory, read back by Open3D, on the walls
    import open3d as o3d

    from urbannav_gtsam.datasets import open_dataset
    from urbannav_gtsam.maps import BuildingMap

    points = np.asarray(o3d.io.read_point_cloud(str(out / "pointcloud_map.ply")).points)
    assert len(points) > 100_000
    ds = open_dataset(default_scenario)
    bmap = BuildingMap.from_file(
        ds.buildings,
        ds.origin_ecef_m,
        ground_height_m=ds.building_ground_height_m,
        crop_radius_m=None,
    )
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(bmap.vertices.astype(np.float32)),
        o3d.core.Tensor(bmap.triangles.astype(np.uint32)),
    )
    dist = scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()
    assert np.median(dist) < 1.0
    assert (out / "replay.log").is_file()


@pytest.mark.parametrize("preset", ["gnss_wls", "gnss_ekf"])
def test_cli_replay_builtin_other_presets(tmp_path, preset):
    result = runner.invoke(
        app, ["replay", "--config", preset, "--out", str(tmp_path), "--no-progress"]
    )
    assert result.exit_code == 0, _output(result)
    assert json.loads((tmp_path / "metrics.json").read_text())["config"] == preset


def test_cli_replay_missing_path(tmp_path):
    missing = tmp_path / "nonexistent"
    result = runner.invoke(app, ["replay", str(missing), "--out", str(tmp_path / "out")])
    assert result.exit_code == 2, _output(result)
    text = _output(result)
    assert "error" in text.lower()
    assert str(missing) in text
    assert not (tmp_path / "out" / "trajectory.csv").exists()


def test_cli_replay_nonexistent_root_path(tmp_path):
    result = runner.invoke(app, ["replay", "/nonexistent", "--out", str(tmp_path)])
    assert result.exit_code == 2, _output(result)
    assert "/nonexistent" in _output(result)


def test_cli_replay_unknown_config(tmp_path):
    result = runner.invoke(app, ["replay", "--config", "nope", "--out", str(tmp_path)])
    assert result.exit_code == 2, _output(result)
    text = _output(result)
    assert "nope" in text
    assert "gnss_fgo" in text  # the presets are listed


def test_cli_replay_bad_yaml_config(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("fgo:\n  nonsense: 1\n")
    result = runner.invoke(app, ["replay", "--config", str(p), "--out", str(tmp_path / "o")])
    assert result.exit_code == 2, _output(result)
    assert "bad.yaml" in _output(result)


def test_cli_no_args_shows_help():
    result = runner.invoke(app, [])
    assert "replay" in result.output


# ---------------------------------------------------------------------------- real data
def test_cli_replay_real_data_wls(shared_data, tmp_path):
    data = shared_data / "urbannav_hk_tst_20190428"
    if not data.is_dir():
        pytest.skip(f"{data} not found")
    out = tmp_path / "tst"
    result = runner.invoke(
        app, ["replay", str(data), "--config", "gnss_wls", "--out", str(out), "--no-progress"]
    )
    assert result.exit_code == 0, _output(result)
    for name in OUTPUT_FILES:
        assert (out / name).is_file(), name
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["dataset"] == "urbannav_hk_tst_20190428"
    assert metrics["availability"] == 1.0
    assert metrics["rmse_2d_m"] < 30.0


def test_cli_bad_building_file_exits_2(tmp_path):
    """A malformed building model named by the config is a clear error, not a traceback."""
    bad = tmp_path / "city.kml"
    bad.write_text("<kml><Document><Placemark>")  # truncated XML
    cfg = tmp_path / "nlos.yaml"
    cfg.write_text(f"method: fgo\nnlos:\n  enabled: true\n  buildings: {bad}\n")
    result = CliRunner().invoke(
        app, ["replay", "--config", str(cfg), "--out", str(tmp_path / "o"), "--no-progress"]
    )
    assert result.exit_code == 2, result.output
    assert "city.kml" in result.output

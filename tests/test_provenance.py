"""No truth in the loop, and the provenance of every input (issue 13).

Small synthetic checks of the calibration pass (time offset, mount yaw), the calibration file,
the Doppler heading alignment, the provenance record and the evaluate marking; and on the real
TST drive (skipped without ../shared/data): the moved-truth check -- a copy of the drive whose
truth files are moved 50 m north and whose orientations are turned 30 deg replays to the same
trajectory with every preset that runs there, and the presets that cannot run there refuse.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from urbannav_gtsam.lidar.config import LidarConfig
from urbannav_gtsam.lidar.heading_alignment import GnssAlignedHeading
from urbannav_gtsam.lidar.odometry import PrecomputedOdometry, rot_z, unaligned_step
from urbannav_gtsam.lidar.self_calibration import (
    CalibrationFileError,
    DopplerTrack,
    estimate_mount_yaw,
    estimate_time_offset,
    read_calibration_file,
    write_calibration_file,
)
from urbannav_gtsam.provenance import truth_banner
from urbannav_gtsam.records import SECONDS_PER_WEEK, GpsTime

TST = "urbannav_hk_tst_20190428"
REF = GpsTime(2051, 46700.0)


def _drive(n_s: float = 200.0, mount_deg: float = 0.0, rate_hz: float = 10.0):
    """A car on a wavy road with stops: (times [s], ENU positions (N,3), course [rad] (N,),
    sensor-to-ENU rotations (N,3,3) with the sensor turned ``mount_deg`` from the course)."""
    t = np.arange(0.0, n_s, 1.0 / rate_hz)
    speed = np.clip(6.0 * np.sin(2 * np.pi * t / 60.0) + 4.0, 0.0, None)  # stops and starts
    course = 0.3 * np.sin(2 * np.pi * t / 90.0)
    vel = np.stack([speed * np.cos(course), speed * np.sin(course), 0 * t], 1)
    pos = np.cumsum(vel, axis=0) / rate_hz
    rots = np.array([rot_z(c + math.radians(mount_deg)) for c in course])
    return t, pos, course, rots, vel


def _odometry(t, pos, rots, world_turn_deg: float = 0.0, time_offset_s: float = 0.0):
    """Poses in a world frame turned ``world_turn_deg`` from ENU, stamped ``time_offset_s`` late."""
    w = rot_z(-math.radians(world_turn_deg))
    return PrecomputedOdometry(
        REF.add(-time_offset_s),
        t,
        (w @ (pos - pos[0]).T).T,
        np.einsum("ij,njk->nik", w, rots),
        source="synthetic",
    )


def _track(t, vel, every: int = 10, noise: float = 0.05, seed: int = 0) -> DopplerTrack:
    rng = np.random.default_rng(seed)
    idx = np.arange(0, len(t), every)
    v = vel[idx] + rng.normal(0.0, noise, (len(idx), 3))
    abs_t = REF.week * SECONDS_PER_WEEK + REF.tow + t[idx]
    return DopplerTrack(abs_t, v, np.full(len(idx), noise))


def test_time_offset_from_odometry_and_doppler_speed() -> None:
    """Odometry stamped 2.8 s off: the speed cross-check finds the offset to a tenth of a second."""
    t, pos, _, rots, vel = _drive()
    odom = _odometry(t, pos, rots, world_turn_deg=40.0, time_offset_s=2.8)
    found = estimate_time_offset(odom, _track(t, vel))
    assert found.method == "estimated_from_data"
    assert found.value == pytest.approx(2.8, abs=0.1)
    assert (
        found.details["cost_at_zero_offset_mps"] > found.details["median_abs_speed_difference_mps"]
    )


def test_mount_yaw_from_direction_of_travel() -> None:
    """A sensor turned 2.5 deg from the course, and one facing backwards (182.5 deg): both found
    from the odometry alone, and the Doppler course check agrees."""
    for mount in (2.5, 182.5):
        t, pos, _, rots, vel = _drive(mount_deg=mount)
        odom = _odometry(t, pos, rots, world_turn_deg=-30.0)
        found = estimate_mount_yaw(odom, _track(t, vel))
        assert found.value == pytest.approx(mount, abs=0.3)
        assert found.details["sensor_x_points_backwards"] is (mount > 90)
        check = found.details["doppler_check_deg"]
        assert math.cos(math.radians(check - mount)) > math.cos(math.radians(0.5))


def test_calibration_file_round_trip_and_errors(tmp_path: Path) -> None:
    t, pos, _, rots, vel = _drive()
    odom = _odometry(t, pos, rots, time_offset_s=-1.0)
    values = {"odometry_time_offset_s": estimate_time_offset(odom, _track(t, vel))}
    path = write_calibration_file(tmp_path / "calib.yaml", values, "synthetic")
    back = read_calibration_file(path)
    assert back["odometry_time_offset_s"].value == values["odometry_time_offset_s"].value
    assert back["odometry_time_offset_s"].method == "calibration_file"
    assert back["odometry_time_offset_s"].details["estimated_by"] == "estimated_from_data"
    bad = tmp_path / "bad.yaml"
    bad.write_text("values: {odometry_time_offset_s: {value: soon}}\n")
    with pytest.raises(CalibrationFileError, match="bad.yaml.*not a number"):
        read_calibration_file(bad)
    with pytest.raises(CalibrationFileError, match="missing.yaml"):
        read_calibration_file(tmp_path / "missing.yaml")


def test_truth_compass_is_no_longer_a_setting() -> None:
    with pytest.raises(ValidationError, match="oracle_heading"):
        LidarConfig(compass="simulated_from_truth")
    assert LidarConfig().oracle_heading is False and LidarConfig().compass == "auto"


def test_doppler_alone_aligns_the_heading() -> None:
    """No fixes at all: the Doppler directions of travel pin the world -> ENU turn (40 deg)."""
    t, pos, course, rots, vel = _drive()
    odom = _odometry(t, pos, rots, world_turn_deg=40.0)
    h = GnssAlignedHeading(odom, use_doppler=True)
    track = _track(t, vel, noise=0.1)
    for ts, v, s in zip(track.t_s, track.vel_enu_mps, track.sigma_h_mps):
        tt = GpsTime(REF.week, float(ts - REF.week * SECONDS_PER_WEEK))
        h.add_velocity(tt, v, float(s))
    probe = REF.add(150.0)
    assert h.covers(probe)
    assert h.offset_deg(probe) == pytest.approx(40.0, abs=0.5)
    k = int(np.searchsorted(t, 150.0))
    assert math.degrees(h.heading_enu(probe) - course[k]) == pytest.approx(0.0, abs=0.5)
    smooth = h.smoothed()
    assert smooth.covers(REF.add(5.0))  # the smoothed offset reaches back to the start
    assert smooth.offset_deg(REF.add(5.0)) == pytest.approx(40.0, abs=0.5)
    assert not hasattr(smooth, "add_fix")


def test_short_steps_need_no_heading() -> None:
    t, pos, _, rots, _ = _drive()
    odom = _odometry(t, pos, rots)
    stop = float(t[np.argmin(np.linalg.norm(np.gradient(pos, axis=0), axis=1))])
    found = unaligned_step(odom, REF.add(stop - 0.05), REF.add(stop + 0.05), 1.0)
    assert found is not None and np.allclose(found[0][:2], 0.0)
    assert unaligned_step(odom, REF.add(10.0), REF.add(11.0), 1.0) is None  # moving: 8 m
    assert unaligned_step(odom, REF.add(10.0), REF.add(11.0), None) is None


def test_replay_provenance_of_a_synthetic_run(tmp_path: Path) -> None:
    """The built-in synthetic scenario: simulated GNSS, no truth in the loop, in run.json and
    metrics.json; no banner."""
    from urbannav_gtsam.config import load_config
    from urbannav_gtsam.datasets import SyntheticDataset
    from urbannav_gtsam.pipeline import Replay
    from urbannav_gtsam.results import write_outputs

    ds = SyntheticDataset()
    ds.gnss_epochs = ds.gnss_epochs[:30]
    cfg = load_config("gnss_fgo")
    result = Replay(ds, cfg).run()
    metrics = write_outputs(result, ds, cfg, tmp_path)
    run = json.loads((tmp_path / "run.json").read_text())
    for doc in (metrics, run):
        assert doc["truth_in_loop"] is False
        assert doc["inputs"]["gnss"]["kind"] == "simulated"
        assert doc["inputs"]["heading"] is None and doc["inputs"]["calibration"] == {}
    assert truth_banner(result.provenance) is None


def test_banner_and_evaluate_mark_oracle_runs(tmp_path: Path) -> None:
    from urbannav_gtsam.evaluate import TRUTH_IN_LOOP_MARK, load_run

    prov = {
        "truth_in_loop": True,
        "inputs": {"heading": {"kind": "derived_from_truth"}, "calibration": {}},
    }
    assert "TRUTH IN THE LOOP: heading" in truth_banner(prov)
    run = tmp_path / "oracle"
    run.mkdir()
    (run / "metrics.json").write_text(json.dumps({"config": "lidar_gnss", "truth_in_loop": True}))
    assert load_run(run).name == "lidar_gnss" + TRUTH_IN_LOOP_MARK


# ---- the real TST drive ---------------------------------------------------------------------
def _moved_copy(src: Path, dst: Path, north_m: float = 50.0, turn_deg: float = 30.0) -> Path:
    """``src`` with its groundtruth/ rewritten: LLH moved ``north_m`` north, the TUM orientations
    turned ``turn_deg`` about Up (positions moved too); every other folder a symlink."""
    dst.mkdir()
    for child in src.iterdir():
        if child.name != "groundtruth":
            (dst / child.name).symlink_to(child)
    gt = dst / "groundtruth"
    gt.mkdir()
    dlat = math.degrees(north_m / 6_378_137.0)
    lines = []
    for line in (src / "groundtruth" / "span_cpt_llh.csv").read_text().splitlines():
        v = line.split(",")
        if len(v) == 5:
            v[2] = f"{float(v[2]) + dlat:.9f}"
        lines.append(",".join(v))
    (gt / "span_cpt_llh.csv").write_text("\n".join(lines) + "\n")
    half = math.radians(turn_deg) / 2
    qz = np.array([0.0, 0.0, math.sin(half), math.cos(half)])  # x y z w
    out = []
    for line in (src / "groundtruth" / "span_cpt_local_tum.txt").read_text().splitlines():
        tokens = line.split()
        v = [float(x) for x in tokens]
        x, y, z, w = v[4:8]
        a, b, c, d = qz[3], qz[0], qz[1], qz[2]  # q_turn * q (w, x, y, z Hamilton)
        q = (
            b * w + a * x + c * z - d * y,
            a * y - b * z + c * w + d * x,
            a * z + b * y - c * x + d * w,
            a * w - b * x - c * y - d * z,
        )
        out.append(" ".join([tokens[0], *(f"{u:.9g}" for u in [v[1], v[2] + north_m, v[3], *q])]))
    (gt / "span_cpt_local_tum.txt").write_text("\n".join(out) + "\n")
    return dst


def _replay_window(ds, preset: str, **lidar):
    from urbannav_gtsam.config import load_config
    from urbannav_gtsam.pipeline import Replay

    cfg = load_config(preset)
    if lidar:
        cfg = cfg.model_copy(update={"lidar": cfg.lidar.model_copy(update=lidar)})
    assert tuple(cfg.gnss.systems) == (
        "G",
        "C",
        "E",
        "R",
    )  # the systems the datasets were read with
    result = Replay(ds, cfg).run()
    pos = {(e.time.week, round(e.time.tow, 3)): e.pos_ecef_m for e in result.estimates}
    return pos, result.provenance


@pytest.fixture(scope="module")
def tst_pair(tmp_path_factory, shared_data: Path):
    """(the real folder, the moved copy, both opened and cut to the first 90 s: fast; the car
    stands for 25 s, then drives, and the heading alignment locks on at about 55 s)."""
    from urbannav_gtsam.datasets import open_dataset

    folder = shared_data / TST
    if not (folder / "lidar_odometry" / "simple_10hz_kitti.txt").is_file():
        pytest.skip(f"{folder} (UrbanNav TST) not found: the moved-truth check is skipped")
    moved = _moved_copy(folder, tmp_path_factory.mktemp("moved") / TST)
    out = []
    for f in (folder, moved):
        ds = open_dataset(f)
        ds.gnss_epochs = ds.gnss_epochs[:90]
        out.append(ds)
    return folder, moved, out[0], out[1]


def _max_diff(a: dict, b: dict) -> float:
    assert a.keys() == b.keys() and len(a) > 80
    return max(float(np.linalg.norm(a[k] - b[k])) for k in a)


#: Every preset that runs on TST (full / full_no_loop need raw scans: they refuse, below).
TST_PRESETS = [
    "gnss_wls",
    "gnss_ekf",
    "gnss_fgo_lm",
    "gnss_fgo",
    "gnss_fgo_nlos",
    "lidar_gnss",
    "lidar_gnss_nlos",
]


@pytest.mark.parametrize("preset", TST_PRESETS)
def test_moved_truth_does_not_move_the_trajectory(tst_pair, preset: str) -> None:
    """Truth moved 50 m north, its orientations turned 30 deg: the same trajectory (5 cm), and
    no truth in the loop."""
    _, _, real, moved = tst_pair
    a, prov = _replay_window(real, preset)
    b, _ = _replay_window(moved, preset)
    assert prov["truth_in_loop"] is False
    assert _max_diff(a, b) < 0.05


def test_every_tst_preset_is_checked() -> None:
    from urbannav_gtsam.config import list_presets

    assert set(list_presets()) == set(TST_PRESETS) | {"full", "full_no_loop"}


def test_moved_truth_moves_the_oracle(tst_pair) -> None:
    """The check has teeth: the oracle heading (truth in the loop, and marked so) moves."""
    _, _, real, moved = tst_pair
    a, prov = _replay_window(real, "lidar_gnss", oracle_heading=True)
    b, _ = _replay_window(moved, "lidar_gnss", oracle_heading=True)
    assert (
        prov["truth_in_loop"] is True and prov["inputs"]["heading"]["kind"] == "derived_from_truth"
    )
    assert _max_diff(a, b) > 1.0


@pytest.mark.parametrize("preset", ["full", "full_no_loop"])
def test_presets_needing_raw_scans_refuse_on_tst(tst_pair, preset: str, tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from urbannav_gtsam.cli import app

    real = tst_pair[0]
    res = CliRunner().invoke(app, ["replay", str(real), "-c", preset, "-o", str(tmp_path / "o")])
    assert res.exit_code == 2
    assert "urbannav simulate --platform car --path" in res.output


def test_calibration_pass_on_tst_and_the_cli(tst_pair, tmp_path: Path) -> None:
    """The calibration pass on the real drive, against the truth-fitted values as a CHECK only
    (-2.75 s; the mount is found against the direction of travel: the sensor faces backwards)."""
    from typer.testing import CliRunner

    from urbannav_gtsam.cli import app

    real, ds = tst_pair[0], tst_pair[2]
    out = tmp_path / "calib.yaml"
    res = CliRunner().invoke(app, ["calibrate", str(real), "--out", str(out)])
    assert res.exit_code == 0, res.output
    values = read_calibration_file(out)
    assert values["odometry_time_offset_s"].value == pytest.approx(-2.75, abs=0.15)
    assert math.cos(math.radians(values["mount_yaw_deg"].value - 181.0)) > math.cos(
        math.radians(2.5)
    )
    a, prov = _replay_window(ds, "lidar_gnss", calibration_file=str(out))
    cal = prov["inputs"]["calibration"]
    assert cal["odometry_time_offset_s"]["method"] == "calibration_file"
    assert cal["odometry_time_offset_s"]["kind"] == "configured" and len(a) > 80


def test_default_preset_needs_no_compass_for_lidar_odometry() -> None:
    """The TST layout (map, LiDAR poses, no compass) defaults to lidar_gnss_nlos: its heading is
    aligned to GNSS online, no truth (it used to fall back to gnss_fgo_nlos)."""
    from types import SimpleNamespace

    from urbannav_gtsam.config import best_preset

    tst = SimpleNamespace(buildings="b.kml", lidar_odometry="lo/", lidar_scans=None, compass=None)
    assert best_preset(tst) == "lidar_gnss_nlos"
    sim = SimpleNamespace(buildings="b.kml", lidar_odometry=None, lidar_scans="l/", compass="c")
    assert best_preset(sim) == "full"

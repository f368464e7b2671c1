"""Where results would silently degrade the replay says so: a building map that reaches no epoch,
a truth far from every solution or in another week, overlapping observation files, and the
dataset's calibration file (validated, reported as not used)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from urbannav_gtsam.config import load_config
from urbannav_gtsam.datasets import DatasetError, open_dataset
from urbannav_gtsam.datasets.calibration import read_extrinsics
from urbannav_gtsam.datasets.synthetic import SyntheticDataset
from urbannav_gtsam.pipeline import Replay
from urbannav_gtsam.results import write_outputs

TST = "urbannav_hk_tst_20190428"


def test_building_map_far_from_the_trajectory_is_a_warning(box_building_file, tmp_path, caplog):
    ds = SyntheticDataset(n_epochs=15)
    far = box_building_file(ds.origin_ecef_m, 50_000.0, 50_040.0, 0.0, 40.0)
    cfg = load_config("gnss_fgo_nlos").model_copy(deep=True)
    cfg.nlos.buildings = str(far)
    result = Replay(ds, cfg).run()
    assert any("no mapped building" in w for w in result.warnings)
    metrics = write_outputs(result, ds, cfg, tmp_path)
    assert any("changed nothing" in w for w in metrics["warnings"])
    assert "no building within" in caplog.text


def test_truth_far_from_every_solution_is_a_warning(tmp_path):
    ds = SyntheticDataset(n_epochs=15)
    cfg = load_config("gnss_wls")
    result = Replay(ds, cfg).run()
    ds.truth.pos_ecef_m[:] += np.array([1.0e6, 0.0, 0.0])  # the truth of a place 1,000 km away
    metrics = write_outputs(result, ds, cfg, tmp_path)
    assert any("1000 km from the solutions" in w for w in metrics["warnings"]), metrics["warnings"]


def test_truth_without_time_overlap_says_so(tmp_path):
    from urbannav_gtsam.results import truth_mismatch

    ds = SyntheticDataset(n_epochs=15)
    result = Replay(ds, load_config("gnss_wls")).run()
    truth = ds.truth
    truth.times = [type(t)(t.week + 1, t.tow) for t in truth.times]
    (w,) = truth_mismatch(result.estimates, truth)
    assert "no time overlap" in w and "another GPS week" in w


@pytest.fixture
def tst_copy(shared_data, tmp_path) -> Path:
    dst = tmp_path / "tst"
    shutil.copytree(shared_data / TST, dst)
    return dst


def test_truth_of_another_week_is_a_clear_error(tst_copy, tmp_path):
    truth = tst_copy / "groundtruth" / "span_cpt_llh.csv"
    lines = truth.read_text().splitlines()
    out = []
    for ln in lines:
        f = ln.split(",")
        if f and f[0].strip().isdigit():
            f[0] = str(int(f[0]) + 1)
        out.append(",".join(f))
    other = tmp_path / "other_week.csv"
    other.write_text("\n".join(out) + "\n")
    with pytest.raises(DatasetError, match="another GPS week"):
        open_dataset(tst_copy, truth=other)


def test_overlapping_obs_files_are_an_error(tst_copy):
    gnss = tst_copy / "gnss"
    shutil.copyfile(gnss / "COM3_190428_124409.obs", gnss / "COM4_copy.obs")
    with pytest.raises(DatasetError, match="overlap"):
        open_dataset(tst_copy)


def test_calibration_read_validated_and_said_unused(tst_copy):
    cal = tst_copy / "calibration" / "extrinsic.yaml"
    assert set(read_extrinsics(cal)) == {"body_T_cam", "body_T_LiDAR", "body_T_SPAN"}
    from urbannav_gtsam.pipeline import calibration_warnings

    ds = open_dataset(tst_copy)
    (msg,) = calibration_warnings(load_config("lidar_gnss"), ds)
    assert "not used" in msg and "extrinsic.yaml" in msg
    cal.write_text(
        "%YAML:1.0\nbody_T_LiDAR: !!opencv-matrix\n   rows: 4\n   cols: 4\n   data: [1, 2, 3]\n"
    )
    with pytest.raises(DatasetError, match="body_T_LiDAR: expected a 4x4"):
        calibration_warnings(load_config("lidar_gnss"), ds)
    (msg,) = calibration_warnings(
        load_config("gnss_fgo"), ds
    )  # no LiDAR: broken but unused, said so
    assert "ignored" in msg
    cal.write_text("%YAML:1.0\nbody_T_LiDAR: [unclosed\n")
    with pytest.raises(DatasetError, match=r"extrinsic.yaml:\d+: not valid"):
        read_extrinsics(cal)

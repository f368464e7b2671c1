"""Never delete or overwrite what the project did not write: the output-folder marker, --force,
run.json's status, stale outputs cleared, and SIGTERM handled like Ctrl-C."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from cli_helpers import cli_output
from typer.testing import CliRunner

from urbannav_gtsam.cli import app
from urbannav_gtsam.output_folder import (
    MARKER_NAME,
    OutputFolderError,
    claim_output_folder,
    read_marker,
)
from urbannav_gtsam.outputs import read_trajectory_csv, write_run_status

runner = CliRunner()


_output = cli_output


def _tree(folder: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()
    }


def test_claim_refuses_foreign_folder_and_leaves_it_untouched(tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    (tmp_path / "metrics.json").write_text("{}")  # one of replay's names, but not written by it
    before = _tree(tmp_path)
    with pytest.raises(OutputFolderError, match="--force"):
        claim_output_folder(tmp_path, "replay")
    assert _tree(tmp_path) == before


def test_claim_force_removes_only_own_names(tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    (tmp_path / "trajectory.csv").write_text("old")
    removed = claim_output_folder(tmp_path, "replay", force=True)
    assert [p.name for p in removed] == ["trajectory.csv"]
    assert (tmp_path / "notes.txt").read_text() == "mine" and "replay" in read_marker(tmp_path)[
        "commands"
    ]


def test_claim_own_folder_clears_the_old_outputs(tmp_path):
    claim_output_folder(tmp_path, "replay")
    for name in ("metrics.json", "trajectory.csv", "run.json"):
        (tmp_path / name).write_text("old")
    (tmp_path / "notes.txt").write_text("mine")
    claim_output_folder(tmp_path, "replay")
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([MARKER_NAME, "notes.txt"])


def test_claim_another_commands_folder_is_refused(tmp_path):
    claim_output_folder(tmp_path, "simulate")
    (tmp_path / "scenario.json").write_text("{}")
    with pytest.raises(OutputFolderError, match="urbannav simulate"):
        claim_output_folder(tmp_path, "replay")


def test_simulate_refuses_a_real_dataset_folder(shared_data, tmp_path):
    """The issue's data loss: `simulate --out` on a copy of the TST drive is refused, exit 2, the
    folder byte-identical; with --force only the simulator's own file names would be replaced."""
    ds = tmp_path / "tst"
    shutil.copytree(shared_data / "urbannav_hk_tst_20190428", ds)
    before = _tree(ds)
    result = runner.invoke(app, ["simulate", "--out", str(ds), "--duration", "5", "--no-lidar"])
    text = _output(result)
    assert (
        result.exit_code == 2 and "error:" in text and "--force" in text and "Traceback" not in text
    ), text
    assert _tree(ds) == before


def test_simulate_twice_into_its_own_folder(tmp_path):
    out = tmp_path / "sim"
    for seed in ("1", "2"):
        result = runner.invoke(
            app, ["simulate", "--out", str(out), "--duration", "5", "--no-lidar", "--seed", seed]
        )
        assert result.exit_code == 0, _output(result)
    assert json.loads((out / "scenario.json").read_text())["seed"] == 2
    run = json.loads((out / "run.json").read_text())
    assert run["status"] == "complete" and run["seed"] == 2 and "error" not in run


def test_replay_writes_status_first_and_last(tmp_path):
    from urbannav_gtsam.config import load_config
    from urbannav_gtsam.datasets.synthetic import SyntheticDataset
    from urbannav_gtsam.pipeline import Replay
    from urbannav_gtsam.results import write_outputs

    write_run_status(tmp_path / "run.json", "running")
    assert json.loads((tmp_path / "run.json").read_text())["status"] == "running"
    ds = SyntheticDataset(n_epochs=20)
    cfg = load_config("gnss_wls")
    write_outputs(Replay(ds, cfg).run(), ds, cfg, tmp_path)
    doc = json.loads((tmp_path / "run.json").read_text())
    assert (
        doc["status"] == "complete"
        and doc["config"]["name"] == "gnss_wls"
        and doc["dataset"]["name"]
    )


def test_failed_replay_into_an_old_folder_leaves_no_stale_metrics(tmp_path, shared_data):
    """A replay into an earlier replay's folder clears the old outputs first: a run that then fails
    leaves run.json "failed" and no metrics.json of the earlier run beside it."""
    ds = tmp_path / "tst"
    shutil.copytree(shared_data / "urbannav_hk_tst_20190428", ds)
    out = tmp_path / "out"
    claim_output_folder(out, "replay")
    (out / "metrics.json").write_text('{"rmse_2d_m": 1.0}')
    (ds / "lidar_odometry" / "simple_10hz_kitti.txt").write_text("not a pose\n")
    result = runner.invoke(
        app, ["replay", str(ds), "-c", "lidar_gnss", "--out", str(out), "--no-progress"]
    )
    assert result.exit_code == 2, _output(result)
    assert not (out / "metrics.json").exists()
    assert json.loads((out / "run.json").read_text())["status"] == "failed"


def test_sigterm_mid_replay_writes_outputs_and_exits_143(tmp_path, default_scenario):
    """SIGTERM is handled like Ctrl-C: outputs for the epochs processed, metrics.json, run.json
    "interrupted", exit 143 (128 + 15)."""
    out = tmp_path / "run"
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "urbannav_gtsam.cli",
            "replay",
            str(default_scenario),
            "-c",
            "gnss_fgo",
            "--out",
            str(out),
            "--no-progress",
        ],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    live = out / "trajectory_online.csv"
    deadline = time.time() + 120
    while time.time() < deadline and (not live.exists() or live.read_text().count("\n") < 31):
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.1)
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 143, stderr
    assert "Traceback" not in stderr and "interrupted" in stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["faults"].get("interrupted") == 1 and metrics["epochs"] > 0
    assert json.loads((out / "run.json").read_text())["status"] == "interrupted"
    assert len(read_trajectory_csv(out / "trajectory.csv")) >= 30

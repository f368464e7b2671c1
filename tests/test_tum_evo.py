"""The replay's TUM trajectory and the simulator's truth TUM share one time base (UNIX seconds)
and one frame (ENU at the scenario origin), so evo, the field's trajectory tool, scores the
replay as it is: ``evo_ape tum groundtruth/truth_tum.txt results/trajectory_tum.txt``."""

from __future__ import annotations

import json
import re
import subprocess
import sys

from typer.testing import CliRunner

from urbannav_gtsam.cli import app


def test_evo_ape_reads_a_replay_against_the_simulated_truth(short_flight, tmp_path):
    out = tmp_path / "run"
    result = CliRunner().invoke(
        app, ["replay", str(short_flight), "--config", "gnss_fgo", "--out", str(out)]
    )
    assert result.exit_code == 0, result.output
    ape = subprocess.run(
        [
            sys.executable,
            "-c",
            "from evo.cli.entry_points import ape; ape()",
            "tum",
            str(short_flight / "groundtruth" / "truth_tum.txt"),
            str(out / "trajectory_tum.txt"),
            "--no_warnings",
            "-v",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert ape.returncode == 0, ape.stdout + ape.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    # evo pairs every epoch (stamps within its 10 ms) and its 3D RMSE is the replay's own
    pairs = re.search(r"Found (\d+) of max\. \d+ possible matching timestamps", ape.stdout)
    assert pairs and int(pairs.group(1)) == metrics["epochs"], ape.stdout
    rmse = float(next(ln.split()[-1] for ln in ape.stdout.splitlines() if "rmse" in ln))
    assert abs(rmse - metrics["rmse_3d_m"]) < 0.05 * metrics["rmse_3d_m"] + 0.05, (
        rmse,
        metrics["rmse_3d_m"],
    )

"""`urbannav batch`: the spec, a small sweep on local Ray, failures as rows, resume, timeouts."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from urbannav_gtsam.batch import SpecError, load_spec
from urbannav_gtsam.batch.jobs import code_version, expand, replay_status
from urbannav_gtsam.cli import app

REQUIRED = [
    "dataset",
    "seed",
    "config",
    "status",
    "error",
    "rmse_2d_m",
    "rmse_3d_m",
    "max_3d_m",
    "p95_2d_m",
    "online_rmse_2d_m",
    "beyond_3sigma",
    "runtime_s",
]


def _spec(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "spec.yaml"
    p.write_text(textwrap.dedent(text))
    return p


def _rows(out: Path) -> list[dict]:
    with (out / "batch.csv").open() as f:
        return list(csv.DictReader(f))


def test_spec_errors_name_file_and_line(tmp_path: Path) -> None:
    p = _spec(
        tmp_path,
        """\
        datasets:
          - simulate: {seeds: [0, 1], duration_s: 20}
          - simulate:
              seeds: [3]
              sim: {gnss: {rate_hz: 100}}
          - {path: a, simulate: {seeds: [1]}}
        configs: [gnss_fgo]
        """,
    )
    with pytest.raises(SpecError) as exc:
        load_spec(p)
    lines = str(exc.value).splitlines()
    assert lines[0].startswith(f"{p}:3: datasets.1.simulate") and "rate_hz" in lines[0]
    assert lines[1].startswith(f"{p}:6: datasets.2") and "exactly one of" in lines[1]
    p = _spec(tmp_path, "datasets:\n  - path: x\nconfigs:\n  - gnss_fgo\n  - no_such_preset\n")
    with pytest.raises(
        SpecError, match=r"spec.yaml:5: configs.1: config 'no_such_preset' not found"
    ):
        load_spec(p)
    p = _spec(tmp_path, "datasets:\n  - path: x\n  - path: y\n  - path: x\nconfigs: [gnss_fgo]\n")
    with pytest.raises(SpecError, match=r"spec.yaml:4: datasets.2: the same entry as datasets.0"):
        load_spec(p)
    p = _spec(tmp_path, "datasets: [\n")
    with pytest.raises(SpecError, match=r"spec.yaml:2: not valid YAML"):
        load_spec(p)
    result = CliRunner().invoke(app, ["batch", str(p), "--out", str(tmp_path / "o")])
    assert result.exit_code == 2 and "error: " in result.output and "spec.yaml:2:" in result.output


def test_jobs_have_stable_ids_and_keys_with_every_simulate_option(tmp_path: Path) -> None:
    spec = load_spec(
        _spec(
            tmp_path,
            """\
        datasets:
          - simulate: {seeds: [0, 1], duration_s: 20, lidar: false}
          - path: recorded
        configs: [gnss_fgo, gnss_wls]
        """,
        )
    )
    a, b = expand(spec, tmp_path / "out"), expand(spec, tmp_path / "out")
    assert [j.id for j in a] == [j.id for j in b] and len({j.id for j in a}) == 6
    assert a[0].id.startswith("procedural-s0__gnss_fgo__")
    sim = a[0].key["entry"]["simulate"]["config"]
    assert sim["seed"] == 0 and sim["duration_s"] == 20 and sim["lidar"]["enabled"] is False
    assert a[0].key["code"] == code_version() and a[0].key["config_hash"] != a[1].key["config_hash"]
    assert a[0].dataset.folder == a[1].dataset.folder  # one dataset, shared by the configs
    assert a[4].dataset.seed is None and a[4].dataset.folder == tmp_path / "recorded"


def test_replay_status_falls_back_for_run_json_without_status(tmp_path: Path) -> None:
    assert replay_status(tmp_path) == "missing"
    (tmp_path / "run.json").write_text("{}")
    assert replay_status(tmp_path) == "failed"
    (tmp_path / "metrics.json").write_text("{}")
    assert replay_status(tmp_path) == "complete"
    (tmp_path / "run.json").write_text(json.dumps({"status": "interrupted"}))
    assert replay_status(tmp_path) == "interrupted"


def test_three_job_sweep_with_a_bad_dataset_and_resume(tmp_path: Path, ray_local) -> None:
    """Three simulated seeds x gnss_fgo, plus a missing and a non-dataset folder: those fail as
    rows, the rest succeed; running again skips the finished jobs and reruns one whose replay
    did not complete."""
    from urbannav_gtsam.batch.runner import run_batch

    (tmp_path / "empty").mkdir()
    spec = load_spec(
        _spec(
            tmp_path,
            """\
        datasets:
          - simulate: {city: procedural, seeds: [0, 1, 2], duration_s: 20, lidar: false}
          - path: missing_folder
          - path: empty
        configs: [gnss_fgo]
        """,
        )
    )
    out = tmp_path / "out"
    first = run_batch(spec, out, progress=False, plots=True)
    rows = _rows(out)
    assert list(rows[0])[: len(REQUIRED)] == REQUIRED
    assert [r["status"] for r in rows] == ["ok", "ok", "ok", "failed", "failed"]
    assert [r["seed"] for r in rows[:3]] == ["0", "1", "2"]
    for r in rows[:3]:
        assert (
            0 < float(r["rmse_3d_m"]) < 20
            and 0 <= float(r["beyond_3sigma"]) <= 1
            and float(r["runtime_s"]) > 0
        )
    assert "does not exist" in rows[3]["error"]
    assert rows[4]["error"]  # the reader's message for a folder that is no dataset
    assert len(list((out / "datasets").iterdir())) == 3
    summary = (out / "summary.md").read_text()
    assert "| gnss_fgo | 3 / 5 |" in summary and "report.html" in summary
    assert not first.all_ok and first.skipped == 0

    rerun_id = first.jobs[1].id
    run = json.loads((out / "jobs" / rerun_id / "run.json").read_text())
    (out / "jobs" / rerun_id / "run.json").write_text(json.dumps({**run, "status": "interrupted"}))
    stamps = {j.id: (out / "jobs" / j.id / "job.json").stat().st_mtime_ns for j in first.jobs}
    again = run_batch(spec, out, progress=False, plots=False)
    assert (
        again.skipped == 2
    )  # seeds 0 and 2; seed 1 (not complete) and the two bad entries ran again
    for j in again.jobs:
        changed = (out / "jobs" / j.id / "job.json").stat().st_mtime_ns != stamps[j.id]
        assert changed == (j.id == rerun_id or j.dataset.seed is None)
    assert [r["status"] for r in _rows(out)] == ["ok", "ok", "ok", "failed", "failed"]


def test_cli_exit_code_and_timeout(tmp_path: Path, short_flight, ray_local) -> None:
    """A job over --job-timeout-s is cancelled and is a timeout row; the command exits 1."""
    spec = _spec(tmp_path, f"datasets:\n  - path: {short_flight}\nconfigs: [gnss_fgo]\n")
    result = CliRunner().invoke(
        app,
        [
            "batch",
            str(spec),
            "--out",
            str(tmp_path / "o"),
            "--no-progress",
            "--job-timeout-s",
            "0.05",
        ],
    )
    assert result.exit_code == 1, result.output
    rows = _rows(tmp_path / "o")
    assert rows[0]["status"] == "timeout" and "job-timeout-s" in rows[0]["error"]


def test_single_replay_does_not_import_ray(tmp_path: Path, short_flight) -> None:
    code = textwrap.dedent(f"""
        import sys
        from typer.testing import CliRunner
        from urbannav_gtsam.cli import app
        r = CliRunner().invoke(app, ["replay", {str(short_flight)!r}, "-c", "gnss_fgo", "--no-progress",
                                     "--out", {str(tmp_path / "run")!r}])
        assert r.exit_code == 0, r.output
        assert "ray" not in sys.modules, "the single-replay path imported Ray"
        print("ok")
        """)
    proc = subprocess.run(
        [sys.executable, "-c", code], check=False, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0 and proc.stdout.strip().endswith("ok"), proc.stderr[-2000:]


def test_pooled_error_over_sigma_is_the_rms_of_the_jobs_values() -> None:
    """Each job counts by its squared value (a level error that is one draw per run pools to
    about 1 over honest runs); jobs or axes without sigmas are left out."""
    from urbannav_gtsam.batch.report import pooled_error_over_sigma

    rows = [
        {"_error_over_sigma_rms_enu": [1.0, 0.0, None]},
        {"_error_over_sigma_rms_enu": [7.0, 2.0, None]},
        {"_error_over_sigma_rms_enu": None},
    ]
    assert pooled_error_over_sigma(rows) == pytest.approx([5.0, 2.0**0.5, None])


def test_honest_range_is_the_spread_of_the_rms_of_n_unit_normal_draws() -> None:
    """10 jobs: an honest sigma's pooled rms lies in 0.57-1.43 (95 %), 30 jobs in 0.75-1.25, so
    a pooled 0.74 over 10 jobs does not show a too-wide sigma; a Monte Carlo check agrees."""
    from urbannav_gtsam.batch.report import _range_text, honest_rms_range

    assert honest_rms_range(10) == pytest.approx((0.570, 1.431), abs=1e-3)
    assert honest_rms_range(30) == pytest.approx((0.748, 1.251), abs=1e-3)
    assert honest_rms_range(0) is None and _range_text(None) == "-"
    rms = np.sqrt(np.mean(np.random.default_rng(0).normal(size=(20000, 10)) ** 2, axis=1))
    lo, hi = honest_rms_range(10)
    assert np.mean((rms >= lo) & (rms <= hi)) == pytest.approx(0.95, abs=0.01)

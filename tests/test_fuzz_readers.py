"""Fuzz the file readers with mutated seed files (a short run of ``python -m urbannav_gtsam.fuzz``).

Each reader must return a sane result or raise its documented error naming the file. Readers
run in a reused worker process (per-case timeout 10 s), so a segfault or hang in C code fails
the test instead of killing pytest. Hypothesis drives the mutations (``st.randoms``,
``st.binary``) with ``derandomize=True``: runs are deterministic.

The crashes the first full run found (non-UTF-8 YAML, unknown XML encodings, NaN rings, one-pose
odometry files, out-of-range times of week, 'inf' in RINEX fields) are fixed; these runs keep them so.
"""

from __future__ import annotations

import os
import random
import re
import subprocess
import sys
from pathlib import Path

import pytest

from urbannav_gtsam.fuzz.campaign import Case, count_data_lines, make_case, run_one
from urbannav_gtsam.fuzz.cli import main
from urbannav_gtsam.fuzz.mutations import MUTATORS, mutate
from urbannav_gtsam.fuzz.seeds import (
    DATA_DIR_ENV,
    DRIVE,
    TST_ORIGIN_ECEF_M,
    Seed,
    default_data_dir,
    seeds_for,
)
from urbannav_gtsam.fuzz.synthetic import synthetic_llh_csv
from urbannav_gtsam.fuzz.worker import Worker

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

FUZZ = dict(
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)


@pytest.fixture(scope="module")
def worker():
    with Worker(timeout_s=10.0) as w:
        yield w


@pytest.fixture(scope="module")
def case_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fuzz")


def _check(worker, case_dir: Path, case) -> None:
    status, summary, tb, _ = run_one(worker, case, case_dir)
    if status not in ("ok", "documented"):
        pytest.fail(
            f"{case.seed.call} on {case.seed.label} (mutated {case.mutated_role} with {case.mutations}): "
            f"{status}: {summary}\n{tb}"
        )


def _fuzz(reader: str, seeds, n: int):
    """A hypothesis test body: ``n`` mutated cases of ``seeds``."""

    @settings(max_examples=n, **FUZZ)
    @given(rng=st.randoms(use_true_random=False))
    def run(worker, case_dir, rng):
        _check(worker, case_dir, make_case(reader, seeds, rng))

    return run


# ------------------------------------------------------------------------------ mutators


def test_mutate_is_deterministic_and_changes_input() -> None:
    data = synthetic_llh_csv()
    a = [mutate(data, random.Random(f"0:x:{i}")) for i in range(50)]
    b = [mutate(data, random.Random(f"0:x:{i}")) for i in range(50)]
    assert a == b
    assert sum(m != data for m, _ in a) >= 40
    for name, fn in MUTATORS.items():  # every mutator copes with empty and one-byte input
        for seed_bytes in (b"", b"1", b"1,2\n3,4\n"):
            assert isinstance(fn(seed_bytes, random.Random(name)), bytes)


# ------------------------------------------------------------------------------ synthetic seeds


def test_fuzz_truth_synthetic(worker, case_dir) -> None:
    _fuzz("truth", seeds_for("truth", None), 100)(worker, case_dir)


def test_fuzz_odometry_synthetic(worker, case_dir) -> None:
    _fuzz("odometry", seeds_for("odometry", None), 100)(worker, case_dir)


def test_fuzz_geojson_synthetic(worker, case_dir) -> None:
    seeds = [s for s in seeds_for("buildings", None) if "GeoJSON" in s.label]
    _fuzz("buildings", seeds, 100)(worker, case_dir)


def test_fuzz_kml_synthetic(worker, case_dir) -> None:
    seeds = [s for s in seeds_for("buildings", None) if "KML" in s.label]
    _fuzz("buildings", seeds, 100)(worker, case_dir)


def test_fuzz_config_presets(worker, case_dir) -> None:
    _fuzz("config", seeds_for("config", None), 100)(worker, case_dir)


@pytest.mark.parametrize("reader", ["scan_pcd", "scan_ply", "scan_bin"])
def test_fuzz_scan_files_synthetic(worker, case_dir, reader: str) -> None:
    """LiDAR scan readers: only ScanFileError naming the file, or finite (N,3) float32 points."""
    _fuzz(reader, seeds_for(reader, None), 200)(worker, case_dir)


def test_fuzz_ros1_bags(worker, case_dir) -> None:
    """ROS1 bags (rosbags): only ScanFileError naming the bag, or finite (N,3) float32 clouds."""
    _fuzz("scan_bag", seeds_for("scan_bag", None), 100)(worker, case_dir)


@pytest.mark.parametrize("reader", ["orientation", "calibration", "barometer", "metrics"])
def test_fuzz_issue16_readers(worker, case_dir, reader: str) -> None:
    """Orientation files (zero quaternions), calibration/extrinsic.yaml and metrics.json for
    `urbannav evaluate`: the documented error naming the file, or a sane result."""
    _fuzz(reader, seeds_for(reader, None), 100)(worker, case_dir)


def test_fuzz_zero_quaternions_and_non_object_metrics(worker, case_dir) -> None:
    """The issue's cases by hand: all-zero quaternions, and metrics.json that is binary, a list or a string."""
    zero = b"".join(f"{1556456283.8 + k} 0 0 0 0 0 0 0\n".encode() for k in range(10))
    for name, data, call, role in [
        ("ori.txt", zero, "orientation", "ori"),
        ("metrics.json", b"\x00\xff\xfe", "metrics", "metrics"),
        ("metrics.json", b"[1, 2]", "metrics", "metrics"),
        ("metrics.json", b'"text"', "metrics", "metrics"),
    ]:
        seed = Seed(f"hand-made {call}", {role: (name, data)}, call)
        case = Case(call, 0, seed, dict(seed.files), role, ["none"], {})
        status, summary, tb, _ = run_one(worker, case, case_dir / f"{call}_{len(data)}")
        assert status == "documented", (call, data, status, summary, tb)


_BINARY_TARGETS = {
    "truth_csv": ("truth", "truth", "noise.csv", "truth"),
    "odom_tum": ("odometry", "odom", "noise_tum.txt", "odom_tum"),
    "odom_kitti": ("odometry", "odom", "noise_kitti.txt", "odom_kitti"),
    "geojson": ("buildings", "buildings", "noise.geojson", "buildings"),
    "kml": ("buildings", "buildings", "noise.kml", "buildings"),
    "config": ("config", "config", "noise.yaml", "config"),
    "scan_pcd": ("scan_pcd", "scan", "noise.pcd", "scan"),
    "scan_ply": ("scan_ply", "scan", "noise.ply", "scan"),
    "scan_bin": ("scan_bin", "scan", "noise.bin", "scan"),
    "scan_bag": ("scan_bag", "bag", "noise.bag", "bag"),
}


@pytest.mark.parametrize(
    "target",
    list(_BINARY_TARGETS),
)
def test_fuzz_random_bytes(worker, case_dir, target: str) -> None:
    """Arbitrary bytes (``st.binary``) as the whole file: documented error or a sane result."""
    reader, role, name, call = _BINARY_TARGETS[target]

    @settings(max_examples=40, **FUZZ)
    @given(data=st.binary(max_size=2048))
    def run(data: bytes) -> None:
        seed = Seed("st.binary", {role: (name, data)}, call)
        extra = (
            {"times": [(2051, 0.1 * k) for k in range(count_data_lines(data))]}
            if call == "odom_kitti"
            else {}
        )
        if call == "truth":
            extra["origin_ecef_m"] = TST_ORIGIN_ECEF_M
        _check(worker, case_dir, Case(reader, 0, seed, dict(seed.files), role, ["binary"], extra))

    run()


# ------------------------------------------------------------------------------ real UrbanNav seeds


def _real_seeds(reader: str, shared_data: Path, pick=None):
    seeds = [s for s in seeds_for(reader, shared_data, synthetic=False) if pick is None or pick(s)]
    if not seeds:
        pytest.skip(f"no {reader} seed files under {shared_data / DRIVE}")
    return seeds


def test_fuzz_rinex_real(worker, case_dir, shared_data: Path) -> None:
    _fuzz("rinex", _real_seeds("rinex", shared_data), 50)(worker, case_dir)


def test_fuzz_truth_real(worker, case_dir, shared_data: Path) -> None:
    _fuzz("truth", _real_seeds("truth", shared_data), 60)(worker, case_dir)


def test_fuzz_kml_real(worker, case_dir, shared_data: Path) -> None:
    _fuzz("buildings", _real_seeds("buildings", shared_data), 60)(worker, case_dir)


def test_fuzz_odometry_real(worker, case_dir, shared_data: Path) -> None:
    _fuzz("odometry", _real_seeds("odometry", shared_data), 60)(worker, case_dir)


def test_fuzz_scan_pcd_real(worker, case_dir, shared_data: Path) -> None:
    _fuzz("scan_pcd", _real_seeds("scan_pcd", shared_data), 60)(worker, case_dir)


def test_fuzz_script_cli(tmp_path: Path, capsys) -> None:
    """The fuzzer's CLI runs and prints its table (truth: synthetic seeds exist everywhere)."""
    rc = main(["--cases", "30", "--reader", "truth", "--seed", "1", "--out", str(tmp_path)])
    out = capsys.readouterr().out
    assert "returned ok" in out and "documented errors" in out and "truth" in out
    assert rc in (0, 1)


def test_fuzz_module_and_script_entry_points(tmp_path: Path) -> None:
    """``python -m urbannav_gtsam.fuzz`` runs a campaign in a fresh process (the spawned worker
    finds its functions by module name), and scripts/fuzz_readers.py is the same CLI."""
    root = Path(__file__).resolve().parents[1]
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")]),
    }
    args = ["--cases", "20", "--reader", "metrics", "--out", str(tmp_path / "crashes")]
    args += ["--data-dir", str(tmp_path / "no_data")]
    run = subprocess.run(
        [sys.executable, "-m", "urbannav_gtsam.fuzz", *args],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert run.returncode == 0, run.stdout + run.stderr
    assert "no_data not found: only synthetic seeds" in run.stdout
    assert re.search(r"^metrics +\| +20 \|", run.stdout, re.M), run.stdout
    assert "no crashes or hangs" in run.stdout
    shim = subprocess.run(
        [sys.executable, str(root / "scripts" / "fuzz_readers.py"), "--help"],
        capture_output=True,
        text=True,
        env=env,
        timeout=60,
    )
    assert shim.returncode == 0 and "--data-dir" in shim.stdout, shim.stderr


def test_data_dir_from_the_environment(monkeypatch, tmp_path: Path) -> None:
    monkeypatch.setenv(DATA_DIR_ENV, str(tmp_path))
    assert default_data_dir() == tmp_path
    monkeypatch.delenv(DATA_DIR_ENV)
    found = default_data_dir()  # ../shared/data beside this checkout, only if it exists
    assert found is None or found.is_dir()

"""One error root caught once at the CLI: bad input gives ``error: FILE[:LINE]: ...`` and exit 2,
a bug gives one line and the path of a log with the traceback, exit 1; never a raw traceback."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from cli_helpers import cli_output
from typer.testing import CliRunner

from urbannav_gtsam import cli
from urbannav_gtsam.cli import app, clean_errors
from urbannav_gtsam.errors import UrbanNavError

runner = CliRunner()


_output = cli_output


def _clean_exit_2(result) -> str:
    text = _output(result)
    assert result.exit_code == 2, text
    assert "error:" in text and "Traceback" not in text
    assert result.exception is None or isinstance(result.exception, SystemExit)
    return text


def test_every_input_error_shares_the_root():
    from urbannav_gtsam.config import ConfigError
    from urbannav_gtsam.datasets.base import DatasetError
    from urbannav_gtsam.datasets.truth import TruthError
    from urbannav_gtsam.evaluate import EvaluationError
    from urbannav_gtsam.gnss.rinex import RinexError
    from urbannav_gtsam.lidar.odometry import OdometryFileError
    from urbannav_gtsam.lidar.scan_format import ScanFileError
    from urbannav_gtsam.maps import BuildingFileError
    from urbannav_gtsam.output_folder import OutputFolderError
    from urbannav_gtsam.sim.gnss import SimulationError
    from urbannav_gtsam.sim.path import PathError

    for cls in (
        ConfigError,
        DatasetError,
        TruthError,
        EvaluationError,
        RinexError,
        OdometryFileError,
        BuildingFileError,
        OutputFolderError,
        SimulationError,
        ScanFileError,
        PathError,
    ):
        assert issubclass(cls, UrbanNavError) and issubclass(cls, ValueError), cls


def test_error_names_file_and_line():
    from urbannav_gtsam.gnss.rinex import RinexError

    assert str(UrbanNavError("bad value", path="a.csv", line=3)) == "a.csv:3: bad value"
    assert str(UrbanNavError("a.csv: bad value", path="a.csv")) == "a.csv: bad value"
    err = RinexError("x.obs", "garbled", 12)
    assert str(err) == "x.obs:12: garbled" and err.line == 12 and err.path == Path("x.obs")
    from urbannav_gtsam.maps import BuildingFileError

    err = BuildingFileError("b.kml", "malformed XML", "line 3")
    assert err.path == Path("b.kml") and str(err) == "b.kml: line 3: malformed XML"


def test_unexpected_exception_gives_a_log_not_a_traceback(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(cli.tempfile, "gettempdir", lambda: str(tmp_path))
    monkeypatch.setenv("TMPDIR", str(tmp_path))

    @clean_errors
    def boom():
        raise KeyError("internal")

    with pytest.raises(cli.typer.Exit) as exc:
        boom()
    assert exc.value.exit_code == 1
    err = capsys.readouterr().err
    assert "unexpected KeyError" in err and "Traceback" not in err
    log = Path(err.rsplit("full traceback in ", 1)[1].split(")")[0])
    assert "Traceback" in log.read_text() and "internal" in log.read_text()


def test_out_naming_an_existing_file(tmp_path):
    f = tmp_path / "file.txt"
    f.write_text("mine\n")
    text = _clean_exit_2(runner.invoke(app, ["replay", "--out", str(f), "--no-progress"]))
    assert "existing file" in text and f.read_text() == "mine\n"
    text = _clean_exit_2(runner.invoke(app, ["replay", "--out", str(f / "sub"), "--no-progress"]))
    assert "cannot create" in text


@pytest.mark.parametrize(
    "content", [b"\x00\x01\xff\xfe binary", b"[1, 2, 3]", b'"a string"', b"{not json"]
)
def test_evaluate_malformed_metrics(tmp_path, content):
    run = tmp_path / "run"
    run.mkdir()
    (run / "metrics.json").write_bytes(content)
    text = _clean_exit_2(runner.invoke(app, ["evaluate", str(run), "--out", str(tmp_path / "ev")]))
    assert "metrics.json" in text


@pytest.fixture
def tst_copy(shared_data, tmp_path) -> Path:
    """A writable copy of the UrbanNav TST drive (2.9 MB)."""
    dst = tmp_path / "tst"
    shutil.copytree(shared_data / "urbannav_hk_tst_20190428", dst)
    return dst


@pytest.mark.parametrize("content", ["", "1 2 3\n", "garbage \x00 here\n"])
def test_corrupt_lidar_odometry_exits_2(tst_copy, tmp_path, content):
    odo = tst_copy / "lidar_odometry" / "simple_1hz_tum.txt"
    odo.write_text(content)
    out = tmp_path / "out"
    text = _clean_exit_2(
        runner.invoke(
            app, ["replay", str(tst_copy), "-c", "lidar_gnss", "--out", str(out), "--no-progress"]
        )
    )
    assert "simple_1hz_tum.txt" in text
    run = json.loads((out / "run.json").read_text())
    assert run["status"] == "failed" and "simple_1hz_tum.txt" in run["error"]


def test_corrupt_orientation_file_exits_2(tst_copy, tmp_path):
    """The truth orientation is read only by the oracle heading (an ablation; the shipped
    lidar_gnss never reads it): a corrupt one is a reader error naming the line."""
    import yaml

    from urbannav_gtsam.config import resolve_config_path

    ori = tst_copy / "groundtruth" / "span_cpt_local_tum.txt"
    lines = ori.read_text().splitlines()
    lines[5] = "1556455000.0 1 2 nan 0 0 0 1"
    ori.write_text("\n".join(lines) + "\n")
    oracle = yaml.safe_load(resolve_config_path("lidar_gnss").read_text())
    oracle["lidar"]["oracle_heading"] = True
    (tmp_path / "oracle.yaml").write_text(yaml.safe_dump(oracle))
    text = _clean_exit_2(
        runner.invoke(
            app,
            [
                "replay",
                str(tst_copy),
                "-c",
                str(tmp_path / "oracle.yaml"),
                "--out",
                str(tmp_path / "o"),
                "--no-progress",
            ],
        )
    )
    assert "span_cpt_local_tum.txt:6" in text


def test_zero_quaternion_orientation_is_a_reader_error(tst_copy):
    from urbannav_gtsam.lidar.compass import SimulatedCompass
    from urbannav_gtsam.lidar.odometry import OdometryFileError

    ori = tst_copy / "groundtruth" / "span_cpt_local_tum.txt"
    rows = [
        ln.split() for ln in ori.read_text().splitlines() if ln.strip() and not ln.startswith("#")
    ]
    ori.write_text("".join(" ".join(r[:4] + ["0", "0", "0", "0"]) + "\n" for r in rows))
    with pytest.raises(OdometryFileError, match=r"span_cpt_local_tum.txt:1: .*quaternion"):
        SimulatedCompass.from_urbannav_truth(tst_copy)


def test_out_in_a_read_only_folder(tmp_path, monkeypatch):
    """A folder the user cannot write (root can write anywhere, so os.access is made to say no)."""
    import urbannav_gtsam.output_folder as of

    monkeypatch.setattr(of.os, "access", lambda *a, **k: False)
    text = _clean_exit_2(
        runner.invoke(app, ["replay", "--out", str(tmp_path / "ro"), "--no-progress"])
    )
    assert "not writable" in text


def test_os_error_inside_a_command_is_a_clean_exit_2(capsys):
    @clean_errors
    def readonly():
        raise OSError(30, "Read-only file system", "/mnt/ro/trajectory.csv")

    with pytest.raises(cli.typer.Exit) as exc:
        readonly()
    assert exc.value.exit_code == 2
    assert capsys.readouterr().err.strip() == "error: /mnt/ro/trajectory.csv: Read-only file system"

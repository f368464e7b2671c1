"""``urbannav evaluate``: comparison table, plots and HTML report from finished runs."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from urbannav_gtsam.cli import app
from urbannav_gtsam.config import load_config
from urbannav_gtsam.datasets.synthetic import SyntheticDataset
from urbannav_gtsam.evaluate import EvaluationError, evaluate, load_run
from urbannav_gtsam.metrics import epoch_errors_enu
from urbannav_gtsam.pipeline import Replay
from urbannav_gtsam.results import write_outputs

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
CONFIGS = ("gnss_wls", "gnss_fgo")


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    """Two runs (WLS and factor graph) of the 40-epoch synthetic scenario."""
    base = tmp_path_factory.mktemp("runs")
    out = {}
    for name in CONFIGS:
        cfg = load_config(name)
        if name == "gnss_fgo":
            cfg.fgo.batch.executor = "inline"
        ds = SyntheticDataset(n_epochs=40)
        res = Replay(ds, cfg).run()
        assert write_outputs(res, ds, cfg, base / name) is not None
        out[name] = base / name
    return out


def _metrics(run: Path) -> dict:
    return json.loads((run / "metrics.json").read_text())


def _row(table: str, name: str, region: str = "all") -> list[str]:
    for line in table.splitlines():
        cells = [c.strip() for c in line.strip("|").split("|")]
        if cells[:2] == [name, region]:
            return cells
    raise AssertionError(f"no row {name}/{region} in\n{table}")


def _check_pngs(
    ev_dir: Path,
    names=("top_view.png", "error_vs_time.png", "error_enu_vs_time.png", "error_cdf.png"),
) -> None:
    for name in names:
        data = (ev_dir / name).read_bytes()
        assert data[:8] == PNG_MAGIC, name
        assert 10_000 < len(data) < 5_000_000, (name, len(data))


def test_evaluate_function_table_plots_report(runs, tmp_path):
    ev = evaluate(
        [runs[c] for c in CONFIGS], out=tmp_path / "ev", dataset=SyntheticDataset(n_epochs=40)
    )
    assert ev.out_dir == tmp_path / "ev"
    for name in CONFIGS:
        m = _metrics(runs[name])
        row = _row(ev.table_md, name)
        assert row[2] == str(m["epochs"]) and row[3] == f"{m['availability']:.3f}"
        assert row[4:] == [
            f"{m[k]:.2f}"
            for k in (
                "rmse_2d_m",
                "rmse_3d_m",
                "mean_2d_m",
                "median_2d_m",
                "p95_2d_m",
                "max_2d_m",
                "max_3d_m",
            )
        ]
    assert ev.table_md in ev.markdown_path.read_text()
    _check_pngs(ev.out_dir)
    assert set(ev.plots) == {
        "top_view.png",
        "error_vs_time.png",
        "error_enu_vs_time.png",
        "error_cdf.png",
    }  # no building map labels
    html = ev.html_path.read_text()
    assert html.count('src="data:image/png;base64,') == len(ev.plots)
    import base64

    for p in ev.plots.values():
        assert base64.b64encode(p.read_bytes()).decode() in html
    for name in CONFIGS:
        assert f"<td>{name}</td>" in html
    assert not any("differ" in n for n in ev.notes), ev.notes


def test_errors_match_the_metrics_module(runs):
    ds = SyntheticDataset(n_epochs=40)
    ev = evaluate([runs["gnss_fgo"]], out=runs["gnss_fgo"].parent / "ev_one", dataset=ds)
    r = ev.runs[0]
    expected = epoch_errors_enu(load_run(runs["gnss_fgo"]).estimates, ds.truth)
    np.testing.assert_array_equal(r.errors_enu, expected)
    e2 = np.hypot(expected[:, 0], expected[:, 1])
    assert np.sqrt(np.mean(e2**2)) == pytest.approx(
        _metrics(runs["gnss_fgo"])["rmse_2d_m"], abs=2e-3
    )


def test_cli_uses_the_dataset_recorded_in_run_json(runs, tmp_path):
    res = CliRunner().invoke(
        app, ["evaluate", *(str(runs[c]) for c in CONFIGS), "--out", str(tmp_path / "cli")]
    )
    assert res.exit_code == 0, res.output
    for name in CONFIGS:
        assert f"{_metrics(runs[name])['rmse_2d_m']:.2f}" in _row(res.stdout, name)
    _check_pngs(tmp_path / "cli")
    assert (tmp_path / "cli" / "report.html").is_file() and (
        tmp_path / "cli" / "evaluation.md"
    ).is_file()


def test_default_out_dir_is_beside_the_runs(runs):
    ev = evaluate([runs[c] for c in CONFIGS])
    assert ev.out_dir == runs["gnss_wls"].resolve().parent / "evaluation"
    assert (ev.out_dir / "evaluation.md").is_file()


def test_missing_run_dir_exits_2(runs, tmp_path):
    missing = tmp_path / "nope"
    res = CliRunner().invoke(
        app, ["evaluate", str(runs["gnss_wls"]), str(missing), "--out", str(tmp_path / "x")]
    )
    assert res.exit_code == 2
    assert str(missing) in res.output
    empty = tmp_path / "empty"
    empty.mkdir()
    res = CliRunner().invoke(app, ["evaluate", str(empty)])
    assert res.exit_code == 2 and "metrics.json" in res.output and str(empty) in res.output
    with pytest.raises(EvaluationError, match="does not exist"):
        evaluate([missing])


def test_bad_dataset_option_exits_2(runs, tmp_path):
    res = CliRunner().invoke(
        app, ["evaluate", str(runs["gnss_wls"]), "--dataset", str(tmp_path / "no_data")]
    )
    assert res.exit_code == 2 and "no_data" in res.output


def test_run_without_truth_is_only_in_the_top_view(runs, tmp_path):
    no_truth = tmp_path / "no_truth"
    shutil.copytree(runs["gnss_wls"], no_truth)
    (no_truth / "metrics.json").unlink()
    ev = evaluate(
        [runs["gnss_fgo"], no_truth], out=tmp_path / "ev", dataset=SyntheticDataset(n_epochs=40)
    )
    assert ev.runs[1].errors_enu is None and ev.runs[1].estimates
    assert any("no_truth" in n and "top view" in n for n in ev.notes)
    assert "no truth" in _row(ev.table_md, "gnss_wls")
    _check_pngs(ev.out_dir)


def test_within_sigma_share_tells_honest_from_inflated_sigmas():
    from urbannav_gtsam.metrics import within_sigma_share

    rng = np.random.default_rng(1)
    err = rng.normal(size=(4000, 3)) * [1.0, 2.0, 5.0]
    honest = within_sigma_share(err, np.tile([1.0, 2.0, 5.0], (4000, 1)))
    inflated = within_sigma_share(err, np.tile([3.0, 6.0, 15.0], (4000, 1)))
    np.testing.assert_allclose(honest, 0.683, atol=0.03)
    assert np.all(inflated > 0.95)
    err[:10, 2] = np.nan  # unavailable epochs are left out, not counted as misses
    assert within_sigma_share(err, np.ones_like(err))[2] == pytest.approx(
        np.mean(np.abs(err[10:, 2]) <= 1.0)
    )

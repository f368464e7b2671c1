"""Command line: ``urbannav replay [PATH] [--config FILE] [--out DIR] [--truth FILE]``."""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path

import typer

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="urbannav-gtsam: GNSS/LiDAR/building-map factor-graph navigation in cities.")
log = logging.getLogger("urbannav_gtsam")


def _setup_logging(verbose: bool, out: Path | None) -> None:
    level = logging.DEBUG if verbose else logging.INFO
    handlers: list[logging.Handler] = []
    console = logging.StreamHandler(sys.stderr)
    console.setLevel(logging.INFO if verbose else logging.WARNING)
    handlers.append(console)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        fh = logging.FileHandler(out / "replay.log", mode="w")
        fh.setLevel(level)
        handlers.append(fh)
    logging.basicConfig(level=level, handlers=handlers, format="%(asctime)s %(levelname)s %(name)s: %(message)s", force=True)


@app.command()
def replay(
    path: Path | None = typer.Argument(None, help="dataset folder or RINEX obs file; omit for the built-in scenario"),
    config: str = typer.Option("gnss_fgo", "--config", "-c", help="preset name or YAML file"),
    out: Path = typer.Option(Path("results"), "--out", "-o", help="output folder"),
    truth: Path | None = typer.Option(None, "--truth", help="truth file (week,tow,lat,lon,h CSV or TUM)"),
    progress: bool = typer.Option(True, "--progress/--no-progress"),
    verbose: bool = typer.Option(False, "--verbose", "-v"),
    rerun: bool = typer.Option(False, "--rerun", help="show the replay live in a Rerun viewer (connects to a "
                               "running `rerun`, else spawns one)"),
    rerun_save: Path | None = typer.Option(None, "--rerun-save", help="record the replay to this Rerun .rrd file",
                                           metavar="FILE.rrd"),
) -> None:
    """Replay a dataset through the estimator; write trajectory.csv, trajectory_tum.txt, metrics.json."""
    from .config import ConfigError, load_config
    from .datasets import open_dataset
    from .datasets.base import DatasetError
    from .datasets.truth import TruthError
    from .gnss.rinex import RinexError
    from .maps import BuildingFileError
    from .pipeline import Replay
    from .results import write_outputs

    _setup_logging(verbose, out)
    try:
        cfg = load_config(config)
        dataset = open_dataset(path, truth=truth, systems=tuple(cfg.gnss.systems),
                               clip_to_truth=cfg.dataset.clip_to_truth, truth_margin_s=cfg.dataset.truth_margin_s)
        sinks = []
        if rerun or rerun_save is not None:
            from .viz.rerun_sink import RerunSink  # imports rerun: only when asked for

            sinks.append(RerunSink(save_path=rerun_save, spawn=rerun))
        from .outputs import LiveTrajectoryWriter

        sinks.append(LiveTrajectoryWriter(out / "trajectory_online.csv"))  # survives a kill
        replay_ = Replay(dataset, cfg, sinks=sinks)
    except (ConfigError, DatasetError, TruthError, RinexError, BuildingFileError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from exc
    result = replay_.run(progress=progress)
    if not result.estimates:
        typer.echo(f"error: no epoch of {dataset.name} could be solved ({len(result.skipped)} skipped; see {out / 'replay.log'})", err=True)
        raise typer.Exit(1)
    metrics = write_outputs(result, dataset, cfg, out)
    if result.interrupted:
        typer.echo(f"interrupted: outputs in {out}/ cover the {len(result.estimates)} epochs processed", err=True)
    typer.echo(f"{dataset.name} with {cfg.name}: {len(result.estimates)} epochs in {result.runtime_s:.1f} s, "
               f"{len(result.skipped)} skipped -> {out}/")
    if metrics is not None:
        keys = ("epochs", "availability", "rmse_2d_m", "rmse_3d_m", "median_2d_m", "p95_2d_m", "realtime_factor")
        typer.echo(json.dumps({k: metrics.get(k) for k in keys}))
    if result.interrupted:
        raise typer.Exit(130)


@app.command()
def evaluate(
    run_dirs: list[Path] = typer.Argument(..., help="run folders written by `urbannav replay --out`"),
    out: Path | None = typer.Option(None, "--out", "-o", help="report folder (default: FIRST_RUN/../evaluation)"),
    dataset: Path | None = typer.Option(None, "--dataset", "-d",
                                        help="dataset for truth and buildings (default: the path in run.json)"),
) -> None:
    """Compare runs: Markdown table, PNG plots and report.html (evaluation.md in --out)."""
    from .evaluate import EvaluationError
    from .evaluate import evaluate as run_evaluation

    try:
        ev = run_evaluation(run_dirs, out=out, dataset=dataset)
    except EvaluationError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from exc
    typer.echo(ev.table_md)
    for note in ev.notes:
        typer.echo(f"note: {note}", err=True)
    typer.echo(f"wrote {ev.markdown_path}, {ev.html_path} and {', '.join(ev.plots)} in {ev.out_dir}/")


@app.command()
def configs() -> None:
    """List the bundled config presets."""
    from .config import list_presets

    for name in list_presets():
        typer.echo(name)


def main() -> None:  # console-script entry point
    app()


if __name__ == "__main__":
    main()

"""Command line: ``urbannav replay``, ``urbannav simulate``, ``urbannav evaluate``, ``urbannav batch``,
``urbannav configs``."""

from __future__ import annotations

import functools
import logging
import signal
import sys
import tempfile
import traceback
from collections import Counter
from pathlib import Path
from typing import Annotated

import click
import typer

from .errors import UrbanNavError

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="urbannav-gtsam: GNSS/LiDAR/building-map factor-graph navigation in cities.",
)
log = logging.getLogger("urbannav_gtsam")

#: Exit codes: bad input, and a run stopped by Ctrl-C / SIGTERM (128 + signal number).
EXIT_BAD_INPUT = 2
EXIT_SIGINT, EXIT_SIGTERM = 130, 143


def _crash_log(exc: BaseException) -> Path:
    """Write the full traceback of an unexpected exception to the run's log file (the
    ``replay.log`` a file handler writes) or, without one, to a temporary file; return its path."""
    text = "".join(traceback.format_exception(exc))
    for h in logging.getLogger().handlers:
        if getattr(h, "urbannav_run_log", False) and isinstance(h, logging.FileHandler):
            h.flush()
            path = Path(h.baseFilename)
            with path.open("a", encoding="utf-8") as f:
                f.write(f"UNEXPECTED ERROR\n{text}")
            return path
    fd, name = tempfile.mkstemp(prefix="urbannav-error-", suffix=".log")
    with open(fd, "w", encoding="utf-8") as f:
        f.write(text)
    return Path(name)


def clean_errors(command):
    """Run a CLI command with the project's one error path: an :class:`UrbanNavError` (bad input)
    or an ``OSError`` (a file that cannot be read or written) prints ``error: FILE[:LINE]: what``
    and exits 2; any other exception prints one line and the path of a log with the full
    traceback, and exits 1. No raw traceback reaches the terminal."""

    @functools.wraps(command)
    def run(*args, **kwargs):
        try:
            return command(*args, **kwargs)
        except (
            typer.Exit,
            typer.Abort,
            click.exceptions.Exit,
            click.exceptions.Abort,
            click.ClickException,
        ):
            raise
        except UrbanNavError as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(EXIT_BAD_INPUT) from None
        except OSError as exc:
            where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
            typer.echo(f"error: {where}{exc.strerror or exc}", err=True)
            raise typer.Exit(EXIT_BAD_INPUT) from None
        except Exception as exc:
            path = _crash_log(exc)
            typer.echo(
                f"error: unexpected {type(exc).__name__}: {str(exc)[:300]} (a bug, or an input the checks "
                f"missed; full traceback in {path})",
                err=True,
            )
            raise typer.Exit(1) from None

    return run


class _Signals:
    """SIGTERM handled like Ctrl-C while a replay runs: the pipeline stops at the next epoch,
    outputs are written for the epochs processed, and the exit code says which signal came."""

    def __init__(self) -> None:
        self.received: int | None = None
        self._old = None

    def _raise(self, signum, frame) -> None:
        self.received = signum
        raise KeyboardInterrupt

    def _note(self, signum, frame) -> None:  # while the outputs are written: finish them first
        self.received = self.received or signum

    def __enter__(self) -> _Signals:
        try:
            self._old = signal.signal(signal.SIGTERM, self._raise)
        except ValueError:  # not the main thread: leave signals alone
            self._old = None
        return self

    def writing(self) -> None:
        if self._old is not None:
            signal.signal(signal.SIGTERM, self._note)

    def __exit__(self, *exc) -> None:
        if self._old is not None:
            signal.signal(signal.SIGTERM, self._old)

    def exit_code(self) -> int:
        return EXIT_SIGTERM if self.received == signal.SIGTERM else EXIT_SIGINT


def _setup_logging(verbose: bool, out: Path | None) -> None:
    level = logging.DEBUG if verbose else logging.INFO
    handlers: list[logging.Handler] = []
    console = logging.StreamHandler(sys.stderr)
    console.setLevel(logging.INFO if verbose else logging.WARNING)
    handlers.append(console)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        fh = logging.FileHandler(out / "replay.log", mode="w")
        fh.urbannav_run_log = True  # where an unexpected error's traceback goes (_crash_log)
        fh.setLevel(level)
        handlers.append(fh)
    logging.basicConfig(
        level=level,
        handlers=handlers,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        force=True,
    )


def _metrics_table(metrics: dict) -> str:
    """A Markdown table of a replay's accuracy, overall and per region."""

    def cell(v: float | None, nd: int = 2) -> str:
        return "-" if v is None else f"{v:.{nd}f}"

    rows = [("all", metrics)] + list((metrics.get("regions") or {}).items())
    lines = [
        "| region | epochs | availability | 2D RMSE m | 3D RMSE m | median 2D m | p95 2D m | max 2D m | max 3D m |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, m in rows:
        lines.append(
            f"| {name} | {m.get('epochs')} | {cell(m.get('availability'), 3)} | {cell(m.get('rmse_2d_m'))} | "
            f"{cell(m.get('rmse_3d_m'))} | {cell(m.get('median_2d_m'))} | {cell(m.get('p95_2d_m'))} | "
            f"{cell(m.get('max_2d_m'))} | {cell(m.get('max_3d_m'))} |"
        )
    st = metrics.get("stats", {})
    mm, lc = st.get("map_matching"), st.get("loop_closure")
    if mm and mm.get("scored"):
        lines.append(
            f"\nMap matching: {mm['accepted']} of {mm['tried']} epochs matched, median error "
            f"{cell(mm.get('median_error_2d_m'))} m, {cell(100 * mm.get('share_within_1m', 0), 0)} % within 1 m"
        )
    mc = (mm or {}).get("map_correction")
    if mc and mc.get("epochs"):
        lines.append(
            f"Map correction: learnt at {mc['epochs']} epochs (median "
            f"{cell(mc.get('horizontal_median_m'))} m, largest {cell(mc.get('horizontal_max_m'))} m "
            f"horizontal); the other {mc.get('corrected_matches', 0)} matches were taken at it"
        )
    if lc:
        lines.append(
            f"Loop closure: {lc.get('candidates', 0)} candidates, {lc.get('accepted', 0)} accepted "
            f"({lc.get('true', 0)} true, {lc.get('false', 0)} false against the truth)"
        )
    nc = metrics.get("nlos_classification")
    if nc:
        lines.append(
            f"\nNLOS classification against the simulator's labels: precision {cell(nc.get('precision'), 3)}, "
            f"recall {cell(nc.get('recall'), 3)} (tp {nc['tp']}, fp {nc['fp']}, fn {nc['fn']}, edge {nc['edge']})"
        )
    return "\n".join(lines)


@app.command()
@clean_errors
def replay(
    path: Path | None = typer.Argument(
        None,
        help="dataset folder or RINEX obs file; omit for the embedded default "
        "scenario (simulated on first use and cached)",
    ),
    config: str | None = typer.Option(
        None,
        "--config",
        "-c",
        help="preset name or YAML file (default: the best the "
        "dataset allows: full with a map, raw scans and a compass; lidar_gnss_nlos with a map "
        "and LiDAR; gnss_fgo_nlos with a map; else gnss_fgo)",
    ),
    out: Path = typer.Option(
        Path("results"),
        "--out",
        "-o",
        help="output folder: new, empty, or an earlier replay's (its outputs are replaced)",
    ),
    force: bool = typer.Option(
        False,
        "--force",
        help="write into a non-empty --out that is not an earlier replay's "
        "(only files of the replay's own names are replaced)",
    ),
    truth: Path | None = typer.Option(
        None, "--truth", help="truth file (week,tow,lat,lon,h CSV or TUM)"
    ),
    progress: bool = typer.Option(True, "--progress/--no-progress"),
    verbose: bool = typer.Option(False, "--verbose", "-v"),
    rerun: bool = typer.Option(
        False,
        "--rerun",
        help="show the replay live in a Rerun viewer (connects to a "
        "running `rerun`, else spawns one)",
    ),
    rerun_save: Path | None = typer.Option(
        None, "--rerun-save", help="record the replay to this Rerun .rrd file", metavar="FILE.rrd"
    ),
    calibration: Path | None = typer.Option(
        None,
        "--calibration",
        help="calibration file from `urbannav calibrate` (LiDAR time offset, mount yaw; sets "
        "lidar.calibration_file); default: the calibration pass runs before the replay",
    ),
) -> None:
    """Replay a dataset through the estimator; write trajectory.csv, trajectory_tum.txt, metrics.json.

    run.json is written first with status "running" and last with "complete", "interrupted"
    (Ctrl-C: exit 130, SIGTERM: exit 143; outputs cover the epochs processed) or "failed"."""
    from .output_folder import claim_output_folder
    from .outputs import write_run_status

    claim_output_folder(out, "replay", force=force)  # before anything is written there
    _setup_logging(verbose, out)
    write_run_status(out / "run.json", "running")
    with _Signals() as signals:
        try:
            code = _replay(
                path, config, out, truth, progress, rerun, rerun_save, signals, calibration
            )
        except KeyboardInterrupt:
            msg = "interrupted before the outputs were written (trajectory_online.csv has the epochs processed)"
            write_run_status(out / "run.json", "interrupted", error=msg)
            typer.echo(f"interrupted: {msg}", err=True)
            raise typer.Exit(signals.exit_code()) from None
        except BaseException as exc:
            write_run_status(
                out / "run.json", "failed", error=str(exc)[:2000], error_type=type(exc).__name__
            )
            raise
    if code:
        raise typer.Exit(code)


def _replay(
    path,
    config,
    out: Path,
    truth,
    progress: bool,
    rerun: bool,
    rerun_save,
    signals: _Signals,
    calibration: Path | None = None,
) -> int:
    """The replay command once the output folder is claimed; returns the exit code."""
    from .config import best_preset, load_config
    from .datasets import open_dataset
    from .outputs import write_run_status
    from .pipeline import Replay
    from .results import write_outputs

    if path is None:
        from .sim import ensure_default_scenario

        path, made = ensure_default_scenario()
        if made is not None:
            typer.echo(
                f"simulated the default scenario in {made.runtime_s:.1f} s -> {path}", err=True
            )
    cfg = load_config(config or "gnss_fgo")
    dataset = open_dataset(
        path,
        truth=truth,
        systems=tuple(cfg.gnss.systems),
        clip_to_truth=cfg.dataset.clip_to_truth,
        truth_margin_s=cfg.dataset.truth_margin_s,
    )
    if config is None and best_preset(dataset) != cfg.name:
        cfg = load_config(best_preset(dataset))
    if calibration is not None:
        cfg = _with_calibration_file(cfg, calibration)
    sinks = []
    if rerun or rerun_save is not None:
        from .viz.rerun_sink import RerunSink  # imports rerun: only when asked for

        sinks.append(RerunSink(save_path=rerun_save, spawn=rerun))
    from .outputs import LiveTrajectoryWriter

    replay_ = Replay(
        dataset, cfg, sinks=sinks
    )  # the front-ends' setup (odometry, maps) may fail first
    replay_.sinks.append(LiveTrajectoryWriter(out / "trajectory_online.csv"))  # survives a kill
    result = replay_.run(progress=progress)
    signals.writing()
    if not result.estimates:
        why = ", ".join(
            f"{n} {reason}" for reason, n in Counter(r for _, r in result.skipped).most_common(3)
        )
        msg = (
            f"no epoch of {dataset.name} could be solved or passed the integrity checks ({len(result.skipped)} "
            f"skipped: {why}; see {out / 'replay.log'})"
        )
        write_run_status(
            out / "run.json", "interrupted" if result.interrupted else "failed", error=msg
        )
        typer.echo(f"error: {msg}", err=True)
        return signals.exit_code() if result.interrupted else 1
    metrics = write_outputs(result, dataset, cfg, out)
    if result.interrupted:
        typer.echo(
            f"interrupted: outputs in {out}/ cover the {len(result.estimates)} epochs processed",
            err=True,
        )
    typer.echo(
        f"{dataset.name} with {cfg.name}: {len(result.estimates)} epochs in {result.runtime_s:.1f} s, "
        f"{len(result.skipped)} skipped -> {out}/"
    )
    from .provenance import truth_banner

    banner = truth_banner(result.provenance)
    if banner:
        typer.echo(banner)
    if metrics is not None:
        typer.echo(_metrics_table(metrics))
    return signals.exit_code() if result.interrupted else 0


def _with_calibration_file(cfg, path: Path):
    """``cfg`` reading the LiDAR calibration from ``path`` (an error naming it if missing)."""
    if not Path(path).is_file():
        raise UrbanNavError(
            f"{path}: calibration file does not exist (urbannav calibrate writes one)"
        )
    lidar = cfg.lidar.model_copy(update={"calibration_file": str(path)})
    return cfg.model_copy(update={"lidar": lidar})


@app.command()
@clean_errors
def calibrate(
    path: Path = typer.Argument(..., help="dataset folder with LiDAR odometry (UrbanNav layout)"),
    out: Path = typer.Option(..., "--out", "-o", help="calibration file to write (YAML)"),
    config: str = typer.Option(
        "lidar_gnss", "--config", "-c", help="preset or YAML whose GNSS settings the pass uses"
    ),
    verbose: bool = typer.Option(False, "--verbose", "-v"),
) -> None:
    """Estimate the LiDAR calibration from the recording (no truth): the odometry time offset
    (odometry speed against the GNSS Doppler speed) and the mount yaw (direction of travel in the
    sensor frame); write them for `urbannav replay --calibration FILE`."""
    from .config import load_config
    from .datasets import open_dataset
    from .lidar.self_calibration import resolve_lidar_calibration, write_calibration_file

    _setup_logging(verbose, None)
    cfg = load_config(config)
    lidar = cfg.lidar.model_copy(
        update={"odometry_time_offset_s": None, "mount_yaw_deg": None, "calibration_file": None}
    )
    cfg = cfg.model_copy(update={"lidar": lidar})
    dataset = open_dataset(
        path,
        systems=tuple(cfg.gnss.systems),
        clip_to_truth=cfg.dataset.clip_to_truth,
        truth_margin_s=cfg.dataset.truth_margin_s,
    )
    if getattr(dataset, "lidar_odometry", None) is None:
        raise UrbanNavError(
            f"{path}: no precomputed LiDAR odometry (lidar_odometry/) to calibrate: KISS-ICP odometry "
            "runs on the scans' own times"
        )
    values = resolve_lidar_calibration(cfg, dataset, "precomputed")
    write_calibration_file(out, values, dataset.name)
    for name, v in values.items():
        typer.echo(f"{name}: {v.value} {v.unit} ({v.method}: {v.source})")
    typer.echo(f"wrote {out}")


@app.command()
@clean_errors
def simulate(
    out: Path = typer.Option(
        ...,
        "--out",
        "-o",
        help="output dataset folder: new, empty, or an earlier "
        "simulation's (its files are replaced)",
    ),
    force: bool = typer.Option(
        False,
        "--force",
        help="write into a non-empty --out that is not an earlier "
        "simulation's (only files of the simulator's own names are replaced)",
    ),
    city: str = typer.Option(
        "procedural", "--city", help="'procedural' or a building file (KML/GeoJSON/GeoPackage)"
    ),
    path: Path | None = typer.Option(
        None,
        "--path",
        help="flight path file: week,tow,lat,lon,h CSV or TUM (ENU at "
        "the map origin); required with a building file",
    ),
    nav: list[Path] | None = typer.Option(
        None,
        "--nav",
        help="RINEX navigation file(s) for the orbits, repeatable "
        "(default: built-in nominal GPS/BeiDou/Galileo constellation)",
    ),
    seed: int = typer.Option(
        0, "--seed", help="random seed: the same seed gives byte-identical files"
    ),
    duration: float | None = typer.Option(
        None, "--duration", help="truncate the flight to this many seconds"
    ),
    systems: str = typer.Option(
        "GCE", "--systems", help="GNSS systems, RINEX letters among G, C, E"
    ),
    ground_height: float | None = typer.Option(
        None,
        "--ground-height",
        help="ellipsoidal ground height at the origin in metres (default 5)",
    ),
    lidar: bool = typer.Option(
        True, "--lidar/--no-lidar", help="simulate the VLP-16 scans (10 Hz)"
    ),
    height_offset: float = typer.Option(
        0.0,
        "--height-offset",
        help="datum offset added to the building file's absolute heights to reach the WGS84 "
        "ellipsoid, in metres (TST KML: -2.95, the EGM2008 undulation the UrbanNav dataset cites)",
    ),
    map_error: str = typer.Option(
        "realistic",
        "--map-error",
        help="realistic: the sensors see a world that differs from the map (moved and missing "
        "buildings, roof errors, buses, cars, trees, poles); none: the world is the map",
    ),
    platform: str = typer.Option(
        "uav",
        "--platform",
        help="uav: the path is the sensor's; car: the path is the road and the sensor head "
        "rides 1.9 m above it (e.g. a drive's ground-truth CSV)",
    ),
) -> None:
    """Simulate a UAV flight or a car drive through a city: RINEX obs/nav, truth, LiDAR scans,
    compass (a dataset folder)."""
    from pydantic import ValidationError

    from .sim import SimConfig
    from .sim import simulate as run_simulation

    _setup_logging(False, None)
    update: dict = {
        "seed": seed,
        "duration_s": duration,
        "map_error": map_error.strip().lower(),
        "platform": platform.strip().lower(),
        "building_height_offset_m": height_offset,
    }
    if ground_height is not None:
        update["ground_height_m"] = ground_height
    try:
        cfg = SimConfig(**update)
        cfg.gnss.systems = [c for c in systems.upper() if not c.isspace() and c != ","]
        cfg.lidar.enabled = lidar
        cfg = SimConfig.model_validate(cfg.model_dump())
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(x) for x in e['loc'])}: {e['msg']}" for e in exc.errors()
        )
        raise UrbanNavError(f"invalid simulation settings: {problems}") from exc
    summary = run_simulation(
        out,
        cfg,
        city="procedural" if city == "procedural" else Path(city),
        path=path,
        nav=list(nav) if nav else None,
        force=force,
        run_status=True,
    )
    typer.echo(
        f"simulated {summary.duration_s:.0f} s ({summary.epochs} GNSS epochs, {summary.scans} LiDAR scans, "
        f"{summary.mean_points_per_scan:.0f} points per scan on average) in {summary.runtime_s:.1f} s -> {out}/"
    )
    typer.echo(
        "| region | epochs | satellites (mean / min) | epochs < 4 | NLOS share | blocked share |"
    )
    typer.echo("|---|---|---|---|---|---|")
    for name, r in summary.regions.items():
        typer.echo(
            f"| {name} | {r['epochs']} | {r['measured_mean']:.1f} / {r['measured_min']} | {r['epochs_below_4']} | "
            f"{r['nlos_share']:.2f} | {r['blocked_share_of_above_mask']:.2f} |"
        )


@app.command()
@clean_errors
def evaluate(
    run_dirs: list[Path] = typer.Argument(
        ..., help="run folders written by `urbannav replay --out`"
    ),
    out: Path | None = typer.Option(
        None, "--out", "-o", help="report folder (default: FIRST_RUN/../evaluation)"
    ),
    dataset: Path | None = typer.Option(
        None,
        "--dataset",
        "-d",
        help="dataset for truth and buildings (default: the path in run.json)",
    ),
) -> None:
    """Compare runs: Markdown table, PNG plots and report.html (evaluation.md in --out)."""
    from .evaluate import evaluate as run_evaluation

    ev = run_evaluation(run_dirs, out=out, dataset=dataset)
    typer.echo(ev.table_md)
    for note in ev.notes:
        typer.echo(f"note: {note}", err=True)
    typer.echo(
        f"wrote {ev.markdown_path}, {ev.html_path} and {', '.join(ev.plots)} in {ev.out_dir}/"
    )


@app.command()
def batch(
    spec: Annotated[
        Path,
        typer.Argument(
            help="sweep spec (YAML): datasets (paths, or simulate entries with seeds) x configs"
        ),
    ],
    out: Annotated[
        Path,
        typer.Option(
            "--out", "-o", help="batch folder: jobs/<id>/, datasets/, batch.csv, summary.md"
        ),
    ],
    address: Annotated[
        str | None,
        typer.Option(
            "--address",
            help="Ray cluster to join ('auto', "
            "'ray://host:port'); default: a local Ray on this machine",
        ),
    ] = None,
    workers: Annotated[
        int | None,
        typer.Option(
            "--workers", min=1, help="jobs at once (a local Ray gets this many CPUs; default: all)"
        ),
    ] = None,
    job_timeout_s: Annotated[
        float | None,
        typer.Option("--job-timeout-s", min=0.0, help="cancel a job running longer than this [s]"),
    ] = None,
    progress: Annotated[bool, typer.Option("--progress/--no-progress")] = True,
) -> None:
    """Run a sweep of replays on Ray; exit 0 when every job is ok, 1 when some failed or timed out."""
    from .batch import SpecError, load_spec
    from .batch.runner import run_batch
    from .estimator.remote import RayUnavailableError

    _setup_logging(False, None)
    try:
        loaded = load_spec(spec)
    except SpecError as exc:
        for line in str(exc).splitlines():
            typer.echo(f"error: {line}", err=True)
        raise typer.Exit(2) from exc
    try:
        outcome = run_batch(
            loaded,
            out,
            address=address,
            workers=workers,
            job_timeout_s=job_timeout_s,
            progress=progress,
        )
    except RayUnavailableError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from exc
    except KeyboardInterrupt:
        typer.echo(
            f"interrupted: finished jobs are in {out}/; run the same command again to resume",
            err=True,
        )
        raise typer.Exit(130) from None
    n = len(outcome.jobs)
    typer.echo(
        f"{n} jobs ({outcome.skipped} already done): {outcome.count('ok')} ok, {outcome.count('failed')} failed, "
        f"{outcome.count('timeout')} timeout -> {outcome.csv_path}, {outcome.summary_path}"
    )
    for note in outcome.notes:
        typer.echo(f"note: {note}", err=True)
    if not outcome.all_ok:
        raise typer.Exit(1)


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

"""Compare finished runs: a Markdown metrics table, PNG plots and a self-contained HTML report.

``evaluate(run_dirs, out=None, dataset=None)`` reads each run folder written by
:func:`urbannav_gtsam.results.write_outputs` (``metrics.json``, ``trajectory.csv``,
``satellites.csv``, ``run.json``) and writes into ``out`` (default: the first run's parent /
``evaluation``):

* ``evaluation.md`` -- the comparison table (one row per run, then one per truth region) and notes;
* ``top_view.png`` -- all trajectories and the truth in local ENU [m] over the building footprints;
* ``error_vs_time.png`` -- horizontal error at the truth epochs vs time, shaded by region label;
* ``error_enu_vs_time.png`` -- East, North and Up error vs time, each run with its reported
  3-sigma band, so a vertical excursion and overconfident sigmas show (the title gives each run's
  share of epochs beyond 3 sigma and within 1 sigma per axis);
* ``error_cdf.png`` -- CDF of the horizontal error per run;
* ``satellites.png`` -- satellites used / NLOS / excluded per epoch, one panel per run with
  visibility labels (building-map runs);
* ``report.html`` -- the table, the notes and all PNGs embedded as base64.

The table's numbers are the runs' own ``metrics.json``. Per-epoch errors for the plots come from
:func:`urbannav_gtsam.metrics.epoch_errors_enu` with the truth of the dataset (``dataset``, else
the path recorded in the run's ``run.json``); they are checked against ``metrics.json`` and a
mismatch is reported as a note. Region labels come from the truth, else from the region segments
``run.json`` recorded at scoring time. A run folder without ``metrics.json`` but with
``trajectory.csv`` (a run without truth) is drawn in the top view only; a folder with neither is
an :class:`EvaluationError`. Error axes are clipped at the 99th percentile of all errors when the
maximum lies far above it (the plots say so).
"""

from __future__ import annotations

import base64
import html
import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from urbannav_gtsam.datasets.base import Dataset
from urbannav_gtsam.errors import UrbanNavError
from urbannav_gtsam.geodesy import LocalFrame
from urbannav_gtsam.metrics import (
    ACCURACY_KEYS,
    accuracy_stats,
    beyond_sigma_share,
    epoch_errors_enu,
    sigmas_at_truth,
    within_sigma_share,
)
from urbannav_gtsam.outputs import SATELLITES_HEADER, read_trajectory_csv
from urbannav_gtsam.records import Estimate, GpsTime, Truth

log = logging.getLogger("urbannav_gtsam.evaluate")

#: Error axes are clipped at this percentile of all horizontal errors [%] ...
CLIP_PERCENTILE = 99.0
#: ... when the largest error exceeds the clip value by this factor.
CLIP_FACTOR = 1.5
DPI = 150
PLOT_FILES = (
    "top_view.png",
    "error_vs_time.png",
    "error_enu_vs_time.png",
    "error_cdf.png",
    "satellites.png",
)
_REGION_COLOURS = ("#fde0c5", "#c9e4f5", "#d5efcf", "#eadcf2", "#f9f3c2", "#f6d0d9")


class EvaluationError(UrbanNavError):
    """A run folder that is missing or is no run output, or a dataset that cannot be opened."""


@dataclass
class RunData:
    """One run folder as read back: metrics (None without truth), run.json, trajectory, satellites."""

    path: Path
    name: str
    config: str
    metrics: dict | None
    run_info: dict | None
    estimates: list[Estimate]
    satellites: dict[str, np.ndarray] | None = None
    errors_enu: np.ndarray | None = None  # (N truth, 3) [m], NaN where unavailable
    truth_in_loop: bool = False  # the run's estimator consumed something derived from the truth
    sigmas_enu: np.ndarray | None = None  # (N truth, 3) reported 1-sigma [m], NaN where none


@dataclass
class Evaluation:
    """What :func:`evaluate` produced."""

    runs: list[RunData]
    out_dir: Path
    table_md: str
    markdown_path: Path
    html_path: Path
    plots: dict[str, Path] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


# ------------------------------------------------------------------------------------ reading
def _read_json(path: Path) -> dict:
    """A JSON object from ``path``; :class:`EvaluationError` for unreadable, non-UTF-8 or
    non-JSON files and for JSON that is not an object (a list, a string)."""
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError as exc:
        raise EvaluationError(
            f"{path}: not UTF-8 text (binary? byte {exc.start}): not a file written by "
            "`urbannav replay`"
        ) from exc
    except (OSError, json.JSONDecodeError) as exc:
        raise EvaluationError(f"{path}: cannot read JSON ({exc})") from exc
    if not isinstance(doc, dict):
        raise EvaluationError(
            f"{path}: expected a JSON object as `urbannav replay` writes, got a "
            f"{type(doc).__name__}"
        )
    return doc


def read_satellites_csv(path: Path) -> dict[str, np.ndarray]:
    """Columns of a ``satellites.csv`` (header :data:`~urbannav_gtsam.outputs.SATELLITES_HEADER`)
    as arrays: numbers as float/int, ``sat_id``/``system``/``visibility``/``action`` as str."""
    lines = Path(path).read_text(encoding="utf-8").splitlines()
    if not lines or lines[0].strip() != SATELLITES_HEADER:
        raise EvaluationError(
            f"{path}: not a satellites CSV (expected header {SATELLITES_HEADER!r})"
        )
    names = SATELLITES_HEADER.split(",")
    rows = [ln.split(",") for ln in lines[1:] if ln.strip()]
    cols = list(zip(*rows)) if rows else [()] * len(names)
    out: dict[str, np.ndarray] = {}
    for name, col in zip(names, cols):
        if name == "gps_week":
            out[name] = np.asarray(col, int)
        elif name in ("tow_s", "elevation_deg", "cn0_dbhz", "residual_m", "weight"):
            out[name] = np.asarray(col, float)
        else:
            out[name] = np.asarray(col, str)
    return out


#: Appended to the name (table rows, plot legends) of a run with the truth in its loop.
TRUTH_IN_LOOP_MARK = " [TRUTH IN LOOP]"


def load_run(run_dir: Path) -> RunData:
    """Read one run folder; :class:`EvaluationError` naming it when it is no run output."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise EvaluationError(f"{run_dir}: run folder does not exist")
    metrics_p, traj_p, run_p = (
        run_dir / "metrics.json",
        run_dir / "trajectory.csv",
        run_dir / "run.json",
    )
    if not metrics_p.is_file() and not traj_p.is_file():
        raise EvaluationError(
            f"{run_dir}: not a run folder (no metrics.json and no trajectory.csv; "
            "write one with `urbannav replay --out DIR`)"
        )
    metrics = _read_json(metrics_p) if metrics_p.is_file() else None
    run_info = _read_json(run_p) if run_p.is_file() else None
    try:
        estimates = read_trajectory_csv(traj_p) if traj_p.is_file() else []
    except (OSError, ValueError) as exc:
        raise EvaluationError(f"{run_dir}: {exc}") from exc
    config = None
    if metrics is not None:
        config = metrics.get("config")
    if config is None and run_info is not None:
        config = (run_info.get("config") or {}).get("name") or (run_info.get("run") or {}).get(
            "config"
        )
    config = str(config or run_dir.name)
    sats = None
    if (run_dir / "satellites.csv").is_file():
        sats = read_satellites_csv(run_dir / "satellites.csv")
    in_loop = bool((metrics or {}).get("truth_in_loop") or (run_info or {}).get("truth_in_loop"))
    name = config + (TRUTH_IN_LOOP_MARK if in_loop else "")
    return RunData(run_dir, name, config, metrics, run_info, estimates, sats, truth_in_loop=in_loop)


def _open_dataset(
    spec: Path | str | Dataset | None, runs: list[RunData], notes: list[str]
) -> Dataset | None:
    """The dataset to take truth and buildings from: ``spec`` (errors are fatal), else the one
    recorded in the runs' run.json (failures become notes)."""
    from urbannav_gtsam.datasets import (
        DatasetError,
        SyntheticDataset,
        TruthError,
        open_dataset,
    )

    if isinstance(spec, Dataset):
        return spec
    if spec is not None:
        try:
            return open_dataset(Path(spec))
        except (DatasetError, TruthError, OSError, ValueError) as exc:
            raise EvaluationError(f"--dataset {spec}: {exc}") from exc
    infos = [
        r.run_info.get("dataset")
        for r in runs
        if r.run_info and isinstance(r.run_info.get("dataset"), dict)
    ]
    names = {i.get("name") for i in infos}
    if len(names) > 1:
        notes.append(
            f"the runs come from different datasets ({', '.join(sorted(map(str, names)))}); "
            "truth and buildings are those of the first"
        )
    for info in infos:
        try:
            if info.get("path"):
                truth = (info.get("truth") or {}).get("source")
                truth = Path(truth) if truth and Path(truth).is_file() else None
                return open_dataset(Path(info["path"]), truth=truth)
            if info.get("synthetic"):
                return SyntheticDataset(**info["synthetic"])
        except Exception as exc:
            notes.append(
                f"could not open the dataset recorded in run.json ({info.get('path')}): {exc}"
            )
            return None
    if infos or runs:
        notes.append(
            "no dataset given (--dataset) or recorded in run.json: no truth and no buildings in the plots"
        )
    return None


def _truth_regions(truth: Truth, runs: list[RunData]) -> np.ndarray | None:
    """Region label per truth epoch: the truth's own, else the segments a run.json recorded."""
    if truth.region is not None and len(truth.region) == len(truth):
        return np.asarray(truth.region).astype(str)
    for r in runs:
        segs = (((r.run_info or {}).get("dataset") or {}).get("truth") or {}).get("regions") or []
        if not segs:
            continue
        labels = np.full(len(truth), "", dtype=object)
        for k, t in enumerate(truth.times):
            for week, first, last, lab in segs:
                if t.week == week and first - 1e-6 <= t.tow <= last + 1e-6:
                    labels[k] = lab
                    break
        return labels.astype(str)
    return None


# ------------------------------------------------------------------------------------ table
def _fmt(v: Any, nd: int = 2) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    if isinstance(v, int) and not isinstance(v, bool):
        return str(v)
    return f"{float(v):.{nd}f}"


TABLE_COLUMNS = (
    "run",
    "region",
    "epochs",
    "availability",
    "RMSE 2D [m]",
    "RMSE 3D [m]",
    "mean 2D [m]",
    "median 2D [m]",
    "p95 2D [m]",
    "max 2D [m]",
    "max 3D [m]",
)


def table_rows(runs: list[RunData]) -> list[list[str]]:
    """Rows of the comparison table: per run the whole drive ("all"), then each truth region."""
    rows = []
    for r in runs:
        m = r.metrics
        if m is None:
            rows.append(
                [r.name, "all", "-", "-", *(["no truth"] + ["-"] * (len(ACCURACY_KEYS) - 1))]
            )
            continue
        rows.append(
            [
                r.name,
                "all",
                _fmt(m.get("epochs")),
                _fmt(m.get("availability"), 3),
                *(_fmt(m.get(k)) for k in ACCURACY_KEYS),
            ]
        )
        for label, rm in (m.get("regions") or {}).items():
            rows.append(
                [
                    r.name,
                    str(label),
                    _fmt(rm.get("epochs")),
                    _fmt(rm.get("availability"), 3),
                    *(_fmt(rm.get(k)) for k in ACCURACY_KEYS),
                ]
            )
    return rows


def markdown_table(runs: list[RunData]) -> str:
    """The comparison table as GitHub Markdown (numbers from each run's metrics.json)."""
    rows = table_rows(runs)
    widths = [
        max(len(h), *(len(r[i]) for r in rows)) if rows else len(h)
        for i, h in enumerate(TABLE_COLUMNS)
    ]

    def line(cells):
        return (
            "| "
            + " | ".join(
                c.ljust(w) if i < 2 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths))
            )
            + " |"
        )

    sep = (
        "|"
        + "|".join(
            ("-" * (w + 2)) if i < 2 else ("-" * (w + 1) + ":") for i, w in enumerate(widths)
        )
        + "|"
    )
    return "\n".join([line(TABLE_COLUMNS), sep, *(line(r) for r in rows)])


INTEGRITY_COLUMNS = (
    "run",
    "output",
    "RMSE 2D [m]",
    "beyond 3 sigma",
    "median HPL [m]",
    "median VPL [m]",
    "misleading",
    "misleading share",
)


def integrity_rows(runs: list[RunData]) -> list[list[str]]:
    """Per run and output (the smoothed result, ``online``, each ``lag{L}s``): the protection
    levels and the misleading epochs (2D error > HPL or vertical > VPL) from metrics.json; runs
    scored before the protection levels existed give no rows."""
    rows = []
    for r in runs:
        m = r.metrics or {}
        if "misleading_epochs" not in m:
            continue
        outputs = [("smoothed", m), ("online", m.get("online") or {})]
        outputs += [(k, v) for k, v in m.items() if k.startswith("lag") and isinstance(v, dict)]
        for name, o in outputs:
            if "misleading_epochs" not in o:
                continue
            rows.append(
                [
                    r.name,
                    name,
                    _fmt(o.get("rmse_2d_m")),
                    _fmt(o.get("beyond_3sigma"), 3),
                    _fmt(o.get("hpl_m_median")),
                    _fmt(o.get("vpl_m_median")),
                    f"{o.get('misleading_epochs')} / {o.get('protected_epochs')}",
                    _fmt(o.get("misleading_share"), 3),
                ]
            )
    return rows


def integrity_markdown(runs: list[RunData]) -> str:
    """The integrity table (:func:`integrity_rows`) as Markdown, with each run's latency; empty
    when no run has protection levels."""
    rows = integrity_rows(runs)
    if not rows:
        return ""
    out = [
        "| " + " | ".join(INTEGRITY_COLUMNS) + " |",
        "|" + "|".join("---" if i < 2 else "---:" for i in range(len(INTEGRITY_COLUMNS))) + "|",
    ]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    lat = [
        f"{r.name}: p50 {_fmt(lm.get('p50'), 1)} ms, p99 {_fmt(lm.get('p99'), 1)} ms, "
        f"max {_fmt(lm.get('max'), 0)} ms over {lm.get('epochs')} epochs"
        for r in runs
        if isinstance(lm := (r.metrics or {}).get("latency_ms"), dict) and lm.get("epochs")
    ]
    if lat:
        out += ["", "Processing time per GNSS epoch (online pass): " + "; ".join(lat) + "."]
    return "\n".join(out)


# ------------------------------------------------------------------------------------ plots
def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _colours(n: int) -> list:
    plt = _plt()
    cmap = plt.get_cmap("tab10")
    return [cmap(i % 10) for i in range(n)]


def _seconds(times: list[GpsTime], t0: GpsTime) -> np.ndarray:
    return np.array([float(t - t0) for t in times])


def _clip_value(errors: list[np.ndarray]) -> tuple[float | None, float]:
    """(clip value or None, overall max) of horizontal errors [m]."""
    allv = np.concatenate([e for e in errors if e.size]) if errors else np.zeros(0)
    allv = allv[np.isfinite(allv)]
    if allv.size == 0:
        return None, 0.0
    vmax = float(allv.max())
    clip = float(np.percentile(allv, CLIP_PERCENTILE))
    return (clip * 1.05 if vmax > CLIP_FACTOR * clip and clip > 0 else None), vmax


def _save(fig, path: Path) -> Path:
    fig.savefig(path, dpi=DPI, bbox_inches="tight")
    _plt().close(fig)
    return path


def plot_top_view(
    path: Path,
    runs: list[RunData],
    frame: LocalFrame,
    truth: Truth | None,
    footprints: list | None,
    colours: list,
) -> Path:
    """Trajectories and truth in local ENU [m] over the building footprints (filled light grey)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(9.0, 8.0))
    pts = []
    if truth is not None and len(truth):
        te = frame.to_enu(np.asarray(truth.pos_ecef_m, float))
        pts.append(te[:, :2])
    tracks = []
    for r in runs:
        if r.estimates:
            enu = frame.to_enu(np.array([e.pos_ecef_m for e in r.estimates], float))
            tracks.append(enu[:, :2])
            lo, hi = np.percentile(enu[:, :2], [1, 99], axis=0)
            pts.append(np.vstack([lo, hi]))
        else:
            tracks.append(None)
    allp = np.vstack(pts) if pts else np.zeros((1, 2))
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    pad = max(20.0, 0.06 * float(np.max(hi - lo)))
    lo, hi = lo - pad, hi + pad
    if footprints:
        from matplotlib.patches import Polygon as MplPolygon

        for poly in footprints:
            minx, miny, maxx, maxy = poly.bounds
            if maxx < lo[0] or minx > hi[0] or maxy < lo[1] or miny > hi[1]:
                continue
            ax.add_patch(
                MplPolygon(
                    np.asarray(poly.exterior.coords)[:, :2],
                    closed=True,
                    facecolor="#d9d9d9",
                    edgecolor="#a6a6a6",
                    linewidth=0.6,
                    zorder=1,
                )
            )
        ax.plot(
            [],
            [],
            marker="s",
            linestyle="none",
            markersize=10,
            markerfacecolor="#d9d9d9",
            markeredgecolor="#a6a6a6",
            label="building footprints",
        )
    if truth is not None and len(truth):
        ax.plot(te[:, 0], te[:, 1], color="black", linewidth=2.2, zorder=3, label="truth")
        ax.plot(
            te[0, 0], te[0, 1], marker="o", color="black", markersize=7, zorder=6, linestyle="none"
        )
        ax.annotate(
            "start",
            (te[0, 0], te[0, 1]),
            textcoords="offset points",
            xytext=(10, -4),
            fontsize=9,
            zorder=7,
            bbox={
                "boxstyle": "round,pad=0.2",
                "facecolor": "white",
                "edgecolor": "black",
                "linewidth": 0.6,
                "alpha": 0.9,
            },
        )
    outside = []
    # the least accurate run is drawn first, the best last (on top); the legend keeps the run order
    worst_first = sorted(
        range(len(runs)), key=lambda i: -((runs[i].metrics or {}).get("rmse_2d_m") or math.inf)
    )
    layer = {i: 4.0 + 0.01 * k for k, i in enumerate(worst_first)}
    for i, (r, tr, c) in enumerate(zip(runs, tracks, colours)):
        if tr is None:
            continue
        ax.plot(
            tr[:, 0],
            tr[:, 1],
            color=c,
            linewidth=1.3,
            alpha=0.9,
            zorder=layer[i],
            label=r.name + ("" if r.metrics is not None else " (no truth)"),
        )
        n_out = int(
            np.sum(
                (tr[:, 0] < lo[0]) | (tr[:, 0] > hi[0]) | (tr[:, 1] < lo[1]) | (tr[:, 1] > hi[1])
            )
        )
        if n_out:
            outside.append(f"{r.name}: {n_out}")
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("East [m]")
    ax.set_ylabel("North [m]")
    title = "Top view (local ENU at the dataset origin)"
    if outside:
        title += "\nepochs outside the view: " + ", ".join(outside)
    ax.set_title(title)
    ax.grid(True, alpha=0.4, zorder=0)
    ax.set_axisbelow(True)
    ax.legend(loc="best", fontsize=9, framealpha=0.9)
    return _save(fig, path)


def _region_spans(t: np.ndarray, labels: np.ndarray) -> list[tuple[float, float, str]]:
    spans: list[tuple[float, float, str]] = []
    for k, lab in enumerate(labels):
        if not lab:
            continue
        if spans and spans[-1][2] == lab and k > 0 and labels[k - 1] == lab:
            spans[-1] = (spans[-1][0], float(t[k]), lab)
        else:
            spans.append((float(t[k]), float(t[k]), lab))
    return spans


def plot_error_vs_time(
    path: Path, runs: list[RunData], truth: Truth, regions: np.ndarray | None, colours: list
) -> Path:
    """Horizontal error [m] at the truth epochs vs time since the first truth epoch [s], shaded by
    region label. When one run's outliers would squash the others the linear panel is clipped at
    the 99th percentile of all errors and a logarithmic panel below shows every epoch."""
    plt = _plt()
    from matplotlib.patches import Patch

    t = _seconds(truth.times, truth.times[0])
    e2s = [np.hypot(r.errors_enu[:, 0], r.errors_enu[:, 1]) for r in runs]
    clip, vmax = _clip_value(e2s)
    if clip is not None:
        fig, (ax, axl) = plt.subplots(
            2, 1, figsize=(11.0, 7.6), sharex=True, height_ratios=(1.25, 1.0)
        )
        panels = (ax, axl)
    else:
        fig, ax = plt.subplots(figsize=(11.0, 4.8))
        axl, panels = None, (ax,)
    top = clip if clip is not None else max(vmax * 1.05, 1.0)
    handles_regions = []
    if regions is not None:
        half = 0.5 * (float(np.median(np.diff(t))) if len(t) > 1 else 1.0)
        cmap = {
            lab: _REGION_COLOURS[i % len(_REGION_COLOURS)]
            for i, lab in enumerate(dict.fromkeys(x for x in regions if x))
        }
        for a, b, lab in _region_spans(t, regions):
            for axis in panels:
                axis.axvspan(a - half, b + half, color=cmap[lab], alpha=0.6, zorder=0, linewidth=0)
        handles_regions = [
            Patch(facecolor=col, alpha=0.6, label=f"region: {lab}") for lab, col in cmap.items()
        ]
    for r, e2, c in zip(runs, e2s, colours):
        ax.plot(t, e2, color=c, linewidth=1.1, label=r.name, zorder=3)
        if axl is not None:
            axl.plot(t, np.where(e2 > 0, e2, np.nan), color=c, linewidth=1.0, zorder=3)
    ax.set_ylim(0.0, top)
    finite = np.concatenate(e2s)
    finite = finite[np.isfinite(finite) & (finite > 0)]
    if axl is not None and finite.size:
        axl.set_yscale("log")
        axl.set_ylim(max(0.05, 0.8 * float(finite.min())), 1.3 * float(finite.max()))
        axl.set_ylabel("horizontal error [m], log scale")
        axl.grid(True, which="minor", alpha=0.15)
    ax.set_xlim(t[0], t[-1])
    panels[-1].set_xlabel(
        f"time since the first truth epoch [s] (GPS week {truth.times[0].week}, tow {truth.times[0].tow:.0f} s)"
    )
    ax.set_ylabel("horizontal error [m]")
    title = "Horizontal error at the truth epochs"
    if clip is not None:
        title += (
            f"\n(top: y axis clipped at {clip:.1f} m, the {CLIP_PERCENTILE:.0f}th percentile of all errors; "
            f"max {vmax:.1f} m -- the log panel below shows everything)"
        )
    ax.set_title(title)
    for axis in panels:
        axis.grid(True, which="major", alpha=0.4)
    lines_h, _ = ax.get_legend_handles_labels()
    ax.legend(
        handles=lines_h + handles_regions,
        loc="upper left",
        bbox_to_anchor=(1.01, 1.0),
        fontsize=9,
        borderaxespad=0.0,
    )
    fig.tight_layout()
    return _save(fig, path)


def plot_error_enu_vs_time(path: Path, runs: list[RunData], truth: Truth, colours: list) -> Path:
    """East, North and Up error [m] at the truth epochs vs time, one panel per axis, each run's
    line inside its reported +-3-sigma band (none where the run reports no sigma). The y axis of
    a panel is clipped like the horizontal plot's when one run's outliers would squash the rest."""
    plt = _plt()
    t = _seconds(truth.times, truth.times[0])
    fig, axes = plt.subplots(3, 1, figsize=(11.0, 8.4), sharex=True)
    notes = []
    for r in runs:
        sig = r.sigmas_enu if r.sigmas_enu is not None else np.full_like(r.errors_enu, np.nan)
        beyond = beyond_sigma_share(r.errors_enu, sig)
        within = within_sigma_share(r.errors_enu, sig)
        if beyond is None:
            notes.append(f"{r.name}: no sigma")
        else:
            notes.append(
                f"{r.name}: {100 * beyond:.1f} % beyond 3σ, within 1σ E/N/U "
                + "/".join(f"{100 * w:.0f}" for w in within)
                + " %"
            )
    for a, (ax, name) in enumerate(zip(axes, ("East", "North", "Up"))):
        values = [np.abs(r.errors_enu[:, a]) for r in runs]
        clip, vmax = _clip_value(values)
        top = clip if clip is not None else max(vmax * 1.1, 1.0)
        for r, c in zip(runs, colours):
            e = r.errors_enu[:, a]
            if r.sigmas_enu is not None and np.isfinite(r.sigmas_enu[:, a]).any():
                band = 3.0 * r.sigmas_enu[:, a]
                ax.fill_between(t, -band, band, color=c, alpha=0.15, linewidth=0, zorder=1)
            ax.plot(t, e, color=c, linewidth=1.0, label=r.name, zorder=3)
        ax.axhline(0.0, color="0.3", linewidth=0.6, zorder=2)
        ax.set_ylim(-top, top)
        ax.set_ylabel(f"{name} error [m]" + (" (clipped)" if clip is not None else ""))
        ax.grid(True, alpha=0.4)
    axes[0].set_xlim(t[0], t[-1])
    axes[-1].set_xlabel(
        f"time since the first truth epoch [s] (GPS week {truth.times[0].week}, tow {truth.times[0].tow:.0f} s)"
    )
    axes[0].set_title(
        "Error per axis at the truth epochs; shaded: the reported ±3σ band\n" + "; ".join(notes),
        fontsize=9,
    )
    axes[0].legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=9, borderaxespad=0.0)
    fig.tight_layout()
    return _save(fig, path)


def plot_error_cdf(path: Path, runs: list[RunData], colours: list) -> Path:
    """Empirical CDF of the horizontal error [m] per run (available truth epochs)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(8.0, 5.5))
    e2s = []
    for r, c in zip(runs, colours):
        if r.errors_enu is None:
            continue
        e2 = np.hypot(r.errors_enu[:, 0], r.errors_enu[:, 1])
        e2 = np.sort(e2[np.isfinite(e2)])
        if not e2.size:
            continue
        e2s.append(e2)
        frac = np.arange(1, e2.size + 1) / r.errors_enu.shape[0]  # unavailable epochs never reach 1
        ax.step(
            e2,
            frac,
            where="post",
            color=c,
            linewidth=1.5,
            label=f"{r.name} (median {np.median(e2):.1f} m, p95 {np.percentile(e2, 95):.1f} m)",
        )
    clip, vmax = _clip_value(e2s)
    for q in (0.5, 0.95):
        ax.axhline(q, color="grey", linestyle="--", linewidth=0.8)
    ax.set_xlim(0.0, clip if clip is not None else max(vmax * 1.05, 1.0))
    ax.set_ylim(0.0, 1.0)
    ax.set_xlabel("horizontal error [m]")
    ax.set_ylabel("fraction of truth epochs")
    title = "CDF of the horizontal error"
    if clip is not None:
        title += f"\n(x axis clipped at {clip:.1f} m, the {CLIP_PERCENTILE:.0f}th percentile; max {vmax:.1f} m)"
    ax.set_title(title)
    ax.grid(True, alpha=0.4)
    ax.legend(loc="lower right", fontsize=9, framealpha=0.9)
    return _save(fig, path)


def satellite_counts(sats: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Per epoch of a satellites.csv: ``week``, ``tow_s`` and the counts ``tracked``, ``used``
    (weight > 0, not excluded), ``NLOS``, ``EDGE`` and ``excluded``."""
    key = np.round(sats["gps_week"] * 604800.0 + sats["tow_s"], 3)
    uniq, inv = np.unique(key, return_inverse=True)
    w = sats["weight"]
    excluded = sats["action"] == "excluded"
    used = np.isfinite(w) & (w > 0) & ~excluded
    first = np.array([np.flatnonzero(inv == i)[0] for i in range(len(uniq))], int)

    def count(mask):
        return np.bincount(inv, weights=mask.astype(float), minlength=len(uniq)).astype(int)

    return {
        "week": sats["gps_week"][first],
        "tow_s": sats["tow_s"][first],
        "tracked": count(np.ones_like(w, bool)),
        "used": count(used),
        "NLOS": count(sats["visibility"] == "NLOS"),
        "EDGE": count(sats["visibility"] == "EDGE"),
        "excluded": count(excluded),
    }


def plot_satellites(path: Path, runs: list[RunData], t0: GpsTime) -> Path | None:
    """Satellites per epoch, one panel per run with building-map visibility labels (None when no
    run has them): stacked used / excluded by the map / otherwise unused (zero or no weight), so the
    stack top is the number tracked, with the NLOS and EDGE labels as lines."""
    sel = [r for r in runs if r.satellites is not None and np.any(r.satellites["visibility"] != "")]
    if not sel:
        return None
    plt = _plt()
    from matplotlib.ticker import MaxNLocator

    fig, axes = plt.subplots(
        len(sel), 1, figsize=(11.0, 3.4 * len(sel) + 0.6), sharex=True, squeeze=False
    )
    for ax, r in zip(axes[:, 0], sel):
        c = satellite_counts(r.satellites)
        t = np.array(
            [float(GpsTime(int(wk), float(tw)) - t0) for wk, tw in zip(c["week"], c["tow_s"])]
        )
        other = c["tracked"] - c["used"] - c["excluded"]
        ax.stackplot(
            t,
            c["used"],
            c["excluded"],
            other,
            step="mid",
            colors=("#9ecae1", "#fc9272", "#d9d9d9"),
            alpha=0.95,
            labels=(
                f"used (mean {np.mean(c['used']):.1f})",
                f"excluded by the map (mean {np.mean(c['excluded']):.1f})",
                f"not used otherwise (mean {np.mean(other):.1f})",
            ),
        )
        ax.step(
            t,
            c["NLOS"],
            where="mid",
            color="#a50f15",
            linewidth=1.2,
            label=f"labelled NLOS (mean {np.mean(c['NLOS']):.1f})",
        )
        ax.step(
            t,
            c["EDGE"],
            where="mid",
            color="#e6550d",
            linestyle=":",
            linewidth=1.4,
            label=f"labelled EDGE (mean {np.mean(c['EDGE']):.1f})",
        )
        ax.set_ylabel("satellites per epoch")
        ax.set_title(
            f"{r.name}: satellites per epoch by building-map visibility and action "
            f"(stack top = tracked, mean {np.mean(c['tracked']):.1f})"
        )
        ax.set_ylim(0, max(1, int(c["tracked"].max())) + 1)
        ax.set_xlim(float(t.min()), float(t.max()))
        ax.yaxis.set_major_locator(MaxNLocator(integer=True))
        ax.grid(True, alpha=0.4)
        ax.set_axisbelow(True)
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=9, borderaxespad=0.0)
    axes[-1, 0].set_xlabel(f"time since GPS week {t0.week} tow {t0.tow:.0f} s [s]")
    fig.tight_layout()
    return _save(fig, path)


# ------------------------------------------------------------------------------------ report
def _html_report(ev: Evaluation) -> str:
    rows = table_rows(ev.runs)
    th = "".join(f"<th>{html.escape(h)}</th>" for h in TABLE_COLUMNS)
    body = []
    for r in rows:
        cls = ' class="region"' if r[1] != "all" else ""
        body.append(f"<tr{cls}>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>")
    imgs = []
    captions = {
        "top_view.png": "Top view",
        "error_vs_time.png": "Horizontal error vs time",
        "error_enu_vs_time.png": "East, North and Up error with the reported 3-sigma band",
        "error_cdf.png": "CDF of the horizontal error",
        "satellites.png": "Satellites per epoch",
    }
    for name, p in ev.plots.items():
        data = base64.b64encode(p.read_bytes()).decode("ascii")
        imgs.append(
            f'<figure><img alt="{html.escape(name)}" src="data:image/png;base64,{data}">'
            f"<figcaption>{html.escape(captions.get(name, name))}</figcaption></figure>"
        )
    notes = "".join(f"<li>{html.escape(n)}</li>" for n in ev.notes)
    irows = integrity_rows(ev.runs)
    integrity = ""
    if irows:
        ith = "".join(f"<th>{html.escape(h)}</th>" for h in INTEGRITY_COLUMNS)
        ibody = "".join(
            "<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in irows
        )
        integrity = (
            "<h2>Integrity</h2><p>Misleading: 2D error above HPL or vertical error above VPL.</p>"
            f"<table><thead><tr>{ith}</tr></thead><tbody>{ibody}</tbody></table>"
        )
    runs = "".join(
        f"<li><b>{html.escape(r.name)}</b>: {html.escape(str(r.path))}</li>" for r in ev.runs
    )
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>urbannav-gtsam evaluation</title>
<style>
body {{ font-family: system-ui, sans-serif; margin: 2em; max-width: 1400px; color: #222; }}
table {{ border-collapse: collapse; font-size: 0.9em; }}
th, td {{ border: 1px solid #ccc; padding: 4px 8px; text-align: right; }}
th:nth-child(-n+2), td:nth-child(-n+2) {{ text-align: left; }}
th {{ background: #f0f0f0; }} tr.region td {{ color: #555; background: #fafafa; }}
figure {{ margin: 1.5em 0; }} img {{ max-width: 100%; border: 1px solid #ddd; }}
figcaption {{ font-size: 0.9em; color: #555; }}
</style></head><body>
<h1>Evaluation of {len(ev.runs)} run(s)</h1>
<p>Metrics from each run's metrics.json; errors in metres at the truth epochs (2D = horizontal).</p>
<table><thead><tr>{th}</tr></thead><tbody>{"".join(body)}</tbody></table>
{integrity}
{f"<h2>Notes</h2><ul>{notes}</ul>" if notes else ""}
<h2>Runs</h2><ul>{runs}</ul>
<h2>Plots</h2>
{"".join(imgs)}
</body></html>
"""


def _unique_names(runs: list[RunData]) -> None:
    seen: dict[str, int] = {}
    for r in runs:
        seen[r.name] = seen.get(r.name, 0) + 1
    for r in runs:
        if seen[r.name] > 1:
            r.name = f"{r.config} ({r.path.name})" + (TRUTH_IN_LOOP_MARK if r.truth_in_loop else "")


def evaluate(
    run_dirs: list[Path | str],
    out: Path | str | None = None,
    dataset: Path | str | Dataset | None = None,
) -> Evaluation:
    """Compare the runs in ``run_dirs`` (see the module docstring); returns an :class:`Evaluation`.

    ``out``: output folder (default ``run_dirs[0].parent / "evaluation"``); ``dataset``: a dataset
    path or an open :class:`Dataset` for truth and buildings (default: the path in run.json).
    Raises :class:`EvaluationError` for a missing or invalid run folder or ``dataset`` path.
    """
    if not run_dirs:
        raise EvaluationError("no run folder given")
    run_dirs = [Path(p) for p in run_dirs]
    out_dir = Path(out) if out is not None else run_dirs[0].resolve().parent / "evaluation"
    runs = [load_run(p) for p in run_dirs]
    _unique_names(runs)
    notes: list[str] = []
    for (
        r
    ) in runs:  # run.json status (written "running" first, then complete / interrupted / failed)
        status = (r.run_info or {}).get("status")
        if status is not None and status != "complete":
            notes.append(
                f"{r.name} ({r.path}): run.json status is {status!r}, not 'complete': its outputs may be "
                "partial"
            )
    oracles = [r.name for r in runs if r.truth_in_loop]
    if oracles:
        notes.append(
            f"{', '.join(oracles)}: the truth was in the estimator's loop (run.json truth_in_loop, "
            "inputs): oracle runs, not navigation results"
        )
    ds = _open_dataset(dataset, runs, notes)
    truth = ds.truth if ds is not None and ds.truth is not None and len(ds.truth) else None
    regions = _truth_regions(truth, runs) if truth is not None else None

    for r in runs:
        if r.metrics is None:
            notes.append(
                f"{r.name} ({r.path}): no metrics.json (run without truth): drawn in the top view "
                "only, left out of the error plots"
            )
            continue
        if truth is None:
            continue
        r.errors_enu = epoch_errors_enu(r.estimates, truth)
        r.sigmas_enu = sigmas_at_truth(r.estimates, truth)
        again = accuracy_stats(r.errors_enu)
        m = r.metrics
        bad = [
            k
            for k in ("availability", "rmse_2d_m", "max_2d_m")
            if (again.get(k) is None) != (m.get(k) is None)
            or (again.get(k) is not None and abs(again[k] - m[k]) > 0.01 + 1e-3 * abs(m[k]))
        ]
        if bad or again["epochs"] != m.get("epochs"):
            notes.append(
                f"{r.name}: errors recomputed with the dataset's truth differ from its metrics.json "
                f"({', '.join(bad) or 'epochs'}: {', '.join(f'{again.get(k)} vs {m.get(k)}' for k in (bad or ['epochs']))}); "
                "the truth may not be the one the run was scored with"
            )
    if truth is None and any(r.metrics is not None for r in runs):
        notes.append("no truth available (dataset not found or without truth): error plots skipped")
    if truth is not None and regions is None:
        notes.append("the truth has no region labels: error plot not shaded by region")

    out_dir.mkdir(parents=True, exist_ok=True)
    colours = _colours(len(runs))
    origin = None
    if ds is not None and ds.origin_ecef_m is not None:
        origin = ds.origin_ecef_m
    else:
        for r in runs:
            o = ((r.run_info or {}).get("dataset") or {}).get("origin_ecef_m")
            if o is not None:
                origin = np.asarray(o, float)
                break
    if origin is None:
        firsts = [r.estimates[0].pos_ecef_m for r in runs if r.estimates]
        origin = firsts[0] if firsts else np.array([6378137.0, 0.0, 0.0])
    frame = LocalFrame(np.asarray(origin, float))
    footprints = None
    if ds is not None and ds.buildings is not None:
        try:
            from urbannav_gtsam.maps import BuildingMap

            footprints = BuildingMap.from_file(
                Path(ds.buildings), frame.origin_ecef_m
            ).footprints_enu
        except Exception as exc:
            notes.append(f"building model {ds.buildings} not drawn: {exc}")
    elif ds is not None:
        notes.append(f"dataset {ds.name} has no building model: top view without footprints")

    plots: dict[str, Path] = {}
    plots["top_view.png"] = plot_top_view(
        out_dir / "top_view.png", runs, frame, truth, footprints, colours
    )
    scored = [(r, c) for r, c in zip(runs, colours) if r.errors_enu is not None]
    if scored:
        rs, cs = [r for r, _ in scored], [c for _, c in scored]
        plots["error_vs_time.png"] = plot_error_vs_time(
            out_dir / "error_vs_time.png", rs, truth, regions, cs
        )
        plots["error_enu_vs_time.png"] = plot_error_enu_vs_time(
            out_dir / "error_enu_vs_time.png", rs, truth, cs
        )
        plots["error_cdf.png"] = plot_error_cdf(out_dir / "error_cdf.png", rs, cs)
    if truth is not None:
        t0 = truth.times[0]
    else:
        starts = [r.estimates[0].time for r in runs if r.estimates]
        t0 = min(starts) if starts else GpsTime(0, 0.0)
    sat = plot_satellites(out_dir / "satellites.png", runs, t0)
    if sat is not None:
        plots["satellites.png"] = sat
    no_vis = [
        r.name for r in runs if r.satellites is None or not np.any(r.satellites["visibility"] != "")
    ]
    if no_vis:
        notes.append(
            "no building-map visibility labels (no satellites panel): " + ", ".join(no_vis)
        )
    for stale in PLOT_FILES:
        if stale not in plots and (out_dir / stale).exists():
            (out_dir / stale).unlink()

    table = markdown_table(runs)
    md = [
        "# Evaluation",
        "",
        f"Runs: {', '.join(f'{r.name} ({r.path})' for r in runs)}",
        "",
        "Errors in metres at the truth epochs (2D = horizontal), from each run's metrics.json.",
        "",
        table,
        "",
    ]
    integrity = integrity_markdown(runs)
    if integrity:
        md += [
            "## Integrity",
            "",
            "Protection levels at the run's integrity risk; misleading = 2D error above HPL or "
            "vertical error above VPL (scored epochs with both levels).",
            "",
            integrity,
            "",
        ]
    if notes:
        md += ["## Notes", "", *(f"- {n}" for n in notes), ""]
    md += ["## Plots", "", *(f"![{name}]({name})" for name in plots), ""]
    md_path = out_dir / "evaluation.md"
    md_path.write_text("\n".join(md), encoding="utf-8")
    ev = Evaluation(runs, out_dir, table, md_path, out_dir / "report.html", plots, notes)
    ev.html_path.write_text(_html_report(ev), encoding="utf-8")
    return ev

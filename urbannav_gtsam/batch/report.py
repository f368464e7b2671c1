"""A sweep's report: ``batch.csv`` (one row per job) and ``summary.md`` (per config and region).

``batch.csv`` columns: ``dataset,seed,config,status,error`` then, from the job's metrics.json,
``rmse_2d_m,rmse_3d_m,max_3d_m,p95_2d_m,online_rmse_2d_m,beyond_3sigma`` ([m]; beyond_3sigma a
share, see :func:`urbannav_gtsam.metrics.beyond_sigma_share`), ``runtime_s`` (the job's wall
time on its worker [s]), ``availability``, ``job_id``, then ``rmse_3d_m:<region>`` per truth
region. ``status``: ok | failed | timeout | interrupted | not run; empty cells where a value is
unknown.

``summary.md``: per config (all its ok jobs) and per config, dataset and region, the median,
worst and spread (worst minus best) of the 3D and 2D RMSE over the seeds, and per config the
smoothed sigma's calibration over its jobs (the median share beyond 3 sigma, and per axis the rms
of the jobs' ``error_over_sigma_rms_enu``, about 1 for honest sigmas, beside the range an honest
sigma's rms shows over that many jobs, ``honest_rms_range``); the failed jobs; and,
per config, the ``urbannav evaluate`` report of its worst and its median job (by 3D RMSE).
"""

from __future__ import annotations

import csv
import io
import json
import logging
from pathlib import Path

import numpy as np

from ..atomic import atomic_write_text
from .jobs import Job

log = logging.getLogger("urbannav_gtsam.batch")

COLUMNS = [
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
    "availability",
    "job_id",
]


def _metrics(job_dir: Path) -> dict | None:
    try:
        return json.loads((job_dir / "metrics.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def job_row(job: Job, out: Path, record: dict | None) -> dict:
    """One batch.csv row (values, not yet formatted) plus ``_regions``: region -> its metrics."""
    rec = record or {}
    status = rec.get("status", "not run")
    row = {
        "dataset": job.dataset.label,
        "seed": job.dataset.seed,
        "config": job.config_name,
        "status": status,
        "error": rec.get("error"),
        "runtime_s": rec.get("runtime_s"),
        "job_id": job.id,
        "_regions": {},
        "_error_over_sigma_rms_enu": None,
    }
    m = _metrics(job.dir(out)) if status == "ok" else None
    if m is not None:
        for k in (
            "rmse_2d_m",
            "rmse_3d_m",
            "max_3d_m",
            "p95_2d_m",
            "beyond_3sigma",
            "availability",
        ):
            row[k] = m.get(k)
        row["online_rmse_2d_m"] = (m.get("online") or {}).get("rmse_2d_m", m.get("rmse_2d_m"))
        row["_regions"] = m.get("regions") or {}
        row["_error_over_sigma_rms_enu"] = m.get("error_over_sigma_rms_enu")
    return row


def _cell(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.4g}" if abs(v) < 1e-3 and v != 0 else f"{v:.4f}".rstrip("0").rstrip(".")
    return str(v)


def write_csv(path: Path, rows: list[dict]) -> Path:
    regions = sorted({r for row in rows for r in row["_regions"]})
    cols = COLUMNS + [f"rmse_3d_m:{r}" for r in regions]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for row in rows:
        vals = [row.get(c) for c in COLUMNS] + [
            (row["_regions"].get(r) or {}).get("rmse_3d_m") for r in regions
        ]
        w.writerow([_cell(v) for v in vals])
    return atomic_write_text(path, buf.getvalue())


def _stats(values: list[float | None]) -> tuple[int, float | None, float | None, float | None]:
    v = np.array([x for x in values if x is not None], float)
    if not len(v):
        return 0, None, None, None
    return len(v), float(np.median(v)), float(v.max()), float(v.max() - v.min())


def _f(v: float | None) -> str:
    return "-" if v is None else f"{v:.2f}"


def pooled_error_over_sigma(rows: list[dict]) -> list[float | None]:
    """Per axis (E, N, U) the rms over the rows of their ``error_over_sigma_rms_enu`` (the
    square root of the mean of their squares, so each job counts by its share of the error
    variance, not its epochs); None on an axis no row has."""
    out: list[float | None] = []
    for a in range(3):
        v = [
            float(r["_error_over_sigma_rms_enu"][a])
            for r in rows
            if r.get("_error_over_sigma_rms_enu") is not None
            and r["_error_over_sigma_rms_enu"][a] is not None
        ]
        out.append(float(np.sqrt(np.mean(np.square(v)))) if v else None)
    return out


def honest_rms_range(n_jobs: int, coverage: float = 0.95) -> tuple[float, float] | None:
    """The range [-] that the rms of ``n_jobs`` independent unit-normal draws falls in with
    probability ``coverage`` (the chi-square quantiles over ``n_jobs`` degrees of freedom, square
    root of their mean): what a pooled error / sigma rms of honest sigmas shows when each job's
    error on an axis is one draw, as a level error is. An axis whose error varies within the jobs
    pools more draws, so its honest rms lies closer to 1 than this. None without jobs."""
    if n_jobs < 1:
        return None
    from scipy.stats import chi2

    lo, hi = chi2.ppf([(1 - coverage) / 2, (1 + coverage) / 2], n_jobs)
    return float(np.sqrt(lo / n_jobs)), float(np.sqrt(hi / n_jobs))


def _range_text(r: tuple[float, float] | None) -> str:
    return "-" if r is None else f"{r[0]:.2f}-{r[1]:.2f}"


def summary_tables(rows: list[dict]) -> tuple[str, str]:
    """(per config table, per config x dataset x region table) in Markdown."""
    ok = [r for r in rows if r["status"] == "ok"]
    configs = list(dict.fromkeys(r["config"] for r in rows))
    t1 = [
        (
            "| config | jobs ok / all | median 3D RMSE m | worst 3D RMSE m | spread 3D m | median 2D RMSE m | "
            "worst 2D RMSE m | median beyond 3 sigma | error / sigma rms E / N / U | "
            "honest range, one draw per job (95 %) |"
        ),
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c in configs:
        rc = [r for r in ok if r["config"] == c]
        _, med3, w3, s3 = _stats([r.get("rmse_3d_m") for r in rc])
        _, med2, w2, _ = _stats([r.get("rmse_2d_m") for r in rc])
        _, mb, _, _ = _stats([r.get("beyond_3sigma") for r in rc])
        t1.append(
            f"| {c} | {len(rc)} / {sum(r['config'] == c for r in rows)} | {_f(med3)} | {_f(w3)} | {_f(s3)} | "
            f"{_f(med2)} | {_f(w2)} | {'-' if mb is None else f'{100 * mb:.1f} %'} | "
            f"{' / '.join(_f(x) for x in pooled_error_over_sigma(rc))} | "
            f"{_range_text(honest_rms_range(sum(r.get('_error_over_sigma_rms_enu') is not None for r in rc)))} |"
        )
    t2 = [
        (
            "| config | dataset | region | seeds | median 3D RMSE m | worst 3D RMSE m | spread 3D m | "
            "median 2D RMSE m | worst 2D RMSE m |"
        ),
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for c in configs:
        for d in dict.fromkeys(r["dataset"] for r in ok if r["config"] == c):
            rc = [r for r in ok if r["config"] == c and r["dataset"] == d]
            regions = ["all"] + list(dict.fromkeys(g for r in rc for g in r["_regions"]))
            for g in regions:
                src = rc if g == "all" else [r["_regions"].get(g) or {} for r in rc]
                n, med3, w3, s3 = _stats([s.get("rmse_3d_m") for s in src])
                _, med2, w2, _ = _stats([s.get("rmse_2d_m") for s in src])
                t2.append(
                    f"| {c} | {d} | {g} | {n} | {_f(med3)} | {_f(w3)} | {_f(s3)} | {_f(med2)} | {_f(w2)} |"
                )
    return "\n".join(t1), "\n".join(t2)


def _chosen(rows: list[dict]) -> list[tuple[str, str, dict]]:
    """Per config its worst and its median ok job by 3D RMSE: (config, which, row)."""
    out = []
    for c in dict.fromkeys(r["config"] for r in rows):
        rc = sorted(
            (
                r
                for r in rows
                if r["config"] == c and r["status"] == "ok" and r.get("rmse_3d_m") is not None
            ),
            key=lambda r: r["rmse_3d_m"],
        )
        if not rc:
            continue
        out.append((c, "worst", rc[-1]))
        if len(rc) > 1:
            out.append((c, "median", rc[(len(rc) - 1) // 2]))
    return out


def _plots(out: Path, rows: list[dict], notes: list[str]) -> list[str]:
    """``urbannav evaluate`` of each chosen job into DIR/plots/<job id>/; Markdown lines linking them."""
    from ..evaluate import EvaluationError, evaluate

    lines = []
    for config, which, row in _chosen(rows):
        dest = out / "plots" / row["job_id"]
        try:
            ev = evaluate([out / "jobs" / row["job_id"]], out=dest)
        except (EvaluationError, OSError, ValueError) as exc:
            notes.append(f"plots of {row['job_id']} not made: {exc}")
            continue
        rel = dest.relative_to(out)
        seed = "" if row["seed"] is None else f" seed {row['seed']}"
        lines.append(
            f"- {config}, {which} job ({row['dataset']}{seed}, 3D RMSE {_f(row['rmse_3d_m'])} m): "
            f"[report]({rel}/report.html), [table]({rel}/evaluation.md)"
        )
        if "error_vs_time.png" in ev.plots:
            lines.append(f"\n  ![{row['job_id']} error vs time]({rel}/error_vs_time.png)\n")
    return lines


def write_report(
    out: Path,
    jobs: list[Job],
    records: dict[str, dict],
    *,
    plots: bool = True,
    notes: list[str] | None = None,
) -> tuple[Path, Path]:
    """Write DIR/batch.csv and DIR/summary.md; returns their paths."""
    notes = notes if notes is not None else []
    rows = [job_row(j, out, records.get(j.id)) for j in jobs]
    csv_path = write_csv(out / "batch.csv", rows)
    by_config, by_region = summary_tables(rows)
    counts = {
        s: sum(r["status"] == s for r in rows) for s in dict.fromkeys(r["status"] for r in rows)
    }
    md = [
        "# Batch summary",
        "",
        f"{len(rows)} jobs: " + ", ".join(f"{n} {s}" for s, n in counts.items()) + ".",
        (
            "Per-job numbers in [batch.csv](batch.csv); each job's outputs in jobs/<id>/. Errors in metres at the "
            "truth epochs (2D = horizontal); spread = worst minus best over the jobs; beyond 3 sigma = share of "
            "epochs with an E, N or U error over 3 reported sigmas; error / sigma rms = per axis over the "
            "jobs' epochs, pooled as the rms of the jobs' values (about 1 for honest sigmas); honest range = "
            "where that rms falls for honest sigmas (95 %) when each job's error on an axis is one draw, as a "
            "level error is (an axis whose error varies within the jobs comes closer to 1)."
        ),
        "",
        "## Per config",
        "",
        by_config,
        "",
        "## Per config, dataset and region (over seeds)",
        "",
        by_region,
        "",
    ]
    bad = [r for r in rows if r["status"] != "ok"]
    if bad:
        md += [
            "## Jobs not ok",
            "",
            "| job | status | error |",
            "|---|---|---|",
            *(
                f"| {r['job_id']} | {r['status']} | {(r['error'] or '').replace('|', '/')} |"
                for r in bad
            ),
            "",
        ]
    if plots:
        lines = _plots(out, rows, notes)
        if lines:
            md += ["## Plots (`urbannav evaluate`)", "", *lines, ""]
    if notes:
        md += ["## Notes", "", *(f"- {n}" for n in notes), ""]
    summary = atomic_write_text(out / "summary.md", "\n".join(md))
    return csv_path, summary

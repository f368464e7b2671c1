"""Writing a replay's results: trajectories, per-satellite labels, metrics.json, run.json.

The pipeline produces a ``ReplayResult``; this module turns it into the files a user reads
(and ``urbannav evaluate`` compares). Nothing here runs the estimator.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from .config import RunConfig
from .datasets.base import Dataset
from .pipeline import ReplayResult
from .records import SatelliteLabels

log = logging.getLogger("urbannav_gtsam.results")


def satellite_labels(result: ReplayResult) -> list[SatelliteLabels]:
    """Per epoch and satellite: the estimator's residual and weight joined with the building
    map's visibility and action (excluded satellites appear with weight 0)."""
    graph_labels = {
        (lab.time.week, round(lab.time.tow, 6)): lab
        for e in result.estimators
        for lab in e.satellite_labels()
    }
    if not result.visibility:
        return list(graph_labels.values())
    out = []
    for key, (prs, vis) in sorted(result.visibility.items()):
        n = len(prs)
        resid, weight = np.full(n, np.nan), np.full(n, np.nan)
        glab = graph_labels.get(key)
        if glab is not None:
            where = {sid: i for i, sid in enumerate(glab.sat_id)}
            for i, sid in enumerate(prs.sat_id):
                if sid in where:
                    resid[i], weight[i] = glab.residual_m[where[sid]], glab.weight[where[sid]]
        weight[vis.action == "excluded"] = 0.0
        out.append(
            SatelliteLabels(
                prs.time,
                np.asarray(prs.sat_id),
                np.asarray(prs.system),
                prs.elevation_rad,
                prs.cn0_dbhz,
                resid,
                weight,
                vis.visibility,
                vis.action,
            )
        )
    return out


def predicted_visibility(result: ReplayResult) -> dict[tuple[int, float, str], str]:
    """(week, tow rounded to 1 ms, sat id) -> the building map's class, from the last pass."""
    out = {}
    for (week, tow), (prs, vis) in result.visibility.items():
        for sid, cls in zip(prs.sat_id, vis.visibility):
            out[(int(week), round(float(tow), 3), str(sid))] = str(cls)
    return out


def heading_state_stats(estimators) -> dict | None:
    """The graph's heading corrections (``lidar.heading_state``) over the estimators' epochs
    [deg]: first, last, min and max, or None where none was held."""
    held = [
        y
        for e in estimators
        if hasattr(e, "heading_corrections_deg")
        for y in [e.heading_corrections_deg()]
        if y.size
    ]
    if not held:
        return None
    y = np.concatenate(held)
    return {
        "epochs": int(y.size),
        "correction_deg_first_last": [round(float(held[0][0]), 3), round(float(held[-1][-1]), 3)],
        "correction_deg_min_max": [round(float(y.min()), 3), round(float(y.max()), 3)],
    }


def run_stats(result: ReplayResult) -> dict:
    """Estimator statistics for metrics.json: iSAM2 timing, re-solves, iSAM2-vs-batch agreement."""
    upd = [t for e in result.estimators for t in e.update_times_s]
    batches = [b for e in result.estimators for b in e.batch_results]
    stats: dict = {"skipped_epochs": len(result.skipped), **result.stats}
    if upd:
        stats["isam2_update_ms_p50"] = float(np.percentile(upd, 50) * 1e3)
        stats["isam2_update_ms_p99"] = float(np.percentile(upd, 99) * 1e3)
    if batches:
        stats["batch_resolves"] = len(batches)
        stats["batch_runtime_s_max"] = float(max(b.runtime_s for b in batches))
    if result.estimators:
        stats["recoveries"] = [r for e in result.estimators for r in e.recoveries]
        windows = [e for e in result.estimators if getattr(e, "window_times_s", None)]
        if windows:  # the window re-solve (estimator.window): counts and its solve time
            w_t = [t for e in windows for t in e.window_times_s]
            stats["window_resolve"] = {
                key: sum(e.window_stats[key] for e in windows) for key in windows[0].window_stats
            }
            stats["window_resolve"]["runtime_ms_p50"] = float(np.percentile(w_t, 50) * 1e3)
            stats["window_resolve"]["runtime_ms_p99"] = float(np.percentile(w_t, 99) * 1e3)
        held = heading_state_stats(result.estimators)
        if held:  # lidar.heading_state: the graph's correction to the heading it was given
            stats["heading_state"] = held
        cut = [e for e in result.estimators if getattr(e, "isam2_cuts", 0)]
        if cut:  # the bounded iSAM2 (fgo.isam2.keep_epochs)
            stats["bounded_isam2"] = {
                "keep_epochs": cut[0].cfg.isam2.keep_epochs,
                "cuts": sum(e.isam2_cuts for e in cut),
                "largest_epochs": max(e.isam2_epochs_max for e in cut),
                "deferred_loop_closures": sum(e.deferred_loop_closures for e in cut),
            }
        # per graph segment: the error model the smoothed sigma was drawn from (its kinds'
        # variance factor and Gauss-Markov parts, estimator.correlated_covariance)
        # and the rms lasting range error per time scale (estimator.lasting_range_error)
        segments = [
            (e.smoothed_error_models, getattr(e, "smoothed_lasting_rms_m", {}))
            for e in result.estimators
            if getattr(e, "smoothed_error_models", None)
        ]
        if segments:
            stats["smoothed_error_model"] = [
                {kind: m.as_dict() for kind, m in ms.items()}
                | (
                    {"lasting_range_error_rms_m": {f"{t:g} s": round(v, 3) for t, v in rms.items()}}
                    if rms
                    else {}
                )
                for ms, rms in segments
            ]
    if result.visibility:
        vis = np.concatenate([lab.visibility for _, lab in result.visibility.values()])
        act = np.concatenate([lab.action for _, lab in result.visibility.values()])
        stats["satellites"] = {c: int(np.sum(vis == c)) for c in ("LOS", "NLOS", "EDGE", "UNKNOWN")}
        stats["satellites"]["excluded"] = int(np.sum(act == "excluded"))
        stats["satellites"]["deweighted"] = int(np.sum(act == "deweighted"))
    # the final iSAM2 estimate of the whole graph against the full LM re-solve of the same graph
    agree = [e.isam2_vs_batch_m for e in result.estimators if e.isam2_vs_batch_m is not None]
    if agree:
        d = np.concatenate(agree)
        stats["isam2_vs_batch_m_median"] = float(np.median(d))
        stats["isam2_vs_batch_m_p95"] = float(np.percentile(d, 95))
        stats["isam2_vs_batch_m_max"] = float(np.max(d))
        bcfg = result.estimators[0].cfg.batch
        stats["final_solver"] = (
            bcfg.final_solver or bcfg.solver
        )  # gnc: a different cost, so not a check
    return stats


#: A truth whose median distance to the solutions exceeds this is of another place or frame [m].
TRUTH_FAR_M = 10_000.0


def truth_mismatch(estimates: list, truth, far_m: float = TRUTH_FAR_M) -> list[str]:
    """Warnings when the truth cannot score these solutions: no time overlap (saying whether it
    is another GPS week), or a median distance above ``far_m`` [m] (another place or frame)."""
    from .metrics import epoch_errors_enu

    if truth is None or not len(truth) or not estimates:
        return []
    src = truth.source or "the truth"
    t0, t1 = min(truth.times), max(truth.times)
    e0, e1 = estimates[0].time, estimates[-1].time
    if (e1 - t0) < 0 or (e0 - t1) > 0:
        weeks = (
            ""
            if {t0.week, t1.week} == {e0.week, e1.week}
            else (f" (another GPS week: truth week {t0.week}, solutions week {e0.week})")
        )
        return [
            f"{src}: covers {t0} .. {t1} and the solutions {e0} .. {e1}: no time overlap{weeks}, nothing scored"
        ]
    err = epoch_errors_enu(estimates, truth, 0.5, 1.5)
    d = np.linalg.norm(err, axis=1) if err.ndim == 2 else np.asarray(err, float)
    d = d[np.isfinite(d)]
    if len(d) and float(np.median(d)) > far_m:
        return [
            (
                f"{src}: {np.median(d) / 1e3:.0f} km from the solutions (median): the truth of another place or "
                "frame? The errors in metrics.json measure that distance, not the navigation"
            )
        ]
    return []


#: The keys of metrics.json ``online`` and of each fixed lag's ``lag{L}s`` (lagged.py).
ONLINE_KEYS = (
    "availability",
    "rmse_2d_m",
    "rmse_3d_m",
    "median_2d_m",
    "p95_2d_m",
    "max_2d_m",
    "beyond_3sigma",
    "within_1sigma_enu",
    "error_over_sigma_rms_enu",
    "misleading_epochs",
    "misleading_share",
    "protected_epochs",
    "hpl_m_median",
    "vpl_m_median",
)


def status_counts(online: list, refused: list) -> dict[str, int]:
    """How many online epochs were published as ``fix`` / ``coast`` and refused (``failed``)."""
    out = {"fix": 0, "coast": 0, "failed": len(refused)}
    for e in online:
        out[e.status] = out.get(e.status, 0) + 1
    return out


#: At most this many failed epochs are listed in metrics.json (all are counted in ``faults``).
MAX_FAILED_LISTED = 1000


def failed_epochs(result: ReplayResult) -> list[dict]:
    """The epochs the integrity gate did not publish: GPS week, tow [s], reason (the fault
    name counted in ``faults``) and detail, in time order (at most :data:`MAX_FAILED_LISTED`)."""
    return [
        {
            "gps_week": int(f.time.week),
            "tow_s": round(float(f.time.tow), 6),
            "reason": f.reason,
            "detail": f.detail,
        }
        for f in result.failures[:MAX_FAILED_LISTED]
    ]


def map_match_errors(matches: list, truth) -> dict:
    """2D error [m] of the accepted LiDAR map matches against the truth at their times."""
    from .datasets.truth import truth_at
    from .geodesy import LocalFrame

    times = [t for t, _ in matches]
    ref = truth_at(truth, times)
    ok = np.all(np.isfinite(ref), axis=1)
    if not ok.any():
        return {}
    frame = LocalFrame(ref[ok][0])
    pos = np.array([p for _, p in matches])[ok]
    err = np.linalg.norm((frame.to_enu(pos) - frame.to_enu(ref[ok]))[:, :2], axis=1)
    return {
        "scored": int(ok.sum()),
        "median_error_2d_m": float(np.median(err)),
        "p95_error_2d_m": float(np.percentile(err, 95)),
        "max_error_2d_m": float(err.max()),
        "share_within_1m": float(np.mean(err <= 1.0)),
    }


def loop_closure_errors(candidates: list, truth, true_within_m: float = 1.0) -> dict:
    """Each accepted loop closure's error against the truth (the truth's position at the new time
    minus at the old, ENU axes): true when within ``true_within_m`` [m] horizontally and within 3
    of its own vertical sigmas vertically, else false."""
    from .datasets.truth import truth_at
    from .geodesy import LocalFrame

    eh, ev, ok = [], [], []
    for c in candidates:
        if not c.accepted or c.delta_enu_m is None:
            continue
        ref = truth_at(truth, [c.t_old, c.t_new])
        if not np.all(np.isfinite(ref)):
            continue
        d = c.delta_enu_m - LocalFrame(ref[0]).to_enu(ref[1])
        sz = float(c.sigma_enu_m[2]) if c.sigma_enu_m is not None else 0.0
        eh.append(float(np.hypot(d[0], d[1])))
        ev.append(abs(float(d[2])))
        ok.append(eh[-1] <= true_within_m and ev[-1] <= 3.0 * sz)
    out = {"true": int(sum(ok)), "false": int(len(ok) - sum(ok))}
    if eh:
        out["max_error_2d_m"] = max(eh)
        out["max_error_vertical_m"] = max(ev)
    return out


def write_pointcloud_map(
    path: Path, result: ReplayResult, scans: Path, origin_ecef_m: np.ndarray
) -> Path:
    """The scans anchored at the final trajectory, as PLY at ``path`` and as LAS 1.4 beside it
    (same name, ``.las``; same points, local ENU [m] at ``origin_ecef_m``, which the LAS header
    records); see ``lidar.pointcloud_map``. Returns the PLY path."""
    from .lidar.pointcloud_map import (
        build_map,
        build_map_from_keyframes,
        write_las,
        write_ply,
    )
    from .pipeline import open_scan_source

    li = result.lidar
    kfs = getattr(result, "keyframes", None)
    if kfs is not None and len(kfs):  # already read, levelled and downsampled
        points = build_map_from_keyframes(kfs, result.estimates, origin_ecef_m)
    else:
        heading = getattr(
            li.compass, "compass", li.compass
        )  # the raw compass: queried out of the replay's order
        points = build_map(
            open_scan_source(Path(scans)),
            result.estimates,
            heading,
            origin_ecef_m,
            mount_yaw_rad=li.mount_yaw_rad,
        )
    points = points[
        np.all(np.isfinite(points), axis=1)
    ]  # the LAS writer drops them too: keep both files equal
    ply = write_ply(path, points)
    write_las(Path(path).with_suffix(".las"), points, origin_ecef_m)
    return ply


def write_outputs(
    result: ReplayResult, dataset: Dataset, cfg: RunConfig, out_dir: Path
) -> dict | None:
    """Write trajectory.csv, trajectory_tum.txt, trajectory_kitti.txt, trajectory.kml,
    trajectory.geojson, pointcloud_map.ply and pointcloud_map.las (with raw LiDAR scans; local
    ENU [m] at the origin, not a projected CRS), buildings_updated.geojson (when the result
    carries a ``building_map``: the footprints plus the walls LiDAR added, lon/lat WGS84, see
    ``maps.export``), loop_closures.csv (every loop-closure candidate, see
    ``outputs.write_loop_closures_csv``), satellites.csv (factor graph: per-satellite residuals
    and inlier weights), run.json (provenance, written last: its ``"status"`` is "complete", or
    "interrupted" for a replay stopped early) and, with truth, metrics.json; return the metrics."""
    from datetime import UTC, datetime, timedelta

    from .metrics import (
        compute_metrics,
        integrity_metrics,
        latency_stats,
        nlos_classification,
        write_metrics,
    )
    from .outputs import (
        write_run_json,
        write_satellites_csv,
        write_trajectory_csv,
        write_trajectory_geojson,
        write_trajectory_kitti,
        write_trajectory_kml,
        write_trajectory_tum,
    )

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    write_trajectory_csv(out_dir / "trajectory.csv", result.estimates, result.refused)
    # the live file, complete now: every online epoch (odometry-only ones too), refused ones
    # as failed rows, with their status and protection levels
    write_trajectory_csv(out_dir / "trajectory_online.csv", result.online, result.refused_online)
    from .lagged import lag_name

    for lag, lagged in sorted(result.lagged.items()):
        write_trajectory_csv(out_dir / f"trajectory_{lag_name(lag)}.csv", lagged)
    origin = (
        dataset.origin_ecef_m
        if dataset.origin_ecef_m is not None
        else (result.estimates[0].pos_ecef_m if result.estimates else np.zeros(3))
    )
    write_trajectory_tum(out_dir / "trajectory_tum.txt", result.estimates, origin)
    write_trajectory_kitti(out_dir / "trajectory_kitti.txt", result.estimates, origin)
    write_trajectory_kml(
        out_dir / "trajectory.kml", result.estimates, name=f"{dataset.name} {cfg.name}"
    )
    write_trajectory_geojson(out_dir / "trajectory.geojson", result.estimates)
    labels = satellite_labels(result)
    if labels:
        write_satellites_csv(out_dir / "satellites.csv", labels)
    if result.loop_candidates:
        from .outputs import write_loop_closures_csv

        write_loop_closures_csv(out_dir / "loop_closures.csv", result.loop_candidates)
    scans = getattr(result.lidar, "scans", None) or getattr(dataset, "lidar_scans", None)
    if result.lidar is not None and scans is not None and result.estimates:
        write_pointcloud_map(out_dir / "pointcloud_map.ply", result, scans, origin)
    bmap = getattr(result, "building_map", None)
    if bmap is not None:
        from .maps.export import write_building_map_geojson

        write_building_map_geojson(bmap, out_dir / "buildings_updated.geojson")
    span = dataset.span_s
    metrics = None
    if dataset.truth is not None:
        metrics = compute_metrics(
            result.estimates,
            dataset.truth,
            dataset=dataset.name,
            config=cfg.name,
            runtime_s=result.runtime_s,
            data_span_s=span,
        )
        metrics.update(integrity_metrics(result.estimates, dataset.truth))

        def scored(estimates: list) -> dict:
            m = compute_metrics(
                estimates,
                dataset.truth,
                dataset=dataset.name,
                config=cfg.name,
                runtime_s=result.runtime_s,
                data_span_s=span,
            )
            m.update(integrity_metrics(estimates, dataset.truth))
            return {k: m[k] for k in ONLINE_KEYS}

        if result.online is not result.estimates and result.estimators:
            metrics["online"] = scored(result.online)
            metrics["online"]["status"] = status_counts(result.online, result.refused_online)
        from .lagged import lag_name

        for lag, lagged in sorted(result.lagged.items()):
            metrics[lag_name(lag)] = scored(lagged)
        metrics["latency_ms"] = latency_stats(result.epoch_times_s, result.epoch_waits_s)
        metrics["stats"] = run_stats(result)
        metrics["faults"] = result.faults
        metrics["failed_epochs"] = failed_epochs(result)
        warnings = list(result.warnings) + truth_mismatch(result.estimates, dataset.truth)
        for w in warnings[len(result.warnings) :]:
            log.warning("%s", w)
        metrics["warnings"] = warnings
        if result.map_matches:
            metrics.setdefault("stats", {}).setdefault("map_matching", {}).update(
                map_match_errors(result.map_matches, dataset.truth)
            )
        if result.loop_candidates:
            metrics.setdefault("stats", {}).setdefault("loop_closure", {}).update(
                loop_closure_errors(result.loop_candidates, dataset.truth)
            )
        sat_truth = getattr(dataset, "satellite_truth", None)
        if sat_truth and result.visibility:
            metrics["nlos_classification"] = nlos_classification(
                predicted_visibility(result), sat_truth
            )
        metrics["truth_in_loop"] = bool(result.provenance.get("truth_in_loop", False))
        metrics["inputs"] = result.provenance.get("inputs", {})
        write_metrics(out_dir / "metrics.json", metrics)
    write_run_json(
        out_dir / "run.json",
        config=cfg.model_dump(mode="json"),
        dataset=dataset,
        origin_ecef_m=origin,
        start_time=datetime.now(UTC) - timedelta(seconds=result.runtime_s),
        status="interrupted" if result.interrupted else "complete",
        provenance=result.provenance,
        extra={
            "config": cfg.name,
            "runtime_s": result.runtime_s,
            "epochs": len(result.estimates),
            "skipped": len(result.skipped),
            "failed_epochs": len(result.failures),
            "stats": run_stats(result),
            "latency_ms": latency_stats(result.epoch_times_s, result.epoch_waits_s),
        },
    )
    return metrics

"""Accuracy metrics of an estimated trajectory against truth, and the ``metrics.json`` writer.

Errors are evaluated at the *truth* epochs. For each truth epoch with an estimate within
``match_tol_s`` [s], the estimate is linearly interpolated in time between the estimates just
before and just after the truth epoch when those two are at most ``interp_max_gap_s`` [s] apart
(default 1.5 s: adjacent 1 Hz epochs, so receiver tags a few ms off the truth's integer seconds are
interpolated, not taken as is); otherwise the nearest estimate within ``match_tol_s`` is used (a
gap, or the ends of the span). With no estimate within ``match_tol_s`` the epoch is unavailable
(truth epochs more than ``match_tol_s`` outside the estimate span are therefore unavailable). The error vector (estimate - truth, ECEF [m]) is rotated into the local ENU frame at
the truth point; 2D error = horizontal (E, N) norm, 3D = full norm. All distances in metres.

``metrics.json`` contract (``None`` -> JSON ``null`` where a value cannot be computed)::

    dataset, config, epochs, availability, rmse_2d_m, rmse_3d_m, mean_2d_m, median_2d_m,
    p95_2d_m, max_2d_m, max_3d_m, beyond_3sigma, within_1sigma_enu, error_over_sigma_rms_enu,
    runtime_s, realtime_factor, regions

``epochs`` = number of truth epochs evaluated, ``availability`` = fraction of them with an
estimate, ``beyond_3sigma`` = share of the scored epochs whose E, N or U error exceeds 3 reported
sigmas (:func:`beyond_sigma_share`; ``None`` without sigmas), ``within_1sigma_enu`` = per axis
the share within 1 sigma (:func:`within_sigma_share`: about 0.68 for honest sigmas, near 1 for
inflated ones; NaN -> null without sigmas), ``error_over_sigma_rms_enu`` = per axis the rms of
error / sigma (:func:`error_over_sigma_rms`: about 1 for honest sigmas), ``realtime_factor`` = data span /
runtime, ``regions`` = {label: {epochs, availability, rmse_2d_m, ..., beyond_3sigma,
within_1sigma_enu, error_over_sigma_rms_enu}}
when the truth has region labels, else {}.

:func:`integrity_metrics` adds (``results.write_outputs`` puts them beside the keys above and in
``online`` / ``lag{L}s``): ``misleading_epochs`` = scored epochs whose 2D error exceeds the
horizontal protection level or whose vertical error exceeds the vertical one (the levels matched
and interpolated like the positions; ``protection.py``), ``misleading_share`` = that over
``protected_epochs`` (the scored epochs with both levels known; ``None`` if none), and the
median ``hpl_m_median`` / ``vpl_m_median`` [m] of those.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from urbannav_gtsam.datasets.truth import times_to_seconds
from urbannav_gtsam.geodesy import ecef_to_lla, enu_rotation
from urbannav_gtsam.records import Estimate, Truth

ACCURACY_KEYS = (
    "rmse_2d_m",
    "rmse_3d_m",
    "mean_2d_m",
    "median_2d_m",
    "p95_2d_m",
    "max_2d_m",
    "max_3d_m",
)


def estimates_at_truth(
    estimates: list[Estimate], truth: Truth, match_tol_s: float = 0.5, interp_max_gap_s: float = 1.5
) -> np.ndarray:
    """Estimated ECEF positions [m] at each truth epoch, (N,3), NaN rows where unavailable.

    Matching rule in the module docstring; ``match_tol_s`` and ``interp_max_gap_s`` in seconds.
    """
    return _at_truth(estimates, truth, lambda e: e.pos_ecef_m, match_tol_s, interp_max_gap_s)


def sigmas_at_truth(
    estimates: list[Estimate], truth: Truth, match_tol_s: float = 0.5, interp_max_gap_s: float = 1.5
) -> np.ndarray:
    """Reported 1-sigma ENU [m] at each truth epoch, (N,3), matched and interpolated like the
    positions (:func:`estimates_at_truth`); NaN where unavailable or not reported."""
    return _at_truth(estimates, truth, lambda e: e.sigma_enu_m, match_tol_s, interp_max_gap_s)


def _at_truth(
    estimates: list[Estimate], truth: Truth, value, match_tol_s: float, interp_max_gap_s: float
) -> np.ndarray:
    """``value(estimate)`` (a 3-vector) at each truth epoch by the matching rule of the module docstring."""
    out = np.full((len(truth), 3), np.nan)
    good = [e for e in estimates if np.all(np.isfinite(np.asarray(e.pos_ecef_m, float)))]
    if not good or len(truth) == 0:
        return out
    good.sort(key=lambda e: e.time)
    ref = truth.times[0]
    te = times_to_seconds([e.time for e in good], ref)
    pe = np.array([np.asarray(value(e), float).reshape(3) for e in good])
    tt = times_to_seconds(truth.times, ref)
    idx = np.searchsorted(te, tt, side="left")  # te[idx-1] < t <= te[idx]
    n = len(te)
    for k, (t, i) in enumerate(zip(tt, idx)):
        left = i - 1 if i > 0 else None
        right = i if i < n else None
        dl = t - te[left] if left is not None else math.inf
        dr = te[right] - t if right is not None else math.inf
        if min(dl, dr) > match_tol_s:
            continue  # unavailable
        if dr == 0.0:
            out[k] = pe[right]
        elif dl + dr <= max(interp_max_gap_s, 2.0 * match_tol_s):
            w = dl / (dl + dr)
            out[k] = (1.0 - w) * pe[left] + w * pe[right]
        else:
            out[k] = pe[left] if dl <= dr else pe[right]
    return out


def protection_at_truth(
    estimates: list[Estimate], truth: Truth, match_tol_s: float = 0.5, interp_max_gap_s: float = 1.5
) -> np.ndarray:
    """(HPL, VPL) [m] at each truth epoch, (N,2), matched and interpolated like the positions;
    NaN where unavailable or unknown."""
    out = _at_truth(
        estimates,
        truth,
        lambda e: (e.hpl_m, e.vpl_m, 0.0),
        match_tol_s,
        interp_max_gap_s,
    )
    return out[:, :2]


def misleading_stats(err_enu: np.ndarray, pl: np.ndarray) -> dict[str, Any]:
    """``misleading_epochs`` (2D error > HPL or |U error| > VPL), ``misleading_share`` of the
    ``protected_epochs`` (scored, both levels finite) and the median HPL / VPL [m] of those."""
    err = np.asarray(err_enu, float).reshape(-1, 3)
    pl = np.asarray(pl, float).reshape(-1, 2)
    ok = np.all(np.isfinite(err), axis=1) & np.all(np.isfinite(pl), axis=1)
    n = int(ok.sum())
    if not n:
        return {
            "misleading_epochs": 0,
            "misleading_share": None,
            "protected_epochs": 0,
            "hpl_m_median": None,
            "vpl_m_median": None,
        }
    e, p = err[ok], pl[ok]
    bad = (np.hypot(e[:, 0], e[:, 1]) > p[:, 0]) | (np.abs(e[:, 2]) > p[:, 1])
    return {
        "misleading_epochs": int(bad.sum()),
        "misleading_share": float(bad.mean()),
        "protected_epochs": n,
        "hpl_m_median": float(np.median(p[:, 0])),
        "vpl_m_median": float(np.median(p[:, 1])),
    }


def beyond_sigma_share(err_enu: np.ndarray, sigma_enu: np.ndarray, k: float = 3.0) -> float | None:
    """Share of the epochs whose E, N or U error exceeds ``k`` times its reported sigma.

    ``err_enu`` and ``sigma_enu``: (N,3) [m] at the truth epochs (NaN = unavailable). Epochs
    without an estimate or without a finite sigma on every axis are left out (they claim
    nothing); ``None`` when no epoch is left. Honest sigmas give about 0.8 % at k = 3 for
    Gaussian errors (1 - 0.9973^3).
    """
    err = np.asarray(err_enu, float).reshape(-1, 3)
    sig = np.asarray(sigma_enu, float).reshape(-1, 3)
    ok = np.all(np.isfinite(err), axis=1) & np.all(np.isfinite(sig), axis=1)
    if not ok.any():
        return None
    return float(np.mean(np.any(np.abs(err[ok]) > k * sig[ok], axis=1)))


def epoch_errors_enu(
    estimates: list[Estimate], truth: Truth, match_tol_s: float = 0.5, interp_max_gap_s: float = 1.5
) -> np.ndarray:
    """Estimate-minus-truth errors in ENU at the truth points [m], (N,3), NaN where unavailable."""
    est = estimates_at_truth(estimates, truth, match_tol_s, interp_max_gap_s)
    truth_pos = np.asarray(truth.pos_ecef_m, float).reshape(-1, 3)
    err = np.full_like(est, np.nan)
    if len(truth) == 0:
        return err
    lla = ecef_to_lla(truth_pos)
    for k in range(len(truth)):
        if np.all(np.isfinite(est[k])):
            err[k] = enu_rotation(float(lla[k, 0]), float(lla[k, 1])) @ (est[k] - truth_pos[k])
    return err


def accuracy_stats(err_enu: np.ndarray) -> dict[str, Any]:
    """``epochs``, ``availability`` and the accuracy keys from (N,3) ENU errors (NaN = missing)."""
    err_enu = np.asarray(err_enu, float).reshape(-1, 3)
    n = int(err_enu.shape[0])
    ok = np.all(np.isfinite(err_enu), axis=1)
    stats: dict[str, Any] = {"epochs": n, "availability": (float(ok.sum()) / n) if n else None}
    if not ok.any():
        stats.update({key: None for key in ACCURACY_KEYS})
        return stats
    e = err_enu[ok]
    e2 = np.hypot(e[:, 0], e[:, 1])
    e3 = np.linalg.norm(e, axis=1)
    stats.update(
        rmse_2d_m=float(np.sqrt(np.mean(e2**2))),
        rmse_3d_m=float(np.sqrt(np.mean(e3**2))),
        mean_2d_m=float(np.mean(e2)),
        median_2d_m=float(np.median(e2)),
        p95_2d_m=float(np.percentile(e2, 95.0)),
        max_2d_m=float(np.max(e2)),
        max_3d_m=float(np.max(e3)),
    )
    return stats


def within_sigma_share(err_enu: np.ndarray, sigma_enu: np.ndarray, k: float = 1.0) -> np.ndarray:
    """Per axis (E, N, U), the share of epochs whose |error| is within ``k`` reported sigmas
    (epochs with an error and a finite sigma; NaN when none). Honest Gaussian sigmas give 68 % at
    k = 1; much more means inflated sigmas, much less overconfident ones."""
    err = np.asarray(err_enu, float).reshape(-1, 3)
    sig = np.asarray(sigma_enu, float).reshape(-1, 3)
    out = np.full(3, np.nan)
    for a in range(3):
        ok = np.isfinite(err[:, a]) & np.isfinite(sig[:, a])
        if ok.any():
            out[a] = float(np.mean(np.abs(err[ok, a]) <= k * sig[ok, a]))
    return out


def error_over_sigma_rms(err_enu: np.ndarray, sigma_enu: np.ndarray) -> np.ndarray:
    """Per axis (E, N, U), the rms of error / reported sigma (epochs with an error and a finite,
    positive sigma; NaN when none). Honest sigmas give about 1, inflated ones less, overconfident
    ones more.

    Unlike the share within 1 sigma it pools over runs: when a run's error is mostly one level
    error (a lasting GNSS bias), that run is a single draw of it, and its share within 1 sigma is
    near 0 or 1 whatever the sigma; over many runs the rms of the runs' values (square root of
    the mean of their squares) still comes to about 1 for honest sigmas.
    """
    err = np.asarray(err_enu, float).reshape(-1, 3)
    sig = np.asarray(sigma_enu, float).reshape(-1, 3)
    out = np.full(3, np.nan)
    for a in range(3):
        ok = np.isfinite(err[:, a]) & np.isfinite(sig[:, a]) & (sig[:, a] > 0)
        if ok.any():
            out[a] = float(np.sqrt(np.mean((err[ok, a] / sig[ok, a]) ** 2)))
    return out


def compute_metrics(
    estimates: list[Estimate],
    truth: Truth,
    *,
    dataset: str,
    config: str,
    runtime_s: float,
    data_span_s: float,
    match_tol_s: float = 0.5,
    interp_max_gap_s: float = 1.5,
) -> dict[str, Any]:
    """The ``metrics.json`` dictionary (see the module docstring); runtime and span in seconds."""
    err = epoch_errors_enu(estimates, truth, match_tol_s, interp_max_gap_s)
    sig = sigmas_at_truth(estimates, truth, match_tol_s, interp_max_gap_s)
    stats = accuracy_stats(err)
    regions: dict[str, Any] = {}
    if truth.region is not None and len(truth.region) == len(truth):
        labels = np.asarray(truth.region).astype(str)
        for label in dict.fromkeys(labels.tolist()):
            here = labels == label
            regions[label] = {
                **accuracy_stats(err[here]),
                "beyond_3sigma": beyond_sigma_share(err[here], sig[here]),
                "within_1sigma_enu": within_sigma_share(err[here], sig[here]).tolist(),
                "error_over_sigma_rms_enu": error_over_sigma_rms(err[here], sig[here]).tolist(),
            }
    rtf = (float(data_span_s) / float(runtime_s)) if runtime_s and runtime_s > 0 else None
    metrics: dict[str, Any] = {
        "dataset": dataset,
        "config": config,
        "epochs": stats["epochs"],
        "availability": stats["availability"],
        **{key: stats[key] for key in ACCURACY_KEYS},
        "beyond_3sigma": beyond_sigma_share(err, sig),
        "within_1sigma_enu": within_sigma_share(err, sig).tolist(),
        "error_over_sigma_rms_enu": error_over_sigma_rms(err, sig).tolist(),
        "runtime_s": float(runtime_s),
        "realtime_factor": rtf,
        "regions": regions,
    }
    return _json_safe(metrics)


def integrity_metrics(
    estimates: list[Estimate], truth: Truth, match_tol_s: float = 0.5, interp_max_gap_s: float = 1.5
) -> dict[str, Any]:
    """The misleading-epoch keys (:func:`misleading_stats`) of ``estimates`` against ``truth``."""
    err = epoch_errors_enu(estimates, truth, match_tol_s, interp_max_gap_s)
    pl = protection_at_truth(estimates, truth, match_tol_s, interp_max_gap_s)
    return _json_safe(misleading_stats(err, pl))


def latency_stats(
    epoch_times_s: list[float], epoch_waits_s: list[float] | None = None
) -> dict[str, Any]:
    """Per-GNSS-epoch processing time [ms]: ``epochs``, ``p50``, ``p99``, ``max``, ``mean``
    (``None`` without epochs). With ``epoch_waits_s`` (per epoch, the part of its time spent
    waiting for a periodic re-solve due at its merge lag, which only a replay faster than real
    time does), the statistics are of the time less the wait, and ``waited`` gives the waits:
    ``epochs`` that waited, ``total`` and ``max`` [ms]."""
    t = np.asarray(epoch_times_s, float) * 1e3
    w = np.zeros_like(t) if epoch_waits_s is None else np.asarray(epoch_waits_s, float) * 1e3
    if w.shape != t.shape:
        raise ValueError(f"{len(w)} epoch waits for {len(t)} epoch times")
    waited = {"epochs": int(np.sum(w > 0)), "total": float(w.sum()), "max": float(w.max(initial=0))}
    if not len(t):
        out = {"epochs": 0, "p50": None, "p99": None, "max": None, "mean": None}
    else:
        t = t - w
        out = {
            "epochs": len(t),
            "p50": float(np.percentile(t, 50)),
            "p99": float(np.percentile(t, 99)),
            "max": float(t.max()),
            "mean": float(t.mean()),
        }
    return out if epoch_waits_s is None else {**out, "waited": waited}


def nlos_classification(
    predicted: dict[tuple[int, float, str], str], truth: dict[tuple[int, float, str], str]
) -> dict[str, Any]:
    """Precision and recall of a building-map NLOS classifier against simulator labels.

    ``predicted``: (week, tow rounded to 1 ms, sat id) -> the map's class (LOS, NLOS, EDGE,
    UNKNOWN); ``truth``: the same keys -> 'los' | 'nlos'. Positive = NLOS. EDGE (grazing within
    the estimate's uncertainty) counts as a negative prediction and is also reported on its own;
    UNKNOWN (outside map coverage) and satellites without a truth label are left out.
    """
    tp = fp = fn = tn = edge = unknown = unmatched = 0
    for key, cls in predicted.items():
        lab = truth.get(key)
        if lab is None:
            unmatched += 1
            continue
        if cls == "UNKNOWN":
            unknown += 1
            continue
        edge += cls == "EDGE"
        pos, true_pos = cls == "NLOS", lab == "nlos"
        tp += pos and true_pos
        fp += pos and not true_pos
        fn += (not pos) and true_pos
        tn += (not pos) and not true_pos
    return {
        "precision": tp / (tp + fp) if tp + fp else None,
        "recall": tp / (tp + fn) if tp + fn else None,
        "tp": tp,
        "fp": fp,
        "fn": fn,
        "tn": tn,
        "edge": edge,
        "unknown": unknown,
        "unmatched": unmatched,
    }


def _json_safe(value: Any) -> Any:
    """Recursively convert numpy scalars to Python and NaN/inf to None."""
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return [_json_safe(v) for v in value.tolist()]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        v = float(value)
        return v if math.isfinite(v) else None
    return value


def write_metrics(path: Path, metrics: dict[str, Any]) -> Path:
    """Write ``metrics`` as NaN-free JSON (NaN/inf -> null), creating parent folders."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    from .atomic import atomic_write_text

    atomic_write_text(path, json.dumps(_json_safe(metrics), indent=2, allow_nan=False) + "\n")
    return path

#!/usr/bin/env python3
"""Benchmark the online estimate's latency; prints ratios, never asserts a time.

The per-GNSS-epoch processing time is the navigator's own (``ReplayResult.epoch_times_s``: fix
monitor, front-ends, the estimator's update, the merges of re-solves and the integrity gate; not
the reading of the files, not the final solve, not a later pass), the online pass only. An epoch
at which a periodic re-solve is due (``fgo.batch.merge_lag_epochs`` after it was submitted) but
not done waits for it: a replay runs faster than real time, a live run 10 epochs later would
have it. That wait is reported on its own (``ReplayResult.epoch_waits_s``) and left out of the
per-epoch times; the time a re-solve in a thread takes from the loop (GTSAM holds the GIL) is not.

1. The real TST drive with ``--config`` (default ``gnss_fgo_nlos``), in one run: its truth window
   (``dataset.clip_to_truth``, the default: 485 truth epochs plus the margin) and the whole file
   (clip off, 1760 epochs). Per replay: p50 / p99 / max per epoch [ms], p99 over the epoch
   interval, the realtime factor (data span / replay wall time, as metrics.json's, and data span /
   the online pass's summed epoch time); then the whole file over its truth window (per-epoch
   cost ratio, mean and p99); the whole file again with the re-solve in a thread of this process
   (``fgo.batch.executor: thread``, the ratio to the worker process, the default); with
   ``fgo.window`` on, the truth window again without it (the window re-solve's cost as a ratio);
   with ``fgo.isam2.keep_epochs`` set, the whole file again with iSAM2 over every epoch (what
   the bounded iSAM2 saves, as a ratio); with ``lidar.heading_state`` on (``--config
   lidar_gnss``), the truth window again without it (the state's cost as a ratio).
   ``--skip-thread`` leaves out the thread and window comparisons.
2. Synthetic open-sky scenarios (``make_open_sky_scenario``, seed 1, as
   ``scripts/bench_estimator.py`` makes them) of 500, 2000 and 5000 epochs through the same
   replay with ``gnss_fgo`` (the synthetic world has no building map): p99 per epoch, its ratio
   to the epoch interval and to the 500-epoch run.

Usage: python scripts/bench_online.py [--config gnss_fgo_nlos] [--epochs 500,2000,5000]
       [--skip-real] [--skip-synthetic] [--skip-thread]
"""

from __future__ import annotations

import argparse
import itertools
import logging
import sys
import time
from pathlib import Path

import numpy as np

from urbannav_gtsam.config import load_config
from urbannav_gtsam.datasets import open_dataset
from urbannav_gtsam.datasets.synthetic import SyntheticDataset, make_open_sky_scenario
from urbannav_gtsam.metrics import latency_stats
from urbannav_gtsam.pipeline import Replay

ROOT = Path(__file__).resolve().parents[1]
TST = ROOT.parent / "shared" / "data" / "urbannav_hk_tst_20190428"


def _interval_s(dataset) -> float:
    """Median GNSS epoch interval [s] of a dataset."""
    if getattr(dataset, "scenario", None) is not None:
        return 1.0 / float(dataset.scenario.rate_hz)
    times = [e.time for e in dataset.gnss_epochs] if hasattr(dataset, "gnss_epochs") else []
    if len(times) < 2:
        return 1.0
    return float(np.median([b - a for a, b in itertools.pairwise(times)]))


def _run(dataset, cfg) -> dict:
    t0 = time.perf_counter()
    result = Replay(dataset, cfg).run()
    wall = time.perf_counter() - t0
    span = float(dataset.span_s)
    return {
        **latency_stats(result.epoch_times_s, result.epoch_waits_s),
        "wall_s": wall,
        "online_s": float(np.sum(result.epoch_times_s)),
        "span_s": span,
        "interval_s": _interval_s(dataset),
    }


def _line(name: str, r: dict) -> str:
    return (
        f"  {name}: {r['epochs']} epochs over {r['span_s']:.0f} s; per epoch p50 {r['p50']:.1f} ms, "
        f"p99 {r['p99']:.1f} ms, max {r['max']:.0f} ms, mean {r['mean']:.1f} ms; "
        f"p99 / epoch interval {r['p99'] / (1e3 * r['interval_s']):.3f}; realtime factor "
        f"{r['span_s'] / r['wall_s']:.1f}x (replay wall {r['wall_s']:.1f} s), "
        f"{r['span_s'] / r['online_s']:.1f}x (online pass {r['online_s']:.1f} s); waited for a "
        f"re-solve due at its merge lag at {r['waited']['epochs']} epochs, "
        f"{r['waited']['total'] / 1e3:.1f} s in all (not in the per-epoch times)"
    )


def _ratios(label: str, a: dict, b: dict) -> None:
    """Per-epoch cost of run ``a`` over run ``b`` (p50, mean, p99, max)."""
    parts = ", ".join(f"{k} {a[k] / b[k]:.2f}x" for k in ("p50", "mean", "p99", "max"))
    print(f"  {label}: per-epoch cost {parts}")


def bench_real(config: str, skip_thread: bool = False) -> None:
    if not (TST / "gnss").is_dir():
        print(f"real TST data absent ({TST}): skipped")
        return
    cfg = load_config(config)
    window = open_dataset(TST, systems=tuple(cfg.gnss.systems), clip_to_truth=True)
    whole = open_dataset(TST, systems=tuple(cfg.gnss.systems), clip_to_truth=False)
    print(f"TST with {config} (the truth window first, then the whole file; same process)")
    rw = _run(window, cfg)
    print(_line("truth window", rw))
    rf = _run(whole, cfg)
    print(_line("whole file  ", rf))
    print(
        f"  whole file / truth window: per-epoch cost mean {rf['mean'] / rw['mean']:.2f}x, "
        f"p99 {rf['p99'] / rw['p99']:.2f}x; realtime factor {rf['span_s'] / rf['wall_s']:.1f}x "
        f"vs {rw['span_s'] / rw['wall_s']:.1f}x"
    )
    if cfg.method == "fgo" and cfg.fgo.isam2.keep_epochs is not None:  # what the cut saves
        unb = cfg.model_copy(deep=True)
        unb.fgo.isam2.keep_epochs = None
        ru = _run(whole, unb)
        print(_line("whole file, iSAM2 over every epoch (isam2.keep_epochs: null)", ru))
        _ratios(
            f"iSAM2 cut to {cfg.fgo.isam2.keep_epochs} epochs at each merge / over every epoch "
            "(whole file)",
            rf,
            ru,
        )
    if cfg.lidar.enabled and cfg.lidar.heading_state:  # what the heading state costs
        given = cfg.model_copy(deep=True)
        given.lidar.heading_state = False
        rg = _run(window, given)
        print(_line("truth window, lidar.heading_state off", rg))
        _ratios("heading state on / off (truth window)", rw, rg)
    if skip_thread:
        return
    if cfg.method == "fgo" and cfg.fgo.batch.executor != "thread":  # the GIL's cost
        thr = cfg.model_copy(deep=True)
        thr.fgo.batch.executor = "thread"
        rt = _run(whole, thr)
        print(_line("whole file, re-solve in a thread", rt))
        _ratios(
            f"re-solve in a thread / in the {cfg.fgo.batch.executor} executor (whole file)", rt, rf
        )
    if cfg.method == "fgo" and cfg.fgo.window.enabled:  # what the window re-solve costs
        off = cfg.model_copy(deep=True)
        off.fgo.window.enabled = False
        ro = _run(window, off)
        print(_line("truth window, window re-solve off", ro))
        _ratios("window re-solve on / off (truth window)", rw, ro)


def bench_synthetic(sizes: list[int]) -> None:
    cfg = load_config("gnss_fgo")
    print("synthetic open sky (seed 1) with gnss_fgo")
    base = None
    for n in sizes:
        ds = SyntheticDataset(scenario=make_open_sky_scenario(n_epochs=n, seed=1))
        r = _run(ds, cfg)
        base = base or r
        print(
            _line(f"{n:5d} epochs", r)
            + f"; p99 / {sizes[0]}-epoch p99 {r['p99'] / base['p99']:.2f}x"
        )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--config", default="gnss_fgo_nlos")
    ap.add_argument("--epochs", default="500,2000,5000")
    ap.add_argument("--skip-real", action="store_true")
    ap.add_argument("--skip-synthetic", action="store_true")
    ap.add_argument(
        "--skip-thread",
        action="store_true",
        help="leave out the thread-executor and window-off comparisons",
    )
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)
    if not args.skip_real:
        bench_real(args.config, args.skip_thread)
    if not args.skip_synthetic:
        bench_synthetic([int(x) for x in args.epochs.split(",") if x.strip()])
    return 0


if __name__ == "__main__":
    sys.exit(main())

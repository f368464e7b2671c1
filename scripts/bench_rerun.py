#!/usr/bin/env python3
"""Cost of the Rerun viewer sink (goal: <= 10 % of the replay), on three cases (``--case``):

``tst`` (default): the real UrbanNav TST drive ``../shared/data/urbannav_hk_tst_20190428``
(beside the project root) with ``gnss_fgo_lm``, GNSS only, in one process: once untimed to
warm up, then without a sink and with ``RerunSink(save_path=...)`` (``--repeat N`` pairs,
alternating; best of each), printing both wall times, the overhead ratio, and the time spent
inside the sink itself (less sensitive to run-to-run noise, which on a loaded machine can
exceed the sink's cost).

``lidar-stream`` (cheap, a few seconds): the LiDAR entities alone. The epochs of a synthetic
GNSS replay (``--epochs``) are handed to the sink by a plain loop, each with a fake
``LidarView`` (28,000 scan points with 2 % NaN, 1,500 wall points, 500 weighted particles, a
match every other epoch; drawn beforehand, so drawing is not timed), against the same loop
without a sink (the baseline) and the sink without LiDAR views. The sink's time per epoch is
compared with the GNSS-only replay of the same epochs (a pessimistic bound: a replay that has
LiDAR scans also runs the LiDAR front-ends) and with ``--lidar-epoch-ms``, the time per epoch
of a LiDAR replay (``lidar-sim`` measures it).

``lidar-sim`` (about 3 min): the default simulated scenario (``ensure_default_scenario()``,
LiDAR scans, compass, building map) with ``lidar_gnss_nlos``, without a sink and with the sink
(each epoch whose record has no ``lidar`` view yet gets a fake one as above), end to end,
including the point-cloud map the sink builds at the end (timed apart).

Every case ends with ``rerun rrd verify`` on the recording and its size.

Usage: python scripts/bench_rerun.py [--case tst|lidar-stream|lidar-sim] [--config NAME] [--out FILE.rrd]
       [--no-warmup] [--repeat N] [--epochs N] [--lidar-epoch-ms MS]
"""

from __future__ import annotations

import argparse
import logging
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from urbannav_gtsam.config import load_config
from urbannav_gtsam.datasets import open_dataset
from urbannav_gtsam.pipeline import Replay

ROOT = Path(__file__).resolve().parents[1]
TST = ROOT.parent / "shared" / "data" / "urbannav_hk_tst_20190428"
SCAN_POINTS = 28_000
# ms per epoch of lidar_gnss_nlos on the default scenario, measured by --case lidar-sim (2 cores)
LIDAR_EPOCH_MS = 160.0


def runs(v: list[float]) -> str:
    return "" if len(v) == 1 else "  (runs: " + ", ".join(f"{x:.3f}" for x in v) + "; best shown)"


def verdict(ratio: float) -> str:
    return f"goal <= 10 %  -> {'OK' if ratio <= 0.10 else 'OVER'}"


def verify(rrd: Path) -> int:
    size = rrd.stat().st_size if rrd.exists() else 0
    print(f"recording:        {rrd}  {size / 1e6:.2f} MB")
    exe = shutil.which("rerun")
    if exe is None:
        print("rerun rrd verify: skipped (`rerun` is not on PATH)")
        return 0
    proc = subprocess.run(
        [exe, "rrd", "verify", str(rrd)], capture_output=True, text=True, check=False
    )
    msg = (proc.stdout + proc.stderr).strip().splitlines()
    print(f"rerun rrd verify: exit {proc.returncode}: {msg[-1] if msg else ''}")
    return proc.returncode


def fake_views(n: int = 8, seed: int = 0) -> list[dict]:
    """Fields of ``n`` fake LiDAR views (offsets from the sensor, ENU [m]): a street canyon of
    ``SCAN_POINTS`` points (2 % NaN), wall points, weighted particles, a match every other one."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        az = rng.uniform(-np.pi, np.pi, SCAN_POINTS)
        r = rng.uniform(3.0, 60.0, SCAN_POINTS)
        scan = np.column_stack(
            [
                r * np.cos(az),
                np.clip(r * np.sin(az), -12.0, 12.0),
                rng.uniform(-2.0, 25.0, SCAN_POINTS),
            ]
        )
        scan[rng.random(SCAN_POINTS) < 0.02] = np.nan
        walls = np.column_stack(
            [
                rng.uniform(-40.0, 40.0, 1500),
                np.where(rng.random(1500) < 0.5, -12.0, 12.0),
                rng.uniform(0.0, 20.0, 1500),
            ]
        )
        w = rng.random(500)
        out.append(
            {
                "scan_enu_m": scan.astype(np.float32),
                "wall_points_enu_m": walls,
                "particles_enu_m": rng.normal(0.0, 3.0, (500, 3)),
                "particle_weights": w / w.sum(),
                "best_enu_m": rng.normal(0.0, 1.0, 3) if i % 2 == 0 else None,
                "reason": "" if i % 2 == 0 else "below threshold",
            }
        )
    return out


class FakeLidar:
    """Sink wrapper: records without a LiDAR view get a fake one; ``finish_s``: time of on_finish."""

    def __init__(self, sink, views: list[dict]) -> None:
        from urbannav_gtsam.lidar.view import LidarView

        self.sink, self.views, self.view_cls, self.k, self.finish_s = sink, views, LidarView, 0, 0.0

    def on_start(self, replay) -> None:
        self.sink.on_start(replay)

    def on_epoch(self, record) -> None:
        if record.lidar is None:
            record.lidar = self.view_cls(
                record.estimate.pos_ecef_m, **self.views[self.k % len(self.views)]
            )
        self.k += 1
        self.sink.on_epoch(record)

    def on_finish(self, result) -> None:
        t0 = time.perf_counter()
        self.sink.on_finish(result)
        self.finish_s = time.perf_counter() - t0


def bench_tst(args, rrd: Path) -> int:
    from urbannav_gtsam.viz import RerunSink

    if not TST.is_dir():
        print(f"skipped: the TST drive is not at {TST}")
        return 0
    cfg = load_config(args.config or "gnss_fgo_lm")
    ds = open_dataset(
        TST,
        systems=tuple(cfg.gnss.systems),
        clip_to_truth=cfg.dataset.clip_to_truth,
        truth_margin_s=cfg.dataset.truth_margin_s,
    )
    print(f"{ds.name} with {cfg.name}: {len(ds)} epochs, {ds.span_s:.0f} s of data")
    if not args.no_warmup:
        Replay(ds, cfg).run()
    plain, with_sink, inside = [], [], []
    for _ in range(args.repeat):  # alternate the two, so drifts in machine load hit both alike
        t0 = time.perf_counter()
        res0 = Replay(ds, cfg).run()
        plain.append(time.perf_counter() - t0)
        sink = RerunSink(save_path=rrd)
        t0 = time.perf_counter()
        res1 = Replay(ds, cfg, sinks=[sink]).run()
        with_sink.append(time.perf_counter() - t0)
        inside.append(sink.cost_s)
    plain_s, sink_run_s, cost_s = min(plain), min(with_sink), min(inside)
    print(f"without sink:     {plain_s:7.3f} s  ({len(res0.estimates)} estimates){runs(plain)}")
    print(
        f"with RerunSink:   {sink_run_s:7.3f} s  ({len(res1.estimates)} estimates){runs(with_sink)}"
    )
    ratio = sink_run_s / plain_s - 1.0
    print(f"overhead (wall):  {100 * ratio:+6.1f} %   {verdict(ratio)}")
    print(
        f"time inside sink: {cost_s:7.3f} s = {100 * cost_s / plain_s:5.1f} % of the plain replay "
        f"({1e3 * cost_s / max(len(res1.online), 1):.3f} ms/epoch){runs(inside)}"
    )
    return verify(rrd)


def bench_lidar_stream(args, rrd: Path) -> int:
    from urbannav_gtsam.datasets.synthetic import SyntheticDataset
    from urbannav_gtsam.lidar.view import LidarView
    from urbannav_gtsam.sinks import Sink
    from urbannav_gtsam.viz import RerunSink

    class Keep(Sink):
        def __init__(self) -> None:
            self.records: list = []

        def on_epoch(self, record) -> None:
            self.records.append(record)

    class Null(Sink):
        def on_epoch(self, record) -> None:
            pass

    cfg = load_config(args.config or "gnss_fgo")
    ds = SyntheticDataset(n_epochs=args.epochs)
    keep = Keep()
    replay = Replay(ds, cfg, sinks=[keep])
    t0 = time.perf_counter()
    result = replay.run()
    replay_s = time.perf_counter() - t0
    replay.sinks = []
    records = keep.records
    n = len(records)
    views = fake_views()
    print(
        f"{ds.name} with {cfg.name}: {n} epochs; GNSS-only replay {replay_s:.3f} s = {1e3 * replay_s / n:.2f} ms/epoch; "
        f"fake LiDAR views of {SCAN_POINTS} scan points"
    )

    def stream(sink, lidar: bool) -> float:
        t0 = time.perf_counter()
        if hasattr(sink, "on_start"):
            sink.on_start(replay)
        for k, rec in enumerate(records):
            rec.lidar = (
                LidarView(rec.estimate.pos_ecef_m, **views[k % len(views)]) if lidar else None
            )
            sink.on_epoch(rec)
        if hasattr(sink, "on_finish"):
            sink.on_finish(result)
        return time.perf_counter() - t0

    if not args.no_warmup:
        stream(RerunSink(save_path=rrd), True)
    base, gnss, full, inside = [], [], [], []
    for _ in range(args.repeat):
        base.append(stream(Null(), True))
        gnss.append(stream(RerunSink(save_path=rrd), False))
        sink = RerunSink(save_path=rrd)
        full.append(stream(sink, True))
        inside.append(sink.cost_s)
    base_s, gnss_s, full_s, cost_s = min(base), min(gnss), min(full), min(inside)
    per = 1e3 * (full_s - base_s) / n
    lidar_part = 1e3 * (full_s - gnss_s) / n
    print(f"baseline loop:    {base_s:7.4f} s  (views attached, no sink){runs(base)}")
    print(f"sink, no LiDAR:   {gnss_s:7.3f} s{runs(gnss)}")
    print(
        f"sink with LiDAR:  {full_s:7.3f} s  = {per:.3f} ms/epoch over the baseline "
        f"(LiDAR entities {lidar_part:.3f} ms/epoch; inside the sink {1e3 * cost_s / n:.3f} ms/epoch){runs(full)}"
    )
    r_gnss = per / (1e3 * replay_s / n)
    r_lidar = per / args.lidar_epoch_ms
    print(f"overhead vs the GNSS-only replay of these epochs (pessimistic): {100 * r_gnss:5.1f} %")
    print(
        f"overhead vs a LiDAR replay at {args.lidar_epoch_ms:.0f} ms/epoch:      {100 * r_lidar:5.1f} %   {verdict(r_lidar)}"
    )
    return verify(rrd)


def bench_lidar_sim(args, rrd: Path) -> int:
    from urbannav_gtsam.sim.scenario import ensure_default_scenario
    from urbannav_gtsam.viz import RerunSink

    folder, _ = ensure_default_scenario()
    cfg = load_config(args.config or "lidar_gnss_nlos")
    ds = open_dataset(folder, systems=tuple(cfg.gnss.systems))
    print(
        f"{ds.name} with {cfg.name}: {len(ds)} epochs, {ds.span_s:.0f} s of data, scans in {ds.lidar_scans}"
    )
    views = fake_views()
    if not args.no_warmup:
        Replay(ds, cfg).run()
    plain, with_sink, inside, finish = [], [], [], []
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        res0 = Replay(ds, cfg).run()
        plain.append(time.perf_counter() - t0)
        sink = RerunSink(save_path=rrd)
        wrap = FakeLidar(sink, views)
        t0 = time.perf_counter()
        res1 = Replay(ds, cfg, sinks=[wrap]).run()
        with_sink.append(time.perf_counter() - t0)
        inside.append(sink.cost_s)
        finish.append(wrap.finish_s)
    plain_s, sink_run_s, cost_s = min(plain), min(with_sink), min(inside)
    n = max(len(res1.online), 1)
    print(
        f"without sink:     {plain_s:7.3f} s  ({len(res0.estimates)} estimates, {1e3 * plain_s / n:.1f} ms/epoch){runs(plain)}"
    )
    print(
        f"with RerunSink:   {sink_run_s:7.3f} s  ({len(res1.estimates)} estimates){runs(with_sink)}"
    )
    ratio = sink_run_s / plain_s - 1.0
    print(f"overhead (wall):  {100 * ratio:+6.1f} %   {verdict(ratio)}")
    print(
        f"time inside sink: {cost_s:7.3f} s = {100 * cost_s / plain_s:5.1f} % of the plain replay "
        f"({1e3 * cost_s / n:.3f} ms/epoch){runs(inside)}; of which on_finish (point-cloud map, flush): "
        f"{min(finish):.3f} s{runs(finish)}"
    )
    return verify(rrd)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", choices=("tst", "lidar-stream", "lidar-sim"), default="tst")
    ap.add_argument(
        "--config", default=None, help="preset (default: gnss_fgo_lm / gnss_fgo / lidar_gnss_nlos)"
    )
    ap.add_argument(
        "--out", type=Path, default=None, help="the .rrd to write (default: a temporary folder)"
    )
    ap.add_argument("--no-warmup", action="store_true", help="skip the untimed first run")
    ap.add_argument(
        "--repeat",
        type=int,
        default=1,
        help="timed runs of each variant (alternating); best of each",
    )
    ap.add_argument(
        "--epochs", type=int, default=300, help="lidar-stream: epochs of the synthetic replay"
    )
    ap.add_argument(
        "--lidar-epoch-ms",
        type=float,
        default=LIDAR_EPOCH_MS,
        help="lidar-stream: time per epoch of a LiDAR replay [ms] to compare with",
    )
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    tmp = None
    if args.out is None:
        tmp = tempfile.TemporaryDirectory()
        rrd = Path(tmp.name) / f"{args.case}.rrd"
    else:
        rrd = args.out
    try:
        return {"tst": bench_tst, "lidar-stream": bench_lidar_stream, "lidar-sim": bench_lidar_sim}[
            args.case
        ](args, rrd)
    finally:
        if tmp is not None:
            tmp.cleanup()


if __name__ == "__main__":
    sys.exit(main())

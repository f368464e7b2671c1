#!/usr/bin/env python3
"""Cost of the Rerun viewer sink on the real UrbanNav TST drive (goal: <= 10 % of the replay).

Replays ``../shared/data/urbannav_hk_tst_20190428`` (beside the project root) with
``gnss_fgo_lm`` in one process: once untimed to warm up, then without a sink and with
``RerunSink(save_path=...)`` (``--repeat N`` pairs, alternating; best of each), printing both
wall times, the overhead ratio, and the time spent inside the sink itself (less sensitive to
run-to-run noise, which on a loaded machine can exceed the sink's cost); then
``rerun rrd verify`` on the file and its size.

Usage: python scripts/bench_rerun.py [--config gnss_fgo_lm] [--out FILE.rrd] [--no-warmup] [--repeat N]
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

from urbannav_gtsam.config import load_config
from urbannav_gtsam.datasets import open_dataset
from urbannav_gtsam.pipeline import Replay

ROOT = Path(__file__).resolve().parents[1]
TST = ROOT.parent / "shared" / "data" / "urbannav_hk_tst_20190428"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="gnss_fgo_lm")
    ap.add_argument("--out", type=Path, default=None, help="the .rrd to write (default: a temporary folder)")
    ap.add_argument("--no-warmup", action="store_true", help="skip the untimed first replay")
    ap.add_argument("--repeat", type=int, default=1, help="timed pairs (without / with the sink); best of each")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    if not TST.is_dir():
        print(f"skipped: the TST drive is not at {TST}")
        return 0
    from urbannav_gtsam.viz import RerunSink

    cfg = load_config(args.config)
    ds = open_dataset(TST, systems=tuple(cfg.gnss.systems), clip_to_truth=cfg.dataset.clip_to_truth,
                      truth_margin_s=cfg.dataset.truth_margin_s)
    print(f"{ds.name} with {cfg.name}: {len(ds)} epochs, {ds.span_s:.0f} s of data")
    if not args.no_warmup:
        Replay(ds, cfg).run()

    tmp = None
    if args.out is None:
        tmp = tempfile.TemporaryDirectory()
        rrd = Path(tmp.name) / "tst.rrd"
    else:
        rrd = args.out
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

    def runs(v: list[float]) -> str:
        return "" if len(v) == 1 else "  (runs: " + ", ".join(f"{x:.3f}" for x in v) + "; best shown)"

    plain_s, sink_run_s, cost_s = min(plain), min(with_sink), min(inside)
    print(f"without sink:     {plain_s:7.3f} s  ({len(res0.estimates)} estimates){runs(plain)}")
    print(f"with RerunSink:   {sink_run_s:7.3f} s  ({len(res1.estimates)} estimates){runs(with_sink)}")
    ratio = sink_run_s / plain_s - 1.0
    print(f"overhead (wall):  {100 * ratio:+6.1f} %   goal <= 10 %  -> {'OK' if ratio <= 0.10 else 'OVER'}")
    print(f"time inside sink: {cost_s:7.3f} s = {100 * cost_s / plain_s:5.1f} % of the plain replay "
          f"({1e3 * cost_s / max(len(res1.online), 1):.3f} ms/epoch){runs(inside)}")

    size = rrd.stat().st_size if rrd.exists() else 0
    print(f"recording:        {rrd}  {size / 1e6:.2f} MB")
    exe = shutil.which("rerun")
    if exe is None:
        print("rerun rrd verify: skipped (`rerun` is not on PATH)")
        rc = 0
    else:
        proc = subprocess.run([exe, "rrd", "verify", str(rrd)], capture_output=True, text=True, check=False)
        msg = (proc.stdout + proc.stderr).strip().splitlines()
        print(f"rerun rrd verify: exit {proc.returncode}: {msg[-1] if msg else ''}")
        rc = proc.returncode
    if tmp is not None:
        tmp.cleanup()
    return rc


if __name__ == "__main__":
    sys.exit(main())

#!/usr/bin/env python3
"""Benchmark the factor-graph estimator; prints ratios against baselines run in the same process.

1. iSAM2 per-epoch update time (p50/p99) over N synthetic open-sky epochs (default 5000),
   beside the EKF baseline's per-epoch step on the same measurements (ratio iSAM2 / EKF).
2. The full Levenberg-Marquardt re-solve of the whole graph (goal <= 1 s), and its ratio to
   the total iSAM2 time.
3. The smoothed sigma of every epoch: the correlated error model
   (``estimator.correlated_covariance``, the default), without and with the lasting range
   errors (``estimator.lasting_range_error``), against the graph's own marginals.
4. With the real TST data present and RTKLIB's ``rnx2rtkp`` installed: our replay's wall time
   beside ``rnx2rtkp`` single-point on the same files (ratio).

Usage: python scripts/bench_estimator.py [--epochs 5000] [--skip-real]
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from urbannav_gtsam.config import load_config
from urbannav_gtsam.datasets.synthetic import make_open_sky_scenario
from urbannav_gtsam.estimator import FactorGraphEstimator, FgoConfig
from urbannav_gtsam.estimator.ekf import GnssEkf
from urbannav_gtsam.estimator.executor import BatchJob, solve
from urbannav_gtsam.gnss.config import GnssConfig
from urbannav_gtsam.gnss.frontend import GnssFrontEnd
from urbannav_gtsam.gnss.wls import first_fix
from urbannav_gtsam.pipeline import _clock_without_tag

ROOT = Path(__file__).resolve().parents[1]
TST = ROOT.parent / "shared" / "data" / "urbannav_hk_tst_20190428"


def bench_synthetic(n: int) -> None:
    t0 = time.perf_counter()
    sc = make_open_sky_scenario(n_epochs=n, seed=1)
    gen_s = time.perf_counter() - t0
    fe = GnssFrontEnd(GnssConfig(tropo="none", iono="none"), None)
    prs_list = []
    for i, ep in enumerate(sc.epochs):
        prs = fe.measurements(ep, sc.truth.pos_ecef_m[i])
        if prs is not None:
            prs_list.append(prs)
    fix = first_fix(sc.epochs[0], fe)
    clocks = _clock_without_tag(fix.clock_bias_m, prs_list[0].clock_tag_offset_s)
    cfg = FgoConfig()
    cfg.batch.every_n_epochs = 0
    cfg.batch.final = False
    est = FactorGraphEstimator(cfg)
    for prs in prs_list:
        est.add_epoch(prs, fix.pos_ecef_m, clocks, fix.covariance)
    upd = np.asarray(est.update_times_s) * 1e3
    ekf = GnssEkf()
    ekf_t = []
    for prs in prs_list:
        t = time.perf_counter()
        ekf.step(prs, fix.pos_ecef_m, clocks)
        ekf_t.append(time.perf_counter() - t)
    ekf_ms = np.asarray(ekf_t) * 1e3
    job = BatchJob(est.graph, est._values, est.num_epochs - 1)
    res = solve(job)
    print(
        f"synthetic open sky: {len(prs_list)} epochs, {np.mean([len(p) for p in prs_list]):.1f} sats/epoch "
        f"(generated in {gen_s:.1f} s)"
    )
    print(
        f"  iSAM2 update per epoch: p50 {np.percentile(upd, 50):.2f} ms, p99 {np.percentile(upd, 99):.2f} ms, "
        f"max {upd.max():.1f} ms  (goal <= 2 / <= 15 ms)"
    )
    print(
        f"  EKF step per epoch:     p50 {np.percentile(ekf_ms, 50):.2f} ms  -> iSAM2/EKF p50 ratio "
        f"{np.percentile(upd, 50) / np.percentile(ekf_ms, 50):.1f}x"
    )
    print(
        f"  full LM re-solve of {est.graph.size()} factors: {res.runtime_s:.3f} s, {res.iterations} iterations "
        f"(goal <= 1 s); ratio to total iSAM2 time {res.runtime_s / (upd.sum() / 1e3):.3f}"
    )
    times = {}
    sc = est.cfg.smoothed_sigma
    scales = tuple(sc.lasting_scales_s)
    for name, model, lasting in (
        ("white", "white", ()),
        ("correlated", "correlated", ()),
        ("lasting", "correlated", scales),
    ):
        sc.error_model, sc.lasting_scales_s = model, lasting
        t = time.perf_counter()
        est._smoothed_covariances()
        times[name] = time.perf_counter() - t
    print(
        f"  smoothed sigma of all {est.num_epochs} epochs: graph marginals {times['white']:.2f} s, "
        f"correlated error model ({sc.samples} draws) {times['correlated']:.2f} s "
        f"-> ratio {times['correlated'] / times['white']:.2f}x; with the lasting range errors at "
        f"{len(scales)} time scales {times['lasting']:.2f} s -> ratio "
        f"{times['lasting'] / times['white']:.2f}x ({times['lasting'] / times['correlated']:.2f}x "
        f"the correlated model alone)"
    )


def bench_real() -> None:
    obs = TST / "gnss" / "COM3_190428_124409.obs"
    if not obs.exists():
        print("real TST data absent: replay vs rnx2rtkp skipped")
        return
    from urbannav_gtsam.datasets import open_dataset
    from urbannav_gtsam.pipeline import Replay

    cfg = load_config("gnss_fgo")
    cfg.dataset.clip_to_truth = False
    t0 = time.perf_counter()
    ds = open_dataset(TST, systems=tuple(cfg.gnss.systems), clip_to_truth=False)
    res = Replay(ds, cfg).run()
    ours = time.perf_counter() - t0
    print(f"TST replay (gnss_fgo, all {len(ds)} epochs incl. reading): {ours:.2f} s")
    exe = shutil.which("rnx2rtkp")
    if exe is None:
        print("  rnx2rtkp not installed (Debian package 'rtklib'): no RTKLIB comparison")
        return
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "rtk.pos"
        navs = [str(TST / "gnss" / "hksc1180.19n"), str(TST / "gnss" / "hksc1180.19b")]
        cmd = [exe, "-p", "0", "-sys", "G,C", "-m", "15", "-o", str(out), str(obs), *navs]
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, capture_output=True)
        rtk = time.perf_counter() - t0
        n = sum(1 for line in out.read_text().splitlines() if line and not line.startswith("%"))
    print(
        f"  rnx2rtkp single point on the same files: {rtk:.2f} s ({n} solutions); "
        f"ratio ours/rnx2rtkp {ours / rtk:.1f}x; ours solved {len(res.estimates)} epochs"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--epochs", type=int, default=5000)
    ap.add_argument("--skip-real", action="store_true")
    args = ap.parse_args(argv)
    bench_synthetic(args.epochs)
    if not args.skip_real:
        bench_real()
    return 0


if __name__ == "__main__":
    sys.exit(main())

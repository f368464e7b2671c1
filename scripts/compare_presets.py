#!/usr/bin/env python3
"""Run several presets on one dataset in the same process and print their metrics side by side.

Usage: python scripts/compare_presets.py [DATASET] [--configs gnss_wls,gnss_ekf,gnss_fgo] [--out DIR]
                                          [--oracle lidar_gnss]
Default dataset: ../shared/data/urbannav_hk_tst_20190428 (the real UrbanNav TST drive).
Each run writes DIR/<config>/{trajectory.csv,trajectory_tum.txt,metrics.json}. A preset that
cannot run honestly on the dataset (full on TST: no raw scans) is listed as refusing. ``--oracle``
adds, for the named presets, a row with the heading simulated from the truth
(``lidar.oracle_heading``), marked TRUTH IN LOOP: an ablation, not a result.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from urbannav_gtsam.config import load_config
from urbannav_gtsam.datasets import DatasetError, open_dataset
from urbannav_gtsam.pipeline import Replay
from urbannav_gtsam.results import write_outputs

DEFAULT = (
    Path(__file__).resolve().parents[1].parent / "shared" / "data" / "urbannav_hk_tst_20190428"
)


def label_map_coverage(ds, radius_m: float = 60.0) -> None:
    """Label truth epochs 'mapped' / 'unmapped' (a building of the dataset's model within
    ``radius_m``), so every preset is scored on both parts, with or without a map."""
    if ds.truth is None or ds.buildings is None or ds.truth.region is not None:
        return
    from urbannav_gtsam.maps import BuildingMap

    bmap = BuildingMap.from_file(ds.buildings, ds.origin_ecef_m)
    covered = np.asarray(bmap.covers(bmap.frame.to_enu(ds.truth.pos_ecef_m), radius_m), bool)
    ds.truth.region = np.where(covered, "mapped", "unmapped")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("dataset", nargs="?", type=Path, default=DEFAULT)
    ap.add_argument(
        "--configs",
        default="gnss_wls,gnss_ekf,gnss_fgo_lm,gnss_fgo,gnss_fgo_nlos,lidar_gnss,"
        "lidar_gnss_nlos,full_no_loop,full",
    )
    ap.add_argument("--out", type=Path, default=Path("results/compare"))
    ap.add_argument("--oracle", default="", help="presets to add an oracle-heading row for")
    args = ap.parse_args(argv)
    if not args.dataset.exists():
        print(f"dataset {args.dataset} not found", file=sys.stderr)
        return 2
    rows = []
    jobs = [(n, False) for n in args.configs.split(",") if n] + [
        (n, True) for n in args.oracle.split(",") if n
    ]
    for name, oracle in jobs:
        cfg = load_config(name)
        if oracle:
            cfg = cfg.model_copy(
                update={
                    "name": f"{name}_oracle",
                    "lidar": cfg.lidar.model_copy(update={"oracle_heading": True}),
                }
            )
        ds = open_dataset(
            args.dataset,
            systems=tuple(cfg.gnss.systems),
            clip_to_truth=cfg.dataset.clip_to_truth,
            truth_margin_s=cfg.dataset.truth_margin_s,
        )
        label_map_coverage(ds)
        try:
            res = Replay(ds, cfg).run()
        except DatasetError as exc:
            print(f"{cfg.name}: refuses on this dataset: {exc}", file=sys.stderr)
            continue
        m = write_outputs(res, ds, cfg, args.out / cfg.name)
        if m is None:
            print(f"{name}: dataset has no truth; nothing to compare", file=sys.stderr)
            return 2
        rows.append((cfg.name + (" [TRUTH IN LOOP]" if m.get("truth_in_loop") else ""), m))
    base = rows[0][1]["rmse_2d_m"]
    print(
        f"{'config':<34}{'avail':>7}{'rmse2d':>9}{'rmse3d':>9}{'med2d':>8}{'p95_2d':>8}{'online2d':>10}"
        f"{'vs ' + rows[0][0]:>16}{'runtime':>9}"
    )
    for name, m in rows:
        online = (m.get("online") or {}).get("rmse_2d_m")
        online_s = f"{online:10.2f}" if online is not None else f"{'-':>10}"
        print(
            f"{name:<34}{m['availability']:7.3f}{m['rmse_2d_m']:9.2f}{m['rmse_3d_m']:9.2f}{m['median_2d_m']:8.2f}"
            f"{m['p95_2d_m']:8.2f}{online_s}{m['rmse_2d_m'] / base:16.2f}{m['runtime_s']:8.1f}s"
        )
        regions = m.get("regions") or {}
        if regions:

            def region(r: str, v: dict) -> str:
                rmse = "-" if v["rmse_2d_m"] is None else f"{v['rmse_2d_m']:.2f} m"
                return f"{r}: {rmse} 2D RMSE over {v['epochs']} epochs (availability {v['availability']:.2f})"

            print(f"{'':<34}" + ", ".join(region(r, v) for r, v in sorted(regions.items())))
        st = m.get("stats", {})
        if "isam2_vs_batch_m_median" in st:
            print(
                f"{'':<34}iSAM2 (converged) vs final {st.get('final_solver', 'lm').upper()} on the same graph: median {st['isam2_vs_batch_m_median']:.3f} m, "
                f"p95 {st['isam2_vs_batch_m_p95']:.3f} m, max {st['isam2_vs_batch_m_max']:.2f} m; iSAM2 update p50 {st['isam2_update_ms_p50']:.1f} ms"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())

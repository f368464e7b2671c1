#!/usr/bin/env python3
"""Check the building map and its height datum on real data: C/N0 of predicted LOS vs NLOS.

At the truth positions of the UrbanNav TST drive, every satellite above the elevation mask is
classified LOS / NLOS by a ray through the building model. Real NLOS signals are weaker, so the
predicted-NLOS satellites must show a clearly lower mean C/N0. The gap is printed for several
MSL-to-ellipsoid offsets of the model's heights. This is a CHECK of the datum the replay uses
(the cited EGM2008 undulation, ``datasets.urbannav.HK_MSL_TO_WGS84_ELLIPSOID_M``, -2.95 m), not a
way to choose it: it looks from the truth positions, so an offset picked here would put the truth
into the loop. Truth serves here only as the receiver position, not as an accuracy target.

Usage: python scripts/check_nlos_cn0.py [DATASET] [--offsets -6,-3,-1.5,0,3]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from urbannav_gtsam.datasets import open_dataset
from urbannav_gtsam.datasets.truth import truth_at
from urbannav_gtsam.gnss.config import GnssConfig
from urbannav_gtsam.gnss.frontend import GnssFrontEnd
from urbannav_gtsam.gnss.nlos import EDGE, LOS, NLOS, UNKNOWN, NlosConfig, NlosStage
from urbannav_gtsam.maps import BuildingMap

DEFAULT = (
    Path(__file__).resolve().parents[1].parent / "shared" / "data" / "urbannav_hk_tst_20190428"
)


def cn0_by_class(ds, offset_m: float) -> dict[str, np.ndarray]:
    """C/N0 [dB-Hz] of the satellites in each visibility class, seen from the truth positions."""
    bmap = BuildingMap.from_file(ds.buildings, ds.origin_ecef_m, height_offset_m=offset_m)
    stage = NlosStage(NlosConfig(enabled=True, sample_sigma=0.0), bmap)
    fe = GnssFrontEnd(GnssConfig(), ds.iono_params)
    truth_pos = truth_at(ds.truth, [e.time for e in ds.gnss_epochs])
    out: dict[str, list[float]] = {LOS: [], NLOS: [], EDGE: [], UNKNOWN: []}
    for epoch, pos in zip(ds.gnss_epochs, truth_pos):
        if not np.all(np.isfinite(pos)):
            continue
        prs = fe.measurements(epoch, pos)
        if prs is None:
            continue
        lab = stage.classify(prs, pos, None)
        for c in out:
            out[c].extend(prs.cn0_dbhz[lab.visibility == c].tolist())
    return {c: np.asarray(v) for c, v in out.items()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("dataset", nargs="?", type=Path, default=DEFAULT)
    ap.add_argument("--offsets", default="-6,-4.5,-3,-1.5,0,1.5,3")
    args = ap.parse_args(argv)
    if not args.dataset.exists():
        print(f"dataset {args.dataset} not found", file=sys.stderr)
        return 2
    ds = open_dataset(args.dataset)
    if ds.buildings is None or ds.truth is None:
        print("the dataset needs a building model and truth", file=sys.stderr)
        return 2
    print(
        f"{ds.name}: {len(ds.gnss_epochs)} epochs at the truth positions, building model {ds.buildings.name}"
    )
    print(
        f"{'offset_m':>9}{'n_LOS':>8}{'C/N0 LOS':>10}{'n_NLOS':>8}{'C/N0 NLOS':>11}{'gap_dB':>8}{'n_unknown':>11}"
    )
    for off in (float(x) for x in args.offsets.split(",")):
        c = cn0_by_class(ds, off)
        gap = np.nanmean(c[LOS]) - np.nanmean(c[NLOS])
        print(
            f"{off:9.1f}{c[LOS].size:8d}{np.nanmean(c[LOS]):10.1f}{c[NLOS].size:8d}{np.nanmean(c[NLOS]):11.1f}"
            f"{gap:8.1f}{c[UNKNOWN].size:11d}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())

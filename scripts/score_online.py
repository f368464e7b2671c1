"""Score run folders' smoothed and online trajectories against their dataset's truth.

    python scripts/score_online.py RUN_DIR [RUN_DIR ...]

Per run: 2D / 3D RMSE [m] of trajectory.csv (smoothed), trajectory_online.csv (online) and the
fixed-lag trajectory_lag{L}s.csv files, the
share of epochs with an E, N or U error beyond 3 reported sigmas and the share within 1 sigma
per axis (honest: <= 3 % and 50-85 %), and per axis the rms of error / sigma (honest: about 1;
it pools over runs, see ``urbannav_gtsam.metrics.error_over_sigma_rms``). The truth is the one recorded in the run's run.json.
Writes score.json into each run folder.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from urbannav_gtsam.evaluate import _open_dataset, load_run
from urbannav_gtsam.metrics import (
    accuracy_stats,
    beyond_sigma_share,
    epoch_errors_enu,
    error_over_sigma_rms,
    sigmas_at_truth,
    within_sigma_share,
)
from urbannav_gtsam.outputs import read_trajectory_csv


def score(run: Path) -> dict:
    notes: list[str] = []
    ds = _open_dataset(None, [load_run(run)], notes)
    if ds is None or ds.truth is None:
        raise SystemExit(f"{run}: no truth ({'; '.join(notes)})")
    out = {}
    files = [("smoothed", "trajectory.csv"), ("online", "trajectory_online.csv")]
    files += [(p.stem.split("_", 1)[1], p.name) for p in sorted(run.glob("trajectory_lag*s.csv"))]
    for name, f in files:
        est = read_trajectory_csv(run / f)
        e, s = epoch_errors_enu(est, ds.truth), sigmas_at_truth(est, ds.truth)
        a = accuracy_stats(e)
        out[name] = {
            "rmse_2d_m": a["rmse_2d_m"],
            "rmse_3d_m": a["rmse_3d_m"],
            "beyond_3sigma": beyond_sigma_share(e, s),
            "within_1sigma_enu": [round(float(x), 3) for x in within_sigma_share(e, s)],
            "error_over_sigma_rms_enu": [round(float(x), 3) for x in error_over_sigma_rms(e, s)],
        }
    return out


def main(argv: list[str]) -> None:
    for arg in argv:
        run = Path(arg)
        o = score(run)
        (run / "score.json").write_text(json.dumps(o, indent=1))
        parts = []
        for k, v in o.items():
            b3 = v["beyond_3sigma"]
            b3s = "-" if b3 is None else f"{100 * b3:.1f} %"
            parts.append(
                f"{k}: 2D {v['rmse_2d_m']:.2f} 3D {v['rmse_3d_m']:.2f} beyond 3 sigma {b3s} "
                f"within 1 sigma E/N/U {v['within_1sigma_enu']} "
                f"error/sigma rms E/N/U {v['error_over_sigma_rms_enu']}"
            )
        print(f"{run}: " + " | ".join(parts))


if __name__ == "__main__":
    main(sys.argv[1:])

"""Streaming benchmark: the default scenario pushed message by message into a Navigator.

Times, through the library only, (1) ``open_dataset`` -> the first published estimate (opening
the dataset, building the context and the Navigator included), and (2) each ``push`` by message
kind: scans (KISS-ICP registration, the 1 Hz keyframe and its walls, and, when the scan is the
one an epoch waited for, that epoch's step), GNSS epochs and compass readings. Times are printed
as ratios to the sensor's interval (scans 10 Hz: 0.1 s; GNSS 1 Hz: 1 s; compass 10 Hz): below 1
keeps up with the sensor in real time. An epoch a LiDAR message completes is stepped at the next
push (usually a compass reading's); pushes that published one are also listed apart. The
baseline in the same run is KISS-ICP's own registration time per scan. No asserts: a benchmark, not a test.

    python scripts/bench_navigator.py [--config full] [--seconds 0 (whole flight)] [--path DIR]
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def _stats(xs: list[float]) -> tuple[float, float, float]:
    a = np.asarray(xs, float)
    if not len(a):
        return float("nan"), float("nan"), float("nan")
    return float(np.median(a)), float(np.percentile(a, 99)), float(a.max())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="full")
    ap.add_argument("--seconds", type=float, default=0.0, help="only this much flight (0: all)")
    ap.add_argument("--path", default=None, help="dataset folder (default: the default scenario)")
    args = ap.parse_args()

    from urbannav_gtsam import Navigator, load_config, open_dataset
    from urbannav_gtsam.records import GnssEpoch, Heading, LidarPose

    path = args.path
    if path is None:
        from urbannav_gtsam.sim import ensure_default_scenario

        path, _ = ensure_default_scenario()
    import urbannav_gtsam.navigator  # noqa: F401  (imports are not the dataset's cost)

    cfg = load_config(args.config)
    t_start = time.perf_counter()
    ds = open_dataset(path, systems=tuple(cfg.gnss.systems))
    t_open = time.perf_counter() - t_start
    nav = Navigator(cfg, ds.context)
    t_nav = time.perf_counter() - t_start - t_open
    first_estimate_s = None
    end = ds.gnss_epochs[0].time.add(args.seconds) if args.seconds > 0 else None
    times: dict[str, list[float]] = {"scan": [], "gnss": [], "heading": [], "pose": []}
    completing: list[float] = []  # pushes that published an epoch that had waited
    read_s = 0.0
    t_read = time.perf_counter()
    for msg in ds.messages():
        read_s += time.perf_counter() - t_read
        if isinstance(msg, GnssEpoch):
            kind, t = "gnss", msg.time
        elif isinstance(msg, Heading):
            kind, t = "heading", msg.time
        elif isinstance(msg, LidarPose):
            kind, t = "pose", msg.time
        else:
            kind, t = "scan", None
        if end is not None and t is not None and t - end > 0:
            break
        c0 = time.perf_counter()
        est = nav.push(msg)
        dt = time.perf_counter() - c0
        times[kind].append(dt)
        if est is not None:
            if first_estimate_s is None:
                first_estimate_s = time.perf_counter() - t_start
            if kind != "gnss":
                completing.append(dt)
        t_read = time.perf_counter()
    c0 = time.perf_counter()
    result = nav.finish()
    finish_s = time.perf_counter() - c0
    print(
        f"{args.config} on {ds.name}: {len(result.online)} online epochs, {len(result.estimates)} final"
    )
    print(
        f"open_dataset {t_open:.2f} s, context + Navigator {t_nav:.2f} s, first estimate "
        f"{first_estimate_s:.2f} s after calling open_dataset (bar: 3 s)"
    )
    intervals = {"scan": 0.1, "gnss": 1.0, "heading": 0.1, "pose": 0.1}
    print("push time per message kind, as a ratio to the sensor interval (median / p99 / max):")
    for kind, xs in times.items():
        if not xs:
            continue
        med, p99, mx = _stats(xs)
        iv = intervals[kind]
        print(
            f"  {kind:8s} n={len(xs):5d}  median {med * 1e3:7.1f} ms ({med / iv:.2f})  p99 "
            f"{p99 * 1e3:7.1f} ms ({p99 / iv:.2f})  max {mx * 1e3:7.1f} ms ({mx / iv:.2f})"
        )
    if completing:
        med, p99, mx = _stats(completing)
        print(
            f"  of which LiDAR pushes that published a waiting epoch: n={len(completing)} median "
            f"{med * 1e3:.1f} ms, p99 {p99 * 1e3:.1f} ms, max {mx * 1e3:.1f} ms"
        )
    scans_only = [
        x for x in times["scan"] if x not in set(completing)
    ]  # the scan's own work (ICP, keyframe, walls)
    if scans_only:
        med, p99, mx = _stats(scans_only)
        print(
            f"  scans without an epoch step: median {med * 1e3:.1f} ms ({med / 0.1:.2f}), p99 "
            f"{p99 * 1e3:.1f} ms ({p99 / 0.1:.2f})"
        )
    report = getattr(getattr(nav.lidar, "odometry", None), "report", None)
    if report is not None and report.used:
        # the baseline in this run: KISS-ICP's own registration per scan it used (what the old
        # whole-recording pre-pass spent per scan; the machine's load moves both alike)
        icp_ms = report.ms_per_scan
        med, p99, _ = _stats(times["scan"])
        print(
            f"baseline: KISS-ICP register_frame {icp_ms:.1f} ms per registered scan ({report.used} of "
            f"{len(times['scan'])}); scan push median {med * 1e3 / icp_ms:.2f}x, p99 {p99 * 1e3 / icp_ms:.2f}x of it"
        )
    print(f"reading the messages {read_s:.1f} s in all; finish (final solve) {finish_s:.1f} s")


if __name__ == "__main__":
    main()

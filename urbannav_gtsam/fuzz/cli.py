"""Command line of the reader fuzzer: ``python -m urbannav_gtsam.fuzz`` (or scripts/fuzz_readers.py).

Usage::

    python -m urbannav_gtsam.fuzz [--cases 10000] [--reader all|rinex|truth|buildings|config|
                                   odometry|scan_pcd|scan_ply|scan_bin|scan_bag|orientation|
                                   calibration|barometer|metrics] (or a comma-separated list)
                                  [--seed 0] [--timeout 10] [--out /tmp/fuzz_crashes]
                                  [--data-dir ../shared/data] [--time-budget S] [--progress]

Each case takes a seed file (real UrbanNav data from the shared data folder, or a synthetic
seed), applies 1-4 random mutations (byte flips, byte insert/delete, line delete/duplicate/swap,
truncation, numbers replaced by NaN/inf/huge/negative values, random bytes, empty file), writes
it to a temporary folder and calls the reader in a reused worker process, so a segfault or a
hang (> ``--timeout`` s) is counted instead of killing the run.

A case passes when the reader returns a sane result (see :mod:`urbannav_gtsam.fuzz.oracles`) or
raises its documented error type with a message naming the file. Anything else is a crash (saved
with a traceback under ``--out``); a timeout is a hang. Exit code 1 when anything failed.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from urbannav_gtsam.fuzz.campaign import READERS, Stats, fuzz_reader
from urbannav_gtsam.fuzz.seeds import DATA_DIR_ENV, DRIVE, default_data_dir
from urbannav_gtsam.fuzz.worker import Worker

DEFAULT_CRASH_DIR = Path("/tmp/fuzz_crashes")


def print_table(rows: list[Stats]) -> None:
    """The per-reader table: cases, sane results, documented errors, crashes, hangs, time."""
    head = (
        "reader",
        "cases",
        "returned ok",
        "documented errors",
        "crashes",
        "hangs",
        "wall time [s]",
    )
    body = [
        (r.reader, r.cases, r.ok, r.documented, r.crashes + r.bad, r.hangs, f"{r.seconds:.1f}")
        for r in rows
    ]
    widths = [max(len(str(x)) for x in col) for col in zip(head, *body)]
    fmt = " | ".join(f"{{:>{w}}}" if k else f"{{:<{w}}}" for k, w in enumerate(widths))
    print(fmt.format(*head))
    print("-+-".join("-" * w for w in widths))
    for row in body:
        print(fmt.format(*row))
    print(
        "(crashes = undocumented exceptions, worker deaths and insane results; hang = no result within the timeout)"
    )


def main(argv: list[str] | None = None) -> int:
    """Run the campaign of each reader asked for, print the table; 1 if anything failed."""
    ap = argparse.ArgumentParser(
        prog="python -m urbannav_gtsam.fuzz",
        description="Mutation fuzzer for the project's file readers (RINEX, truth, buildings, "
        "config, odometry, LiDAR scans, ROS bags, orientation, calibration, barometer, metrics.json).",
    )
    ap.add_argument("--cases", type=int, default=10000, help="cases per reader (default 10000)")
    ap.add_argument(
        "--reader",
        "--readers",
        default="all",
        help=f"'all' or a comma-separated list of {', '.join(READERS)}",
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--timeout", type=float, default=10.0, help="per-case timeout [s] (a hang)")
    ap.add_argument(
        "--out", type=Path, default=DEFAULT_CRASH_DIR, help="folder for crashing inputs"
    )
    ap.add_argument(
        "--time-budget", type=float, default=None, help="stop a reader after this many seconds"
    )
    ap.add_argument("--progress", action="store_true", help="progress every 1000 cases on stderr")
    ap.add_argument(
        "--data-dir",
        type=Path,
        default=None,
        help=f"the shared real-data folder (default: ${DATA_DIR_ENV}, else ../shared/data beside "
        "a source checkout if it exists; without one only synthetic seeds are used)",
    )
    args = ap.parse_args(argv)

    readers = (
        READERS
        if args.reader == "all"
        else tuple(r.strip() for r in args.reader.split(",") if r.strip())
    )
    if unknown := [r for r in readers if r not in READERS]:
        ap.error(f"unknown reader(s) {unknown}; choose from all, {', '.join(READERS)}")
    data_dir = args.data_dir if args.data_dir is not None else default_data_dir()
    if data_dir is None or not data_dir.is_dir():
        where = "not given" if data_dir is None else f"{data_dir} not found"
        print(f"shared data folder {where}: only synthetic seeds / configs/ are used")
    args.out.mkdir(parents=True, exist_ok=True)
    rows: list[Stats] = []
    with tempfile.TemporaryDirectory(prefix="fuzz_readers_") as tmp, Worker(args.timeout) as worker:
        for reader in readers:
            st = fuzz_reader(
                reader,
                args.cases,
                args.seed,
                worker,
                args.out,
                Path(tmp),
                data_dir=data_dir,
                time_budget_s=args.time_budget,
                progress=args.progress,
            )
            if st is None:
                where = (
                    "the shared data folder (--data-dir)" if data_dir is None else data_dir / DRIVE
                )
                print(f"{reader}: skipped, its seed files are under {where}")
                continue
            rows.append(st)
    print()
    print_table(rows)
    any_finding = False
    for st in rows:
        for sig, n in st.findings.most_common():
            any_finding = True
            print(
                f"\n{st.reader}: {n} x {sig}\n    e.g. {st.messages[sig]}\n    saved: {st.examples[sig]}"
            )
    if not any_finding:
        print("\nno crashes or hangs")
    return 1 if any_finding else 0

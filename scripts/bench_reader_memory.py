#!/usr/bin/env python
"""Peak memory of the RINEX reader on big inputs, as ratios to a small-file baseline in the same run.

Usage::

    python scripts/bench_reader_memory.py [--size-gb 2] [--tmp /tmp] [--full-scan]

Each case runs in a fresh Python process and reports its peak RSS (``ru_maxrss``):

* ``baseline``: the 1.9 MB UrbanNav TST observation file validated and read (``read_rinex``);
* ``oversized``: a ``--size-gb`` file of the TST epochs repeated (times shifted by a day per copy)
  given to ``read_rinex``: refused from its size (``MAX_RINEX_FILE_BYTES``) before it is read;
* ``garbage_tail``: the same size, valid epochs and then garbage from the middle on, validated
  with the size limit lifted: the streamed scan walks the valid half and stops at the garbage;
* ``full_scan`` (with ``--full-scan``, slow): the whole valid file validated with the limit lifted;
* ``valid_read``: 23 copies of the TST half hour at hours 0..22 of its day (44 MB of distinct,
  valid epochs the day's broadcast orbits cover) read whole by ``read_rinex``: what a file the
  size limit lets through costs (pyrtklib holds it in memory, then the epochs are kept).

The ratio column is peak RSS over the baseline's; the issue's bar is "a few hundred MB" for a
2 GB file (the reader before this change reached 6.4 GB on it).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DRIVE = ROOT.parent / "shared" / "data" / "urbannav_hk_tst_20190428" / "gnss"
OBS, NAV = DRIVE / "COM3_190428_124409.obs", DRIVE / "hksc1180.19n"

CHILD = textwrap.dedent("""
    import resource, sys, time
    sys.path.insert(0, sys.argv[1])
    from pathlib import Path
    from urbannav_gtsam.gnss import rinex
    case, path, nav = sys.argv[2], Path(sys.argv[3]), Path(sys.argv[4])
    t0 = time.perf_counter()
    outcome = "ok"
    try:
        if case == "baseline":
            data = rinex.read_rinex([path], [nav], ["G", "C"])
            outcome = f"{len(data.epochs)} epochs"
        elif case in ("oversized", "valid_read"):
            data = rinex.read_rinex([path], [nav], ["G", "C"])
            outcome = f"{len(data.epochs)} epochs"
        else:  # the streamed validation alone, size limit lifted
            rinex._validate(path, "obs", False, max_bytes=1 << 62)
    except rinex.RinexError as exc:
        outcome = "refused: " + str(exc).split(": ", 1)[1][:70]
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(f"{rss_mb:.1f}\\t{time.perf_counter() - t0:.1f}\\t{outcome}")
""")


def _run(case: str, path: Path) -> tuple[float, float, str]:
    out = (
        subprocess.run(
            [sys.executable, "-c", CHILD, str(ROOT), case, str(path), str(NAV)],
            capture_output=True,
            text=True,
            check=True,
        )
        .stdout.strip()
        .splitlines()[-1]
    )
    rss, secs, outcome = out.split("\t")
    return float(rss), float(secs), outcome


def _shift_day(block: bytes, k: int) -> bytes:
    """The epoch records of ``block`` with the day of month moved on by ``k`` (ascending times)."""
    return block.replace(b"> 2019  4 28", f"> 2019  5 {1 + k % 28:2d}".encode()) if k else block


def make_day(path: Path, copies: int = 23) -> None:
    """The TST epochs (12:44-13:13) copied to start at hours 0 .. ``copies - 1`` of the same day."""
    text = OBS.read_bytes()
    cut = text.index(b"END OF HEADER") + len(b"END OF HEADER\n")
    head, body = text[:cut], text[cut:]
    body = body.replace(b"> 2019  4 28 12", b"> 2019  4 28 @1").replace(
        b"> 2019  4 28 13", b"> 2019  4 28 @2"
    )
    with path.open("wb") as f:
        f.write(head)
        for h in range(copies):
            f.write(body.replace(b"@1", f"{h:2d}".encode()).replace(b"@2", f"{h + 1:2d}".encode()))


def make_big(path: Path, size: int, garbage_from: float | None) -> None:
    """TST header + its epochs repeated to ``size`` bytes; from ``garbage_from`` (a fraction of the
    size) on, lines of garbage instead."""
    text = OBS.read_bytes()
    cut = text.index(b"END OF HEADER") + len(b"END OF HEADER\n")
    head, body = text[:cut], text[cut:]
    junk = b"#### this is not RINEX " * 3 + b"\n"
    with path.open("wb") as f:
        f.write(head)
        written, k = len(head), 0
        while written < size:
            if garbage_from is not None and written >= garbage_from * size:
                chunk = junk * (4 * 1024**2 // len(junk))
            else:
                chunk = _shift_day(body, k)
                k += 1
            f.write(chunk)
            written += len(chunk)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size-gb", type=float, default=2.0)
    ap.add_argument("--tmp", type=Path, default=Path(tempfile.gettempdir()))
    ap.add_argument(
        "--full-scan", action="store_true", help="also stream-validate the whole valid file (slow)"
    )
    args = ap.parse_args()
    if not OBS.is_file():
        sys.exit(f"needs the UrbanNav TST drive at {DRIVE}")
    size = int(args.size_gb * 1024**3)
    rows = [("baseline", OBS.stat().st_size, *_run("baseline", OBS))]
    with tempfile.TemporaryDirectory(dir=args.tmp) as tmp:
        valid, tail = Path(tmp) / "big_valid.obs", Path(tmp) / "big_garbage_tail.obs"
        t0 = time.perf_counter()
        make_big(valid, size, None)
        make_big(tail, size, 0.5)
        print(
            f"wrote two {size / 1024**3:.1f} GB files in {time.perf_counter() - t0:.0f} s",
            file=sys.stderr,
        )
        rows.append(("oversized", valid.stat().st_size, *_run("oversized", valid)))
        rows.append(("garbage_tail", tail.stat().st_size, *_run("garbage_tail", tail)))
        if args.full_scan:
            rows.append(("full_scan", valid.stat().st_size, *_run("full_scan", valid)))
        valid.unlink()
        tail.unlink()
        small = Path(tmp) / "valid_read.obs"
        make_day(small)
        rows.append(("valid_read", small.stat().st_size, *_run("valid_read", small)))
    base = rows[0][2]
    print("| case | file MB | peak RSS MB | ratio to baseline | s | outcome |")
    print("|---|---|---|---|---|---|")
    for name, nbytes, rss, secs, outcome in rows:
        print(
            f"| {name} | {nbytes / 2**20:.0f} | {rss:.0f} | {rss / base:.2f} | {secs:.1f} | {outcome} |"
        )


if __name__ == "__main__":
    main()

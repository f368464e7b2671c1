"""A fuzz campaign: make cases from seeds, run them in the worker, count and save what fails.

Case ``i`` of reader ``r`` with campaign seed ``s`` uses ``random.Random(f"{s}:{r}:{i}")``, so a
campaign is reproducible case by case. A failing case (crash, insane result, hang) is saved with
its files and a README under the crash folder, at most a few per failure signature.
"""

from __future__ import annotations

import random
import re
import shutil
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from urbannav_gtsam.fuzz.mutations import mutate
from urbannav_gtsam.fuzz.seeds import Seed, seeds_for
from urbannav_gtsam.fuzz.worker import Worker

#: the readers a campaign can fuzz (``--reader`` names)
READERS = (
    "rinex",
    "truth",
    "buildings",
    "config",
    "odometry",
    "scan_pcd",
    "scan_ply",
    "scan_bin",
    "scan_bag",
    "orientation",
    "calibration",
    "barometer",
    "metrics",
)


@dataclass
class Case:
    """One fuzz case: the seed, its files after mutation and the reader call's extra arguments."""

    reader: str
    index: int
    seed: Seed
    files: dict[str, tuple[str, bytes]]  # role -> (name, bytes) after mutation
    mutated_role: str
    mutations: list[str]
    extra: dict[str, Any]


def count_data_lines(data: bytes) -> int:
    """Non-blank lines not starting with ``#`` (the poses of a KITTI file, one GPS time each)."""
    return sum(
        1
        for raw in data.decode("utf-8", "replace").splitlines()
        if raw.strip() and not raw.strip().startswith("#")
    )


def make_case(reader: str, seeds: list[Seed], rng: random.Random, index: int = 0) -> Case:
    """One fuzz case: a seed with one of its files mutated (or replaced by ``st.binary``-style noise)."""
    seed = rng.choice(seeds)
    roles = list(seed.files)
    role = rng.choices(roles, [seed.mutate_weights.get(r, 1.0) for r in roles])[0]
    name, data = seed.files[role]
    new, applied = mutate(data, rng)
    files = dict(seed.files)
    files[role] = (name, new)
    extra = dict(seed.extra)
    if seed.call == "rinex":
        extra["allow_truncated_tail"] = rng.random() < 0.3
    if seed.call == "odom_kitti":
        # GPS times, one per data line: usually as many as the mutated file has (so the parser
        # goes past the count check), sometimes the seed's count or non-increasing times
        n = count_data_lines(new) if rng.random() < 0.85 else count_data_lines(data)
        dt = 0.1 if rng.random() < 0.95 else rng.choice((0.0, -0.1, 1e-12))
        extra["times"] = [(2051, 46700.0 + dt * k) for k in range(n)]
    return Case(reader, index, seed, files, role, applied, extra)


def write_case(case: Case, folder: Path) -> dict[str, str]:
    """Write the case's files into ``folder``; returns role -> path."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = {}
    for role, (name, data) in case.files.items():
        p = folder / name
        p.write_bytes(data)
        paths[role] = str(p)
    return paths


def run_one(worker: Worker, case: Case, tmp: Path) -> tuple[str, str, str, dict[str, str]]:
    """(status, summary, traceback, role -> path) of ``case`` written under ``tmp`` and run."""
    paths = write_case(case, tmp / f"{case.reader}_{case.index}")
    status, summary, tb = worker.run(case.seed.call, paths, case.extra)
    return status, summary, tb, paths


def save_crash(case: Case, status: str, summary: str, tb: str, out_dir: Path) -> Path:
    """Save the case's files plus a README (reader, seed, mutations, traceback) under ``out_dir``."""
    folder = out_dir / f"{case.reader}_case{case.index:05d}_{status}"
    if folder.exists():
        shutil.rmtree(folder)
    write_case(case, folder)
    extra = {k: v for k, v in case.extra.items() if k != "times"}
    if "times" in case.extra:
        extra["times"] = f"{len(case.extra['times'])} GpsTime, first {case.extra['times'][:2]}"
    (folder / "README.txt").write_text(
        f"reader call: {case.seed.call}\nseed: {case.seed.label}\nmutated file: {case.files[case.mutated_role][0]}\n"
        f"mutations: {case.mutations}\nextra: {extra}\nstatus: {status}\nsummary: {summary}\n\n{tb}\n"
    )
    return folder


def signature(summary: str, tb: str) -> str:
    """A crash signature: exception type + innermost project frame (or the summary head)."""
    frames = re.findall(r'File "([^"]+)", line (\d+), in (\S+)', tb)
    proj = [f for f in frames if "urbannav_gtsam" in f[0] or "factors" in f[0]]
    where = f" @ {Path(proj[-1][0]).name}:{proj[-1][1]} {proj[-1][2]}" if proj else ""
    if where:
        return summary.split(":")[0] + where
    # insane results: the kind of problem, without the numbers / arrays / times
    text = re.sub(r"\[[^\]]*\]?|GpsTime\([^)]*\)|\(first bad row.*?\)", "", summary.split(";")[0])
    return re.sub(r"\s+", " ", re.sub(r"[-+]?\d[\d.e+-]*", "#", text)).strip()[:120]


@dataclass
class Stats:
    """Counts of one reader's campaign; findings are failure signatures with an example each."""

    reader: str
    cases: int = 0
    ok: int = 0
    documented: int = 0
    crashes: int = 0
    bad: int = 0
    hangs: int = 0
    seconds: float = 0.0
    findings: Counter = field(default_factory=Counter)
    examples: dict[str, Path] = field(default_factory=dict)
    messages: dict[str, str] = field(default_factory=dict)


def fuzz_reader(
    reader: str,
    cases: int,
    seed: int,
    worker: Worker,
    out_dir: Path,
    tmp: Path,
    data_dir: Path | None = None,
    max_saved_per_sig: int = 3,
    time_budget_s: float | None = None,
    progress: bool = False,
) -> Stats | None:
    """Fuzz ``reader`` with ``cases`` cases (fewer if ``time_budget_s`` runs out) in ``worker``.

    Case files go under ``tmp`` and are deleted after the run; failing ones are saved under
    ``out_dir`` (``max_saved_per_sig`` per signature). ``data_dir`` is the shared real-data folder
    (None: synthetic seeds only). None when the reader has no seeds (RINEX without real data).
    """
    seeds = seeds_for(reader, data_dir)
    if not seeds:
        return None
    st = Stats(reader)
    t0 = time.perf_counter()
    saved: Counter = Counter()
    for i in range(cases):
        if time_budget_s is not None and time.perf_counter() - t0 > time_budget_s:
            break
        case = make_case(reader, seeds, random.Random(f"{seed}:{reader}:{i}"), i)
        status, summary, tb, paths = run_one(worker, case, tmp)
        for p in paths.values():
            Path(p).unlink(missing_ok=True)
        st.cases += 1
        if status == "ok":
            st.ok += 1
        elif status == "documented":
            st.documented += 1
        else:
            if status == "hang":
                st.hangs += 1
            elif status == "bad":
                st.bad += 1
            else:
                st.crashes += 1
            sig = f"[{status}] " + signature(summary, tb)
            st.findings[sig] += 1
            if saved[sig] < max_saved_per_sig:
                saved[sig] += 1
                folder = save_crash(case, status, summary, tb, out_dir)
                st.examples.setdefault(sig, folder)
                st.messages.setdefault(sig, summary)
        if progress and (i + 1) % 1000 == 0:
            print(
                f"  {reader}: {i + 1} cases, {time.perf_counter() - t0:.0f} s",
                file=sys.stderr,
                flush=True,
            )
    st.seconds = time.perf_counter() - t0
    return st

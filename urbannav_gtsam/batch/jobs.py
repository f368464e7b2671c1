"""A spec expanded into jobs: one per (dataset, seed, config), with a stable id and a resume key.

Folder layout under the batch's ``--out DIR``::

    DIR/datasets/<dataset key>/    a simulated dataset, made once, shared by its jobs
    DIR/jobs/<job id>/             the replay's usual outputs + job.json (the batch's record)

A job's id is readable and stable (``<dataset>-s<seed>__<config>__<8 hex>``, the hex a hash of
the spec entry and the config's name). Its resume key is the spec entry (for a simulated dataset
every simulate option, seed included), the hash of the resolved config and the code version
(:func:`code_version`); a job whose ``job.json`` holds the same key and whose replay is complete
(:func:`replay_status`) is not run again.
"""

from __future__ import annotations

import hashlib
import json
import re
import subprocess
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import Any

from .spec import LoadedSpec

JOB_FILE = "job.json"


def _hash(obj: Any, n: int = 16) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:n]


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", text).strip("-.") or "x"


@dataclass(frozen=True)
class DatasetSource:
    """Where a job's data comes from. ``entry``: the spec entry with resolved paths (and, when
    simulated, the seed and the full SimConfig); ``folder``: the dataset folder (for a simulated
    one DIR/datasets/<key>, made by the batch)."""

    label: str
    seed: int | None
    entry: dict
    folder: Path
    truth: Path | None = None
    simulate: dict | None = None  # city, path, nav, config (SimConfig dump) when simulated

    @property
    def key(self) -> str:
        return _hash(self.entry)


@dataclass
class Job:
    id: str
    dataset: DatasetSource
    config_name: str  # as written in the spec
    config: dict  # the resolved RunConfig (model_dump, JSON mode)
    key: dict = field(default_factory=dict)  # the resume key

    def dir(self, out: Path) -> Path:
        return Path(out) / "jobs" / self.id


def config_hash(config: dict) -> str:
    return _hash(config, 64)


def _simulated_sources(spec: LoadedSpec, i: int, entry, out: Path) -> list[DatasetSource]:
    from ..sim.scenario import (
        SIM_VERSION,  # the simulator's output version is part of the dataset's identity
    )

    sim = entry.simulate
    city = sim.city if sim.city == "procedural" else str(spec.resolve(sim.city).resolve())
    path = str(spec.resolve(sim.path).resolve()) if sim.path else None
    nav = [str(spec.resolve(n).resolve()) for n in sim.nav] if sim.nav else None
    label = entry.name or (city if city == "procedural" else Path(city).stem)
    out_sources = []
    for seed in sim.seeds:
        cfg = sim.sim_config(seed).model_dump(mode="json")
        desc = {
            "simulate": {"city": city, "path": path, "nav": nav, "config": cfg},
            "sim_version": SIM_VERSION,
        }
        folder = Path(out) / "datasets" / f"{_slug(label)}-s{seed}-{_hash(desc, 10)}"
        out_sources.append(DatasetSource(label, seed, desc, folder, simulate=desc["simulate"]))
    return out_sources


def expand(spec: LoadedSpec, out: Path, version: dict | None = None) -> list[Job]:
    """Every (dataset, seed, config) of the spec as a job, in spec order (datasets outer)."""
    version = version if version is not None else code_version()
    sources: list[DatasetSource] = []
    for i, entry in enumerate(spec.spec.datasets):
        if entry.simulate is not None:
            sources += _simulated_sources(spec, i, entry, out)
        else:
            p = spec.resolve(entry.path)
            truth = spec.resolve(entry.truth)
            desc = {"path": str(p.resolve()), "truth": str(truth.resolve()) if truth else None}
            sources.append(DatasetSource(entry.name or p.name, None, desc, p, truth=truth))
    jobs: list[Job] = []
    for src in sources:
        for name, cfg in spec.configs.items():
            cdump = cfg.model_dump(mode="json")
            seed = f"-s{src.seed}" if src.seed is not None else ""
            jid = (
                f"{_slug(src.label)}{seed}__{_slug(Path(name).stem)}__{_hash([src.entry, name], 8)}"
            )
            key = {
                "entry": src.entry,
                "config": name,
                "config_hash": config_hash(cdump),
                "code": version,
            }
            jobs.append(Job(jid, src, name, cdump, key))
    return jobs


@cache
def code_version() -> dict:
    """Package version, git commit and a hash of the uncommitted changes to the code (package,
    factors, configs, pyproject; tracked diffs and untracked files), or None where not a checkout."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        pkg = version("urbannav-gtsam")
    except PackageNotFoundError:
        pkg = None
    root = Path(__file__).resolve().parents[2]
    commit = dirty = None
    if (root / ".git").exists():
        paths = ["urbannav_gtsam", "factors", "configs", "pyproject.toml"]

        def git(*args: str) -> bytes:
            return subprocess.run(
                ["git", "-C", str(root), *args], capture_output=True, check=True, timeout=30
            ).stdout

        try:
            commit = git("rev-parse", "HEAD").decode().strip()
            h = hashlib.sha256(git("diff", "HEAD", "--binary", "--", *paths))
            for name in sorted(
                git("ls-files", "--others", "--exclude-standard", "--", *paths)
                .decode()
                .splitlines()
            ):
                h.update(name.encode())
                h.update((root / name).read_bytes())
            dirty = h.hexdigest()[:16]
        except (OSError, subprocess.SubprocessError):
            commit = dirty = None
    return {"package": pkg, "commit": commit, "uncommitted": dirty}


def read_job_record(job_dir: Path) -> dict | None:
    try:
        return json.loads((Path(job_dir) / JOB_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def replay_status(job_dir: Path) -> str:
    """The replay's own status from its ``run.json``: "complete" | "running" | "interrupted" |
    "failed" (and "missing" without a run.json)."""
    job_dir = Path(job_dir)
    try:
        run = json.loads((job_dir / "run.json").read_text(encoding="utf-8"))
    except FileNotFoundError:
        return "missing"
    except (OSError, ValueError):
        return "failed"
    status = run.get("status") if isinstance(run, dict) else None
    if isinstance(status, str):
        return status
    # Fallback for runs written before run.json had a status: write_outputs writes run.json
    # last, after the trajectory and (with truth) metrics.json, so those beside it mean complete.
    return (
        "complete"
        if (job_dir / "metrics.json").is_file() or (job_dir / "trajectory.csv").is_file()
        else "failed"
    )


def is_done(job: Job, out: Path) -> bool:
    """A finished job of the same key: skip it on resume."""
    rec = read_job_record(job.dir(out))
    return (
        rec is not None
        and rec.get("status") == "ok"
        and rec.get("key") == json.loads(json.dumps(job.key, default=str))
        and replay_status(job.dir(out)) == "complete"
    )

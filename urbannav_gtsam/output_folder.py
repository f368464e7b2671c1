"""Claiming an output folder: never delete or overwrite what the project did not write.

``simulate`` and ``replay`` write into a folder (``--out``). A folder they wrote holds a marker
file, :data:`MARKER_NAME` (JSON: the commands that wrote there and the extra files each recorded).
:func:`claim_output_folder` decides before anything is written:

* a missing or empty folder is created and marked;
* a folder marked by the same command is reused: that command's previous outputs (the names in
  :data:`OWN_FILES` and the files its marker entry lists) are removed first, so no stale
  ``metrics.json`` sits beside new partial files; anything else in it is left alone;
* any other non-empty folder (a dataset, another tool's results, an unmarked folder) is refused
  with :class:`OutputFolderError` unless ``force``; with ``force`` only files of the command's
  own names are removed, everything else stays;
* ``--out`` naming an existing file, or a folder that cannot be created or written, is an
  :class:`OutputFolderError` too.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from pathlib import Path

from .errors import UrbanNavError

MARKER_NAME = ".urbannav-output"

#: Files (glob patterns relative to the folder) each command writes; nothing else is ever removed.
OWN_FILES: dict[str, tuple[str, ...]] = {
    "replay": (
        "trajectory.csv",
        "trajectory_online.csv",
        "trajectory_lag*s.csv",
        "trajectory_tum.txt",
        "trajectory_kitti.txt",
        "trajectory.kml",
        "trajectory.geojson",
        "satellites.csv",
        "loop_closures.csv",
        "pointcloud_map.ply",
        "pointcloud_map.las",
        "buildings_updated.geojson",
        "metrics.json",
        "run.json",
        "replay.log",
        ".*.tmp",
    ),
    "simulate": (
        "scenario.json",
        "gnss/sim.obs",
        "gnss/sim.nav",
        "groundtruth/truth_llh.csv",
        "groundtruth/truth_tum.txt",
        "groundtruth/satellites.csv",
        "compass/heading.csv",
        "barometer/pressure.csv",
        "buildings/city.geojson",
        "lidar/sensor.json",
        "lidar/scans_*.npz",
        "run.json",
        ".*.tmp",
        "*/.*.tmp",
    ),
}


class OutputFolderError(UrbanNavError):
    """An ``--out`` folder that cannot be used without destroying files the project did not write."""


def read_marker(folder: Path) -> dict | None:
    """The marker of ``folder`` (``{"commands": {name: {"files": [...]}}}``), or None if absent or unreadable."""
    try:
        doc = json.loads((Path(folder) / MARKER_NAME).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(doc, dict) or not isinstance(doc.get("commands"), dict):
        return None
    return doc


def _write_marker(folder: Path, doc: dict) -> None:
    from .atomic import atomic_write_text

    atomic_write_text(Path(folder) / MARKER_NAME, json.dumps(doc, indent=1, sort_keys=True) + "\n")


def _own_paths(folder: Path, command: str, recorded: Iterable[str]) -> list[Path]:
    """Existing files of ``command`` in ``folder``: its own names plus the recorded relative paths
    (ignored when they would leave the folder)."""
    found: list[Path] = []
    for pattern in OWN_FILES[command]:
        found.extend(p for p in folder.glob(pattern) if p.is_file() or p.is_symlink())
    root = folder.resolve()
    for rel in recorded:
        p = folder / str(rel)
        if (p.is_file() or p.is_symlink()) and root in p.resolve().parents:
            found.append(p)
    return sorted(set(found))


def remove_own_files(folder: Path, command: str) -> list[Path]:
    """Remove ``command``'s previous outputs from ``folder`` (see the module docstring); returns them."""
    marker = read_marker(folder) or {"commands": {}}
    recorded = (marker["commands"].get(command) or {}).get("files", [])
    removed = _own_paths(Path(folder), command, recorded if isinstance(recorded, list) else [])
    for p in removed:
        p.unlink()
    return removed


def claim_output_folder(folder: Path, command: str, force: bool = False) -> list[Path]:
    """Make ``folder`` ready for ``command`` (module docstring): create it or check that it is
    this command's previous output (else refuse unless ``force``), remove the command's own old
    files and mark it. Returns the removed files. Raises :class:`OutputFolderError`."""
    if command not in OWN_FILES:
        raise ValueError(f"unknown command {command!r}")
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise OutputFolderError(
            "--out names an existing file, not a folder: give a new or empty folder", path=folder
        )
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputFolderError(
            f"cannot create the output folder ({exc.strerror or exc})", path=folder
        ) from exc
    if not os.access(folder, os.W_OK | os.X_OK):
        raise OutputFolderError(
            "the output folder is not writable: give a folder you can write to", path=folder
        )
    marker = read_marker(folder)
    entries = sorted(p.name for p in folder.iterdir() if p.name != MARKER_NAME)
    ours = marker is not None and command in marker["commands"]
    if entries and not ours and not force:
        what = (
            f"the output of `urbannav {', '.join(sorted(marker['commands']))}`"
            if marker is not None
            else "files urbannav did not write"
        )
        shown = ", ".join(entries[:5]) + (", ..." if len(entries) > 5 else "")
        raise OutputFolderError(
            f"not empty and holds {what} ({shown}); nothing was changed. Choose a new or empty --out, or pass "
            f"--force to write there anyway (only files of `{command}`'s own names are replaced)",
            path=folder,
        )
    removed = remove_own_files(folder, command) if entries else []
    doc = marker or {"commands": {}}
    doc["commands"][command] = {"files": []}
    try:
        _write_marker(folder, doc)
    except OSError as exc:
        raise OutputFolderError(
            f"cannot write in the output folder ({exc.strerror or exc})", path=folder
        ) from exc
    return removed


def record_files(folder: Path, command: str, files: Iterable[Path | str]) -> None:
    """Add files (paths inside ``folder``) that ``command`` wrote beyond its own names to the
    marker, so the next run of the command removes them too (e.g. a copied building file)."""
    folder = Path(folder)
    doc = read_marker(folder) or {"commands": {}}
    entry = doc["commands"].setdefault(command, {"files": []})
    rel = {
        os.path.relpath(Path(f).resolve(), folder.resolve()) if Path(f).is_absolute() else str(f)
        for f in files
    }
    entry["files"] = sorted(set(entry.get("files", [])) | rel)
    _write_marker(folder, doc)

"""Plain folder of RINEX observation + navigation files, with an optional truth file.

Recognised files (case-insensitive suffixes; compressed ``.crx``/``.gz`` are not supported):

* observation: ``*.obs``, ``*.YYo``, and ``*.rnx`` whose header type (column 21 of the first
  line) is ``O`` (RINEX 3 long names like ``*_MO.rnx``);
* navigation: ``*.nav``, ``*.YYn``/``g``/``l``/``b``/``p`` (GPS, GLONASS, Galileo, BeiDou, mixed),
  and ``*.rnx`` whose header type is ``N`` (``*_MN.rnx``, ``*_GN.rnx``), ``G`` or ``H``.

The RINEX reader is :func:`urbannav_gtsam.gnss.rinex.read_rinex`, imported lazily when the dataset
is opened. ``origin_ecef_m`` is the first truth point, else the obs header's
``APPROX POSITION XYZ`` (ECEF [m]) when it is non-zero, else None (the pipeline sets it).
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from urbannav_gtsam.datasets.base import Dataset, DatasetError, clip_epochs_to_truth
from urbannav_gtsam.datasets.truth import read_truth
from urbannav_gtsam.records import GnssEpoch, Truth

_OBS_SHORT = re.compile(r"\.\d\d[oO]$")
_NAV_SHORT = re.compile(r"\.\d\d[nNgGlLbBpP]$")
_NAV_TYPES = {"N", "G", "H"}


def rinex_type(path: Path) -> str:
    """The RINEX file-type letter of the first header line (column 21; '' if unreadable)."""
    try:
        with open(path, encoding="ascii", errors="replace") as fh:
            first = fh.readline(200)  # bounded: a huge file without newlines is not read whole
    except OSError:
        return ""
    return first[20:21].upper() if "RINEX VERSION" in first.upper() else ""


def is_obs_file(path: Path) -> bool:
    """True for a RINEX observation file by name (``.obs``, ``.YYo``, ``.rnx`` of type O)."""
    path = Path(path)
    if not path.is_file():
        return False
    suffix = path.suffix.lower()
    if suffix == ".obs" or _OBS_SHORT.search(path.name):
        return True
    return suffix == ".rnx" and rinex_type(path) == "O"


def is_nav_file(path: Path) -> bool:
    """True for a RINEX navigation file by name (``.nav``, ``.YYn`` etc., ``.rnx`` of type N/G/H)."""
    path = Path(path)
    if not path.is_file():
        return False
    suffix = path.suffix.lower()
    if suffix == ".nav" or _NAV_SHORT.search(path.name):
        return True
    return suffix == ".rnx" and rinex_type(path) in _NAV_TYPES


def find_rinex_files(folder: Path) -> tuple[list[Path], list[Path]]:
    """(observation files, navigation files) directly inside ``folder``, sorted by name."""
    files = sorted(p for p in Path(folder).iterdir() if p.is_file())
    return [p for p in files if is_obs_file(p)], [p for p in files if is_nav_file(p)]


def read_approx_position(obs_path: Path) -> np.ndarray | None:
    """ECEF [m] of the obs header's ``APPROX POSITION XYZ``, or None if absent or zero."""
    try:
        with open(obs_path, encoding="ascii", errors="replace") as fh:
            for line in iter(lambda: fh.readline(4096), ""):  # bounded lines; the header only
                label = line[60:].strip().upper()
                if label == "APPROX POSITION XYZ":
                    try:
                        xyz = np.array([float(line[i : i + 14]) for i in (0, 14, 28)])
                    except ValueError:
                        return None
                    return xyz if np.linalg.norm(xyz) > 6.0e6 else None
                if label == "END OF HEADER":
                    break
    except OSError:
        return None
    return None


def load_rinex_epochs(
    obs_paths: Sequence[Path], nav_paths: Sequence[Path], systems: Sequence[str], where: Path
) -> tuple[list[GnssEpoch], np.ndarray | None]:
    """Read epochs and Klobuchar parameters with the project's RINEX reader (lazy import).

    All-zero iono parameters are returned as None (the front-end then uses RTKLIB's default set).
    Reader errors become :class:`DatasetError` naming ``where``.
    """
    try:
        from urbannav_gtsam.gnss.rinex import RinexError, read_rinex
    except ImportError as exc:  # pragma: no cover - depends on the gnss package being present
        raise DatasetError(
            f"{where}: the RINEX reader urbannav_gtsam.gnss.rinex is unavailable ({exc})"
        ) from exc
    try:
        data = read_rinex(list(obs_paths), list(nav_paths), list(systems))
    except RinexError as exc:
        raise DatasetError(f"{where}: cannot read RINEX files ({exc})") from exc
    iono = getattr(data, "iono_params", None)
    if iono is not None:
        iono = np.asarray(iono, float).reshape(-1)
        if iono.size == 0 or not np.any(iono):
            iono = None
    epochs = sorted(data.epochs, key=lambda e: e.time)
    return epochs, iono


def require_rinex_files(folder: Path) -> tuple[list[Path], list[Path]]:
    """The obs and nav files of ``folder``; a :class:`DatasetError` naming it if either is missing."""
    obs, nav = find_rinex_files(folder)
    if not obs:
        raise DatasetError(f"{folder}: no RINEX observation files (*.obs, *.rnx, *.YYo)")
    if not nav:
        raise DatasetError(
            f"{folder}: no RINEX navigation files (*.nav, *.YYn, *.YYg, *.YYl, *.YYb, *.YYp, *_MN.rnx)"
        )
    return obs, nav


def load_gnss(
    dataset: Dataset,
    obs: list[Path],
    nav: list[Path],
    systems: Sequence[str],
    where: Path,
    clip_to_truth: bool,
    truth_margin_s: float,
) -> None:
    """Fill a dataset's GNSS epochs (clipped to its truth window if asked), iono and origin."""
    dataset.obs_paths, dataset.nav_paths = obs, nav
    dataset.systems = tuple(systems)
    epochs, dataset.iono_params = load_rinex_epochs(obs, nav, dataset.systems, where)
    dataset.gnss_epochs = (
        clip_epochs_to_truth(epochs, dataset.truth, truth_margin_s) if clip_to_truth else epochs
    )
    if epochs and not dataset.gnss_epochs:
        t0, t1 = min(dataset.truth.times), max(dataset.truth.times)
        weeks = {t0.week, t1.week} - {epochs[0].time.week, epochs[-1].time.week}
        other = (
            f" (another GPS week: truth week {t0.week}, observations week {epochs[0].time.week})"
            if weeks
            else ""
        )
        raise DatasetError(
            f"{dataset.truth.source or 'the truth'}: covers {t0} .. {t1} and the observations in {where} "
            f"{epochs[0].time} .. {epochs[-1].time}: no overlap{other}; give the truth of this "
            "recording (--truth) or set dataset.clip_to_truth: false"
        )
    dataset.origin_ecef_m = read_approx_position(obs[0])
    dataset._origin_from_truth()


class RinexFolderDataset(Dataset):
    """A folder (or one obs file and its folder) of RINEX obs + nav files, optional truth.

    ``path``: the folder, or a single observation file (nav files are then taken from its folder).
    ``truth``: optional truth file (see :func:`~urbannav_gtsam.datasets.truth.read_truth`;
    ``truth_options`` are passed to it, e.g. ``origin_ecef_m`` for TUM truth).
    ``clip_to_truth`` keeps epochs within [first truth - truth_margin_s, last truth + margin] [s].
    """

    def __init__(
        self,
        path: Path,
        *,
        truth: Path | None = None,
        systems: Sequence[str] = ("G", "C", "E", "R"),
        clip_to_truth: bool = True,
        truth_margin_s: float = 5.0,
        truth_options: Mapping[str, Any] | None = None,
    ) -> None:
        super().__init__()
        path = Path(path)
        if not path.exists():
            raise DatasetError(
                f"{path}: does not exist (expected a folder of RINEX obs + nav files)"
            )
        if path.is_file():
            if not is_obs_file(path):
                raise DatasetError(f"{path}: not a RINEX observation file (*.obs, *.rnx, *.YYo)")
            folder, obs = path.parent, [path]
            nav = require_rinex_files(folder)[
                1
            ]  # the folder holds this obs file, so only nav can be missing
        else:
            folder = path
            obs, nav = require_rinex_files(folder)
        self.name = path.stem if path.is_file() else path.name
        self.path = path
        self.truth = _load_truth(truth, truth_options)
        load_gnss(self, obs, nav, systems, folder, clip_to_truth, truth_margin_s)


def _load_truth(truth: Path | None, options: Mapping[str, Any] | None) -> Truth | None:
    """Read the optional truth file (TUM truth needs ``origin_ecef_m`` in ``options``)."""
    if truth is None:
        return None
    truth = Path(truth)
    if not truth.is_file():
        raise DatasetError(f"{truth}: truth file does not exist")
    kw = dict(options or {})
    try:
        return read_truth(truth, **kw)
    except TypeError as exc:
        raise DatasetError(f"{truth}: bad truth options {sorted(kw)} ({exc})") from exc

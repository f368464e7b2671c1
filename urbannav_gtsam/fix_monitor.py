"""The fix monitor: each GNSS epoch's single-point fix, whether it is clean, and divergence.

A clean fix (``divergence``: at least ``min_satellites``, residual RMS below ``max_fix_rms_m``) is
independent of the estimator. The monitor keeps this epoch's and the previous epoch's (the
odometry gate compares LiDAR steps with their motion), hands it to whoever learns from clean
fixes (the online heading alignment), hands every single-point fix, clean or not, with its epoch
to whoever learns from the epoch's Doppler at it (the alignment's direction of travel), and counts how many epochs in a row it disagreed with
the estimator's prediction (``diverged``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from .config import DivergenceCheck
from .gnss.frontend import GnssFrontEnd
from .gnss.wls import first_fix
from .records import GnssEpoch, GpsTime


@dataclass
class CleanFix:
    """A clean single-point fix: time, ECEF position [m], satellites used, residual RMS [m]."""

    time: GpsTime
    pos_ecef_m: np.ndarray
    n_sats: int
    rms_m: float
    covariance: np.ndarray


class FixMonitor:
    """See the module docstring. ``on_clean_fix(fix)`` is called with every clean fix, then
    ``on_fix(epoch, fix)`` with every single-point fix (``gnss.wls`` fix, clean or not)."""

    def __init__(
        self,
        cfg: DivergenceCheck,
        frontend: GnssFrontEnd,
        on_clean_fix: Callable[[CleanFix], None] | None = None,
        on_fix: Callable[[GnssEpoch, Any], None] | None = None,
    ) -> None:
        self.cfg = cfg
        self.frontend = frontend
        self.on_clean_fix = on_clean_fix
        self.on_fix = on_fix
        self.last: CleanFix | None = None  # this epoch's clean fix
        self.previous: CleanFix | None = None  # the previous observed epoch's
        self.spp: tuple[GpsTime, np.ndarray] | None = None  # this epoch's fix, clean or not
        self._run = 0  # consecutive epochs a clean fix disagreed with the prediction

    def observe(self, epoch: GnssEpoch) -> CleanFix | None:
        """This epoch's fix if it is clean, else None; remembered with the previous one."""
        dc = self.cfg
        self.previous, fix, rms, f = self.last, None, np.inf, None
        if len(epoch) >= dc.min_satellites:
            f = first_fix(epoch, self.frontend)
            self.spp = (epoch.time, f.pos_ecef_m) if f is not None else None
            rms = float(np.sqrt(np.mean(np.square(f.residuals_m)))) if f is not None else np.inf
            if f is not None and f.n_sats >= dc.min_satellites and rms < dc.max_fix_rms_m:
                fix = f
        self.last = (
            CleanFix(epoch.time, fix.pos_ecef_m, int(fix.n_sats), rms, np.asarray(fix.covariance))
            if fix is not None
            else None
        )
        if self.last is not None and self.on_clean_fix is not None:
            self.on_clean_fix(self.last)
        if f is not None and self.on_fix is not None:
            self.on_fix(epoch, f)
        return self.last

    def diverged(self, predicted_ecef_m: np.ndarray) -> bool:
        """True once this epoch's clean fix (after ``observe``) and those of the epochs before it
        were farther than ``divergence.distance_m`` from the prediction for ``divergence.epochs``
        epochs in a row; then the count starts again."""
        dc, fix = self.cfg, self.last
        if not dc.enabled or fix is None:
            self._run = 0
            return False
        far = float(np.linalg.norm(fix.pos_ecef_m - predicted_ecef_m)) > dc.distance_m
        self._run = self._run + 1 if far else 0
        if self._run >= dc.epochs:
            self._run = 0
            return True
        return False

    def pair(self, t0: GpsTime, t1: GpsTime) -> tuple[CleanFix, CleanFix] | None:
        """The clean fixes at ``t0`` (previous epoch) and ``t1`` (this one), or None."""
        prev, cur = self.previous, self.last
        if prev is None or cur is None or abs(cur.time - t1) > 1e-3 or abs(prev.time - t0) > 1e-3:
            return None
        return prev, cur

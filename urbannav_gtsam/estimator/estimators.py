"""The ``Estimator`` protocol the navigator steps, and its three implementations.

Each epoch the navigator hands an estimator corrected pseudoranges: ``start`` with the epoch's
single-point fix when there is no state yet (the first epoch, a restart), ``add`` after that,
with the LiDAR constraints of the epoch when the estimator takes them. ``make_estimator(cfg)``
builds the one ``cfg.method`` names:

* ``WlsEstimator``: weighted least squares per epoch, no state (every epoch starts anew);
* ``EkfEstimator``: the EKF baseline (constant velocity, pseudoranges and Doppler);
* ``GraphEstimator``: the factor graph (iSAM2, background re-solves, the final smoother), the
  only one that takes LiDAR constraints (odometry, map-match positions, loop closures).
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from ..geodesy import covariance_enu, sigma_enu
from ..gnss.wls import WlsSolution, solve_wls
from ..records import SPEED_OF_LIGHT, Estimate, GpsTime, PseudorangeSet
from .ekf import GnssEkf
from .fgo import FactorGraphEstimator


def clock_without_tag(fix_clock_m: dict[str, float], tag_offset_s: float) -> dict[str, float]:
    """WLS clocks contain the receiver's time-tag offset; the estimators hold the smooth part."""
    return {s: b - SPEED_OF_LIGHT * tag_offset_s for s, b in fix_clock_m.items()}


class Estimator(Protocol):
    """What the navigator needs of an estimator (see the module docstring).

    ``stateless``: every epoch starts anew (WLS); ``takes_lidar``: ``add`` uses LiDAR constraints;
    ``smoother``: the published trajectory is the final solve's (``graph``), not the online one.
    """

    stateless: bool
    takes_lidar: bool
    smoother: bool
    graph: FactorGraphEstimator | None

    def start(
        self, prs: PseudorangeSet, fix: WlsSolution, map_applied: bool, baro=None
    ) -> Estimate:
        """The first epoch, from its single-point ``fix`` (``map_applied``: the building map
        changed ``prs`` after the fix; ``baro``: (pressure altitude [m], sigma [m]) or None,
        used by the factor graph only)."""
        ...

    def add(self, prs: PseudorangeSet, lidar=None, baro=None) -> Estimate:
        """A later epoch (``lidar``: a ``lidar.constraints.LidarRecord`` or None; ``baro`` as
        in ``start``)."""
        ...

    def predicted_position(self, t: GpsTime) -> np.ndarray:
        """ECEF [m] where the state will be at ``t`` (the last one moved on by its velocity)."""
        ...

    def estimate(self) -> Estimate: ...

    def covariance(self) -> np.ndarray:
        """3x3 ECEF position covariance [m^2] of the latest estimate."""
        ...

    def residuals(self) -> tuple[np.ndarray, np.ndarray | None] | None:
        """(pseudorange residuals [m], their systems or None) of the latest epoch, or None."""
        ...


class WlsEstimator:
    """Weighted least squares, each epoch on its own (refitted after the building map)."""

    stateless, takes_lidar, smoother, graph = True, False, False, None

    def __init__(self) -> None:
        self._fix: WlsSolution | None = None
        self._estimate: Estimate | None = None

    def start(
        self, prs: PseudorangeSet, fix: WlsSolution, map_applied: bool, baro=None
    ) -> Estimate:
        refit = solve_wls(prs, x0=fix.pos_ecef_m) if map_applied else None
        fix = refit if refit is not None else fix
        self._fix = fix
        self._estimate = Estimate(
            prs.time,
            fix.pos_ecef_m,
            np.zeros(3),
            sigma_enu(np.asarray(fix.covariance), fix.pos_ecef_m),
            dict(fix.clock_bias_m),
            int(fix.n_sats),
            cov_enu_m2=covariance_enu(np.asarray(fix.covariance)[:3, :3], fix.pos_ecef_m),
        )
        return self._estimate

    def add(self, prs: PseudorangeSet, lidar=None, baro=None) -> Estimate:
        raise RuntimeError("WLS has no state to add an epoch to: every epoch starts anew")

    def predicted_position(self, t: GpsTime) -> np.ndarray:
        return self._estimate.pos_ecef_m

    def estimate(self) -> Estimate:
        return self._estimate

    def covariance(self) -> np.ndarray:
        return np.asarray(self._fix.covariance)[:3, :3]

    def residuals(self):
        return (self._fix.residuals_m, None) if self._fix is not None else None


class EkfEstimator:
    """The EKF baseline (``GnssEkf``)."""

    stateless, takes_lidar, smoother, graph = False, False, False, None

    def __init__(self, cfg) -> None:
        self.ekf = GnssEkf(cfg)
        self._estimate: Estimate | None = None

    def start(
        self, prs: PseudorangeSet, fix: WlsSolution, map_applied: bool, baro=None
    ) -> Estimate:
        clocks = clock_without_tag(fix.clock_bias_m, prs.clock_tag_offset_s)
        self._estimate = self._with_cov(self.ekf.step(prs, fix.pos_ecef_m, clocks))
        return self._estimate

    def add(self, prs: PseudorangeSet, lidar=None, baro=None) -> Estimate:
        self._estimate = self._with_cov(self.ekf.step(prs))
        return self._estimate

    def _with_cov(self, est: Estimate) -> Estimate:
        """The ENU position covariance (for the protection levels' E/N cross term)."""
        est.cov_enu_m2 = covariance_enu(np.asarray(self.ekf.P[:3, :3]), est.pos_ecef_m)
        return est

    def predicted_position(self, t: GpsTime) -> np.ndarray:
        return self.ekf.predicted_position(t)

    def estimate(self) -> Estimate:
        return self._estimate

    def covariance(self) -> np.ndarray:
        return np.asarray(self.ekf.P[:3, :3])

    def residuals(self):
        return None


class GraphEstimator:
    """The factor graph (``FactorGraphEstimator``); takes the LiDAR constraints."""

    stateless, takes_lidar, smoother = False, True, True

    def __init__(self, cfg, car_vertical=None, barometer=None) -> None:
        """``cfg``: ``FgoConfig``; ``car_vertical`` / ``barometer``: the vertical models'
        configs (``vertical``), None when off."""
        self.graph = FactorGraphEstimator(cfg, car_vertical=car_vertical, barometer=barometer)

    def start(
        self, prs: PseudorangeSet, fix: WlsSolution, map_applied: bool, baro=None
    ) -> Estimate:
        clocks = clock_without_tag(fix.clock_bias_m, prs.clock_tag_offset_s)
        return self.graph.add_epoch(
            prs, fix.pos_ecef_m, clocks, np.asarray(fix.covariance), baro=baro
        )

    def add(self, prs: PseudorangeSet, lidar=None, baro=None) -> Estimate:
        if lidar is None:
            return self.graph.add_epoch(prs, baro=baro)
        return self.graph.add_epoch(
            prs,
            odometry=lidar.odometry,
            odometry_heading=lidar.odometry_heading,
            position=lidar.position,
            loops=lidar.loops,
            baro=baro,
            map_teaches=lidar.open_sky,
        )

    def predicted_position(self, t: GpsTime) -> np.ndarray:
        last = self.graph.estimate()
        return last.pos_ecef_m + last.vel_ecef_mps * (t - last.time)

    def estimate(self) -> Estimate:
        return self.graph.estimate()

    def covariance(self) -> np.ndarray:
        return self.graph.covariance()

    def residuals(self):
        return self.graph.residuals_m()


def make_estimator(cfg, platform: str | None = None, barometer: bool = False) -> Estimator:
    """A fresh estimator for ``cfg.method`` ('wls', 'ekf' or 'fgo'; ``cfg``: a ``RunConfig``).
    The factor graph gets the car's vertical model when ``platform`` is 'car' (and
    ``cfg.car_vertical.enabled``), the barometer factor when ``barometer`` (a barometer feeds
    the run)."""
    if cfg.method == "wls":
        return WlsEstimator()
    if cfg.method == "ekf":
        return EkfEstimator(cfg.ekf)
    if cfg.method == "fgo":
        return GraphEstimator(
            cfg.fgo,
            car_vertical=cfg.car_vertical if platform == "car" else None,
            barometer=cfg.barometer if barometer else None,
        )
    raise ValueError(f"unknown method {cfg.method!r} (wls, ekf or fgo)")

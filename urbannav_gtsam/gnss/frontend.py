"""GNSS front-end: turns a raw :class:`GnssEpoch` into a corrected :class:`PseudorangeSet`.

At a given receiver position estimate (ECEF [m]) it computes elevation/azimuth, the broadcast
ionosphere (Klobuchar, scaled to each frequency) and Saastamoinen troposphere, applies the
system filter, elevation mask and C/N0 minimum, subtracts iono + tropo + group delay from the
pseudorange, and assigns per-satellite sigmas. The satellite clock and the Sagnac term are NOT
applied: the pseudorange factor models rho = |sat - rx| + sagnac + c*(dt_rx - dt_sat).
"""

from __future__ import annotations

import logging
from collections import Counter

import numpy as np

from urbannav_gtsam.gnss.config import GnssConfig
from urbannav_gtsam.gnss.corrections import (
    elevation_azimuth,
    klobuchar_delay_m,
    saastamoinen_delay_m,
)
from urbannav_gtsam.gnss.weighting import pseudorange_sigma
from urbannav_gtsam.records import GnssEpoch, PseudorangeSet

logger = logging.getLogger("urbannav_gtsam.gnss")


def clock_tag_offset_s(tow: float, grid_s: float) -> float:
    """Receiver time tag minus the nearest multiple of ``grid_s`` [s] (e.g. 46754.003 -> +0.003)."""
    return float(tow - round(tow / grid_s) * grid_s)


#: Physical bounds of a code pseudorange [m]: MEO/GEO/IGSO ranges (19,000-42,000 km) plus a
#: receiver clock offset of up to about +-30 ms (9,000 km).
PSEUDORANGE_MIN_M = 1.0e7
PSEUDORANGE_MAX_M = 5.2e7


class GnssFrontEnd:
    """Per-epoch measurement preparation for the estimator (and the WLS baseline).

    ``iono_params``: 8 GPS Klobuchar coefficients from the nav files (``RinexData.iono_params``);
    ``None`` (or all zero) uses RTKLIB's default set when ``cfg.iono == "klobuchar"``.
    """

    def __init__(self, cfg: GnssConfig, iono_params: np.ndarray | None) -> None:
        self.cfg = cfg
        self.iono_params = (
            None if iono_params is None else np.asarray(iono_params, float).reshape(8)
        )
        self._elev_mask_rad = float(np.deg2rad(cfg.elevation_mask_deg))
        self.dropped: Counter[str] = (
            Counter()
        )  # reason -> measurements dropped, for the fault report
        self._dropped_seen: set[tuple[int, float, str, str]] = (
            set()
        )  # each measurement counted once

    def corrected(self, epoch: GnssEpoch, rx_ecef_m: np.ndarray) -> GnssEpoch:
        """A copy of ``epoch`` (configured systems only) with elevation, azimuth [rad], iono and
        tropo [m] filled at ``rx_ecef_m`` (ECEF [m]); no satellites are masked here."""
        ep = epoch.select(np.isin(epoch.system, self.cfg.systems))
        rx = np.asarray(rx_ecef_m, float).reshape(3)
        el, az = elevation_azimuth(rx, ep.sat_pos_ecef_m)
        ep.elevation_rad, ep.azimuth_rad = el, az
        if self.cfg.iono == "klobuchar":
            ep.iono_m = klobuchar_delay_m(epoch.time, rx, az, el, self.iono_params, ep.wavelength_m)
        else:
            ep.iono_m = np.zeros(len(ep))
        if self.cfg.tropo == "saastamoinen":
            ep.tropo_m = saastamoinen_delay_m(rx, el)
        else:
            ep.tropo_m = np.zeros(len(ep))
        return ep

    def _count_dropped(self, epoch: GnssEpoch, reason: str, sat_ids: np.ndarray) -> None:
        """Count each dropped measurement once, however often the epoch is corrected (fix passes)."""
        for sid in sat_ids:
            key = (epoch.time.week, round(epoch.time.tow, 6), str(sid), reason)
            if key not in self._dropped_seen:
                self._dropped_seen.add(key)
                self.dropped[reason] += 1

    def reset_counts(self) -> None:
        """Forget the drop counts (a new pass over the data)."""
        self.dropped.clear()
        self._dropped_seen.clear()

    def measurements(
        self, epoch: GnssEpoch, rx_ecef_m: np.ndarray, min_satellites: int | None = None
    ) -> PseudorangeSet | None:
        """Corrected pseudoranges [m] and sigmas [m] for one epoch at the estimate ``rx_ecef_m``.

        Returns None (info log with the epoch time and the reason) if fewer than
        ``min_satellites`` (default ``cfg.min_satellites``) satellites survive the filters.
        Pseudoranges that are NaN or outside physical bounds are dropped with a warning.
        """
        cfg = self.cfg
        need = cfg.min_satellites if min_satellites is None else min_satellites
        ep = self.corrected(epoch, rx_ecef_m)
        valid = np.isfinite(ep.pseudorange_m) & np.all(np.isfinite(ep.sat_pos_ecef_m), axis=1)
        valid &= np.isfinite(ep.sat_clock_s)
        for sid in ep.sat_id[~valid]:
            logger.debug("%s %s: NaN pseudorange or satellite state, dropped", epoch.time, sid)
        with np.errstate(invalid="ignore"):
            absurd = valid & (
                (ep.pseudorange_m < PSEUDORANGE_MIN_M) | (ep.pseudorange_m > PSEUDORANGE_MAX_M)
            )
        for sid, pr in zip(ep.sat_id[absurd], ep.pseudorange_m[absurd]):
            logger.warning(
                "GNSS epoch %d/%.3f %s: pseudorange %.6g m outside [%.0e, %.0e] m, dropped",
                epoch.time.week,
                epoch.time.tow,
                sid,
                pr,
                PSEUDORANGE_MIN_M,
                PSEUDORANGE_MAX_M,
            )
        valid &= ~absurd
        nan = ~np.isfinite(ep.pseudorange_m) | ~np.isfinite(ep.sat_clock_s)
        self._count_dropped(epoch, "absurd_pseudorange", ep.sat_id[absurd])
        self._count_dropped(epoch, "nan_measurement", ep.sat_id[nan])
        keep = valid & (ep.elevation_rad >= self._elev_mask_rad)
        cn0_ok = np.isnan(ep.cn0_dbhz) | (ep.cn0_dbhz >= cfg.min_cn0_dbhz)
        keep &= cn0_ok
        n_sys = int(np.isin(epoch.system, cfg.systems).sum())
        if keep.sum() < need:
            logger.info(
                "GNSS epoch %d/%.3f skipped: %d satellites after masks (of %d in %s), need %d",
                epoch.time.week,
                epoch.time.tow,
                int(keep.sum()),
                n_sys,
                ",".join(cfg.systems),
                need,
            )
            return None
        ep = ep.select(keep)
        pr = ep.pseudorange_m - ep.iono_m - ep.tropo_m - ep.group_delay_m
        sigma = pseudorange_sigma(ep.elevation_rad, ep.cn0_dbhz, cfg)
        doppler = ep.doppler_hz.astype(float) if cfg.use_doppler else np.full(len(ep), np.nan)
        dop_sigma = np.where(np.isfinite(doppler), cfg.doppler_sigma_mps, np.nan)
        return PseudorangeSet(
            time=ep.time,
            system=ep.system,
            sat_id=ep.sat_id,
            pseudorange_m=pr,
            sigma_m=sigma,
            sat_pos_ecef_m=ep.sat_pos_ecef_m,
            sat_vel_ecef_mps=ep.sat_vel_ecef_mps,
            sat_clock_s=ep.sat_clock_s,
            sat_clock_drift_sps=ep.sat_clock_drift_sps,
            doppler_hz=doppler,
            wavelength_m=ep.wavelength_m,
            doppler_sigma_mps=dop_sigma,
            elevation_rad=ep.elevation_rad,
            cn0_dbhz=ep.cn0_dbhz,
            clock_tag_offset_s=clock_tag_offset_s(ep.time.tow, cfg.clock_tag_grid_s),
        )

"""GNSS use of the building map: LOS/NLOS per satellite, exclusion or de-weighting, multipath.

A front-end stage between the GNSS front-end and the estimator. At the current estimate (the
one loop back) it casts a ray from the receiver towards each satellite through the building
map, at the estimate and at a few points within its 1-sigma horizontal uncertainty:

* blocked at none of the points: LOS; at all of them (or at least ``nlos_fraction``): NLOS;
  in between: EDGE (the satellite grazes a roof or wall within the estimate's uncertainty).
* Outside the map's coverage (no mapped building within ``coverage_radius_m``) a satellite is
  UNKNOWN and left alone: the map must not hurt where it is silent.

Policies (config), applied on epochs where at least ``min_nlos_share`` of the classified
satellites is NLOS (robust kernels cope with a minority of outliers, not a majority): ``exclude`` drops NLOS satellites (unless that would leave too few to
solve the epoch, in which case they are de-weighted instead); ``deweight`` multiplies their
sigma by ``nlos_sigma_scale``; ``none`` only labels them (a robust kernel decides). EDGE
satellites get their sigma scaled by 1 + (scale - 1) * blocked share. LOS satellites are
de-weighted for multipath by sqrt(1 + multipath_gain * blocked sky fraction) at the receiver.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from ..records import PseudorangeSet

log = logging.getLogger("urbannav_gtsam.gnss")

LOS, NLOS, EDGE, UNKNOWN = "LOS", "NLOS", "EDGE", "UNKNOWN"


class NlosConfig(BaseModel):
    """Building-map NLOS handling (off unless ``enabled``)."""

    model_config = ConfigDict(extra="forbid")
    enabled: bool = False
    buildings: str | None = Field(
        None, description="building file; None: the dataset's own (e.g. buildings/*.kml)"
    )
    height_offset_m: float | None = Field(
        None,
        description="added to the file's absolute heights to get WGS84 ellipsoidal heights [m]; None: the "
        "dataset's datum relation (UrbanNav HK: the EGM2008 geoid undulation at TST, cited in "
        "datasets/urbannav.py), else 0",
    )
    crop_radius_m: float = Field(
        1500.0, gt=0, description="load buildings within this distance of the origin [m]"
    )
    coverage_radius_m: float = Field(
        60.0,
        gt=0,
        description="a receiver farther than this from every mapped building is outside coverage [m]",
    )
    policy: Literal["exclude", "deweight", "none"] = "exclude"
    nlos_sigma_scale: float = Field(
        5.0, ge=1, description="sigma multiplier for NLOS (deweight) and the EDGE ramp"
    )
    nlos_fraction: float = Field(
        0.5, gt=0, le=1, description="share of sample points blocked to call a satellite NLOS"
    )
    sample_sigma: float = Field(
        1.0, ge=0, description="sample points at +-this many 1-sigma in E and N (0: estimate only)"
    )
    max_sample_offset_m: float = Field(10.0, ge=0, description="cap of the sample offsets [m]")
    multipath_gain: float = Field(
        1.0, ge=0, description="LOS variance x (1 + gain * blocked sky fraction)"
    )
    min_satellites: int = Field(
        5, ge=4, description="exclusion never leaves fewer satellites than this"
    )
    smoothed_passes: int = Field(
        0,
        ge=0,
        le=3,
        description="replays after the first, the map looking from the previous smoothed trajectory "
        "(offline refinement; the online estimate is the first pass's)",
    )
    min_nlos_share: float = Field(
        0.0,
        ge=0,
        le=1,
        description="act only on epochs where at least this share of the classified satellites is "
        "NLOS (robust kernels handle a minority of outliers, not a majority); 0 = every epoch",
    )


@dataclass
class VisibilityLabels:
    """Per satellite of one epoch: visibility class, blocked share of the sample points, and
    what the stage did (``kept``, ``deweighted``, ``excluded``), with the sigma factor applied."""

    sat_id: np.ndarray
    visibility: np.ndarray
    blocked_share: np.ndarray
    action: np.ndarray
    sigma_scale: np.ndarray
    sky_blocked_fraction: float


class NlosStage:
    """Turns a ``PseudorangeSet`` into one with NLOS satellites excluded or de-weighted."""

    def __init__(self, cfg: NlosConfig, building_map) -> None:
        self.cfg = cfg
        self.map = building_map
        self.counts = {LOS: 0, NLOS: 0, EDGE: 0, UNKNOWN: 0, "excluded": 0, "kept_for_geometry": 0}

    def sample_points_enu(self, rx_enu: np.ndarray, sigma_enu: np.ndarray | None) -> np.ndarray:
        """The estimate and four points at +-k sigma in E and N (capped), ENU [m]."""
        pts = [rx_enu]
        if (
            sigma_enu is not None
            and self.cfg.sample_sigma > 0
            and np.all(np.isfinite(sigma_enu[:2]))
        ):
            se, sn = np.minimum(
                self.cfg.sample_sigma * np.asarray(sigma_enu[:2]), self.cfg.max_sample_offset_m
            )
            for de, dn in ((se, 0.0), (-se, 0.0), (0.0, sn), (0.0, -sn)):
                pts.append(rx_enu + np.array([de, dn, 0.0]))
        return np.asarray(pts)

    def classify(
        self, prs: PseudorangeSet, rx_ecef_m: np.ndarray, sigma_enu: np.ndarray | None
    ) -> VisibilityLabels:
        """LOS / NLOS / EDGE / UNKNOWN for each satellite of ``prs`` seen from ``rx_ecef_m``."""
        frame = self.map.frame
        rx_enu = frame.to_enu(np.asarray(rx_ecef_m, float))
        n = len(prs)
        los = prs.sat_pos_ecef_m - np.asarray(rx_ecef_m, float)
        dirs = (los / np.linalg.norm(los, axis=1)[:, None]) @ frame.rotation.T
        if not self.map.covers(rx_enu, self.cfg.coverage_radius_m):
            return VisibilityLabels(
                np.asarray(prs.sat_id),
                np.full(n, UNKNOWN, dtype=object),
                np.full(n, np.nan),
                np.full(n, "kept", dtype=object),
                np.ones(n),
                float("nan"),
            )
        pts = self.sample_points_enu(rx_enu, sigma_enu)
        blocked = np.asarray(self.map.los_blocked(pts, dirs), bool).reshape(len(pts), n)
        share = blocked.mean(axis=0)
        vis = np.where(
            share >= self.cfg.nlos_fraction, NLOS, np.where(share > 0, EDGE, LOS)
        ).astype(object)
        sky = float(self.map.blocked_sky_fraction(rx_enu))
        return VisibilityLabels(
            np.asarray(prs.sat_id), vis, share, np.full(n, "kept", dtype=object), np.ones(n), sky
        )

    def apply(
        self, prs: PseudorangeSet, rx_ecef_m: np.ndarray, sigma_enu: np.ndarray | None
    ) -> tuple[PseudorangeSet, VisibilityLabels]:
        """The measurements the estimator should see, and the labels of every input satellite."""
        cfg = self.cfg
        lab = self.classify(prs, rx_ecef_m, sigma_enu)
        for v in (LOS, NLOS, EDGE, UNKNOWN):
            self.counts[v] += int(np.sum(lab.visibility == v))
        known = lab.visibility != UNKNOWN
        if not np.any(known):
            return prs, lab
        if np.mean(lab.visibility[known] == NLOS) < cfg.min_nlos_share:
            return prs, lab  # labelled only: the robust kernels handle a minority of NLOS
        scale = np.ones(len(prs))
        is_los = lab.visibility == LOS
        is_edge = lab.visibility == EDGE
        is_nlos = lab.visibility == NLOS
        if np.isfinite(lab.sky_blocked_fraction):
            scale[is_los] = np.sqrt(1.0 + cfg.multipath_gain * lab.sky_blocked_fraction)
        if cfg.policy != "none":
            scale[is_edge] = 1.0 + (cfg.nlos_sigma_scale - 1.0) * lab.blocked_share[is_edge]
        keep = np.ones(len(prs), bool)
        if cfg.policy == "deweight":
            scale[is_nlos] = cfg.nlos_sigma_scale
        elif cfg.policy == "exclude":
            if np.sum(~is_nlos) >= cfg.min_satellites:
                keep = ~is_nlos
            else:  # too few left: keep them, de-weighted, so the epoch still solves
                scale[is_nlos] = cfg.nlos_sigma_scale
                self.counts["kept_for_geometry"] += int(is_nlos.sum())
        lab.sigma_scale = scale
        lab.action = np.where(
            ~keep, "excluded", np.where(scale > 1.0 + 1e-9, "deweighted", "kept")
        ).astype(object)
        self.counts["excluded"] += int((~keep).sum())
        out = replace(prs, sigma_m=prs.sigma_m * scale)
        if not np.all(keep):
            out = _select(out, keep)
        return out, lab


def _select(prs: PseudorangeSet, mask: np.ndarray) -> PseudorangeSet:
    """A copy of ``prs`` with only the satellites where ``mask`` is True."""
    kw = {}
    for name in prs.__dataclass_fields__:
        val = getattr(prs, name)
        kw[name] = val[mask] if isinstance(val, np.ndarray) and val.shape[:1] == mask.shape else val
    return PseudorangeSet(**kw)

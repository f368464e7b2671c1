"""Integrity before publication: a solution outside physical bounds is not a fix.

An estimate is checked before it reaches a sink or an output file. It fails when its ellipsoidal
height lies outside ``integrity.min_height_m .. max_height_m``, when it moved from the last
published estimate faster than the platform can (horizontal / vertical speed limits [m/s] of
``car`` or ``uav``, with 3 sigma of both estimates plus ``position_slack_m`` of slack), or when the
pseudorange residuals at it are inconsistent with the sigma it claims: their spread (median
distance from the median residual of their own system, so a receiver clock not yet settled does
not count) above ``max_residual_ratio`` times the larger of its horizontal 1-sigma and
``residual_floor_m``. A failed epoch is counted under its reason (``metrics.json["faults"]``)
and listed with its time; after a height or speed failure the pipeline restarts the estimator
instead of carrying the bad state on.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from .geodesy import ecef_to_lla, enu_rotation
from .records import Estimate


class IntegrityConfig(BaseModel):
    """Physical bounds an estimate must meet to be published (units in the names). Which speed
    limits apply is the run's top-level ``platform`` (``vertical.resolve_platform``); an old
    config's ``integrity.platform`` is moved there when it loads (``config.RunConfig``)."""

    model_config = ConfigDict(extra="forbid")
    enabled: bool = True
    min_height_m: float = Field(-500.0, description="lowest ellipsoidal height of a fix [m]")
    max_height_m: float = Field(10_000.0, description="highest ellipsoidal height of a fix [m]")
    car_max_horizontal_speed_mps: float = Field(70.0, gt=0)
    car_max_vertical_speed_mps: float = Field(10.0, gt=0)
    uav_max_horizontal_speed_mps: float = Field(40.0, gt=0)
    uav_max_vertical_speed_mps: float = Field(15.0, gt=0)
    position_slack_m: float = Field(
        10.0, ge=0, description="added to the speed limit times the time step [m]"
    )
    max_residual_ratio: float = Field(
        20.0,
        gt=0,
        description="spread of the pseudorange residuals (median "
        "distance from their system's median) over the claimed horizontal 1-sigma "
        "(at least residual_floor_m) that fails a fix",
    )
    residual_floor_m: float = Field(
        10.0, gt=0, description="sigma [m] used when the claimed one is smaller or unknown"
    )


#: Fault names (metrics.json ``faults``, prefixed by ``skipped: ``) of the reasons an epoch fails.
HEIGHT, SPEED_H, SPEED_V, RESIDUALS, SOLVER = (
    "integrity: height outside the physical bounds",
    "integrity: horizontal speed beyond the platform limit",
    "integrity: vertical speed beyond the platform limit",
    "integrity: residuals inconsistent with the claimed sigma",
    "integrity: estimator could not solve (restarted)",
)


@dataclass
class Failure:
    """One epoch not published: its time, the fault name (one of the constants above), details."""

    time: object
    reason: str
    detail: str


def residual_spread_m(residuals_m: Sequence[float], systems: Sequence[str] | None = None) -> float:
    """Median distance [m] of the residuals from the median of their own system (a common clock
    offset per system does not count); 0 with fewer than 4 finite residuals."""
    r = np.asarray(residuals_m, float).reshape(-1)
    sys_ = np.asarray(systems if systems is not None else ["?"] * len(r)).reshape(-1)
    ok = np.isfinite(r)
    r, sys_ = r[ok], sys_[ok]
    if len(r) < 4:
        return 0.0
    dev = np.empty_like(r)
    for s in np.unique(sys_):
        m = sys_ == s
        dev[m] = np.abs(r[m] - np.median(r[m]))
    return float(np.median(dev))


class IntegrityGate:
    """Checks estimates in time order against :class:`IntegrityConfig` (see the module docstring)."""

    def __init__(self, cfg: IntegrityConfig, platform: str | None = None) -> None:
        """``platform``: the run's resolved platform ('car', 'uav'; None: unknown, the looser
        limits of both)."""
        self.cfg = cfg
        kind = platform if platform in ("car", "uav") else None
        if kind is None:  # unknown platform: the looser limits of both
            self.max_h_mps = max(cfg.car_max_horizontal_speed_mps, cfg.uav_max_horizontal_speed_mps)
            self.max_v_mps = max(cfg.car_max_vertical_speed_mps, cfg.uav_max_vertical_speed_mps)
        else:
            self.max_h_mps = getattr(cfg, f"{kind}_max_horizontal_speed_mps")
            self.max_v_mps = getattr(cfg, f"{kind}_max_vertical_speed_mps")
        self.platform = kind or "car or uav"
        self.last: Estimate | None = None  # the last published estimate

    def reset(self) -> None:
        self.last = None

    def check(
        self,
        est: Estimate,
        residuals_m: Sequence[float] | None = None,
        systems: Sequence[str] | None = None,
    ) -> tuple[str, str] | None:
        """(fault name, detail) when ``est`` must not be published, else None (and it becomes the
        reference for the next speed check). ``residuals_m``: its pseudorange residuals [m],
        ``systems`` their system letters (None: one system)."""
        if not self.cfg.enabled:
            return None
        pos = np.asarray(est.pos_ecef_m, float).reshape(3)
        if not np.all(np.isfinite(pos)):
            return HEIGHT, "non-finite position"
        lat, lon, h = (float(v) for v in ecef_to_lla(pos))
        if not self.cfg.min_height_m <= h <= self.cfg.max_height_m:
            return HEIGHT, (
                f"height {h / 1e3:.1f} km outside {self.cfg.min_height_m:g} .. "
                f"{self.cfg.max_height_m:g} m"
            )
        sig = np.asarray(est.sigma_enu_m, float).reshape(3)
        sig_h = float(np.hypot(sig[0], sig[1])) if np.all(np.isfinite(sig[:2])) else 0.0
        if residuals_m is not None:
            spread = residual_spread_m(residuals_m, systems)
            scale = max(sig_h, self.cfg.residual_floor_m)
            if spread > self.cfg.max_residual_ratio * scale:
                return RESIDUALS, (
                    f"pseudorange residuals spread {spread:.0f} m (median distance from their "
                    f"system's median) against a claimed horizontal sigma of {sig_h:.1f} m"
                )
        if self.last is not None:
            dt = float(est.time - self.last.time)
            if dt > 0:
                d = enu_rotation(lat, lon) @ (pos - np.asarray(self.last.pos_ecef_m, float))
                ls = np.asarray(self.last.sigma_enu_m, float).reshape(3)
                slack = self.cfg.position_slack_m
                both_h = 3.0 * (
                    sig_h + (float(np.hypot(ls[0], ls[1])) if np.all(np.isfinite(ls[:2])) else 0.0)
                )
                both_v = 3.0 * sum(float(x) for x in (sig[2], ls[2]) if np.isfinite(x))
                moved_h, moved_v = float(np.hypot(d[0], d[1])), abs(float(d[2]))
                if moved_h > self.max_h_mps * dt + both_h + slack:
                    return SPEED_H, (
                        f"moved {moved_h:.0f} m horizontally in {dt:.1f} s (limit "
                        f"{self.max_h_mps:g} m/s for a {self.platform})"
                    )
                if moved_v > self.max_v_mps * dt + both_v + slack:
                    return SPEED_V, (
                        f"moved {moved_v:.0f} m vertically in {dt:.1f} s (limit "
                        f"{self.max_v_mps:g} m/s for a {self.platform})"
                    )
        self.last = est
        return None

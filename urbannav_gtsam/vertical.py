"""The platform and the vertical: what a car's road or a drone's barometer says about height.

* ``resolve_platform``: the top-level ``platform`` key (``auto|car|uav``) against the dataset's
  (UrbanNav drives: ``car``; the simulator: its ``--platform``, in ``scenario.json``); one value
  for the integrity gate's speed limits and the vertical models below.
* ``CarVerticalConfig``: the road-vehicle vertical model of the factor graph (``car`` only): the
  vertical velocity (ENU up of the ECEF velocity) near zero, and slow grade changes (the up
  component of consecutive velocities as a random walk). Factors: ``factors.vertical``.
* ``BarometerConfig`` / ``BarometerFrontEnd``: a barometer's pressure altitude [m] (``Barometer``
  messages) reduced to one reading per GNSS epoch, for the graph's barometer factor
  (height along local up = reading - bias, the bias a random-walk state).

How a reading reaches an epoch: the readings stamped within ``window_s`` of the epoch's time
(before and after) are fitted with a line in time and the line is taken at the epoch time (for
an epoch between two readings, linear interpolation; for a climb at constant rate, no lag). The
navigator holds a GNSS epoch until a reading later than its window has arrived, or for at most
``wait_s`` of message time; with no reading in the window the epoch gets none.
"""

from __future__ import annotations

import logging
from collections import deque

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from .records import Barometer, GpsTime

log = logging.getLogger("urbannav_gtsam.vertical")

PLATFORMS = ("car", "uav")


def resolve_platform(configured: str, dataset_platform: str | None) -> str | None:
    """'car', 'uav' or None (unknown). ``configured``: the config's ``platform`` (``auto`` takes
    ``dataset_platform``, the dataset's own: 'car', 'uav' or None)."""
    if configured in PLATFORMS:
        return configured
    if configured != "auto":
        raise ValueError(f"platform {configured!r} is not one of auto, car, uav")
    return dataset_platform if dataset_platform in PLATFORMS else None


class CarVerticalConfig(BaseModel):
    """A road vehicle's vertical (``platform`` car): factors on the ENU up component of the ECEF
    velocity. A car climbs at its speed times the road grade (city roads mostly within +-5 %,
    steep ones ~10 %: 0.2 m/s at 4 m/s, 1 m/s at 10 m/s on the steepest), not at all when it
    stands, and the grade changes over tens of metres of road, not from one second to the
    next. The speed is the horizontal speed of the predicted velocity at the epoch."""

    model_config = ConfigDict(extra="forbid")
    enabled: bool = Field(True, description="add the car's vertical model when the platform is car")
    grade_sigma_m_per_m: float = Field(
        0.05,
        ge=0,
        description="1-sigma of the road grade (rise over run): the vertical velocity's sigma "
        "grows with the horizontal speed [m/m]",
    )
    vertical_velocity_floor_sigma_mps: float = Field(
        0.05,
        gt=0,
        description="1-sigma of the vertical velocity about zero at standstill; at speed s it is "
        "hypot(this, grade_sigma_m_per_m * s) [m/s]",
    )
    vertical_velocity_walk_mps_per_sqrt_s: float = Field(
        0.1,
        gt=0,
        description="random walk of the vertical velocity between epochs (grade changes): "
        "1-sigma of its change over dt is this times sqrt(dt) [m/s/sqrt(s)]",
    )
    horizontal_sigma_mps: float = Field(
        1e3,
        gt=0,
        description="1-sigma of the same factors horizontally: negligible information, only to "
        "keep their noise model positive definite [m/s]",
    )


class BarometerConfig(BaseModel):
    """A barometer's pressure altitude as a height factor (the dataset's ``barometer``; the
    simulator writes one for a UAV): reading = ellipsoidal height + bias + noise, the bias (QNH
    and geoid offset, weather and thermal drift) a random-walk state estimated with the GNSS."""

    model_config = ConfigDict(extra="forbid")
    enabled: bool = Field(True, description="use the dataset's barometer when it has one")
    sigma_m: float = Field(
        0.5, gt=0, description="1-sigma of one epoch's reading (white noise, prop wash) [m]"
    )
    bias_walk_m_per_sqrt_s: float = Field(
        0.05,
        gt=0,
        description="random walk of the bias between epochs: 1-sigma of its change over dt is "
        "this times sqrt(dt) [m/sqrt(s)]",
    )
    bias_prior_sigma_m: float = Field(
        100.0, gt=0, description="1-sigma of the bias at its first epoch (QNH unknown) [m]"
    )
    window_s: float = Field(
        0.25, ge=0, description="readings within this of an epoch's time are fitted to it [s]"
    )
    wait_s: float = Field(
        1.0,
        ge=0,
        description="longest an epoch waits for the reading after its window (message time) [s]",
    )


class BarometerFrontEnd:
    """Buffers ``Barometer`` messages and gives one reading per GNSS epoch (module docstring)."""

    def __init__(self, cfg: BarometerConfig) -> None:
        self.cfg = cfg
        self._buf: deque[Barometer] = deque()
        self._latest: GpsTime | None = None
        self.readings = 0  # messages taken
        self.used = 0  # epochs given a reading
        self.missed = 0  # epochs asked for one with none in their window

    def reset(self) -> None:
        self.used = self.missed = 0

    def add(self, msg: Barometer) -> None:
        if not np.isfinite(msg.pressure_altitude_m):
            return
        self.readings += 1
        self._buf.append(msg)
        if self._latest is None or msg.time - self._latest > 0:
            self._latest = msg.time

    def settled(self, t: GpsTime, now: GpsTime | None) -> bool:
        """True when the readings up to ``t`` + window have arrived (or waiting is over)."""
        w = self.cfg.window_s
        if self._latest is not None and self._latest - t > w:
            return True
        return now is not None and now - t > w + self.cfg.wait_s

    def at(self, t: GpsTime) -> tuple[float, float] | None:
        """(pressure altitude [m] at ``t``, its 1-sigma [m]) or None when no reading is within
        ``window_s``; readings older than the window are dropped."""
        w = self.cfg.window_s
        while self._buf and t - self._buf[0].time > w + 1e-9:
            self._buf.popleft()
        near = [m for m in self._buf if abs(m.time - t) <= w + 1e-9]
        if not near:
            self.missed += 1
            return None
        dt = np.array([m.time - t for m in near])
        h = np.array([m.pressure_altitude_m for m in near])
        if len(near) >= 2 and np.ptp(dt) > 1e-6:
            _slope, value = np.polyfit(dt, h, 1)
        else:
            value = float(h[np.argmin(np.abs(dt))])
        self.used += 1
        return float(value), float(self.cfg.sigma_m)

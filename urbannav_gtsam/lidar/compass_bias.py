"""A compass whose bias is learnt online from GNSS: the Doppler direction of travel against the
odometry's step turned by the compass.

Eq. 10 turns every LiDAR odometry step into ENU with the compass heading at its start. A compass
has a bias that walks slowly (a magnetometer's hard iron, a mount error; the simulator's compass
starts at 1 deg 1-sigma and walks 0.05 deg/sqrt(s)), and a bias of ``b`` turns every step alike,
so the fused track drifts sideways by ``b`` times the distance flown: on the default city's seed 6
the bias is -1 to -3 deg, and ``full`` ran 2 m off over 100 m of open park where GNSS alone is
0.35 m. The step covariances cannot carry it: they are independent per step, the bias is not.

While the platform moves, the GNSS Doppler velocity gives the direction of travel in ENU with no
heading at all, so each epoch with a Doppler velocity measures the bias::

    z = atan2(step_enu) - atan2(v_enu)        ~ b + noise,
    step_enu = odometry step over t -/+ 0.5 s turned to ENU by the compass (eq. 10, the replay's own)
    sigma_z^2 = (sigma_v / speed)^2 + sigma_compass^2      (floored)

Windows of ``window_s`` are combined robustly (inliers within 3.5 sigmas of the median: an NLOS
Doppler in a canyon, a compass spike) and fed to a 1D Kalman filter whose state walks at the
bias's rate; once the filter is confident a window more than 3 sigmas off is dropped, and three in
a row restart it. The heading given out is ``compass(t) - b_hat``: the compass's own white noise
and its turns are kept, only its slow error is taken out, and through a canyon or a hover, where
nothing new is learnt, the last bias carries on.

Truth-free and causal: the compass, the odometry and the GNSS Doppler up to the epoch (the
odometry 0.5 s past it, ``odometry_lookahead_s``, which the navigator waits for). Angles [rad]
unless the name says deg, ENU yaw from East counter-clockwise, times
:class:`~urbannav_gtsam.records.GpsTime`.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from urbannav_gtsam.lidar.heading_alignment import (
    _Fit,
    _rts_smooth,
    _Segment,
    gated_update,
    robust_angle_mean,
)
from urbannav_gtsam.lidar.odometry import odometry_delta_enu, wrap_pi
from urbannav_gtsam.records import GpsTime

log = logging.getLogger("urbannav_gtsam.lidar")

_HALF_STEP_S = 0.5  # the odometry's direction of travel at t: over t -/+ this [s]
_CONFIDENT_RAD = math.radians(1.0)  # the gate applies once the bias is known this well


class GnssCalibratedCompass:
    """Heading = ``compass`` minus its bias, learnt from the GNSS Doppler (module docstring).

    Args:
      compass: the heading source the steps are turned with (e.g. a
        :class:`~urbannav_gtsam.lidar.compass.HeadingMonitor` around the compass readings).
      odometry: the LiDAR odometry (``covers``, ``delta``, ``pose_at``, ``rotation_at``).
      mount_yaw_rad: the LiDAR x axis against the compass heading [rad, CCW] (eq. 10's).
      level: the step is levelled first, as the replay's (``odometry_delta_enu``).
      readings: where the bias samples read the compass (default ``compass``): a source that
        answers any time, in any order (the monitor's queries must come in time order).
      bias_sigma_deg: the bias's 1-sigma before any learning [deg].
      bias_walk_deg_per_sqrt_s: its random walk [deg/sqrt(s)].
      compass_sigma_deg: the compass's white noise per reading [deg] (default: the readings').
      window_s, min_samples: a window of samples is closed after this long, with this many.
      min_speed_mps: slower epochs say nothing of the direction of travel.
      sample_floor_deg, window_floor_deg: floors of a sample's and a window's sigma [deg].
      min_satellites, max_fix_rms_m: the open-sky single-point fixes whose Doppler teaches the
        bias (``wants_velocity``; the odometry gate's).
    """

    def __init__(
        self,
        compass,
        odometry,
        mount_yaw_rad: float = 0.0,
        level: bool = False,
        readings=None,
        bias_sigma_deg: float = 3.0,
        bias_walk_deg_per_sqrt_s: float = 0.05,
        compass_sigma_deg: float | None = None,
        window_s: float = 10.0,
        min_samples: int = 5,
        min_speed_mps: float = 3.0,
        sample_floor_deg: float = 0.5,
        window_floor_deg: float = 0.2,
        min_satellites: int = 12,
        max_fix_rms_m: float = 3.0,
    ) -> None:
        if bias_sigma_deg <= 0 or bias_walk_deg_per_sqrt_s < 0 or window_s <= 0:
            raise ValueError("bias_sigma_deg and window_s must be > 0, the walk >= 0")
        self.compass, self.odometry = compass, odometry
        self.readings = readings if readings is not None else compass
        self.mount_yaw_rad, self.level = float(mount_yaw_rad), bool(level)
        self.bias0_var = math.radians(bias_sigma_deg) ** 2
        self.walk_var_per_s = math.radians(bias_walk_deg_per_sqrt_s) ** 2
        self.compass_sigma_deg = compass_sigma_deg
        self.window_s, self.min_samples = float(window_s), int(min_samples)
        self.min_speed_mps = float(min_speed_mps)
        self.sample_floor_rad = math.radians(sample_floor_deg)
        self.window_floor_rad = math.radians(window_floor_deg)
        self.min_satellites, self.max_fix_rms_m = int(min_satellites), float(max_fix_rms_m)
        self.simulated = getattr(compass, "simulated", False)
        self.description = (
            f"{getattr(compass, 'description', 'compass')}, its bias learnt online from the GNSS Doppler "
            f"direction of travel ({window_s:g} s windows, >= {min_speed_mps:g} m/s; prior "
            f"{bias_sigma_deg:g} deg, walk {bias_walk_deg_per_sqrt_s:g} deg/sqrt(s))"
        )
        self.reset()

    # ---- state --------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the bias and the counts (a new pass over the data)."""
        if hasattr(self.compass, "reset"):
            self.compass.reset()
        # the filter's state: x the bias [rad], var its variance [rad^2], the windows it took
        self._filter = _Segment(x=0.0, var=self.bias0_var)
        self._window: list[tuple[GpsTime, float, float]] = []
        self.velocities_used = 0
        self.velocities_ignored = 0

    @property
    def rejected(self) -> int:
        """Compass readings the wrapped monitor rejected (``pipeline.fault_report``)."""
        return int(getattr(self.compass, "rejected", 0))

    @property
    def odometry_lookahead_s(self) -> float:
        """How far past an epoch ``add_velocity`` reads the odometry [s] (the navigator waits)."""
        return _HALF_STEP_S

    @property
    def bias_rad(self) -> float:
        """The bias now [rad] (see ``bias_deg``)."""
        return float(self._filter.x)

    @property
    def bias_var(self) -> float:
        """Its variance [rad^2] at the last window."""
        return float(self._filter.var)

    @property
    def accepted(self) -> list[_Fit]:
        """The windows the filter took since its last restart (for ``smoothed``)."""
        return self._filter.accepted

    @property
    def windows(self) -> int:
        return self._filter.windows

    @property
    def rejected_windows(self) -> int:
        return self._filter.rejected_windows

    @property
    def bias_deg(self) -> float:
        """The bias now [deg]: the compass's ENU yaw (from East, counter-clockwise) minus the one
        it should have read; a compass file's heading (from North, clockwise) is off by minus this."""
        return math.degrees(self.bias_rad)

    @property
    def bias_sigma_deg(self) -> float:
        """Its 1-sigma now [deg], the walk since the last window included only at that window."""
        return math.degrees(math.sqrt(self.bias_var))

    # ---- the heading interface ----------------------------------------------------------------
    def heading_enu(self, t: GpsTime) -> float:
        """ENU yaw [rad, from East CCW, wrapped]: the compass's minus the bias learnt so far."""
        h = self.compass.heading_enu(t)
        return wrap_pi(h - self.bias_rad) if math.isfinite(h) else math.nan

    def covers(self, t: GpsTime) -> bool:
        """True where the compass has readings around ``t``."""
        return bool(self.readings.covers(t))

    def offset_at(self, t: GpsTime) -> tuple[int, float, float] | None:
        """For a heading held as a state (``lidar.heading_state``): (0, the offset added to the
        compass now, minus the bias [rad], its 1-sigma [rad]) where ``covers(t)``, else None. One
        chain: the bias is one for the whole flight."""
        if not self.covers(t):
            return None
        return 0, -self.bias_rad, math.sqrt(self.bias_var)

    @property
    def offset_walk_rad_per_sqrt_s(self) -> float:
        """The bias's random walk [rad/sqrt(s)]."""
        return math.sqrt(self.walk_var_per_s)

    @property
    def unmonitored(self) -> _CorrectedReadings:
        """The readings minus the bias learnt so far, for queries in any time order (the
        keyframes'; the monitor's must come in time order)."""
        return _CorrectedReadings(self)

    def report(self) -> dict[str, float]:
        """The bias, its sigma [deg] and the counts, for logs and metrics."""
        return {
            "bias_deg": round(self.bias_deg, 3),
            "bias_sigma_deg": round(self.bias_sigma_deg, 3),
            "windows": self.windows,
            "windows rejected": self.rejected_windows,
            "velocities used": self.velocities_used,
            "velocities ignored": self.velocities_ignored,
        }

    # ---- learning -----------------------------------------------------------------------------
    def wants_velocity(self, n_sats: int, rms_m: float) -> bool:
        """Whether the Doppler velocity at a single-point fix of ``n_sats`` satellites and
        residual RMS ``rms_m`` [m] may teach the bias: open sky only. In a canyon the reflected
        range rates of a street's facades bend the direction of travel alike for tens of
        seconds (Shibuya's street: windows 12-46 deg off, the learnt bias -2 deg against a true
        +0.5), which no robust mean can tell from a bias."""
        return n_sats >= self.min_satellites and rms_m < self.max_fix_rms_m

    def add_velocity(self, t: GpsTime, vel_enu_mps: np.ndarray, sigma_mps: float) -> bool:
        """Learn from one GNSS Doppler velocity (ENU [m/s], horizontal 1-sigma per axis [m/s]).
        Returns True if taken (False: too slow, no odometry or compass over t -/+ 0.5 s, or the
        odometry's speed disagrees with the Doppler's by more than 1 m/s + 30 %)."""
        v = np.asarray(vel_enu_mps, float).reshape(-1)[:2]
        speed = float(np.hypot(v[0], v[1])) if np.all(np.isfinite(v)) else math.nan
        t0, t1 = t.add(-_HALF_STEP_S), t.add(_HALF_STEP_S)
        if (
            not (speed >= self.min_speed_mps)
            or not (math.isfinite(sigma_mps) and sigma_mps > 0)
            or not self.odometry.covers(t0, t1)
            or (self._window and t - self._window[-1][0] <= 0.0)
        ):
            self.velocities_ignored += 1
            return False
        step, _ = odometry_delta_enu(
            self.odometry, self.readings, t0, t1, self.mount_yaw_rad, self.level
        )
        step_speed = float(np.hypot(step[0], step[1])) / (t1 - t0)
        if not math.isfinite(step_speed) or abs(step_speed - speed) > 1.0 + 0.3 * speed:
            self.velocities_ignored += 1
            return False
        z = wrap_pi(math.atan2(step[1], step[0]) - math.atan2(v[1], v[0]))
        sig_c = self.compass_sigma_deg
        if sig_c is None:
            sig_c = math.degrees(getattr(self.readings, "sigma_rad", math.radians(1.0)))
        sig_c = math.radians(sig_c) if math.isfinite(sig_c) else math.radians(1.0)
        sig = max(math.hypot(float(sigma_mps) / speed, sig_c), self.sample_floor_rad)
        if self._window and t - self._window[0][0] > self.window_s:
            fit = robust_angle_mean(self._window, self.min_samples, self.window_floor_rad)
            if fit is not None:
                self._update(fit)
            self._window = []
        self._window.append((t, z, sig))
        self.velocities_used += 1
        return True

    def _update(self, fit: _Fit) -> None:
        """Feed one closed window to the filter (gated once confident; restarted after three
        dropped in a row)."""
        st = self._filter
        var = st.var
        if st.t_filter is not None:
            var += self.walk_var_per_s * max(fit.t - st.t_filter, 0.0)
        gated_update(st, (st.x, var), fit, _CONFIDENT_RAD, "compass bias")

    def smoothed(self) -> SmoothedCompassBias | None:
        """After a whole pass: the compass less its bias smoothed over every window the filter
        took (and the open one) by a Rauch-Tung-Striebel smoother of the same walk, so the
        first seconds, before any window closed, get the bias the flight shows. Offline: for
        the smoothed trajectory (``lidar.heading_smoothed_pass``), never the online one. None
        when nothing was learnt."""
        fits = list(self.accepted)
        last = robust_angle_mean(self._window, self.min_samples, self.window_floor_rad)
        if last is not None:
            fits.append(last)
        log.info("compass bias learnt online: %s", self.report())
        if not fits:
            return None
        return SmoothedCompassBias(self, _rts_smooth(fits, self.walk_var_per_s))


class SmoothedCompassBias:
    """The compass of a :class:`GnssCalibratedCompass` less the bias smoothed over a whole pass
    (linear between window times, constant beyond the first and last). Learns nothing: a second
    pass replays with it."""

    def __init__(self, learnt: GnssCalibratedCompass, smoothed: tuple) -> None:
        self.compass, self.readings = learnt.compass, learnt.readings
        self.simulated = learnt.simulated
        self._t0, self._ts, self._bias, self._sigma = smoothed
        self._learnt = learnt
        self.description = (
            f"{getattr(learnt.compass, 'description', 'compass')}, its bias learnt from the GNSS Doppler "
            "direction of travel over the whole recording (an RTS smoother over a first pass's windows)"
        )

    @property
    def rejected(self) -> int:
        return int(getattr(self.compass, "rejected", 0))

    def reset(self) -> None:
        """The monitor starts again; the bias is fixed after the first pass."""
        if hasattr(self.compass, "reset"):
            self.compass.reset()

    def bias_rad(self, t: GpsTime) -> float:
        """The smoothed bias at ``t`` [rad]."""
        return float(np.interp(t - self._t0, self._ts, self._bias))

    def heading_enu(self, t: GpsTime) -> float:
        h = self.compass.heading_enu(t)
        return wrap_pi(h - self.bias_rad(t)) if math.isfinite(h) else math.nan

    def covers(self, t: GpsTime) -> bool:
        return bool(self.readings.covers(t))

    @property
    def unmonitored(self) -> _CorrectedReadings:
        return _CorrectedReadings(self)

    def report(self) -> dict[str, float]:
        return self._learnt.report()


class _CorrectedReadings:
    """``covers`` / ``heading_enu`` of a compass's readings minus the bias its owner (a
    :class:`GnssCalibratedCompass`: the bias now; a :class:`SmoothedCompassBias`: at the time)
    gives, in any time order."""

    def __init__(self, owner) -> None:
        self._owner = owner
        self.simulated = owner.simulated
        self.description = owner.description

    def covers(self, t: GpsTime) -> bool:
        return self._owner.covers(t)

    def heading_enu(self, t: GpsTime) -> float:
        h = self._owner.readings.heading_enu(t)
        bias = self._owner.bias_rad
        bias = bias(t) if callable(bias) else bias
        return wrap_pi(h - bias) if math.isfinite(h) else math.nan

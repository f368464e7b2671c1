"""A heading without a compass: the LiDAR odometry's own yaw, aligned to ENU online from GNSS fixes.

Beyond the paper (issue 5). The odometry knows the sensor's yaw in its *world frame* (the frame of
the segment's first scan, see :mod:`urbannav_gtsam.lidar.odometry`) but not how that frame is
turned from ENU. That turn, the *offset* ``theta`` [rad, CCW about Up], is one constant per
odometry segment (slowly drifting with the odometry's yaw drift), and it is observable from GNSS:
the fixes, in local ENU, are the odometry positions of the same times turned by ``theta`` and
shifted::

    p_enu(t) ~= Rz(theta) @ q_world(t) + c        (horizontal; q levelled first with ``level``)

Comparing the direction of a GNSS displacement with the odometry displacement between the same
two times gives one measurement of ``theta`` with sigma ~ sqrt(2) * sigma_fix / baseline [rad].
:class:`GnssAlignedHeading` uses all those pairs at once: each window of fixes (at most
``max_window_s`` long, per segment) is fitted by a weighted 2D rigid alignment (Procrustes) whose
angle is the baseline^2-weighted combination of every pair's angle difference, started from the
median of the pair angles and with the translation from a median (so a wild fix cannot steer it),
then refitted without the fixes more than 3.5 sigma off. Consecutive windows share no fix, so
their estimates are independent; they feed a 1D Kalman filter with a small random walk
(``offset_walk_deg_per_sqrt_s``, the odometry's yaw drift) that gates a window disagreeing by more
than 3 sigma once it is confident (three such windows in a row restart it). The window still being
filled is fused into the current estimate at each fix, so the heading becomes available as soon
as the first ``min_baseline_m`` of driving with ``min_fixes`` fixes pins it down below
``max_offset_sigma_deg``.

Heading convention (drop-in for a compass in :func:`~urbannav_gtsam.lidar.odometry.odometry_delta_enu`):
a compass gives the *vehicle* heading ``h`` [rad, ENU yaw: from East, CCW]; the LiDAR x axis is at
``h + mount_yaw``, and eq. 10 turns a step by ``h(t0) + mount_yaw - odom_yaw(t0)``. So this class
returns::

    heading_enu(t) = odom_yaw(t) + theta(segment of t) - mount_yaw     (wrapped to [-pi, pi))

with ``odom_yaw`` the odometry's interpolated yaw (``pose_at(t)[1]``, the yaw of the sensor's x
axis projected on the world frame's horizontal, the same number eq. 10 subtracts): the step is
then turned by exactly ``theta``. Before the offset of t's segment is known to
``max_offset_sigma_deg`` (and outside every segment) ``covers(t)`` is False and ``heading_enu(t)``
is NaN, as :class:`~urbannav_gtsam.lidar.compass.SampledHeading` outside its span: the replay then
has no odometry step there, as with a compass without a reading.

Units: positions [m] (local ENU for the fixes, odometry world frame for the poses), times
:class:`~urbannav_gtsam.records.GpsTime`, angles [rad] unless the name says deg. Causal: the
estimate at any moment uses only the fixes added so far; ``heading_enu`` always answers with the
current estimate of the segment.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from urbannav_gtsam.lidar.odometry import rot_z, wrap_pi
from urbannav_gtsam.records import GpsTime

log = logging.getLogger("urbannav_gtsam.lidar")

_RAYLEIGH_MEDIAN = math.sqrt(
    2.0 * math.log(2.0)
)  # median of |r|/sigma for a 2D N(0, sigma^2 I) residual
_INLIER_NSIGMA = (
    3.5  # a fix further than this many (scaled) sigmas from the window's fit is an outlier
)
_GATE_NSIGMA = 3.0  # a window this many sigmas from a confident estimate is rejected
_RESTART_AFTER = 3  # ... and this many rejected in a row restart the segment's filter
_DOPPLER_HALF_S = 0.5  # the odometry's direction of travel at t: over t -/+ this [s]


@dataclass
class _Fix:
    t: GpsTime
    p: np.ndarray  # (2,) [m] E, N of the fix
    sigma_m: float  # horizontal 1-sigma per axis [m]
    q: np.ndarray  # (3,) [m] odometry position at t, segment world frame


@dataclass
class _Fit:
    theta: float  # offset [rad]
    sigma: float  # 1-sigma [rad]
    n_inliers: int
    n_outliers: int
    t: GpsTime  # time of the window's last fix


@dataclass
class _Segment:
    window: list[_Fix] = field(
        default_factory=list
    )  # the open window (fixes not yet in the filter)
    x: float | None = None  # filter offset [rad] from the closed windows
    var: float = math.inf  # its variance [rad^2]
    t_filter: GpsTime | None = None  # time of its last update
    estimate: tuple[float, float] | None = (
        None  # current (offset, sigma) [rad], filter + open window
    )
    windows: int = 0  # closed windows used
    rejected_windows: int = 0
    rejected_in_row: int = 0
    outlier_fixes: int = 0  # fixes left out of closed windows' fits
    doppler: list[tuple[GpsTime, float, float]] = field(
        default_factory=list
    )  # open Doppler window: (time, offset [rad], sigma [rad])
    doppler_windows: int = 0  # closed Doppler windows fed to the filter
    accepted: list[_Fit] = field(default_factory=list)  # closed windows the filter took


class GnssAlignedHeading:
    """Vehicle heading (ENU yaw) = odometry yaw + a per-segment offset learned from GNSS fixes.

    ``follows_odometry_yaw``: the heading is the odometry's own yaw turned, so the odometry's yaw
    drift is in the offset (``lidar.heading_state`` holds it as a state only where that drift is
    slow: a precomputed odometry, not KISS-ICP's).

    Args:
      odometry: a :class:`~urbannav_gtsam.lidar.odometry.PrecomputedOdometry` (one segment) or a
        :class:`~urbannav_gtsam.lidar.icp_odometry.SegmentedOdometry` (``segments``: one offset each).
      mount_yaw_rad: yaw of the LiDAR x axis relative to the vehicle heading [rad, CCW] (the one
        passed to ``odometry_delta_enu``).
      min_baseline_m: a window counts only once its odometry positions span this far horizontally [m].
      max_window_s: a window of fixes is closed (fitted, fed to the filter) when it gets this long [s];
        while the vehicle stands still, older fixes slide out instead.
      min_fixes: fewest inlier fixes for a window's fit.
      max_offset_sigma_deg: ``covers`` once the offset's 1-sigma is below this [deg].
      level: take the odometry world frame's roll/pitch out first (as ``odometry_delta_enu(level=True)``;
        KISS-ICP on a level sensor).
      offset_walk_deg_per_sqrt_s: random walk of the offset between windows (odometry yaw drift)
        [deg/sqrt(s)]. On UrbanNav TST the offset of the precomputed odometry wanders by about 3 deg
        over the 490 s drive; with fixes = truth + 2 m noise, 0.05..0.1 gave a median heading
        error of 0.35..0.38 deg over 8 noise seeds (0.02: 0.48, 0.2: 0.42), 0.1 with no window
        rejected.

    Attributes:
      simulated: False (GNSS + odometry, no truth).
      description: label for reports.
      fixes_used, fixes_ignored: counts of ``add_fix`` calls taken / ignored (no odometry at that
        time, not after the segment's last fix, non-finite).
    """

    simulated: bool = False

    follows_odometry_yaw = True

    def __init__(
        self,
        odometry,
        mount_yaw_rad: float = 0.0,
        min_baseline_m: float = 15.0,
        max_window_s: float = 30.0,
        min_fixes: int = 5,
        max_offset_sigma_deg: float = 3.0,
        level: bool = False,
        offset_walk_deg_per_sqrt_s: float = 0.1,
        use_doppler: bool = False,
        doppler_window_s: float = 10.0,
        min_doppler_speed_mps: float = 3.0,
        doppler_floor_deg: float = 0.5,
        doppler_window_floor_deg: float = 0.3,
    ) -> None:
        if (
            min_baseline_m <= 0
            or max_window_s <= 0
            or max_offset_sigma_deg <= 0
            or offset_walk_deg_per_sqrt_s < 0
        ):
            raise ValueError(
                "min_baseline_m, max_window_s, max_offset_sigma_deg must be > 0, the walk >= 0"
            )
        if min_fixes < 3:
            raise ValueError("min_fixes must be >= 3 (a 2D rigid fit has 3 unknowns)")
        self.odometry = odometry
        self.mount_yaw_rad = float(mount_yaw_rad)
        self.min_baseline_m = float(min_baseline_m)
        self.max_window_s = float(max_window_s)
        self.min_fixes = int(min_fixes)
        self.max_offset_sigma_rad = math.radians(max_offset_sigma_deg)
        self.level = bool(level)
        self.walk_var_per_s = math.radians(offset_walk_deg_per_sqrt_s) ** 2
        self.use_doppler = bool(use_doppler)
        self.doppler_window_s = float(doppler_window_s)
        self.min_doppler_speed_mps = float(min_doppler_speed_mps)
        self.doppler_floor_rad = math.radians(doppler_floor_deg)
        self.doppler_window_floor_rad = math.radians(doppler_window_floor_deg)
        self.velocities_used = 0
        self.velocities_ignored = 0
        self.description = (
            f"heading from the LiDAR odometry yaw aligned online to GNSS fixes (no compass): windows of at most "
            f"{max_window_s:g} s spanning >= {min_baseline_m:g} m with >= {min_fixes} fixes, used once the offset "
            f"sigma < {max_offset_sigma_deg:g} deg, offset walk {offset_walk_deg_per_sqrt_s:g} deg/sqrt(s)"
            + (
                f"; and the GNSS Doppler direction of travel against the odometry's (windows of "
                f"{doppler_window_s:g} s, >= {min_doppler_speed_mps:g} m/s)"
                if use_doppler
                else ""
            )
        )
        self.reset()

    @property
    def segments(self) -> list:
        """The odometry's segments (one offset each), as many as it has so far (a streamed odometry
        grows), unless set to a fixed list."""
        fixed = self.__dict__.get("_fixed_segments")
        if fixed is not None:
            return fixed
        segs = getattr(self.odometry, "segments", None)
        return list(segs) if segs is not None else [self.odometry]

    @segments.setter
    def segments(self, value) -> None:
        self._fixed_segments = list(value)

    @property
    def odometry_lookahead_s(self) -> float:
        """How far past an epoch's time ``add_velocity`` reads the odometry [s]: a streamed
        odometry must have arrived that far before the epoch is processed (the navigator waits)."""
        return _DOPPLER_HALF_S if self.use_doppler else 0.0

    # ---- state --------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget every fix and offset (a new pass over the data)."""
        self._state: dict[int, _Segment] = {}
        self.fixes_used = 0
        self.fixes_ignored = 0
        self.velocities_used = 0
        self.velocities_ignored = 0

    def _segment_index(self, t: GpsTime) -> int | None:
        return next((i for i, s in enumerate(self.segments) if s.covers(t, t)), None)

    def _estimate(self, t: GpsTime) -> tuple[int, tuple[float, float]] | None:
        i = self._segment_index(t)
        if i is None or i not in self._state or self._state[i].estimate is None:
            return None
        return i, self._state[i].estimate

    # ---- the heading interface ----------------------------------------------------------------
    def covers(self, t: GpsTime) -> bool:
        """True if ``t`` is in an odometry segment whose offset is known to ``max_offset_sigma_deg``."""
        est = self._estimate(t)
        return est is not None and est[1][1] < self.max_offset_sigma_rad

    def heading_enu(self, t: GpsTime) -> float:
        """Vehicle ENU yaw [rad, from East CCW, wrapped to [-pi, pi)] at ``t``: odometry yaw + the
        segment's offset - mount yaw; NaN where not ``covers(t)``."""
        if not self.covers(t):
            return math.nan
        i, (theta, _) = self._estimate(t)
        yaw = self.segments[i].pose_at(t)[1]
        return wrap_pi(yaw + theta - self.mount_yaw_rad) if math.isfinite(yaw) else math.nan

    def offset_at(self, t: GpsTime) -> tuple[int, float, float] | None:
        """(segment index, current offset [rad], its 1-sigma [rad]) of t's segment where
        ``covers(t)``, else None."""
        if not self.covers(t):
            return None
        i, (theta, sigma) = self._estimate(t)
        return i, float(theta), float(sigma)

    @property
    def offset_walk_rad_per_sqrt_s(self) -> float:
        """The offset's random walk (the odometry's yaw drift) [rad/sqrt(s)]."""
        return math.sqrt(self.walk_var_per_s)

    def offset_deg(self, t: GpsTime) -> float:
        """Current offset ENU yaw - odometry world yaw of t's segment [deg, wrapped]; NaN if none yet."""
        est = self._estimate(t)
        return math.degrees(wrap_pi(est[1][0])) if est is not None else math.nan

    def offset_sigma_deg(self, t: GpsTime) -> float:
        """1-sigma of ``offset_deg(t)`` [deg]; NaN if no estimate yet."""
        est = self._estimate(t)
        return math.degrees(est[1][1]) if est is not None else math.nan

    def report(self) -> dict[str, float]:
        """Per-segment numbers for logs/metrics: offset and sigma [deg], windows used/rejected."""
        out: dict[str, float] = {
            "fixes used": self.fixes_used,
            "fixes ignored": self.fixes_ignored,
            "velocities used": self.velocities_used,
            "velocities ignored": self.velocities_ignored,
        }
        for i, st in sorted(self._state.items()):
            if st.estimate is not None:
                out[f"segment {i + 1} offset_deg"] = round(math.degrees(wrap_pi(st.estimate[0])), 3)
                out[f"segment {i + 1} sigma_deg"] = round(math.degrees(st.estimate[1]), 3)
            out[f"segment {i + 1} windows"] = st.windows
            out[f"segment {i + 1} windows rejected"] = st.rejected_windows
            out[f"segment {i + 1} outlier fixes"] = st.outlier_fixes
            if self.use_doppler:
                out[f"segment {i + 1} Doppler windows"] = st.doppler_windows
        return out

    # ---- learning -----------------------------------------------------------------------------
    def add_fix(self, t: GpsTime, pos_enu_m: np.ndarray, sigma_m: float) -> bool:
        """Learn from one clean GNSS fix: time, local ENU position [m] (E, N[, U]; only E, N are
        used), horizontal 1-sigma per axis [m]. Fixes must come in increasing time per segment.
        Returns True if the fix was taken (False: no odometry at ``t``, not after the last one, or
        non-finite)."""
        p = np.asarray(pos_enu_m, float).reshape(-1)[:2]
        i = self._segment_index(t)
        if (
            i is None
            or p.shape != (2,)
            or not np.all(np.isfinite(p))
            or not (math.isfinite(sigma_m) and sigma_m > 0)
        ):
            self.fixes_ignored += 1
            return False
        seg = self.segments[i]
        st = self._state.setdefault(i, _Segment())
        if st.window and t - st.window[-1].t <= 0.0:
            self.fixes_ignored += 1
            return False
        q = np.asarray(seg.pose_at(t)[0], float)
        if not np.all(np.isfinite(q)):
            self.fixes_ignored += 1
            return False
        if st.window and t - st.window[0].t > self.max_window_s:
            fit = self._fit(seg, st.window)
            if (
                fit is not None
            ):  # close the window: it goes into the filter, the next one starts empty
                self._update(st, fit)
                st.outlier_fixes += fit.n_outliers
                st.window = []
            else:  # not enough motion in it (standing still): slide
                st.window = [f for f in st.window if t - f.t <= self.max_window_s]
        st.window.append(_Fix(t, p, max(float(sigma_m), 1e-3), q))
        self.fixes_used += 1
        st.estimate = self._current(st, [self._fit(seg, st.window), self._doppler_fit(st)], t)
        return True

    def add_velocity(self, t: GpsTime, vel_enu_mps: np.ndarray, sigma_mps: float) -> bool:
        """Learn from one GNSS Doppler velocity (ENU [m/s], horizontal 1-sigma per axis [m/s]):
        its direction of travel against the odometry's over t -/+ 0.5 s is one measurement of the
        offset, sigma ~ sigma_v / speed (floored). Windows of ``doppler_window_s`` are combined
        robustly (median start, 3.5-sigma inliers) and fed to the same filter as the fix windows.
        Returns True if taken (False: Doppler off, too slow, no odometry, or the odometry's speed
        disagrees with the Doppler's by more than 1 m/s + 30 %)."""
        v = np.asarray(vel_enu_mps, float).reshape(-1)[:2]
        speed = float(np.hypot(v[0], v[1])) if np.all(np.isfinite(v)) else math.nan
        i = self._segment_index(t)
        if (
            not self.use_doppler
            or i is None
            or not (speed >= self.min_doppler_speed_mps)
            or not (math.isfinite(sigma_mps) and sigma_mps > 0)
        ):
            self.velocities_ignored += 1
            return False
        seg = self.segments[i]
        t0, t1 = t.add(-_DOPPLER_HALF_S), t.add(_DOPPLER_HALF_S)
        if not seg.covers(t0, t1):
            self.velocities_ignored += 1
            return False
        dq = np.asarray(seg.pose_at(t1)[0], float) - np.asarray(seg.pose_at(t0)[0], float)
        if self.level:  # as odometry_delta_enu(level=True)
            r0 = seg.rotation_at(t0)
            dq = rot_z(math.atan2(r0[1, 0], r0[0, 0])) @ r0.T @ dq
        odo_speed = float(np.hypot(dq[0], dq[1]))
        if not math.isfinite(odo_speed) or abs(odo_speed - speed) > 1.0 + 0.3 * speed:
            self.velocities_ignored += 1
            return False
        st = self._state.setdefault(i, _Segment())
        if st.doppler and t - st.doppler[-1][0] <= 0.0:
            self.velocities_ignored += 1
            return False
        theta = wrap_pi(math.atan2(v[1], v[0]) - math.atan2(dq[1], dq[0]))
        sig = max(float(sigma_mps) / speed, self.doppler_floor_rad)
        if st.doppler and t - st.doppler[0][0] > self.doppler_window_s:
            fit = self._doppler_fit(st)
            if fit is not None:
                self._update(st, fit)
                st.doppler_windows += 1
            st.doppler = []
        st.doppler.append((t, theta, sig))
        self.velocities_used += 1
        st.estimate = self._current(st, [self._fit(seg, st.window), self._doppler_fit(st)], t)
        return True

    def _doppler_fit(self, st: _Segment) -> _Fit | None:
        """Robust weighted mean of the open Doppler window's offsets, or None (< min_fixes)."""
        return robust_angle_mean(st.doppler, self.min_fixes, self.doppler_window_floor_rad)

    def smoothed(self) -> SmoothedGnssHeading:
        """The heading from everything learnt so far (a first pass over the recording): per
        segment, the accepted windows (and the open ones) through a Rauch-Tung-Striebel smoother
        of the same random walk, so that every time, the first seconds too, gets the offset the
        whole drive supports. Offline: for the smoothed trajectory, never the online one."""
        offsets: dict[int, tuple] = {}
        for i, st in self._state.items():
            fits = list(st.accepted)
            seg = self.segments[i]
            for extra in (self._fit(seg, st.window), self._doppler_fit(st)):
                if extra is not None:
                    fits.append(extra)
            if fits:
                offsets[i] = _rts_smooth(fits, self.walk_var_per_s)
        return SmoothedGnssHeading(self, offsets)

    def _predicted(self, st: _Segment, t: GpsTime) -> tuple[float, float] | None:
        if st.x is None:
            return None
        return st.x, st.var + self.walk_var_per_s * max(t - st.t_filter, 0.0)

    def _gate(self, prior: tuple[float, float], fit: _Fit) -> tuple[bool, float]:
        """(accepted, innovation [rad]) of a window's fit against the filter's prediction."""
        return gate(prior, fit, self.max_offset_sigma_rad)

    def _update(self, st: _Segment, fit: _Fit) -> None:
        """Feed a closed window's fit to the segment's filter (gated, restarted after repeated rejections)."""
        prior = self._predicted(st, fit.t)
        if prior is None:
            st.x, st.var = fit.theta, fit.sigma**2
            accept(st, fit)
        else:
            gated_update(st, prior, fit, self.max_offset_sigma_rad, "GNSS heading alignment")

    def _current(
        self, st: _Segment, fits: list[_Fit | None], t: GpsTime
    ) -> tuple[float, float] | None:
        """(offset, sigma) [rad] now: the filter's prediction fused with the open windows' fits
        (the fixes' and the Doppler's; each gated against what came before it)."""
        est = self._predicted(st, t)
        for fit in fits:
            if fit is None:
                continue
            if est is None:
                est = (fit.theta, fit.sigma**2)
                continue
            if not self._gate(est, fit)[0]:
                continue
            innov = wrap_pi(fit.theta - est[0])
            gain = est[1] / (est[1] + fit.sigma**2)
            est = (wrap_pi(est[0] + gain * innov), (1.0 - gain) * est[1])
        return None if est is None else (est[0], math.sqrt(est[1]))

    def _fit(self, seg, window: list[_Fix]) -> _Fit | None:
        """Robust weighted 2D rigid fit fixes ~ Rz(theta) odometry + c over one window, or None
        (too few fixes, too little motion)."""
        n = len(window)
        if n < self.min_fixes:
            return None
        p = np.array([f.p for f in window])
        q = np.array([f.q for f in window])
        if (
            self.level
        ):  # the world frame's roll/pitch at the window start out (see odometry_delta_enu)
            r0 = seg.rotation_at(window[0].t)
            q = (rot_z(math.atan2(r0[1, 0], r0[0, 0])) @ r0.T @ (q - q[0]).T).T
        q = q[:, :2]
        sig = np.array([f.sigma_m for f in window])
        dq = q[None, :, :] - q[:, None, :]
        dist = np.hypot(dq[..., 0], dq[..., 1])
        ii, jj = np.nonzero(np.triu(dist >= self.min_baseline_m, 1))
        if len(ii) == 0:
            return None
        # robust start: the median of the pair angle differences, the translation by medians
        dp = p[jj] - p[ii]
        ang = np.arctan2(dp[:, 1], dp[:, 0]) - np.arctan2(dq[ii, jj, 1], dq[ii, jj, 0])
        ref = float(np.angle(np.sum(np.exp(1j * ang))))
        theta = ref + float(np.median(np.angle(np.exp(1j * (ang - ref)))))
        c = np.median(p - q @ rot_z(theta)[:2, :2].T, axis=0)
        r = np.linalg.norm(p - q @ rot_z(theta)[:2, :2].T - c, axis=1) / sig
        scale = max(1.0, float(np.median(r)) / _RAYLEIGH_MEDIAN)
        inl = r < _INLIER_NSIGMA * scale
        for _ in range(4):  # weighted Procrustes on the inliers, then re-select them
            if inl.sum() < self.min_fixes:
                return None
            theta, info, r, scale = _procrustes(p, q, sig, inl)
            new = r < _INLIER_NSIGMA * scale
            if np.array_equal(new, inl):
                break
            inl = new
        else:
            if inl.sum() < self.min_fixes:
                return None
            theta, info, r, scale = _procrustes(p, q, sig, inl)
        k = np.flatnonzero(inl)
        if float(dist[np.ix_(k, k)].max()) < self.min_baseline_m:
            return None
        return _Fit(wrap_pi(theta), scale / math.sqrt(info), len(k), n - len(k), window[-1].t)


def gate(prior: tuple[float, float], fit: _Fit, confident_rad: float) -> tuple[bool, float]:
    """(accepted, innovation [rad]) of a window's fit against a filter's prediction (mean [rad],
    variance [rad^2]): rejected only once the filter is confident (sigma below
    ``confident_rad``) and the fit is more than 3 sigmas of both away."""
    innov = wrap_pi(fit.theta - prior[0])
    confident = math.sqrt(prior[1]) < confident_rad
    far = abs(innov) > _GATE_NSIGMA * math.sqrt(prior[1] + fit.sigma**2)
    return not (confident and far), innov


def accept(st, fit: _Fit) -> None:
    """Book a window the filter took (``st``: x, var, t_filter, windows, rejected_in_row, accepted)."""
    st.accepted.append(fit)
    st.rejected_in_row = 0
    st.t_filter = fit.t
    st.windows += 1


def gated_update(
    st, prior: tuple[float, float], fit: _Fit, confident_rad: float, what: str
) -> None:
    """A random-walk filter's update by one window fit: ``st`` (a :class:`_Segment` or alike:
    x, var, t_filter, windows, rejected_windows, rejected_in_row, accepted) from ``prior``, its
    prediction at the fit's time. A fit the gate rejects is dropped; the third in a row restarts
    the filter there and forgets the windows before it. ``what`` names the filter in the log."""
    ok, innov = gate(prior, fit, confident_rad)
    if not ok:
        st.rejected_windows += 1
        st.rejected_in_row += 1
        log.info(
            "%s: window to %s rejected (%.2f deg, %.1f deg from %.2f)",
            what,
            fit.t,
            math.degrees(fit.theta),
            math.degrees(innov),
            math.degrees(prior[0]),
        )
        if st.rejected_in_row < _RESTART_AFTER:
            return
        log.warning(
            "%s: %d windows in a row disagree, restarted at %.2f deg",
            what,
            st.rejected_in_row,
            math.degrees(fit.theta),
        )
        st.x, st.var = fit.theta, fit.sigma**2
        st.accepted = []  # the earlier windows disagree with what follows: dropped
    else:
        gain = prior[1] / (prior[1] + fit.sigma**2)
        st.x, st.var = wrap_pi(prior[0] + gain * innov), (1.0 - gain) * prior[1]
    accept(st, fit)


def robust_angle_mean(
    samples: list[tuple[GpsTime, float, float]], min_samples: int, floor_rad: float
) -> _Fit | None:
    """Robust weighted mean of angle samples (time, angle [rad], 1-sigma [rad]) in time order: the
    circular mean as reference, the median as start, inliers within 3.5 (scaled) sigmas, then the
    weighted mean with its sigma scaled by sqrt(chi2 / dof) (at least 1) and floored at
    ``floor_rad``. None with fewer than ``min_samples`` samples or inliers. The fit's time is the
    last sample's."""
    n = len(samples)
    if n < min_samples:
        return None
    a = np.array([d[1] for d in samples])
    sig = np.array([d[2] for d in samples])
    ref = float(np.angle(np.sum(np.exp(1j * a))))
    r = np.angle(np.exp(1j * (a - ref)))
    med = float(np.median(r))
    scale = max(1.0, float(np.median(np.abs(r - med) / sig)) / 0.6745)
    inl = np.abs(r - med) < _INLIER_NSIGMA * scale * sig
    if inl.sum() < min_samples:
        return None
    w = 1.0 / sig[inl] ** 2
    mean = float(np.sum(w * r[inl]) / np.sum(w))
    chi2 = float(np.sum(w * (r[inl] - mean) ** 2))
    k = int(inl.sum())
    scale = max(1.0, math.sqrt(chi2 / max(k - 1, 1)))
    sigma = max(scale / math.sqrt(float(np.sum(w))), floor_rad)
    return _Fit(wrap_pi(ref + mean), sigma, k, n - k, samples[-1][0])


def _procrustes(
    p: np.ndarray, q: np.ndarray, sig: np.ndarray, inl: np.ndarray
) -> tuple[float, float, np.ndarray, float]:
    """Weighted 2D rigid fit ``p ~ Rz(theta) q + c`` on the rows ``inl``: (theta [rad], angle
    information sum w |q - q_mean|^2 [1/rad^2 at unit scale], normalised residuals |r|/sigma of
    every row, residual scale sqrt(chi2 / dof) floored at 1)."""
    w = 1.0 / sig[inl] ** 2
    pc, qc = np.average(p[inl], axis=0, weights=w), np.average(q[inl], axis=0, weights=w)
    a, b = q[inl] - qc, p[inl] - pc
    theta = math.atan2(
        float(np.sum(w * (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]))),
        float(np.sum(w * np.sum(a * b, axis=1))),
    )
    r = np.linalg.norm(p - (q - qc) @ rot_z(theta)[:2, :2].T - pc, axis=1) / sig
    dof = 2 * int(inl.sum()) - 3
    scale = max(1.0, math.sqrt(float(np.sum(r[inl] ** 2)) / dof))
    return theta, float(np.sum(w * np.sum(a * a, axis=1))), r, scale


def _rts_smooth(fits: list[_Fit], walk_var_per_s: float) -> tuple:
    """(first fit time, times [s from it], offsets [rad, unwrapped], sigmas [rad]) of a random-walk
    Kalman filter over the window fits in time order, smoothed backwards (RTS)."""
    fits = sorted(fits, key=lambda f: (f.t.week, f.t.tow))
    t0 = fits[0].t
    ts = np.array([f.t - t0 for f in fits])
    z = np.unwrap(np.array([f.theta for f in fits]))
    r = np.array([f.sigma**2 for f in fits])
    n = len(fits)
    xf, pf, xp, pp = np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n)
    for k in range(n):
        if k == 0:
            xp[k], pp[k] = z[0], 1e6
        else:
            xp[k], pp[k] = xf[k - 1], pf[k - 1] + walk_var_per_s * max(ts[k] - ts[k - 1], 0.0)
        g = pp[k] / (pp[k] + r[k])
        xf[k], pf[k] = xp[k] + g * (z[k] - xp[k]), (1.0 - g) * pp[k]
    xs, ps = xf.copy(), pf.copy()
    for k in range(n - 2, -1, -1):
        c = pf[k] / pp[k + 1] if pp[k + 1] > 0 else 0.0
        xs[k] = xf[k] + c * (xs[k + 1] - xp[k + 1])
        ps[k] = pf[k] + c * c * (ps[k + 1] - pp[k + 1])
    return t0, ts, xs, np.sqrt(np.maximum(ps, 0.0))


class SmoothedGnssHeading:
    """The heading of a :class:`GnssAlignedHeading` after a whole pass: odometry yaw + the
    smoothed offset of t's segment (linear between window times, constant beyond the first and
    last) - mount yaw. Learns nothing (no ``add_fix``): a second pass replays with it."""

    simulated: bool = False

    def __init__(self, aligned: GnssAlignedHeading, offsets: dict) -> None:
        self.segments = aligned.segments
        self.mount_yaw_rad = aligned.mount_yaw_rad
        self._aligned = aligned
        self._offsets = offsets  # segment -> (first time, t_s from it, offsets [rad], sigmas [rad])
        self.description = (
            "heading from the LiDAR odometry yaw aligned to GNSS over the whole recording (a first pass "
            "learns the offset online, an RTS smoother spreads it over the drive; no compass, no truth): "
            + aligned.description
        )

    def reset(self) -> None:
        """Nothing to forget: fixed after the first pass."""

    def _offset(self, t: GpsTime) -> tuple[int, float, float] | None:
        i = self._aligned._segment_index(t)
        if i is None or i not in self._offsets:
            return None
        t0, ts, xs, ps = self._offsets[i]
        s = t - t0
        return i, float(np.interp(s, ts, xs)), float(np.interp(s, ts, ps))

    def covers(self, t: GpsTime) -> bool:
        found = self._offset(t)
        return found is not None and found[2] < self._aligned.max_offset_sigma_rad

    def heading_enu(self, t: GpsTime) -> float:
        found = self._offset(t)
        if found is None or not found[2] < self._aligned.max_offset_sigma_rad:
            return math.nan
        i, theta, _ = found
        yaw = self.segments[i].pose_at(t)[1]
        return wrap_pi(yaw + theta - self.mount_yaw_rad) if math.isfinite(yaw) else math.nan

    def offset_deg(self, t: GpsTime) -> float:
        found = self._offset(t)
        return math.degrees(wrap_pi(found[1])) if found is not None else math.nan

    def report(self) -> dict[str, float]:
        return self._aligned.report()

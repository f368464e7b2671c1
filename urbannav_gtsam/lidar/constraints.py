"""The LiDAR constraint front-end: what the LiDAR says about one epoch, for the factor graph.

It is fed the LiDAR messages as they arrive (``add_scan``: KISS-ICP registers it, a keyframe is
made at the keyframe rate and its walls fitted; ``add_pose``: a precomputed odometry pose;
``add_heading``: a compass reading) and asked, per epoch, for one :class:`LidarRecord`:

* ``odometry``: the odometry step from the previous epoch, rotated to ENU by the heading (the
  paper's eq. 10) and to ECEF (eq. 11), with its covariance (widened along axes ICP could not
  see, and to match the Doppler velocity with ``lidar.doppler_check``; before any heading is
  known only a short step, ``lidar.unaligned_step_max_m``, its unknown direction as variance),
  or None when the odometry does not cover the step or the gate against two clean fixes
  dropped it;
* ``odometry_heading``: with ``lidar.heading_state``, how that step depends on the heading it
  was turned with (``records.StepHeading``), for the graph's heading correction state;
* ``position``: an accepted map match (eqs. 15-16) or None;
* ``loops``: loop closures against older keyframes.

``settled(t, now)`` says whether every LiDAR stream has arrived far enough past ``t`` for the
record of an epoch at ``t`` to be final (the navigator waits for it).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..geodesy import ecef_to_lla, enu_rotation
from ..records import (
    SECONDS_PER_WEEK,
    GpsTime,
    Heading,
    LidarPose,
    PseudorangeSet,
    StepHeading,
)

log = logging.getLogger("urbannav_gtsam.lidar")


@dataclass
class LidarRecord:
    """The LiDAR constraints of one epoch (see the module docstring). ECEF [m], [m^2]."""

    odometry: tuple[np.ndarray, np.ndarray] | None = None
    # with lidar.heading_state: how the step depends on its heading (the graph's state)
    odometry_heading: StepHeading | None = None
    position: tuple[np.ndarray, np.ndarray] | None = None
    loops: list | None = None
    view: Any = None  # what the map matcher saw (``lidar.view.LidarView``) for the viewer
    open_sky: bool = False  # the epoch's single-point fix is clean (the odometry gate's test)


def horizontal_miss(
    step_ecef_m: np.ndarray, reference_ecef_m: np.ndarray, at_ecef_m: np.ndarray
) -> tuple[float, float]:
    """Horizontal length [m] of ``step - reference`` and of ``reference`` (ECEF vectors), the
    vertical taken as the geocentric direction of ``at`` (ample for a gate of metres)."""
    up = np.asarray(at_ecef_m, float) / np.linalg.norm(at_ecef_m)
    miss = np.asarray(step_ecef_m, float) - np.asarray(reference_ecef_m, float)
    ref = np.asarray(reference_ecef_m, float)
    return float(np.linalg.norm(miss - (miss @ up) * up)), float(
        np.linalg.norm(ref - (ref @ up) * up)
    )


class LidarConstraints:
    """See the module docstring. ``lidar``: the ``pipeline.LidarInputs`` (odometry, heading,
    mount yaw); ``keyframes`` / ``keyframe_maker``: the keyframe index and the maker that fills
    it from scans (None without map matching and loop closure); ``map_frontend``, ``loops``:
    the map matcher and loop closer over the keyframes (or None); ``frame``: the local ENU frame
    of the keyframes (``geodesy.LocalFrame``); ``fixes``: the navigator's ``FixMonitor``."""

    def __init__(
        self, cfg, lidar, keyframes, keyframe_maker, map_frontend, loops, frame, fixes
    ) -> None:
        self.cfg = cfg
        self.lidar = lidar
        self.keyframes = keyframes
        self.keyframe_maker = keyframe_maker
        self.map_frontend = map_frontend
        self.loops = loops
        self.frame = frame
        self.fixes = fixes
        self.doppler_check = None  # odometry covariance matched to the Doppler velocity
        check = cfg.lidar.doppler_check
        if check or (check is None and lidar.kind == "kiss_icp"):
            from .doppler_check import DopplerConsistency

            self.doppler_check = DopplerConsistency(
                cfg.lidar.doppler_check_memory_s, cfg.lidar.doppler_check_sigmas
            )
        self.degenerate_steps = 0  # odometry steps with an axis ICP could not observe
        self.gated_odometry = 0  # odometry steps dropped by the gate against clean fixes
        self.unaligned_steps = 0  # short odometry steps used before the heading was known
        self._segment_agreed: dict[int, int] = {}  # restarted segment -> steps in a row that agreed
        self._doppler = None  # (time, DopplerVelocity or None) of the last GNSS epoch
        self._scan_time: GpsTime | None = None  # the latest scan's time
        self.keyframe_seconds: list[float] = []  # time of each keyframe made [s] (for timing)
        # lidar.heading_state: per chain (segment), the offset and sigma [rad] it started from
        self._first_offset: dict[int, tuple[float, float]] = {}
        self._last_step = None  # (the step odometry() last returned, its StepHeading or None)

    # ---- the streams ---------------------------------------------------------------------------
    def add_scan(self, scan) -> None:
        """One raw scan: KISS-ICP registers it (when it is the odometry) and, at the keyframe
        rate, it becomes a keyframe whose walls are fitted."""
        self._scan_time = GpsTime(int(scan.week), float(scan.tow))
        odom = self.lidar.odometry
        if hasattr(odom, "add_scan"):
            odom.add_scan(scan)
        if self.keyframe_maker is not None:
            kf = self.keyframe_maker.offer(scan)
            if kf is not None:
                self.keyframes.add(kf)
                if self.map_frontend is not None:
                    self.map_frontend.fit_keyframe(kf)

    def add_pose(self, pose: LidarPose) -> None:
        odom = self.lidar.odometry
        if not hasattr(odom, "add_pose"):
            raise TypeError(f"the odometry is {self.lidar.kind}: a precomputed pose has no place")
        odom.add_pose(pose)

    def add_heading(self, heading: Heading) -> None:
        h = self.lidar.streamed_heading
        if h is None:
            return  # the heading comes from elsewhere (learned online, or simulated from truth)
        h.add_heading(heading)

    def settled(self, t: GpsTime, now: GpsTime) -> bool:
        """True when every LiDAR stream has arrived far enough past ``t`` (see the module
        docstring): the odometry covers ``t`` (plus what the heading alignment reads past it,
        ``odometry_lookahead_s``) or cannot any more, the compass has a reading at or after it,
        and a scan later than the keyframe window around it has arrived."""
        li = self.lidar
        ahead = float(getattr(li.compass, "odometry_lookahead_s", 0.0))
        t_odo = t.add(ahead) if ahead > 0 else t
        if not li.odometry.settled(t_odo, self._scan_time if li.kind == "kiss_icp" else now):
            return False
        if li.streamed_heading is not None and not li.streamed_heading.settled(t, now):
            return False
        if self.keyframe_maker is not None:
            off = self.keyframe_maker.max_offset_s
            if self._scan_time is None or self._scan_time - t <= off:
                return False
        return True

    def close(self) -> None:
        """The streams ended."""
        if hasattr(self.lidar.odometry, "close"):
            self.lidar.odometry.close()

    # ---- per epoch -----------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the Doppler history and the held headings (a new pass)."""
        self._doppler = None
        self._first_offset.clear()
        self._last_step = None

    def new_graph(self, t: GpsTime, fix_ecef_m: np.ndarray) -> None:
        """A new factor graph starts at ``t``: loop closures start again with it, and a held
        heading from the alignment's offset now."""
        self._first_offset.clear()
        if self.loops is not None:
            self.loops.reset()
            self.loops.close(0, t, self.frame.to_enu(np.asarray(fix_ecef_m, float)), None)

    def epoch(
        self, graph, t: GpsTime, rx_ecef_m: np.ndarray, prs: PseudorangeSet | None
    ) -> LidarRecord:
        """The constraints for the epoch at ``t`` added to ``graph`` (a GNSS epoch ``prs``
        linearised at ``rx_ecef_m``, or None for an odometry-only epoch through a gap)."""
        last = graph.estimate()
        if prs is not None:
            doppler = self.doppler_velocity(prs, rx_ecef_m, last.time)
            odo = self.odometry(last.time, t, rx_ecef_m, doppler)
        else:
            odo = self.odometry(last.time, t, last.pos_ecef_m)
        odo = self.gate_odometry(graph, t, odo)
        rec = LidarRecord(
            odometry=odo, odometry_heading=self.step_heading(odo), open_sky=self.open_sky(t)
        )
        rec.position, rec.view = self.map_match(graph, t, odo)
        rec.loops = self.loop_closure(graph, t, odo)
        return rec

    def open_sky(self, t: GpsTime) -> bool:
        """This epoch (at ``t``) has a clean single-point fix by the odometry gate's test: at
        least ``lidar.odometry_gate_min_satellites``, residual RMS at most
        ``odometry_gate_max_rms_m`` (what may teach the map correction, ``fgo.map_error``)."""
        fix = self.fixes.last if self.fixes is not None else None
        lc = self.cfg.lidar
        return (
            fix is not None
            and abs(fix.time - t) < 1e-3
            and fix.n_sats >= lc.odometry_gate_min_satellites
            and fix.rms_m <= lc.odometry_gate_max_rms_m
        )

    def map_match(self, graph, t: GpsTime, odometry):
        """The map-matching position measurement at ``t`` (ECEF [m], 3x3 [m^2]) or None, and
        what the matcher saw (or None).

        Searched around the last estimate moved on by the odometry (else by its velocity), with
        its sigma grown by ``map_matching.matching.search_sigma_min_m``; the online iSAM2 estimate
        carries no sigma (NaN), and then the search spreads to ``search_sigma_max_m``."""
        if self.map_frontend is None:
            return None, None
        last = graph.estimate()
        step = odometry[0] if odometry is not None else last.vel_ecef_mps * (t - last.time)
        sig = np.hypot(
            np.asarray(last.sigma_enu_m, float),
            self.cfg.lidar.map_matching.matching.search_sigma_min_m,
        )
        return self.map_frontend.match(t, last.pos_ecef_m + step, last.vel_ecef_mps, sig)

    def loop_closure(self, graph, t: GpsTime, odometry) -> list | None:
        """Loop closures (earlier epoch, ECEF delta [m], ECEF covariance [m^2]) for the epoch at ``t``."""
        if self.loops is None:
            return None
        last = graph.estimate()
        pred = last.pos_ecef_m + (
            odometry[0] if odometry is not None else last.vel_ecef_mps * (t - last.time)
        )

        def old_positions(ks: list[int]) -> np.ndarray:
            return self.frame.to_enu(graph.positions(ks))

        found = self.loops.close(graph.num_epochs, t, self.frame.to_enu(pred), old_positions)
        if found is None:
            return None
        j, delta_enu, cov_enu = found
        r = self.frame.rotation  # ECEF -> ENU
        return [(j, r.T @ delta_enu, r.T @ cov_enu @ r)]

    def gate_odometry(self, graph, t: GpsTime, odometry):
        """The odometry step to ``t``, or None when two clean single-point fixes (the previous
        epoch's and this one's, independent of the graph) moved differently: horizontally by more
        than ``lidar.odometry_gate_m`` + ``odometry_gate_fraction`` of the fixes' motion (an ICP
        stuck at no motion on far, sparse facades; a restart from rest)."""
        if odometry is None or self.cfg.lidar.odometry_gate_m is None:
            return odometry
        lc = self.cfg.lidar
        t0 = graph.estimate().time
        seg = getattr(self.lidar.odometry, "segment_index", lambda _t: 0)(t0)
        if seg >= 1 and self._segment_agreed.get(seg, 0) < lc.restart_agree_steps:
            # KISS-ICP restarted after a gap (on far, sparse facades it can report no motion for
            # long): its steps must agree with the estimate's own velocity until a few in a row do
            last = graph.estimate()
            miss_h, moved_h = horizontal_miss(
                odometry[0], last.vel_ecef_mps * (t - last.time), last.pos_ecef_m
            )
            if miss_h > lc.odometry_gate_m + lc.odometry_gate_fraction * moved_h:
                self._segment_agreed[seg] = 0
                self.gated_odometry += 1
                log.info(
                    "odometry step to %s dropped: KISS-ICP restarted and its step is %.1f m from the motion "
                    "model (%.1f m)",
                    t,
                    miss_h,
                    moved_h,
                )
                return None
            self._segment_agreed[seg] = self._segment_agreed.get(seg, 0) + 1
        pair = self.fixes.pair(t0, t) if self.fixes is not None else None
        if pair is None:
            return odometry  # no clean pair of fixes over this step: nothing to check against
        prev, cur = pair
        if (
            min(prev.n_sats, cur.n_sats) < lc.odometry_gate_min_satellites
            or max(prev.rms_m, cur.rms_m) > lc.odometry_gate_max_rms_m
        ):
            return odometry  # canyon fixes (NLOS) would drop good odometry: only open-sky fixes judge it
        miss_h, moved_h = horizontal_miss(
            odometry[0], cur.pos_ecef_m - prev.pos_ecef_m, cur.pos_ecef_m
        )
        if miss_h <= lc.odometry_gate_m + lc.odometry_gate_fraction * moved_h:
            return odometry
        self.gated_odometry += 1
        log.info(
            "odometry step to %s dropped: %.1f m from the motion of two clean fixes (%.1f m)",
            t,
            miss_h,
            moved_h,
        )
        return None

    def doppler_velocity(self, prs: PseudorangeSet, rx_ecef_m: np.ndarray, step_start: GpsTime):
        """This epoch's Doppler velocity in ENU (``lidar.doppler_check``), averaged with the previous
        GNSS epoch's when that one is at ``step_start``: the odometry's step is a mean over the step."""
        if self.doppler_check is None:
            return None
        from .doppler_check import DopplerVelocity, doppler_velocity_at

        dk = self.cfg.fgo.doppler_kernel  # the graph's own: an NLOS range rate weighs as little
        cur = doppler_velocity_at(prs, rx_ecef_m, cauchy_k=dk.k if dk.kind != "none" else None)
        prev, self._doppler = self._doppler, (prs.time, cur)
        if cur is None or prev is None or prev[1] is None or abs(step_start - prev[0]) > 1e-3:
            return cur
        return DopplerVelocity(
            0.5 * (cur.vel_enu_mps + prev[1].vel_enu_mps), 0.25 * (cur.cov_enu + prev[1].cov_enu)
        )

    def odometry(
        self, t0, t1, rx_ecef_m: np.ndarray, doppler=None
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """LiDAR odometry from t0 to t1 in ECEF (translation [m], 3x3 covariance [m^2]), or None.

        The odometry's translation is rotated to ENU with the heading at t0 (the paper's eq. 10)
        and to ECEF at the receiver's latitude/longitude (eq. 11); with ``lidar.heading_state``
        turned back to the heading's first offset, its dependence on the graph's heading state
        kept for ``step_heading``. With the Doppler check on
        (``lidar.doppler_check``), the step's covariance is matched to the Doppler velocity: a step
        that disagrees with it by more than both claim gets the excess as variance along the
        disagreement (see ``lidar/doppler_check.py``).
        """
        from .odometry import odometry_delta_enu, rot_z, unaligned_step

        li = self.lidar
        if not li.odometry.covers(t0, t1):
            return None
        lc = self.cfg.lidar
        delta_enu, _ = odometry_delta_enu(
            li.odometry, li.compass, t0, t1, mount_yaw_rad=li.mount_yaw_rad, level=li.level
        )
        turn, held = self._held_heading(t0) if np.all(np.isfinite(delta_enu)) else (0.0, None)
        delta_enu = rot_z(turn) @ delta_enu
        unaligned = None
        if not np.all(np.isfinite(delta_enu)):  # no heading yet: only a short step says anything
            unaligned = unaligned_step(li.odometry, t0, t1, lc.unaligned_step_max_m, li.level)
            if unaligned is None:
                return None
            delta_enu = unaligned[0]
        path_m = li.odometry.delta(t0, t1)[2]
        sh = float(np.hypot(lc.sigma_m, lc.sigma_fraction * path_m))
        cov_enu = np.diag([sh**2, sh**2, max(li.vertical_sigma_m, sh) ** 2])
        if unaligned is not None:  # its unknown direction as horizontal variance
            cov_enu = cov_enu + unaligned[1]
            self.unaligned_steps += 1
        elif hasattr(li.odometry, "degenerate_axes"):  # ICP blind along some axis
            axes = li.odometry.degenerate_axes(t0, t1, lc.icp.degeneracy_ratio)
            if len(axes):
                yaw_offset = odometry_delta_enu(li.odometry, li.compass, t0, t1, li.mount_yaw_rad)[
                    1
                ]
                for a in axes:
                    u = rot_z(yaw_offset + turn) @ a
                    cov_enu = cov_enu + lc.icp.degenerate_sigma_m**2 * np.outer(u, u)
                self.degenerate_steps += 1
        if self.doppler_check is not None:
            cov_enu = self.doppler_check.widen(
                t1.week * SECONDS_PER_WEEK + t1.tow, delta_enu, cov_enu, t1 - t0, doppler
            )
        lat, lon, _ = ecef_to_lla(np.asarray(rx_ecef_m, float))
        r = enu_rotation(float(lat), float(lon))  # ECEF -> ENU
        step = (r.T @ delta_enu, r.T @ cov_enu @ r)
        heading = None
        if held is not None:
            lever = r.T @ np.array([-delta_enu[1], delta_enu[0], 0.0])  # up x step
            heading = StepHeading(held[0], lever, held[1], li.compass.offset_walk_rad_per_sqrt_s)
        self._last_step = (step, heading)
        return step

    def _held_heading(self, t0: GpsTime) -> tuple[float, tuple[int, float] | None]:
        """With ``lidar.heading_state`` and a heading learnt online (``offset_at``: the odometry
        yaw aligned to GNSS, a compass's learnt bias): the turn [rad] from its current offset
        of t0's segment back to the offset it had at the segment's first step (the graph's
        heading state carries what is learnt since: ``factors.odometry``), and (chain, prior
        sigma [rad]) of that state; else (0, None)."""
        li = self.lidar
        offset_at = getattr(li.compass, "offset_at", None)
        if not self.cfg.lidar.heading_state or offset_at is None:
            return 0.0, None
        if li.kind == "kiss_icp" and getattr(li.compass, "follows_odometry_yaw", False):
            # the heading is KISS-ICP's own yaw plus the offset, so the offset carries ICP's yaw
            # error, which jumps by 1-2.5 deg at turns and in the covered alley (the simulator):
            # not the slow walk the state assumes, and over 10 seeds the online 2D went from
            # 1.61 to 2.30 m at the median with it; the steps take the alignment's heading
            return 0.0, None
        now = offset_at(t0)
        if now is None:
            return 0.0, None
        seg, theta, sigma = now
        first = self._first_offset.setdefault(seg, (theta, sigma))
        return first[0] - theta, (seg, first[1])

    def step_heading(self, odometry) -> StepHeading | None:
        """The heading dependence (``records.StepHeading``) of the step ``odometry`` last
        returned, or None (no heading state, or another step)."""
        last = getattr(self, "_last_step", None)
        if odometry is None or last is None or last[0] is not odometry:
            return None
        return last[1]

    # ---- counts --------------------------------------------------------------------------------
    def faults(self) -> dict[str, int]:
        """LiDAR and compass faults so far (counts; see ``pipeline.fault_report``)."""
        li = self.lidar
        out: dict[str, int] = {}
        report = getattr(li.odometry, "report", None)
        if report is not None:
            for reason, n in report.skipped.items():
                out[f"lidar scans: {reason}"] = n
            out["lidar: degenerate steps (ICP blind along an axis)"] = self.degenerate_steps
        out[
            "lidar: odometry steps dropped (disagree with clean fixes or, after a restart, the motion model)"
        ] = self.gated_odometry
        out["compass: readings rejected"] = getattr(li.compass, "rejected", 0)
        out["lidar: short odometry steps used before the heading was known"] = self.unaligned_steps
        out["lidar: odometry steps widened to match the Doppler velocity"] = (
            self.doppler_check.widened_steps if self.doppler_check is not None else 0
        )
        return {k: v for k, v in out.items() if v}

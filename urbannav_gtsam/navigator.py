"""The streaming core: ``Navigator(cfg, context)`` takes one time-ordered message at a time.

``push(msg)`` accepts a ``GnssEpoch``, a raw LiDAR scan (``lidar.scan_format.LidarScan`` or any
object with ``week``, ``tow`` and sensor-frame ``points``), a precomputed ``LidarPose``, a
``Heading`` or a ``Barometer``, the moment it arrives, and returns the estimate published during the call, if
any; ``estimate()`` and ``covariance()`` give the latest; ``finish()`` ends the stream and
returns the :class:`~urbannav_gtsam.pipeline.ReplayResult` (the final smoother's trajectory).

Inside, a few named steps, in the spirit of ``KissICP.register_frame``:

1. the LiDAR constraint front-end (``lidar.constraints``) takes each LiDAR message: KISS-ICP
   registers each scan as it arrives, a keyframe is made once a second and its walls fitted;
2. a GNSS epoch waits until the LiDAR streams have arrived up to its time (a scan or pose that
   comes late, stamped before the epoch, is applied, not dropped; ``lidar.stream_wait_s`` bounds
   the wait), and for the barometer readings of its window (``vertical.BarometerFrontEnd``: the
   readings within ``barometer.window_s`` of the epoch, before and after, fitted by a line and
   taken at the epoch's time; at most ``barometer.wait_s``), and is stepped at the next push (a scan's own work and an epoch's step are never
   one call); then
3. the fix monitor (``fix_monitor``) checks the epoch's clean single-point fix (divergence, the
   odometry gate, the heading alignment),
4. the GNSS front-end corrects the pseudoranges at the predicted position and the building map
   classifies them (NLOS),
5. the LiDAR front-end returns the epoch's record (odometry, map-match position, loop closures),
6. the estimator (``estimator.estimators``: WLS, EKF or the factor graph) adds it, and
7. the integrity gate decides whether the estimate is published.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from dataclasses import replace

import numpy as np

from .config import RunConfig
from .context import NavContext
from .estimator.estimators import Estimator, make_estimator
from .geodesy import sigma_enu
from .gnss.frontend import GnssFrontEnd
from .gnss.wls import first_fix
from .integrity import RESIDUALS, SOLVER, Failure, IntegrityGate
from .lagged import LagRecorder
from .lidar.constraints import LidarConstraints, LidarRecord
from .pipeline import (
    ReplayResult,
    calibration_warnings,
    fault_report,
    make_keyframes,
    make_lidar_odometry,
    make_map_frontend,
    make_nlos_stage,
)
from .protection import NO_GNSS_MOTION_MODEL, NO_GNSS_ODOMETRY, k_factors, label, refused
from .records import Barometer, Estimate, GnssEpoch, GpsTime, Heading, LidarPose, PseudorangeSet
from .sinks import EpochRecord
from .vertical import BarometerFrontEnd, resolve_platform

log = logging.getLogger("urbannav_gtsam.navigator")


def _key(t: GpsTime) -> tuple[int, float]:
    return (t.week, round(t.tow, 6))


class Navigator:
    """See the module docstring. ``cfg``: a ``RunConfig``; ``context``: the ``NavContext``
    (what is known before the first message). Raises ``DatasetError`` when the config needs
    something the context says the recording lacks (a building map, LiDAR odometry)."""

    def __init__(
        self,
        cfg: RunConfig,
        context: NavContext,
        lidar_from: Navigator | None = None,
        heading=None,
    ) -> None:
        """``lidar_from``: a finished navigator over the same messages whose LiDAR front-end
        (odometry, heading, keyframes and their walls) this one takes over, reset, instead of
        registering the scans again (a second pass; it then needs only the GNSS epochs).
        ``heading``: with ``lidar_from``, a heading source used instead of the one taken over
        (the smoothed-heading pass: ``lidar_from.smoothed_heading()``)."""
        t0 = time.perf_counter()
        self.cfg = cfg
        self.context = context
        gnss_cfg = cfg.gnss
        if context.atmosphere_free:
            gnss_cfg = gnss_cfg.model_copy(update={"tropo": "none", "iono": "none"})
            log.info(
                "dataset %s has no atmosphere in its pseudoranges: iono and tropo models off",
                context.name,
            )
        self.frontend = GnssFrontEnd(gnss_cfg, context.iono_params)
        self.nlos = make_nlos_stage(cfg, context) if cfg.nlos.enabled else None
        self.reused_lidar = lidar_from is not None and lidar_from.lidar is not None
        if self.reused_lidar:
            if not lidar_from._finished:
                raise ValueError("lidar_from: the navigator must have finished its stream")
            self.lidar, self.keyframes, maker = lidar_from.lidar, lidar_from.keyframes, None
            if heading is not None:
                self.lidar = replace(self.lidar, compass=heading)
                if self.keyframes is not None:  # the keyframes turn to ENU with it too
                    self.keyframes.heading = getattr(heading, "unmonitored", None) or heading
            if hasattr(self.lidar.compass, "reset"):
                self.lidar.compass.reset()  # the heading monitor / online alignment start again
            self.map_frontend = lidar_from.map_frontend
            if self.map_frontend is not None:
                self.map_frontend.reset()  # counts and the particle generator from the start
        else:
            self.lidar = make_lidar_odometry(cfg, context) if cfg.lidar.enabled else None
            self.keyframes, maker = (
                make_keyframes(cfg, context, self.lidar) if self.lidar is not None else (None, None)
            )
            self.map_frontend = (
                make_map_frontend(cfg, context, self.keyframes, self.nlos)
                if self.keyframes is not None
                else None
            )
        self.loops = None
        if self.keyframes is not None and cfg.lidar.loop_closure.enabled:
            from .lidar.loop_closure import LoopCloser

            self.loops = LoopCloser(self.keyframes, cfg.lidar.loop_closure)
        from .fix_monitor import FixMonitor

        self.fixes = FixMonitor(
            cfg.divergence, self.frontend, self._learn_from_fix, self._learn_from_velocity
        )
        self._monitor = cfg.method != "wls" and (cfg.divergence.enabled or self.lidar is not None)
        self.lidar_constraints = None
        if self.lidar is not None:
            self.lidar_constraints = LidarConstraints(
                cfg,
                self.lidar,
                self.keyframes,
                maker,
                self.map_frontend,
                self.loops,
                self._local_frame(),
                self.fixes,
            )
        self._waits_for_lidar = (
            self.lidar is not None and cfg.method == "fgo" and not self.reused_lidar
        )
        self._wait_s = max(
            cfg.lidar.stream_wait_s,
            cfg.lidar.icp.max_gap_s
            + abs(self.lidar.odometry_time_offset_s if self.lidar is not None else 0.0)
            + 0.5,
        )
        # the platform (config, else the dataset's): speed limits and the vertical model
        self.platform = resolve_platform(cfg.platform, context.platform)
        self.baro = (
            BarometerFrontEnd(cfg.barometer)
            if cfg.barometer.enabled and context.barometer is not None and cfg.method == "fgo"
            else None
        )
        self.gate = IntegrityGate(cfg.integrity, self.platform)  # before publication
        self._k = k_factors(cfg.outputs.integrity_risk_per_epoch)  # protection-level factors
        first_pass = lidar_from is None and context.map_positions is None  # later: offline
        self.lags = LagRecorder(cfg.outputs.lags_s if first_pass else [], self._k)  # fixed lags
        self._setup_warnings = calibration_warnings(cfg, context)
        self.result = ReplayResult([], [])
        self._pending: deque[GnssEpoch] = deque()
        self._records: list[EpochRecord] = []
        self._est: Estimator | None = None  # the estimator stepping
        self._last_time: GpsTime | None = None  # the last published epoch
        self._now: GpsTime | None = None  # the latest message time
        self._failed: set[tuple[int, float]] = set()  # epochs that failed the gate
        self._failed_reason: str | None = None
        self._view = None  # what the LiDAR front-ends saw at the current epoch (for the sinks)
        self._step_t0 = 0.0
        self._published: Estimate | None = None
        self._finished = False
        self.setup_s = time.perf_counter() - t0  # the building map, the front-ends' set-up

    # ------------------------------------------------------------------ the public interface
    def push(self, msg) -> Estimate | None:
        """Take one message (see the module docstring); returns the estimate published while
        taking it, or None. A GNSS epoch waits for the LiDAR messages up to its time; the push
        after the one that completed them (any message, or ``finish``) steps it."""
        if self._finished:
            raise RuntimeError("the navigator has finished: make a new one for another stream")
        self._published = None
        self._drain(final=False)  # epochs that earlier LiDAR messages completed
        if isinstance(msg, GnssEpoch):
            t = msg.time
            self._pending.append(msg)
        elif isinstance(msg, Barometer):
            t = msg.time
            if self.baro is not None:
                self.baro.add(msg)
        elif self.reused_lidar:  # the LiDAR front-end has seen these already
            t = msg.time if hasattr(msg, "time") else GpsTime(int(msg.week), float(msg.tow))
        elif isinstance(msg, LidarPose):
            t = self._pose_time(msg.time)
            if self.lidar_constraints is not None and self.lidar.kind == "precomputed":
                self.lidar_constraints.add_pose(LidarPose(t, msg.position_m, msg.rotation))
        elif isinstance(msg, Heading):
            t = msg.time
            if self.lidar_constraints is not None:
                self.lidar_constraints.add_heading(msg)
        elif hasattr(msg, "points") and hasattr(msg, "tow"):
            t = GpsTime(int(msg.week), float(msg.tow))
            if self.lidar_constraints is not None:
                self.lidar_constraints.add_scan(msg)
        else:
            raise TypeError(
                "a message is a GnssEpoch, a LiDAR scan, a LidarPose, a Heading or a Barometer, "
                f"not {type(msg).__name__}"
            )
        if self._now is None or t - self._now > 0:
            self._now = t
        if isinstance(msg, (GnssEpoch, Barometer)):
            self._drain(final=False)
        # an epoch a LiDAR message completes is stepped at the next push: the scan's own work
        # (registration, keyframe, walls) and the epoch's step stay in separate calls
        return self._published

    def estimate(self) -> Estimate | None:
        """The latest published online estimate, or None before the first."""
        return self.result.online[-1] if self.result.online else None

    def covariance(self) -> np.ndarray | None:
        """3x3 ECEF position covariance [m^2] of the estimator's latest state, or None (no state;
        the factor graph's from iSAM2)."""
        if self._est is None:
            return None
        return self._est.covariance()

    def records(self) -> list[EpochRecord]:
        """The epoch records published since the last call (for sinks), oldest first."""
        out, self._records = self._records, []
        return out

    @property
    def pending(self) -> int:
        """GNSS epochs waiting for LiDAR messages."""
        return len(self._pending)

    def finish(self, interrupted: bool = False) -> ReplayResult:
        """End of the stream: the waiting epochs are processed (unless ``interrupted``), the
        factor graph's final solve runs, and the result is returned (its ``faults``,
        ``warnings`` and LiDAR statistics filled)."""
        if self._finished:
            return self.result
        self._finished = True
        result = self.result
        if self.lidar_constraints is not None and not self.reused_lidar:
            self.lidar_constraints.close()
        if interrupted:
            result.interrupted = True
            log.warning(
                "interrupted after %d epochs: finishing with what was processed", len(result.online)
            )
        else:
            self._drain(final=True)
        self.result.lagged = self.lags.out
        if self._est is not None:
            try:
                self._finish_estimator(self._est)
            except (RuntimeError, KeyboardInterrupt) as exc:
                if not result.interrupted:
                    raise
                log.warning(
                    "final solve after the interrupt failed (%s): writing the online estimates", exc
                )
                result.estimates = list(result.online)
        if self.lidar_constraints is not None:
            result.stats["lidar_faults"] = self.lidar_constraints.faults()
        if self.loops is not None:
            result.stats["loop_closure"] = self.loops.stats.as_dict()
            result.loop_candidates = list(self.loops.stats.candidates)
        if self.baro is not None:
            result.stats["barometer"] = {
                "readings": self.baro.readings,
                "epochs_with_reading": self.baro.used,
                "epochs_without_reading": self.baro.missed,
            }
        if self.map_frontend is not None:
            result.stats["map_matching"] = self.map_frontend.stats.as_dict()
            if self._est is not None and self._est.graph is not None:  # the last segment's
                result.stats["map_matching"]["map_correction"] = (
                    self._est.graph.map_correction_stats()
                )
            result.map_matches = list(self.map_frontend.stats.matches)
            result.building_map = self.map_frontend.map
        result.lidar = self.lidar
        result.keyframes = self.keyframes
        result.stats["setup_s"] = self.setup_s
        result.faults = fault_report(result, self.frontend)
        result.warnings.extend(self._setup_warnings + self._degradation_warnings())
        return result

    # ------------------------------------------------------------------ waiting for LiDAR
    def _pose_time(self, t: GpsTime) -> GpsTime:
        """A precomputed pose's stamp on the GPS time line (the resolved odometry time offset:
        ``lidar.odometry_time_offset_s``, a calibration file or the calibration pass)."""
        return t.add(self.lidar.odometry_time_offset_s) if self.lidar is not None else t

    def _ready(self, epoch: GnssEpoch) -> bool:
        if self.baro is not None and not self.baro.settled(epoch.time, self._now):
            return False
        if not self._waits_for_lidar:
            return True
        if self._now - epoch.time > self._wait_s:
            return True  # the LiDAR is late beyond reason: go on without what has not come
        return self.lidar_constraints.settled(epoch.time, self._now)

    def _drain(self, final: bool) -> None:
        while self._pending and (final or self._ready(self._pending[0])):
            self._process(self._pending.popleft())

    def _process(self, epoch: GnssEpoch) -> None:
        """One GNSS epoch through every step (the old replay loop's body)."""
        result, last_time = self.result, self._last_time
        if last_time is not None and epoch.time - last_time <= 0:
            result.skipped.append((str(epoch.time), "time does not increase"))
            log.warning(
                "epoch %s skipped: time does not increase (previous %s)", epoch.time, last_time
            )
            return
        t0 = time.perf_counter()
        stepping = self._est.graph if self._est is not None else None  # the factor graph's
        waited0 = stepping.resolve_wait_s if stepping is not None else 0.0
        try:
            estimate, self._est, self._last_time = self._epoch(epoch)
        except RuntimeError as exc:  # gtsam's IndeterminantLinearSystem and kin: restart
            self._fail(
                epoch.time, SOLVER, f"{type(exc).__name__}: {str(exc).splitlines()[0][:200]}"
            )
            self._finish_estimator(self._est)  # the estimator that was stepping
            estimate, self._est = None, None
        result.epoch_times_s.append(time.perf_counter() - t0)  # bridging and re-solves included
        # of which waiting for a periodic re-solve due at its merge lag
        result.epoch_waits_s.append(
            stepping.resolve_wait_s - waited0 if stepping is not None else 0.0
        )
        if estimate is None:
            return
        self._last_time = epoch.time
        self._published = estimate

    def _epoch(self, epoch: GnssEpoch):
        """Bridge a gap before the epoch, restart after a long gap or a divergence, step.
        Returns (estimate or None, estimator, last time)."""
        result, est, last_time = self.result, self._est, self._last_time
        if (
            est is not None
            and last_time is not None
            and self._bridge_gap(est, last_time, epoch.time)
        ):
            last_time = result.online[-1].time
        if (
            last_time is not None
            and epoch.time - last_time > self.cfg.dataset.max_gap_s
            and est is not None
        ):
            log.warning(
                "time jump of %.1f s before %s: estimator restarted",
                epoch.time - last_time,
                epoch.time,
            )
            result.stats["restarts_after_time_gap"] = (
                result.stats.get("restarts_after_time_gap", 0) + 1
            )
            self._finish_estimator(est)
            est = self._est = None
        self._step_t0 = time.perf_counter()
        if self._monitor:
            self.fixes.observe(epoch)
        if (
            est is not None
            and not est.stateless
            and self.fixes.diverged(est.predicted_position(epoch.time))
        ):
            log.warning(
                "estimate at %s diverged from %d clean single-point fixes in a row: estimator restarted",
                epoch.time,
                self.cfg.divergence.epochs,
            )
            result.stats["restarts_after_divergence"] = (
                result.stats.get("restarts_after_divergence", 0) + 1
            )
            self._finish_estimator(est)
            est = self._est = None
        estimate, est = self._step(est, epoch)
        return estimate, est, last_time

    def _bridge_gap(self, est: Estimator, last: GpsTime, nxt: GpsTime) -> bool:
        """Odometry-only epochs every ``dataset.bridge_step_s`` through a GNSS gap (factor graph
        with LiDAR): the graph carries on with odometry and the motion model instead of
        restarting; through a LiDAR gap as well, on the motion model alone, for up to
        ``lidar.max_coast_s``. True if any epoch was added."""
        step = self.cfg.dataset.bridge_step_s
        lc = self.lidar_constraints
        if (
            lc is None
            or not self.cfg.lidar.bridge_gaps
            or not est.takes_lidar
            or nxt - last <= 1.5 * step
        ):
            return False
        graph, result = est.graph, self.result
        added, coast = 0, 0.0
        t = last.add(step)
        while nxt - t > 0.5 * step:
            prev = graph.estimate()
            odo = lc.gate_odometry(graph, t, lc.odometry(prev.time, t, prev.pos_ecef_m))
            coast = 0.0 if odo is not None else coast + step
            if coast > self.cfg.lidar.max_coast_s:  # no odometry either: let the gap rule decide
                break
            rec = LidarRecord(odometry=odo, odometry_heading=lc.step_heading(odo))
            rec.position, rec.view = lc.map_match(graph, t, odo)
            rec.loops = lc.loop_closure(graph, t, odo)
            estimate = est.add(PseudorangeSet.empty(t), rec, baro=self._baro_at(t))
            label(
                estimate,
                self._k,
                coast_reason=NO_GNSS_ODOMETRY if odo is not None else NO_GNSS_MOTION_MODEL,
            )
            result.online.append(estimate)
            self.lags.record(estimate, graph, graph.num_epochs - 1)
            added += 1
            t = t.add(step)
        if added:
            result.stats["odometry_only_epochs"] = (
                result.stats.get("odometry_only_epochs", 0) + added
            )
            log.info("GNSS gap %s .. %s bridged with %d odometry-only epochs", last, nxt, added)
        return added > 0

    def _step(self, est: Estimator | None, epoch: GnssEpoch):
        result = self.result
        self._view = None
        if est is None or est.stateless:
            fix = first_fix(epoch, self.frontend)
            if fix is None:
                result.skipped.append((str(epoch.time), "no single-point fix"))
                return None, est
            prs = self.frontend.measurements(epoch, fix.pos_ecef_m)
            if prs is None:
                result.skipped.append((str(epoch.time), "too few satellites"))
                return None, est
            if self.nlos is not None:
                fix_sigma = sigma_enu(np.asarray(fix.covariance), fix.pos_ecef_m)
                prs = self._map_stage(prs, fix.pos_ecef_m, fix_sigma)
            new = make_estimator(self.cfg, self.platform, self.baro is not None)
            estimate = new.start(
                prs, fix, map_applied=self.nlos is not None, baro=self._baro_at(epoch.time)
            )
            if new.stateless:  # WLS: published as it is, nothing carried to the next epoch
                if not self._passes(estimate, new.residuals()):
                    return None, est
                result.estimates.append(estimate)
                result.online.append(estimate)
                self.lags.record(estimate)
                self._emit(epoch, prs, estimate)
                return estimate, est
            est = self._est = new
            if est.takes_lidar and self.lidar_constraints is not None:
                self.lidar_constraints.new_graph(epoch.time, fix.pos_ecef_m)
            self.gate.reset()  # a new estimator: its first fix may jump from the last one
        else:
            rx = est.predicted_position(epoch.time)
            prs = self.frontend.measurements(
                epoch, rx, min_satellites=self.cfg.gnss.min_satellites_tracking
            )
            if prs is None:
                result.skipped.append((str(epoch.time), "too few satellites"))
                return None, est
            if len(prs) < 4:
                result.stats["epochs_below_4_satellites"] = (
                    result.stats.get("epochs_below_4_satellites", 0) + 1
                )
            if self.nlos is not None:
                prs = self._map_stage(prs, rx, self._map_sigma(est))
            if est.takes_lidar and self.lidar_constraints is not None:
                rec = self.lidar_constraints.epoch(est.graph, epoch.time, rx, prs)
                self._view = rec.view
                estimate = est.add(prs, rec, baro=self._baro_at(epoch.time))
            else:
                estimate = est.add(prs, baro=self._baro_at(epoch.time))
        if not self._passes(estimate, est.residuals()):
            if self._failed_reason != RESIDUALS:
                self._finish_estimator(est)  # keep its earlier epochs; the failed one is left out
                return None, None  # the next epoch restarts from a fresh single-point fix
            return None, est  # residuals alone: not published; the estimator carries on
        if not est.smoother:
            result.estimates.append(estimate)
        result.online.append(estimate)
        graph = est.graph
        self.lags.record(estimate, graph, graph.num_epochs - 1 if graph is not None else None)
        self._emit(epoch, prs, estimate)
        return estimate, est

    # ------------------------------------------------------------------ steps
    def _baro_at(self, t: GpsTime) -> tuple[float, float] | None:
        """The barometer's (pressure altitude [m], sigma [m]) at ``t``, or None."""
        return self.baro.at(t) if self.baro is not None else None

    def _learn_from_fix(self, fix) -> None:
        """The online heading alignment learns from clean fixes (whoever holds the estimator)."""
        add_fix = getattr(self.lidar.compass, "add_fix", None) if self.lidar is not None else None
        if add_fix is not None:
            sig = sigma_enu(fix.covariance, fix.pos_ecef_m)
            add_fix(fix.time, self._local_frame().to_enu(fix.pos_ecef_m), float(np.mean(sig[:2])))

    def _learn_from_velocity(self, epoch: GnssEpoch, fix) -> None:
        """... and from the Doppler velocity's direction of travel at every single-point fix."""
        add_velocity = (
            getattr(self.lidar.compass, "add_velocity", None) if self.lidar is not None else None
        )
        if add_velocity is None:
            return
        wants = getattr(self.lidar.compass, "wants_velocity", None)
        if wants is not None:  # a learner that takes open-sky Doppler only
            rms = float(np.sqrt(np.mean(np.square(fix.residuals_m))))
            if not wants(int(fix.n_sats), rms):
                return
        from .lidar.self_calibration import doppler_velocity_at

        found = doppler_velocity_at(epoch, self.frontend, fix.pos_ecef_m)
        if found is not None:
            add_velocity(epoch.time, *found)

    def smoothed_heading(self):
        """After ``finish``: the heading aligned online to GNSS, smoothed over the whole stream,
        for a second pass (``lidar.heading_smoothed_pass``, factor graph with a smoothed output:
        the first seconds, before the alignment had seen motion, get their odometry too); None
        when there is none to smooth or the config wants no second pass."""
        lc, cfg = self.cfg.lidar, self.cfg
        smoothed = getattr(self.lidar.compass, "smoothed", None) if self.lidar else None
        if (
            not self._finished
            or smoothed is None
            or not lc.heading_smoothed_pass
            or cfg.method != "fgo"
            or cfg.fgo.output != "smoothed"
            or self.result.interrupted
        ):
            return None
        return smoothed()

    def _local_frame(self):
        """Local ENU frame of the keyframes and loop closures: the building map's, else the
        context's origin (else set from the first clean fix)."""
        if getattr(self, "_frame", None) is None:
            from .geodesy import LocalFrame

            if self.nlos is not None:
                self._frame = self.nlos.map.frame
            elif self.context.origin_ecef_m is not None:
                self._frame = LocalFrame(np.asarray(self.context.origin_ecef_m, float))
            else:
                return _LazyFrame(self)
        return self._frame

    def _passes(self, estimate: Estimate, residuals) -> bool:
        """True if the estimate may be published (``integrity.IntegrityGate``; ``residuals``:
        (residuals [m], systems or None) or None); else the epoch is recorded as failed."""
        label(estimate, self._k)  # status, reason, protection levels (the gate reads none)
        failed = self.gate.check(estimate, *(residuals or (None, None)))
        self._failed_reason = None if failed is None else failed[0]
        if failed is None:
            return True
        if _key(estimate.time) not in self._failed:
            self.result.refused_online.append(refused(estimate, failed[0], self._k))
        self._fail(estimate.time, *failed)
        return False

    def _fail(self, t: GpsTime, reason: str, detail: str) -> None:
        """Record an epoch that is not published: counted under ``reason`` in the faults."""
        key = _key(t)
        if key in self._failed:
            return
        self._failed.add(key)
        self.result.failures.append(Failure(t, reason, detail))
        self.result.skipped.append((str(t), reason))
        log.warning("epoch %s not published: %s (%s)", t, reason, detail)

    def _map_sigma(self, est: Estimator) -> np.ndarray | None:
        """ENU 1-sigma [m] the building map samples the last estimate within: the graph's own
        (model) sigma, not the online sigma scaled to cover the error (fgo.online_sigma) - the
        map stage's sample_sigma was tuned on it, and on TST the scaled one moved the smoothed
        gnss_fgo_nlos result from 3.35 to 3.47 m."""
        graph = getattr(est, "graph", None)
        if graph is not None and graph.num_epochs:
            model = graph.model_sigma_enu()
            if model is not None:
                return model
        return self.result.online[-1].sigma_enu_m if self.result.online else None

    def _map_stage(
        self, prs: PseudorangeSet, rx_ecef_m: np.ndarray, sigma_enu_m: np.ndarray | None
    ) -> PseudorangeSet:
        """Building-map NLOS handling at the position the front-end linearised around (or, on a
        second pass, where the context's smoothed track puts the epoch)."""
        looked_from = (self.context.map_positions or {}).get(_key(prs.time))
        if looked_from is not None:
            rx_ecef_m, sigma_enu_m = looked_from
        out, labels = self.nlos.apply(prs, rx_ecef_m, sigma_enu_m)
        self.result.visibility[_key(prs.time)] = (prs, labels)
        return out

    def _finish_estimator(self, est: Estimator | None) -> None:
        """Final solve of a factor graph; its trajectory, checked again by the integrity gate
        (the smoothed solution is a new claim), joins the result. A final solve that fails keeps
        the epochs published online."""
        result = self.result
        if est is None or not est.smoother or any(e is est.graph for e in result.estimators):
            return  # not a graph, or finished already
        graph = est.graph
        self.lags.flush(graph)  # epochs whose lag it did not reach: as it knows them now
        result.estimators.append(graph)
        try:
            graph.finish()
            traj = (
                graph.smoothed_trajectory()
                if self.cfg.fgo.output == "smoothed"
                else graph.online_trajectory()
            )
            labels = {
                _key(lab.time): (lab.residual_m, lab.system) for lab in graph.satellite_labels()
            }
        except RuntimeError as exc:
            log.warning(
                "final solve failed (%s): keeping the epochs published online",
                str(exc).splitlines()[0],
            )
            result.stats["final_solve_failures"] = result.stats.get("final_solve_failures", 0) + 1
            traj, labels = graph.online_trajectory(), {}
        gate = IntegrityGate(self.cfg.integrity, self.platform)
        online = {_key(e.time): e for e in result.online[-len(traj) :]} if traj else {}
        for e in traj:
            key = _key(e.time)
            if key in self._failed:
                continue
            was = online.get(key)  # a coast epoch stays one: the smoother had no GNSS either
            label(e, self._k, coast_reason=was.reason if was and was.status == "coast" else None)
            failed = gate.check(e, *labels.get(key, (None, None)))
            if failed is not None:
                result.refused.append(refused(e, failed[0], self._k))
                self._fail(e.time, *failed)
                continue
            result.estimates.append(e)

    def _emit(self, epoch: GnssEpoch, prs: PseudorangeSet, estimate: Estimate) -> None:
        if self.context.map_positions is not None:  # sinks see the online pass only
            return
        vis = self.result.visibility.get(_key(prs.time))
        spp = self.fixes.spp
        spp = spp[1] if spp is not None and abs(spp[0] - epoch.time) < 1e-6 else None
        self._records.append(
            EpochRecord(
                epoch, prs, estimate, vis, time.perf_counter() - self._step_t0, self._view, spp
            )
        )

    def _degradation_warnings(self) -> list[str]:
        """What made this run silently weaker than its config says (for the log and metrics.json)."""
        out = []
        result = self.result
        if self.nlos is not None and result.visibility:
            known = sum(
                int(np.sum(lab.visibility != "UNKNOWN")) for _, lab in result.visibility.values()
            )
            if known == 0:
                path = self.cfg.nlos.buildings or self.context.buildings
                out.append(
                    f"{path}: no mapped building within {self.cfg.nlos.coverage_radius_m:g} m of the trajectory "
                    f"at any epoch: the building map changed nothing ({self.cfg.name} ran as without a map); is "
                    "it the map of another place?"
                )
        return out


class _LazyFrame:
    """The local frame before one is known (no map, no origin): set at the first position."""

    def __init__(self, nav: Navigator) -> None:
        self.nav = nav

    def _set(self, pos_ecef_m):
        from .geodesy import LocalFrame

        p = np.asarray(pos_ecef_m, float).reshape(-1, 3)[0]
        self.nav._frame = LocalFrame(p)
        if self.nav.lidar_constraints is not None:
            self.nav.lidar_constraints.frame = self.nav._frame
        return self.nav._frame

    def to_enu(self, pos_ecef_m):
        return self._set(pos_ecef_m).to_enu(pos_ecef_m)

    @property
    def rotation(self):
        raise RuntimeError("no local frame yet")

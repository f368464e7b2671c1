"""Walk a dataset through the GNSS front-end into an estimator and hand each step to sinks.

Data flows one way: dataset records -> front-end (corrections, weights, masks, at the current
estimate) -> estimator -> ``Estimate`` records -> sinks and output files. The only loop back is
the current estimate, which the front-end linearises around; it never writes it.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from .config import RunConfig
from .datasets.base import Dataset, DatasetError
from .estimator.ekf import GnssEkf
from .estimator.fgo import FactorGraphEstimator
from .geodesy import ecef_to_lla, enu_rotation, sigma_enu
from .gnss.frontend import GnssFrontEnd
from .gnss.nlos import NlosStage
from .gnss.wls import first_fix, solve_wls, wls_velocity
from .integrity import RESIDUALS, SOLVER, Failure, IntegrityGate
from .records import (
    SECONDS_PER_WEEK,
    SPEED_OF_LIGHT,
    Estimate,
    GnssEpoch,
    GpsTime,
    PseudorangeSet,
)

log = logging.getLogger("urbannav_gtsam.pipeline")


@dataclass
class EpochRecord:
    """What one processed epoch hands to the sinks (viewer, live writers).

    ``measurements``: what the estimator used (after the building map, if any);
    ``visibility``: (measurements before the map stage, their ``VisibilityLabels``) or None;
    ``estimate``: the online estimate; ``step_time_s``: wall time of front-end + estimator [s];
    ``lidar``: what the LiDAR front-ends saw (``lidar.view.LidarView``), or None;
    ``spp_ecef_m``: the epoch's GPS-only single-point fix, the viewer's baseline, or None.
    """

    epoch: GnssEpoch
    measurements: PseudorangeSet
    estimate: Estimate
    visibility: tuple | None
    step_time_s: float
    lidar: Any = None
    spp_ecef_m: np.ndarray | None = (
        None  # the epoch's GPS-only single-point fix (ECEF [m]), if computed
    )


class Sink(Protocol):
    """Receives every processed epoch of the first (online) pass; ``on_finish`` gets the result.

    ``on_start(replay)`` and ``on_finish(result)`` are optional.
    """

    def on_epoch(self, record: EpochRecord) -> None: ...


@dataclass
class ReplayResult:
    """What a replay produced: the scored trajectory, the causal one, skips and timing."""

    estimates: list[Estimate]
    online: list[Estimate]
    skipped: list[tuple[str, str]] = field(default_factory=list)  # (time, reason)
    runtime_s: float = 0.0
    estimators: list[FactorGraphEstimator] = field(default_factory=list)
    stats: dict = field(default_factory=dict)
    # (week, tow) -> (measurements before the map stage, their visibility labels)
    visibility: dict = field(default_factory=dict)
    interrupted: bool = False  # stopped by Ctrl-C: the outputs cover the epochs processed
    lidar: Any = None  # the LidarInputs of the replay (for the point-cloud map), or None
    faults: dict = field(default_factory=dict)  # fault -> count, see fault_report()
    building_map: Any = (
        None  # the building map after the LiDAR wall updates (maps.BuildingMap), or None
    )
    map_matches: list = field(
        default_factory=list
    )  # accepted LiDAR map matches: (GpsTime, ECEF [m])
    loop_candidates: list = field(
        default_factory=list
    )  # every loop-closure attempt (lidar.loop_closure)
    keyframes: Any = None  # the replay's LiDAR keyframes (lidar.keyframes.KeyframeIndex), or None
    failures: list = field(
        default_factory=list
    )  # epochs not published (integrity.Failure), in time order
    warnings: list[str] = field(
        default_factory=list
    )  # results silently degraded (metrics.json "warnings")
    provenance: dict = field(
        default_factory=dict
    )  # what the estimator consumed, truth_in_loop (provenance.replay_provenance)


def make_nlos_stage(cfg: RunConfig, dataset: Dataset) -> NlosStage:
    """The building map around the dataset's origin and the NLOS stage over it."""
    from .maps import BuildingMap

    path = cfg.nlos.buildings or dataset.buildings
    if path is None:
        raise DatasetError(
            f"{dataset.name}: NLOS handling is enabled but there is no building map "
            "(set nlos.buildings in the config, or add buildings/*.kml to the dataset)"
        )
    if dataset.origin_ecef_m is None:
        raise DatasetError(f"{dataset.name}: no local origin for the building map")
    from .provenance import building_height_datum

    datum = building_height_datum(cfg, dataset)
    bmap = BuildingMap.from_file(
        Path(path),
        dataset.origin_ecef_m,
        height_offset_m=datum.value,
        ground_height_m=getattr(dataset, "building_ground_height_m", None),
        crop_radius_m=cfg.nlos.crop_radius_m,
    )
    log.info("building map %s: %d buildings around the origin", path, len(bmap))
    if len(bmap) == 0:
        log.warning(
            "building map %s: no building within %s m of the dataset's origin: NLOS handling will change "
            "nothing (is it the map of another place?)",
            path,
            cfg.nlos.crop_radius_m,
        )
    stage = NlosStage(cfg.nlos, bmap)
    stage.height_datum = datum  # for the run's provenance (inputs.calibration)
    return stage


def open_scan_source(path: Path, topic: str | None = None):
    """The scans under ``path`` in time order (the simulator's folder, a folder of PCD/PLY/KITTI
    files with ``times.txt``, or a ROS bag; see ``lidar.scan_files.open_scan_source``)."""
    from .lidar.scan_files import open_scan_source as open_source

    return open_source(path, topic)


@dataclass
class LidarInputs:
    """What the replay needs from the LiDAR front-end: an odometry (``covers``/``delta``/
    ``pose_at``/``rotation_at``), a heading source, the mount yaw [rad], whether steps are levelled
    first (see ``odometry_delta_enu``), and the vertical sigma per step [m]."""

    odometry: Any
    compass: Any
    mount_yaw_rad: float
    level: bool
    vertical_sigma_m: float
    kind: str
    scans: Path | None = None  # the dataset's raw scans used by map matching / loop closure
    calibration: dict = field(default_factory=dict)  # name -> self_calibration.CalibrationValue


def make_lidar_odometry(cfg: RunConfig, dataset: Dataset) -> LidarInputs:
    """The LiDAR odometry and heading for the dataset (see ``LidarConfig``).

    Odometry: the dataset's precomputed poses (UrbanNav ``lidar_odometry/``) or KISS-ICP on its
    raw scans (a simulated scenario's ``lidar/``). Its time offset and the mount yaw come from the
    config, a calibration file, the dataset, or the calibration pass over the recording
    (``lidar.self_calibration``; never the truth). Heading: the dataset's compass file, else the
    odometry's yaw aligned online to GNSS (``gnss_aligned``); one simulated from the truth only
    with ``lidar.oracle_heading`` (an ablation: the run is marked truth-in-the-loop).
    """
    from .lidar.compass import CompassFile
    from .lidar.odometry import PrecomputedOdometry
    from .lidar.self_calibration import resolve_lidar_calibration

    lc = cfg.lidar
    require_raw_scans(cfg, dataset)  # before any work: a preset that cannot run here says so
    folder = getattr(dataset, "path", None)
    precomputed = getattr(dataset, "lidar_odometry", None)
    scans = getattr(dataset, "lidar_scans", None)
    kind = lc.odometry
    if kind == "auto":
        kind = "precomputed" if precomputed is not None else "kiss_icp"
    if kind == "precomputed" and (precomputed is None or folder is None):
        raise DatasetError(
            f"{dataset.name}: LiDAR odometry 'precomputed' but the dataset has no lidar_odometry/"
        )
    calib = resolve_lidar_calibration(cfg, dataset, kind)
    if kind == "precomputed":
        odom = PrecomputedOdometry.from_urbannav(
            Path(folder), time_offset_s=calib["odometry_time_offset_s"].value
        )
    else:
        if scans is None:
            raise DatasetError(
                f"{dataset.name}: LiDAR is enabled but the dataset has neither lidar_odometry/ nor "
                "raw scans (lidar/sensor.json)"
            )
        from .lidar.icp_odometry import SegmentedOdometry, kiss_icp_odometry
        from .lidar.scan_format import ScanFileError

        try:
            segments, report = kiss_icp_odometry(open_scan_source(Path(scans)), lc.icp)
        except ScanFileError as exc:
            raise DatasetError(str(exc)) from exc
        if not segments:
            raise DatasetError(f"{scans}: no usable LiDAR scans ({report.skipped})")
        odom = SegmentedOdometry(segments, report)
        log.info(
            "KISS-ICP odometry: %d scans in %d segment(s), %.1f ms per scan, skipped %s",
            report.used,
            report.segments,
            report.ms_per_scan,
            report.skipped or "none",
        )
    compass_file = getattr(dataset, "compass", None)
    ckind = lc.compass
    if ckind == "auto":  # never the truth
        ckind = "dataset" if compass_file is not None else "gnss_aligned"
    level = lc.odometry_frame == "level" or (lc.odometry_frame == "auto" and kind == "kiss_icp")
    vertical = lc.icp.vertical_sigma_m if kind == "kiss_icp" else lc.vertical_sigma_m
    if lc.oracle_heading:
        from .lidar.compass import oracle_heading

        compass, calib["mount_yaw_deg"] = oracle_heading(
            dataset, calib["odometry_time_offset_s"].value, lc
        )
        log.warning("heading: ORACLE (truth in the loop): %s", compass.description)
    elif ckind == "gnss_aligned":  # no compass: the odometry's yaw, aligned online to GNSS
        from .lidar.heading_alignment import GnssAlignedHeading

        mount = float(np.radians(calib["mount_yaw_deg"].value))
        heading = GnssAlignedHeading(
            odom, mount_yaw_rad=mount, level=level, use_doppler=lc.heading_doppler
        )
        log.info("heading: %s", heading.description)
        return LidarInputs(odom, heading, mount, level, vertical, kind, calibration=calib)
    else:
        if compass_file is None:
            raise DatasetError(
                f"{dataset.name}: compass 'dataset' but the dataset has no compass file"
            )
        compass = CompassFile(Path(compass_file))
    if lc.compass_check_deg is not None:
        from .lidar.compass import HeadingMonitor

        compass = HeadingMonitor(compass, odom, lc.compass_check_deg)
    mount = float(np.radians(calib["mount_yaw_deg"].value))
    return LidarInputs(odom, compass, mount, level, vertical, kind, calibration=calib)


def require_raw_scans(cfg: RunConfig, dataset: Dataset) -> None:
    """Map matching and loop closure run on the dataset's own raw scans, never on scans made from
    the truth: a :class:`DatasetError` (exit 2) when they are on and the dataset has none."""
    lc = cfg.lidar
    if not (lc.map_matching.enabled or lc.loop_closure.enabled):
        return
    if getattr(dataset, "lidar_scans", None) is not None:
        return
    truth = getattr(getattr(dataset, "truth", None), "source", None) or "<the drive's truth>"
    city = getattr(dataset, "buildings", None) or "<its building map>"
    raise DatasetError(
        f"{dataset.name}: {cfg.name} needs raw LiDAR scans for map matching and loop closure and the "
        "dataset has none, and scans made from the truth never enter a replay of real data. Run "
        "lidar_gnss / lidar_gnss_nlos here, or simulate a drive with scans: urbannav simulate "
        f"--platform car --path {truth} --city {city} --out DIR"
    )


def scan_folder(cfg: RunConfig, dataset: Dataset) -> Path:
    """The dataset's raw scans for map matching and loop closure (see ``require_raw_scans``)."""
    require_raw_scans(cfg, dataset)
    return Path(dataset.lidar_scans)


def make_keyframes(
    cfg: RunConfig, dataset: Dataset, lidar: LidarInputs, nlos: NlosStage | None = None
):
    """One levelled scan per second (``lidar.keyframes``, turned to ENU by the heading at use) when
    map matching or loop closure needs them, else None. Sets ``lidar.scans`` to the folder read."""
    lc = cfg.lidar
    if not (lc.map_matching.enabled or lc.loop_closure.enabled):
        return None
    from .lidar.keyframes import KeyframeIndex, build_keyframes
    from .lidar.scan_format import ScanFileError

    scans = scan_folder(cfg, dataset)
    lidar.scans = scans
    heading = getattr(
        lidar.compass, "compass", lidar.compass
    )  # the raw compass, or the online alignment
    off = lc.map_matching.max_time_offset_s
    try:
        kfs = build_keyframes(
            open_scan_source(Path(scans)),
            mount_yaw_rad=lidar.mount_yaw_rad,
            every_s=cfg.dataset.bridge_step_s,
            max_offset_s=off,
            voxel_m=lc.keyframe_voxel_m,
        )
    except ScanFileError as exc:
        raise DatasetError(str(exc)) from exc
    return KeyframeIndex(kfs, off, heading)


def make_map_frontend(cfg: RunConfig, dataset: Dataset, keyframes, nlos: NlosStage | None):
    """The map-matching front-end over the keyframes and the building map (the NLOS stage's map
    when there is one: walls it adds then serve both), or None when disabled."""
    mc = cfg.lidar.map_matching
    if not mc.enabled:
        return None
    from .lidar.map_frontend import MapMatchingFrontEnd

    bmap = nlos.map if nlos is not None else make_nlos_stage(cfg.model_copy(deep=True), dataset).map
    return MapMatchingFrontEnd(keyframes, bmap, mc)


def _horizontal_miss(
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


def calibration_warnings(cfg: RunConfig, dataset: Dataset) -> list[str]:
    """The dataset's ``calibration/extrinsic.yaml`` is validated and, since the replay does not use
    it, said to be ignored (a warning when LiDAR is on). A broken one is an error naming the file
    with LiDAR on, a warning without."""
    folder = getattr(dataset, "calibration", None)
    if folder is None:
        return []
    from .datasets.calibration import EXTRINSIC_FILE, read_extrinsics

    path = Path(folder) / EXTRINSIC_FILE
    if not path.is_file():
        return []
    try:
        names = ", ".join(read_extrinsics(path))
    except DatasetError as exc:
        if cfg.lidar.enabled:  # the LiDAR setup of a dataset whose calibration is broken is suspect
            raise
        return [f"{exc} (ignored: this replay uses no LiDAR)"]
    msg = (
        f"{path}: valid ({names}) but not used: the LiDAR is turned to ENU by the heading and "
        "the mount yaw (run.json inputs.calibration), and no camera or IMU is fused"
    )
    if not cfg.lidar.enabled:
        log.info("%s", msg)
        return []
    return [msg]


def _clock_without_tag(fix_clock_m: dict[str, float], tag_offset_s: float) -> dict[str, float]:
    """WLS clocks contain the receiver's time-tag offset; the estimators hold the smooth part."""
    return {s: b - SPEED_OF_LIGHT * tag_offset_s for s, b in fix_clock_m.items()}


class Replay:
    """One replay of a dataset with one config (library entry point; the CLI wraps it)."""

    def __init__(self, dataset: Dataset, cfg: RunConfig, sinks: list[Sink] | None = None) -> None:
        self.dataset = dataset
        self.cfg = cfg
        self.sinks = list(sinks or [])
        gnss_cfg = cfg.gnss
        if getattr(dataset, "atmosphere_free", False):
            gnss_cfg = gnss_cfg.model_copy(update={"tropo": "none", "iono": "none"})
            log.info(
                "dataset %s has no atmosphere in its pseudoranges: iono and tropo models off",
                dataset.name,
            )
        self.frontend = GnssFrontEnd(gnss_cfg, dataset.iono_params)
        t0 = time.perf_counter()
        self.nlos = make_nlos_stage(cfg, dataset) if cfg.nlos.enabled else None
        self.lidar = make_lidar_odometry(cfg, dataset) if cfg.lidar.enabled else None
        self.keyframes = (
            make_keyframes(cfg, dataset, self.lidar, self.nlos) if self.lidar is not None else None
        )
        self.map_frontend = (
            make_map_frontend(cfg, dataset, self.keyframes, self.nlos) if self.keyframes else None
        )
        from .provenance import replay_provenance

        self.provenance = replay_provenance(dataset, cfg, self.lidar, self.nlos, self.map_frontend)
        self.loops = None
        if self.keyframes is not None and cfg.lidar.loop_closure.enabled:
            from .lidar.loop_closure import LoopCloser

            self.loops = LoopCloser(self.keyframes, cfg.lidar.loop_closure)
        self.setup_s = (
            time.perf_counter() - t0
        )  # building map and LiDAR odometry (KISS-ICP runs here)
        self._doppler_check = (
            None  # odometry covariance matched to the Doppler velocity (lidar.doppler_check)
        )
        check = cfg.lidar.doppler_check
        if self.lidar is not None and (check or (check is None and self.lidar.kind == "kiss_icp")):
            from .lidar.doppler_check import DopplerConsistency

            self._doppler_check = DopplerConsistency(
                cfg.lidar.doppler_check_memory_s, cfg.lidar.doppler_check_sigmas
            )
        self._offline_pass = False  # a second pass (smoothed heading): no sinks
        self._map_positions: dict | None = (
            None  # (week, tow) -> (ECEF [m], sigma ENU [m]) the map looks from
        )
        self._diverged_run = 0  # consecutive epochs a clean fix disagreed with the estimate
        self._degenerate_steps = 0  # odometry steps with an axis ICP could not observe
        self._gated_odometry = 0  # odometry steps dropped by the gate against clean fixes
        self._unaligned_steps = 0  # short odometry steps used before the heading was known
        self._segment_agreed: dict[
            int, int
        ] = {}  # restarted odometry segment -> steps in a row that agreed
        self._last_fix = self._prev_fix = (
            None  # (time, ECEF [m]) of the clean fixes of this / the last epoch
        )
        self._spp = None  # (time, ECEF [m]) of this epoch's single-point fix, clean or not (the viewer's baseline)
        self._lidar_view = (
            None  # what the LiDAR front-ends saw at the current epoch (for the sinks)
        )
        self._frame = None  # local ENU frame of the loop closures, set on first use
        self.gate = IntegrityGate(
            cfg.integrity, getattr(dataset, "platform", None)
        )  # before publication
        self._setup_warnings = calibration_warnings(cfg, dataset)
        self._failed: set[tuple[int, float]] = (
            set()
        )  # (week, tow) of the epochs that failed the gate
        self._failed_reason: str | None = None  # why the last checked estimate failed, or None

    def run(self, progress: bool = False) -> ReplayResult:
        """Replay the dataset; with ``nlos.smoothed_passes`` > 0 (factor graph), replay again with
        the building map looking from the previous pass's smoothed trajectory (an iterated
        smoother: the map classifies far better from 3 m than from the online 8 m estimate).
        The causal ``online`` trajectory and its metrics are always those of the first pass."""
        t0 = time.perf_counter()
        self._map_positions = None
        self._offline_pass = False
        if self.lidar is not None and hasattr(self, "_aligned_heading"):
            self.lidar.compass = self._aligned_heading  # a second run() learns again
        for sink in self.sinks:
            if hasattr(sink, "on_start"):
                sink.on_start(self)
        result = self._run_once(progress)
        result = self._smoothed_heading_pass(result, progress)
        passes = (
            self.cfg.nlos.smoothed_passes
            if (self.nlos is not None and self.cfg.method == "fgo")
            else 0
        )
        passes = 0 if result.interrupted else passes
        for i in range(passes):
            self._map_positions = {
                (e.time.week, round(e.time.tow, 6)): (e.pos_ecef_m, e.sigma_enu_m)
                for e in result.estimates
            }
            log.info("map pass %d: re-classifying satellites from the smoothed trajectory", i + 2)
            again = self._run_once(progress)
            again.online, again.stats["map_passes"] = result.online, i + 2
            result = again
        result.lidar = self.lidar
        from .provenance import replay_provenance

        self.provenance = replay_provenance(
            self.dataset, self.cfg, self.lidar, self.nlos, self.map_frontend
        )
        result.provenance = self.provenance
        result.keyframes = self.keyframes
        if self.map_frontend is not None:
            result.building_map = self.map_frontend.map
        result.runtime_s = (
            time.perf_counter() - t0 + self.setup_s
        )  # the front-ends' setup is processing too
        result.stats["setup_s"] = self.setup_s
        result.faults = fault_report(result, self.frontend)
        result.warnings.extend(self._setup_warnings + self._degradation_warnings(result))
        for w in result.warnings:
            log.warning("%s", w)
        if result.faults:
            log.warning(
                "faults in this replay: %s",
                ", ".join(f"{k} x{v}" for k, v in result.faults.items()),
            )
        for sink in self.sinks:
            if hasattr(sink, "on_finish"):
                sink.on_finish(result)
        return result

    def _smoothed_heading_pass(self, result: ReplayResult, progress: bool) -> ReplayResult:
        """With a heading aligned online to GNSS and a smoothed output (``lidar.heading_smoothed_pass``),
        replay once more with the offset smoothed over the whole first pass: the first seconds,
        before the online alignment had seen enough motion, get their odometry too. The causal
        ``online`` trajectory stays the first pass's."""
        lc = self.cfg.lidar
        smoothed = getattr(self.lidar.compass, "smoothed", None) if self.lidar else None
        if (
            smoothed is None
            or not lc.heading_smoothed_pass
            or self.cfg.method != "fgo"
            or self.cfg.fgo.output != "smoothed"
            or result.interrupted
        ):
            return result
        self._aligned_heading = self.lidar.compass
        self.lidar.compass = smoothed()
        log.info("heading pass 2: %s", self.lidar.compass.description)
        self._offline_pass = True
        try:
            again = self._run_once(progress)
        finally:
            self._offline_pass = False
        again.online, again.stats["heading_passes"] = result.online, 2
        return again

    def _run_once(self, progress: bool) -> ReplayResult:
        t0 = time.perf_counter()
        result = ReplayResult([], [])
        self._current_result = result
        self.frontend.reset_counts()  # counted per pass
        self.gate.reset()
        self._failed = set()
        self._degenerate_steps = 0
        self._gated_odometry = 0
        self._unaligned_steps = 0
        self._segment_agreed = {}
        self._doppler = None  # (time, DopplerVelocity or None) of the last GNSS epoch
        if self._doppler_check is not None:
            self._doppler_check.reset()
        if self.map_frontend is not None:
            self.map_frontend.reset()
        if self.loops is not None:
            self.loops.reset()
            self.loops.stats.candidates.clear()
        if self.lidar is not None and hasattr(self.lidar.compass, "reset"):
            self.lidar.compass.reset()
        epochs = list(self.dataset)
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(
                total=len(epochs), unit="epoch", desc=f"{self.cfg.name} on {self.dataset.name}"
            )
        method = self.cfg.method
        try:
            est, _ = self._loop(epochs, method, result, bar)
        except KeyboardInterrupt:
            est = self._interrupted_estimator
            result.interrupted = True
            log.warning(
                "interrupted after %d epochs: finishing with what was processed", len(result.online)
            )
        if est is not None:
            try:
                self._finish(est, result)
            except (RuntimeError, KeyboardInterrupt) as exc:
                if not result.interrupted:
                    raise
                log.warning(
                    "final solve after the interrupt failed (%s): writing the online estimates", exc
                )
                result.estimates = list(result.online)
        if bar is not None:
            bar.close()
        if self.lidar is not None:
            result.stats["lidar_faults"] = self._lidar_faults()
        if self.loops is not None:
            result.stats["loop_closure"] = self.loops.stats.as_dict()
            result.loop_candidates = list(self.loops.stats.candidates)
        if self.map_frontend is not None:
            result.stats["map_matching"] = self.map_frontend.stats.as_dict()
            result.map_matches = list(self.map_frontend.stats.matches)
        result.runtime_s = time.perf_counter() - t0
        return result

    def _degradation_warnings(self, result: ReplayResult) -> list[str]:
        """What made this replay silently weaker than its config says (for the log and metrics.json)."""
        out = []
        if self.nlos is not None and result.visibility:
            known = sum(
                int(np.sum(lab.visibility != "UNKNOWN")) for _, lab in result.visibility.values()
            )
            if known == 0:
                path = self.cfg.nlos.buildings or self.dataset.buildings
                out.append(
                    f"{path}: no mapped building within {self.cfg.nlos.coverage_radius_m:g} m of the trajectory "
                    f"at any epoch: the building map changed nothing ({self.cfg.name} ran as without a map); is "
                    "it the map of another place?"
                )
        return out

    def _lidar_faults(self) -> dict[str, int]:
        """LiDAR and compass faults of this pass (counts; see ``fault_report``)."""
        li = self.lidar
        out: dict[str, int] = {}
        report = getattr(li.odometry, "report", None)
        if report is not None:
            for reason, n in report.skipped.items():
                out[f"lidar scans: {reason}"] = n
            out["lidar: degenerate steps (ICP blind along an axis)"] = self._degenerate_steps
        out[
            "lidar: odometry steps dropped (disagree with clean fixes or, after a restart, the motion model)"
        ] = self._gated_odometry
        out["compass: readings rejected"] = getattr(li.compass, "rejected", 0)
        out["lidar: short odometry steps used before the heading was known"] = self._unaligned_steps
        out["lidar: odometry steps widened to match the Doppler velocity"] = (
            self._doppler_check.widened_steps if self._doppler_check is not None else 0
        )
        return {k: v for k, v in out.items() if v}

    def _loop(self, epochs, method, result, bar):
        est = None
        last_time = None
        self._interrupted_estimator = None
        for epoch in epochs:
            if bar is not None:
                bar.update(1)
            if last_time is not None and epoch.time - last_time <= 0:
                result.skipped.append((str(epoch.time), "time does not increase"))
                log.warning(
                    "epoch %s skipped: time does not increase (previous %s)", epoch.time, last_time
                )
                continue
            try:
                estimate, est, last_time = self._epoch(method, est, epoch, last_time, result)
            except (
                RuntimeError
            ) as exc:  # gtsam's IndeterminantLinearSystem and kin: restart, do not crash
                self._fail(
                    epoch.time,
                    SOLVER,
                    f"{type(exc).__name__}: {str(exc).splitlines()[0][:200]}",
                    result,
                )
                self._finish(self._interrupted_estimator, result)  # the estimator that was stepping
                estimate, est = None, None
            self._interrupted_estimator = est
            if estimate is None:
                continue
            last_time = epoch.time
        return est, last_time

    def _epoch(self, method, est, epoch: GnssEpoch, last_time, result: ReplayResult):
        """One GNSS epoch: bridge a gap before it, restart after a long gap or a divergence, step.
        Returns (estimate or None, estimator, last time)."""
        if (
            est is not None
            and last_time is not None
            and self._bridge_gap(est, last_time, epoch.time, result)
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
            self._finish(est, result)
            est = None
        self._step_t0 = time.perf_counter()
        if est is not None and method != "wls" and self._diverged(est, epoch):
            log.warning(
                "estimate at %s diverged from %d clean single-point fixes in a row: estimator restarted",
                epoch.time,
                self.cfg.divergence.epochs,
            )
            result.stats["restarts_after_divergence"] = (
                result.stats.get("restarts_after_divergence", 0) + 1
            )
            self._finish(est, result)
            est = None
        self._interrupted_estimator = est
        estimate, est = self._step(method, est, epoch, result)
        return estimate, est, last_time

    def _clean_fix(self, epoch: GnssEpoch):
        """This epoch's single-point fix if it is clean (``divergence``: at least ``min_satellites``,
        residual RMS below ``max_fix_rms_m``), else None. Remembered with the previous one for the
        odometry gate (``_gate_odometry``)."""
        dc = self.cfg.divergence
        self._prev_fix, fix, rms = self._last_fix, None, np.inf
        f = None
        if len(epoch) >= dc.min_satellites:
            f = first_fix(epoch, self.frontend)
            self._spp = (epoch.time, f.pos_ecef_m) if f is not None else None
            rms = float(np.sqrt(np.mean(np.square(f.residuals_m)))) if f is not None else np.inf
            if f is not None and f.n_sats >= dc.min_satellites and rms < dc.max_fix_rms_m:
                fix = f
        self._last_fix = (
            (epoch.time, fix.pos_ecef_m, int(fix.n_sats), rms) if fix is not None else None
        )
        add_fix = getattr(self.lidar.compass, "add_fix", None) if self.lidar is not None else None
        if (
            fix is not None and add_fix is not None
        ):  # the online heading alignment learns from clean fixes
            sig = sigma_enu(np.asarray(fix.covariance), fix.pos_ecef_m)
            add_fix(epoch.time, self._enu(fix.pos_ecef_m), float(np.mean(sig[:2])))
        add_velocity = getattr(self.lidar.compass, "add_velocity", None) if self.lidar else None
        if add_velocity is not None and f is not None:  # ... and from the Doppler's course
            from .lidar.self_calibration import doppler_velocity_at

            found = doppler_velocity_at(epoch, self.frontend, f.pos_ecef_m)
            if found is not None:
                add_velocity(epoch.time, *found)
        return fix

    def _diverged(self, est, epoch: GnssEpoch) -> bool:
        """True once a clean single-point fix has disagreed with the predicted estimate by more
        than ``divergence.distance_m`` for ``divergence.epochs`` epochs in a row (see DivergenceCheck)."""
        dc = self.cfg.divergence
        fix = self._clean_fix(epoch) if (dc.enabled or self.lidar is not None) else None
        if not dc.enabled or fix is None:
            self._diverged_run = 0
            return False
        far = (
            float(np.linalg.norm(fix.pos_ecef_m - self._predicted_position(est, epoch)))
            > dc.distance_m
        )
        self._diverged_run = self._diverged_run + 1 if far else 0
        if self._diverged_run >= dc.epochs:
            self._diverged_run = 0
            return True
        return False

    def _bridge_gap(self, est, last: GpsTime, nxt: GpsTime, result: ReplayResult) -> bool:
        """Odometry-only epochs every ``dataset.bridge_step_s`` through a GNSS gap (factor graph
        with LiDAR): the graph carries on with odometry and the motion model instead of
        restarting; through a LiDAR gap as well, on the motion model alone, for up to
        ``lidar.max_coast_s``. True if any epoch was added."""
        step = self.cfg.dataset.bridge_step_s
        if (
            self.lidar is None
            or not self.cfg.lidar.bridge_gaps
            or self.cfg.method != "fgo"
            or nxt - last <= 1.5 * step
        ):
            return False
        added, coast = 0, 0.0
        t = last.add(step)
        while nxt - t > 0.5 * step:
            odo = self._gate_odometry(
                est, t, self._odometry(est.estimate().time, t, est.estimate().pos_ecef_m)
            )
            coast = 0.0 if odo is not None else coast + step
            if (
                coast > self.cfg.lidar.max_coast_s
            ):  # no odometry either: stop and let the gap rule decide
                break
            self._lidar_view = None
            estimate = est.add_epoch(
                PseudorangeSet.empty(t),
                odometry=odo,
                position=self._map_match(est, t, odo),
                loops=self._loop_closure(est, t, odo),
            )
            result.online.append(estimate)
            added += 1
            t = t.add(step)
        if added:
            result.stats["odometry_only_epochs"] = (
                result.stats.get("odometry_only_epochs", 0) + added
            )
            log.info("GNSS gap %s .. %s bridged with %d odometry-only epochs", last, nxt, added)
        return added > 0

    # ------------------------------------------------------------------
    def _step(self, method: str, est, epoch: GnssEpoch, result: ReplayResult):
        self._lidar_view = None
        if est is None or method == "wls":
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
                prs = self._map_stage(prs, fix.pos_ecef_m, fix_sigma, result)
                refit = solve_wls(prs, x0=fix.pos_ecef_m) if method == "wls" else None
                fix = refit if refit is not None else fix
            if method == "wls":
                estimate = Estimate(
                    epoch.time,
                    fix.pos_ecef_m,
                    np.zeros(3),
                    sigma_enu(np.asarray(fix.covariance), fix.pos_ecef_m),
                    dict(fix.clock_bias_m),
                    int(fix.n_sats),
                )
                if not self._passes(estimate, (fix.residuals_m, None), result):
                    return None, est
                result.estimates.append(estimate)
                result.online.append(estimate)
                self._emit(epoch, prs, estimate)
                return estimate, est
            clocks = _clock_without_tag(fix.clock_bias_m, prs.clock_tag_offset_s)
            if method == "ekf":
                est = GnssEkf(self.cfg.ekf)
                estimate = est.step(prs, fix.pos_ecef_m, clocks)
            else:
                est = FactorGraphEstimator(self.cfg.fgo)
                estimate = est.add_epoch(prs, fix.pos_ecef_m, clocks, np.asarray(fix.covariance))
                if self.loops is not None:  # a new graph: loop closures start again with it
                    self.loops.reset()
                    self.loops.close(0, epoch.time, self._enu(fix.pos_ecef_m), None)
            self.gate.reset()  # a new estimator: its first fix may jump from the last one
        else:
            rx = self._predicted_position(est, epoch)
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
                prs = self._map_stage(
                    prs, rx, result.online[-1].sigma_enu_m if result.online else None, result
                )
            if method == "ekf":
                estimate = est.step(prs)
            else:
                t0 = est.estimate().time
                doppler = self._doppler_velocity(prs, rx, t0)
                odo = self._gate_odometry(
                    est, epoch.time, self._odometry(t0, epoch.time, rx, doppler)
                )
                estimate = est.add_epoch(
                    prs,
                    odometry=odo,
                    position=self._map_match(est, epoch.time, odo),
                    loops=self._loop_closure(est, epoch.time, odo),
                )
        residuals = est.residuals_m() if isinstance(est, FactorGraphEstimator) else None
        if not self._passes(estimate, residuals, result):
            if self._failed_reason != RESIDUALS:
                self._finish(
                    est, result
                )  # keep its earlier epochs; the failed one is left out of them
                return None, None  # the next epoch restarts from a fresh single-point fix
            return None, est  # residuals alone: not published; the estimator carries on
        if method == "ekf":
            result.estimates.append(estimate)
        result.online.append(estimate)
        self._emit(epoch, prs, estimate)
        return estimate, est

    def _passes(self, estimate: Estimate, residuals, result: ReplayResult) -> bool:
        """True if the estimate may be published (``integrity.IntegrityGate``; ``residuals``:
        (residuals [m], systems or None) or None); else the epoch is recorded as failed with its
        reason (also in ``_failed_reason``)."""
        failed = self.gate.check(estimate, *(residuals or (None, None)))
        self._failed_reason = None if failed is None else failed[0]
        if failed is None:
            return True
        self._fail(estimate.time, *failed, result)
        return False

    def _fail(self, t: GpsTime, reason: str, detail: str, result: ReplayResult) -> None:
        """Record an epoch that is not published: counted under ``reason`` in the faults."""
        key = (t.week, round(t.tow, 6))
        if key in self._failed:
            return
        self._failed.add(key)
        result.failures.append(Failure(t, reason, detail))
        result.skipped.append((str(t), reason))
        log.warning("epoch %s not published: %s (%s)", t, reason, detail)

    def _map_match(self, est, t: GpsTime, odometry) -> tuple[np.ndarray, np.ndarray] | None:
        """The map-matching position measurement at ``t`` (ECEF [m], 3x3 [m^2]), or None.

        Searched around the last estimate moved on by the odometry (else by its velocity), with
        its sigma grown by ``map_matching.matching.search_sigma_min_m``; the online iSAM2 estimate
        carries no sigma (NaN), and then the search spreads to ``search_sigma_max_m``."""
        if self.map_frontend is None:
            return None
        last = est.estimate()
        step = odometry[0] if odometry is not None else last.vel_ecef_mps * (t - last.time)
        sig = np.hypot(
            np.asarray(last.sigma_enu_m, float),
            self.cfg.lidar.map_matching.matching.search_sigma_min_m,
        )
        meas, self._lidar_view = self.map_frontend.match(
            t, last.pos_ecef_m + step, last.vel_ecef_mps, sig
        )
        return meas

    def _enu(self, pos_ecef_m: np.ndarray) -> np.ndarray:
        """Local ENU [m] of the keyframes' map frame (the building map's, else the dataset origin's)."""
        if self._frame is None:
            from .geodesy import LocalFrame

            origin = (
                self.dataset.origin_ecef_m if self.dataset.origin_ecef_m is not None else pos_ecef_m
            )
            self._frame = (
                self.nlos.map.frame
                if self.nlos is not None
                else LocalFrame(np.asarray(origin, float))
            )
        return self._frame.to_enu(np.asarray(pos_ecef_m, float))

    def _loop_closure(self, est, t: GpsTime, odometry) -> list | None:
        """Loop closures (earlier epoch, ECEF delta [m], ECEF covariance [m^2]) for the epoch at ``t``."""
        if self.loops is None:
            return None
        last = est.estimate()
        pred = last.pos_ecef_m + (
            odometry[0] if odometry is not None else last.vel_ecef_mps * (t - last.time)
        )

        def old_positions(ks: list[int]) -> np.ndarray:
            return self._enu(est.positions(ks))

        found = self.loops.close(est.num_epochs, t, self._enu(pred), old_positions)
        if found is None:
            return None
        j, delta_enu, cov_enu = found
        r = self._frame.rotation  # ECEF -> ENU
        return [(j, r.T @ delta_enu, r.T @ cov_enu @ r)]

    def _gate_odometry(self, est, t: GpsTime, odometry):
        """The odometry step to ``t``, or None when two clean single-point fixes (the previous
        epoch's and this one's, independent of the graph) moved differently: horizontally by more
        than ``lidar.odometry_gate_m`` + ``odometry_gate_fraction`` of the fixes' motion (an ICP
        stuck at no motion on far, sparse facades; a restart from rest)."""
        if odometry is None or self.cfg.lidar.odometry_gate_m is None:
            return odometry
        lc = self.cfg.lidar
        prev, cur = self._prev_fix, self._last_fix
        t0 = est.estimate().time
        seg = getattr(self.lidar.odometry, "segment_index", lambda _t: 0)(t0)
        if seg >= 1 and self._segment_agreed.get(seg, 0) < lc.restart_agree_steps:
            # KISS-ICP restarted after a gap (on far, sparse facades it can report no motion for
            # long): its steps must agree with the estimate's own velocity until a few in a row do
            last = est.estimate()
            miss_h, moved_h = _horizontal_miss(
                odometry[0], last.vel_ecef_mps * (t - last.time), last.pos_ecef_m
            )
            if miss_h > lc.odometry_gate_m + lc.odometry_gate_fraction * moved_h:
                self._segment_agreed[seg] = 0
                self._gated_odometry += 1
                log.info(
                    "odometry step to %s dropped: KISS-ICP restarted and its step is %.1f m from the motion "
                    "model (%.1f m)",
                    t,
                    miss_h,
                    moved_h,
                )
                return None
            self._segment_agreed[seg] = self._segment_agreed.get(seg, 0) + 1
        if prev is None or cur is None or abs(cur[0] - t) > 1e-3 or abs(prev[0] - t0) > 1e-3:
            return odometry  # no clean pair of fixes over this step: nothing to check against
        if (
            min(prev[2], cur[2]) < lc.odometry_gate_min_satellites
            or max(prev[3], cur[3]) > lc.odometry_gate_max_rms_m
        ):
            return odometry  # canyon fixes (NLOS) would drop good odometry: only open-sky fixes judge it
        miss_h, moved_h = _horizontal_miss(odometry[0], cur[1] - prev[1], cur[1])
        if miss_h <= lc.odometry_gate_m + lc.odometry_gate_fraction * moved_h:
            return odometry
        self._gated_odometry += 1
        log.info(
            "odometry step to %s dropped: %.1f m from the motion of two clean fixes (%.1f m)",
            t,
            miss_h,
            moved_h,
        )
        return None

    def _doppler_velocity(self, prs: PseudorangeSet, rx_ecef_m: np.ndarray, step_start: GpsTime):
        """This epoch's Doppler velocity in ENU (``lidar.doppler_check``), averaged with the previous
        GNSS epoch's when that one is at ``step_start``: the odometry's step is a mean over the step."""
        if self._doppler_check is None:
            return None
        from .lidar.doppler_check import DopplerVelocity, doppler_velocity_enu

        dk = (
            self.cfg.fgo.doppler_kernel
        )  # the graph's own kernel: an NLOS range rate weighs as little here
        fix = wls_velocity(prs, rx_ecef_m, cauchy_k=dk.k if dk.kind != "none" else None)
        cur = None
        if fix is not None:
            lat, lon, _ = ecef_to_lla(np.asarray(rx_ecef_m, float))
            cur = doppler_velocity_enu(
                fix.vel_ecef_mps,
                fix.covariance,
                fix.residuals_mps,
                fix.sigmas_mps,
                enu_rotation(float(lat), float(lon)),
            )
        prev, self._doppler = self._doppler, (prs.time, cur)
        if cur is None or prev is None or prev[1] is None or abs(step_start - prev[0]) > 1e-3:
            return cur
        return DopplerVelocity(
            0.5 * (cur.vel_enu_mps + prev[1].vel_enu_mps), 0.25 * (cur.cov_enu + prev[1].cov_enu)
        )

    def _odometry(
        self, t0, t1, rx_ecef_m: np.ndarray, doppler=None
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """LiDAR odometry from t0 to t1 in ECEF (translation [m], 3x3 covariance [m^2]), or None.

        The odometry's translation is rotated to ENU with the heading at t0 (the paper's eq. 10)
        and to ECEF at the receiver's latitude/longitude (eq. 11). With the Doppler check on
        (``lidar.doppler_check``), the step's covariance is matched to the Doppler velocity: a step
        that disagrees with it by more than both claim gets the excess as variance along the
        disagreement (see ``lidar/doppler_check.py``).
        """
        if self.lidar is None:
            return None
        from .lidar.odometry import odometry_delta_enu, rot_z

        li = self.lidar
        if not li.odometry.covers(t0, t1):
            return None
        lc = self.cfg.lidar
        delta_enu, _ = odometry_delta_enu(
            li.odometry, li.compass, t0, t1, mount_yaw_rad=li.mount_yaw_rad, level=li.level
        )
        unaligned = None
        if not np.all(np.isfinite(delta_enu)):  # no heading yet: only a short step says anything
            from .lidar.odometry import unaligned_step

            unaligned = unaligned_step(li.odometry, t0, t1, lc.unaligned_step_max_m, li.level)
            if unaligned is None:
                return None
            delta_enu = unaligned[0]
        path_m = li.odometry.delta(t0, t1)[2]
        sh = float(np.hypot(lc.sigma_m, lc.sigma_fraction * path_m))
        cov_enu = np.diag([sh**2, sh**2, max(li.vertical_sigma_m, sh) ** 2])
        if unaligned is not None:
            cov_enu = cov_enu + unaligned[1]
            self._unaligned_steps += 1
        elif hasattr(
            li.odometry, "degenerate_axes"
        ):  # ICP that could not see motion along some axis
            axes = li.odometry.degenerate_axes(t0, t1, lc.icp.degeneracy_ratio)
            if len(axes):
                yaw_offset = odometry_delta_enu(li.odometry, li.compass, t0, t1, li.mount_yaw_rad)[
                    1
                ]
                for a in axes:
                    u = rot_z(yaw_offset) @ a
                    cov_enu = cov_enu + lc.icp.degenerate_sigma_m**2 * np.outer(u, u)
                self._degenerate_steps += 1
        if self._doppler_check is not None:
            cov_enu = self._doppler_check.widen(
                t1.week * SECONDS_PER_WEEK + t1.tow, delta_enu, cov_enu, t1 - t0, doppler
            )
        lat, lon, _ = ecef_to_lla(np.asarray(rx_ecef_m, float))
        r = enu_rotation(float(lat), float(lon))  # ECEF -> ENU
        return r.T @ delta_enu, r.T @ cov_enu @ r

    def _map_stage(
        self,
        prs: PseudorangeSet,
        rx_ecef_m: np.ndarray,
        sigma_enu: np.ndarray | None,
        result: ReplayResult,
    ) -> PseudorangeSet:
        """Building-map NLOS handling at the position the front-end linearised around."""
        looked_from = (self._map_positions or {}).get((prs.time.week, round(prs.time.tow, 6)))
        if looked_from is not None:
            rx_ecef_m, sigma_enu = looked_from
        out, labels = self.nlos.apply(prs, rx_ecef_m, sigma_enu)
        result.visibility[(prs.time.week, round(prs.time.tow, 6))] = (prs, labels)
        return out

    @staticmethod
    def _predicted_position(est, epoch: GnssEpoch) -> np.ndarray:
        """Where the front-end linearises: the last estimate moved on by its velocity."""
        if isinstance(est, GnssEkf):
            dt = epoch.time - est._t_prev
            return est.x[:3] + est.x[3:6] * dt
        last = est.estimate()
        return last.pos_ecef_m + last.vel_ecef_mps * (epoch.time - last.time)

    def _finish(self, est, result: ReplayResult) -> None:
        """Final solve of a factor graph; its trajectory, checked again by the integrity gate
        (the smoothed solution is a new claim), joins the result. A final solve that fails keeps
        the epochs published online."""
        if not isinstance(est, FactorGraphEstimator) or any(e is est for e in result.estimators):
            return  # not a graph, or finished already
        result.estimators.append(est)
        try:
            est.finish()
            traj = (
                est.smoothed_trajectory()
                if self.cfg.fgo.output == "smoothed"
                else est.online_trajectory()
            )
            labels = {
                (lab.time.week, round(lab.time.tow, 6)): (lab.residual_m, lab.system)
                for lab in est.satellite_labels()
            }
        except RuntimeError as exc:
            log.warning(
                "final solve failed (%s): keeping the epochs published online",
                str(exc).splitlines()[0],
            )
            result.stats["final_solve_failures"] = result.stats.get("final_solve_failures", 0) + 1
            traj, labels = est.online_trajectory(), {}
        gate = IntegrityGate(self.cfg.integrity, getattr(self.dataset, "platform", None))
        for e in traj:
            key = (e.time.week, round(e.time.tow, 6))
            if key in self._failed:
                continue
            failed = gate.check(e, *labels.get(key, (None, None)))
            if failed is not None:
                self._fail(e.time, *failed, result)
                continue
            result.estimates.append(e)

    def _emit(self, epoch: GnssEpoch, prs: PseudorangeSet, estimate: Estimate) -> None:
        if (
            not self.sinks or self._map_positions is not None or self._offline_pass
        ):  # sinks see the online pass only
            return
        vis = self._current_result.visibility.get((prs.time.week, round(prs.time.tow, 6)))
        spp = (
            self._spp[1]
            if self._spp is not None and abs(self._spp[0] - epoch.time) < 1e-6
            else None
        )
        rec = EpochRecord(
            epoch, prs, estimate, vis, time.perf_counter() - self._step_t0, self._lidar_view, spp
        )
        for sink in self.sinks:
            sink.on_epoch(rec)


def _outlier_epochs(result: ReplayResult, weight: float = 0.5, share: float = 0.5) -> int:
    """Epochs (of at least 4 satellites) where the final solve gave at least ``share`` of the
    pseudoranges an inlier weight below ``weight`` (e.g. every satellite NLOS)."""
    n = 0
    for est in result.estimators:
        for lab in est.satellite_labels():
            w = np.asarray(lab.weight, float)
            w = w[np.isfinite(w)]
            if len(w) >= 4 and np.mean(w < weight) >= share:
                n += 1
    return n


def fault_report(result: ReplayResult, frontend: GnssFrontEnd | None = None) -> dict[str, int]:
    """Each fault met in the replay, once, with its count (for metrics.json ``faults``)."""
    faults: Counter[str] = Counter()
    for _, reason in result.skipped:
        faults["skipped: " + reason] += 1
    for e in result.estimators:
        faults.update(e.faults)
        faults["estimator recoveries"] += len(e.recoveries)
    if frontend is not None:
        faults.update({f"dropped: {k}": v for k, v in frontend.dropped.items()})
    faults["restarts after a time gap"] += int(result.stats.get("restarts_after_time_gap", 0))
    faults["restarts after divergence"] += int(result.stats.get("restarts_after_divergence", 0))
    faults["final solve failed (the online estimates kept)"] += int(
        result.stats.get("final_solve_failures", 0)
    )
    faults.update(result.stats.get("lidar_faults", {}))
    faults["epochs with fewer than 4 satellites (motion model carries them)"] += int(
        result.stats.get("epochs_below_4_satellites", 0)
    )
    faults["epochs with most pseudoranges rejected as outliers"] += _outlier_epochs(result)
    if result.interrupted:
        faults["interrupted"] = 1
    return {k: int(v) for k, v in sorted(faults.items()) if v}

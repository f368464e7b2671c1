"""Replay a dataset through the streaming ``Navigator``; the front-ends' factories.

Data flows one way: dataset messages -> front-ends (GNSS corrections, weights, masks at the
current estimate; LiDAR odometry, keyframes, walls) -> estimator -> ``Estimate`` records ->
sinks and output files. The only loop back is the current estimate, which the front-ends
linearise around; they never write it.

``Replay`` is a feeder: for each message of ``dataset.messages()``, push it into a
``navigator.Navigator`` and hand the records to the sinks; then return the result (the CLI
writes the outputs). A second pass (``nlos.smoothed_passes``) is a second ``Navigator`` fed the
same messages with the first pass's smoothed track in its context.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .config import RunConfig
from .context import NavContext
from .datasets.base import Dataset, DatasetError
from .estimator.estimators import clock_without_tag as _clock_without_tag
from .estimator.fgo import FactorGraphEstimator
from .gnss.frontend import GnssFrontEnd
from .gnss.nlos import NlosStage
from .interrupts import BetweenMessages
from .records import Estimate, GnssEpoch
from .sinks import EpochRecord, Sink

log = logging.getLogger("urbannav_gtsam.pipeline")

__all__ = [
    "EpochRecord",
    "LidarInputs",
    "Replay",
    "ReplayResult",
    "Sink",
    "_clock_without_tag",
    "calibrated_context",
    "calibration_warnings",
    "fault_report",
    "make_keyframes",
    "make_lidar_odometry",
    "make_map_frontend",
    "make_nlos_stage",
    "open_scan_source",
    "require_raw_scans",
    "scan_folder",
]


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
    # the online pass's outputs besides ``online`` (kept from the first pass like it):
    lagged: dict = field(default_factory=dict)  # lag [s] -> fixed-lag estimates (lagged.py)
    refused_online: list = field(default_factory=list)  # online estimates the gate refused
    epoch_times_s: list = field(default_factory=list)  # processing time of each GNSS epoch [s]
    # of each epoch's time, the part spent waiting for a periodic re-solve due at its merge lag
    # that had not finished (``fgo.batch.merge_lag_epochs``: a replay faster than real time) [s]
    epoch_waits_s: list = field(default_factory=list)
    refused: list = field(default_factory=list)  # smoothed estimates the gate refused


def make_nlos_stage(cfg: RunConfig, dataset: Dataset | NavContext) -> NlosStage:
    """The building map around the dataset's origin and the NLOS stage over it (``dataset``: a
    dataset or its ``NavContext``; a context's loaded ``building_map`` is used as it is)."""
    from .maps import BuildingMap
    from .provenance import building_height_datum

    datum = building_height_datum(cfg, dataset)  # nlos.height_offset_m, else the cited datum
    if getattr(dataset, "building_map", None) is not None:
        stage = NlosStage(cfg.nlos, dataset.building_map)
        stage.height_datum = datum  # for the run's provenance (inputs.calibration)
        return stage
    path = cfg.nlos.buildings or dataset.buildings
    if path is None:
        raise DatasetError(
            f"{dataset.name}: NLOS handling is enabled but there is no building map "
            "(set nlos.buildings in the config, or add buildings/*.kml to the dataset)"
        )
    if dataset.origin_ecef_m is None:
        raise DatasetError(f"{dataset.name}: no local origin for the building map")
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
    streamed_heading: Any = None  # the compass fed by Heading messages (lidar.streaming), or None
    calibration: dict = field(default_factory=dict)  # name -> self_calibration.CalibrationValue

    @property
    def odometry_time_offset_s(self) -> float:
        """Added to the precomputed odometry's stamps [s] (the resolved calibration; 0 without)."""
        value = self.calibration.get("odometry_time_offset_s")
        return float(value.value) if value is not None and value.value is not None else 0.0


def _odometry_kind(cfg: RunConfig, dataset: Dataset | NavContext) -> str:
    """``lidar.odometry`` resolved ('precomputed' or 'kiss_icp'); a ``DatasetError`` when the
    dataset lacks what the config names."""
    precomputed = getattr(dataset, "lidar_odometry", None)
    kind = cfg.lidar.odometry
    if kind == "auto":
        kind = "precomputed" if precomputed is not None else "kiss_icp"
    if kind == "precomputed" and (precomputed is None or getattr(dataset, "path", None) is None):
        raise DatasetError(
            f"{dataset.name}: LiDAR odometry 'precomputed' but the dataset has no lidar_odometry/"
        )
    return kind


def calibrated_context(cfg: RunConfig, dataset: Dataset) -> NavContext:
    """The dataset's ``NavContext`` with the LiDAR calibration resolved (``lidar_calibration``):
    the odometry time offset and mount yaw from the config, the dataset, ``lidar.calibration_file``
    or, when none gives them, the calibration pass over the whole recording
    (``lidar.self_calibration.resolve_lidar_calibration``; never the truth). A preset that needs
    raw scans the dataset lacks fails first (``require_raw_scans``), before any pass."""
    context = dataset.context
    if not cfg.lidar.enabled:
        return context
    from .lidar.self_calibration import resolve_lidar_calibration

    require_raw_scans(cfg, dataset)
    calib = resolve_lidar_calibration(cfg, dataset, _odometry_kind(cfg, dataset))
    return context.with_(lidar_calibration=calib)


def make_lidar_odometry(cfg: RunConfig, dataset: Dataset | NavContext) -> LidarInputs:
    """The LiDAR odometry and heading for the dataset (see ``LidarConfig``; ``dataset``: a
    dataset or its ``NavContext``: only what it says is there is used, no sensor data).

    Odometry: the dataset's precomputed poses (UrbanNav ``lidar_odometry/``, fed as ``LidarPose``
    messages) or KISS-ICP on its raw scans (a simulated scenario's ``lidar/``), registering each
    scan as it is pushed. Its time offset and the mount yaw: the context's resolved
    ``lidar_calibration`` (``calibrated_context``: the calibration pass over the recording), else
    the config, the dataset's stated mount yaw or ``lidar.calibration_file`` (never the truth).
    Heading: the dataset's compass (``Heading`` messages), else the odometry's yaw aligned online
    to GNSS (``gnss_aligned``); one simulated from the truth only with ``lidar.oracle_heading``
    (an ablation: the run is marked truth-in-the-loop).
    """
    from .lidar.self_calibration import resolve_lidar_calibration
    from .lidar.streaming import KissIcpOdometry, StreamedHeading, StreamedPoses

    lc = cfg.lidar
    require_raw_scans(cfg, dataset)  # before any work: a preset that cannot run here says so
    precomputed = getattr(dataset, "lidar_odometry", None)
    scans = getattr(dataset, "lidar_scans", None)
    kind = _odometry_kind(cfg, dataset)
    calib = getattr(dataset, "lidar_calibration", None)
    calib = dict(calib) if calib is not None else resolve_lidar_calibration(cfg, dataset, kind)
    if kind == "precomputed":
        odom = StreamedPoses(source=f"{Path(precomputed)} (streamed)")
    else:
        if scans is None:
            raise DatasetError(
                f"{dataset.name}: LiDAR is enabled but the dataset has neither lidar_odometry/ nor "
                "raw scans (lidar/sensor.json)"
            )
        odom = KissIcpOdometry(lc.icp)  # fed scan by scan (Navigator.push)
    compass_file = getattr(dataset, "compass", None)
    ckind = lc.compass
    if ckind == "auto":  # never the truth
        ckind = "dataset" if compass_file is not None else "gnss_aligned"
    level = lc.odometry_frame == "level" or (lc.odometry_frame == "auto" and kind == "kiss_icp")
    vertical = lc.icp.vertical_sigma_m if kind == "kiss_icp" else lc.vertical_sigma_m
    streamed = None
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
        simulated = bool(getattr(dataset, "compass_simulated", False))
        compass = StreamedHeading(
            description=f"{'SIMULATED compass' if simulated else 'compass'} "
            f"from {compass_file} (streamed)",
            simulated=simulated,
            path=Path(compass_file),
        )
        streamed = compass
    readings = compass
    if lc.compass_check_deg is not None:
        from .lidar.compass import HeadingMonitor

        compass = HeadingMonitor(compass, odom, lc.compass_check_deg)
    mount = float(np.radians(calib["mount_yaw_deg"].value))
    if lc.compass_bias_learn and not lc.oracle_heading:
        from .lidar.compass_bias import GnssCalibratedCompass

        compass = GnssCalibratedCompass(
            compass,
            odom,
            mount,
            level,
            readings=readings,
            bias_sigma_deg=lc.compass_bias_sigma_deg,
            bias_walk_deg_per_sqrt_s=lc.compass_bias_walk_deg_per_sqrt_s,
            min_satellites=lc.odometry_gate_min_satellites,
            max_fix_rms_m=lc.odometry_gate_max_rms_m,
        )
        log.info("heading: %s", compass.description)
    return LidarInputs(
        odom, compass, mount, level, vertical, kind, streamed_heading=streamed, calibration=calib
    )


def require_raw_scans(cfg: RunConfig, dataset: Dataset | NavContext) -> None:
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


def scan_folder(cfg: RunConfig, dataset: Dataset | NavContext) -> Path:
    """The dataset's raw scans for map matching and loop closure (see ``require_raw_scans``)."""
    require_raw_scans(cfg, dataset)
    return Path(dataset.lidar_scans)


def make_keyframes(cfg: RunConfig, dataset: Dataset | NavContext, lidar: LidarInputs):
    """When map matching or loop closure needs them, an empty keyframe index (filled as scans
    arrive: one levelled scan per second, ``lidar.keyframes``, turned to ENU by the heading at use)
    and the ``KeyframeMaker`` that fills it; else (None, None)."""
    lc = cfg.lidar
    if not (lc.map_matching.enabled or lc.loop_closure.enabled):
        return None, None
    from .lidar.keyframes import KeyframeIndex, KeyframeMaker

    heading = getattr(lidar.compass, "unmonitored", None) or getattr(
        lidar.compass, "compass", lidar.compass
    )  # the compass less its learnt bias, the raw compass, or the online alignment
    off = lc.map_matching.max_time_offset_s
    maker = KeyframeMaker(
        mount_yaw_rad=lidar.mount_yaw_rad,
        every_s=cfg.dataset.bridge_step_s,
        max_offset_s=off,
        voxel_m=lc.keyframe_voxel_m,
    )
    return KeyframeIndex([], off, heading), maker


def make_map_frontend(
    cfg: RunConfig, dataset: Dataset | NavContext, keyframes, nlos: NlosStage | None
):
    """The map-matching front-end over the keyframes and the building map (the NLOS stage's map
    when there is one: walls it adds then serve both), or None when disabled."""
    mc = cfg.lidar.map_matching
    if not mc.enabled:
        return None
    from .lidar.map_frontend import MapMatchingFrontEnd

    bmap = nlos.map if nlos is not None else make_nlos_stage(cfg.model_copy(deep=True), dataset).map
    return MapMatchingFrontEnd(keyframes, bmap, mc)


def calibration_warnings(cfg: RunConfig, dataset: Dataset | NavContext) -> list[str]:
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


def _scan_reader(path: Path):
    """The scans under ``path`` (through this module's ``open_scan_source``, looked up at each
    call); a broken scan file is a ``DatasetError`` naming it."""
    from .lidar.scan_format import ScanFileError

    try:
        yield from open_scan_source(Path(path))
    except ScanFileError as exc:
        raise DatasetError(str(exc)) from exc


def message_kinds(cfg: RunConfig, navigator) -> set[str]:
    """The message kinds a run with ``cfg`` uses (no scans read for a GNSS-only run, nor for a
    navigator that took over another's LiDAR front-end)."""
    kinds = {"gnss"}
    li = navigator.lidar
    if li is not None and not navigator.reused_lidar:
        kinds.add("pose" if li.kind == "precomputed" else "scan")
        if li.streamed_heading is not None:
            kinds.add("heading")
        if navigator.keyframes is not None:
            kinds.add("scan")
    if getattr(navigator, "baro", None) is not None:
        kinds.add("baro")
    return kinds


class Replay:
    """One replay of a dataset with one config (library entry point; the CLI wraps it): each
    message of ``dataset.messages()`` pushed into a :class:`~urbannav_gtsam.navigator.Navigator`
    and its records handed to the sinks. Before it, the LiDAR calibration pass over the recording
    when the config and the dataset do not give the calibration (``calibrated_context``). When
    the first navigator learned a heading to smooth (``Navigator.smoothed_heading``: gnss_aligned,
    ``lidar.heading_smoothed_pass``), a second navigator replays with it; ``nlos.smoothed_passes``
    > 0 (factor graph): another over the same messages, the building map looking from the
    previous one's smoothed trajectory (an iterated smoother: the map classifies far better from
    3 m than from the online 8 m estimate). The causal ``online`` trajectory and its metrics stay
    the first's; sinks see the first pass only. ``provenance``: what the estimator consumed, from
    the front-ends the navigators resolved (``provenance.replay_provenance``)."""

    def __init__(self, dataset: Dataset, cfg: RunConfig, sinks: list[Sink] | None = None) -> None:
        from .navigator import Navigator

        self.dataset = dataset
        self.cfg = cfg
        self.sinks = list(sinks or [])
        self.context = calibrated_context(cfg, dataset)  # refuses a preset the data cannot run
        self.navigator = Navigator(cfg, self.context)  # fails here on what the config lacks
        self.nlos = self.navigator.nlos
        self.lidar = self.navigator.lidar
        self.keyframes = self.navigator.keyframes
        self.scans: Path | None = None  # the raw scans map matching / loop closure read
        if self.keyframes is not None:
            self.scans = scan_folder(cfg, dataset)  # the dataset's own (else refused above)
            self.lidar.scans = self.scans
        elif self.lidar is not None and self.lidar.kind == "kiss_icp":
            self.scans = Path(dataset.lidar_scans)
        self.setup_s = self.navigator.setup_s
        self.provenance = self._provenance(self.navigator)

    def messages(self, navigator=None):
        """The dataset's messages this run uses, in time order."""
        nav = navigator or self.navigator
        return self.dataset.messages(
            message_kinds(self.cfg, nav), scans=self.scans, scan_source=_scan_reader
        )

    def run(self, progress: bool = False) -> ReplayResult:
        """Replay the dataset (see the class docstring) and return the result."""
        t0 = time.perf_counter()
        for sink in self.sinks:
            sink.on_start(self)
        result = self._run_once(self.navigator, progress, self.sinks)
        previous = self.navigator
        from .navigator import Navigator

        heading = None if result.interrupted else previous.smoothed_heading()
        if heading is not None:  # the offset smoothed over the first pass, from the first second
            log.info("heading pass 2: %s", heading.description)
            nav = Navigator(self.cfg, self.context, lidar_from=previous, heading=heading)
            again = self._run_once(nav, progress, [])
            previous = nav
            again.online, again.stats["heading_passes"] = result.online, 2
            _keep_online_outputs(again, result)
            result = again
        passes = (
            self.cfg.nlos.smoothed_passes
            if (self.nlos is not None and self.cfg.method == "fgo")
            else 0
        )
        passes = 0 if result.interrupted else passes
        for i in range(passes):
            track = {
                (e.time.week, round(e.time.tow, 6)): (e.pos_ecef_m, e.sigma_enu_m)
                for e in result.estimates
            }
            log.info("map pass %d: re-classifying satellites from the smoothed trajectory", i + 2)
            context = self.context.with_(map_positions=track, building_map=self.nlos.map)
            # the same messages; the LiDAR front-end's work (KISS-ICP, keyframes, walls) is the
            # first pass's, taken over, so only the GNSS epochs need reading again
            nav = Navigator(self.cfg, context, lidar_from=previous)
            again = self._run_once(nav, progress, [])
            previous = nav
            again.online, again.stats["map_passes"] = result.online, i + 2
            _keep_online_outputs(again, result)
            result = again
        self.provenance = result.provenance = self._provenance(previous)
        result.runtime_s = time.perf_counter() - t0 + self.setup_s  # the set-up is processing too
        result.stats["setup_s"] = self.setup_s
        for w in result.warnings:
            log.warning("%s", w)
        if result.faults:
            log.warning(
                "faults in this replay: %s",
                ", ".join(f"{k} x{v}" for k, v in result.faults.items()),
            )
        for sink in self.sinks:
            sink.on_finish(result)
        return result

    def _provenance(self, nav) -> dict:
        """What ``nav``'s estimator consumed (its resolved front-ends) and the truth's uses."""
        from .provenance import replay_provenance

        baro = nav.context.barometer if getattr(nav, "baro", None) is not None else None
        return replay_provenance(
            self.dataset, self.cfg, nav.lidar, nav.nlos, nav.map_frontend, barometer=baro
        )

    def _run_once(self, nav, progress: bool, sinks: list[Sink]) -> ReplayResult:
        t0 = time.perf_counter()
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(
                total=len(self.dataset),
                unit="epoch",
                desc=f"{self.cfg.name} on {self.dataset.name}",
            )
        try:
            # a Ctrl-C lands between two messages, never half-way through adding one
            with BetweenMessages() as signals:
                for msg in self.messages(nav):
                    nav.push(msg)
                    if bar is not None and isinstance(msg, GnssEpoch):
                        bar.update(1)
                    self._hand(nav, sinks)
                    signals.check()
            result = nav.finish()
        except KeyboardInterrupt:
            result = nav.finish(interrupted=True)
        self._hand(nav, sinks)
        if bar is not None:
            bar.close()
        result.runtime_s = time.perf_counter() - t0
        return result

    @staticmethod
    def _hand(nav, sinks: list[Sink]) -> None:
        records = nav.records()
        for rec in records:
            for sink in sinks:
                sink.on_epoch(rec)


def _keep_online_outputs(again: ReplayResult, first: ReplayResult) -> None:
    """A later pass reports the first pass's online outputs (they are what ran in real time)."""
    again.lagged, again.refused_online = first.lagged, first.refused_online
    again.epoch_times_s = first.epoch_times_s
    again.epoch_waits_s = first.epoch_waits_s
    from .results import heading_state_stats  # results reads ReplayResult from here

    # the first pass's heading state, carried through every later pass
    held = first.stats.get("heading_state_online") or heading_state_stats(first.estimators)
    if held:
        again.stats["heading_state_online"] = held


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

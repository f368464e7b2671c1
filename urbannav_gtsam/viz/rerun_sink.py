"""A pipeline sink that streams a replay to the Rerun viewer (live) and/or an ``.rrd`` file.

Everything 3D is logged in metres in a local ENU frame at the dataset origin (the building
map's frame when a map is used), under the ``world`` entity (view coordinates RIGHT_HAND_Z_UP):

* ``world/buildings``            static Mesh3D of the building map (grey), if a map is used;
* ``world/truth``                static LineStrips3D of the reference trajectory (green);
* ``world/receiver``             Points3D, the online estimate at each epoch;
* ``world/receiver/sigma``       Ellipsoids3D, its 1-sigma ENU extent (half sizes = sigma ENU);
* ``world/receiver/satellites``  LineStrips3D, rays towards each satellite coloured by the
  building map's class: LOS green, NLOS red, EDGE orange, excluded dark red, UNKNOWN (or no
  map: every satellite the estimator used) blue;
* ``world/gnss_only``            Points3D, the epoch's GPS-only single-point fix (the baseline the
  fusion is measured against; pink), where the pipeline computed one;
* ``world/online``               LineStrips3D, the online trajectory so far;
* ``world/smoothed``             static LineStrips3D, the final (smoothed) trajectory (blue);
* ``world/lidar/scan``           Points3D, the epoch's LiDAR scan placed at the sensor (light cyan,
  small; strided down to at most ``SCAN_MAX_POINTS`` points);
* ``world/lidar/walls``          Points3D, the points of the fitted walls (orange, larger);
* ``world/lidar/particles``      Points3D, the map-matching particles, colour and radius by weight
  (relative to the epoch's largest: dark purple to bright yellow);
* ``world/lidar/match``          Points3D, the accepted map match (a big magenta point), empty at
  epochs without a match (so a stale match is not shown);
* ``world/pointcloud_map``       static Points3D, at the end: the scans anchored at the final
  trajectory (``lidar.pointcloud_map.build_map``, 1 m voxels, coloured by height), if the
  replay used LiDAR and the dataset has raw scans;
* ``plots/error_2d_m``, ``plots/satellites_used``, ``plots/nlos_count``, ``plots/step_time_ms``,
  ``plots/wall_points``: Scalars (the 2D error against the truth interpolated at the epoch; NLOS
  count only with a map; the number of wall points only at epochs with a wall fit).

The LiDAR entities come from ``EpochRecord.lidar`` (a ``lidar.view.LidarView``: offsets from the
sensor in ENU axes, added to the sensor's position in this frame); a missing field, an empty
array or non-finite points just mean no points at that epoch. Once a view has been seen, an epoch
without one logs empty point sets (nothing stale stays on screen).

To keep the cost low (a few % of the replay), each epoch is only buffered as numpy arrays; every
1 s of wall time (and at the end) the buffered receiver, sigma, rays, LiDAR point sets and plots
go out in columns (``send_columns``; the point sets partitioned per epoch, the fixed colours and
radii of the scan, walls and match logged once, static), with the online trajectory so far as
one strip. A live viewer therefore lags the replay by at most about 1 s. What the LiDAR
entities cost per epoch is measured by ``scripts/bench_rerun.py --case lidar-stream``; the
point-cloud map is built once, at the end.

Timelines: ``gps_time`` is a *duration* timeline holding GPS seconds since the GPS epoch
(week * 604800 + tow; a duration rather than a timestamp, which Rerun would show as a wrong
Unix calendar date), and ``epoch`` is the sequence number of the processed epoch.
"""

from __future__ import annotations

import logging
import os
import shutil
import socket
import sys
import time
from pathlib import Path
from urllib.parse import urlparse
from uuid import uuid4

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from urbannav_gtsam.geodesy import LocalFrame
from urbannav_gtsam.sinks import Sink

log = logging.getLogger("urbannav_gtsam.viz")

APP_ID = "urbannav_gtsam"
DEFAULT_URL = "rerun+http://127.0.0.1:9876/proxy"
DEFAULT_PORT = 9876

GREY = (160, 160, 160)
GREEN = (40, 200, 60)
RED = (230, 40, 40)
ORANGE = (255, 150, 0)
DARK_RED = (120, 0, 0)
BLUE = (70, 150, 255)  # satellites without a class
TRACK_BLUE = (30, 80, 255)  # the smoothed trajectory
YELLOW = (255, 210, 0)  # the online trajectory
WHITE = (255, 255, 255)
PINK = (255, 105, 180)  # the GPS-only single-point fixes
LIGHT_CYAN = (150, 235, 255)  # LiDAR scan
WALL_ORANGE = (255, 120, 20)  # fitted wall points
MAGENTA = (255, 0, 255)  # the accepted map match
# particle weight colormap, dark to bright (plasma-like anchors)
WEIGHT_COLOURS = np.array(
    [(13, 8, 135), (126, 3, 168), (204, 71, 120), (248, 149, 64), (240, 249, 33)], float
)
SCAN_MAX_POINTS = 2500  # scan points shown per epoch (a stride keeps the cost low)
WALL_MAX_POINTS = 4000
PARTICLE_MAX = 2000  # heaviest particles shown per epoch
MAP_VOXEL_M = 1.0  # voxel of the final point-cloud map [m]
LIDAR_STYLE = {  # entity -> (colour, radius [m]), logged static once
    "world/lidar/scan": (LIGHT_CYAN, 0.06),
    "world/lidar/walls": (WALL_ORANGE, 0.18),
    "world/lidar/match": (MAGENTA, 1.2),
}
RAY_COLOURS = {"LOS": GREEN, "NLOS": RED, "EDGE": ORANGE, "UNKNOWN": BLUE}

PLOTS = ("plots/error_2d_m", "plots/satellites_used", "plots/nlos_count", "plots/step_time_ms")
PLOT_NAMES = ("2D error to truth [m]", "satellites used", "NLOS satellites", "step time [ms]")
WALL_PLOT, WALL_PLOT_NAME = "plots/wall_points", "wall points"


class RerunViewerError(RuntimeError):
    """No live Rerun viewer could be spawned or reached."""


def _listening(host: str, port: int, timeout_s: float = 0.3) -> bool:
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return True
    except OSError:
        return False


def _vertex_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals (the map's faces do not share vertices, so they stay flat)."""
    v = np.asarray(vertices, np.float64)
    t = np.asarray(triangles, np.int64)
    fn = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, t[:, k], fn)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, norm, out=np.tile([0.0, 0.0, 1.0], (len(v), 1)), where=norm > 0)


def _split_at_gaps(times_s: np.ndarray, pts: np.ndarray, max_gap_s: float) -> list[np.ndarray]:
    """The polyline cut where consecutive samples are more than ``max_gap_s`` apart."""
    if len(pts) == 0:
        return []
    cuts = np.flatnonzero(np.diff(times_s) > max_gap_s) + 1
    return [p for p in np.split(pts, cuts) if len(p)]


def _weight_colours(w: np.ndarray) -> np.ndarray:
    """(n,3) uint8 colours of weights in [0, 1] along ``WEIGHT_COLOURS`` (dark to bright)."""
    x = np.clip(w, 0.0, 1.0) * (len(WEIGHT_COLOURS) - 1)
    i = np.minimum(x.astype(np.int64), len(WEIGHT_COLOURS) - 2)
    f = (x - i)[:, None]
    return (WEIGHT_COLOURS[i] * (1.0 - f) + WEIGHT_COLOURS[i + 1] * f).astype(np.uint8)


def _height_colours(z: np.ndarray) -> np.ndarray:
    """(n,3) uint8 colours by height (2nd to 98th percentile of ``z`` spread over the colormap)."""
    if len(z) == 0:
        return np.zeros((0, 3), np.uint8)
    lo, hi = np.percentile(z, [2.0, 98.0])
    return _weight_colours((z - lo) / max(float(hi - lo), 1e-6))


def _points(a, base: np.ndarray, max_points: int | None = None) -> np.ndarray:
    """(n,3) float32 of the offsets ``a`` (None, or anything of 3*n numbers) strided down to at
    most ``max_points``, rows with a non-finite coordinate dropped, plus ``base`` (ENU [m])."""
    if a is None:
        return np.zeros((0, 3), np.float32)
    a = np.asarray(a, np.float32)
    if a.size == 0 or a.size % 3:
        if a.size:
            log.debug("LiDAR view: an array of %d numbers is not (n,3) points; not shown", a.size)
        return np.zeros((0, 3), np.float32)
    a = a.reshape(-1, 3)
    if max_points is not None and len(a) > max_points:
        a = a[:: -(-len(a) // max_points)]
    ok = np.isfinite(a).all(axis=1)
    return (a if ok.all() else a[ok]) + np.asarray(base, np.float32)


def viewer_command(port: int = DEFAULT_PORT) -> list[str]:
    """The command that starts a Rerun viewer on ``port``, bound to loopback only (the viewer's
    own default, 0.0.0.0, would expose the replay to the network)."""
    return ["rerun", "--port", str(port), "--bind", "127.0.0.1", "--memory-limit", "75%"]


def spawn_viewer(port: int = DEFAULT_PORT, timeout_s: float = 10.0) -> None:
    """Start a detached Rerun viewer listening on 127.0.0.1:``port`` and wait until it listens."""
    import subprocess
    import time

    try:
        subprocess.Popen(
            viewer_command(port),
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
        )
    except OSError as exc:
        raise RerunViewerError(f"spawning the Rerun viewer failed: {exc}") from exc
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if _listening("127.0.0.1", port, timeout_s=0.2):
            return
        time.sleep(0.1)
    raise RerunViewerError(
        f"the spawned Rerun viewer is not listening on 127.0.0.1:{port} after {timeout_s:.0f} s"
    )


class RerunSink(Sink):
    """Pipeline sink logging a replay to Rerun (see the module docstring for the entities).

    ``save_path``: write an ``.rrd`` recording there (headless). ``spawn``: show it live in a
    viewer: connect to one already listening on the default port, else spawn one (needs a
    display). ``connect``: the gRPC URL of a running viewer (e.g. ``rerun+http://host:9876/proxy``).
    Without a live viewer the recording still goes to ``save_path``; a viewer that cannot be
    reached is reported as a warning, never as an error of the replay.
    ``sat_ray_length_m``: length of the satellite rays drawn from the receiver [m].
    ``pointcloud_map``: log ``world/pointcloud_map`` at the end (when the replay can make one; it
    reads every scan again).
    ``cost_s`` accumulates the wall time spent in this sink [s].
    """

    # Buffered epochs go out at most every FLUSH_INTERVAL_S of wall time (and at the end): few
    # large sends, since each SDK call may hand the GIL to the estimator's batch thread and
    # wait a whole switch interval (5 ms) to get it back.
    FLUSH_INTERVAL_S = 1.0

    def __init__(
        self,
        save_path: Path | None = None,
        spawn: bool = False,
        connect: str | None = None,
        sat_ray_length_m: float = 60.0,
        pointcloud_map: bool = True,
    ) -> None:
        self.save_path = None if save_path is None else Path(save_path)
        self.spawn = bool(spawn)
        self.connect = connect
        self.sat_ray_length_m = float(sat_ray_length_m)
        self.pointcloud_map = bool(pointcloud_map)
        self.cost_s = 0.0
        self.live = False
        self._rec: rr.RecordingStream | None = None
        self._frame: LocalFrame | None = None
        self._truth = None
        self._max_gap_s = 5.0
        self._k = 0
        self._track = np.empty((0, 3))
        self._n_track = 0
        self._last_send_s = 0.0
        self._scans = None  # the dataset's raw LiDAR scans (for the point-cloud map), if any
        self._lidar_seen = (
            False  # a LidarView arrived: from then on every epoch logs the LiDAR entities
        )
        self._wall_plot_named = False
        self._reset_scene_buffer()
        self._reset_lidar_buffer()
        self._reset_plot_buffer()

    # ------------------------------------------------------------------ sink protocol
    def _timed(self, fn, arg) -> None:
        """Run one sink step, adding its wall time to ``cost_s`` (the logging overhead)."""
        t0 = time.perf_counter()
        try:
            fn(arg)
        finally:
            self.cost_s += time.perf_counter() - t0

    def on_start(self, replay) -> None:
        self._timed(self._start, replay)

    def on_epoch(self, record) -> None:
        if self._rec is not None:
            self._timed(self._epoch, record)

    def on_finish(self, result) -> None:
        if self._rec is not None:
            self._timed(self._finish, result)

    # ------------------------------------------------------------------ start
    def _open_live(self) -> rr.GrpcSink:
        """A gRPC sink to a live viewer: the given URL, a viewer already running, or a spawned one."""
        url = self.connect or DEFAULT_URL
        parsed = urlparse(url)
        host, port = parsed.hostname or "127.0.0.1", parsed.port or DEFAULT_PORT
        if _listening(host, port):
            return rr.GrpcSink(url)
        if self.connect is not None:
            raise RerunViewerError(f"no Rerun viewer is listening at {url}")
        if sys.platform.startswith("linux") and not (
            os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
        ):
            raise RerunViewerError(
                "cannot spawn the Rerun viewer: no display (neither DISPLAY nor WAYLAND_DISPLAY is set)"
            )
        if shutil.which("rerun") is None:
            raise RerunViewerError(
                "cannot spawn the Rerun viewer: the `rerun` executable is not on PATH"
            )
        spawn_viewer()
        return rr.GrpcSink(DEFAULT_URL)

    def _start(self, replay) -> None:
        ds = replay.dataset
        rec = rr.RecordingStream(APP_ID, recording_id=uuid4())
        sinks: list = []
        if self.spawn or self.connect is not None:
            try:
                sinks.append(self._open_live())
                self.live = True
            except RerunViewerError as exc:
                alt = (
                    f"recording to {self.save_path} only"
                    if self.save_path is not None
                    else "nothing will be shown"
                )
                log.warning(
                    "%s; %s. Start a viewer yourself with `rerun` (a running viewer on port %d is "
                    "connected to automatically), or record to a file with --rerun-save FILE.rrd and "
                    "open it with `rerun FILE.rrd`",
                    exc,
                    alt,
                    DEFAULT_PORT,
                )
        if self.save_path is not None:
            self.save_path.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(self.save_path)))
        if not sinks:
            return  # nothing to log to: stay disabled (a bare stream would buffer everything)
        rec.set_sinks(
            *sinks,
            default_blueprint=self._blueprint(lidar=getattr(replay, "lidar", None) is not None),
        )
        rec.send_recording_name(f"{ds.name} / {replay.cfg.name}")
        self._rec = rec
        self._last_send_s = time.perf_counter()

        bmap = replay.nlos.map if replay.nlos is not None else None
        if bmap is not None:
            self._frame = bmap.frame
        elif ds.origin_ecef_m is not None:
            self._frame = LocalFrame(ds.origin_ecef_m)
        elif ds.truth is not None and len(ds.truth):
            self._frame = LocalFrame(ds.truth.pos_ecef_m[0])
        # else: at the first estimate
        self._truth = ds.truth if (ds.truth is not None and len(ds.truth)) else None
        self._max_gap_s = float(getattr(replay.cfg.dataset, "max_gap_s", 5.0))
        self._scans = getattr(getattr(replay, "lidar", None), "scans", None) or getattr(
            ds, "lidar_scans", None
        )

        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        if bmap is not None and len(getattr(bmap, "triangles", ())):
            rec.log(
                "world/buildings",
                rr.Mesh3D(
                    vertex_positions=bmap.vertices,
                    triangle_indices=bmap.triangles,
                    vertex_normals=_vertex_normals(bmap.vertices, bmap.triangles),
                    albedo_factor=GREY,
                ),
                static=True,
            )
        if self._truth is not None and self._frame is not None:
            enu = self._frame.to_enu(self._truth.pos_ecef_m)
            t = np.array([tt.total_seconds for tt in self._truth.times])
            rec.log(
                "world/truth",
                rr.LineStrips3D(
                    _split_at_gaps(t, enu, max(self._max_gap_s, 1.5)),
                    colors=GREEN,
                    radii=0.25,
                    labels="truth",
                ),
                static=True,
            )
        for path, name in zip(PLOTS, PLOT_NAMES):
            rec.log(path, rr.SeriesLines(names=name), static=True)
        rec.log(
            "world/receiver/satellites", rr.LineStrips3D.from_fields(show_labels=False), static=True
        )  # ids on hover

    @staticmethod
    def _blueprint(lidar: bool = False) -> rrb.Blueprint:
        plots = list(zip(PLOTS, PLOT_NAMES)) + ([(WALL_PLOT, WALL_PLOT_NAME)] if lidar else [])
        return rrb.Blueprint(
            rrb.Horizontal(
                rrb.Spatial3DView(origin="world", name="ENU at the dataset origin"),
                rrb.Vertical(*[rrb.TimeSeriesView(origin=p, name=n) for p, n in plots]),
                column_shares=[3, 2],
            ),
            collapse_panels=True,
        )

    # ------------------------------------------------------------------ epochs
    def _reset_scene_buffer(self) -> None:
        self._s_t: list[float] = []  # GPS seconds
        self._s_k: list[int] = []
        self._s_p: list[np.ndarray] = []  # receiver ENU
        self._s_spp: list[np.ndarray] = []  # the GPS-only single-point fix ENU (NaN where none)
        self._s_sig: list[np.ndarray] = []  # sigma ENU (may hold NaN)
        self._s_nrays: list[int] = []
        self._s_rays: list[np.ndarray] = []  # (n, 2, 3) per epoch
        self._s_cols: list[np.ndarray] = []  # (n, 3) uint8 per epoch
        self._s_ids: list[np.ndarray] = []

    def _reset_lidar_buffer(self) -> None:
        self._l_t: list[float] = []  # GPS seconds of the epochs with LiDAR rows
        self._l_k: list[int] = []
        self._l_scan: list[np.ndarray] = []  # (n,3) float32 ENU per epoch, the same below
        self._l_walls: list[np.ndarray] = []
        self._l_part: list[np.ndarray] = []
        self._l_pw: list[np.ndarray] = []  # (n,) particle weight / the epoch's largest
        self._l_best: list[np.ndarray] = []  # (0,3) or (1,3)

    def _reset_plot_buffer(self) -> None:
        self._b_times: list = []  # GpsTime
        self._b_k: list[int] = []
        self._b_pos: list[np.ndarray] = []
        self._b_used: list[int] = []
        self._b_nlos: list[float] = []  # NaN where no map labels
        self._b_step_ms: list[float] = []
        self._b_walls: list[float] = []  # NaN where no wall fit

    def _epoch(self, record) -> None:
        """Buffer this epoch (numpy only); the buffers go out in columns every few epochs."""
        est = record.estimate
        if self._frame is None:
            self._frame = LocalFrame(est.pos_ecef_m)
        frame = self._frame
        rx_ecef = np.asarray(est.pos_ecef_m, float)
        p = frame.to_enu(rx_ecef)
        k = self._k
        self._k += 1
        t = est.time.total_seconds

        # satellite rays: every satellite the map looked at (excluded ones too), else those used
        nlos = float("nan")
        if record.visibility is not None:
            prs, labels = record.visibility
            vis = np.asarray(labels.visibility).astype(str)
            colours = np.empty((len(vis), 3), np.uint8)
            colours[:] = BLUE
            for name, c in RAY_COLOURS.items():
                colours[vis == name] = c
            colours[np.asarray(labels.action).astype(str) == "excluded"] = DARK_RED
            nlos = float(np.sum(vis == "NLOS"))
        else:
            prs = record.measurements
            colours = np.empty((len(prs), 3), np.uint8)
            colours[:] = BLUE
        los = np.asarray(prs.sat_pos_ecef_m, float) - rx_ecef
        d = (los / np.linalg.norm(los, axis=1, keepdims=True)) @ frame.rotation.T
        rays = np.empty((len(d), 2, 3))
        rays[:, 0], rays[:, 1] = p, p + self.sat_ray_length_m * d

        self._s_t.append(t)
        self._s_k.append(k)
        self._s_p.append(p)
        spp = getattr(record, "spp_ecef_m", None)
        self._s_spp.append(
            frame.to_enu(np.asarray(spp, float)) if spp is not None else np.full(3, np.nan)
        )
        self._s_sig.append(np.asarray(est.sigma_enu_m, float))
        self._s_nrays.append(len(rays))
        self._s_rays.append(rays)
        self._s_cols.append(colours)
        self._s_ids.append(np.asarray(prs.sat_id).astype(str))

        if self._n_track == len(self._track):
            self._track = np.resize(self._track, (max(256, 2 * len(self._track)), 3))
        self._track[self._n_track] = p
        self._n_track += 1

        self._b_times.append(est.time)
        self._b_k.append(k)
        self._b_pos.append(rx_ecef)
        self._b_used.append(len(record.measurements))
        self._b_nlos.append(nlos)
        self._b_step_ms.append(1e3 * float(record.step_time_s))
        self._b_walls.append(self._buffer_lidar(getattr(record, "lidar", None), p, t, k))
        now = time.perf_counter()
        if now - self._last_send_s >= self.FLUSH_INTERVAL_S:
            self._send_scene()
            self._send_plots()
            self._last_send_s = now

    def _buffer_lidar(self, view, p_rx: np.ndarray, t: float, k: int) -> float:
        """Buffer the LiDAR point sets of this epoch (empty ones without a view, once one was seen);
        return the number of wall points (NaN without a wall fit)."""
        if view is None and not self._lidar_seen:
            return float("nan")
        if not self._lidar_seen:
            self._lidar_seen = True
            for path, (colour, radius) in LIDAR_STYLE.items():
                self._rec.log(
                    path, rr.Points3D.from_fields(colors=colour, radii=radius), static=True
                )
        empty = np.zeros((0, 3), np.float32)
        scan = walls = parts = best = empty
        pw = np.zeros(0, np.float32)
        n_walls = float("nan")
        if view is not None:
            sensor = getattr(view, "sensor_ecef_m", None)
            base = None
            if sensor is not None:
                sensor = np.asarray(sensor, float).reshape(-1)
                if sensor.size == 3 and np.all(np.isfinite(sensor)):
                    base = self._frame.to_enu(sensor)
            if base is None:
                base = p_rx  # no sensor position: the estimate it was taken from
            scan = _points(getattr(view, "scan_enu_m", None), base, SCAN_MAX_POINTS)
            wall_offsets = getattr(view, "wall_points_enu_m", None)
            walls = _points(wall_offsets, base)
            if wall_offsets is not None:
                n_walls = float(len(walls))  # the finite ones; the display keeps a stride of them
            if len(walls) > WALL_MAX_POINTS:
                walls = walls[:: -(-len(walls) // WALL_MAX_POINTS)]
            parts, pw = self._particles(view, base)
            best = _points(getattr(view, "best_enu_m", None), base)[:1]
        self._l_t.append(t)
        self._l_k.append(k)
        self._l_scan.append(scan)
        self._l_walls.append(walls)
        self._l_part.append(parts)
        self._l_pw.append(pw)
        self._l_best.append(best)
        return n_walls

    @staticmethod
    def _particles(view, base: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(n,3) float32 ENU of the (heaviest ``PARTICLE_MAX``) finite particles and their weights
        relative to the largest (uniform 1 when the weights are missing or do not match)."""
        a = getattr(view, "particles_enu_m", None)
        if a is None:
            return np.zeros((0, 3), np.float32), np.zeros(0, np.float32)
        a = np.asarray(a, np.float32)
        if a.size == 0 or a.size % 3:
            return np.zeros((0, 3), np.float32), np.zeros(0, np.float32)
        a = a.reshape(-1, 3)
        w = getattr(view, "particle_weights", None)
        w = None if w is None else np.asarray(w, np.float32).reshape(-1)
        if w is None or len(w) != len(a):
            w = np.ones(len(a), np.float32)
        ok = np.isfinite(a).all(axis=1) & np.isfinite(w)
        a, w = a[ok], np.maximum(w[ok], 0.0)
        if len(a) > PARTICLE_MAX:
            keep = np.argpartition(w, len(w) - PARTICLE_MAX)[-PARTICLE_MAX:]
            a, w = a[keep], w[keep]
        top = float(w.max()) if len(w) else 0.0
        return a + np.asarray(base, np.float32), (
            w / top if top > 0.0 else np.ones(len(w), np.float32)
        )

    def _send_lidar(self) -> None:
        """The buffered LiDAR point sets, one ``send_columns`` per entity (partitioned per epoch)."""
        if not self._l_k:
            return
        rec = self._rec
        idx = self._index(np.asarray(self._l_t), np.asarray(self._l_k, np.int64))
        for path, parts in (
            ("world/lidar/scan", self._l_scan),
            ("world/lidar/walls", self._l_walls),
            ("world/lidar/match", self._l_best),
        ):
            rec.send_columns(
                path,
                indexes=idx,
                columns=rr.Points3D.columns(positions=np.concatenate(parts)).partition(
                    [len(x) for x in parts]
                ),
            )
        w = np.concatenate(self._l_pw)
        rec.send_columns(
            "world/lidar/particles",
            indexes=idx,
            columns=rr.Points3D.columns(
                positions=np.concatenate(self._l_part),
                colors=_weight_colours(w),
                radii=(0.15 + 0.45 * w).astype(np.float32),
            ).partition([len(x) for x in self._l_part]),
        )
        self._reset_lidar_buffer()

    @staticmethod
    def _index(t: np.ndarray, k: np.ndarray) -> list:
        return [rr.TimeColumn("gps_time", duration=t), rr.TimeColumn("epoch", sequence=k)]

    def _send_scene(self) -> None:
        """Receiver, sigma ellipsoid and satellite rays of the buffered epochs, in columns; then
        the online trajectory so far (one strip, at the last buffered epoch)."""
        if not self._s_k:
            return
        rec = self._rec
        t, k = np.asarray(self._s_t), np.asarray(self._s_k, np.int64)
        n = len(k)
        p = np.asarray(self._s_p)
        rec.send_columns(
            "world/receiver",
            indexes=self._index(t, k),
            columns=rr.Points3D.columns(
                positions=p, colors=np.tile(WHITE, (n, 1)), radii=np.full(n, 0.8)
            ),
        )
        spp = np.asarray(self._s_spp).reshape(-1, 3)
        has = np.all(np.isfinite(spp), axis=1)
        if np.any(has):
            m = int(has.sum())
            rec.send_columns(
                "world/gnss_only",
                indexes=self._index(t[has], k[has]),
                columns=rr.Points3D.columns(
                    positions=spp[has], colors=np.tile(PINK, (m, 1)), radii=np.full(m, 0.6)
                ),
            )
        sig = np.asarray(self._s_sig)
        ok = np.all(np.isfinite(sig), axis=1)
        if np.any(ok):
            m = int(ok.sum())
            rec.send_columns(
                "world/receiver/sigma",
                indexes=self._index(t[ok], k[ok]),
                columns=rr.Ellipsoids3D.columns(
                    centers=p[ok],
                    half_sizes=sig[ok],
                    colors=np.tile(WHITE, (m, 1)),
                    line_radii=np.full(m, 0.05),
                ),
            )
        nrays = np.asarray(self._s_nrays, np.int64)
        rays = np.concatenate(self._s_rays)
        rec.send_columns(
            "world/receiver/satellites",
            indexes=self._index(t, k),
            columns=rr.LineStrips3D.columns(
                strips=rays,
                colors=np.concatenate(self._s_cols),
                labels=np.concatenate(self._s_ids),
                radii=np.full(len(rays), 0.1, np.float32),
            ).partition(nrays),
        )
        rec.set_time("gps_time", duration=float(t[-1]))
        rec.set_time("epoch", sequence=int(k[-1]))
        rec.log(
            "world/online",
            rr.LineStrips3D([self._track[: self._n_track]], colors=YELLOW, radii=0.15),
        )
        self._reset_scene_buffer()
        self._send_lidar()

    def _send_plots(self) -> None:
        """The buffered scalar series as columns (one ``send_columns`` per plot)."""
        if not self._b_k:
            return
        from urbannav_gtsam.datasets.truth import truth_at

        t = np.array([tt.total_seconds for tt in self._b_times])
        k = np.asarray(self._b_k, np.int64)
        series = {
            "plots/satellites_used": (np.ones(len(k), bool), np.asarray(self._b_used, float)),
            "plots/step_time_ms": (np.ones(len(k), bool), np.asarray(self._b_step_ms, float)),
        }
        nlos = np.asarray(self._b_nlos, float)
        series["plots/nlos_count"] = (np.isfinite(nlos), nlos)
        walls = np.asarray(self._b_walls, float)
        if np.any(np.isfinite(walls)):
            series[WALL_PLOT] = (np.isfinite(walls), walls)
            if not self._wall_plot_named:
                self._rec.log(WALL_PLOT, rr.SeriesLines(names=WALL_PLOT_NAME), static=True)
                self._wall_plot_named = True
        if self._truth is not None:
            truth = truth_at(self._truth, self._b_times)
            d_enu = (np.asarray(self._b_pos) - truth) @ self._frame.rotation.T
            err = np.hypot(d_enu[:, 0], d_enu[:, 1])
            series["plots/error_2d_m"] = (np.isfinite(err), err)
        for path, (ok, values) in series.items():
            if np.any(ok):
                self._rec.send_columns(
                    path,
                    indexes=self._index(t[ok], k[ok]),
                    columns=rr.Scalars.columns(scalars=values[ok]),
                )
        self._reset_plot_buffer()

    # ------------------------------------------------------------------ finish
    def _finish(self, result) -> None:
        rec = self._rec
        self._send_scene()  # the rest, and the complete online track at the last epoch's time
        self._send_plots()
        est = list(result.estimates)
        if est and self._frame is not None:
            enu = self._frame.to_enu(np.array([e.pos_ecef_m for e in est]))
            t = np.array([e.time.total_seconds for e in est])
            rec.log(
                "world/smoothed",
                rr.LineStrips3D(
                    _split_at_gaps(t, enu, self._max_gap_s),
                    colors=TRACK_BLUE,
                    radii=0.2,
                    labels="final trajectory",
                ),
                static=True,
            )
        if self.pointcloud_map:
            self._log_pointcloud_map(result)
        try:
            rec.flush(timeout_sec=30.0)
        except Exception as exc:
            log.warning("flushing the Rerun recording failed: %s", exc)
        rec.disconnect()  # closes the file (writes its footer) and the viewer connection
        self._rec = None

    def _log_pointcloud_map(self, result) -> None:
        """``world/pointcloud_map``: the scans anchored at the final trajectory, as the results'
        ``pointcloud_map.ply`` (see ``results.write_pointcloud_map``) but in this sink's frame and
        at 1 m voxels. Skipped (debug log) without LiDAR inputs, raw scans or estimates; a failure
        is a warning, never an error of the replay."""
        li = getattr(result, "lidar", None)
        estimates = list(getattr(result, "estimates", None) or [])
        missing = [
            what
            for what, ok in (
                ("LiDAR inputs", li is not None),
                ("raw scans", self._scans is not None),
                ("estimates", bool(estimates)),
                ("frame", self._frame is not None),
            )
            if not ok
        ]
        if missing:
            log.debug("no point-cloud map in the Rerun recording: no %s", ", ".join(missing))
            return
        try:
            from urbannav_gtsam.lidar.pointcloud_map import (
                build_map,
                build_map_from_keyframes,
            )
            from urbannav_gtsam.pipeline import open_scan_source

            kfs = getattr(result, "keyframes", None)
            if kfs is not None and len(kfs):  # the replay's keyframes: no second read of the scans
                pts = build_map_from_keyframes(
                    kfs, estimates, self._frame.origin_ecef_m, voxel_m=MAP_VOXEL_M
                )
            else:
                heading = getattr(
                    li.compass, "compass", li.compass
                )  # the raw compass: queried out of order
                pts = build_map(
                    open_scan_source(Path(self._scans)),
                    estimates,
                    heading,
                    self._frame.origin_ecef_m,
                    mount_yaw_rad=float(getattr(li, "mount_yaw_rad", 0.0)),
                    voxel_m=MAP_VOXEL_M,
                )
            pts = np.asarray(pts, np.float32).reshape(-1, 3)
            pts = pts[np.isfinite(pts).all(axis=1)]
            if len(pts) == 0:
                log.debug(
                    "no point-cloud map in the Rerun recording: no scan inside the trajectory"
                )
                return
            self._rec.log(
                "world/pointcloud_map",
                rr.Points3D(pts, colors=_height_colours(pts[:, 2]), radii=0.12),
                static=True,
            )
        except Exception as exc:
            log.warning("point-cloud map not logged to Rerun: %s", exc)

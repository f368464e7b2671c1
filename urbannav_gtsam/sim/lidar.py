"""Simulated Velodyne VLP-16 LiDAR: Open3D ray casting of a building mesh in local ENU.

The scan model, record, writer and reader live in :mod:`urbannav_gtsam.lidar.scan_format`
(production reads scans without the simulator); they are re-exported here for the simulator.

Frames and units:
  * Scene and simulator: a LOCAL ENU frame in metres (x East, y North, z Up) around the city.
    Open3D casts rays in float32, so coordinates must stay small (never ECEF):
    ``|coordinate| <= MAX_COORD_M`` is enforced.
  * Sensor frame and scan grid: see :mod:`urbannav_gtsam.lidar.scan_format`.

Moving traffic: :meth:`LidarSimulator.scans` takes per-scan extra meshes (the world's moving
vehicles where they are at that scan's time, built by the scenario in local ENU); each is cast
as a second tiny Open3D scene and every ray keeps the nearer of the two hits.
"""

from __future__ import annotations

import numpy as np

from urbannav_gtsam.lidar.scan_format import (
    SENSOR_FILE,
    LidarScan,
    ScanFileError,
    ScanWriter,
    SimScanReader,
    Vlp16Model,
    ranges_to_points,
    write_scans,
)

__all__ = [
    "MAX_COORD_M",
    "SENSOR_FILE",
    "LidarScan",
    "LidarSimulator",
    "ScanFileError",
    "ScanWriter",
    "SimScanReader",
    "Vlp16Model",
    "ranges_to_points",
    "write_scans",
]

MAX_COORD_M = 1.0e5  # largest |ENU coordinate| [m] accepted (float32 ray casting)


def _check_coords(name: str, a: np.ndarray) -> None:
    if not np.all(np.isfinite(a)) or (a.size and np.abs(a).max() > MAX_COORD_M):
        raise ValueError(
            f"{name}: must be finite local ENU metres with |x| <= {MAX_COORD_M:g} (not ECEF)"
        )


class LidarSimulator:
    """Ray-casts a :class:`Vlp16Model` against a building mesh plus a flat ground, in local ENU [m].

    ``vertices_enu`` (V,3) [m] and ``triangles`` (T,3) vertex indices form the buildings; a
    horizontal square of half size ``ground_half_size_m`` [m] at ``z = ground_z_m`` centred at
    the origin is the ground. Open3D is imported here so the reader works without it.

    Speed (2-core CPU, 400-box city): ~2.4 ms per 28,800-ray scan, single or batched; the ray
    casting itself is ~2 ms of that and the noise draw ~0.3 ms.
    """

    MAX_RAYS_PER_CAST = 250_000  # rays per ``cast_rays`` call (~100 B of temporaries per ray)

    def __init__(
        self,
        vertices_enu: np.ndarray,
        triangles: np.ndarray,
        ground_z_m: float,
        model: Vlp16Model = Vlp16Model(),
        ground_half_size_m: float = 5000.0,
    ) -> None:
        import open3d as o3d

        v = np.asarray(vertices_enu, dtype=np.float64).reshape(-1, 3)
        t = np.asarray(triangles)
        _check_coords("vertices_enu", v)
        t = np.zeros((0, 3), np.int64) if t.size == 0 else t
        if (
            t.ndim != 2
            or t.shape[1] != 3
            or t.dtype.kind not in "iu"
            or (t.size and not 0 <= t.min() <= t.max() < len(v))
        ):
            raise ValueError("triangles: must be (T,3) integer indices into vertices_enu")
        h, g = float(ground_half_size_m), float(ground_z_m)
        _check_coords("ground", np.array([h, g]))
        if h <= 0.0:
            raise ValueError("ground_half_size_m must be > 0")
        self.model = model
        self.ground_z_m = g
        self._tensor = o3d.core.Tensor.from_numpy
        self._scene = o3d.t.geometry.RaycastingScene()
        ground_v = np.array([[-h, -h, g], [h, -h, g], [h, h, g], [-h, h, g]], np.float32)
        meshes = [(v.astype(np.float32), t), (ground_v, np.array([[0, 1, 2], [0, 2, 3]]))]
        for mv, mt in meshes:
            if len(mt):
                self._scene.add_triangles(self._tensor(mv), self._tensor(mt.astype(np.uint32)))
        self._dirs = np.ascontiguousarray(model.directions.reshape(-1, 3), dtype=np.float32)

    def scan(
        self, position_enu: np.ndarray, yaw_rad: float, rng: np.random.Generator
    ) -> np.ndarray:
        """(n_beams, n_az) float32 ranges [m] (0.0 = no return) from ``position_enu`` (3,) [m]
        with heading ``yaw_rad`` [rad, CCW from East]. Draws one noise sample per ray from ``rng``
        (none if ``range_noise_m == 0``)."""
        p = np.asarray(position_enu, dtype=np.float64)
        if p.shape != (3,):
            raise ValueError(f"position_enu: shape {p.shape}, expected (3,)")
        return self.scans(p[None], np.array([yaw_rad], dtype=np.float64), rng)[0]

    def scans(
        self,
        positions_enu: np.ndarray,
        yaws_rad: np.ndarray,
        rng: np.random.Generator,
        extra_meshes: list | None = None,
    ) -> np.ndarray:
        """(N, n_beams, n_az) float32 ranges [m] for (N,3) positions [m] and (N,) yaws [rad].

        Equal to N :meth:`scan` calls in order with the same ``rng``; rays are cast in batches of
        at most ``MAX_RAYS_PER_CAST``. A return is kept if the noisy range is within
        ``[min_range_m, max_range_m]``. ``extra_meshes`` (N entries, each None or (vertices (V,3)
        [m ENU], triangles (T,3))): geometry only that scan sees (moving traffic at the scan's
        time), cast as a second tiny scene; each ray keeps the nearer hit. The noise draws are
        the same with or without it.
        """
        p = np.asarray(positions_enu, dtype=np.float64)
        y = np.asarray(yaws_rad, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3 or y.shape != (len(p),):
            raise ValueError(f"positions_enu {p.shape} / yaws_rad {y.shape}: expected (N,3) / (N,)")
        _check_coords("positions_enu", p)
        if not np.all(np.isfinite(y)):
            raise ValueError("yaws_rad: must be finite")
        m, d = self.model, self._dirs
        n_rays = len(d)
        out = np.zeros((len(p), m.n_beams, m.n_az), np.float32)
        flat = out.reshape(len(p), n_rays)
        step = max(1, self.MAX_RAYS_PER_CAST // n_rays)
        if extra_meshes is not None and len(extra_meshes) != len(p):
            raise ValueError(f"extra_meshes: {len(extra_meshes)} entries for {len(p)} scans")
        for s in range(0, len(p), step):
            c = np.cos(y[s : s + step]).astype(np.float32)[:, None]
            sn = np.sin(y[s : s + step]).astype(np.float32)[:, None]
            rays = np.empty((len(c), n_rays, 6), np.float32)
            rays[..., :3] = p[s : s + step, None, :]
            rays[..., 3] = c * d[:, 0] - sn * d[:, 1]
            rays[..., 4] = sn * d[:, 0] + c * d[:, 1]
            rays[..., 5] = d[:, 2]
            t_hit = self._scene.cast_rays(self._tensor(rays))["t_hit"].numpy()
            for j in range(len(c)) if extra_meshes is not None else ():
                mesh = extra_meshes[s + j]
                if mesh is not None and len(mesh[1]):
                    t_hit[j] = np.minimum(t_hit[j], self._cast_extra(mesh, rays[j]))
            for j, r in enumerate(t_hit):
                if m.range_noise_m > 0.0:
                    r = r + np.float32(m.range_noise_m) * rng.standard_normal(
                        n_rays, dtype=np.float32
                    )
                ok = np.isfinite(r) & (r >= m.min_range_m) & (r <= m.max_range_m)
                flat[s + j, ok] = r[ok]
        return out

    def _cast_extra(self, mesh: tuple[np.ndarray, np.ndarray], rays: np.ndarray) -> np.ndarray:
        """Hit distances [m] (inf: none) of ``rays`` (R,6) float32 against a small mesh."""
        import open3d as o3d

        v = np.asarray(mesh[0], np.float64).reshape(-1, 3)
        t = np.asarray(mesh[1])
        _check_coords("extra_meshes", v)
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(
            self._tensor(np.ascontiguousarray(v, np.float32)),
            self._tensor(np.ascontiguousarray(t, np.uint32)),
        )
        return scene.cast_rays(self._tensor(rays))["t_hit"].numpy()

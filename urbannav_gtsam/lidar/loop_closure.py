"""Loop closure against the point-cloud map of keyframes anchored at the graph's states.

Every epoch with a keyframe (see ``keyframes``) records it against its state. When the state
being added comes within ``search_radius_m`` (2D) of a state at least ``min_time_gap_s``
older, using the graph's latest estimates of the old states (each re-solve re-anchors them),
ICP (Open3D, point to plane) aligns the two keyframes, starting from the estimates' offset.
The candidate becomes a ``BetweenFactorPoint3`` between the two positions only if

* both keyframes hold at least ``min_points`` points (over the park there is nothing to match),
* the ICP fitness (share of points with a correspondence) is at least ``min_fitness`` and the
  inlier RMSE at most ``max_rmse_m``,
* the correction ICP made to the estimates' offset is at most ``max_correction_m``, and
* the alignment constrains every horizontal direction (the smallest eigenvalue of the
  translation information is at least ``min_information_ratio`` of the largest: a straight
  canyon's two parallel walls leave a loop closure along it unconstrained).

Every candidate, accepted or rejected, is logged with its reason and counted.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from urbannav_gtsam.lidar.keyframes import Keyframe, KeyframeIndex, voxel_downsample
from urbannav_gtsam.records import GpsTime

log = logging.getLogger("urbannav_gtsam.lidar")


class LoopClosureConfig(BaseModel):
    """Loop closure between keyframes (metres, seconds)."""

    model_config = ConfigDict(extra="forbid")
    enabled: bool = False
    search_radius_m: float = Field(
        15.0, gt=0, description="a state this close (2D) to an old one is a candidate [m]"
    )
    min_time_gap_s: float = Field(
        60.0, gt=0, description="the old state is at least this much older [s]"
    )
    attempt_every_s: float = Field(
        2.0, ge=0, description="at most one ICP attempt per this many seconds [s]"
    )
    voxel_m: float = Field(1.0, gt=0, description="keyframe downsample for ICP [m]")
    min_points: int = Field(
        300, ge=10, description="points each keyframe needs after the downsample"
    )
    max_correspondence_m: float = Field(2.0, gt=0, description="ICP correspondence distance [m]")
    max_iterations: int = Field(40, ge=1)
    min_fitness: float = Field(0.5, gt=0, le=1, description="share of points with a correspondence")
    max_rmse_m: float = Field(
        0.3, gt=0, description="RMS point-to-plane distance of the ICP correspondences [m]"
    )
    max_correction_m: float = Field(
        5.0, gt=0, description="largest correction of the estimates' offset [m]"
    )
    min_information_ratio: float = Field(
        0.05, gt=0, le=1, description="weakest / strongest horizontal direction"
    )
    min_vertical_information_ratio: float = Field(
        0.25,
        gt=0,
        description="vertical / strongest horizontal information for the height to count as fixed (the "
        "normals of sparse facade points tilt a little: it takes real floors or roofs)",
    )
    sigma_m: float = Field(0.2, gt=0, description="loop closure sigma per horizontal axis [m]")
    vertical_sigma_m: float = Field(
        5.0,
        gt=0,
        description="its vertical sigma when the ICP saw no horizontal "
        "surface (facades alone leave the height free) [m]",
    )


@dataclass
class LoopCandidate:
    """One loop-closure attempt: the epochs (``k_new``, ``k_old``) and times, the ICP result and
    the decision. ``delta_enu_m``: the position of the new state minus the old one (ENU [m])."""

    k_new: int
    k_old: int
    t_new: GpsTime
    t_old: GpsTime
    distance_m: float
    fitness: float = 0.0
    rmse_m: float = float("nan")
    correction_m: float = float("nan")
    delta_enu_m: np.ndarray | None = None
    sigma_enu_m: np.ndarray | None = None
    accepted: bool = False
    reason: str = ""


@dataclass
class LoopStats:
    candidates: list[LoopCandidate] = field(default_factory=list)

    def as_dict(self) -> dict:
        rejected: dict[str, int] = {}
        for c in self.candidates:
            if not c.accepted:
                key = c.reason.split(" (")[0]
                rejected[key] = rejected.get(key, 0) + 1
        return {
            "candidates": len(self.candidates),
            "accepted": sum(c.accepted for c in self.candidates),
            "rejected": dict(sorted(rejected.items())),
        }


class LoopCloser:
    """See the module docstring. ``keyframes``: the replay's ``KeyframeIndex``."""

    def __init__(self, keyframes: KeyframeIndex, cfg: LoopClosureConfig) -> None:
        self.cfg = cfg
        self.keyframes = keyframes
        self.stats = LoopStats()
        self._states: list[tuple[int, GpsTime, Keyframe]] = []  # (epoch k, time, keyframe)
        self._clouds: dict[int, object] = {}  # k -> Open3D cloud with normals
        self._last_attempt: float = -np.inf

    def reset(self) -> None:
        """Forget the states (a new estimator starts its own graph); the counts stay."""
        self._states.clear()
        self._clouds.clear()
        self._last_attempt = -np.inf

    def _cloud(self, k: int, kf: Keyframe):
        import open3d as o3d

        if k not in self._clouds:
            enu = self.keyframes.points_enu(kf)  # turned by the heading now (None: none known yet)
            pts = voxel_downsample(enu, self.cfg.voxel_m) if enu is not None else np.zeros((0, 3))
            pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
            if len(pts) >= 3:
                pc.estimate_normals(
                    o3d.geometry.KDTreeSearchParamHybrid(radius=3.0 * self.cfg.voxel_m, max_nn=20)
                )
            self._clouds[k] = pc
        return self._clouds[k]

    def close(
        self, k: int, t: GpsTime, pos_enu_m: np.ndarray, old_positions_enu_m
    ) -> tuple[int, np.ndarray, np.ndarray] | None:
        """Try a loop closure for the state ``k`` being added at ``t``, predicted at ``pos_enu_m``
        (3,) [m, local ENU]. ``old_positions_enu_m(ks)`` gives the graph's current estimates
        (M, 3) [m, same frame] of earlier epochs ``ks``. Returns (old epoch, delta ENU [m] = new
        minus old position, 3x3 covariance ENU [m^2]) for an accepted closure, else None. The
        keyframe at ``t`` (if any) is recorded for later closures either way."""
        kf = self.keyframes.at(t)
        if kf is None:
            return None
        s = t.total_seconds
        found = None
        if self._states and s - self._last_attempt >= self.cfg.attempt_every_s:
            old = [
                (kk, tt, kff)
                for kk, tt, kff in self._states
                if s - tt.total_seconds >= self.cfg.min_time_gap_s
            ]
            if old:
                pos = np.asarray(old_positions_enu_m([o[0] for o in old]), float)
                d = np.linalg.norm(pos[:, :2] - np.asarray(pos_enu_m, float)[:2], axis=1)
                i = int(np.argmin(d))
                if d[i] <= self.cfg.search_radius_m:
                    self._last_attempt = s
                    cand = LoopCandidate(k, old[i][0], t, old[i][1], float(d[i]))
                    found = self._register(
                        cand, kf, old[i][2], np.asarray(pos_enu_m, float) - pos[i]
                    )
        self._states.append((k, t, kf))
        return found

    def _register(
        self, cand: LoopCandidate, kf_new: Keyframe, kf_old: Keyframe, guess_enu: np.ndarray
    ) -> tuple[int, np.ndarray, np.ndarray] | None:
        import open3d as o3d

        cfg = self.cfg
        self.stats.candidates.append(cand)
        src, dst = self._cloud(cand.k_new, kf_new), self._cloud(cand.k_old, kf_old)
        n_src, n_dst = len(src.points), len(dst.points)
        if min(n_src, n_dst) < cfg.min_points:
            return self._reject(cand, f"too few points ({n_src} / {n_dst}, need {cfg.min_points})")
        init = np.eye(4)
        init[:3, 3] = guess_enu  # source (new sensor) offsets -> target (old sensor) offsets
        reg = o3d.pipelines.registration.registration_icp(
            src,
            dst,
            cfg.max_correspondence_m,
            init,
            o3d.pipelines.registration.TransformationEstimationPointToPlane(),
            o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=cfg.max_iterations),
        )
        t = np.asarray(reg.transformation)
        cand.rmse_m, info3 = _point_to_plane(src, dst, t, cfg.max_correspondence_m)
        cand.fitness = float(reg.fitness)
        cand.delta_enu_m = t[:3, 3].copy()
        cand.correction_m = float(np.linalg.norm(cand.delta_enu_m - guess_enu))
        if cand.fitness < cfg.min_fitness:
            return self._reject(cand, f"low ICP fitness ({cand.fitness:.2f} < {cfg.min_fitness})")
        if not cand.rmse_m <= cfg.max_rmse_m:
            return self._reject(
                cand, f"high ICP point-to-plane RMSE ({cand.rmse_m:.2f} m > {cfg.max_rmse_m} m)"
            )
        if cand.correction_m > cfg.max_correction_m:
            return self._reject(
                cand,
                f"ICP correction too large ({cand.correction_m:.1f} m > {cfg.max_correction_m} m)",
            )
        ev = np.linalg.eigvalsh(
            info3[:2, :2]
        )  # point-to-plane information of the (E, N) translation
        if ev[-1] <= 0 or ev[0] / ev[-1] < cfg.min_information_ratio:
            return self._reject(
                cand,
                f"degenerate alignment (information ratio {ev[0] / max(ev[-1], 1e-12):.3f} < "
                f"{cfg.min_information_ratio})",
            )
        # Facades fix the horizontal offset; the height only when horizontal surfaces were matched too
        sz = (
            cfg.sigma_m
            if info3[2, 2] >= cfg.min_vertical_information_ratio * ev[-1]
            else cfg.vertical_sigma_m
        )
        cand.sigma_enu_m = np.array([cfg.sigma_m, cfg.sigma_m, sz])
        cand.accepted = True
        log.info(
            "loop closure accepted: epoch %d (%s) to epoch %d (%s), %.1f m apart, fitness %.2f, RMSE %.2f m, "
            "correction %.2f m",
            cand.k_new,
            cand.t_new,
            cand.k_old,
            cand.t_old,
            cand.distance_m,
            cand.fitness,
            cand.rmse_m,
            cand.correction_m,
        )
        return cand.k_old, cand.delta_enu_m, np.diag(cand.sigma_enu_m**2)

    @staticmethod
    def _reject(cand: LoopCandidate, reason: str) -> None:
        cand.reason = reason
        log.info(
            "loop closure rejected: epoch %d (%s) to epoch %d (%s), %.1f m apart: %s",
            cand.k_new,
            cand.t_new,
            cand.k_old,
            cand.t_old,
            cand.distance_m,
            reason,
        )


def _point_to_plane(
    src, dst, transformation: np.ndarray, max_distance_m: float
) -> tuple[float, np.ndarray]:
    """RMS distance [m] along the target's normals of the transformed source points that have a
    target neighbour within ``max_distance_m`` (NaN without any), and the translation information
    of those correspondences, sum of n n^T (3x3, ENU axes): unlike the point-to-point RMSE the
    distance does not grow with the voxel size, and unlike Open3D's point-to-point information
    matrix the sum sees that two parallel walls fix nothing along them."""
    import open3d as o3d

    pts = np.asarray(src.points) @ transformation[:3, :3].T + transformation[:3, 3]
    q, n = np.asarray(dst.points), np.asarray(dst.normals)
    if len(pts) == 0 or len(q) == 0 or len(n) != len(q):
        return float("nan"), np.zeros((3, 3))
    nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(q))
    nns.knn_index()
    idx, d2 = nns.knn_search(o3d.core.Tensor(pts), 1)
    idx, d2 = idx.numpy()[:, 0], d2.numpy()[:, 0]
    ok = d2 <= max_distance_m**2
    if not ok.any():
        return float("nan"), np.zeros((3, 3))
    nn = n[idx[ok]]
    res = np.einsum("ij,ij->i", nn, pts[ok] - q[idx[ok]])
    return float(np.sqrt(np.mean(res**2))), nn.T @ nn

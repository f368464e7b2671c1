"""Particle map matching of LiDAR wall points against the building map (the paper's eq. 14).

Particles (candidate sensor positions, local ENU [m]) are drawn around the current estimate,
spread by its covariance; those inside a building are drawn again. From each particle the
building map's ray casting gives a virtual range along the direction of every sampled wall
point z_j (the set Z_s, see ``walls``), and each particle's likelihood is eq. 14,

    P(m_i | Z_s) ~ prod_j exp(-1/2 ((|z_j| - h_ubm(m_i, phi_j)) / sigma)^2),

here with two changes that make it survive real maps: each point's term is floored at its
3-sigma value (a point on a structure the map lacks, or a virtual ray that hits nothing, costs
the same bounded amount instead of vetoing the particle), and the search runs twice, coarse over
the estimate's covariance and fine around the coarse winner. The best particle is accepted when
the share of points it explains (within 3 sigma) passes ``min_inlier_fraction``; below that no
measurement is made (the paper's empirical threshold). The measurement's covariance is the
particles' weighted spread, fine plus coarse: along a straight canyon, where every wall is
parallel and the match cannot tell positions along it apart, the coarse spread is wide in that
direction and the factor constrains only across the street. Matching is horizontal: walls do
not fix height, so the factor's vertical sigma is ``vertical_sigma_m``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field


class MapMatchConfig(BaseModel):
    """Particle map matching (metres)."""

    model_config = ConfigDict(extra="forbid")
    particles: int = Field(400, ge=10, description="particles of the coarse search")
    fine_particles: int = Field(
        120, ge=10, description="particles of the fine search around each seed"
    )
    seeds: int = Field(
        5, ge=1, description="coarse winners refined (distinct modes: repeated facades, a canyon)"
    )
    seed_margin: float = Field(
        10.0, gt=0, description="a seed's tempered log posterior is within this of the best"
    )
    search_sigma_min_m: float = Field(
        1.5, gt=0, description="coarse spread floor, 1-sigma per horizontal axis [m]"
    )
    search_sigma_max_m: float = Field(12.0, gt=0, description="coarse spread cap [m]")
    fine_half_width_m: float = Field(
        1.5, gt=0, description="half width of the fine search square [m]"
    )
    range_sigma_m: float = Field(0.5, gt=0, description="range sigma of eq. 14, fine search [m]")
    coarse_range_sigma_m: float = Field(
        1.5, gt=0, description="range sigma of the coarse search [m]"
    )
    max_range_m: float = Field(100.0, gt=0, description="virtual rays end here [m]")
    points_per_wall_effective: float = Field(
        3.0,
        gt=0,
        description="independent points per wall eq. 14 is "
        "tempered to (a wall's points share its errors)",
    )
    min_points: int = Field(30, ge=3, description="wall points a match needs")
    min_walls: int = Field(2, ge=1, description="walls a match needs")
    min_inlier_fraction: float = Field(
        0.6, gt=0, le=1, description="share of points the best particle must explain"
    )
    sigma_floor_m: float = Field(
        0.5, gt=0, description="horizontal sigma floor of the measurement [m]"
    )
    max_sigma_m: float = Field(
        5.0, gt=0, description="no measurement when even its best axis is worse [m]"
    )
    vertical_sigma_m: float = Field(
        100.0, gt=0, description="vertical sigma of the measurement [m] (walls fix no height)"
    )
    height_surfaces: Literal["overhead", "all", "none"] = Field(
        "overhead",
        description="horizontal surfaces the height is matched on: 'overhead' (above the sensor: "
        "a deck's or a bridge's underside), 'all' (roofs below too) or 'none'. A roof is the "
        "weakest coordinate of a building map (one extruded height per building, metres off) and "
        "a drone sees the same roofs for tens of seconds, so its error does not average out",
    )
    seed: int = 0


@dataclass
class MapMatch:
    """One epoch's matching, local ENU [m] of the building map.

    ``position_enu_m`` (3,): the accepted position (None when rejected); ``covariance_enu_m2``
    (3, 3); ``inlier_fraction`` of the best particle; ``particles_enu_m`` (P, 3) and
    ``weights`` (P,) (sum 1) of the fine search (coarse when it stopped there); ``reason``:
    why no measurement was made ('' when one was); ``n_points``, ``n_walls``: the input's size.
    """

    position_enu_m: np.ndarray | None
    covariance_enu_m2: np.ndarray | None
    inlier_fraction: float
    particles_enu_m: np.ndarray
    weights: np.ndarray
    reason: str
    n_points: int
    n_walls: int

    @property
    def accepted(self) -> bool:
        return self.position_enu_m is not None


class ParticleMapMatcher:
    """Eq. 14 particle matching against a ``maps.BuildingMap`` (see the module docstring)."""

    def __init__(self, building_map, cfg: MapMatchConfig | None = None) -> None:
        self.map = building_map
        self.cfg = cfg or MapMatchConfig()
        self._rng = np.random.default_rng(self.cfg.seed)

    def _draw(self, center: np.ndarray, cov2: np.ndarray, n: int) -> np.ndarray:
        """(n, 3) particles ~ N(center, cov2) horizontally at the centre's height, outside buildings."""
        chol = np.linalg.cholesky(cov2 + 1e-9 * np.eye(2))
        out = np.repeat(center[None], n, axis=0)
        todo = np.arange(n)
        for _ in range(5):  # regenerate those inside a building (a handful of rounds is plenty)
            out[todo, :2] = center[:2] + self._rng.standard_normal((len(todo), 2)) @ chol.T
            inside = self.map.inside(out[todo])
            todo = todo[inside]
            if len(todo) == 0:
                break
        keep = np.ones(n, bool)
        keep[todo] = False
        return out[keep]

    def _log_likelihood(
        self, particles: np.ndarray, ranges: np.ndarray, dirs: np.ndarray, sigma: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Eq. 14 with each point's term floored at 3 sigma: (P,) log likelihood, (P,) inlier share."""
        virtual = self.map.ray_ranges(
            particles, dirs, max_range_m=self.cfg.max_range_m
        )  # (P, M), inf: none
        r = (ranges[None, :] - virtual) / sigma
        r2 = np.where(np.isfinite(r), r * r, np.inf)
        cost = np.minimum(r2, 9.0)
        return -0.5 * cost.sum(axis=1), (r2 < 9.0).mean(axis=1)

    @staticmethod
    def _spread(
        particles: np.ndarray, logl: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Normalised weights, weighted mean (2,) and covariance (2, 2) of the particles."""
        w = np.exp(logl - logl.max())
        w /= w.sum()
        mean = w @ particles[:, :2]
        d = particles[:, :2] - mean
        return w, mean, (w[:, None] * d).T @ d

    def _seeds(self, particles: np.ndarray, score: np.ndarray) -> np.ndarray:
        """Up to ``seeds`` coarse particles to refine: the best, then the best farther than two fine
        half widths from every seed so far, while within ``seed_margin`` of the best score."""
        cfg = self.cfg
        order = np.argsort(-score)
        chosen: list[int] = []
        for i in order:
            if score[i] < score[order[0]] - cfg.seed_margin or len(chosen) == cfg.seeds:
                break
            if all(
                np.linalg.norm(particles[i, :2] - particles[j, :2]) > 2 * cfg.fine_half_width_m
                for j in chosen
            ):
                chosen.append(int(i))
        return particles[chosen]

    @staticmethod
    def _unobservable(
        cov_c: np.ndarray, cov_search: np.ndarray, share: float = 0.5, sigma_m: float = 1e3
    ) -> np.ndarray:
        """The coarse spread, with every direction where it reaches ``share`` of the search's own
        sigma set to ``sigma_m``: there the walls did not tell positions apart, and keeping the
        search spread would hand the estimate its own prior back as a measurement."""
        ev, evec = np.linalg.eigh(0.5 * (cov_c + cov_c.T))
        ev = np.maximum(ev, 0.0)
        for i in range(2):
            u = evec[:, i]
            if ev[i] >= share**2 * float(u @ cov_search @ u):
                ev[i] = sigma_m**2
        return (evec * ev) @ evec.T

    def match(
        self,
        points_enu: np.ndarray,
        center_enu: np.ndarray,
        cov_enu: np.ndarray | None,
        n_walls: int,
        floor_points_enu: np.ndarray | None = None,
    ) -> MapMatch:
        """Match wall points (offsets [m] from the sensor, ENU axes) around ``center_enu`` (3,)
        [m, map ENU] with its 3x3 ``cov_enu`` [m^2] (None: the coarse floor). With
        ``floor_points_enu`` (points on horizontal surfaces, same frame), the height is matched
        too, at the horizontal match (see ``_match_height``)."""
        cfg = self.cfg
        pts = np.asarray(points_enu, float).reshape(-1, 3)
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        center = np.asarray(center_enu, float).reshape(3)
        empty = np.zeros((0, 3))

        def rejected(reason: str, parts=empty, w=np.zeros(0), frac=0.0) -> MapMatch:
            return MapMatch(None, None, frac, parts, w, reason, len(pts), n_walls)

        if not np.all(np.isfinite(center)):
            return rejected("no finite estimate to search around")
        if len(pts) < cfg.min_points or n_walls < cfg.min_walls:
            return rejected(f"too few walls ({n_walls}) or wall points ({len(pts)})")
        sz = (
            np.sqrt(cov_enu[2, 2])
            if cov_enu is not None and np.isfinite(cov_enu[2, 2])
            else cfg.search_sigma_max_m
        )
        if (
            floor_points_enu is not None
        ):  # horizontal surfaces fix the height whatever the (E, N) error
            z0, var0 = self._match_height(floor_points_enu, center, float(sz))
            if var0 < cfg.vertical_sigma_m**2:
                center = np.array([center[0], center[1], z0])
        ranges = np.linalg.norm(pts, axis=1)
        ok = ranges > 0.5
        pts, ranges = pts[ok], ranges[ok]
        dirs = pts / ranges[:, None]
        cov2 = np.eye(2) * cfg.search_sigma_min_m**2
        if cov_enu is not None and np.all(np.isfinite(cov_enu)):
            c = np.asarray(cov_enu, float)[:2, :2]
            ev, evec = np.linalg.eigh(0.5 * (c + c.T))
            ev = np.clip(ev, cfg.search_sigma_min_m**2, cfg.search_sigma_max_m**2)
            cov2 = (evec * ev) @ evec.T
        coarse = self._draw(center, cov2, cfg.particles)
        coarse = (
            np.vstack([center[None], coarse]) if not self.map.inside(center[None])[0] else coarse
        )
        if len(coarse) == 0:
            return rejected("every particle fell inside a building")
        # The points of one wall share its errors (heading, the map's own error): temper eq. 14 to
        # about ``points_per_wall_effective`` independent points per wall, so the particles' spread
        # is a covariance worth handing to the graph rather than a delta.
        temper = max(1.0, len(pts) / (cfg.points_per_wall_effective * n_walls))
        icov = np.linalg.inv(cov2)

        def log_prior(p: np.ndarray) -> np.ndarray:
            d = p[:, :2] - center[:2]
            return -0.5 * np.einsum("ij,jk,ik->i", d, icov, d)

        logl_c = self._log_likelihood(coarse, ranges, dirs, cfg.coarse_range_sigma_m)[0] / temper
        seeds = self._seeds(coarse, logl_c + log_prior(coarse))
        h = cfg.fine_half_width_m
        fine = np.repeat(seeds, cfg.fine_particles, axis=0)
        jitter = self._rng.uniform(-h, h, size=(len(fine), 2))
        jitter[:: cfg.fine_particles] = 0.0  # each seed itself
        fine[:, :2] += jitter
        fine = fine[~self.map.inside(fine)]
        if len(fine) == 0:
            return rejected(
                "the fine search fell inside a building",
                coarse,
                np.full(len(coarse), 1 / len(coarse)),
            )
        logl_f, frac_f = self._log_likelihood(fine, ranges, dirs, cfg.range_sigma_m)
        logl_f = logl_f / temper
        ib = int(np.argmax(logl_f + log_prior(fine)))
        frac = float(frac_f[ib])
        # The measurement is the likelihood alone (the graph holds the prior): its weighted moments
        # over every searched square; directions it cannot tell apart get no information.
        w_f, mean_f, cov_f = self._spread(fine, logl_f)
        if frac < cfg.min_inlier_fraction:
            return rejected(
                f"best particle explains {frac:.0%} of the wall points (< {cfg.min_inlier_fraction:.0%})",
                fine,
                w_f,
                frac,
            )
        cov = self._unobservable(cov_f, cov2) + np.eye(2) * cfg.sigma_floor_m**2
        if np.sqrt(np.linalg.eigvalsh(cov)[0]) > cfg.max_sigma_m:
            return rejected("the match is ambiguous in every direction", fine, w_f, frac)
        z, var_z = self._match_height(
            floor_points_enu, np.array([mean_f[0], mean_f[1], center[2]]), float(sz)
        )
        pos = np.array([mean_f[0], mean_f[1], z])
        cov3 = np.zeros((3, 3))
        cov3[:2, :2] = cov
        cov3[2, 2] = var_z
        return MapMatch(pos, cov3, frac, fine, w_f, "", len(pts), n_walls)

    def _match_height(
        self, floor_points: np.ndarray | None, at: np.ndarray, sigma_z: float
    ) -> tuple[float, float]:
        """Height [m, map ENU] and its variance [m^2] from points on horizontal surfaces (a deck's
        underside, roofs; points whose ray meets no map surface from ``at``, such as the ground,
        are left out; with ``height_surfaces`` "overhead" only the points above the sensor):
        eq. 14 over a grid of heights at the horizontal match. Without such points, or when no
        height explains them, the estimate's height with ``vertical_sigma_m``."""
        cfg = self.cfg
        none = (float(at[2]), cfg.vertical_sigma_m**2)
        if cfg.height_surfaces == "none" or floor_points is None:
            return none
        fp = np.asarray(floor_points, float).reshape(-1, 3)
        fp = fp[np.all(np.isfinite(fp), axis=1)]
        if cfg.height_surfaces == "overhead":
            fp = fp[fp[:, 2] > 0.0]  # offsets from the sensor, ENU: above it
        if len(fp) < cfg.min_points // 2:
            return none
        ranges = np.linalg.norm(fp, axis=1)
        fp, ranges = fp[ranges > 0.5], ranges[ranges > 0.5]
        # only surfaces the map has (a deck's underside, a roof): the ground is not in a building map
        hit = np.isfinite(
            self.map.ray_ranges(at, fp / ranges[:, None], max_range_m=cfg.max_range_m)
        )
        fp, ranges = fp[hit], ranges[hit]
        if len(fp) < cfg.min_points // 2:
            return none
        half = 3.0 * float(np.clip(sigma_z, 1.0, cfg.search_sigma_max_m))
        zs = at[2] + np.linspace(-half, half, int(2 * half / 0.1) + 1)
        cand = np.repeat(at[None], len(zs), axis=0)
        cand[:, 2] = zs
        logl, frac = self._log_likelihood(cand, ranges, fp / ranges[:, None], cfg.range_sigma_m)
        logl = logl / max(1.0, len(fp) / (3.0 * cfg.points_per_wall_effective))
        ib = int(np.argmax(logl))
        if frac[ib] < cfg.min_inlier_fraction or ib in (0, len(zs) - 1):
            return none
        w = np.exp(logl - logl.max())
        w /= w.sum()
        mean = float(w @ zs)
        var = float(w @ (zs - mean) ** 2)
        if np.sqrt(var) > 0.25 * half:  # the surfaces do not tell heights apart
            return none
        return mean, var + cfg.sigma_floor_m**2

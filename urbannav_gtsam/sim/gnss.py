"""Ray-traced GNSS observations: direct, single-bounce reflected (NLOS), multipath, or none.

Per epoch and satellite above the elevation mask, the receiver's line of sight is cast through
the building map (local ENU, Open3D, float32-safe), and a single-bounce reflection is searched
over every wall within ``reflection_radius_m`` by the image method: the receiver mirrored in the
wall plane, the specular point on the wall, then both legs (receiver -> wall, wall -> satellite)
cast for obstruction. The shortest valid reflection is the one tracked:

* line of sight clear: direct pseudorange; a valid reflection adds code multipath by the
  early-late DLL error of a narrow correlator (spacing ``correlator_spacing_chips``) for a
  reflection of relative amplitude ``multipath_amplitude``, and fades the C/N0;
* blocked, reflection found: NLOS, the pseudorange is late by the reflected path's excess
  length (far-field: 2 d (n . u) for a wall at distance d, normal n, LOS u); Doppler follows
  the mirrored receiver velocity; C/N0 is lower by a reflection loss;
* blocked, no reflection: no measurement.  Ground reflections and diffraction are not modelled.

Moving traffic (:class:`urbannav_gtsam.sim.world.MovingVehicle`): the static world is the
building map's mesh as above; at each epoch the moving vehicles within the reflection radius
(plus their size) are boxes where they are at that epoch (``GnssSimulator(moving=...)``). They
block every cast (the line of sight and both reflection legs, analytic ray-box tests in
float64), and their four side faces are walls that reflect like the buildings'; an NLOS
Doppler off a moving face follows the receiver mirrored in that moving plane
(v_r - 2 ((v_r - v_wall) . n) n).

Pseudorange model (the real-receiver one; RTKLIB's ``satposs`` is exact to the drift of the
clock from the tag, about 4 mm of satellite motion per microsecond): the time tag is
t_tag = t + o (t the true GPST of reception on the whole second, o the clock's offset at the
start to 0.1 us, the steered epoch offset a receiver writes) and
    P = |s(t - tau) - r(t)| + sagnac + c (dt_rx + isb_sys - dts) + I + T + e_sis + e_mp/nlos + noise
with s and dts from the broadcast ephemeris through RTKLIB (``satpos``), I the Klobuchar delay
scaled per satellite by (1 + e_iono) (a residual the broadcast model cannot remove), T the
Saastamoinen delay scaled by (1 + e_tropo), e_sis a constant per-satellite orbit/clock error.
The receiver position is the truth at t (it moves v * dt_rx < 1 mm from the tag time).
Noise: sigma_P = ``pr_sigma_45_m`` * 10^((45 - C/N0)/20), sigma_D likewise from
``doppler_sigma_45_mps``. Receiver clock: bias and drift random walks.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyrtklib as rtk
from pydantic import BaseModel, ConfigDict, Field

from urbannav_gtsam.errors import UrbanNavError
from urbannav_gtsam.geodesy import LocalFrame, elevation_azimuth
from urbannav_gtsam.gnss.corrections import klobuchar_delay_m, saastamoinen_delay_m
from urbannav_gtsam.records import SPEED_OF_LIGHT, GpsTime
from urbannav_gtsam.sim.rinex_writer import ObsRecord

C = SPEED_OF_LIGHT
OMEGA_E = 7.2921151467e-5
_RTK_SYS = {"G": rtk.SYS_GPS, "C": rtk.SYS_CMP, "E": rtk.SYS_GAL}
WAVELENGTH_M = {"G": C / 1575.42e6, "E": C / 1575.42e6, "C": C / 1561.098e6}
CHIP_M = {"G": C / 1.023e6, "E": C / 1.023e6, "C": C / 2.046e6}
_PRN_RANGE = {"G": range(1, 33), "E": range(1, 37), "C": range(1, 64)}

LOS, NLOS, BLOCKED = "los", "nlos", "blocked"


class SimulationError(UrbanNavError):
    """The simulation inputs cannot give a usable scenario (named file and reason)."""


class GnssSimConfig(BaseModel):
    """GNSS simulation settings (units in the names)."""

    model_config = ConfigDict(extra="forbid")
    systems: list[str] = Field(
        default_factory=lambda: ["G", "C", "E"], description="RINEX letters (G, C, E)"
    )
    rate_hz: float = Field(1.0, gt=0, le=20)
    elevation_mask_deg: float = Field(10.0, ge=0, lt=90)
    cn0_zenith_dbhz: float = Field(48.0, description="LOS C/N0 at zenith [dB-Hz]")
    cn0_horizon_dbhz: float = Field(38.0, description="LOS C/N0 at 0 deg elevation [dB-Hz]")
    cn0_noise_db: float = Field(1.0, ge=0)
    tracking_threshold_dbhz: float = Field(25.0, description="weaker signals are not tracked")
    reflection_loss_db: tuple[float, float] = Field(
        (6.0, 14.0), description="NLOS loss range, drawn per satellite"
    )
    pr_sigma_45_m: float = Field(0.3, gt=0, description="pseudorange noise at 45 dB-Hz [m]")
    doppler_sigma_45_mps: float = Field(
        0.03, gt=0, description="range-rate noise at 45 dB-Hz [m/s]"
    )
    sis_sigma_m: float = Field(
        0.4, ge=0, description="constant broadcast orbit/clock error per satellite [m]"
    )
    iono_residual: float = Field(
        0.2, ge=0, description="1-sigma relative error of the Klobuchar model per satellite"
    )
    tropo_residual: float = Field(
        0.05, ge=0, description="1-sigma relative error of the Saastamoinen model"
    )
    multipath_amplitude: float = Field(
        0.3, ge=0, lt=1, description="reflected/direct amplitude for LOS multipath"
    )
    correlator_spacing_chips: float = Field(0.1, gt=0, le=1)
    reflection_radius_m: float = Field(
        200.0, gt=0, description="walls searched for reflections [m]"
    )
    clock_bias0_s: float = Field(
        5e-5, ge=0, description="initial receiver clock bias drawn in +-this [s]"
    )
    clock_drift0_sps: float = Field(
        3e-9, ge=0, description="1-sigma initial receiver clock drift [s/s]"
    )
    clock_bias_psd_m2ps: float = Field(0.1, ge=0, description="clock bias random walk [m^2/s]")
    clock_drift_psd_m2ps3: float = Field(
        0.01, ge=0, description="clock drift random walk [m^2/s^3]"
    )
    inter_system_bias_s: dict[str, float] = Field(
        default_factory=lambda: {"C": 1.0e-8, "E": -5.0e-9}
    )


class SatelliteOrbits:
    """Broadcast satellite states from RINEX navigation files, computed by RTKLIB ``satpos``."""

    def __init__(self, nav_paths: Sequence[Path], systems: Sequence[str]) -> None:
        from urbannav_gtsam.gnss.rinex import RinexError, _validate

        self.nav = rtk.nav_t()
        for p in nav_paths:
            try:
                _validate(Path(p), "nav", False)
            except RinexError as exc:
                raise SimulationError(str(exc)) from exc
            if rtk.readrnx(str(p), 1, "", rtk.obs_t(), self.nav, rtk.sta_t()) != 1:
                raise SimulationError(f"{p}: RTKLIB could not read the navigation file")
        rtk.uniqnav(self.nav)
        self.paths = [Path(p) for p in nav_paths]
        self.sats: list[tuple[str, int]] = []  # (sat id, RTKLIB satellite number)
        present = {int(self.nav.eph[k].sat) for k in range(self.nav.n)}
        for sys in systems:
            if sys not in _RTK_SYS:
                raise SimulationError(f"system {sys!r} cannot be simulated (G, C and E can)")
            for prn in _PRN_RANGE[sys]:
                sat = rtk.satno(_RTK_SYS[sys], prn)
                if sat > 0 and sat in present:
                    self.sats.append((f"{sys}{prn:02d}", sat))
        if not self.sats:
            names = ", ".join(p.name for p in self.paths)
            raise SimulationError(
                f"{names}: no ephemeris of systems {list(systems)} in the navigation file(s)"
            )
        self._rs, self._dts = rtk.Arr1Ddouble(6), rtk.Arr1Ddouble(2)
        self._var, self._svh = rtk.Arr1Ddouble(1), rtk.Arr1Dint(1)

    def state(self, sat: int, t: GpsTime) -> tuple[np.ndarray, float, float] | None:
        """(ECEF position [m] and velocity [m/s] (6,), clock [s], drift [s/s]) at GPST ``t``, or None
        when no healthy ephemeris covers it."""
        gt = rtk.gpst2time(t.week, t.tow)
        ok = rtk.satpos(
            gt, gt, sat, rtk.EPHOPT_BRDC, self.nav, self._rs, self._dts, self._var, self._svh
        )
        if not ok or self._svh[0] != 0 or self._var[0] > 300.0**2:
            return None
        return np.array(list(self._rs)), float(self._dts[0]), float(self._dts[1])

    def usable_at(self, t: GpsTime) -> list[str]:
        """Satellite ids with a healthy ephemeris at ``t``."""
        return [sid for sid, sat in self.sats if self.state(sat, t) is not None]

    def iono_params(self) -> np.ndarray | None:
        ion = np.array([float(v) for v in self.nav.ion_gps][:8])
        return ion if np.any(ion) else None


@dataclass
class SatelliteLabel:
    """Truth for one satellite at one epoch (what the simulator did)."""

    sat_id: str
    label: str  # los / nlos / blocked
    measured: bool
    excess_m: float  # NLOS extra path, or the LOS multipath reflection's excess [m] (nan: none)
    error_m: float  # multipath or NLOS pseudorange error [m]
    cn0_dbhz: float
    elevation_deg: float
    azimuth_deg: float


@dataclass
class SimEpoch:
    """One simulated epoch: the time tag (receiver clock), observations and labels."""

    tag: GpsTime
    observations: list[ObsRecord]
    labels: list[SatelliteLabel]
    clock_bias_s: float
    n_measured: int = 0
    n_nlos: int = 0


class ReflectionTracer:
    """Direct and single-bounce paths through a building map's mesh (ENU [m])."""

    def __init__(self, building_map, radius_m: float) -> None:
        self.map = building_map
        self.radius_m = float(radius_m)
        self.scene = building_map.scene  # Open3D RaycastingScene in ENU

    def _cast(self, origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        import open3d as o3d

        if len(origins) == 0:
            return np.zeros(0)
        rays = np.concatenate([origins, dirs], axis=1).astype(np.float32)
        return self.scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(float)

    def trace(
        self, rx: np.ndarray, dirs: np.ndarray, boxes=None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For unit directions ``dirs`` (N,3) from ``rx`` (3,): (blocked (N,), excess [m] of the
        shortest valid reflection (N,) (nan: none), wall normal (N,3) of that reflection).
        ``boxes``: moving vehicles at this instant (:class:`~urbannav_gtsam.sim.world.MovingBoxes`)
        that block and reflect too (see :meth:`trace_moving`)."""
        return self.trace_moving(rx, dirs, boxes)[:3]

    def trace_moving(
        self, rx: np.ndarray, dirs: np.ndarray, boxes=None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`trace` plus the velocity (N,3) [m/s ENU] of the reflecting wall (0: a building)."""
        n_sat = len(dirs)
        moving = boxes is not None and len(boxes) > 0

        def cast(origins: np.ndarray, d: np.ndarray) -> np.ndarray:
            t = self._cast(origins, d)
            return np.minimum(t, boxes.ray_hits(origins, d)) if moving and len(d) else t

        blocked = np.isfinite(cast(np.repeat(rx[None], n_sat, 0), dirs))
        excess = np.full(n_sat, np.nan)
        normals = np.zeros((n_sat, 3))
        wall_vel = np.zeros((n_sat, 3))
        idx = self.map.walls_within(rx, self.radius_m)
        p0, p1 = self.map.walls[idx, 0], self.map.walls[idx, 1]
        zb, zt = self.map.wall_heights[idx, 0], self.map.wall_heights[idx, 1]
        vel = np.zeros((len(idx), 3))
        if moving:
            seg, z, v = boxes.walls()
            p0, p1 = np.concatenate([p0, seg[:, 0]]), np.concatenate([p1, seg[:, 1]])
            zb, zt = np.concatenate([zb, z[:, 0]]), np.concatenate([zt, z[:, 1]])
            vel = np.concatenate([vel, v])
        if len(p0) == 0 or n_sat == 0:
            return blocked, excess, normals, wall_vel
        seg = p1 - p0
        length = np.linalg.norm(seg, axis=1)
        u = seg / length[:, None]
        nrm = np.stack([-u[:, 1], u[:, 0]], axis=1)  # (W,2) horizontal normal
        s_r = np.einsum(
            "wj,wj->w", rx[None, :2] - p0, nrm
        )  # signed distance of rx to the wall plane
        dn = dirs[:, None, :2] @ nrm.T  # (N,1,W) -> d . n
        dn = dn[:, 0, :]
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = s_r[None, :] / dn  # distance along d from the mirrored receiver to the plane
        ok = (
            (np.sign(dn) == np.sign(s_r)[None, :])
            & (np.abs(dn) > 1e-3)
            & (np.abs(s_r)[None, :] > 0.05)
        )
        mirror = rx[None, :2] - 2.0 * s_r[:, None] * nrm  # (W,2)
        with np.errstate(invalid="ignore"):  # lam inf (d parallel to a wall): masked by ok
            pxy = mirror[None, :, :] + lam[..., None] * dirs[:, None, :2]
            pz = rx[2] + lam * dirs[:, None, 2]
        along = np.einsum("nwj,wj->nw", pxy - p0[None], u)
        ok &= (
            (along >= 0.0)
            & (along <= length[None])
            & (pz >= zb[None])
            & (pz <= zt[None])
            & (lam > 0)
        )
        ok &= lam < 4.0 * self.radius_m
        si, wi = np.nonzero(ok)
        if len(si) == 0:
            return blocked, excess, normals, wall_vel
        P = np.column_stack([pxy[si, wi], pz[si, wi]])
        leg = P - rx[None]
        dist = np.linalg.norm(leg, axis=1)
        t1 = cast(np.repeat(rx[None], len(si), 0), leg / dist[:, None])
        side = np.sign(s_r[wi])[:, None] * np.column_stack([nrm[wi], np.zeros(len(wi))])
        t2 = cast(P + 0.02 * side, dirs[si])
        valid = (t1 >= dist - 0.05) & ~np.isfinite(t2)
        ex = 2.0 * np.abs(s_r[wi]) * np.abs(dn[si, wi])
        for k in np.flatnonzero(valid):
            s = si[k]
            if not ex[k] >= excess[s]:  # nan-safe "smaller or first"
                excess[s] = ex[k]
                normals[s] = side[k]
                wall_vel[s] = vel[wi[k]]
        return blocked, excess, normals, wall_vel


def dll_multipath_error_m(
    excess_m: np.ndarray,
    amplitude: float,
    phase_rad: np.ndarray,
    chip_m: np.ndarray,
    spacing_chips: float,
) -> np.ndarray:
    """Code error [m] of an early-late DLL (spacing d chips) with one reflection of relative amplitude
    a, delay tau [m] and phase phi: a tau cos(phi) / (1 + a cos(phi)) for tau < d/2 chip, then the
    plateau a (d/2) chip cos(phi) / (1 + a cos(phi)), decaying linearly to 0 at (1 + d/2) chips."""
    tau = np.asarray(excess_m, float)
    chip = np.asarray(chip_m, float)
    d = spacing_chips
    c = np.cos(phase_rad)
    env = np.where(tau < 0.5 * d * chip, tau, 0.5 * d * chip)
    fade = np.clip(
        ((1.0 + 0.5 * d) * chip - tau) / ((1.0 + 0.5 * d) * chip - 0.5 * d * chip), 0.0, 1.0
    )
    env = np.where(tau < 0.5 * d * chip, env, env * fade)
    return amplitude * env * c / (1.0 + amplitude * c)


class GnssSimulator:
    """Generates :class:`SimEpoch` records along a flight path (see the module docstring)."""

    def __init__(
        self,
        cfg: GnssSimConfig,
        orbits: SatelliteOrbits,
        building_map,
        frame: LocalFrame,
        iono_params: np.ndarray | None,
        rng: np.random.Generator,
        moving: Sequence = (),
    ) -> None:
        """``moving``: the world's moving vehicles (:class:`~urbannav_gtsam.sim.world.MovingVehicle`),
        placed at each epoch's time ``t_s`` (module docstring); none by default."""
        from urbannav_gtsam.sim.world import MovingFleet

        self.cfg = cfg
        self.moving = MovingFleet(list(moving))
        self.orbits = orbits
        self.frame = frame
        self.map = building_map
        self.tracer = (
            ReflectionTracer(building_map, cfg.reflection_radius_m)
            if building_map is not None
            else None
        )
        self.iono_params = iono_params
        self.rng = rng
        ids = [sid for sid, _ in orbits.sats]
        self._sis = dict(zip(ids, rng.normal(0.0, cfg.sis_sigma_m, len(ids))))
        self._iono = dict(zip(ids, rng.normal(0.0, cfg.iono_residual, len(ids))))
        lo, hi = cfg.reflection_loss_db
        self._loss = dict(zip(ids, rng.uniform(lo, hi, len(ids))))
        self._mp_phase0 = dict(zip(ids, rng.uniform(0.0, 2 * math.pi, len(ids))))
        self._tropo = float(rng.normal(0.0, cfg.tropo_residual))
        self._bias = float(rng.uniform(-cfg.clock_bias0_s, cfg.clock_bias0_s))
        self._drift = float(rng.normal(0.0, cfg.clock_drift0_sps))
        # The receiver tags its epochs at a fixed offset from the GPS second (RINEX keeps 0.1
        # us of it), as a receiver that steers its measurement epochs does; its free-running
        # clock drifts away from that offset inside the pseudoranges. (Tags that followed the
        # clock, rounded to the 1 us a datetime holds, stepped every range by 300 m each time
        # the clock crossed a microsecond: seed 1 lost all its pseudoranges for 90 s.)
        self._tag_offset_s = round(self._bias, 7)
        self._last_t: float | None = None

    def _boxes_near(self, rx: np.ndarray, t_s: float):
        """The moving vehicles at ``t_s`` [s] that can block or reflect for a receiver at ``rx``
        [m ENU] (footprint centre within the reflection radius + 10 m), or None."""
        if not len(self.moving):
            return None
        boxes = self.moving.at(t_s)
        d = np.hypot(*(boxes.centre_xy_m - rx[None, :2]).T)
        # every cast rises from the receiver or from a wall point above it (elevation mask >= 0):
        # a box whose roof is below the receiver (under a UAV) can neither block nor reflect
        keep = (d <= self.cfg.reflection_radius_m + 10.0) & (boxes.z_m[:, 1] > rx[2])
        return boxes.select(keep) if np.any(keep) else None

    def _advance_clock(self, t_s: float) -> None:
        if self._last_t is not None:
            dt = t_s - self._last_t
            q_b, q_d = self.cfg.clock_bias_psd_m2ps, self.cfg.clock_drift_psd_m2ps3
            self._bias += self._drift * dt + self.rng.normal(0.0, math.sqrt(q_b * dt)) / C
            self._drift += self.rng.normal(0.0, math.sqrt(q_d * dt)) / C
        self._last_t = t_s

    def epoch(self, t: GpsTime, t_s: float, pos_enu: np.ndarray, vel_enu: np.ndarray) -> SimEpoch:
        """Simulate the epoch whose true reception time is ``t`` (GPST; ``t_s`` seconds from the
        start) at ENU position/velocity [m, m/s]."""
        cfg = self.cfg
        self._advance_clock(t_s)
        r = self.frame.to_ecef(pos_enu)
        vr = vel_enu @ self.frame.rotation
        rows = []  # (sat id, s(6), dts, ddts)
        for sid, sat in self.orbits.sats:
            st = self.orbits.state(sat, t)
            if st is None:
                continue
            el0, _ = elevation_azimuth(r, st[0][:3])
            if el0[0] < math.radians(cfg.elevation_mask_deg) - 0.01:
                continue
            tau = np.linalg.norm(st[0][:3] - r) / C
            for _ in range(2):
                st = self.orbits.state(sat, t.add(-tau))
                if st is None:
                    break
                s = st[0][:3]
                tau = (np.linalg.norm(s - r) + OMEGA_E * (s[0] * r[1] - s[1] * r[0]) / C) / C
            if st is not None:
                rows.append((sid, st[0], st[1], st[2], tau))
        tag = t.add(self._tag_offset_s)
        if not rows:
            return SimEpoch(tag, [], [], self._bias)
        sat_ids = [row[0] for row in rows]
        sv = np.array([row[1] for row in rows])
        s, vs = sv[:, :3], sv[:, 3:]
        el, az = elevation_azimuth(r, s)
        keep = el >= math.radians(cfg.elevation_mask_deg)
        idx = np.flatnonzero(keep)
        sat_ids = [sat_ids[i] for i in idx]
        rows = [rows[i] for i in idx]
        s, vs, el, az = s[idx], vs[idx], el[idx], az[idx]
        n = len(idx)
        dirs_ecef = s - r
        rng_geo = np.linalg.norm(dirs_ecef, axis=1)
        u_ecef = dirs_ecef / rng_geo[:, None]
        dirs_enu = u_ecef @ self.frame.rotation.T
        wall_vel = np.zeros((n, 3))
        if self.tracer is not None:
            rx = np.asarray(pos_enu, float)
            boxes = self._boxes_near(rx, t_s)
            blocked, excess, normals_enu, wall_vel = self.tracer.trace_moving(rx, dirs_enu, boxes)
        else:
            blocked, excess, normals_enu = np.zeros(n, bool), np.full(n, np.nan), np.zeros((n, 3))
        systems = np.array([sid[0] for sid in sat_ids])
        lam = np.array([WAVELENGTH_M[x] for x in systems])
        chip = np.array([CHIP_M[x] for x in systems])
        cn0 = cfg.cn0_horizon_dbhz + (cfg.cn0_zenith_dbhz - cfg.cn0_horizon_dbhz) * np.sin(el)
        cn0 = cn0 + self.rng.normal(0.0, cfg.cn0_noise_db, n)
        phase = 2 * math.pi * np.nan_to_num(excess) / lam + np.array(
            [self._mp_phase0[x] for x in sat_ids]
        )
        has_refl = np.isfinite(excess)
        nlos = blocked & has_refl
        los = ~blocked
        mp = np.zeros(n)
        a = cfg.multipath_amplitude
        lm = los & has_refl
        mp[lm] = dll_multipath_error_m(
            excess[lm], a, phase[lm], chip[lm], cfg.correlator_spacing_chips
        )
        cn0[lm] += 20.0 * np.log10(np.abs(1.0 + a * np.exp(1j * phase[lm])))
        cn0[nlos] -= np.array([self._loss[x] for x, f in zip(sat_ids, nlos) if f])
        err = np.where(nlos, np.nan_to_num(excess), mp)
        tracked = (los | nlos) & (cn0 >= cfg.tracking_threshold_dbhz)
        # clocks, atmosphere, errors
        isb = np.array([cfg.inter_system_bias_s.get(x, 0.0) for x in systems])
        dts = np.array([row[2] for row in rows])
        ddts = np.array([row[3] for row in rows])
        sagnac = OMEGA_E * (s[:, 0] * r[1] - s[:, 1] * r[0]) / C
        iono = klobuchar_delay_m(t, r, az, el, self.iono_params, lam)
        iono = iono * (1.0 + np.array([self._iono[x] for x in sat_ids]))
        tropo = saastamoinen_delay_m(r, el) * (1.0 + self._tropo)
        sis = np.array([self._sis[x] for x in sat_ids])
        sigma_p = cfg.pr_sigma_45_m * 10.0 ** ((45.0 - cn0) / 20.0)
        sigma_d = cfg.doppler_sigma_45_mps * 10.0 ** ((45.0 - cn0) / 20.0)
        pr = (
            rng_geo
            + sagnac
            + C * (self._bias + isb - dts)
            + iono
            + tropo
            + sis
            + err
            + self.rng.normal(0.0, 1.0, n) * sigma_p
        )
        # Doppler: NLOS follows the receiver mirrored in the reflecting wall
        vr_enu = np.repeat((vr @ self.frame.rotation.T)[None], n, 0)
        dn = np.einsum("ij,ij->i", vr_enu - wall_vel, normals_enu)  # a moving mirror's image
        vr_eff_enu = np.where(nlos[:, None], vr_enu - 2.0 * dn[:, None] * normals_enu, vr_enu)
        vr_eff = vr_eff_enu @ self.frame.rotation
        rr = np.einsum("ij,ij->i", u_ecef, vs - vr_eff)
        rr = (
            rr
            + OMEGA_E
            * (vs[:, 0] * r[1] + s[:, 0] * vr_eff[:, 1] - vs[:, 1] * r[0] - s[:, 1] * vr_eff[:, 0])
            / C
        )
        rr = rr + self.rng.normal(0.0, 1.0, n) * sigma_d
        dop = -(rr + C * (self._drift - ddts)) / lam
        obs, labels = [], []
        for i, sid in enumerate(sat_ids):
            lab = LOS if los[i] else (NLOS if nlos[i] else BLOCKED)
            labels.append(
                SatelliteLabel(
                    sid,
                    lab,
                    bool(tracked[i]),
                    float(excess[i]),
                    float(err[i]) if lab != BLOCKED else float("nan"),
                    float(cn0[i]),
                    math.degrees(el[i]),
                    math.degrees(az[i]),
                )
            )
            if tracked[i]:
                obs.append(ObsRecord(sid, float(pr[i]), float(dop[i]), float(cn0[i])))
        return SimEpoch(
            tag, obs, labels, self._bias, n_measured=len(obs), n_nlos=int(np.sum(nlos & tracked))
        )

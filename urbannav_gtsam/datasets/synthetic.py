"""A small built-in open-sky GNSS scenario (no files needed): ``urbannav replay`` without a PATH
and the unit tests use it.

Satellites fly circular orbits (Walker T/P/1 constellations: GPS 32/8 at 26 560 km, 55 deg;
BeiDou MEO 36/3 at 27 906 km, 55 deg; optional Galileo 30/3 and GLONASS 30/3) in an inertial frame
rotated into ECEF by the Earth rotation. These sizes give 6-12 satellites above 15 deg per system
anywhere and at any time (24-satellite shells only give about 6 on average). The receiver flies a circle in the local ENU frame of
``origin_lla_deg`` at ``speed_mps``, climbing 0-20 m above the origin height.

Measurement model, *exactly* (per satellite, ECEF [m], seconds)::

    tau   : light time, solved by iteration of  c*tau = |s(t - tau) - r| + sagnac
    s     = satellite ECEF position at transmit time t - tau (no earth-rotation applied)
    sagnac = OMEGA_E * (s_x * r_y - s_y * r_x) / c
    pseudorange = |s - r| + sagnac + c * (dt_rx[sys] - dt_sat) + noise(pr_sigma_m)

with ``r`` the true receiver position at the epoch time tag ``t`` (the tag is the true reception
time; the receiver clock bias is only in the pseudorange). This is the model of
``gtsam.PseudorangeFactor`` (receiver clock in seconds, Sagnac included). No ionosphere, no
troposphere and no group delay are in the pseudoranges: ``iono_m``/``tropo_m`` are NaN,
``group_delay_m`` 0, the scenario's ``iono_params`` is None and ``atmosphere_free`` is True (the
pipeline then turns the iono and tropo models off).

Doppler matches ``gtsam.DopplerFactor`` (range rate including the Sagnac rate)::

    range_rate = los . (v_s - v_r) + OMEGA_E * (v_sx r_y + s_x v_ry - v_sy r_x - s_y v_rx) / c
    doppler_hz = -(range_rate + c * (drift_rx - drift_sat)) / wavelength + noise

Satellite velocity is the numeric (central) derivative of the ECEF position; satellite clocks are
constant (random, ~1e-4 s; drift 0). Receiver clock: GPS bias ~1e-4 s with drift
``rx_clock_drift_sps`` (1e-8 s/s = 3 m/s); other systems add a constant inter-system bias.
C/N0 = 35 + 15 sin(elevation) dB-Hz; elevation/azimuth at the true position. Deterministic in
``seed``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from urbannav_gtsam.datasets.base import Dataset
from urbannav_gtsam.geodesy import LocalFrame, elevation_azimuth, lla_to_ecef
from urbannav_gtsam.records import SPEED_OF_LIGHT, GnssEpoch, GpsTime, Truth

OMEGA_E = 7.2921151467e-5  # WGS84 earth rotation rate [rad/s]
GM_EARTH = 3.986004418e14  # [m^3/s^2]
C = SPEED_OF_LIGHT  # [m/s]
GPS_L1_WAVELENGTH_M = 0.1902936728
BDS_B1I_WAVELENGTH_M = C / 1561.098e6
GAL_E1_WAVELENGTH_M = GPS_L1_WAVELENGTH_M
GLO_G1_HZ, GLO_G1_STEP_HZ = 1602.0e6, 0.5625e6

DEFAULT_ISB_S = {"G": 0.0, "C": 2.0e-8, "E": -1.5e-8, "R": 5.0e-8, "J": 0.0}


@dataclass(frozen=True)
class _Constellation:
    """Walker T/P/F constellation of circular orbits."""

    system: str
    radius_m: float
    inclination_deg: float
    n_planes: int
    per_plane: int
    raan0_deg: float
    first_prn: int

    @property
    def size(self) -> int:
        return self.n_planes * self.per_plane

    def elements(self) -> tuple[np.ndarray, np.ndarray]:
        """RAAN [rad] and argument of latitude at t=0 [rad] per satellite (Walker F=1)."""
        t = self.size
        raan, u0 = [], []
        for p in range(self.n_planes):
            for k in range(self.per_plane):
                raan.append(math.radians(self.raan0_deg + 360.0 * p / self.n_planes))
                u0.append(2.0 * math.pi * (k / self.per_plane + p / t))
        return np.array(raan), np.array(u0)

    def wavelengths(self) -> np.ndarray:
        prns = np.arange(self.first_prn, self.first_prn + self.size)
        if self.system == "C":
            return np.full(self.size, BDS_B1I_WAVELENGTH_M)
        if self.system == "R":
            channel = (prns % 14) - 7
            return C / (GLO_G1_HZ + channel * GLO_G1_STEP_HZ)
        return np.full(self.size, GPS_L1_WAVELENGTH_M)


CONSTELLATIONS = {
    "G": _Constellation("G", 26_559_700.0, 55.0, 8, 4, 0.0, 1),  # 32 sats, PRN 1-32
    "C": _Constellation("C", 27_906_100.0, 55.0, 3, 12, 20.0, 19),  # 36 MEO, PRN 19-54
    "E": _Constellation("E", 29_600_318.0, 56.0, 3, 10, 40.0, 1),
    "R": _Constellation("R", 25_508_200.0, 64.8, 3, 10, 10.0, 1),
}


def satellite_ecef(system: str, t_s: np.ndarray | float) -> np.ndarray:
    """ECEF positions [m] of all satellites of ``system`` at time(s) ``t_s`` [s of GPS week].

    ``t_s`` scalar or an array of shape (N,) (one time per satellite, all N satellites) -> (N,3).
    """
    cons = CONSTELLATIONS[system]
    raan, u0 = cons.elements()
    t = np.broadcast_to(np.asarray(t_s, float), raan.shape)
    n = math.sqrt(GM_EARTH / cons.radius_m**3)
    u = u0 + n * t
    inc = math.radians(cons.inclination_deg)
    r = cons.radius_m
    x = r * (np.cos(u) * np.cos(raan) - np.sin(u) * math.cos(inc) * np.sin(raan))
    y = r * (np.cos(u) * np.sin(raan) + np.sin(u) * math.cos(inc) * np.cos(raan))
    z = r * np.sin(u) * math.sin(inc)
    theta = OMEGA_E * t
    ct, st = np.cos(theta), np.sin(theta)
    return np.stack([ct * x + st * y, -st * x + ct * y, z], axis=-1)


def satellite_ecef_velocity(system: str, t_s: np.ndarray | float, h_s: float = 0.01) -> np.ndarray:
    """ECEF velocities [m/s] by central difference of :func:`satellite_ecef` (step ``h_s`` [s])."""
    t = np.asarray(t_s, float)
    return (satellite_ecef(system, t + h_s) - satellite_ecef(system, t - h_s)) / (2.0 * h_s)


def sagnac_m(sat_ecef_m: np.ndarray, rx_ecef_m: np.ndarray) -> np.ndarray:
    """Sagnac (earth rotation) range term [m]: OMEGA_E (s_x r_y - s_y r_x) / c."""
    s = np.asarray(sat_ecef_m, float).reshape(-1, 3)
    r = np.asarray(rx_ecef_m, float).reshape(3)
    return OMEGA_E * (s[:, 0] * r[1] - s[:, 1] * r[0]) / C


def pseudorange_model(
    epoch: GnssEpoch,
    rx_ecef_m: np.ndarray,
    rx_clock_s: Mapping[str, float],
    *,
    sagnac: bool = True,
) -> np.ndarray:
    """Noise-free model pseudoranges [m] of ``epoch`` at receiver ECEF [m] and per-system clocks [s].

    |s - r| (+ Sagnac) + c (dt_rx[sys] - dt_sat) - group delay + iono + tropo (NaN treated as 0).
    """
    s = np.asarray(epoch.sat_pos_ecef_m, float)
    r = np.asarray(rx_ecef_m, float).reshape(3)
    rho = np.linalg.norm(s - r, axis=1)
    if sagnac:
        rho = rho + sagnac_m(s, r)
    dt_rx = np.array([rx_clock_s[str(sys)] for sys in epoch.system])
    delays = (
        np.nan_to_num(epoch.iono_m) + np.nan_to_num(epoch.tropo_m) + np.asarray(epoch.group_delay_m)
    )
    return rho + C * (dt_rx - np.asarray(epoch.sat_clock_s)) + delays


@dataclass
class SyntheticScenario:
    """Output of :func:`make_open_sky_scenario`.

    ``epochs``: GNSS epochs; ``truth``: true positions (ECEF [m]) at the epoch times;
    ``truth_vel_ecef_mps`` (N,3) [m/s]; ``rx_clock_s``: per-system receiver clock bias [s] per epoch;
    ``rx_clock_drift_sps`` [s/s]; ``origin_ecef_m`` local ENU anchor (= first truth point).
    ``iono_params`` is None and ``atmosphere_free`` True: see the module docstring.
    """

    epochs: list[GnssEpoch]
    truth: Truth
    truth_vel_ecef_mps: np.ndarray
    origin_ecef_m: np.ndarray
    rx_clock_s: dict[str, np.ndarray]
    rx_clock_drift_sps: float
    pr_sigma_m: float
    doppler_sigma_mps: float
    systems: tuple[str, ...]
    rate_hz: float
    iono_params: np.ndarray | None = None
    atmosphere_free: bool = True
    name: str = "synthetic_open_sky"
    sat_clock_s: dict[str, float] = field(default_factory=dict)


def _trajectory_enu(
    t: np.ndarray, speed_mps: float, radius_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """Circle starting at the ENU origin heading east; climbs 0 -> 20 m -> 0 per lap. Returns pos, vel."""
    w = speed_mps / radius_m
    phi = w * t
    e = radius_m * np.sin(phi)
    n = radius_m * (1.0 - np.cos(phi))
    u = 10.0 * (1.0 - np.cos(phi))
    ve = speed_mps * np.cos(phi)
    vn = speed_mps * np.sin(phi)
    vu = 10.0 * w * np.sin(phi)
    return np.stack([e, n, u], axis=1), np.stack([ve, vn, vu], axis=1)


def make_open_sky_scenario(
    n_epochs: int = 120,
    rate_hz: float = 1.0,
    seed: int = 0,
    systems: Sequence[str] = ("G", "C"),
    start: GpsTime = GpsTime(2051, 46701.0),
    origin_lla_deg: tuple[float, float, float] = (22.30, 114.18, 10.0),
    speed_mps: float = 5.0,
    pr_sigma_m: float = 1.0,
    *,
    doppler_sigma_mps: float = 0.05,
    radius_m: float = 50.0,
    elevation_mask_deg: float = 10.0,
    rx_clock_bias_s: float | None = None,
    rx_clock_drift_sps: float = 1.0e-8,
    inter_system_bias_s: Mapping[str, float] | None = None,
) -> SyntheticScenario:
    """Build the open-sky scenario (see the module docstring for the exact model).

    ``start`` GPST of the first epoch; ``origin_lla_deg`` (lat [deg], lon [deg], h [m]) the start
    point and ENU anchor; ``pr_sigma_m`` pseudorange noise [m]; ``doppler_sigma_mps`` range-rate
    noise [m/s]; satellites below ``elevation_mask_deg`` are not tracked. ``rx_clock_bias_s``: GPS
    receiver clock at the first epoch [s] (default random ~1e-4 s); ``inter_system_bias_s``: per
    system offset [s] added to the GPS clock (defaults :data:`DEFAULT_ISB_S`).
    """
    systems = tuple(systems)
    for sys in systems:
        if sys not in CONSTELLATIONS:
            raise ValueError(
                f"synthetic scenario supports systems {tuple(CONSTELLATIONS)}, not {sys!r}"
            )
    rng = np.random.default_rng(seed)
    isb = dict(DEFAULT_ISB_S)
    if inter_system_bias_s:
        isb.update(inter_system_bias_s)
    b0 = float(rng.uniform(0.5e-4, 1.5e-4)) if rx_clock_bias_s is None else float(rx_clock_bias_s)
    sat_clocks = {sys: rng.normal(0.0, 1.0e-4, CONSTELLATIONS[sys].size) for sys in systems}

    lat, lon, h = origin_lla_deg
    origin = lla_to_ecef(math.radians(lat), math.radians(lon), h)
    frame = LocalFrame(origin)
    dt = np.arange(n_epochs) / rate_hz
    enu, venu = _trajectory_enu(dt, speed_mps, radius_m)
    pos = frame.to_ecef(enu)
    vel = venu @ frame.rotation  # ENU vector -> ECEF vector
    times = [start.add(float(d)) for d in dt]
    week0 = GpsTime(start.week, 0.0)
    clock_g = b0 + rx_clock_drift_sps * dt
    rx_clock = {sys: clock_g + isb.get(sys, 0.0) for sys in systems}

    epochs: list[GnssEpoch] = []
    for k, t in enumerate(times):
        t_s = t - week0
        r, vr = pos[k], vel[k]
        parts: list[dict[str, np.ndarray]] = []
        for sys in systems:
            cons = CONSTELLATIONS[sys]
            tau = np.full(cons.size, 0.075)
            for _ in range(5):
                s = satellite_ecef(sys, t_s - tau)
                tau = (np.linalg.norm(s - r, axis=1) + sagnac_m(s, r)) / C
            s = satellite_ecef(sys, t_s - tau)
            vs = satellite_ecef_velocity(sys, t_s - tau)
            el, az = elevation_azimuth(r, s)
            vis = el >= math.radians(elevation_mask_deg)
            s, vs, el, az = s[vis], vs[vis], el[vis], az[vis]
            dts = sat_clocks[sys][vis]
            lam = cons.wavelengths()[vis]
            prn = np.arange(cons.first_prn, cons.first_prn + cons.size)[vis]
            los_vec = s - r
            rho = np.linalg.norm(los_vec, axis=1)
            pr = rho + sagnac_m(s, r) + C * (rx_clock[sys][k] - dts)
            pr = pr + rng.normal(0.0, pr_sigma_m, pr.shape)
            rr = np.einsum("ij,ij->i", los_vec / rho[:, None], vs - vr)
            rr = (
                rr
                + OMEGA_E
                * (vs[:, 0] * r[1] + s[:, 0] * vr[1] - vs[:, 1] * r[0] - s[:, 1] * vr[0])
                / C
            )
            rr = rr + rng.normal(0.0, doppler_sigma_mps, rr.shape)
            doppler = -(rr + C * (rx_clock_drift_sps - 0.0)) / lam
            m = int(vis.sum())
            parts.append(
                dict(
                    system=np.full(m, sys),
                    prn=prn.astype(int),
                    sat_id=np.array([f"{sys}{p:02d}" for p in prn]),
                    pseudorange_m=pr,
                    doppler_hz=doppler,
                    cn0_dbhz=35.0 + 15.0 * np.sin(el),
                    wavelength_m=lam,
                    sat_pos_ecef_m=s,
                    sat_vel_ecef_mps=vs,
                    sat_clock_s=dts,
                    sat_clock_drift_sps=np.zeros(m),
                    group_delay_m=np.zeros(m),
                    sat_var_m2=np.zeros(m),
                    iono_m=np.full(m, np.nan),
                    tropo_m=np.full(m, np.nan),
                    elevation_rad=el,
                    azimuth_rad=az,
                )
            )
        fields = {name: np.concatenate([p[name] for p in parts]) for name in parts[0]}
        epochs.append(GnssEpoch(time=t, **fields))

    truth = Truth(times=list(times), pos_ecef_m=pos, region=None, source="synthetic_open_sky")
    sat_clock_map = {
        f"{sys}{p:02d}": float(c)
        for sys in systems
        for p, c in zip(
            range(
                CONSTELLATIONS[sys].first_prn,
                CONSTELLATIONS[sys].first_prn + CONSTELLATIONS[sys].size,
            ),
            sat_clocks[sys],
        )
    }
    return SyntheticScenario(
        epochs=epochs,
        truth=truth,
        truth_vel_ecef_mps=vel,
        origin_ecef_m=np.asarray(origin, float),
        rx_clock_s=rx_clock,
        rx_clock_drift_sps=rx_clock_drift_sps,
        pr_sigma_m=pr_sigma_m,
        doppler_sigma_mps=doppler_sigma_mps,
        systems=systems,
        rate_hz=rate_hz,
        sat_clock_s=sat_clock_map,
    )


class SyntheticDataset(Dataset):
    """The built-in open-sky scenario wrapped as a :class:`Dataset` (name ``synthetic_open_sky``).

    ``atmosphere_free`` is True: its pseudoranges carry no iono or tropo delay (the pipeline turns both off).
    Keyword arguments go to :func:`make_open_sky_scenario`; ``scenario`` passes a prebuilt one.
    """

    def __init__(self, scenario: SyntheticScenario | None = None, **kwargs: object) -> None:
        super().__init__()
        self.scenario = scenario if scenario is not None else make_open_sky_scenario(**kwargs)  # type: ignore[arg-type]
        self.name = self.scenario.name
        self.path = None
        self.truth = self.scenario.truth
        self.origin_ecef_m = np.asarray(self.scenario.origin_ecef_m, float).copy()
        self.buildings = None
        self.lidar_odometry = None
        self.iono_params = None
        self.atmosphere_free = True
        self.gnss_epochs = list(self.scenario.epochs)

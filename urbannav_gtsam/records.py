"""Plain measurement records that flow dataset -> front-ends -> estimator -> outputs.

Frames and units are in the field names or docstrings: ECEF positions in metres (WGS84),
velocities in m/s, times as GPS week + seconds of week (never a single float across weeks).
Per-satellite quantities are numpy arrays of equal length N (one entry per satellite), not
lists of objects.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

SECONDS_PER_WEEK = 604800.0
SPEED_OF_LIGHT = 299792458.0  # [m/s]

#: One-letter RINEX system codes used everywhere in the project.
SYSTEMS = ("G", "C", "E", "R", "J")
SYSTEM_NAMES = {"G": "GPS", "C": "BeiDou", "E": "Galileo", "R": "GLONASS", "J": "QZSS"}


@dataclass(frozen=True, order=True)
class GpsTime:
    """GPS time as week number and seconds of week [s] (GPST, not UTC)."""

    week: int
    tow: float

    def __sub__(self, other: GpsTime) -> float:
        """Difference in seconds."""
        return (self.week - other.week) * SECONDS_PER_WEEK + (self.tow - other.tow)

    def add(self, seconds: float) -> GpsTime:
        """This time plus ``seconds`` (normalised into [0, 604800))."""
        week, tow = self.week, self.tow + seconds
        while tow >= SECONDS_PER_WEEK:
            week, tow = week + 1, tow - SECONDS_PER_WEEK
        while tow < 0.0:
            week, tow = week - 1, tow + SECONDS_PER_WEEK
        return GpsTime(week, tow)

    @property
    def total_seconds(self) -> float:
        """Seconds since the GPS epoch (1980-01-06), for plotting only (loses sub-us precision)."""
        return self.week * SECONDS_PER_WEEK + self.tow


@dataclass
class GnssEpoch:
    """One receiver epoch of pseudorange observations with satellite states.

    ``time`` is the receiver's own time tag (GPST; the receiver clock error is *in* it).
    Satellite states come from broadcast ephemeris at signal transmit time, in ECEF at
    transmit time (the Sagnac/earth-rotation correction is NOT applied to them: the
    pseudorange factor does that). Corrections (iono, tropo) and geometry (elevation,
    azimuth) depend on the receiver position; readers may fill them at an approximate
    position, and the GNSS front-end recomputes them at the current estimate.

    Arrays, each of length N:
      system [str 'G'|'C'|'E'|'R'|'J'], prn [int], sat_id [str like 'G05'],
      pseudorange_m [m], doppler_hz [Hz] (NaN if absent), cn0_dbhz [dB-Hz] (NaN if absent),
      wavelength_m [m] of the tracked signal,
      sat_pos_ecef_m (N,3) [m], sat_vel_ecef_mps (N,3) [m/s],
      sat_clock_s [s] (broadcast clock incl. relativistic term, group delay NOT included),
      sat_clock_drift_sps [s/s], group_delay_m [m] (broadcast TGD scaled to the signal; to be
      subtracted from the pseudorange), sat_var_m2 [m^2] (ephemeris variance),
      iono_m, tropo_m [m] (slant delays, NaN until computed), elevation_rad, azimuth_rad.
    """

    time: GpsTime
    system: np.ndarray
    prn: np.ndarray
    sat_id: np.ndarray
    pseudorange_m: np.ndarray
    doppler_hz: np.ndarray
    cn0_dbhz: np.ndarray
    wavelength_m: np.ndarray
    sat_pos_ecef_m: np.ndarray
    sat_vel_ecef_mps: np.ndarray
    sat_clock_s: np.ndarray
    sat_clock_drift_sps: np.ndarray
    group_delay_m: np.ndarray
    sat_var_m2: np.ndarray
    iono_m: np.ndarray
    tropo_m: np.ndarray
    elevation_rad: np.ndarray
    azimuth_rad: np.ndarray

    def __len__(self) -> int:
        return int(self.pseudorange_m.shape[0])

    def select(self, mask: np.ndarray) -> GnssEpoch:
        """A copy holding only the satellites where ``mask`` is True."""
        kwargs = {"time": self.time}
        for name in self.__dataclass_fields__:
            if name != "time":
                kwargs[name] = np.asarray(getattr(self, name))[mask]
        return GnssEpoch(**kwargs)


@dataclass
class PseudorangeSet:
    """What the GNSS front-end hands the estimator for one epoch.

    ``pseudorange_m`` is already corrected: iono, tropo and group delay subtracted (the
    satellite clock and the Sagnac term are NOT: the factor applies them).
    ``sigma_m`` is the per-satellite 1-sigma of that pseudorange (the paper's eq. 39 weight is
    1/sigma^2). Doppler in Hz with its wavelength; ``doppler_sigma_mps`` the range-rate sigma.
    ``clock_tag_offset_s`` is the receiver time tag minus its nominal grid time [s]: the receiver
    clock bias jumps with it, and the clock model subtracts it.
    """

    time: GpsTime
    system: np.ndarray
    sat_id: np.ndarray
    pseudorange_m: np.ndarray
    sigma_m: np.ndarray
    sat_pos_ecef_m: np.ndarray
    sat_vel_ecef_mps: np.ndarray
    sat_clock_s: np.ndarray
    sat_clock_drift_sps: np.ndarray
    doppler_hz: np.ndarray
    wavelength_m: np.ndarray
    doppler_sigma_mps: np.ndarray
    elevation_rad: np.ndarray
    cn0_dbhz: np.ndarray
    clock_tag_offset_s: float = 0.0

    def __len__(self) -> int:
        return int(self.pseudorange_m.shape[0])

    @classmethod
    def empty(cls, time: GpsTime) -> PseudorangeSet:
        """No measurements at ``time``: an epoch carried by the motion model and LiDAR odometry."""
        z = np.zeros(0)
        z3 = np.zeros((0, 3))
        return cls(
            time,
            np.zeros(0, dtype="<U1"),
            np.zeros(0, dtype="<U3"),
            z,
            z,
            z3,
            z3,
            z,
            z,
            z,
            z,
            z,
            z,
            z,
        )

    @property
    def systems(self) -> list[str]:
        """Systems present, in the project's fixed order."""
        present = set(self.system.tolist())
        return [s for s in SYSTEMS if s in present]


@dataclass
class Truth:
    """Reference trajectory: times and ECEF positions [m] (+ optional labels).

    ``region`` is an optional per-epoch label array (str) used for per-region metrics.
    """

    times: list[GpsTime]
    pos_ecef_m: np.ndarray
    region: np.ndarray | None = None
    source: str = ""

    def __len__(self) -> int:
        return len(self.times)


@dataclass
class Estimate:
    """One output state: time, ECEF position [m], velocity [m/s], and 1-sigma ENU [m].

    Integrity (``protection``): ``status`` is ``fix`` (GNSS used), ``coast`` (no usable GNSS:
    odometry or the motion model carried the state) or ``failed`` (the integrity gate refused
    it; such an estimate is not published); ``reason`` a snake_case key saying why (empty when
    fine); ``hpl_m`` / ``vpl_m`` the horizontal / vertical protection levels [m] at the run's
    integrity risk (NaN until set, or without a covariance); ``cov_enu_m2`` the 3x3 ENU position
    covariance [m^2] where the estimator computed one (else None: the sigmas alone are known).
    """

    time: GpsTime
    pos_ecef_m: np.ndarray
    vel_ecef_mps: np.ndarray
    sigma_enu_m: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    clock_bias_m: dict[str, float] = field(default_factory=dict)
    n_sats: int = 0
    status: str = "fix"
    reason: str = ""
    hpl_m: float = float("nan")
    vpl_m: float = float("nan")
    cov_enu_m2: np.ndarray | None = None


@dataclass
class SatelliteLabels:
    """Per-satellite labels of one epoch for reports and the viewer (arrays of length N).

    ``residual_m``: pseudorange residual at the estimate [m] (measured minus predicted);
    ``weight``: the inlier weight the estimator gave it, in [0, 1] (robust kernel or GNC; 0 for a
    satellite the building map excluded, NaN where no estimator weighs satellites).
    ``visibility`` / ``action``: the building map's class and what it did, when a map is used.
    """

    time: GpsTime
    sat_id: np.ndarray
    system: np.ndarray
    elevation_rad: np.ndarray
    cn0_dbhz: np.ndarray
    residual_m: np.ndarray
    weight: np.ndarray
    visibility: np.ndarray | None = None  # building map: LOS / NLOS / EDGE / UNKNOWN
    action: np.ndarray | None = None  # building map: kept / deweighted / excluded


@dataclass
class LidarPose:
    """One precomputed LiDAR odometry pose (e.g. UrbanNav's ``lidar_odometry/``): GPS ``time``,
    sensor position ``position_m`` (3,) [m] and sensor-to-world ``rotation`` (3,3) in the
    odometry's own world frame (its first scan's sensor frame)."""

    time: GpsTime
    position_m: np.ndarray
    rotation: np.ndarray


@dataclass
class Heading:
    """One heading reading: GPS ``time``, ENU yaw ``yaw_enu_rad`` [rad, from East CCW; may be
    unwrapped] and its 1-sigma ``sigma_rad`` [rad]."""

    time: GpsTime
    yaw_enu_rad: float
    sigma_rad: float


@dataclass
class Barometer:
    """One barometer reading: GPS ``time`` and the pressure altitude ``pressure_altitude_m`` [m]
    (the sensor's altitude from pressure: ellipsoidal height plus an unknown, slowly drifting
    offset; ``sigma_m`` its stated white-noise 1-sigma [m], NaN when the file states none)."""

    time: GpsTime
    pressure_altitude_m: float
    sigma_m: float = float("nan")


@dataclass(frozen=True)
class StepHeading:
    """How an odometry step depends on the heading it was turned with, for a heading held as a
    state of the graph (``lidar.heading_state``): ``chain`` names the heading estimate it shares
    with other steps (an odometry segment; a new chain starts a new state), ``lever_ecef_m`` the
    step's derivative by a heading correction (the step turned 90 degrees CCW about Up) [m/rad,
    ECEF], ``prior_sigma_rad`` the heading's 1-sigma where the chain starts [rad], and
    ``walk_rad_per_sqrt_s`` its random walk (the odometry's yaw drift) [rad/sqrt(s)]."""

    chain: int
    lever_ecef_m: np.ndarray
    prior_sigma_rad: float
    walk_rad_per_sqrt_s: float

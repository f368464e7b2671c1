"""Configuration of the LiDAR front-end (pydantic; units in the names)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from urbannav_gtsam.lidar.icp_odometry import IcpConfig
from urbannav_gtsam.lidar.loop_closure import LoopClosureConfig
from urbannav_gtsam.lidar.map_frontend import MapFrontEndConfig


class LidarConfig(BaseModel):
    """LiDAR odometry between GNSS epochs, rotated to ENU by a heading and to ECEF (eqs. 10-11)."""

    model_config = ConfigDict(extra="forbid")
    enabled: bool = False
    odometry: Literal["auto", "precomputed", "kiss_icp"] = Field(
        "auto",
        description="precomputed poses (a dataset's lidar_odometry/), KISS-ICP on the dataset's raw scans, or "
        "auto: precomputed when the dataset has them, else KISS-ICP on its scans",
    )
    odometry_time_offset_s: float | None = Field(
        None,
        description="added to the precomputed odometry's GPS-converted stamps [s]; None: from lidar.calibration_file, "
        "else estimated by the calibration pass before the replay (odometry speed against the GNSS Doppler speed, "
        "lidar/self_calibration.py; TST: -2.81 s)",
    )
    compass: Literal["auto", "dataset", "gnss_aligned"] = Field(
        "auto",
        description="the dataset's compass file, or none: the odometry's own yaw aligned online to GNSS (gnss_aligned; "
        "clean fixes and the Doppler velocity's direction of travel); auto: the dataset's compass when it has one, "
        "else gnss_aligned. Never the truth: a heading simulated from the truth is only lidar.oracle_heading",
    )
    oracle_heading: bool = Field(
        False,
        description="ABLATION ONLY: the heading simulated from the truth orientation plus noise (UrbanNav TST: "
        "groundtruth/span_cpt_local_tum.txt, with its truth-fitted +42 deg frame turn and +1 deg mount yaw); the run is "
        "marked truth_in_loop: true in run.json, metrics.json, the CLI table and urbannav evaluate",
    )
    calibration_file: str | None = Field(
        None,
        description="a calibration file written by `urbannav calibrate` (odometry time offset, mount yaw); "
        "None: the calibration pass runs before the replay when a value is needed and not set here",
    )
    unaligned_step_max_m: float | None = Field(
        1.0,
        gt=0,
        description="before the heading is known (gnss_aligned, a compass gap) an odometry step of at most this "
        "horizontal length [m] is still used, its unknown direction as variance (lidar.odometry.unaligned_step): "
        "standing still needs no heading; None: no odometry without a heading",
    )
    heading_smoothed_pass: bool = Field(
        True,
        description="a heading learnt online (gnss_aligned, or a compass with compass_bias_learn) and a smoothed "
        "factor-graph output: replay once more with the heading offset (the compass bias) smoothed over the whole "
        "first pass (the online trajectory stays the first pass's)",
    )
    heading_state: bool = Field(
        False,
        description="a heading learnt online (gnss_aligned, or a compass with compass_bias_learn): hold its error "
        "as a state of the factor graph (a random walk at the offset's (the bias's) own walk, from its sigma where "
        "it is first known) instead of taking each step's heading as given: each step is turned with that first "
        "offset and the ranges correct it (factors.odometry); needs fgo.odometry_kernel none",
    )
    heading_doppler: bool = Field(
        True,
        description="gnss_aligned: also learn the offset from the Doppler velocity's direction of travel against "
        "the odometry's (one measurement per epoch while moving), not only from pairs of clean fixes",
    )
    icp: IcpConfig = Field(default_factory=IcpConfig)
    odometry_frame: Literal["auto", "world", "level"] = Field(
        "auto",
        description="rotate each step to ENU from the odometry's world frame by the heading offset at its "
        "start (world), or first take out the world frame's accumulated roll/pitch, for a level sensor (level); "
        "auto: world for precomputed poses (TST, a car), level for KISS-ICP (its roll/pitch drift on the simulator)",
    )
    compass_check_deg: float | None = Field(
        5.0,
        gt=0,
        description="reject compass readings this far from the heading propagated by the odometry's yaw "
        "increments (a spike, a disturbance) [deg]; None: trust the compass",
    )
    stream_wait_s: float = Field(
        5.0,
        gt=0,
        description="a streamed epoch waits for the LiDAR messages (scans, poses, compass) up to its time at "
        "most this long after it (in message time), then goes on without them [s]; at least the KISS-ICP gap "
        "(icp.max_gap_s) plus the precomputed odometry's time offset keeps the result equal to a whole-recording replay",
    )
    bridge_gaps: bool = Field(
        True, description="carry the factor graph through GNSS gaps with odometry-only epochs"
    )
    max_coast_s: float = Field(
        15.0,
        ge=0,
        description="inside a GNSS gap, bridge a LiDAR gap this long on the motion model alone [s]",
    )
    compass_noise_deg: float = Field(1.0, ge=0, description="white heading noise, 1-sigma [deg]")
    compass_bias_walk_deg_per_sqrt_s: float = Field(
        0.05,
        ge=0,
        description="random walk of the compass's heading bias [deg/sqrt(s)]: the walk the bias filter "
        "(compass_bias_learn) allows, and the oracle heading's simulated one",
    )
    compass_bias_learn: bool = Field(
        True,
        description="learn the dataset compass's bias (and any mount-yaw error) online from the GNSS Doppler "
        "direction of travel against the odometry's step turned by the compass (lidar/compass_bias.py): eq. 10 turns "
        "every step by the compass, so a bias of b drifts the track sideways by b times the distance; False: the "
        "compass as read",
    )
    compass_bias_sigma_deg: float = Field(
        3.0, gt=0, description="the compass bias's 1-sigma before anything is learnt [deg]"
    )
    compass_seed: int = 0
    mount_yaw_deg: float | None = Field(
        None,
        description="LiDAR x axis minus the compass heading [deg]; None: the dataset's when it states one (the "
        "simulator: 0), else from lidar.calibration_file or the calibration pass (direction of travel in the sensor "
        "frame; TST: 182.4, the sensor faces backwards). Cancels with a gnss_aligned heading",
    )
    sigma_m: float = Field(0.05, gt=0, description="odometry translation sigma per step, floor [m]")
    sigma_fraction: float = Field(
        0.02, ge=0, description="plus this fraction of the step's path length (drift, heading)"
    )
    vertical_sigma_m: float = Field(
        0.2, gt=0, description="vertical sigma per step [m] (the odometry's z drifts)"
    )
    doppler_check: bool | None = Field(
        None,
        description="match each odometry step's covariance to the GNSS Doppler velocity over the step: the part "
        "of their disagreement that neither sigma explains becomes odometry variance along it (KISS-ICP can misread a "
        "corridor's motion by half while claiming centimetres); no Doppler, no change. None (auto): on for KISS-ICP "
        "odometry, off for precomputed poses (on TST's real odometry the canyon Doppler's NLOS tails widen good steps: "
        "lidar_gnss with the heading aligned online 3.01 -> 3.13 m 2D RMSE)",
    )
    doppler_check_sigmas: float = Field(
        3.0,
        gt=0,
        description="the Doppler check widens a step only by the disagreement beyond this many sigmas of what "
        "odometry and Doppler claim together: an ordinary NLOS tail in the Doppler leaves a good step alone",
    )
    doppler_check_memory_s: float = Field(
        10.0,
        ge=0,
        description="the Doppler check's last unexplained variance fades with this time constant [s]: ICP's "
        "misreading lasts as long as the scene, past the point where the sky closes and the Doppler thins out",
    )
    map_matching: MapFrontEndConfig = Field(
        default_factory=MapFrontEndConfig,
        description="walls fitted in the scans, matched by particles against the "
        "building map (eq. 14): a position factor per accepted match; needs raw scans and a building map",
    )
    loop_closure: LoopClosureConfig = Field(
        default_factory=LoopClosureConfig,
        description="ICP between keyframes of states that come back near each "
        "other: a BetweenFactorPoint3 per accepted closure; needs raw scans",
    )
    keyframe_voxel_m: float = Field(
        0.5, gt=0, description="keyframe downsample (map matching, loop closure) [m]"
    )
    odometry_gate_m: float | None = Field(
        2.0,
        gt=0,
        description="drop an odometry step whose horizontal translation misses the motion of two clean single-point "
        "fixes (before and after the step) by more than this [m], plus odometry_gate_fraction of that motion; None: keep "
        "every step",
    )
    odometry_gate_fraction: float = Field(0.2, ge=0)
    restart_agree_steps: int = Field(
        3,
        ge=0,
        description="after KISS-ICP restarts (a new segment after a scan gap) its steps must also agree with "
        "the estimate's own velocity (same gate) until this many in a row do: a restart on far, sparse facades can "
        "report no motion for long",
    )
    odometry_gate_min_satellites: int = Field(
        12,
        ge=4,
        description="the gate's fixes use at least this many satellites (and the fixes whose Doppler "
        "teaches the compass bias, compass_bias_learn: open sky only)",
    )
    odometry_gate_max_rms_m: float = Field(
        3.0,
        gt=0,
        description="the gate's fixes (and the compass bias's) have residual RMS below this [m]",
    )

    @field_validator("compass", mode="before")
    @classmethod
    def _no_truth_compass(cls, value):
        if value == "simulated_from_truth":
            raise ValueError(
                "'simulated_from_truth' feeds the truth to the estimator and is no longer a compass: set "
                "lidar.oracle_heading: true for an ablation (the run is then marked truth_in_loop)"
            )
        return value

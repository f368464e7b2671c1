"""Configuration of the LiDAR front-end (pydantic; units in the names)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class LidarConfig(BaseModel):
    """LiDAR odometry between GNSS epochs, rotated to ENU by a heading and to ECEF (eqs. 10-11)."""

    model_config = ConfigDict(extra="forbid")
    enabled: bool = False
    odometry: Literal["precomputed"] = Field(
        "precomputed", description="precomputed poses (the UrbanNav folder's lidar_odometry/); ICP on raw scans comes later")
    odometry_time_offset_s: float = Field(-2.75, description="added to the odometry's GPS-converted stamps [s]")
    compass: Literal["simulated_from_truth"] = Field(
        "simulated_from_truth", description="the TST drive recorded no compass: one is simulated from the truth "
        "orientation plus noise and a slow bias (stated in every report)")
    compass_noise_deg: float = Field(1.0, ge=0, description="white heading noise, 1-sigma [deg]")
    compass_bias_walk_deg_per_sqrt_s: float = Field(0.05, ge=0, description="random-walk heading bias [deg/sqrt(s)]")
    compass_seed: int = 0
    mount_yaw_deg: float = Field(1.0, description="LiDAR x axis minus vehicle heading [deg]")
    sigma_m: float = Field(0.05, gt=0, description="odometry translation sigma per step, floor [m]")
    sigma_fraction: float = Field(0.02, ge=0, description="plus this fraction of the step's path length (drift, heading)")
    vertical_sigma_m: float = Field(0.2, gt=0, description="vertical sigma per step [m] (the odometry's z drifts)")

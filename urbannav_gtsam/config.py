"""The run configuration: one pydantic model loaded from YAML (presets under ``configs/``).

Every threshold and sigma lives here (or in the nested front-end/estimator models) with its
unit; none is buried in code. Presets are found by name (``gnss_fgo``) or by path, and work
from a source checkout and after a wheel install.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Literal

import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)

from .errors import UrbanNavError
from .estimator.config import EkfConfig, FgoConfig
from .gnss.config import GnssConfig
from .gnss.nlos import NlosConfig
from .integrity import IntegrityConfig
from .lidar.config import LidarConfig
from .vertical import BarometerConfig, CarVerticalConfig


class ConfigError(UrbanNavError):
    """A config file that is missing, not YAML, or fails validation (message names the file)."""


class DatasetOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")
    clip_to_truth: bool = Field(
        True, description="replay only the truth window (plus margin) when truth exists"
    )
    truth_margin_s: float = Field(
        5.0, ge=0, description="seconds of data kept before/after the truth window"
    )
    max_gap_s: float = Field(
        30.0, gt=0, description="a time jump larger than this restarts the estimator [s]"
    )
    bridge_step_s: float = Field(
        1.0, gt=0, description="spacing of odometry-only epochs through a GNSS gap [s]"
    )


class DivergenceCheck(BaseModel):
    """Restart a diverged estimator from a clean single-point fix.

    A robust kernel that starts far from the truth down-weights every pseudorange and follows the
    motion model away (seen on the simulator after a restart from a poor fix at an alley exit:
    80 m off in open sky). When a trustworthy fix (at least ``min_satellites``, post-fit RMS below
    ``max_fix_rms_m``) lies more than ``distance_m`` from the estimate for ``epochs`` epochs in a
    row, the estimator is restarted from that fix.
    """

    model_config = ConfigDict(extra="forbid")
    enabled: bool = True
    distance_m: float = Field(
        30.0, gt=0, description="fix-to-estimate distance that counts as diverged [m]"
    )
    epochs: int = Field(5, ge=1, description="consecutive diverged epochs before a restart")
    min_satellites: int = Field(8, ge=5, description="satellites the fix needs to be trusted")
    max_fix_rms_m: float = Field(
        3.0, gt=0, description="post-fit pseudorange RMS the fix needs to be trusted [m]"
    )


class OutputsConfig(BaseModel):
    """What the online outputs carry besides the estimate (see ``protection`` and ``lagged``)."""

    model_config = ConfigDict(extra="forbid")
    integrity_risk_per_epoch: float = Field(
        1e-7,
        gt=0,
        lt=1,
        description="probability per epoch that the error exceeds the protection level "
        "(HPL/VPL K factors, Gaussian errors and honest covariance assumed)",
    )
    lags_s: list[float] = Field(
        default_factory=lambda: [2.0, 10.0],
        description="fixed lags [s] of trajectory_lag{L}s.csv: each epoch as known L seconds "
        "after it (factor graph: the iSAM2 estimate then; causal estimators: the online one)",
    )

    @field_validator("lags_s")
    @classmethod
    def _positive_unique(cls, v: list[float]) -> list[float]:
        if any(not (x > 0 and x < 1e6) for x in v):
            raise ValueError("lags must be positive seconds")
        return sorted(set(float(x) for x in v))


class RunConfig(BaseModel):
    """Everything a replay needs besides the data.

    ``platform``: what carries the sensors, the one source of the integrity gate's speed limits
    and of the vertical model (``car_vertical`` for a car; a UAV's ``barometer`` when the dataset
    has one); ``auto`` takes the dataset's (UrbanNav drives: car; the simulator: its
    ``--platform``; unknown: the looser limits of both, no vertical model).
    """

    model_config = ConfigDict(extra="forbid")
    name: str = "custom"
    method: Literal["wls", "ekf", "fgo"] = "fgo"
    platform: Literal["auto", "car", "uav"] = Field(
        "auto", description="car, uav, or auto: the dataset's platform"
    )
    gnss: GnssConfig = GnssConfig()
    nlos: NlosConfig = NlosConfig()
    lidar: LidarConfig = LidarConfig()
    fgo: FgoConfig = FgoConfig()
    ekf: EkfConfig = EkfConfig()
    dataset: DatasetOptions = DatasetOptions()
    divergence: DivergenceCheck = DivergenceCheck()
    integrity: IntegrityConfig = IntegrityConfig()
    outputs: OutputsConfig = OutputsConfig()
    car_vertical: CarVerticalConfig = CarVerticalConfig()
    barometer: BarometerConfig = BarometerConfig()

    @model_validator(mode="before")
    @classmethod
    def _integrity_platform_moved(cls, data):
        """Configs before the top-level key set ``integrity.platform``: it moves up (the same
        meaning); both set and different is an error."""
        if not isinstance(data, dict):
            return data
        integ = data.get("integrity")
        if not isinstance(integ, dict) or "platform" not in integ:
            return data
        data, integ = dict(data), dict(integ)
        old = integ.pop("platform")
        data["integrity"] = integ
        top = data.get("platform", "auto")
        if top not in ("auto", old) and old != "auto":
            raise ValueError(
                f"integrity.platform {old!r} contradicts platform {top!r}: integrity.platform "
                "moved to the top-level platform key; remove it"
            )
        if top == "auto":
            data["platform"] = old
        return data

    @model_validator(mode="after")
    def _heading_state_needs_plain_odometry(self):
        """The heading state's step is a linear factor, which takes no robust kernel."""
        if self.lidar.heading_state and self.fgo.odometry_kernel.kind != "none":
            raise ValueError(
                "lidar.heading_state needs fgo.odometry_kernel kind none (its odometry step is a "
                f"linear factor, which takes no robust kernel), not {self.fgo.odometry_kernel.kind!r}"
            )
        return self


def _preset_dirs() -> list[Path]:
    dirs = []
    try:
        packaged = resources.files("urbannav_gtsam") / "_configs"
        if packaged.is_dir():
            dirs.append(Path(str(packaged)))
    except (ModuleNotFoundError, TypeError):
        pass
    source = Path(__file__).resolve().parents[1] / "configs"  # a source checkout / editable install
    if source.is_dir():
        dirs.append(source)
    return dirs


def list_presets() -> list[str]:
    """Names of the bundled presets."""
    names = {p.stem for d in _preset_dirs() for p in d.glob("*.yaml")}
    return sorted(names)


def resolve_config_path(name_or_path: str | Path) -> Path:
    """A preset name (``gnss_fgo``) or a YAML path to an existing file."""
    p = Path(name_or_path)
    if p.is_file():
        return p
    for d in _preset_dirs():
        cand = d / f"{p.stem}.yaml"
        if cand.is_file() and (
            p.suffix in ("", ".yaml") and (p.parent == Path(".") or p.parent.name == "configs")
        ):
            return cand
    raise ConfigError(
        f"config {str(name_or_path)!r} not found: not a file, and no preset of that name "
        f"(presets: {', '.join(list_presets()) or 'none'})"
    )


def load_config(name_or_path: str | Path | None = None) -> RunConfig:
    """Load and validate a run config; ``None`` gives the default (``gnss_fgo``) preset."""
    if name_or_path is None:
        name_or_path = "gnss_fgo"
    path = resolve_config_path(name_or_path)
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not UTF-8 text (byte {exc.start}): {exc.reason}") from exc
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" line {mark.line + 1}" if mark is not None else ""
        raise ConfigError(f"{path}:{where} is not valid YAML: {exc}") from exc
    if not isinstance(data, dict):
        raise ConfigError(
            f"{path}: expected a mapping of settings at the top level, got {type(data).__name__}"
        )
    data.setdefault("name", path.stem)
    try:
        return RunConfig.model_validate(data)
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(x) for x in e['loc'])}: {e['msg']}" for e in exc.errors()
        )
        raise ConfigError(f"{path}: invalid config: {problems}") from exc


def best_preset(dataset) -> str:
    """The preset a replay uses when none is named: the full fusion when the dataset has a map, raw
    scans and its own compass (the simulator); LiDAR odometry with the building map when it has a
    map and LiDAR (poses or scans; without a compass the heading is the odometry's yaw aligned
    online to GNSS, no truth: the TST drive); the map alone when it has a map; else the GNSS
    factor graph."""
    has_map = getattr(dataset, "buildings", None) is not None
    has_lidar = (
        getattr(dataset, "lidar_scans", None) is not None
        or getattr(dataset, "lidar_odometry", None) is not None
    )
    if (
        has_map
        and getattr(dataset, "lidar_scans", None) is not None
        and getattr(dataset, "compass", None) is not None
    ):
        return "full"  # raw scans: odometry, map matching and loop closure
    if has_map and has_lidar:
        return "lidar_gnss_nlos"
    return "gnss_fgo_nlos" if has_map else "gnss_fgo"

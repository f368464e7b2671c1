"""Pydantic configuration of the factor-graph estimator and the baselines (units in names)."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

RobustName = Literal["none", "huber", "cauchy", "dcs", "tukey"]


class KernelConfig(BaseModel):
    """A robust kernel for one factor type; ``k`` in sigmas of the factor (DCS: Phi)."""

    model_config = ConfigDict(extra="forbid")
    kind: RobustName = "none"
    k: float = Field(1.345, gt=0, description="kernel threshold [sigmas]")


class Isam2Config(BaseModel):
    model_config = ConfigDict(extra="forbid")
    relinearize_threshold: float = Field(
        0.01, gt=0, description="relinearise a variable when its delta exceeds this"
    )
    relinearize_skip: int = Field(10, ge=1, description="check for relinearisation every N updates")
    factorization: Literal["cholesky", "qr"] = "cholesky"
    extra_steps: int = Field(
        0, ge=0, description="extra iSAM2 steps (forced relinearisation) after each epoch's update"
    )
    wildfire_threshold: float = Field(
        0.001,
        gt=0,
        description="stop back-substitution where a variable's update is below this [m, m/s]",
    )
    keep_epochs: int | None = Field(
        40,
        ge=2,
        description="bounded iSAM2: each merged periodic re-solve rebuilds iSAM2 over the epochs "
        "after its last one minus this only, anchored by the re-solve's joint marginal of the "
        "epoch before them (the graph keeps every epoch for the next re-solve and the final "
        "one), so the cost per epoch stays flat as the flight grows. Keep it above the window "
        "re-solve's reach, the online sigma's revision lags and the longest fixed lag in "
        "epochs (an older epoch's lagged output has no sigma). None: iSAM2 keeps every epoch",
    )


class BatchConfig(BaseModel):
    """The periodic full re-solve of the whole graph (the paper's cloud offload)."""

    model_config = ConfigDict(extra="forbid")
    every_n_epochs: int = Field(
        100, ge=0, description="submit a full re-solve every N epochs; 0 = never during replay"
    )
    solver: Literal["lm", "gnc"] = Field("lm", description="solver of the periodic re-solves")
    final_solver: Literal["lm", "gnc"] | None = Field(
        None, description="solver of the final re-solve (None: as solver)"
    )
    gnc_loss: Literal["tls", "gm"] = "tls"
    gnc_inlier_probability: float = Field(
        0.99, gt=0, lt=1, description="chi2 probability of the GNC inlier threshold"
    )
    gnc_min_inliers: int = Field(
        4,
        ge=0,
        description="an epoch of at least twice this many pseudoranges where GNC keeps fewer "
        "inliers has lost its GNSS fix to the solver (a position needs 4 ranges)",
    )
    gnc_consistent_whitened: float = Field(
        3.0,
        gt=0,
        description="such an epoch counts as collapsed only if its ranges agree with the robust "
        "estimate the solve started from: median |residual| / sigma there at most this [-]",
    )
    gnc_max_collapsed_epochs: int = Field(
        3,
        ge=0,
        description="more such epochs in a final GNC solve than this: it collapsed (it traded "
        "the ranges for a bent track), and the final solve is redone by LM with the robust "
        "kernels",
    )
    max_iterations: int = Field(100, ge=1)
    relative_error_tol: float = Field(
        1e-5, gt=0, description="LM stops when the cost falls by less than this fraction"
    )
    final: bool = Field(
        True, description="run one last re-solve at the end of the replay and report it"
    )
    merge_lag_epochs: int | None = Field(
        10,
        ge=1,
        description="merge a background re-solve this many epochs after submitting it (waits if not done): "
        "reproducible replays; None merges whenever it is done",
    )
    merge: bool = Field(
        True, description="merge background results back into iSAM2 (with GNC: drop its outliers)"
    )
    executor: Literal["process", "thread", "inline", "ray"] = Field(
        "process",
        description="where the periodic re-solve runs: a worker process that keeps a copy of "
        "the graph (the epoch loop never waits for it), a thread of this process (GTSAM holds "
        "the GIL while it solves: the loop stops meanwhile), inline, or a Ray task",
    )
    ray_address: str | None = Field(
        None,
        description="executor ray: the cluster to join ('auto', 'ray://host:port'); None = the running "
        "Ray session, else a local one",
    )


class WindowSolveConfig(BaseModel):
    """A robust re-solve of the latest epochs (``estimator.window``): GNC-TLS over the last
    ``length_epochs`` epochs, anchored at the oldest by iSAM2's marginals, every
    ``every_n_epochs``. The factors it rejects leave iSAM2 (and come back when a later window
    or the final solve accepts them), so an outlier stops dragging the current state as soon
    as the window sees it, not only in the final solve."""

    model_config = ConfigDict(extra="forbid")
    enabled: bool = Field(False, description="run the window re-solve")
    length_epochs: int = Field(10, ge=2, description="epochs in the window (the newest included)")
    every_n_epochs: int = Field(1, ge=1, description="solve every N epochs")
    merge_lag_epochs: int = Field(
        0,
        ge=0,
        description="0: solve in the loop before the epoch is published (its own pseudoranges "
        "are judged); L: solve in a background thread and merge L epochs later (waits if not "
        "done, so a replay stays reproducible)",
    )
    gnc_inlier_probability: float = Field(
        0.99, gt=0, lt=1, description="chi2 probability of the GNC inlier threshold"
    )
    judged: list[Literal["pseudorange", "doppler", "map_match", "loop_closure"]] = Field(
        default_factory=lambda: ["pseudorange", "doppler"],
        description="the factor kinds GNC may reject; the others in the window keep their "
        "robust kernels and are left to the final solve",
    )
    max_iterations: int = Field(30, ge=1, description="LM iterations per GNC step at most")
    gnc_step: float = Field(
        1.4,
        gt=1,
        description="factor on GNC's control parameter per outer iteration (GTSAM's default "
        "1.4); larger: fewer iterations",
    )


class ConsistencyConfig(BaseModel):
    """Per-epoch RAIM/FDE of the pseudoranges at the predicted state, before they enter the graph
    (``urbannav_gtsam.gnss.consistency``), and the online sigma scale from its variance factor."""

    model_config = ConfigDict(extra="forbid")
    enabled: bool = Field(False, description="run the check on every epoch")
    false_alarm_probability: float = Field(
        1e-3, gt=0, lt=0.5, description="chi-square test: probability of a false alarm per epoch"
    )
    max_exclusions: int = Field(4, ge=0, description="pseudoranges excluded per epoch at most")
    min_redundancy: int = Field(
        2, ge=1, description="degrees of freedom that must remain after an exclusion"
    )
    min_standardized_residual: float = Field(
        3.0, gt=0, description="exclude only a pseudorange whose standardised residual exceeds this"
    )
    excluded_sigma_scale: float = Field(
        10.0,
        ge=1,
        description="an excluded pseudorange still enters the graph with its sigma times this; "
        "the final re-solve takes it back at its own sigma (restore_in_final)",
    )
    restore_in_final: bool = Field(
        True, description="the final re-solve sees the excluded pseudoranges at their own sigma"
    )
    use_prediction_prior: bool = Field(
        True,
        description="test against the predicted position and its (scaled) covariance, not the "
        "satellites alone",
    )


class OnlineSigmaConfig(BaseModel):
    """Online sigma: the iSAM2 marginal scaled per ENU axis by the square root of an a-posteriori
    variance factor so that it covers the online error: the larger of how far the next
    ``revision_lag_epochs`` epochs revise each online position against what its covariance
    predicts (``gnss.consistency.RevisionTracker``) and, with ``consistency.enabled``, the
    consistency check's test statistic over its degrees of freedom, each pooled over a window."""

    model_config = ConfigDict(extra="forbid")
    scale_by_variance_factor: bool = Field(
        False, description="scale the online sigma by the variance factors"
    )
    window_epochs: int = Field(30, ge=1, description="epochs pooled in the variance factor")
    revision_lag_epochs: int = Field(
        20,
        ge=0,
        description="also scale by how far this many later epochs move an epoch's online position "
        "against the covariance's prediction (gnss.consistency.RevisionTracker); 0 = off",
    )
    revision_window_epochs: int = Field(
        60, ge=1, description="epochs pooled in the revision variance factor"
    )
    revision_short_lag_epochs: int = Field(
        5,
        ge=0,
        description="a second, faster revision factor at this lag (the larger of the two per "
        "axis is used): reacts sooner when the error grows; 0 = off",
    )
    revision_short_window_epochs: int = Field(
        20, ge=1, description="epochs pooled in the short-lag revision variance factor"
    )
    revision_every_epochs: int = Field(
        1,
        ge=1,
        description="take a revision every N epochs (its iSAM2 marginal of an older epoch costs "
        "about one update; TST: every 5 epochs left 22 % beyond 3 sigma against 14 % every epoch)",
    )
    min_scale: float = Field(1.0, gt=0, description="floor of the sigma scale [-]")
    max_scale: float = Field(10.0, gt=0, description="cap of the sigma scale [-]")
    extra_scale: float = Field(
        1.0,
        gt=0,
        description="a constant factor on top [-]: time-correlated errors (NLOS, multipath) the "
        "per-epoch variance factor does not see",
    )
    satellite_bias_scales_epochs: tuple[Annotated[int, Field(ge=2)], ...] = Field(
        (30, 120, 480),
        description="add the position error of pseudorange errors that stay with a satellite: "
        "each satellite's mean residual over about these many epochs, through the epoch's "
        "least squares and averaged as the estimate averages (gnss.consistency."
        "SatelliteBiasTracker, LastingErrorAverager); () = off",
    )
    satellite_bias_axes: Literal["up", "all"] = Field(
        "all",
        description="where that floor is added: all three axes (the GNSS alone fixes the "
        "position) or 'up' only (LiDAR map matching also fixes E and N; the GNSS remains the "
        "only absolute height)",
    )


class StatedCorrelation(BaseModel):
    """A Gauss-Markov part of a measurement kind's error, stated rather than fitted."""

    model_config = ConfigDict(extra="forbid")
    share: float = Field(gt=0, le=1, description="share of the factor's variance [-]")
    tau_s: float | None = Field(None, gt=0, description="correlation time [s]")
    length_m: float | None = Field(
        None,
        gt=0,
        description="correlation length in space [m]: between measurements taken this far apart",
    )

    @model_validator(mode="after")
    def _one_scale(self) -> StatedCorrelation:
        if (self.tau_s is None) == (self.length_m is None):
            raise ValueError("give exactly one of tau_s and length_m")
        return self

    def as_tuple(self) -> tuple[float, float, str]:
        """(share, scale, along) for ``correlated_covariance``."""
        if self.length_m is not None:
            return self.share, self.length_m, "space"
        return self.share, float(self.tau_s), "time"


class SmoothedSigmaConfig(BaseModel):
    """The smoothed trajectory's sigma (``estimator.correlated_covariance``): the graph's
    marginals take every measurement error as independent; ``correlated`` draws errors with the
    variance factor and the correlation the residuals show per measurement kind (or that
    ``stated`` gives) and takes the covariance of the solution they produce."""

    model_config = ConfigDict(extra="forbid")
    error_model: Literal["white", "correlated"] = Field(
        "correlated",
        description="white: the graph's marginals; correlated: errors with the residuals' "
        "variance factor and autocorrelation, per kind",
    )
    samples: int = Field(200, ge=20, description="Monte Carlo draws (sigma spread ~ 1/sqrt(2N))")
    seed: int = Field(0, ge=0, description="seed of the draws (a replay stays reproducible)")
    stated: dict[Literal["map_match", "loop_closure", "odometry"], StatedCorrelation] = Field(
        default_factory=lambda: {"map_match": StatedCorrelation(share=0.8, length_m=30.0)},
        description="kinds whose correlation is stated, not fitted: the map matches follow the "
        "map's error (a footprint off by its survey error: the same while the sensor passes or "
        "hovers by the building and again when it comes back, so correlated over about a "
        "facade's length in space), which the position absorbs and the residuals cannot show",
    )
    lasting_scales_s: tuple[Annotated[float, Field(ge=2.0)], ...] = Field(
        (30.0, 120.0, 480.0),
        description="time scales [s] of the satellites' lasting pseudorange errors added to the "
        "smoothed covariance (estimator.lasting_range_error: each satellite's mean residual over "
        "the share its epochs' position and clock leave, propagated through the smoother); "
        "the one of largest trace per epoch; [] = off",
    )


class MapErrorConfig(BaseModel):
    """The building map's error as a state (``factors.map_error``): each map match measures the
    position minus the map correction ``M(k)``, a Gauss-Markov process along the path."""

    model_config = ConfigDict(extra="forbid")
    enabled: bool = Field(
        True,
        description="estimate the map's error (off: each match is an independent position, "
        "the paper's eq. 16)",
    )
    learn_from: Literal["open_sky", "every_fix"] = Field(
        "open_sky",
        description="which epochs' matches teach the correction: open_sky, those with a clean "
        "single-point fix (the odometry gate's test; a street canyon's reflected ranges would "
        "teach the map their own error), or every_fix",
    )
    sigma_h_m: float = Field(
        0.5,
        gt=0,
        description="the map's horizontal accuracy per axis, 1-sigma [m] (a city model's "
        "footprints: 0.5-1 m)",
    )
    sigma_v_m: float = Field(
        0.1,
        gt=0,
        description="the vertical correction's 1-sigma [m]: small, so the heights matched are "
        "taken as mapped (open-sky single-frequency GNSS is off vertically by metres for whole "
        "flights, and at 0.5 m, with every fix teaching, it taught the map that error: seed 6 3D "
        "1.14 -> 1.35 m)",
    )
    length_m: float = Field(
        30.0,
        gt=0,
        description="correlation length of the map's error along the path [m]: about a "
        "building's facade",
    )


class FgoConfig(BaseModel):
    """Factor-graph estimator: process noise, priors, kernels, iSAM2 and the batch re-solve."""

    model_config = ConfigDict(extra="forbid")
    accel_psd_m2s3: float = Field(
        1.0, gt=0, description="white-noise acceleration PSD per ECEF axis [m^2/s^3]"
    )
    clock_bias_psd_m2s: float = Field(
        1.0, gt=0, description="random-walk PSD of c*bias beyond the drift [m^2/s]"
    )
    clock_drift_psd_m2s3: float = Field(
        0.1, gt=0, description="random-walk PSD of the clock drift [m^2/s^3]"
    )
    prior_position_sigma_m: float = Field(
        10.0, gt=0, description="floor of the first-fix position sigma [m]"
    )
    prior_velocity_sigma_mps: float = Field(5.0, gt=0)
    prior_clock_sigma_m: float = Field(
        100.0, gt=0, description="first-fix clock sigma, as c*bias [m]"
    )
    prior_drift_sigma_mps: float = Field(100.0, gt=0)
    clock_jump_threshold_m: float = Field(
        1000.0,
        gt=0,
        description="a median pseudorange residual beyond this at the prediction is a receiver "
        "clock step (1 ms = 300 km): the clock chain is loosened for that epoch [m]",
    )
    pseudorange_kernel: KernelConfig = KernelConfig(kind="cauchy", k=2.0)
    doppler_kernel: KernelConfig = KernelConfig(kind="cauchy", k=2.0)
    odometry_kernel: KernelConfig = KernelConfig(kind="none")
    map_match_kernel: KernelConfig = KernelConfig(kind="cauchy", k=3.0)
    loop_closure_kernel: KernelConfig = KernelConfig(kind="cauchy", k=3.0)
    map_error: MapErrorConfig = MapErrorConfig()
    linear_motion: bool | None = Field(
        None, description="constant velocity as a linear container (None: only when GNC needs it)"
    )
    isam2: Isam2Config = Isam2Config()
    batch: BatchConfig = BatchConfig()
    consistency: ConsistencyConfig = ConsistencyConfig()
    window: WindowSolveConfig = WindowSolveConfig()
    online_sigma: OnlineSigmaConfig = OnlineSigmaConfig()
    smoothed_sigma: SmoothedSigmaConfig = SmoothedSigmaConfig()
    output: Literal["smoothed", "online"] = Field(
        "smoothed",
        description="trajectory written and scored: the final smoothed graph, or each epoch as it was known then",
    )

    @model_validator(mode="after")
    def _keep_covers_the_lags(self) -> FgoConfig:
        keep = self.isam2.keep_epochs
        if keep is None:
            return self
        reach = {
            "window.length_epochs + window.merge_lag_epochs": self.window.length_epochs
            + self.window.merge_lag_epochs
            if self.window.enabled
            else 0,
            "online_sigma.revision_lag_epochs": self.online_sigma.revision_lag_epochs,
            "online_sigma.revision_short_lag_epochs": self.online_sigma.revision_short_lag_epochs,
        }
        name, need = max(reach.items(), key=lambda kv: kv[1])
        if keep <= need:
            raise ValueError(
                f"isam2.keep_epochs ({keep}) must exceed {name} ({need}): those epochs are read "
                "from iSAM2"
            )
        return self

    @property
    def use_linear_motion(self) -> bool:
        if self.linear_motion is not None:
            return self.linear_motion
        return self.window.enabled or "gnc" in (self.batch.solver, self.batch.final_solver)


class EkfConfig(BaseModel):
    """GPS-only extended Kalman filter baseline (position, velocity, per-system clock, drift)."""

    model_config = ConfigDict(extra="forbid")
    accel_psd_m2s3: float = Field(1.0, gt=0)
    clock_bias_psd_m2s: float = Field(1.0, gt=0)
    clock_drift_psd_m2s3: float = Field(0.1, gt=0)
    innovation_gate_sigma: float = Field(
        0.0,
        ge=0,
        description="reject pseudoranges whose innovation exceeds this many sigmas; 0 = off",
    )

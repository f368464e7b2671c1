"""The GNSS factor-graph estimator: iSAM2 every epoch, a background full re-solve, merge back.

State per epoch k (keys in ``factors.keys``): ECEF position X(k) [m], ECEF velocity V(k)
[m/s], one receiver clock bias per GNSS system B(s, k) [s] and one clock drift D(k) [m/s].
The clock bias held in the graph is the *smooth* bias: the receiver's time-tag offset (its
jumps of a few ms, see ``PseudorangeSet.clock_tag_offset_s``) is folded into the satellite
clock term of each pseudorange factor, so the clock model sees no kilometre steps. Where
needed: the barometer bias H(k) [m], and at open-sky map-matched epochs the map correction M(k)
[m ECEF] (``fgo.map_error``, ``_add_map_match``).

Only this class touches the graph, the values and iSAM2. Front-ends hand it
``PseudorangeSet`` records; it hands back ``Estimate`` records.
"""

from __future__ import annotations

import bisect
import contextlib
import logging
import time
from concurrent.futures import Future, wait
from dataclasses import dataclass, field

import gtsam
import numpy as np
from scipy.stats import chi2

import factors as F

from ..geodesy import covariance_enu, ecef_to_lla, enu_rotation, sigma_enu
from ..gnss.consistency import (
    LastingErrorAverager,
    RevisionTracker,
    SatelliteBiasTracker,
    VarianceFactorTracker,
    check_pseudoranges,
    lasting_error_terms,
    prefit_residuals_m,
)
from ..records import (
    SPEED_OF_LIGHT,
    SYSTEMS,
    Estimate,
    GpsTime,
    PseudorangeSet,
    SatelliteLabels,
    StepHeading,
)
from ..vertical import BarometerConfig, CarVerticalConfig
from .config import FgoConfig
from .correlated_covariance import FactorStream, KindErrorModel, correlated_covariance
from .executor import BatchExecutor, BatchJob, BatchResult, make_executor, solve
from .window import WindowJob, WindowVerdict, collapsed, verdict, window_job

log = logging.getLogger("urbannav_gtsam.estimator")

OMEGA_E = 7.2921151467e-5  # [rad/s]


@dataclass
class _Epoch:
    """Bookkeeping for one epoch of the graph."""

    k: int
    time: GpsTime
    t_s: float  # seconds since the first epoch
    systems: list[str]
    sat_id: np.ndarray
    system: np.ndarray
    elevation_rad: np.ndarray
    cn0_dbhz: np.ndarray
    pr_factor_idx: list[int] = field(default_factory=list)
    pr_whitened: np.ndarray | None = None
    weights: np.ndarray | None = None  # per satellite: robust / GNC inlier weight in [0, 1]
    clock_jump: bool = False  # a receiver clock step was detected at this epoch
    online: Estimate | None = None
    pred_cov: np.ndarray | None = None  # 3x3 ECEF covariance of the predicted position [m^2]
    excluded: np.ndarray | None = None  # per pseudorange: excluded by the consistency check
    online_cov: np.ndarray | None = None  # 3x3 ECEF iSAM2 covariance when published [m^2]
    bias_cov: np.ndarray | None = None  # 3x3 ECEF: the satellite-bias floor added to it [m^2]


@dataclass(frozen=True)
class _Cut:
    """Where the bounded iSAM2 begins (``isam2.keep_epochs``): epochs up to ``epoch`` are left
    to the graph, summarised in iSAM2 by ``prior``, a periodic re-solve's joint marginal of
    ``keys`` (the keys that the factors from graph index ``first_factor`` on share with them)."""

    epoch: int
    first_factor: int
    keys: frozenset[int]
    prior: gtsam.NonlinearFactor


class FactorGraphEstimator:
    """GNSS factor-graph estimator (library API, no CLI needed).

    >>> est = FactorGraphEstimator(FgoConfig())
    >>> est.add_epoch(prs, init_pos_ecef_m=fix.pos_ecef_m, init_clock_m=clocks)  # doctest: +SKIP
    >>> est.estimate().pos_ecef_m                                                        # doctest: +SKIP
    """

    def __init__(
        self,
        cfg: FgoConfig | None = None,
        executor: BatchExecutor | None = None,
        car_vertical: CarVerticalConfig | None = None,
        barometer: BarometerConfig | None = None,
    ) -> None:
        """``car_vertical``: the road vehicle's vertical model (None: off); ``barometer``: the
        barometer factor's settings, used at the epochs given a reading (None: off)."""
        self.cfg = cfg or FgoConfig()
        self.car_vertical = (
            car_vertical if car_vertical is not None and car_vertical.enabled else None
        )
        self.barometer = barometer
        self.barometer_epochs = 0  # epochs with a barometer factor
        # lidar.heading_state: (chain, walk [rad/sqrt(s)]) of the heading correction chain going on
        self._heading_chain: tuple[int, float] | None = None
        self.heading_chains = 0  # chains started after the first (new odometry segments)
        self._executor = executor or make_executor(
            self.cfg.batch.executor, self.cfg.batch.ray_address
        )
        self.graph = gtsam.NonlinearFactorGraph()
        self._values = gtsam.Values()  # latest estimate of every key
        self._isam = self._new_isam(self.cfg.isam2.factorization)
        self._epochs: list[_Epoch] = []
        self._bias_systems: list[str] = []  # systems whose clock chain exists
        self._rejected: set[int] = set()  # factor indices GNC rejected (left out of iSAM2)
        self._robust_idx: list[int] = []  # pseudorange/Doppler factor indices
        self._pending: Future | None = None
        self._replaced: list[int] = []  # graph indices replaced since the executor's last sync
        self._syncing = False  # the executor is sent the graph each epoch (``_maybe_batch``)
        self._pending_epoch = -1  # epoch at which the pending re-solve was submitted
        self._last_new_values = gtsam.Values()  # initial values of the previous epoch's keys
        self._merged_through = -1  # last epoch covered by the latest merged re-solve
        # bounded iSAM2 (``isam2.keep_epochs``): the cut iSAM2 starts after (None: every epoch),
        # the cut the pending periodic re-solve computes the marginal for (epoch, first factor,
        # keys), the loop closures' graph indices (the factors that reach back past a cut), and
        # those left out of iSAM2 until a re-solve's cut includes their older epoch
        self._cut: _Cut | None = None
        self._merged: BatchResult | None = None  # the last result merged into the running values
        self._pending_cut: tuple[int, int, list[int]] | None = None
        self._loop_idx: list[int] = []
        self.deferred_loop_closures = 0
        self.isam2_cuts = 0  # merges that cut iSAM2
        self.isam2_epochs_max = 0  # the most epochs iSAM2 held after an epoch's update
        self.batch_results: list[BatchResult] = []
        self.recoveries: list[str] = []
        self.faults: dict[str, int] = {}  # fault name -> count (clock jumps, ...)
        self.update_times_s: list[float] = []
        # time the epoch loop spent waiting for a periodic re-solve due at merge_lag_epochs that
        # had not finished [s] (a replay faster than real time; with the ``process`` executor
        # the only time a re-solve costs the loop, besides its merge)
        self.resolve_wait_s = 0.0
        self.map_matches = 0  # position factors from map matching
        self.map_matches_corrected = 0  # ... taken at the map correction learnt before them
        self._map_epochs: list[int] = []  # epochs with a map correction key M(k), in order
        self._map_enu: np.ndarray | None = None  # ECEF -> ENU rotation of the map corrections
        self.loop_closures = 0  # loop-closure factors
        self.isam2_vs_batch_m: np.ndarray | None = None  # per epoch, set by finish()
        self.gnc_fallbacks = 0  # final GNC solves that collapsed and were redone by LM
        # Consistency check (gnss.consistency): factor index -> the pseudorange factor at its own
        # sigma, for those entered down-weighted; the online sigma scale; the last online
        # position / velocity covariances [m^2, m^2/s^2] (scaled) that predict the next epoch's.
        self._held: dict[int, gtsam.NonlinearFactor] = {}
        os_cfg = self.cfg.online_sigma
        self._vf = VarianceFactorTracker(os_cfg.window_epochs, os_cfg.min_scale, os_cfg.max_scale)
        # (lag [epochs], tracker): the revision variance factors, the larger per axis is used
        self._revisions = [
            (lag, RevisionTracker(window))
            for lag, window in (
                (os_cfg.revision_lag_epochs, os_cfg.revision_window_epochs),
                (os_cfg.revision_short_lag_epochs, os_cfg.revision_short_window_epochs),
            )
            if lag > 0
        ]
        self._last_cov: tuple[np.ndarray, np.ndarray] | None = None
        scales = tuple(sorted(os_cfg.satellite_bias_scales_epochs))
        self._sat_bias = SatelliteBiasTracker(scales) if scales else None
        self._lasting = LastingErrorAverager(scales) if scales else None
        self.excluded_pseudoranges = 0
        # factor index -> what it measures, for the smoothed sigma's error model (the factors
        # not in it are model factors: priors, motion, clock, vertical)
        self._streams: dict[int, FactorStream] = {}
        self.smoothed_error_models: dict[str, KindErrorModel] = {}
        self.smoothed_lasting_rms_m: dict[float, float] = {}  # time scale [s] -> rms [m]
        # The window re-solve (``window``): per epoch the graph index of its first factor; per
        # graph factor its slot in iSAM2 (-1: not in iSAM2, e.g. rejected); the pending solve.
        self._epoch_start: list[int] = []
        self._slot: list[int] = []
        wc = self.cfg.window
        self._window_executor: BatchExecutor | None = (
            make_executor("inline" if wc.merge_lag_epochs == 0 else "thread")
            if wc.enabled
            else None
        )
        self._window_pending: tuple[Future, WindowJob] | None = None
        self._judged: dict[int, gtsam.NonlinearFactor] = {}  # _judged_factor's cache
        self._window_clean = False  # the last window applied kept every factor it judged
        # GNC's inlier threshold on a 1-row factor's squared whitened error [-]
        self._window_threshold = float(chi2.ppf(wc.gnc_inlier_probability, 1))
        self._window_epoch = -1
        self.window_stats = {
            "solves": 0,
            "skipped": 0,
            "rejected": 0,
            "restored": 0,
            "collapsed": 0,
            "failed": 0,
        }
        self.window_times_s: list[float] = []

    # ------------------------------------------------------------------ public API
    @property
    def isam2_epochs(self) -> int:
        """Epochs whose keys iSAM2 holds now: all of them until a merge cuts it, then those after
        the cut and the cut's own (its keys carry the cut's prior)."""
        return self.num_epochs - (0 if self._cut is None else self._cut.epoch)

    @property
    def num_epochs(self) -> int:
        return len(self._epochs)

    def add_epoch(
        self,
        prs: PseudorangeSet,
        init_pos_ecef_m: np.ndarray | None = None,
        init_clock_m: dict[str, float] | None = None,
        init_pos_cov: np.ndarray | None = None,
        odometry: tuple[np.ndarray, np.ndarray] | None = None,
        odometry_heading: StepHeading | None = None,
        position: tuple[np.ndarray, np.ndarray] | None = None,
        loops: list[tuple[int, np.ndarray, np.ndarray]] | None = None,
        baro: tuple[float, float] | None = None,
        map_teaches: bool = False,
    ) -> Estimate:
        """Add one epoch of corrected pseudoranges (and Doppler); returns its online estimate.

        The first epoch needs a first fix (``init_pos_ecef_m`` [m], ``init_clock_m`` c*bias per
        system [m], optional 3x3 ``init_pos_cov`` [m^2]); later epochs are predicted from the
        previous state by constant velocity.
        ``odometry``: (translation [m], 3x3 covariance [m^2]) in ECEF from the previous epoch to
        this one (LiDAR odometry rotated to ECEF): a ``BetweenFactorPoint3``, and the prediction.
        ``odometry_heading``: the step's dependence on its heading (``records.StepHeading``,
        ``lidar.heading_state``): the step then takes the heading correction Y of its first
        epoch (``factors.odometry``), a random walk from the chain's first step on
        (``_heading_chain_step``).
        ``position``: (ECEF position [m], 3x3 covariance [m^2]) measured at this epoch (LiDAR map
        matching, eq. 16), with ``map_match_kernel``, which the final GNC solve may reject like
        a pseudorange; with ``map_error`` on, measured against the map correction M(k), which
        it teaches when ``map_teaches`` (the caller found the epoch's GNSS open-sky clean, as
        the navigator does with ``LidarConstraints.open_sky``), else taken at the correction
        learnt so far: at the match itself until one is (``_add_map_match``).
        ``loops``: loop closures (earlier epoch j, ECEF delta X(k) - X(j) [m], 3x3 covariance
        [m^2]): a ``BetweenFactorPoint3`` each, with ``loop_closure_kernel``.
        ``baro``: (pressure altitude [m], 1-sigma [m]) at this epoch (with ``barometer`` set):
        the barometer factor on the height and the barometer bias (``_add_vertical``).
        """
        t_start = time.perf_counter()
        k = len(self._epochs)
        t_s = 0.0 if k == 0 else prs.time - self._epochs[0].time
        if k > 0 and t_s <= self._epochs[-1].t_s:
            raise ValueError(
                f"epoch at {prs.time} is not after the previous one at {self._epochs[-1].time}"
            )
        ep = _Epoch(
            k,
            prs.time,
            t_s,
            prs.systems,
            np.asarray(prs.sat_id),
            np.asarray(prs.system),
            np.asarray(prs.elevation_rad),
            np.asarray(prs.cn0_dbhz),
        )
        new_f = gtsam.NonlinearFactorGraph()
        new_v = gtsam.Values()
        if k == 0:
            if init_pos_ecef_m is None:
                raise ValueError("the first epoch needs a first fix (init_pos_ecef_m)")
            self._init_first(
                prs,
                ep,
                np.asarray(init_pos_ecef_m, float),
                init_clock_m or {},
                init_pos_cov,
                new_f,
                new_v,
            )
        else:
            self._predict(prs, ep, new_f, new_v, init_clock_m or {}, odometry, odometry_heading)
            ep.pred_cov = self._predicted_cov(ep, odometry)
        self._add_vertical(ep, new_f, new_v, baro)
        self._add_gnss_factors(prs, ep, new_f, new_v)
        if position is not None:
            self._add_map_match(ep, position, map_teaches, new_f, new_v)
        for j, delta, cov in loops or []:
            if not 0 <= j < k:
                raise ValueError(
                    f"loop closure to epoch {j}: not an earlier epoch of this graph (k = {k})"
                )
            lk = self.cfg.loop_closure_kernel
            self._robust_idx.append(self.graph.size() + new_f.size())
            self._loop_idx.append(self._robust_idx[-1])
            self._streams[self._robust_idx[-1]] = FactorStream("loop_closure", None, t_s, k)
            new_f.add(F.between_point3(F.X(j), F.X(k), delta, cov, lk.kind, lk.k))
            self.loop_closures += 1
        self._epochs.append(ep)
        self._update_isam(new_f, new_v, ep)
        self.isam2_epochs_max = max(self.isam2_epochs_max, self.isam2_epochs)
        self._last_new_values = new_v
        self._window_step(k)
        ep.online = self._current_estimate(k, prs)
        self._maybe_batch(k)
        self.update_times_s.append(time.perf_counter() - t_start)
        return ep.online

    def _add_map_match(
        self,
        ep: _Epoch,
        position: tuple[np.ndarray, np.ndarray],
        teaches_map: bool,
        new_f: gtsam.NonlinearFactorGraph,
        new_v: gtsam.Values,
    ) -> None:
        """The map match of epoch ``ep`` (ECEF position [m], 3x3 covariance [m^2]).

        With ``map_error`` on and ``teaches_map`` (open sky: GNSS good enough to tell the map's
        error): X(k) - M(k) = position, M(k) following the previous map correction by a
        Gauss-Markov step over the horizontal distance flown since (``factors.map_error``; the
        first gets the map's a-priori accuracy as its prior). Otherwise (a street canyon, whose
        reflected ranges would teach the map their own error), a position prior on X(k) at the
        match moved by the map correction learnt so far, decayed over the distance since; with
        ``map_error`` off, at the match itself (the paper's eq. 16).
        """
        k = ep.k
        mk = self.cfg.map_match_kernel
        me = self.cfg.map_error
        value = np.asarray(position[0], float)
        learn = me.enabled and (teaches_map or me.learn_from == "every_fix")
        if me.enabled and (learn or self._map_epochs):
            x = np.asarray(self._values.atPoint3(F.X(k)))  # its prediction (``_predict``)
            if self._map_enu is None:  # ECEF -> ENU where the map matching began (a city)
                lat, lon, _ = ecef_to_lla(x)
                self._map_enu = enu_rotation(float(lat), float(lon))
            r = self._map_enu
            cov = r.T @ np.diag([me.sigma_h_m**2, me.sigma_h_m**2, me.sigma_v_m**2]) @ r
            step = None
            if self._map_epochs:
                j = self._map_epochs[-1]
                d = float(np.linalg.norm((r @ (x - self._values.atPoint3(F.X(j))))[:2]))
                mj = np.asarray(self._isam.calculateEstimatePoint3(F.M(j)))
                step = (j, d, np.exp(-d / me.length_m) * mj)
            if learn:
                if step is None:
                    new_f.add(F.map_correction_prior(F.M(k), cov))
                    guess = np.zeros(3)
                else:
                    new_f.add(
                        F.map_correction_step(F.M(step[0]), F.M(k), step[1], me.length_m, cov)
                    )
                    guess = step[2]
                new_v.insert(F.M(k), guess)
                self._values.insert(F.M(k), guess)
                self._map_epochs.append(k)
            else:
                value = value + step[2]
                self.map_matches_corrected += 1
        self._robust_idx.append(self.graph.size() + new_f.size())
        self._streams[self._robust_idx[-1]] = FactorStream("map_match", "map_match", ep.t_s, k)
        if learn:
            new_f.add(F.map_position(F.M(k), F.X(k), value, position[1], mk.kind, mk.k))
        else:
            new_f.add(F.position(F.X(k), value, position[1], mk.kind, mk.k))
        self.map_matches += 1

    def map_corrections(self) -> dict[int, np.ndarray]:
        """Epoch -> the map correction M(k) at the current values (true minus map position,
        ECEF [m]), for the map-matched epochs (empty with ``map_error`` off)."""
        if self._merged_through != self.num_epochs - 1:
            self._refresh_values()
        return {k: np.asarray(self._values.atPoint3(F.M(k))) for k in self._map_epochs}

    def map_correction_stats(self) -> dict:
        """What the graph learnt of the map's error (``map_corrections``, in ENU where the map
        matching began): the number of epochs that taught it, of matches taken at it, and the
        horizontal correction's median and largest magnitude [m], the vertical's median
        magnitude [m]."""
        corr = self.map_corrections()
        if not corr:
            return {"epochs": 0, "corrected_matches": self.map_matches_corrected}
        enu = np.array([self._map_enu @ c for c in corr.values()])
        h = np.linalg.norm(enu[:, :2], axis=1)
        return {
            "epochs": len(corr),
            "corrected_matches": self.map_matches_corrected,
            "horizontal_median_m": round(float(np.median(h)), 3),
            "horizontal_max_m": round(float(h.max()), 3),
            "vertical_median_abs_m": round(float(np.median(np.abs(enu[:, 2]))), 3),
        }

    def estimate(self, k: int | None = None) -> Estimate:
        """The current (smoothed-so-far) estimate of epoch k (default: the latest)."""
        k = self.num_epochs - 1 if k is None else k
        if k < self.num_epochs - 1:
            self._refresh_values()
        return self._estimate_from(self._values, k)

    def positions(self, ks: list[int]) -> np.ndarray:
        """(M, 3) current (smoothed-so-far) ECEF positions [m] of epochs ``ks`` (one iSAM2 estimate)."""
        if any(k < self.num_epochs - 1 for k in ks):
            self._refresh_values()
        return np.array([np.asarray(self._values.atPoint3(F.X(k))) for k in ks]).reshape(-1, 3)

    def covariance(self, k: int | None = None) -> np.ndarray:
        """3x3 ECEF position covariance [m^2] of epoch k from iSAM2 (default: the latest)."""
        k = self.num_epochs - 1 if k is None else k
        return np.asarray(self._isam.marginalCovariance(F.X(k)))

    def online_trajectory(self) -> list[Estimate]:
        """Each epoch's estimate as it was known right after that epoch was added (causal)."""
        return [e.online for e in self._epochs if e.online is not None]

    def smoothed_trajectory(self, with_sigma: bool = True) -> list[Estimate]:
        """All epochs at the current best estimate (after ``finish()``: the final re-solve)."""
        if self._merged_through != self.num_epochs - 1:
            self._refresh_values()  # else the running values are the merged full re-solve
        covs = self._smoothed_covariances() if with_sigma else {}
        out = []
        for ep in self._epochs:
            est = self._estimate_from(self._values, ep.k)
            cov = covs.get(F.X(ep.k))
            if cov is not None:
                est.sigma_enu_m = sigma_enu(cov, est.pos_ecef_m)
                est.cov_enu_m2 = covariance_enu(cov, est.pos_ecef_m)
            out.append(est)
        return out

    def _smoothed_covariances(self) -> dict[int, np.ndarray]:
        """3x3 ECEF position covariance [m^2] per X key of the current values: under the error
        model fitted to the residuals (``smoothed_sigma.error_model: correlated``,
        ``correlated_covariance``) or the graph's own marginals (``white``, and the fallback)."""
        active = [i for i in range(self.graph.size()) if i not in self._rejected]
        graph = self._active_graph()
        keys = [F.X(ep.k) for ep in self._epochs]
        sc = self.cfg.smoothed_sigma
        if sc.error_model == "correlated":
            try:
                res = correlated_covariance(
                    graph,
                    self._values,
                    [self._streams.get(i) for i in active],
                    keys,
                    samples=sc.samples,
                    seed=sc.seed,
                    stated={k: v.as_tuple() for k, v in sc.stated.items()},
                    epoch_pos_m=np.array(
                        [np.asarray(self._values.atPoint3(F.X(ep.k))) for ep in self._epochs]
                    ),
                    lasting_scales_s=tuple(sc.lasting_scales_s),
                )
                self.smoothed_error_models = res.models
                self.smoothed_lasting_rms_m = res.lasting_rms_m
                log.info(
                    "smoothed sigma error model: %s%s",
                    "; ".join(m.describe() for m in res.models.values()),
                    "".join(
                        f"; lasting range errors rms {v:.2f} m over {t:.0f} s"
                        for t, v in res.lasting_rms_m.items()
                    ),
                )
                return res.position_cov
            except (RuntimeError, ValueError) as exc:
                log.warning(
                    "correlated covariance of the smoothed trajectory failed (%s); the graph's "
                    "marginals instead",
                    exc,
                )
                # in the recoveries too, so a sweep's metrics show sigmas that fell back
                self.recoveries.append(f"smoothed sigma: the graph's marginals ({exc})")
        try:
            marg = gtsam.Marginals(graph, self._values)
        except RuntimeError as exc:
            log.warning("marginals of the smoothed trajectory failed (%s); sigmas left NaN", exc)
            return {}
        return {key: np.asarray(marg.marginalCovariance(key)) for key in keys}

    def residuals_m(self, k: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Pseudorange residuals [m] (measured minus predicted) of epoch k (default: the latest)
        at the current values, and the system letter of each."""
        k = self.num_epochs - 1 if k is None else k
        return self._pseudorange_residuals(self._epochs[k])[0], np.asarray(self._epochs[k].system)

    def satellite_labels(self) -> list[SatelliteLabels]:
        """Per epoch: each pseudorange's residual at the current estimate and its inlier weight
        (GNC's weight where a GNC re-solve covered the epoch, else the robust kernel's)."""
        out = []
        for ep in self._epochs:
            resid, whitened = self._pseudorange_residuals(ep)
            if ep.weights is not None:
                w = ep.weights
            else:
                w = F.robust_weight(
                    self.cfg.pseudorange_kernel.kind, self.cfg.pseudorange_kernel.k, whitened
                )
            out.append(
                SatelliteLabels(
                    ep.time, ep.sat_id, ep.system, ep.elevation_rad, ep.cn0_dbhz, resid, w
                )
            )
        return out

    def batch_resolve(self, solver: str | None = None, cut: bool = False) -> Future:
        """Submit a full re-solve of the whole graph to the executor; returns its future.

        ``solver``: "lm" or "gnc" (default: the config's periodic solver). ``cut`` (a periodic
        re-solve, with ``isam2.keep_epochs`` set and LM): the solve also returns the joint
        marginal at which its merge cuts iSAM2 (``_cut_spec``, ``merge``).
        """
        solver = solver or self.cfg.batch.solver
        self._refresh_values()
        spec = self._cut_spec() if cut and solver == "lm" else None
        # GNC judges every factor afresh (also those a window re-solve took out of iSAM2); LM
        # solves the graph without them, as iSAM2 does: with them back under their Cauchy
        # kernels a final LM fell from the online 2.9 m to 26.5 m 2D RMSE on seed 9's gnss_fgo.
        # The job carries the whole graph and says what to leave out: an executor that keeps a
        # copy of the graph (``process``) then needs only the factors added since.
        if self._syncing:
            self._executor.sync(self.graph, self._values, self._replaced)
            self._replaced = []
        job = BatchJob(
            graph=gtsam.NonlinearFactorGraph(self.graph),
            initial=gtsam.Values(self._values),
            last_epoch=self.num_epochs - 1,
            solver=solver,
            gnc_loss=self.cfg.batch.gnc_loss,
            gnc_inlier_probability=self.cfg.batch.gnc_inlier_probability,
            max_iterations=self.cfg.batch.max_iterations,
            relative_error_tol=self.cfg.batch.relative_error_tol,
            robust_factor_indices=list(self._robust_idx),
            exclude=frozenset() if solver == "gnc" else frozenset(self._rejected),
            strip_robust=solver == "gnc",
            marginal_cut=spec[1] if spec else 0,
            marginal_keys=spec[2] if spec else [],
            # with a cut, only iSAM2's keys have moved since the last merge: the others still
            # hold its values (an executor that kept them need not be sent them again)
            initial_base=self._merged if self._cut is not None else None,
            initial_fresh_keys=self._isam_keys() if self._cut is not None else None,
        )
        self._pending_cut = spec
        return self._executor.submit(job)

    def _cut_spec(self) -> tuple[int, int, list[int]] | None:
        """Where a merge of a re-solve submitted now cuts iSAM2: (the last epoch cut off, the
        graph index of the first factor kept, the keys the kept factors share with the cut-off
        epochs: that epoch's own, the map correction in force there, and the older positions
        the kept loop closures reach), or None (``keep_epochs`` off, or too few epochs)."""
        keep = self.cfg.isam2.keep_epochs
        if keep is None:
            return None
        kc = self.num_epochs - 1 - keep
        if kc < 0 or (self._cut is not None and kc <= self._cut.epoch):
            return None
        first = self._epoch_start[kc + 1]
        keys = self._epoch_keys(kc)
        i = bisect.bisect_right(self._map_epochs, kc)
        if i > 0 and F.M(self._map_epochs[i - 1]) not in keys:
            keys.append(F.M(self._map_epochs[i - 1]))
        for j in self._loop_idx[bisect.bisect_left(self._loop_idx, first) :]:
            for key in self.graph.at(j).keys():  # noqa: SIM118 (a gtsam factor)
                if gtsam.Symbol(key).index() <= kc and key not in keys:
                    keys.append(key)
        return kc, first, keys

    def merge(self, result: BatchResult, cut: tuple[int, int, list[int]] | None = None) -> None:
        """Merge a re-solve of epochs 0..result.last_epoch into the running estimate.

        A background re-solve is taken up to the last epoch it settled: with the window
        re-solve on, the windows after its submission judged the factors of its last
        ``window.length_epochs`` epochs again (and may have rejected some it solved with), so
        those epochs, like the ones added since, keep the running values, shifted by the
        correction the re-solve made at its last settled epoch. iSAM2 is then rebuilt around
        the merged values (with GNC: without the factors it rejected).

        Bounded iSAM2 (``isam2.keep_epochs``): with ``cut`` (``_cut_spec`` when the re-solve
        was submitted) and the result's marginal there, iSAM2 is rebuilt over the epochs after
        the cut only, anchored by that marginal (``factors.marginal_prior``); a result covering
        every epoch (the final re-solve) rebuilds it over the whole graph.
        """
        self.batch_results.append(result)
        if not self.cfg.batch.merge and result.last_epoch < self.num_epochs - 1:
            return  # background results are only recorded; a result covering every epoch is always used
        kb = result.last_epoch
        ks = kb  # the last epoch whose values are taken from the result
        if kb < self.num_epochs - 1 and self.cfg.window.enabled and result.weights is None:
            ks = max(0, kb - self.cfg.window.length_epochs)
        merged = gtsam.Values(result.values)
        dx = result.values.atPoint3(F.X(ks)) - self._values.atPoint3(F.X(ks))
        dbs = {
            s: result.values.atDouble(F.B(s, ks)) - self._values.atDouble(F.B(s, ks))
            for s in self._bias_systems
            if result.values.exists(F.B(s, ks)) and self._values.exists(F.B(s, ks))
        }
        for ep in self._epochs[ks + 1 :]:
            for key in self._epoch_keys(ep.k):
                sym = gtsam.Symbol(key)
                ch = chr(sym.chr())
                if ch == "x":
                    value = self._values.atPoint3(key) + dx
                elif ch in "vm":  # velocity, map correction
                    value = self._values.atPoint3(key)
                elif ch in "dhy":  # clock drift, barometer bias, heading correction
                    value = self._values.atDouble(key)
                else:
                    system = next(s for s in SYSTEMS if F.B(s, ep.k) == key)
                    value = self._values.atDouble(key) + dbs.get(system, 0.0)
                if merged.exists(key):
                    merged.update(key, value)
                else:
                    merged.insert(key, value)
        if result.weights is not None:
            self._apply_gnc_weights(result.weights, kb)
        self._values = merged
        self._merged = result
        if kb >= self.num_epochs - 1:
            self._cut = None
        elif cut is not None and result.marginal is not None:
            kc, first, keys = cut
            prior = F.marginal_prior(keys, result.values, result.marginal)
            self._cut = _Cut(kc, first, frozenset(keys), prior)
            self.isam2_cuts += 1
        elif cut is not None:
            log.debug("re-solve through epoch %d: no marginal at its cut; iSAM2 not cut", kb)
        # After GNC the inliers are settled; iSAM2's step on the graph without its outliers
        # (robust kernels kept) refines the estimate. After LM the result is kept as it is.
        self._rebuild_isam(self.cfg.isam2.factorization, keep_values=result.weights is None)
        self._merged_through = kb

    def converge(self, max_steps: int = 20, tol_m: float = 1e-3) -> int:
        """Iterate iSAM2 (forced relinearisation, no new factors) until its step is below tol_m.

        iSAM2 takes one Gauss-Newton step per update; with robust kernels the newest epochs can
        lag the optimum. Returns the number of steps taken.
        """
        for step in range(1, max_steps + 1):  # noqa: B007 (returned after the loop)
            self._isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), force_relinearize=True)
            delta = self._isam.getDelta()
            first = 0 if self._cut is None else self._cut.epoch + 1
            biggest = max(
                (float(np.max(np.abs(delta.at(F.X(e.k))))) for e in self._epochs[first:]),
                default=0.0,
            )
            if biggest < tol_m:
                break
        self._refresh_values()
        return step

    def finish(self) -> None:
        """Wait for a pending re-solve, run the final one (if configured) and merge it."""
        if self._window_pending is not None:
            self._window_collect()
        if self._window_executor is not None:
            self._window_executor.shutdown()
        if self._pending is not None:
            self._collect(wait=True)
        if self.cfg.batch.final and self.num_epochs > 0:
            if self.cfg.consistency.restore_in_final:
                self._restore_held()
            self.converge()
            isam_values = gtsam.Values(self._values)  # iSAM2's epochs, the older ones as merged
            solver = self.cfg.batch.final_solver or self.cfg.batch.solver
            self._pending = self.batch_resolve(solver)
            if solver == "gnc":
                self._final_gnc_or_lm()
            self._collect(wait=True)
            if self.batch_results:
                final = self.batch_results[-1].values
                self.isam2_vs_batch_m = np.array(
                    [
                        np.linalg.norm(isam_values.atPoint3(F.X(e.k)) - final.atPoint3(F.X(e.k)))
                        for e in self._epochs
                    ]
                )
        self._executor.shutdown()

    def collapsed_epochs(self, weights: np.ndarray) -> list[int]:
        """Epochs of at least ``2 * gnc_min_inliers`` pseudoranges to which the GNC ``weights``
        (one per factor of the graph) leave fewer than ``gnc_min_inliers`` inliers although the
        ranges agree with the robust (Cauchy) estimate the solve started from: the median of
        their absolute whitened residuals there at most ``gnc_consistent_whitened``. Ranges that
        disagree there (every satellite NLOS) are GNC's to reject."""
        b = self.cfg.batch
        out = []
        for ep in self._epochs:
            idx = [i for i in ep.pr_factor_idx if i < weights.shape[0]]
            if (
                len(idx) < 2 * b.gnc_min_inliers
                or int(np.sum(weights[idx] >= 0.5)) >= b.gnc_min_inliers
            ):
                continue
            _, whitened = self._pseudorange_residuals(ep)
            if float(np.median(np.abs(whitened))) <= b.gnc_consistent_whitened:
                out.append(ep.k)
        return out

    def _final_gnc_or_lm(self) -> None:
        """Check the pending final GNC solve for collapse (``collapsed_epochs``: TLS prefers
        bending the track and rejecting every range over a stretch to keeping them, at a lower
        cost, so no cost comparison can catch it); if it collapsed, redo the final solve by LM on
        the graph with its robust kernels (logged, counted in ``gnc_fallbacks``)."""
        try:
            result = self._pending.result()
        except RuntimeError:
            return  # _collect reports it
        if result.weights is None:
            return
        bad = self.collapsed_epochs(result.weights)
        log.info(
            "final GNC solve: %d epoch(s) of consistent ranges left with too few inliers", len(bad)
        )
        if len(bad) <= self.cfg.batch.gnc_max_collapsed_epochs:
            return
        log.warning(
            "final GNC solve left %d epoch(s) with fewer than %d inlier pseudoranges that agree "
            "with the robust estimate (first at epoch %d, %s): it collapsed; the final solve is "
            "LM with the robust kernels instead",
            len(bad),
            self.cfg.batch.gnc_min_inliers,
            bad[0],
            self._epochs[bad[0]].time,
        )
        self.gnc_fallbacks += 1
        self.recoveries.append(f"final GNC collapsed on {len(bad)} epochs: LM instead")
        self._pending = self.batch_resolve("lm")

    # ------------------------------------------------------------------ building the graph
    def _init_first(self, prs, ep, pos, clock_m, pos_cov, new_f, new_v) -> None:
        cfg = self.cfg
        sig_p = cfg.prior_position_sigma_m
        cov = np.eye(3) * sig_p**2
        if pos_cov is not None and np.all(np.isfinite(pos_cov)):
            cov = cov + np.asarray(pos_cov, float)
        new_f.add(F.prior_point3(F.X(0), pos, cov))
        new_f.add(F.prior_point3(F.V(0), np.zeros(3), np.eye(3) * cfg.prior_velocity_sigma_mps**2))
        new_f.add(F.prior_scalar(F.D(0), 0.0, cfg.prior_drift_sigma_mps))
        new_v.insert(F.X(0), pos)
        new_v.insert(F.V(0), np.zeros(3))
        new_v.insert(F.D(0), 0.0)
        for s in prs.systems:
            b0 = clock_m.get(s)
            b0 = self._clock_from_ranges(prs, s, pos) if b0 is None else b0 / SPEED_OF_LIGHT
            new_f.add(F.prior_scalar(F.B(s, 0), b0, cfg.prior_clock_sigma_m / SPEED_OF_LIGHT))
            new_v.insert(F.B(s, 0), b0)
            self._bias_systems.append(s)
        self._values.insert(new_v)

    def _predict(self, prs, ep, new_f, new_v, clock_m, odometry=None, heading=None) -> None:
        """Initial values of epoch k by constant velocity, and the process-model factors.

        The new values go into ``new_v`` (for iSAM2) and into the running values at once.
        """
        cfg = self.cfg
        prev = self._epochs[-1]
        k0, k = prev.k, ep.k
        dt = ep.t_s - prev.t_s
        x0 = self._values.atPoint3(F.X(k0))
        v0 = self._values.atPoint3(F.V(k0))
        d0 = self._values.atDouble(F.D(k0))
        x = x0 + v0 * dt if odometry is None else x0 + np.asarray(odometry[0], float)
        if odometry is not None:
            ok = cfg.odometry_kernel
            yk = self._heading_chain_step(prev, ep, heading, new_f, new_v)  # may add its factors
            self._streams[self.graph.size() + new_f.size()] = FactorStream(
                "odometry", "odometry", ep.t_s, ep.k
            )
            if yk is not None:
                new_f.add(F.step_with_heading(F.X(k0), F.X(k), yk, *odometry, heading.lever_ecef_m))
                y = new_v.atDouble(yk) if new_v.exists(yk) else self._values.atDouble(yk)
                x = x + y * np.asarray(heading.lever_ecef_m, float)  # the step as corrected so far
            else:
                cov = np.asarray(odometry[1], float)
                if heading is not None:  # a new chain starts after this step: heading as variance
                    lever = np.asarray(heading.lever_ecef_m, float)
                    cov = cov + heading.prior_sigma_rad**2 * np.outer(lever, lever)
                new_f.add(F.between_point3(F.X(k0), F.X(k), odometry[0], cov, ok.kind, ok.k))
        else:
            self._heading_chain_step(prev, ep, None, new_f, new_v)
        new_v.insert(F.X(k), x)
        new_v.insert(F.V(k), v0)
        new_v.insert(F.D(k), d0)
        jump_m = self._clock_jump(
            prs,
            x,
            {
                s: self._values.atDouble(F.B(s, k0)) + d0 * dt / SPEED_OF_LIGHT
                for s in self._bias_systems
            },
        )
        bias_psd = cfg.clock_bias_psd_m2s
        if jump_m != 0.0:
            # One oscillator: every system's bias steps together. The step is taken from the
            # data, and the clock factor of this step is loosened to well beyond it.
            ep.clock_jump = True
            bias_psd = max(abs(jump_m), 1e4) ** 2 / dt
            self.faults["clock_jumps"] = self.faults.get("clock_jumps", 0) + 1
            log.warning(
                "epoch %d (%s): receiver clock jump of %.3f ms (%.0f m); clock chain loosened, Doppler skipped",
                k,
                ep.time,
                jump_m / SPEED_OF_LIGHT * 1e3,
                jump_m,
            )
        pairs = []
        for s in self._bias_systems:
            new_v.insert(
                F.B(s, k), self._values.atDouble(F.B(s, k0)) + (d0 * dt + jump_m) / SPEED_OF_LIGHT
            )
            pairs.append((F.B(s, k0), F.B(s, k)))
        for s in prs.systems:  # a system seen for the first time starts its own clock chain
            if s not in self._bias_systems:
                b0 = clock_m.get(s)
                b0 = self._clock_from_ranges(prs, s, x) if b0 is None else b0 / SPEED_OF_LIGHT
                new_v.insert(F.B(s, k), b0)
                new_f.add(F.prior_scalar(F.B(s, k), b0, 1e4 / SPEED_OF_LIGHT))
                self._bias_systems.append(s)
                log.info("epoch %d: %s clock chain starts", k, s)
        self._values.insert(new_v)
        # The linear process models are anchored at the initial values of both epochs: any
        # point serves (the models are linear), and a small Values is cheap to hand over.
        lin = gtsam.Values(self._last_new_values)
        lin.insert(new_v)
        psd = np.full(3, cfg.accel_psd_m2s3)
        new_f.add(
            F.constant_velocity(
                k0, k, prev.t_s, ep.t_s, psd, linear=cfg.use_linear_motion, linearization=lin
            )
        )
        for f in F.clock(pairs, k0, k, dt, bias_psd, cfg.clock_drift_psd_m2s3, lin):
            new_f.add(f)

    def _heading_chain_step(
        self, prev: _Epoch, ep: _Epoch, heading: StepHeading | None, new_f, new_v
    ) -> int | None:
        """The heading correction chain (``lidar.heading_state``) at the step prev -> ep: the key
        of Y(prev) for this step's factor, or None (no heading state for it).

        A chain starts at the first step that brings a ``StepHeading`` (Y(prev) = 0 with the
        chain's prior sigma) and then goes on at every epoch, with or without odometry, as a
        random walk (Y(ep) - Y(prev) ~ N(0, walk^2 dt)). A step of another chain (a new odometry
        segment) while Y(prev) is the old chain's goes in without a state (its heading as
        variance, by the caller), and the new chain starts at ep."""
        k0, k = prev.k, ep.k
        y0 = F.Y(k0)
        active = self._heading_chain is not None and self._key_known(y0)
        use = None
        if heading is not None and active and self._heading_chain[0] == heading.chain:
            use = y0
        elif heading is not None and not self._key_known(y0):  # the chain starts at prev
            new_v.insert(y0, 0.0)
            new_f.add(F.prior_scalar(y0, 0.0, heading.prior_sigma_rad))
            self._heading_chain = (heading.chain, heading.walk_rad_per_sqrt_s)
            use, active = y0, True
        if heading is not None and use is None:  # another chain: it starts at ep
            new_v.insert(F.Y(k), 0.0)
            new_f.add(F.prior_scalar(F.Y(k), 0.0, heading.prior_sigma_rad))
            self._heading_chain = (heading.chain, heading.walk_rad_per_sqrt_s)
            self.heading_chains += 1
        elif active:  # the chain goes on
            walk = self._heading_chain[1] * np.sqrt(max(ep.t_s - prev.t_s, 1e-6))
            y = new_v.atDouble(y0) if new_v.exists(y0) else self._values.atDouble(y0)
            new_v.insert(F.Y(k), y)
            new_f.add(F.heading_walk(y0, F.Y(k), walk))
        return use

    def heading_corrections_deg(self) -> np.ndarray:
        """The heading correction [deg] (``lidar.heading_state``) at each epoch that has one, in
        the running values (after ``finish``: the smoothed ones)."""
        keys = [F.Y(ep.k) for ep in self._epochs if self._key_known(F.Y(ep.k))]
        return np.degrees([self._values.atDouble(key) for key in keys])

    def _clock_jump(self, prs: PseudorangeSet, x: np.ndarray, b_pred_s: dict[str, float]) -> float:
        """A receiver clock step [m] at this epoch (0 if none): the median pseudorange residual at
        the predicted state, when it exceeds ``clock_jump_threshold_m``. A clock step is common to
        all satellites; a position error or NLOS is not."""
        m = np.isin(prs.system, list(b_pred_s))
        if m.sum() < 2:
            return 0.0
        sat = prs.sat_pos_ecef_m[m]
        rng = (
            np.linalg.norm(sat - x, axis=1)
            + OMEGA_E * (sat[:, 0] * x[1] - sat[:, 1] * x[0]) / SPEED_OF_LIGHT
        )
        b = np.array([b_pred_s[str(sy)] for sy in prs.system[m]])
        pred = rng + SPEED_OF_LIGHT * (b - (prs.sat_clock_s[m] - prs.clock_tag_offset_s))
        jump = float(np.median(prs.pseudorange_m[m] - pred))
        return jump if abs(jump) > self.cfg.clock_jump_threshold_m else 0.0

    def _add_gnss_factors(self, prs: PseudorangeSet, ep: _Epoch, new_f, new_v) -> None:
        cfg = self.cfg
        pk, dk = cfg.pseudorange_kernel, cfg.doppler_kernel
        base = self.graph.size() + new_f.size()
        tag = prs.clock_tag_offset_s
        excluded = self._check_consistency(prs, ep, new_v)
        for i in range(len(prs)):
            s = str(prs.system[i])
            args = (
                F.X(ep.k),
                F.B(s, ep.k),
                prs.pseudorange_m[i],
                prs.sat_pos_ecef_m[i],
                prs.sat_clock_s[i] - tag,
            )
            if excluded[i]:  # enters down-weighted; the final re-solve may take it back
                scale = cfg.consistency.excluded_sigma_scale
                self._held[base + i] = F.pseudorange(*args, prs.sigma_m[i], pk.kind, pk.k)
                new_f.add(F.pseudorange(*args, prs.sigma_m[i] * scale, pk.kind, pk.k))
            else:
                new_f.add(F.pseudorange(*args, prs.sigma_m[i], pk.kind, pk.k))
        ep.pr_factor_idx = [base + i for i in range(len(prs))]
        self._robust_idx.extend(ep.pr_factor_idx)
        for i in range(len(prs)):
            self._streams[base + i] = FactorStream("pseudorange", str(prs.sat_id[i]), ep.t_s, ep.k)
        if ep.k == 0 or ep.clock_jump:  # Doppler reads the drift from the bias change
            return
        prev = self._epochs[-1]
        dt = ep.t_s - prev.t_s
        rx = new_v.atPoint3(F.X(ep.k))  # line of sight at the predicted position
        for i in range(len(prs)):
            s = str(prs.system[i])
            if not np.isfinite(prs.doppler_hz[i]) or not np.isfinite(prs.doppler_sigma_mps[i]):
                continue
            if not self._key_known(F.B(s, prev.k)):
                continue
            new_f.add(
                F.doppler(
                    F.V(ep.k),
                    F.B(s, prev.k),
                    F.B(s, ep.k),
                    prs.doppler_hz[i],
                    prs.wavelength_m[i],
                    prs.sat_pos_ecef_m[i],
                    prs.sat_vel_ecef_mps[i],
                    rx,
                    dt,
                    prs.sat_clock_drift_sps[i],
                    prs.doppler_sigma_mps[i],
                    dk.kind,
                    dk.k,
                )
            )
            self._robust_idx.append(self.graph.size() + new_f.size() - 1)
            self._streams[self._robust_idx[-1]] = FactorStream(
                "doppler", str(prs.sat_id[i]), ep.t_s, ep.k
            )

    # ------------------------------------------------------------------ the vertical
    def _add_vertical(self, ep: _Epoch, new_f, new_v, baro: tuple[float, float] | None) -> None:
        """The vertical models of epoch k (``vertical``): a car's vertical velocity near zero and
        its random walk between epochs; the barometer: its bias chain (a random-walk state from
        the first epoch with a reading on) and the height factor at an epoch with a reading."""
        k = ep.k
        cv, bc = self.car_vertical, self.barometer
        if cv is None and (bc is None or (baro is None and not self._key_known(F.H(k - 1)))):
            return
        x = np.asarray(new_v.atPoint3(F.X(k)))
        lat, lon, h = (float(v) for v in ecef_to_lla(x))
        up = enu_rotation(lat, lon)[2]
        if cv is not None:
            hs = cv.horizontal_sigma_mps
            v = np.asarray(new_v.atPoint3(F.V(k)))
            speed = float(np.linalg.norm(v - up * float(up @ v)))  # horizontal [m/s]
            sig_v = float(
                np.hypot(cv.vertical_velocity_floor_sigma_mps, cv.grade_sigma_m_per_m * speed)
            )
            new_f.add(F.vertical_velocity(F.V(k), up, sig_v, hs))
            if k > 0:
                dt = ep.t_s - self._epochs[-1].t_s
                sig = cv.vertical_velocity_walk_mps_per_sqrt_s * np.sqrt(dt)
                new_f.add(F.vertical_velocity_change(F.V(k - 1), F.V(k), up, sig, hs))
        if bc is None:
            return
        hk = F.H(k)
        if k > 0 and self._key_known(F.H(k - 1)):
            b0 = self._values.atDouble(F.H(k - 1))
            dt = ep.t_s - self._epochs[-1].t_s
            new_f.add(
                F.barometer_bias_walk(F.H(k - 1), hk, bc.bias_walk_m_per_sqrt_s * np.sqrt(dt))
            )
        else:  # the chain starts: the bias from this reading at the predicted height
            b0 = float(baro[0]) - h
            new_f.add(F.prior_scalar(hk, b0, bc.bias_prior_sigma_m))
        new_v.insert(hk, b0)
        self._values.insert(hk, b0)
        if baro is not None and np.isfinite(baro[0]):
            lin = gtsam.Values()
            lin.insert(F.X(k), x)
            lin.insert(hk, b0)
            self._streams[self.graph.size() + new_f.size()] = FactorStream(
                "barometer", "barometer", ep.t_s, ep.k
            )
            new_f.add(F.barometer_height(F.X(k), hk, up, x, h, baro[0], baro[1], lin))
            self.barometer_epochs += 1

    # ------------------------------------------------------------------ consistency
    def _predicted_cov(self, ep: _Epoch, odometry) -> np.ndarray | None:
        """3x3 ECEF covariance [m^2] of the predicted position of epoch ``ep``: the previous
        online position covariance (scaled), plus its velocity covariance times dt^2 and the
        white-acceleration growth q dt^3 / 3 (constant velocity), or plus the odometry's."""
        if self._last_cov is None:
            return None
        p_x, p_v = self._last_cov
        dt = ep.t_s - self._epochs[-1].t_s
        if odometry is not None:
            return p_x + np.asarray(odometry[1], float)
        return p_x + p_v * dt**2 + np.eye(3) * self.cfg.accel_psd_m2s3 * dt**3 / 3.0

    def _check_consistency(self, prs: PseudorangeSet, ep: _Epoch, new_v) -> np.ndarray:
        """Per pseudorange, True if the RAIM/FDE check at the predicted state excludes it (all
        False when the check is off); feeds the online sigma's variance factor."""
        cc = self.cfg.consistency
        n = len(prs)
        if not cc.enabled or n == 0:
            return np.zeros(n, bool)
        x_pred = np.asarray(new_v.atPoint3(F.X(ep.k)))
        res = check_pseudoranges(
            prs.pseudorange_m,
            prs.sat_pos_ecef_m,
            np.asarray(prs.sat_clock_s) - prs.clock_tag_offset_s,
            prs.sigma_m,
            prs.system,
            x_pred,
            ep.pred_cov if cc.use_prediction_prior else None,
            cc.false_alarm_probability,
            cc.max_exclusions,
            cc.min_redundancy,
            cc.min_standardized_residual,
        )
        self._vf.add(res.test_statistic, res.dof)
        if res.n_excluded:
            self.excluded_pseudoranges += res.n_excluded
            log.debug(
                "epoch %d: %d pseudorange(s) excluded (%s)",
                ep.k,
                res.n_excluded,
                ", ".join(map(str, np.asarray(prs.sat_id)[res.excluded])),
            )
        ep.excluded = res.excluded
        return res.excluded

    def _restore_held(self) -> None:
        """Put the excluded pseudoranges back at their own sigma (before the final re-solve)."""
        for i, f in self._held.items():
            self.graph.replace(i, f)
            self._replaced.append(i)
        self._held.clear()

    def online_sigma_enu(self, k: int | None = None) -> np.ndarray | None:
        """ENU 1-sigma [m] of epoch k's online estimate as published (scaled by
        ``online_sigma``; default: the latest; None before it is known). ``estimate()`` keeps
        NaN sigmas: the LiDAR map matching searches ``search_sigma_max_m`` then, and was tuned
        so (a finite sigma there moved the default scenario's ``full`` from 0.47 to 1.40 m)."""
        k = self.num_epochs - 1 if k is None else k
        online = self._epochs[k].online if 0 <= k < self.num_epochs else None
        return None if online is None else np.array(online.sigma_enu_m, float)

    def model_sigma_enu(self, k: int | None = None) -> np.ndarray | None:
        """ENU 1-sigma [m] of epoch k's online position from the iSAM2 covariance alone, before
        the online sigma scale (default: the latest; None if not known)."""
        k = self.num_epochs - 1 if k is None else k
        ep = self._epochs[k]
        if ep.online_cov is None or ep.online is None:
            return None
        return sigma_enu(ep.online_cov, ep.online.pos_ecef_m)

    def sigma_scale(self) -> np.ndarray:
        """Per ENU axis, the factor [-] on the iSAM2 sigmas of the online estimate: the square
        root of the larger of the consistency check's variance factor and the axis's revision
        variance factor, clipped to [min_scale, max_scale], times extra_scale (all 1 unless
        ``online_sigma.scale_by_variance_factor``)."""
        os_cfg = self.cfg.online_sigma
        if not os_cfg.scale_by_variance_factor:
            return np.ones(3)
        vf = np.full(3, self._vf.variance_factor)
        for _, tracker in self._revisions:
            vf = np.fmax(vf, tracker.variance_factors)
        scale = np.where(np.isfinite(vf), np.sqrt(np.where(np.isfinite(vf), vf, 1.0)), 1.0)
        return np.clip(scale, os_cfg.min_scale, os_cfg.max_scale) * os_cfg.extra_scale

    def _track_revision(self, k: int) -> None:
        """Feed each revision tracker with epoch k - lag: its online position against the iSAM2
        estimate now, and its covariance then against now (per ENU axis)."""
        os_cfg = self.cfg.online_sigma
        if not os_cfg.scale_by_variance_factor:
            return
        for lag, tracker in self._revisions:
            j = k - lag
            if j < 0 or j % os_cfg.revision_every_epochs:
                continue
            ep = self._epochs[j]
            if ep.online is None or ep.online_cov is None:
                continue
            key = F.X(j)
            with contextlib.suppress(RuntimeError):
                now = np.asarray(self._isam.calculateEstimatePoint3(key))
                cov_now = np.asarray(self._isam.marginalCovariance(key))
                r = _enu_rotation_at(now)
                tracker.add(
                    r @ (np.asarray(ep.online.pos_ecef_m) - now),
                    np.diag(r @ ep.online_cov @ r.T),
                    np.diag(r @ cov_now @ r.T),
                )

    # ------------------------------------------------------------------ iSAM2
    def _new_isam(self, factorization: str) -> gtsam.ISAM2:
        p = gtsam.ISAM2Params()
        p.setRelinearizeThreshold(self._relinearize_thresholds())
        p.relinearizeSkip = self.cfg.isam2.relinearize_skip
        p.enablePartialRelinearizationCheck = True  # check only the cliques the update touched
        p.setFactorization("QR" if factorization == "qr" else "CHOLESKY")
        p.setOptimizationParams(gtsam.ISAM2GaussNewtonParams(self.cfg.isam2.wildfire_threshold))
        return gtsam.ISAM2(p)

    def _relinearize_thresholds(self) -> gtsam.ISAM2ThresholdMap:
        """Per variable type: the config's threshold [m, m/s] for position, velocity and drift;
        for the clock biases, held in seconds, the same length over c (else a clock would
        never be relinearised, and the robust weights of its pseudoranges would go stale)."""
        th = self.cfg.isam2.relinearize_threshold
        m = gtsam.ISAM2ThresholdMap()
        m.insert(("x", np.full(3, th)))
        m.insert(("v", np.full(3, th)))
        m.insert(("d", np.full(1, th)))
        m.insert(("h", np.full(1, th)))  # barometer bias [m]
        m.insert(("m", np.full(3, th)))  # map correction [m]
        m.insert(("y", np.full(1, th / 100.0)))  # heading correction [rad]: th over a 100 m lever
        for s in SYSTEMS:
            m.insert((chr(gtsam.Symbol(F.B(s, 0)).chr()), np.full(1, th / SPEED_OF_LIGHT)))
        return m

    def _update_isam(
        self, new_f: gtsam.NonlinearFactorGraph, new_v: gtsam.Values, ep: _Epoch
    ) -> None:
        first = self.graph.size()
        self._epoch_start.append(first)
        for i in range(new_f.size()):
            self.graph.add(new_f.at(i))
            self._slot.append(-1)
        into = list(range(first, first + new_f.size()))
        if self._cut is not None and self._loop_idx and self._loop_idx[-1] >= first:
            # a loop closure to an epoch before the cut waits for a re-solve's cut to include
            # that epoch (the graph has it at once: the re-solves and the final one solve it)
            into = [i for i in into if self._reaches_isam(i, new_v)]
            if len(into) < new_f.size():
                self.deferred_loop_closures += new_f.size() - len(into)
                new_f = gtsam.NonlinearFactorGraph()
                for i in into:
                    new_f.add(self.graph.at(i))
        try:
            res = self._isam.update(new_f, new_v)
            for i, slot in zip(into, res.getNewFactorsIndices(), strict=True):
                self._slot[i] = int(slot)
            for _ in range(self.cfg.isam2.extra_steps):
                self._isam.update(
                    gtsam.NonlinearFactorGraph(), gtsam.Values(), force_relinearize=True
                )
            self._latest_into_values(
                ep.k
            )  # older epochs are refreshed when needed (_refresh_values)
        except RuntimeError as exc:
            msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            log.warning(
                "epoch %d (%s): iSAM2 update failed: %s; rebuilding with QR", ep.k, ep.time, msg
            )
            self.recoveries.append(f"epoch {ep.k}: {msg}")
            try:
                self._rebuild_isam("qr")
            except RuntimeError as exc2:
                log.warning(
                    "epoch %d: QR rebuild failed too (%s); adding loose priors on epoch %d",
                    ep.k,
                    exc2,
                    ep.k,
                )
                self._add_loose_priors(ep.k)
                self._rebuild_isam("qr")

    def _isam_keys(self) -> list[int]:
        """The keys iSAM2 holds after a cut: the cut's and those of the epochs after it."""
        keys = set(self._cut.keys)
        for ep in self._epochs[self._cut.epoch + 1 :]:
            keys.update(self._epoch_keys(ep.k))
        return sorted(keys)

    def _reaches_isam(self, i: int, new_v: gtsam.Values) -> bool:
        """Every key of graph factor i is in iSAM2 or among the new values."""
        return all(
            self._isam.valueExists(key) or new_v.exists(key)
            for key in self.graph.at(i).keys()  # noqa: SIM118 (a gtsam factor)
        )

    def _refresh_values(self) -> None:
        """Bring the running values of iSAM2's keys up to its estimate (O(iSAM2's size): not per
        epoch); the epochs before a cut keep their merged values."""
        self._values.update(self._isam.calculateEstimate())

    def _latest_into_values(self, k: int) -> gtsam.Values:
        """Refresh the values of the newest epoch (cheap) instead of the whole estimate."""
        vals = self._values
        for key in self._epoch_keys(k):
            if not self._isam.valueExists(key):
                continue
            new = (
                self._isam.calculateEstimatePoint3(key)
                if F.is_point3(key)
                else self._isam.calculateEstimateDouble(key)
            )
            vals.update(key, new)
        return vals

    def _rebuild_isam(self, factorization: str, keep_values: bool = False) -> None:
        """A fresh iSAM2 over the active graph, linearised at the running values.

        ``keep_values``: keep those values as the estimate (a merged re-solve) instead of
        taking iSAM2's first step from them.
        """
        self._isam = self._new_isam(factorization)
        if self._cut is None:
            self._isam.update(self._active_graph(), self._values)
            self._slot = [-1] * self.graph.size()  # the active graph's factors, in order
            slot = 0
            for i in range(self.graph.size()):
                if i not in self._rejected:
                    self._slot[i] = slot
                    slot += 1
        else:
            self._rebuild_after_cut(self._cut)
        if not keep_values:
            self._refresh_values()

    def _rebuild_after_cut(self, cut: _Cut) -> None:
        """The fresh iSAM2 of ``_rebuild_isam`` over the cut's prior and the active factors
        after it (a loop closure to an epoch before the cut that the cut's keys do not include
        waits, ``_update_isam``); at the running values of their keys."""
        g = gtsam.NonlinearFactorGraph()
        g.add(cut.prior)
        self._slot = [-1] * self.graph.size()
        loops = set(self._loop_idx[bisect.bisect_left(self._loop_idx, cut.first_factor) :])
        for i in range(cut.first_factor, self.graph.size()):
            if i in self._rejected:
                continue
            f = self.graph.at(i)
            if i in loops and not all(
                key in cut.keys or gtsam.Symbol(key).index() > cut.epoch
                for key in f.keys()  # noqa: SIM118 (a gtsam factor)
            ):
                continue
            self._slot[i] = g.size()
            g.add(f)
        values = gtsam.Values()
        for key in self._isam_keys():
            values.insert(
                key,
                self._values.atPoint3(key) if F.is_point3(key) else self._values.atDouble(key),
            )
        self._isam.update(g, values)

    def _active_graph(self) -> gtsam.NonlinearFactorGraph:
        if not self._rejected:
            return self.graph
        g = gtsam.NonlinearFactorGraph()
        for i in range(self.graph.size()):
            if i not in self._rejected:
                g.add(self.graph.at(i))
        return g

    def _add_loose_priors(self, k: int) -> None:
        """Loose priors on epoch k's keys, into the graph (``_rebuild_isam`` follows)."""
        x = self._values.atPoint3(F.X(k))
        self.graph.add(F.prior_point3(F.X(k), x, np.eye(3) * 1e6))
        self.graph.add(F.prior_point3(F.V(k), self._values.atPoint3(F.V(k)), np.eye(3) * 1e4))
        for s in self._bias_systems:
            if self._values.exists(F.B(s, k)):
                self.graph.add(
                    F.prior_scalar(
                        F.B(s, k), self._values.atDouble(F.B(s, k)), 1e5 / SPEED_OF_LIGHT
                    )
                )
        log.warning(
            "loose priors added on %s", ", ".join(F.describe(key) for key in self._epoch_keys(k))
        )
        self.recoveries.append(f"epoch {k}: loose priors")

    # ------------------------------------------------------------------ batch
    def _maybe_batch(self, k: int) -> None:
        """Merge a finished re-solve, and submit a new one every N epochs.

        With ``merge_lag_epochs`` set, a re-solve is merged exactly that many epochs after it
        was submitted (waiting for it if needed), so a replay does not depend on thread timing.
        """
        lag = self.cfg.batch.merge_lag_epochs
        if self._pending is not None and lag is not None:
            if k >= self._pending_epoch + lag:
                if not self._pending.done():  # the solve outlasted its lag: the loop waits
                    t0 = time.perf_counter()
                    wait([self._pending])
                    self.resolve_wait_s += time.perf_counter() - t0
                self._collect(wait=True)
        else:
            self._collect(wait=False)
        n = self.cfg.batch.every_n_epochs
        if n > 0 and k + 1 >= n // 2:  # from halfway to the first periodic re-solve on
            self._syncing = True
            self._executor.sync(self.graph, self._values, self._replaced)
            self._replaced = []
        if n > 0 and self._pending is None and (k + 1) % n == 0:
            self._pending = self.batch_resolve(cut=True)
            self._pending_epoch = k

    def _collect(self, wait: bool) -> None:
        if self._pending is None or (not wait and not self._pending.done()):
            return
        fut, self._pending = self._pending, None
        cut, self._pending_cut = self._pending_cut, None
        try:
            result = fut.result()
        except RuntimeError as exc:
            log.warning("background re-solve failed: %s; keeping the iSAM2 estimate", exc)
            self.recoveries.append(f"batch: {exc}")
            return
        self.merge(result, cut)

    def _apply_gnc_weights(self, weights: np.ndarray, last_epoch: int) -> None:
        self._rejected = {i for i in self._robust_idx if i < weights.shape[0] and weights[i] < 0.5}
        for ep in self._epochs[: last_epoch + 1]:
            ep.weights = np.array(
                [weights[i] if i < weights.shape[0] else 1.0 for i in ep.pr_factor_idx]
            )

    def _pseudorange_residuals(
        self, ep: _Epoch, values: gtsam.Values | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Measured minus predicted pseudorange [m] and the same over its sigma, at ``values``
        (default: the running values)."""
        values = self._values if values is None else values
        resid, whitened = [], []
        for i in ep.pr_factor_idx:
            f = self.graph.at(i)
            r = -float(
                np.asarray(f.unwhitenedError(values))[0]
            )  # the factor gives predicted - measured
            model = f.noiseModel()
            if isinstance(model, gtsam.noiseModel.Robust):
                model = model.noise()
            resid.append(r)
            whitened.append(r / float(model.sigmas()[0]))
        return np.asarray(resid), np.asarray(whitened)

    # ------------------------------------------------------------------ the window re-solve
    def _window_step(self, k: int) -> None:
        """Merge a window re-solve that is due, and start the next (``window``; with
        ``merge_lag_epochs: 0`` it runs here, so epoch k's own pseudoranges are judged before
        k is published)."""
        wc = self.cfg.window
        if not wc.enabled:
            return
        if self._window_pending is not None and k >= self._window_epoch + wc.merge_lag_epochs:
            self._window_collect()
        first = self._epoch_start[max(0, k - wc.length_epochs + 1)]
        for i in [i for i in self._judged if i < first]:  # out of every later window
            del self._judged[i]
        if self._window_pending is None and k >= 1 and k % wc.every_n_epochs == 0:
            if self._window_clean and self._newest_consistent(k):
                # the last window kept every factor and epoch k's fit at iSAM2's estimate: GNC
                # would keep them all again (most epochs under open sky)
                self.window_stats["skipped"] += 1
                return
            wj = self._window_job(k)
            self._window_pending = (self._window_executor.submit(wj.job), wj)
            self._window_epoch = k
            if wc.merge_lag_epochs == 0:
                self._window_collect()

    def _newest_consistent(self, k: int) -> bool:
        """Every factor of epoch k the window judges is within GNC's inlier threshold at the
        running values (whitened at its own sigma)."""
        judged = set(self.cfg.window.judged)
        first = self._epoch_start[k]
        for i in self._robust_idx[bisect.bisect_left(self._robust_idx, first) :]:
            stream = self._streams.get(i)
            if stream is None or stream.kind not in judged:
                continue
            e = np.asarray(self._judged_factor(i).whitenedError(self._values), float)
            if float(e @ e) > self._window_threshold:
                return False
        return True

    def _isam_value(self, key: int) -> float | np.ndarray:
        if F.is_point3(key):
            return np.asarray(self._isam.calculateEstimatePoint3(key))
        return self._isam.calculateEstimateDouble(key)

    def _window_job(self, k: int) -> WindowJob:
        """GNC over the factors added at epochs k0..k (k0 = k - length + 1), anchored at epoch
        k0 - 1 by iSAM2's marginal of each of its keys. (Anchoring the velocity, clocks and
        drift only loosely, and the position by its online covariance, saves 6 marginals per
        solve but moved TST gnss_fgo's online 2D RMSE from 4.41 to 4.69 m.)"""
        wc = self.cfg.window
        k0 = max(0, k - wc.length_epochs + 1)
        keys = {
            key
            for j in range(max(0, k0 - 1), k + 1)
            for key in self._epoch_keys(j)
            if self._isam.valueExists(key)
        }
        anchor = []
        if k0 > 0:
            anchor_keys = self._epoch_keys(k0 - 1)
            i = bisect.bisect_left(self._map_epochs, k0 - 1)
            if i > 0 and (i == len(self._map_epochs) or self._map_epochs[i] != k0 - 1):
                # the map correction the window's first match steps from (an older epoch's)
                anchor_keys.append(F.M(self._map_epochs[i - 1]))
                keys.add(anchor_keys[-1])
            for key in anchor_keys:
                if key in keys:
                    cov = np.atleast_2d(np.asarray(self._isam.marginalCovariance(key)))
                    anchor.append((key, self._isam_value(key), cov))
        first = self._epoch_start[k0]
        judged = set(wc.judged)
        robust = {
            i
            for i in self._robust_idx[bisect.bisect_left(self._robust_idx, first) :]
            if i in self._streams and self._streams[i].kind in judged
        }
        factors = (
            (i, self._judged_factor(i), True) if i in robust else (i, self.graph.at(i), False)
            for i in range(first, self.graph.size())
        )
        return window_job(
            factors,
            keys,
            self._isam_value,
            anchor,
            k,
            k0,
            wc.gnc_inlier_probability,
            wc.max_iterations,
            wc.gnc_step,
        )

    def _judged_factor(self, i: int) -> gtsam.NonlinearFactor:
        """Robust factor i as a window's GNC judges it: at its own sigma (a pseudorange held
        down-weighted by the consistency check: its held version), without its M-estimator.
        Cached while it is in the window (each factor is judged ``length_epochs`` times)."""
        f = self._judged.get(i)
        if f is None:
            f = self._held[i] if i in self._held else self.graph.at(i)
            if isinstance(f.noiseModel(), gtsam.noiseModel.Robust):
                f = f.cloneWithNewNoiseModel(f.noiseModel().noise())
            self._judged[i] = f
        return f

    def _window_collect(self) -> None:
        """Apply the pending window re-solve's verdict to iSAM2, unless it collapsed."""
        fut, wj = self._window_pending
        self._window_pending = None
        self._window_clean = False
        try:
            result = fut.result()
            v = verdict(wj, result)
        except (RuntimeError, ValueError) as exc:
            self.window_stats["failed"] += 1
            log.debug("window re-solve through epoch %d failed: %s", wj.job.last_epoch, exc)
            return
        self.window_stats["solves"] += 1
        self.window_times_s.append(result.runtime_s)
        eps = self._epochs[wj.first_epoch : wj.job.last_epoch + 1]
        b = self.cfg.batch
        bad = [
            eps[p].k
            for p in collapsed([ep.pr_factor_idx for ep in eps], v, b.gnc_min_inliers)
            if np.median(np.abs(self._pseudorange_residuals(eps[p], wj.job.initial)[1]))
            <= b.gnc_consistent_whitened
        ]
        if bad:  # consistent ranges all rejected: GNC bent the track instead; keep iSAM2's
            self.window_stats["collapsed"] += 1
            log.debug("window re-solve through epoch %d collapsed at epoch(s) %s", eps[-1].k, bad)
            return
        self._apply_window(v)
        self._window_clean = not v.rejected
        for ep in eps:
            ep.weights = np.array([v.weights.get(i, 1.0) for i in ep.pr_factor_idx])

    def _apply_window(self, v: WindowVerdict) -> None:
        """Take the factors the window rejected out of iSAM2 and put back those it accepted
        (a rejected one, or one entered down-weighted by the consistency check: at its own
        sigma). One iSAM2 update; the graph keeps every factor for the final solve."""
        remove: list[int] = []
        add = gtsam.NonlinearFactorGraph()
        add_idx: list[int] = []
        newly = v.rejected - self._rejected
        self.window_stats["rejected"] += len(newly)
        self.window_stats["restored"] += len(v.accepted & self._rejected)
        for i in sorted(newly):
            self._rejected.add(i)
            if self._slot[i] >= 0:
                remove.append(self._slot[i])
                self._slot[i] = -1
        for i in sorted(v.accepted):
            held = self._held.pop(i, None)
            if held is not None:
                self.graph.replace(i, held)
                self._replaced.append(i)
                if self._slot[i] >= 0:
                    remove.append(self._slot[i])
                    self._slot[i] = -1
            if held is not None or i in self._rejected:
                self._rejected.discard(i)
                add.add(self.graph.at(i))
                add_idx.append(i)
        if not remove and not add_idx:
            return
        try:
            res = self._isam.update(add, gtsam.Values(), removeFactorIndices=remove)
            for i, slot in zip(add_idx, res.getNewFactorsIndices(), strict=True):
                self._slot[i] = int(slot)
        except RuntimeError as exc:
            msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            log.warning("window re-solve: iSAM2 update failed (%s); rebuilding with QR", msg)
            self.recoveries.append(f"window: {msg}")
            self._rebuild_isam("qr")
        self._latest_into_values(self.num_epochs - 1)

    # ------------------------------------------------------------------ helpers
    def _epoch_keys(self, k: int) -> list[int]:
        keys = [F.X(k), F.V(k), F.D(k)]
        keys += [F.B(s, k) for s in self._bias_systems if self._key_known(F.B(s, k))]
        if self._key_known(F.H(k)):
            keys.append(F.H(k))
        if self._key_known(F.M(k)):
            keys.append(F.M(k))
        if self._key_known(F.Y(k)):
            keys.append(F.Y(k))
        return keys

    def _key_known(self, key: int) -> bool:
        return self._values.exists(key)

    @staticmethod
    def _clock_from_ranges(prs: PseudorangeSet, system: str, pos: np.ndarray) -> float:
        """Receiver clock [s] of one system from its pseudoranges at a known position."""
        m = prs.system == system
        sat = prs.sat_pos_ecef_m[m]
        rng = (
            np.linalg.norm(sat - pos, axis=1)
            + OMEGA_E * (sat[:, 0] * pos[1] - sat[:, 1] * pos[0]) / SPEED_OF_LIGHT
        )
        return float(
            np.median((prs.pseudorange_m[m] - rng) / SPEED_OF_LIGHT + prs.sat_clock_s[m])
            - prs.clock_tag_offset_s
        )

    def _current_estimate(self, k: int, prs: PseudorangeSet) -> Estimate:
        """Epoch k's online estimate: iSAM2's position with its covariance scaled
        (``sigma_scale``) plus the lasting range errors' (``_satellite_bias_cov``)."""
        est = self._estimate_from(self._values, k)
        self._track_revision(k)
        scale = self.sigma_scale()
        with contextlib.suppress(RuntimeError):
            cov0 = self.covariance(k)
            self._epochs[k].online_cov = cov0
            cov = _scaled_along_enu(cov0, est.pos_ecef_m, scale)
            est.sigma_enu_m = sigma_enu(cov, est.pos_ecef_m)
            est.cov_enu_m2 = covariance_enu(cov, est.pos_ecef_m)
            if self.cfg.consistency.enabled:
                cov_v = (
                    np.asarray(self._isam.marginalCovariance(F.V(k))) * float(np.max(scale)) ** 2
                )
                self._last_cov = (cov, cov_v)
            ep = self._epochs[k]
            ep.bias_cov = self._satellite_bias_cov(prs, ep, cov0)
            if ep.bias_cov is not None:
                cov = cov + ep.bias_cov
                est.sigma_enu_m = sigma_enu(cov, est.pos_ecef_m)
                est.cov_enu_m2 = covariance_enu(cov, est.pos_ecef_m)
        est.n_sats = len(prs)
        return est

    def _satellite_bias_cov(
        self, prs: PseudorangeSet, ep: _Epoch, graph_cov: np.ndarray
    ) -> np.ndarray | None:
        """The position covariance [m^2, ECEF] of the pseudorange errors that stay with a
        satellite (``online_sigma.satellite_bias_scales_epochs``): each satellite's lasting residual
        at the online estimate (``SatelliteBiasTracker``) through the epoch's robustly weighted
        least squares (``lasting_error_terms``; the ranges the solution used: not rejected by
        the window, not excluded by the consistency check, with their kernel's weight),
        averaged over the epochs the estimate spans (``LastingErrorAverager``: per axis the
        single-epoch variance over iSAM2's). On the up axis only with ``satellite_bias_axes``
        "up". ``graph_cov``: iSAM2's 3x3 ECEF covariance of the epoch [m^2]. None when off or
        not yet known."""
        if self._sat_bias is None or len(prs) == 0:
            return None
        k = ep.k
        x = np.asarray(self._values.atPoint3(F.X(k)))
        resid, _ = prefit_residuals_m(
            prs.pseudorange_m,
            prs.sat_pos_ecef_m,
            np.asarray(prs.sat_clock_s) - prs.clock_tag_offset_s,
            x,
        )
        clock = np.array(
            [
                self._values.atDouble(F.B(str(s), k)) * SPEED_OF_LIGHT
                if self._values.exists(F.B(str(s), k))
                else np.nan
                for s in prs.system
            ]
        )
        whitened = (resid - clock) / prs.sigma_m
        used = np.array([i not in self._rejected for i in ep.pr_factor_idx], bool)
        if ep.excluded is not None:
            used &= ~np.asarray(ep.excluded, bool)
        used &= np.isfinite(whitened)
        lasting = self._sat_bias.add(prs.sat_id, whitened, used)
        pk = self.cfg.pseudorange_kernel
        weight = np.where(used, F.robust_weight(pk.kind, pk.k, np.where(used, whitened, 0.0)), 0.0)
        terms = lasting_error_terms(prs.sat_pos_ecef_m, x, prs.sigma_m, weight, prs.system, lasting)
        if terms is None:
            return None
        sens, c2, single = terms
        r = _enu_rotation_at(x)
        graph_var = np.diag(r @ np.asarray(graph_cov) @ r.T)
        spans = np.diag(r @ single @ r.T) / np.maximum(graph_var, 1e-12)
        cov = self._lasting.add(prs.sat_id, r @ sens, c2, spans)
        if self.cfg.online_sigma.satellite_bias_axes == "up":
            cov = np.diag([0.0, 0.0, cov[2, 2]])
        return r.T @ cov @ r

    def lagged_estimate(self, k: int) -> Estimate:
        """Epoch k as iSAM2 knows it now (position, velocity, sigma; no full re-estimate: a
        fixed-lag output reads one epoch per call, see ``lagged``). Its iSAM2 covariance is
        scaled by the online sigma's current per-axis factor (``sigma_scale``): the same white
        GNSS model underestimates a lagged epoch's error as it does the online one's."""
        ep = self._epochs[k]
        if not self._isam.valueExists(F.X(k)):
            return self._estimate_from(self._values, k)
        pos = np.asarray(self._isam.calculateEstimatePoint3(F.X(k)))
        vel = np.asarray(self._isam.calculateEstimatePoint3(F.V(k)))
        est = Estimate(ep.time, pos, vel, n_sats=len(ep.sat_id))
        with contextlib.suppress(RuntimeError):
            cov = _scaled_along_enu(self.covariance(k), pos, self.sigma_scale())
            if ep.bias_cov is not None:  # a satellite's lasting error stays with the epoch too
                cov = cov + ep.bias_cov
            est.sigma_enu_m = sigma_enu(cov, pos)
            est.cov_enu_m2 = covariance_enu(cov, pos)
        return est

    def _estimate_from(self, values: gtsam.Values, k: int) -> Estimate:
        ep = self._epochs[k]
        clocks = {
            s: values.atDouble(F.B(s, k)) * SPEED_OF_LIGHT
            for s in self._bias_systems
            if values.exists(F.B(s, k))
        }
        return Estimate(
            ep.time,
            np.asarray(values.atPoint3(F.X(k))),
            np.asarray(values.atPoint3(F.V(k))),
            clock_bias_m=clocks,
            n_sats=len(ep.sat_id),
        )


def _scaled_along_enu(
    cov_ecef: np.ndarray, pos_ecef_m: np.ndarray, scale: np.ndarray
) -> np.ndarray:
    """A 3x3 ECEF covariance [m^2] with its ENU sigmas at ``pos_ecef_m`` scaled by ``scale`` (3,)
    [-]: S R P R' S in ENU, back to ECEF (correlations kept)."""
    r = _enu_rotation_at(pos_ecef_m)
    return r.T @ (scale[:, None] * (r @ cov_ecef @ r.T) * scale[None, :]) @ r


def _enu_rotation_at(pos_ecef_m: np.ndarray) -> np.ndarray:
    """3x3 rotation ECEF -> local ENU at an ECEF position [m]."""
    lat, lon, _ = ecef_to_lla(np.asarray(pos_ecef_m, float))
    return enu_rotation(float(lat), float(lon))


__all__ = ["FactorGraphEstimator", "solve"]

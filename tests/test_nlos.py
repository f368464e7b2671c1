"""The building map's GNSS use: LOS/NLOS classes, exclusion, de-weighting, coverage, and the
case robust kernels cannot handle (most satellites of an epoch NLOS)."""

from __future__ import annotations

import numpy as np
import pytest
from shapely.geometry import Polygon

from urbannav_gtsam.datasets.synthetic import make_open_sky_scenario
from urbannav_gtsam.estimator import FactorGraphEstimator, FgoConfig
from urbannav_gtsam.geodesy import LocalFrame, ecef_to_lla, lla_to_ecef
from urbannav_gtsam.gnss.config import GnssConfig
from urbannav_gtsam.gnss.frontend import GnssFrontEnd
from urbannav_gtsam.gnss.nlos import EDGE, LOS, NLOS, UNKNOWN, NlosConfig, NlosStage
from urbannav_gtsam.gnss.wls import first_fix
from urbannav_gtsam.maps import Building, BuildingMap
from urbannav_gtsam.pipeline import _clock_without_tag
from urbannav_gtsam.records import GpsTime, PseudorangeSet

ORIGIN = lla_to_ecef(np.radians(22.30), np.radians(114.18), 10.0)
FRAME = LocalFrame(ORIGIN)
RX_ENU = np.array([0.0, 0.0, 1.5])


def _rect(e0: float, e1: float, n0: float, n1: float) -> Polygon:
    enu = np.array([[e0, n0, 0.0], [e1, n0, 0.0], [e1, n1, 0.0], [e0, n1, 0.0]])
    lla = ecef_to_lla(FRAME.to_ecef(enu))
    return Polygon(np.column_stack([np.degrees(lla[:, 1]), np.degrees(lla[:, 0])]))


@pytest.fixture(scope="module")
def street() -> BuildingMap:
    """Two 20 m blocks either side of a north-south street 20 m wide."""
    return BuildingMap(
        [
            Building(_rect(-30, -10, -50, 50), 20.0, True),
            Building(_rect(10, 30, -50, 50), 20.0, True),
        ],
        ORIGIN,
    )


def _prs(az_el_deg: list[tuple[float, float]], rx_enu: np.ndarray = RX_ENU) -> PseudorangeSet:
    n = len(az_el_deg)
    a, e = np.radians(np.array(az_el_deg)).T
    dirs = np.column_stack([np.cos(e) * np.sin(a), np.cos(e) * np.cos(a), np.sin(e)])
    sats = FRAME.to_ecef(rx_enu + 2.2e7 * dirs)
    return PseudorangeSet(
        GpsTime(2051, 100.0),
        np.array(["G"] * n),
        np.array([f"G{i:02d}" for i in range(n)]),
        np.full(n, 2.2e7),
        np.full(n, 3.0),
        sats,
        np.zeros((n, 3)),
        np.zeros(n),
        np.zeros(n),
        np.full(n, np.nan),
        np.full(n, 0.19),
        np.full(n, 0.5),
        e,
        np.full(n, 40.0),
    )


SKY = [
    (0, 88),
    (0, 30),
    (180, 30),
    (90, 10),
    (270, 12),
    (45, 60),
    (225, 70),
]  # two low ones face the walls


def test_classes_and_exclusion(street: BuildingMap) -> None:
    stage = NlosStage(NlosConfig(enabled=True, sample_sigma=0.0), street)
    prs = _prs(SKY)
    out, lab = stage.apply(prs, FRAME.to_ecef(RX_ENU), None)
    assert list(lab.visibility) == [LOS, LOS, LOS, NLOS, NLOS, LOS, LOS]
    assert list(lab.action[[3, 4]]) == ["excluded", "excluded"]
    assert len(out) == 5 and "G03" not in out.sat_id and "G04" not in out.sat_id
    # LOS in a street is de-weighted for multipath (the sky is partly masked)
    assert 0 < lab.sky_blocked_fraction < 1 and np.all(out.sigma_m > 3.0)


def test_deweight_policy_and_geometry_floor(street: BuildingMap) -> None:
    rx = FRAME.to_ecef(RX_ENU)
    out, lab = NlosStage(
        NlosConfig(enabled=True, policy="deweight", sample_sigma=0.0, multipath_gain=0.0), street
    ).apply(_prs(SKY), rx, None)
    assert (
        len(out) == 7
        and np.allclose(out.sigma_m[[3, 4]], 15.0)
        and np.allclose(out.sigma_m[[0, 1, 2, 5, 6]], 3.0)
    )
    # exclusion that would leave fewer than min_satellites de-weights instead
    out, lab = NlosStage(
        NlosConfig(enabled=True, sample_sigma=0.0, min_satellites=6), street
    ).apply(_prs(SKY), rx, None)
    assert len(out) == 7 and list(lab.action[[3, 4]]) == ["deweighted", "deweighted"]


def test_edge_within_uncertainty(street: BuildingMap) -> None:
    """A ray grazing the roof edge is blocked from some sample points only: EDGE, de-weighted."""
    el = np.degrees(
        np.arctan2(20.0 - 1.5, 10.0)
    )  # exactly at the east roof edge from the street centre
    stage = NlosStage(NlosConfig(enabled=True, sample_sigma=1.0, multipath_gain=0.0), street)
    out, lab = stage.apply(
        _prs([(90, el), (0, 88), (0, 30), (180, 30), (45, 60)]),
        FRAME.to_ecef(RX_ENU),
        np.array([3.0, 3.0, 5.0]),
    )
    assert lab.visibility[0] == EDGE and 0 < lab.blocked_share[0] < 1
    assert out.sigma_m[0] > 3.0 and lab.action[0] == "deweighted"


def test_outside_coverage_untouched(street: BuildingMap) -> None:
    far = np.array([600.0, 0.0, 1.5])
    prs = _prs(SKY, far)
    out, lab = NlosStage(NlosConfig(enabled=True), street).apply(prs, FRAME.to_ecef(far), None)
    assert np.all(lab.visibility == UNKNOWN) and out is prs


def test_min_nlos_share_leaves_minorities_to_kernels(street: BuildingMap) -> None:
    prs = _prs(SKY)
    out, lab = NlosStage(
        NlosConfig(enabled=True, sample_sigma=0.0, min_nlos_share=0.5), street
    ).apply(prs, FRAME.to_ecef(RX_ENU), None)
    assert out is prs and np.sum(lab.visibility == NLOS) == 2


class _LowSkyMap:
    """A stand-in map that blocks everything below ``mask_deg`` elevation (a deep canyon)."""

    def __init__(self, origin: np.ndarray, mask_deg: float) -> None:
        self.frame = LocalFrame(origin)
        self.mask = np.radians(mask_deg)

    def covers(self, rx_enu, radius_m):
        return True

    def los_blocked(self, pts, dirs):
        el = np.arcsin(np.clip(dirs[:, 2], -1, 1))
        return np.repeat((el < self.mask)[None, :], len(pts), axis=0)

    def blocked_sky_fraction(self, rx_enu):
        return 0.0


def test_majority_nlos_epochs_need_the_map() -> None:
    """A canyon stretch where 60% of the satellites (the low ones) are NLOS, each with its own
    steady excess path of 40..120 m: robust kernels alone are pulled off by metres, the map's
    exclusion keeps the 3D error at the open-sky level."""
    sc = make_open_sky_scenario(n_epochs=80, seed=3)
    fe = GnssFrontEnd(GnssConfig(iono="none", tropo="none"), None)
    el0 = fe.measurements(sc.epochs[0], sc.truth.pos_ecef_m[0]).elevation_rad
    mask_deg = float(np.degrees(np.quantile(el0, 0.6)))
    rng = np.random.default_rng(0)
    excess = {}  # per satellite, a steady reflected-path excess [m]
    epochs = []
    for k, ep in enumerate(sc.epochs):
        ep = ep.select(np.ones(len(ep), bool))
        if 10 <= k < 70:
            prs = fe.measurements(ep, sc.truth.pos_ecef_m[k])
            low = np.isin(ep.sat_id, prs.sat_id[prs.elevation_rad < np.radians(mask_deg)])
            for sid in ep.sat_id[low]:
                excess.setdefault(str(sid), rng.uniform(40, 120))
            ep.pseudorange_m = ep.pseudorange_m + np.array(
                [excess[str(s)] if m else 0.0 for s, m in zip(ep.sat_id, low)]
            )
        epochs.append(ep)
    stage = NlosStage(
        NlosConfig(enabled=True, sample_sigma=0.0, multipath_gain=0.0),
        _LowSkyMap(sc.origin_ecef_m, mask_deg),
    )

    def run(use_map: bool) -> np.ndarray:
        cfg = FgoConfig()
        cfg.batch.executor, cfg.batch.every_n_epochs = "inline", 0
        est = FactorGraphEstimator(cfg)
        fix = first_fix(epochs[0], fe)
        for k, ep in enumerate(epochs):
            rx = fix.pos_ecef_m if k == 0 else est.estimate().pos_ecef_m
            prs = fe.measurements(ep, rx)
            if use_map:
                prs, _ = stage.apply(prs, rx, None)
            est.add_epoch(
                prs,
                fix.pos_ecef_m,
                _clock_without_tag(fix.clock_bias_m, prs.clock_tag_offset_s),
                fix.covariance,
            )
        est.finish()
        traj = est.smoothed_trajectory(with_sigma=False)
        return np.array(
            [np.linalg.norm(t.pos_ecef_m - sc.truth.pos_ecef_m[k]) for k, t in enumerate(traj)]
        )

    without, with_map = run(False)[10:70], run(True)[10:70]
    assert np.median(without) > 10.0, np.median(without)  # about 34 m measured
    assert np.median(with_map) < 1.5 and np.max(with_map) < 3.0, (
        with_map
    )  # 0.7 m / 2.2 m (fewer satellites: weaker geometry)


def test_replay_with_map_writes_labels(tmp_path, box_building_file) -> None:
    """The pipeline with a building file: labels in satellites.csv and counts in metrics.json."""
    from urbannav_gtsam.config import load_config
    from urbannav_gtsam.datasets.synthetic import SyntheticDataset
    from urbannav_gtsam.pipeline import Replay
    from urbannav_gtsam.results import write_outputs

    ds = SyntheticDataset(n_epochs=20)
    path = box_building_file(ds.origin_ecef_m, 60, 90, -40, 40)
    cfg = load_config("gnss_fgo_nlos")
    cfg.nlos.buildings, cfg.nlos.smoothed_passes = str(path), 0
    cfg.fgo.batch.executor = "inline"
    res = Replay(ds, cfg).run()
    m = write_outputs(res, ds, cfg, tmp_path / "out")
    assert m["availability"] == 1.0 and m["rmse_2d_m"] < 2.0
    sats = m["stats"]["satellites"]
    assert sats["LOS"] > 0 and sats["NLOS"] + sats["EDGE"] > 0
    rows = (tmp_path / "out" / "satellites.csv").read_text().splitlines()
    assert rows[0].endswith("visibility,action") and any(",excluded" in r for r in rows[1:])


def test_map_enabled_without_buildings_is_a_clear_error() -> None:
    from urbannav_gtsam.config import load_config
    from urbannav_gtsam.datasets.base import DatasetError
    from urbannav_gtsam.datasets.synthetic import SyntheticDataset
    from urbannav_gtsam.pipeline import Replay

    with pytest.raises(DatasetError, match="no building map"):
        Replay(SyntheticDataset(n_epochs=5), load_config("gnss_fgo_nlos"))


def test_tst_nlos_satellites_are_weaker(shared_data) -> None:
    """At the TST truth positions, satellites the real building model calls NLOS are clearly
    weaker than those it calls LOS (a check of the model and its height datum)."""
    from urbannav_gtsam.datasets import open_dataset
    from urbannav_gtsam.datasets.truth import truth_at

    ds = open_dataset(shared_data / "urbannav_hk_tst_20190428")
    bmap = BuildingMap.from_file(
        ds.buildings, ds.origin_ecef_m, height_offset_m=-3.0, use_cache=False
    )
    stage = NlosStage(NlosConfig(enabled=True, sample_sigma=0.0), bmap)
    fe = GnssFrontEnd(GnssConfig(), ds.iono_params)
    cn0 = {LOS: [], NLOS: []}
    epochs = ds.gnss_epochs[::5]
    for ep, pos in zip(epochs, truth_at(ds.truth, [e.time for e in epochs])):
        prs = fe.measurements(ep, pos) if np.all(np.isfinite(pos)) else None
        if prs is None:
            continue
        lab = stage.classify(prs, pos, None)
        for c in cn0:
            cn0[c] += prs.cn0_dbhz[lab.visibility == c].tolist()
    assert len(cn0[LOS]) > 200 and len(cn0[NLOS]) > 200
    assert np.mean(cn0[LOS]) - np.mean(cn0[NLOS]) > 5.0  # about 34 vs 26 dB-Hz measured

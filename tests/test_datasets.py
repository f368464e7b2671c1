"""Dataset layer: truth readers, layout detection, synthetic scenario, UrbanNav adapter."""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np
import pytest

from urbannav_gtsam.datasets import (
    DatasetError,
    SyntheticDataset,
    TruthError,
    clip_epochs_to_truth,
    detect_layout,
    make_open_sky_scenario,
    open_dataset,
    read_truth,
    truth_at,
)
from urbannav_gtsam.datasets.synthetic import OMEGA_E, pseudorange_model, sagnac_m
from urbannav_gtsam.geodesy import LocalFrame, ecef_to_lla
from urbannav_gtsam.records import SPEED_OF_LIGHT, GpsTime

TST = "urbannav_hk_tst_20190428"
LLH_ROWS = "2051,46701,22.30115538,114.17900033,6.59589290\n2051,46702,22.30115530,114.17900034,6.58528151\n"


# ----------------------------------------------------------------------------- truth readers


def test_real_truth_csv(shared_data: Path) -> None:
    path = shared_data / TST / "groundtruth" / "span_cpt_llh.csv"
    if not path.is_file():
        pytest.skip(f"{path} absent")
    truth = read_truth(path)
    assert len(truth) == 485
    assert truth.times[0] == GpsTime(2051, 46701.0)
    assert truth.times[-1] == GpsTime(2051, 47185.0)
    assert truth.pos_ecef_m.shape == (485, 3)
    lla = ecef_to_lla(truth.pos_ecef_m[0])
    assert math.degrees(lla[0]) == pytest.approx(22.30115538, abs=1e-8)
    assert math.degrees(lla[1]) == pytest.approx(114.17900033, abs=1e-8)
    assert lla[2] == pytest.approx(6.5958929, abs=1e-3)
    assert truth.region is None


def test_real_tum_truth_matches_llh(shared_data: Path) -> None:
    gt = shared_data / TST / "groundtruth"
    if not (gt / "span_cpt_local_tum.txt").is_file():
        pytest.skip(f"{gt} absent")
    llh = read_truth(gt / "span_cpt_llh.csv")
    tum = read_truth(
        gt / "span_cpt_local_tum.txt",
        origin_ecef_m=llh.pos_ecef_m[0],
        yaw_to_enu_rad=math.radians(42.0),
        time_offset_s=-2.75,
    )
    ref = truth_at(llh, tum.times)
    ok = np.all(np.isfinite(ref), axis=1)
    assert ok.sum() > 400
    assert np.median(np.linalg.norm(tum.pos_ecef_m[ok] - ref[ok], axis=1)) < 1.0


def test_truth_csv_header_comments_and_regions(tmp_path: Path) -> None:
    p = tmp_path / "t.csv"
    p.write_text("# comment\nweek,tow,lat_deg,lon_deg,h_m\n\n" + LLH_ROWS + "% another\n")
    truth = read_truth(p)
    assert len(truth) == 2 and truth.times[1] == GpsTime(2051, 46702.0)
    p2 = tmp_path / "r.csv"
    p2.write_text("2051 46701 22.3 114.17 6.5 open\n2051 46702 22.3 114.17 6.5 canyon\n")
    truth2 = read_truth(p2)
    assert truth2.region is not None and truth2.region.tolist() == ["open", "canyon"]


@pytest.mark.parametrize(
    "bad_line, what",
    [
        ("2051,46703,nan,114.17900036,6.57", "non-finite"),
        ("2051,46703,22.30115521,114.17900036", "columns"),
        ("2051,46703,twenty-two,114.17900036,6.57", "non-numeric"),
        ("hello there", "columns"),
    ],
)
def test_truth_malformed_lines(tmp_path: Path, bad_line: str, what: str, caplog) -> None:
    """A bad row among good ones is skipped with one warning naming the file and its line; a
    file of mostly bad rows is refused, naming the first bad line."""
    p = tmp_path / "bad_truth.csv"
    p.write_text(LLH_ROWS + bad_line + "\n")
    with caplog.at_level(logging.WARNING, logger="urbannav_gtsam.datasets"):
        truth = read_truth(p)
    assert len(truth) == 2
    warned = [r.getMessage() for r in caplog.records if "skipped" in r.getMessage()]
    assert len(warned) == 1 and "bad_truth.csv" in warned[0] and "line 3" in warned[0]
    assert what in warned[0]
    p.write_text(LLH_ROWS + (bad_line + "\n") * 3)
    with pytest.raises(TruthError, match=rf"bad_truth\.csv:3: .*{what}"):
        read_truth(p)


def test_truth_skips_empty_fields_like_urbannav_csvs(tmp_path: Path, caplog) -> None:
    """UrbanNav's own CSVs have rows of empty fields: they are skipped (counted once in one
    warning), the rest is read; a TUM file likewise; empty first fields are not a header."""
    p = tmp_path / "gt.csv"
    p.write_text(",,,,\n" + LLH_ROWS + "2051,46703,,,\n2051,46704,22.3011552,114.1790003,6.57\n")
    with caplog.at_level(logging.WARNING, logger="urbannav_gtsam.datasets"):
        truth = read_truth(p)
    assert [t.tow for t in truth.times] == [46701.0, 46702.0, 46704.0]
    warned = [r.getMessage() for r in caplog.records if "skipped" in r.getMessage()]
    assert len(warned) == 1 and "skipped 2 of 5 rows" in warned[0] and "line 1" in warned[0]
    origin = np.array([-2419215.8865, 5385498.5603, 2405403.6314])
    q = tmp_path / "t.tum"
    q.write_text(
        "1556457000.0 0 0 0 0 0 0 1\n1556457001.0 nan 0 0 0 0 0 1\n1556457002.0 1 0 0 0 0 0 1\n"
    )
    assert len(read_truth(q, origin_ecef_m=origin)) == 2


def test_truth_empty_or_missing(tmp_path: Path) -> None:
    p = tmp_path / "empty.csv"
    p.write_text("# only a comment\n\n")
    with pytest.raises(TruthError, match="empty.csv"):
        read_truth(p)
    with pytest.raises(TruthError, match="nope.csv"):
        read_truth(tmp_path / "nope.csv")


def test_tum_truth_conversion(tmp_path: Path) -> None:
    origin = np.array([-2419215.8865, 5385498.5603, 2405403.6314])
    unix0 = 315964800.0 + 2051 * 604800.0 + 46701.0 - 18.0  # GPST 2051/46701.0
    p = tmp_path / "t.tum"
    p.write_text(f"{unix0:.3f} 0 0 0 0 0 0 1\n{unix0 + 1:.3f} 1 0 0 0 0 0 1\n")
    with pytest.raises(TruthError, match="origin_ecef_m"):
        read_truth(p)
    truth = read_truth(p, origin_ecef_m=origin, yaw_to_enu_rad=math.pi / 2, time_offset_s=0.5)
    assert truth.times[0].week == 2051
    assert truth.times[0].tow == pytest.approx(46701.5, abs=1e-6)
    enu = LocalFrame(origin).to_enu(truth.pos_ecef_m)
    np.testing.assert_allclose(
        enu[1], [0.0, 1.0, 0.0], atol=1e-6
    )  # local x rotated +90 deg -> north


def test_truth_at_interpolates_and_masks() -> None:
    sc = make_open_sky_scenario(n_epochs=5, systems=("G",))
    t = sc.truth
    q = [t.times[0].add(0.5), t.times[0].add(-1.0), t.times[-1], t.times[-1].add(0.2)]
    p = truth_at(t, q)
    np.testing.assert_allclose(p[0], 0.5 * (t.pos_ecef_m[0] + t.pos_ecef_m[1]))
    assert np.isnan(p[1]).all() and np.isnan(p[3]).all()
    np.testing.assert_allclose(p[2], t.pos_ecef_m[-1])


# ----------------------------------------------------------------------------- layout detection


def test_open_dataset_nonexistent_and_empty(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="does not exist"):
        open_dataset(tmp_path / "missing")
    with pytest.raises(DatasetError, match=str(tmp_path)):
        open_dataset(tmp_path)
    (tmp_path / "notes.txt").write_text("nothing")
    with pytest.raises(DatasetError, match="notes.txt"):
        open_dataset(tmp_path / "notes.txt")


def _fake_rinex(path: Path, kind: str) -> Path:
    types = {"O": "OBSERVATION DATA    M: Mixed", "N": "N: GNSS NAV DATA    M: Mixed"}
    path.write_text(f"     3.03           {types[kind]:<40}RINEX VERSION / TYPE\n")
    return path


def test_detect_rinex_layouts(tmp_path: Path) -> None:
    obs = _fake_rinex(tmp_path / "ROVER00XXX_R_20191180000_01H_01S_MO.rnx", "O")
    assert detect_layout(tmp_path) == "rinex"
    assert detect_layout(obs) == "rinex"
    # obs without nav -> DatasetError naming the folder
    with pytest.raises(DatasetError, match="navigation"):
        open_dataset(tmp_path)
    from urbannav_gtsam.datasets.rinex_folder import find_rinex_files

    _fake_rinex(tmp_path / "BRDC00IGS_R_20191180000_01D_MN.rnx", "N")
    (tmp_path / "hksc1180.19b").write_text("x\n")
    (tmp_path / "other.19o").write_text("x\n")
    o, n = find_rinex_files(tmp_path)
    assert [p.name for p in o] == ["ROVER00XXX_R_20191180000_01H_01S_MO.rnx", "other.19o"]
    assert [p.name for p in n] == ["BRDC00IGS_R_20191180000_01D_MN.rnx", "hksc1180.19b"]


def test_urbannav_layout_without_nav(tmp_path: Path) -> None:
    root = tmp_path / "urbannav_x"
    (root / "gnss").mkdir(parents=True)
    (root / "groundtruth").mkdir()
    (root / "gnss" / "rover.obs").write_text("x\n")
    (root / "groundtruth" / "span_cpt_llh.csv").write_text(LLH_ROWS)
    assert detect_layout(root) == "urbannav"
    with pytest.raises(DatasetError, match=r"gnss.*navigation"):
        open_dataset(root)


def test_open_dataset_none_is_synthetic() -> None:
    ds = open_dataset(None)
    assert isinstance(ds, SyntheticDataset)
    assert ds.name == "synthetic_open_sky"
    assert ds.iono_params is None and ds.atmosphere_free
    assert ds.truth is not None and len(ds.truth) == len(ds.gnss_epochs) == 120
    np.testing.assert_allclose(ds.origin_ecef_m, ds.truth.pos_ecef_m[0])
    assert ds.span_s == pytest.approx(119.0)
    times = [e.time for e in ds]
    assert times == sorted(times)


def test_clip_epochs_to_truth() -> None:
    sc = make_open_sky_scenario(n_epochs=30, systems=("G",))
    truth = sc.truth
    from urbannav_gtsam.records import Truth

    short = Truth(times=truth.times[10:20], pos_ecef_m=truth.pos_ecef_m[10:20])
    kept = clip_epochs_to_truth(sc.epochs, short, 5.0)
    assert kept[0].time == truth.times[5] and kept[-1].time == truth.times[24]
    assert len(clip_epochs_to_truth(sc.epochs, None, 5.0)) == 30


# ----------------------------------------------------------------------------- synthetic scenario


@pytest.fixture(scope="module")
def scenario():
    return make_open_sky_scenario()


def test_synthetic_pseudoranges_match_model(scenario) -> None:
    sigma = scenario.pr_sigma_m
    worst_without_sagnac = 0.0
    all_res = []
    for k, ep in enumerate(scenario.epochs):
        r = scenario.truth.pos_ecef_m[k]
        clk = {s: float(scenario.rx_clock_s[s][k]) for s in scenario.systems}
        res = ep.pseudorange_m - pseudorange_model(ep, r, clk)
        assert np.all(np.abs(res) < 5.0 * sigma)
        all_res.append(res)
        res_ns = ep.pseudorange_m - pseudorange_model(ep, r, clk, sagnac=False)
        worst_without_sagnac = max(worst_without_sagnac, float(np.max(np.abs(res_ns))))
        assert np.all(np.isnan(ep.iono_m)) and np.all(np.isnan(ep.tropo_m))
        assert np.all(ep.group_delay_m == 0.0) and np.all(ep.sat_clock_drift_sps == 0.0)
    all_res = np.concatenate(all_res)
    assert abs(np.mean(all_res)) < 0.1 and np.std(all_res) == pytest.approx(sigma, rel=0.1)
    assert worst_without_sagnac > 20.0  # the Sagnac term is tens of metres: it is in the data


def test_synthetic_geometry_and_signals(scenario) -> None:
    assert scenario.iono_params is None and scenario.atmosphere_free
    for _k, ep in enumerate(scenario.epochs):
        for sys in ("G", "C"):
            above = (ep.system == sys) & (ep.elevation_rad > math.radians(15.0))
            assert above.sum() >= 6
        assert len(set(ep.sat_id.tolist())) == len(ep)
        assert np.all(np.abs(ep.sat_clock_s) < 1e-3)
        radius = np.linalg.norm(ep.sat_pos_ecef_m, axis=1)
        assert np.all((radius > 26.0e6) & (radius < 28.5e6))
        speed = np.linalg.norm(ep.sat_vel_ecef_mps, axis=1)
        assert np.all((speed > 2000.0) & (speed < 4500.0))
        assert np.all((ep.cn0_dbhz >= 35.0) & (ep.cn0_dbhz <= 50.0))
    bds = scenario.epochs[0].wavelength_m[scenario.epochs[0].system == "C"]
    np.testing.assert_allclose(bds, SPEED_OF_LIGHT / 1561.098e6)
    # receiver clocks: GPS ~1e-4 s, BeiDou = GPS + ISB, drift 1e-8 s/s
    g, c = scenario.rx_clock_s["G"], scenario.rx_clock_s["C"]
    assert 0.5e-4 <= g[0] <= 1.5e-4
    np.testing.assert_allclose(c - g, 2.0e-8, atol=1e-15)
    np.testing.assert_allclose(np.diff(g), 1.0e-8, rtol=1e-6)
    # speed of the receiver
    np.testing.assert_allclose(
        np.hypot(*LocalFrame(scenario.origin_ecef_m).rotation[:2] @ scenario.truth_vel_ecef_mps.T),
        5.0,
        rtol=1e-9,
    )


def test_synthetic_doppler_matches_range_rate(scenario) -> None:
    c = SPEED_OF_LIGHT
    for k in (0, 50):
        ep = scenario.epochs[k]
        r, v = scenario.truth.pos_ecef_m[k], scenario.truth_vel_ecef_mps[k]
        s, vs = ep.sat_pos_ecef_m, ep.sat_vel_ecef_mps
        los = (s - r) / np.linalg.norm(s - r, axis=1)[:, None]
        rr = np.einsum("ij,ij->i", los, vs - v)
        rr += OMEGA_E * (vs[:, 0] * r[1] + s[:, 0] * v[1] - vs[:, 1] * r[0] - s[:, 1] * v[0]) / c
        pred = -(rr + c * scenario.rx_clock_drift_sps) / ep.wavelength_m
        resid_mps = (ep.doppler_hz - pred) * ep.wavelength_m
        assert np.all(np.abs(resid_mps) < 5.0 * scenario.doppler_sigma_mps)
    # and the range rate is the time derivative of the model range (incl. Sagnac)
    e0, e1 = scenario.epochs[10], scenario.epochs[11]
    common = np.intersect1d(e0.sat_id, e1.sat_id)
    i0 = [int(np.where(e0.sat_id == s)[0][0]) for s in common]
    i1 = [int(np.where(e1.sat_id == s)[0][0]) for s in common]
    r0, r1 = scenario.truth.pos_ecef_m[10], scenario.truth.pos_ecef_m[11]
    rho0 = np.linalg.norm(e0.sat_pos_ecef_m[i0] - r0, axis=1) + sagnac_m(e0.sat_pos_ecef_m[i0], r0)
    rho1 = np.linalg.norm(e1.sat_pos_ecef_m[i1] - r1, axis=1) + sagnac_m(e1.sat_pos_ecef_m[i1], r1)
    dop_mean = 0.5 * (
        e0.doppler_hz[i0] * e0.wavelength_m[i0] + e1.doppler_hz[i1] * e1.wavelength_m[i1]
    )
    np.testing.assert_allclose(-(rho1 - rho0) - c * scenario.rx_clock_drift_sps, dop_mean, atol=0.3)


def test_synthetic_deterministic() -> None:
    a = make_open_sky_scenario(n_epochs=3, seed=7)
    b = make_open_sky_scenario(n_epochs=3, seed=7)
    d = make_open_sky_scenario(n_epochs=3, seed=8)
    np.testing.assert_array_equal(a.epochs[2].pseudorange_m, b.epochs[2].pseudorange_m)
    assert not np.array_equal(a.epochs[2].pseudorange_m, d.epochs[2].pseudorange_m)


# ----------------------------------------------------------------------------- UrbanNav (real)


def test_urbannav_real_folder(shared_data: Path) -> None:
    pytest.importorskip("urbannav_gtsam.gnss.rinex", reason="RINEX reader not written yet")
    root = shared_data / TST
    if not root.is_dir():
        pytest.skip(f"{root} absent")
    ds = open_dataset(root, systems=("G", "C"))
    assert ds.name == TST
    assert ds.truth is not None and len(ds.truth) == 485
    assert ds.buildings is not None and ds.buildings.suffix == ".kml"
    assert ds.lidar_odometry == root / "lidar_odometry"
    np.testing.assert_allclose(ds.origin_ecef_m, ds.truth.pos_ecef_m[0])
    assert ds.iono_params is not None and np.asarray(ds.iono_params).shape == (8,)
    assert 470 <= len(ds.gnss_epochs) <= 500
    first, last = ds.truth.times[0], ds.truth.times[-1]
    assert all(e.time - first >= -5.0 and e.time - last <= 5.0 for e in ds.gnss_epochs)
    assert ds.span_s == pytest.approx(494.0, abs=3.0)
    assert set(np.concatenate([e.system for e in ds.gnss_epochs]).tolist()) <= {"G", "C"}

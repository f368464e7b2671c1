"""Tests of the GNSS front-end: RINEX reader, corrections, weighting, front-end and WLS.

The real-data tests use the UrbanNav TST files in ../shared/data (skipped when absent); the
synthetic tests need only numpy and pyrtklib.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pyrtklib as rtk
import pytest
from pydantic import ValidationError

from urbannav_gtsam.geodesy import ecef_to_lla, lla_to_ecef
from urbannav_gtsam.gnss.config import GnssConfig
from urbannav_gtsam.gnss.corrections import (
    WAVELENGTH_L1_M,
    elevation_azimuth,
    klobuchar_delay_m,
    saastamoinen_delay_m,
)
from urbannav_gtsam.gnss.frontend import GnssFrontEnd, clock_tag_offset_s
from urbannav_gtsam.gnss.rinex import RinexData, RinexError, read_rinex
from urbannav_gtsam.gnss.weighting import pseudorange_sigma
from urbannav_gtsam.gnss.wls import (
    first_fix,
    predicted_pseudorange_m,
    solve_wls,
    wls_velocity,
)
from urbannav_gtsam.records import SPEED_OF_LIGHT, GnssEpoch, GpsTime

TST_OBS = "COM3_190428_124409.obs"
TST_NAV = ("hksc1180.19n", "hksc1180.19b")
ION_TST = np.array(
    [9.3132e-09, 1.4901e-08, -5.9605e-08, -1.1921e-07, 8.8064e04, 4.9152e04, -1.3107e05, -3.2768e05]
)
HK_ECEF = np.array([-2418300.0, 5386060.0, 2405270.0])


def _arr(values) -> rtk.Arr1Ddouble:
    a = rtk.Arr1Ddouble(len(values))
    for i, v in enumerate(values):
        a[i] = float(v)
    return a


# ---------------------------------------------------------------------------------------------
# fixtures on the real data
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="session")
def tst_dir(shared_data: Path) -> Path:
    d = shared_data / "urbannav_hk_tst_20190428" / "gnss"
    if not (d / TST_OBS).is_file():
        pytest.skip(f"UrbanNav TST GNSS files not found in {d}")
    return d


@pytest.fixture(scope="session")
def tst(tst_dir: Path) -> RinexData:
    return read_rinex([tst_dir / TST_OBS], [tst_dir / n for n in TST_NAV], systems=("G", "C"))


@pytest.fixture(scope="session")
def rtk_tst(tst_dir: Path):
    """The same files read directly with pyrtklib: (obs, nav, list of (start, end) per epoch)."""
    obs, nav, sta = rtk.obs_t(), rtk.nav_t(), rtk.sta_t()
    rtk.readrnx(str(tst_dir / TST_OBS), 1, "", obs, rtk.nav_t(), sta)
    for n in TST_NAV:
        rtk.readrnx(str(tst_dir / n), 1, "", rtk.obs_t(), nav, sta)
    rtk.sortobs(obs)
    rtk.uniqnav(nav)
    data, idx, i = obs.data, [], 0
    while i < obs.n:
        j = i + 1
        while (
            j < obs.n
            and data[j].time.time == data[i].time.time
            and abs(data[j].time.sec - data[i].time.sec) < 1e-9
        ):
            j += 1
        idx.append((i, j))
        i = j
    return obs, nav, idx


def _pntpos_opt() -> rtk.prcopt_t:
    """prcopt for pntpos: GPS+BDS, 15 deg mask, broadcast iono, Saastamoinen (RTKLIB defaults else)."""
    opt, d = rtk.prcopt_t(), rtk.prcopt_default
    for name in ("mode", "nf", "sateph", "maxgdop", "niter"):
        setattr(opt, name, getattr(d, name))
    for k in range(5):
        opt.err[k] = d.err[k]
    for k in range(3):
        opt.eratio[k] = d.eratio[k]
    opt.navsys = rtk.SYS_GPS | rtk.SYS_CMP
    opt.elmin = 15.0 * rtk.D2R
    opt.ionoopt = rtk.IONOOPT_BRDC
    opt.tropopt = rtk.TROPOPT_SAAS
    return opt


# ---------------------------------------------------------------------------------------------
# real data: reader, satellite states, pntpos agreement
# ---------------------------------------------------------------------------------------------


def test_read_tst_epochs(tst: RinexData) -> None:
    assert 1750 <= len(tst.epochs) <= 1760
    systems = {s for ep in tst.epochs for s in ep.system.tolist()}
    assert systems == {"G", "C"}
    assert tst.iono_params.shape == (8,) and np.allclose(tst.iono_params, ION_TST)
    times = [ep.time for ep in tst.epochs]
    assert times == sorted(times)
    # tags are kept as recorded (x.997, x.003 ...), never rounded
    fracs = {round(t.tow % 1.0, 3) for t in times}
    assert 0.997 in fracs and 0.003 in fracs
    ep = tst.epochs[len(tst.epochs) // 2]
    assert np.all(np.isnan(ep.iono_m)) and np.all(np.isnan(ep.elevation_rad))
    g = ep.system == "G"
    assert np.allclose(ep.wavelength_m[g], WAVELENGTH_L1_M)
    assert np.allclose(ep.wavelength_m[~g], SPEED_OF_LIGHT / 1.561098e9)
    assert np.all(np.linalg.norm(ep.sat_pos_ecef_m, axis=1) > 2.0e7)
    assert np.nanmin(ep.cn0_dbhz) > 5 and np.nanmax(ep.cn0_dbhz) < 60


def test_satellite_states_match_satposs(tst: RinexData, rtk_tst) -> None:
    obs, nav, idx = rtk_tst
    k = len(idx) // 2
    i, j = idx[k]
    n = j - i
    rs, dts, var, svh = (
        rtk.Arr1Ddouble(6 * n),
        rtk.Arr1Ddouble(2 * n),
        rtk.Arr1Ddouble(n),
        rtk.Arr1Dint(n),
    )
    t0 = obs.data[i].time
    rtk.satposs(t0, obs.data[i:j].ptr, n, nav, rtk.EPHOPT_BRDC, rs, dts, var, svh)
    rs_np = np.array(list(rs)).reshape(n, 6)
    dts_np = np.array(list(dts)).reshape(n, 2)
    prn = rtk.Arr1Dint(1)
    ref = {}
    for q in range(n):
        sat = obs.data[i + q].sat
        sys = rtk.satsys(sat, prn)
        letter = "G" if sys == rtk.SYS_GPS else "C"
        if svh[q] == 0 and np.any(rs_np[q, :3]):
            ref[f"{letter}{prn[0]:02d}"] = (rs_np[q], dts_np[q])
    ep = next(e for e in tst.epochs if abs(e.time.tow - rtk.time2gpst(t0, rtk.Arr1Dint(1))) < 1e-6)
    assert set(ep.sat_id.tolist()) == set(ref)
    for s, sid in enumerate(ep.sat_id):
        state, clk = ref[sid]
        np.testing.assert_allclose(ep.sat_pos_ecef_m[s], state[:3], atol=1e-6)
        np.testing.assert_allclose(ep.sat_vel_ecef_mps[s], state[3:], atol=1e-9)
        assert ep.sat_clock_s[s] == pytest.approx(clk[0], abs=1e-15)
        assert ep.sat_clock_drift_sps[s] == pytest.approx(clk[1], abs=1e-18)
    # broadcast group delay: GPS TGD (L1) present and equal to c * tgd[0] of that satellite
    gps = ep.system == "G"
    assert np.all(ep.group_delay_m[gps] != 0.0)
    tgd_by_sat = {}
    for q in range(nav.n):
        e = nav.eph[q]
        rtk.satsys(e.sat, prn)
        tgd_by_sat.setdefault(int(e.sat), set()).add(round(e.tgd[0] * SPEED_OF_LIGHT, 6))
    for sid, gdm in zip(ep.sat_id[gps], ep.group_delay_m[gps]):
        assert round(gdm, 6) in tgd_by_sat[rtk.satno(rtk.SYS_GPS, int(sid[1:]))]
    assert np.all(np.abs(ep.group_delay_m) < 30.0)


def test_first_fix_matches_pntpos(tst: RinexData, rtk_tst) -> None:
    """Front-end + WLS against pyrtklib's own single-point solution (pntpos) on one epoch.

    Measured on the TST data (epoch 943, the first pntpos-accepted epoch after the middle):
    residual model vs pntpos residuals 1e-5 m; WLS with RTKLIB's variances vs pntpos < 1 mm;
    first_fix with constant weights 0.61 m (RTKLIB's weights are nearly constant: its 2.4 m
    ephemeris sigma dominates). The default elevation_cn0 weights differ by tens of metres in
    this canyon, as expected from different weights, so they are not compared.
    """
    obs, nav, idx = rtk_tst
    opt = _pntpos_opt()
    data = obs.data
    k0 = len(idx) // 2
    for k in range(k0, len(idx)):
        i, j = idx[k]
        n = j - i
        sol, azel = rtk.sol_t(), rtk.Arr1Ddouble(2 * n)
        ssat, msg = rtk.Arr1Dssat_t(rtk.MAXSAT), rtk.Arr1Dchar(256)
        if rtk.pntpos(data[i:j].ptr, n, nav, opt, sol, azel, ssat.ptr, msg):
            break
    else:
        pytest.fail("pntpos accepted no epoch after the middle")
    rr = np.array(list(sol.rr)[:3])
    bias = {"G": sol.dtr[0] * SPEED_OF_LIGHT, "C": (sol.dtr[0] + sol.dtr[3]) * SPEED_OF_LIGHT}
    prn = rtk.Arr1Dint(1)
    used, resp = [], []
    for q in range(n):
        sat = data[i + q].sat
        if ssat[sat - 1].vs:
            sys = rtk.satsys(sat, prn)
            used.append(("G" if sys == rtk.SYS_GPS else "C") + f"{prn[0]:02d}")
            resp.append(ssat[sat - 1].resp[0])
    t_epoch = rtk.time2gpst(data[i].time, rtk.Arr1Dint(1))
    epoch = next(e for e in tst.epochs if abs(e.time.tow - t_epoch) < 1e-6)

    # 1) corrected pseudoranges and the factor's model reproduce pntpos residuals (same sats)
    fe_const = GnssFrontEnd(GnssConfig(systems=["G", "C"], weighting="constant"), tst.iono_params)
    prs = fe_const.measurements(epoch, rr)
    assert prs is not None and prs.sat_id.tolist() == used
    clk = np.array([bias[s] for s in prs.system])
    mine = prs.pseudorange_m - predicted_pseudorange_m(rr, prs.sat_pos_ecef_m, clk, prs.sat_clock_s)
    np.testing.assert_allclose(mine, np.array(resp), atol=1e-3)

    # 2) WLS with RTKLIB's pntpos variances lands on pntpos's solution
    full = fe_const.corrected(epoch, rr)
    full = full.select(np.isin(full.sat_id, prs.sat_id))
    el = prs.elevation_rad
    iono_l1 = full.iono_m * (WAVELENGTH_L1_M / full.wavelength_m) ** 2
    var = (
        100.0**2 * (0.003**2 + 0.003**2 / np.sin(el))  # varerr (err[0..2] defaults)
        + full.sat_var_m2  # ephemeris
        + 0.3**2  # ERR_CBIAS
        + (0.5 * iono_l1) ** 2 * (WAVELENGTH_L1_M / full.wavelength_m) ** -2  # ERR_BRDCI
        + (0.3 / (np.sin(el) + 0.1)) ** 2  # ERR_SAAS
    )
    prs.sigma_m = np.sqrt(var)
    sol_rtk = solve_wls(prs, x0=rr)
    assert sol_rtk is not None and sol_rtk.converged
    assert np.linalg.norm(sol_rtk.pos_ecef_m - rr) < 0.01
    assert sol_rtk.clock_bias_m["G"] == pytest.approx(bias["G"], abs=0.01)
    assert sol_rtk.clock_bias_m["C"] == pytest.approx(bias["C"], abs=0.01)

    # 3) first_fix (from the Earth centre, own corrections and masks) within ~1 m
    fix = first_fix(epoch, fe_const)
    assert fix is not None and fix.converged
    assert sorted(fix.sat_id.tolist()) == sorted(used)
    assert np.linalg.norm(fix.pos_ecef_m - rr) < 1.0


def test_clock_jumps_follow_tag_offset(tst: RinexData) -> None:
    """WLS clock bias minus c * clock_tag_offset_s is smooth (no km steps) on a 1 s grid."""
    fe = GnssFrontEnd(GnssConfig(systems=["G", "C"]), tst.iono_params)
    # 46500-46540 s holds tag jumps x.996 -> x.000 -> x.993 -> x.000 -> x.993 -> x.003
    seg = [ep for ep in tst.epochs if 46500.0 <= ep.time.tow < 46540.0]
    b, off = [], []
    for ep in seg:
        fix = first_fix(ep, fe)
        prs = fe.measurements(ep, fix.pos_ecef_m)
        b.append(fix.clock_bias_m["G"])
        off.append(prs.clock_tag_offset_s)
    b, off = np.array(b), np.array(off)
    assert np.max(np.abs(np.diff(b))) > 1e5  # raw clock bias jumps by hundreds of km
    assert np.max(np.abs(np.diff(b - SPEED_OF_LIGHT * off))) < 1e3


# ---------------------------------------------------------------------------------------------
# bad input
# ---------------------------------------------------------------------------------------------


def _lines(path: Path) -> list[str]:
    return path.read_text(encoding="latin-1").splitlines(keepends=True)


def test_truncated_obs_raises(
    tst_dir: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    nav = [tst_dir / n for n in TST_NAV]
    lines = _lines(tst_dir / TST_OBS)
    cut = tmp_path / "cut_lines.obs"
    cut.write_text("".join(lines[:60]))  # header (27 lines) + 3 full epochs + part of the 4th
    with pytest.raises(RinexError) as exc:
        read_rinex([cut], nav)
    assert "cut_lines.obs" in str(exc.value) and "truncated" in str(exc.value)
    assert exc.value.line is not None
    # cut in the middle of a number on the last line
    text = "".join(lines[:55])
    cut2 = tmp_path / "cut_mid.obs"
    cut2.write_text(text + lines[55][:10])
    with pytest.raises(RinexError, match="cut_mid.obs"):
        read_rinex([cut2], nav)
    # opt-in: drop the truncated final epoch with a warning naming file and line
    with caplog.at_level(logging.WARNING, logger="urbannav_gtsam.gnss"):
        data = read_rinex([cut], nav, allow_truncated_tail=True)
    assert len(data.epochs) == 3
    assert any(
        "cut_lines.obs" in r.getMessage() and "line" in r.getMessage() for r in caplog.records
    )


def test_garbled_files_raise(tst_dir: Path, tmp_path: Path) -> None:
    nav = [tst_dir / n for n in TST_NAV]
    rng = np.random.default_rng(1)
    rand = tmp_path / "random.obs"
    rand.write_text("".join(chr(c) for c in rng.integers(32, 127, 4000)))
    with pytest.raises(RinexError, match="random.obs.*not a RINEX"):
        read_rinex([rand], nav)
    binary = tmp_path / "binary.obs"
    binary.write_bytes(bytes(rng.integers(0, 256, 4000, dtype=np.uint8)))
    with pytest.raises(RinexError, match="binary.obs"):
        read_rinex([binary], nav)
    lines = _lines(tst_dir / TST_OBS)
    junk = tmp_path / "junk.obs"
    junk.write_text(
        "".join(lines[:27]) + "".join(f"lorem ipsum dolor sit amet {i}\n" for i in range(20))
    )
    with pytest.raises(RinexError) as exc:
        read_rinex([junk], nav)
    assert "junk.obs" in str(exc.value) and exc.value.line == 28
    # one garbled observation line inside otherwise valid epochs
    bad = (
        lines[:40]
        + ["G 6  2067x491.775   108634688.6102       -811.224          27.000\n"]
        + lines[41:80]
    )
    garbled = tmp_path / "garbled_line.obs"
    garbled.write_text("".join(bad))
    with pytest.raises(RinexError) as exc:
        read_rinex([garbled], nav)
    assert "garbled_line.obs" in str(exc.value) and exc.value.line == 41
    # header only, no END OF HEADER
    nohdr = tmp_path / "no_end.obs"
    nohdr.write_text("".join(lines[:10]))
    with pytest.raises(RinexError, match="END OF HEADER"):
        read_rinex([nohdr], nav)


def test_missing_and_bad_nav(tst_dir: Path, tmp_path: Path) -> None:
    obs = tst_dir / TST_OBS
    with pytest.raises(RinexError, match="nope.19n.*does not exist"):
        read_rinex([obs], [tst_dir / TST_NAV[0], tmp_path / "nope.19n"])
    with pytest.raises(RinexError, match="missing.obs.*does not exist"):
        read_rinex([tmp_path / "missing.obs"], [tst_dir / n for n in TST_NAV])
    with pytest.raises(RinexError, match="no navigation files"):
        read_rinex([obs], [])
    nav_lines = _lines(tst_dir / TST_NAV[0])
    cut = tmp_path / "cut.19n"
    cut.write_text("".join(nav_lines[:20]))  # 1 full GPS record + 6 lines of the next
    with pytest.raises(RinexError, match="cut.19n.*truncated"):
        read_rinex([obs], [cut])
    with pytest.raises(RinexError, match="observation file was given as navigation"):
        read_rinex([obs], [obs])
    # BeiDou-only selection with GPS-only navigation data: no ephemeris for any satellite
    with pytest.raises(RinexError, match="ephemeris"):
        read_rinex([obs], [tst_dir / TST_NAV[0]], systems=("C",))


def test_epoch_with_few_satellites_is_skipped(
    tst: RinexData, caplog: pytest.LogCaptureFixture
) -> None:
    ep = tst.epochs[100]
    small = ep.select(np.arange(len(ep)) < 3)
    fe = GnssFrontEnd(GnssConfig(), tst.iono_params)
    with caplog.at_level(logging.INFO, logger="urbannav_gtsam.gnss"):
        assert fe.measurements(small, HK_ECEF) is None
    assert any(
        r.levelno == logging.INFO and f"{ep.time.tow:.3f}" in r.getMessage() for r in caplog.records
    )
    assert first_fix(small, fe) is None


# ---------------------------------------------------------------------------------------------
# synthetic: weighting, config, corrections, front-end, WLS
# ---------------------------------------------------------------------------------------------


def test_weighting_monotonic() -> None:
    cfg = GnssConfig()
    el = np.deg2rad(np.array([10.0, 20.0, 45.0, 90.0]))
    s_el = pseudorange_sigma(el, np.full(4, 45.0), cfg)
    assert np.all(np.diff(s_el) < 0)
    assert s_el[-1] == pytest.approx(cfg.sigma0_m)
    cn0 = np.array([20.0, 30.0, 40.0, 45.0, 50.0])
    s_cn0 = pseudorange_sigma(np.full(5, np.pi / 2), cn0, cfg)
    assert np.all(np.diff(s_cn0[:4]) < 0) and s_cn0[3] == s_cn0[4] == pytest.approx(cfg.sigma0_m)
    # 10 dB below the reference multiplies the variance by 10
    assert (s_cn0[1] / s_cn0[3]) ** 2 == pytest.approx(10.0**1.5)
    # NaN C/N0 -> no inflation
    assert pseudorange_sigma(np.array([np.pi / 2]), np.array([np.nan]), cfg)[0] == pytest.approx(
        3.0
    )
    const = GnssConfig(weighting="constant", sigma0_m=2.0)
    assert np.allclose(pseudorange_sigma(el, np.full(4, 20.0), const), 2.0)
    only_el = GnssConfig(weighting="elevation")
    assert np.allclose(pseudorange_sigma(el, np.full(4, 20.0), only_el), s_el)


def test_config_validation() -> None:
    assert GnssConfig(systems=["g", "C", "G"]).systems == ["G", "C"]
    with pytest.raises(ValidationError):
        GnssConfig(systems=["X"])
    with pytest.raises(ValidationError):
        GnssConfig(unknown_field=1)  # type: ignore[call-arg]
    with pytest.raises(ValidationError):
        GnssConfig(weighting="snr")  # type: ignore[arg-type]


def test_corrections_match_pyrtklib() -> None:
    rng = np.random.default_rng(3)
    for k in range(50):
        lat, lon, h = rng.uniform(-1.5, 1.5), rng.uniform(-3.1, 3.1), rng.uniform(-500.0, 12000.0)
        rx = lla_to_ecef(lat, lon, h)
        az, el = rng.uniform(0, 2 * np.pi, 6), rng.uniform(-0.3, np.pi / 2, 6)
        tow = rng.uniform(0, 604800.0)
        ion = ION_TST if k % 2 else np.zeros(8)
        iono = klobuchar_delay_m(GpsTime(2051, tow), rx, az, el, ion)
        trop = saastamoinen_delay_m(rx, el)
        pos = _arr(ecef_to_lla(rx))
        t = rtk.gpst2time(2051, tow)
        for q in range(6):
            azel = _arr([az[q], el[q]])
            assert iono[q] == pytest.approx(rtk.ionmodel(t, _arr(ion), pos, azel), abs=1e-9)
            assert trop[q] == pytest.approx(rtk.tropmodel(t, pos, azel, 0.7), abs=1e-9)
    # frequency scaling (f_L1/f)^2 and RTKLIB's validity rules
    el1, az1 = np.array([0.5]), np.array([1.0])
    l1 = klobuchar_delay_m(GpsTime(2051, 1e5), HK_ECEF, az1, el1, ION_TST)
    b1 = klobuchar_delay_m(
        GpsTime(2051, 1e5), HK_ECEF, az1, el1, ION_TST, SPEED_OF_LIGHT / 1.561098e9
    )
    assert b1[0] / l1[0] == pytest.approx((1.57542e9 / 1.561098e9) ** 2)
    assert np.all(klobuchar_delay_m(GpsTime(2051, 1e5), np.zeros(3), az1, el1, ION_TST) == 0.0)
    assert np.all(saastamoinen_delay_m(lla_to_ecef(0.3, 2.0, 2e4), el1) == 0.0)
    assert np.all(saastamoinen_delay_m(HK_ECEF, np.array([-0.1])) == 0.0)
    el0, _ = elevation_azimuth(np.zeros(3), np.array([[2.6e7, 0.0, 0.0]]))
    assert el0[0] == pytest.approx(np.pi / 2)


def _synthetic_epoch(
    rx: np.ndarray, clocks: dict[str, float], n_g: int = 6, n_c: int = 5, seed: int = 0
) -> GnssEpoch:
    """Satellites above a receiver with exact pseudoranges of the factor model (+ iono/tropo/TGD)."""
    rng = np.random.default_rng(seed)
    lat, lon, _ = ecef_to_lla(rx)
    systems = ["G"] * n_g + ["C"] * n_c
    n = len(systems)
    el = rng.uniform(np.deg2rad(20), np.deg2rad(85), n)
    az = rng.uniform(0, 2 * np.pi, n)
    from urbannav_gtsam.geodesy import enu_rotation

    enu = np.stack([np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)], axis=1)
    los = enu @ enu_rotation(lat, lon)
    sat = rx + 2.2e7 * los
    vel = rng.normal(0, 2000.0, (n, 3))
    dts = rng.normal(0, 1e-4, n)
    wl = np.where(np.array(systems) == "G", WAVELENGTH_L1_M, SPEED_OF_LIGHT / 1.561098e9)
    gd = rng.normal(0, 2.0, n)
    t = GpsTime(2051, 46800.003)
    iono = klobuchar_delay_m(t, rx, az, el, ION_TST, wl)
    el_true, _ = elevation_azimuth(rx, sat)
    trop = saastamoinen_delay_m(rx, el_true)
    cb = np.array([clocks[s] for s in systems])
    rho = predicted_pseudorange_m(rx, sat, cb, dts) + iono + trop + gd
    nan = np.full(n, np.nan)
    return GnssEpoch(
        time=t,
        system=np.array(systems),
        prn=np.arange(1, n + 1),
        sat_id=np.array([f"{s}{k + 1:02d}" for k, s in enumerate(systems)]),
        pseudorange_m=rho,
        doppler_hz=np.full(n, np.nan),
        cn0_dbhz=rng.uniform(25, 50, n),
        wavelength_m=wl,
        sat_pos_ecef_m=sat,
        sat_vel_ecef_mps=vel,
        sat_clock_s=dts,
        sat_clock_drift_sps=np.zeros(n),
        group_delay_m=gd,
        sat_var_m2=np.full(n, 5.76),
        iono_m=nan.copy(),
        tropo_m=nan.copy(),
        elevation_rad=nan.copy(),
        azimuth_rad=nan.copy(),
    )


def test_frontend_and_wls_synthetic(caplog: pytest.LogCaptureFixture) -> None:
    rx = HK_ECEF
    clocks = {"G": 8.9e5, "C": 8.9e5 - 25.0}
    ep = _synthetic_epoch(rx, clocks)
    fe = GnssFrontEnd(GnssConfig(systems=["G", "C"]), ION_TST)
    prs = fe.measurements(ep, rx)
    assert prs is not None and len(prs) == len(ep)
    assert prs.clock_tag_offset_s == pytest.approx(0.003)
    assert np.all(np.isnan(prs.doppler_sigma_mps))  # NaN Doppler stays NaN
    fix = first_fix(ep, fe)
    assert fix is not None and fix.converged
    np.testing.assert_allclose(fix.pos_ecef_m, rx, atol=1e-4)
    assert fix.clock_bias_m["G"] == pytest.approx(clocks["G"], abs=1e-4)
    assert fix.clock_bias_m["C"] == pytest.approx(clocks["C"], abs=1e-4)
    assert np.max(np.abs(fix.residuals_m)) < 1e-4
    assert fix.covariance.shape == (3, 3)
    # a system with a single satellite is dropped (4 GPS + 1 BeiDou -> 4 sats, 4 unknowns)
    ep1 = _synthetic_epoch(rx, clocks, n_g=4, n_c=1, seed=2)
    fix1 = first_fix(ep1, fe)
    assert fix1 is not None and set(fix1.clock_bias_m) == {"G"} and fix1.n_sats == 4
    np.testing.assert_allclose(fix1.pos_ecef_m, rx, atol=1e-3)
    # NaN pseudorange dropped; system filter applied; masks
    ep.pseudorange_m[0] = np.nan
    prs = fe.measurements(ep, rx)
    assert prs is not None and ep.sat_id[0] not in prs.sat_id
    g_only = GnssFrontEnd(GnssConfig(systems=["G"]), ION_TST).measurements(ep, rx)
    assert g_only is not None and set(g_only.system.tolist()) == {"G"}
    high_mask = GnssFrontEnd(GnssConfig(elevation_mask_deg=89.0), ION_TST)
    with caplog.at_level(logging.INFO, logger="urbannav_gtsam.gnss"):
        assert high_mask.measurements(ep, rx) is None
    assert any("skipped" in r.getMessage() for r in caplog.records)


def test_clock_tag_offset() -> None:
    assert clock_tag_offset_s(46754.003, 1.0) == pytest.approx(0.003)
    assert clock_tag_offset_s(46515.993, 1.0) == pytest.approx(-0.007)
    assert clock_tag_offset_s(46753.997, 0.01) == pytest.approx(-0.003)


def test_wls_velocity_synthetic() -> None:
    rx = HK_ECEF
    ep = _synthetic_epoch(rx, {"G": 0.0, "C": 0.0}, n_g=7, n_c=4, seed=5)
    v_rx, drift = np.array([3.0, -2.0, 0.5]), 64.0
    s, vs = ep.sat_pos_ecef_m, ep.sat_vel_ecef_mps
    e = (s - rx) / np.linalg.norm(s - rx, axis=1)[:, None]
    omega, c = 7.2921151467e-5, SPEED_OF_LIGHT
    # time derivative of |s - r| + omega*(s_x r_y - s_y r_x)/c + b - c*dt_sat
    rate = (
        np.sum(e * (vs - v_rx), axis=1)
        + omega / c * (vs[:, 0] * rx[1] + s[:, 0] * v_rx[1] - vs[:, 1] * rx[0] - s[:, 1] * v_rx[0])
        + drift
    )
    ep.doppler_hz = -rate / ep.wavelength_m
    prs = GnssFrontEnd(GnssConfig(), ION_TST).measurements(ep, rx)
    vel = wls_velocity(prs, rx)
    assert vel is not None
    np.testing.assert_allclose(vel.vel_ecef_mps, v_rx, atol=1e-6)
    assert vel.clock_drift_mps == pytest.approx(drift, abs=1e-6)


def _to_rinex2_obs(lines: list[str], n_epochs: int) -> str:
    """RINEX 3.03 (GPS+BDS, 4 types per system) -> RINEX 2.11 GPS-only, first n_epochs epochs."""
    out = [
        "     2.11           OBSERVATION DATA    G (GPS)             RINEX VERSION / TYPE\n",
        "     4    C1    L1    D1    S1                              # / TYPES OF OBSERV\n",
        "                                                            END OF HEADER\n",
    ]
    i = next(k for k, ln in enumerate(lines) if "END OF HEADER" in ln) + 1
    for _ in range(n_epochs):
        head = lines[i]
        nsat = int(head[32:35])
        sats = [ln for ln in lines[i + 1 : i + 1 + nsat] if ln.startswith("G")]
        y, mo, d, h, mi = (int(v) for v in head[1:29].split()[:5])
        sec = float(head[18:29])
        ids = "".join(f"G{int(s[1:3]):2d}" for s in sats)
        out.append(
            f" {y % 100:02d} {mo:2d} {d:2d} {h:2d} {mi:2d}{sec:11.7f}  0{len(sats):3d}{ids}\n"
        )
        out.extend(s[3:].rstrip("\n") + "\n" for s in sats)
        i += 1 + nsat
    return "".join(out)


def _to_rinex2_nav(lines: list[str]) -> str:
    """RINEX 3.02 GPS nav -> RINEX 2.11 GPS nav (with ION ALPHA / ION BETA)."""
    out = [
        "     2.11           N: GPS NAV DATA                         RINEX VERSION / TYPE\n",
        "    0.9313D-08  0.1490D-07 -0.5960D-07 -0.1192D-06          ION ALPHA\n",
        "    0.8806D+05  0.4915D+05 -0.1311D+06 -0.3277D+06          ION BETA\n",
        "                                                            END OF HEADER\n",
    ]
    i = next(k for k, ln in enumerate(lines) if "END OF HEADER" in ln) + 1
    while i + 8 <= len(lines) and lines[i].startswith("G"):
        first = lines[i]
        y, mo, d, h, mi, s = (int(v) for v in first[3:23].split())
        out.append(
            f"{int(first[1:3]):2d} {y % 100:02d} {mo:2d} {d:2d} {h:2d} {mi:2d}{float(s):5.1f}{first[23:].rstrip()}\n"
        )
        out.extend(ln[1:].rstrip() + "\n" for ln in lines[i + 1 : i + 8])
        i += 8
    return "".join(out)


def test_rinex2_matches_rinex3(tst_dir: Path, tst: RinexData, tmp_path: Path) -> None:
    obs2 = tmp_path / "tst.19o"
    obs2.write_text(_to_rinex2_obs(_lines(tst_dir / TST_OBS), 20))
    nav2 = tmp_path / "tst.19n"
    nav2.write_text(_to_rinex2_nav(_lines(tst_dir / TST_NAV[0])))
    data = read_rinex([obs2], [nav2], systems=("G",))
    assert len(data.epochs) == 20
    assert data.iono_params[0] == pytest.approx(0.9313e-08) and data.iono_params[
        7
    ] == pytest.approx(-0.3277e06)
    for e2, e3 in zip(data.epochs, tst.epochs[:20]):
        g = e3.system == "G"
        assert e2.time == e3.time
        assert e2.sat_id.tolist() == e3.sat_id[g].tolist()
        np.testing.assert_allclose(e2.pseudorange_m, e3.pseudorange_m[g])
        np.testing.assert_allclose(e2.sat_pos_ecef_m, e3.sat_pos_ecef_m[g], atol=1e-6)
        np.testing.assert_allclose(e2.group_delay_m, e3.group_delay_m[g])
    # a RINEX 2 epoch announcing more satellites than follow
    lines2 = _lines(obs2)
    cut = tmp_path / "cut2.19o"
    cut.write_text("".join(lines2[:-2]))
    with pytest.raises(RinexError, match="cut2.19o.*truncated"):
        read_rinex([cut], [nav2], systems=("G",))

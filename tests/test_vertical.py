"""The platform key and the vertical models: the car's vertical-velocity factors and the
barometer (its factor, file reader, per-epoch front-end and message path). All cheap: known
linear cases solved against numpy, tiny files, no replay."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

import factors as F
from urbannav_gtsam.config import ConfigError, RunConfig, load_config
from urbannav_gtsam.datasets.barometer import read_barometer
from urbannav_gtsam.datasets.base import Dataset, DatasetError
from urbannav_gtsam.geodesy import ecef_to_lla, enu_rotation, lla_to_ecef
from urbannav_gtsam.integrity import IntegrityGate
from urbannav_gtsam.records import Barometer, GpsTime
from urbannav_gtsam.vertical import BarometerConfig, BarometerFrontEnd, resolve_platform

LAT, LON = np.radians(22.3), np.radians(114.18)
RX = np.asarray(lla_to_ecef(LAT, LON, 10.0), float)
UP = enu_rotation(LAT, LON)[2]


def _solve(graph: gtsam.NonlinearFactorGraph, init: gtsam.Values) -> gtsam.Values:
    return gtsam.GaussNewtonOptimizer(graph, init).optimize()


def test_vertical_velocity_factors_constrain_only_up():
    """Prior V ~ N(v0, 1 m/s^2 I) and the car's up-only prior (0.1 m/s): the up component
    shrinks by 1/(1 + 100), the horizontal stays (information 1e-6 there)."""
    v0 = enu_rotation(LAT, LON).T @ np.array([3.0, -2.0, 1.5])  # ENU (3, -2, 1.5) m/s
    g = gtsam.NonlinearFactorGraph()
    g.add(F.prior_point3(F.V(0), v0, np.eye(3)))
    g.add(F.vertical_velocity(F.V(0), UP, 0.1))
    init = gtsam.Values()
    init.insert(F.V(0), np.zeros(3))
    v = enu_rotation(LAT, LON) @ np.asarray(_solve(g, init).atPoint3(F.V(0)))
    np.testing.assert_allclose(v, [3.0, -2.0, 1.5 / 101.0], atol=1e-5)
    # the grade-change factor: two velocities pulled together along up only
    g = gtsam.NonlinearFactorGraph()
    g.add(F.prior_point3(F.V(0), np.zeros(3), np.eye(3)))
    g.add(F.prior_point3(F.V(1), v0, np.eye(3)))
    g.add(F.vertical_velocity_change(F.V(0), F.V(1), UP, 0.01))
    init = gtsam.Values()
    init.insert(F.V(0), np.zeros(3))
    init.insert(F.V(1), np.zeros(3))
    sol = _solve(g, init)
    R = enu_rotation(LAT, LON)
    e0, e1 = R @ np.asarray(sol.atPoint3(F.V(0))), R @ np.asarray(sol.atPoint3(F.V(1)))
    np.testing.assert_allclose([e0[2], e1[2]], [0.75, 0.75], atol=1e-3)  # averaged
    np.testing.assert_allclose(e1[:2], [3.0, -2.0], atol=1e-5)  # horizontal untouched


def test_barometer_factor_known_linear_case():
    """Height prior 10 +- 3 m (from X), bias prior 20 +- 4 m, reading 33 +- 1 m: the weighted
    least-squares solution of h + b = 33 with those priors, against numpy."""
    x_true = RX + 2.0 * UP  # 2 m above the 10 m reference: h = 12
    g = gtsam.NonlinearFactorGraph()
    cov = np.eye(3) * 9.0
    g.add(F.prior_point3(F.X(0), RX, cov))  # h ~ 10 +- 3
    g.add(F.prior_scalar(F.H(0), 20.0, 4.0))
    g.add(F.barometer_height(F.X(0), F.H(0), UP, RX, 10.0, 33.0, 1.0))
    init = gtsam.Values()
    init.insert(F.X(0), x_true)
    init.insert(F.H(0), 0.0)
    sol = _solve(g, init)
    a = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    w = np.diag([1 / 9.0, 1 / 16.0, 1.0])
    z = np.array([10.0, 20.0, 33.0])
    h, b = np.linalg.solve(a.T @ w @ a, a.T @ w @ z)
    h_sol = float(ecef_to_lla(np.asarray(sol.atPoint3(F.X(0))))[2])
    assert h_sol == pytest.approx(h, abs=1e-3) and sol.atDouble(F.H(0)) == pytest.approx(
        b, abs=1e-6
    )
    # the container is exact away from its anchor, and clonable (GNC clones every factor)
    f = F.barometer_height(F.X(0), F.H(0), UP, RX, 10.0, 33.0, 1.0)
    vals = gtsam.Values()
    vals.insert(F.X(0), RX + 5.0 * UP)
    vals.insert(F.H(0), 1.0)
    assert f.error(vals) == pytest.approx(0.5 * (15.0 + 1.0 - 33.0) ** 2, rel=1e-6)
    assert f.clone() is not None
    walk = F.barometer_bias_walk(F.H(0), F.H(1), 0.5)
    vals.insert(F.H(1), 2.0)
    assert walk.error(vals) == pytest.approx(0.5 * (1.0 / 0.5) ** 2)


def test_platform_key_one_source(tmp_path):
    assert RunConfig().platform == "auto"
    assert resolve_platform("auto", "car") == "car" and resolve_platform("auto", None) is None
    assert resolve_platform("uav", "car") == "uav"
    old = tmp_path / "old.yaml"
    old.write_text("integrity:\n  platform: uav\n")  # a config from before the top-level key
    cfg = load_config(old)
    assert cfg.platform == "uav" and "platform" not in cfg.integrity.model_dump()
    both = tmp_path / "both.yaml"
    both.write_text("platform: car\nintegrity:\n  platform: uav\n")
    with pytest.raises(ConfigError, match=r"both.yaml.*integrity.platform 'uav' contradicts"):
        load_config(both)
    bad = tmp_path / "bad.yaml"
    bad.write_text("platform: boat\n")
    with pytest.raises(ConfigError, match="bad.yaml: invalid config: platform"):
        load_config(bad)
    gate = IntegrityGate(cfg.integrity, resolve_platform(cfg.platform, "car"))
    assert gate.max_h_mps == 40.0 and gate.max_v_mps == 15.0  # the config's uav wins


def test_barometer_reader_and_messages(tmp_path):
    f = tmp_path / "pressure.csv"
    f.write_text(
        "# SIMULATED barometer: week,tow,pressure_altitude_m,sigma_m\n"
        "2100,10.0,55.0,0.3\n2100,10.1,55.2,0.3\n2100,10.2,55.4,0.3\n"
    )
    got = list(read_barometer(f))
    assert [b.pressure_altitude_m for b in got] == [55.0, 55.2, 55.4]
    assert got[0].time == GpsTime(2100, 10.0) and got[0].sigma_m == 0.3

    class _D(Dataset):
        barometer = f

    msgs = list(_D().messages())
    assert [type(m) for m in msgs] == [Barometer] * 3
    for text, match in (
        ("2100,10.0,55.0\n", r"pressure.csv:1: 3 columns"),
        ("2100,10.0,abc,0.3\n", r"pressure.csv:1: non-numeric"),
        ("2100,10.0,55,0.3\n2100,10.0,56,0.3\n", r"pressure.csv:2: time not after"),
        ("# nothing\n", "no data rows"),
    ):
        f.write_text(text)
        with pytest.raises(DatasetError, match=match):
            list(read_barometer(f))


def test_barometer_front_end_fits_the_epoch_window():
    """Readings of a climb at 2 m/s every 0.1 s: the line through the window is taken at the
    epoch time (no lag); an epoch waits for the reading after its window."""
    fe = BarometerFrontEnd(BarometerConfig(window_s=0.25, wait_s=1.0, sigma_m=0.5))
    t0 = GpsTime(2100, 100.0)
    for i in range(-5, 3):
        fe.add(Barometer(t0.add(0.1 * i), 50.0 + 2.0 * 0.1 * i, 0.3))
    assert fe.settled(t0, t0.add(0.2)) is False  # the reading at +0.3 s has not come
    fe.add(Barometer(t0.add(0.3), 50.6, 0.3))
    assert fe.settled(t0, t0.add(0.3))
    value, sigma = fe.at(t0)
    assert value == pytest.approx(50.0, abs=1e-9) and sigma == 0.5
    assert fe.at(t0.add(5.0)) is None and fe.missed == 1  # nothing within the window
    assert BarometerFrontEnd(BarometerConfig()).settled(t0, t0.add(1.3))  # waited enough


def test_navigator_takes_barometer_messages_and_the_platform(tmp_path):
    from urbannav_gtsam.context import NavContext
    from urbannav_gtsam.navigator import Navigator
    from urbannav_gtsam.pipeline import message_kinds

    f = tmp_path / "pressure.csv"
    f.write_text("2100,10.0,55.0,0.3\n")
    cfg = load_config("gnss_fgo")
    nav = Navigator(cfg, NavContext(platform="uav", barometer=f))
    assert nav.platform == "uav" and nav.gate.max_h_mps == 40.0
    assert "baro" in message_kinds(cfg, nav)
    assert nav.push(Barometer(GpsTime(2100, 10.0), 55.0, 0.3)) is None
    assert nav.baro.readings == 1
    off = Navigator(
        cfg.model_copy(update={"barometer": BarometerConfig(enabled=False)}),
        NavContext(barometer=f),
    )
    assert off.baro is None and off.platform is None and "baro" not in message_kinds(cfg, off)
    car = Navigator(cfg.model_copy(update={"platform": "car"}), NavContext(platform="uav"))
    assert car.platform == "car" and car.gate.max_v_mps == 10.0

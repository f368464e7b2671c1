"""Metrics (metrics.json contract) and trajectory writers."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from urbannav_gtsam.datasets import make_open_sky_scenario
from urbannav_gtsam.geodesy import LocalFrame, ecef_to_lla, enu_rotation
from urbannav_gtsam.metrics import (
    ACCURACY_KEYS,
    beyond_sigma_share,
    compute_metrics,
    epoch_errors_enu,
    write_metrics,
)
from urbannav_gtsam.outputs import (
    CSV_HEADER,
    read_trajectory_csv,
    write_trajectory_csv,
    write_trajectory_tum,
)
from urbannav_gtsam.records import Estimate, Truth

CONTRACT_KEYS = [
    "dataset",
    "config",
    "epochs",
    "availability",
    "rmse_2d_m",
    "rmse_3d_m",
    "mean_2d_m",
    "median_2d_m",
    "p95_2d_m",
    "max_2d_m",
    "max_3d_m",
    "beyond_3sigma",
    "within_1sigma_enu",
    "error_over_sigma_rms_enu",
    "runtime_s",
    "realtime_factor",
    "regions",
]


@pytest.fixture(scope="module")
def truth() -> Truth:
    return make_open_sky_scenario(n_epochs=40, systems=("G",)).truth


def _estimates(
    truth: Truth, offset_enu=(0.0, 0.0, 0.0), time_jitter_s: float = 0.0
) -> list[Estimate]:
    out = []
    for _k, (t, p) in enumerate(zip(truth.times, truth.pos_ecef_m)):
        lat, lon, _ = ecef_to_lla(p)
        d = np.asarray(offset_enu, float) @ enu_rotation(float(lat), float(lon))
        out.append(
            Estimate(
                time=t,
                pos_ecef_m=p + d,
                vel_ecef_mps=np.zeros(3),
                sigma_enu_m=np.array([1.0, 2.0, 3.0]),
            )
        )
    return out


def _metrics(est, truth, **kw):
    base = dict(dataset="synthetic_open_sky", config="test", runtime_s=2.0, data_span_s=39.0)
    base.update(kw)
    return compute_metrics(est, truth, **base)


def test_perfect_estimate(truth: Truth) -> None:
    m = _metrics(_estimates(truth), truth)
    assert list(m) == CONTRACT_KEYS
    assert m["epochs"] == 40 and m["availability"] == 1.0
    for key in ACCURACY_KEYS:
        assert m[key] == pytest.approx(0.0, abs=1e-6)
    assert m["realtime_factor"] == pytest.approx(19.5)
    assert m["regions"] == {}
    assert m["within_1sigma_enu"] == [1.0, 1.0, 1.0]


def test_offset_estimate(truth: Truth) -> None:
    m = _metrics(_estimates(truth, (3.0, 4.0, 0.0)), truth)
    for key in ACCURACY_KEYS:
        assert m[key] == pytest.approx(5.0, abs=1e-6)
    m = _metrics(_estimates(truth, (3.0, 4.0, 12.0)), truth)
    assert m["rmse_2d_m"] == pytest.approx(5.0, abs=1e-6)
    assert m["rmse_3d_m"] == pytest.approx(13.0, abs=1e-6)
    err = epoch_errors_enu(_estimates(truth, (3.0, -4.0, 1.0)), truth)
    np.testing.assert_allclose(err, np.tile([3.0, -4.0, 1.0], (40, 1)), atol=1e-6)
    # sigmas 1 / 2 / 3 m: error / sigma is 3 / 2 / 4 on every epoch
    m = _metrics(_estimates(truth, (3.0, 4.0, 12.0)), truth)
    assert m["error_over_sigma_rms_enu"] == pytest.approx([3.0, 2.0, 4.0], abs=1e-6)


def test_interpolation_of_offset_time_tags(truth: Truth) -> None:
    # estimates at tags 3 ms late, positions exactly on the (smooth) truth path at those times
    from urbannav_gtsam.datasets import truth_at

    est = []
    for t in truth.times[:-1]:
        tt = t.add(0.003)
        est.append(Estimate(time=tt, pos_ecef_m=truth_at(truth, [tt])[0], vel_ecef_mps=np.zeros(3)))
    m = _metrics(est, truth)
    # the first truth epoch has only a later neighbour: nearest within tol (3 ms * 5 m/s = 1.5 cm)
    assert m["availability"] == pytest.approx(
        39 / 40
    )  # last epoch: 0.997 s beyond the last estimate
    # others are interpolated: only the kink of the piecewise-linear path remains (~1.5 mm),
    # versus 15 mm if the nearest estimate were taken as is
    assert m["max_2d_m"] < 0.02 and m["median_2d_m"] < 3e-3


def test_missing_estimates_reduce_availability(truth: Truth) -> None:
    est = _estimates(truth)
    kept = [e for k, e in enumerate(est) if not (10 <= k < 20)]  # a 10 s gap
    m = _metrics(kept, truth)
    assert m["availability"] == pytest.approx(30 / 40)
    assert m["rmse_2d_m"] == pytest.approx(0.0, abs=1e-6)
    # truth outside the estimate span is unavailable
    m = _metrics(est[5:], truth)
    assert m["availability"] == pytest.approx(35 / 40)
    # NaN estimates are ignored
    est_nan = _estimates(truth)
    est_nan[3] = Estimate(
        time=est_nan[3].time, pos_ecef_m=np.full(3, np.nan), vel_ecef_mps=np.zeros(3)
    )
    assert _metrics(est_nan, truth)["availability"] == pytest.approx(39 / 40)


def test_regions(truth: Truth) -> None:
    labelled = Truth(
        times=truth.times,
        pos_ecef_m=truth.pos_ecef_m,
        region=np.array(["open"] * 20 + ["canyon"] * 20),
    )
    est = _estimates(labelled, (3.0, 4.0, 0.0))[:30]
    m = _metrics(est, labelled)
    assert set(m["regions"]) == {"open", "canyon"}
    assert m["regions"]["open"]["availability"] == 1.0
    assert m["regions"]["canyon"]["availability"] == pytest.approx(0.5)
    assert m["regions"]["canyon"]["epochs"] == 20
    assert m["regions"]["open"]["rmse_2d_m"] == pytest.approx(5.0, abs=1e-6)


def test_no_estimates_gives_nulls(tmp_path: Path, truth: Truth) -> None:
    m = _metrics([], truth, runtime_s=0.0)
    assert m["availability"] == 0.0 and m["rmse_2d_m"] is None and m["realtime_factor"] is None
    path = write_metrics(tmp_path / "out" / "metrics.json", m)
    text = path.read_text()
    assert "NaN" not in text and "Infinity" not in text
    loaded = json.loads(text)
    assert loaded["rmse_2d_m"] is None and list(loaded) == CONTRACT_KEYS


def test_write_metrics_sanitises_nan(tmp_path: Path) -> None:
    path = write_metrics(
        tmp_path / "m.json",
        {"a": float("nan"), "b": np.float64(1.5), "c": {"d": np.inf}, "e": np.int64(3)},
    )
    assert json.loads(path.read_text()) == {"a": None, "b": 1.5, "c": {"d": None}, "e": 3}


# ----------------------------------------------------------------------------- writers


def test_trajectory_csv_roundtrip(tmp_path: Path, truth: Truth) -> None:
    est = _estimates(truth, (1.0, 2.0, 3.0))
    est[0] = Estimate(
        time=est[0].time.add(0.0034), pos_ecef_m=est[0].pos_ecef_m, vel_ecef_mps=np.zeros(3)
    )
    path = write_trajectory_csv(tmp_path / "a" / "b" / "traj.csv", est)
    lines = path.read_text().splitlines()
    assert lines[0] == CSV_HEADER
    assert len(lines) == 41
    fields = lines[1].split(",")
    assert len(fields) == len(CSV_HEADER.split(",")) and fields[1] == f"{est[0].time.tow:.6f}"
    assert fields[8] == "nan" and fields[11] == "fix"  # status ... (test_online_outputs.py)
    back = read_trajectory_csv(path)
    assert len(back) == 40
    for a, b in zip(est, back):
        assert a.time.week == b.time.week and abs(a.time.tow - b.time.tow) < 1e-6
        np.testing.assert_allclose(a.pos_ecef_m, b.pos_ecef_m, atol=1e-3)
    np.testing.assert_allclose(back[5].sigma_enu_m, [1.0, 2.0, 3.0])
    lat, _lon, h = (float(x) for x in lines[2].split(",")[5:8])
    lla = ecef_to_lla(est[1].pos_ecef_m)
    assert lat == pytest.approx(math.degrees(lla[0]), abs=1e-8) and h == pytest.approx(
        lla[2], abs=1e-3
    )


def test_trajectory_tum(tmp_path: Path, truth: Truth) -> None:
    est = _estimates(truth)
    origin = truth.pos_ecef_m[0]
    path = write_trajectory_tum(tmp_path / "x" / "traj.tum", est, origin)
    rows = np.loadtxt(path)
    assert rows.shape == (40, 8)
    # UNIX time: GPS seconds since the GPS epoch + its UNIX time - the GPS-UTC leap seconds
    unix0 = truth.times[0].week * 604800.0 + truth.times[0].tow + 315964800.0 - 18.0
    assert rows[0, 0] == pytest.approx(unix0, abs=1e-6)
    np.testing.assert_allclose(rows[:, 1:4], LocalFrame(origin).to_enu(truth.pos_ecef_m), atol=1e-4)
    np.testing.assert_allclose(rows[:, 4:], np.tile([0, 0, 0, 1], (40, 1)))
    assert path.read_text().splitlines()[1].split()[0].endswith(f"{truth.times[1].tow % 1:.6f}"[1:])


def test_beyond_3sigma_counts_any_axis_over_its_sigma(truth: Truth) -> None:
    """Sigmas (1, 2, 3) m: a 2.5 m east offset is within 3 sigma, a 3.5 m one is beyond on E only."""
    assert _metrics(_estimates(truth, offset_enu=(2.5, 0.0, 0.0)), truth)["beyond_3sigma"] == 0.0
    assert _metrics(_estimates(truth, offset_enu=(3.5, 0.0, 0.0)), truth)["beyond_3sigma"] == 1.0
    err = np.array([[0.0, 0.0, 10.0], [0.0, 0.0, 0.0], [np.nan] * 3, [1.0, 1.0, 1.0]])
    sig = np.array([[1.0, 1.0, 1.0], [1.0, 1.0, 1.0], [1.0] * 3, [np.nan, 1.0, 1.0]])
    assert (
        beyond_sigma_share(err, sig) == 0.5
    )  # the unavailable and the sigma-less epochs claim nothing
    assert beyond_sigma_share(err[2:3], sig[2:3]) is None

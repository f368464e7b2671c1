"""GNSS sensor faults on the synthetic scenario: the replay carries on and the error stays
within a stated bound. Each case: (fault, bound) as in the reliability issue's fault table."""

from __future__ import annotations

import numpy as np
import pytest

from urbannav_gtsam.config import load_config
from urbannav_gtsam.datasets.synthetic import SyntheticDataset
from urbannav_gtsam.geodesy import LocalFrame
from urbannav_gtsam.metrics import compute_metrics
from urbannav_gtsam.pipeline import Replay
from urbannav_gtsam.records import SPEED_OF_LIGHT

N = 150


def _replay(mutate):
    ds = SyntheticDataset(n_epochs=N)
    mutate(ds)
    cfg = load_config("gnss_fgo")
    cfg.fgo.batch.executor = "inline"
    res = Replay(ds, cfg).run()
    m = compute_metrics(
        res.estimates, ds.truth, dataset="s", config="c", runtime_s=1.0, data_span_s=1.0
    )
    online = compute_metrics(
        res.online, ds.truth, dataset="s", config="c", runtime_s=1.0, data_span_s=1.0
    )
    return ds, res, m, online


def _outage(ds):  # 60 s without any GNSS epoch
    ds.gnss_epochs = ds.gnss_epochs[:50] + ds.gnss_epochs[110:]


def _few(ds):  # 20 s with fewer than 4 satellites
    for k in range(50, 70):
        ds.gnss_epochs[k] = ds.gnss_epochs[k].select(np.arange(len(ds.gnss_epochs[k])) < 3)


def _clock_jump(ds):  # the receiver clock steps by 1 ms and stays there
    for k in range(75, N):
        ds.gnss_epochs[k].pseudorange_m = ds.gnss_epochs[k].pseudorange_m + SPEED_OF_LIGHT * 1e-3


def _dup_out_of_order(ds):
    e = ds.gnss_epochs
    ds.gnss_epochs = e[:60] + [e[59], e[58]] + e[60:]


def _nan_absurd(ds):
    for k in range(40, 45):
        p = ds.gnss_epochs[k].pseudorange_m.copy()
        p[0], p[1], p[2] = np.nan, 1e12, -5.0
        ds.gnss_epochs[k].pseudorange_m = p


def _all_nlos(ds):  # 20 s where every satellite carries a 30-150 m excess path
    rng = np.random.default_rng(1)
    for k in range(60, 80):
        ep = ds.gnss_epochs[k]
        ep.pseudorange_m = ep.pseudorange_m + rng.uniform(30, 150, len(ep))


def test_no_fault_reference():
    _, _, m, online = _replay(lambda ds: None)
    assert m["availability"] == 1.0 and m["max_2d_m"] < 1.0 and online["max_2d_m"] < 1.5


def test_gnss_outage_60s():
    """No estimate inside the outage (nothing to estimate from); the replay restarts after it."""
    _, res, m, _ = _replay(_outage)
    assert m["availability"] == pytest.approx((N - 60) / N, abs=0.01)
    assert m["max_2d_m"] < 1.0 and len(res.estimators) == 2


def test_fewer_than_four_satellites():
    """Epochs with 1-3 satellites still add them: full availability, honest growing sigma."""
    ds, res, m, _online = _replay(_few)
    assert m["availability"] == 1.0 and m["max_2d_m"] < 5.0
    assert res.faults["epochs with fewer than 4 satellites (motion model carries them)"] == 20
    frame = LocalFrame(ds.origin_ecef_m)
    for k in range(50, 70):
        err = frame.to_enu(res.online[k].pos_ecef_m) - frame.to_enu(ds.truth.pos_ecef_m[k])
        assert np.linalg.norm(err[:2]) < 3.0 * np.linalg.norm(res.online[k].sigma_enu_m[:2]) + 1.0


def test_receiver_clock_jump_1ms():
    _, res, m, online = _replay(_clock_jump)
    assert m["max_2d_m"] < 1.0 and online["max_2d_m"] < 1.5
    assert res.estimators[0].faults.get("clock_jumps") == 1


def test_duplicated_and_out_of_order_epochs():
    _, res, m, _ = _replay(_dup_out_of_order)
    assert len(res.skipped) == 2 and all("does not increase" in r for _, r in res.skipped)
    assert m["max_2d_m"] < 1.0


def test_nan_and_absurd_pseudoranges(caplog):
    _, res, m, online = _replay(_nan_absurd)
    assert m["max_2d_m"] < 1.0 and online["max_2d_m"] < 1.5
    # each dropped measurement counted once, however many fix passes saw it
    assert (
        res.faults["dropped: absurd_pseudorange"] == 10
        and res.faults["dropped: nan_measurement"] == 5
    )
    assert any("outside" in r.getMessage() for r in caplog.records)


def test_every_satellite_nlos_for_20s():
    _, res, m, online = _replay(_all_nlos)
    assert m["max_2d_m"] < 1.0 and online["max_2d_m"] < 10.0
    assert res.faults["epochs with most pseudoranges rejected as outliers"] == 20

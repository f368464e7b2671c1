"""The streaming core: messages pushed by hand into a Navigator give what Replay gives; a late
scan is buffered and applied; the streamed LiDAR sources answer like their whole-recording ones."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from urbannav_gtsam import Navigator, load_config, open_dataset
from urbannav_gtsam.pipeline import Replay
from urbannav_gtsam.records import GnssEpoch, GpsTime


@pytest.fixture(scope="module")
def flight45(tmp_path_factory) -> Path:
    """A 45 s simulated flight with LiDAR scans (10 Hz) and a compass (a few seconds to make)."""
    from urbannav_gtsam.sim import SimConfig, simulate

    out = tmp_path_factory.mktemp("flight45") / "flight"
    simulate(out, SimConfig(seed=0, duration_s=45.0))
    return out


def _full_one_pass():
    """The full fusion (KISS-ICP, keyframes, walls, map matching, loop closure, NLOS), one pass:
    no map pass, and no smoothed-heading pass with the compass bias smoothed over the first."""
    cfg = load_config("full")
    return cfg.model_copy(
        update={
            "nlos": cfg.nlos.model_copy(update={"smoothed_passes": 0}),
            "lidar": cfg.lidar.model_copy(update={"heading_smoothed_pass": False}),
        }
    )


def _time(msg) -> float:
    return msg.time.total_seconds if hasattr(msg, "time") else msg.week * 604800.0 + msg.tow


def _positions(estimates) -> np.ndarray:
    return np.array([e.pos_ecef_m for e in estimates])


def test_pushing_messages_by_hand_gives_the_replay_estimates(flight45):
    """The embedding loop of the README gives Replay's online and final estimates within 1 mm,
    and an estimate comes out while the flight is still being pushed (nothing precomputed)."""
    cfg = _full_one_pass()
    ds = open_dataset(flight45, systems=tuple(cfg.gnss.systems))
    replayed = Replay(ds, cfg).run()

    nav = Navigator(cfg, ds.context)
    first_at = None
    for k, msg in enumerate(ds.messages()):
        if nav.push(msg) is not None and first_at is None:
            first_at = k
    result = nav.finish()
    assert first_at is not None and first_at < 100  # within the first seconds of messages
    assert len(result.online) == len(replayed.online) > 30
    assert [e.time for e in result.online] == [e.time for e in replayed.online]
    assert np.abs(_positions(result.online) - _positions(replayed.online)).max() < 1e-3
    assert np.abs(_positions(result.estimates) - _positions(replayed.estimates)).max() < 1e-3
    assert result.stats["map_matching"]["accepted"] > 0
    assert nav.estimate() is result.online[-1] and nav.covariance().shape == (3, 3)


def test_late_lidar_messages_are_buffered_and_applied(flight45):
    """Scans and compass readings that arrive 0.7 s late (stamped before GNSS epochs already
    pushed) are applied, not dropped: the estimates equal those of the time-ordered stream."""
    cfg = load_config("lidar_gnss")
    ds = open_dataset(flight45, systems=tuple(cfg.gnss.systems))
    in_order = list(ds.messages())
    late = sorted(
        in_order,
        key=lambda m: (_time(m) + (0.0 if isinstance(m, GnssEpoch) else 0.7), _time(m)),
    )
    assert late != in_order

    def run(messages):
        nav = Navigator(cfg, ds.context)
        waited, published_by_lidar = 0, 0
        for msg in messages:
            est = nav.push(msg)
            waited = max(waited, nav.pending)
            published_by_lidar += est is not None and not isinstance(msg, GnssEpoch)
        return nav.finish(), waited, published_by_lidar

    ref, _, _ = run(in_order)
    got, waited, by_lidar = run(late)
    assert waited >= 1 and by_lidar > 10  # epochs waited for their scans, then came out
    assert ref.stats["lidar_faults"] == got.stats["lidar_faults"]
    assert [e.time for e in got.online] == [e.time for e in ref.online]
    assert np.abs(_positions(got.online) - _positions(ref.online)).max() < 1e-3


def test_streamed_lidar_sources_answer_like_the_whole_recording(flight45):
    """KISS-ICP fed scan by scan, and the compass fed reading by reading, answer as the
    whole-recording KISS-ICP and compass file do wherever they are settled."""
    from urbannav_gtsam.lidar.compass import CompassFile
    from urbannav_gtsam.lidar.icp_odometry import IcpConfig, SegmentedOdometry, kiss_icp_odometry
    from urbannav_gtsam.lidar.scan_files import open_scan_source
    from urbannav_gtsam.lidar.streaming import KissIcpOdometry, StreamedHeading

    ds = open_dataset(flight45)
    scans = list(open_scan_source(ds.lidar_scans))
    segments, _ = kiss_icp_odometry(scans, IcpConfig())
    whole = SegmentedOdometry(segments)
    streamed = KissIcpOdometry(IcpConfig())
    t1 = whole.segments[0].ref.add(1.0)  # a second into the first segment
    checked = 0
    for scan in scans:
        streamed.add_scan(scan)
        now = GpsTime(scan.week, scan.tow)
        t = now.add(-0.6)
        if t - t1 > 0 and streamed.settled(t, now) and whole.covers(t1, t):
            assert streamed.covers(t1, t)
            np.testing.assert_allclose(streamed.delta(t1, t)[0], whole.delta(t1, t)[0], atol=1e-9)
            checked += 1
    assert checked > 50
    assert not streamed.add_scan(scans[-50])  # out of order: counted, not registered
    assert streamed.report.skipped["not after the last scan registered"] == 1

    compass = CompassFile(ds.compass)
    heading = StreamedHeading()
    assert not heading.covers(compass.ref)
    from urbannav_gtsam.datasets.base import _heading_messages

    for h in _heading_messages(ds.compass):
        heading.add_heading(h)
    for s in np.linspace(0.0, 40.0, 17):
        t = compass.ref.add(float(s))
        assert heading.heading_enu(t) == pytest.approx(compass.heading_enu(t), abs=1e-9)


def test_a_message_of_no_known_kind_is_a_type_error(flight45):
    ds = open_dataset(flight45)
    nav = Navigator(load_config("gnss_fgo"), ds.context)
    with pytest.raises(TypeError, match="GnssEpoch"):
        nav.push("not a message")
    assert [type(m).__name__ for m in ds.messages(["gnss"])][:1] == ["GnssEpoch"]
    gnss = ds.messages(["gnss"])
    assert len(list(gnss)) == len(list(gnss)) == len(ds)  # iterable more than once
    with pytest.raises(ValueError, match="unknown message kinds"):
        ds.messages(["imu"])

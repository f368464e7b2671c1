"""Crash-safe outputs: a killed replay leaves a valid partial trajectory; Ctrl-C stops cleanly
and still writes metrics for what was processed; final files are replaced atomically."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

from urbannav_gtsam.outputs import CSV_HEADER, atomic_write_text, read_trajectory_csv

SCRIPT = textwrap.dedent("""
    import signal
    import sys
    # a shell running the suite in the background starts it with SIGINT ignored, and children
    # inherit that; the test is about a Ctrl-C from a terminal, so restore the default handler
    signal.signal(signal.SIGINT, signal.default_int_handler)
    from pathlib import Path
    from urbannav_gtsam.config import load_config
    from urbannav_gtsam.datasets.synthetic import SyntheticDataset
    from urbannav_gtsam.outputs import LiveTrajectoryWriter
    from urbannav_gtsam.pipeline import Replay
    from urbannav_gtsam.results import write_outputs
    out = Path(sys.argv[1])
    ds = SyntheticDataset(n_epochs=3000)
    cfg = load_config("gnss_fgo_lm")
    r = Replay(ds, cfg, sinks=[LiveTrajectoryWriter(out / "trajectory_online.csv")])
    print("started", flush=True)
    res = r.run()
    write_outputs(res, ds, cfg, out)
    print("done", res.interrupted, len(res.estimates), flush=True)
""")


def _start(tmp_path: Path) -> subprocess.Popen:
    proc = subprocess.Popen(
        [sys.executable, "-c", SCRIPT, str(tmp_path)], stdout=subprocess.PIPE, text=True
    )
    assert proc.stdout.readline().strip() == "started"
    live = tmp_path / "trajectory_online.csv"
    deadline = time.time() + 60
    while time.time() < deadline and (not live.exists() or live.read_text().count("\n") < 61):
        time.sleep(0.1)
    return proc


def test_sigkill_leaves_a_valid_partial_trajectory(tmp_path):
    proc = _start(tmp_path)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    rows = read_trajectory_csv(tmp_path / "trajectory_online.csv")
    assert 50 <= len(rows) < 3000
    assert not (tmp_path / "metrics.json").exists()


def test_ctrl_c_stops_cleanly_and_writes_metrics(tmp_path):
    proc = _start(tmp_path)
    proc.send_signal(signal.SIGINT)
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 0, out
    assert out.split()[-3:-1] == ["done", "True"]
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["epochs"] > 0 and m["availability"] < 1.0 and m["faults"].get("interrupted") == 1
    assert len(read_trajectory_csv(tmp_path / "trajectory.csv")) == int(out.split()[-1])


def test_atomic_write_replaces_whole_files(tmp_path):
    p = tmp_path / "x.csv"
    atomic_write_text(p, "old\n")
    atomic_write_text(p, CSV_HEADER + "\n")
    assert p.read_text() == CSV_HEADER + "\n" and not list(tmp_path.glob(".x.csv.*"))


def test_reader_skips_a_cut_last_line(tmp_path):
    p = tmp_path / "t.csv"
    p.write_text(
        CSV_HEADER
        + "\n"
        + "2051,1.000000,-2418293.259,5385974.000,2405184.731,22.3,114.18,10.0,1,1,1\n2051,2.0"
    )
    assert len(read_trajectory_csv(p)) == 1


def test_ctrl_c_waits_for_the_message_being_pushed():
    """A SIGINT that arrives while a message is pushed is raised at the next check, not inside
    the push (where it could leave an epoch half-added to the graph)."""
    import os

    import pytest

    from urbannav_gtsam.interrupts import BetweenMessages

    old = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        pushed = []
        with pytest.raises(KeyboardInterrupt), BetweenMessages() as signals:
            for i in range(3):
                os.kill(os.getpid(), signal.SIGINT)  # delivered "inside the push"
                pushed.append(i)
                signals.check()
        assert pushed == [0]
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    finally:
        signal.signal(signal.SIGINT, old)

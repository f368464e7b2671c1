"""The simulated scenario as a whole: determinism, what each region is like, the same data through
our single-point solver and RTKLIB's, the replay's region and NLOS metrics, and CLI errors."""

from __future__ import annotations

import csv
import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from urbannav_gtsam.cli import app
from urbannav_gtsam.config import load_config
from urbannav_gtsam.datasets import open_dataset
from urbannav_gtsam.datasets.truth import read_truth, truth_at
from urbannav_gtsam.geodesy import LocalFrame, ecef_to_lla, lla_to_ecef
from urbannav_gtsam.pipeline import Replay
from urbannav_gtsam.records import GpsTime
from urbannav_gtsam.results import write_outputs
from urbannav_gtsam.sim import SimConfig, simulate
from urbannav_gtsam.sim.scenario import LidarSimSettings


def _files(folder: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()
    }


def test_same_seed_gives_byte_identical_outputs(tmp_path):
    """Every file (RINEX, truth, labels, scans, compass, scenario.json) is a function of the seed."""
    cfg = SimConfig(seed=7, duration_s=25.0, lidar=LidarSimSettings(rate_hz=2.0))
    simulate(tmp_path / "a", cfg)
    simulate(tmp_path / "b", cfg)
    a, b = _files(tmp_path / "a"), _files(tmp_path / "b")
    assert set(a) == set(b) and "lidar/scans_00000.npz" in a and "gnss/sim.obs" in a
    assert [k for k in a if a[k] != b[k]] == []
    simulate(tmp_path / "c", cfg.model_copy(update={"seed": 8}))
    assert _files(tmp_path / "c")["gnss/sim.obs"] != a["gnss/sim.obs"]


def _meta(folder: Path) -> dict:
    return json.loads((folder / "scenario.json").read_text())


def test_default_scenario_regions(default_scenario):
    """The issue's region requirements: a realistic NLOS share in the canyon, fewer than four
    satellites all through the denied stretch (at least 60 s), an open start, 20-30k point scans
    in the city, and a flight that returns past its start."""
    meta = _meta(default_scenario)
    reg = meta["regions"]
    assert reg["friendly"]["nlos_share"] < 0.02 and reg["friendly"]["measured_min"] >= 8
    assert 0.2 <= reg["challenged"]["nlos_share"] <= 0.5
    assert (
        reg["denied"]["epochs"] >= 60 and reg["denied"]["epochs_below_4"] == reg["denied"]["epochs"]
    )
    lidar = meta["lidar"]["mean_points_per_scan_by_region"]
    assert 20_000 <= lidar["challenged"] <= 30_000 and 20_000 <= lidar["denied"] <= 30_000
    assert meta["simulated"] is True
    truth = read_truth(default_scenario / "groundtruth" / "truth_llh.csv")
    frame = LocalFrame(truth.pos_ecef_m[0])
    enu = frame.to_enu(truth.pos_ecef_m)
    late = np.arange(len(enu)) > 200
    assert np.min(np.hypot(*enu[late, :2].T)) < 15.0


def test_default_scenario_labels_match_observations(default_scenario):
    """satellites.csv agrees with the RINEX file: measured rows are the observed satellites,
    blocked ones are never measured, NLOS errors equal their excess path."""
    ds = open_dataset(default_scenario)
    observed = {
        (e.time.week, round(e.time.tow, 3), str(s)) for e in ds.gnss_epochs for s in e.sat_id
    }
    measured = set(ds.satellite_truth)
    assert observed == measured
    with open(default_scenario / "groundtruth" / "satellites.csv") as fh:
        rows = list(csv.DictReader(fh))
    nlos = [r for r in rows if r["label"] == "nlos" and r["measured"] == "1"]
    assert nlos and all(float(r["excess_m"]) > 0 and r["error_m"] == r["excess_m"] for r in nlos)
    assert all(r["measured"] == "0" for r in rows if r["label"] == "blocked")
    systems = {s[0] for (_, _, s) in measured}
    assert systems == {"G", "C", "E"}  # Galileo goes through the reader too


def _friendly_rmse(estimates_llh: list[tuple[GpsTime, np.ndarray]], truth) -> float:
    region = dict(zip([(t.week, round(t.tow)) for t in truth.times], truth.region))
    err = []
    for t, pos in estimates_llh:
        if region.get((t.week, round(t.tow))) != "friendly":
            continue
        ref = truth_at(truth, [t])[0]
        if np.all(np.isfinite(ref)):
            e = LocalFrame(ref).to_enu(pos[None])[0]
            err.append(np.hypot(e[0], e[1]))
    assert len(err) > 150
    return float(np.sqrt(np.mean(np.square(err))))


def test_open_region_single_point_fixes_ours(default_scenario, tmp_path):
    """Our single-point fixes (WLS) from the simulated RINEX: about a metre in the open."""
    ds = open_dataset(default_scenario)
    cfg = load_config("gnss_wls")
    result = Replay(ds, cfg).run()
    metrics = write_outputs(result, ds, cfg, tmp_path)
    assert metrics["regions"]["friendly"]["rmse_2d_m"] < 2.0
    assert metrics["regions"]["friendly"]["availability"] == pytest.approx(1.0)


@pytest.mark.skipif(shutil.which("rnx2rtkp") is None, reason="RTKLIB's rnx2rtkp is not installed")
def test_open_region_single_point_fixes_rnx2rtkp(default_scenario, tmp_path):
    """RTKLIB reads the simulated RINEX too, and its single-point fixes are good in the open."""
    conf = tmp_path / "spp.conf"
    conf.write_text(
        "pos1-posmode=single\npos1-ionoopt=brdc\npos1-tropopt=saas\npos1-navsys=45\npos1-elmask=10\n"
        "out-solformat=llh\nout-timesys=gpst\nout-timeform=tow\n"
    )
    pos = tmp_path / "spp.pos"
    gnss = default_scenario / "gnss"
    subprocess.run(
        ["rnx2rtkp", "-k", str(conf), "-o", str(pos), str(gnss / "sim.obs"), str(gnss / "sim.nav")],
        check=True,
        capture_output=True,
        timeout=120,
    )
    sols = []
    for line in pos.read_text().splitlines():
        if line.startswith("%") or not line.strip():
            continue
        f = line.split()
        sols.append(
            (
                GpsTime(int(f[0]), float(f[1])),
                lla_to_ecef(np.radians(float(f[2])), np.radians(float(f[3])), float(f[4])),
            )
        )
    truth = read_truth(default_scenario / "groundtruth" / "truth_llh.csv")
    assert _friendly_rmse(sols, truth) < 2.0


def test_simulate_cli_writes_a_replayable_folder(tmp_path):
    out = tmp_path / "sim"
    result = CliRunner().invoke(
        app, ["simulate", "--out", str(out), "--duration", "30", "--no-lidar", "--seed", "2"]
    )
    assert result.exit_code == 0, result.output
    assert "| friendly |" in result.output
    replay = CliRunner().invoke(
        app,
        [
            "replay",
            str(out),
            "--config",
            "gnss_fgo",
            "--out",
            str(tmp_path / "run"),
            "--no-progress",
        ],
    )
    assert replay.exit_code == 0, replay.output
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["availability"] == pytest.approx(1.0) and metrics["rmse_2d_m"] < 2.0


def test_simulate_cli_bad_inputs_exit_2(tmp_path):
    bad = tmp_path / "city.kml"
    bad.write_text("<kml><Document><Placemark>")
    path = tmp_path / "path.csv"
    path.write_text("2400,266400,22.3,114.17,50\n2400,266401,22.3,114.17,50\n")
    result = CliRunner().invoke(
        app, ["simulate", "--out", str(tmp_path / "o"), "--city", str(bad), "--path", str(path)]
    )
    assert result.exit_code == 2 and "city.kml" in result.output
    far = tmp_path / "far.csv"
    far.write_text("2400,266400,22.40,114.17,50\n2400,266401,22.40,114.1701,50\n")
    result = CliRunner().invoke(
        app, ["simulate", "--out", str(tmp_path / "o"), "--path", str(far), "--no-lidar"]
    )
    assert result.exit_code == 2 and "leaves the building map" in result.output


def test_simulate_real_plateau_city_along_a_path_file(shared_data, tmp_path):
    """Any building file works as the city: real PLATEAU Shibuya buildings, a CSV path along the
    longest free street at 30 m; regions then come from what the sky allowed."""
    gpkg = shared_data / "plateau_shibuya" / "shibuya_buildings.gpkg"
    if not gpkg.is_file():
        pytest.skip(f"{gpkg} not found")
    from urbannav_gtsam.maps import BuildingMap
    from urbannav_gtsam.maps.readers import read_buildings
    from urbannav_gtsam.sim.path import free_street

    cents = np.array(
        [
            [b.footprint_lonlat.centroid.x, b.footprint_lonlat.centroid.y]
            for b in read_buildings(gpkg)
        ]
    )
    lon, lat = np.median(cents, axis=0)
    origin = lla_to_ecef(np.radians(lat), np.radians(lon), 5.0)
    bmap = BuildingMap.from_file(
        gpkg, origin, ground_height_m=5.0, crop_radius_m=None, use_cache=False
    )
    north, e0, e1 = free_street(bmap, 30.0)
    assert e1 - e0 > 150.0
    frame = LocalFrame(origin)
    t = np.arange(0.0, (e1 - e0 - 10.0) / 5.0)
    enu = np.column_stack([e0 + 5.0 + 5.0 * t, np.full_like(t, north), np.full_like(t, 30.0)])
    lla = ecef_to_lla(frame.to_ecef(enu))
    path = tmp_path / "street.csv"
    path.write_text(
        "".join(
            f"2400,{266400 + k:.1f},{np.degrees(p[0]):.9f},{np.degrees(p[1]):.9f},{p[2]:.3f}\n"
            for k, p in enumerate(lla)
        )
    )
    out = tmp_path / "shibuya"
    summary = simulate(out, SimConfig(lidar=LidarSimSettings(rate_hz=1.0)), city=gpkg, path=path)
    assert summary.epochs == len(t) and (out / "buildings" / gpkg.name).is_file()
    ds = open_dataset(out)
    assert ds.truth.region is not None and set(ds.truth.region) <= {
        "friendly",
        "challenged",
        "denied",
    }
    assert sum(len(e) for e in ds.gnss_epochs) > 4 * len(ds.gnss_epochs)


def test_time_tags_agree_with_the_pseudoranges_as_written(tmp_path):
    """A receiver clock drifting 2e-7 s/s (60 m/s of range) crosses six microseconds in 30 s:
    the written tags must still agree with the pseudoranges. (Up to simulator v6 the tags
    followed the clock, rounded to the 1 us a datetime holds, and every satellite's range
    stepped by 300 m at each crossing: seed 1's flight lost all its pseudoranges for 90 s.)"""
    cfg = SimConfig(seed=0, duration_s=30.0)
    cfg.lidar.enabled = False
    cfg.gnss.clock_drift0_sps = 2e-7  # 1-sigma of the initial drift [s/s]
    simulate(tmp_path / "sim", cfg)
    ds = open_dataset(tmp_path / "sim")
    run = load_config("gnss_fgo")
    metrics = write_outputs(Replay(ds, run).run(), ds, run, tmp_path / "run")
    assert "epochs with most pseudoranges rejected as outliers" not in metrics["faults"]
    assert metrics["rmse_2d_m"] < 1.5

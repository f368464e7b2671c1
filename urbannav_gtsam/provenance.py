"""What the estimator consumed, and whether the truth was among it (run.json / metrics.json).

Built from what a replay actually resolved (its front-ends' objects, not the config's ``auto``):

* ``inputs``: ``gnss``, ``heading``, ``odometry``, ``scans``, ``buildings``, ``barometer`` (each
  None when not used, else ``{"kind", "file", "detail"}``) and ``calibration`` (name -> ``{"kind", "value",
  "unit", "method", "source", "details"}``);
* ``truth_in_loop``: True when any input is of kind ``derived_from_truth``;
* ``truth_use``: how the truth file is used besides scoring, none of it by the estimator (the
  replay window and the local frame's anchor).

Kinds: ``recorded`` (a sensor of the drive), ``simulated`` (the simulator's sensors, made from its
own true world), ``estimated_online`` (estimated from the data by this run: the heading aligned
to GNSS, KISS-ICP odometry, a calibration from the calibration pass), ``derived_from_truth``
(made from the truth: the oracle heading), and for constants ``cited`` (a published relation)
and ``configured`` (a number in the config or a calibration file, taken as given).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

KINDS = (
    "recorded",
    "simulated",
    "estimated_online",
    "derived_from_truth",
    "cited",
    "configured",
)

#: Calibration ``method`` -> provenance kind.
_METHOD_KIND = {
    "estimated_from_data": "estimated_online",
    "calibration_file": "configured",
    "config": "configured",
    "cited": "cited",
    "dataset": "recorded",
    "oracle": "derived_from_truth",
    "none": "configured",
}


def _data_kind(dataset) -> str:
    """``simulated`` for the simulator's folders and the built-in synthetic scenario, else
    ``recorded``."""
    from .datasets.simulated import SimulatedDataset
    from .datasets.synthetic import SyntheticDataset

    return "simulated" if isinstance(dataset, (SimulatedDataset, SyntheticDataset)) else "recorded"


def _entry(kind: str, file: Any = None, detail: str = "") -> dict:
    if kind not in KINDS:
        raise ValueError(f"provenance kind {kind!r} not one of {KINDS}")
    if isinstance(file, (list, tuple)):
        file = [str(f) for f in file]
    elif file is not None:
        file = str(file)
    return {"kind": kind, "file": file, "detail": detail}


def building_height_datum(cfg, dataset):
    """The building file's height datum to the WGS84 ellipsoid [m] as a ``CalibrationValue``:
    ``nlos.height_offset_m`` when set, else the dataset's cited relation
    (``building_height_offset_m``, e.g. UrbanNav HK: the EGM2008 geoid undulation)."""
    from .lidar.self_calibration import CalibrationValue

    if cfg.nlos.height_offset_m is not None:
        return CalibrationValue(
            float(cfg.nlos.height_offset_m), "m", "config", "nlos.height_offset_m"
        )
    value = float(getattr(dataset, "building_height_offset_m", 0.0) or 0.0)
    source = str(getattr(dataset, "building_height_source", "") or "")
    return CalibrationValue(value, "m", "cited" if value != 0.0 else "dataset", source)


def calibration_entry(value) -> dict:
    """One ``CalibrationValue`` as an ``inputs.calibration`` entry (with its kind)."""
    d = value.as_dict()
    return {"kind": _METHOD_KIND.get(value.method, "configured"), **d}


def _heading_entry(compass, dataset) -> dict:
    from .lidar.compass import CompassFile, SimulatedCompass
    from .lidar.compass_bias import GnssCalibratedCompass, SmoothedCompassBias
    from .lidar.heading_alignment import GnssAlignedHeading, SmoothedGnssHeading
    from .lidar.streaming import StreamedHeading

    raw, learnt = compass, ""  # a HeadingMonitor, a GnssCalibratedCompass wrap the compass
    while getattr(raw, "compass", None) is not None:
        if isinstance(raw, (GnssCalibratedCompass, SmoothedCompassBias)):
            learnt = "; its bias learnt online from the GNSS Doppler direction of travel"
        raw = raw.compass
    if isinstance(raw, (GnssAlignedHeading, SmoothedGnssHeading)):
        return _entry("estimated_online", None, raw.description)
    if isinstance(raw, SimulatedCompass):
        return _entry("derived_from_truth", getattr(raw, "truth_file", None), raw.description)
    if isinstance(
        raw, (CompassFile, StreamedHeading)
    ):  # read whole, or streamed as Heading messages
        return _entry(
            _data_kind(dataset), getattr(raw, "path", None), "the dataset's compass file" + learnt
        )
    return _entry(
        "derived_from_truth" if getattr(raw, "simulated", False) else _data_kind(dataset),
        None,
        str(getattr(raw, "description", type(raw).__name__)) + learnt,
    )


def replay_provenance(
    dataset, cfg, lidar=None, nlos=None, map_frontend=None, barometer=None
) -> dict:
    """``{"inputs": ..., "truth_in_loop": ..., "truth_use": ...}`` of a replay set up with these
    front-ends (``pipeline.LidarInputs`` or None, ``NlosStage`` or None, the map-matching
    front-end or None, the barometer file the estimator read or None); see the module
    docstring."""
    kind = _data_kind(dataset)
    obs = getattr(dataset, "obs_paths", None) or getattr(dataset, "path", None)
    inputs: dict[str, Any] = {
        "gnss": _entry(kind, obs, "pseudoranges, Doppler, C/N0 and broadcast ephemeris"),
        "heading": None,
        "odometry": None,
        "scans": None,
        "buildings": None,
        "barometer": None,
        "calibration": {},
    }
    if barometer is not None:
        inputs["barometer"] = _entry(
            kind, barometer, "pressure altitude: height factor, its bias estimated online"
        )
    if lidar is not None:
        inputs["heading"] = _heading_entry(lidar.compass, dataset)
        source = getattr(lidar.odometry, "source", None)
        if lidar.kind == "kiss_icp":
            inputs["odometry"] = _entry(
                "estimated_online",
                getattr(dataset, "lidar_scans", None),
                "KISS-ICP on the raw scans",
            )
            inputs["scans"] = _entry(kind, getattr(dataset, "lidar_scans", None), "raw scans")
        else:
            inputs["odometry"] = _entry(kind, source, "precomputed LiDAR odometry poses")
        if lidar.scans is not None:
            inputs["scans"] = _entry(kind, lidar.scans, "raw scans (map matching, loop closure)")
        for name, value in lidar.calibration.items():
            inputs["calibration"][name] = calibration_entry(value)
    if nlos is not None or map_frontend is not None:
        path = cfg.nlos.buildings or getattr(dataset, "buildings", None)
        inputs["buildings"] = _entry(
            kind if cfg.nlos.buildings is None else "recorded",
            Path(path) if path is not None else None,
            "3D building model",
        )
        datum = getattr(nlos, "height_datum", None) if nlos is not None else None
        if datum is None:
            datum = building_height_datum(cfg, dataset)
        inputs["calibration"]["building_height_offset_m"] = calibration_entry(datum)
    in_loop = any(
        e is not None and e.get("kind") == "derived_from_truth"
        for k, e in inputs.items()
        if k != "calibration"
    ) or any(e["kind"] == "derived_from_truth" for e in inputs["calibration"].values())
    truth = getattr(dataset, "truth", None)
    use = []
    if truth is not None and len(truth):
        if cfg.dataset.clip_to_truth:
            use.append(
                "replay window: GNSS epochs within the truth's time span + margin (times only)"
            )
        origin = getattr(dataset, "origin_ecef_m", None)
        if origin is not None and np.allclose(origin, truth.pos_ecef_m[0], atol=1e-3):
            use.append("local frame anchor: the first truth point (a frame origin, no measurement)")
    return {"inputs": inputs, "truth_in_loop": bool(in_loop), "truth_use": use}


def truth_banner(provenance: dict | None) -> str | None:
    """The one-line CLI banner of a run with the truth in the loop, else None."""
    if not provenance or not provenance.get("truth_in_loop"):
        return None
    what = [
        name
        for name, e in (provenance.get("inputs") or {}).items()
        if name != "calibration" and e and e.get("kind") == "derived_from_truth"
    ] + [
        f"calibration.{name}"
        for name, e in ((provenance.get("inputs") or {}).get("calibration") or {}).items()
        if e.get("kind") == "derived_from_truth"
    ]
    return (
        f"TRUTH IN THE LOOP: {', '.join(what)} derived from the truth (an oracle run: its errors are not "
        "a navigation result)"
    )

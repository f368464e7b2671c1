"""The one place where GTSAM keys are named, so the estimator and the tests agree.

Per epoch k: ``X(k)`` ECEF position [m] (Point3), ``V(k)`` ECEF velocity [m/s] (Point3),
``B(system, k)`` receiver clock bias of one GNSS system [s] (double), ``D(k)`` receiver clock
drift [m/s] (double; shared by all systems: one oscillator), ``H(k)`` barometer bias [m] (double;
pressure altitude minus ellipsoidal height), ``M(k)`` the building map's error at a map-matched
epoch [m] (Point3, ECEF: true position minus the position the map gives), ``Y(k)`` the heading
correction of the odometry step starting at epoch k [rad] (double; CCW about Up: the step's true
ENU direction is the one the heading gave turned by it).
"""

from __future__ import annotations

import gtsam

_CLOCK_CHARS = {"G": "g", "C": "c", "E": "e", "R": "r", "J": "j"}
_POINT3_CHARS = "xvm"  # the keys whose values are Point3 (the others are doubles)


def X(k: int) -> int:
    """Key of the ECEF position [m] at epoch k."""
    return gtsam.symbol("x", k)


def V(k: int) -> int:
    """Key of the ECEF velocity [m/s] at epoch k."""
    return gtsam.symbol("v", k)


def B(system: str, k: int) -> int:
    """Key of the receiver clock bias [s] of ``system`` ('G', 'C', 'E', 'R', 'J') at epoch k."""
    try:
        return gtsam.symbol(_CLOCK_CHARS[system], k)
    except KeyError as exc:
        raise ValueError(
            f"unknown GNSS system {system!r}; expected one of {sorted(_CLOCK_CHARS)}"
        ) from exc


def D(k: int) -> int:
    """Key of the receiver clock drift [m/s] at epoch k."""
    return gtsam.symbol("d", k)


def H(k: int) -> int:
    """Key of the barometer bias [m] (reading minus height) at epoch k."""
    return gtsam.symbol("h", k)


def M(k: int) -> int:
    """Key of the map correction at map-matched epoch k: true ECEF position minus the position
    the building map gives there [m] (the map's footprint error, ``map_correction``)."""
    return gtsam.symbol("m", k)


def Y(k: int) -> int:
    """Key of the heading correction [rad, CCW about Up] of the odometry step from epoch k: what
    the heading the step was turned to ENU with lacks (``factors.odometry``)."""
    return gtsam.symbol("y", k)


def is_point3(key: int) -> bool:
    """True for the Point3 keys (position, velocity, map correction), False for the doubles."""
    return chr(gtsam.Symbol(key).chr()) in _POINT3_CHARS


def describe(key: int) -> str:
    """Human-readable name of a key, e.g. 'x12' or 'clock G 12', for logs."""
    sym = gtsam.Symbol(key)
    ch, idx = chr(sym.chr()), sym.index()
    for system, c in _CLOCK_CHARS.items():
        if ch == c:
            return f"clock {system} {idx}"
    names = {
        "x": "position",
        "v": "velocity",
        "d": "clock drift",
        "h": "barometer bias",
        "m": "map correction",
        "y": "heading correction",
    }
    return f"{names.get(ch, ch)} {idx}"

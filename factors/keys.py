"""The one place where GTSAM keys are named, so the estimator and the tests agree.

Per epoch k: ``X(k)`` ECEF position [m] (Point3), ``V(k)`` ECEF velocity [m/s] (Point3),
``B(system, k)`` receiver clock bias of one GNSS system [s] (double), ``D(k)`` receiver clock
drift [m/s] (double; shared by all systems: one oscillator), ``H(k)`` barometer bias [m] (double;
pressure altitude minus ellipsoidal height).
"""

from __future__ import annotations

import gtsam

_CLOCK_CHARS = {"G": "g", "C": "c", "E": "e", "R": "r", "J": "j"}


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


def describe(key: int) -> str:
    """Human-readable name of a key, e.g. 'x12' or 'clock G 12', for logs."""
    sym = gtsam.Symbol(key)
    ch, idx = chr(sym.chr()), sym.index()
    for system, c in _CLOCK_CHARS.items():
        if ch == c:
            return f"clock {system} {idx}"
    names = {"x": "position", "v": "velocity", "d": "clock drift", "h": "barometer bias"}
    return f"{names.get(ch, ch)} {idx}"

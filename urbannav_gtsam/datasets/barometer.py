"""Reader of a barometer file: ``week,tow,pressure_altitude_m,sigma_m`` per line (GPST; the
pressure altitude [m] the sensor derives from pressure: ellipsoidal height plus a slowly drifting
offset; ``sigma_m`` its white-noise 1-sigma [m]); ``#`` lines are comments (the simulator's file,
``barometer/pressure.csv``, says SIMULATED in its first). Errors name the file and line."""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path

from urbannav_gtsam.datasets.base import DatasetError
from urbannav_gtsam.records import Barometer, GpsTime

COLUMNS = ("week", "tow", "pressure_altitude_m", "sigma_m")


def read_barometer(path: Path) -> Iterator[Barometer]:
    """The readings of ``path`` in file order, as ``Barometer`` messages (times must increase)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read the barometer file ({exc})") from exc
    last: GpsTime | None = None
    n = 0
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        tokens = [t.strip() for t in line.split(",")]
        if len(tokens) != len(COLUMNS):
            raise DatasetError(
                f"{path}:{lineno}: {len(tokens)} columns, expected {len(COLUMNS)} "
                f"({','.join(COLUMNS)})"
            )
        try:
            week, tow = int(tokens[0]), float(tokens[1])
            alt, sigma = float(tokens[2]), float(tokens[3])
        except ValueError:
            raise DatasetError(f"{path}:{lineno}: non-numeric value in {line!r}") from None
        if not (math.isfinite(tow) and math.isfinite(alt)) or week < 0:
            raise DatasetError(f"{path}:{lineno}: non-finite time or altitude in {line!r}")
        if math.isfinite(sigma) and sigma <= 0:
            raise DatasetError(f"{path}:{lineno}: sigma_m {sigma:g} is not positive")
        t = GpsTime(week, tow)
        if last is not None and t - last <= 0:
            raise DatasetError(f"{path}:{lineno}: time not after the previous line's time")
        last = t
        n += 1
        yield Barometer(t, alt, sigma)
    if n == 0:
        raise DatasetError(f"{path}: the barometer file has no data rows")

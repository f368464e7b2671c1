"""Helpers shared by the tests (not a test module)."""

from __future__ import annotations

import contextlib


def cli_output(result) -> str:
    """Everything a ``typer.testing.CliRunner`` result printed: stdout, then stderr where the
    runner kept it apart (older Click raises ValueError for ``stderr`` when it did not)."""
    text = result.output or ""
    with contextlib.suppress(ValueError):
        text += result.stderr or ""
    return text


#: The keys every metrics.json must carry (the output contract the replay tests check).
METRIC_KEYS = (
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
    "runtime_s",
    "realtime_factor",
    "regions",
)

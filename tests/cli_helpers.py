"""Helpers shared by the CLI tests (not a test module)."""

from __future__ import annotations

import contextlib


def cli_output(result) -> str:
    """Everything a ``typer.testing.CliRunner`` result printed: stdout, then stderr where the
    runner kept it apart (older Click raises ValueError for ``stderr`` when it did not)."""
    text = result.output or ""
    with contextlib.suppress(ValueError):
        text += result.stderr or ""
    return text

"""Helpers shared by the CLI tests (not a test module)."""

from __future__ import annotations


def cli_output(result) -> str:
    """Everything a ``typer.testing.CliRunner`` result printed: stdout, then stderr where the
    runner kept it apart (older Click raises ValueError for ``stderr`` when it did not)."""
    text = result.output or ""
    try:
        text += result.stderr or ""
    except ValueError:
        pass
    return text

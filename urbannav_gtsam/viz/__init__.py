"""Viewers of a replay (pipeline sinks). ``rerun`` is imported only when a sink is created."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .rerun_sink import RerunSink

__all__ = ["RerunSink"]


def __getattr__(name: str):
    if name == "RerunSink":
        from .rerun_sink import RerunSink

        return RerunSink
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

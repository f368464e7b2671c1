"""urbannav-gtsam: GNSS, LiDAR and 3D building maps fused in a GTSAM factor graph.

The library's entry points (imported on first use)::

    from urbannav_gtsam import Navigator, load_config, open_dataset

``Navigator(cfg, context)`` is the streaming core (push time-ordered messages, get estimates);
``pipeline.Replay`` feeds it a whole dataset.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .config import load_config
    from .context import NavContext
    from .datasets import open_dataset
    from .navigator import Navigator

_LAZY = {
    "Navigator": ("navigator", "Navigator"),
    "NavContext": ("context", "NavContext"),
    "load_config": ("config", "load_config"),
    "open_dataset": ("datasets", "open_dataset"),
}

__all__ = ["NavContext", "Navigator", "load_config", "open_dataset"]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        module, attr = _LAZY[name]
        return getattr(importlib.import_module(f".{module}", __name__), attr)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

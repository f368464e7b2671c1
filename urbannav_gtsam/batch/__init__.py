"""Sweeps of replays on Ray: ``urbannav batch SPEC.yaml --out DIR``.

``spec`` validates the sweep file, ``jobs`` expands it into jobs with ids and resume keys,
``worker`` is what a Ray task runs, ``runner`` orchestrates the tasks, ``report`` writes
batch.csv and summary.md. Ray is imported only by ``runner`` (and only when a sweep runs).
"""

from .spec import LoadedSpec, SpecError, load_spec

__all__ = ["LoadedSpec", "SpecError", "load_spec"]

"""Mutation fuzzer of the project's file readers (``python -m urbannav_gtsam.fuzz``).

Modules, in the order data flows:

- :mod:`~urbannav_gtsam.fuzz.writers`: writers of small valid files (GeoJSON, PCD, PLY, KITTI
  ``.bin``, ROS1 bags), shared with the tests.
- :mod:`~urbannav_gtsam.fuzz.synthetic`: the synthetic seed files, one per format.
- :mod:`~urbannav_gtsam.fuzz.seeds`: the :class:`~urbannav_gtsam.fuzz.seeds.Seed` record and
  each reader's seeds (synthetic + cut-down real UrbanNav files).
- :mod:`~urbannav_gtsam.fuzz.mutations`: the mutation engine (:func:`~urbannav_gtsam.fuzz.mutations.mutate`).
- :mod:`~urbannav_gtsam.fuzz.oracles`: the reader calls and the checks of what they returned.
- :mod:`~urbannav_gtsam.fuzz.worker`: the reused worker process with its per-case timeout.
- :mod:`~urbannav_gtsam.fuzz.campaign`: cases, runs, crash saving, signatures, statistics.
- :mod:`~urbannav_gtsam.fuzz.cli`: argument parsing and the result table.

Nothing here is imported by the navigation code; the readers are imported only in the worker.
"""

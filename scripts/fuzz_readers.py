#!/usr/bin/env python
"""Mutation fuzzer of the file readers: a shim for ``python -m urbannav_gtsam.fuzz`` (see its --help)."""

import sys

from urbannav_gtsam.fuzz.cli import main

if __name__ == "__main__":
    sys.exit(main())

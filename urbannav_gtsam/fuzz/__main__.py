"""``python -m urbannav_gtsam.fuzz``: the reader fuzzer's command line."""

import sys

from urbannav_gtsam.fuzz.cli import main

sys.exit(main())

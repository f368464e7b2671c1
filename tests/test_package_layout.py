"""The house rules that code review alone would let slip: the simulator is a leaf, reading scans
does not load it, and the factors' physical constants agree with the package's."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "urbannav_gtsam"
# The application layer that runs the simulator on purpose (lazily): `urbannav simulate`, the
# default scenario, and sweeps that simulate their seeds.
MAY_IMPORT_SIM = {"cli.py", "batch/worker.py", "batch/jobs.py", "batch/spec.py"}


def _imports_sim(path: Path) -> list[int]:
    """Line numbers of imports of urbannav_gtsam.sim in ``path`` (absolute or relative)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    rel = path.relative_to(PKG).parts
    lines = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # resolve a relative import against the module's package
                pkg = ["urbannav_gtsam", *rel[:-1]][: len(rel) - node.level + 1]
                base = ".".join([*pkg, base] if base else pkg)
            names = [base] + [f"{base}.{a.name}" for a in node.names]
        else:
            continue
        if any(n == "urbannav_gtsam.sim" or n.startswith("urbannav_gtsam.sim.") for n in names):
            lines.append(node.lineno)
    return lines


def test_no_production_module_imports_the_simulator():
    offenders = []
    for path in sorted(PKG.rglob("*.py")):
        rel = path.relative_to(PKG).as_posix()
        if rel.startswith("sim/") or rel in MAY_IMPORT_SIM:
            continue
        offenders += [f"{rel}:{n}" for n in _imports_sim(path)]
    assert not offenders, f"production code imports the simulator: {offenders}"


def test_reading_scans_does_not_load_the_simulator():
    code = (
        "import sys, urbannav_gtsam.lidar.scan_files, urbannav_gtsam.lidar.scan_format;"
        "print(sorted(m for m in sys.modules if m.startswith('urbannav_gtsam.sim')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout


def test_simulator_errors_share_the_error_root():
    from urbannav_gtsam.errors import UrbanNavError
    from urbannav_gtsam.lidar.scan_format import ScanFileError
    from urbannav_gtsam.sim.gnss import SimulationError
    from urbannav_gtsam.sim.path import PathError

    for error in (ScanFileError, SimulationError, PathError):
        assert issubclass(error, UrbanNavError), error


def test_factor_constants_agree_with_the_package():
    from factors.motion import SPEED_OF_LIGHT as C_FACTORS
    from urbannav_gtsam.records import SPEED_OF_LIGHT

    assert C_FACTORS == SPEED_OF_LIGHT

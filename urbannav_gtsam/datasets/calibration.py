"""The UrbanNav ``calibration/extrinsic.yaml`` (OpenCV YAML): read and validated, not used.

The file holds 4x4 homogeneous transforms ``body_T_cam``, ``body_T_LiDAR`` and ``body_T_SPAN``
(body = the IMU frame; translations [m]) as ``!!opencv-matrix`` entries (``rows``, ``cols``,
``data`` row-major). The replay does not use them: the LiDAR odometry is turned to ENU by the
heading with the mount yaw (``lidar.mount_yaw_deg``, else the dataset's, else the calibration
pass, ``lidar.self_calibration``), and no camera or IMU is fused. :func:`read_extrinsics` checks the file so that a broken one is reported (file
and line) rather than silently passed over, and the replay says that it is ignored.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml

from urbannav_gtsam.datasets.base import DatasetError

EXTRINSIC_FILE = "extrinsic.yaml"


def _opencv_yaml_text(text: str) -> str:
    """OpenCV's YAML dialect as plain YAML: the ``%YAML:1.0`` directive and ``!!opencv-matrix``
    tags become comments / nothing, keeping the line numbers."""
    lines = text.splitlines()
    if lines and lines[0].startswith("%YAML"):
        lines[0] = "# " + lines[0]
    return "\n".join(lines).replace("!!opencv-matrix", "")


def read_extrinsics(path: Path) -> dict[str, np.ndarray]:
    """The 4x4 transforms of an OpenCV extrinsics file; :class:`DatasetError` naming the file
    (and line) when it is not YAML, an entry is not a 4x4 matrix of finite numbers, or its
    rotation is not a proper rotation (orthonormal within 1e-3, determinant +1) or its last row
    is not 0 0 0 1."""
    path = Path(path)
    try:
        doc = yaml.safe_load(_opencv_yaml_text(path.read_text(encoding="utf-8")))
    except UnicodeDecodeError as exc:
        raise DatasetError(f"{path}: not UTF-8 text (byte {exc.start})") from exc
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"{path}:{mark.line + 1}" if mark is not None else str(path)
        raise DatasetError(
            f"{where}: not valid (OpenCV) YAML: {getattr(exc, 'problem', exc)}"
        ) from exc
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read ({exc.strerror or exc})") from exc
    if not isinstance(doc, dict) or not doc:
        raise DatasetError(
            f"{path}: expected named 4x4 matrices (body_T_LiDAR, ...), got {type(doc).__name__}"
        )
    out: dict[str, np.ndarray] = {}
    for name, m in doc.items():
        if not isinstance(m, dict) or "data" not in m:
            raise DatasetError(
                f"{path}: {name}: expected an opencv-matrix with rows, cols and data"
            )
        try:
            rows, cols = int(m.get("rows", 0)), int(m.get("cols", 0))
            data = np.asarray(m["data"], float)
        except (TypeError, ValueError) as exc:
            raise DatasetError(f"{path}: {name}: non-numeric rows, cols or data ({exc})") from exc
        if (rows, cols) != (4, 4) or data.shape != (16,) or not np.all(np.isfinite(data)):
            raise DatasetError(
                f"{path}: {name}: expected a 4x4 matrix of 16 finite numbers, got rows {rows}, cols "
                f"{cols}, {data.size} values"
            )
        t = data.reshape(4, 4)
        r = t[:3, :3]
        if (
            not np.allclose(t[3], [0, 0, 0, 1], atol=1e-9)
            or not np.allclose(r @ r.T, np.eye(3), atol=1e-3)
            or np.linalg.det(r) < 0
        ):
            raise DatasetError(
                f"{path}: {name}: not a rigid transform (rotation not orthonormal with determinant +1, "
                "or last row not 0 0 0 1)"
            )
        out[str(name)] = t
    return out

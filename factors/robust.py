"""Robust noise models: wrap a Gaussian model in an M-estimator selected by name."""

from __future__ import annotations

from functools import lru_cache
from typing import Literal

import gtsam
import numpy as np

RobustKind = Literal["none", "huber", "cauchy", "dcs", "tukey"]

_EST = gtsam.noiseModel.mEstimator
_MAKERS = {
    "huber": _EST.Huber.Create,
    "cauchy": _EST.Cauchy.Create,
    "dcs": _EST.DCS.Create,
    "tukey": _EST.Tukey.Create,
}


@lru_cache(maxsize=64)
def m_estimator(kind: RobustKind, k: float):
    """The GTSAM M-estimator ``kind`` with threshold ``k`` [sigmas] (DCS: ``k`` is Phi); None for 'none'.

    Cached: estimators are immutable and shared by every factor with the same kernel.
    """
    if kind == "none":
        return None
    try:
        return _MAKERS[kind](float(k))
    except KeyError as exc:
        raise ValueError(
            f"unknown robust kernel {kind!r}; expected none, huber, cauchy, dcs or tukey"
        ) from exc


def robust(
    kind: RobustKind, base: gtsam.noiseModel.Base, k: float = 1.345
) -> gtsam.noiseModel.Base:
    """Wrap ``base`` in the M-estimator ``kind`` with threshold ``k``; ``none`` returns ``base``."""
    est = m_estimator(kind, k)
    return base if est is None else gtsam.noiseModel.Robust.Create(est, base)


def robust_weight(kind: RobustKind, k: float, whitened_error: np.ndarray) -> np.ndarray:
    """The M-estimator weight in [0, 1] at each whitened error (all ones for 'none')."""
    e = np.abs(np.asarray(whitened_error, float)).ravel()
    est = m_estimator(kind, k)
    if est is None:
        return np.ones_like(e)
    return np.array([est.weight(float(v)) for v in e])

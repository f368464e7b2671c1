"""Estimators: the GNSS factor graph (iSAM2 + background re-solve) and the EKF baseline."""

from .config import BatchConfig, EkfConfig, FgoConfig, Isam2Config, KernelConfig
from .executor import (
    BatchExecutor,
    BatchJob,
    BatchResult,
    InlineExecutor,
    ThreadExecutor,
    make_executor,
)
from .fgo import FactorGraphEstimator

__all__ = [
    "BatchConfig",
    "BatchExecutor",
    "BatchJob",
    "BatchResult",
    "EkfConfig",
    "FactorGraphEstimator",
    "FgoConfig",
    "InlineExecutor",
    "Isam2Config",
    "KernelConfig",
    "ThreadExecutor",
    "make_executor",
]

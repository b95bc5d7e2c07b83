"""Learning algorithms built from the shared parts (sampler, estimators, solver, step rule)."""

from covariant.algorithms.exact_ascent import AscentTrace, exact_ascent
from covariant.algorithms.train import TrainConfig, TrainResult, train

__all__ = ["AscentTrace", "TrainConfig", "TrainResult", "exact_ascent", "train"]

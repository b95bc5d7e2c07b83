"""Step-size rules: how far to move along an ascent direction (paper §2.4, §6).

A rule turns a direction d (the vanilla gradient g or the natural gradient G⁺g) into a parameter change Δθ, or
refuses with a reason. Refusals are never applied: a non-finite direction or step, or a direction with no
positive length in the metric, leaves θ where it was.

* :func:`constant_step` — Δθ = α d, the rule of the paper's demonstration (§6). For the natural direction this is
  covariant: the policy moves the same way in any parameterization.
* :func:`metric_length_step` — Δθ = ε d / √(dᵀ G d): every step has the same length ε in the metric G, a trust
  region of fixed (approximate, second-order) KL size (§3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from covariant.metric import Metric

__all__ = ["Step", "constant_step", "metric_length_step", "STEP_RULES"]

STEP_RULES: tuple[str, ...] = ("constant", "metric-length")


@dataclass(frozen=True)
class Step:
    """The outcome of a step rule.

    ``delta`` is the parameter change (zeros when rejected), ``accepted`` whether it may be applied, ``reason``
    why not (empty when accepted), and ``metric_length`` √(Δθᵀ G Δθ) when a metric was given (NaN otherwise).
    """

    delta: NDArray[np.float64]
    accepted: bool
    reason: str = ""
    metric_length: float = math.nan


def _reject(n: int, reason: str) -> Step:
    return Step(delta=np.zeros(n), accepted=False, reason=reason)


def constant_step(direction: ArrayLike, step_size: float, metric: Metric | None = None) -> Step:
    """Δθ = α d with a fixed α > 0 (§6)."""
    d = np.asarray(direction, dtype=np.float64)
    if not (math.isfinite(step_size) and step_size > 0):
        raise ValueError(f"step_size: must be a finite number > 0, got {step_size}")
    if not np.all(np.isfinite(d)):
        return _reject(d.size, "direction is not finite")
    delta = step_size * d
    length = math.sqrt(max(metric.quadratic(delta), 0.0)) if metric is not None else math.nan
    return Step(delta=delta, accepted=True, metric_length=length)


def metric_length_step(direction: ArrayLike, metric: Metric, length: float) -> Step:
    """Δθ = ε d / √(dᵀ G d): a step of metric length ε along d (§2.4's constraint δᵀGδ = ε²)."""
    d = np.asarray(direction, dtype=np.float64)
    if not (math.isfinite(length) and length > 0):
        raise ValueError(f"step_size: the metric length must be a finite number > 0, got {length}")
    if not np.all(np.isfinite(d)):
        return _reject(d.size, "direction is not finite")
    squared = metric.quadratic(d)
    if not math.isfinite(squared):
        return _reject(d.size, "dᵀGd is not finite")
    if squared <= np.finfo(np.float64).tiny:
        return _reject(d.size, f"dᵀGd = {squared:.3g} is not positive: the direction has no length in the metric")
    delta = (length / math.sqrt(squared)) * d
    if not np.all(np.isfinite(delta)):
        return _reject(d.size, "step is not finite")
    return Step(delta=delta, accepted=True, metric_length=length)

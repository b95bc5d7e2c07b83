"""Step-size rules: how far to move along an ascent direction (paper §2.4, §6).

A rule turns a direction d (the vanilla gradient g or the natural gradient G⁺g) into a parameter change Δθ, or
refuses with a reason. Refusals are never applied: a non-finite direction or step, or a direction with no
positive length in the metric, leaves θ where it was.

* :func:`constant_step` — Δθ = α d, the rule of the paper's demonstration (§6). For the natural direction this is
  covariant: the policy moves the same way in any parameterization.
* :func:`metric_length_step` — Δθ = ε d / √(dᵀ G d): every step has the same length ε in the metric G, a trust
  region of fixed (approximate, second-order) KL size (§3);
* :func:`backtracking_step` — the metric-length proposal, halved until a sampled KL bound holds and a sampled
  surrogate of J improves; if no trial passes, the step is rejected and θ stays where it was.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from covariant.metric import Metric

__all__ = ["STEP_RULES", "Step", "TrialOutcome", "backtracking_step", "constant_step", "metric_length_step"]

STEP_RULES: tuple[str, ...] = ("constant", "metric-length", "backtracking")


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
    kl: float = math.nan
    surrogate_improvement: float = math.nan
    backtracks: int = 0


@dataclass(frozen=True)
class TrialOutcome:
    """What a trial step would do, as measured on the current samples: the sampled KL divergence between the
    old and new policies, and the change of the importance-sampled surrogate of J."""

    kl: float
    surrogate_improvement: float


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


def backtracking_step(direction: ArrayLike, metric: Metric, length: float,
                      evaluate: Callable[[NDArray[np.float64]], TrialOutcome], max_kl: float | None = None,
                      max_backtracks: int = 10, shrink: float = 0.5) -> Step:
    """A fixed-metric-length step, shrunk until it is safe on the samples.

    The first trial is Δ = ε d/√(dᵀGd), whose second-order KL is ε²/2 (§3: the metric is the Hessian of the path
    KL). A trial is accepted when ``evaluate(Δ)`` reports a sampled KL ≤ ``max_kl`` (default ε², twice the
    quadratic prediction) and a positive surrogate improvement; otherwise Δ ← shrink·Δ, up to ``max_backtracks``
    times. If every trial fails the step is rejected with the reason, and θ must be left unchanged.
    """
    if not (isinstance(max_backtracks, int) and max_backtracks >= 0):
        raise ValueError(f"max_backtracks: must be an integer >= 0, got {max_backtracks}")
    if not (0.0 < shrink < 1.0):
        raise ValueError(f"shrink: must be in (0, 1), got {shrink}")
    bound = length ** 2 if max_kl is None else float(max_kl)
    if not (math.isfinite(bound) and bound > 0):
        raise ValueError(f"max_kl: must be a finite number > 0, got {max_kl}")
    proposal = metric_length_step(direction, metric, length)
    if not proposal.accepted:
        return proposal
    delta = proposal.delta
    outcome = TrialOutcome(math.nan, math.nan)
    for k in range(max_backtracks + 1):
        outcome = evaluate(delta)
        kl_ok = math.isfinite(outcome.kl) and outcome.kl <= bound
        improves = math.isfinite(outcome.surrogate_improvement) and outcome.surrogate_improvement > 0
        if kl_ok and improves:
            return Step(delta=delta, accepted=True, metric_length=length * shrink ** k, kl=outcome.kl,
                        surrogate_improvement=outcome.surrogate_improvement, backtracks=k)
        if k < max_backtracks:
            delta = shrink * delta
    why = (f"sampled KL {outcome.kl:.3g} > bound {bound:.3g}" if not (outcome.kl <= bound)
           else f"surrogate improvement {outcome.surrogate_improvement:.3g} is not positive")
    rejected = Step(delta=np.zeros_like(delta), accepted=False,
                    reason=f"{why} after {max_backtracks} backtracks", kl=outcome.kl,
                    surrogate_improvement=outcome.surrogate_improvement, backtracks=max_backtracks)
    return replace(rejected, metric_length=0.0)

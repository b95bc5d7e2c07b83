"""Gradient ascent with exact gradients and metrics on a finite model (the paper's §6 demonstration).

Each iteration analyses the model exactly at θ_k (:func:`covariant.exact.analyze`), takes the vanilla direction
∇J or the natural direction G⁺∇J (§2.4), and moves by a step rule (:mod:`covariant.steps`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from covariant.exact import analyze
from covariant.models import FiniteModel
from covariant.objectives import Objective
from covariant.policies.base import Policy, check_theta
from covariant.steps import STEP_RULES, Step, constant_step, metric_length_step

__all__ = ["AscentTrace", "METHODS", "exact_ascent"]

Method = Literal["vanilla", "natural"]
METHODS: tuple[str, ...] = ("vanilla", "natural")


@dataclass(frozen=True)
class AscentTrace:
    """The iterates of one run: ``thetas[k]`` and ``values[k]`` = J(θ_k) for k = 0 … K, and for each of the K
    steps whether it was ``accepted``, its metric length and the rejection reason (empty when accepted)."""

    method: str
    step_rule: str
    step_size: float
    thetas: NDArray[np.float64]
    values: NDArray[np.float64]
    accepted: NDArray[np.bool_]
    metric_lengths: NDArray[np.float64]
    reasons: tuple[str, ...]

    def first_iteration_reaching(self, level: float) -> int | None:
        """The smallest k with J(θ_k) ≥ level, or None if the run never gets there."""
        hits = np.flatnonzero(self.values >= level)
        return int(hits[0]) if hits.size else None


def exact_ascent(model: FiniteModel, policy: Policy, theta0: ArrayLike, objective: Objective,
                 method: Method = "natural", step_rule: str = "constant", step_size: float = 0.1,
                 iterations: int = 100, damping: float = 0.0) -> AscentTrace:
    """Run ``iterations`` exact ascent steps from θ₀ and return every iterate.

    ``method`` picks the direction (``vanilla``: ∇J; ``natural``: G⁺∇J, or (G + damping·I)⁻¹∇J); ``step_rule``
    is ``constant`` (Δθ = α d with α = ``step_size``) or ``metric-length`` (Δθ = ε d/√(dᵀGd) with
    ε = ``step_size``). A rejected step leaves θ unchanged and is recorded with its reason.
    """
    if method not in METHODS:
        raise ValueError(f"method: unknown '{method}' (choose from {', '.join(METHODS)})")
    if step_rule not in STEP_RULES:
        raise ValueError(f"step_rule: unknown '{step_rule}' (choose from {', '.join(STEP_RULES)})")
    if isinstance(iterations, bool) or int(iterations) != iterations or iterations < 0:
        raise ValueError(f"iterations: must be an integer >= 0, got {iterations}")
    theta = check_theta(theta0, policy.n_params).copy()
    thetas = np.empty((iterations + 1, policy.n_params))
    values = np.empty(iterations + 1)
    accepted = np.zeros(iterations, dtype=bool)
    lengths = np.full(iterations, np.nan)
    reasons: list[str] = []
    for k in range(iterations + 1):
        result = analyze(model, policy, theta, objective, damping=damping)
        thetas[k] = theta
        values[k] = result.J
        if k == iterations:
            break
        direction = result.gradient if method == "vanilla" else result.natural_gradient
        step: Step
        if step_rule == "constant":
            step = constant_step(direction, step_size, result.metric)
        else:
            step = metric_length_step(direction, result.metric, step_size)
        accepted[k] = step.accepted
        lengths[k] = step.metric_length
        reasons.append(step.reason)
        if step.accepted:
            theta = theta + step.delta
    return AscentTrace(method=method, step_rule=step_rule, step_size=float(step_size), thetas=thetas,
                       values=values, accepted=accepted, metric_lengths=lengths, reasons=tuple(reasons))

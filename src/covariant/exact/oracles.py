"""Exact oracles: sources of evidence for the training loop (:func:`covariant.loop.run`) with no sampling.

An oracle returns at θ the exact J, ∇J and path metric, checks a candidate step exactly — the path KL under the
metric's state weighting (whose second-order term is ½ΔᵀGΔ, §3) and the true change of J — and gives the exact
compatible critic (§5). A check costs another exact solve, so steps that were not trialled by their rule are not
measured afterwards. With it, exact ascent on a finite model (the paper's §6 demonstration) and the exact LQR
runs of Kakade's experiment are the same loop as sampled training.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from covariant.critics import CriticFit
from covariant.exact.finite import analyze, compatible_critic_weights, objective_value
from covariant.exact.lqr import LQRProblem, analyze_lqr, lqr_kl, lqr_value
from covariant.loop import Diverged, Evidence
from covariant.models import FiniteModel
from covariant.objectives import Objective
from covariant.updates import TrialOutcome

__all__ = ["FiniteOracle", "LQROracle"]

_COST_LIMIT = 1e12  # an LQR cost beyond this counts as divergence


def _exact_fit(natural: NDArray[np.float64], weights: NDArray[np.float64]) -> CriticFit:
    return CriticFit(natural=natural, advantage_weights=weights, critic=np.zeros(0), residual=0.0,
                     rank=int(natural.size), n_rows=0)


@dataclass(frozen=True)
class FiniteOracle:
    """Exact evidence on a finite model for one objective (:func:`covariant.exact.finite.analyze`)."""

    model: FiniteModel
    objective: Objective

    def evidence(self, policy: Any, theta: NDArray[np.float64], iteration: int) -> Evidence:
        result = analyze(self.model, policy, theta, self.objective)

        def trial(delta: NDArray[np.float64]) -> TrialOutcome:
            new = theta + delta
            kl = float(policy.kl_table(theta, new) @ result.obs_weights)
            try:
                gain = objective_value(self.model, policy, new, self.objective) - result.J
            except ValueError:  # e.g. the average reward of a chain that split
                gain = -math.inf
            return TrialOutcome(kl, gain)

        def critic(kind: str) -> CriticFit:
            w = compatible_critic_weights(self.model, policy, theta, self.objective)
            return _exact_fit(w * self.objective.natural_scale(), w)

        return Evidence(J=result.J, J_stderr=None, gradient=result.gradient, gradient_stderr=None,
                        metric=result.metric, n_paths=0, n_steps=0, trial=trial, critic=critic, cheap_trial=False)


@dataclass(frozen=True)
class LQROracle:
    """Exact evidence on a linear-quadratic problem under a linear Gaussian policy (:mod:`covariant.exact.lqr`);
    raises :class:`~covariant.loop.Diverged` where the closed loop is unstable or the cost explodes."""

    problem: LQRProblem

    def evidence(self, policy: Any, theta: NDArray[np.float64], iteration: int) -> Evidence:
        with np.errstate(over="ignore", invalid="ignore"):
            try:
                result = analyze_lqr(self.problem, policy, theta)
            except ValueError as exc:
                raise Diverged(f"the controller diverged ({exc})") from None
        if not math.isfinite(result.J) or -result.J > _COST_LIMIT:
            raise Diverged(f"the controller diverged (cost {-result.J:.3g})")

        def trial(delta: NDArray[np.float64]) -> TrialOutcome:
            new = theta + delta
            try:
                return TrialOutcome(lqr_kl(self.problem, policy, theta, new),
                                    lqr_value(self.problem, policy, new) - result.J)
            except ValueError:
                return TrialOutcome(math.inf, -math.inf)

        def critic(kind: str) -> CriticFit:  # §5: the exact compatible critic's weights are the natural gradient
            return _exact_fit(result.natural_gradient, result.natural_gradient)

        return Evidence(J=result.J, J_stderr=None, gradient=result.gradient, gradient_stderr=None,
                        metric=result.metric, n_paths=0, n_steps=0, trial=trial, critic=critic, cheap_trial=False)

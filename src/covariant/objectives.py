"""The three objectives of the paper as values: each carries what differs between them (docs/architecture.md).

* :class:`FiniteHorizon` — J_T = E[Σ_{t<T} R(s_t, a_t)] (§4.1, Algorithm 1); with ``horizon=None`` an episodic
  objective whose paths end by themselves (a game over, a pole that falls);
* :class:`AverageReward` — J = lim (1/T) E[Σ_{t<T} R(s_t, a_t)] (§4.2, Theorem 1);
* :class:`Discounted` — J_γ = E[Σ_t γᵗ R(s_t, a_t)] from the start distribution (§4.2, Theorem 2), sampled either
  truncated at a horizon with γᵗ weights (``termination="horizon"``) or ended with probability 1 − γ after each
  step (``"geometric"``, §4.2).

What an objective decides, as methods: the path length to sample, the continuation probability of the sampler,
the per-step weights w_t of the sampled metric Σ_t w_t F(o_t), the per-path values whose mean estimates J, the
per-step weights of the GPOMDP gradient and its baselines, the discount of the episodic critic, and the scale of
the compatible critic's weights. Exact analysis dispatches on the class (:mod:`covariant.exact`). Nothing else in
the library branches on which objective it has.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from covariant.batch import discounted_suffix_sums, row_sums

__all__ = ["OBJECTIVE_KINDS", "TERMINATIONS", "AverageReward", "Discounted", "FiniteHorizon", "GradientTerms",
           "Objective", "make_objective"]

OBJECTIVE_KINDS: tuple[str, ...] = ("finite", "average", "discounted")
TERMINATIONS: tuple[str, ...] = ("horizon", "geometric")


def _integer(value: Any, field: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer)) or not math.isfinite(value) \
            or int(value) != value or value < minimum:
        raise ValueError(f"{field}: must be an integer >= {minimum}, got {value!r}")
    return int(value)


@dataclass(frozen=True)
class GradientTerms:
    """The per-step weights of a GPOMDP-type gradient before its batch baseline (see :meth:`Objective.gradient_terms`).

    The per-path gradient is Σ_t (signal_t − b·unit_t) ∇log π(a_t|o_t) with the constant baseline
    b = Σ_i total_i / Σ_i count_i (0 without a baseline); ``signal`` is what a per-time baseline is subtracted from.
    """

    signal: NDArray[np.float64]
    unit: NDArray[np.float64]
    total: NDArray[np.float64]
    count: NDArray[np.float64]


class Objective(ABC):
    """Which return is maximised. Build one with :meth:`finite`, :meth:`average`, :meth:`discounted` or
    :func:`make_objective`; the subclasses hold what differs (module docstring)."""

    kind: ClassVar[str]
    default_beta: ClassVar[float] = 1.0
    """The trace factor β of the gradient estimator when the user names none (1: the unbiased reward-to-go)."""
    differential: ClassVar[bool] = False
    """Whether values are differential (average reward: defined up to a constant, with the rate ρ beside them)."""
    horizon: int | None = None
    """T for the finite horizon, else None."""
    discount: float | None = None
    """γ for the discounted objective, else None."""
    termination: str = "horizon"
    """How sampled paths of the discounted objective end (``horizon`` for the others)."""

    @classmethod
    def finite(cls, horizon: int | None) -> FiniteHorizon:
        """The finite-horizon objective with horizon T (None: until the episode ends)."""
        return FiniteHorizon(horizon)

    @classmethod
    def average(cls) -> AverageReward:
        """The average-reward objective."""
        return AverageReward()

    @classmethod
    def discounted(cls, discount: float, termination: str = "horizon") -> Discounted:
        """The discounted start-state objective with factor γ."""
        return Discounted(discount, termination)

    @abstractmethod
    def describe(self) -> str:
        """A short human label, e.g. ``finite (T=10)``."""

    def to_settings(self) -> dict[str, Any]:
        """The objective as settings (``objective``, ``horizon``, ``discount``, ``termination``), Nones dropped."""
        out = {"objective": self.kind, "horizon": self.horizon, "discount": self.discount,
               "termination": self.termination if self.discount is not None else None}
        return {k: v for k, v in out.items() if v is not None}

    @abstractmethod
    def sampling_horizon(self) -> int | None:
        """The path length to sample when the user gives none (None: paths end by themselves)."""

    def continuation(self) -> float | None:
        """The probability of going on after each step, for samplers that end paths at random (§4.2)."""
        return None

    def reward_discount(self) -> float | None:
        """The c of the γᵗ weights on rewards in returns and in the episodic critic's sums (None: c = 1)."""
        return None

    @abstractmethod
    def path_values(self, rewards: NDArray[np.float64], mask: NDArray[np.bool_],
                    lengths: NDArray[np.int64]) -> NDArray[np.float64]:
        """Per-path samples whose mean estimates J."""

    @abstractmethod
    def metric_weights(self, mask: NDArray[np.bool_], lengths: NDArray[np.int64]) -> NDArray[np.float64]:
        """The per-step weights w_t whose Σ_t w_t F(o_t) has the objective's exact metric as its mean (§4)."""

    @abstractmethod
    def gradient_terms(self, rewards: NDArray[np.float64], mask: NDArray[np.bool_], lengths: NDArray[np.int64],
                       beta: float) -> GradientTerms:
        """The GPOMDP per-step weights (Baxter & Bartlett 2001) with trace factor β, before the baseline."""

    def per_time_baseline(self) -> bool:
        """Whether the ``mean`` baseline is per time step (True) or the constant one (False)."""
        return True

    def natural_scale(self) -> float:
        """The factor from a compatible critic's weights w to the natural gradient of record (§5): 1, or 1/(1 − γ)
        for the discounted objective (J_γ sums γᵗ-discounted rewards; Theorem 2 normalises d_γ)."""
        return 1.0

    def bellman_factor(self) -> float:
        """The c of the step-based critic's Bellman equation Q(s, a) = r + c·V(s'). Refused where values are not
        stationary."""
        raise ValueError("method: 'nac' needs a stationary value function; the finite-horizon objective has "
                         "time-dependent values — use 'enac'")

    def check_estimator(self, estimator: str, baseline: str) -> None:
        """A ValueError naming the setting when this objective has no such estimator."""


def _reward_to_go_terms(signal: NDArray[np.float64], mask: NDArray[np.bool_], beta: float) -> GradientTerms:
    """G_t = Σ_{u≥t} β^{u−t} signal_u on valid steps, unit 1 per step, and the parts of the constant baseline
    b = Σ_i Σ_t G_{i,t} / Σ_i L_i (the mean reward-to-go over visited steps)."""
    to_go = discounted_suffix_sums(signal, beta) * mask
    return GradientTerms(signal=to_go, unit=mask.astype(np.float64), total=row_sums(to_go),
                         count=mask.sum(axis=1).astype(np.float64))  # integers: exact in any order


@dataclass(frozen=True)
class FiniteHorizon(Objective):
    """J_T = E[Σ_{t<T} r_t]; the metric is Algorithm 1's unnormalised G_T = E[z zᵀ] = E[Σ_t F(o_t)].

    ``horizon`` None is the episodic objective E[Σ_t r_t] over paths that end by themselves (exact analysis needs
    a T)."""

    T: int | None = None
    kind: ClassVar[str] = "finite"

    def __post_init__(self) -> None:
        if self.T is not None:
            object.__setattr__(self, "T", _integer(self.T, "horizon", 1))

    @property
    def horizon(self) -> int | None:  # type: ignore[override]
        return self.T

    def describe(self) -> str:
        return "episodic" if self.T is None else f"finite (T={self.T})"

    def sampling_horizon(self) -> int | None:
        return self.T

    def path_values(self, rewards, mask, lengths):
        return row_sums(rewards * mask)

    def metric_weights(self, mask, lengths):
        return mask.astype(np.float64)

    def gradient_terms(self, rewards, mask, lengths, beta):
        return _reward_to_go_terms(rewards * mask, mask, beta)


@dataclass(frozen=True)
class AverageReward(Objective):
    """J = lim (1/T) E[Σ_{t<T} r_t]; the metric is Theorem 1's Σ_o d(o) F(o), sampled as Σ_t F(o_t)/L per path."""

    kind: ClassVar[str] = "average"
    default_beta: ClassVar[float] = 0.95
    differential: ClassVar[bool] = True

    def describe(self) -> str:
        return "average"

    def sampling_horizon(self) -> int | None:
        return 1000

    def path_values(self, rewards, mask, lengths):
        return row_sums(rewards * mask) / np.maximum(lengths, 1)

    def metric_weights(self, mask, lengths):
        return mask / np.maximum(lengths, 1)[:, None]

    def gradient_terms(self, rewards, mask, lengths, beta):
        """The β-trace of Baxter & Bartlett (2001) normalised by the path length: weights
        (1/L) Σ_{t≥u} β^{t−u} (r_t − b), whose mean is Σ_s d(s) Σ_a ∇π(a|s) Q_β(s, a) (→ ∇J as β → 1); the
        baseline b is the mean reward over visited steps, which leaves the mean unchanged."""
        inv = mask / np.maximum(lengths, 1)[:, None]
        valid = mask.astype(np.float64)
        return GradientTerms(signal=discounted_suffix_sums(rewards * valid, beta) * inv,
                             unit=discounted_suffix_sums(valid, beta) * inv,
                             total=row_sums(rewards * valid), count=valid.sum(axis=1))

    def per_time_baseline(self) -> bool:
        return False

    def bellman_factor(self) -> float:
        return 1.0

    def check_estimator(self, estimator: str, baseline: str) -> None:
        if estimator != "gpomdp":
            raise ValueError("estimator: the average objective uses 'gpomdp' (the β-trace estimator)")
        if baseline in ("optimal", "value"):
            raise ValueError("baseline: the average-reward estimator takes 'none', 'mean' or 'constant'")


@dataclass(frozen=True)
class Discounted(Objective):
    """J_γ = E[Σ_t γᵗ r_t]; the metric is Theorem 2's Σ_o d_γ(o) F(o) with d_γ = (1 − γ) Σ_t γᵗ P(o_t = ·)."""

    gamma: float
    ending: str = "horizon"
    kind: ClassVar[str] = "discounted"

    def __post_init__(self) -> None:
        if isinstance(self.gamma, bool) or not isinstance(self.gamma, (int, float, np.floating)):
            raise ValueError(f"discount: must be a number in [0, 1), got {self.gamma!r}")
        g = float(self.gamma)
        if not math.isfinite(g) or not 0.0 <= g < 1.0:
            raise ValueError(f"discount: must be in [0, 1), got {self.gamma}")
        if self.ending not in TERMINATIONS:
            raise ValueError(f"termination: unknown '{self.ending}' (choose from {', '.join(TERMINATIONS)})")
        object.__setattr__(self, "gamma", g)

    @property
    def discount(self) -> float:  # type: ignore[override]
        return self.gamma

    @property
    def termination(self) -> str:  # type: ignore[override]
        return self.ending

    @property
    def _geometric(self) -> bool:
        return self.ending == "geometric"

    def describe(self) -> str:
        return f"discounted (γ={self.gamma:g}{', geometric' if self._geometric else ''})"

    def sampling_horizon(self) -> int | None:
        """The T with γᵀ ≤ 10⁻⁴ (truncation bias below 10⁻⁴ of the reward scale / (1 − γ)), at most 100 000."""
        return 1 if self.gamma == 0.0 else int(min(100_000, math.ceil(math.log(1e-4) / math.log(self.gamma))))

    def continuation(self) -> float | None:
        return self.gamma if self._geometric else None

    def reward_discount(self) -> float | None:
        return None if self._geometric else self.gamma

    def _step_discounts(self, mask: NDArray[np.bool_]) -> NDArray[np.float64]:
        weights = mask.astype(np.float64)
        if not self._geometric:
            weights *= self.gamma ** np.arange(mask.shape[1])[None, :]
        return weights

    def path_values(self, rewards, mask, lengths):
        return row_sums(rewards * self._step_discounts(mask))

    def metric_weights(self, mask, lengths):
        return (1.0 - self.gamma) * self._step_discounts(mask)

    def gradient_terms(self, rewards, mask, lengths, beta):
        return _reward_to_go_terms(rewards * self._step_discounts(mask), mask, beta)

    def natural_scale(self) -> float:
        return 1.0 / (1.0 - self.gamma)

    def bellman_factor(self) -> float:
        return 1.0 if self._geometric else self.gamma


def make_objective(kind: str, horizon: int | None = None, discount: float | None = None,
                   termination: str = "horizon", episodic: bool = False) -> Objective:
    """The objective named by settings: ``finite`` needs a horizon (unless ``episodic``), ``discounted`` a
    discount. ValueErrors name the setting."""
    if kind not in OBJECTIVE_KINDS:
        raise ValueError(f"objective: unknown '{kind}' (choose from {', '.join(OBJECTIVE_KINDS)})")
    if kind != "discounted" and termination != "horizon":
        raise ValueError("termination: 'geometric' applies to the discounted objective only")
    if kind == "finite":
        if horizon is None and not episodic:
            raise ValueError("horizon: the finite objective needs a horizon T >= 1")
        return FiniteHorizon(horizon)
    if kind == "discounted":
        if discount is None:
            raise ValueError("discount: the discounted objective needs a discount factor in [0, 1)")
        return Discounted(discount, termination)
    return AverageReward()

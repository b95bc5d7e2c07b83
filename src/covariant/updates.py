"""Updates: a direction followed by a step rule, composed like optax's chained transforms (docs/architecture.md).

A **direction** turns the evidence of one iteration (J, ∇J, the metric, critics; :class:`covariant.loop.Evidence`)
into an ascent direction d with a solver report: :class:`Vanilla` (g), :class:`Natural` (G⁺g through
:func:`covariant.solvers.solve`, §2.4) or :class:`Critic` (the compatible critic's weights, §5: eNAC or NAC).
A **step rule** turns d into a parameter change Δθ, or refuses with a reason; every rule sees the metric and has
the one signature ``rule(d, metric, evaluate)``, so every rule works with every direction on every problem.
Refusals are never applied: a non-finite direction or step, or a direction with no positive length in the
metric, leaves θ where it was.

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
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from covariant.metric import DampedMetric, Metric
from covariant.solvers import SOLVER_METHODS, SolveResult, largest_eigenvalue, solve

__all__ = ["DIRECTIONS", "STEP_RULES", "Backtracking", "Constant", "Critic", "MetricLength", "Natural", "Step",
           "StepRule", "TrialOutcome", "Update", "Vanilla", "backtracking_step", "constant_step", "make_direction",
           "make_step_rule", "metric_length_step"]

DIRECTIONS: tuple[str, ...] = ("vanilla", "natural", "enac", "nac")

STEP_RULES: tuple[str, ...] = ("constant", "metric-length", "backtracking")


@dataclass(frozen=True)
class Step:
    """The outcome of a step rule: ``delta`` is the parameter change (zeros when rejected), ``accepted`` whether it
    may be applied, ``reason`` why not (empty when accepted), and ``metric_length`` √(Δθᵀ G Δθ) when a metric was
    given (NaN otherwise)."""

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


Evaluate = Callable[[NDArray[np.float64]], TrialOutcome]


def _reject(n: int, reason: str) -> Step:
    return Step(delta=np.zeros(n), accepted=False, reason=reason)


def constant_step(direction: ArrayLike, step_size: float, metric: Metric | None = None) -> Step:
    """Δθ = α d with a fixed α > 0 (§6)."""
    d = np.asarray(direction, dtype=np.float64)
    if not (math.isfinite(step_size) and step_size > 0):
        raise ValueError(f"step_size: must be a finite number > 0, got {step_size}")
    if not np.all(np.isfinite(d)):
        return _reject(d.size, "direction is not finite")
    with np.errstate(over="ignore", invalid="ignore"):
        delta = step_size * d
        length = math.sqrt(max(metric.quadratic(delta), 0.0)) if metric is not None else math.nan
    if not np.all(np.isfinite(delta)):
        return _reject(d.size, f"step is not finite (α = {step_size:g} times the direction overflows)")
    if metric is not None and not math.isfinite(length):
        return _reject(d.size, f"the step's metric length is not finite (α = {step_size:g} is too large)")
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


def _check_backtracking(max_kl: float | None, max_backtracks: int, shrink: float) -> None:
    if isinstance(max_backtracks, bool) or not isinstance(max_backtracks, int) or max_backtracks < 0:
        raise ValueError(f"max_backtracks: must be an integer >= 0, got {max_backtracks!r}")
    if isinstance(shrink, bool) or not isinstance(shrink, (int, float)) or not 0.0 < shrink < 1.0:
        raise ValueError(f"shrink: must be in (0, 1), got {shrink!r}")
    if max_kl is not None and not (isinstance(max_kl, (int, float)) and math.isfinite(max_kl) and max_kl > 0):
        raise ValueError(f"max_kl: must be a finite number > 0, got {max_kl!r}")


def backtracking_step(direction: ArrayLike, metric: Metric, length: float, evaluate: Evaluate,
                      max_kl: float | None = None, max_backtracks: int = 10, shrink: float = 0.5) -> Step:
    """A fixed-metric-length step, shrunk until it is safe on the samples.

    The first trial is Δ = ε d/√(dᵀGd), whose second-order KL is ε²/2 (§3: the metric is the Hessian of the path
    KL). A trial is accepted when ``evaluate(Δ)`` reports a sampled KL ≤ ``max_kl`` (default ε², twice the
    quadratic prediction) and a positive surrogate improvement; otherwise Δ ← shrink·Δ, up to ``max_backtracks``
    times. If every trial fails the step is rejected with the reason, and θ must be left unchanged.
    """
    _check_backtracking(max_kl, max_backtracks, shrink)
    bound = length ** 2 if max_kl is None else float(max_kl)
    proposal = metric_length_step(direction, metric, length)
    if not proposal.accepted:
        return proposal
    prefetch = getattr(evaluate, "prefetch", None)
    if prefetch is not None:  # e.g. a replay that measures every candidate at once
        prefetch([shrink ** k * proposal.delta for k in range(max_backtracks + 1)])
    delta = proposal.delta
    for k in range(max_backtracks + 1):  # runs at least once: max_backtracks >= 0
        outcome = evaluate(delta)
        if (math.isfinite(outcome.kl) and outcome.kl <= bound and math.isfinite(outcome.surrogate_improvement)
                and outcome.surrogate_improvement > 0):
            return Step(delta=delta, accepted=True, metric_length=length * shrink ** k, kl=outcome.kl,
                        surrogate_improvement=outcome.surrogate_improvement, backtracks=k)
        delta = shrink * delta
    why = (f"sampled KL {outcome.kl:.3g} > bound {bound:.3g}" if not (outcome.kl <= bound)
           else f"surrogate improvement {outcome.surrogate_improvement:.3g} is not positive")
    return Step(delta=np.zeros_like(delta), accepted=False, reason=f"{why} after {max_backtracks} backtracks",
                metric_length=0.0, kl=outcome.kl, surrogate_improvement=outcome.surrogate_improvement,
                backtracks=max_backtracks)


# --- Step rules as values: one signature, rule(direction, metric, evaluate) -> Step ----------------------------

class StepRule(Protocol):
    """How far to move along a direction, measured in the metric."""

    name: str
    size: float

    def __call__(self, direction: NDArray[np.float64], metric: Metric, evaluate: Evaluate) -> Step: ...


def _positive(value: Any, field: str) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise ValueError(f"{field}: must be a finite number > 0, got {value!r}")


@dataclass(frozen=True)
class Constant:
    """Δθ = α d (§6); covariant for the natural direction."""

    size: float
    name: str = "constant"

    def __post_init__(self) -> None:
        _positive(self.size, "step")

    def __call__(self, direction: NDArray[np.float64], metric: Metric, evaluate: Evaluate) -> Step:
        return constant_step(direction, self.size, metric)


@dataclass(frozen=True)
class MetricLength:
    """Δθ = ε d/√(dᵀGd): every step the same length in the metric (§2.4, §3)."""

    size: float
    name: str = "metric-length"

    def __post_init__(self) -> None:
        _positive(self.size, "step")

    def __call__(self, direction: NDArray[np.float64], metric: Metric, evaluate: Evaluate) -> Step:
        return metric_length_step(direction, metric, self.size)


@dataclass(frozen=True)
class Backtracking:
    """The metric-length step, shrunk until the sampled KL ≤ ``max_kl`` (default ε²) and the surrogate improves."""

    size: float
    max_kl: float | None = None
    max_backtracks: int = 10
    shrink: float = 0.5
    name: str = "backtracking"

    def __post_init__(self) -> None:
        _positive(self.size, "step")
        _check_backtracking(self.max_kl, self.max_backtracks, self.shrink)

    def __call__(self, direction: NDArray[np.float64], metric: Metric, evaluate: Evaluate) -> Step:
        return backtracking_step(direction, metric, self.size, evaluate, max_kl=self.max_kl,
                                 max_backtracks=self.max_backtracks, shrink=float(self.shrink))


def make_step_rule(rule: str, size: float, max_kl: float | None = None, max_backtracks: int = 10,
                   shrink: float = 0.5) -> StepRule:
    """The step rule named ``rule`` (one of :data:`STEP_RULES`) with its size α or ε."""
    if rule == "backtracking":
        return Backtracking(size, max_kl, max_backtracks, shrink)
    if rule not in STEP_RULES:
        raise ValueError(f"step: unknown rule '{rule}' (choose from {', '.join(STEP_RULES)})")
    return Constant(size) if rule == "constant" else MetricLength(size)


# --- Directions ----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Vanilla:
    """d = g. The solve of G x = g is still made, for the record's gᵀG⁺g and residual.

    The system solved is (G + δI)x = g with δ = ``damping`` + ``relative_damping``·λ_max(G) (λ_max by Lanczos from
    the metric's products, :func:`covariant.solvers.largest_eigenvalue`, started from g); δ is in the
    :class:`SolveResult` (the record's ``solver_damping``).

    With ``accept_truncated`` a CG solve stopped at ``max_iter`` (:attr:`SolveResult.truncated`) still gives the
    direction: the truncated-CG step of TRPO (Schulman et al. 2015, which stops CG at a fixed count), whose Krylov
    space holds the metric's largest-curvature directions first. The record still says the solve did not
    converge. Without it, such a natural step is refused."""

    solver: str = "auto"
    damping: float = 0.0
    tol: float = 1e-10
    max_iter: int | None = None
    relative_damping: float = 0.0
    accept_truncated: bool = False
    name: str = "vanilla"

    def __post_init__(self) -> None:
        if self.solver not in SOLVER_METHODS:
            raise ValueError(f"solver: unknown '{self.solver}' (choose from {', '.join(SOLVER_METHODS)})")
        if not (math.isfinite(self.relative_damping) and self.relative_damping >= 0):
            raise ValueError(f"relative-damping: must be a finite number >= 0, got {self.relative_damping!r}")

    def _solve(self, evidence: Any) -> SolveResult:
        damping = self.damping
        if self.relative_damping > 0:
            damping += self.relative_damping * largest_eigenvalue(evidence.metric, start=evidence.gradient)
        return solve(evidence.metric, evidence.gradient, method=self.solver, damping=damping, tol=self.tol,
                     max_iter=self.max_iter)

    def __call__(self, evidence: Any) -> tuple[NDArray[np.float64], SolveResult]:
        return np.asarray(evidence.gradient, dtype=np.float64), self._solve(evidence)


@dataclass(frozen=True)
class Natural(Vanilla):
    """d = G⁺g (or (G + δI)⁻¹g with damping δ) through :func:`covariant.solvers.solve` (§2.4)."""

    name: str = "natural"

    def __call__(self, evidence: Any) -> tuple[NDArray[np.float64], SolveResult]:
        solved = self._solve(evidence)
        return solved.x, solved


@dataclass(frozen=True)
class Critic:
    """d = the compatible critic's natural-gradient estimate (§5): ``enac`` (episodic regression) or ``nac``
    (LSTD-Q(λ)); the fit is reported as the solve."""

    name: str = "enac"

    def __call__(self, evidence: Any) -> tuple[NDArray[np.float64], SolveResult]:
        fit = evidence.critic(self.name)
        finite = bool(np.all(np.isfinite(fit.natural)))
        x = fit.natural if finite else np.zeros_like(fit.natural)
        return x, SolveResult(x=x, method=f"{self.name}-lstsq", residual=fit.residual, iterations=None,
                              converged=finite, message="" if finite else "the critic's weights are not finite")


def make_direction(method: str, solver: str = "auto", damping: float = 0.0, tol: float = 1e-10,
                   max_iter: int | None = None, relative_damping: float = 0.0,
                   accept_truncated: bool = False) -> Vanilla | Critic:
    """The direction named ``method`` (one of :data:`DIRECTIONS`)."""
    if method not in DIRECTIONS:
        raise ValueError(f"method: unknown '{method}' (choose from {', '.join(DIRECTIONS)})")
    if method in ("enac", "nac"):
        return Critic(method)
    return (Natural if method == "natural" else Vanilla)(solver=solver, damping=damping, tol=tol, max_iter=max_iter,
                                                         relative_damping=relative_damping,
                                                         accept_truncated=accept_truncated)


@dataclass(frozen=True)
class Update:
    """direction ∘ step rule: one iteration's Δθ from its evidence, with the records a user needs to trust it.

    A natural or critic direction whose solve failed is refused (θ stays put, the reason recorded). The sampled
    KL and surrogate of an accepted step are measured when the rule did not already trial it and the evidence
    can do so cheaply (from stored steps, or exactly).

    With ``damped_length`` the rule measures the step in G + δI (:class:`~covariant.metric.DampedMetric`), δ the
    damping the direction was solved with, as TRPO's step size does; by default in G itself (§2.4's constraint)."""

    direction: Vanilla | Critic
    rule: StepRule
    damped_length: bool = False

    def __call__(self, evidence: Any) -> tuple[Step, SolveResult, float, float]:
        d, solved = self.direction(evidence)
        usable = solved.converged or (getattr(self.direction, "accept_truncated", False) and solved.truncated)
        if self.direction.name != "vanilla" and not usable:
            step = _reject(d.size, f"solver {solved.method}: {solved.message or 'did not converge'}")
        else:
            damping = float(getattr(solved, "damping", 0.0))
            metric = DampedMetric(evidence.metric, damping) if self.damped_length and damping > 0 else evidence.metric
            step = self.rule(d, metric, evidence.trial)
        kl, surrogate = step.kl, step.surrogate_improvement
        if step.accepted and not math.isfinite(kl) and evidence.cheap_trial:
            outcome = evidence.trial(step.delta)
            kl, surrogate = outcome.kl, outcome.surrogate_improvement
        return step, solved, kl, surrogate

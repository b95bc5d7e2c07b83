"""Sampled covariant policy search: one training loop for every method (paper §2.4, §4, Algorithm 1).

Each iteration runs the same pipeline, one part per module:

    sampler (paths under θ) → estimators (J, ∇J, metric G) → solver (G⁺∇J, natural only) → step rule (Δθ)

and records what a user needs to trust the step: the estimated J and its standard error, ‖g‖, gᵀG⁺g, the step's
length in the metric, the sampled KL between the old and new policies, the importance-sampled surrogate
improvement, the solver's residual, whether the step was accepted (and why not), samples used and wall time.
A rejected step leaves θ exactly where it was.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from covariant.critics import (
    ENAC_START_FEATURES,
    CriticFit,
    PathStatistics,
    enac_fit,
    enac_from_statistics,
    lstdq_fit,
)
from covariant.estimators import (
    Estimate,
    EstimatorSettings,
    GradientEstimate,
    default_horizon,
    estimate,
    metric_step_weights,
    standard_errors,
)
from covariant.exact import objective_value
from covariant.metric import Metric, ScoreMatrixMetric
from covariant.models import FiniteModel
from covariant.objectives import OBJECTIVE_KINDS, Objective
from covariant.paths import PathBatch
from covariant.policies.base import Policy, check_theta
from covariant.checkpoint import TrainState
from covariant.samplers import BACKENDS, SAMPLER_BACKENDS, FiniteModelSampler, StreamKey
from covariant.samplers.distributed import sample_statistics
from covariant.solvers import SOLVER_METHODS, SolveResult, solve
from covariant.steps import STEP_RULES, Step, TrialOutcome, backtracking_step, constant_step, metric_length_step

__all__ = ["TRAIN_METHODS", "TrainConfig", "TrainResult", "decide_step", "iteration_record", "sampled_kl",
           "surrogate_improvement", "train"]

TRAIN_METHODS: tuple[str, ...] = ("vanilla", "natural", "enac", "nac")
GATHERS: tuple[str, ...] = ("paths", "statistics")


@dataclass(frozen=True)
class TrainConfig:
    """Every setting of a training run (each is also a ``covariant train`` option and a TOML config key).

    Attributes:
        method: ``natural`` (step along G⁺g), ``vanilla`` (along g), ``enac`` (along the episodic natural
            actor-critic's compatible weights) or ``nac`` (along the LSTD-Q(λ) critic's compatible weights); see
            :mod:`covariant.critics`. Every method's step is sized by the same step rule in the estimated metric.
        objective: ``finite``, ``average`` or ``discounted``.
        horizon: path length for sampling; required for ``finite`` (it is T), otherwise a default by objective.
        discount: γ for ``discounted``.
        iterations: number of steps.
        episodes: paths sampled per iteration.
        step_rule: ``backtracking`` (the default: the metric-length step, shrunk until the sampled KL and the
            surrogate agree), ``constant`` (Δθ = α d) or ``metric-length`` (Δθ = ε d/√(dᵀGd), unchecked: where
            the sampled metric is nearly blind, e.g. states visited only at the start of long average-reward
            paths, its step can be enormous in θ and undo the learning).
        step_size: α for ``constant``, ε for the other two.
        max_kl: backtracking's bound on the sampled KL (default ε²).
        max_backtracks, shrink: backtracking's trial count and shrink factor.
        estimator, baseline, metric, beta, termination: see :class:`~covariant.estimators.EstimatorSettings`.
        solver, damping, tol, max_iter: see :func:`covariant.solvers.solve`.
        critic_lambda: the eligibility-trace λ of ``nac``'s LSTD-Q(λ) critic, in [0, 1].
        enac_start_features: ``enac``'s critic — ``constant`` (a scalar baseline) or ``start-state`` (one value per
            start observation).
        scale: the tabular softmax scale λ (used when the CLI builds the policy).
        seed: seeds the run's random streams: iteration k samples path i from its own block of
            ``StreamKey.for_iteration(seed, k)`` (:mod:`covariant.samplers.finite`).
        backend: where paths are sampled, ``local`` (this process) or ``ray`` (Ray tasks; the same paths). The
            older values ``numpy`` and ``numba`` mean ``local`` with that kernel.
        kernel: the path-stepping kernel, ``numpy`` or ``numba`` (identical paths), locally or on the workers.
        workers: ``ray``: the number of tasks a batch is split into (default: the cluster's CPUs).
        ray_address: ``ray``: the cluster to join (e.g. ``auto`` or ``ray://host:10001``; default: a new
            local one).
        gather: ``paths`` (every step comes back from the sampler; all methods) or ``statistics`` (the sampler
            returns only each path's Σ_t ψ_t, return, o_0 and length — see
            :meth:`~covariant.samplers.distributed.RaySampler.sample_statistics`). ``statistics`` is for
            ``enac`` with the ``algorithm1`` metric, whose estimates need nothing else, and a ``constant`` or
            ``metric-length`` step (backtracking needs every step); not for the discounted objective truncated at
            a horizon (use ``termination = "geometric"``). Its records estimate the gradient by REINFORCE with a
            mean baseline from the same sums and carry no sampled KL or surrogate.
        track_exact: also record the exact J of each iterate (finite models only; not used for learning).
    """

    method: str = "natural"
    objective: str = "average"
    horizon: int | None = None
    discount: float | None = None
    iterations: int = 100
    episodes: int = 100
    step_rule: str = "backtracking"
    step_size: float = 0.05
    max_kl: float | None = None
    max_backtracks: int = 10
    shrink: float = 0.5
    estimator: str = "gpomdp"
    baseline: str = "mean"
    metric: str = "per-step"
    beta: float = 0.95
    termination: str = "horizon"
    solver: str = "auto"
    damping: float = 0.0
    tol: float = 1e-10
    max_iter: int | None = None
    critic_lambda: float = 0.0
    enac_start_features: str = "constant"
    scale: float = 1.0
    seed: int = 0
    backend: str = "local"
    kernel: str = "numpy"
    workers: int | None = None
    ray_address: str | None = None
    gather: str = "paths"
    track_exact: bool = True
    _objective: Objective = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        def positive_int(name: str, value: Any, minimum: int = 1) -> None:
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
                raise ValueError(f"{name}: must be an integer >= {minimum}, got {value!r}")

        def positive_float(name: str, value: Any) -> None:
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
                    or value <= 0:
                raise ValueError(f"{name}: must be a finite number > 0, got {value!r}")

        if self.method not in TRAIN_METHODS:
            raise ValueError(f"method: unknown '{self.method}' (choose from {', '.join(TRAIN_METHODS)})")
        if self.objective not in OBJECTIVE_KINDS:
            raise ValueError(f"objective: unknown '{self.objective}' (choose from {', '.join(OBJECTIVE_KINDS)})")
        if self.step_rule not in STEP_RULES:
            raise ValueError(f"step_rule: unknown '{self.step_rule}' (choose from {', '.join(STEP_RULES)})")
        if self.backend not in BACKENDS + SAMPLER_BACKENDS:
            raise ValueError(f"backend: unknown '{self.backend}' (choose from {', '.join(BACKENDS)})")
        if self.backend in SAMPLER_BACKENDS:  # the older spelling: local with that kernel
            object.__setattr__(self, "kernel", self.backend)
            object.__setattr__(self, "backend", "local")
        if self.kernel not in SAMPLER_BACKENDS:
            raise ValueError(f"kernel: unknown '{self.kernel}' (choose from {', '.join(SAMPLER_BACKENDS)})")
        if self.workers is not None:
            positive_int("workers", self.workers)
        if self.ray_address is not None and (not isinstance(self.ray_address, str) or not self.ray_address.strip()):
            raise ValueError(f"ray_address: expected a non-empty address string, got {self.ray_address!r}")
        if self.solver not in SOLVER_METHODS:
            raise ValueError(f"solver: unknown '{self.solver}' (choose from {', '.join(SOLVER_METHODS)})")
        if self.enac_start_features not in ENAC_START_FEATURES:
            raise ValueError(f"enac_start_features: unknown '{self.enac_start_features}' (choose from "
                             f"{', '.join(ENAC_START_FEATURES)})")
        if isinstance(self.critic_lambda, bool) or not isinstance(self.critic_lambda, (int, float)) \
                or not 0.0 <= self.critic_lambda <= 1.0:
            raise ValueError(f"critic_lambda: must be in [0, 1], got {self.critic_lambda!r}")
        if self.gather not in GATHERS:
            raise ValueError(f"gather: unknown '{self.gather}' (choose from {', '.join(GATHERS)})")
        if self.gather == "statistics":
            if self.method != "enac" or self.metric != "algorithm1" or self.step_rule == "backtracking":
                raise ValueError("gather: 'statistics' needs method 'enac', metric 'algorithm1' and a constant or "
                                 "metric-length step (the other estimators and backtracking need every step)")
            if self.objective == "discounted" and self.termination != "geometric":
                raise ValueError("gather: 'statistics' with the discounted objective needs termination "
                                 "'geometric' (Algorithm 1's γᵗ weights are not eNAC's sums)")
        if self.method == "nac" and self.objective == "finite":
            raise ValueError("method: 'nac' needs a stationary value function; for the finite objective use 'enac'")
        positive_int("iterations", self.iterations, 0)
        positive_int("episodes", self.episodes, 2)
        positive_int("max_backtracks", self.max_backtracks, 0)
        positive_int("seed", self.seed, 0)
        if self.horizon is not None:
            positive_int("horizon", self.horizon)
        if self.max_iter is not None:
            positive_int("max_iter", self.max_iter)
        positive_float("step_size", self.step_size)
        positive_float("tol", self.tol)
        if self.max_kl is not None:
            positive_float("max_kl", self.max_kl)
        if isinstance(self.shrink, bool) or not isinstance(self.shrink, (int, float)) or not 0.0 < self.shrink < 1.0:
            raise ValueError(f"shrink: must be in (0, 1), got {self.shrink!r}")
        if isinstance(self.damping, bool) or not isinstance(self.damping, (int, float)) \
                or not math.isfinite(self.damping) or self.damping < 0:
            raise ValueError(f"damping: must be a finite number >= 0, got {self.damping!r}")
        if not isinstance(self.scale, (int, float)) or not math.isfinite(self.scale) or self.scale == 0:
            raise ValueError(f"scale: must be finite and non-zero, got {self.scale!r}")
        if self.objective == "finite" and self.horizon is None:
            raise ValueError("horizon: the finite objective needs a horizon T >= 1")
        objective = Objective(self.objective, horizon=self.horizon, discount=self.discount)  # type: ignore[arg-type]
        EstimatorSettings(self.estimator, self.baseline, self.metric, self.beta, self.termination)
        if self.objective == "average" and self.estimator == "reinforce":
            raise ValueError("estimator: the average objective uses 'gpomdp' (the β-trace estimator)")
        if self.objective == "average" and self.baseline == "optimal":
            raise ValueError("baseline: the average-reward estimator takes 'none' or 'mean'")
        object.__setattr__(self, "_objective", objective)

    @property
    def objective_spec(self) -> Objective:
        """The validated :class:`Objective`."""
        return self._objective

    @property
    def estimator_settings(self) -> EstimatorSettings:
        """The estimator part of the config."""
        return EstimatorSettings(self.estimator, self.baseline, self.metric, self.beta, self.termination)

    @property
    def sampling_horizon(self) -> int:
        """The path length actually sampled."""
        return self.horizon if self.horizon is not None else default_horizon(self._objective, self.termination)

    def to_dict(self) -> dict[str, Any]:
        """The settings as a plain dict (``None`` values dropped, as TOML has no null)."""
        return {f.name: getattr(self, f.name) for f in fields(self)
                if not f.name.startswith("_") and getattr(self, f.name) is not None}

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "config") -> TrainConfig:
        """Build from a mapping with the field names (``-`` accepted for ``_``); unknown keys are an error."""
        known = {f.name for f in fields(cls) if not f.name.startswith("_")}
        clean = {}
        for key, value in data.items():
            name = key.replace("-", "_")
            if name not in known:
                raise ValueError(f"{source}: unknown setting '{key}' (known: {', '.join(sorted(known))})")
            clean[name] = value
        return cls(**clean)


@dataclass(frozen=True)
class TrainResult:
    """The final parameters and one record per iteration (see :func:`train`)."""

    theta: NDArray[np.float64]
    history: tuple[dict[str, Any], ...]
    config: TrainConfig
    final_exact_J: float | None = None


def sampled_kl(policy: Policy, theta: NDArray[np.float64], theta_new: NDArray[np.float64],
               obs_weights: NDArray[np.float64]) -> float:
    """Σ_o v(o) KL(π_θ(·|o) ‖ π_θ'(·|o)) with v the metric's sampled visit weights — the sampled path KL, whose
    second-order term is ½ΔᵀĜΔ for the per-step metric estimate Ĝ (§3)."""
    logp, logq = policy.log_probs(theta), policy.log_probs(theta_new)
    p = np.exp(logp)
    per_obs = np.where(p > 0, p * (logp - logq), 0.0).sum(axis=1)
    return float(np.maximum(per_obs, 0.0) @ obs_weights)


def surrogate_improvement(policy: Policy, theta: NDArray[np.float64], theta_new: NDArray[np.float64],
                          batch: PathBatch, step_weights: NDArray[np.float64]) -> float:
    """(1/N) Σ_i Σ_t (ρ_{i,t} − 1) c_{i,t} with ρ = π_θ'(a|o)/π_θ(a|o): the importance-sampled change of the
    surrogate whose gradient at θ is the estimated policy gradient."""
    log_ratio = policy.log_probs(theta_new)[batch.observations, batch.actions] \
        - policy.log_probs(theta)[batch.observations, batch.actions]
    return float((np.expm1(np.minimum(log_ratio, 700.0)) * step_weights).sum() / batch.n_paths)


def _critic_direction(fit: CriticFit, method: str) -> tuple[NDArray[np.float64], SolveResult]:
    """A critic's natural-gradient estimate as the step direction, with its fit reported as the solve."""
    finite = bool(np.all(np.isfinite(fit.natural)))
    x = fit.natural if finite else np.zeros_like(fit.natural)
    return x, SolveResult(x=x, method=f"{method}-lstsq", residual=fit.residual, iterations=None, converged=finite,
                          message="" if finite else "the critic's weights are not finite")


def _statistics_estimate(stats: PathStatistics, objective: Objective) -> Estimate:
    """J, a REINFORCE gradient with a mean baseline, and Algorithm 1's metric from per-path sums (c = 1).

    The per-step weights of Algorithm 1 are 1 (finite), 1/L (average: z = Φ/√L) and 1 − γ (the 1 − γ
    termination: z = √(1 − γ) Φ), so z comes from Φ = Σ_t ψ_t alone; the path values are R (finite, discounted)
    or R/L (average), and g = mean((v − v̄) Φ).
    """
    lengths = np.maximum(stats.lengths, 1).astype(np.float64)
    if objective.kind == "average":
        values, z = stats.returns / lengths, stats.score_sums / np.sqrt(lengths)[:, None]
    elif objective.kind == "discounted":
        values, z = stats.returns, math.sqrt(1.0 - float(objective.discount)) * stats.score_sums  # type: ignore
    else:
        values, z = stats.returns, stats.score_sums
    per_path = (values - values.mean())[:, None] * stats.score_sums
    gradient = GradientEstimate(gradient=per_path.mean(axis=0), stderr=standard_errors(per_path), per_path=per_path,
                                value=float(values.mean()), value_stderr=float(standard_errors(values[:, None])[0]),
                                estimator="reinforce", baseline="mean", step_weights=np.zeros((stats.n_paths, 0)))
    return Estimate(gradient=gradient, metric=ScoreMatrixMetric(z))


def _direction(config: TrainConfig, est: Estimate, policy: Policy, theta: NDArray[np.float64],
               batch: PathBatch) -> tuple[NDArray[np.float64], SolveResult]:
    g = est.gradient.gradient
    if config.method in ("enac", "nac"):
        if config.method == "enac":
            fit = enac_fit(policy, theta, batch, config.objective_spec, config.termination,
                           config.enac_start_features)
        else:
            fit = lstdq_fit(policy, theta, batch, config.objective_spec, config.critic_lambda, config.termination)
        return _critic_direction(fit, config.method)
    result = solve(est.metric, g, method=config.solver, damping=config.damping, tol=config.tol,
                   max_iter=config.max_iter)
    return (result.x if config.method == "natural" else g), result


def decide_step(config: TrainConfig, direction: NDArray[np.float64], solved: SolveResult, metric: Metric,
                evaluate: Callable[[NDArray[np.float64]], TrialOutcome]) -> tuple[Step, float, float]:
    """The step of one iteration under ``config``'s step rule, with its sampled KL and surrogate improvement.

    A natural or actor-critic direction whose solve failed is refused (θ stays put, the reason recorded); the KL
    and surrogate are evaluated for an accepted step whose rule did not already trial it. Shared by every loop.
    """
    if config.method != "vanilla" and not solved.converged:
        step = Step(delta=np.zeros_like(direction), accepted=False,
                    reason=f"solver {solved.method}: {solved.message or 'did not converge'}")
    elif config.step_rule == "constant":
        step = constant_step(direction, config.step_size, metric)
    elif config.step_rule == "metric-length":
        step = metric_length_step(direction, metric, config.step_size)
    else:
        step = backtracking_step(direction, metric, config.step_size, evaluate, max_kl=config.max_kl,
                                 max_backtracks=config.max_backtracks, shrink=config.shrink)
    kl, surrogate = step.kl, step.surrogate_improvement
    if step.accepted and not math.isfinite(kl):
        outcome = evaluate(step.delta)
        kl, surrogate = outcome.kl, outcome.surrogate_improvement
    return step, kl, surrogate


def iteration_record(iteration: int, est: Estimate, solved: SolveResult, step: Step, kl: float, surrogate: float,
                     n_paths: int, n_steps: int, total_steps: int) -> dict[str, Any]:
    """The per-iteration record every training loop writes (see :func:`train` for the keys)."""
    g = est.gradient.gradient
    return {
        "iteration": iteration,
        "J": est.gradient.value,
        "J_stderr": _finite(est.gradient.value_stderr),
        "grad_norm": float(np.linalg.norm(g)),
        "grad_stderr_norm": _finite(float(np.linalg.norm(est.gradient.stderr))),
        "natural_sq": _finite(float(g @ solved.x)),
        "step_metric_length": _finite(step.metric_length) if step.accepted else 0.0,
        "kl": _finite(kl) if step.accepted else 0.0,
        "surrogate_improvement": _finite(surrogate) if step.accepted else 0.0,
        "expected_improvement": float(g @ step.delta),
        "solver": solved.method,
        "solver_residual": _finite(solved.residual),
        "solver_iterations": solved.iterations,
        "solver_converged": bool(solved.converged),
        "accepted": bool(step.accepted),
        "reason": step.reason,
        "backtracks": step.backtracks,
        "episodes": n_paths,
        "steps": n_steps,
        "total_steps": total_steps,
    }


def _exact_value(model: FiniteModel, policy: Policy, theta: NDArray[np.float64], objective: Objective) -> float | None:
    """The exact J for the record, or None where it is undefined — e.g. the average reward once the policy has
    become so deterministic that the chain splits into several recurrent classes. Tracking never stops a run."""
    try:
        return objective_value(model, policy, theta, objective)
    except ValueError:
        return None


def _make_sampler(model: FiniteModel, config: TrainConfig) -> Any:
    if config.backend == "ray":
        from covariant.samplers.distributed import RaySampler

        return RaySampler(model, kernel=config.kernel, workers=config.workers, address=config.ray_address)
    return FiniteModelSampler(model, backend=config.kernel)


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def train(model: FiniteModel, policy: Policy, theta0: ArrayLike, config: TrainConfig,
          rng: np.random.Generator | None = None,
          on_iteration: Callable[[dict[str, Any]], None] | None = None, start: TrainState | None = None,
          on_checkpoint: Callable[[TrainState], None] | None = None, checkpoint_every: int = 0) -> TrainResult:
    """Run ``config.iterations`` steps of sampled vanilla or natural policy search from θ₀.

    The only randomness is the per-path streams of ``StreamKey.for_iteration(stream seed, k)``, the stream seed
    being ``config.seed`` (or, if ``rng`` is given, one integer drawn from it), so the same seed gives the same
    history (but for wall times) on every backend. ``on_iteration`` receives each record as it is made.
    ``start`` continues a run from a :class:`~covariant.checkpoint.TrainState` (θ₀ is then ignored), and
    ``on_checkpoint`` receives the state after every ``checkpoint_every``-th iteration and after the last.

    Each record has: ``iteration``, ``J`` and ``J_stderr`` (estimated at θ before the step), ``exact_J`` (when
    ``track_exact``, also at θ before the step), ``grad_norm``, ``grad_stderr_norm``, ``natural_sq`` (gᵀG⁺g), ``step_metric_length``,
    ``kl`` (sampled, after the step), ``surrogate_improvement``, ``expected_improvement`` (gᵀΔθ),
    ``solver``, ``solver_residual``, ``solver_iterations``, ``solver_converged``, ``accepted``, ``reason``,
    ``backtracks``, ``episodes``, ``steps``, ``total_steps`` and ``wall_time``.
    """
    stream_seed = config.seed if rng is None else int(rng.integers(2**63))
    theta = check_theta(theta0, policy.n_params).copy()
    history: list[dict[str, Any]] = []
    total_steps, first = 0, 0
    if start is not None:
        theta = check_theta(start.theta, policy.n_params).copy()
        history, total_steps, first, stream_seed = list(start.history), start.total_steps, start.iteration, \
            start.stream_seed
    objective = config.objective_spec
    settings = config.estimator_settings
    sampler = _make_sampler(model, config)
    horizon = config.sampling_horizon
    cont = objective.discount if (objective.kind == "discounted" and settings.termination == "geometric") else None
    for k in range(first, config.iterations):
        started = time.perf_counter()
        key = StreamKey.for_iteration(stream_seed, k)
        if config.gather == "statistics":
            if isinstance(sampler, FiniteModelSampler):
                stats = sample_statistics(model, policy, theta, config.episodes, horizon, key, cont,
                                          kernel=config.kernel)
            else:
                stats = sampler.sample_statistics(policy, theta, config.episodes, horizon, key, cont)
            n_paths, n_steps = stats.n_paths, stats.n_steps
            est = _statistics_estimate(stats, objective)
            direction, solved = _critic_direction(
                enac_from_statistics(stats, policy.n_observations, objective, config.enac_start_features), "enac")

            def evaluate(delta: NDArray[np.float64]) -> TrialOutcome:
                return TrialOutcome(math.nan, math.nan)  # the statistics hold no per-step (o, a) to check with
        else:
            batch = sampler.sample(policy, theta, config.episodes, horizon, key, continue_prob=cont)
            n_paths, n_steps = batch.n_paths, batch.n_steps
            est = estimate(policy, theta, batch, objective, settings)
            direction, solved = _direction(config, est, policy, theta, batch)
            obs_weights = np.bincount(batch.observations.ravel(),
                                      weights=metric_step_weights(batch, objective, settings.termination).ravel(),
                                      minlength=policy.n_observations) / batch.n_paths

            def evaluate(delta: NDArray[np.float64], batch: PathBatch = batch, est: Estimate = est,
                         obs_weights: NDArray[np.float64] = obs_weights) -> TrialOutcome:
                new = theta + delta
                return TrialOutcome(sampled_kl(policy, theta, new, obs_weights),
                                    surrogate_improvement(policy, theta, new, batch, est.gradient.step_weights))

        total_steps += n_steps
        step, kl, surrogate = decide_step(config, direction, solved, est.metric, evaluate)
        exact_J = _exact_value(model, policy, theta, objective) if config.track_exact else None
        if step.accepted:
            theta = theta + step.delta
        record = iteration_record(k, est, solved, step, kl, surrogate, n_paths, n_steps, total_steps)
        record["wall_time"] = time.perf_counter() - started
        if config.track_exact:
            record["exact_J"] = exact_J  # None where J is undefined (see _exact_value)
        history.append(record)
        if on_iteration is not None:
            on_iteration(record)
        if on_checkpoint is not None and ((checkpoint_every > 0 and (k + 1) % checkpoint_every == 0)
                                          or k + 1 == config.iterations):
            on_checkpoint(TrainState(k + 1, theta.copy(), tuple(history), total_steps, stream_seed))
    final_exact = _exact_value(model, policy, theta, objective) if config.track_exact else None
    return TrainResult(theta=theta, history=tuple(history), config=config, final_exact_J=final_exact)

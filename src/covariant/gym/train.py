"""Covariant policy search on any Gymnasium environment (paper §2.4, §4, Algorithm 1, Theorem 2).

The loop is the finite-model one of :mod:`covariant.algorithms.train` with an environment in place of the model:

    VectorEnvSampler (episodes under θ) → covariant.estimators (J, ∇J, metric over the sampled steps)
    → covariant.solvers.solve (G⁺∇J, natural only) → covariant.steps (Δθ, with the sampled KL and surrogate)

The policy is linear over a feature map of the observation: a softmax for Discrete actions
(:class:`~covariant.gym.policies.LinearSoftmaxFeaturePolicy`) and a Gaussian for Box actions
(:class:`~covariant.policies.LinearGaussianPolicy`). Settings are an :class:`EnvTrainConfig`: the environment, the
features and the evaluation, plus a :class:`~covariant.algorithms.train.TrainConfig` for everything the two loops
share (method, objective, step rule, estimators, solver, seed).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
from numpy.typing import NDArray

from covariant.algorithms.train import TrainConfig, TrainResult, decide_step, iteration_record
from covariant.estimators import estimate, metric_step_weights
from covariant.gym.features import FeatureMap, make_features
from covariant.gym.policies import FeaturePolicy, LinearSoftmaxFeaturePolicy
from covariant.gym.sampler import EnvPaths, VectorEnvSampler, _episode_limit, check_registered
from covariant.policies.base import check_theta
from covariant.policies.gaussian import LinearGaussianPolicy
from covariant.critics import enac_fit
from covariant.solvers import SolveResult, solve
from covariant.steps import TrialOutcome

__all__ = ["ENV_METHODS", "LEARNING_KEYS", "EnvTrainConfig", "EnvTrainResult", "build_policy", "evaluate_policy", "train_env"]

ENV_METHODS: tuple[str, ...] = ("vanilla", "natural", "enac")

#: The :class:`~covariant.algorithms.train.TrainConfig` settings that apply to environments.
LEARNING_KEYS = ("method", "objective", "horizon", "discount", "iterations", "episodes", "step_rule", "step_size",
                 "max_kl", "max_backtracks", "shrink", "estimator", "baseline", "metric", "beta", "termination",
                 "solver", "damping", "tol", "max_iter", "scale", "seed", "track_exact")

_ENV_KEYS = ("env", "env_kwargs", "features", "bias", "num_envs", "init_log_std", "learn_std", "mean_scale",
             "log_std_scale", "eval_episodes", "eval_every", "eval_greedy", "target_return")


@dataclass(frozen=True)
class EnvTrainConfig:
    """Settings of a Gymnasium training run.

    Attributes:
        env: a registered Gymnasium id (``CartPole-v1``, ``covariant/LQR-v0``, …).
        learning: the shared settings (:class:`~covariant.algorithms.train.TrainConfig`); its ``horizon`` caps
            episodes (default: the environment's time limit), ``scale`` is the softmax scale λ, and ``backend`` /
            ``track_exact`` records the exact J of each iterate when the environment is an LQR (otherwise it has no
            effect); ``backend`` does not apply.
        env_kwargs: keyword arguments of the environment (for ``covariant/LQR-v0``: ``problem=LQRProblem``).
        features: ``identity``, ``polynomial:DEGREE`` or ``fourier:COUNT[:BANDWIDTH]``; ``bias`` appends a 1.
        num_envs: copies run side by side by the vector environment.
        init_log_std, learn_std, mean_scale, log_std_scale: the Gaussian policy (Box actions): log σ at the start,
            whether σ is learned, and the scales s₁, s₂ of its parameterization.
        eval_episodes: episodes of each evaluation (0: none); ``eval_every`` iterations between evaluations
            (0: only after the last iteration); ``eval_greedy`` evaluates the policy's mode instead of sampling.
        target_return: stop once an evaluation's mean return reaches this (e.g. 475 for CartPole-v1).
    """

    env: str
    learning: TrainConfig
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    features: str = "identity"
    bias: bool = False
    num_envs: int = 8
    init_log_std: float = 0.0
    learn_std: bool = True
    mean_scale: float = 1.0
    log_std_scale: float = 1.0
    eval_episodes: int = 0
    eval_every: int = 0
    eval_greedy: bool = False
    target_return: float | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.env, str) or not self.env:
            raise ValueError(f"env: expected a Gymnasium environment id, got {self.env!r}")
        if self.learning.method not in ENV_METHODS:
            raise ValueError(f"method: '{self.learning.method}' is not available for environments (choose from "
                             f"{', '.join(ENV_METHODS)})")
        if self.learning.objective == "average":
            raise ValueError("objective: environments are episodic here; use 'finite' or 'discounted'")
        if self.learning.method == "enac" and self.learning.enac_start_features != "constant":
            raise ValueError("enac_start_features: environments have no finite start observations; use 'constant'")
        if self.learning.termination != "horizon":
            raise ValueError("termination: environments end episodes themselves; use 'horizon'")
        for name in ("num_envs",):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"{name}: must be an integer >= 1, got {v!r}")
        for name in ("eval_episodes", "eval_every"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
                raise ValueError(f"{name}: must be an integer >= 0, got {v!r}")
        if self.eval_episodes == 1:
            raise ValueError("eval_episodes: use 0 (no evaluation) or at least 2 (for a standard error)")
        for name in ("init_log_std", "mean_scale", "log_std_scale"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"{name}: must be a finite number, got {v!r}")
        if self.mean_scale == 0 or self.log_std_scale == 0:
            raise ValueError("mean_scale/log_std_scale: must be non-zero")
        if self.target_return is not None:
            if not isinstance(self.target_return, (int, float)) or not math.isfinite(self.target_return):
                raise ValueError(f"target_return: must be a finite number, got {self.target_return!r}")
            if self.eval_episodes < 2:
                raise ValueError("target_return: needs evaluations; set eval_episodes >= 2")
        if not isinstance(self.env_kwargs, dict):
            raise ValueError(f"env_kwargs: expected a table of keyword arguments, got {type(self.env_kwargs).__name__}")

    def to_dict(self) -> dict[str, Any]:
        """Flat settings (the environment keys and the learning keys), ``None`` dropped; ``env_kwargs`` only when
        it is plain data."""
        out: dict[str, Any] = {"env": self.env}
        for f in fields(self):
            if f.name in ("env", "learning", "env_kwargs"):
                continue
            value = getattr(self, f.name)
            if value is not None:
                out[f.name] = value
        if self.env_kwargs and all(isinstance(v, (int, float, str, bool, list)) for v in self.env_kwargs.values()):
            out["env_kwargs"] = dict(self.env_kwargs)
        learning = self.learning.to_dict()
        out.update({k: learning[k] for k in LEARNING_KEYS if k in learning})
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "config") -> EnvTrainConfig:
        """Flat settings → config. Without an ``objective`` the run is ``finite`` over the horizon (the
        environment's time limit unless ``horizon`` is given); unknown keys are an error naming them."""
        clean = {key.replace("-", "_"): value for key, value in data.items()}
        env_part = {k: clean.pop(k) for k in _ENV_KEYS if k in clean}
        if "env" not in env_part:
            raise ValueError(f"{source}: missing 'env' (a Gymnasium environment id)")
        clean.pop("backend", None)
        clean.setdefault("objective", "finite")
        if clean["objective"] == "finite" and clean.get("horizon") is None:
            limit = _env_horizon(str(env_part["env"]), env_part.get("env_kwargs") or {})
            if limit is None:
                raise ValueError(f"horizon: '{env_part['env']}' has no time limit; give a horizon")
            clean["horizon"] = limit
        learning = TrainConfig.from_dict(clean, source=source)
        return cls(learning=learning, **env_part)


def _env_horizon(env_id: str, env_kwargs: dict[str, Any]) -> int | None:
    check_registered(env_id)
    limit = _episode_limit(env_id)
    if limit is None and env_id == "covariant/LQR-v0":
        from covariant.lqr.env import LQRVectorEnv

        limit = LQRVectorEnv(1, **env_kwargs).horizon
    return limit


@dataclass(frozen=True)
class EnvTrainResult:
    """Final θ, one record per iteration, the evaluations made, and the iteration at which the target was met."""

    theta: NDArray[np.float64]
    history: tuple[dict[str, Any], ...]
    config: EnvTrainConfig
    policy: FeaturePolicy
    features: FeatureMap
    evaluations: tuple[dict[str, Any], ...] = ()
    solved_at: int | None = None
    final_exact_J: float | None = None
    iterates: tuple[NDArray[np.float64], ...] = ()

    def as_train_result(self) -> TrainResult:
        """The same run as a :class:`~covariant.algorithms.train.TrainResult`, for :mod:`covariant.reporting`
        (without a final record of a diverged run, which has no estimate of J)."""
        history = tuple(h for h in self.history if h.get("J") is not None)
        return TrainResult(theta=self.theta, history=history, config=self.config.learning,
                           final_exact_J=self.final_exact_J)


def build_policy(config: EnvTrainConfig, sampler: VectorEnvSampler) -> tuple[FeaturePolicy, NDArray[np.float64]]:
    """The linear policy the action space calls for, and its start θ (zero weights; log σ = ``init_log_std``)."""
    k = sampler.features.n_features
    if sampler.discrete:
        policy: FeaturePolicy = LinearSoftmaxFeaturePolicy(k, sampler.n_actions, scale=config.learning.scale)
        return policy, np.zeros(policy.n_params)
    gaussian = LinearGaussianPolicy(k, sampler.n_actions, mean_scale=config.mean_scale,
                                    log_std_scale=config.log_std_scale, learn_std=config.learn_std,
                                    fixed_log_std=config.init_log_std)
    theta = np.zeros(gaussian.n_params)
    if config.learn_std:
        theta[gaussian.n_mean_params:] = config.init_log_std / config.log_std_scale
    return gaussian, theta


def evaluate_policy(sampler: VectorEnvSampler, policy: FeaturePolicy, theta: NDArray[np.float64], episodes: int,
                    rng: np.random.Generator, greedy: bool = False) -> dict[str, Any]:
    """Mean undiscounted return of ``episodes`` fresh episodes, its standard error, and the steps they took."""
    paths = sampler.sample(policy, theta, episodes, rng, greedy=greedy)
    returns = paths.returns()
    return {"mean_return": float(returns.mean()),
            "stderr": float(returns.std(ddof=1) / math.sqrt(returns.size)) if returns.size > 1 else None,
            "min_return": float(returns.min()), "episodes": int(returns.size), "steps": paths.n_steps}


def _exact_lqr_value(config: EnvTrainConfig, policy: FeaturePolicy, features: FeatureMap
                     ) -> Callable[[NDArray[np.float64]], float] | None:
    """θ ↦ exact J when the environment is an LQR with a linear Gaussian over φ(x) = x, else None."""
    if not config.learning.track_exact or config.env != "covariant/LQR-v0" \
            or not isinstance(policy, LinearGaussianPolicy):
        return None
    from covariant.gym.features import IdentityFeatures
    from covariant.lqr.analysis import kakade_lqr, lqr_value

    if not isinstance(features, IdentityFeatures) or features.bias:
        return None
    problem = config.env_kwargs.get("problem") or kakade_lqr()
    horizon = config.learning.sampling_horizon
    objective, wanted = config.learning.objective_spec, problem.objective()
    if problem.horizon != horizon or (objective.kind, objective.discount) != (wanted.kind, wanted.discount):
        return None

    def value(theta: NDArray[np.float64]) -> float:
        try:
            return lqr_value(problem, policy, theta)
        except ValueError:
            return -math.inf

    return value


def _trial(policy: FeaturePolicy, theta: NDArray[np.float64], paths: EnvPaths, visit_weights: NDArray[np.float64],
           step_weights: NDArray[np.float64], delta: NDArray[np.float64]) -> TrialOutcome:
    """Sampled KL Σ_{i,t} v_{i,t} KL(π_θ(·|x) ‖ π_θ'(·|x)) / N (v: the metric's step weights) and the
    importance-sampled surrogate change (1/N) Σ_{i,t} (π_θ'/π_θ − 1) c_{i,t} with the gradient's step weights c."""
    new = theta + delta
    mask = paths.mask
    x, u = paths.features, paths.actions
    kl = float((policy.kl(theta, new, x) * visit_weights * mask).sum()) / paths.n_paths
    log_ratio = np.minimum(policy.log_prob(new, x, u) - policy.log_prob(theta, x, u), 700.0)
    surrogate = float((np.expm1(log_ratio) * step_weights * mask).sum()) / paths.n_paths
    return TrialOutcome(kl, surrogate)


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def train_env(config: EnvTrainConfig, rng: np.random.Generator | None = None,
              on_iteration: Callable[[dict[str, Any]], None] | None = None,
              theta0: NDArray[np.float64] | None = None, keep_iterates: bool = False) -> EnvTrainResult:
    """Run vanilla or natural policy search on ``config.env`` from zero weights (or ``theta0``).

    ``rng`` defaults to ``numpy.random.default_rng(config.learning.seed)`` and is the only source of randomness:
    the feature map, the environment seeds, the actions and the evaluation episodes (an independent stream spawned
    from it) all come from it, so a seed gives the same history (wall times aside).

    Each record has the keys of the finite-model loop (``iteration``, ``J``, ``J_stderr``, ``grad_norm``,
    ``natural_sq``, ``step_metric_length``, ``kl``, ``surrogate_improvement``, ``expected_improvement``,
    ``solver``…, ``accepted``, ``reason``, ``backtracks``, ``episodes``, ``steps``, ``total_steps``, ``wall_time``),
    plus ``exact_J`` for an LQR, ``mean_length``, and ``eval_return`` / ``eval_stderr`` / ``eval_seconds`` on
    evaluation iterations (``wall_time`` includes the evaluation).
    If the sampled paths are not finite (a diverging controller), the iteration is recorded with ``diverged`` and
    ``accepted`` false and the run stops there. ``keep_iterates`` keeps θ_k of every iteration in the result.
    """
    learning = config.learning
    rng = np.random.default_rng(learning.seed) if rng is None else rng
    eval_rng = rng.spawn(1)[0]
    objective = learning.objective_spec
    settings = learning.estimator_settings
    horizon = learning.sampling_horizon
    probe = make_probe_spaces(config.env, config.env_kwargs)
    features = make_features(config.features, probe, rng, bias=config.bias)
    history: list[dict[str, Any]] = []
    iterates: list[NDArray[np.float64]] = []
    evaluations: list[dict[str, Any]] = []
    solved_at: int | None = None
    total_steps = 0
    with VectorEnvSampler(config.env, features, num_envs=config.num_envs, horizon=horizon,
                          env_kwargs=config.env_kwargs) as sampler:
        policy, theta = build_policy(config, sampler)
        if theta0 is not None:
            theta = check_theta(theta0, policy.n_params).copy()
        exact = _exact_lqr_value(config, policy, features)

        def run_evaluation(k: int) -> dict[str, Any]:
            t0 = time.perf_counter()
            ev = evaluate_policy(sampler, policy, theta, config.eval_episodes, eval_rng, greedy=config.eval_greedy)
            ev["seconds"] = time.perf_counter() - t0
            ev["iteration"] = k
            ev["train_steps"] = total_steps
            evaluations.append(ev)
            return ev

        for k in range(learning.iterations):
            started = time.perf_counter()
            paths = sampler.sample(policy, theta, learning.episodes, rng)
            total_steps += paths.n_steps
            if keep_iterates:
                iterates.append(theta.copy())
            if not (np.all(np.isfinite(paths.rewards)) and np.all(np.isfinite(paths.features))):
                record = {"iteration": k, "J": None, "accepted": False, "diverged": True,
                          "reason": "sampled rewards or features are not finite: the controller diverged",
                          "episodes": paths.n_paths, "steps": paths.n_steps, "total_steps": total_steps,
                          "wall_time": time.perf_counter() - started}
                if exact is not None:
                    record["exact_J"] = _finite(exact(theta))
                history.append(record)
                if on_iteration is not None:
                    on_iteration(record)
                break
            batch = paths.path_batch()
            bound = paths.bind(policy)
            est = estimate(bound, theta, batch, objective, settings)
            g = est.gradient.gradient
            if learning.method == "enac":  # the episodic critic's regression (covariant.critics.enac_fit)
                fit = enac_fit(bound, theta, batch, objective, settings.termination)
                finite = bool(np.all(np.isfinite(fit.natural)))
                direction = fit.natural if finite else np.zeros_like(g)
                solved = SolveResult(x=direction, method="enac-lstsq", residual=fit.residual, iterations=None,
                                     converged=finite, message="" if finite else "the critic's weights are not finite")
            else:
                solved = solve(est.metric, g, method=learning.solver, damping=learning.damping, tol=learning.tol,
                               max_iter=learning.max_iter)
                direction = solved.x if learning.method == "natural" else g
            visit = metric_step_weights(batch, objective, settings.termination)

            def evaluate(delta: NDArray[np.float64], theta: NDArray[np.float64] = theta, paths: EnvPaths = paths,
                         visit: NDArray[np.float64] = visit, weights: NDArray[np.float64] = est.gradient.step_weights
                         ) -> TrialOutcome:
                return _trial(policy, theta, paths, visit, weights, delta)

            step, kl, surrogate = decide_step(learning, direction, solved, est.metric, evaluate)
            record = iteration_record(k, est, solved, step, kl, surrogate, paths.n_paths, paths.n_steps,
                                      total_steps)
            record["mean_length"] = float(paths.lengths.mean())
            if exact is not None:
                record["exact_J"] = _finite(exact(theta))
            if step.accepted:
                theta = theta + step.delta
            last = k == learning.iterations - 1
            if config.eval_episodes and ((config.eval_every and (k + 1) % config.eval_every == 0) or last):
                ev = run_evaluation(k)
                record["eval_return"] = ev["mean_return"]
                record["eval_stderr"] = ev["stderr"]
                record["eval_seconds"] = ev["seconds"]
                if config.target_return is not None and ev["mean_return"] >= config.target_return:
                    solved_at = k
            record["wall_time"] = time.perf_counter() - started
            history.append(record)
            if on_iteration is not None:
                on_iteration(record)
            if solved_at is not None:
                break
    final_exact = _finite(exact(theta)) if exact is not None else None
    return EnvTrainResult(theta=theta, history=tuple(history), config=config, policy=policy, features=features,
                          evaluations=tuple(evaluations), solved_at=solved_at, final_exact_J=final_exact,
                          iterates=tuple(iterates))


def make_probe_spaces(env_id: str, env_kwargs: dict[str, Any]) -> int:
    """The observation dimension of ``env_id`` (from one throw-away copy), for building the feature map."""
    from covariant.gym.sampler import make_vector_env

    envs = make_vector_env(env_id, 1, None, env_kwargs)
    try:
        space = envs.single_observation_space
        if getattr(space, "shape", None) is None or len(space.shape) != 1:
            raise ValueError(f"env: '{env_id}' has observation space {space}; a 1-D Box is needed")
        return int(space.shape[0])
    finally:
        envs.close()

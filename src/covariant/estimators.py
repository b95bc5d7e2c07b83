"""Sampled estimators of J, ∇J and the path-distribution metric (paper §4, Algorithm 1, Theorems 1–2).

Gradient estimators (each returns per-path contributions whose mean is the estimate, so standard errors come
for free):

* :func:`reinforce` — whole-path return times the score sum (Williams 1992);
* :func:`gpomdp` — each score weighted by the reward that follows it (Baxter & Bartlett 2001; the policy-gradient
  theorem of Sutton et al. 1999), with optional γᵗ discounting for the start-state objective;
* :func:`gpomdp_average` — the β-discounted eligibility trace for the average reward (Baxter & Bartlett 2001),
  whose mean is Σ_s d(s) Σ_a ∇π(a|s) Q_β(s, a), tending to ∇J as β → 1.

Baselines: ``none``; ``mean`` (the batch mean of the return, per time step for GPOMDP); ``optimal`` — the
per-component variance-minimising baseline b_k = E[z_k² R] / E[z_k²] (Greensmith, Bartlett & Baxter 2004; Peters &
Schaal 2008), per time step for GPOMDP. A baseline estimated from the same batch adds an O(1/N) bias.

Metric estimators (the expectation of each is the exact metric of :mod:`covariant.exact`):

* ``algorithm1`` — the mean of z zᵀ over paths, z = Σ_t √w_t ∇log π(a_t|o_t), as a matrix-free
  :class:`~covariant.metric.ScoreMatrixMetric` (Algorithm 1; cross-time terms vanish in expectation);
* ``per-step`` — Σ_t w_t F(o_t) averaged over paths, using the policy's closed-form F (same expectation, lower
  variance; block-diagonal for a tabular policy).

The per-step weights w_t select the problem: 1 (finite horizon, Algorithm 1), 1/L (average reward, Theorem 1),
(1 − γ)γᵗ (discounted by horizon, Theorem 2) or (1 − γ) (discounted by 1 − γ termination, §4.2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from covariant.metric import Metric, ScoreMatrixMetric
from covariant.objectives import Objective
from covariant.paths import PathBatch, discounted_suffix_sums
from covariant.policies.base import Policy, check_theta

__all__ = [
    "BASELINES",
    "GRADIENT_ESTIMATORS",
    "METRIC_ESTIMATORS",
    "TERMINATIONS",
    "Estimate",
    "EstimatorSettings",
    "GradientEstimate",
    "default_horizon",
    "estimate",
    "gpomdp",
    "gpomdp_average",
    "metric_algorithm1",
    "metric_per_step",
    "metric_step_weights",
    "path_values",
    "reinforce",
    "standard_errors",
]

GRADIENT_ESTIMATORS: tuple[str, ...] = ("reinforce", "gpomdp")
BASELINES: tuple[str, ...] = ("none", "mean", "optimal")
METRIC_ESTIMATORS: tuple[str, ...] = ("per-step", "algorithm1")
TERMINATIONS: tuple[str, ...] = ("horizon", "geometric")

_DENSE_SCORE_LIMIT = 2**27
"""The largest N·T·n for which the per-time, per-component optimal GPOMDP baseline builds its (N, T, n) array."""


@dataclass(frozen=True)
class GradientEstimate:
    """A sampled gradient: the mean of ``per_path`` (N, n) contributions, with standard errors.

    ``value`` and ``value_stderr`` estimate J from the same paths. ``step_weights`` (N, T) are scalar weights
    c_{i,t} with gradient ≈ (1/N) Σ_i Σ_t c_{i,t} ∇log π(a_{i,t}|o_{i,t}) — exactly for the ``none`` and ``mean``
    baselines, and with the ``mean`` baseline's weights for ``optimal`` (whose baseline is per component). They
    define the importance-sampled surrogate (1/N) Σ_i Σ_t ρ_{i,t} c_{i,t} used to check a step.
    """

    gradient: NDArray[np.float64]
    stderr: NDArray[np.float64]
    per_path: NDArray[np.float64]
    value: float
    value_stderr: float
    estimator: str
    baseline: str
    step_weights: NDArray[np.float64]


def standard_errors(samples: NDArray[np.float64]) -> NDArray[np.float64]:
    """The standard error of the mean of (N, …) per-path samples along axis 0 (NaN for N < 2)."""
    n = samples.shape[0]
    if n < 2:
        return np.full(samples.shape[1:], np.nan)
    return samples.std(axis=0, ddof=1) / math.sqrt(n)


def _check_choice(value: str, choices: tuple[str, ...], field: str) -> str:
    if value not in choices:
        raise ValueError(f"{field}: unknown '{value}' (choose from {', '.join(choices)})")
    return value


def _finish(per_path: NDArray[np.float64], values: NDArray[np.float64], estimator: str, baseline: str,
            step_weights: NDArray[np.float64]) -> GradientEstimate:
    return GradientEstimate(gradient=per_path.mean(axis=0), stderr=standard_errors(per_path), per_path=per_path,
                            value=float(values.mean()), value_stderr=float(standard_errors(values[:, None])[0]),
                            estimator=estimator, baseline=baseline, step_weights=step_weights)


def reinforce(policy: Policy, theta: ArrayLike, batch: PathBatch, discount: float | None = None,
              baseline: str = "none") -> GradientEstimate:
    """REINFORCE (Williams 1992): g_i = (R_i − b) z_i with R_i = Σ_t γᵗ r_t and z_i = Σ_t ∇log π(a_t|o_t).

    ``discount`` γ weights rewards for the start-state objective; None for the finite horizon (or for paths that
    already end by 1 − γ termination).
    """
    _check_choice(baseline, BASELINES, "baseline")
    theta = check_theta(theta, policy.n_params)
    mask = batch.mask.astype(np.float64)
    z = policy.path_score_sums(theta, batch.observations, batch.actions, mask)
    R = batch.returns(discount)
    centred = R if baseline == "none" else R - R.mean()
    if baseline == "optimal":
        z2 = z * z
        denom = z2.sum(axis=0)
        b = np.divide((z2 * R[:, None]).sum(axis=0), denom, out=np.zeros_like(denom), where=denom > 0)
        per_path = (R[:, None] - b[None, :]) * z
    else:
        per_path = centred[:, None] * z
    return _finish(per_path, R, "reinforce", baseline, centred[:, None] * mask)


def gpomdp(policy: Policy, theta: ArrayLike, batch: PathBatch, discount: float | None = None,
           baseline: str = "none") -> GradientEstimate:
    """GPOMDP / reward-to-go (Baxter & Bartlett 2001; Sutton et al. 1999):
    g_i = Σ_t (Σ_{u≤t} ∇log π(a_u|o_u)) (γᵗ r_t − b_t) = Σ_u ∇log π(a_u|o_u) Σ_{t≥u} (γᵗ r_t − b_t).

    Rewards never multiply the scores of later actions, which lowers the variance of :func:`reinforce` without
    changing its mean. ``mean`` subtracts from each reward-to-go G_u = Σ_{t≥u} γᵗ r_t the batch mean of G_u over
    the paths alive at u. Whether a path is alive at u depends only on actions before u, so this stays unbiased
    (up to the O(1/N) of a batch baseline) even when paths end by their own actions; a per-reward baseline
    b_t = mean of γᵗ r_t over paths alive at t would not be — it would cancel a constant reward entirely. With
    paths of equal length the two coincide. ``optimal`` uses the per-time, per-component
    b_{t,k} = E[Z_{t,k}² γᵗ r_t] / E[Z_{t,k}²] with Z_t the cumulative score, which assumes the end of a path
    does not depend on its actions (true of every finite model here: the horizon and the 1 − γ termination).
    """
    _check_choice(baseline, BASELINES, "baseline")
    theta = check_theta(theta, policy.n_params)
    weights = batch.step_discounts(discount)
    signal = batch.rewards * weights  # γᵗ r_t on valid steps
    mask = batch.mask
    R = signal.sum(axis=1)
    alive = mask.sum(axis=0)
    to_go = discounted_suffix_sums(signal, 1.0) * mask  # G_{i,u} on valid steps
    if baseline != "none":
        b_u = np.divide(to_go.sum(axis=0), alive, out=np.zeros(batch.horizon), where=alive > 0)
        to_go = (to_go - b_u[None, :]) * mask
    if baseline == "optimal":
        N, T = batch.observations.shape
        if N * T * policy.n_params > _DENSE_SCORE_LIMIT:
            raise ValueError(f"baseline: 'optimal' for GPOMDP needs an (N, T, n) = ({N}, {T}, {policy.n_params}) "
                             "array; use 'mean', or reinforce with 'optimal'")
        scores = policy.score(theta, batch.observations, batch.actions) * mask[:, :, None]
        Z = np.cumsum(scores, axis=1)
        Z2 = Z * Z
        denom = Z2.sum(axis=0)
        b = np.divide((Z2 * signal[:, :, None]).sum(axis=0), denom, out=np.zeros_like(denom), where=denom > 0)
        per_path = np.einsum("itn,itn->in", Z, (signal[:, :, None] - b[None]) * mask[:, :, None])
    else:
        per_path = policy.path_score_sums(theta, batch.observations, batch.actions, to_go)
    return _finish(per_path, R, "gpomdp", baseline, to_go)


def gpomdp_average(policy: Policy, theta: ArrayLike, batch: PathBatch, beta: float,
                   baseline: str = "mean") -> GradientEstimate:
    """GPOMDP for the average reward (Baxter & Bartlett 2001): with the trace z_t = β z_{t−1} + ∇log π(a_t|o_t),
    g_i = (1/L_i) Σ_t (r_t − b) z_t = (1/L_i) Σ_u ∇log π(a_u|o_u) Σ_{t≥u} β^{t−u} (r_t − b).

    Its mean is Σ_s d(s) Σ_a ∇π(a|s) Q_β(s, a) (β-discounted action values under the stationary distribution),
    biased for β < 1, tending to ∇J as β → 1; the constant baseline b (``mean``: the batch's mean reward) does
    not change that mean since each trace has mean zero. ``optimal`` is not defined here.
    """
    if baseline not in ("none", "mean"):
        raise ValueError(f"baseline: the average-reward estimator takes 'none' or 'mean', got '{baseline}'")
    if not 0.0 <= beta <= 1.0:
        raise ValueError(f"beta: the trace factor must be in [0, 1], got {beta}")
    theta = check_theta(theta, policy.n_params)
    mask = batch.mask.astype(np.float64)
    lengths = np.maximum(batch.lengths, 1).astype(np.float64)
    per_step = batch.rewards.sum(axis=1) / lengths
    b = float((batch.rewards * mask).sum() / mask.sum()) if baseline == "mean" else 0.0
    centred = (batch.rewards - b) * mask
    weights = discounted_suffix_sums(centred, beta) * mask / lengths[:, None]
    per_path = policy.path_score_sums(theta, batch.observations, batch.actions, weights)
    return _finish(per_path, per_step, "gpomdp", baseline, weights)


def metric_step_weights(batch: PathBatch, objective: Objective, termination: str = "horizon") -> NDArray[np.float64]:
    """The per-step weights w_t whose Σ_t w_t F(o_t) has the objective's exact metric as its mean (§4)."""
    _check_choice(termination, TERMINATIONS, "termination")
    mask = batch.mask.astype(np.float64)
    if objective.kind == "finite":
        return mask  # Algorithm 1: G_T = E[Σ_t F(o_t)], unnormalised
    if objective.kind == "average":
        return mask / np.maximum(batch.lengths, 1)[:, None]  # Theorem 1: normalised by path length
    gamma = float(objective.discount)  # type: ignore[arg-type]
    if termination == "geometric":
        return (1.0 - gamma) * mask  # Theorem 2 with the 1 − γ termination of §4.2
    return (1.0 - gamma) * batch.step_discounts(gamma)  # Theorem 2: d_γ = (1 − γ) Σ_t γᵗ P(o_t = ·)


def metric_per_step(policy: Policy, theta: ArrayLike, batch: PathBatch, step_weights: ArrayLike) -> Metric:
    """(1/N) Σ_i Σ_t w_{i,t} F(o_{i,t}) = Σ_o v(o) F(o) with v the weighted visit frequencies (Theorems 1–2)."""
    w = np.asarray(step_weights, dtype=np.float64)
    visits = np.bincount(batch.observations.ravel(), weights=w.ravel(), minlength=policy.n_observations)
    return policy.fisher_metric(theta, visits / batch.n_paths)


def metric_algorithm1(policy: Policy, theta: ArrayLike, batch: PathBatch, step_weights: ArrayLike) -> Metric:
    """Algorithm 1: the mean of z_i z_iᵀ with z_i = Σ_t √w_{i,t} ∇log π(a_{i,t}|o_{i,t}), matrix-free."""
    w = np.asarray(step_weights, dtype=np.float64)
    if np.any(w < 0):
        raise ValueError("step_weights: must be non-negative")
    z = policy.path_score_sums(theta, batch.observations, batch.actions, np.sqrt(w))
    return ScoreMatrixMetric(z)


@dataclass(frozen=True)
class EstimatorSettings:
    """Which estimators to use.

    Attributes:
        estimator: ``reinforce`` or ``gpomdp`` (for the average objective GPOMDP uses the β trace).
        baseline: ``none``, ``mean`` or ``optimal``.
        metric: ``per-step`` (closed-form F) or ``algorithm1`` (mean of z zᵀ).
        beta: the trace factor of the average-reward estimator, in [0, 1].
        termination: for the discounted objective, ``horizon`` (truncate and weight by γᵗ) or ``geometric``
            (end each path with probability 1 − γ per step, §4.2).
    """

    estimator: str = "gpomdp"
    baseline: str = "mean"
    metric: str = "per-step"
    beta: float = 0.95
    termination: str = "horizon"

    def __post_init__(self) -> None:
        _check_choice(self.estimator, GRADIENT_ESTIMATORS, "estimator")
        _check_choice(self.baseline, BASELINES, "baseline")
        _check_choice(self.metric, METRIC_ESTIMATORS, "metric")
        _check_choice(self.termination, TERMINATIONS, "termination")
        if not (isinstance(self.beta, (int, float)) and 0.0 <= self.beta <= 1.0):
            raise ValueError(f"beta: must be in [0, 1], got {self.beta}")


def default_horizon(objective: Objective, termination: str = "horizon") -> int:
    """A path length for sampling: T for the finite objective, 1000 steps for the average reward, and for the
    discounted objective the T with γᵀ ≤ 10⁻⁴ (truncation bias below 10⁻⁴ of the reward scale / (1 − γ))."""
    if objective.kind == "finite":
        return int(objective.horizon)  # type: ignore[arg-type]
    if objective.kind == "average":
        return 1000
    gamma = float(objective.discount)  # type: ignore[arg-type]
    if gamma == 0.0:
        return 1
    return int(min(100_000, math.ceil(math.log(1e-4) / math.log(gamma))))


def path_values(batch: PathBatch, objective: Objective, termination: str = "horizon") -> NDArray[np.float64]:
    """Per-path samples whose mean estimates J."""
    if objective.kind == "average":
        return batch.rewards.sum(axis=1) / np.maximum(batch.lengths, 1)
    if objective.kind == "discounted" and termination == "horizon":
        return batch.returns(objective.discount)
    return batch.returns(None)


@dataclass(frozen=True)
class Estimate:
    """A gradient estimate and a metric estimate from one batch."""

    gradient: GradientEstimate
    metric: Metric


def estimate(policy: Policy, theta: ArrayLike, batch: PathBatch, objective: Objective,
             settings: EstimatorSettings | None = None) -> Estimate:
    """Estimate ∇J and the objective's metric from one batch of paths."""
    settings = settings or EstimatorSettings()
    theta = check_theta(theta, policy.n_params)
    if objective.kind == "average":
        if settings.estimator == "reinforce":
            raise ValueError("estimator: the average objective uses 'gpomdp' (the β-trace estimator)")
        if settings.baseline == "optimal":
            raise ValueError("baseline: the average-reward estimator takes 'none' or 'mean'")
        grad = gpomdp_average(policy, theta, batch, settings.beta, settings.baseline)
    else:
        discount = objective.discount if (objective.kind == "discounted" and settings.termination == "horizon") \
            else None
        fn = reinforce if settings.estimator == "reinforce" else gpomdp
        grad = fn(policy, theta, batch, discount=discount, baseline=settings.baseline)
    weights = metric_step_weights(batch, objective, settings.termination)
    metric_fn = metric_per_step if settings.metric == "per-step" else metric_algorithm1
    return Estimate(gradient=grad, metric=metric_fn(policy, theta, batch, weights))

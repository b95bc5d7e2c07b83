"""Sampled estimators of J, ∇J and the path-distribution metric (paper §4, Algorithm 1, Theorems 1–2).

Every estimate is made in two steps (docs/architecture.md):

1. :func:`reduce_steps` turns a :class:`~covariant.batch.StepBatch` into per-path sums
   (:class:`~covariant.batch.PathSums`) — a sampler's worker can do this for its range of paths, and the Tetris
   kernel does it in place;
2. :func:`estimate` turns per-path sums into J, ∇J with standard errors and the metric.

Gradient estimators (per-path contributions whose mean is the estimate, so standard errors come for free):

* ``reinforce`` — the whole-path return times the score sum (Williams 1992);
* ``gpomdp`` — each score weighted by the reward that follows it, Σ_{t≥u} β^{t−u} r_t (Baxter & Bartlett 2001;
  the policy-gradient theorem of Sutton et al. 1999); β = 1 is unbiased, and for the average reward the trace is
  normalised by the path length (:meth:`covariant.objectives.AverageReward.gradient_terms`).

Baselines: ``none``; ``mean`` — per time step for GPOMDP on episodic objectives (the batch mean of the
reward-to-go over the paths alive at u; whether a path is alive at u depends only on actions before u, so this
stays unbiased up to the O(1/N) of a batch baseline even when paths end by their own actions), and the constant
below otherwise; ``constant`` — one number: the mean reward-to-go over visited steps (the mean return for
REINFORCE, the mean reward for the average objective); ``optimal`` — the per-component variance-minimising
b_k = E[z_k² R] / E[z_k²] (Greensmith, Bartlett & Baxter 2004; Peters & Schaal 2008), per time step for GPOMDP;
``value`` — a learned state-value baseline V(o, t) with generalized advantage estimation, GAE(λ) (Schulman et al.
2016, eq. 16; :func:`gae_weights`): V is the linear feature baseline of Duan et al. (2016) — least squares of the
reward-to-go on [φ, φ², t/100, (t/100)², (t/100)³, 1] — fitted on the batch itself with two folds (the paths of even
index get the V fitted on the odd ones and vice versa), so a path's baseline never depends on its own actions and
λ = 1 stays unbiased; λ < 1 trades bias for variance. With a learned V (:attr:`Reduction.value_function`, a network
of :mod:`covariant.value`) V is the one fitted on the earlier batches, unbiased for the same reason.
:attr:`EstimatorSettings.centre_advantages` subtracts the batch's mean advantage over its visited steps as well: one
constant baseline on top of V (unbiased up to the O(1/N) of any batch baseline), the centring of TRPO's normalised
advantages (whose division by the spread a metric-length step makes irrelevant). :attr:`EstimatorSettings.truncation`
``bootstrap`` adds β·V of a cut path's final observation past its last step (:data:`TRUNCATIONS`), as if the
episode went on past the time limit. Per-time and value baselines need
every path of the batch; the others are computed from per-path sums.

Metric estimators (the expectation of each is the exact metric of :mod:`covariant.exact`):

* ``algorithm1`` — the mean of z zᵀ over paths, z = Σ_t √w_t ∇log π(a_t|o_t), matrix-free (Algorithm 1;
  cross-time terms vanish in expectation);
* ``per-step`` — Σ_t w_t F(o_t) averaged over paths with the policy's closed-form F (same expectation, lower
  variance).

The objective's weights w_t select the problem (Algorithm 1, Theorem 1 or 2). ``metric_scale`` ``path`` keeps the
path metric; ``step`` divides it by the mean total weight per path — for the finite horizon the mean of F over
visited steps, the normalisation of TRPO's mean KL and of Kakade's (2002) Tetris metric.
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.signal
from numpy.typing import ArrayLike, NDArray

from covariant.batch import PathSums, StepBatch, TrialSums, discounted_suffix_sums, row_sums
from covariant.metric import Metric, ScoreMatrixMetric
from covariant.objectives import GradientTerms, Objective
from covariant.policies.base import Policy, check_theta

__all__ = ["BASELINES", "GRADIENT_ESTIMATORS", "METRIC_ESTIMATORS", "METRIC_SCALES", "TRUNCATIONS", "Estimate",
           "EstimatorSettings", "GradientEstimate", "Reduction", "centred", "cross_fitted_values", "estimate",
           "exact_fisher_rows", "final_values", "gae_weights", "metric_factor", "reduce_steps", "standard_errors",
           "step_trial", "trial_outcomes", "trial_terms", "trial_weights", "value_features"]

GRADIENT_ESTIMATORS: tuple[str, ...] = ("reinforce", "gpomdp")
BASELINES: tuple[str, ...] = ("none", "mean", "constant", "optimal", "value")
METRIC_ESTIMATORS: tuple[str, ...] = ("per-step", "algorithm1")
METRIC_SCALES: tuple[str, ...] = ("path", "step")
TRUNCATIONS: tuple[str, ...] = ("end", "bootstrap")
"""What a path cut at the horizon (not terminated) is worth after its last step: ``end`` — nothing (the finite
objective: the cut is part of the problem); ``bootstrap`` — β·V of the observation it was cut at, as if the episode
went on (partial-episode bootstrapping, Pardo et al. 2018: the time limit is a cut of the sampler, not of the task;
:func:`gae_weights`)."""

_FISHER_ROWS_LIMIT = 2**25
"""The most floats of per-path metric rows (N × Ω visit counts) a whole batch builds to match a worker's."""

_DENSE_SCORE_LIMIT = 2**27
"""The largest N·T·n for which the per-time, per-component optimal GPOMDP baseline builds its (N, T, n) array."""


def _check_choice(value: Any, choices: tuple[str, ...], field: str) -> None:
    if value not in choices:
        raise ValueError(f"{field}: unknown '{value}' (choose from {', '.join(choices)})")


@dataclass(frozen=True)
class EstimatorSettings:
    """Which estimators to use, by the names of the module docstring; ``beta`` is GPOMDP's trace factor in [0, 1]
    (None takes the objective's default: 0.95 for the average reward, 1 otherwise)."""

    estimator: str = "gpomdp"
    baseline: str = "mean"
    metric: str = "per-step"
    beta: float | None = None
    metric_scale: str = "path"
    gae_lambda: float = 1.0
    centre_advantages: bool = False
    truncation: str = "end"

    def __post_init__(self) -> None:
        _check_choice(self.estimator, GRADIENT_ESTIMATORS, "estimator")
        _check_choice(self.baseline, BASELINES, "baseline")
        _check_choice(self.truncation, TRUNCATIONS, "truncation")
        if self.truncation == "bootstrap" and self.baseline != "value":
            raise ValueError("truncation: 'bootstrap' continues a cut path by the learned V of its final observation; "
                             "needs baseline 'value'")
        if self.baseline == "value" and self.estimator != "gpomdp":
            raise ValueError("baseline: 'value' weights each step by its advantage; use the 'gpomdp' estimator")
        if not isinstance(self.centre_advantages, bool):
            raise ValueError(f"centre_advantages: must be True or False, got {self.centre_advantages!r}")
        if self.centre_advantages and self.baseline != "value":
            raise ValueError("centre_advantages: centres the advantages of the learned V; needs baseline 'value'")
        if isinstance(self.gae_lambda, bool) or not isinstance(self.gae_lambda, (int, float)) \
                or not 0.0 <= self.gae_lambda <= 1.0:
            raise ValueError(f"gae_lambda: must be in [0, 1], got {self.gae_lambda!r}")
        _check_choice(self.metric, METRIC_ESTIMATORS, "metric")
        _check_choice(self.metric_scale, METRIC_SCALES, "metric_scale")
        if self.beta is not None and (isinstance(self.beta, bool) or not isinstance(self.beta, (int, float))
                                      or not 0.0 <= self.beta <= 1.0):
            raise ValueError(f"beta: must be in [0, 1], got {self.beta!r}")

    def trace(self, objective: Objective) -> float:
        """β for this objective."""
        return objective.default_beta if self.beta is None else float(self.beta)


@dataclass(frozen=True)
class Reduction:
    """What per-path sums must carry for one estimate: the objective, the estimators, and the critic (``enac``
    with its start features, or ``nac`` with its trace λ), if the direction comes from one."""

    objective: Objective
    settings: EstimatorSettings = EstimatorSettings()
    critic: str | None = None
    start_features: str = "constant"
    critic_lambda: float = 0.0
    value_function: Any = field(default=None, compare=False)
    """``baseline = value``: a learned V with ``predict(observations, mask)`` (:class:`covariant.value.NetworkValue`,
    fitted by the source between iterations), or None for the cross-fitted linear V of :func:`value_features`."""

    def __post_init__(self) -> None:
        self.objective.check_estimator(self.settings.estimator, self.settings.baseline)
        if self.settings.truncation == "bootstrap" and self.objective.kind != "finite":
            raise ValueError(f"truncation: 'bootstrap' continues the finite objective's cut paths; the "
                             f"{self.objective.kind} objective has its own ending")

    @property
    def per_time_baseline(self) -> bool:
        """Whether the baseline is taken per time step over the whole batch (``mean`` for episodic GPOMDP, or
        ``optimal``)."""
        s = self.settings
        return s.estimator == "gpomdp" and (s.baseline in ("optimal", "value")
                                            or (s.baseline == "mean" and self.objective.per_time_baseline()))

    def check_sums(self) -> None:
        """A ValueError unless these estimates can come from per-path sums alone (the statistics gather)."""
        if self.per_time_baseline:
            raise ValueError(f"baseline: '{self.settings.baseline}' is taken per time step over every path; from "
                             "per-path sums use 'constant' or 'none' (or gather paths)")


@dataclass(frozen=True)
class GradientEstimate:
    """A sampled gradient: the mean of ``per_path`` (N, n) contributions, with standard errors.

    ``value`` and ``value_stderr`` estimate J from the same paths; ``baseline_value`` is the constant baseline b
    (0 without one, NaN for per-time baselines, which are in ``per_path`` already)."""

    gradient: NDArray[np.float64]
    stderr: NDArray[np.float64]
    per_path: NDArray[np.float64]
    value: float
    value_stderr: float
    estimator: str
    baseline: str
    baseline_value: float = 0.0


def standard_errors(samples: NDArray[np.float64]) -> NDArray[np.float64]:
    """The standard error of the mean of (N, …) per-path samples along axis 0 (NaN for N < 2)."""
    n = samples.shape[0]
    return np.full(samples.shape[1:], np.nan) if n < 2 else samples.std(axis=0, ddof=1) / math.sqrt(n)


@dataclass(frozen=True)
class Estimate:
    """J, ∇J and the metric from one batch, and what a step check needs to re-weigh the same batch.

    ``step_weights`` (N, T) are the c_{i,t} with ∇J ≈ (1/N) Σ_i Σ_t c_{i,t} ∇log π(a_{i,t}|o_{i,t}) (the mean
    baseline's weights stand in for ``optimal``), defining the importance-sampled surrogate
    (1/N) Σ_i Σ_t (ρ_{i,t} − 1) c_{i,t}; ``metric_step_weights`` (N, T) are w_{i,t} times ``metric_factor``, so the
    sampled KL Σ_{i,t} w_{i,t} KL(π_θ(·|o_{i,t}) ‖ π_θ'(·|o_{i,t})) has ½ΔᵀĜΔ as its second-order term (§3). Both
    are None for estimates from per-path sums (whose checks re-sample, :mod:`covariant.samplers.base`).
    ``values`` and ``value_targets`` (N, T), for the value baseline only, are the V the advantages were taken
    against and the λ-returns V + A (before any centring): what the next fit of a learned V needs.
    """

    gradient: GradientEstimate
    metric: Metric
    sums: PathSums
    metric_factor: float
    step_weights: NDArray[np.float64] | None = None
    metric_step_weights: NDArray[np.float64] | None = None
    values: NDArray[np.float64] | None = None
    value_targets: NDArray[np.float64] | None = None


def exact_fisher_rows(policy: Policy, n_paths: int) -> bool:
    """Whether ``n_paths`` paths' per-step metric rows are exact and small enough to build for a whole batch
    (:attr:`~covariant.policies.base.PolicyBase.exact_path_sums`; Ω numbers a path within a memory limit), so that
    the path gather's metric is made from the same rows as the statistics gather's."""
    return bool(getattr(policy, "exact_path_sums", False)) and \
        n_paths * int(getattr(policy, "n_observations", 0)) <= _FISHER_ROWS_LIMIT


_TRIAL_WEIGHTS: weakref.WeakKeyDictionary[StepBatch, tuple[Any, ...]] = weakref.WeakKeyDictionary()
"""Per batch, the step check's weights (:func:`trial_weights`) that :func:`reduce_steps` already computed."""


def trial_weights(batch: StepBatch, reduction: Reduction) -> tuple[NDArray[np.float64], ...]:
    """The (N, T) metric weights w and the surrogate's signal and unit weights of ``batch`` for the step check
    (:func:`trial_terms`); computed once per batch and reduction (:func:`reduce_steps` leaves them here)."""
    memo = _TRIAL_WEIGHTS.get(batch)
    if memo is not None and memo[0] == reduction:
        return memo[1]
    objective, settings, mask, lengths = reduction.objective, reduction.settings, batch.mask, batch.lengths
    if settings.estimator == "reinforce":
        R = objective.path_values(batch.rewards, mask, lengths)
        signal, unit = R[:, None] * mask, mask.astype(np.float64)
    else:
        terms = objective.gradient_terms(batch.rewards, mask, lengths, settings.trace(objective))
        signal, unit = terms.signal, terms.unit
    weights = (objective.metric_weights(mask, lengths), signal, unit)
    _TRIAL_WEIGHTS[batch] = (reduction, weights)
    return weights


def _constant_baseline(total: NDArray[np.float64], count: NDArray[np.float64]) -> float:
    """b = Σ_i total_i / Σ_i count_i (see :class:`~covariant.objectives.GradientTerms`)."""
    return float(total.sum() / max(count.sum(), np.finfo(np.float64).tiny))


def value_features(observations: ArrayLike, mask: NDArray[np.bool_]) -> NDArray[np.float64]:
    """[φ, φ², t/100, (t/100)², (t/100)³, 1] per step (N, T, 2k + 4), zero on padding: the linear feature baseline of
    Duan et al. (2016, "Benchmarking deep reinforcement learning for continuous control", rllab)."""
    phi = np.asarray(observations)
    if phi.dtype.kind != "f" or phi.ndim != 3:
        raise ValueError("baseline: 'value' fits V on feature observations (N, T, k), as environments give; "
                         f"got {phi.dtype} observations of shape {phi.shape}")
    N, T, _ = phi.shape
    t = np.broadcast_to((np.arange(T) / 100.0)[None, :, None], (N, T, 1))
    X = np.concatenate([phi, phi * phi, t, t ** 2, t ** 3, np.ones((N, T, 1))], axis=2)
    return X * mask[:, :, None]


def cross_fitted_values(features: NDArray[np.float64], targets: NDArray[np.float64], mask: NDArray[np.bool_],
                        ridge: float = 1e-6) -> NDArray[np.float64]:
    """V (N, T): for the paths of each parity of index, the ridge least-squares fit of ``targets`` on ``features``
    over the visited steps of the paths of the other parity (ridge · mean diagonal of XᵀX added), so that no path's V
    depends on that path (two-fold cross-fitting)."""
    N = features.shape[0]
    out = np.zeros(targets.shape)
    for fold in (0, 1):
        train, apply = np.arange(N) % 2 != fold, np.arange(N) % 2 == fold
        X, y = features[train][mask[train]], targets[train][mask[train]]
        if X.shape[0] == 0:
            continue
        A = X.T @ X
        A[np.diag_indices_from(A)] += ridge * max(float(np.trace(A)) / A.shape[0], np.finfo(np.float64).tiny)
        coef = np.linalg.lstsq(A, X.T @ y, rcond=None)[0]
        out[apply] = (features[apply] @ coef) * mask[apply]
    return out


def gae_weights(signal: NDArray[np.float64], values: NDArray[np.float64], mask: NDArray[np.bool_], beta: float,
                lam: float, final_values: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
    """GAE(λ) (Schulman et al. 2016, eq. 16) in GPOMDP's weights: with the per-step signal r'_t = s_t − β s_{t+1} of
    the reward-to-go s, δ_t = r'_t + β V_{t+1} − V_t (V = 0 past a path's end) and A_t = Σ_{u≥t} (βλ)^{u−t} δ_u.
    λ = 1 gives A_t = s_t − V_t exactly (the sum telescopes); λ = 0 the one-step δ_t.

    ``final_values`` (N,), when given, is V past each path's last step L − 1 instead of 0 (``truncation =
    bootstrap``: V of the observation a cut path ended at, 0 for a path that terminated), so that λ = 1 gives
    A_t = s_t + β^{L−t} V_L − V_t."""
    valid = mask.astype(np.float64)
    nxt = np.zeros_like(signal)
    nxt[:, :-1] = signal[:, 1:]
    v_next = np.zeros_like(values)
    v_next[:, :-1] = values[:, 1:] * valid[:, 1:]
    if final_values is not None:
        lengths = mask.sum(axis=1)
        ended = np.flatnonzero(lengths > 0)
        v_next[ended, lengths[ended] - 1] = np.asarray(final_values, dtype=np.float64)[ended]
    delta = (signal - beta * nxt + beta * v_next - values) * valid
    return discounted_suffix_sums(delta, beta * lam) * valid


def centred(weights: NDArray[np.float64], mask: NDArray[np.bool_]) -> NDArray[np.float64]:
    """``weights`` less their mean over the visited steps, zero on padding: a constant baseline b subtracted from
    every step's weight, whose term b Σ_t ∇log π has expectation zero (§4's baselines)."""
    return (weights - float(weights[mask].mean())) * mask if mask.any() else weights


def final_values(batch: StepBatch, value_function: Any) -> NDArray[np.float64]:
    """(N,) V of each path's final observation where the path was cut (not terminated), 0 where it terminated:
    what ``truncation = bootstrap`` adds past a cut path's end (:data:`TRUNCATIONS`). A ValueError naming the
    setting when the batch has no final observations or V cannot be read there."""
    if batch.final_observations is None:
        raise ValueError("truncation: 'bootstrap' needs each path's final observation, which this sampler does not "
                         "keep (environments stepped through Gymnasium keep it: rollout gymnasium)")
    if value_function is None or not hasattr(value_function, "predict_rows"):
        raise ValueError("truncation: 'bootstrap' reads a learned V at the final observations; use a network "
                         "value-function (mlp:…)")
    out = np.zeros(batch.n_paths)
    cut = ~batch.terminated & (batch.lengths > 0)
    if cut.any():
        out[cut] = value_function.predict_rows(batch.final_observations[cut], batch.lengths[cut])
    return out


def _whole_batch_weights(terms: GradientTerms, batch: StepBatch, reduction: Reduction
                         ) -> tuple[NDArray[np.float64], tuple[NDArray[np.float64], NDArray[np.float64]] | None]:
    """GPOMDP's per-step weights with the batch baseline subtracted and, for the value baseline, (V, V + A)."""
    settings, mask, observations = reduction.settings, batch.mask, batch.observations
    if settings.baseline == "none":
        return terms.signal, None
    if settings.baseline == "value":
        beta = settings.trace(reduction.objective)
        if reduction.value_function is not None:  # fitted on earlier batches only (covariant.value)
            V = reduction.value_function.predict(observations, mask)
        else:
            V = cross_fitted_values(value_features(observations, mask), terms.signal, mask)
        tail = final_values(batch, reduction.value_function) if settings.truncation == "bootstrap" else None
        A = gae_weights(terms.signal, V, mask, beta, settings.gae_lambda, tail)
        return (centred(A, mask) if settings.centre_advantages else A), (V, V + A)
    if reduction.per_time_baseline:  # mean over the paths alive at each u (optimal's weights for the surrogate)
        alive = mask.sum(axis=0)
        b_u = np.divide(terms.signal.sum(axis=0), alive, out=np.zeros(mask.shape[1]), where=alive > 0)
        return (terms.signal - b_u[None, :]) * mask, None
    return terms.signal - _constant_baseline(terms.total, terms.count) * terms.unit, None


def _optimal_gpomdp(policy: Policy, theta: NDArray[np.float64], batch: StepBatch, to_go: NDArray[np.float64],
                    mask: NDArray[np.bool_], beta: float) -> NDArray[np.float64]:
    """Per path Σ_t Z_t (r_t − b_t) with the score trace Z_t = β Z_{t−1} + ψ_t, the per-step reward signal
    r_t = G_t − β G_{t+1} of the reward-to-go G, and the per-time, per-component
    b_{t,k} = E[Z_{t,k}² r_t] / E[Z_{t,k}²] (assumes a path's end does not depend on its actions)."""
    N, T = mask.shape
    if N * T * policy.n_params > _DENSE_SCORE_LIMIT:
        raise ValueError(f"baseline: 'optimal' for GPOMDP needs an (N, T, n) = ({N}, {T}, {policy.n_params}) array; "
                         "use 'mean', or reinforce with 'optimal'")
    signal = (to_go - beta * np.concatenate([to_go[:, 1:], np.zeros((N, 1))], axis=1)) * mask
    scores = policy.score(theta, batch.observations, batch.actions) * mask[:, :, None]
    Z = scipy.signal.lfilter([1.0], [1.0, -beta], scores, axis=1) if beta != 1.0 else np.cumsum(scores, axis=1)
    Z2 = Z * Z
    denom = Z2.sum(axis=0)
    b = np.divide((Z2 * signal[:, :, None]).sum(axis=0), denom, out=np.zeros_like(denom), where=denom > 0)
    return np.einsum("itn,itn->in", Z, (signal[:, :, None] - b[None]) * mask[:, :, None])


def reduce_steps(policy: Policy, theta: ArrayLike, batch: StepBatch, reduction: Reduction, whole_batch: bool = False
                 ) -> tuple[PathSums, NDArray[np.float64] | None,
                            tuple[NDArray[np.float64], NDArray[np.float64]] | None]:
    """The per-path sums of ``batch`` that ``reduction`` asks for and, with ``whole_batch``, the surrogate weights
    and (value baseline) the V and λ-returns of :class:`Estimate`.

    With ``whole_batch`` the batch is all of it, so per-time baselines are subtracted here and the returned
    weights c_{i,t} include the baseline; otherwise (a worker's range) only sums that add up over paths are made
    and the constant baseline is left to :func:`estimate`.
    """
    theta = check_theta(theta, policy.n_params)
    objective, settings = reduction.objective, reduction.settings
    if not whole_batch:
        reduction.check_sums()
    mask, rewards, lengths, obs, actions = batch.mask, batch.rewards, batch.lengths, batch.observations, batch.actions
    out: dict[str, Any] = {"values": objective.path_values(rewards, mask, lengths), "lengths": lengths,
                           "terminated": batch.terminated}
    valid = mask.astype(np.float64)
    weights: NDArray[np.float64] | None = None
    value_fit: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None
    if settings.estimator == "reinforce":
        z = policy.path_score_sums(theta, obs, actions, valid)
        R = objective.path_values(rewards, mask, lengths)
        # the constant baseline is subtracted by estimate() from these sums (so that it is reported), whole or not
        out.update(scores=z, returns=R, signal_scores=R[:, None] * z)
        if whole_batch:
            b = float(R.mean()) if settings.baseline in ("mean", "constant", "optimal") else 0.0
            weights = (R - b)[:, None] * valid
        if settings.baseline != "none":
            out.update(unit_scores=z, baseline_total=R, baseline_count=np.ones_like(R))
    else:
        terms = objective.gradient_terms(rewards, mask, lengths, settings.trace(objective))
        if whole_batch:
            weights, value_fit = _whole_batch_weights(terms, batch, reduction)
        if whole_batch and settings.baseline == "optimal":
            out["signal_scores"] = _optimal_gpomdp(policy, theta, batch, terms.signal, mask, settings.trace(objective))
        elif whole_batch and reduction.per_time_baseline:
            out["signal_scores"] = policy.path_score_sums(theta, obs, actions, weights)
        else:
            out["signal_scores"] = policy.path_score_sums(theta, obs, actions, terms.signal)
            if settings.baseline != "none":
                out.update(unit_scores=policy.path_score_sums(theta, obs, actions, terms.unit),
                           baseline_total=terms.total, baseline_count=terms.count)
    w = objective.metric_weights(mask, lengths)
    if settings.estimator == "reinforce":
        trial = (w, out["returns"][:, None] * mask, valid)
    else:
        trial = (w, terms.signal, terms.unit)
    _TRIAL_WEIGHTS[batch] = (reduction, trial)  # for a step check of this batch (trial_weights)
    out["metric_weight"] = row_sums(w)
    if settings.metric == "algorithm1":
        if np.any(w < 0):
            raise ValueError("metric: step weights must be non-negative")
        out["metric_scores"] = policy.path_score_sums(theta, obs, actions, np.sqrt(w))
    elif not whole_batch or exact_fisher_rows(policy, batch.n_paths):
        # a whole batch takes the same rows where they are small, so both gathers give the same metric
        out["fisher"] = policy.fisher_rows(theta, obs, w)
    if reduction.critic == "enac":
        c = objective.reward_discount()
        discounts = valid if c is None else valid * c ** np.arange(batch.horizon)[None, :]
        out["critic_scores"] = policy.path_score_sums(theta, obs, actions, discounts)
        out["critic_returns"] = np.cumsum(rewards * discounts, axis=1)[:, -1]  # left to right: split-invariant
    if (reduction.critic == "enac" and reduction.start_features == "start-state") or reduction.critic == "nac":
        if obs.ndim != 2 or not np.issubdtype(obs.dtype, np.integer):
            raise ValueError(f"method: the {reduction.critic} critic's state features need finite observations")
        out["first_observations"] = obs[:, 0].astype(np.int64)
    if reduction.critic == "nac":
        from covariant.critics import lstdq_per_path_fits, lstdq_terms

        if not whole_batch or lstdq_per_path_fits(policy, batch.n_paths, objective):  # the same terms either way
            A, bvec, rows = lstdq_terms(policy, theta, batch, objective, reduction.critic_lambda, per_path=True)
            out.update(lstdq_matrix=A, lstdq_vector=bvec, lstdq_rows=rows)
    return PathSums(**out, summary=dict(batch.summary)), weights, value_fit


def _gradient(sums: PathSums, reduction: Reduction) -> GradientEstimate:
    settings = reduction.settings
    per_path = sums.require("signal_scores", "the gradient")
    b = 0.0
    if settings.baseline == "optimal" and settings.estimator == "reinforce":
        z, R = sums.require("scores", "the optimal baseline"), sums.require("returns", "the optimal baseline")
        z2 = z * z
        denom = z2.sum(axis=0)
        bk = np.divide((z2 * R[:, None]).sum(axis=0), denom, out=np.zeros_like(denom), where=denom > 0)
        per_path = (R[:, None] - bk[None, :]) * z
        b = math.nan
    elif sums.unit_scores is not None and settings.baseline != "none":  # a constant baseline from per-path sums
        b = _constant_baseline(sums.require("baseline_total", "the baseline"),
                               sums.require("baseline_count", "the baseline"))
        per_path = per_path - b * sums.unit_scores
    elif reduction.per_time_baseline:
        b = math.nan
    values = sums.values
    return GradientEstimate(gradient=per_path.mean(axis=0), stderr=standard_errors(per_path), per_path=per_path,
                            value=float(values.mean()), value_stderr=float(standard_errors(values[:, None])[0]),
                            estimator=settings.estimator, baseline=settings.baseline, baseline_value=b)


def metric_factor(sums: PathSums, scale: str) -> float:
    """The factor c of G = c Σ_i Σ_t w_{i,t} F: 1/N (``path``) or 1/Σ_{i,t} w_{i,t} (``step``)."""
    if scale == "path":
        return 1.0 / sums.n_paths
    total = float(sums.require("metric_weight", "the per-step normalisation").sum())
    if not total > 0:
        raise ValueError("metric_scale: 'step' needs steps with positive weight")
    return 1.0 / total


def estimate(policy: Policy, theta: ArrayLike, batch: StepBatch | PathSums, reduction: Reduction) -> Estimate:
    """J, ∇J and the metric from a whole batch of paths or from per-path sums."""
    theta = check_theta(theta, policy.n_params)
    settings = reduction.settings
    weights = value_fit = None
    if isinstance(batch, StepBatch):
        sums, weights, value_fit = reduce_steps(policy, theta, batch, reduction, whole_batch=True)
    else:
        reduction.check_sums()
        sums = batch
    factor = metric_factor(sums, settings.metric_scale)
    w_steps = (reduction.objective.metric_weights(batch.mask, batch.lengths) * factor
               if isinstance(batch, StepBatch) else None)
    if settings.metric == "algorithm1":
        rows = sums.require("metric_scores", "Algorithm 1's metric")
        metric: Metric = ScoreMatrixMetric(rows, scale=factor * sums.n_paths)
    elif sums.fisher is None:  # a whole batch whose policy has no compact per-path statistic
        flat = batch.observations.reshape((-1,) + batch.observations.shape[2:])
        metric = policy.fisher_metric(theta, flat, w_steps.reshape(-1))
    else:
        metric = policy.fisher_from_rows(theta, sums.require("fisher", "the per-step metric").sum(axis=0) * factor)
    values, targets = value_fit if value_fit is not None else (None, None)
    return Estimate(gradient=_gradient(sums, reduction), metric=metric, sums=sums, metric_factor=factor,
                    step_weights=weights, metric_step_weights=w_steps, values=values, value_targets=targets)


def _kl_and_log_ratio(policy: Policy, theta: NDArray[np.float64], theta_new: NDArray[np.float64],
                      batch: StepBatch, old: NDArray[np.float64] | None = None
                      ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """KL(π_θ(·|o) ‖ π_θ'(·|o)) and log π_θ'(a|o) − log π_θ(a|o) on every step, the ratio zero off the paths and
    capped at 700 (so exp stays finite); in one pass where the policy offers ``kl_and_log_ratio``, else with ``old``
    = log π_θ(a|o) when already known."""
    joint = getattr(policy, "kl_and_log_ratio", None)
    if joint is not None:
        kl, ratio = joint(theta, theta_new, batch.observations, batch.actions)
    else:
        kl = policy.kl(theta, theta_new, batch.observations)
        if old is None:
            old = policy.log_prob(theta, batch.observations, batch.actions)
        ratio = policy.log_prob(theta_new, batch.observations, batch.actions) - old
    return kl, np.minimum(np.where(batch.mask, ratio, 0.0), 700.0)


def step_trial(policy: Policy, theta: ArrayLike, theta_new: ArrayLike, batch: StepBatch,
               est: Estimate) -> tuple[float, float]:
    """The sampled KL Σ_{i,t} w_{i,t} KL_t (the metric's weights and normalisation) and the importance-sampled
    surrogate change (1/N) Σ_{i,t} (ρ_{i,t} − 1) c_{i,t} of a whole batch, for θ' (see :class:`Estimate`)."""
    assert est.step_weights is not None and est.metric_step_weights is not None
    theta, theta_new = check_theta(theta, policy.n_params), check_theta(theta_new, policy.n_params)
    kl, log_ratio = _kl_and_log_ratio(policy, theta, theta_new, batch)
    kl_total = float((np.where(batch.mask, kl, 0.0) * est.metric_step_weights).sum())
    surrogate = float((np.expm1(log_ratio) * est.step_weights).sum())
    return kl_total, surrogate / batch.n_paths


def trial_terms(policy: Policy, theta: ArrayLike, trials: ArrayLike, batch: StepBatch,
                reduction: Reduction) -> TrialSums:
    """Per-path :class:`~covariant.batch.TrialSums` of candidate parameters ``trials`` (K, n) on a range of
    paths: what a worker returns to check steps without sending its paths."""
    theta = check_theta(theta, policy.n_params)
    candidates = np.asarray(trials, dtype=np.float64)
    mask = batch.mask
    w, signal, unit = trial_weights(batch, reduction)
    N, K = batch.n_paths, candidates.shape[0]
    out = [np.zeros((N, K)) for _ in range(3)]
    old = None if hasattr(policy, "kl_and_log_ratio") else policy.log_prob(theta, batch.observations, batch.actions)
    for k in range(K):
        theta_k = check_theta(candidates[k], policy.n_params)
        kl, log_ratio = _kl_and_log_ratio(policy, theta, theta_k, batch, old)
        out[0][:, k] = row_sums(np.where(mask, kl, 0.0) * w)
        excess = np.expm1(log_ratio)
        out[1][:, k] = row_sums(excess * signal)
        out[2][:, k] = row_sums(excess * unit)
    return TrialSums(*out)


def trial_outcomes(trials: TrialSums, est: Estimate) -> list[tuple[float, float]]:
    """Per candidate k, the sampled KL c Σ_i kl_{i,k} (c the metric's factor) and the surrogate change
    (1/N) Σ_i (signal_{i,k} − b·unit_{i,k}) with the estimate's constant baseline b (REINFORCE's per-component
    optimal one is replaced by the mean return, as in :class:`Estimate`'s weights): the step check of both
    gathers, from per-path :class:`~covariant.batch.TrialSums` summed in path order."""
    b = est.gradient.baseline_value
    if not math.isfinite(b):
        b = float(est.sums.values.mean()) if est.gradient.estimator == "reinforce" else 0.0
    kl = trials.kl.sum(axis=0) * est.metric_factor
    surrogate = (trials.signal - b * trials.unit).sum(axis=0) / est.sums.n_paths
    return [(float(kl[k]), float(surrogate[k])) for k in range(kl.shape[0])]

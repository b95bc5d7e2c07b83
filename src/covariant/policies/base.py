"""The policy protocol: stochastic controllers π(a | o; θ) over observation inputs (paper §1.1; docs/architecture.md).

One protocol for every policy. An observation input is whatever the sampler hands the policy: an index array for
policies over a finite model's observations, feature rows φ(x) for policies over continuous observations, or the
afterstate features of Tetris' placements. θ is one flat float vector of length ``n_params``.

Sampling is by transformation of uniforms (inverse CDF for a categorical choice, μ + σΦ⁻¹(u) for a Gaussian), so that a
sampler can give every path its own block of a keyed random stream (:mod:`covariant.samplers.streams`) and any split of
a batch draws the same actions.

Policies over a finite set of observations have an extra capability, :class:`FinitePolicy`: the whole table π(·|o) for
every o, which exact analysis (:mod:`covariant.exact`) and the finite-model sampler need."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from covariant.metric import DenseMetric, Metric

__all__ = ["FeaturePolicyBase", "FinitePolicy", "Policy", "PolicyBase", "check_indices", "check_obs_actions",
           "check_path_weights", "check_theta", "sample_from_probs"]

_CHUNK_ELEMENTS = 2**24
"""Per-step score arrays are processed in chunks of about this many floats (128 MB)."""
Draw = Callable[[NDArray[Any], NDArray[Any]], NDArray[Any]]  # what bind_sampler returns: draw(obs, uniforms)


@runtime_checkable
class Policy(Protocol):
    """A differentiable stochastic policy over observation inputs (module docstring)."""

    @property
    def n_params(self) -> int:
        """Length of θ."""

    @property
    def uniforms_per_step(self) -> int:
        """How many uniforms one action draw consumes (:meth:`actions_from_uniforms`)."""

    def actions_from_uniforms(self, theta: ArrayLike, obs: ArrayLike, uniforms: ArrayLike) -> NDArray[Any]:
        """Actions a ~ π(·|o) for a batch of observations, from uniforms of shape batch + (uniforms_per_step,)."""

    def sample(self, theta: ArrayLike, obs: ArrayLike, rng: np.random.Generator) -> NDArray[Any]:
        """Actions drawn from π(·|o) with uniforms from ``rng``."""

    def bind_sampler(self, theta: ArrayLike, greedy: bool = False) -> Draw:
        """``draw(obs, uniforms)`` at a fixed θ, checked once (the mode when ``greedy``): what samplers call at
        every time step."""

    def mode(self, theta: ArrayLike, obs: ArrayLike) -> NDArray[Any]:
        """The most likely actions (greedy evaluation)."""

    def log_prob(self, theta: ArrayLike, obs: ArrayLike, actions: ArrayLike) -> NDArray[np.float64]:
        """log π(a | o; θ) per step, shape batch."""

    def score(self, theta: ArrayLike, obs: ArrayLike, actions: ArrayLike) -> NDArray[np.float64]:
        """∇θ log π(a | o; θ) per step, shape batch + (n_params,)."""

    def path_score_sums(self, theta: ArrayLike, obs: ArrayLike, actions: ArrayLike,
                        weights: ArrayLike) -> NDArray[np.float64]:
        """Σ_t weights[i, t] ∇θ log π(a_{i,t} | o_{i,t}) per path i: inputs (N, T, …), output (N, n_params); how the
        estimators touch scores (REINFORCE's z, GPOMDP's reward-to-go weighting, Algorithm 1), computed without the
        (N, T, n) per-step array where the class can."""

    def fisher_metric(self, theta: ArrayLike, obs: ArrayLike, weights: ArrayLike) -> Metric:
        """Σ_i w_i F(o_i) over a flat batch of observations (M, …) with weights (M,), where
        F(o) = E_{a~π(·|o)}[∇log π ∇log πᵀ] (Theorems 1–2, §4.3), in the cheapest exact representation (a matrix,
        blocks, or a matrix-free Fisher-vector product)."""

    def fisher_rows(self, theta: ArrayLike, obs: ArrayLike, weights: ArrayLike) -> NDArray[np.float64]:
        """Per path i, Σ_t w_{i,t} F(o_{i,t}) as this policy's additive statistic (N, …): what a worker returns
        for the per-step metric; :meth:`fisher_from_rows` turns the sum of the rows into the metric."""

    def fisher_from_rows(self, theta: ArrayLike, total: ArrayLike) -> Metric:
        """The metric from a sum of :meth:`fisher_rows` rows."""

    def kl(self, theta: ArrayLike, theta_new: ArrayLike, obs: ArrayLike) -> NDArray[np.float64]:
        """KL(π_θ(·|o) ‖ π_θ'(·|o)) per observation, shape batch."""


@runtime_checkable
class FinitePolicy(Policy, Protocol):
    """A policy over ``n_observations`` observation indices and ``n_actions`` actions, with its whole table."""

    @property
    def n_observations(self) -> int:
        """Number of observations Ω."""

    @property
    def n_actions(self) -> int:
        """Number of actions A."""

    def log_probs(self, theta: ArrayLike) -> NDArray[np.float64]:
        """log π(a | o; θ) for every observation and action, shape (Ω, A)."""

    def probs(self, theta: ArrayLike) -> NDArray[np.float64]:
        """π(a | o; θ), shape (Ω, A); each row sums to one."""

    def weighted_score_sum(self, theta: ArrayLike, weights: ArrayLike) -> NDArray[np.float64]:
        """Σ_{o,a} weights[o, a] ∇θ log π(a | o; θ), shape (n_params,) — a vector–Jacobian product."""

    def observation_metric(self, theta: ArrayLike, obs_weights: ArrayLike) -> Metric:
        """Σ_o w(o) F(o) over every observation (the exact metrics of §4)."""


def check_theta(theta: ArrayLike, n_params: int) -> NDArray[np.float64]:
    """θ as a finite float vector of length ``n_params``, or a ValueError naming ``theta``."""
    theta = np.asarray(theta)
    if theta.dtype.kind not in "fiub" or theta.dtype == np.bool_:
        raise ValueError(f"theta: expected real numbers, got dtype {theta.dtype}")
    theta = theta.astype(np.float64, copy=False)
    if theta.ndim != 1 or theta.shape[0] != n_params:
        raise ValueError(f"theta: expected {n_params} parameter(s), got shape {theta.shape}")
    if not np.all(np.isfinite(theta)):
        raise ValueError("theta: contains non-finite values")
    return theta


def check_indices(values: ArrayLike, bound: int, name: str) -> NDArray[np.int64]:
    """Integers in [0, bound) as int64, or a ValueError naming ``name``."""
    arr = np.asarray(values)
    if arr.size and (not np.issubdtype(arr.dtype, np.integer) or arr.min() < 0 or arr.max() >= bound):
        raise ValueError(f"{name}: expected integers in [0, {bound})")
    return arr.astype(np.int64, copy=False)


def check_obs_actions(obs: ArrayLike, actions: ArrayLike, n_observations: int,
                      n_actions: int) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Integer index arrays of equal shape within range, or a ValueError naming the bad one."""
    obs, actions = np.asarray(obs), np.asarray(actions)
    if obs.shape != actions.shape:
        raise ValueError(f"obs/actions: shapes differ, {obs.shape} vs {actions.shape}")
    return check_indices(obs, n_observations, "obs"), check_indices(actions, n_actions, "actions")


def sample_from_probs(probs: NDArray[np.float64], uniforms: NDArray[np.float64]) -> NDArray[np.int64]:
    """One index per row of ``probs`` (…, A) by inverse-CDF lookup of one uniform per row (…,)."""
    cdf = np.cumsum(probs, axis=-1)
    return np.minimum((uniforms[..., None] * cdf[..., -1:] >= cdf).sum(axis=-1), probs.shape[-1] - 1).astype(np.int64)


def check_path_weights(shape: tuple[int, ...], weights: ArrayLike) -> NDArray[np.float64]:
    """Weights of the paths' (N, T) shape, finite, or a ValueError naming ``weights``."""
    w = np.asarray(weights, dtype=np.float64)
    if w.shape != shape[:2] or len(shape) < 2:
        raise ValueError(f"weights: expected shape {shape[:2]} like the paths (N, T), got {w.shape}")
    if not np.all(np.isfinite(w)):
        raise ValueError("weights: contain non-finite values")
    return w


class PolicyBase:
    """Shared parts of the protocol, written once over the methods each class provides (``score``,
    ``actions_from_uniforms``, ``mode``, ``fisher_metric``)."""

    n_params: int
    uniforms_per_step: int = 1
    exact_path_sums: bool = False
    """Whether every per-path quantity the estimators read (score sums, :meth:`fisher_rows`, log-likelihoods and KL)
    is computed from that path alone in a fixed order, and :meth:`fisher_rows` is a small statistic: then a range of
    paths gives exactly the whole batch's rows, a whole batch's per-step metric is made from the same rows, and the
    ``auto`` gather sends per-path sums (docs/distributed.md, "Per-path arithmetic")."""
    actions_from_uniforms: Callable[[ArrayLike, ArrayLike, ArrayLike], NDArray[Any]]
    mode: Callable[[ArrayLike, ArrayLike], NDArray[Any]]
    score: Callable[[ArrayLike, ArrayLike, ArrayLike], NDArray[np.float64]]
    fisher_metric: Callable[[ArrayLike, ArrayLike, ArrayLike], Metric]

    def _obs_batch_shape(self, obs: ArrayLike) -> tuple[int, ...]:
        """The batch shape of an observation array (all of it for index observations)."""
        return np.shape(obs)

    def sample(self, theta: ArrayLike, obs: ArrayLike, rng: np.random.Generator) -> NDArray[Any]:
        return self.actions_from_uniforms(theta, obs, rng.random((*self._obs_batch_shape(obs), self.uniforms_per_step)))

    def bind_sampler(self, theta: ArrayLike, greedy: bool = False) -> Draw:
        theta = check_theta(theta, self.n_params)
        if greedy:
            return lambda obs, u: self.mode(theta, obs)
        return lambda obs, u: self.actions_from_uniforms(theta, obs, u)

    def path_score_sums(self, theta: ArrayLike, obs: ArrayLike, actions: ArrayLike,
                        weights: ArrayLike) -> NDArray[np.float64]:
        """Through ``score``, a few paths at a time."""
        obs, actions = np.asarray(obs), np.asarray(actions)
        w = check_path_weights(obs.shape, weights)
        N, T = w.shape
        out = np.zeros((N, self.n_params))
        step = max(1, _CHUNK_ELEMENTS // max(1, T * self.n_params))
        for lo in range(0, N, step):
            hi = min(N, lo + step)
            out[lo:hi] = np.einsum("it,itn->in", w[lo:hi], self.score(theta, obs[lo:hi], actions[lo:hi]))
        return out

    def fisher_rows(self, theta: ArrayLike, obs: ArrayLike, weights: ArrayLike) -> NDArray[np.float64]:
        """Dense per-path Fisher sums (N, n, n), one :meth:`fisher_metric` per path."""
        obs = np.asarray(obs)
        w = check_path_weights(obs.shape, weights)
        return np.stack([self.fisher_metric(theta, obs[i], w[i]).to_dense() for i in range(w.shape[0])])

    def fisher_from_rows(self, theta: ArrayLike, total: ArrayLike) -> Metric:
        return DenseMetric(total)


class FeaturePolicyBase(PolicyBase):
    """Shared parts of policies over feature rows φ(x) ∈ ℝᵏ, the last axis of an observation array."""

    _k: int

    @property
    def n_features(self) -> int:
        """k, the length of φ(x)."""
        return self._k

    def _obs_batch_shape(self, obs: ArrayLike) -> tuple[int, ...]:
        return np.shape(obs)[:-1]

    def _features(self, x: ArrayLike) -> NDArray[np.float64]:
        phi = np.asarray(x, dtype=np.float64)
        if phi.ndim < 1 or phi.shape[-1] != self._k:
            raise ValueError(f"features: expected shape (..., {self._k}), got {phi.shape}")
        return phi

    def _weighted_rows(self, x: ArrayLike, weights: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Feature rows (M, k) and their weights (M,), finite and non-negative: ``fisher_metric``'s inputs."""
        phi = self._features(x)
        w = np.asarray(weights, dtype=np.float64)
        if phi.ndim != 2 or w.shape != (phi.shape[0],):
            raise ValueError(f"weights: expected shape ({phi.shape[0]},) for features {phi.shape}, got {w.shape}")
        if not np.all(np.isfinite(w)) or np.any(w < 0):
            raise ValueError("weights: must be finite and non-negative")
        return phi, w

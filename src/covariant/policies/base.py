"""The policy protocol: memoryless stochastic controllers π(a | o; θ) over finite observations (paper §1.1)."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from covariant.metric import Metric

__all__ = ["Policy", "check_path_weights", "check_theta", "check_obs_actions", "dense_path_score_sums",
           "sample_from_probs"]

_CHUNK_ELEMENTS = 2**24
"""Per-step score arrays are processed in chunks of about this many floats (128 MB)."""


@runtime_checkable
class Policy(Protocol):
    """A differentiable memoryless policy over ``n_observations`` observations and ``n_actions`` actions.

    θ is always one flat float vector of length ``n_params``.
    """

    @property
    def n_params(self) -> int:
        """Length of θ."""
        ...

    @property
    def n_observations(self) -> int:
        """Number of observations Ω the policy is defined on."""
        ...

    @property
    def n_actions(self) -> int:
        """Number of actions A."""
        ...

    def log_probs(self, theta: ArrayLike) -> NDArray[np.float64]:
        """log π(a | o; θ) for every observation and action, shape (Ω, A)."""
        ...

    def probs(self, theta: ArrayLike) -> NDArray[np.float64]:
        """π(a | o; θ), shape (Ω, A); each row sums to one."""
        ...

    def score(self, theta: ArrayLike, obs: ArrayLike, actions: ArrayLike) -> NDArray[np.float64]:
        """∇θ log π(a | o; θ) for paired arrays of observations and actions, shape (*obs.shape, n_params)."""
        ...

    def weighted_score_sum(self, theta: ArrayLike, weights: ArrayLike) -> NDArray[np.float64]:
        """Σ_{o,a} weights[o, a] ∇θ log π(a | o; θ), shape (n_params,) — a vector–Jacobian product."""
        ...

    def path_score_sums(self, theta: ArrayLike, obs: ArrayLike, actions: ArrayLike,
                        weights: ArrayLike) -> NDArray[np.float64]:
        """Σ_t weights[i, t] ∇θ log π(a_{i,t} | o_{i,t}; θ) for each path i; inputs (N, T), output (N, n_params).

        This is how sampled estimators touch scores (REINFORCE's z, GPOMDP's reward-to-go weighting, Algorithm
        1): classes compute it without materialising the (N, T, n) per-step score array where they can.
        """
        ...

    def fisher(self, theta: ArrayLike, obs: int) -> NDArray[np.float64]:
        """The policy's own Fisher matrix at one observation,
        F(o) = Σ_a π(a|o) ∇log π(a|o) ∇log π(a|o)ᵀ, shape (n_params, n_params)."""
        ...

    def fisher_metric(self, theta: ArrayLike, obs_weights: ArrayLike) -> Metric:
        """Σ_o w(o) F(o) (Theorems 1–2, §4.3) in the cheapest exact representation."""
        ...

    def sample(self, theta: ArrayLike, obs: ArrayLike, rng: np.random.Generator) -> NDArray[np.int64]:
        """Draw a ~ π(· | o; θ) for each observation in ``obs``, shape obs.shape."""
        ...


def check_theta(theta: ArrayLike, n_params: int) -> NDArray[np.float64]:
    """θ as a finite float vector of length ``n_params``, or a ValueError naming ``theta``."""
    theta = np.asarray(theta, dtype=np.float64)
    if theta.ndim != 1 or theta.shape[0] != n_params:
        raise ValueError(f"theta: expected {n_params} parameter(s), got shape {theta.shape}")
    if not np.all(np.isfinite(theta)):
        raise ValueError("theta: contains non-finite values")
    return theta


def check_obs_actions(obs: ArrayLike, actions: ArrayLike, n_observations: int,
                      n_actions: int) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Integer index arrays of equal shape within range, or a ValueError naming the bad one."""
    obs = np.asarray(obs)
    actions = np.asarray(actions)
    if obs.shape != actions.shape:
        raise ValueError(f"obs/actions: shapes differ, {obs.shape} vs {actions.shape}")
    for name, arr, bound in (("obs", obs, n_observations), ("actions", actions, n_actions)):
        if arr.size and (not np.issubdtype(arr.dtype, np.integer) or arr.min() < 0 or arr.max() >= bound):
            raise ValueError(f"{name}: expected integers in [0, {bound})")
    return obs.astype(np.int64, copy=False), actions.astype(np.int64, copy=False)


def sample_from_probs(probs: NDArray[np.float64], rng: np.random.Generator) -> NDArray[np.int64]:
    """Draw one index per row of ``probs`` (…, A) by inverse-CDF sampling with one uniform per row."""
    cdf = np.cumsum(probs, axis=-1)
    u = rng.random(probs.shape[:-1])[..., None] * cdf[..., -1:]
    idx = (u >= cdf).sum(axis=-1)
    return np.minimum(idx, probs.shape[-1] - 1).astype(np.int64)


def check_path_weights(obs: NDArray[np.int64], weights: ArrayLike) -> NDArray[np.float64]:
    """Weights of the same (N, T) shape as the observations, finite, or a ValueError naming ``weights``."""
    w = np.asarray(weights, dtype=np.float64)
    if w.shape != obs.shape or obs.ndim != 2:
        raise ValueError(f"weights: expected shape {obs.shape} like obs (N, T), got {w.shape}")
    if not np.all(np.isfinite(w)):
        raise ValueError("weights: contain non-finite values")
    return w


def dense_path_score_sums(policy: Policy, theta: ArrayLike, obs: ArrayLike, actions: ArrayLike,
                          weights: ArrayLike) -> NDArray[np.float64]:
    """Generic :meth:`Policy.path_score_sums` through ``policy.score``, a few paths at a time."""
    obs, actions = check_obs_actions(obs, actions, policy.n_observations, policy.n_actions)
    w = check_path_weights(obs, weights)
    N, T = obs.shape
    out = np.zeros((N, policy.n_params))
    step = max(1, _CHUNK_ELEMENTS // max(1, T * policy.n_params))
    for lo in range(0, N, step):
        hi = min(N, lo + step)
        out[lo:hi] = np.einsum("it,itn->in", w[lo:hi], policy.score(theta, obs[lo:hi], actions[lo:hi]))
    return out

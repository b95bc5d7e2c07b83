"""Policies over feature vectors φ(x) of continuous observations, and their bridge to the finite-model estimators.

A :class:`FeaturePolicy` is the continuous-observation counterpart of :class:`covariant.policies.Policy`: it is
evaluated at feature arrays instead of observation indices. Two classes implement it:

* :class:`~covariant.policies.LinearGaussianPolicy` for Box actions, u ~ N(s₁Kφ, diag σ²);
* :class:`LinearSoftmaxFeaturePolicy` for Discrete actions, π(a|x) ∝ exp(λ w_aᵀφ(x)) (the linear softmax of
  paper §2.2 with state features; Sutton et al. 1999's compatible form).

:class:`StepIndexedPolicy` lets the sampled estimators of :mod:`covariant.estimators` (written for finite models)
work unchanged on environment paths: each sampled step becomes its own "observation" index, so a weighted score sum
over (path, time) indices, or a metric Σ_o v(o) F(o) over visited indices, is exactly the sum over sampled steps.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from covariant.metric import DenseMetric, Metric
from covariant.policies.base import check_obs_actions, check_path_weights, check_theta
from covariant.policies.softmax import softmax_fisher_blocks

__all__ = ["FeaturePolicy", "LinearSoftmaxFeaturePolicy", "StepIndexedPolicy"]


@runtime_checkable
class FeaturePolicy(Protocol):
    """π(u | x; θ) evaluated at feature vectors x (…, k). Actions are integers (discrete) or (…, m) arrays."""

    @property
    def n_params(self) -> int:
        """Length of θ."""
        ...

    @property
    def n_features(self) -> int:
        """k."""
        ...

    @property
    def discrete(self) -> bool:
        """Whether actions are integers."""
        ...

    def log_prob(self, theta: ArrayLike, x: ArrayLike, u: ArrayLike) -> NDArray[np.float64]:
        """log π(u|x), shape (…)."""
        ...

    def score(self, theta: ArrayLike, x: ArrayLike, u: ArrayLike) -> NDArray[np.float64]:
        """∇θ log π(u|x), shape (…, n_params)."""
        ...

    def path_score_sums(self, theta: ArrayLike, x: ArrayLike, u: ArrayLike,
                        weights: ArrayLike) -> NDArray[np.float64]:
        """Σ_t w[i, t] ∇θ log π(u_{i,t}|x_{i,t}) for paths (N, T, …), shape (N, n_params)."""
        ...

    def fisher_metric(self, theta: ArrayLike, x: ArrayLike, weights: ArrayLike) -> Metric:
        """Σ_i w_i F(x_i) over feature rows x (M, k)."""
        ...

    def kl(self, theta: ArrayLike, theta_new: ArrayLike, x: ArrayLike) -> NDArray[np.float64]:
        """KL(π_θ(·|x) ‖ π_θ'(·|x)), shape (…)."""
        ...

    def sample(self, theta: ArrayLike, x: ArrayLike, rng: np.random.Generator) -> NDArray[np.generic]:
        """Actions drawn from π(·|x)."""
        ...

    def mode(self, theta: ArrayLike, x: ArrayLike) -> NDArray[np.generic]:
        """The most likely actions (greedy evaluation)."""
        ...


class LinearSoftmaxFeaturePolicy:
    """π(a|x) = exp(λ w_aᵀφ) / Σ_b exp(λ w_bᵀφ) with θ = vec(W), W (A, k) stored row by row.

    Score: λ (e_a − π(·|x)) ⊗ φ(x). Fisher: F(x) = λ² (diag π − ππᵀ) ⊗ φφᵀ (paper §2.2's softmax Fisher with
    state features). At θ = 0 the policy is uniform.
    """

    def __init__(self, n_features: int, n_actions: int, scale: float = 1.0) -> None:
        if isinstance(n_features, bool) or int(n_features) != n_features or n_features < 1:
            raise ValueError(f"n_features: must be an integer >= 1, got {n_features!r}")
        if isinstance(n_actions, bool) or int(n_actions) != n_actions or n_actions < 2:
            raise ValueError(f"n_actions: must be an integer >= 2, got {n_actions!r}")
        if not (isinstance(scale, (int, float)) and math.isfinite(scale) and scale != 0):
            raise ValueError(f"scale: must be finite and non-zero, got {scale!r}")
        self._k = int(n_features)
        self.n_actions = int(n_actions)
        self.scale = float(scale)

    @property
    def n_features(self) -> int:
        return self._k

    @property
    def n_params(self) -> int:
        return self.n_actions * self._k

    @property
    def discrete(self) -> bool:
        return True

    def _features(self, x: ArrayLike) -> NDArray[np.float64]:
        phi = np.asarray(x, dtype=np.float64)
        if phi.ndim < 1 or phi.shape[-1] != self._k:
            raise ValueError(f"features: expected shape (..., {self._k}), got {phi.shape}")
        return phi

    def _actions(self, u: ArrayLike, shape: tuple[int, ...]) -> NDArray[np.int64]:
        a = np.asarray(u)
        if a.shape != shape:
            raise ValueError(f"actions: expected shape {shape}, got {a.shape}")
        if a.size and (not np.issubdtype(a.dtype, np.integer) or a.min() < 0 or a.max() >= self.n_actions):
            raise ValueError(f"actions: expected integers in [0, {self.n_actions})")
        return a.astype(np.int64, copy=False)

    def log_probs(self, theta: ArrayLike, x: ArrayLike) -> NDArray[np.float64]:
        """log π(·|x) for every action, shape (…, A), by log-sum-exp."""
        W = check_theta(theta, self.n_params).reshape(self.n_actions, self._k)
        logits = self.scale * (self._features(x) @ W.T)
        shifted = logits - logits.max(axis=-1, keepdims=True)
        return shifted - np.log(np.exp(shifted).sum(axis=-1, keepdims=True))

    def probs(self, theta: ArrayLike, x: ArrayLike) -> NDArray[np.float64]:
        """π(·|x), shape (…, A)."""
        return np.exp(self.log_probs(theta, x))

    def log_prob(self, theta: ArrayLike, x: ArrayLike, u: ArrayLike) -> NDArray[np.float64]:
        lp = self.log_probs(theta, x)
        a = self._actions(u, lp.shape[:-1])
        return np.take_along_axis(lp, a[..., None], axis=-1)[..., 0]

    def _centred(self, theta: ArrayLike, phi: NDArray[np.float64], u: ArrayLike) -> NDArray[np.float64]:
        """e_a − π(·|x), shape (…, A)."""
        pi = self.probs(theta, phi)
        a = self._actions(u, pi.shape[:-1])
        out = -pi
        np.put_along_axis(out, a[..., None], np.take_along_axis(out, a[..., None], axis=-1) + 1.0, axis=-1)
        return out

    def score(self, theta: ArrayLike, x: ArrayLike, u: ArrayLike) -> NDArray[np.float64]:
        phi = self._features(x)
        c = self._centred(theta, phi, u)
        return self.scale * (c[..., :, None] * phi[..., None, :]).reshape(phi.shape[:-1] + (self.n_params,))

    def path_score_sums(self, theta: ArrayLike, x: ArrayLike, u: ArrayLike,
                        weights: ArrayLike) -> NDArray[np.float64]:
        phi = self._features(x)
        w = np.asarray(weights, dtype=np.float64)
        if phi.ndim != 3 or w.shape != phi.shape[:2]:
            raise ValueError(f"weights: expected shape {phi.shape[:2]} like the paths (N, T), got {w.shape}")
        c = self._centred(theta, phi, u) * w[..., None]
        return self.scale * np.einsum("ita,itl->ial", c, phi).reshape(phi.shape[0], -1)

    def fisher_metric(self, theta: ArrayLike, x: ArrayLike, weights: ArrayLike) -> DenseMetric:
        """Σ_i w_i λ² (diag π_i − π_iπ_iᵀ) ⊗ φ_iφ_iᵀ: block (a, b) is λ² Φᵀ diag(w F_i[a, b]) Φ."""
        phi = self._features(x)
        w = np.asarray(weights, dtype=np.float64)
        if phi.ndim != 2 or w.shape != (phi.shape[0],):
            raise ValueError(f"weights: expected shape ({phi.shape[0]},) for features {phi.shape}, got {w.shape}")
        if not np.all(np.isfinite(w)) or np.any(w < 0):
            raise ValueError("weights: must be finite and non-negative")
        keep = w > 0
        phi, w = phi[keep], w[keep]
        F = softmax_fisher_blocks(self.probs(theta, phi)) * w[:, None, None]  # (M, A, A)
        A, k = self.n_actions, self._k
        G = np.empty((A, k, A, k))
        for a in range(A):
            for b in range(a, A):
                block = (phi * F[:, a, b][:, None]).T @ phi
                G[a, :, b, :] = block
                G[b, :, a, :] = block.T
        return DenseMetric(self.scale ** 2 * G.reshape(A * k, A * k))

    def kl(self, theta: ArrayLike, theta_new: ArrayLike, x: ArrayLike) -> NDArray[np.float64]:
        lp, lq = self.log_probs(theta, x), self.log_probs(theta_new, x)
        return np.maximum((np.exp(lp) * (lp - lq)).sum(axis=-1), 0.0)

    def sample(self, theta: ArrayLike, x: ArrayLike, rng: np.random.Generator) -> NDArray[np.int64]:
        """One uniform per row, inverse CDF."""
        pi = self.probs(theta, x)
        cdf = np.cumsum(pi, axis=-1)
        u = rng.random(pi.shape[:-1])[..., None] * cdf[..., -1:]
        return np.minimum((u >= cdf).sum(axis=-1), self.n_actions - 1).astype(np.int64)

    def mode(self, theta: ArrayLike, x: ArrayLike) -> NDArray[np.int64]:
        return self.log_probs(theta, x).argmax(axis=-1).astype(np.int64)

    def bind_sampler(self, theta: ArrayLike, greedy: bool = False
                     ) -> Callable[[NDArray[np.float64], np.random.Generator], NDArray[np.int64]]:
        """``draw(x, rng)``: :meth:`sample` (or :meth:`mode`) at a fixed θ, checked once — the same numbers."""
        check_theta(theta, self.n_params)
        if greedy:
            return lambda x, rng: self.mode(theta, x)
        return lambda x, rng: self.sample(theta, x, rng)

    def __repr__(self) -> str:
        return f"LinearSoftmaxFeaturePolicy(features={self._k}, actions={self.n_actions}, scale={self.scale:g})"


class StepIndexedPolicy:
    """A :class:`FeaturePolicy` seen as a finite-observation :class:`~covariant.policies.Policy` whose observation
    (and action) indices are the sampled steps: index i = path·T + t stands for (φ(x_{path,t}), u_{path,t}).

    It implements what the estimators use — ``path_score_sums``, ``score``, ``fisher_metric`` — so that
    :func:`covariant.estimators.estimate` computes GPOMDP / REINFORCE gradients and the per-step or Algorithm-1
    metrics over environment paths without change.

    ``valid`` (steps,) marks real steps. An index that is not valid stands for the zero-reward absorbing state an
    episode sits in after it terminated: no action is taken there, so its score is 0 and it adds nothing to the
    metric. Presenting every path as full length this way keeps GPOMDP's per-time baseline unbiased when the
    episode length depends on the actions (a baseline averaged only over the paths still running at t would be
    correlated with the earlier actions; on CartPole, whose reward is 1 while running, it cancels every reward).
    """

    def __init__(self, policy: FeaturePolicy, features: ArrayLike, actions: ArrayLike,
                 valid: ArrayLike | None = None, paths: tuple[NDArray[np.int64], NDArray[np.float64], NDArray[Any],
                                                              NDArray[np.bool_]] | None = None) -> None:
        phi = np.asarray(features, dtype=np.float64)
        if phi.ndim != 2 or phi.shape[1] != policy.n_features:
            raise ValueError(f"features: expected shape (steps, {policy.n_features}), got {phi.shape}")
        u = np.asarray(actions)
        if u.shape[0] != phi.shape[0]:
            raise ValueError(f"actions: expected {phi.shape[0]} rows like the features, got shape {u.shape}")
        mask = np.ones(phi.shape[0], dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
        if mask.shape != (phi.shape[0],):
            raise ValueError(f"valid: expected shape ({phi.shape[0]},), got {mask.shape}")
        self.policy = policy
        self.features = phi
        self.actions = u
        self.valid = mask
        # (index, features (N, T, k), actions (N, T, …), mask (N, T)): when the estimators pass exactly this index
        # array, the per-path arrays are used as they are instead of gathered again.
        self._paths = paths

    @property
    def n_params(self) -> int:
        return self.policy.n_params

    @property
    def n_observations(self) -> int:
        return int(self.features.shape[0])

    @property
    def n_actions(self) -> int:
        return int(self.features.shape[0])

    def _lookup(self, obs: ArrayLike, actions: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.generic]]:
        o, a = check_obs_actions(obs, actions, self.n_observations, self.n_actions)
        return self.features[o], self.actions[a]

    def score(self, theta: ArrayLike, obs: ArrayLike, actions: ArrayLike) -> NDArray[np.float64]:
        x, u = self._lookup(obs, actions)
        o = np.asarray(obs)
        return self.policy.score(theta, x, u) * self.valid[o][..., None]

    def path_score_sums(self, theta: ArrayLike, obs: ArrayLike, actions: ArrayLike,
                        weights: ArrayLike) -> NDArray[np.float64]:
        if self._paths is not None and obs is self._paths[0] and actions is self._paths[0]:
            index, x, u, mask = self._paths
            return self.policy.path_score_sums(theta, x, u, check_path_weights(index, weights) * mask)
        x, u = self._lookup(obs, actions)
        o = np.asarray(obs)
        w = check_path_weights(o, weights) * self.valid[o]
        return self.policy.path_score_sums(theta, x, u, w)

    def fisher_metric(self, theta: ArrayLike, obs_weights: ArrayLike) -> Metric:
        w = np.asarray(obs_weights, dtype=np.float64)
        if w.shape != (self.n_observations,):
            raise ValueError(f"obs_weights: expected shape ({self.n_observations},), got {w.shape}")
        return self.policy.fisher_metric(theta, self.features, w * self.valid)

"""Reparameterized policies θ = f(η): the same family of controllers under other coordinates (paper §2.1).

A covariant rule moves the *policy* the same way whatever the coordinates; these wrappers are the tool for checking
that. Scores follow the chain rule ∇η log π = Jᵀ ∇θ log π with J = ∂θ/∂η, and every Fisher matrix is pulled back as
Jᵀ F J."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from covariant.metric import Metric
from covariant.policies.base import Draw, Policy, check_theta

__all__ = ["LinearReparameterizedPolicy", "ReparameterizedPolicy", "ScaledPolicy"]


class ReparameterizedPolicy:
    """The policy ``inner`` seen through θ = forward(η), with Jacobian ``jacobian(η)`` of shape (n_θ, n_η). Every part
    of the protocol is the inner policy's at f(η): scores and score sums are multiplied by J, metrics pulled back as
    Jᵀ G J; sampling, probabilities and KL are unchanged. A finite inner policy keeps its table."""

    def __init__(self, inner: Policy, n_params: int, forward: Callable[[NDArray[np.float64]], NDArray[np.float64]],
                 jacobian: Callable[[NDArray[np.float64]], NDArray[np.float64]]) -> None:
        if isinstance(n_params, bool) or int(n_params) != n_params or int(n_params) < 1:
            raise ValueError(f"n_params: must be a positive integer, got {n_params!r}")
        self.inner, self._n_params, self._forward, self._jacobian = inner, int(n_params), forward, jacobian

    @property
    def n_params(self) -> int:
        return self._n_params

    @property
    def uniforms_per_step(self) -> int:
        return self.inner.uniforms_per_step

    @property
    def n_observations(self) -> int:
        return self.inner.n_observations  # type: ignore[attr-defined, no-any-return]

    @property
    def n_actions(self) -> int:
        return self.inner.n_actions  # type: ignore[attr-defined, no-any-return]

    def inner_theta(self, eta: ArrayLike) -> NDArray[np.float64]:
        """θ = f(η)."""
        return np.asarray(self._forward(check_theta(eta, self._n_params)), dtype=np.float64)

    def jacobian(self, eta: ArrayLike) -> NDArray[np.float64]:
        """∂θ/∂η at η, shape (inner.n_params, n_params)."""
        J = np.asarray(self._jacobian(check_theta(eta, self._n_params)), dtype=np.float64)
        if J.shape != (self.inner.n_params, self._n_params):
            raise ValueError(f"jacobian: expected shape ({self.inner.n_params}, {self._n_params}), got {J.shape}")
        return J

    def log_probs(self, theta: ArrayLike) -> NDArray[np.float64]:
        return self.inner.log_probs(self.inner_theta(theta))  # type: ignore[attr-defined, no-any-return]

    def probs(self, theta: ArrayLike) -> NDArray[np.float64]:
        return self.inner.probs(self.inner_theta(theta))  # type: ignore[attr-defined, no-any-return]

    def actions_from_uniforms(self, theta: ArrayLike, obs: ArrayLike, uniforms: ArrayLike) -> NDArray[Any]:
        return self.inner.actions_from_uniforms(self.inner_theta(theta), obs, uniforms)

    def sample(self, theta: ArrayLike, obs: ArrayLike, rng: np.random.Generator) -> NDArray[Any]:
        return self.inner.sample(self.inner_theta(theta), obs, rng)

    def bind_sampler(self, theta: ArrayLike, greedy: bool = False) -> Draw:
        return self.inner.bind_sampler(self.inner_theta(theta), greedy)

    def mode(self, theta: ArrayLike, obs: ArrayLike) -> NDArray[Any]:
        return self.inner.mode(self.inner_theta(theta), obs)

    def log_prob(self, theta: ArrayLike, obs: ArrayLike, actions: ArrayLike) -> NDArray[np.float64]:
        return self.inner.log_prob(self.inner_theta(theta), obs, actions)

    def kl(self, theta: ArrayLike, theta_new: ArrayLike, obs: ArrayLike) -> NDArray[np.float64]:
        return self.inner.kl(self.inner_theta(theta), self.inner_theta(theta_new), obs)

    def kl_table(self, theta: ArrayLike, theta_new: ArrayLike) -> NDArray[np.float64]:
        return self.inner.kl_table(self.inner_theta(theta), self.inner_theta(theta_new))  # type: ignore[attr-defined]

    def score(self, theta: ArrayLike, obs: ArrayLike, actions: ArrayLike) -> NDArray[np.float64]:
        return self.inner.score(self.inner_theta(theta), obs, actions) @ self.jacobian(theta)

    def weighted_score_sum(self, theta: ArrayLike, weights: ArrayLike) -> NDArray[np.float64]:
        inner = self.inner.weighted_score_sum(self.inner_theta(theta), weights)  # type: ignore[attr-defined]
        return self.jacobian(theta).T @ inner

    def path_score_sums(self, theta: ArrayLike, obs: ArrayLike, actions: ArrayLike,
                        weights: ArrayLike) -> NDArray[np.float64]:
        return self.inner.path_score_sums(self.inner_theta(theta), obs, actions, weights) @ self.jacobian(theta)

    def fisher(self, theta: ArrayLike, obs: int) -> NDArray[np.float64]:
        J = self.jacobian(theta)
        return J.T @ self.inner.fisher(self.inner_theta(theta), obs) @ J  # type: ignore[attr-defined]

    def _pull_back(self, theta: ArrayLike, metric: Metric) -> Metric:
        return metric.congruent(self.jacobian(theta))

    def fisher_metric(self, theta: ArrayLike, obs: ArrayLike, weights: ArrayLike) -> Metric:
        return self._pull_back(theta, self.inner.fisher_metric(self.inner_theta(theta), obs, weights))

    def observation_metric(self, theta: ArrayLike, obs_weights: ArrayLike) -> Metric:
        inner = self.inner.observation_metric(self.inner_theta(theta), obs_weights)  # type: ignore[attr-defined]
        return self._pull_back(theta, inner)

    def fisher_rows(self, theta: ArrayLike, obs: ArrayLike, weights: ArrayLike) -> NDArray[np.float64]:
        return self.inner.fisher_rows(self.inner_theta(theta), obs, weights)

    def fisher_from_rows(self, theta: ArrayLike, total: ArrayLike) -> Metric:
        return self._pull_back(theta, self.inner.fisher_from_rows(self.inner_theta(theta), total))


class LinearReparameterizedPolicy(ReparameterizedPolicy):
    """θ = M η + b for a fixed matrix M (n_θ, n_η) and offset b."""

    def __init__(self, inner: Policy, matrix: ArrayLike, offset: ArrayLike | None = None) -> None:
        M = np.array(matrix, dtype=np.float64)
        if M.ndim != 2 or M.shape[0] != inner.n_params:
            raise ValueError(f"matrix: expected shape ({inner.n_params}, m), got {M.shape}")
        if not np.all(np.isfinite(M)):
            raise ValueError("matrix: contains non-finite values")
        b = np.zeros(inner.n_params) if offset is None else np.array(offset, dtype=np.float64)
        if b.shape != (inner.n_params,) or not np.all(np.isfinite(b)):
            raise ValueError(f"offset: expected a finite vector of length {inner.n_params}")
        M.setflags(write=False)
        b.setflags(write=False)
        self.matrix, self.offset = M, b
        super().__init__(inner, M.shape[1], forward=lambda eta: M @ eta + b, jacobian=lambda eta: M)

    def eta_from_theta(self, theta: ArrayLike) -> NDArray[np.float64]:
        """A least-squares η with M η + b = θ (exact when θ − b lies in the range of M)."""
        return np.linalg.lstsq(self.matrix, check_theta(theta, self.inner.n_params) - self.offset, rcond=None)[0]


class ScaledPolicy(ReparameterizedPolicy):
    """θ = λ η: a scalar change of units. Keeps the inner metric's representation (it is just λ² times it)."""

    def __init__(self, inner: Policy, scale: float) -> None:
        if not np.isfinite(scale) or scale == 0:
            raise ValueError(f"scale: must be finite and non-zero, got {scale}")
        self.scale = float(scale)
        n = inner.n_params
        super().__init__(inner, n, forward=lambda eta: self.scale * eta, jacobian=lambda eta: self.scale * np.eye(n))

    def score(self, theta: ArrayLike, obs: ArrayLike, actions: ArrayLike) -> NDArray[np.float64]:
        return self.scale * self.inner.score(self.inner_theta(theta), obs, actions)

    def weighted_score_sum(self, theta: ArrayLike, weights: ArrayLike) -> NDArray[np.float64]:
        return self.scale * self.inner.weighted_score_sum(self.inner_theta(theta), weights)  # type: ignore

    def path_score_sums(self, theta: ArrayLike, obs: ArrayLike, actions: ArrayLike,
                        weights: ArrayLike) -> NDArray[np.float64]:
        return self.scale * self.inner.path_score_sums(self.inner_theta(theta), obs, actions, weights)

    def fisher(self, theta: ArrayLike, obs: int) -> NDArray[np.float64]:
        return self.scale ** 2 * self.inner.fisher(self.inner_theta(theta), obs)  # type: ignore[attr-defined]

    def _pull_back(self, theta: ArrayLike, metric: Metric) -> Metric:
        return metric.scaled(self.scale ** 2)

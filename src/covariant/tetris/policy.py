"""The Gibbs policy over afterstates, π(a|s) ∝ exp(θᵀφ(s, a)), in closed form for one state.

For a linear-in-features softmax over the placements a of the current piece (Kakade, *A Natural Policy
Gradient*, NIPS 2002, §4 (Tetris); Bagnell & Schneider 2003, §2.2's Boltzmann policy with features):

* score ∇θ log π(a|s) = φ(s, a) − E_π[φ(s, ·)];
* per-state Fisher F(s) = E_π[∇log π ∇log πᵀ] = Cov_π[φ(s, ·)] (the covariance of the afterstate features
  under π), whose mean over visited states is the average-reward metric of Theorem 1 in its per-step form.

Placements that lose the game get probability 0 while any other placement exists (the simulator's rule). These
functions are the reference the compiled game loop is tested against; the loop computes the same sums in place.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from covariant.metric import DenseMetric
from covariant.policies.base import PolicyBase, check_theta, sample_from_probs

__all__ = ["GibbsPolicy", "Placements", "gibbs_fisher", "gibbs_log_probs", "gibbs_probs", "gibbs_score",
           "greedy_action"]


def _allowed(n: int, game_over: ArrayLike | None) -> NDArray[np.bool_]:
    if game_over is None:
        return np.ones(n, dtype=bool)
    over = np.asarray(game_over, dtype=bool)
    return ~over if (~over).any() else np.ones(n, dtype=bool)


def gibbs_log_probs(theta: ArrayLike, features: ArrayLike, game_over: ArrayLike | None = None) -> NDArray[np.float64]:
    """log π(a|s) for every placement (−inf for excluded losing placements), computed stably."""
    phi = np.asarray(features, dtype=np.float64)
    s = phi @ np.asarray(theta, dtype=np.float64)
    s = np.where(_allowed(s.shape[0], game_over), s, -np.inf)
    top = np.max(s)
    return s - (top + np.log(np.sum(np.exp(s - top))))


def gibbs_probs(theta: ArrayLike, features: ArrayLike, game_over: ArrayLike | None = None) -> NDArray[np.float64]:
    """π(·|s) ∝ exp(θᵀφ(s, ·)) over the allowed placements."""
    return np.exp(gibbs_log_probs(theta, features, game_over))


def gibbs_score(theta: ArrayLike, features: ArrayLike, action: int,
                game_over: ArrayLike | None = None) -> NDArray[np.float64]:
    """∇θ log π(a|s) = φ(s, a) − E_π[φ(s, ·)] (Kakade 2002, §4)."""
    phi = np.asarray(features, dtype=np.float64)
    return phi[action] - gibbs_probs(theta, phi, game_over) @ phi


def gibbs_fisher(theta: ArrayLike, features: ArrayLike, game_over: ArrayLike | None = None) -> NDArray[np.float64]:
    """F(s) = Σ_a π(a|s) ψ_a ψ_aᵀ = Cov_π[φ(s, ·)] (Bagnell & Schneider 2003, §2.4's per-state Fisher)."""
    phi = np.asarray(features, dtype=np.float64)
    p = gibbs_probs(theta, phi, game_over)
    centred = phi - p @ phi
    return (centred * p[:, None]).T @ centred


def greedy_action(theta: ArrayLike, features: ArrayLike, game_over: ArrayLike | None = None) -> int:
    """argmax_a θᵀφ(s, a) over the allowed placements (the first on ties)."""
    s = np.asarray(features, dtype=np.float64) @ np.asarray(theta, dtype=np.float64)
    return int(np.argmax(np.where(_allowed(s.shape[0], game_over), s, -np.inf)))


@dataclass(frozen=True)
class Placements:
    """An observation input of :class:`GibbsPolicy`: the afterstate features of every placement, (…, P, k), and
    which placements the policy may choose, (…, P) (losing ones are excluded while another exists)."""

    features: NDArray[np.float64]
    allowed: NDArray[np.bool_]

    def __getitem__(self, index: Any) -> Placements:
        return Placements(self.features[index], self.allowed[index])

    @property
    def shape(self) -> tuple[int, ...]:
        """The batch shape."""
        return tuple(self.allowed.shape[:-1])


class GibbsPolicy(PolicyBase):
    """π(a|s) ∝ exp(θᵀφ(s, a)) over the allowed placements of a state (Kakade 2002, §4), as a policy of the
    protocol over :class:`Placements`. The simulator's compiled loop computes the same quantities in place
    (:mod:`covariant.samplers.tetris`); this class is their reference and serves users of ``covariant/Tetris-v0``."""

    def __init__(self, n_features: int) -> None:
        if isinstance(n_features, bool) or int(n_features) != n_features or n_features < 1:
            raise ValueError(f"n_features: must be an integer >= 1, got {n_features!r}")
        self.n_params = int(n_features)

    def _obs_batch_shape(self, obs: Any) -> tuple[int, ...]:
        return obs.shape  # type: ignore[no-any-return]

    def log_probs(self, theta: ArrayLike, obs: Placements) -> NDArray[np.float64]:
        """log π(·|s) per placement, −inf where not allowed, shape (…, P)."""
        s = np.where(obs.allowed, obs.features @ check_theta(theta, self.n_params), -np.inf)
        top = s.max(axis=-1, keepdims=True)
        return s - (top + np.log(np.exp(s - top).sum(axis=-1, keepdims=True)))

    def actions_from_uniforms(self, theta: ArrayLike, obs: Placements, uniforms: ArrayLike) -> NDArray[np.int64]:
        return sample_from_probs(np.exp(self.log_probs(theta, obs)), np.asarray(uniforms, dtype=np.float64)[..., 0])

    def mode(self, theta: ArrayLike, obs: Placements) -> NDArray[np.int64]:
        return self.log_probs(theta, obs).argmax(axis=-1).astype(np.int64)

    def log_prob(self, theta: ArrayLike, obs: Placements, actions: ArrayLike) -> NDArray[np.float64]:
        lp = self.log_probs(theta, obs)
        return np.take_along_axis(lp, np.asarray(actions, dtype=np.int64)[..., None], axis=-1)[..., 0]

    def score(self, theta: ArrayLike, obs: Placements, actions: ArrayLike) -> NDArray[np.float64]:
        """φ(s, a) − E_π[φ(s, ·)]."""
        p = np.exp(self.log_probs(theta, obs))
        chosen = np.take_along_axis(obs.features, np.asarray(actions, dtype=np.int64)[..., None, None], axis=-2)
        return chosen[..., 0, :] - np.einsum("...p,...pk->...k", p, obs.features)

    def fisher_metric(self, theta: ArrayLike, obs: Placements, weights: ArrayLike) -> DenseMetric:
        """Σ_i w_i Cov_π[φ(s_i, ·)] (the per-state Fisher of §2.4)."""
        p = np.exp(self.log_probs(theta, obs))
        centred = obs.features - np.einsum("mp,mpk->mk", p, obs.features)[:, None, :]
        w = np.asarray(weights, dtype=np.float64)
        return DenseMetric(np.einsum("m,mp,mpk,mpl->kl", w, p, centred, centred))

    def kl(self, theta: ArrayLike, theta_new: ArrayLike, obs: Placements) -> NDArray[np.float64]:
        lp, lq = self.log_probs(theta, obs), self.log_probs(theta_new, obs)
        p = np.exp(lp)
        return np.maximum(np.where(p > 0, p * (lp - np.where(p > 0, lq, 0.0)), 0.0).sum(axis=-1), 0.0)

    def __repr__(self) -> str:
        return f"GibbsPolicy(features={self.n_params})"

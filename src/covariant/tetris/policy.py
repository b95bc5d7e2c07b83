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

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["gibbs_fisher", "gibbs_log_probs", "gibbs_probs", "gibbs_score", "greedy_action"]


def _allowed(n: int, game_over: ArrayLike | None) -> NDArray[np.bool_]:
    if game_over is None:
        return np.ones(n, dtype=bool)
    over = np.asarray(game_over, dtype=bool)
    return ~over if (~over).any() else np.ones(n, dtype=bool)


def gibbs_log_probs(theta: ArrayLike, features: ArrayLike, game_over: ArrayLike | None = None) -> NDArray[np.float64]:
    """log π(a|s) for every placement (−inf for excluded losing placements), computed stably."""
    phi = np.asarray(features, dtype=np.float64)
    s = phi @ np.asarray(theta, dtype=np.float64)
    allowed = _allowed(s.shape[0], game_over)
    s = np.where(allowed, s, -np.inf)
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

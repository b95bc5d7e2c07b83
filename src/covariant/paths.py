"""A batch of sampled paths (paper §1.1: paths ξ = (s_0, o_0, a_0, s_1, …) drawn from p(ξ; θ)).

Paths are stored padded to a common length T: entry [i, t] is meaningful when t < lengths[i]. Per-step scores
are not stored — the estimators ask the policy for weighted score sums (``Policy.path_score_sums``), which
tabular policies compute without an (N, T, n) array.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.signal
from numpy.typing import NDArray

__all__ = ["PathBatch", "discounted_suffix_sums"]


def discounted_suffix_sums(values: NDArray[np.float64], factor: float) -> NDArray[np.float64]:
    """c[i, t] = Σ_{u ≥ t} factor^{u − t} values[i, u] along the last axis (a reversed first-order IIR filter)."""
    if factor == 0.0:
        return values.copy()
    reversed_values = values[..., ::-1]
    return scipy.signal.lfilter([1.0], [1.0, -factor], reversed_values, axis=-1)[..., ::-1]


@dataclass(frozen=True, eq=False)
class PathBatch:
    """N sampled paths padded to length T.

    Attributes
    ----------
    states, observations, actions:
        (N, T) integer arrays (padding: 0).
    rewards:
        (N, T) float array, R(s_t, a_t) as received (padding: 0).
    lengths:
        (N,) number of valid steps of each path.
    terminated:
        (N,) whether a path ended by the 1 − γ termination of §4.2 (rather than by reaching the horizon).
    """

    states: NDArray[np.int64]
    observations: NDArray[np.int64]
    actions: NDArray[np.int64]
    rewards: NDArray[np.float64]
    lengths: NDArray[np.int64]
    terminated: NDArray[np.bool_]

    def __post_init__(self) -> None:
        shape = self.observations.shape
        if len(shape) != 2:
            raise ValueError(f"observations: expected (N, T), got shape {shape}")
        for name in ("states", "actions", "rewards"):
            if getattr(self, name).shape != shape:
                raise ValueError(f"{name}: shape {getattr(self, name).shape} differs from observations {shape}")
        if self.lengths.shape != (shape[0],) or self.terminated.shape != (shape[0],):
            raise ValueError(f"lengths/terminated: expected shape ({shape[0]},)")
        if np.any(self.lengths < 0) or np.any(self.lengths > shape[1]):
            raise ValueError(f"lengths: must lie in [0, {shape[1]}]")

    @property
    def n_paths(self) -> int:
        """N."""
        return int(self.observations.shape[0])

    @property
    def horizon(self) -> int:
        """The padded length T."""
        return int(self.observations.shape[1])

    @property
    def n_steps(self) -> int:
        """Total number of valid steps Σ_i lengths[i] (the sample cost)."""
        return int(self.lengths.sum())

    @property
    def mask(self) -> NDArray[np.bool_]:
        """(N, T): True where a step is valid."""
        return np.arange(self.horizon)[None, :] < self.lengths[:, None]

    def step_discounts(self, discount: float | None) -> NDArray[np.float64]:
        """(N, T) weights γᵗ on valid steps (1 without discounting), 0 on padding."""
        weights = self.mask.astype(np.float64)
        if discount is not None:
            weights *= discount ** np.arange(self.horizon)[None, :]
        return weights

    def returns(self, discount: float | None = None) -> NDArray[np.float64]:
        """Σ_t γᵗ r_t for each path (γ = 1 when ``discount`` is None)."""
        return (self.rewards * self.step_discounts(discount)).sum(axis=1)

    def rewards_to_go(self, discount: float | None = None) -> NDArray[np.float64]:
        """G[i, t] = Σ_{u ≥ t} γᵘ r_u (absolute discounting, as GPOMDP for the start-state objective uses)."""
        return discounted_suffix_sums(self.rewards * self.step_discounts(discount), 1.0)

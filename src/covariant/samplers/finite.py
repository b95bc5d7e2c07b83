"""A vectorized sampler for finite MDPs and POMDPs: all paths advance together, one numpy step per time step.

Randomness has a fixed layout, so that every backend that follows it produces the same paths from the same
``numpy.random.Generator``: a batch of N paths with horizon T consumes exactly N + 4·T·N uniforms — first N for
the start states, then for each time step t a (4, N) block whose rows drive the observation, the action, the
next state and the 1 − γ termination test (§4.2), in that order. The whole block is consumed even when every path
has terminated early. Each categorical draw is an inverse-CDF lookup with one uniform.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from covariant.models import FiniteModel
from covariant.paths import PathBatch
from covariant.policies.base import Policy, check_theta

__all__ = ["CumulativeTable", "FiniteModelSampler", "SAMPLER_BACKENDS", "uniforms_needed"]

_TIME_CHUNK_ELEMENTS = 2**22
"""Uniforms are drawn a block of time steps at a time, about this many at once (32 MB)."""


def uniforms_needed(n_paths: int, horizon: int) -> int:
    """How many uniforms one batch consumes: N for the start states and 4 per path per time step."""
    return n_paths + 4 * horizon * n_paths


class CumulativeTable:
    """Inverse-CDF sampling from many categorical rows at once.

    The rows' cumulative sums, each shifted by its row index, form one ascending array, so a draw from row k with
    uniform u is ``searchsorted(table, k + u, side="right") − k·M``: one binary search per draw, whatever M.
    """

    def __init__(self, probs: NDArray[np.float64]) -> None:
        if probs.ndim != 2:
            raise ValueError(f"probs: expected (rows, outcomes), got shape {probs.shape}")
        self.n_rows, self.n_outcomes = probs.shape
        cdf = np.cumsum(probs, axis=1)
        cdf[:, -1] = np.maximum(cdf[:, -1], 1.0)  # rows sum to 1 within 1e-8: never fall off the end
        self.table = (cdf + np.arange(self.n_rows)[:, None]).ravel()

    def draw(self, rows: NDArray[np.int64], u: NDArray[np.float64]) -> NDArray[np.int64]:
        """One outcome per (row, uniform) pair."""
        idx = np.searchsorted(self.table, rows + u, side="right") - rows * self.n_outcomes
        return np.clip(idx, 0, self.n_outcomes - 1)


def _check_count(value: int, field: str, minimum: int = 1) -> int:
    if isinstance(value, bool) or int(value) != value or value < minimum:
        raise ValueError(f"{field}: must be an integer >= {minimum}, got {value}")
    return int(value)


SAMPLER_BACKENDS: tuple[str, ...] = ("numpy", "numba")


class FiniteModelSampler:
    """Samples paths of a :class:`FiniteModel` under any :class:`Policy` over its observations.

    ``backend`` is ``numpy`` (all paths advance together, one vectorized numpy step per time step) or ``numba``
    (a compiled loop per path — much faster for few, long paths such as the average objective's; needs the
    ``numba`` extra). Both follow the same randomness layout and return identical paths for the same generator.
    """

    def __init__(self, model: FiniteModel, backend: str = "numpy") -> None:
        if backend not in SAMPLER_BACKENDS:
            raise ValueError(f"backend: unknown '{backend}' (choose from {', '.join(SAMPLER_BACKENDS)})")
        if backend == "numba":
            try:
                from covariant.samplers import _numba_kernel
            except ImportError as exc:
                raise ValueError(f"backend: 'numba' needs the numba package (pip install 'covariant[numba]'): "
                                 f"{exc}") from None
            self._kernel = _numba_kernel.advance_block
        self.backend = backend
        self.model = model
        S, A = model.n_states, model.n_actions
        self._start = CumulativeTable(model.start[None, :])
        self._transitions = CumulativeTable(model.transitions.reshape(S * A, S))
        self._observations = CumulativeTable(model.observation_matrix) if model.is_pomdp else None

    def sample(self, policy: Policy, theta: ArrayLike, n_paths: int, horizon: int, rng: np.random.Generator,
               continue_prob: float | None = None) -> PathBatch:
        """Draw ``n_paths`` paths of at most ``horizon`` steps.

        ``continue_prob`` = γ ends each path after each step with probability 1 − γ (the discounted problem as an
        undiscounted one with termination, §4.2); ``None`` runs every path for the full horizon.
        """
        model = self.model
        if policy.n_observations != model.n_observations or policy.n_actions != model.n_actions:
            raise ValueError(f"policy: acts on {policy.n_observations} observation(s) and {policy.n_actions} "
                             f"action(s), but the model '{model.name}' has {model.n_observations} and "
                             f"{model.n_actions}")
        N = _check_count(n_paths, "episodes")
        T = _check_count(horizon, "horizon")
        if continue_prob is not None and not 0.0 <= continue_prob < 1.0:
            raise ValueError(f"discount: the continuation probability must be in [0, 1), got {continue_prob}")
        if not isinstance(rng, np.random.Generator):
            raise ValueError("rng: expected a numpy.random.Generator")
        theta = check_theta(theta, policy.n_params)
        actions_table = CumulativeTable(policy.probs(theta))
        A = model.n_actions
        R = model.rewards

        states = np.zeros((N, T), dtype=np.int64)
        observations = np.zeros((N, T), dtype=np.int64)
        actions = np.zeros((N, T), dtype=np.int64)
        rewards = np.zeros((N, T))
        lengths = np.full(N, T, dtype=np.int64)
        alive = np.ones(N, dtype=bool)

        s = self._start.draw(np.zeros(N, dtype=np.int64), rng.random(N))
        chunk = max(1, _TIME_CHUNK_ELEMENTS // (4 * N))
        running = True
        obs_table = self._observations.table if self._observations is not None else np.zeros(1)
        for t0 in range(0, T, chunk):
            block = rng.random((min(chunk, T - t0), 4, N))  # always consumed: the layout is fixed
            if not running:
                continue
            if self.backend == "numba":
                self._kernel(block, t0, s, alive, lengths, states, observations, actions, rewards,
                             self._transitions.table, model.n_states, obs_table, self._observations is not None,
                             model.n_observations, actions_table.table, A, R,
                             0.0 if continue_prob is None else float(continue_prob), continue_prob is not None)
                running = bool(alive.any())
                continue
            for dt in range(block.shape[0]):
                t = t0 + dt
                u = block[dt]
                o = s if self._observations is None else self._observations.draw(s, u[0])
                a = actions_table.draw(o, u[1])
                states[:, t], observations[:, t], actions[:, t] = s, o, a
                rewards[:, t] = R[s, a]
                if continue_prob is not None:
                    stop = alive & (u[3] >= continue_prob)
                    lengths[stop] = t + 1
                    alive &= ~stop
                    if not alive.any():
                        running = False
                        break
                s = self._transitions.draw(s * A + a, u[2])
        T_used = int(lengths.max())
        mask = np.arange(T_used)[None, :] < lengths[:, None]
        arrays = [x[:, :T_used] * mask for x in (states, observations, actions, rewards)]
        return PathBatch(states=arrays[0], observations=arrays[1], actions=arrays[2], rewards=arrays[3],
                         lengths=lengths, terminated=~alive if continue_prob is not None else np.zeros(N, bool))

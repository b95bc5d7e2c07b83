"""A vectorized sampler for finite MDPs and POMDPs: all paths advance together, one numpy step per time step.

Randomness has a fixed, *per-path* layout (:mod:`covariant.samplers.streams`), so that every backend that follows it —
numpy, numba, and Ray workers (:mod:`covariant.samplers.distributed`) — produces the same paths however the batch is
split up. A batch of N paths with horizon T reads N·L uniforms, L = 1 + 4T, path-major: path i reads positions
[i·L, (i+1)·L) — first one uniform for its start state, then for each time step t four, driving the observation, the
action, the next state and the 1 − γ termination test (§4.2), in that order. The whole block of a path is reserved even
when it terminates early. Each categorical draw is an inverse-CDF lookup with one uniform.

The stream is a :class:`~covariant.samplers.streams.StreamKey`, or a caller's ``numpy.random.Generator`` read from its
current position (afterwards it has advanced by exactly N·L uniforms, :func:`uniforms_needed`)."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from covariant.batch import StepBatch
from covariant.models import FiniteModel
from covariant.policies.base import FinitePolicy, check_theta
from covariant.samplers.base import SamplerBase
from covariant.samplers.streams import StreamKey, UniformStream, check_count

__all__ = ["KERNELS", "CumulativeTable", "FiniteModelSampler", "uniforms_needed", "uniforms_per_path"]

_TIME_CHUNK_ELEMENTS = 2**22
"""Uniforms are held about this many at a time (32 MB): all of a batch when it fits, else a block of steps."""


def uniforms_per_path(horizon: int) -> int:
    """L = 1 + 4T: the uniforms one path reserves (its start state, then four per time step)."""
    return 1 + 4 * horizon


def uniforms_needed(n_paths: int, horizon: int) -> int:
    """How many uniforms one batch consumes: N·(1 + 4T)."""
    return n_paths * uniforms_per_path(horizon)


class CumulativeTable:
    """Inverse-CDF sampling from many categorical rows at once. The rows' cumulative sums, each shifted by its row
    index, form one ascending array, so a draw from row k with uniform u is
    ``searchsorted(table, k + u, side="right") − k·M``: one binary search per draw, whatever M."""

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


KERNELS: tuple[str, ...] = ("numpy", "numba")
"""The path-stepping kernels (identical paths)."""


def check_action_probs(probs: ArrayLike, n_observations: int, n_actions: int) -> NDArray[np.float64]:
    """π(a|o) as an (Ω, A) table of finite non-negative rows summing to one (within 1e-8)."""
    p = np.asarray(probs, dtype=np.float64)
    if p.shape != (n_observations, n_actions):
        raise ValueError(f"probs: expected shape ({n_observations}, {n_actions}), got {p.shape}")
    if not np.all(np.isfinite(p)) or np.any(p < 0) or np.any(np.abs(p.sum(axis=1) - 1.0) > 1e-8):
        raise ValueError("probs: each row must be a probability distribution (finite, >= 0, summing to 1)")
    return p


class FiniteModelSampler(SamplerBase):
    """Samples paths of a :class:`FiniteModel` under any :class:`~covariant.policies.base.FinitePolicy` over its
    observations. ``horizon`` is the longest path; ``continuation`` = γ ends each path after each step with
    probability 1 − γ (the discounted problem as an undiscounted one with termination, §4.2), None runs every path for
    the full horizon. ``kernel`` is ``numpy`` (all paths advance together, one vectorized numpy step per time step) or
    ``numba`` (a compiled loop per path — much faster for few, long paths such as the average objective's); both
    return identical paths for the same stream (module docstring)."""

    def __init__(self, model: FiniteModel, horizon: int, continuation: float | None = None,
                 kernel: str = "numpy") -> None:
        if kernel not in KERNELS:
            raise ValueError(f"kernel: unknown '{kernel}' (choose from {', '.join(KERNELS)})")
        if continuation is not None and not 0.0 <= continuation < 1.0:
            raise ValueError(f"discount: the continuation probability must be in [0, 1), got {continuation}")
        if kernel == "numba":
            from covariant.samplers._numba_kernel import advance_block
            self._kernel = advance_block
        self.kernel, self.model = kernel, model
        self.horizon, self.continuation = check_count(horizon, "horizon"), continuation
        self._start = CumulativeTable(model.start[None, :])
        self._transitions = CumulativeTable(model.transitions.reshape(-1, model.n_states))
        self._observations = CumulativeTable(model.observation_matrix) if model.is_pomdp else None

    def check_policy(self, policy: Any) -> None:
        """The policy must be a finite policy over this model's observations and actions."""
        if not isinstance(policy, FinitePolicy):
            raise ValueError(f"policy: a finite model needs a policy over its observation indices with a table, got "
                             f"{type(policy).__name__}")
        self.model.check_policy_shape(policy.n_observations, policy.n_actions)

    def sample(self, policy: Any, theta: ArrayLike, n_paths: int, rng: np.random.Generator | StreamKey,
               first_path: int = 0) -> StepBatch:
        """Paths first_path … first_path + n_paths − 1 of the batch whose stream is ``rng`` (module docstring);
        ``first_path`` > 0 needs a :class:`StreamKey`."""
        self.check_policy(policy)
        return self.sample_with_probs(policy.probs(check_theta(theta, policy.n_params)), n_paths, rng, first_path)

    def sample_with_probs(self, probs: ArrayLike, n_paths: int, rng: np.random.Generator | StreamKey,
                          first_path: int = 0) -> StepBatch:
        """:meth:`sample` given the action probabilities π(a|o) as an (Ω, A) table."""
        states, observations, actions, rewards, lengths, alive = self.sample_arrays(probs, n_paths, rng, first_path)
        mask = np.arange(states.shape[1])[None, :] < lengths[:, None]
        arrays = [np.where(mask, x, 0) for x in (states, observations, actions, rewards)]
        terminated = ~alive if self.continuation is not None else np.zeros(lengths.size, bool)
        return StepBatch(observations=arrays[1], actions=arrays[2], rewards=arrays[3], lengths=lengths,
                         terminated=terminated, states=arrays[0])

    def pack(self, arrays: tuple[NDArray[Any], ...]) -> dict[str, Any]:
        """The kernel's arrays in compact form for a worker to send: states, observations and actions in the
        smallest integer type that holds them, masked; rewards are not sent (:meth:`unpack` looks them up)."""
        states, observations, actions, _, lengths, alive = arrays
        mask = np.arange(states.shape[1])[None, :] < lengths[:, None]
        out: dict[str, Any] = {"lengths": lengths,
                               "terminated": ~alive if self.continuation is not None else np.zeros(lengths.size, bool)}
        for name, x, bound in (("states", states, self.model.n_states),
                               ("observations", observations, self.model.n_observations),
                               ("actions", actions, self.model.n_actions)):
            narrow = x.astype(next((t for t in (np.int8, np.int16, np.int32) if bound <= np.iinfo(t).max), np.int64))
            out[name] = np.where(mask, narrow, narrow.dtype.type(0))
        return out

    def unpack(self, packed: dict[str, Any]) -> StepBatch:
        """A :class:`StepBatch` from :meth:`pack`'s form: integers widened, rewards looked up as R[s, a]."""
        states, observations, actions = (packed[k].astype(np.int64) for k in ("states", "observations", "actions"))
        lengths = packed["lengths"].astype(np.int64)
        mask = np.arange(states.shape[1])[None, :] < lengths[:, None]
        rewards = np.where(mask, np.take(self.model.rewards.ravel(), states * self.model.n_actions + actions), 0.0)
        return StepBatch(observations=observations, actions=actions, rewards=rewards, lengths=lengths,
                         terminated=packed["terminated"].astype(bool), states=states)

    def sample_packed(self, policy: Any, theta: ArrayLike, n_paths: int, rng: StreamKey,
                      first_path: int = 0) -> dict[str, Any]:
        """What a Ray worker returns for a range of paths (:meth:`pack`)."""
        self.check_policy(policy)
        return self.pack(self.sample_arrays(policy.probs(check_theta(theta, policy.n_params)), n_paths, rng,
                                            first_path))

    def sample_arrays(self, probs: ArrayLike, n_paths: int, rng: np.random.Generator | StreamKey,
                      first_path: int = 0) -> tuple[NDArray[Any], ...]:
        """The kernel's raw (N, T_used) states, observations, actions and rewards, the lengths and the alive flags.
        Entries at or after a path's length are unspecified (callers mask them, :meth:`pack`)."""
        model, continue_prob, T = self.model, self.continuation, self.horizon
        N = check_count(n_paths, "episodes")
        first = check_count(first_path, "first_path", 0)
        if not isinstance(rng, (np.random.Generator, StreamKey)):
            raise ValueError("rng: expected a numpy.random.Generator or a covariant StreamKey")
        if first and not isinstance(rng, StreamKey):
            raise ValueError("first_path: sampling part of a batch needs a StreamKey stream")
        actions_table = CumulativeTable(check_action_probs(probs, model.n_observations, model.n_actions))
        L = uniforms_per_path(T)
        uniforms = UniformStream(rng)
        uniforms.preload(N * L)
        states, observations, actions = (np.zeros((N, T), dtype=np.int64) for _ in range(3))
        rewards, lengths, alive = np.zeros((N, T)), np.full(N, T, dtype=np.int64), np.ones(N, dtype=bool)
        obs_table = self._observations.table if self._observations is not None else np.zeros(1)
        chunk = T if N * L <= _TIME_CHUNK_ELEMENTS else max(1, _TIME_CHUNK_ELEMENTS // (4 * N))
        for t0 in range(0, T, chunk):
            steps = min(chunk, T - t0)
            if chunk == T:  # the whole batch at once: one contiguous read
                u = uniforms.read((first * L), N * L).reshape(N, L)
            else:  # a block of steps: one read per path
                head = 1 if t0 == 0 else 0
                u = np.empty((N, head + 4 * steps))
                for i in range(N):
                    u[i] = uniforms.read((first + i) * L + (1 + 4 * t0 - head), head + 4 * steps)
            if t0 == 0:
                s = self._start.draw(np.zeros(N, dtype=np.int64), np.ascontiguousarray(u[:, 0]))
                u = u[:, 1:]
            path_major = u.reshape(N, steps, 4)
            if self.kernel == "numba":
                self._kernel(path_major.transpose(1, 2, 0), t0, s, alive, lengths, states, observations, actions,
                             rewards, self._transitions.table, model.n_states, obs_table,
                             self._observations is not None, model.n_observations, actions_table.table,
                             model.n_actions, model.rewards,
                             0.0 if continue_prob is None else float(continue_prob), continue_prob is not None)
            else:
                self._numpy_block(np.ascontiguousarray(path_major.transpose(1, 2, 0)), t0, s, alive, lengths,
                                  states, observations, actions, rewards, actions_table, continue_prob)
            if not alive.any():
                break
        uniforms.finish(N * L)
        T_used = int(lengths.max())
        return tuple(x[:, :T_used] for x in (states, observations, actions, rewards)) + (lengths, alive)

    def _numpy_block(self, block: NDArray[np.float64], t0: int, s: NDArray[np.int64], alive: NDArray[np.bool_],
                     lengths: NDArray[np.int64], states: NDArray[np.int64], observations: NDArray[np.int64],
                     actions: NDArray[np.int64], rewards: NDArray[np.float64], actions_table: CumulativeTable,
                     continue_prob: float | None) -> None:
        """Advance all paths through one (steps, 4, N) block of uniforms, in place (``s`` too)."""
        A, R = self.model.n_actions, self.model.rewards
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
                    return
            s[:] = self._transitions.draw(s * A + a, u[2])

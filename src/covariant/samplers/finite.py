"""A vectorized sampler for finite MDPs and POMDPs: all paths advance together, one numpy step per time step.

Randomness has a fixed, *per-path* layout, so that every backend that follows it — numpy, numba, and the Ray
workers of :mod:`covariant.samplers.distributed` — produces the same paths, however the batch is split up. A
batch of N paths with horizon T reads N·L uniforms, L = 1 + 4T, from one stream, path-major: path i reads
positions [i·L, (i+1)·L) — first one uniform for its start state, then for each time step t four, driving the
observation, the action, the next state and the 1 − γ termination test (§4.2), in that order. The whole block of
a path is reserved even when it terminates early. Each categorical draw is an inverse-CDF lookup with one uniform.

The stream is either

* a :class:`StreamKey` (seed, key): a PCG64 generator seeded by ``numpy.random.SeedSequence(seed,
  spawn_key=key)``. Path i's stream is then a function of the seed, the key (the training loop uses the iteration)
  and i alone, and any range of paths can be sampled without the others (``PCG64.advance`` jumps to position i·L
  in O(log i·L)), which is what lets workers share a batch; or
* a caller's ``numpy.random.Generator``, read from its current position; afterwards it has advanced by exactly
  N·L uniforms (:func:`uniforms_needed`).

Why one keyed stream read at offsets rather than one ``SeedSequence`` per path: seeding a generator costs about
20 µs, which for short paths is a hundred times the cost of sampling them; a jump costs about 1 µs and is only
needed once per contiguous range of paths.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from covariant.models import FiniteModel
from covariant.paths import PathBatch
from covariant.policies.base import Policy, check_theta

__all__ = ["SAMPLER_BACKENDS", "CumulativeTable", "FiniteModelSampler", "StreamKey", "uniforms_needed",
           "uniforms_per_path"]

_TIME_CHUNK_ELEMENTS = 2**22
"""Uniforms are held about this many at a time (32 MB): all of a batch when it fits, else a block of steps."""

_SEEKABLE = (np.random.PCG64, np.random.PCG64DXSM)
"""Bit generators whose ``advance(k)`` skips exactly k doubles of ``Generator.random``."""


def uniforms_per_path(horizon: int) -> int:
    """L = 1 + 4T: the uniforms one path reserves (its start state, then four per time step)."""
    return 1 + 4 * horizon


def uniforms_needed(n_paths: int, horizon: int) -> int:
    """How many uniforms one batch consumes: N·(1 + 4T)."""
    return n_paths * uniforms_per_path(horizon)


def _check_count(value: int, field: str, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{field}: must be an integer >= {minimum}, got {value}")
    return int(value)


@dataclass(frozen=True)
class StreamKey:
    """Names one batch's random stream: PCG64 seeded by ``SeedSequence(seed, spawn_key=key)``.

    ``StreamKey.for_iteration(seed, k)`` is the stream of iteration k of a training run with the user's seed.
    """

    seed: int
    key: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        _check_count(self.seed, "seed", 0)
        if not isinstance(self.key, tuple) or not all(
                isinstance(k, (int, np.integer)) and not isinstance(k, bool) and k >= 0 for k in self.key):
            raise ValueError(f"key: expected a tuple of integers >= 0, got {self.key!r}")

    @classmethod
    def for_iteration(cls, seed: int, iteration: int) -> StreamKey:
        """The stream of one iteration of a run."""
        return cls(int(seed), (int(iteration),))

    def bit_generator(self) -> np.random.PCG64:
        """A fresh PCG64 at position 0 of the stream."""
        return np.random.PCG64(np.random.SeedSequence(self.seed, spawn_key=self.key))


class _Uniforms:
    """Random access to one stream of uniforms: ``read(start, count)`` returns positions [start, start + count)."""

    def __init__(self, source: np.random.Generator | StreamKey) -> None:
        self._caller: np.random.Generator | None = None
        self._preloaded: NDArray[np.float64] | None = None
        if isinstance(source, StreamKey):
            bitgen = source.bit_generator()
        elif isinstance(source.bit_generator, _SEEKABLE):
            self._caller = source
            bitgen = type(source.bit_generator)()
            bitgen.state = source.bit_generator.state
        else:
            bitgen = None
        self._bitgen = bitgen
        self._base_state = bitgen.state if bitgen is not None else None
        self._pos = 0
        self._source = source

    def preload(self, total: int) -> None:
        """For a caller's generator that cannot jump (e.g. MT19937): draw the whole batch now, in order."""
        if self._bitgen is None:
            assert isinstance(self._source, np.random.Generator)
            self._preloaded = self._source.random(total)

    def read(self, start: int, count: int) -> NDArray[np.float64]:
        if self._preloaded is not None:
            return self._preloaded[start:start + count]
        assert self._bitgen is not None
        if start < self._pos:
            self._bitgen.state = self._base_state
            self._pos = 0
        if start > self._pos:
            self._bitgen.advance(start - self._pos)
        out = np.random.Generator(self._bitgen).random(count)
        self._pos = start + count
        return out

    def finish(self, total: int) -> None:
        """Leave a caller's generator exactly ``total`` uniforms further on."""
        if self._caller is not None:
            self._caller.bit_generator.advance(total)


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


SAMPLER_BACKENDS: tuple[str, ...] = ("numpy", "numba")


def check_action_probs(probs: ArrayLike, n_observations: int, n_actions: int) -> NDArray[np.float64]:
    """π(a|o) as an (Ω, A) table of finite non-negative rows summing to one (within 1e-8)."""
    p = np.asarray(probs, dtype=np.float64)
    if p.shape != (n_observations, n_actions):
        raise ValueError(f"probs: expected shape ({n_observations}, {n_actions}), got {p.shape}")
    if not np.all(np.isfinite(p)) or np.any(p < 0) or np.any(np.abs(p.sum(axis=1) - 1.0) > 1e-8):
        raise ValueError("probs: each row must be a probability distribution (finite, >= 0, summing to 1)")
    return p


class FiniteModelSampler:
    """Samples paths of a :class:`FiniteModel` under any :class:`Policy` over its observations.

    ``backend`` is ``numpy`` (all paths advance together, one vectorized numpy step per time step) or ``numba``
    (a compiled loop per path — much faster for few, long paths such as the average objective's). Both follow the
    same per-path randomness layout and return identical paths for the same stream.
    """

    def __init__(self, model: FiniteModel, backend: str = "numpy") -> None:
        if backend not in SAMPLER_BACKENDS:
            raise ValueError(f"backend: unknown '{backend}' (choose from {', '.join(SAMPLER_BACKENDS)})")
        if backend == "numba":
            try:
                from covariant.samplers import _numba_kernel
            except ImportError as exc:
                raise ValueError(f"backend: 'numba' needs the numba package (pip install numba): {exc}") from None
            self._kernel = _numba_kernel.advance_block
        self.backend = backend
        self.model = model
        S, A = model.n_states, model.n_actions
        self._start = CumulativeTable(model.start[None, :])
        self._transitions = CumulativeTable(model.transitions.reshape(S * A, S))
        self._observations = CumulativeTable(model.observation_matrix) if model.is_pomdp else None

    def sample(self, policy: Policy, theta: ArrayLike, n_paths: int, horizon: int,
               rng: np.random.Generator | StreamKey, continue_prob: float | None = None,
               first_path: int = 0) -> PathBatch:
        """Draw ``n_paths`` paths of at most ``horizon`` steps.

        ``rng`` is the batch's stream (see the module docstring). ``continue_prob`` = γ ends each path after each
        step with probability 1 − γ (the discounted problem as an undiscounted one with termination, §4.2);
        ``None`` runs every path for the full horizon. ``first_path`` (only with a :class:`StreamKey`) samples
        paths first_path, …, first_path + n_paths − 1 of the keyed batch — exactly those rows of the whole batch.
        """
        model = self.model
        model.check_policy_shape(policy.n_observations, policy.n_actions)
        theta = check_theta(theta, policy.n_params)
        return self.sample_with_probs(policy.probs(theta), n_paths, horizon, rng, continue_prob, first_path)

    def sample_with_probs(self, probs: ArrayLike, n_paths: int, horizon: int,
                          rng: np.random.Generator | StreamKey, continue_prob: float | None = None,
                          first_path: int = 0) -> PathBatch:
        """:meth:`sample` given the action probabilities π(a|o) as an (Ω, A) table (what workers receive)."""
        states, observations, actions, rewards, lengths, alive = self.sample_arrays(
            probs, n_paths, horizon, rng, continue_prob, first_path)
        mask = np.arange(states.shape[1])[None, :] < lengths[:, None]
        arrays = [np.where(mask, x, 0) for x in (states, observations, actions, rewards)]
        return PathBatch(states=arrays[0], observations=arrays[1], actions=arrays[2], rewards=arrays[3],
                         lengths=lengths, terminated=~alive if continue_prob is not None else np.zeros(lengths.size,
                                                                                                      bool))

    def sample_arrays(self, probs: ArrayLike, n_paths: int, horizon: int, rng: np.random.Generator | StreamKey,
                      continue_prob: float | None = None, first_path: int = 0) -> tuple[NDArray[Any], ...]:
        """The kernel's raw (N, T_used) states, observations, actions and rewards, the lengths and the alive flags.

        Entries at or after a path's length are unspecified (callers mask them); :meth:`sample_with_probs` turns
        these into a :class:`PathBatch`, and the Ray workers narrow them before masking, which is cheaper.
        """
        model = self.model
        N = _check_count(n_paths, "episodes")
        T = _check_count(horizon, "horizon")
        first = _check_count(first_path, "first_path", 0)
        if continue_prob is not None and not 0.0 <= continue_prob < 1.0:
            raise ValueError(f"discount: the continuation probability must be in [0, 1), got {continue_prob}")
        if not isinstance(rng, (np.random.Generator, StreamKey)):
            raise ValueError("rng: expected a numpy.random.Generator or a covariant StreamKey")
        if first and not isinstance(rng, StreamKey):
            raise ValueError("first_path: sampling part of a batch needs a StreamKey stream")
        actions_table = CumulativeTable(check_action_probs(probs, model.n_observations, model.n_actions))
        A = model.n_actions
        R = model.rewards
        L = uniforms_per_path(T)
        uniforms = _Uniforms(rng)
        uniforms.preload(N * L)

        states = np.zeros((N, T), dtype=np.int64)
        observations = np.zeros((N, T), dtype=np.int64)
        actions = np.zeros((N, T), dtype=np.int64)
        rewards = np.zeros((N, T))
        lengths = np.full(N, T, dtype=np.int64)
        alive = np.ones(N, dtype=bool)
        obs_table = self._observations.table if self._observations is not None else np.zeros(1)
        chunk = T if N * L <= _TIME_CHUNK_ELEMENTS else max(1, _TIME_CHUNK_ELEMENTS // (4 * N))
        s = np.zeros(N, dtype=np.int64)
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
            if self.backend == "numba":
                self._kernel(path_major.transpose(1, 2, 0), t0, s, alive, lengths, states, observations, actions,
                             rewards, self._transitions.table, model.n_states, obs_table,
                             self._observations is not None, model.n_observations, actions_table.table, A, R,
                             0.0 if continue_prob is None else float(continue_prob), continue_prob is not None)
            else:
                self._numpy_block(np.ascontiguousarray(path_major.transpose(1, 2, 0)), t0, s, alive, lengths,
                                  states, observations, actions, rewards, actions_table, continue_prob)
            if not alive.any():
                break
        uniforms.finish(N * L)
        T_used = int(lengths.max())
        return (states[:, :T_used], observations[:, :T_used], actions[:, :T_used], rewards[:, :T_used], lengths,
                alive)

    def _numpy_block(self, block: NDArray[np.float64], t0: int, s: NDArray[np.int64], alive: NDArray[np.bool_],
                     lengths: NDArray[np.int64], states: NDArray[np.int64], observations: NDArray[np.int64],
                     actions: NDArray[np.int64], rewards: NDArray[np.float64], actions_table: CumulativeTable,
                     continue_prob: float | None) -> None:
        """Advance all paths through one (steps, 4, N) block of uniforms, in place (``s`` too)."""
        A = self.model.n_actions
        R = self.model.rewards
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

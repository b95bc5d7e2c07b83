"""Compiled rollouts of ``covariant/LQR-v0``: a whole batch's episodes in one numba loop, the same episodes as stepping
the vector env.

:class:`LQRSampler` is the sampler :func:`~covariant.samplers.gym.make_env_sampler` picks for the LQR environment
(``rollout="auto"``). Under a :class:`~covariant.policies.gaussian.LinearGaussianPolicy` over
:class:`~covariant.gym.features.IdentityFeatures` (φ(x) = x, or [x, 1]) it reads the batch's stream exactly as
:class:`~covariant.samplers.gym.VectorEnvSampler` does — episode i's block [i·L, (i+1)·L), L = 1 + T·m: one uniform
that seeds the episode (start state and noise from :class:`~covariant.lqr.env.LQRVectorEnv`'s counter-based SplitMix64
normals), then m per step for the action — draws every normal of the batch at once (vectorized, outside the loop), and
runs the dynamics, the policy's draw and the rewards in :func:`~covariant.samplers._lqr_kernel.lqr_episodes`, which
sums every product in the vector env's and the policy's order. The StepBatch is bit-identical to
``rollout="gymnasium"``'s for the same key, range and ``greedy``, for any number of copies. Any other policy or
feature map (and sizes beyond 16, where the vector env's products go through ``einsum``) is stepped through the vector
env as before."""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.special
from numpy.typing import ArrayLike, NDArray

from covariant.batch import StepBatch
from covariant.gym.features import IdentityFeatures
from covariant.lqr.env import _psd_root, _rows_times_parts, _splitmix_normals
from covariant.policies.base import check_theta
from covariant.policies.gaussian import LinearGaussianPolicy
from covariant.samplers.gym import _READ_AT_ONCE, VectorEnvSampler
from covariant.samplers.streams import StreamKey, UniformStream

__all__ = ["LQRSampler"]

_MAX_COMPILED = 16
"""Largest state, action and feature size the loop takes: beyond, ``row_products`` sums through ``einsum``."""


class LQRSampler(VectorEnvSampler):
    """:class:`~covariant.samplers.gym.VectorEnvSampler` for ``covariant/LQR-v0`` whose :meth:`sample` runs the
    episodes of a linear Gaussian policy over φ(x) = x (with or without bias) in compiled code (module docstring)."""

    def __init__(self, env_id: str, features: Any, num_envs: int = 8, horizon: int | None = None,
                 env_kwargs: dict[str, Any] | None = None) -> None:
        super().__init__(env_id, features, num_envs, horizon, env_kwargs)
        p = self.envs.problem
        self._noisy = bool(np.any(p.noise_cov != 0))
        self._start_mean = np.ascontiguousarray(p.start_mean, dtype=np.float64)
        roots = _psd_root(p.start_cov).T, _psd_root(p.noise_cov).T
        parts = [_rows_times_parts(M) for M in (roots[0], p.A.T, p.B.T, p.Q, p.R, roots[1])]
        self._matrices = tuple(v for diag, g in parts for v in (diag is not None, np.ascontiguousarray(g)))

    def compiled_for(self, policy: Any) -> bool:
        """Whether :meth:`sample` runs ``policy``'s episodes in the compiled loop (else through the vector env)."""
        return (type(policy) is LinearGaussianPolicy and type(self.features) is IdentityFeatures
                and self._clip is None and max(self.obs_dim, self.n_actions, self.features.n_features) <= _MAX_COMPILED)

    def sample(self, policy: Any, theta: ArrayLike, n_paths: int, rng: np.random.Generator | StreamKey,
               first_path: int = 0, greedy: bool = False, max_length: int | None = None) -> StepBatch:
        """Episodes first_path … first_path + n_paths − 1 of the keyed batch under π_θ (its mode with ``greedy``);
        episodes stopped at ``max_length`` are stepped through the parent (the same episodes, their first steps)."""
        if not self.compiled_for(policy) or (max_length is not None and max_length < self.horizon):
            return super().sample(policy, theta, n_paths, rng, first_path, greedy, max_length)
        from covariant.samplers._lqr_kernel import lqr_episodes
        N, first = self._request(policy, n_paths, rng, first_path)
        theta = check_theta(theta, policy.n_params)
        gain, std = np.ascontiguousarray(policy.gain(theta)), np.ascontiguousarray(policy.std(theta))
        T, m, d, k = self.horizon, self.uniforms_per_step, self.obs_dim, self.features.n_features
        L = 1 + T * m
        stream = UniformStream(rng)
        stream.preload(N * L)
        observations, actions, rewards = np.zeros((N, T, k)), np.zeros((N, T, m)), np.zeros((N, T))
        chunk = max(1, _READ_AT_ONCE // L)
        for lo in range(0, N, chunk):
            n = min(chunk, N - lo)
            block = stream.read((first + lo) * L, n * L).reshape(n, L)
            state_normals = self._state_normals((block[:, 0] * 2.0**53).astype(np.uint64), T, d)
            action_normals = np.zeros((n, T, m)) if greedy else \
                scipy.special.ndtri(block[:, 1:]).reshape(n, T, m)
            lqr_episodes(self._start_mean, state_normals, action_normals, gain, std, bool(greedy),
                         bool(self.features.bias), self._noisy, *self._matrices, observations[lo:lo + n],
                         actions[lo:lo + n], rewards[lo:lo + n])
        stream.finish(N * L)
        return StepBatch(observations=observations, actions=actions, rewards=rewards,
                         lengths=np.full(N, T, dtype=np.int64), terminated=np.zeros(N, dtype=bool),
                         summary={"truncated_episodes": 0})

    def _state_normals(self, seeds: NDArray[np.uint64], T: int, d: int) -> NDArray[np.float64]:
        """Per episode, the normals at counters 0 (the start state) … T (the noise of steps 1 … T; only counter 0
        without noise), shape (n, T + 1 or 1, d) — :func:`~covariant.lqr.env._splitmix_normals` of its seed."""
        steps = T + 1 if self._noisy else 1
        counters = np.tile(np.arange(steps, dtype=np.uint64), seeds.size)
        return _splitmix_normals(np.repeat(seeds, steps), counters, d).reshape(seeds.size, steps, d)

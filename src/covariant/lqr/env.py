"""The linear-quadratic problem as Gymnasium environments: one copy (:class:`LQREnv`, registered as
``covariant/LQR-v0``) and a natively vectorized batch (:class:`LQRVectorEnv`) that steps every copy in one numpy
operation.

Both follow :class:`~covariant.exact.lqr.LQRProblem`: x' = Ax + Bu + w, reward −(xᵀQx + uᵀRu) for the state
and action of the step, truncation after ``horizon`` steps (never termination). The default problem is Kakade's
1-D LQR (:func:`~covariant.exact.lqr.kakade_lqr`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, ClassVar

import gymnasium
import numpy as np
import scipy.special
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space
from numpy.typing import NDArray

from covariant.exact.lqr import LQRProblem, _count, kakade_lqr
from covariant.policies.gaussian import row_products

__all__ = ["LQREnv", "LQRVectorEnv"]


def _psd_root(M: NDArray[np.float64]) -> NDArray[np.float64]:
    """A matrix L with L Lᵀ = M for a symmetric PSD M (works when M is singular, unlike Cholesky)."""
    evals, evecs = np.linalg.eigh(M)
    return evecs * np.sqrt(np.clip(evals, 0.0, None))


def _spaces(problem: LQRProblem) -> tuple[spaces.Box, spaces.Box]:
    obs = spaces.Box(-np.inf, np.inf, shape=(problem.state_dim,), dtype=np.float64)
    act = spaces.Box(-np.inf, np.inf, shape=(problem.action_dim,), dtype=np.float64)
    return obs, act


class LQREnv(gymnasium.Env):
    """One linear-quadratic system. ``problem`` defaults to Kakade's 1-D LQR; a problem with an infinite horizon
    runs until ``max_steps`` (default 1000) and is then truncated."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}

    def __init__(self, problem: LQRProblem | None = None, max_steps: int = 1000) -> None:
        self.problem = kakade_lqr() if problem is None else problem
        self.horizon = self.problem.horizon if self.problem.horizon is not None else int(max_steps)
        self.observation_space, self.action_space = _spaces(self.problem)
        self._noise_root, self._start_root = _psd_root(self.problem.noise_cov), _psd_root(self.problem.start_cov)
        self._state: NDArray[np.float64] | None = None
        self._t = 0

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[NDArray[np.float64], dict[str, Any]]:
        super().reset(seed=seed)
        p = self.problem
        self._state = p.start_mean + self._start_root @ self.np_random.standard_normal(p.state_dim)
        self._t = 0
        return self._state.copy(), {}

    def step(self, action: Any) -> tuple[NDArray[np.float64], float, bool, bool, dict[str, Any]]:
        if self._state is None:
            raise RuntimeError("step: call reset() first")
        p = self.problem
        u = np.asarray(action, dtype=np.float64).reshape(p.action_dim)
        x = self._state
        reward = -float(x @ p.Q @ x + u @ p.R @ u)
        self._state = p.A @ x + p.B @ u + self._noise_root @ self.np_random.standard_normal(p.state_dim)
        self._t += 1
        return self._state.copy(), reward, False, self._t >= self.horizon, {}


_GOLDEN = np.uint64(0x9E3779B97F4A7C15)


def _splitmix_normals(seeds: NDArray[np.uint64], counters: NDArray[np.uint64], n: int) -> NDArray[np.float64]:
    """Standard normals (len(seeds), n): entry (e, j) is Φ⁻¹ of the (counter_e·n + j + 1)-th output of SplitMix64
    seeded with seeds[e] (Steele, Lea & Flood 2014) — a counter-based stream, so copy e's noise at step t depends
    on its episode's seed and t alone, vectorized over copies."""
    with np.errstate(over="ignore"):
        index = counters[:, None] * np.uint64(n) + np.arange(1, n + 1, dtype=np.uint64)[None, :]
        z = seeds[:, None] + index * _GOLDEN
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z = z ^ (z >> np.uint64(31))
    u = ((z >> np.uint64(11)).astype(np.float64) + 0.5) * (1.0 / 9007199254740992.0)
    return scipy.special.ndtri(u)


def _rows_times_parts(MT: NDArray[np.float64]) -> tuple[NDArray[np.float64] | None, NDArray[np.float64]]:
    """How :func:`_rows_times` multiplies by MT: (its diagonal, MTᵀ) for a diagonal MT, else (None, MTᵀ) — the
    compiled rollout (:mod:`covariant.samplers.lqr`) follows the same two branches."""
    M = np.array(MT, dtype=np.float64)
    gain = np.ascontiguousarray(M.T)
    if M.shape[0] == M.shape[1] and np.array_equal(M, np.diag(np.diagonal(M))):
        return np.diagonal(M).copy(), gain
    return None, gain


def _rows_times(MT: NDArray[np.float64]) -> Callable[[NDArray[np.float64]], NDArray[np.float64]]:
    """x ↦ x @ MT with each row summed in one fixed order whatever the number of rows (BLAS takes other paths for
    other row counts, which would make a copy's trajectory depend on how many copies are stepped with it): an
    elementwise product for a diagonal MT, else :func:`~covariant.policies.gaussian.row_products`."""
    d, gain = _rows_times_parts(MT)
    if d is not None:
        return lambda x: x * d
    return lambda x: row_products(x, gain)


def _row_dot(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """Σ_j a[:, j] b[:, j] in a fixed order, column by column (numpy's reduction over a short last axis costs a
    per-row overhead that dominates for small state dimensions)."""
    out = a[:, 0] * b[:, 0]
    for j in range(1, a.shape[1]):
        out = out + a[:, j] * b[:, j]
    return out


class LQRVectorEnv(VectorEnv):
    """``num_envs`` copies of the problem stepped together (a Gymnasium ``VectorEnv``).

    ``autoreset_mode`` is ``NEXT_STEP`` (after a copy is truncated its next ``step`` resets it instead, its action
    ignored and reward 0, as Gymnasium's own vector environments do by default) or ``DISABLED`` (the caller resets
    copies with ``reset(seed=[…], options={"reset_mask": mask})``). Each copy's start state and noise come from its
    own seed through a counter-based stream (:func:`_splitmix_normals`), so an episode depends on its seed alone;
    ``reset(seed=s)`` with an int seeds copy e with s + e, as Gymnasium does."""

    def __init__(self, num_envs: int, problem: LQRProblem | None = None, max_steps: int = 1000,
                 autoreset_mode: AutoresetMode = AutoresetMode.NEXT_STEP, horizon: int | None = None) -> None:
        self.num_envs = _count(num_envs, "num_envs")
        self.problem = p = kakade_lqr() if problem is None else problem
        self.metadata = {"autoreset_mode": AutoresetMode(autoreset_mode)}
        self.horizon = int(horizon or (p.horizon if p.horizon is not None else max_steps))
        self.single_observation_space, self.single_action_space = _spaces(p)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._noisy = bool(np.any(p.noise_cov != 0))  # deterministic dynamics draw no noise
        self._by_A, self._by_B = _rows_times(p.A.T), _rows_times(p.B.T)
        self._by_Q, self._by_R = _rows_times(p.Q), _rows_times(p.R)
        self._by_noise, self._by_start = _rows_times(_psd_root(p.noise_cov).T), _rows_times(_psd_root(p.start_cov).T)
        self._seeds = np.arange(self.num_envs, dtype=np.uint64)
        self._x = np.zeros((self.num_envs, p.state_dim))
        self._t = np.zeros(self.num_envs, dtype=np.int64)
        self._noise = np.zeros((self.num_envs, self.horizon, p.state_dim) if self._noisy else (0,))
        self._pending_reset = np.zeros(self.num_envs, dtype=bool)

    def _starts(self, copies: NDArray[np.int64]) -> NDArray[np.float64]:
        """The start states of ``copies`` (counter 0 of their streams), and their noise for steps 1 … horizon,
        drawn for the whole episode at once."""
        p = self.problem
        normals = _splitmix_normals(self._seeds[copies], np.zeros(copies.size, dtype=np.uint64), p.state_dim)
        if self._noisy:
            steps = np.arange(1, self.horizon + 1, dtype=np.uint64)
            counters = np.broadcast_to(steps[None, :], (copies.size, self.horizon)).reshape(-1)
            episode = _splitmix_normals(np.repeat(self._seeds[copies], self.horizon), counters, p.state_dim)
            self._noise[copies] = episode.reshape(copies.size, self.horizon, p.state_dim)
        return p.start_mean + self._by_start(normals)

    def reset(self, *, seed: int | list[int | None] | None = None,
              options: dict[str, Any] | None = None) -> tuple[NDArray[np.float64], dict[str, Any]]:
        """Reset every copy, or those of ``options["reset_mask"]``; ``seed`` seeds them (module docstring)."""
        mask = np.ones(self.num_envs, dtype=bool)
        if options is not None and "reset_mask" in options:
            mask = np.asarray(options["reset_mask"], dtype=bool)
            if mask.shape != (self.num_envs,):
                raise ValueError(f"reset_mask: expected shape ({self.num_envs},), got {mask.shape}")
        if seed is None:
            self._seeds[mask] = np.random.SeedSequence().generate_state(self.num_envs, dtype=np.uint64)[mask]
        elif isinstance(seed, (int, np.integer)):
            self._seeds[mask] = (int(seed) + np.arange(self.num_envs, dtype=np.uint64))[mask]
        else:
            if len(seed) != self.num_envs:
                raise ValueError(f"seed: expected {self.num_envs} seeds, got {len(seed)}")
            for e in np.flatnonzero(mask):
                self._seeds[e] = np.uint64(0 if seed[e] is None else int(seed[e]) % 2**64)
        copies = np.flatnonzero(mask)
        self._x[copies] = self._starts(copies)
        self._t[copies] = 0
        self._pending_reset[copies] = False
        return self._x.copy(), {}

    def step(self, actions: Any) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_],
                                          NDArray[np.bool_], dict[str, Any]]:
        p = self.problem
        u = np.asarray(actions, dtype=np.float64).reshape(self.num_envs, p.action_dim)
        x = self._x
        reward = -(_row_dot(self._by_Q(x), x) + _row_dot(self._by_R(u), u))
        new = self._by_A(x) + self._by_B(u)
        self._t += 1
        if self._noisy:
            late = self._t > self.horizon  # stepped past the horizon without a reset: drawn on the fly
            normals = self._noise[np.arange(self.num_envs), np.minimum(self._t, self.horizon) - 1]
            if late.any():
                normals[late] = _splitmix_normals(self._seeds[late], self._t[late].astype(np.uint64), p.state_dim)
            new += self._by_noise(normals)
        resetting = self._pending_reset
        if resetting.any():
            copies = np.flatnonzero(resetting)
            self._seeds[copies] += np.uint64(1_000_003)  # a next-step reset starts a new episode's stream
            new[copies] = self._starts(copies)
            reward[copies] = 0.0
            self._t[copies] = 0
        truncated = self._t >= self.horizon
        if self.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP:
            self._pending_reset = truncated.copy()
        self._x = new
        return new.copy(), reward, np.zeros(self.num_envs, dtype=bool), truncated, {}

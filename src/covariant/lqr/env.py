"""The linear-quadratic problem as Gymnasium environments: one copy (:class:`LQREnv`, registered as
``covariant/LQR-v0``) and a natively vectorized batch (:class:`LQRVectorEnv`) that steps every copy in one numpy
operation.

Both follow :class:`~covariant.lqr.analysis.LQRProblem`: x' = Ax + Bu + w, reward −(xᵀQx + uᵀRu) for the state
and action of the step, truncation after ``horizon`` steps (never termination). The default problem is Kakade's
1-D LQR (:func:`~covariant.lqr.analysis.kakade_lqr`).
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space
from numpy.typing import NDArray

from covariant.lqr.analysis import LQRProblem, kakade_lqr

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
        self._noise_root = _psd_root(self.problem.noise_cov)
        self._start_root = _psd_root(self.problem.start_cov)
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


class LQRVectorEnv(VectorEnv):
    """``num_envs`` copies of the problem stepped together (Gymnasium ``VectorEnv``, next-step autoreset).

    After a copy is truncated, its next ``step`` resets it instead (its action is ignored, reward 0), as
    Gymnasium's own vector environments do by default.
    """

    metadata: ClassVar[dict[str, Any]] = {"autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int, problem: LQRProblem | None = None, max_steps: int = 1000) -> None:
        if isinstance(num_envs, bool) or int(num_envs) != num_envs or num_envs < 1:
            raise ValueError(f"num_envs: must be an integer >= 1, got {num_envs!r}")
        self.problem = kakade_lqr() if problem is None else problem
        self.num_envs = int(num_envs)
        self.horizon = self.problem.horizon if self.problem.horizon is not None else int(max_steps)
        self.single_observation_space, self.single_action_space = _spaces(self.problem)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._noise_root_T = _psd_root(self.problem.noise_cov).T
        self._start_root_T = _psd_root(self.problem.start_cov).T
        self._noisy = bool(np.any(self.problem.noise_cov != 0))  # deterministic dynamics draw no noise
        self._AT, self._BT = self.problem.A.T.copy(), self.problem.B.T.copy()
        self._rng = np.random.default_rng()
        self._x = np.zeros((self.num_envs, self.problem.state_dim))
        self._t = np.zeros(self.num_envs, dtype=np.int64)
        self._pending_reset = np.zeros(self.num_envs, dtype=bool)

    def _starts(self, count: int) -> NDArray[np.float64]:
        p = self.problem
        return p.start_mean + self._rng.standard_normal((count, p.state_dim)) @ self._start_root_T

    def reset(self, *, seed: int | list[int] | None = None,
              options: dict[str, Any] | None = None) -> tuple[NDArray[np.float64], dict[str, Any]]:
        """Reset every copy; ``seed`` (an int, or a list whose entries are combined) seeds the one generator."""
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self._x = self._starts(self.num_envs)
        self._t[:] = 0
        self._pending_reset[:] = False
        return self._x.copy(), {}

    def step(self, actions: Any) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_],
                                          NDArray[np.bool_], dict[str, Any]]:
        p = self.problem
        u = np.asarray(actions, dtype=np.float64).reshape(self.num_envs, p.action_dim)
        x = self._x
        reward = -(((x @ p.Q) * x).sum(axis=1) + ((u @ p.R) * u).sum(axis=1))
        new = x @ self._AT + u @ self._BT
        if self._noisy:
            new += self._rng.standard_normal(x.shape) @ self._noise_root_T
        self._t += 1
        resetting = self._pending_reset
        if resetting.any():
            new[resetting] = self._starts(int(resetting.sum()))
            reward[resetting] = 0.0
            self._t[resetting] = 0
        truncated = self._t >= self.horizon
        self._pending_reset = truncated.copy()
        self._x = new
        return new.copy(), reward, np.zeros(self.num_envs, dtype=bool), truncated, {}

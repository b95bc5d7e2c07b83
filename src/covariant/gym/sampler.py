"""Sampling paths from any Gymnasium environment through its vector environment (paper §1.1's paths ξ ~ p(ξ; θ)).

:class:`VectorEnvSampler` runs ``num_envs`` copies side by side (``gymnasium.vector.SyncVectorEnv``, or a native
vector env such as :class:`~covariant.lqr.env.LQRVectorEnv`) and returns exactly N complete episodes: the first N
episodes *started*, each run to its end. (Keeping the first N to *finish* would favour short episodes.) Each call
reseeds the copies from the caller's generator, so one seed gives the same paths every time.

The result, :class:`EnvPaths`, is padded to the longest episode and converts to a :class:`~covariant.paths.PathBatch`
of step indices plus a :class:`~covariant.gym.policies.StepIndexedPolicy`, which the estimators of
:mod:`covariant.estimators` use as they are.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, SyncVectorEnv, VectorEnv
from numpy.typing import ArrayLike, NDArray

from covariant.gym.features import FeatureMap
from covariant.gym.policies import FeaturePolicy, StepIndexedPolicy
from covariant.paths import PathBatch

__all__ = ["EnvPaths", "VectorEnvSampler", "check_registered", "make_vector_env"]

_NATIVE_VECTOR_ENVS = {"covariant/LQR-v0"}


@dataclass(frozen=True, eq=False)
class EnvPaths:
    """N episodes padded to length T (entries with t ≥ lengths[i] are padding, zero).

    Attributes:
        observations: (N, T, d) raw observations x_t.
        features: (N, T, k) φ(x_t).
        actions: (N, T) integers (Discrete) or (N, T, m) floats (Box; as sampled, before any clipping).
        rewards: (N, T).
        lengths: (N,) steps per episode.
        terminated, truncated: (N,) how each episode ended (truncated also when the horizon cut it).
    """

    observations: NDArray[np.float64]
    features: NDArray[np.float64]
    actions: NDArray[Any]
    rewards: NDArray[np.float64]
    lengths: NDArray[np.int64]
    terminated: NDArray[np.bool_]
    truncated: NDArray[np.bool_]

    @property
    def n_paths(self) -> int:
        """N."""
        return int(self.rewards.shape[0])

    @property
    def horizon(self) -> int:
        """The padded length T."""
        return int(self.rewards.shape[1])

    @property
    def n_steps(self) -> int:
        """Σ lengths, the environment steps these paths cost."""
        return int(self.lengths.sum())

    def returns(self, discount: float | None = None) -> NDArray[np.float64]:
        """Σ_t γᵗ r_t per episode (undiscounted when ``discount`` is None)."""
        w = np.ones(self.horizon) if discount is None else discount ** np.arange(self.horizon)
        return self.rewards @ w

    @property
    def mask(self) -> NDArray[np.bool_]:
        """(N, T): True on real steps."""
        return np.arange(self.horizon)[None, :] < self.lengths[:, None]

    def path_batch(self) -> PathBatch:
        """A :class:`PathBatch` of the step indices path·T + t, every path presented at the full length T: after
        an episode ends it sits in a zero-reward absorbing state whose steps :meth:`bind` gives zero score (see
        :class:`StepIndexedPolicy`), so the estimators' per-time baselines stay unbiased. Its ``n_steps`` is N·T;
        the environment steps spent are :attr:`n_steps` here."""
        N, T = self.rewards.shape
        index = self._index
        return PathBatch(states=index, observations=index, actions=index, rewards=self.rewards,
                         lengths=np.full(N, T, dtype=np.int64), terminated=self.terminated)

    @property
    def _index(self) -> NDArray[np.int64]:
        """The (N, T) step indices path·T + t, one array per batch (the bound policy recognises it)."""
        cached = self.__dict__.get("_index_cache")
        if cached is None:
            N, T = self.rewards.shape
            cached = np.arange(N * T, dtype=np.int64).reshape(N, T)
            cached.setflags(write=False)
            object.__setattr__(self, "_index_cache", cached)
        return cached

    def bind(self, policy: FeaturePolicy) -> StepIndexedPolicy:
        """``policy`` over this batch's step indices (see :class:`StepIndexedPolicy`)."""
        N, T = self.rewards.shape
        actions = self.actions.reshape((N * T,) + self.actions.shape[2:])
        return StepIndexedPolicy(policy, self.features.reshape(N * T, -1), actions, valid=self.mask.reshape(-1),
                                 paths=(self._index, self.features, self.actions, self.mask))


def _check_spaces(env_id: str, obs_space: spaces.Space, act_space: spaces.Space) -> None:
    if not (isinstance(obs_space, spaces.Box) and len(obs_space.shape) == 1):
        raise ValueError(f"env: '{env_id}' has observation space {obs_space}; a 1-D Box is needed")
    if isinstance(act_space, spaces.Discrete):
        if int(act_space.start) != 0:
            raise ValueError(f"env: '{env_id}' has a Discrete action space starting at {act_space.start}; "
                             "actions must start at 0")
        return
    if not (isinstance(act_space, spaces.Box) and len(act_space.shape) == 1):
        raise ValueError(f"env: '{env_id}' has action space {act_space}; Discrete or a 1-D Box is needed")


def make_vector_env(env_id: str, num_envs: int, horizon: int | None = None,
                    env_kwargs: dict[str, Any] | None = None) -> VectorEnv:
    """``num_envs`` copies of ``env_id`` with next-step autoreset, truncated after ``horizon`` steps when given.

    ``covariant/LQR-v0`` gets the native :class:`~covariant.lqr.env.LQRVectorEnv`; every other id a
    ``SyncVectorEnv`` of ``gymnasium.make(env_id, max_episode_steps=horizon, **env_kwargs)``.
    """
    if isinstance(num_envs, bool) or int(num_envs) != num_envs or num_envs < 1:
        raise ValueError(f"num_envs: must be an integer >= 1, got {num_envs!r}")
    kwargs = dict(env_kwargs or {})
    check_registered(env_id)
    if env_id in _NATIVE_VECTOR_ENVS:
        from covariant.lqr.env import LQRVectorEnv

        env: VectorEnv = LQRVectorEnv(int(num_envs), **kwargs)
        if horizon is not None and horizon != env.horizon:  # type: ignore[attr-defined]
            env.horizon = int(horizon)  # type: ignore[attr-defined]
        return env
    make_kwargs: dict[str, Any] = dict(kwargs)
    if horizon is not None:
        make_kwargs["max_episode_steps"] = int(horizon)
    fns = [lambda: gymnasium.make(env_id, **make_kwargs) for _ in range(int(num_envs))]
    try:
        return SyncVectorEnv(fns, autoreset_mode=AutoresetMode.NEXT_STEP)
    except TypeError as exc:
        raise ValueError(f"env_kwargs: '{env_id}' rejected {sorted(kwargs)} ({exc})") from None


def check_registered(env_id: str) -> None:
    """A ValueError naming ``env`` unless Gymnasium knows ``env_id`` (covariant's own ids are registered first)."""
    import covariant.envs

    covariant.envs.register_envs()
    try:
        gymnasium.spec(env_id)
    except gymnasium.error.Error as exc:
        raise ValueError(f"env: '{env_id}' is not a registered Gymnasium environment ({exc})") from None


def _episode_limit(env_id: str) -> int | None:
    try:
        return gymnasium.spec(env_id).max_episode_steps
    except gymnasium.error.Error:
        return None


class VectorEnvSampler:
    """Episodes of ``env_id`` under a :class:`FeaturePolicy`, through ``num_envs`` vectorized copies.

    ``horizon`` caps each episode (default: the environment's own time limit; one is required). Box actions are
    clipped to finite bounds of the action space before they reach the environment, while the paths keep the
    sampled (unclipped) actions, whose scores the estimators need.
    """

    def __init__(self, env_id: str, features: FeatureMap, num_envs: int = 8, horizon: int | None = None,
                 env_kwargs: dict[str, Any] | None = None) -> None:
        check_registered(env_id)
        if horizon is None:
            horizon = _episode_limit(env_id)
            if horizon is None and env_id in _NATIVE_VECTOR_ENVS:
                from covariant.lqr.env import LQRVectorEnv

                horizon = LQRVectorEnv(1, **(env_kwargs or {})).horizon
            if horizon is None:
                raise ValueError(f"horizon: '{env_id}' has no time limit; give a horizon")
        if isinstance(horizon, bool) or int(horizon) != horizon or horizon < 1:
            raise ValueError(f"horizon: must be an integer >= 1, got {horizon!r}")
        self.env_id = env_id
        self.horizon = int(horizon)
        self.features = features
        self.envs = make_vector_env(env_id, num_envs, self.horizon, env_kwargs)
        self.num_envs = self.envs.num_envs
        obs_space, act_space = self.envs.single_observation_space, self.envs.single_action_space
        try:
            _check_spaces(env_id, obs_space, act_space)
            if obs_space.shape[0] != features.obs_dim:
                raise ValueError(f"features: built for {features.obs_dim}-dimensional observations, but "
                                 f"'{env_id}' has {obs_space.shape[0]}")
        except ValueError:
            self.envs.close()
            raise
        self.obs_dim = int(obs_space.shape[0])
        self.discrete = isinstance(act_space, spaces.Discrete)
        self.n_actions = int(act_space.n) if self.discrete else int(act_space.shape[0])
        if not self.discrete:
            low, high = np.asarray(act_space.low, float), np.asarray(act_space.high, float)
            self._clip = (low, high) if (np.isfinite(low).any() or np.isfinite(high).any()) else None

    def close(self) -> None:
        """Close the vector environment."""
        self.envs.close()

    def __enter__(self) -> VectorEnvSampler:  # noqa: PYI034
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def check_policy(self, policy: FeaturePolicy) -> None:
        """The policy must match the action space and the feature map."""
        if policy.n_features != self.features.n_features:
            raise ValueError(f"policy: expects {policy.n_features} features, the feature map gives "
                             f"{self.features.n_features}")
        if policy.discrete != self.discrete:
            kind = "Discrete" if self.discrete else "Box"
            raise ValueError(f"policy: '{self.env_id}' has a {kind} action space; use "
                             f"{'LinearSoftmaxFeaturePolicy' if self.discrete else 'LinearGaussianPolicy'}")
        size = getattr(policy, "n_actions", None) if self.discrete else getattr(policy, "action_dim", None)
        if size != self.n_actions:
            raise ValueError(f"policy: has {size} action(s)/dimension(s), '{self.env_id}' has {self.n_actions}")

    def sample(self, policy: FeaturePolicy, theta: ArrayLike, n_paths: int, rng: np.random.Generator,
               greedy: bool = False) -> EnvPaths:
        """N complete episodes under π_θ (or its mode with ``greedy``); copies reseeded from ``rng``."""
        if isinstance(n_paths, bool) or int(n_paths) != n_paths or n_paths < 1:
            raise ValueError(f"episodes: must be an integer >= 1, got {n_paths!r}")
        self.check_policy(policy)
        theta = np.asarray(theta, dtype=np.float64)
        N, T, E = int(n_paths), self.horizon, self.num_envs
        k = self.features.n_features
        obs_buf = np.zeros((N, T, self.obs_dim))
        feat_buf = np.zeros((N, T, k))
        act_buf = np.zeros((N, T), dtype=np.int64) if self.discrete else np.zeros((N, T, self.n_actions))
        rew_buf = np.zeros((N, T))
        lengths = np.zeros(N, dtype=np.int64)
        terminated = np.zeros(N, dtype=bool)
        truncated = np.zeros(N, dtype=bool)

        bind = getattr(policy, "bind_sampler", None)  # θ checked and the policy's tables built once per batch
        if bind is not None:
            draw = bind(theta, greedy)
        elif greedy:
            draw = lambda x, rng: policy.mode(theta, x)
        else:
            draw = lambda x, rng: policy.sample(theta, x, rng)
        seeds = [int(s) for s in rng.integers(0, 2**31 - 1, size=E)]
        obs, _ = self.envs.reset(seed=seeds)
        # Per copy: the episode it runs (-1: none), its step, and whether its next step is an autoreset.
        episode = np.full(E, -1, dtype=np.int64)
        first = min(E, N)
        episode[:first] = np.arange(first)
        step = np.zeros(E, dtype=np.int64)
        resetting = np.zeros(E, dtype=bool)
        started = first
        rows = np.arange(E)
        while (episode >= 0).any():
            obs = np.asarray(obs, dtype=np.float64)
            phi = self.features(obs)
            actions = draw(phi, rng)
            active = (episode >= 0) & ~resetting
            lockstep = bool(active.all()) and step[0] == step[-1] and episode[-1] - episode[0] == E - 1 \
                and bool((step == step[0]).all())
            if lockstep:  # every copy runs episode e0 + e at the same step: plain slices, no gathers
                ep, t = slice(int(episode[0]), int(episode[0]) + E), int(step[0])
                obs_buf[ep, t], feat_buf[ep, t], act_buf[ep, t] = obs, phi, actions
            else:
                ep, t = episode[active], step[active]
                obs_buf[ep, t] = obs[active]
                feat_buf[ep, t] = phi[active]
                act_buf[ep, t] = actions[active]
            env_actions = actions
            if not self.discrete and self._clip is not None:
                env_actions = np.clip(actions, *self._clip)
            obs, reward, term, trunc, _ = self.envs.step(env_actions)
            reward = np.asarray(reward, dtype=np.float64)
            term, trunc = np.asarray(term, dtype=bool), np.asarray(trunc, dtype=bool)
            rew_buf[ep, t] = reward if lockstep else reward[active]
            step[active] += 1
            done = active & (term | trunc | (step >= T))
            for e in rows[done]:
                i = episode[e]
                lengths[i] = step[e]
                terminated[i] = term[e]
                truncated[i] = not term[e]
                if started < N:
                    episode[e] = started
                    started += 1
                else:
                    episode[e] = -1
                step[e] = 0
            # Copies that just ended autoreset on their next step; those coming out of a reset now run.
            resetting = done.copy()
        L = max(1, int(lengths.max()))
        return EnvPaths(obs_buf[:, :L], feat_buf[:, :L], act_buf[:, :L], rew_buf[:, :L], lengths, terminated,
                        truncated)

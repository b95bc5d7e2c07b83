"""Sampling episodes from any Gymnasium environment through its vector environment (paper §1.1's ξ ~ p(ξ; θ)).

:class:`VectorEnvSampler` runs ``num_envs`` copies side by side (``gymnasium.vector.SyncVectorEnv``, or a native vector
env such as :class:`~covariant.lqr.env.LQRVectorEnv`) and returns exactly N complete episodes: the first N episodes
*started*, each run to its end. (Keeping the first N to *finish* would favour short episodes.)

Every episode has its own block of the batch's keyed stream (:mod:`covariant.samplers.streams`): episode i reads
L = 1 + T·m uniforms at positions [i·L, (i+1)·L) — one that seeds its copy's ``reset`` (so the environment's own
randomness is the episode's), then m per step for the policy's action draw (:meth:`Policy.actions_from_uniforms`).
Copies are reset explicitly per episode (autoreset disabled), so episode i is a function of the seed, the key and i
alone: the same for any number of copies, any split over workers, and after a resume. Each batch also keeps the
feature row of the observation every episode's last step led to (``final_observations``), from which a path cut at
the time limit continues (``truncation = bootstrap``)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, SyncVectorEnv, VectorEnv
from numpy.typing import ArrayLike, NDArray

from covariant.batch import StepBatch
from covariant.gym.features import FeatureMap
from covariant.policies.base import check_theta
from covariant.samplers.base import SamplerBase
from covariant.samplers.streams import StreamKey, UniformStream, check_count

__all__ = ["COMPILED_ROLLOUTS", "ContinuedBatch", "VectorEnvSampler", "check_registered", "episode_limit",
           "make_env_sampler", "make_vector_env", "observation_moments"]

_NATIVE_VECTOR_ENVS = {"covariant/LQR-v0"}
COMPILED_ROLLOUTS: dict[str, str] = {
    "covariant/LQR-v0": "covariant.samplers.lqr:LQRSampler",
    "CartPole-v1": "covariant.samplers.cartpole:CartPoleSampler",
}
"""Env id → ``module:Class`` of a :class:`VectorEnvSampler` subclass that runs that environment's episodes in a
compiled loop (the same episodes as stepping its Gymnasium vector env); :func:`make_env_sampler` picks it."""
_READ_AT_ONCE = 2**22
"""Uniforms read in one piece for a whole batch; beyond, each episode reads its block when it starts."""


def check_registered(env_id: str) -> None:
    """A ValueError naming ``env`` unless Gymnasium knows ``env_id`` (covariant's own ids are registered first)."""
    import covariant.envs
    covariant.envs.register_envs()
    try:
        gymnasium.spec(env_id)
    except gymnasium.error.Error:
        import difflib
        known = sorted(gymnasium.registry)
        close = difflib.get_close_matches(env_id, known, n=5, cutoff=0.5)
        raise ValueError(f"env: '{env_id}' is not a registered Gymnasium environment ("
                         + (f"closest: {', '.join(close)}; " if close else "")
                         + f"registered: {', '.join(known)})") from None


def episode_limit(env_id: str, env_kwargs: dict[str, Any] | None = None) -> int | None:
    """The environment's own time limit (for ``covariant/LQR-v0`` its problem's horizon), or None."""
    check_registered(env_id)
    if env_id in _NATIVE_VECTOR_ENVS:
        from covariant.lqr.env import LQRVectorEnv
        return int(LQRVectorEnv(1, **(env_kwargs or {})).horizon)
    return gymnasium.spec(env_id).max_episode_steps


def make_vector_env(env_id: str, num_envs: int, horizon: int | None = None,
                    env_kwargs: dict[str, Any] | None = None) -> VectorEnv:
    """``num_envs`` copies of ``env_id`` with autoreset disabled, truncated after ``horizon`` steps when given.
    ``covariant/LQR-v0`` gets the native :class:`~covariant.lqr.env.LQRVectorEnv`; every other id a ``SyncVectorEnv`` of
    ``gymnasium.make(env_id, max_episode_steps=horizon, **env_kwargs)``."""
    check_count(num_envs, "num_envs")
    kwargs = dict(env_kwargs or {})
    check_registered(env_id)
    if env_id in _NATIVE_VECTOR_ENVS:
        from covariant.lqr.env import LQRVectorEnv
        return LQRVectorEnv(int(num_envs), autoreset_mode=AutoresetMode.DISABLED, horizon=horizon, **kwargs)
    make_kwargs = kwargs if horizon is None else {**kwargs, "max_episode_steps": int(horizon)}
    try:
        return SyncVectorEnv([lambda: gymnasium.make(env_id, **make_kwargs) for _ in range(int(num_envs))],
                             autoreset_mode=AutoresetMode.DISABLED)
    except TypeError as exc:
        raise ValueError(f"env_kwargs: '{env_id}' rejected {sorted(kwargs)} ({exc})") from None
    except gymnasium.error.DependencyNotInstalled as exc:
        raise ValueError(f"env: '{env_id}' needs an optional dependency that is not installed ({exc})") from None
    except gymnasium.error.Error as exc:  # e.g. a render mode the environment does not offer
        raise ValueError(f"env: '{env_id}' could not be made ({type(exc).__name__}: {exc})") from None
    except ImportError as exc:  # an environment module whose own import fails (a missing display, a library)
        raise ValueError(f"env: '{env_id}' could not be imported ({exc}); install what it names") from None


def observation_moments(env_id: str, env_kwargs: dict[str, Any] | None, n_steps: int,
                        key: StreamKey) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The mean and standard deviation of each observation entry over ``n_steps`` steps of pilot episodes with
    uniformly random actions (the action space's own sampler), reset and action seeds drawn from ``key``'s stream; an
    entry that never varies gets standard deviation 1. They set the units of the observation features
    (``fourier:COUNT:BANDWIDTH:std``, ``identity:std``; :func:`covariant.gym.features.make_features`): velocities
    and angles can differ by orders of magnitude. The pilot is not training data (it is not counted in the run's
    env-steps)."""
    check_count(n_steps, "n_steps", 2)
    rng = np.random.Generator(key.bit_generator())
    envs = make_vector_env(env_id, 1, None, env_kwargs)
    try:
        space = envs.single_action_space
        space.seed(int(rng.integers(2**32)))
        obs, _ = envs.reset(seed=int(rng.integers(2**32)))
        seen = [np.asarray(obs, dtype=np.float64)[0]]
        while len(seen) < n_steps:
            obs, _, terminated, truncated, _ = _step(env_id, envs, np.asarray([space.sample()]))
            if terminated[0] or truncated[0]:
                obs, _ = envs.reset(seed=int(rng.integers(2**32)))
            seen.append(np.asarray(obs, dtype=np.float64)[0])
    finally:
        envs.close()
    x = np.stack(seen)
    if not np.all(np.isfinite(x)):
        raise ValueError(f"env: '{env_id}' returned a non-finite observation in the pilot episodes of the feature "
                         "scales")
    std = x.std(axis=0)
    return x.mean(axis=0), np.where(std > 0, std, 1.0)


def _step(env_id: str, envs: VectorEnv, actions: NDArray[Any]) -> tuple[Any, ...]:
    """``envs.step(actions)``; an exception inside the environment becomes a ValueError naming it (the environment is
    outside this library: its own failure is reported, not re-raised as covariant's)."""
    try:
        return envs.step(actions)
    except Exception as exc:  # noqa: BLE001 - any failure of third-party environment code
        raise ValueError(f"env: '{env_id}' raised {type(exc).__name__} in step ({' '.join(str(exc).split())[:200]})") \
            from None


def _check_observations(env_id: str, obs: NDArray[np.float64], active: NDArray[np.bool_], episode: NDArray[np.int64],
                        step: NDArray[np.int64]) -> None:
    """A NaN in an observation the environment returned is its fault, not a diverging controller's (an overflow to
    ±inf is left to the loop, which ends the run as diverged): a ValueError naming the environment, the episode and
    the step."""
    bad = active & np.isnan(obs.reshape(obs.shape[0], -1)).any(axis=1)
    if bad.any():
        e = int(np.flatnonzero(bad)[0])
        raise ValueError(f"env: '{env_id}' returned an observation with NaN (episode {int(episode[e])}, "
                         f"{'reset' if step[e] == 0 else f'step {int(step[e])}'}); covariant needs finite observations")


def _mujoco_fields(model: Any) -> list[str]:
    """The float arrays of MuJoCo's ``MjData`` whose sizes the model fixes (those a new ``MjData`` has non-empty),
    by name: the state an environment may read before it steps (Ant's body position), beyond the integration state.
    The arrays sized by the step's contacts and constraints (empty in a new ``MjData``) are recomputed by each step."""
    import mujoco

    fresh = mujoco.MjData(model)
    return [name for name in sorted(dir(fresh)) if not name.startswith("_")
            and isinstance(value := getattr(fresh, name), np.ndarray) and value.dtype == np.float64 and value.size]


def _unsaveable(env_id: str) -> ValueError:
    """The refusal of an environment whose episodes cannot be saved (:func:`environment_state`)."""
    return ValueError(f"checkpoint: '{env_id}' is not a Gymnasium MuJoCo or classic-control environment stepped "
                      "copy by copy, so the episodes batch-end continue runs on cannot be saved; run it without "
                      "checkpoint-every (an Agent: save it after close())")


def _classic_state(base: Any) -> bool:
    """Whether ``base`` (an unwrapped environment) is Gymnasium's classic control, whose ``state`` is all it steps
    from."""
    return isinstance(getattr(base, "state", None), (np.ndarray, tuple)) and \
        type(base).__module__.startswith("gymnasium.envs.classic_control")


def _mujoco_model(base: Any) -> tuple[Any, Any] | None:
    """(model, data) of an unwrapped MuJoCo environment; None for any other."""
    model, data = getattr(base, "model", None), getattr(base, "data", None)
    return (model, data) if type(model).__name__ == "MjModel" and type(data).__name__ == "MjData" else None


def _not_its_state(state: NDArray[np.float64], env_id: str) -> ValueError:
    return ValueError(f"checkpoint: a saved state of {state.size} numbers is not one of '{env_id}''s")


def environment_state(env: gymnasium.Env, env_id: str) -> NDArray[np.float64]:
    """One environment's state as a float64 vector, from which :func:`set_environment_state` steps an environment
    made afresh on exactly as this one steps: a MuJoCo environment's integration state (``mj_getState``,
    ``mjSTATE_INTEGRATION``) followed by the model-sized arrays of its ``MjData`` (:func:`_mujoco_fields`); a
    classic-control environment's ``state``. The time limit's count of steps is the caller's (the episode's
    length so far). Any other environment is refused in one line naming it (:func:`_unsaveable`)."""
    base = env.unwrapped
    if (mj := _mujoco_model(base)) is not None:
        import mujoco

        model, data = mj
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        integration = np.empty(mujoco.mj_stateSize(model, spec))
        mujoco.mj_getState(model, data, integration, spec)
        return np.concatenate([integration, *(getattr(data, n).ravel() for n in _mujoco_fields(model))])
    if _classic_state(base):
        return np.asarray(base.state, dtype=np.float64).ravel().copy()
    raise _unsaveable(env_id)


def set_environment_state(env: gymnasium.Env, env_id: str, state: NDArray[np.float64], elapsed: int) -> None:
    """Put :func:`environment_state`'s vector ``state`` into ``env`` (reset once, as a wrapper checking the order of
    calls asks) with ``elapsed`` steps of its episode behind it (the time limit's count). A ValueError names a
    vector that is not this environment's."""
    env.reset(seed=0)
    base = env.unwrapped
    state = np.asarray(state, dtype=np.float64)
    if (mj := _mujoco_model(base)) is not None:
        import mujoco

        model, data = mj
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        n, fields = mujoco.mj_stateSize(model, spec), _mujoco_fields(model)
        if state.size != n + sum(getattr(data, f).size for f in fields):
            raise _not_its_state(state, env_id)
        at = n
        for name in fields:
            target = getattr(data, name)
            target[...] = state[at:at + target.size].reshape(target.shape)
            at += target.size
        mujoco.mj_setState(model, data, state[:n].copy(), spec)
    else:
        if not _classic_state(base):
            raise _unsaveable(env_id)
        fresh = base.state
        if np.asarray(fresh).size != state.size:
            raise _not_its_state(state, env_id)
        base.state = state.astype(np.asarray(fresh).dtype).reshape(np.shape(fresh))
    wrapper: Any = env
    while wrapper is not base:
        if hasattr(wrapper, "_elapsed_steps"):
            wrapper._elapsed_steps = int(elapsed)
        wrapper = wrapper.env


class _Copies:
    """The copies of a sampler's vector env as the rollout uses them: reset and step the copies it names, keeping
    each copy's latest observation (float64) in ``obs``. A ``SyncVectorEnv``'s copies are stepped one by one, only
    those that run an episode: the same calls on the same environments as its own ``step`` makes for them, without
    stepping idle copies or merging the per-copy info dicts (together about a fifth of a MuJoCo step's time). A
    native vector env (:class:`~covariant.lqr.env.LQRVectorEnv`) steps all its copies at once, as it is built to."""

    def __init__(self, env_id: str, envs: VectorEnv, obs_dim: int) -> None:
        self.env_id, self.envs = env_id, envs
        self.each = list(envs.envs) if isinstance(envs, SyncVectorEnv) else None
        self.obs = np.zeros((envs.num_envs, obs_dim))

    def reset(self, seeds: list[int], mask: NDArray[np.bool_], running: NDArray[np.bool_]) -> None:
        """Reset copy e with seed ``seeds[e]`` where ``mask`` holds: a native vector env all of those, single copies
        only those ``running`` an episode now (the others are not stepped again)."""
        if self.each is None:
            options = None if mask.all() else {"reset_mask": mask.copy()}
            obs, _ = self.envs.reset(seed=seeds, options=options)
            self.obs = np.array(obs, dtype=np.float64)
            return
        for e in np.flatnonzero(mask & running):
            self.obs[e] = self.each[e].reset(seed=seeds[e])[0]

    def step(self, actions: NDArray[Any], active: NDArray[np.bool_] | None) -> tuple[NDArray[np.float64], ...]:
        """Step the ``active`` copies (None: all; a native vector env: all) with their rows of ``actions``: the
        rewards, terminations and truncations of every copy (0 and False for copies not stepped)."""
        if self.each is None:
            obs, reward, term, trunc, _ = _step(self.env_id, self.envs, actions)
            self.obs = np.array(obs, dtype=np.float64)
            return (np.asarray(reward, dtype=np.float64), np.asarray(term, dtype=bool),
                    np.asarray(trunc, dtype=bool))
        E = self.obs.shape[0]
        reward, term, trunc = np.zeros(E), np.zeros(E, dtype=bool), np.zeros(E, dtype=bool)
        for e in range(E) if active is None else np.flatnonzero(active):
            self.obs[e], reward[e], term[e], trunc[e], _ = _step(self.env_id, self.each[e], actions[e])
        return reward, term, trunc


@dataclass(frozen=True, eq=False)
class ContinuedBatch:
    """One batch of :meth:`VectorEnvSampler.sample_continuing`: ``batch`` holds the pieces of episodes the copies
    stepped (a piece that began in an earlier batch, whole episodes, and one the batch's end cut, not terminated, its
    final observation the one it was cut at); ``episode_returns`` and ``episode_lengths`` are the whole returns and
    lengths of the episodes that ended in this batch (their steps in earlier batches included), in the order they
    ended (by step, then copy): ``episode_steps`` the batch step each ended at (1 … steps per copy) and
    ``episode_copies`` its copy (numbered in the whole batch's copies: :meth:`VectorEnvSampler.sample_continuing`'s
    ``first_copy`` on), by which the shares of several samplers merge in that order (:meth:`merge`)."""

    batch: StepBatch
    episode_returns: NDArray[np.float64]
    episode_lengths: NDArray[np.int64]
    episode_steps: NDArray[np.int64]
    episode_copies: NDArray[np.int64]

    @staticmethod
    def merge(shares: list[ContinuedBatch]) -> ContinuedBatch:
        """The batch of consecutive copies stepped in ``shares`` (in copy order), as one sampler stepping them all
        would give it: the pieces in copy order, the ended episodes by step, then copy."""
        if len(shares) == 1:
            return shares[0]
        steps = np.concatenate([s.episode_steps for s in shares])
        copies = np.concatenate([s.episode_copies for s in shares])
        order = np.lexsort((copies, steps))
        batch = StepBatch.concatenate([s.batch for s in shares])  # padded to the widest piece; summaries added
        return ContinuedBatch(batch, np.concatenate([s.episode_returns for s in shares])[order],
                              np.concatenate([s.episode_lengths for s in shares])[order], steps[order], copies[order])


class VectorEnvSampler(SamplerBase):
    """Episodes of ``env_id`` under a policy over feature rows φ(x), through ``num_envs`` vectorized copies. ``horizon``
    caps each episode (default: the environment's own time limit; one is required). Box actions are clipped to finite
    bounds of the action space before they reach the environment, while the paths keep the sampled (unclipped) actions,
    whose scores the estimators need. The vector environment is made on first use (and again in each worker process a
    sampler is sent to); :meth:`close` releases it."""

    def __init__(self, env_id: str, features: FeatureMap, num_envs: int = 8, horizon: int | None = None,
                 env_kwargs: dict[str, Any] | None = None) -> None:
        limit = episode_limit(env_id, env_kwargs)
        horizon = limit if horizon is None else horizon
        if horizon is None:
            raise ValueError(f"horizon: '{env_id}' has no time limit; give a horizon")
        self.env_id, self.features = env_id, features
        self.horizon = check_count(horizon, "horizon")
        self.num_envs = check_count(num_envs, "num_envs")
        self.env_kwargs = dict(env_kwargs or {})
        self._envs: VectorEnv | None = None
        self._carry: _Carry | None = None
        obs_space, act_space = self.envs.single_observation_space, self.envs.single_action_space
        try:
            if not (isinstance(obs_space, spaces.Box) and len(obs_space.shape) == 1):
                raise ValueError(f"env: '{env_id}' has observation space {obs_space}; a 1-D Box is needed")
            if isinstance(act_space, spaces.Discrete):
                if int(act_space.start) != 0:
                    raise ValueError(f"env: '{env_id}' has a Discrete action space starting at {act_space.start}; "
                                     "actions must start at 0")
            elif not (isinstance(act_space, spaces.Box) and len(act_space.shape) == 1):
                raise ValueError(f"env: '{env_id}' has action space {act_space}; Discrete or a 1-D Box is needed")
            if obs_space.shape[0] != features.obs_dim:
                raise ValueError(f"features: built for {features.obs_dim}-dimensional observations, but "
                                 f"'{env_id}' has {obs_space.shape[0]}")
        except ValueError:
            self.close()
            raise
        self.obs_dim = int(obs_space.shape[0])
        self.discrete = isinstance(act_space, spaces.Discrete)
        self.n_actions = int(act_space.n) if self.discrete else int(act_space.shape[0])
        self._clip: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None
        if not self.discrete:
            low, high = np.asarray(act_space.low, float), np.asarray(act_space.high, float)
            self._clip = (low, high) if (np.isfinite(low).any() or np.isfinite(high).any()) else None

    @property
    def envs(self) -> VectorEnv:
        """The vector environment (made on first use)."""
        if self._envs is None:
            self._envs = make_vector_env(self.env_id, self.num_envs, self.horizon, self.env_kwargs)
        return self._envs

    def __getstate__(self) -> dict[str, Any]:
        # environments do not travel (a worker makes its own), nor do the episodes they run on
        return {**self.__dict__, "_envs": None, "_kept": None, "_carry": None}

    def close(self) -> None:
        self._kept, self._carry = None, None
        if self._envs is not None:
            self._envs.close()
            self._envs = None

    @property
    def uniforms_per_step(self) -> int:
        """m: the uniforms one action draw takes (1 for Discrete actions, the dimension for Box actions)."""
        return 1 if self.discrete else self.n_actions

    def check_policy(self, policy: Any) -> None:
        """The policy must act on this feature map's rows and match the action space."""
        if getattr(policy, "n_features", None) != self.features.n_features:
            raise ValueError(f"policy: expects {getattr(policy, 'n_features', None)} features, the feature map "
                             f"gives {self.features.n_features}")
        if getattr(policy, "discrete", None) != self.discrete:
            kind = "Discrete" if self.discrete else "Box"
            raise ValueError(f"policy: '{self.env_id}' has a {kind} action space; use "
                             f"{'LinearSoftmaxFeaturePolicy' if self.discrete else 'LinearGaussianPolicy'}")
        size = getattr(policy, "n_actions", None) if self.discrete else getattr(policy, "action_dim", None)
        if size != self.n_actions:
            raise ValueError(f"policy: has {size} action(s)/dimension(s), '{self.env_id}' has {self.n_actions}")

    def _request(self, policy: Any, n_paths: int, rng: np.random.Generator | StreamKey,
                 first_path: int) -> tuple[int, int]:
        """(N, first) of a request for episodes first_path … first_path + n_paths − 1, checked: counts, a keyed
        stream for part of a batch, and a policy this sampler can run (every rollout of this class and its
        compiled subclasses checks the same)."""
        N = check_count(n_paths, "episodes")
        first = check_count(first_path, "first_path", 0)
        if first and not isinstance(rng, StreamKey):
            raise ValueError("first_path: sampling part of a batch needs a StreamKey stream")
        self.check_policy(policy)
        return N, first

    def sample(self, policy: Any, theta: ArrayLike, n_paths: int, rng: np.random.Generator | StreamKey,
               first_path: int = 0, greedy: bool = False, max_length: int | None = None) -> StepBatch:
        """Episodes first_path … first_path + n_paths − 1 of the keyed batch under π_θ (its mode with ``greedy``).

        ``max_length`` stops each one after that many steps (not terminated; the uniforms keep the horizon's layout,
        so the steps it keeps are the episode's first ones): a batch cut at a number of steps
        (:class:`covariant.loop.SampledSource`) need not step the rest of its last episode."""
        N, first = self._request(policy, n_paths, rng, first_path)
        draw = policy.bind_sampler(check_theta(theta, policy.n_params), greedy)
        T, E, m = self.horizon, self.num_envs, self.uniforms_per_step
        stop = T if max_length is None else min(T, check_count(max_length, "max_length"))
        L = 1 + T * m
        stream = UniformStream(rng)
        stream.preload(N * L)
        block = stream.read(first * L, N * L).reshape(N, L) if N * L <= _READ_AT_ONCE else None
        feat_buf, rew_buf = np.zeros((N, T, self.features.n_features)), np.zeros((N, T))
        act_buf = np.zeros((N, T), dtype=np.int64) if self.discrete else np.zeros((N, T, m))
        lengths, terminated = np.zeros(N, dtype=np.int64), np.zeros(N, dtype=bool)
        final_buf = np.zeros((N, self.features.n_features))  # φ of the observation each episode's last step led to
        # The action uniforms of each copy's current episode; 0.5 (the median draw) for copies with no episode yet,
        # which draw actions too (a native vector env steps them) and must get finite ones (Φ⁻¹(0) would be −∞).
        noise = np.full((E, T, m), 0.5)
        copies = _Copies(self.env_id, self.envs, self.obs_dim)
        # Per copy: the episode it runs (-1: none) and its step.
        episode, step = np.full(E, -1, dtype=np.int64), np.zeros(E, dtype=np.int64)
        started = 0

        def start(e: int) -> int:
            """Copy e takes the next episode: its action uniforms, and the seed of its reset."""
            nonlocal started
            u = block[started] if block is not None else stream.read((first + started) * L, L)
            noise[e], episode[e] = u[1:].reshape(T, m), started
            started += 1
            return int(u[0] * 2.0**53)

        rows, everyone = np.arange(E), np.ones(E, dtype=bool)
        copies.reset([start(e) if e < N else 0 for e in range(E)], rows >= 0, rows < N)
        while (episode >= 0).any():
            active = episode >= 0
            if bool(active.all()) and episode[-1] - episode[0] == E - 1 and bool((step == step[0]).all()):
                # lockstep: every copy runs episode e0 + e at the same step t until one ends, so the steps are
                # plain slices at a scalar t (no gathers, no per-copy masks) up to that end
                ep, t = slice(int(episode[0]), int(episode[0]) + E), int(step[0])
                while True:
                    obs = copies.obs
                    _check_observations(self.env_id, obs, everyone, episode, step)
                    phi = self.features(obs)
                    actions = draw(phi, noise[:, t].copy())
                    feat_buf[ep, t], act_buf[ep, t] = phi, actions
                    rew_buf[ep, t], term, trunc = copies.step(
                        actions if self._clip is None else np.clip(actions, *self._clip), None)
                    t += 1
                    step += 1
                    if t >= stop:
                        ended = everyone.copy()
                        break
                    ended = term | trunc
                    if ended.any():
                        break
            else:
                obs = copies.obs
                _check_observations(self.env_id, obs, active, episode, step)
                phi = self.features(obs)
                actions = draw(phi, noise[rows, np.minimum(step, T - 1)])
                ep, ts = episode[active], step[active]
                feat_buf[ep, ts], act_buf[ep, ts] = phi[active], actions[active]
                reward, term, trunc = copies.step(actions if self._clip is None else np.clip(actions, *self._clip),
                                                  active)
                rew_buf[ep, ts] = reward[active]
                step[active] += 1
                ended = term | trunc | (step >= stop)  # an idle copy that is not stepped keeps step 0 and no end
                if not ended.any():
                    continue
            reset_seeds = [0] * E
            last = self.features(copies.obs)  # before the resets replace the ended copies' observations
            for e in rows[ended]:
                if episode[e] >= 0:
                    lengths[episode[e]], terminated[episode[e]] = step[e], bool(term[e])
                    final_buf[episode[e]] = last[e]
                if started < N:
                    reset_seeds[e] = start(e)
                else:
                    episode[e] = -1
                step[e] = 0
            copies.reset(reset_seeds, ended, episode >= 0)
        stream.finish(N * L)
        width = max(1, int(lengths.max()))
        return StepBatch(observations=feat_buf[:, :width], actions=act_buf[:, :width], rewards=rew_buf[:, :width],
                         lengths=lengths, terminated=terminated,
                         summary={"truncated_episodes": int((~terminated & (lengths < stop)).sum())},
                         final_observations=final_buf)

    def sample_continuing(self, policy: Any, theta: ArrayLike, steps_per_copy: int, key: StreamKey,
                          first_copy: int = 0) -> ContinuedBatch:
        """``steps_per_copy`` steps of every copy under π_θ, each copy's episode running on from where the last call
        left it (the rollouts of TRPO and PPO implementations: ``batch-end continue``; :class:`ContinuedBatch`).

        Copy e is copy c = ``first_copy`` + e of the batch (a Ray worker's share of the copies starts there:
        :class:`~covariant.samplers.distributed.RaySampler`) and reads its block of the keyed stream,
        L = 1 + S·(m + 1) uniforms at [c·L, (c+1)·L) for S =
        ``steps_per_copy``: one that seeds its reset if it runs no episode yet (the first call, or after
        :meth:`close`), then per step m for the action draw and one that seeds the reset if the episode ends at that
        step. A batch is then a function of the seed, the key and the episodes carried in: the same for the same
        seed and ``num_envs`` (not for another number of copies, whose episodes differ). The carried episodes are
        this sampler's state (its copies' environments, their observations, elapsed steps and returns so far); they
        are not sent to workers, and checkpoints save them through :meth:`carry_state` and :meth:`restore_carry`.
        ``steps_per_copy`` must be at least the horizon, so that every copy ends an episode in every batch."""
        S = check_count(steps_per_copy, "steps_per_copy")
        if S < self.horizon:
            raise ValueError(f"steps_per_copy: {S} is below the horizon ({self.horizon}); every copy must end an "
                             "episode in every batch")
        if not isinstance(key, StreamKey):
            raise ValueError("key: continuing episodes read a keyed stream (StreamKey)")
        self.check_policy(policy)
        draw = policy.bind_sampler(check_theta(theta, policy.n_params))
        first = check_count(first_copy, "first_copy", 0)
        T, E, m, k = self.horizon, self.num_envs, self.uniforms_per_step, self.features.n_features
        L = 1 + S * (m + 1)
        block = UniformStream(key).read(first * L, E * L).reshape(E, L)
        steps = block[:, 1:].reshape(E, S, m + 1)
        rows, everyone = np.arange(E), np.ones(E, dtype=bool)
        carry = self._carry
        if carry is None:
            carry = _Carry(_Copies(self.env_id, self.envs, self.obs_dim), np.zeros(E, dtype=np.int64), np.zeros(E))
            carry.copies.reset([int(u * 2.0**53) for u in block[:, 0]], everyone, everyone)
        self._carry = None  # an exception below leaves no half-stepped episodes to carry on
        copies, elapsed, so_far = carry.copies, carry.elapsed, carry.returns
        # every copy's S steps in order; the episode ends among them split them into pieces afterwards
        feat = np.zeros((E, S, k))
        acts = np.zeros((E, S), dtype=np.int64) if self.discrete else np.zeros((E, S, m))
        rew = np.zeros((E, S))
        ends: list[list[tuple[int, bool]]] = [[] for _ in range(E)]  # (batch step after the piece's last, terminated)
        finals: list[list[NDArray[np.float64]]] = [[] for _ in range(E)]
        ended_returns: list[float] = []
        ended_lengths: list[int] = []
        ended_at: list[tuple[int, int]] = []  # (batch step, copy of the whole batch)
        ended_terminated = 0
        for j in range(S):
            obs = copies.obs
            bad = np.isnan(obs.reshape(E, -1)).any(axis=1)
            if bad.any():
                e = int(np.flatnonzero(bad)[0])
                raise ValueError(f"env: '{self.env_id}' returned an observation with NaN (copy {e}, step "
                                 f"{int(elapsed[e])} of its episode); covariant needs finite observations")
            phi = self.features(obs)
            actions = draw(phi, steps[:, j, :m])
            feat[:, j], acts[:, j] = phi, actions
            reward, term, trunc = copies.step(actions if self._clip is None else np.clip(actions, *self._clip),
                                              everyone)
            rew[:, j] = reward
            so_far += reward
            elapsed += 1
            ended = term | trunc | (elapsed >= T)
            if not ended.any():
                continue
            last = self.features(copies.obs)  # before the resets replace the ended copies' observations
            seeds = [0] * E
            for e in rows[ended]:
                ends[e].append((j + 1, bool(term[e])))
                finals[e].append(last[e])
                ended_returns.append(float(so_far[e]))
                ended_lengths.append(int(elapsed[e]))
                ended_at.append((j + 1, first + int(e)))
                ended_terminated += bool(term[e])
                so_far[e], elapsed[e] = 0.0, 0
                seeds[e] = int(steps[e, j, m] * 2.0**53)
            copies.reset(seeds, ended, ended)
        cut = self.features(copies.obs)
        pieces: list[tuple[int, int, int, bool, NDArray[np.float64]]] = []  # (copy, first step, end step, term, final)
        for e in range(E):
            start = 0
            for (stop, terminated), final in zip(ends[e], finals[e]):
                pieces.append((e, start, stop, terminated, final))
                start = stop
            if start < S:  # the episode the batch's end cuts: it runs on in the next batch
                pieces.append((e, start, S, False, cut[e]))
        width = max(stop - start for _, start, stop, _, _ in pieces)
        N = len(pieces)
        feat_buf, rew_buf = np.zeros((N, width, k)), np.zeros((N, width))
        act_buf = np.zeros((N, width), dtype=np.int64) if self.discrete else np.zeros((N, width, m))
        lengths, terminated_buf = np.zeros(N, dtype=np.int64), np.zeros(N, dtype=bool)
        final_buf = np.zeros((N, k))
        for i, (e, start, stop, terminated, final) in enumerate(pieces):
            n = stop - start
            feat_buf[i, :n], act_buf[i, :n] = feat[e, start:stop], acts[e, start:stop]
            rew_buf[i, :n] = rew[e, start:stop]
            lengths[i], terminated_buf[i], final_buf[i] = n, terminated, final
        self._carry = carry
        batch = StepBatch(observations=feat_buf, actions=act_buf, rewards=rew_buf, lengths=lengths,
                          terminated=terminated_buf, final_observations=final_buf,
                          summary={"truncated_episodes": int(len(ended_lengths) - ended_terminated)})
        at = np.asarray(ended_at, dtype=np.int64).reshape(-1, 2)
        return ContinuedBatch(batch, np.asarray(ended_returns, dtype=np.float64),
                              np.asarray(ended_lengths, dtype=np.int64), at[:, 0].copy(), at[:, 1].copy())

    def share(self, num_envs: int) -> VectorEnvSampler:
        """A sampler of the same environment, features and horizon with ``num_envs`` copies of its own: a Ray
        worker's share of this one's copies for :meth:`sample_continuing` (``first_copy``)."""
        return VectorEnvSampler(self.env_id, self.features, num_envs=num_envs, horizon=self.horizon,
                                env_kwargs=self.env_kwargs)


    def carry_state(self) -> dict[str, NDArray[np.float64]]:
        """The episodes :meth:`sample_continuing` carries into the next batch, as arrays for a checkpoint (empty
        before the first batch and after :meth:`close`): each copy's environment state (:func:`environment_state`),
        latest observation, steps and return so far. A ValueError names an environment whose state cannot be
        saved (neither MuJoCo nor classic control), or a native vector env's."""
        if self._carry is None:
            return {}
        copies = self._carry.copies
        if copies.each is None:
            raise _unsaveable(self.env_id)
        return {"environments": np.stack([environment_state(env, self.env_id) for env in copies.each]),
                "observations": copies.obs.copy(), "elapsed": self._carry.elapsed.astype(np.float64),
                "returns": self._carry.returns.copy()}

    def check_carry_state(self) -> None:
        """The ValueError :meth:`carry_state` would raise for this environment, before any batch: a run that
        checkpoints continuing episodes is refused up front, not at its first checkpoint."""
        envs = self.envs
        if not isinstance(envs, SyncVectorEnv):
            raise _unsaveable(self.env_id)
        env = envs.envs[0]
        env.reset(seed=0)
        environment_state(env, self.env_id)

    def restore_carry(self, arrays: dict[str, NDArray[np.float64]]) -> None:
        """Put :meth:`carry_state`'s episodes into this sampler's copies (made afresh), so that the next
        :meth:`sample_continuing` steps them on exactly as the sampler that saved them would have. A ValueError
        names an array that does not fit these copies."""
        E = self.num_envs
        expected = {"environments": None, "observations": (E, self.obs_dim), "elapsed": (E,), "returns": (E,)}
        missing = sorted(set(expected) - set(arrays))
        if missing:
            raise ValueError(f"checkpoint: the continuing episodes lack {', '.join(missing)}")
        for name, shape in expected.items():
            got = np.shape(arrays[name])
            if (shape is not None and got != shape) or (shape is None and (len(got) != 2 or got[0] != E)):
                raise ValueError(f"checkpoint: continuing episodes' {name} has shape {got}, and this run has "
                                 f"{E} copies" + (f" of {self.obs_dim}-dimensional observations"
                                                  if name == "observations" else ""))
        elapsed = np.asarray(arrays["elapsed"], dtype=np.float64)
        if not (np.all(elapsed == np.round(elapsed)) and np.all((elapsed >= 0) & (elapsed < self.horizon))):
            raise ValueError(f"checkpoint: continuing episodes' elapsed steps must be whole numbers in [0, "
                             f"{self.horizon}), got {elapsed.tolist()}")
        self.close()
        copies = _Copies(self.env_id, self.envs, self.obs_dim)
        if copies.each is None:
            raise _unsaveable(self.env_id)
        for e, env in enumerate(copies.each):
            set_environment_state(env, self.env_id, np.asarray(arrays["environments"][e]), int(elapsed[e]))
        copies.obs = np.array(arrays["observations"], dtype=np.float64)
        self._carry = _Carry(copies, elapsed.astype(np.int64), np.array(arrays["returns"], dtype=np.float64))


@dataclass
class _Carry:
    """The episodes a :class:`VectorEnvSampler`'s copies run on across :meth:`~VectorEnvSampler.sample_continuing`
    calls: the copies (with their latest observations), each episode's steps so far and its return so far."""

    copies: _Copies
    elapsed: NDArray[np.int64]
    returns: NDArray[np.float64]


def make_env_sampler(env_id: str, features: FeatureMap, num_envs: int = 8, horizon: int | None = None,
                     env_kwargs: dict[str, Any] | None = None, rollout: str = "auto") -> VectorEnvSampler:
    """The sampler for ``env_id``: with ``rollout="auto"`` the compiled one of :data:`COMPILED_ROLLOUTS` when the env
    has one, else (and always with ``rollout="gymnasium"``) a :class:`VectorEnvSampler` over its vector env."""
    if rollout not in ("auto", "gymnasium"):
        raise ValueError(f"rollout: unknown '{rollout}' (choose from auto, gymnasium)")
    target = COMPILED_ROLLOUTS.get(env_id) if rollout == "auto" else None
    if target is None:
        return VectorEnvSampler(env_id, features, num_envs, horizon, env_kwargs)
    import importlib
    module, _, name = target.partition(":")
    cls = getattr(importlib.import_module(module), name)
    return cls(env_id, features, num_envs, horizon, env_kwargs)  # type: ignore[no-any-return]

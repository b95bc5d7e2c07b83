"""An estimator object in Stable-Baselines3's shape around the one loop (docs/architecture.md): ``learn``, ``predict``,
``save`` and ``load``, for a Gymnasium environment with any policy class (``linear`` or ``mlp:H1,H2,...``).

    from covariant.agent import Agent
    agent = Agent("CartPole-v1", policy="mlp:64,64", metric_scale="step", damping=0.1, tol=1e-3,
                  step="backtracking:0.1", episodes=10, num_envs=10, seed=0)
    agent.learn(total_timesteps=20_000)
    action, _ = agent.predict(obs, deterministic=True)
    agent.save("runs/agent");  Agent.load("runs/agent")

Options are the training settings of :mod:`covariant.config` (``max_kl`` or ``max-kl``). ``learn`` continues the run:
its iterations go on numbering from the last call's, so each batch reads its own keyed stream, as in one run that was
checkpointed and resumed (:class:`covariant.loop.TrainState`). With ``batch_end="continue"`` the environment copies stay
open between calls, their episodes running on as in one run, until :meth:`Agent.close` (or the end of a ``with``
block); ``save`` keeps their episodes (each copy's environment state, as checkpoints do), so a loaded agent
learns on as the same run.
Nothing is pickled: ``save`` writes the resolved settings (``config.toml``), a learned value function's weights, the
policy's input moments and the counters (``agent.npz``, ``agent.json``), and θ once: in ``agent.npz`` for the linear
policy, as a network's named weights for a network (:func:`covariant.policies.neural.save_policy`; ``agent.json``'s
``theta`` names the file). An agent saved by version 1, θ in ``agent.npz`` beside the network's weights, loads as
before."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from covariant.config import load_config_file, renamed_settings, to_toml
from covariant.io import atomic_write, atomic_write_json, atomic_write_text, ensure_output_dir, read_json
from covariant.loop import CONTINUING, LoopState, TrainState, run
from covariant.policies.base import check_theta
from covariant.problems import build_run
from covariant.samplers.streams import check_count
from covariant.training import settings_from

__all__ = ["Agent"]


class Agent:
    """Natural (or vanilla, eNAC) policy search on ``env`` with Stable-Baselines3's methods (module docstring)."""

    def __init__(self, env: str, policy: str = "linear", seed: int = 0, **options: Any) -> None:
        self.settings = settings_from({**options, "env": env, "policy": policy, "seed": seed})
        self._parts = build_run(self.settings)
        self.policy = self._parts.policy
        self.theta: NDArray[np.float64] = self._parts.theta0.copy()
        self.history: list[dict[str, Any]] = []
        self.num_timesteps = 0
        self._rng = np.random.default_rng(seed)
        self._continuing = self.settings.get("batch-end") == "continue"
        self._episodes_lost = False  # loaded from a batch-end continue agent saved without its copies' episodes

    def learn(self, total_timesteps: int) -> Agent:
        """Train until ``total_timesteps`` more env-steps have been sampled (the last update may overshoot). With
        ``batch_end="continue"`` the copies' episodes run on into the next call, whose environments stay open until
        :meth:`close`."""
        target = self.num_timesteps + check_count(total_timesteps, "total_timesteps")
        if self._episodes_lost:
            raise ValueError("learn: the agent's episodes ran on across batches (batch-end continue), and it was "
                             "saved before saved agents held its environments' states (2026-12-25); make a new Agent")

        def budget(state: LoopState) -> None:
            if state.total_steps >= target:
                state.stop = True

        parts = self._parts
        start = TrainState(len(self.history), self.theta, tuple(self.history), self.num_timesteps,
                           int(self.settings["seed"]))  # the source keeps what it learned (a value function)
        finished = False
        try:
            result = run(parts.source, parts.policy, parts.theta0, parts.update, len(self.history) + 2**31,
                         callbacks=[*parts.callbacks, budget], start=start, exact_value=parts.exact_value)
            finished = True
        finally:
            if not (finished and self._continuing):  # else the episodes run on in the next call
                parts.close()
        self.theta, self.history = result.theta, list(result.history)
        self.num_timesteps = int(self.history[-1]["total_steps"]) if self.history else 0
        return self

    def close(self) -> None:
        """Release the environments (kept open between ``learn`` calls with ``batch_end="continue"``); a later ``learn``
        opens them again, and with ``batch_end="continue"`` starts new episodes."""
        self._parts.close()

    def __enter__(self) -> Agent:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def predict(self, observation: ArrayLike, deterministic: bool = False) -> tuple[NDArray[Any], None]:
        """The action for one observation, or actions for a batch of them (rows), and ``None`` (SB3's state)."""
        obs = np.asarray(observation, dtype=np.float64)
        features = self._parts.extra["features"]
        single = obs.ndim == 1
        phi = features(obs[None] if single else obs)
        actions = self.policy.mode(self.theta, phi) if deterministic else self.policy.sample(self.theta, phi,
                                                                                               self._rng)
        return (actions[0] if single else actions), None

    def save(self, path: str | Path) -> Path:
        """Write the agent into the folder ``path`` (created); returns it."""
        folder = ensure_output_dir(path)
        atomic_write_text(folder / "config.toml", to_toml(self.settings))
        network = self.settings["policy"] != "linear"
        if network:  # θ once, as the network's named weights (policy.npz, its SHA-256 in policy.json)
            from covariant.policies.neural import save_policy
            save_policy(folder, self.policy, self.theta)
        buffer = io.BytesIO()
        learned = {f"source.{k}": v for k, v in self._parts.source.state_arrays().items()}
        np.savez(buffer, **learned, **({} if network else {"theta": self.theta}))
        atomic_write(folder / "agent.npz", lambda f: f.write(buffer.getvalue()))
        atomic_write_json(folder / "agent.json", {"format": "covariant-agent", "version": 2,
                                                  "theta": "policy.npz" if network else "agent.npz",
                                                  "num_timesteps": self.num_timesteps, "history": self.history})
        return folder

    @classmethod
    def load(cls, path: str | Path) -> Agent:
        """The agent saved by :meth:`save` in the folder ``path``, ready to ``predict`` or to ``learn`` on."""
        folder = Path(path)
        settings = load_config_file(folder / "config.toml")
        try:  # an agent saved before batch-end replaced its two switches
            settings = renamed_settings(settings)
        except ValueError as exc:
            raise ValueError(f"agent: '{folder / 'config.toml'}': {exc}") from None
        env, policy, seed = settings.pop("env"), settings.pop("policy"), settings.pop("seed")
        settings.pop("problem", None)
        agent = cls(env, policy, seed, **settings)
        doc = read_json(folder / "agent.json", "agent")
        if not isinstance(doc, dict) or doc.get("format") != "covariant-agent":
            raise ValueError(f"agent: '{folder / 'agent.json'}' is not a covariant agent file")
        with np.load(folder / "agent.npz", allow_pickle=False) as arrays:
            if "theta" in arrays.files:  # a linear policy's, or any agent of version 1
                theta = arrays["theta"]
            else:
                from covariant.policies.neural import load_theta
                theta = load_theta(folder, agent.policy)
            agent.theta = check_theta(theta, agent.policy.n_params).copy()
            learned = {k.removeprefix("source."): np.array(arrays[k]) for k in arrays.files if k.startswith("source.")}
        # an agent of batch-end continue saved before its copies' episodes were (2026-12-25) predicts, not learns
        lost = agent._continuing and not any(k.startswith(CONTINUING) for k in learned)
        agent._parts.source.load_state_arrays({**learned, f"{CONTINUING}carried": np.zeros(1)} if lost else learned)
        agent.history, agent.num_timesteps = list(doc["history"]), int(doc["num_timesteps"])
        agent._episodes_lost = lost and bool(agent.history)
        return agent

    def __repr__(self) -> str:
        return (f"Agent(env={self.settings['env']!r}, policy={self.settings['policy']!r}, "
                f"method={self.settings['method']!r}, timesteps={self.num_timesteps})")

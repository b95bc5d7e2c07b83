"""covariant.agent.Agent: Stable-Baselines3's learn / predict / save / load around the one loop."""

import numpy as np
import pytest

from covariant.agent import Agent
from covariant.training import train

OPTIONS = dict(episodes=4, num_envs=2, horizon=40, step="metric-length:0.5", damping=0.1)


@pytest.mark.parametrize("policy", ["linear", "mlp:8"])
def test_learn_continues_the_run_and_matches_train(policy):
    if policy != "linear":
        pytest.importorskip("torch")
    agent = Agent("CartPole-v1", policy=policy, seed=2, **OPTIONS)
    agent.learn(total_timesteps=150)
    first = len(agent.history)
    assert agent.num_timesteps >= 150 and agent.num_timesteps == agent.history[-1]["total_steps"]
    reference = train(env="CartPole-v1", policy=policy, seed=2, iterations=first, **OPTIONS)
    assert agent.theta.tobytes() == reference.theta.tobytes()  # the same iterations as one run
    agent.learn(total_timesteps=100)
    assert [h["iteration"] for h in agent.history] == list(range(len(agent.history))) and len(agent.history) > first
    longer = train(env="CartPole-v1", policy=policy, seed=2, iterations=len(agent.history), **OPTIONS)
    assert agent.theta.tobytes() == longer.theta.tobytes()  # two learn calls = one run of their iterations


def test_predict_and_save_load(tmp_path):
    pytest.importorskip("torch")
    agent = Agent("Pendulum-v1", policy="mlp:8", seed=1, **OPTIONS).learn(100)
    obs = np.array([[1.0, 0.0, 0.3], [0.0, 1.0, -0.2]])
    greedy, state = agent.predict(obs, deterministic=True)
    assert state is None and greedy.shape == (2, 1)
    np.testing.assert_array_equal(greedy, agent.policy.mode(agent.theta, obs))
    assert agent.predict(obs[0], deterministic=True)[0].shape == (1,)
    sampled = np.stack([agent.predict(obs[0])[0] for _ in range(2000)])
    sigma = float(np.exp(agent.theta[-1]))
    assert abs(sampled.mean() - greedy[0, 0]) < 4 * sigma / np.sqrt(2000) and abs(sampled.std() / sigma - 1) < 0.1
    folder = agent.save(tmp_path / "agent")
    assert {"config.toml", "agent.npz", "agent.json", "policy.npz", "policy.json"} <= {p.name for p in folder.iterdir()}
    loaded = Agent.load(folder)
    assert loaded.theta.tobytes() == agent.theta.tobytes() and loaded.num_timesteps == agent.num_timesteps
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], greedy)
    with pytest.raises(ValueError, match="total_timesteps"):
        loaded.learn(0)


@pytest.mark.parametrize("policy", ["linear", "mlp:8"])
def test_save_writes_theta_once(tmp_path, policy):
    """θ is written once: in agent.npz for the linear policy, as policy.npz's named weights for a network (agent.json
    names the file). An agent saved by version 1 (θ in agent.npz beside the weights) loads to the same θ, and a
    policy.npz that no longer matches its SHA-256 is refused by name."""
    if policy != "linear":
        pytest.importorskip("torch")
    agent = Agent("CartPole-v1", policy=policy, seed=3, **OPTIONS).learn(80)
    folder = agent.save(tmp_path / "agent")
    with np.load(folder / "agent.npz") as arrays:
        assert ("theta" in arrays.files) == (policy == "linear")
    doc = __import__("json").loads((folder / "agent.json").read_text())
    assert doc["version"] == 2 and doc["theta"] == ("agent.npz" if policy == "linear" else "policy.npz")
    assert Agent.load(folder).theta.tobytes() == agent.theta.tobytes()
    if policy == "linear":
        return
    with np.load(folder / "agent.npz") as arrays:  # version 1: θ in agent.npz as well
        np.savez(folder / "agent.npz", theta=agent.theta, **{k: arrays[k] for k in arrays.files})
    assert Agent.load(folder).theta.tobytes() == agent.theta.tobytes()
    with np.load(folder / "agent.npz") as arrays:  # version 2 again, then a policy.npz changed after it was saved
        np.savez(folder / "agent.npz", **{k: arrays[k] for k in arrays.files if k != "theta"})
    blob = bytearray((folder / "policy.npz").read_bytes())
    blob[-30] ^= 1
    (folder / "policy.npz").write_bytes(bytes(blob))
    with pytest.raises(ValueError, match="policy.npz' does not match its SHA-256"):
        Agent.load(folder)


def test_learn_with_batch_end_continue_runs_episodes_on_across_calls(tmp_path):
    """With batch_end="continue" the copies' episodes run on from one learn call into the next, so two calls are one run
    of their iterations, bit for bit; after close() (a with block's end) a call starts new episodes and parts from
    it; a saved agent holds the episodes (its copies' environment states), so loaded it learns on as one run; one
    saved without them (as before 2026-12-25) predicts but refuses to learn on, by name."""
    pytest.importorskip("torch")
    options = dict(policy="mlp:8", seed=6, num_envs=2, horizon=60, batch_steps=160, batch_end="continue",
                   truncation="bootstrap", baseline="value", value_function="mlp:8", step="backtracking:0.1",
                   metric_scale="step", damping=0.1)
    with Agent("CartPole-v1", **options) as agent:
        agent.learn(total_timesteps=320)
        assert len(agent.history) == 2 and agent.num_timesteps == 320
        agent.learn(total_timesteps=320)
        one_run = train(env="CartPole-v1", iterations=4, **options)
        assert agent.theta.tobytes() == one_run.theta.tobytes()
        assert [h["J"] for h in agent.history] == [h["J"] for h in one_run.history]
        folder = agent.save(tmp_path / "agent")
    restarted = Agent("CartPole-v1", **options)
    restarted.learn(total_timesteps=320)
    restarted.close()  # the episodes end here: the next call starts new ones from the stream
    restarted.learn(total_timesteps=320)
    restarted.close()
    assert restarted.theta.tobytes() != one_run.theta.tobytes()
    loaded = Agent.load(folder)
    assert loaded.predict(np.zeros(4), deterministic=True)[0] == agent.predict(np.zeros(4), deterministic=True)[0]
    loaded.learn(total_timesteps=320)
    loaded.close()
    longer = train(env="CartPole-v1", iterations=6, **options)
    assert loaded.theta.tobytes() == longer.theta.tobytes()
    assert [h["J"] for h in loaded.history] == [h["J"] for h in longer.history]
    with np.load(folder / "agent.npz") as arrays:  # the agent as saved before its episodes were
        np.savez(folder / "agent.npz", **{k: arrays[k] for k in arrays.files if ".continuing." not in k})
    old = Agent.load(folder)
    assert old.predict(np.zeros(4), deterministic=True)[0] == agent.predict(np.zeros(4), deterministic=True)[0]
    with pytest.raises(ValueError, match=r"learn: the agent's episodes ran on across batches \(batch-end continue\)"):
        old.learn(100)

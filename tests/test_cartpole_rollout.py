"""The compiled CartPole-v1 rollout (:mod:`covariant.samplers.cartpole`) against the real Gymnasium env: the same
start states as ``reset(seed=s)``, the same batches as ``rollout="gymnasium"`` (which steps Gymnasium's env) — every
observation, action, reward, length and termination — and the fall-backs where it does not apply."""

import json

import gymnasium
import numpy as np
import pytest

from covariant.cli import main
from covariant.gym import IdentityFeatures, PolynomialFeatures, RandomFourierFeatures
from covariant.policies import LinearGaussianPolicy, LinearSoftmaxFeaturePolicy
from covariant.samplers.cartpole import CartPoleSampler, start_states
from covariant.samplers.gym import VectorEnvSampler, make_env_sampler
from covariant.samplers.streams import StreamKey

FIELDS = ("observations", "actions", "rewards", "lengths", "terminated")


def assert_same_batch(a, b):
    for name in FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.shape == y.shape and x.dtype == y.dtype, name
        np.testing.assert_array_equal(x, y, err_msg=name)
    assert a.summary == b.summary


def pair(features, num_envs=8, horizon=None):
    compiled = make_env_sampler("CartPole-v1", features, num_envs, horizon)
    stepped = make_env_sampler("CartPole-v1", features, num_envs, horizon, rollout="gymnasium")
    assert type(compiled) is CartPoleSampler and type(stepped) is VectorEnvSampler
    return compiled, stepped


def balancing_theta(bias):
    """Push right (action 1) when the pole leans or turns right: W[1] − W[0] ∝ (0.1, 1, 10, 2); long episodes."""
    w = np.array([0.1, 1.0, 10.0, 2.0] + [0.0] * bias)
    return np.concatenate([-w, w])


def test_start_states_are_those_of_the_real_reset():
    env = gymnasium.make("CartPole-v1")
    seeds = np.array([0, 1, 7, 2**31 + 5, 2**53 - 1, 123456789012345])
    for s, state in zip(seeds, start_states(seeds), strict=True):
        env.reset(seed=int(s))
        np.testing.assert_array_equal(env.unwrapped.state, state)
    # many more against numpy's own objects, across the one/two 32-bit-word boundary of SeedSequence
    rng = np.random.default_rng(3)
    many = np.concatenate([[2**32 - 1, 2**32, 2**63 - 1], rng.integers(0, 2**53, 1500), rng.integers(0, 2**32, 500)])
    expected = [np.random.Generator(np.random.PCG64(np.random.SeedSequence(int(s)))).uniform(-0.05, 0.05, 4)
                for s in many]
    np.testing.assert_array_equal(start_states(many), expected)
    with pytest.raises(ValueError, match="seeds"):
        start_states([-1])


@pytest.mark.parametrize("bias", [False, True])
def test_compiled_batches_equal_gymnasium_stepping(bias):
    """Several θ (short, random and balancing ones), keys, copies (1, 3, 8), sub-ranges and the greedy mode."""
    features = IdentityFeatures(4, bias=bias)
    policy = LinearSoftmaxFeaturePolicy(features.n_features, 2, scale=1.5)
    rng = np.random.default_rng(11)
    thetas = [np.zeros(policy.n_params), rng.normal(size=policy.n_params), 4 * rng.normal(size=policy.n_params),
              balancing_theta(bias), 0.3 * balancing_theta(bias)]
    steps = 0
    for num_envs in (1, 3, 8):
        compiled, stepped = pair(features, num_envs)
        for j, theta in enumerate(thetas):
            key = StreamKey(100 * num_envs + j, (j, 2))
            first, n = (0, 12) if j % 2 == 0 else (5, 7)
            got = compiled.sample(policy, theta, n, key, first_path=first)
            assert_same_batch(got, stepped.sample(policy, theta, n, key, first_path=first))
            steps += got.n_steps
            if j in (1, 3):
                assert_same_batch(compiled.sample(policy, theta, 4, key, greedy=True),
                                  stepped.sample(policy, theta, 4, key, greedy=True))
    assert steps > 20_000  # the balancing θ runs full-length episodes


def test_many_seeds_and_a_short_horizon():
    """Hundreds of episodes at a near-uniform θ (the draws sit anywhere in (0, 1)), with a horizon below 500."""
    features = IdentityFeatures(4)
    policy = LinearSoftmaxFeaturePolicy(4, 2)
    compiled, stepped = pair(features, 8, horizon=60)
    theta = balancing_theta(False) * 0.5
    for seed in range(3):
        a = compiled.sample(policy, theta, 150, StreamKey(seed, (9,)))
        assert_same_batch(a, stepped.sample(policy, theta, 150, StreamKey(seed, (9,))))
        assert a.lengths.max() == 60 and (~a.terminated & (a.lengths == 60)).any() and a.terminated.any()
    # a caller's generator, left where the parent leaves it
    g1, g2 = np.random.default_rng(5), np.random.default_rng(5)
    assert_same_batch(compiled.sample(policy, theta, 20, g1), stepped.sample(policy, theta, 20, g2))
    assert g1.random() == g2.random()


def test_polynomial_features_run_compiled_too():
    features = PolynomialFeatures(4, 2, bias=True)
    policy = LinearSoftmaxFeaturePolicy(features.n_features, 2)
    compiled, stepped = pair(features, 3)
    theta = np.random.default_rng(2).normal(size=policy.n_params)
    theta[features.n_features + 2] += 8.0  # action 1 favoured as the angle grows: longer episodes
    for key in (StreamKey(1, (0,)), StreamKey(2, (4,))):
        assert_same_batch(compiled.sample(policy, theta, 30, key), stepped.sample(policy, theta, 30, key))


def test_fall_backs_step_gymnasium(monkeypatch):
    """Fourier features, env_kwargs and other policies are sampled by the parent (the kernel is never called)."""
    import covariant.samplers.cartpole as cartpole

    def refuse(*args):
        raise AssertionError("the kernel ran")

    monkeypatch.setattr(cartpole, "_rollouts", refuse)
    key = StreamKey(0, (1,))
    fourier = RandomFourierFeatures(4, 6, np.random.default_rng(0))
    policy = LinearSoftmaxFeaturePolicy(6, 2)
    compiled, stepped = pair(fourier, 2)
    assert not compiled.compiled_for(policy)
    theta = np.random.default_rng(1).normal(size=12)
    assert_same_batch(compiled.sample(policy, theta, 5, key), stepped.sample(policy, theta, 5, key))
    kwargs = CartPoleSampler("CartPole-v1", IdentityFeatures(4), 2, env_kwargs={"sutton_barto_reward": True})
    batch = kwargs.sample(LinearSoftmaxFeaturePolicy(4, 2), np.zeros(8), 3, key)
    assert (batch.rewards[:, 0] == 0).all()  # that variant's reward, which the kernel does not compute
    compiled = CartPoleSampler("CartPole-v1", IdentityFeatures(4), 2)
    assert compiled.compiled_for(LinearSoftmaxFeaturePolicy(4, 2))
    with pytest.raises(ValueError, match="policy"):  # the parent's checks still apply
        compiled.sample(LinearGaussianPolicy(4, 1), np.zeros(3), 2, key)


def test_train_cli_is_identical_with_either_rollout(tmp_path, capsys):
    runs = {}
    for rollout in ("auto", "gymnasium"):
        out = tmp_path / rollout
        assert main(["train", "--env", "CartPole-v1", "--iterations", "4", "--episodes", "12", "--num-envs", "3",
                     "--seed", "4", "--eval-episodes", "4", "--rollout", rollout, "--out", str(out), "--json"]) == 0
        result = json.loads(capsys.readouterr().out)
        lines = [{k: v for k, v in json.loads(x).items() if not k.startswith("wall_time") and k != "eval_seconds"}
                 for x in (out / "history.jsonl").read_text().splitlines()]
        runs[rollout] = (result["theta"], lines)
    assert runs["auto"] == runs["gymnasium"]
    assert runs["auto"][1][-1]["iteration"] == 3 and any(v != 0 for v in runs["auto"][0])


def test_log_probs_kept_only_for_frozen_rows():
    """The policy keeps the log-probabilities of read-only owned rows (the compiled sampler's) at the last θ, equal
    to a fresh computation; rows that can change are recomputed every time."""
    import pickle

    policy = LinearSoftmaxFeaturePolicy(4, 2)
    compiled, _ = pair(IdentityFeatures(4), 2)
    theta = balancing_theta(False)
    batch = compiled.sample(policy, theta, 6, StreamKey(0, (1,)))
    rows = batch.observations
    assert not rows.flags.writeable and rows.base is None
    first = policy.log_probs(theta, rows)
    assert policy.log_probs(theta, rows) is first and not first.flags.writeable
    np.testing.assert_array_equal(first, policy.log_probs(theta, rows.copy()))
    other = policy.log_probs(2 * theta, rows)
    assert other is not first
    np.testing.assert_array_equal(other, LinearSoftmaxFeaturePolicy(4, 2).log_probs(2 * theta, rows.copy()))
    changing = rows.copy()
    before = policy.log_probs(theta, changing)
    changing += 1.0
    assert not np.array_equal(policy.log_probs(theta, changing), before)
    assert "_rows_cache" not in pickle.loads(pickle.dumps(policy)).__dict__

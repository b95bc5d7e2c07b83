"""``truncation = bootstrap`` (partial-episode bootstrapping, Pardo et al. 2018): a path cut at the time limit
continues by β·V of the observation it was cut at. Each piece against an independent computation: GAE's recursion
written out, the sampler's final observations replayed in a plain environment, V's rows by their own forward pass,
and the first iteration's gradient by hand."""

import math

import gymnasium
import numpy as np
import pytest

pytest.importorskip("torch")

from covariant.batch import StepBatch  # noqa: E402
from covariant.cli import main  # noqa: E402
from covariant.estimators import EstimatorSettings, Reduction, final_values, gae_weights  # noqa: E402
from covariant.gym.features import IdentityFeatures  # noqa: E402
from covariant.objectives import make_objective  # noqa: E402
from covariant.policies.gaussian import LinearGaussianPolicy  # noqa: E402
from covariant.policies.softmax import LinearSoftmaxFeaturePolicy  # noqa: E402
from covariant.samplers.gym import VectorEnvSampler  # noqa: E402
from covariant.samplers.streams import StreamKey  # noqa: E402
from covariant.training import train  # noqa: E402
from covariant.value import NetworkValue  # noqa: E402

PENDULUM = dict(env="Pendulum-v1", policy="mlp:8,8", horizon=20, episodes=4, num_envs=2, seed=3, baseline="value",
                value_function="mlp:16", truncation="bootstrap", beta=0.9, gae_lambda=1.0, damping=0.1,
                step="backtracking:0.1")


@pytest.mark.parametrize("beta,lam", [(1.0, 1.0), (0.9, 0.95), (0.95, 0.0)])
def test_gae_with_final_values_against_the_explicit_recursion(beta, lam):
    """δ at a path's last step L − 1 is r + β V_L − V_{L−1} with V_L the given final value (0 past the end without
    one); at λ = 1 the advantages telescope to s_t + β^{L−t} V_L − V_t."""
    rng = np.random.default_rng(4)
    N, T = 5, 6
    lengths = np.array([6, 3, 6, 1, 4])
    mask = np.arange(T)[None, :] < lengths[:, None]
    r = rng.standard_normal((N, T)) * mask
    V = rng.standard_normal((N, T)) * mask
    V_end = rng.standard_normal(N)
    signal = np.zeros_like(r)
    for i in range(N):
        for t in range(lengths[i]):
            signal[i, t] = sum(beta ** (u - t) * r[i, u] for u in range(t, lengths[i]))
    A = gae_weights(signal, V, mask, beta, lam, V_end)
    for i in range(N):
        L = int(lengths[i])
        v = list(V[i, :L]) + [V_end[i]]
        deltas = [r[i, t] + beta * v[t + 1] - v[t] for t in range(L)]
        for t in range(L):
            assert A[i, t] == pytest.approx(sum((beta * lam) ** (u - t) * deltas[u] for u in range(t, L)), abs=1e-12)
        assert np.all(A[i, L:] == 0)
        if lam == 1.0:
            for t in range(L):
                assert A[i, t] == pytest.approx(signal[i, t] + beta ** (L - t) * V_end[i] - V[i, t], abs=1e-12)
    np.testing.assert_array_equal(gae_weights(signal, V, mask, beta, lam, np.zeros(N)),
                                  gae_weights(signal, V, mask, beta, lam))


def test_the_sampler_keeps_the_observation_each_episode_ended_at():
    """Replayed from the stream's numbers in a plain environment, each episode's final observation row is the one
    its last step returned: after a termination (CartPole) and after the horizon's cut (Pendulum)."""
    policy = LinearSoftmaxFeaturePolicy(4, 2)
    theta = np.array([0.3, -0.5, 1.0, 0.2, -0.3, 0.5, -1.0, -0.2])
    key, n, T = StreamKey(6, (3,)), 4, 500
    with VectorEnvSampler("CartPole-v1", IdentityFeatures(4), num_envs=2) as sampler:
        paths = sampler.sample(policy, theta, n, key)
    assert paths.terminated.any()
    u = np.random.Generator(key.bit_generator()).random(n * (1 + T)).reshape(n, 1 + T)
    env = gymnasium.make("CartPole-v1")
    for i in range(n):
        obs, _ = env.reset(seed=int(u[i, 0] * 2.0 ** 53))
        for t in range(int(paths.lengths[i])):
            obs, *_ = env.step(int(paths.actions[i, t]))
        np.testing.assert_array_equal(paths.final_observations[i], obs)
    env.close()

    gaussian = LinearGaussianPolicy(3, 1)
    key, n, T = StreamKey(2, (0,)), 3, 15
    with VectorEnvSampler("Pendulum-v1", IdentityFeatures(3), num_envs=2, horizon=T) as sampler:
        paths = sampler.sample(gaussian, np.array([0.1, -0.2, 0.0, 0.0]), n, key)
    assert not paths.terminated.any() and np.all(paths.lengths == T)
    u = np.random.Generator(key.bit_generator()).random(n * (1 + T)).reshape(n, 1 + T)
    env = gymnasium.make("Pendulum-v1", max_episode_steps=T)
    for i in range(n):
        obs, _ = env.reset(seed=int(u[i, 0] * 2.0 ** 53))
        for t in range(T):
            obs, *_ = env.step(np.clip(paths.actions[i, t], -2.0, 2.0))
        np.testing.assert_array_equal(paths.final_observations[i], obs)
    env.close()


def test_head_and_concatenate_carry_the_final_observations_and_a_wrong_shape_is_refused():
    rng = np.random.default_rng(1)

    def batch(N, T, k=2):
        return StepBatch(observations=rng.standard_normal((N, T, k)), actions=np.zeros((N, T), dtype=np.int64),
                         rewards=np.zeros((N, T)), lengths=np.full(N, T), terminated=np.zeros(N, dtype=bool),
                         final_observations=rng.standard_normal((N, k)))

    a, b = batch(3, 4), batch(2, 6)
    np.testing.assert_array_equal(a.head(2).final_observations, a.final_observations[:2])
    joined = StepBatch.concatenate([a, b])
    np.testing.assert_array_equal(joined.final_observations, np.vstack([a.final_observations, b.final_observations]))
    assert StepBatch.concatenate([a, StepBatch(b.observations, b.actions, b.rewards, b.lengths, b.terminated)]
                                 ).final_observations is None
    with pytest.raises(ValueError, match=r"final_observations: expected one feature row per path, shape \(3, k\)"):
        StepBatch(a.observations, a.actions, a.rewards, a.lengths, a.terminated, final_observations=np.zeros((3, 5)))


def test_a_value_without_time_input_and_its_rows():
    """``time_scale=None``: V(o) by the network at o alone (its own forward pass); ``predict_rows`` gives V at single
    rows, equal to ``predict`` on the same rows in a batch, with or without a time input."""
    import torch
    rng = np.random.default_rng(2)
    obs = rng.uniform(-1, 1, (3, 5, 4))
    mask = np.ones((3, 5), dtype=bool)
    stationary = NetworkValue(4, (8,), seed=1, time_scale=None)
    assert stationary.net.layers[0].in_features == 4
    with torch.no_grad():
        expected = stationary.mu + stationary.sigma * stationary.net(torch.from_numpy(obs[1, 2][None]))[0, 0].item()
    assert stationary.predict(obs, mask)[1, 2] == pytest.approx(expected, rel=1e-12)
    for value in (stationary, NetworkValue(4, (8,), seed=1, time_scale=20)):
        rows, steps = obs[:, 3], np.full(3, 3)
        np.testing.assert_allclose(value.predict_rows(rows, steps), value.predict(obs, mask)[:, 3], rtol=1e-12)
    with pytest.raises(ValueError, match=r"value-function: V's network takes \(M, 4\) feature rows"):
        stationary.predict_rows(obs[:, 0, :3], np.zeros(3))


def test_final_values_read_V_on_cut_paths_only():
    value = NetworkValue(2, (4,), seed=0, time_scale=None)
    rng = np.random.default_rng(0)
    final = rng.standard_normal((3, 2))
    batch = StepBatch(observations=np.zeros((3, 4, 2)), actions=np.zeros((3, 4, 1)), rewards=np.zeros((3, 4)),
                      lengths=np.array([4, 2, 4]), terminated=np.array([False, True, False]), final_observations=final)
    out = final_values(batch, value)
    assert out[1] == 0.0
    np.testing.assert_allclose(out[[0, 2]], value.predict_rows(final[[0, 2]], np.array([4, 4])), rtol=1e-12)
    no_rows = StepBatch(batch.observations, batch.actions, batch.rewards, batch.lengths, batch.terminated)
    with pytest.raises(ValueError, match="truncation: 'bootstrap' needs each path's final observation"):
        final_values(no_rows, value)


def test_the_first_gradient_weights_each_score_by_the_bootstrapped_advantage():
    """Iteration 0 by hand on Pendulum (every path cut at the horizon): V(o) before the fit, the β-reward-to-go by
    an explicit loop, A_t = s_t + β^{L−t} V(o_L) − V(o_t) (λ = 1), and g = (1/N) Σ_i Σ_t ∇log π(a_t|o_t) A_t."""
    beta = PENDULUM["beta"]
    parts = train(**PENDULUM, iterations=0).parts
    source, policy, theta = parts.source, parts.policy, parts.theta0
    value = source.reduction.value_function
    assert value.time_scale is None
    before = NetworkValue(3, (16,), seed=0, time_scale=None)
    before.load_state_arrays({k: v.copy() for k, v in value.state_arrays().items()})
    evidence = source.evidence(policy, theta, 0)
    batch = source.sampler.sample(policy, theta, source.episodes, StreamKey.for_iteration(PENDULUM["seed"], 0))
    assert not batch.terminated.any()
    mask, r, L = batch.mask, batch.rewards, int(batch.lengths[0])
    V, V_end = before.predict(batch.observations, mask), before.predict_rows(batch.final_observations, batch.lengths)
    A = np.zeros_like(r)
    for i in range(r.shape[0]):
        for t in range(L):
            s = sum(beta ** (u - t) * r[i, u] for u in range(t, L))
            A[i, t] = s + beta ** (L - t) * V_end[i] - V[i, t]
    scores = policy.score(theta, batch.observations, batch.actions)
    np.testing.assert_allclose(evidence.gradient, np.einsum("itn,it->n", scores, A) / r.shape[0], rtol=1e-9,
                               atol=1e-12)
    assert not math.isclose(np.abs(V_end).sum(), 0.0)


def test_bootstrapped_runs_are_reproducible_and_differ_from_ending():
    a, b = train(**PENDULUM, iterations=2), train(**PENDULUM, iterations=2)
    assert a.theta.tobytes() == b.theta.tobytes()
    ended = train(**{**PENDULUM, "truncation": "end"}, iterations=2)
    assert ended.theta.tobytes() != a.theta.tobytes()


def test_settings_that_cannot_bootstrap_are_refused():
    with pytest.raises(ValueError, match="truncation: 'bootstrap' continues a cut path by the learned V"):
        EstimatorSettings(baseline="mean", truncation="bootstrap")
    with pytest.raises(ValueError, match="truncation: unknown 'never'"):
        EstimatorSettings(baseline="value", truncation="never")
    with pytest.raises(ValueError, match="the discounted objective has its own ending"):
        Reduction(make_objective("discounted", 10, 0.9), EstimatorSettings(baseline="value", truncation="bootstrap"))


@pytest.mark.parametrize("extra,message", [
    (["--policy", "mlp:8", "--baseline", "mean"], "truncation: 'bootstrap' continues a cut path by the learned V"),
    (["--policy", "mlp:8", "--baseline", "value"], "truncation: 'bootstrap' reads a learned V at the final "
                                                   "observations; the linear V"),
    (["--baseline", "value", "--value-function", "mlp:8"], "compiled CartPole-v1 rollout does not keep; use "
                                                           "rollout 'gymnasium'"),
    (["--policy", "mlp:8", "--baseline", "value", "--value-function", "mlp:8", "--objective", "discounted",
      "--discount", "0.9"], "the discounted objective has its own ending"),
])
def test_cli_errors(tmp_path, capsys, extra, message):
    rc = main(["train", "--env", "CartPole-v1", "--truncation", "bootstrap", *extra, "--iterations", "1",
               "--episodes", "2", "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert rc == 2 and message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x").exists()


def test_cli_trains_with_bootstrap(tmp_path):
    rc = main(["train", "--env", "Pendulum-v1", "--policy", "mlp:8", "--baseline", "value", "--value-function",
               "mlp:8", "--truncation", "bootstrap", "--horizon", "20", "--iterations", "2", "--episodes", "2",
               "--out", str(tmp_path / "run")])
    assert rc == 0 and (tmp_path / "run" / "history.jsonl").exists()


def test_ray_workers_give_the_local_numbers_with_the_bootstrap():
    """The final observations travel with each worker's paths: two Ray workers give the local run to the bit."""
    ray = pytest.importorskip("ray")
    local = train(**PENDULUM, iterations=2)
    ray.init(num_cpus=2, include_dashboard=False, logging_level="WARNING")
    try:
        remote = train(**PENDULUM, iterations=2, backend="ray", workers=2)
    finally:
        ray.shutdown()
    assert remote.theta.tobytes() == local.theta.tobytes()
    assert [h["J"] for h in remote.history] == [h["J"] for h in local.history]

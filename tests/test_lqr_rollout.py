"""The compiled LQR rollout (covariant.samplers.lqr): bit-for-bit the batches of stepping the Gymnasium vector env
(rollout="gymnasium", the independent path), over problems, policies, copies, ranges and greedy play; the policies and
feature maps it does not compile fall back to the vector env; and a CLI run gives the same history either way."""

import json
import math

import numpy as np
import pytest

import covariant.samplers._lqr_kernel as kernel
import covariant.samplers.gym as gym_sampler
import covariant.samplers.lqr as lqr_sampler
from covariant.cli import main
from covariant.exact.lqr import LQRProblem, kakade_lqr, mushroom_lqr
from covariant.gym.features import IdentityFeatures, PolynomialFeatures
from covariant.policies.gaussian import LinearGaussianPolicy
from covariant.samplers.gym import VectorEnvSampler, make_env_sampler
from covariant.samplers.lqr import LQRSampler
from covariant.samplers.streams import StreamKey

ENV = "covariant/LQR-v0"
FIELDS = ("observations", "actions", "rewards", "lengths", "terminated")


def noisy_problem():
    """3 states, 2 actions: non-diagonal A, B (non-square), Q, R, noise and start covariances, a non-zero start."""
    rng = np.random.default_rng(16)
    L, M, S = (rng.standard_normal((3, 3)) for _ in range(3))
    Rr = rng.standard_normal((2, 2))
    return LQRProblem(A=0.5 * rng.standard_normal((3, 3)), B=rng.standard_normal((3, 2)), Q=L @ L.T / 3,
                      R=Rr @ Rr.T + 0.1 * np.eye(2), noise_cov=0.2 * M @ M.T, start_mean=[1.0, -2.0, 0.5],
                      start_cov=0.3 * S @ S.T, horizon=12, discount=0.95)


PROBLEMS = {"mushroom": mushroom_lqr, "kakade": kakade_lqr, "noisy": noisy_problem}


def assert_same(a, b):
    for name in FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape, name
        assert np.array_equal(x, y), name  # bit-for-bit (no NaN arises here)
    assert a.summary == b.summary


def pair(problem, features, num_envs, horizon=None):
    kwargs = {"problem": problem}
    compiled = make_env_sampler(ENV, features, num_envs, horizon, kwargs)
    stepped = make_env_sampler(ENV, features, num_envs, horizon, kwargs, rollout="gymnasium")
    assert type(compiled) is LQRSampler and type(stepped) is VectorEnvSampler
    return compiled, stepped


def random_theta(policy, seed):
    theta = 0.3 * np.random.default_rng(seed).standard_normal(policy.n_params)
    if policy.learn_std:
        theta[policy.n_mean_params:] = -0.7 + 0.2 * theta[policy.n_mean_params:]
    return theta


@pytest.mark.parametrize("name", sorted(PROBLEMS))
@pytest.mark.parametrize("learn_std, bias", [(True, False), (False, True), (False, False)])
def test_compiled_batches_are_those_of_the_vector_env(name, learn_std, bias):
    """Same key → the same StepBatch, to the bit, for 1, 3 and 20 copies, a range starting at path 2, greedy play,
    and a horizon shorter than the problem's."""
    problem = PROBLEMS[name]()
    features = IdentityFeatures(problem.state_dim, bias=bias)
    policy = LinearGaussianPolicy(features.n_features, problem.action_dim, mean_scale=0.7, learn_std=learn_std,
                                  fixed_log_std=-0.4)
    theta = random_theta(policy, 3)
    for num_envs, horizon in ((1, None), (3, 5), (20, None)):
        compiled, stepped = pair(problem, features, num_envs, horizon)
        key = StreamKey(7, (num_envs,))
        for first, n, greedy in ((0, 6, False), (2, 5, False), (1, 4, True)):
            batch = compiled.sample(policy, theta, n, key, first_path=first, greedy=greedy)
            assert_same(batch, stepped.sample(policy, theta, n, key, first_path=first, greedy=greedy))
            assert batch.rewards.shape == (n, horizon or problem.horizon)
        compiled.close()
        stepped.close()


def test_the_start_and_noise_follow_the_problem():
    """The first observation is x₀ and x₁ − A x₀ − B u₀ the noise: their sample moments over many episodes match the
    problem's start and noise distributions (4 standard errors), and the reward is −(xᵀQx + uᵀRu)."""
    problem = noisy_problem()
    policy = LinearGaussianPolicy(3, 2, learn_std=False)
    sampler = make_env_sampler(ENV, IdentityFeatures(3), 1, 2, {"problem": problem})
    batch = sampler.sample(policy, random_theta(policy, 1), 4000, StreamKey(1))
    x0, x1, u0 = batch.observations[:, 0], batch.observations[:, 1], batch.actions[:, 0]
    for draws, mean, cov in ((x0, problem.start_mean, problem.start_cov),
                             (x1 - x0 @ problem.A.T - u0 @ problem.B.T, np.zeros(3), problem.noise_cov)):
        se = np.sqrt(np.diagonal(cov) / draws.shape[0])
        assert np.all(np.abs(draws.mean(axis=0) - mean) < 4 * se)
        assert np.allclose(np.cov(draws.T), cov, atol=4 * np.sqrt(2 / draws.shape[0]) * np.diagonal(cov).max())
    cost = np.einsum("ij,jk,ik->i", x0, problem.Q, x0) + np.einsum("ij,jk,ik->i", u0, problem.R, u0)
    assert np.allclose(batch.rewards[:, 0], -cost, rtol=1e-12, atol=1e-12)


def test_generators_long_batches_and_read_in_pieces(monkeypatch):
    """A caller's Generator (seekable PCG64, and MT19937, which is preloaded) is read and advanced as by the vector
    env's sampler; a batch too long to read at once is read in pieces (both samplers), with the same result."""
    problem = noisy_problem()
    policy = LinearGaussianPolicy(3, 2)
    theta = random_theta(policy, 5)
    compiled, stepped = pair(problem, IdentityFeatures(3), 3)
    for bitgen in (np.random.PCG64, np.random.MT19937):
        g1, g2 = np.random.Generator(bitgen(11)), np.random.Generator(bitgen(11))
        assert_same(compiled.sample(policy, theta, 5, g1), stepped.sample(policy, theta, 5, g2))
        assert g1.random() == g2.random()
    L = 1 + problem.horizon * 2
    monkeypatch.setattr(lqr_sampler, "_READ_AT_ONCE", 2 * L)
    monkeypatch.setattr(gym_sampler, "_READ_AT_ONCE", 2 * L)
    assert_same(compiled.sample(policy, theta, 7, StreamKey(4), first_path=1),
                stepped.sample(policy, theta, 7, StreamKey(4), first_path=1))


class _ScaledGaussian(LinearGaussianPolicy):
    """A subclass (it could draw differently): not compiled."""


def test_other_policies_and_features_fall_back(monkeypatch):
    """Polynomial features, a LinearGaussianPolicy subclass and more than 16 state dimensions are not compiled: the
    kernel is not called and the batch is the vector env's."""
    def refuse(*args):
        raise AssertionError("the compiled loop ran")

    problem = kakade_lqr(horizon=4)
    big = LQRProblem(A=0.5 * np.eye(17), B=np.eye(17), Q=np.eye(17), R=np.eye(17), noise_cov=np.eye(17),
                     start_mean=np.zeros(17), start_cov=np.eye(17), horizon=3)
    cases = [(problem, PolynomialFeatures(1, 2), LinearGaussianPolicy(2, 1)),
             (problem, IdentityFeatures(1), _ScaledGaussian(1, 1)),
             (big, IdentityFeatures(17), LinearGaussianPolicy(17, 17, learn_std=False))]
    monkeypatch.setattr(kernel, "lqr_episodes", refuse)
    for prob, features, policy in cases:
        compiled, stepped = pair(prob, features, 2)
        assert not compiled.compiled_for(policy)
        theta = random_theta(policy, 2)
        assert_same(compiled.sample(policy, theta, 3, StreamKey(2)), stepped.sample(policy, theta, 3, StreamKey(2)))
    compiled, _ = pair(problem, IdentityFeatures(1), 2)
    assert compiled.compiled_for(LinearGaussianPolicy(1, 1))


def test_a_network_policy_falls_back():
    pytest.importorskip("torch")
    from covariant.policies.neural import make_mlp_policy
    policy, theta = make_mlp_policy(1, False, 1, (4,), seed=3)
    compiled, stepped = pair(kakade_lqr(horizon=6), IdentityFeatures(1), 2)
    assert not compiled.compiled_for(policy)
    assert_same(compiled.sample(policy, theta, 3, StreamKey(9)), stepped.sample(policy, theta, 3, StreamKey(9)))


def test_cli_history_is_the_same_with_either_rollout(tmp_path, capsys):
    """``covariant train --env covariant/LQR-v0`` with --rollout auto (compiled) and gymnasium: the same records
    (wall times aside) and θ, with evaluations (greedy) and a learned σ."""
    runs = {}
    for rollout in ("auto", "gymnasium"):
        out = tmp_path / rollout
        assert main(["train", "--env", ENV, "--iterations", "3", "--episodes", "6", "--num-envs", "4", "--bias",
                     "--init-log-std", "-0.5", "--step", "metric-length:0.2", "--seed", "5", "--eval-episodes", "3",
                     "--eval-greedy", "--rollout", rollout, "--out", str(out), "--json"]) == 0
        result = json.loads(capsys.readouterr().out)
        records = [{k: v for k, v in json.loads(line).items() if not k.startswith("wall_time") and
                    k != "eval_seconds"} for line in (out / "history.jsonl").read_text().splitlines()]
        runs[rollout] = (records, result["theta"])
    assert len(runs["auto"][0]) == 3 and "eval_return" in runs["auto"][0][-1]
    assert runs["auto"] == runs["gymnasium"]
    assert all(math.isfinite(r["J"]) for r in runs["auto"][0])

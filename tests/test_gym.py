"""Gymnasium support: feature maps, the linear softmax over features, the vector-env sampler, the step-indexed bridge
to the estimators (unbiased on action-dependent episode lengths) and the training loop."""

import math

import gymnasium
import numpy as np
import pytest
from gymnasium import spaces
from helpers import central_difference

import covariant  # noqa: F401
from covariant.algorithms.train import TrainConfig
from covariant.estimators import EstimatorSettings, estimate
from covariant.gym import (
    EnvTrainConfig,
    IdentityFeatures,
    LinearSoftmaxFeaturePolicy,
    PolynomialFeatures,
    RandomFourierFeatures,
    VectorEnvSampler,
    make_features,
    train_env,
)
from covariant.lqr import kakade_lqr, lqr_gradient, lqr_value
from covariant.objectives import Objective
from covariant.policies import LinearGaussianPolicy

# ----------------------------------------------------------------------------------------------- features


def test_identity_and_polynomial_features():
    x = np.array([[2.0, 3.0]])
    np.testing.assert_array_equal(IdentityFeatures(2, bias=True)(x), [[2.0, 3.0, 1.0]])
    poly = PolynomialFeatures(2, 2)
    # x1, x2, x1², x1x2, x2²
    np.testing.assert_array_equal(poly(x), [[2.0, 3.0, 4.0, 6.0, 9.0]])
    assert poly.n_features == 5 and PolynomialFeatures(3, 3, bias=True).n_features == 3 + 6 + 10 + 1


def test_fourier_features_approximate_the_gaussian_kernel():
    """Rahimi & Recht: φ(x)·φ(y) → exp(−‖x − y‖²/(2ℓ²)) as the count grows (20 000 features: ±0.03)."""
    f = RandomFourierFeatures(3, 20_000, np.random.default_rng(0), bandwidth=0.7)
    rng = np.random.default_rng(1)
    x, y = rng.standard_normal((2, 6, 3)) * 0.5
    approx = (f(x) * f(y)).sum(axis=1)
    exact = np.exp(-((x - y) ** 2).sum(axis=1) / (2 * 0.7 ** 2))
    np.testing.assert_allclose(approx, exact, atol=0.03)


@pytest.mark.parametrize("spec, match", [("cubic", "unknown kind"), ("polynomial", "polynomial:DEGREE"),
                                         ("polynomial:x", "degree 'x'"), ("fourier:10:-1", "bandwidth"),
                                         ("identity:3", "takes no arguments")])
def test_bad_feature_specs(spec, match):
    with pytest.raises(ValueError, match=match):
        make_features(spec, 3, np.random.default_rng(0))


# ------------------------------------------------------------------------------------ softmax over features

SOFTMAX = LinearSoftmaxFeaturePolicy(4, 3, scale=1.7)
THETA = 0.4 * np.random.default_rng(2).standard_normal(12)
XS = np.random.default_rng(3).standard_normal((5, 4))


def test_softmax_score_matches_finite_differences():
    for i in range(5):
        for a in range(3):
            fd = central_difference(lambda th: float(SOFTMAX.log_prob(th, XS[i], np.int64(a))), THETA)
            np.testing.assert_allclose(SOFTMAX.score(THETA, XS[i], np.int64(a)), fd, rtol=1e-6, atol=1e-8)


def test_softmax_fisher_is_the_expected_score_outer_product():
    """Σ_i w_i Σ_a π(a|x_i) s sᵀ by enumerating the actions."""
    w = np.array([0.5, 1.0, 0.0, 2.0, 0.3])
    expected = np.zeros((12, 12))
    for i in range(5):
        pi = SOFTMAX.probs(THETA, XS[i])
        for a in range(3):
            s = SOFTMAX.score(THETA, XS[i], np.int64(a))
            expected += w[i] * pi[a] * np.outer(s, s)
    np.testing.assert_allclose(SOFTMAX.fisher_metric(THETA, XS, w).to_dense(), expected, rtol=1e-10, atol=1e-14)


def test_softmax_path_sums_kl_and_sampling():
    rng = np.random.default_rng(4)
    x = rng.standard_normal((3, 7, 4))
    u = rng.integers(0, 3, (3, 7))
    w = rng.random((3, 7))
    np.testing.assert_allclose(SOFTMAX.path_score_sums(THETA, x, u, w),
                               np.einsum("it,itn->in", w, SOFTMAX.score(THETA, x, u)), rtol=1e-12, atol=1e-14)
    other = THETA + 0.3 * rng.standard_normal(12)
    p, q = SOFTMAX.probs(THETA, XS), SOFTMAX.probs(other, XS)
    np.testing.assert_allclose(SOFTMAX.kl(THETA, other, XS), (p * np.log(p / q)).sum(axis=1), rtol=1e-12)
    draws = SOFTMAX.sample(THETA, np.broadcast_to(XS[0], (100_000, 4)), rng)
    freq = np.bincount(draws, minlength=3) / draws.size
    np.testing.assert_allclose(freq, SOFTMAX.probs(THETA, XS[0]), atol=0.005)
    assert SOFTMAX.mode(THETA, XS[0]) == np.argmax(p[0])


# ---------------------------------------------------------------------------------------------- sampler


def test_sampler_returns_complete_episodes_and_is_reproducible():
    feats = IdentityFeatures(4)
    policy = LinearSoftmaxFeaturePolicy(4, 2)
    with VectorEnvSampler("CartPole-v1", feats, num_envs=3) as sampler:
        a = sampler.sample(policy, np.zeros(8), 7, np.random.default_rng(5))
        b = sampler.sample(policy, np.zeros(8), 7, np.random.default_rng(5))
    assert a.n_paths == 7 and a.horizon == a.lengths.max()
    np.testing.assert_array_equal(a.returns(), a.lengths)  # CartPole pays 1 per step
    assert a.terminated.all()  # a uniform policy drops the pole long before 500 steps
    for name in ("observations", "actions", "rewards", "lengths"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    np.testing.assert_array_equal(a.features, a.observations)
    assert np.all(a.rewards[~a.mask] == 0)


def test_sampled_paths_replay_in_a_plain_environment():
    """Each episode's recorded actions, replayed in a fresh CartPole with the same seed, give the same observations
    (the first episode of each copy starts from the reset seed drawn from the generator)."""
    feats = IdentityFeatures(4)
    policy = LinearSoftmaxFeaturePolicy(4, 2)
    rng = np.random.default_rng(6)
    seeds = np.random.default_rng(6).integers(0, 2**31 - 1, size=4)
    with VectorEnvSampler("CartPole-v1", feats, num_envs=4) as sampler:
        paths = sampler.sample(policy, np.zeros(8), 4, rng)
    for i in range(4):
        env = gymnasium.make("CartPole-v1")
        obs, _ = env.reset(seed=int(seeds[i]))
        for t in range(paths.lengths[i]):
            np.testing.assert_allclose(paths.observations[i, t], obs, rtol=1e-6)
            obs, _, term, _, _ = env.step(int(paths.actions[i, t]))
        assert term
        env.close()


def test_sampler_rejects_mismatched_policies_and_spaces():
    with VectorEnvSampler("CartPole-v1", IdentityFeatures(4), num_envs=2) as sampler:
        with pytest.raises(ValueError, match="Discrete action space"):
            sampler.sample(LinearGaussianPolicy(4, 1), np.zeros(5), 2, np.random.default_rng(0))
        with pytest.raises(ValueError, match="features"):
            sampler.sample(LinearSoftmaxFeaturePolicy(5, 2), np.zeros(10), 2, np.random.default_rng(0))
    with pytest.raises(ValueError, match="env: 'NoSuchEnv-v0' is not a registered"):
        VectorEnvSampler("NoSuchEnv-v0", IdentityFeatures(1))
    with pytest.raises(ValueError, match="observation space"):
        VectorEnvSampler("FrozenLake-v1", IdentityFeatures(1), num_envs=1)
    with pytest.raises(ValueError, match="features: built for 3-dimensional"):
        VectorEnvSampler("CartPole-v1", IdentityFeatures(3))


# --------------------------------------------------------------------- estimators on action-dependent lengths


class CoinEnv(gymnasium.Env):
    """Observation [1]; action 0 pays 1 and continues, action 1 pays 0 and ends the episode; at most 3 steps."""

    def __init__(self):
        self.observation_space = spaces.Box(-2.0, 2.0, shape=(1,), dtype=np.float64)
        self.action_space = spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.ones(1), {}

    def step(self, action):
        return np.ones(1), float(action == 0), bool(action == 1), False, {}


gymnasium.register("test/Coin-v0", entry_point=CoinEnv, max_episode_steps=3)


@pytest.mark.parametrize("baseline", ["none", "mean"])
def test_gpomdp_on_episodes_whose_length_depends_on_the_actions(baseline):
    """With p = π(0): J = p + p² + p³, ∂J/∂θ = (1 + 2p + 3p²) p(1 − p) (1, −1). GPOMDP with its per-time
    baseline through the step-indexed bridge is unbiased (4 s.e., 40 000 episodes)."""
    policy = LinearSoftmaxFeaturePolicy(1, 2)
    theta = np.array([0.3, -0.2])
    p = policy.probs(theta, np.ones(1))[0]
    exact = (1 + 2 * p + 3 * p ** 2) * p * (1 - p) * np.array([1.0, -1.0])
    with VectorEnvSampler("test/Coin-v0", IdentityFeatures(1), num_envs=64) as sampler:
        paths = sampler.sample(policy, theta, 40_000, np.random.default_rng(7))
    est = estimate(paths.bind(policy), theta, paths.path_batch(), Objective.finite(3),
                   EstimatorSettings(estimator="gpomdp", baseline=baseline))
    assert est.gradient.value == pytest.approx(p + p ** 2 + p ** 3, abs=4 * est.gradient.value_stderr)
    assert np.all(np.abs(est.gradient.gradient - exact) < 4 * est.gradient.stderr)
    # the per-step metric Σ_t E[F(x_t)] = E[L] F with E[L] = 1 + p + p²
    F = policy.fisher_metric(theta, np.ones((1, 1)), np.ones(1)).to_dense()
    np.testing.assert_allclose(est.metric.to_dense(), (1 + p + p ** 2) * F, rtol=0.02)


def test_lqr_paths_give_the_exact_gradient_on_average():
    """GPOMDP over covariant/LQR-v0 paths against the closed-form ∇J of Kakade's problem (4 s.e.)."""
    policy = LinearGaussianPolicy(1, 1)
    theta = np.array([-0.5, -0.4])
    with VectorEnvSampler("covariant/LQR-v0", IdentityFeatures(1), num_envs=500) as sampler:
        paths = sampler.sample(policy, theta, 20_000, np.random.default_rng(8))
    est = estimate(paths.bind(policy), theta, paths.path_batch(), Objective.finite(20), EstimatorSettings())
    exact = lqr_gradient(kakade_lqr(), policy, theta)
    assert abs(est.gradient.value - lqr_value(kakade_lqr(), policy, theta)) < 4 * est.gradient.value_stderr
    assert np.all(np.abs(est.gradient.gradient - exact) < 4 * est.gradient.stderr)


def test_enac_on_lqr_episodes_converges_to_the_exact_natural_gradient():
    """eNAC's regression over covariant/LQR-v0 episodes (finite horizon T = 20): its population solution is
    G_T⁺∇J_T exactly, here from the Lyapunov recursions; the relative error falls with N (seed fixed)."""
    from covariant.critics import enac_fit
    from covariant.lqr import analyze_lqr

    policy = LinearGaussianPolicy(1, 1)
    theta = np.array([-0.5, -0.4])
    exact = analyze_lqr(kakade_lqr(), policy, theta).natural_gradient
    errors = []
    with VectorEnvSampler("covariant/LQR-v0", IdentityFeatures(1), num_envs=500) as sampler:
        for n_paths in (500, 20_000):
            paths = sampler.sample(policy, theta, n_paths, np.random.default_rng(9))
            fit = enac_fit(paths.bind(policy), theta, paths.path_batch(), Objective.finite(20))
            errors.append(np.linalg.norm(fit.natural - exact) / np.linalg.norm(exact))
    assert errors[1] < 0.05 and errors[1] < errors[0] / 2


# ------------------------------------------------------------------------------------------------ training


def cartpole_config(method="natural", **overrides):
    settings = dict(env="CartPole-v1", method=method, iterations=12, episodes=10, step_rule="metric-length",
                    step_size=4.0, seed=3, num_envs=5)
    settings.update(overrides)
    return EnvTrainConfig.from_dict(settings)


def test_short_cartpole_run_improves_and_is_deterministic():
    a = train_env(cartpole_config())
    b = train_env(cartpole_config())
    first = np.mean([h["J"] for h in a.history[:2]])
    last = np.mean([h["J"] for h in a.history[-2:]])
    assert last > first + 30, (first, last)
    assert all(h["accepted"] for h in a.history)
    strip = lambda h: {k: v for k, v in h.items() if k != "wall_time"}
    assert [strip(h) for h in a.history] == [strip(h) for h in b.history]
    np.testing.assert_array_equal(a.theta, b.theta)


def test_evaluation_and_target_stop():
    cfg = cartpole_config(iterations=40, eval_episodes=5, eval_every=2, target_return=60.0)
    res = train_env(cfg)
    assert res.solved_at is not None and res.solved_at == len(res.history) - 1
    assert res.evaluations[-1]["mean_return"] >= 60.0
    assert [e["iteration"] for e in res.evaluations] == list(range(1, len(res.history), 2))


def test_lqr_training_tracks_the_exact_value_and_improves():
    learning = TrainConfig(method="natural", objective="finite", horizon=20, iterations=30, episodes=40,
                           step_rule="metric-length", step_size=0.1, seed=0)
    cfg = EnvTrainConfig(env="covariant/LQR-v0", learning=learning, num_envs=40, init_log_std=-0.8)
    res = train_env(cfg, theta0=np.array([-0.8, -0.8]))
    assert res.history[0]["exact_J"] == pytest.approx(lqr_value(kakade_lqr(), res.policy, [-0.8, -0.8]))
    assert res.final_exact_J > res.history[0]["exact_J"] + 1.0
    assert res.policy.n_params == 2


def test_config_defaults_and_errors():
    cfg = EnvTrainConfig.from_dict({"env": "CartPole-v1"})
    assert cfg.learning.objective == "finite" and cfg.learning.horizon == 500
    assert EnvTrainConfig.from_dict(cfg.to_dict()).to_dict() == cfg.to_dict()
    with pytest.raises(ValueError, match="config: unknown setting 'colour'"):
        EnvTrainConfig.from_dict({"env": "CartPole-v1", "colour": 1})
    with pytest.raises(ValueError, match="objective: environments are episodic"):
        EnvTrainConfig.from_dict({"env": "CartPole-v1", "objective": "average"})
    with pytest.raises(ValueError, match="target_return: needs evaluations"):
        EnvTrainConfig.from_dict({"env": "CartPole-v1", "target_return": 475})
    with pytest.raises(ValueError, match="num_envs"):
        EnvTrainConfig.from_dict({"env": "CartPole-v1", "num_envs": 0})


def test_fourier_features_on_a_box_action_env():
    """Pendulum-v1 (Box actions, clipped at ±2) with random Fourier features: the loop runs and records finite
    quantities; the sampled actions (unclipped) are what the scores see."""
    cfg = EnvTrainConfig.from_dict(dict(env="Pendulum-v1", features="fourier:16:1.0", iterations=2, episodes=3,
                                        horizon=30, step_rule="metric-length", step_size=0.1, seed=1, num_envs=3,
                                        init_log_std=0.5))
    res = train_env(cfg)
    assert res.policy.n_params == 16 + 1 and len(res.history) == 2
    assert all(math.isfinite(h["J"]) for h in res.history)


@pytest.mark.parametrize("estimator, baseline, metric", [("reinforce", "optimal", "algorithm1"),
                                                         ("gpomdp", "optimal", "per-step"),
                                                         ("gpomdp", "none", "algorithm1")])
def test_every_estimator_and_metric_runs_on_environment_paths(estimator, baseline, metric):
    res = train_env(cartpole_config(iterations=2, estimator=estimator, baseline=baseline, metric=metric))
    assert all(h["accepted"] and math.isfinite(h["natural_sq"]) for h in res.history)


def test_bound_samplers_draw_exactly_what_sample_and_mode_draw():
    """The per-batch bound samplers (θ checked once, tables built once) give the very same numbers."""
    x = np.random.default_rng(20).standard_normal((7, 3))
    for policy, theta in ((LinearGaussianPolicy(3, 2), np.random.default_rng(21).standard_normal(8)),
                          (LinearSoftmaxFeaturePolicy(3, 4), np.random.default_rng(22).standard_normal(12))):
        draw = policy.bind_sampler(theta)
        a, b = np.random.default_rng(5), np.random.default_rng(5)
        for _ in range(3):
            assert policy.sample(theta, x, a).tobytes() == draw(x, b).tobytes()
        assert policy.mode(theta, x).tobytes() == policy.bind_sampler(theta, greedy=True)(x, a).tobytes()

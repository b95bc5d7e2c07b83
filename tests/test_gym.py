"""Gymnasium support: feature maps, the linear softmax over features, the vector-env sampler (per-episode keyed
streams: the same episodes for any number of copies and any split), the estimators on its episodes (unbiased on
action-dependent episode lengths) and training through ``covariant.training.train(env=…)``."""

import math
import sys

import gymnasium
import numpy as np
import pytest
from gymnasium import spaces
from helpers import central_difference

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

import covariant  # noqa: F401
from covariant.batch import StepBatch
from covariant.config import infer_problem, to_toml
from covariant.critics import enac_fit
from covariant.estimators import EstimatorSettings, Reduction, estimate
from covariant.gym import (IdentityFeatures, PolynomialFeatures, RandomFourierFeatures, StandardisedFeatures,
                           make_features)
from covariant.lqr import LQRProblem, analyze_lqr, kakade_lqr, lqr_gradient, lqr_value
from covariant.objectives import FiniteHorizon, Objective
from covariant.policies import LinearGaussianPolicy, LinearSoftmaxFeaturePolicy
from covariant.problems import PILOT_STEPS, build_run
from covariant.samplers.cartpole import CartPoleSampler
from covariant.samplers.gym import VectorEnvSampler, observation_moments
from covariant.samplers.streams import OBSERVATION_PILOT, StreamKey
from covariant.training import settings_from, train

# ----------------------------------------------------------------------------------------------- features


def test_identity_and_polynomial_features():
    x = np.array([[2.0, 3.0]])
    np.testing.assert_array_equal(IdentityFeatures(2, bias=True)(x), [[2.0, 3.0, 1.0]])
    poly = PolynomialFeatures(2, 2)
    # x1, x2, x1², x1x2, x2²
    np.testing.assert_array_equal(poly(x), [[2.0, 3.0, 4.0, 6.0, 9.0]])
    assert poly.n_features == 5 and PolynomialFeatures(3, 3, bias=True).n_features == 3 + 6 + 10 + 1


def test_standardised_features_centre_and_scale_each_entry():
    x = np.array([[2.0, 3.0], [0.0, -1.0]])
    f = make_features("identity:std", 2, np.random.default_rng(0), bias=True, centres=[1.0, -1.0], scales=[0.5, 4.0])
    assert isinstance(f, StandardisedFeatures) and f.n_features == 3
    np.testing.assert_array_equal(f(x), [[2.0, 1.0, 1.0], [-2.0, 0.0, 1.0]])
    for centres, scales, match in (([0.0], [1.0, 1.0], "centres: expected 2"), ([0.0, np.nan], [1.0, 1.0], "centres"),
                                   ([0.0, 0.0], [1.0, 0.0], "scales: expected 2 finite numbers > 0")):
        with pytest.raises(ValueError, match=match):
            StandardisedFeatures(2, centres, scales)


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
                                         ("identity:3", "expected identity or identity:std"),
                                         ("identity:std", "needs the observation moments")])
def test_bad_feature_specs(spec, match):
    with pytest.raises(ValueError, match=match):
        make_features(spec, 3, np.random.default_rng(0))


def test_fourier_bandwidths_per_entry_and_in_units_of_the_observation_scales():
    """ℓ = one number, one per entry, or (``:std``) those times the entries' scales: the kernel of the features is
    then exp(−Σ_j (x_j − y_j)²/(2ℓ_j²)) (20 000 features: ±0.03), the same as features of x/ℓ at bandwidth 1."""
    scales = np.array([0.5, 2.0, 8.0])
    f = make_features("fourier:20000:1,0.5,2:std", 3, np.random.default_rng(0), scales=scales)
    np.testing.assert_allclose(f.bandwidth, [0.5, 1.0, 16.0])
    rng = np.random.default_rng(1)
    x, y = rng.standard_normal((2, 6, 3)) * np.array([0.3, 1.0, 8.0])
    exact = np.exp(-(((x - y) / f.bandwidth) ** 2).sum(axis=1) / 2)
    np.testing.assert_allclose((f(x) * f(y)).sum(axis=1), exact, atol=0.03)
    g = make_features("fourier:20000", 3, np.random.default_rng(0))
    np.testing.assert_allclose(f(x), g(x / f.bandwidth), atol=1e-12)  # the same draws of Ω and b
    np.testing.assert_array_equal(make_features("fourier:8:2:std", 3, np.random.default_rng(0),
                                                scales=scales).bandwidth, 2 * scales)


@pytest.mark.parametrize("spec, scales, match", [("fourier:8:1,2", None, "2 bandwidths for observations of 3"),
                                                 ("fourier:8:1:std", None, "needs the observation scales"),
                                                 ("fourier:8:1:max", None, r"fourier:COUNT\[:BANDWIDTH\[:std\]\]"),
                                                 ("fourier:8:1:std", [1.0, 0.0, 1.0], "scales: expected 3"),
                                                 ("fourier:8:1,x,1", None, "bandwidth 'x'")])
def test_bad_fourier_bandwidths(spec, scales, match):
    with pytest.raises(ValueError, match=match):
        make_features(spec, 3, np.random.default_rng(0), scales=scales)


def pilot_observations(env_id: str, n_steps: int, key: StreamKey) -> np.ndarray:
    """The random-action pilot's observations rebuilt step by step with a plain ``gymnasium.make`` and the seeds
    drawn from ``key`` in the pilot's order (action-space seed, then one per reset)."""
    rng = np.random.Generator(key.bit_generator())
    env = gymnasium.make(env_id)
    env.action_space.seed(int(rng.integers(2**32)))
    obs, _ = env.reset(seed=int(rng.integers(2**32)))
    seen = [obs]
    while len(seen) < n_steps:
        obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            obs, _ = env.reset(seed=int(rng.integers(2**32)))
        seen.append(obs)
    return np.array(seen, dtype=np.float64)


def test_observation_scales_are_the_spread_of_random_action_pilot_episodes():
    """The scales are the per-entry standard deviations of the pilot's observations, rebuilt here step by step with a
    plain ``gymnasium.make`` and the same seeds; a training run's ``:std`` features use the scales of its seed."""
    key = StreamKey(5, (OBSERVATION_PILOT,))
    scales = observation_moments("CartPole-v1", None, 500, key)[1]
    np.testing.assert_allclose(scales, np.std(pilot_observations("CartPole-v1", 500, key), axis=0), rtol=1e-12)
    res = train(env="CartPole-v1", features="fourier:16:0.5:std", bias=True, iterations=1, episodes=2, seed=5)
    expected = 0.5 * observation_moments("CartPole-v1", None, PILOT_STEPS, StreamKey(5, (OBSERVATION_PILOT,)))[1]
    np.testing.assert_array_equal(res.parts.extra["features"].bandwidth, expected)
    assert res.history[0]["total_steps"] == res.history[0]["steps"]  # the pilot is not training data


def test_observation_moments_and_the_standardised_features_of_a_run():
    """The moments are the mean and standard deviation of the same pilot episodes (rebuilt here with a plain
    ``gymnasium.make``); ``identity:std`` standardises by its seed's moments, and CartPole's compiled rollout, which
    computes raw features itself, leaves it to Gymnasium stepping: the episodes of the uniform policy (θ = 0) are
    those of the raw features, their rows (x − m)/s."""
    key = StreamKey(5, (OBSERVATION_PILOT,))
    mean, std = observation_moments("CartPole-v1", None, 500, key)
    x = pilot_observations("CartPole-v1", 500, key)
    np.testing.assert_allclose(mean, x.mean(axis=0), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(std, x.std(axis=0), rtol=1e-12)
    res = train(env="CartPole-v1", features="identity:std", bias=True, iterations=1, episodes=2, seed=5)
    f = res.parts.extra["features"]
    expected = observation_moments("CartPole-v1", None, PILOT_STEPS, StreamKey(5, (OBSERVATION_PILOT,)))
    assert isinstance(f, StandardisedFeatures)
    np.testing.assert_array_equal(f.centres, expected[0])
    np.testing.assert_array_equal(f.scales, expected[1])
    policy, batch_key = LinearSoftmaxFeaturePolicy(5, 2), StreamKey(3, (1,))
    with CartPoleSampler("CartPole-v1", IdentityFeatures(4, bias=True), 2) as raw, \
            CartPoleSampler("CartPole-v1", f, 2) as standardised:
        assert raw.compiled_for(policy) and not standardised.compiled_for(policy)
        a = raw.sample(policy, np.zeros(10), 4, batch_key)
        b = standardised.sample(policy, np.zeros(10), 4, batch_key)
    np.testing.assert_array_equal(a.lengths, b.lengths)
    np.testing.assert_allclose(b.observations[b.mask], f(a.observations[a.mask][:, :4]), rtol=1e-12, atol=1e-12)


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
    """Σ_i w_i Σ_a π(a|x_i) s sᵀ by enumerating the actions; the per-path rows add up to the same metric."""
    w = np.array([0.5, 1.0, 0.0, 2.0, 0.3])
    expected = np.zeros((12, 12))
    for i in range(5):
        pi = SOFTMAX.probs(THETA, XS[i])
        for a in range(3):
            s = SOFTMAX.score(THETA, XS[i], np.int64(a))
            expected += w[i] * pi[a] * np.outer(s, s)
    np.testing.assert_allclose(SOFTMAX.fisher_metric(THETA, XS, w).to_dense(), expected, rtol=1e-10, atol=1e-14)
    # the same states split into paths (N, T) = (2, 5) with the weights spread over them
    x = np.stack([XS, XS[::-1]])
    wp = np.stack([0.4 * w, 0.6 * w[::-1]])
    rows = SOFTMAX.fisher_rows(THETA, x, wp)
    assert rows.shape[0] == 2
    np.testing.assert_allclose(SOFTMAX.fisher_from_rows(THETA, rows.sum(axis=0)).to_dense(), expected,
                               rtol=1e-10, atol=1e-14)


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
    # inverse CDF of one uniform per row: a = #{b : u ≥ π(0) + … + π(b)}
    uni = rng.random((5, 1))
    cdf = np.cumsum(p, axis=1)
    np.testing.assert_array_equal(SOFTMAX.actions_from_uniforms(THETA, XS, uni), (uni >= cdf).sum(axis=1))


def test_bound_samplers_draw_exactly_what_sample_and_mode_draw():
    """The per-batch bound samplers (θ checked once, tables built once) give the very same numbers from the same
    uniforms (one per action dimension, or one per draw for a softmax)."""
    x = np.random.default_rng(20).standard_normal((7, 3))
    for policy, theta in ((LinearGaussianPolicy(3, 2), np.random.default_rng(21).standard_normal(8)),
                          (LinearSoftmaxFeaturePolicy(3, 4), np.random.default_rng(22).standard_normal(12))):
        draw = policy.bind_sampler(theta)
        a, b = np.random.default_rng(5), np.random.default_rng(5)
        for _ in range(3):
            u = b.random((7, policy.uniforms_per_step))
            assert policy.sample(theta, x, a).tobytes() == draw(x, u).tobytes()
            assert draw(x, u).tobytes() == policy.actions_from_uniforms(theta, x, u).tobytes()
        greedy = policy.bind_sampler(theta, greedy=True)
        assert policy.mode(theta, x).tobytes() == greedy(x, a.random((7, policy.uniforms_per_step))).tobytes()


# ---------------------------------------------------------------------------------------------- sampler

FIELDS = ("observations", "actions", "rewards", "lengths", "terminated")


def assert_same_episodes(a, b):
    """Bit-for-bit equal batches (every field, the padding included)."""
    for name in FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.shape == y.shape and x.dtype == y.dtype, name
        assert x.tobytes() == y.tobytes(), name


def rows(batch, lo, hi):
    """Episodes lo … hi − 1 of a batch, trimmed to their own longest episode (as a batch of them would be)."""
    width = max(1, int(batch.lengths[lo:hi].max()))
    return StepBatch(observations=batch.observations[lo:hi, :width], actions=batch.actions[lo:hi, :width],
                     rewards=batch.rewards[lo:hi, :width], lengths=batch.lengths[lo:hi],
                     terminated=batch.terminated[lo:hi])


def test_sampler_returns_complete_episodes_and_is_reproducible():
    feats = IdentityFeatures(4, bias=True)
    policy = LinearSoftmaxFeaturePolicy(5, 2)
    with VectorEnvSampler("CartPole-v1", feats, num_envs=3) as sampler:
        a = sampler.sample(policy, np.zeros(10), 7, np.random.default_rng(5))
        b = sampler.sample(policy, np.zeros(10), 7, np.random.default_rng(5))
        key = StreamKey(5, (1,))
        c = sampler.sample(policy, np.zeros(10), 7, key)
        d = sampler.sample(policy, np.zeros(10), 7, key)
        rng = np.random.default_rng(5)
        sampler.sample(policy, np.zeros(10), 7, rng)
        e = sampler.sample(policy, np.zeros(10), 7, rng)  # the generator moved on: other episodes
    assert a.n_paths == 7 and a.horizon == a.lengths.max()
    np.testing.assert_array_equal(a.returns(), a.lengths)  # CartPole pays 1 per step
    assert a.terminated.all()  # a uniform policy drops the pole long before 500 steps
    assert a.summary == {"truncated_episodes": 0}
    assert_same_episodes(a, b)
    assert_same_episodes(c, d)
    assert not np.array_equal(a.lengths, e.lengths)
    # the observations are the feature rows φ(x) = [x, 1] on the valid steps, zero padding elsewhere
    np.testing.assert_array_equal(a.observations[..., -1], a.mask.astype(float))
    assert np.all(a.rewards[~a.mask] == 0) and np.all(a.observations[~a.mask] == 0)
    assert a.actions.dtype == np.int64 and set(np.unique(a.actions[a.mask])) <= {0, 1}


def test_sampled_paths_replay_in_a_plain_environment():
    """Episode i reads the uniforms [i·L, (i+1)·L), L = 1 + T, of the keyed stream: the first seeds its reset
    (seed = ⌊u·2⁵³⌋), the next one per step draws the action by inverse CDF. Replayed from those numbers alone in
    a fresh CartPole, every episode gives the same observations, actions, rewards and ending."""
    feats = IdentityFeatures(4)
    policy = LinearSoftmaxFeaturePolicy(4, 2)
    theta = np.array([0.3, -0.5, 1.0, 0.2, -0.3, 0.5, -1.0, -0.2])
    key = StreamKey(6, (3,))
    n, T = 5, 500
    with VectorEnvSampler("CartPole-v1", feats, num_envs=2) as sampler:
        paths = sampler.sample(policy, theta, n, key)
    L = 1 + T
    u = np.random.Generator(np.random.PCG64(np.random.SeedSequence(6, spawn_key=(3,)))).random(n * L).reshape(n, L)
    env = gymnasium.make("CartPole-v1")
    for i in range(n):
        obs, _ = env.reset(seed=int(u[i, 0] * 2.0 ** 53))
        t, done = 0, False
        while not done:
            np.testing.assert_array_equal(paths.observations[i, t], obs)
            p0 = 1.0 / (1.0 + math.exp(obs @ (theta[4:] - theta[:4])))  # π(0|x) of the two-action softmax
            action = 0 if u[i, 1 + t] < p0 else 1
            assert paths.actions[i, t] == action
            obs, r, term, trunc, _ = env.step(action)
            assert paths.rewards[i, t] == r
            t += 1
            done = term or trunc
        assert paths.lengths[i] == t and paths.terminated[i] == term
    env.close()


@pytest.fixture(scope="module")
def lqr2d():
    """A 2-D state, 2-D action LQR with an 8-step horizon for the native vector env (Box actions, m = 2)."""
    rng = np.random.default_rng(30)
    A = 0.5 * rng.standard_normal((2, 2))
    return LQRProblem(A=A, B=np.eye(2), Q=np.eye(2), R=0.1 * np.eye(2), noise_cov=0.3 * np.eye(2),
                      start_mean=[1.0, -1.0], start_cov=0.5 * np.eye(2), horizon=8)


def _case(name, lqr2d):
    if name == "cartpole":
        return ("CartPole-v1", IdentityFeatures(4), None, LinearSoftmaxFeaturePolicy(4, 2),
                np.array([0.1, -0.3, 0.8, 0.2, -0.1, 0.3, -0.8, -0.2]))
    policy = LinearGaussianPolicy(2, 2)
    return ("covariant/LQR-v0", IdentityFeatures(2), {"problem": lqr2d}, policy,
            np.array([-0.3, 0.1, 0.0, -0.4, -0.5, 0.2]))


@pytest.mark.parametrize("case", ["cartpole", "lqr"])
def test_episodes_do_not_depend_on_the_copies_or_the_split(case, lqr2d):
    """Per-episode streams: bit-for-bit the same batch for 1, 3 and 8 copies, sampled whole or as two ranges
    (first_path) joined again, and episode i the same in a batch of 5 as in a batch of 9 (same key)."""
    env_id, feats, kwargs, policy, theta = _case(case, lqr2d)
    key = StreamKey(11, (4,))
    batches = {}
    for E in (1, 3, 8):
        with VectorEnvSampler(env_id, feats, num_envs=E, env_kwargs=kwargs) as sampler:
            batches[E] = sampler.sample(policy, theta, 9, key)
            if E == 3:
                parts = [sampler.sample(policy, theta, 4, key), sampler.sample(policy, theta, 5, key, first_path=4)]
                five = sampler.sample(policy, theta, 5, key)
                with pytest.raises(ValueError, match="first_path: sampling part of a batch needs a StreamKey"):
                    sampler.sample(policy, theta, 2, np.random.default_rng(0), first_path=1)
    whole = batches[1]
    assert whole.n_paths == 9 and whole.n_steps > 9
    if case == "cartpole":
        assert len(set(whole.lengths.tolist())) > 3  # episodes of different lengths, ended at different times
    else:
        np.testing.assert_array_equal(whole.lengths, 8)
        assert not whole.terminated.any() and whole.actions.shape == (9, 8, 2)
    assert_same_episodes(batches[3], whole)
    assert_same_episodes(batches[8], whole)
    assert_same_episodes(StepBatch.concatenate(parts), whole)
    assert_same_episodes(five, rows(whole, 0, 5))
    assert_same_episodes(parts[1], rows(whole, 4, 9))
    # the episodes are not copies of one another
    assert len({whole.observations[i, 0].tobytes() for i in range(9)}) == 9


def test_box_actions_are_clipped_for_the_env_but_kept_as_sampled():
    """Pendulum-v1 clips torques at ±2: the paths keep the sampled actions (whose scores the estimators need) and
    the environment saw the clipped ones (a replay with np.clip gives the recorded rewards)."""
    policy = LinearGaussianPolicy(3, 1)
    theta = np.array([0.0, 0.0, 0.0, math.log(3.0)])  # σ = 3: many draws beyond the bounds
    key = StreamKey(2, (0,))
    with VectorEnvSampler("Pendulum-v1", IdentityFeatures(3), num_envs=2, horizon=15) as sampler:
        paths = sampler.sample(policy, theta, 3, key)
    assert np.abs(paths.actions).max() > 2.5
    np.testing.assert_array_equal(paths.lengths, 15)
    assert not paths.terminated.any() and paths.summary["truncated_episodes"] == 0  # truncated at the horizon
    L = 1 + 15
    u = np.random.Generator(key.bit_generator()).random(3 * L).reshape(3, L)
    env = gymnasium.make("Pendulum-v1", max_episode_steps=15)
    for i in range(3):
        obs, _ = env.reset(seed=int(u[i, 0] * 2.0 ** 53))
        for t in range(15):
            np.testing.assert_allclose(paths.observations[i, t], obs, rtol=0, atol=0)
            obs, r, _, _, _ = env.step(np.clip(paths.actions[i, t], -2.0, 2.0))
            assert paths.rewards[i, t] == pytest.approx(r, rel=1e-12)
    env.close()


class StrictEnv(gymnasium.Env):
    """An unbounded Box action (nothing clips it) that refuses non-finite actions; at most 4 steps."""

    def __init__(self):
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(1,), dtype=np.float64)
        self.action_space = spaces.Box(-np.inf, np.inf, shape=(1,), dtype=np.float64)
        self.steps = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self.np_random.standard_normal(1), {}

    def step(self, action):
        self.steps += 1
        if not np.all(np.isfinite(action)):
            raise ValueError(f"non-finite action {action}")
        return self.np_random.standard_normal(1), -float(action[0] ** 2), False, False, {}


gymnasium.register("test/Strict-v0", entry_point=StrictEnv, max_episode_steps=4)


def test_copies_without_an_episode_get_finite_actions():
    """Fewer episodes than copies: the idle copies draw finite actions (not Φ⁻¹(0) = −∞; a native vector env steps
    them), and a SyncVectorEnv's idle copies are not stepped at all: the environments take exactly the batch's
    steps."""
    policy = LinearGaussianPolicy(1, 1)
    with VectorEnvSampler("test/Strict-v0", IdentityFeatures(1), num_envs=5) as sampler:
        taken = lambda: sum(env.unwrapped.steps for env in sampler.envs.envs)  # noqa: E731
        paths = sampler.sample(policy, np.array([0.5, 0.0]), 2, StreamKey(0, (0,)))
        assert taken() == paths.lengths.sum() == 8
        more = sampler.sample(policy, np.array([0.5, 0.0]), 7, StreamKey(0, (0,)))  # copies idle at the end
        assert taken() == 8 + more.lengths.sum() == 36
    np.testing.assert_array_equal(paths.lengths, 4)
    assert np.all(np.isfinite(paths.actions)) and np.all(np.isfinite(paths.rewards))
    assert_same_episodes(paths, rows(more, 0, 2))


def test_sampler_rejects_mismatched_policies_and_spaces():
    with VectorEnvSampler("CartPole-v1", IdentityFeatures(4), num_envs=2) as sampler:
        with pytest.raises(ValueError, match="Discrete action space"):
            sampler.sample(LinearGaussianPolicy(4, 1), np.zeros(5), 2, np.random.default_rng(0))
        with pytest.raises(ValueError, match="features"):
            sampler.sample(LinearSoftmaxFeaturePolicy(5, 2), np.zeros(10), 2, np.random.default_rng(0))
        with pytest.raises(ValueError, match="policy: has 3 action"):
            sampler.sample(LinearSoftmaxFeaturePolicy(4, 3), np.zeros(12), 2, np.random.default_rng(0))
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
    baseline over the padded episodes is unbiased (4 s.e., 40 000 episodes)."""
    policy = LinearSoftmaxFeaturePolicy(1, 2)
    theta = np.array([0.3, -0.2])
    p = policy.probs(theta, np.ones(1))[0]
    exact = (1 + 2 * p + 3 * p ** 2) * p * (1 - p) * np.array([1.0, -1.0])
    with VectorEnvSampler("test/Coin-v0", IdentityFeatures(1), num_envs=64) as sampler:
        paths = sampler.sample(policy, theta, 40_000, StreamKey(7, (0,)))
    # lengths 1, 2, 3 with probabilities 1 − p, p(1 − p), p²; an episode ends by itself (action 1) unless it
    # plays action 0 three times and is cut by the time limit
    assert set(paths.lengths.tolist()) == {1, 2, 3}
    cut = (paths.lengths == 3) & (paths.actions[:, 2] == 0)
    np.testing.assert_array_equal(paths.terminated, ~cut)
    assert abs(cut.mean() - p ** 3) < 4 * math.sqrt(p ** 3 * (1 - p ** 3) / cut.size)
    est = estimate(policy, theta, paths, Reduction(Objective.finite(3),
                                                   EstimatorSettings(estimator="gpomdp", baseline=baseline)))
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
        paths = sampler.sample(policy, theta, 20_000, StreamKey(8, (0,)))
    est = estimate(policy, theta, paths, Reduction(Objective.finite(20), EstimatorSettings()))
    exact = lqr_gradient(kakade_lqr(), policy, theta)
    assert abs(est.gradient.value - lqr_value(kakade_lqr(), policy, theta)) < 4 * est.gradient.value_stderr
    assert np.all(np.abs(est.gradient.gradient - exact) < 4 * est.gradient.stderr)


def test_enac_on_lqr_episodes_converges_to_the_exact_natural_gradient():
    """eNAC's regression over covariant/LQR-v0 episodes (finite horizon T = 20): its population solution is
    G_T⁺∇J_T exactly, here from the Lyapunov recursions; the relative error falls with N (seed fixed)."""
    policy = LinearGaussianPolicy(1, 1)
    theta = np.array([-0.5, -0.4])
    exact = analyze_lqr(kakade_lqr(), policy, theta).natural_gradient
    errors = []
    with VectorEnvSampler("covariant/LQR-v0", IdentityFeatures(1), num_envs=500) as sampler:
        for n_paths in (500, 20_000):
            paths = sampler.sample(policy, theta, n_paths, StreamKey(9, (n_paths,)))
            fit = enac_fit(policy, theta, paths, Objective.finite(20))
            errors.append(np.linalg.norm(fit.natural - exact) / np.linalg.norm(exact))
    assert errors[1] < 0.05 and errors[1] < errors[0] / 2


# ------------------------------------------------------------------------------------------------ training


def cartpole_options(method="natural", **overrides):
    options = dict(env="CartPole-v1", method=method, iterations=12, episodes=10, step="metric-length:4.0",
                   seed=3, num_envs=5)
    options.update(overrides)
    return options


def strip(record):
    return {k: v for k, v in record.items() if not k.startswith("wall_time") and k != "eval_seconds"}


def test_short_cartpole_run_improves_and_is_deterministic():
    a = train(**cartpole_options())
    b = train(**cartpole_options(num_envs=2))  # the copies do not change the episodes
    first = np.mean([h["J"] for h in a.history[:2]])
    last = np.mean([h["J"] for h in a.history[-2:]])
    assert last > first + 30, (first, last)
    assert all(h["accepted"] for h in a.history)
    assert [strip(h) for h in a.history] == [strip(h) for h in b.history]
    np.testing.assert_array_equal(a.theta, b.theta)


def test_evaluation_and_target_stop():
    res = train(**cartpole_options(iterations=40, eval_episodes=5, eval_every=2, target_return=60.0))
    assert res.stopped_early and res.solved_at is not None and res.solved_at == len(res.history) - 1
    assert len(res.history) < 40
    assert res.evaluations[-1]["mean_return"] >= 60.0
    assert all(e["mean_return"] < 60.0 for e in res.evaluations[:-1])
    assert [e["iteration"] for e in res.evaluations] == list(range(1, len(res.history), 2))
    for e in res.evaluations:  # recorded with the iteration they follow
        assert res.history[e["iteration"]]["eval_return"] == e["mean_return"] and e["episodes"] == 5


def test_lqr_training_tracks_the_exact_value_and_improves():
    res = train(env="covariant/LQR-v0", method="natural", objective="finite", horizon=20, iterations=30,
                episodes=40, step="metric-length:0.1", seed=0, num_envs=40, init_log_std=-0.8, theta=[-0.8, -0.8])
    policy = res.parts.policy
    assert policy.n_params == 2
    assert res.history[0]["exact_J"] == pytest.approx(lqr_value(kakade_lqr(), policy, [-0.8, -0.8]))
    assert res.final_exact_J == pytest.approx(lqr_value(kakade_lqr(), policy, res.theta))
    assert res.final_exact_J > res.history[0]["exact_J"] + 1.0


def test_infer_problem():
    """The one rule settings_from and a checkpoint's manifest share: the problem given, else env, else model."""
    assert infer_problem({"env": "CartPole-v1"}) == "env"
    assert infer_problem({"model": "two-state"}) == infer_problem({"env": None, "model": "x"}) == "model"
    assert infer_problem({"problem": "tetris", "env": "CartPole-v1"}) == "tetris"
    assert infer_problem({"problem": None, "env": "CartPole-v1"}) == "env"


def test_config_defaults_and_errors():
    settings = settings_from({"env": "CartPole-v1"})
    assert settings["objective"] == "finite" and settings["problem"] == "env"
    parts = build_run(settings)
    try:  # the horizon defaults to the environment's time limit
        assert parts.objective == FiniteHorizon(500) and parts.source.sampler.horizon == 500
    finally:
        parts.close()
    # the saved TOML is accepted back as the same settings
    assert settings_from({}, tomllib.loads(to_toml(settings))) == settings
    with pytest.raises(ValueError, match="flags: unknown setting 'colour'"):
        settings_from({"env": "CartPole-v1", "colour": 1})
    with pytest.raises(ValueError, match="num-envs: must be >= 1"):
        settings_from({"env": "CartPole-v1", "num_envs": 0})
    for options, match in (({"objective": "average"}, "objective: environments are episodic"),
                           ({"target_return": 475}, "target-return: needs evaluations"),
                           ({"objective": "discounted", "discount": 0.9, "termination": "geometric"},
                            "termination: environments end episodes themselves"),
                           ({"method": "nac"}, "method: environments have no finite observations")):
        with pytest.raises(ValueError, match=match):
            train(env="CartPole-v1", iterations=1, episodes=2, **options)


def test_fourier_features_on_a_box_action_env():
    """Pendulum-v1 (Box actions, clipped at ±2) with random Fourier features: the loop runs and records finite
    quantities (the sampled actions, unclipped, are what the scores see: see the clipping test above)."""
    res = train(env="Pendulum-v1", features="fourier:16:1.0", iterations=2, episodes=3, horizon=30,
                step="metric-length:0.1", seed=1, num_envs=3, init_log_std=0.5)
    assert res.parts.policy.n_params == 16 + 1 and len(res.history) == 2
    assert all(math.isfinite(h["J"]) and h["steps"] == 90 for h in res.history)


@pytest.mark.parametrize("estimator, baseline, metric", [("reinforce", "optimal", "algorithm1"),
                                                         ("gpomdp", "optimal", "per-step"),
                                                         ("gpomdp", "none", "algorithm1")])
def test_every_estimator_and_metric_runs_on_environment_paths(estimator, baseline, metric):
    res = train(**cartpole_options(iterations=2, estimator=estimator, baseline=baseline, metric=metric))
    assert all(h["accepted"] and math.isfinite(h["natural_sq"]) for h in res.history)

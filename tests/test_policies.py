import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from covariant.metric import BlockDiagonalMetric
from covariant.policies import (
    LinearReparameterizedPolicy,
    LinearSoftmaxPolicy,
    Policy,
    ReparameterizedPolicy,
    ScaledPolicy,
    TabularSoftmaxPolicy,
)
from helpers import central_difference

RNG = np.random.default_rng(7)
FEATURES = RNG.standard_normal((3, 4, 5))


def tanh_policy():
    inner = TabularSoftmaxPolicy(3, 2, scale=1.0)
    return ReparameterizedPolicy(inner, 6, forward=lambda e: 2.0 * np.tanh(e) + 0.1 * e,
                                 jacobian=lambda e: np.diag(2.0 * (1.0 - np.tanh(e) ** 2) + 0.1))


POLICIES = {
    "tabular": lambda: TabularSoftmaxPolicy(3, 4, scale=1.0),
    "tabular-scaled": lambda: TabularSoftmaxPolicy(3, 4, scale=2.7),
    "linear": lambda: LinearSoftmaxPolicy(FEATURES),
    "linear-reparam": lambda: LinearReparameterizedPolicy(
        TabularSoftmaxPolicy(3, 2), np.random.default_rng(3).standard_normal((6, 4)), np.arange(6) * 0.1),
    "scaled": lambda: ScaledPolicy(LinearSoftmaxPolicy(FEATURES), 0.6),
    "nonlinear": tanh_policy,
}


@pytest.fixture(params=sorted(POLICIES))
def policy(request):
    return POLICIES[request.param]()


def random_theta(policy, seed=0, scale=1.0):
    return scale * np.random.default_rng(seed).standard_normal(policy.n_params)


def test_protocol(policy):
    assert isinstance(policy, Policy)


def test_probs_are_distributions(policy):
    pi = policy.probs(random_theta(policy))
    assert pi.shape == (policy.n_observations, policy.n_actions)
    np.testing.assert_allclose(pi.sum(axis=1), 1.0, atol=1e-14)
    np.testing.assert_allclose(np.exp(policy.log_probs(random_theta(policy))), pi, atol=1e-15)


def test_score_matches_finite_differences(policy):
    theta = random_theta(policy, 1)
    for o in range(policy.n_observations):
        for a in range(policy.n_actions):
            fd = central_difference(lambda th: policy.log_probs(th)[o, a], theta)
            np.testing.assert_allclose(policy.score(theta, np.array(o), np.array(a)), fd, atol=1e-8)


def test_score_batches_keep_shape(policy):
    theta = random_theta(policy, 2)
    obs = np.array([[0, 1], [2, 0]])
    acts = np.array([[1, 0], [0, 1]])
    batch = policy.score(theta, obs, acts)
    assert batch.shape == (2, 2, policy.n_params)
    np.testing.assert_allclose(batch[1, 0], policy.score(theta, np.array(2), np.array(0)))


def test_fisher_closed_form_matches_expected_outer_product(policy):
    theta = random_theta(policy, 3)
    pi = policy.probs(theta)
    for o in range(policy.n_observations):
        scores = policy.score(theta, np.full(policy.n_actions, o), np.arange(policy.n_actions))
        expected = (pi[o][:, None] * scores).T @ scores
        np.testing.assert_allclose(policy.fisher(theta, o), expected, atol=1e-12)


def test_fisher_metric_and_weighted_score_sum(policy):
    theta = random_theta(policy, 4)
    w = np.random.default_rng(5).random(policy.n_observations)
    expected = sum(w[o] * policy.fisher(theta, o) for o in range(policy.n_observations))
    np.testing.assert_allclose(policy.fisher_metric(theta, w).to_dense(), expected, atol=1e-12)
    W = np.random.default_rng(6).standard_normal((policy.n_observations, policy.n_actions))
    obs, acts = np.meshgrid(np.arange(policy.n_observations), np.arange(policy.n_actions), indexing="ij")
    explicit = np.einsum("oa,oan->n", W, policy.score(theta, obs, acts))
    np.testing.assert_allclose(policy.weighted_score_sum(theta, W), explicit, atol=1e-12)


def test_tabular_metric_is_block_diagonal():
    p = TabularSoftmaxPolicy(5, 3, scale=1.5)
    m = p.fisher_metric(np.zeros(15), np.ones(5))
    assert isinstance(m, BlockDiagonalMetric) and m.n_blocks == 5 and m.block_size == 3
    assert isinstance(ScaledPolicy(p, 2.0).fisher_metric(np.zeros(15), np.ones(5)), BlockDiagonalMetric)


def test_tabular_equals_linear_with_one_hot_features():
    lam = 1.7
    tab = TabularSoftmaxPolicy(3, 4, scale=lam)
    phi = lam * np.eye(12).reshape(3, 4, 12)
    lin = LinearSoftmaxPolicy(phi)
    theta = random_theta(tab, 8)
    np.testing.assert_allclose(tab.probs(theta), lin.probs(theta), atol=1e-15)
    w = np.arange(1, 4) / 6
    np.testing.assert_allclose(tab.fisher_metric(theta, w).to_dense(), lin.fisher_metric(theta, w).to_dense(),
                               atol=1e-14)


def test_scale_is_a_reparameterization():
    # λ inside the tabular policy and ScaledPolicy around a λ = 1 policy are the same family.
    lam = 0.37
    direct = TabularSoftmaxPolicy(2, 3, scale=lam)
    wrapped = ScaledPolicy(TabularSoftmaxPolicy(2, 3), lam)
    theta = random_theta(direct, 9)
    np.testing.assert_allclose(direct.probs(theta), wrapped.probs(theta), atol=1e-15)
    np.testing.assert_allclose(direct.fisher(theta, 1), wrapped.fisher(theta, 1), atol=1e-15)


@pytest.mark.parametrize("magnitude", [1e3, 1e5])
def test_large_parameters_are_safe(policy, magnitude):
    theta = random_theta(policy, 10, scale=magnitude)
    with np.errstate(over="raise", invalid="raise", divide="raise", under="ignore"):
        pi = policy.probs(theta)
        logp = policy.log_probs(theta)
        score = policy.score(theta, np.zeros(2, dtype=int), np.array([0, 1]))
        F = policy.fisher(theta, 0)
    for arr in (pi, score, F):
        assert np.all(np.isfinite(arr))
    assert np.all(np.isfinite(logp) | (logp == -np.inf)) and not np.any(np.isnan(logp))
    np.testing.assert_allclose(pi.sum(axis=1), 1.0)


def test_fisher_block_keeps_relative_accuracy_when_nearly_deterministic():
    p = TabularSoftmaxPolicy(1, 2)
    theta = np.array([20.0, -20.0])  # π(1) = e^-40 / (1 + e^-40)
    eps = np.exp(-40.0) / (1 + np.exp(-40.0))
    F = p.fisher(theta, 0)
    np.testing.assert_allclose(F, eps * (1 - eps) * np.array([[1, -1], [-1, 1]]), rtol=1e-12)


def test_sampling_frequencies(policy):
    theta = random_theta(policy, 11)
    rng = np.random.default_rng(12)
    n = 40_000
    obs = np.repeat(np.arange(policy.n_observations), n)
    acts = policy.sample(theta, obs, rng).reshape(policy.n_observations, n)
    pi = policy.probs(theta)
    for o in range(policy.n_observations):
        freq = np.bincount(acts[o], minlength=policy.n_actions) / n
        se = np.sqrt(pi[o] * (1 - pi[o]) / n)
        assert np.all(np.abs(freq - pi[o]) <= 5 * se + 1e-12)


def test_sampling_is_reproducible(policy):
    theta = random_theta(policy, 13)
    obs = np.arange(policy.n_observations).repeat(10)
    a1 = policy.sample(theta, obs, np.random.default_rng(5))
    a2 = policy.sample(theta, obs, np.random.default_rng(5))
    np.testing.assert_array_equal(a1, a2)


def test_bad_inputs():
    p = TabularSoftmaxPolicy(2, 2)
    with pytest.raises(ValueError, match="theta: expected 4"):
        p.probs(np.zeros(3))
    with pytest.raises(ValueError, match="theta: contains non-finite"):
        p.probs(np.array([0, np.nan, 0, 0]))
    with pytest.raises(ValueError, match="obs: expected integers"):
        p.score(np.zeros(4), np.array([2]), np.array([0]))
    with pytest.raises(ValueError, match="actions: expected integers"):
        p.score(np.zeros(4), np.array([0]), np.array([-1]))
    with pytest.raises(ValueError, match="obs: expected an integer"):
        p.fisher(np.zeros(4), 5)
    with pytest.raises(ValueError, match="scale"):
        TabularSoftmaxPolicy(2, 2, scale=0.0)
    with pytest.raises(ValueError, match="obs_weights"):
        p.fisher_metric(np.zeros(4), np.array([1.0, -1.0]))
    with pytest.raises(ValueError, match="features"):
        LinearSoftmaxPolicy(np.zeros((2, 2)))
    with pytest.raises(ValueError, match="matrix"):
        LinearReparameterizedPolicy(p, np.zeros((3, 3)))


@settings(max_examples=30, deadline=None)
@given(st.lists(st.floats(-50, 50), min_size=4, max_size=4), st.floats(0.1, 5.0))
def test_fisher_is_psd_with_constant_null_direction(theta, lam):
    p = TabularSoftmaxPolicy(2, 2, scale=lam)
    F = p.fisher_metric(np.array(theta), np.array([0.3, 0.7])).to_dense()
    assert np.linalg.eigvalsh(F).min() >= -1e-15
    np.testing.assert_allclose(F @ np.array([1.0, 1.0, 0.0, 0.0]), 0.0, atol=1e-15)


def test_path_score_sums_match_per_step_scores(policy):
    theta = random_theta(policy, 14)
    rng = np.random.default_rng(15)
    obs = rng.integers(policy.n_observations, size=(5, 7))
    acts = rng.integers(policy.n_actions, size=(5, 7))
    w = rng.standard_normal((5, 7))
    explicit = np.einsum("it,itn->in", w, policy.score(theta, obs, acts))
    np.testing.assert_allclose(policy.path_score_sums(theta, obs, acts, w), explicit, atol=1e-12)
    with pytest.raises(ValueError, match="weights: expected shape"):
        policy.path_score_sums(theta, obs, acts, w[:, :3])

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
    np.testing.assert_allclose(policy.observation_metric(theta, w).to_dense(), expected, atol=1e-12)
    W = np.random.default_rng(6).standard_normal((policy.n_observations, policy.n_actions))
    obs, acts = np.meshgrid(np.arange(policy.n_observations), np.arange(policy.n_actions), indexing="ij")
    explicit = np.einsum("oa,oan->n", W, policy.score(theta, obs, acts))
    np.testing.assert_allclose(policy.weighted_score_sum(theta, W), explicit, atol=1e-12)


def test_tabular_metric_is_block_diagonal():
    p = TabularSoftmaxPolicy(5, 3, scale=1.5)
    m = p.observation_metric(np.zeros(15), np.ones(5))
    assert isinstance(m, BlockDiagonalMetric) and m.n_blocks == 5 and m.block_size == 3
    assert isinstance(ScaledPolicy(p, 2.0).observation_metric(np.zeros(15), np.ones(5)), BlockDiagonalMetric)
    # the flat-batch form keeps the blocks too
    assert isinstance(p.fisher_metric(np.zeros(15), np.array([0, 4, 4]), np.ones(3)), BlockDiagonalMetric)


def test_tabular_equals_linear_with_one_hot_features():
    lam = 1.7
    tab = TabularSoftmaxPolicy(3, 4, scale=lam)
    phi = lam * np.eye(12).reshape(3, 4, 12)
    lin = LinearSoftmaxPolicy(phi)
    theta = random_theta(tab, 8)
    np.testing.assert_allclose(tab.probs(theta), lin.probs(theta), atol=1e-15)
    w = np.arange(1, 4) / 6
    np.testing.assert_allclose(tab.observation_metric(theta, w).to_dense(),
                               lin.observation_metric(theta, w).to_dense(), atol=1e-14)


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
        p.observation_metric(np.zeros(4), np.array([1.0, -1.0]))
    with pytest.raises(ValueError, match="weights: expected 2 weights"):
        p.fisher_metric(np.zeros(4), np.array([0, 1]), np.ones(3))
    with pytest.raises(ValueError, match="features"):
        LinearSoftmaxPolicy(np.zeros((2, 2)))
    with pytest.raises(ValueError, match="matrix"):
        LinearReparameterizedPolicy(p, np.zeros((3, 3)))


@settings(max_examples=30, deadline=None)
@given(st.lists(st.floats(-50, 50), min_size=4, max_size=4), st.floats(0.1, 5.0))
def test_fisher_is_psd_with_constant_null_direction(theta, lam):
    p = TabularSoftmaxPolicy(2, 2, scale=lam)
    F = p.observation_metric(np.array(theta), np.array([0.3, 0.7])).to_dense()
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


# --- the per-step parts of the protocol (fisher over a flat batch, per-path rows, KL, sampling) --------------------

def random_steps(policy, seed, shape=(6, 5)):
    rng = np.random.default_rng(seed)
    obs = rng.integers(policy.n_observations, size=shape)
    acts = rng.integers(policy.n_actions, size=shape)
    w = rng.random(shape)
    return obs, acts, w


def test_fisher_metric_over_a_flat_batch_is_the_weighted_sum_of_fishers(policy):
    theta = random_theta(policy, 16)
    obs, _, w = random_steps(policy, 17, shape=(23,))
    expected = sum(w[i] * policy.fisher(theta, int(obs[i])) for i in range(obs.size))
    np.testing.assert_allclose(policy.fisher_metric(theta, obs, w).to_dense(), expected, atol=1e-12)


def test_fisher_rows_sum_to_the_fisher_metric_of_the_same_steps(policy):
    """Per-path rows (what a worker returns) turned back into a metric: the whole batch, and each path alone."""
    theta = random_theta(policy, 18)
    obs, _, w = random_steps(policy, 19)
    rows = policy.fisher_rows(theta, obs, w)
    assert rows.shape[0] == obs.shape[0]
    whole = policy.fisher_metric(theta, obs.reshape(-1), w.reshape(-1)).to_dense()
    np.testing.assert_allclose(policy.fisher_from_rows(theta, rows.sum(axis=0)).to_dense(), whole, atol=1e-12)
    for i in (0, 3):
        direct = sum(w[i, t] * policy.fisher(theta, int(obs[i, t])) for t in range(obs.shape[1]))
        np.testing.assert_allclose(policy.fisher_from_rows(theta, rows[i]).to_dense(), direct, atol=1e-12)
    with pytest.raises(ValueError, match="weights: expected shape"):
        policy.fisher_rows(theta, obs, w[:, :2])


def direct_kl(logp, logq):
    """KL(p ‖ q) per row of two (…, A) log-probability tables, written out."""
    return np.array([sum(np.exp(lp[a]) * (lp[a] - lq[a]) for a in range(lp.size)) for lp, lq in zip(logp, logq)])


def test_kl_per_observation_is_the_categorical_kl(policy):
    theta = random_theta(policy, 20)
    other = theta + 0.7 * random_theta(policy, 21)
    table = direct_kl(policy.log_probs(theta), policy.log_probs(other))
    np.testing.assert_allclose(policy.kl_table(theta, other), table, rtol=1e-12, atol=1e-15)
    obs = np.array([[2, 0, 1], [1, 1, 0]])
    np.testing.assert_allclose(policy.kl(theta, other, obs), table[obs], rtol=1e-12, atol=1e-15)
    assert np.all(policy.kl(theta, theta, obs) == 0.0)


def test_kl_is_half_the_fisher_quadratic_to_second_order(policy):
    """§3: KL(π_θ ‖ π_θ+hΔ)(o) = ½h²ΔᵀF(o)Δ + O(h³): the ratio tends to 1 linearly in h."""
    theta = random_theta(policy, 22)
    delta = random_theta(policy, 23)
    for o in range(policy.n_observations):
        quad = 0.5 * delta @ policy.fisher(theta, o) @ delta
        errors = [abs(policy.kl(theta, theta + h * delta, np.array(o)) / (h * h * quad) - 1.0) for h in (1e-2, 1e-3)]
        assert errors[1] < 1e-2 and errors[1] < errors[0] / 5, errors


def test_log_prob_reads_the_table(policy):
    theta = random_theta(policy, 24)
    obs, acts, _ = random_steps(policy, 25)
    np.testing.assert_array_equal(policy.log_prob(theta, obs, acts), policy.log_probs(theta)[obs, acts])


def test_actions_from_uniforms_is_the_inverse_cdf(policy):
    """a = the smallest action whose cumulative probability exceeds u (written out with a loop)."""
    theta = random_theta(policy, 26)
    rng = np.random.default_rng(27)
    obs = rng.integers(policy.n_observations, size=(40, 3))
    u = rng.random(obs.shape + (policy.uniforms_per_step,))
    pi = policy.probs(theta)
    expected = np.empty(obs.shape, dtype=int)
    for idx in np.ndindex(obs.shape):
        cdf = np.cumsum(pi[obs[idx]])
        expected[idx] = next(a for a in range(policy.n_actions) if u[idx][0] < cdf[a] or a == policy.n_actions - 1)
    np.testing.assert_array_equal(policy.actions_from_uniforms(theta, obs, u), expected)
    # the bound sampler draws the same actions; greedy draws the mode, the most likely action
    np.testing.assert_array_equal(policy.bind_sampler(theta)(obs, u), expected)
    np.testing.assert_array_equal(policy.bind_sampler(theta, greedy=True)(obs, u), pi[obs].argmax(axis=-1))
    np.testing.assert_array_equal(policy.mode(theta, obs), pi[obs].argmax(axis=-1))
    # sample() reads its uniforms from the generator in this layout
    np.testing.assert_array_equal(policy.sample(theta, obs, np.random.default_rng(5)),
                                  policy.actions_from_uniforms(theta, obs, np.random.default_rng(5).random(u.shape)))


# --- policies over feature rows ----------------------------------------------------------------------------------

def feature_policies():
    from covariant.policies import LinearGaussianPolicy, LinearSoftmaxFeaturePolicy

    return {
        "softmax-features": LinearSoftmaxFeaturePolicy(3, 4, scale=1.3),
        "gaussian": LinearGaussianPolicy(3, 2, mean_scale=0.7, log_std_scale=1.4),
        "gaussian-fixed-std": LinearGaussianPolicy(3, 2, learn_std=False, fixed_log_std=[0.2, -0.3]),
    }


@pytest.mark.parametrize("name", sorted(feature_policies()))
def test_feature_policy_fisher_rows_equal_fisher_metric(name):
    policy = feature_policies()[name]
    rng = np.random.default_rng(28)
    theta = 0.5 * rng.standard_normal(policy.n_params)
    x = rng.standard_normal((5, 4, 3))
    w = rng.random((5, 4))
    rows = policy.fisher_rows(theta, x, w)
    whole = policy.fisher_metric(theta, x.reshape(-1, 3), w.reshape(-1)).to_dense()
    np.testing.assert_allclose(policy.fisher_from_rows(theta, rows.sum(axis=0)).to_dense(), whole, atol=1e-12)
    # and the metric is Σ w E_a[score scoreᵀ], by quadrature over the actions (softmax: exactly, all actions)
    if name == "softmax-features":
        expected = np.zeros((policy.n_params, policy.n_params))
        for xi, wi in zip(x.reshape(-1, 3), w.reshape(-1)):
            pi = policy.probs(theta, xi)
            for a in range(policy.n_actions):
                s = policy.score(theta, xi, np.array(a))
                expected += wi * pi[a] * np.outer(s, s)
        np.testing.assert_allclose(whole, expected, atol=1e-12)


def test_feature_softmax_kl_and_inverse_cdf():
    from covariant.policies import LinearSoftmaxFeaturePolicy

    policy = LinearSoftmaxFeaturePolicy(3, 4, scale=1.3)
    rng = np.random.default_rng(29)
    theta, other = rng.standard_normal(policy.n_params), rng.standard_normal(policy.n_params)
    x = rng.standard_normal((7, 3))
    np.testing.assert_allclose(policy.kl(theta, other, x),
                               direct_kl(policy.log_probs(theta, x), policy.log_probs(other, x)), rtol=1e-12)
    u = rng.random((7, 1))
    cdf = np.cumsum(policy.probs(theta, x), axis=1)
    expected = [min(int(np.sum(cdf[i] <= u[i, 0])), 3) for i in range(7)]
    np.testing.assert_array_equal(policy.actions_from_uniforms(theta, x, u), expected)


def test_a_large_linear_gaussian_policys_metric_is_held_as_its_kronecker_blocks():
    """From STRUCTURED_METRIC_MIN_PARAMS parameters on, the per-step metric is a KroneckerBlockMetric whose dense form
    is the policy's own fisher_from_moments and whose solve is the dense one's; below, a DenseMetric."""
    from covariant.metric import DenseMetric, KroneckerBlockMetric
    from covariant.policies.gaussian import STRUCTURED_METRIC_MIN_PARAMS, LinearGaussianPolicy

    rng = np.random.default_rng(3)
    k, m = 130, 4
    policy = LinearGaussianPolicy(k, m, mean_scale=0.7, log_std_scale=1.3)
    assert policy.n_params >= STRUCTURED_METRIC_MIN_PARAMS
    theta = rng.standard_normal(policy.n_params) * 0.1
    x, w = rng.standard_normal((60, k)), rng.uniform(0.0, 1.0, 60)  # 60 rows: C of rank 60 < k
    metric = policy.fisher_metric(theta, x, w)
    assert isinstance(metric, KroneckerBlockMetric)
    dense = policy.fisher_from_moments(theta, (x * w[:, None]).T @ x, float(w.sum()))
    np.testing.assert_allclose(metric.to_dense(), dense, rtol=1e-14, atol=1e-14)
    g = rng.standard_normal(policy.n_params)
    for damping in (0.0, 0.05):
        np.testing.assert_allclose(metric.solve(g, damping=damping), DenseMetric(dense).solve(g, damping=damping),
                                   rtol=1e-9, atol=1e-10)
    rows = policy.fisher_rows(theta, x[None], w[None])
    np.testing.assert_allclose(policy.fisher_from_rows(theta, rows.sum(axis=0)).to_dense(), dense, rtol=1e-13,
                               atol=1e-13)
    small = LinearGaussianPolicy(5, 2)
    assert isinstance(small.fisher_metric(np.zeros(small.n_params), x[:, :5], w), DenseMetric)

"""LinearGaussianPolicy: density, score, Fisher, KL and the scale reparameterization, each against an independent
computation (scipy's density, finite differences, Monte-Carlo averages with fixed seeds)."""

import numpy as np
import pytest
import scipy.stats
from helpers import central_difference

from covariant.policies import LinearGaussianPolicy

RNG = np.random.default_rng(11)
X = RNG.standard_normal((5, 3))


def policies():
    return {
        "unit": LinearGaussianPolicy(3, 2),
        "scaled": LinearGaussianPolicy(3, 2, mean_scale=0.1, log_std_scale=10.0),
        "fixed-std": LinearGaussianPolicy(3, 2, learn_std=False, fixed_log_std=[-0.3, 0.4]),
    }


@pytest.fixture(params=sorted(policies()))
def policy(request):
    return policies()[request.param]


def theta_for(policy, seed=0):
    theta = 0.5 * np.random.default_rng(seed).standard_normal(policy.n_params)
    if policy.learn_std:
        theta[policy.n_mean_params:] = np.array([-0.2, 0.3]) / policy.log_std_scale
    return theta


def test_log_prob_matches_scipy(policy):
    theta = theta_for(policy)
    u = RNG.standard_normal((5, 2))
    mu = X @ policy.gain(theta).T
    cov = np.diag(policy.std(theta) ** 2)
    expected = [scipy.stats.multivariate_normal(mu[i], cov).logpdf(u[i]) for i in range(5)]
    np.testing.assert_allclose(policy.log_prob(theta, X, u), expected, rtol=1e-12)


def test_score_matches_finite_differences(policy):
    theta = theta_for(policy, 1)
    u = RNG.standard_normal((5, 2))
    scores = policy.score(theta, X, u)
    for i in range(5):
        fd = central_difference(lambda th: float(policy.log_prob(th, X[i], u[i])), theta)
        np.testing.assert_allclose(scores[i], fd, rtol=1e-6, atol=1e-7)


def test_path_score_sums_equal_weighted_scores(policy):
    theta = theta_for(policy, 2)
    x = RNG.standard_normal((4, 6, 3))
    u = RNG.standard_normal((4, 6, 2))
    w = RNG.random((4, 6))
    expected = np.einsum("it,itn->in", w, policy.score(theta, x, u))
    np.testing.assert_allclose(policy.path_score_sums(theta, x, u, w), expected, rtol=1e-12, atol=1e-12)


def test_fisher_is_the_score_covariance_monte_carlo(policy):
    """F(x) = E_u[s sᵀ] and E_u[s] = 0, from 400 000 draws (relative tolerance 2 % of the largest entry)."""
    theta = theta_for(policy, 3)
    rng = np.random.default_rng(5)
    x = X[0]
    u = policy.sample(theta, np.broadcast_to(x, (400_000, 3)), rng)
    s = policy.score(theta, np.broadcast_to(x, (400_000, 3)), u)
    F = policy.fisher(theta, x)
    top = np.abs(F).max()
    np.testing.assert_allclose(s.mean(axis=0), 0.0, atol=0.01 * np.sqrt(top))
    np.testing.assert_allclose(s.T @ s / s.shape[0], F, atol=0.02 * top)


def test_fisher_metric_is_the_weighted_sum(policy):
    theta = theta_for(policy, 4)
    w = RNG.random(5)
    expected = sum(w[i] * policy.fisher(theta, X[i]) for i in range(5))
    np.testing.assert_allclose(policy.fisher_metric(theta, X, w).to_dense(), expected, rtol=1e-12)


def test_kl_matches_monte_carlo_and_its_hessian_is_the_fisher(policy):
    theta = theta_for(policy, 5)
    other = theta + 0.2 * np.random.default_rng(6).standard_normal(policy.n_params) * (
        1.0 / np.r_[np.full(policy.n_mean_params, policy.mean_scale),
                    np.full(policy.n_params - policy.n_mean_params, policy.log_std_scale)])
    rng = np.random.default_rng(7)
    x = np.broadcast_to(X[1], (300_000, 3))
    u = policy.sample(theta, x, rng)
    diff = policy.log_prob(theta, x, u) - policy.log_prob(other, x, u)
    kl = float(policy.kl(theta, other, X[1]))
    assert abs(diff.mean() - kl) < 4 * diff.std() / np.sqrt(diff.size)
    # second order: KL(θ ‖ θ + εd) ≈ ½ ε² dᵀ F d (§3)
    d = other - theta
    eps = 1e-3
    quad = 0.5 * eps ** 2 * d @ policy.fisher(theta, X[1]) @ d
    np.testing.assert_allclose(float(policy.kl(theta, theta + eps * d, X[1])), quad, rtol=1e-3)


def test_sample_moments():
    policy = LinearGaussianPolicy(3, 2)
    theta = theta_for(policy, 8)
    u = policy.sample(theta, np.broadcast_to(X[2], (200_000, 3)), np.random.default_rng(9))
    np.testing.assert_allclose(u.mean(axis=0), policy.mean(theta, X[2]), atol=0.01)
    np.testing.assert_allclose(u.std(axis=0), policy.std(theta), rtol=0.01)
    np.testing.assert_array_equal(policy.mode(theta, X[2]), policy.mean(theta, X[2]))


def test_actions_from_uniforms_are_the_gaussian_inverse_cdf(policy):
    """u = μ(x) + σ Φ⁻¹(U) entry by entry (against scipy's normal quantile); sample draws U from the generator."""
    theta = theta_for(policy, 10)
    U = np.random.default_rng(12).random((5, 2))
    expected = policy.mean(theta, X) + policy.std(theta) * scipy.stats.norm.ppf(U)
    np.testing.assert_allclose(policy.actions_from_uniforms(theta, X, U), expected, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(policy.sample(theta, X, np.random.default_rng(12)),
                                  policy.actions_from_uniforms(theta, X, U))
    np.testing.assert_array_equal(policy.actions_from_uniforms(theta, X, np.full((5, 2), 0.5)),
                                  policy.mean(theta, X))  # the median uniform draws the mean


def test_actions_from_uniforms_have_the_policy_moments(policy):
    """From 200 000 uniform pairs (seed 13): sample mean within 4 s.e. of μ(x) (s.e. σ/√N), sample covariance within
    4 s.e. of diag σ² (s.e. σ_iσ_j/√N off the diagonal, √2 σ²/√N on it)."""
    theta = theta_for(policy, 11)
    N = 200_000
    x = np.broadcast_to(X[3], (N, 3))
    a = policy.actions_from_uniforms(theta, x, np.random.default_rng(13).random((N, 2)))
    sigma = policy.std(theta)
    np.testing.assert_array_less(np.abs(a.mean(axis=0) - policy.mean(theta, X[3])), 4 * sigma / np.sqrt(N))
    cov = np.cov(a, rowvar=False)
    se = np.outer(sigma, sigma) / np.sqrt(N) * np.where(np.eye(2, dtype=bool), np.sqrt(2.0), 1.0)
    np.testing.assert_array_less(np.abs(cov - np.diag(sigma ** 2)), 4 * se)


def test_kl_from_moments_is_the_weighted_sum_of_state_kls(policy):
    """Σ_i w_i KL(π_θ(·|x_i) ‖ π_θ'(·|x_i)) depends on the states only through C = Σ w φφᵀ and Σ w."""
    theta = theta_for(policy, 14)
    new = theta + 0.3 * np.random.default_rng(15).standard_normal(policy.n_params)
    w = RNG.random(5)
    expected = float(w @ policy.kl(theta, new, X))
    C = (X * w[:, None]).T @ X
    assert policy.kl_from_moments(theta, new, C, w.sum()) == pytest.approx(expected, rel=1e-12)
    assert policy.kl_from_moments(theta, theta, C, w.sum()) == pytest.approx(0.0, abs=1e-15)


def test_fisher_rows_add_up_to_the_fisher_metric(policy):
    """Per-path rows [vec Σ_t w_t φφᵀ, Σ_t w_t]: their sum gives Σ_{i,t} w_{i,t} F(x_{i,t}) (what a worker sends
    for the per-step metric), and one path's row gives that path's metric."""
    theta = theta_for(policy, 16)
    x = RNG.standard_normal((4, 6, 3))
    w = RNG.random((4, 6))
    rows = policy.fisher_rows(theta, x, w)
    assert rows.shape == (4, 3 * 3 + 1)
    expected = policy.fisher_metric(theta, x.reshape(-1, 3), w.reshape(-1)).to_dense()
    np.testing.assert_allclose(policy.fisher_from_rows(theta, rows.sum(axis=0)).to_dense(), expected, rtol=1e-12)
    np.testing.assert_allclose(policy.fisher_from_rows(theta, rows[2]).to_dense(),
                               sum(w[2, t] * policy.fisher(theta, x[2, t]) for t in range(6)), rtol=1e-12)
    with pytest.raises(ValueError, match="weights"):
        policy.fisher_rows(theta, x, w[:, :5])


def test_scales_reparameterize_the_same_controller():
    """θ_unit = s ⊙ θ_scaled: same distributions, scores multiplied by s (chain rule), Fisher by s sᵀ, so the natural
    direction maps back (covariance, paper §2.1) while the vanilla gradient does not."""
    unit = LinearGaussianPolicy(3, 2)
    scaled = LinearGaussianPolicy(3, 2, mean_scale=10.0, log_std_scale=0.1)
    gain = np.array([[0.3, -0.2, 0.5], [0.1, 0.4, -0.6]])
    ls = np.array([-0.5, 0.2])
    t_unit, t_scaled = unit.theta_from(gain, ls), scaled.theta_from(gain, ls)
    s = np.r_[np.full(6, 10.0), np.full(2, 0.1)]
    np.testing.assert_allclose(t_unit, s * t_scaled)
    u = RNG.standard_normal((5, 2))
    np.testing.assert_allclose(scaled.log_prob(t_scaled, X, u), unit.log_prob(t_unit, X, u), rtol=1e-12)
    np.testing.assert_allclose(scaled.score(t_scaled, X, u), unit.score(t_unit, X, u) * s, rtol=1e-12)
    F_u = unit.fisher_metric(t_unit, X, np.ones(5))
    F_s = scaled.fisher_metric(t_scaled, X, np.ones(5))
    g_unit = unit.score(t_unit, X, u).sum(axis=0)  # any covector will do
    g_scaled = s * g_unit
    nat_unit, nat_scaled = F_u.solve(g_unit), F_s.solve(g_scaled)
    np.testing.assert_allclose(s * nat_scaled, nat_unit, rtol=1e-9)  # same change of the controller
    assert not np.allclose(s * g_scaled, g_unit, rtol=0.1)              # the vanilla change differs


def test_fixed_std_layout():
    policy = LinearGaussianPolicy(2, 1, learn_std=False, fixed_log_std=-1.0)
    assert policy.n_params == 2
    np.testing.assert_allclose(policy.std(np.zeros(2)), np.exp(-1.0))
    with pytest.raises(ValueError, match="log_std: this policy's σ is fixed"):
        policy.theta_from([[1.0, 2.0]], [0.0])


@pytest.mark.parametrize("kwargs, match", [
    ({"n_features": 0, "n_actions": 1}, "n_features"),
    ({"n_features": 2, "n_actions": 0}, "n_actions"),
    ({"n_features": 2, "n_actions": 1, "mean_scale": 0.0}, "mean_scale"),
    ({"n_features": 2, "n_actions": 1, "log_std_scale": float("nan")}, "log_std_scale"),
])
def test_bad_construction(kwargs, match):
    with pytest.raises(ValueError, match=match):
        LinearGaussianPolicy(**kwargs)


def test_bad_inputs():
    policy = LinearGaussianPolicy(3, 2)
    theta = np.zeros(policy.n_params)
    with pytest.raises(ValueError, match="theta"):
        policy.mean(np.zeros(3), X)
    with pytest.raises(ValueError, match="features"):
        policy.mean(theta, np.zeros((5, 4)))
    with pytest.raises(ValueError, match="actions"):
        policy.log_prob(theta, X, np.zeros((5, 3)))
    with pytest.raises(ValueError, match="weights"):
        policy.fisher_metric(theta, X, -np.ones(5))

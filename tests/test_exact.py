import numpy as np
import pytest

from covariant.exact import analyze, compatible_critic_weights, objective_value, stationary_distribution
from covariant.exact.oracles import FiniteOracle
from covariant.experiments.two_state import exact_ascent
from covariant.metric import BlockDiagonalMetric, DenseMetric
from covariant.models import FiniteModel, random_model, two_state_mdp
from covariant.objectives import Objective, make_objective
from covariant.policies import LinearReparameterizedPolicy, LinearSoftmaxPolicy, ScaledPolicy, TabularSoftmaxPolicy
from helpers import central_difference, duplicate_state, enumerate_paths, path_log_probs, sample_score_sums

OBJECTIVES = [Objective.finite(6), Objective.average(), Objective.discounted(0.9), Objective.discounted(0.0)]


def tabular_for(model, scale=1.0):
    return TabularSoftmaxPolicy(model.n_observations, model.n_actions, scale=scale)


def theta_for(policy, seed):
    return np.random.default_rng(seed).standard_normal(policy.n_params)


# --- exact values -----------------------------------------------------------------------------------------------

def test_two_state_average_reward_closed_form():
    # π(stay|0) = p, π(stay|1) = q: flows balance d0 (1 − p) = d1 (1 − q), J = d0 p + 2 d1 q.
    model = two_state_mdp()
    policy = tabular_for(model)
    for p, q in [(0.8, 0.1), (0.3, 0.6), (0.5, 0.5)]:
        theta = policy.theta_from_logits(np.log([[p, 1 - p], [q, 1 - q]]))
        d0 = (1 - q) / (2 - p - q)
        expected = d0 * p + 2 * (1 - d0) * q
        assert objective_value(model, policy, theta, Objective.average()) == pytest.approx(expected, abs=1e-13)


def test_finite_and_discounted_values_by_path_enumeration(random_pomdp):
    policy = tabular_for(random_pomdp)
    theta = theta_for(policy, 1)
    logp, returns, _ = enumerate_paths(random_pomdp, policy, theta, horizon=3)
    assert np.exp(logp).sum() == pytest.approx(1.0, abs=1e-12)
    J3 = objective_value(random_pomdp, policy, theta, Objective.finite(3))
    assert J3 == pytest.approx(float(np.exp(logp) @ returns), abs=1e-12)
    # discounted value: the limit of truncated discounted sums, by simulation of the state distribution
    gamma = 0.5
    Jg = objective_value(random_pomdp, policy, theta, Objective.discounted(gamma))
    pi_s = random_pomdp.observation_matrix @ policy.probs(theta)
    P_pi = np.einsum("sa,sat->st", pi_s, random_pomdp.transitions)
    r_pi = (pi_s * random_pomdp.rewards).sum(axis=1)
    dist, total = random_pomdp.start.copy(), 0.0
    for t in range(200):
        total += gamma ** t * dist @ r_pi
        dist = dist @ P_pi
    assert Jg == pytest.approx(total, abs=1e-12)


def test_average_is_limit_of_finite_over_T(random_mdp):
    policy = tabular_for(random_mdp)
    theta = theta_for(policy, 2)
    J = objective_value(random_mdp, policy, theta, Objective.average())
    errs = [abs(objective_value(random_mdp, policy, theta, Objective.finite(T)) / T - J) for T in (100, 1000)]
    assert errs[1] < 1e-2 and errs[1] < errs[0] / 5


# --- gradients ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("objective", OBJECTIVES, ids=lambda o: o.describe())
def test_gradient_matches_finite_differences_mdp(random_mdp, objective):
    policy = tabular_for(random_mdp, scale=1.3)
    theta = theta_for(policy, 3)
    result = analyze(random_mdp, policy, theta, objective)
    fd = central_difference(lambda th: objective_value(random_mdp, policy, th, objective), theta)
    np.testing.assert_allclose(result.gradient, fd, atol=1e-7, rtol=1e-6)


@pytest.mark.parametrize("objective", OBJECTIVES, ids=lambda o: o.describe())
def test_gradient_matches_finite_differences_pomdp(random_pomdp, objective):
    features = np.random.default_rng(4).standard_normal((3, 2, 4))
    for policy in (tabular_for(random_pomdp), LinearSoftmaxPolicy(features)):
        theta = theta_for(policy, 5)
        result = analyze(random_pomdp, policy, theta, objective)
        fd = central_difference(lambda th: objective_value(random_pomdp, policy, th, objective), theta)
        np.testing.assert_allclose(result.gradient, fd, atol=1e-7, rtol=1e-6)


# --- metrics ------------------------------------------------------------------------------------------------

def test_finite_metric_is_hessian_of_path_kl(random_pomdp):
    """§3: the metric is the second-order term of KL(p_θ ‖ p_θ') between path distributions at θ' = θ."""
    T = 3
    policy = tabular_for(random_pomdp, scale=0.8)
    theta = theta_for(policy, 6)
    logp, _, paths = enumerate_paths(random_pomdp, policy, theta, T)
    p = np.exp(logp)

    def kl(other):
        return float(p @ (logp - path_log_probs(policy, other, paths)))

    n, h = policy.n_params, 1e-4
    H = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            ei, ej = np.eye(n)[i] * h, np.eye(n)[j] * h
            H[i, j] = (kl(theta + ei + ej) - kl(theta + ei - ej) - kl(theta - ei + ej) + kl(theta - ei - ej)) / (4 * h * h)
    G = analyze(random_pomdp, policy, theta, Objective.finite(T)).metric.to_dense()
    np.testing.assert_allclose(G, H, atol=2e-6)


def test_finite_metric_matches_monte_carlo_algorithm_1(random_pomdp):
    """Algorithm 1: mean of z zᵀ over sampled paths; within 4.5 standard errors at a fixed seed."""
    T, N = 4, 20_000
    policy = tabular_for(random_pomdp)
    theta = theta_for(policy, 7)
    z = sample_score_sums(random_pomdp, policy, theta, T, N, np.random.default_rng(8))
    outer = z[:, :, None] * z[:, None, :]
    estimate, stderr = outer.mean(axis=0), outer.std(axis=0, ddof=1) / np.sqrt(N)
    G = analyze(random_pomdp, policy, theta, Objective.finite(T)).metric.to_dense()
    assert np.all(np.abs(estimate - G) <= 4.5 * stderr + 1e-12)
    # and the gradient as the mean of the return times the score (REINFORCE) would need rewards; the score
    # itself has mean zero:
    assert np.all(np.abs(z.mean(axis=0)) <= 4.5 * z.std(axis=0) / np.sqrt(N))


def test_finite_metric_over_T_converges_to_average_metric(random_mdp):
    """Theorem 1: G_T / T → Σ_o d(o) F(o)."""
    policy = tabular_for(random_mdp)
    theta = theta_for(policy, 9)
    G = analyze(random_mdp, policy, theta, Objective.average()).metric.to_dense()
    errs = []
    for T in (10, 100, 1000):
        GT = analyze(random_mdp, policy, theta, Objective.finite(T)).metric.to_dense()
        errs.append(np.abs(GT / T - G).max())
    assert errs[2] < 1e-3 * np.abs(G).max() * 10
    assert errs[1] / errs[2] > 5 and errs[0] / errs[1] > 5  # O(1/T)


def test_discounted_metric_weights_sum_to_one_and_match_series(random_pomdp):
    policy = tabular_for(random_pomdp)
    theta = theta_for(policy, 10)
    gamma = 0.7
    result = analyze(random_pomdp, policy, theta, Objective.discounted(gamma))
    assert result.obs_weights.sum() == pytest.approx(1.0, abs=1e-12)
    # (1 − γ) Σ_t γᵗ G_{t+1 − t}: the discounted metric is the γ-weighted sum of per-time metrics
    G = sum((1 - gamma) * gamma ** t * (analyze(random_pomdp, policy, theta, Objective.finite(t + 1)).metric.to_dense()
                                       - (analyze(random_pomdp, policy, theta, Objective.finite(t)).metric.to_dense()
                                          if t else 0.0)) for t in range(120))
    np.testing.assert_allclose(result.metric.to_dense(), G, atol=1e-12)


@pytest.mark.parametrize("objective", OBJECTIVES[:3], ids=lambda o: o.describe())
def test_congruent_embedding_preserves_metric(random_pomdp, objective):
    """§3 (Chentsov): splitting a state into two copies that show its observation changes nothing."""
    policy = tabular_for(random_pomdp, scale=1.1)
    theta = theta_for(policy, 11)
    embedded = duplicate_state(random_pomdp, state=2, split=0.3)
    base = analyze(random_pomdp, policy, theta, objective)
    emb = analyze(embedded, policy, theta, objective)
    assert emb.J == pytest.approx(base.J, abs=1e-12)
    np.testing.assert_allclose(emb.gradient, base.gradient, atol=1e-12)
    np.testing.assert_allclose(emb.metric.to_dense(), base.metric.to_dense(), atol=1e-12)
    np.testing.assert_allclose(emb.natural_gradient, base.natural_gradient, atol=1e-9)


def test_mdp_embedding_into_pomdp_form(random_mdp):
    # the same MDP written with an explicit identity observation matrix
    as_pomdp = FiniteModel(random_mdp.transitions, random_mdp.rewards, random_mdp.start,
                           np.eye(random_mdp.n_states))
    policy = tabular_for(random_mdp)
    theta = theta_for(policy, 12)
    for objective in OBJECTIVES:
        a, b = analyze(random_mdp, policy, theta, objective), analyze(as_pomdp, policy, theta, objective)
        np.testing.assert_allclose(a.metric.to_dense(), b.metric.to_dense(), atol=1e-14)


# --- the natural gradient -----------------------------------------------------------------------------------

def test_block_and_dense_solves_agree(random_mdp):
    policy = tabular_for(random_mdp)
    theta = theta_for(policy, 13)
    result = analyze(random_mdp, policy, theta, Objective.average())
    assert isinstance(result.metric, BlockDiagonalMetric)
    dense = result.metric.to_dense()
    np.testing.assert_allclose(result.natural_gradient, np.linalg.pinv(dense, rcond=1e-10) @ result.gradient,
                               atol=1e-10)
    np.testing.assert_allclose(DenseMetric(dense).solve(result.gradient), result.natural_gradient, atol=1e-10)
    for eps in (1e-3, 0.5):
        expected = np.linalg.solve(dense + eps * np.eye(dense.shape[0]), result.gradient)
        np.testing.assert_allclose(result.metric.solve(result.gradient, damping=eps), expected, atol=1e-10)
        damped = analyze(random_mdp, policy, theta, Objective.average(), damping=eps)
        np.testing.assert_allclose(damped.natural_gradient, expected, atol=1e-10)


def test_natural_gradient_is_advantage_over_scale(random_mdp):
    """§6: for the tabular softmax in an MDP, G⁺∇J = A(s, a)/λ up to a constant per state."""
    lam = 1.7
    policy = tabular_for(random_mdp, scale=lam)
    theta = theta_for(policy, 14)
    result = analyze(random_mdp, policy, theta, Objective.average())
    diff = result.natural_gradient.reshape(random_mdp.n_states, -1) - result.advantages / lam
    np.testing.assert_allclose(diff - diff.mean(axis=1, keepdims=True), 0.0, atol=1e-10)
    # and the min-norm solution has no per-state constant at all
    np.testing.assert_allclose(result.natural_gradient.reshape(random_mdp.n_states, -1).sum(axis=1), 0.0,
                               atol=1e-10)


def test_compatible_critic_weights_are_the_natural_gradient(random_pomdp):
    """§5: the least-squares compatible advantage weights equal G⁺∇J (average reward)."""
    features = np.random.default_rng(15).standard_normal((3, 2, 3))
    for policy in (tabular_for(random_pomdp, 0.9), LinearSoftmaxPolicy(features)):
        theta = theta_for(policy, 16)
        w = compatible_critic_weights(random_pomdp, policy, theta)
        np.testing.assert_allclose(w, analyze(random_pomdp, policy, theta, Objective.average()).natural_gradient,
                                   atol=1e-9)


def _policy_path(model, policy, theta0, method, steps=15, alpha=0.3, objective=Objective.average()):
    trace = exact_ascent(model, policy, theta0, objective, method=method, step_size=alpha, iterations=steps)
    return np.array([policy.probs(th) for th in trace.thetas])


@pytest.mark.parametrize("objective", OBJECTIVES[:3], ids=lambda o: o.describe())
def test_natural_steps_are_invariant_to_scale(random_mdp, objective):
    logits = np.random.default_rng(17).standard_normal((random_mdp.n_states, random_mdp.n_actions))
    paths = {}
    for method in ("natural", "vanilla"):
        for lam in (1.0, 0.7, 3.3):
            policy = tabular_for(random_mdp, lam)
            paths[method, lam] = _policy_path(random_mdp, policy, policy.theta_from_logits(logits), method,
                                              objective=objective)
    for lam in (0.7, 3.3):
        assert np.abs(paths["natural", lam] - paths["natural", 1.0]).max() < 1e-9
        assert np.abs(paths["vanilla", lam] - paths["vanilla", 1.0]).max() > 1e-3


@pytest.mark.parametrize("make_model", [lambda: random_model(3, 3, np.random.default_rng(18)),
                                        lambda: random_model(4, 2, np.random.default_rng(19), n_observations=3)],
                         ids=["mdp", "pomdp"])
def test_natural_steps_are_invariant_to_linear_reparameterization(make_model):
    model = make_model()
    inner = tabular_for(model)
    n = inner.n_params
    rng = np.random.default_rng(20)
    M = np.eye(n) + 0.5 * rng.standard_normal((n, n))
    assert np.linalg.cond(M) < 1e3
    b = rng.standard_normal(n)
    outer = LinearReparameterizedPolicy(inner, M, b)
    theta0 = rng.standard_normal(n)
    eta0 = np.linalg.solve(M, theta0 - b)
    np.testing.assert_allclose(outer.probs(eta0), inner.probs(theta0), atol=1e-14)
    for method, agree in (("natural", True), ("vanilla", False)):
        a = _policy_path(model, inner, theta0, method)
        c = _policy_path(model, outer, eta0, method)
        gap = np.abs(a - c).max()
        assert (gap < 1e-9) if agree else (gap > 1e-3), (method, gap)
    # the scale wrapper keeps the block structure and is invariant too
    scaled = ScaledPolicy(inner, 0.45)
    a = _policy_path(model, inner, theta0, "natural")
    c = _policy_path(model, scaled, theta0 / 0.45, "natural")
    assert np.abs(a - c).max() < 1e-9


# --- errors -------------------------------------------------------------------------------------------------

def test_average_needs_unichain():
    # two absorbing states reached from a transient start: two recurrent classes
    P = np.zeros((3, 2, 3))
    P[0, 0, 1] = P[0, 1, 2] = 1.0
    P[1, :, 1] = 1.0
    P[2, :, 2] = 1.0
    model = FiniteModel(P, np.ones((3, 2)), np.array([1.0, 0, 0]))
    policy = tabular_for(model)
    with pytest.raises(ValueError, match="not unichain — it has 2 recurrent classes"):
        analyze(model, policy, np.zeros(6), Objective.average())
    # the finite and discounted objectives are fine
    assert analyze(model, policy, np.zeros(6), Objective.discounted(0.5)).J == pytest.approx(1 / (1 - 0.5))
    # a nearly reducible but unichain chain is accepted
    P2 = P.copy()
    P2[2, 0] = [1e-13, 0.0, 1.0 - 1e-13]
    d = stationary_distribution(np.einsum("sa,sat->st", np.full((3, 2), 0.5), P2))
    np.testing.assert_allclose(d, [0, 1, 0], atol=1e-9)


def test_objective_validation():
    with pytest.raises(ValueError, match="horizon: must be an integer >= 1, got 0"):
        Objective.finite(0)
    for g in (1.0, -0.1, float("nan")):
        with pytest.raises(ValueError, match="discount: must be in \\[0, 1\\)"):
            Objective.discounted(g)
    with pytest.raises(ValueError, match="termination: unknown 'never'"):
        Objective.discounted(0.5, termination="never")


def test_make_objective_builds_each_kind_and_names_the_bad_setting():
    assert make_objective("finite", horizon=7) == Objective.finite(7)
    assert make_objective("finite", episodic=True).horizon is None
    assert make_objective("average") == Objective.average()
    assert make_objective("discounted", discount=0.5, termination="geometric") == Objective.discounted(0.5, "geometric")
    for kwargs, match in [
        (dict(kind="total"), "objective: unknown 'total' \\(choose from finite, average, discounted\\)"),
        (dict(kind="finite"), "horizon: the finite objective needs a horizon"),
        (dict(kind="finite", horizon=0), "horizon: must be an integer >= 1, got 0"),
        (dict(kind="finite", horizon=2.5), "horizon: must be an integer"),
        (dict(kind="discounted"), "discount: the discounted objective needs a discount factor"),
        (dict(kind="discounted", discount=1.0), "discount: must be in \\[0, 1\\)"),
        (dict(kind="discounted", discount=0.5, termination="often"), "termination: unknown 'often'"),
        (dict(kind="average", termination="geometric"), "termination: 'geometric' applies to the discounted"),
        (dict(kind="finite", horizon=3, termination="geometric"), "termination: 'geometric' applies"),
    ]:
        with pytest.raises(ValueError, match=match):
            make_objective(**kwargs)


def test_policy_model_mismatch():
    with pytest.raises(ValueError, match="policy: acts on 3 observation"):
        analyze(two_state_mdp(), TabularSoftmaxPolicy(3, 2), np.zeros(6), Objective.average())


# --- exact oracles: the training loop's exact evidence -------------------------------------------------------------

def discounted_value_by_series(model, policy, theta, gamma, steps=400):
    """Σ_t γᵗ E[r_t] by propagating the state distribution (independent of the library's linear solves)."""
    pi_s = model.observation_matrix @ policy.probs(theta)
    P_pi = np.einsum("sa,sat->st", pi_s, model.transitions)
    r_pi = (pi_s * model.rewards).sum(axis=1)
    dist, total = model.start.copy(), 0.0
    for t in range(steps):
        total += gamma ** t * dist @ r_pi
        dist = dist @ P_pi
    return total


def average_value_by_power_iteration(model, policy, theta, steps=5000):
    pi_s = model.observation_matrix @ policy.probs(theta)
    P_pi = np.einsum("sa,sat->st", pi_s, model.transitions)
    d = np.full(model.n_states, 1.0 / model.n_states)
    for _ in range(steps):
        d = d @ P_pi
    return float(d @ (pi_s * model.rewards).sum(axis=1))


def test_finite_oracle_trial_is_the_exact_path_kl_and_change_of_J(random_pomdp):
    """Finite horizon: the oracle's KL Σ_o w(o) KL_o is the path KL exactly (chain rule of the KL; the model part
    of log p cancels) and its surrogate is J(θ + Δ) − J(θ); both checked by enumerating every path."""
    T = 3
    objective = Objective.finite(T)
    policy = tabular_for(random_pomdp, scale=0.9)
    theta = theta_for(policy, 21)
    logp, returns, paths = enumerate_paths(random_pomdp, policy, theta, T)
    evidence = FiniteOracle(random_pomdp, objective).evidence(policy, theta, 0)
    exact = analyze(random_pomdp, policy, theta, objective)
    assert evidence.J == pytest.approx(float(np.exp(logp) @ returns), abs=1e-12)
    np.testing.assert_array_equal(evidence.gradient, exact.gradient)
    np.testing.assert_array_equal(evidence.metric.to_dense(), exact.metric.to_dense())
    assert not evidence.cheap_trial and evidence.n_paths == 0
    for size in (0.05, 0.8):
        delta = size * theta_for(policy, 22)
        outcome = evidence.trial(delta)
        path_kl = float(np.exp(logp) @ (logp - path_log_probs(policy, theta + delta, paths)))
        new_J = float(np.exp(path_log_probs(policy, theta + delta, paths)) @ returns)
        assert outcome.kl == pytest.approx(path_kl, rel=1e-10, abs=1e-14)
        assert outcome.surrogate_improvement == pytest.approx(new_J - evidence.J, abs=1e-12)


@pytest.mark.parametrize("objective", [Objective.finite(5), Objective.average(), Objective.discounted(0.8)],
                         ids=lambda o: o.describe())
def test_finite_oracle_kl_is_half_the_metric_quadratic_to_second_order(random_mdp, objective):
    """§3: the trial KL is ½ΔᵀGΔ + O(|Δ|³) in the objective's own metric (the error ratio falls linearly)."""
    policy = tabular_for(random_mdp, scale=1.2)
    theta = theta_for(policy, 23)
    evidence = FiniteOracle(random_mdp, objective).evidence(policy, theta, 0)
    delta = theta_for(policy, 24)
    quad = 0.5 * evidence.metric.quadratic(delta)
    errors = [abs(evidence.trial(h * delta).kl / (h * h * quad) - 1.0) for h in (1e-2, 1e-3)]
    assert errors[1] < 1e-2 and errors[1] < errors[0] / 5, errors


@pytest.mark.parametrize("objective", [Objective.average(), Objective.discounted(0.8)], ids=lambda o: o.describe())
def test_finite_oracle_surrogate_is_the_exact_change_of_J(random_pomdp, objective):
    policy = tabular_for(random_pomdp)
    theta = theta_for(policy, 25)
    delta = 0.6 * theta_for(policy, 26)
    if objective.kind == "average":
        value = lambda th: average_value_by_power_iteration(random_pomdp, policy, th)  # noqa: E731
    else:
        value = lambda th: discounted_value_by_series(random_pomdp, policy, th, 0.8)  # noqa: E731
    evidence = FiniteOracle(random_pomdp, objective).evidence(policy, theta, 0)
    assert evidence.J == pytest.approx(value(theta), abs=1e-10)
    assert evidence.trial(delta).surrogate_improvement == pytest.approx(value(theta + delta) - value(theta),
                                                                        abs=1e-10)
    # and its critic is the exact compatible critic, whose natural-gradient estimate is G⁺∇J (§5)
    fit = evidence.critic("enac")
    np.testing.assert_allclose(fit.natural, analyze(random_pomdp, policy, theta, objective).natural_gradient,
                               atol=1e-9)


def direct_exact_ascent(model, policy, theta0, objective, method, step_rule, step_size, iterations):
    """Exact ascent written out: analyse θ, take ∇J or G⁺∇J, apply the step rule, repeat."""
    from covariant.updates import constant_step, metric_length_step

    theta, thetas, values, lengths, reasons = np.array(theta0, dtype=float), [], [], [], []
    for _ in range(iterations):
        result = analyze(model, policy, theta, objective)
        thetas.append(theta)
        values.append(result.J)
        d = result.gradient if method == "vanilla" else result.natural_gradient
        step = constant_step(d, step_size, result.metric) if step_rule == "constant" \
            else metric_length_step(d, result.metric, step_size)
        lengths.append(step.metric_length)
        reasons.append(step.reason)
        theta = theta + step.delta
    thetas.append(theta)
    values.append(objective_value(model, policy, theta, objective))
    return np.array(thetas), np.array(values), np.array(lengths), tuple(reasons)


@pytest.mark.parametrize("objective", [Objective.finite(6), Objective.average(), Objective.discounted(0.9)],
                         ids=lambda o: o.describe())
@pytest.mark.parametrize("method", ["natural", "vanilla"])
@pytest.mark.parametrize("step_rule, step_size", [("constant", 0.3), ("metric-length", 0.1)])
def test_exact_ascent_through_the_loop_is_plain_exact_ascent(objective, method, step_rule, step_size):
    model = random_model(4, 3, np.random.default_rng(27), n_observations=3)
    policy = TabularSoftmaxPolicy(3, 3, scale=1.3)
    theta0 = theta_for(policy, 28)
    trace = exact_ascent(model, policy, theta0, objective, method=method, step_rule=step_rule,
                         step_size=step_size, iterations=20)
    thetas, values, lengths, reasons = direct_exact_ascent(model, policy, theta0, objective, method, step_rule,
                                                           step_size, 20)
    np.testing.assert_allclose(trace.thetas, thetas, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(trace.values, values, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(trace.metric_lengths, lengths, rtol=1e-12)
    assert trace.reasons == reasons == ("",) * 20 and trace.accepted.all()
    assert values[-1] > values[0] + 1e-3  # the runs move: the comparison is not between two standing points

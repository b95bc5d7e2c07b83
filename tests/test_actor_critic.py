"""§5: compatible actor-critic weights are the natural gradient — exactly on finite models, and in the limit of
many samples for the episodic (eNAC) and step-based (LSTD-Q(λ) NAC) critics."""

import numpy as np
import pytest

from covariant.cli import main
from covariant.critics import enac_fit, enac_from_sums, lstdq_fit
from covariant.estimators import EstimatorSettings, Reduction, estimate, reduce_steps
from covariant.exact import analyze, compatible_critic_weights, compatible_regression_problem
from covariant.loop import SampledSource, run
from covariant.models import FiniteModel, random_model, two_state_mdp
from covariant.objectives import Objective
from covariant.policies import LinearReparameterizedPolicy, LinearSoftmaxPolicy, TabularSoftmaxPolicy
from covariant.samplers import FiniteModelSampler, StreamKey
from covariant.training import train
from covariant.updates import Critic, MetricLength, Update

EXACT_OBJECTIVES = [Objective.average(), Objective.discounted(0.8), Objective.finite(4)]


def _theta(policy, seed, size=0.7):
    return size * np.random.default_rng(seed).standard_normal(policy.n_params)


def _natural_convention(objective):
    """w = c · G⁺∇J with c = 1 − γ for the discounted objective (see compatible_critic_weights)."""
    return 1.0 - objective.discount if objective.kind == "discounted" else 1.0


def _rel(a, b):
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


@pytest.mark.parametrize("objective", EXACT_OBJECTIVES, ids=lambda o: o.describe())
@pytest.mark.parametrize("n_observations", [None, 3], ids=["mdp", "pomdp"])
@pytest.mark.parametrize("seed", [0, 1])
def test_exact_compatible_weights_are_the_natural_gradient(seed, n_observations, objective):
    """Random MDPs and POMDPs, tabular and linear softmax policies: the weighted regression gives G⁺∇J to 1e-8."""
    model = random_model(4, 3, np.random.default_rng(300 + seed), n_observations=n_observations)
    features = np.random.default_rng(30).standard_normal((model.n_observations, model.n_actions, 4))
    for policy in (TabularSoftmaxPolicy(model.n_observations, model.n_actions, scale=1.3),
                   LinearSoftmaxPolicy(features)):
        theta = _theta(policy, 31)
        w = compatible_critic_weights(model, policy, theta, objective)
        expected = _natural_convention(objective) * analyze(model, policy, theta, objective).natural_gradient
        np.testing.assert_allclose(w, expected, atol=1e-8 * max(1.0, np.abs(expected).max()))


@pytest.mark.parametrize("objective", EXACT_OBJECTIVES, ids=lambda o: o.describe())
def test_tabular_compatible_critic_represents_the_advantage_exactly(random_mdp, objective):
    """On an MDP a tabular softmax's compatible features span every zero-mean advantage, so the fit is exact
    wherever the state-action weight is positive (the finite horizon's A_t varies with t, so only there a
    residual remains)."""
    policy = TabularSoftmaxPolicy(random_mdp.n_states, random_mdp.n_actions)
    theta = _theta(policy, 34)
    features, targets, weights = compatible_regression_problem(random_mdp, policy, theta, objective)
    w = compatible_critic_weights(random_mdp, policy, theta, objective)
    error = features @ w - targets
    if objective.kind == "finite":
        assert np.sqrt(weights @ error**2) > 1e-3
    else:
        np.testing.assert_allclose(error[weights > 0], 0.0, atol=1e-10)


def _sample(model, policy, theta, n_paths, horizon, seed, continuation=None):
    return FiniteModelSampler(model, horizon, continuation).sample(policy, theta, n_paths,
                                                                   np.random.default_rng(seed))


# (objective, horizon): paths long enough that the truncation bias is below the tolerances.
SAMPLED_CASES = [
    (Objective.finite(5), 5),
    (Objective.discounted(0.8), 60),
    (Objective.discounted(0.8, termination="geometric"), 200),
    (Objective.average(), 300),
]


@pytest.mark.parametrize("case", SAMPLED_CASES, ids=lambda c: f"{c[0].describe()}-{c[0].termination}")
def test_enac_converges_to_the_natural_gradient(case):
    """Monte-Carlo limit (seed fixed): the relative error of eNAC's direction falls with N as ~1/√N; at
    N = 20 000 it is below 10% (below 3% without the termination's extra variance)."""
    objective, horizon = case
    model = random_model(4, 3, np.random.default_rng(40))
    policy = TabularSoftmaxPolicy(4, 3)
    theta = _theta(policy, 41, 0.5)
    exact = analyze(model, policy, theta, objective).natural_gradient
    errors = []
    for n_paths in (1000, 20_000):
        batch = _sample(model, policy, theta, n_paths, horizon, 42, objective.continuation())
        errors.append(_rel(enac_fit(policy, theta, batch, objective).natural, exact))
    assert errors[1] < (0.1 if objective.termination == "geometric" else 0.03)
    assert errors[1] < errors[0] / 2


def test_enac_finite_horizon_limit_holds_on_pomdps(random_pomdp):
    """For the finite horizon the population regression is exactly G_T⁺∇J_T for any model (E[ΦΦᵀ] = G_T,
    E[ΦR] = ∇J_T), so it also holds where the compatible critic cannot represent the advantage."""
    objective = Objective.finite(4)
    features = np.random.default_rng(43).standard_normal((random_pomdp.n_observations, random_pomdp.n_actions, 3))
    policy = LinearSoftmaxPolicy(features)
    theta = _theta(policy, 44, 0.5)
    exact = analyze(random_pomdp, policy, theta, objective).natural_gradient
    batch = _sample(random_pomdp, policy, theta, 40_000, 4, 45)
    assert _rel(enac_fit(policy, theta, batch, objective).natural, exact) < 0.05


def test_enac_start_state_critic_has_the_same_limit():
    """With start-state features the critic is V(o_0); E[Φ | s_0] = 0, so w's limit is unchanged."""
    model = random_model(4, 3, np.random.default_rng(46))  # Dirichlet start distribution: several start states
    assert np.count_nonzero(model.start > 0.05) >= 2
    objective = Objective.finite(5)
    policy = TabularSoftmaxPolicy(4, 3)
    theta = _theta(policy, 47, 0.5)
    exact = analyze(model, policy, theta, objective).natural_gradient
    batch = _sample(model, policy, theta, 20_000, 5, 48)
    fit = enac_fit(policy, theta, batch, objective, start_features="start-state")
    assert _rel(fit.natural, exact) < 0.03
    assert fit.critic.shape == (4,)


@pytest.mark.parametrize("case", SAMPLED_CASES[1:], ids=lambda c: f"{c[0].describe()}-{c[0].termination}")
@pytest.mark.parametrize("lam", [0.0, 0.9])
def test_lstdq_critic_converges_to_the_natural_gradient(case, lam):
    objective, horizon = case
    model = random_model(4, 3, np.random.default_rng(50))
    policy = TabularSoftmaxPolicy(4, 3)
    theta = _theta(policy, 51, 0.5)
    exact = analyze(model, policy, theta, objective).natural_gradient
    errors = []
    for n_paths in (200, 5000):
        batch = _sample(model, policy, theta, n_paths, horizon, 52, objective.continuation())
        fit = lstdq_fit(policy, theta, batch, objective, lam)
        assert fit.residual < 1e-8
        errors.append(_rel(fit.natural, exact))
    assert errors[1] < 0.03
    assert errors[1] < errors[0] / 2


def test_lstdq_average_reward_estimate():
    """For the average objective the critic's last coefficient is ρ, the average reward."""
    model = random_model(4, 3, np.random.default_rng(53))
    policy = TabularSoftmaxPolicy(4, 3)
    theta = _theta(policy, 54, 0.5)
    batch = _sample(model, policy, theta, 2000, 300, 55)
    fit = lstdq_fit(policy, theta, batch, Objective.average(), 0.5)
    assert fit.critic[-1] == pytest.approx(analyze(model, policy, theta, Objective.average()).J, abs=0.01)


def _action_blind_cycle(n_states=3, n_actions=3, seed=60):
    """Deterministic: s → s + 1 (mod S) whatever the action, deterministic start and rewards. Each state's
    advantage is then time-independent, r(s, a) − Σ_b π(b|s) r(s, b), which tabular compatible features span."""
    P = np.zeros((n_states, n_actions, n_states))
    for s in range(n_states):
        P[s, :, (s + 1) % n_states] = 1.0
    start = np.zeros(n_states)
    start[0] = 1.0
    rewards = np.random.default_rng(seed).standard_normal((n_states, n_actions))
    return FiniteModel(P, rewards, start, name="cycle")


@pytest.mark.parametrize("start_features", ["constant", "start-state"])
def test_enac_is_exact_from_dim_theta_plus_one_paths_on_a_deterministic_task(start_features):
    """Peters & Schaal: with deterministic dynamics and an exactly representable advantage the regression has no
    noise, so dim θ + 1 paths give the natural gradient itself."""
    model = _action_blind_cycle()
    objective = Objective.finite(6)
    policy = TabularSoftmaxPolicy(3, 3)
    theta = _theta(policy, 61, 0.3)
    exact = analyze(model, policy, theta, objective).natural_gradient
    batch = _sample(model, policy, theta, policy.n_params + 1, 6, 62)
    fit = enac_fit(policy, theta, batch, objective, start_features=start_features)
    np.testing.assert_allclose(fit.natural, exact, atol=1e-8)
    # the same number of paths on a stochastic model is far from it: the identity above is not a tautology
    noisy = random_model(3, 3, np.random.default_rng(63))
    exact_noisy = analyze(noisy, policy, theta, objective).natural_gradient
    noisy_fit = enac_fit(policy, theta, _sample(noisy, policy, theta, policy.n_params + 1, 6, 62), objective)
    assert _rel(noisy_fit.natural, exact_noisy) > 0.1


def test_enac_direction_is_covariant_under_linear_reparameterization():
    """On one batch, θ = Mη gives Φ_η = MᵀΦ_θ, so M ŵ_η = ŵ_θ exactly: the estimate itself is covariant."""
    model = random_model(4, 3, np.random.default_rng(64))
    features = np.random.default_rng(65).standard_normal((4, 3, 5))
    inner = LinearSoftmaxPolicy(features)
    M = np.random.default_rng(66).standard_normal((5, 5)) + 3 * np.eye(5)
    outer = LinearReparameterizedPolicy(inner, M)
    eta = _theta(outer, 67, 0.3)
    theta = M @ eta
    batch = _sample(model, inner, theta, 300, 5, 68)
    objective = Objective.finite(5)
    w_theta = enac_fit(inner, theta, batch, objective).natural
    w_eta = enac_fit(outer, eta, batch, objective).natural
    np.testing.assert_allclose(M @ w_eta, w_theta, rtol=1e-8, atol=1e-10)


def test_critic_argument_errors():
    model = two_state_mdp()
    policy = TabularSoftmaxPolicy(2, 2)
    batch = _sample(model, policy, np.zeros(4), 5, 10, 0)
    with pytest.raises(ValueError, match="finite-horizon"):
        lstdq_fit(policy, np.zeros(4), batch, Objective.finite(10))
    with pytest.raises(ValueError, match="critic_lambda"):
        lstdq_fit(policy, np.zeros(4), batch, Objective.average(), lam=1.5)
    with pytest.raises(ValueError, match="start_features"):
        enac_fit(policy, np.zeros(4), batch, Objective.average(), start_features="bogus")
    with pytest.raises(ValueError, match="termination: unknown 'bogus'"):
        Objective.discounted(0.9, termination="bogus")  # the termination is the objective's now
    with pytest.raises(ValueError, match="method: 'nac' needs a stationary value function.*use 'enac'"):
        train(model="two-state", method="nac", objective="finite", horizon=5, iterations=1, episodes=4)
    with pytest.raises(ValueError, match="critic-lambda: must be >= 0"):
        train(model="two-state", method="nac", critic_lambda=-0.1)


START = np.log([[0.8, 0.2], [0.1, 0.9]])
START_THETA = START.ravel().tolist()  # TabularSoftmaxPolicy(2, 2) at scale 1: θ = the logits


@pytest.mark.parametrize("method", ["enac", "nac"])
def test_actor_critic_training_on_two_state(method):
    """Both critics learn the two-state MDP like the natural gradient, and the step rule sizes their step in the
    estimated metric — backtracking's accepted steps have √(ΔθᵀĜΔθ) = ε·shrinkᵏ exactly — not in the Euclidean
    norm of w."""
    result = train(model="two-state", method=method, objective="average", horizon=100, iterations=40, episodes=10,
                   seed=3, step="backtracking:0.2", theta=START_THETA)
    assert result.final_exact_J > 1.99
    accepted = [h for h in result.history if h["accepted"]]
    assert len(accepted) >= 10
    np.testing.assert_allclose([h["step_metric_length"] for h in accepted],
                               [0.2 * 0.5 ** h["backtracks"] for h in accepted], rtol=1e-9)
    assert all(h["solver"] == f"{method}-lstsq" and h["solver_residual"] < 1e-8 for h in accepted)
    assert all(h["kl"] <= 0.2**2 for h in accepted)


def test_cli_train_with_actor_critic(tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(["train", "two-state", "--method", "nac", "--critic-lambda", "0.5", "--iterations", "5",
               "--episodes", "4", "--horizon", "50", "--out", str(out), "--json"])
    assert rc == 0
    assert (out / "history.jsonl").exists()
    assert 'critic-lambda = 0.5' in (out / "config.toml").read_text()
    capsys.readouterr()
    rc = main(["train", "two-state", "--method", "nac", "--objective", "finite", "--horizon", "5",
               "--out", str(tmp_path / "bad")])
    err = capsys.readouterr().err
    assert rc == 2 and "use 'enac'" in err and "Traceback" not in err
    assert not (tmp_path / "bad").exists()


def _enac_run(model, gather, iterations=8):
    """eNAC with the Algorithm-1 metric and metric-length steps on the one loop, sampled locally."""
    objective = Objective.finite(6)
    reduction = Reduction(objective, EstimatorSettings(metric="algorithm1", baseline="none"), critic="enac")
    source = SampledSource(FiniteModelSampler(model, 6), reduction, episodes=40, seed=5, gather=gather)
    return run(source, TabularSoftmaxPolicy(4, 3), np.zeros(12), Update(Critic("enac"), MetricLength(0.2)),
               iterations)


def test_statistics_gather_trains_exactly_like_the_path_gather():
    """eNAC needs only per-path sums: gathering just those (gather="statistics") gives the same steps as sampling
    whole paths (finite horizon, where both metrics are the mean of ΦΦᵀ), and the same sampled KL of each step."""
    model = random_model(4, 3, np.random.default_rng(70))
    paths = _enac_run(model, "paths")
    stats = _enac_run(model, "statistics")
    assert stats.theta.tobytes() == paths.theta.tobytes()  # per-path arithmetic: the same numbers bit for bit
    assert [h["J"] for h in stats.history] == [h["J"] for h in paths.history]
    assert all(h["accepted"] for h in paths.history) and np.abs(paths.theta).max() > 0.1
    assert all(h["kl"] > 0 for h in paths.history)  # the stored steps measure the accepted step for free
    assert [h["kl"] for h in stats.history] == [h["kl"] for h in paths.history]  # and so do the kept ones
    # and the eNAC direction of the first iteration is the regression on that batch's sums
    policy, theta = TabularSoftmaxPolicy(4, 3), np.zeros(12)
    batch = FiniteModelSampler(model, 6).sample(policy, theta, 40, StreamKey.for_iteration(5, 0))
    fit = enac_fit(policy, theta, batch, Objective.finite(6))
    metric = estimate(policy, theta, batch, Reduction(Objective.finite(6), EstimatorSettings(metric="algorithm1"))
                      ).metric
    d = fit.natural
    first = _enac_run(model, "statistics", iterations=1)
    np.testing.assert_allclose(first.theta, 0.2 * d / np.sqrt(metric.quadratic(d)), rtol=1e-12, atol=1e-14)


def test_enac_from_sums_is_enac_fit():
    model = random_model(4, 3, np.random.default_rng(71))
    policy = TabularSoftmaxPolicy(4, 3)
    theta = _theta(policy, 72, 0.5)
    for objective, horizon in SAMPLED_CASES:
        batch = _sample(model, policy, theta, 200, horizon, 73, objective.continuation())
        for start in ("constant", "start-state"):
            reduction = Reduction(objective, EstimatorSettings(baseline="none"), critic="enac", start_features=start)
            sums, _, _ = reduce_steps(policy, theta, batch, reduction)
            a = enac_from_sums(sums, objective, start, policy.n_observations)
            b = enac_fit(policy, theta, batch, objective, start_features=start)
            np.testing.assert_allclose(a.natural, b.natural, rtol=1e-12, atol=1e-12)
            # the regression written out: returns Σ cᵗr on [Σ cᵗψ, start features], minimum-norm least squares
            c = objective.reward_discount() or 1.0
            disc = batch.mask * c ** np.arange(batch.horizon)
            X = np.einsum("it,itn->in", disc, policy.score(theta, batch.observations, batch.actions))
            start_cols = np.ones((200, 1)) if start == "constant" else np.eye(4)[batch.observations[:, 0]]
            coef = np.linalg.lstsq(np.hstack([X, start_cols]), (batch.rewards * disc).sum(axis=1), rcond=None)[0]
            np.testing.assert_allclose(b.advantage_weights, coef[:12], rtol=1e-8, atol=1e-10)
            np.testing.assert_allclose(b.natural, coef[:12] * objective.natural_scale(), rtol=1e-8, atol=1e-10)


def test_statistics_gather_learns_the_two_state_mdp():
    result = train(model="two-state", method="enac", gather="statistics", metric="algorithm1", baseline="constant",
                   objective="average", horizon=100, iterations=25, episodes=10, step="constant:1.0", seed=3,
                   theta=START_THETA)
    assert result.final_exact_J > 1.9


def test_statistics_gather_settings_are_checked():
    """Per-path sums cannot carry a baseline taken per time step over every path. (The old restrictions of the
    statistics gather to eNAC, the Algorithm-1 metric, non-backtracking rules and geometric termination are gone:
    per-step metrics travel as Fisher rows and candidate steps are checked by replaying the paths.)"""
    base = dict(model="two-state", objective="finite", horizon=5, iterations=1, episodes=4, gather="statistics")
    for baseline in ("mean", "optimal"):
        with pytest.raises(ValueError, match=f"baseline: '{baseline}' is taken per time step"):
            train(**base, baseline=baseline)
    with pytest.raises(ValueError, match="gather: unknown 'all'"):
        train(**{**base, "gather": "all"})
    for extra in (dict(method="natural", metric="per-step", step="backtracking:0.1"),
                  dict(method="enac", objective="discounted", discount=0.9, horizon=20)):
        assert len(train(**{**base, "baseline": "constant", **extra}).history) == 1

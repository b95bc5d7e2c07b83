import numpy as np
import pytest

from covariant.estimators import (
    EstimatorSettings,
    default_horizon,
    estimate,
    gpomdp,
    gpomdp_average,
    metric_algorithm1,
    metric_per_step,
    metric_step_weights,
    reinforce,
)
from covariant.exact import analyze, finite_horizon_state_distributions, stationary_distribution
from covariant.models import FiniteModel, random_model
from covariant.objectives import Objective
from covariant.paths import PathBatch
from covariant.policies import LinearSoftmaxPolicy, TabularSoftmaxPolicy
from covariant.samplers import FiniteModelSampler, uniforms_needed

Z_LIMIT = 4.0  # every estimate within 4 standard errors of the exact value (fixed seeds)


def setup(seed, pomdp):
    rng = np.random.default_rng(seed)
    model = random_model(4, 3, rng, n_observations=3 if pomdp else None)
    policy = TabularSoftmaxPolicy(model.n_observations, 3, scale=1.2)
    return model, policy, rng.standard_normal(policy.n_params)


# --- the sampler --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("pomdp", [False, True])
def test_sampled_state_and_observation_frequencies(pomdp):
    model, policy, theta = setup(1, pomdp)
    T, N = 4, 40_000
    batch = FiniteModelSampler(model).sample(policy, theta, N, T, np.random.default_rng(2))
    pi_s = model.observation_matrix @ policy.probs(theta)
    exact = finite_horizon_state_distributions(model.start, np.einsum("sa,sat->st", pi_s, model.transitions), T)
    for t in range(T):
        freq = np.bincount(batch.states[:, t], minlength=model.n_states) / N
        se = np.sqrt(exact[t] * (1 - exact[t]) / N)
        assert np.all(np.abs(freq - exact[t]) <= 5 * se + 1e-12)
    # observations given states, actions given observations
    joint = np.zeros((model.n_states, model.n_observations))
    np.add.at(joint, (batch.states.ravel(), batch.observations.ravel()), 1)
    cond = joint / joint.sum(axis=1, keepdims=True)
    np.testing.assert_allclose(cond, model.observation_matrix, atol=0.02)
    np.testing.assert_array_equal(batch.rewards, model.rewards[batch.states, batch.actions])


def test_same_seed_same_paths_and_fixed_randomness_layout():
    model, policy, theta = setup(3, True)
    sampler = FiniteModelSampler(model)
    a = sampler.sample(policy, theta, 50, 30, np.random.default_rng(9))
    b = sampler.sample(policy, theta, 50, 30, np.random.default_rng(9))
    for name in ("states", "observations", "actions", "rewards", "lengths"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    rng = np.random.default_rng(10)
    sampler.sample(policy, theta, 50, 30, rng, continue_prob=0.5)
    reference = np.random.default_rng(10)
    reference.random(uniforms_needed(50, 30))
    assert rng.random() == reference.random()


def test_geometric_termination_lengths():
    model, policy, theta = setup(4, False)
    gamma, N = 0.8, 50_000
    batch = FiniteModelSampler(model).sample(policy, theta, N, 200, np.random.default_rng(11), continue_prob=gamma)
    mean = 1 / (1 - gamma)
    se = np.sqrt(gamma) / (1 - gamma) / np.sqrt(N)
    assert abs(batch.lengths.mean() - mean) < 5 * se
    assert batch.terminated.all()
    assert np.all(batch.rewards[~batch.mask] == 0)


def test_sampler_bad_input():
    model, policy, theta = setup(5, False)
    sampler = FiniteModelSampler(model)
    with pytest.raises(ValueError, match="episodes: must be an integer >= 1"):
        sampler.sample(policy, theta, 0, 5, np.random.default_rng(0))
    with pytest.raises(ValueError, match="horizon"):
        sampler.sample(policy, theta, 5, 0, np.random.default_rng(0))
    with pytest.raises(ValueError, match="rng"):
        sampler.sample(policy, theta, 5, 5, 42)
    with pytest.raises(ValueError, match="policy: acts on"):
        sampler.sample(TabularSoftmaxPolicy(2, 3), np.zeros(6), 5, 5, np.random.default_rng(0))


# --- gradient estimators against the exact gradient ---------------------------------------------------------

CASES = [
    (Objective.finite(5), "horizon"),
    (Objective.discounted(0.8), "horizon"),
    (Objective.discounted(0.8), "geometric"),
]


@pytest.mark.parametrize("model_seed", [6, 7])
@pytest.mark.parametrize("pomdp", [False, True], ids=["mdp", "pomdp"])
@pytest.mark.parametrize("objective, termination", CASES, ids=["finite", "discounted", "discounted-geometric"])
@pytest.mark.parametrize("estimator", ["reinforce", "gpomdp"])
@pytest.mark.parametrize("baseline", ["none", "mean", "optimal"])
def test_gradient_estimators_are_unbiased(model_seed, pomdp, objective, termination, estimator, baseline):
    model, policy, theta = setup(model_seed + (10 if pomdp else 0), pomdp)
    exact = analyze(model, policy, theta, objective)
    T = default_horizon(objective) if termination == "horizon" else 150
    batch = FiniteModelSampler(model).sample(policy, theta, 8000, T, np.random.default_rng(8),
                                             continue_prob=objective.discount if termination == "geometric" else None)
    settings = EstimatorSettings(estimator=estimator, baseline=baseline, termination=termination)
    est = estimate(policy, theta, batch, objective, settings).gradient
    z = (est.gradient - exact.gradient) / est.stderr
    assert np.abs(z).max() < Z_LIMIT, z
    assert abs(est.value - exact.J) < Z_LIMIT * est.value_stderr


def test_linear_policy_gradient_and_metric():
    rng = np.random.default_rng(12)
    model = random_model(4, 3, rng, n_observations=3)
    policy = LinearSoftmaxPolicy(rng.standard_normal((3, 3, 4)))
    theta = rng.standard_normal(4)
    objective = Objective.finite(4)
    exact = analyze(model, policy, theta, objective)
    batch = FiniteModelSampler(model).sample(policy, theta, 20_000, 4, np.random.default_rng(13))
    est = estimate(policy, theta, batch, objective, EstimatorSettings(metric="algorithm1"))
    assert np.abs((est.gradient.gradient - exact.gradient) / est.gradient.stderr).max() < Z_LIMIT
    np.testing.assert_allclose(est.metric.to_dense(), exact.metric.to_dense(), atol=0.05 * np.abs(exact.metric.to_dense()).max())


def test_error_shrinks_like_one_over_root_n():
    model, policy, theta = setup(14, False)
    objective = Objective.finite(5)
    exact = analyze(model, policy, theta, objective).gradient
    sampler = FiniteModelSampler(model)
    rng = np.random.default_rng(15)
    mse, se = {}, {}
    for N in (500, 8000):
        errs, ses = [], []
        for _ in range(12):
            est = gpomdp(policy, theta, sampler.sample(policy, theta, N, 5, rng), baseline="mean")
            errs.append(np.sum((est.gradient - exact) ** 2))
            ses.append(np.sqrt(np.sum(est.stderr ** 2)))
        mse[N], se[N] = np.mean(errs), np.mean(ses)
    assert 8 < mse[500] / mse[8000] < 32  # 16 in expectation
    assert 3.6 < se[500] / se[8000] < 4.4  # √16


def test_baselines_reduce_variance_on_shifted_rewards():
    rng = np.random.default_rng(16)
    base = random_model(4, 3, rng)
    model = FiniteModel(base.transitions, base.rewards + 5.0, base.start)  # large common offset
    policy = TabularSoftmaxPolicy(4, 3)
    theta = rng.standard_normal(12)
    batch = FiniteModelSampler(model).sample(policy, theta, 4000, 6, np.random.default_rng(17))
    none = reinforce(policy, theta, batch, baseline="none").stderr.mean()
    assert reinforce(policy, theta, batch, baseline="mean").stderr.mean() < 0.5 * none
    assert reinforce(policy, theta, batch, baseline="optimal").stderr.mean() < 0.5 * none
    assert gpomdp(policy, theta, batch, baseline="mean").stderr.mean() < gpomdp(policy, theta, batch).stderr.mean()
    long = FiniteModelSampler(model).sample(policy, theta, 200, 300, np.random.default_rng(18))
    assert (gpomdp_average(policy, theta, long, 0.8, "mean").stderr.mean()
            < 0.5 * gpomdp_average(policy, theta, long, 0.8, "none").stderr.mean())


# --- the average reward ---------------------------------------------------------------------------------------

def beta_trace_mean(model, policy, theta, beta, L):
    """Exact mean of the β-trace estimator on paths of length L started in stationarity:
    (1/L) Σ_{t<L} Σ_{k≤t} β^k c_k with c_k = E_d[∇log π(a_0|o_0) r_k]."""
    O, pi = model.observation_matrix, policy.probs(theta)
    pi_s = O @ pi
    P_pi = np.einsum("sa,sat->st", pi_s, model.transitions)
    d = stationary_distribution(P_pi)
    r_pi = (pi_s * model.rewards).sum(axis=1)
    total = np.zeros(policy.n_params)
    v = r_pi.copy()
    for k in range(L):
        q = model.rewards if k == 0 else np.einsum("sat,t->sa", model.transitions, v)
        if k > 0:
            v = P_pi @ v
        W = pi * (O.T @ (d[:, None] * q))
        total += beta ** k * (L - k) / L * policy.weighted_score_sum(theta, W)
    return total, d


@pytest.mark.parametrize("model_seed", [18, 28])
@pytest.mark.parametrize("pomdp", [False, True], ids=["mdp", "pomdp"])
def test_average_reward_trace_estimator_matches_its_exact_mean(model_seed, pomdp):
    model, policy, theta = setup(model_seed, pomdp)
    beta, L = 0.6, 200
    target, d = beta_trace_mean(model, policy, theta, beta, L)
    stationary = FiniteModel(model.transitions, model.rewards, d, model.observations)
    batch = FiniteModelSampler(stationary).sample(policy, theta, 3000, L, np.random.default_rng(19))
    est = gpomdp_average(policy, theta, batch, beta, baseline="none")
    assert np.abs((est.gradient - target) / est.stderr).max() < Z_LIMIT
    exact = analyze(model, policy, theta, Objective.average())
    assert abs(est.value - exact.J) < Z_LIMIT * est.value_stderr
    with_mean = gpomdp_average(policy, theta, batch, beta, baseline="mean")
    assert np.abs((with_mean.gradient - target) / with_mean.stderr).max() < Z_LIMIT


def test_trace_bias_vanishes_as_beta_tends_to_one():
    model, policy, theta = setup(20, False)
    exact = analyze(model, policy, theta, Objective.average()).gradient
    errors = [np.abs(beta_trace_mean(model, policy, theta, beta, 3000)[0] - exact).max()
              for beta in (0.5, 0.9, 0.99)]
    assert errors[0] > errors[1] > errors[2] and errors[2] < 0.05 * np.abs(exact).max()


# --- metric estimators ------------------------------------------------------------------------------------------

METRIC_CASES = [(Objective.finite(5), "horizon", None), (Objective.average(), "horizon", None),
                (Objective.discounted(0.7), "horizon", None), (Objective.discounted(0.7), "geometric", 0.7)]


@pytest.mark.parametrize("pomdp", [False, True], ids=["mdp", "pomdp"])
@pytest.mark.parametrize("objective, termination, cont", METRIC_CASES,
                         ids=["finite", "average", "discounted", "discounted-geometric"])
def test_metric_estimators_agree_with_exact_metric(pomdp, objective, termination, cont):
    model, policy, theta = setup(21, pomdp)
    if objective.kind == "average":  # start in stationarity so finite paths have the limiting distribution
        d = stationary_distribution(np.einsum("sa,sat->st", model.observation_matrix @ policy.probs(theta),
                                              model.transitions))
        model = FiniteModel(model.transitions, model.rewards, d, model.observations)
    exact = analyze(model, policy, theta, objective).metric.to_dense()
    T = 40 if objective.kind == "average" else (default_horizon(objective) if cont is None else 200)
    N = 4000
    batch = FiniteModelSampler(model).sample(policy, theta, N, T, np.random.default_rng(22), continue_prob=cont)
    w = metric_step_weights(batch, objective, termination)
    per_step = metric_per_step(policy, theta, batch, w).to_dense()
    alg1 = metric_algorithm1(policy, theta, batch, w)
    # Algorithm 1 within 4 standard errors entrywise (the entries are means of z_i z_iᵀ)
    z = alg1.scores
    outer = z[:, :, None] * z[:, None, :]
    se = outer.std(axis=0, ddof=1) / np.sqrt(N)
    assert np.all(np.abs(alg1.to_dense() - exact) <= Z_LIMIT * se + 1e-12)
    # per-step form: same expectation, visibly lower error
    assert np.abs(per_step - exact).max() < np.abs(alg1.to_dense() - exact).max()
    assert np.abs(per_step - exact).max() < 0.05 * np.abs(exact).max()


def test_estimate_settings_validation():
    with pytest.raises(ValueError, match="estimator: unknown 'td'"):
        EstimatorSettings(estimator="td")
    with pytest.raises(ValueError, match="baseline: unknown"):
        EstimatorSettings(baseline="median")
    with pytest.raises(ValueError, match="metric: unknown"):
        EstimatorSettings(metric="dense")
    with pytest.raises(ValueError, match="beta"):
        EstimatorSettings(beta=1.5)
    model, policy, theta = setup(23, False)
    batch = FiniteModelSampler(model).sample(policy, theta, 10, 10, np.random.default_rng(0))
    with pytest.raises(ValueError, match="estimator: the average objective"):
        estimate(policy, theta, batch, Objective.average(), EstimatorSettings(estimator="reinforce"))


@pytest.mark.parametrize("pomdp", [False, True], ids=["mdp", "pomdp"])
@pytest.mark.parametrize("n_paths, horizon, cont", [(300, 40, None), (3, 2000, None), (200, 300, 0.9), (5, 3, 0.2)])
def test_numba_backend_gives_identical_paths(pomdp, n_paths, horizon, cont):
    pytest.importorskip("numba")
    model, policy, theta = setup(30, pomdp)
    a = FiniteModelSampler(model, backend="numpy").sample(policy, theta, n_paths, horizon,
                                                           np.random.default_rng(31), continue_prob=cont)
    rng = np.random.default_rng(31)
    b = FiniteModelSampler(model, backend="numba").sample(policy, theta, n_paths, horizon, rng, continue_prob=cont)
    for name in ("states", "observations", "actions", "rewards", "lengths", "terminated"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    reference = np.random.default_rng(31)
    reference.random(uniforms_needed(n_paths, horizon))
    assert rng.random() == reference.random()


def test_unknown_backend():
    model, _, _ = setup(32, False)
    with pytest.raises(ValueError, match="backend: unknown 'cuda'"):
        FiniteModelSampler(model, backend="cuda")


def test_gpomdp_mean_baseline_unbiased_when_paths_end_by_their_own_actions():
    """CartPole-like: reward 1 per step until an action ends the path (it enters an absorbing, reward-free state).
    Cutting each path where it ends leaves J unchanged, but the number of paths still alive at t now depends on
    the actions. The mean baseline on rewards-to-go stays unbiased (a per-reward baseline over the alive paths
    would cancel every reward and give exactly 0). Tolerance: 4 standard errors, seed fixed."""
    S, A, T = 3, 2, 6  # states 0, 1 alive; state 2 absorbing ("ended")
    P = np.zeros((S, A, S))
    P[0, 0] = [0.0, 0.9, 0.1]  # action 0 is risky in state 0
    P[0, 1] = [0.7, 0.3, 0.0]
    P[1, 0] = [0.5, 0.5, 0.0]
    P[1, 1] = [0.2, 0.3, 0.5]  # action 1 is risky in state 1
    P[2, :, 2] = 1.0
    R = np.array([[1.0, 1.0], [1.0, 1.0], [0.0, 0.0]])
    model = FiniteModel(P, R, np.array([1.0, 0.0, 0.0]), name="ends")
    policy = TabularSoftmaxPolicy(S, A)
    theta = np.array([0.3, -0.2, -0.4, 0.5, 0.0, 0.0])
    exact = analyze(model, policy, theta, Objective.finite(T)).gradient
    full = FiniteModelSampler(model).sample(policy, theta, 40_000, T, np.random.default_rng(9))
    ended = full.states == 2
    lengths = np.where(ended.any(axis=1), ended.argmax(axis=1), T)
    keep = np.arange(T)[None, :] < lengths[:, None]
    cut = PathBatch(states=np.where(keep, full.states, 0), observations=np.where(keep, full.observations, 0),
                    actions=np.where(keep, full.actions, 0), rewards=np.where(keep, full.rewards, 0.0),
                    lengths=lengths, terminated=lengths < T)
    assert len(np.unique(lengths)) > 3
    est = gpomdp(policy, theta, cut, baseline="mean")
    assert np.linalg.norm(est.gradient) > 0.05
    assert np.all(np.abs(est.gradient - exact) <= 4 * est.stderr + 1e-12)

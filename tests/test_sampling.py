import numpy as np
import pytest

from covariant.batch import PathSums, StepBatch
from covariant.estimators import EstimatorSettings, Reduction, estimate, reduce_steps, step_trial, trial_terms
from covariant.exact import analyze, finite_horizon_state_distributions, stationary_distribution
from covariant.metric import ScoreMatrixMetric
from covariant.models import FiniteModel, random_model
from covariant.objectives import AverageReward, Discounted, FiniteHorizon, Objective
from covariant.policies import LinearSoftmaxPolicy, TabularSoftmaxPolicy
from covariant.samplers import FiniteModelSampler, uniforms_needed

Z_LIMIT = 4.0  # every estimate within 4 standard errors of the exact value (fixed seeds)


def setup(seed, pomdp):
    rng = np.random.default_rng(seed)
    model = random_model(4, 3, rng, n_observations=3 if pomdp else None)
    policy = TabularSoftmaxPolicy(model.n_observations, 3, scale=1.2)
    return model, policy, rng.standard_normal(policy.n_params)


def sample(model, policy, theta, n_paths, horizon, seed, continuation=None, kernel="numpy"):
    return FiniteModelSampler(model, horizon, continuation, kernel).sample(policy, theta, n_paths,
                                                                            np.random.default_rng(seed))


def estimate_with(policy, theta, batch, objective, **settings):
    return estimate(policy, theta, batch, Reduction(objective, EstimatorSettings(**settings)))


# --- the sampler --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("pomdp", [False, True])
def test_sampled_state_and_observation_frequencies(pomdp):
    model, policy, theta = setup(1, pomdp)
    T, N = 4, 40_000
    batch = sample(model, policy, theta, N, T, 2)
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
    sampler = FiniteModelSampler(model, 30)
    a = sampler.sample(policy, theta, 50, np.random.default_rng(9))
    b = sampler.sample(policy, theta, 50, np.random.default_rng(9))
    for name in ("states", "observations", "actions", "rewards", "lengths"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    rng = np.random.default_rng(10)
    FiniteModelSampler(model, 30, continuation=0.5).sample(policy, theta, 50, rng)
    reference = np.random.default_rng(10)
    reference.random(uniforms_needed(50, 30))
    assert rng.random() == reference.random()


def test_geometric_termination_lengths():
    model, policy, theta = setup(4, False)
    gamma, N = 0.8, 50_000
    batch = sample(model, policy, theta, N, 200, 11, continuation=gamma)
    mean = 1 / (1 - gamma)
    se = np.sqrt(gamma) / (1 - gamma) / np.sqrt(N)
    assert abs(batch.lengths.mean() - mean) < 5 * se
    assert batch.terminated.all()
    assert np.all(batch.rewards[~batch.mask] == 0)


def test_sampler_bad_input():
    model, policy, theta = setup(5, False)
    sampler = FiniteModelSampler(model, 5)
    with pytest.raises(ValueError, match="episodes: must be an integer >= 1"):
        sampler.sample(policy, theta, 0, np.random.default_rng(0))
    with pytest.raises(ValueError, match="horizon: must be an integer >= 1"):
        FiniteModelSampler(model, 0)
    with pytest.raises(ValueError, match="discount: the continuation probability must be in \\[0, 1\\)"):
        FiniteModelSampler(model, 5, continuation=1.0)
    with pytest.raises(ValueError, match="rng"):
        sampler.sample(policy, theta, 5, 42)
    with pytest.raises(ValueError, match="first_path: sampling part of a batch needs a StreamKey"):
        sampler.sample(policy, theta, 5, np.random.default_rng(0), first_path=3)
    with pytest.raises(ValueError, match="policy: acts on"):
        sampler.sample(TabularSoftmaxPolicy(2, 3), np.zeros(6), 5, np.random.default_rng(0))


# --- gradient estimators against the exact gradient ---------------------------------------------------------

CASES = [Objective.finite(5), Objective.discounted(0.8), Objective.discounted(0.8, termination="geometric")]
# reinforce's 'constant' baseline is its 'mean' (the batch mean return): not repeated here
ESTIMATOR_BASELINES = [(e, b) for e in ("reinforce", "gpomdp") for b in ("none", "mean", "constant", "optimal")
                       if (e, b) != ("reinforce", "constant")]


@pytest.mark.parametrize("model_seed", [6, 7])
@pytest.mark.parametrize("pomdp", [False, True], ids=["mdp", "pomdp"])
@pytest.mark.parametrize("objective", CASES, ids=["finite", "discounted", "discounted-geometric"])
@pytest.mark.parametrize("estimator, baseline", ESTIMATOR_BASELINES, ids=lambda x: x)
def test_gradient_estimators_are_unbiased(model_seed, pomdp, objective, estimator, baseline):
    model, policy, theta = setup(model_seed + (10 if pomdp else 0), pomdp)
    exact = analyze(model, policy, theta, objective)
    T = objective.sampling_horizon() if objective.termination == "horizon" else 150
    batch = sample(model, policy, theta, 8000, T, 8, continuation=objective.continuation())
    est = estimate_with(policy, theta, batch, objective, estimator=estimator, baseline=baseline).gradient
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
    batch = sample(model, policy, theta, 20_000, 4, 13)
    est = estimate_with(policy, theta, batch, objective, metric="algorithm1")
    assert np.abs((est.gradient.gradient - exact.gradient) / est.gradient.stderr).max() < Z_LIMIT
    np.testing.assert_allclose(est.metric.to_dense(), exact.metric.to_dense(), atol=0.05 * np.abs(exact.metric.to_dense()).max())


def test_error_shrinks_like_one_over_root_n():
    model, policy, theta = setup(14, False)
    objective = Objective.finite(5)
    exact = analyze(model, policy, theta, objective).gradient
    sampler = FiniteModelSampler(model, 5)
    rng = np.random.default_rng(15)
    mse, se = {}, {}
    for N in (500, 8000):
        errs, ses = [], []
        for _ in range(12):
            batch = sampler.sample(policy, theta, N, rng)
            est = estimate_with(policy, theta, batch, objective, baseline="mean").gradient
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
    batch = sample(model, policy, theta, 4000, 6, 17)

    def stderr(batch, objective, **settings):
        return estimate_with(policy, theta, batch, objective, **settings).gradient.stderr.mean()

    finite = Objective.finite(6)
    none = stderr(batch, finite, estimator="reinforce", baseline="none")
    assert stderr(batch, finite, estimator="reinforce", baseline="mean") < 0.5 * none
    assert stderr(batch, finite, estimator="reinforce", baseline="optimal") < 0.5 * none
    gpomdp_none = stderr(batch, finite, baseline="none")
    assert stderr(batch, finite, baseline="mean") < gpomdp_none
    assert stderr(batch, finite, baseline="constant") < gpomdp_none
    long = sample(model, policy, theta, 200, 300, 18)
    average = Objective.average()
    assert stderr(long, average, beta=0.8, baseline="mean") < 0.5 * stderr(long, average, beta=0.8, baseline="none")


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
    batch = sample(stationary, policy, theta, 3000, L, 19)
    est = estimate_with(policy, theta, batch, Objective.average(), beta=beta, baseline="none").gradient
    assert np.abs((est.gradient - target) / est.stderr).max() < Z_LIMIT
    exact = analyze(model, policy, theta, Objective.average())
    assert abs(est.value - exact.J) < Z_LIMIT * est.value_stderr
    with_mean = estimate_with(policy, theta, batch, Objective.average(), beta=beta, baseline="mean").gradient
    assert np.abs((with_mean.gradient - target) / with_mean.stderr).max() < Z_LIMIT


def test_trace_bias_vanishes_as_beta_tends_to_one():
    model, policy, theta = setup(20, False)
    exact = analyze(model, policy, theta, Objective.average()).gradient
    errors = [np.abs(beta_trace_mean(model, policy, theta, beta, 3000)[0] - exact).max()
              for beta in (0.5, 0.9, 0.99)]
    assert errors[0] > errors[1] > errors[2] and errors[2] < 0.05 * np.abs(exact).max()


# --- metric estimators ------------------------------------------------------------------------------------------

METRIC_CASES = [Objective.finite(5), Objective.average(), Objective.discounted(0.7),
                Objective.discounted(0.7, termination="geometric")]


@pytest.mark.parametrize("pomdp", [False, True], ids=["mdp", "pomdp"])
@pytest.mark.parametrize("objective", METRIC_CASES, ids=["finite", "average", "discounted", "discounted-geometric"])
def test_metric_estimators_agree_with_exact_metric(pomdp, objective):
    model, policy, theta = setup(21, pomdp)
    if objective.kind == "average":  # start in stationarity so finite paths have the limiting distribution
        d = stationary_distribution(np.einsum("sa,sat->st", model.observation_matrix @ policy.probs(theta),
                                              model.transitions))
        model = FiniteModel(model.transitions, model.rewards, d, model.observations)
    exact = analyze(model, policy, theta, objective).metric.to_dense()
    cont = objective.continuation()
    T = 40 if objective.kind == "average" else (objective.sampling_horizon() if cont is None else 200)
    N = 4000
    batch = sample(model, policy, theta, N, T, 22, continuation=cont)
    per_step = estimate_with(policy, theta, batch, objective, metric="per-step").metric.to_dense()
    alg1 = estimate_with(policy, theta, batch, objective, metric="algorithm1").metric
    assert isinstance(alg1, ScoreMatrixMetric)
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
    with pytest.raises(ValueError, match="metric_scale: unknown 'episode'"):
        EstimatorSettings(metric_scale="episode")
    with pytest.raises(ValueError, match="estimator: the average objective"):
        Reduction(Objective.average(), EstimatorSettings(estimator="reinforce"))
    with pytest.raises(ValueError, match="baseline: the average-reward estimator"):
        Reduction(Objective.average(), EstimatorSettings(baseline="optimal"))
    # β defaults by objective: the average reward's 0.95, the unbiased 1 otherwise
    assert EstimatorSettings().trace(Objective.average()) == 0.95
    assert EstimatorSettings().trace(Objective.finite(3)) == 1.0
    assert EstimatorSettings(beta=0.5).trace(Objective.average()) == 0.5


@pytest.mark.parametrize("pomdp", [False, True], ids=["mdp", "pomdp"])
@pytest.mark.parametrize("n_paths, horizon, cont", [(300, 40, None), (3, 2000, None), (200, 300, 0.9), (5, 3, 0.2)])
def test_numba_kernel_gives_identical_paths(pomdp, n_paths, horizon, cont):
    pytest.importorskip("numba")
    model, policy, theta = setup(30, pomdp)
    a = sample(model, policy, theta, n_paths, horizon, 31, continuation=cont, kernel="numpy")
    rng = np.random.default_rng(31)
    b = FiniteModelSampler(model, horizon, cont, kernel="numba").sample(policy, theta, n_paths, rng)
    for name in ("states", "observations", "actions", "rewards", "lengths", "terminated"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    reference = np.random.default_rng(31)
    reference.random(uniforms_needed(n_paths, horizon))
    assert rng.random() == reference.random()


def test_unknown_kernel():
    model, _, _ = setup(32, False)
    with pytest.raises(ValueError, match="kernel: unknown 'cuda'"):
        FiniteModelSampler(model, 5, kernel="cuda")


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
    full = sample(model, policy, theta, 40_000, T, 9)
    ended = full.states == 2
    lengths = np.where(ended.any(axis=1), ended.argmax(axis=1), T)
    keep = np.arange(T)[None, :] < lengths[:, None]
    cut = StepBatch(states=np.where(keep, full.states, 0), observations=np.where(keep, full.observations, 0),
                    actions=np.where(keep, full.actions, 0), rewards=np.where(keep, full.rewards, 0.0),
                    lengths=lengths, terminated=lengths < T)
    assert len(np.unique(lengths)) > 3
    est = estimate_with(policy, theta, cut, Objective.finite(T), baseline="mean").gradient
    assert np.linalg.norm(est.gradient) > 0.05
    assert np.all(np.abs(est.gradient - exact) <= 4 * est.stderr + 1e-12)


# --- the objectives' per-step weights, written out with loops ------------------------------------------------------

def ragged(seed, N=5, T=7):
    """Rewards with garbage beyond each path's length (the objectives must mask it), a mask and the lengths."""
    rng = np.random.default_rng(seed)
    lengths = np.array([T, 1, 4, 0, 6][:N])
    rewards = rng.standard_normal((N, T))
    mask = np.arange(T)[None, :] < lengths[:, None]
    return rewards, mask, lengths


def direct_terms(rewards, lengths, beta, reward_weight, per_path_factor):
    """signal[i, t] = f_i Σ_{t ≤ u < L_i} β^{u−t} c_u r_u and unit[i, t] = f_i Σ_{t ≤ u < L_i} β^{u−t} (GPOMDP),
    f_i = per_path_factor(L_i), c_u = reward_weight(u)."""
    N, T = rewards.shape
    signal, unit = np.zeros((N, T)), np.zeros((N, T))
    for i in range(N):
        f = per_path_factor(lengths[i])
        for t in range(lengths[i]):
            signal[i, t] = f * sum(beta ** (u - t) * reward_weight(u) * rewards[i, u] for u in range(t, lengths[i]))
            unit[i, t] = f * sum(beta ** (u - t) for u in range(t, lengths[i]))
    return signal, unit


@pytest.mark.parametrize("beta", [1.0, 0.6])
def test_finite_horizon_weights(beta):
    rewards, mask, lengths = ragged(40)
    objective = Objective.finite(7)
    valid_sum = np.array([rewards[i, :L].sum() for i, L in enumerate(lengths)])
    np.testing.assert_allclose(objective.path_values(rewards, mask, lengths), valid_sum, rtol=1e-13, atol=1e-13)
    np.testing.assert_array_equal(objective.metric_weights(mask, lengths), mask.astype(float))
    terms = objective.gradient_terms(rewards, mask, lengths, beta)
    signal, _ = direct_terms(rewards, lengths, beta, lambda u: 1.0, lambda L: 1.0)
    np.testing.assert_allclose(terms.signal, signal, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(terms.unit, mask.astype(float))  # the constant baseline: one per visited step
    np.testing.assert_allclose(terms.total, signal.sum(axis=1), rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(terms.count, lengths)
    assert objective.sampling_horizon() == 7 and Objective.finite(None).sampling_horizon() is None
    assert objective.continuation() is None and objective.reward_discount() is None
    assert objective.natural_scale() == 1.0 and objective.per_time_baseline()
    assert objective.to_settings() == {"objective": "finite", "horizon": 7}


@pytest.mark.parametrize("beta", [1.0, 0.6])
def test_average_reward_weights(beta):
    rewards, mask, lengths = ragged(41)
    objective = Objective.average()
    per_step = np.array([rewards[i, :L].sum() / max(L, 1) for i, L in enumerate(lengths)])
    np.testing.assert_allclose(objective.path_values(rewards, mask, lengths), per_step, rtol=1e-13, atol=1e-13)
    expected_w = np.array([[1.0 / L if t < L else 0.0 for t in range(7)] for L in lengths])
    np.testing.assert_allclose(objective.metric_weights(mask, lengths), expected_w, rtol=1e-15)
    terms = objective.gradient_terms(rewards, mask, lengths, beta)
    signal, unit = direct_terms(rewards, lengths, beta, lambda u: 1.0, lambda L: 1.0 / max(L, 1))
    np.testing.assert_allclose(terms.signal, signal, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(terms.unit, unit, rtol=1e-12, atol=1e-12)
    # the constant baseline b = Σ total / Σ count is the mean reward over visited steps
    b = terms.total.sum() / terms.count.sum()
    assert b == pytest.approx(np.concatenate([rewards[i, :L] for i, L in enumerate(lengths)]).mean(), rel=1e-13)
    assert objective.sampling_horizon() == 1000 and not objective.per_time_baseline()
    assert EstimatorSettings().trace(objective) == AverageReward.default_beta == 0.95


@pytest.mark.parametrize("termination", ["horizon", "geometric"])
@pytest.mark.parametrize("beta", [1.0, 0.6])
def test_discounted_weights(termination, beta):
    gamma = 0.7
    rewards, mask, lengths = ragged(42)
    objective = Objective.discounted(gamma, termination)
    c = (lambda u: gamma ** u) if termination == "horizon" else (lambda u: 1.0)  # geometric: the ending discounts
    values = np.array([sum(c(u) * rewards[i, u] for u in range(L)) for i, L in enumerate(lengths)])
    np.testing.assert_allclose(objective.path_values(rewards, mask, lengths), values, rtol=1e-13, atol=1e-13)
    w = np.array([[(1 - gamma) * c(t) if t < L else 0.0 for t in range(7)] for L in lengths])
    np.testing.assert_allclose(objective.metric_weights(mask, lengths), w, rtol=1e-14)
    terms = objective.gradient_terms(rewards, mask, lengths, beta)
    signal, _ = direct_terms(rewards, lengths, beta, c, lambda L: 1.0)
    np.testing.assert_allclose(terms.signal, signal, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(terms.unit, mask.astype(float))
    assert objective.continuation() == (gamma if termination == "geometric" else None)
    assert objective.reward_discount() == (gamma if termination == "horizon" else None)
    assert objective.natural_scale() == pytest.approx(1 / (1 - gamma))
    assert objective.to_settings() == {"objective": "discounted", "discount": gamma, "termination": termination}


def test_discounted_sampling_horizon_is_where_the_weights_fall_below_1e_minus_4():
    for gamma in (0.5, 0.8, 0.9, 0.99):
        T = Discounted(gamma).sampling_horizon()
        assert gamma ** T <= 1e-4 < gamma ** (T - 1), gamma
    assert Discounted(0.0).sampling_horizon() == 1
    assert Discounted(0.99999).sampling_horizon() == 100_000  # capped
    assert isinstance(Objective.finite(3), FiniteHorizon) and isinstance(Objective.discounted(0.5), Discounted)


# --- one estimate, two routes: from all the steps, or from per-path sums -------------------------------------------

SUM_OBJECTIVES = [Objective.finite(6), Objective.average(), Objective.discounted(0.8),
                  Objective.discounted(0.8, termination="geometric")]
# every baseline that per-path sums support: the constant ones (reinforce's 'mean' is its constant, and its
# 'optimal' is per component but not per time)
SUM_SETTINGS = [("gpomdp", "none"), ("gpomdp", "constant"), ("reinforce", "none"), ("reinforce", "mean"),
                ("reinforce", "constant"), ("reinforce", "optimal")]


def sum_batch(objective, seed=50, pomdp=True, n_paths=300):
    model, policy, theta = setup(seed, pomdp)
    T = 30 if objective.kind in ("average", "discounted") else objective.horizon
    return policy, theta, sample(model, policy, theta, n_paths, T, seed + 1, continuation=objective.continuation())


def rows(batch, lo, hi):
    """Paths lo … hi − 1 of a batch, as their own batch (a worker's range)."""
    return StepBatch(observations=batch.observations[lo:hi], actions=batch.actions[lo:hi],
                     rewards=batch.rewards[lo:hi], lengths=batch.lengths[lo:hi], terminated=batch.terminated[lo:hi],
                     states=batch.states[lo:hi])


def assert_same_estimate(a, b):
    ga, gb = a.gradient, b.gradient
    for name in ("gradient", "stderr", "per_path"):
        np.testing.assert_allclose(getattr(ga, name), getattr(gb, name), rtol=1e-12, atol=1e-12, err_msg=name)
    assert ga.value == pytest.approx(gb.value, rel=1e-12, abs=1e-12)
    assert ga.value_stderr == pytest.approx(gb.value_stderr, rel=1e-12, abs=1e-12)
    assert ga.baseline_value == pytest.approx(gb.baseline_value, rel=1e-12, abs=1e-12, nan_ok=True)
    np.testing.assert_allclose(a.metric.to_dense(), b.metric.to_dense(), rtol=1e-12, atol=1e-12)
    assert a.metric_factor == pytest.approx(b.metric_factor, rel=1e-12)


@pytest.mark.parametrize("objective, estimator, baseline", [
    (o, e, b) for o in SUM_OBJECTIVES for e, b in SUM_SETTINGS
    if not (e == "reinforce" and o.kind == "average")]  # refused (test_estimate_settings_validation)
    + [(Objective.average(), "gpomdp", "mean")],  # the average reward's 'mean' is its constant baseline
    ids=lambda x: x.describe() if isinstance(x, Objective) else x)
@pytest.mark.parametrize("metric, scale", [("per-step", "path"), ("algorithm1", "step")])
def test_estimate_from_per_path_sums_equals_estimate_from_steps(objective, estimator, baseline, metric, scale):
    policy, theta, batch = sum_batch(objective)
    reduction = Reduction(objective, EstimatorSettings(estimator, baseline, metric, metric_scale=scale))
    from_steps = estimate(policy, theta, batch, reduction)
    sums, weights, _ = reduce_steps(policy, theta, batch, reduction, whole_batch=False)
    assert weights is None
    assert_same_estimate(estimate(policy, theta, sums, reduction), from_steps)
    # and the sums of three workers' ranges, joined in path order, are the sums of the batch
    parts = [reduce_steps(policy, theta, rows(batch, lo, hi), reduction)[0] for lo, hi in ((0, 70), (70, 71),
                                                                                            (71, 300))]
    assert_same_estimate(estimate(policy, theta, PathSums.concatenate(parts), reduction), from_steps)
    if baseline != "none":  # the comparison sees the baseline: without it the numbers differ
        plain = estimate(policy, theta, batch, Reduction(objective, EstimatorSettings(estimator, "none", metric)))
        assert np.abs(plain.gradient.gradient - from_steps.gradient.gradient).max() > 1e-6


def test_reinforce_mean_and_constant_baselines_are_the_mean_return():
    objective = Objective.finite(6)
    policy, theta, batch = sum_batch(objective)
    mean, constant = (estimate_with(policy, theta, batch, objective, estimator="reinforce", baseline=b).gradient
                      for b in ("mean", "constant"))
    np.testing.assert_array_equal(mean.per_path, constant.per_path)
    R = batch.rewards.sum(axis=1)
    z = policy.path_score_sums(theta, batch.observations, batch.actions, batch.mask.astype(float))
    np.testing.assert_allclose(mean.per_path, (R - R.mean())[:, None] * z, rtol=1e-12, atol=1e-12)
    assert mean.baseline_value == pytest.approx(R.mean(), rel=1e-12)


@pytest.mark.parametrize("estimator, baseline", [("gpomdp", "mean"), ("gpomdp", "optimal")])
def test_per_time_baselines_are_refused_from_per_path_sums(estimator, baseline):
    objective = Objective.finite(6)
    policy, theta, batch = sum_batch(objective, n_paths=20)
    reduction = Reduction(objective, EstimatorSettings(estimator, baseline))
    with pytest.raises(ValueError, match=f"baseline: '{baseline}' is taken per time step") as err:
        reduce_steps(policy, theta, batch, reduction, whole_batch=False)
    assert "\n" not in str(err.value)
    sums, _, _ = reduce_steps(policy, theta, batch, Reduction(objective, EstimatorSettings(estimator, "constant")))
    with pytest.raises(ValueError, match=f"baseline: '{baseline}' is taken per time step") as err:
        estimate(policy, theta, sums, reduction)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("objective", SUM_OBJECTIVES, ids=lambda o: o.describe())
@pytest.mark.parametrize("metric", ["per-step", "algorithm1"])
def test_step_metric_scale_is_the_path_metric_over_the_mean_weight_per_path(objective, metric):
    policy, theta, batch = sum_batch(objective, seed=52)
    path = estimate_with(policy, theta, batch, objective, metric=metric, metric_scale="path")
    step = estimate_with(policy, theta, batch, objective, metric=metric, metric_scale="step")
    w = objective.metric_weights(batch.mask, batch.lengths)
    mean_weight = np.mean([w[i, :L].sum() for i, L in enumerate(batch.lengths)])
    np.testing.assert_allclose(step.metric.to_dense(), path.metric.to_dense() / mean_weight, rtol=1e-12, atol=1e-14)
    assert path.metric_factor == pytest.approx(1 / batch.n_paths) and step.metric_factor == pytest.approx(
        1 / (mean_weight * batch.n_paths), rel=1e-12)
    np.testing.assert_array_equal(step.gradient.gradient, path.gradient.gradient)  # the gradient is unchanged
    if objective.kind == "finite" and metric == "per-step":  # the mean of F over the visited steps
        visited = [policy.fisher(theta, o) for o in batch.observations[batch.mask]]
        np.testing.assert_allclose(step.metric.to_dense(), np.mean(visited, axis=0), rtol=1e-12, atol=1e-14)


# --- checking a step on the same paths ------------------------------------------------------------------------------

@pytest.mark.parametrize("objective", [Objective.finite(6), Objective.discounted(0.8)], ids=lambda o: o.describe())
@pytest.mark.parametrize("scale", ["path", "step"])
def test_step_trial_is_second_order_in_the_metric_and_first_order_in_the_gradient(objective, scale):
    """§3 on samples: the sampled KL of θ + hΔ is ½h²ΔᵀĜΔ + O(h³) with Ĝ the per-step estimate, and the
    importance-sampled surrogate is h ĝᵀΔ + O(h²) with ĝ the gradient estimate (mean baseline: its weights)."""
    policy, theta, batch = sum_batch(objective, seed=54)
    est = estimate_with(policy, theta, batch, objective, baseline="mean", metric_scale=scale)
    delta = np.random.default_rng(55).standard_normal(policy.n_params)
    quad, slope = 0.5 * est.metric.quadratic(delta), est.gradient.gradient @ delta
    kl_err, sur_err = [], []
    for h in (1e-2, 1e-3):
        kl, surrogate = step_trial(policy, theta, theta + h * delta, batch, est)
        kl_err.append(abs(kl / (h * h * quad) - 1))
        sur_err.append(abs(surrogate / (h * slope) - 1))
    assert kl_err[1] < 1e-2 and kl_err[1] < kl_err[0] / 5, kl_err
    assert sur_err[1] < 1e-2 and sur_err[1] < sur_err[0] / 5, sur_err


@pytest.mark.parametrize("estimator", ["gpomdp", "reinforce"])
def test_trial_terms_of_ranges_give_the_whole_batch_step_trial(estimator):
    """What a worker returns for candidate steps (per-path sums of its range), combined with the constant baseline
    as the loop does, is the step check of the whole batch."""
    objective = Objective.discounted(0.8)
    policy, theta, batch = sum_batch(objective, seed=56, n_paths=120)
    reduction = Reduction(objective, EstimatorSettings(estimator, "constant", metric_scale="step"))
    est = estimate(policy, theta, batch, reduction)
    rng = np.random.default_rng(57)
    trials = theta + 0.3 * rng.standard_normal((3, policy.n_params))
    parts = [trial_terms(policy, theta, trials, rows(batch, lo, hi), reduction) for lo, hi in ((0, 50), (50, 120))]
    kl = np.concatenate([p.kl for p in parts]).sum(axis=0) * est.metric_factor
    b = est.gradient.baseline_value
    surrogate = (np.concatenate([p.signal for p in parts]) - b * np.concatenate([p.unit for p in parts])).sum(axis=0)
    for k in range(3):
        expected = step_trial(policy, theta, trials[k], batch, est)
        assert kl[k] == pytest.approx(expected[0], rel=1e-12)
        assert surrogate[k] / batch.n_paths == pytest.approx(expected[1], rel=1e-11, abs=1e-13)
